"""Rig configuration: YAML files loaded into typed, validated objects.

A rig config names the rig, its hosts and their Zenoh endpoints, one entry per device (kind, backend and
the backend's settings), the frames (camera extrinsics, sensor and tool transforms), the object catalogue
and the safety limits. ``configs/sim.yaml`` is the default (the simulated rig, no hardware);
``configs/lab_example.yaml`` describes the paper's rig with every field commented.

Every device backend has its own settings model, registered under its backend name and selected by the
entry's ``backend`` field (no if/elif factory; adding a backend is adding a model). Unknown keys, wrong
types, out-of-range values and missing referenced files raise :class:`~rig.errors.ConfigError` with one
message naming the file and the field, e.g.::

    configs/lab.yaml: devices.ft.rdt_port: must be less than or equal to 65535 (got 70000)

Use :func:`load_config` (a path or None for the default) and :func:`default_config_path`.
"""

from __future__ import annotations

import difflib
import ipaddress
import math
import os
import re
from collections.abc import Callable, Iterable
from importlib.metadata import entry_points
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from rig.errors import ConfigError
from rig.messages import quaternion_to_matrix, rpy_to_matrix

CONFIG_SCHEMA_VERSION = 1
#: Key segments of rig/<rig>/... that the bus uses itself (rig.bus.RESERVED_NAMES), plus the sim node's.
_RESERVED_DEVICE_NAMES = ("alive", "commander", "sim", "steps", "estimate")
_NAME_RE = r"^[a-z][a-z0-9_-]{0,62}$"
_ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream)/.+$")


def repo_configs_dir() -> Path:
    """The ``configs/`` folder shipped with the source tree."""
    return Path(__file__).resolve().parent.parent / "configs"


def default_config_path() -> Path:
    """The config used when no ``--rig`` is given: ``$RIG_CONFIG`` or ``configs/sim.yaml``."""
    env = os.environ.get("RIG_CONFIG")
    return Path(env) if env else repo_configs_dir() / "sim.yaml"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


# --- geometry ---------------------------------------------------------------------------------------
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]


