"""Talking to a rig over Zenoh only: what protocols use, on the sim rig and on hardware alike.

:class:`RigClient` keeps the latest arm state, a rolling buffer of F/T samples and the clouds it receives,
and wraps the device commands (move, stop, bias, trigger, and on the sim rig mount). :class:`SafetyMonitor`
runs beside it, always on: it watches every wrench sample and arm state against the rig's safety limits
and, on a violation, stops the motion, retracts upward and records why; the protocol learns of it through
:meth:`SafetyMonitor.check` (raises :class:`~rig.errors.SafetyError`, or
:class:`~rig.errors.RetractFailedError` when the arm could not be made safe and the run must stop).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import zenoh

from rig import bus
from rig import messages as m
from rig.config import RigConfig
from rig.errors import BusTimeoutError, DeviceError, DeviceTimeoutError, RetractFailedError, SafetyError


@dataclass(frozen=True)
class CloudScan:
    """One triggered scan: the cloud (camera frame, metres), its envelope, and the wrist pose then."""

    cloud: m.PointCloud2
    raw: bus.RawMessage
    T_base_wrist: np.ndarray


class WrenchBuffer:
    """The last ``seconds`` of F/T samples as arrays (device time ns, wrench), filled from the bus."""

    def __init__(self, seconds: float = 5.0, rate_hz: float = 7000.0) -> None:
        n = int(seconds * rate_hz * 1.2) + 16
        self._t = np.zeros(n, dtype=np.int64)
        self._w = np.zeros((n, 6))
        self._seq = np.zeros(n, dtype=np.int64)
        self._n = n
        self._head = 0
        self._count = 0
        self._cond = threading.Condition()
        self.lost = 0
        self.last_sequence = 0
        self._arrivals = 0  # samples added so far
        self._last_arrival_ns = 0  # host time.time_ns() at which the latest sample arrived

    def add(self, t_ns: int, wrench: np.ndarray, seq: int, lost_before: int) -> None:
        with self._cond:
            i = self._head
            self._t[i], self._w[i], self._seq[i] = t_ns, wrench, seq
            self._head = (i + 1) % self._n
            self._count = min(self._count + 1, self._n)
            if self.last_sequence and seq != self.last_sequence + 1:
                self.lost += max(0, seq - self.last_sequence - 1)
            self.lost += lost_before
            self.last_sequence = seq
            self._arrivals += 1
            self._last_arrival_ns = time.time_ns()
            self._cond.notify_all()

    def latest(self) -> tuple[int, np.ndarray] | None:
        with self._cond:
            if not self._count:
                return None
            i = (self._head - 1) % self._n
            return int(self._t[i]), self._w[i].copy()

    def window(
        self, start_ns: int, end_ns: int, timeout_s: float = 5.0, max_wait_s: float = 30.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """Samples with ``start_ns <= t < end_ns``; waits until a sample stamped at or after ``end_ns``
        arrived.

        Stamps are device time, so a stream that reaches this process late (a loaded host reading its
        samples in a burst) still fills the window correctly: the wait goes on while samples keep arriving,
        for up to ``max_wait_s``. It ends in :class:`~rig.errors.DeviceTimeoutError` when no sample at all
        arrives for ``timeout_s`` (the stream stopped) or when the stream still lags after ``max_wait_s``;
        the message says which, with the newest sample's arrival and stamp."""
        with self._cond:

            def done() -> bool:
                return bool(self._count) and self._t[(self._head - 1) % self._n] >= end_ns

            give_up = time.monotonic() + max_wait_s
            while not done():
                seen = self._arrivals
                left = give_up - time.monotonic()
                if left <= 0:
                    raise DeviceTimeoutError(
                        f"the F/T stream lags: no sample stamped at or after the window's end within "
                        f"{max_wait_s:g} s although samples kept arriving ({self._describe(end_ns)}); this "
                        "process reads the stream too slowly (an overloaded machine?)"
                    )
                if not self._cond.wait_for(
                    lambda seen=seen: done() or self._arrivals != seen, timeout=min(timeout_s, left)
                ):
                    if left <= timeout_s:
                        continue  # the overall limit ran out first: reported as a lag above
                    raise DeviceTimeoutError(
                        f"no F/T sample arrived for {timeout_s:g} s while waiting for the window "
                        f"({self._describe(end_ns)}): is the ft device streaming? (`rig devices`)"
                    )
            idx = (self._head - self._count + np.arange(self._count)) % self._n
            t = self._t[idx]
            keep = (t >= start_ns) & (t < end_ns)
            t, w = t[keep], self._w[idx][keep]
            order = np.argsort(t, kind="stable")  # arrival order is not always time order
            return t[order], w[order]

    def _describe(self, end_ns: int) -> str:
        """Where the stream stands against ``end_ns``, for a timeout's message (call with the lock held)."""
        now = time.time_ns()
        if not self._count:
            return f"the window ends {(end_ns - now) / 1e9:+.3f} s from now; no sample has arrived yet"
        latest = int(self._t[(self._head - 1) % self._n])
        return (
            f"the window ends {(end_ns - now) / 1e9:+.3f} s from now; the newest sample arrived "
            f"{(now - self._last_arrival_ns) / 1e9:.3f} s ago, stamped {(now - latest) / 1e9:.3f} s before "
            f"now, sequence {self.last_sequence}; {self.lost} lost so far"
        )


