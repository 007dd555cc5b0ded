"""The two halves of every driver: a *backend* that talks to one device and a *node* that puts it on Zenoh.

A backend knows only its device (or the sim world): ``connect()``, ``close()`` and a few device calls of its
kind (see ``drivers/arm/base.py``, ``drivers/ft/base.py``, ``drivers/scanner/base.py``). :class:`Backend`
owns the lifecycle so every backend behaves the same: ``connect()`` twice is a no-op, ``close()`` twice is
a no-op, any device call after ``close()`` raises :class:`~rig.errors.DeviceError`, and a backend is a
context manager.

A node is shared by all backends of a kind: it declares its streams and command queryables (with their
schemas) *before* connecting the backend, so the recorder and the tests see what it will publish without
hardware; it publishes with timestamps and sequence numbers, serves commands and the stop handshake
(``rig/<rig>/<device>/sequences``: the last sequence number of each of its streams, so a recorder can wait
for every message published before the stop), and announces itself with a liveliness token last, once it
is really serving. Closing a node drops the token first, then stops its
threads, then closes the backend (for an arm: stops the motion).
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from typing import Any, ClassVar

import zenoh

from rig import bus
from rig.errors import DeviceError


class Backend(ABC):
    """Lifecycle of a device backend. Subclasses implement ``_connect`` and ``_close``."""

    #: The backend's registered name (``sim``, ``panda``, ``netft_udp``, ...).
    backend_name: ClassVar[str] = ""

    def __init__(self) -> None:
        self._lifecycle = "new"
        self._lifecycle_lock = threading.RLock()

    def __enter__(self) -> Backend:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def connected(self) -> bool:
        return self._lifecycle == "connected"

    @property
    def closed(self) -> bool:
        return self._lifecycle == "closed"

    def connect(self) -> None:
        """Open the device. A second call does nothing; after ``close()`` it raises."""
        with self._lifecycle_lock:
            if self._lifecycle == "closed":
                raise DeviceError(f"{self!r} was closed; make a new backend to reconnect")
            if self._lifecycle == "connected":
                return
            self._connect()
            self._lifecycle = "connected"

    def close(self) -> None:
        """Release the device. Safe to call more than once, and before ``connect()``."""
        with self._lifecycle_lock:
            if self._lifecycle == "closed":
                return
            was_connected = self._lifecycle == "connected"
            self._lifecycle = "closed"
            if was_connected:
                self._close()

    def require_connected(self) -> None:
        """Raise a clear error unless connected (call at the top of every device call)."""
        if self._lifecycle != "connected":
            state = "closed" if self._lifecycle == "closed" else "not connected yet (call connect())"
            raise DeviceError(f"{self!r} is {state}")

    @abstractmethod
    def _connect(self) -> None: ...

    @abstractmethod
    def _close(self) -> None: ...

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class DeviceNode:
    """Puts one backend on the bus under ``rig/<rig>/<device>/...``.

    Subclasses list ``STREAMS`` (stream name -> message type) and ``COMMANDS`` (command name -> request
    type) and implement :meth:`_handlers` (command name -> handler) and optionally :meth:`_run` (a loop run
    on a thread until :attr:`stopping` is set).
    """

    STREAMS: ClassVar[dict[str, type]] = {}
    COMMANDS: ClassVar[dict[str, type]] = {}
    KIND: ClassVar[str] = ""

    def __init__(self, session: zenoh.Session, keys: bus.Keys, device: str, backend: Backend) -> None:
        self.session = session
        self.keys = keys
        self.device = device
        self.backend = backend
        self.stopping = threading.Event()
        self.publishers: dict[str, bus.StreamPublisher] = {
            name: bus.StreamPublisher(session, keys.stream(device, name), msg_type)
            for name, msg_type in self.STREAMS.items()
        }
        self._queryables: list[zenoh.Queryable] = []
        self._token: zenoh.LivelinessToken | None = None
        self._thread: threading.Thread | None = None
        self._state = "declared"
        self.error: BaseException | None = None

    @classmethod
    def declared_streams(cls, keys: bus.Keys, device: str) -> dict[str, type]:
        """Stream keys and their message types, known before any hardware is touched."""
        return {keys.stream(device, name): t for name, t in cls.STREAMS.items()}

    def start(self) -> None:
        """Connect the backend, serve commands, start the loop, then announce liveliness."""
        if self._state != "declared":
            raise DeviceError(f"node {self.device} is {self._state}; a node starts once")
        self.backend.connect()
        self._connected()
        handlers = self._handlers()
        for name, req_type in self.COMMANDS.items():
            self._queryables.append(
                bus.serve_command(
                    self.session, self.keys.command(self.device, name), req_type, handlers[name]
                )
            )
        if self.publishers:  # the stop handshake: what each stream has published so far
            self._queryables.append(
                bus.serve_sequences(self.session, self.keys, self.device, self.publishers.values())
            )
        if type(self)._run is not DeviceNode._run:
            self._thread = threading.Thread(target=self._loop, name=f"node-{self.device}", daemon=True)
            self._thread.start()
        self._token = bus.declare_alive(self.session, self.keys, self.device)
        self._state = "running"

    def _loop(self) -> None:
        try:
            self._run()
        except BaseException as err:  # the node dies visibly: token dropped, error kept for the host
            self.error = err
            if self._token is not None:
                self._token.undeclare()
                self._token = None
            raise

    def _run(self) -> None:
        """The node's loop (publishing streams). Return when :attr:`stopping` is set."""

    def _connected(self) -> None:
        """Called once the backend is connected, before any command is served (e.g. to read a start
        state)."""

    def _handlers(self) -> dict[str, Any]:
        return {}

    @property
    def alive(self) -> bool:
        return self._state == "running" and self._token is not None

    def close(self) -> None:
        """Drop liveliness, stop the loop, undeclare everything, close the backend. Idempotent."""
        if self._state == "closed":
            return
        self._state = "closed"
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        self.stopping.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        for q in self._queryables:
            q.undeclare()
        for p in self.publishers.values():
            p.close()
        self.backend.close()