class TransformConfig(_Model):
    """A rigid transform ``T_parent_child``: translation (m) and either rpy (rad) or a quaternion."""

    translation: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    rpy: Vec3 | None = None
    quaternion: Annotated[list[float], Field(min_length=4, max_length=4)] | None = None

    @model_validator(mode="after")
    def _one_rotation(self) -> TransformConfig:
        if self.rpy is not None and self.quaternion is not None:
            raise ValueError("give either rpy or quaternion, not both")
        if self.quaternion is not None and not 0.99 < float(np.linalg.norm(self.quaternion)) < 1.01:
            raise ValueError(f"quaternion [x, y, z, w] must have unit norm (got {self.quaternion})")
        return self

    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous matrix."""
        T = np.eye(4)
        if self.quaternion is not None:
            T[:3, :3] = quaternion_to_matrix(self.quaternion)
        elif self.rpy is not None:
            T[:3, :3] = rpy_to_matrix(*self.rpy)
        T[:3, 3] = self.translation
        return T


class FramesConfig(_Model):
    """Fixed frames of the rig. ``base`` is the arm base; the table top is z = 0 in it."""

    camera_to_base: TransformConfig = Field(default_factory=TransformConfig)
    sensor_to_wrist: TransformConfig = Field(default_factory=TransformConfig)


# --- network ----------------------------------------------------------------------------------------
Endpoint = Annotated[str, Field(pattern=_ENDPOINT_RE.pattern)]


class TlsConfig(_Model):
    """Mutual TLS for a lab network. Paths are relative to the config file.

    ``certificate``/``private_key`` may be left out: each host then uses ``<root_ca dir>/<name>.pem`` and
    ``.key`` (what ``rig bus certs`` writes), so one config file serves every host.
    """

    root_ca: Path
    certificate: Path | None = None
    private_key: Path | None = None

    @field_validator("root_ca", "certificate", "private_key")
    @classmethod
    def _resolve(cls, v: Path | None, info: ValidationInfo) -> Path | None:
        # relative to the config file; that the files exist is checked by RigConfig, which knows the hosts
        # and can say how to make the certificates
        return None if v is None else _resolved_path(v, info)

    @model_validator(mode="after")
    def _both_or_neither(self) -> TlsConfig:
        if (self.certificate is None) != (self.private_key is None):
            raise ValueError(
                "give both certificate and private_key, or neither (per-host files next to root_ca)"
            )
        return self


class AccessControlConfig(_Model):
    """Who may command the arm: certificate common names of the hosts allowed to send arm commands."""

    enabled: bool = True
    command_hosts: list[str] = Field(min_length=1)


class ZenohConfig(_Model):
    """Zenoh session defaults. Loopback, peer mode and no multicast scouting unless a lab config says."""

    mode: Literal["peer", "client"] = "peer"
    multicast_scouting: bool = False
    gossip_scouting: bool = False
    shared_memory: bool = True
    #: Size of the shared-memory pool (MiB): it must hold a full-resolution cloud (38 MB) with room to spare;
    #: allocated on first use only.
    shm_pool_mib: int = Field(256, ge=16, le=4096)
    tls: TlsConfig | None = None
    access_control: AccessControlConfig | None = None
    #: Accept listening on a network address (not loopback) without TLS, or TLS without access control. Off:
    #: such a config is refused, since any computer on that network (or any host with a certificate of the
    #: rig's CA) could join the bus and command the arm (docs/lab_network.md).
    insecure: bool = False

    @model_validator(mode="after")
    def _acl_needs_tls(self) -> ZenohConfig:
        if self.access_control is not None and self.access_control.enabled and self.tls is None:
            raise ValueError(
                "access_control identifies hosts by their TLS certificate: configure zenoh.tls too"
            )
        guarded = self.access_control is not None and self.access_control.enabled
        if self.insecure and self.tls is not None and guarded:
            raise ValueError(
                "insecure: true accepts a network without TLS or without access control; this config has "
                "both (zenoh.tls and zenoh.access_control are set): remove it"
            )
        if self.tls is not None and not guarded and not self.insecure:
            raise ValueError(
                "zenoh.tls without zenoh.access_control lets every host with a certificate of this CA "
                "command the arm, and a process holding one forwards other hosts' commands to it: set "
                "zenoh.access_control.command_hosts (docs/lab_network.md), or zenoh.insecure: true to accept "
                "that on a network you trust"
            )
        return self


class HostConfig(_Model):
    """One computer of the rig: the Zenoh endpoints its processes listen on."""

    listen: list[Endpoint] = Field(min_length=1)
    certificate_name: str | None = None


# --- devices ----------------------------------------------------------------------------------------
class _Device(_Model):
    host: str = "local"


class SimArmConfig(_Device):
    kind: Literal["arm"] = "arm"
    backend: Literal["sim"]
    state_rate_hz: float = Field(1000.0, gt=0, le=2000)
    #: Cartesian impedance (N/m) of the simulated arm, as the Panda's translational stiffness.
    impedance_translational: float = Field(2000.0, gt=0, le=10000)
    #: How far the simulated arm's own clock (its robot time, as libfranka's) runs from the host's, in parts
    #: per million (positive: fast); the arm node maps it to host time as it does a real arm's.
    clock_error_ppm: float = Field(0.0, ge=-10000, le=10000)
    #: Grip the tool again before every contact trajectory, each time a little differently, as a lab does
    #: that regrasps between trajectories: the grasp moves by up to +-regrasp_mm along each tool axis and
    #: turns by up to +-regrasp_deg about each (seeded by the collect's seed and the episode). 0: never.
    #: The nominal scan keeps the catalogue's grasp.
    regrasp_mm: float = Field(0.0, ge=0, le=10)
    regrasp_deg: float = Field(0.0, ge=0, le=5)
    home: TransformConfig = Field(
        default_factory=lambda: TransformConfig(
            translation=[0.5, 0.0, 0.35], rpy=[3.141592653589793, 0.0, 0.0]
        )
    )


class PandaArmConfig(_Device):
    kind: Literal["arm"] = "arm"
    backend: Literal["panda"]
    ip: str
    state_rate_hz: float = Field(1000.0, gt=0, le=1000)
    collision_force_n: float = Field(20.0, gt=0, le=100)
    collision_torque_nm: float = Field(20.0, gt=0, le=100)
    impedance_translational: float = Field(2000.0, gt=0, le=3000)
    impedance_rotational: float = Field(200.0, gt=0, le=300)


class FrankyArmConfig(_Device):
    kind: Literal["arm"] = "arm"
    backend: Literal["fr3"]
    ip: str
    state_rate_hz: float = Field(1000.0, gt=0, le=1000)
    relative_dynamics_factor: float = Field(0.1, gt=0, le=1)


class SimFTConfig(_Device):
    kind: Literal["ft"] = "ft"
    backend: Literal["sim"]
    rate_hz: float = Field(7000.0, gt=0, le=7000)
    rdt_port: int = Field(0, ge=0, le=65535)
    http_port: int = Field(0, ge=0, le=65535)
    noise_force_n: float = Field(0.02, ge=0)
    noise_torque_nm: float = Field(0.001, ge=0)
    drift_force_n_per_s: float = Field(0.005, ge=0)


class NetFTUdpConfig(_Device):
    kind: Literal["ft"] = "ft"
    backend: Literal["netft_udp"]
    ip: str
    rdt_port: int = Field(49152, ge=1, le=65535)
    http_port: int = Field(80, ge=1, le=65535)
    rate_hz: float = Field(7000.0, gt=0, le=7000)
    serial: str | None = None


class NetFTCanConfig(_Device):
    kind: Literal["ft"] = "ft"
    backend: Literal["netft_can"]
    interface: str = "socketcan"
    channel: str = "can0"
    base_id: int = Field(0x000, ge=0, le=0x7F0)
    bitrate: int = Field(1_000_000, gt=0)
    rate_hz: float = Field(1000.0, gt=0, le=7000)
    counts_per_force: float = Field(1_000_000.0, gt=0)
    counts_per_torque: float = Field(1_000_000.0, gt=0)
    serial: str | None = None


class SimScannerConfig(_Device):
    kind: Literal["scanner"] = "scanner"
    backend: Literal["sim"]
    width: int = Field(516, ge=16, le=2064)
    height: int = Field(386, ge=16, le=1544)
    noise_mm: float = Field(0.2, ge=0)
    #: Seconds one triggered scan may take before it is a timeout. The sim scan is a ray cast on this
    #: machine's CPU (0.1-2 s idle): a loaded machine, such as a test run, can need more.
    timeout_s: float = Field(10.0, gt=0)


class GenTLScannerConfig(_Device):
    kind: Literal["scanner"] = "scanner"
    backend: Literal["gentl"]
    cti: Path | None = None
    serial: str
    timeout_s: float = Field(5.0, gt=0)

    @field_validator("cti")
    @classmethod
    def _cti_exists(cls, v: Path | None, info: ValidationInfo) -> Path | None:
        return None if v is None else _existing_file(v, info)


DEVICE_BACKENDS: dict[str, dict[str, type[_Device]]] = {
    "arm": {"sim": SimArmConfig, "panda": PandaArmConfig, "fr3": FrankyArmConfig},
    "ft": {"sim": SimFTConfig, "netft_udp": NetFTUdpConfig, "netft_can": NetFTCanConfig},
    "scanner": {"sim": SimScannerConfig, "gentl": GenTLScannerConfig},
}
DeviceConfig = _Device


# --- objects and safety -------------------------------------------------------------------------------
class ObjectConfig(_Model):
    """One catalogue entry: a tool the rig manipulates."""

    kind: Literal["spatula", "chain"]
    split: Literal["train", "test"] = "train"
    tool_transform: TransformConfig = Field(default_factory=TransformConfig)
    sim_model: str | None = None
    nominal_scan: Path | None = None
    description: str = ""

    @field_validator("nominal_scan")
    @classmethod
    def _scan_exists(cls, v: Path | None, info: ValidationInfo) -> Path | None:
        return None if v is None else _existing_file(v, info)


class WorkspaceConfig(_Model):
    """The box the wrist must stay in (base frame, metres)."""

    min: Vec3
    max: Vec3

    @model_validator(mode="after")
    def _ordered(self) -> WorkspaceConfig:
        for axis, lo, hi in zip("xyz", self.min, self.max, strict=True):
            if lo >= hi:
                raise ValueError(f"min.{axis} ({lo}) must be below max.{axis} ({hi})")
        return self

    def contains(self, p: np.ndarray, margin: float = 0.0) -> bool:
        p = np.asarray(p, dtype=float)
        return bool(np.all(p >= np.asarray(self.min) - margin) and np.all(p <= np.asarray(self.max) + margin))


class SafetyConfig(_Model):
    """Limits enforced in code on every motion: a violation stops the motion and retracts.

    The arm node refuses (nothing moves) a move whose target leaves ``workspace``, that asks for more than
    the speed limits, whose translation is longer than ``max_step_m``, or that would tilt the tool axis
    (the wrist's z axis) more than ``max_tilt_rad`` from its orientation when the node started.
    ``auto_recover``: after a violation leaves the arm in error (a reflex), recover it automatically before
    retracting; None means on for the simulated arm and off for a real one, where an operator should look
    first (the run then stops with the reason).
    """

    workspace: WorkspaceConfig
    max_force_n: float = Field(gt=0, le=150)
    max_torque_nm: float = Field(gt=0, le=30)
    max_speed_m_s: float = Field(gt=0, le=1.0)
    max_angular_speed_rad_s: float = Field(gt=0, le=3.0)
    #: Longest translation of one move (m): the protocols' longest single move is about 0.3 m.
    max_step_m: float = Field(0.4, gt=0, le=1.0)
    #: Largest tilt of the tool axis from its start orientation (rad): the nominal scan's views go to 1.2.
    max_tilt_rad: float = Field(1.4, gt=0, le=math.pi)
    retract_m: float = Field(0.05, gt=0, le=0.3)
    #: During a motion, the arm host's own F/T stream may be at most this old (s); older stops the motion
    #: (drivers/arm/guard.py): without fresh samples the force limit is not enforced.
    ft_max_age_s: float = Field(0.05, gt=0, le=10.0)
    on_violation: Literal["continue", "exit"] = "continue"
    auto_recover: bool | None = None

    @model_validator(mode="after")
    def _retract_is_a_legal_move(self) -> SafetyConfig:
        if self.retract_m > self.max_step_m:
            raise ValueError(
                f"retract_m ({self.retract_m:g} m) is longer than max_step_m ({self.max_step_m:g} m): "
                "the arm node would refuse the retract after a violation"
            )
        return self


class RigInfo(_Model):
    name: str = Field(pattern=_NAME_RE)
    description: str = ""


class RigConfig(_Model):
    """A whole rig. Load with :func:`load_config`."""

    version: Literal[1] = CONFIG_SCHEMA_VERSION
    rig: RigInfo
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig)
    hosts: dict[Annotated[str, Field(pattern=_NAME_RE)], HostConfig] = Field(min_length=1)
    devices: dict[Annotated[str, Field(pattern=_NAME_RE)], _Device] = Field(default_factory=dict)
    frames: FramesConfig = Field(default_factory=FramesConfig)
    objects: dict[Annotated[str, Field(pattern=_NAME_RE)], ObjectConfig] = Field(default_factory=dict)
    safety: SafetyConfig
    source: Path | None = Field(default=None, exclude=True)

    @field_validator("devices", mode="before")
    @classmethod
    def _pick_backends(cls, raw: Any, info: ValidationInfo) -> Any:
        if not isinstance(raw, dict):
            return raw
        out = {}
        for name, entry in raw.items():
            if not isinstance(entry, dict):
                raise _FieldError((name,), f"must be a mapping with kind and backend (got {entry!r})")
            kind = entry.get("kind")
            if kind not in DEVICE_BACKENDS:
                raise _FieldError((name, "kind"), f"must be one of {sorted(DEVICE_BACKENDS)} (got {kind!r})")
            backends = DEVICE_BACKENDS[kind]
            backend = entry.get("backend")
            if backend not in backends:
                raise _FieldError(
                    (name, "backend"), f"a {kind} backend must be one of {sorted(backends)} (got {backend!r})"
                )
            try:
                out[name] = backends[backend].model_validate(entry, context=info.context)
            except ValidationError as err:
                raise _FieldError.from_validation(err, prefix=(name,)) from None
        return out

    @model_validator(mode="after")
    def _secure_network(self) -> RigConfig:
        """A listen endpoint on the network needs TLS (or ``zenoh.insecure``); TLS needs tls/ endpoints and
        its files. Every error says how to make the certificates."""
        z = self.zenoh
        if z.tls is not None:
            for field_name in ("root_ca", "certificate", "private_key"):
                path = getattr(z.tls, field_name)
                if path is not None and not path.is_file():
                    raise _FieldError(
                        ("zenoh", "tls", field_name),
                        f"file {str(path)!r} does not exist. {self._certs_hint(path.parent)}",
                    )
        for name, host in self.hosts.items():
            for i, ep in enumerate(host.listen):
                proto = ep.partition("/")[0]
                loc = ("hosts", name, "listen", i)
                if z.tls is None and proto in ("tls", "quic"):
                    raise _FieldError(
                        loc, f"{ep} needs certificates, and zenoh.tls is not set. {self._certs_hint()}"
                    )
                if z.tls is not None and proto != "tls":
                    raise _FieldError(
                        loc,
                        f"{ep}: with zenoh.tls every endpoint is tls/<address>:<port> (plain {proto} is "
                        f"switched off), e.g. {_as_tls(ep)}",
                    )
                if z.tls is None and not z.insecure and not endpoint_is_loopback(ep):
                    raise _FieldError(
                        loc,
                        f"{ep} listens on the network without TLS, so any computer there could join the "
                        f"bus and command the arm. {self._certs_hint()} On a network you trust, set "
                        "zenoh.insecure: true instead.",
                    )
        return self

    def _certs_hint(self, out: Path | None = None) -> str:
        """How to make this rig's certificates: ``rig bus certs`` with every host and its addresses."""
        hosts = []
        for name, host in self.hosts.items():
            addrs = sorted({a for ep in host.listen if (a := endpoint_address(ep)) is not None})
            hosts.append(f"--host {host.certificate_name or name}" + (f":{','.join(addrs)}" if addrs else ""))
        where = _display_path(out) if out is not None else "certs"
        setup = (
            ""
            if out is not None
            else f", then set zenoh.tls.root_ca: {where}/ca.pem and use tls/ endpoints (docs/lab_network.md)"
        )
        return f"Make the certificates with `rig bus certs --out {where} {' '.join(hosts)}`{setup}."

    @model_validator(mode="after")
    def _references(self) -> RigConfig:
        for name in self.devices:
            if name in _RESERVED_DEVICE_NAMES:
                raise _FieldError(
                    ("devices", name),
                    f"{name!r} cannot be a device name: rig/<rig>/{name}/... is the bus's own "
                    f"(reserved: {', '.join(_RESERVED_DEVICE_NAMES)})",
                )
        for name, dev in self.devices.items():
            if dev.host not in self.hosts:
                raise _FieldError(
                    ("devices", name, "host"),
                    f"names host {dev.host!r}, which is not under hosts: ({', '.join(self.hosts)})",
                )
        sim_hosts: dict[str, list[str]] = {}
        for name, dev in self.devices.items():
            if dev.backend == "sim":  # type: ignore[attr-defined]
                sim_hosts.setdefault(dev.host, []).append(name)
        if len(sim_hosts) > 1:
            where = "; ".join(f"{', '.join(devs)} on {host!r}" for host, devs in sim_hosts.items())
            first = next(n for devs in sim_hosts.values() for n in devs[:1])
            raise _FieldError(
                ("devices", next(iter(list(sim_hosts.values())[1])), "host"),
                f"the sim devices are split across hosts ({where}), but the simulated world is one process: "
                f"each host would simulate its own world, and a scanner there never sees the arm move. Put "
                f"every sim device on one host (e.g. host: {self.devices[first].host})",
            )
        acl = self.zenoh.access_control
        if acl is not None:
            names = {h.certificate_name or n for n, h in self.hosts.items()}
            for i, cn in enumerate(acl.command_hosts):
                if cn not in names:
                    raise _FieldError(
                        ("zenoh", "access_control", "command_hosts", i),
                        f"{cn!r} is not a host (or certificate_name) of this rig: {sorted(names)}",
                    )
            for name, dev in self.devices.items():
                cn = self.hosts[dev.host].certificate_name or dev.host
                if dev.kind == "arm" and cn not in acl.command_hosts:  # type: ignore[attr-defined]
                    raise _FieldError(
                        ("zenoh", "access_control", "command_hosts"),
                        f"must include {cn!r}, the host of the arm {name!r}, or the arm's node is blocked",
                    )
        named = [n for n, o in self.objects.items() if o.sim_model is not None]
        try:
            known_models = sim_models() if named else []
        except ConfigError as err:
            raise _FieldError(("objects", named[0], "sim_model"), str(err)) from err
        for name, obj in self.objects.items():
            if obj.sim_model is not None and obj.sim_model not in known_models:
                raise _FieldError(
                    ("objects", name, "sim_model"),
                    f"unknown sim model {obj.sim_model!r}; known: {', '.join(known_models)}"
                    if known_models
                    else f"names sim model {obj.sim_model!r}, but no simulated backend registered its "
                    f"catalogue (entry point group {SIM_CATALOGUE_GROUP!r}): reinstall rig "
                    "(`make setup` or `pip install -e .`)",
                )
        return self

    # --- convenience -------------------------------------------------------------------------------
    def device(self, name: str) -> _Device:
        try:
            return self.devices[name]
        except KeyError:
            raise ConfigError(
                f"{self.source or 'config'}: no device {name!r}; devices: {sorted(self.devices)}"
            ) from None

    def devices_of(self, kind: str) -> dict[str, _Device]:
        return {n: d for n, d in self.devices.items() if d.kind == kind}  # type: ignore[attr-defined]

    def object(self, object_id: str) -> ObjectConfig:
        try:
            return self.objects[object_id]
        except KeyError:
            raise ConfigError(
                f"unknown object {object_id!r}; the rig {self.rig.name!r} knows: "
                f"{', '.join(sorted(self.objects))}"
            ) from None

    @property
    def auto_recover(self) -> bool:
        """``safety.auto_recover``, or when not set: True for a simulated arm, False for a real one."""
        if self.safety.auto_recover is not None:
            return self.safety.auto_recover
        arms = self.devices_of("arm")
        return bool(arms) and all(d.backend == "sim" for d in arms.values())  # type: ignore[attr-defined]

    @property
    def sim_host(self) -> str | None:
        """The host that runs the simulated world (the one host of the sim devices), or None."""
        return next((d.host for d in self.devices.values() if d.backend == "sim"), None)  # type: ignore[attr-defined]

    @property
    def is_simulated(self) -> bool:
        """True when every device uses the sim backend."""
        return bool(self.devices) and all(d.backend == "sim" for d in self.devices.values())  # type: ignore[attr-defined]

    @property
    def sim_regrasps(self) -> bool:
        """True when the sim arm grips the tool again before each contact trajectory (``regrasp_mm`` or
        ``regrasp_deg`` above 0)."""
        return any(
            d.kind == "arm" and d.backend == "sim" and (d.regrasp_mm > 0 or d.regrasp_deg > 0)  # type: ignore[attr-defined]
            for d in self.devices.values()
        )


#: Entry-point group through which a simulated backend registers the object models it can mount
#: (``pyproject.toml``: ``sim = "drivers.sim:object_models"``). The config layer imports no backend.
SIM_CATALOGUE_GROUP = "rig.sim_catalogues"
_SIM_CATALOGUES: dict[str, Callable[[], Iterable[str]]] = {}


def register_sim_catalogue(name: str, models: Callable[[], Iterable[str]]) -> None:
    """Register a simulated backend's catalogue: ``models()`` returns the ids a rig config may name as an
    object's ``sim_model``. Installed backends register through the :data:`SIM_CATALOGUE_GROUP` entry point
    (found on first use); this call registers one at run time (another simulator, a test)."""
    _SIM_CATALOGUES[name] = models


_discovered = False  # the installed entry points were loaded (once per process: ~10 ms each time)


def _discover_sim_catalogues() -> None:
    global _discovered
    if _discovered:
        return
    for ep in entry_points(group=SIM_CATALOGUE_GROUP):
        if ep.name in _SIM_CATALOGUES:
            continue
        try:
            _SIM_CATALOGUES[ep.name] = ep.load()
        except Exception as err:  # a broken plugin is a clear error, not a traceback from inside pydantic
            raise ConfigError(
                f"the sim catalogue {ep.name!r} ({ep.value}) could not be loaded: {type(err).__name__}: {err}"
            ) from err
    _discovered = True


def sim_models() -> list[str]:
    """Ids of the objects the registered simulated backends can model (their catalogues)."""
    _discover_sim_catalogues()
    found: set[str] = set()
    for models in _SIM_CATALOGUES.values():
        found.update(str(m) for m in models())
    return sorted(found)


# --- loading and error reporting ------------------------------------------------------------------------
class _FieldError(ValueError):
    """A validation error located at a field path (raised inside validators, reported by load_config)."""

    def __init__(self, loc: tuple, msg: str) -> None:
        super().__init__(msg)
        self.loc = loc
        self.msg = msg

    @classmethod
    def from_validation(cls, err: ValidationError, prefix: tuple = ()) -> _FieldError:
        first = err.errors()[0]
        return cls(prefix + tuple(first["loc"]), _describe(first, err))


def _resolved_path(v: Path, info: ValidationInfo) -> Path:
    base = (info.context or {}).get("base_dir")
    return v if v.is_absolute() or base is None else Path(base) / v


def _existing_file(v: Path, info: ValidationInfo) -> Path:
    path = _resolved_path(v, info)
    if not path.is_file():
        raise ValueError(f"file {str(path)!r} does not exist")
    return path


def _display_path(p: Path) -> str:
    try:
        return str(p.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(p)


def endpoint_address(endpoint: str) -> str | None:
    """The host part of a Zenoh endpoint (``tcp/192.168.10.2:7447`` -> ``192.168.10.2``, brackets of an
    IPv6 address removed), or None for one without an address (``unixsock-stream/...``)."""
    proto, _, rest = endpoint.partition("/")
    if proto == "unixsock-stream" or not rest:
        return None
    rest = rest.split("#", 1)[0].split("?", 1)[0]
    host = rest.rsplit(":", 1)[0] if ":" in rest else rest
    return host[1:-1] if host.startswith("[") and host.endswith("]") else host


def endpoint_is_loopback(endpoint: str) -> bool:
    """Whether a Zenoh endpoint is reachable from this computer only: a loopback address, ``localhost``
    or a Unix socket. ``0.0.0.0``/``[::]`` (every interface) and host names are not."""
    if endpoint.partition("/")[0] == "unixsock-stream":
        return True
    host = endpoint_address(endpoint)
    if host is None:
        return False
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _as_tls(endpoint: str) -> str:
    return "tls/" + endpoint.partition("/")[2]


def _describe(e: dict, err: ValidationError | None = None) -> str:
    kind = e["type"]
    msg = e["msg"]
    if kind == "extra_forbidden":
        return "unknown key"
    if kind == "missing":
        return "is required but missing"
    msg = msg.removeprefix("Value error, ")
    if (
        kind.startswith("greater")
        or kind.startswith("less")
        or kind in ("string_pattern_mismatch", "literal_error")
    ):
        msg = msg[0].lower() + msg[1:]
        return f"{msg} (got {e.get('input')!r})"
    if "input" in e and kind not in ("value_error", "assertion_error"):
        return f"{msg[0].lower() + msg[1:]} (got {e['input']!r})"
    return msg


def _fmt_loc(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def _suggest(loc: tuple, model: type[BaseModel] | None) -> str:
    """'did you mean' for an unknown key, from the fields of the model at that location."""
    if model is None or not loc:
        return ""
    key = str(loc[-1])
    fields = _fields_at(loc[:-1], model)
    close = difflib.get_close_matches(key, fields, n=1)
    return (
        f" (did you mean {close[0]!r}?)"
        if close
        else f" (valid keys: {', '.join(sorted(fields))})"
        if fields
        else ""
    )


def _fields_at(loc: tuple, model: Any) -> list[str]:
    for part in loc:
        if isinstance(part, int) or model is None:
            continue
        annotation = None
        if isinstance(model, type) and issubclass(model, BaseModel):
            if part in model.model_fields:
                annotation = model.model_fields[part].annotation
            else:
                continue
        model = _unwrap(annotation)
    if isinstance(model, type) and issubclass(model, BaseModel):
        return [k for k in model.model_fields if k != "source"]
    return []


def _unwrap(annotation: Any) -> Any:
    import typing

    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in typing.get_args(annotation):
        found = _unwrap(arg)
        if found is not None:
            return found
    return None


def load_config(path: str | Path | None = None) -> RigConfig:
    """Load and validate a rig config (None: :func:`default_config_path`).

    Raises :class:`ConfigError` with ``<file>: <field>: <problem>`` for the first problem found.
    """
    path = Path(path) if path is not None else default_config_path()
    if not path.is_file():
        raise ConfigError(f"{path}: no such config file (see configs/ for examples)")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(err, "problem", None) or str(err)
        raise ConfigError(f"{path}:{where}: not valid YAML: {problem}") from err
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: must be a YAML mapping at the top level (got {type(raw).__name__})")
    return parse_config(raw, source=path)


def parse_config(raw: dict, source: Path | str = "<config>") -> RigConfig:
    """Validate an already-parsed mapping (used by :func:`load_config` and tests)."""
    source = Path(source)
    context = {"base_dir": source.parent if source.suffix else Path.cwd()}
    try:
        cfg = RigConfig.model_validate(raw, context=context)
    except ValidationError as err:
        errors = err.errors()
        # a typo shows up as an unknown key plus a missing one: report the unknown key, it says more
        first = next((e for e in errors if e["type"] == "extra_forbidden"), errors[0])
        loc = tuple(first["loc"])
        ctx_err = first.get("ctx", {}).get("error")
        if isinstance(ctx_err, _FieldError):
            loc = (*_strip_validator(loc), *ctx_err.loc)
            msg = ctx_err.msg
            if msg == "unknown key":
                msg += _device_suggest(raw, ctx_err.loc, loc)
        else:
            msg = _describe(first, err)
            if first["type"] == "extra_forbidden":
                msg += _suggest(loc, RigConfig)
        raise ConfigError(f"{source}: {_fmt_loc(loc)}: {msg}") from None
    return cfg.model_copy(update={"source": source})


def _strip_validator(loc: tuple) -> tuple:
    # a before-validator error on "devices" is reported at ("devices",): keep that part only
    return loc[:1]


def _device_suggest(raw: dict, inner: tuple, full: tuple) -> str:
    try:
        entry = raw["devices"][inner[0]]
        model = DEVICE_BACKENDS[entry["kind"]][entry["backend"]]
    except (KeyError, TypeError):
        return ""
    return _suggest(inner[1:], model)


def describe(cfg: RigConfig) -> str:
    """A short human summary of a config, for ``rig config check``."""
    lines = [f"rig {cfg.rig.name!r} ({cfg.source})"]
    for name, host in cfg.hosts.items():
        lines.append(f"  host {name}: listens on {', '.join(host.listen)}")
    for name, dev in cfg.devices.items():
        lines.append(f"  device {name}: {dev.kind} via {dev.backend} on host {dev.host}")  # type: ignore[attr-defined]
    for name, obj in cfg.objects.items():
        lines.append(f"  object {name}: {obj.kind} ({obj.split})")
    ws = cfg.safety.workspace
    lines.append(
        f"  safety: workspace {ws.min} .. {ws.max} m, max force {cfg.safety.max_force_n} N, "
        f"max torque {cfg.safety.max_torque_nm} N*m, max speed {cfg.safety.max_speed_m_s} m/s, "
        f"max step {cfg.safety.max_step_m} m, max tilt {cfg.safety.max_tilt_rad} rad, automatic recovery "
        f"after a reflex {'on' if cfg.auto_recover else 'off'}"
    )
    security = "mutual TLS" if cfg.zenoh.tls else "no TLS"
    if cfg.zenoh.insecure:
        security += " (zenoh.insecure: the network is trusted)"
    if cfg.zenoh.access_control and cfg.zenoh.access_control.enabled:
        security += f", arm commands only from {', '.join(cfg.zenoh.access_control.command_hosts)}"
    lines.append(
        f"  zenoh: {cfg.zenoh.mode} mode, multicast scouting "
        f"{'on' if cfg.zenoh.multicast_scouting else 'off'}, {security}"
    )
    return "\n".join(lines)