class RigClient:
    """Commands and latest data of one rig, over a Zenoh session. Device names come from the config."""

    def __init__(self, session: zenoh.Session, cfg: RigConfig, command_timeout_s: float = 30.0) -> None:
        self.session = session
        self.cfg = cfg
        self.keys = bus.Keys(cfg.rig.name)
        self.arm = _only(cfg, "arm")
        self.ft = _only(cfg, "ft")
        self.scanner = _only(cfg, "scanner")
        self.timeout = command_timeout_s
        #: The F/T device's configured sample rate (Hz), or None if its config has none.
        self.ft_rate_hz: float | None = getattr(cfg.devices[self.ft], "rate_hz", None)
        self.wrenches = WrenchBuffer()
        #: Set (with the reason) when the link to a rig host is lost: every command waiting ends at once with
        #: :class:`~rig.errors.LinkLostError` instead of waiting out its timeout (``rig collect`` sets it
        #: from the devices' liveliness; :func:`link_lost_reason` words it).
        self.link = bus.Interrupt()
        self._state_cond = threading.Condition()
        self._state: m.ArmState | None = None
        self._clouds: dict[int, bus.RawMessage] = {}
        self._cloud_cond = threading.Condition()
        self.wrench_listeners: list = []
        self.state_listeners: list = []
        self._subs = [
            bus.subscribe(session, self.keys.stream(self.ft, "wrench"), self._on_wrench),
            bus.subscribe(session, self.keys.stream(self.arm, "state"), self._on_state),
            bus.subscribe(session, self.keys.stream(self.scanner, "cloud"), self._on_cloud),
        ]

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._subs = []

    # --- stream callbacks (Zenoh threads: keep them short) -----------------------------------------------
    def _on_wrench(self, raw: bus.RawMessage) -> None:
        msg = raw.decode(m.WrenchSample)
        w = msg.wrench.to_array()
        self.wrenches.add(raw.device_time_ns, w, raw.sequence, msg.lost_before)
        for listener in self.wrench_listeners:
            listener(w)

    def _on_state(self, raw: bus.RawMessage) -> None:
        msg = raw.decode(m.ArmState)
        with self._state_cond:
            self._state = msg
            self._state_cond.notify_all()
        for listener in self.state_listeners:
            listener(msg)

    def _on_cloud(self, raw: bus.RawMessage) -> None:
        with self._cloud_cond:
            self._clouds[raw.sequence] = raw
            for old in [s for s in self._clouds if s < raw.sequence - 4]:
                del self._clouds[old]
            self._cloud_cond.notify_all()

    # --- state ------------------------------------------------------------------------------------------
    def arm_state(self, timeout_s: float = 5.0) -> m.ArmState:
        with self._state_cond:
            if not self._state_cond.wait_for(lambda: self._state is not None, timeout=timeout_s):
                raise DeviceTimeoutError(f"no state from the arm within {timeout_s:g} s (`rig devices`)")
            return self._state  # type: ignore[return-value]

    def pose(self) -> np.ndarray:
        return self.arm_state().pose.to_matrix()

    def wait_fresh_state(self, after_ns: int, timeout_s: float = 2.0) -> m.ArmState:
        with self._state_cond:
            ok = self._state_cond.wait_for(
                lambda: self._state is not None and self._state.header.stamp.to_ns() >= after_ns,
                timeout=timeout_s,
            )
            if not ok:
                raise DeviceTimeoutError(f"no fresh arm state within {timeout_s:g} s")
            return self._state  # type: ignore[return-value]

    # --- commands -----------------------------------------------------------------------------------------
    def _call(
        self, device: str, command: str, request: object, timeout_s: float | None = None
    ) -> m.CommandReply:
        try:
            return bus.call(
                self.session,
                self.keys.command(device, command),
                request,
                timeout_s or self.timeout,
                interrupt=self.link,
            )
        except BusTimeoutError as err:
            raise DeviceTimeoutError(f"{device}/{command}: {err}") from err

    def move_to(
        self,
        T: np.ndarray,
        speed: float | None = None,
        angular_speed: float | None = None,
        timeout_s: float = 30.0,
    ) -> m.CommandReply:
        """Move the wrist to ``T`` (base frame). Returns the reply (check ``.ok``); refusals are replies."""
        s = self.cfg.safety
        req = m.MoveRequest(
            target=m.Pose.from_matrix(T),
            reference=m.MoveRequest.ABSOLUTE,
            max_speed=min(speed or s.max_speed_m_s * 0.5, s.max_speed_m_s),
            max_angular_speed=min(
                angular_speed or s.max_angular_speed_rad_s * 0.5, s.max_angular_speed_rad_s
            ),
            timeout_s=timeout_s,
        )
        return self._call(self.arm, "move", req, timeout_s + 5.0)

    def stop(self, reason: str = "") -> m.CommandReply:
        return self._call(self.arm, "stop", m.StopRequest(reason=reason), 5.0)

    def recover(self) -> m.CommandReply:
        return self._call(self.arm, "recover", m.StopRequest(reason="recover"), 10.0)

    def bias(self) -> int:
        """Zero the F/T sensor; returns the sequence number of the first biased sample."""
        reply = self._call(self.ft, "bias", m.BiasRequest(), 10.0)
        if not reply.ok:
            raise DeviceError(f"ft/bias: {reply.message}")
        return int(reply.sequence)

    def mount(self, object_id: str, surface: str = "table", grasp: int = -1) -> str:
        """Simulated rig only: put ``object_id`` in the gripper over ``surface``, in the catalogue's grasp
        (``grasp=-1``) or the rig's ``grasp``-th random one (:class:`rig.messages.MountRequest`). Returns
        the sim's description of what it mounted."""
        # a cold solve of a slack chain takes seconds on a busy machine
        request = m.MountRequest(object_id=object_id, surface=surface, grasp=grasp)
        reply = self._call("sim", "mount", request, 60.0)
        if not reply.ok:
            raise DeviceError(f"sim/mount {object_id}: {reply.message}")
        return reply.message

    def scan(self, timeout_s: float | None = None) -> CloudScan:
        """Trigger one scan and return its cloud with the wrist pose at scan time. ``timeout_s``: how long
        the scan may take (default: the scanner config's ``timeout_s``, or 10 s)."""
        if timeout_s is None:
            timeout_s = float(getattr(self.cfg.devices[self.scanner], "timeout_s", 10.0))
        before = self.pose()
        reply = self._call(self.scanner, "trigger", m.TriggerRequest(timeout_s=timeout_s), timeout_s + 5.0)
        if not reply.ok:
            raise DeviceError(f"{self.scanner}/trigger: {reply.message}")
        with self._cloud_cond:
            if not self._cloud_cond.wait_for(lambda: reply.sequence in self._clouds, timeout=timeout_s):
                raise DeviceTimeoutError(
                    f"cloud {reply.sequence} announced but not received in {timeout_s:g} s"
                )
            raw = self._clouds[reply.sequence]
        return CloudScan(raw.decode(m.PointCloud2), raw, before)


