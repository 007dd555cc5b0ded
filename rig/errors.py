"""The exception tree of rig.

Every error the suite raises on purpose derives from :class:`RigError`, so a CLI or a script can catch one
type and print a clear message. Children also subclass the builtin they resemble, so code written against
the builtins keeps working::

    RigError
     +-- ConfigError (ValueError)          a rig config file is wrong: names the file and the field
     +-- MessageError (ValueError)         bytes that do not decode as the schema says, or a bad field value
     |    +-- SchemaVersionError           a schema or version this software does not know
     +-- BusError (RuntimeError)           Zenoh session, key expression or transport problems
     |    +-- BusTimeoutError (TimeoutError)   no reply / no token / no sample within the deadline
     +-- DeviceError (RuntimeError)        a device (real or simulated) failed or refused
     |    +-- DeviceTimeoutError (TimeoutError)
     |    +-- MissingExtraError (ImportError)  a device SDK is not installed: names the extra to install
     |    +-- SafetyError                  a command refused or stopped by a safety limit
     |         +-- RetractFailedError      after a violation the arm could not be made safe: the run stops
     +-- RecordingError (RuntimeError)     a recording is missing, corrupt or would be overwritten

Vendor exceptions are wrapped with ``raise ... from err`` so the cause stays visible.
"""

from __future__ import annotations


class RigError(Exception):
    """Root of all errors raised by rig on purpose."""


class ConfigError(RigError, ValueError):
    """A rig configuration is invalid. The message names the file and the field."""


class MessageError(RigError, ValueError):
    """A message could not be encoded or decoded."""


class SchemaVersionError(MessageError):
    """A schema name or version is unknown to this version of rig."""


class BusError(RigError, RuntimeError):
    """A Zenoh bus operation failed."""


class BusTimeoutError(BusError, TimeoutError):
    """Nothing arrived on the bus before the deadline."""


class DeviceError(RigError, RuntimeError):
    """A device failed, refused a command, or was used wrongly."""


class DeviceTimeoutError(DeviceError, TimeoutError):
    """A device did not answer in time."""


class LinkLostError(DeviceError):
    """The bus link to a rig host was lost (its devices' liveliness ended): what was waiting on them stops."""


class MissingExtraError(DeviceError, ImportError):
    """A device backend needs an optional dependency that is not installed."""

    def __init__(self, backend: str, module: str, extra: str) -> None:
        super().__init__(
            f"the {backend!r} backend needs the Python package {module!r}, which is not installed; "
            f"install it with: pip install 'rig[{extra}]'"
        )
        self.backend = backend
        self.module = module
        self.extra = extra


class SafetyError(DeviceError):
    """A command was refused, or a motion stopped, because it would break a safety limit."""


class RetractFailedError(SafetyError):
    """After a safety violation the stop, the recovery or the retract was refused or failed: the arm may
    still be in contact or in error, so the whole run stops (not just the episode)."""


class RecordingError(RigError, RuntimeError):
    """A recording is missing, unreadable, or would be overwritten."""