def link_lost_reason(cfg: RigConfig, gone: Iterable[str]) -> str:
    """Why commands stopped: which hosts' devices left the bus, e.g. ``lost the link to host 'rt-pc' (arm,
    ft left the bus: their liveliness ended, as when the network link is cut for longer than Zenoh's lease
    or rig up stops there)``."""
    by_host: dict[str, list[str]] = {}
    for dev in sorted(set(gone)):
        host = cfg.devices[dev].host if dev in cfg.devices else "?"
        by_host.setdefault(host, []).append(dev)
    hosts = ", ".join(f"host {h!r} ({', '.join(d)})" for h, d in sorted(by_host.items()))
    return (
        f"lost the link to {hosts}: the devices' liveliness ended, as when the network link is cut for "
        "longer than Zenoh's lease (10 s) or `rig up` stopped there"
    )


def _only(cfg: RigConfig, kind: str) -> str:
    names = [n for n, d in cfg.devices.items() if d.kind == kind]  # type: ignore[attr-defined]
    if len(names) != 1:
        raise DeviceError(f"{cfg.source}: a protocol needs exactly one {kind} device, the config has {names}")
    return names[0]


class SafetyMonitor:
    """Always-on limits: force/torque norms from every F/T sample, the workspace box from every arm state.

    On the first violation it stops the arm and retracts it upward by ``safety.retract_m`` (on its own
    thread, so the stream callbacks never block), and keeps the reason: :meth:`check` raises
    :class:`SafetyError` with it until :meth:`clear` (the next episode). Every step of that is checked:
    a stop that is refused, an arm left in error (a reflex) while ``safety.auto_recover`` is off (the
    default on real arms: nothing is moved, an operator must look), a recovery that fails, a retract that
    is refused or fails, any exception on that thread, or a retract that does not finish within
    ``retract_timeout_s``: then :meth:`check` raises :class:`RetractFailedError` (the run must stop) with
    the violation and what went wrong.
    """

    def __init__(self, client: RigClient, *, retract_timeout_s: float = 60.0) -> None:
        self.client = client
        self.limits = client.cfg.safety
        self.auto_recover = client.cfg.auto_recover
        self.retract_timeout_s = retract_timeout_s
        self.violation: str | None = None
        #: Why making the arm safe after the violation failed (None: it did not, or not yet).
        self.retract_failure: str | None = None
        self.retracted = threading.Event()
        self._lock = threading.Lock()
        self.max_force_seen = 0.0
        client.wrench_listeners.append(self._on_wrench)
        client.state_listeners.append(self._on_state)

    def _on_wrench(self, w: np.ndarray) -> None:
        f, t = float(np.linalg.norm(w[:3])), float(np.linalg.norm(w[3:]))
        self.max_force_seen = max(self.max_force_seen, f)
        if f > self.limits.max_force_n:
            self._trip(f"force {f:.1f} N over the limit {self.limits.max_force_n:g} N (safety.max_force_n)")
        elif t > self.limits.max_torque_nm:
            self._trip(
                f"torque {t:.2f} N*m over the limit {self.limits.max_torque_nm:g} N*m (safety.max_torque_nm)"
            )

    def _on_state(self, s: m.ArmState) -> None:
        p = s.pose.position.to_array()
        if not self.limits.workspace.contains(p, margin=0.005):
            self._trip(f"wrist at {np.round(p, 3).tolist()} left the workspace box")
        elif s.mode == m.ArmState.ERROR:
            self._trip(f"the arm reports an error: {s.error}")

    def _trip(self, reason: str) -> None:
        with self._lock:
            if self.violation is not None:
                return
            self.violation = reason
        threading.Thread(target=self._stop_and_retract, name="safety-retract", daemon=True).start()

    def _stop_and_retract(self) -> None:
        try:
            self.retract_failure = self._make_safe()
        except Exception as err:  # never lost: the run stops with it
            self.retract_failure = f"the retract failed: {type(err).__name__}: {err}"
        finally:
            self.retracted.set()

    def _make_safe(self) -> str | None:
        """Stop, recover if allowed, retract; returns what went wrong, or None."""
        c = self.client
        stop = c.stop(self.violation or "safety")
        if not stop.ok:
            return f"the arm refused to stop: {stop.message}"
        if stop.message.startswith(m.GUARD_PREFIX) and stop.message.endswith(" m up"):
            return None  # the arm's host had stopped the motion itself and retracted (drivers/arm/guard.py)
        state = c.arm_state()
        if state.mode == m.ArmState.ERROR:
            if not self.auto_recover:
                return (
                    f"the arm is in error ({state.error}) and safety.auto_recover is off, so it was not "
                    "recovered or moved: check the rig, recover the arm by hand (e.g. in Franka Desk), then "
                    "run again (or set safety.auto_recover: true)"
                )
            rec = c.recover()
            if not rec.ok:
                return f"recovering the arm after the violation failed: {rec.message}"
        T = c.pose()
        T[2, 3] = min(T[2, 3] + self.limits.retract_m, self.limits.workspace.max[2])
        reply = c.move_to(T, speed=self.limits.max_speed_m_s * 0.5)
        if not reply.ok and reply.message.startswith(m.GUARD_PREFIX) and reply.message.endswith(" m up"):
            return None  # the arm's host stopped this retract for the same violation and retracted itself
        if not reply.ok:
            return f"the retract of {self.limits.retract_m:g} m was refused or failed: {reply.message}"
        return None

    def check(self) -> None:
        """Raise :class:`SafetyError` if a limit was violated (after the retract finished), or
        :class:`RetractFailedError` if the arm could not be made safe."""
        if self.violation is not None:
            if not self.retracted.wait(self.retract_timeout_s):
                raise RetractFailedError(
                    f"{self.violation}; the stop and retract did not finish within "
                    f"{self.retract_timeout_s:g} s"
                )
            if self.retract_failure is not None:
                raise RetractFailedError(f"{self.violation}; {self.retract_failure}")
            raise SafetyError(self.violation)

    def clear(self) -> None:
        with self._lock:
            self.violation = None
            self.retract_failure = None
            self.retracted.clear()
            self.max_force_seen = 0.0
