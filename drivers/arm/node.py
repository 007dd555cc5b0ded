"""The arm node: ``rig/<rig>/<arm>/state`` at the configured rate, commands ``move``, ``stop``, ``recover``.

Safety lives here, so every backend gets it: a move whose target lies outside the workspace box, that
asks for more than the rig's speed limits, that travels farther than ``safety.max_step_m`` in one move, or
that would tilt the tool axis (the wrist's z axis) more than ``safety.max_tilt_rad`` from its orientation
when the node started, is refused with a clear message and nothing moves. Only one motion runs at a time;
``stop`` aborts it at once.

One commander per rig: ``claim`` grants the commanding role to one process at a time (``rig collect``
claims it before anything moves); the role lasts as long as that process's liveliness token under
``rig/<rig>/commander/`` exists, so it ends when the process ends or dies. A second claim while it is held is
refused with the holder's description.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import zenoh

from drivers.arm.base import ArmBackend, ArmReading
from drivers.arm.guard import GUARD_PREFIX, ArmGuard, GuardTrip
from drivers.base import DeviceNode
from drivers.clock import DeviceClock
from rig import bus
from rig import messages as m
from rig.config import SafetyConfig


def resolve_target(current: np.ndarray, req: m.MoveRequest) -> np.ndarray:
    """The absolute wrist target of a request (RELATIVE: translation added, rotation applied in base)."""
    target = req.target.to_matrix()
    if req.reference == m.MoveRequest.RELATIVE:
        out = np.eye(4)
        out[:3, :3] = target[:3, :3] @ current[:3, :3]
        out[:3, 3] = current[:3, 3] + target[:3, 3]
        return out
    return target


class ArmNode(DeviceNode):
    KIND = "arm"
    STREAMS: ClassVar[dict[str, type]] = {"state": m.ArmState}
    COMMANDS: ClassVar[dict[str, type]] = {
        "move": m.MoveRequest,
        "stop": m.StopRequest,
        "recover": m.StopRequest,
        bus.CLAIM_COMMAND: m.ClaimRequest,
    }
    #: A claimant whose liveliness token has not been seen this long after its claim is taken for dead.
    CLAIM_GRACE_S: ClassVar[float] = 5.0

    def __init__(
        self,
        session: zenoh.Session,
        keys: bus.Keys,
        device: str,
        backend: ArmBackend,
        safety: SafetyConfig,
        state_rate_hz: float = 1000.0,
        *,
        auto_recover: bool = False,
    ) -> None:
        super().__init__(session, keys, device, backend)
        #: After a guard trip left the arm in error: recover before retracting (the config's auto_recover).
        self.auto_recover = auto_recover
        self.arm = backend
        self.safety = safety
        self.period = 1.0 / state_rate_hz
        self._motion_lock = threading.Lock()
        self._abort = threading.Event()
        #: The wrist orientation when the node started: the reference of the tilt limit.
        self.start_orientation: np.ndarray | None = None
        # one commander per rig: who holds the role, and which commander tokens are alive
        self._claim_lock = threading.Lock()
        self._holder: _Claim | None = None
        self._commanders: set[str] = set()
        self._commander_sub: zenoh.Subscriber | None = None
        #: The limits enforced here, on the arm's host (set by the device host; None: only the refusals
        #: above, e.g. an arm node used on its own in a test).
        self.guard: ArmGuard | None = None
        #: The message of the last move reply the guard's trip made (it may go to a frozen commander).
        self.last_guard_message = ""
        self._moving = threading.Event()
        self._guard_busy = threading.Event()
        #: The arm's own clock (``ArmReading.robot_time_ms``, 1 ms ticks) on the host clock: the stamps of
        #: the state stream (:meth:`device_timed`).
        self.clock = DeviceClock(1000.0)
        self._last_stamp_ns = 0

    def attach_guard(self, guard: ArmGuard) -> None:
        """Enforce ``guard``'s limits on every motion; a trip aborts the motion from the guard's thread."""
        guard.stop = self._guard_stop
        self.guard = guard

    def _guard_stop(self) -> None:
        self._guard_busy.set()  # from the trip until its retract is done: a stop then waits for it
        self._abort_motion()

    def _abort_motion(self) -> None:
        self._abort.set()
        self.arm.stop()

    def _connected(self) -> None:
        self.start_orientation = self.arm.read_state().T_base_wrist[:3, :3].copy()
        self._commander_sub = self.session.liveliness().declare_subscriber(
            self.keys.all_commanders, self._on_commander_token, history=True
        )

    def _handlers(self) -> dict:
        return {
            "move": self._on_move,
            "stop": self._on_stop,
            "recover": self._on_recover,
            bus.CLAIM_COMMAND: self._on_claim,
        }

    # --- one commander per rig --------------------------------------------------------------------------
    @property
    def holder(self) -> str | None:
        """Who holds the commanding role now (the claimant's description), or None."""
        with self._claim_lock:
            return None if self._holder is None else self._holder.holder

    def _on_commander_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        gone: str | None = None
        with self._claim_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._commanders.add(key)
                if self._holder is not None and self._holder.token == key:
                    self._holder.seen = True
            else:
                self._commanders.discard(key)
                if self._holder is not None and self._holder.token == key:
                    gone = self._holder.holder
                    self._holder = None  # the commander ended (or died): the role is free
        if gone is not None and self._moving.is_set():
            # its motion must not go on unwatched: stop it (the guard records why)
            if self.guard is not None:
                self.guard.commander_gone(gone)
            else:
                self._abort_motion()

    def _on_claim(self, req: m.ClaimRequest) -> m.CommandReply:
        """Grant the commanding role unless another live process holds it. The claim lasts as long as the
        claimant's liveliness token ``req.token`` (under ``rig/<rig>/commander/``) exists."""
        if not req.token.startswith(self.keys.all_commanders[:-1]):
            return bus.reply(
                req.request_id, "REFUSED", f"a claim needs a token under {self.keys.all_commanders}"
            )
        now = time.monotonic()
        with self._claim_lock:
            h = self._holder
            if h is not None and h.token != req.token:
                alive = h.token in self._commanders
                pending = not h.seen and now - h.since < self.CLAIM_GRACE_S
                if alive or pending:
                    return bus.reply(
                        req.request_id,
                        "REFUSED",
                        f"rig {self.keys.rig!r} is already commanded by {h.holder}: one commander at a time; "
                        "wait for it to finish or stop it",
                    )
            self._holder = _Claim(req.token, req.holder, now, seen=req.token in self._commanders)
        return bus.reply(req.request_id, "OK", f"{req.holder} commands rig {self.keys.rig!r}")

    def close(self) -> None:
        sub, self._commander_sub = self._commander_sub, None
        super().close()
        if sub is not None:
            sub.undeclare()

    def check_move(self, current: np.ndarray, target: np.ndarray, req: m.MoveRequest) -> str | None:
        """Why a move must be refused, or None."""
        s = self.safety
        p = target[:3, 3]
        if not np.all(np.isfinite(target)):
            return "target pose is not finite"
        R = target[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
            return "target orientation is not a rotation (normalize the quaternion)"
        if not s.workspace.contains(p):
            lo, hi = s.workspace.min, s.workspace.max
            axes = [
                f"{a}={v:.3f} not in [{l_:.3f}, {h:.3f}]"
                for a, v, l_, h in zip("xyz", p, lo, hi, strict=True)
                if not l_ <= v <= h
            ]
            return f"target outside the workspace box: {', '.join(axes)} m"
        step = float(np.linalg.norm(p - current[:3, 3]))
        if step > s.max_step_m:
            return (
                f"the move travels {step:.3f} m, more than one move may ({s.max_step_m:g} m, "
                "safety.max_step_m): split it into shorter moves"
            )
        if self.start_orientation is not None:
            tilt = tilt_angle(self.start_orientation, R)
            if tilt > s.max_tilt_rad:
                return (
                    f"the target tilts the tool axis {tilt:.3f} rad ({np.degrees(tilt):.0f} deg) from its "
                    f"start orientation, more than {s.max_tilt_rad:g} rad (safety.max_tilt_rad)"
                )
        if req.max_speed <= 0 or req.max_speed > s.max_speed_m_s:
            return (
                f"max_speed {req.max_speed:g} m/s is outside (0, {s.max_speed_m_s:g}] (safety.max_speed_m_s)"
            )
        if req.max_angular_speed <= 0 or req.max_angular_speed > s.max_angular_speed_rad_s:
            return (
                f"max_angular_speed {req.max_angular_speed:g} rad/s is outside "
                f"(0, {s.max_angular_speed_rad_s:g}] (safety.max_angular_speed_rad_s)"
            )
        if req.timeout_s <= 0:
            return "timeout_s must be positive"
        return None

    def _on_move(self, req: m.MoveRequest) -> m.CommandReply:
        now = self.arm.read_state()
        target = resolve_target(now.T_base_wrist, req)
        why = self.check_move(now.T_base_wrist, target, req)
        if why is not None:
            return bus.reply(req.request_id, "REFUSED", why, pose=m.Pose.from_matrix(now.T_base_wrist))
        if now.error:
            return bus.reply(
                req.request_id,
                "REFUSED",
                f"arm is in error ({now.error}); send recover first",
                pose=m.Pose.from_matrix(now.T_base_wrist),
            )
        if self.guard is not None and (why := self.guard.why_not_move()) is not None:
            return bus.reply(req.request_id, "REFUSED", why, pose=m.Pose.from_matrix(now.T_base_wrist))
        if not self._motion_lock.acquire(blocking=False):
            return bus.reply(req.request_id, "REFUSED", "another motion is running; stop it first")
        try:
            self._abort.clear()
            if self.guard is not None:
                self.guard.begin()
            self._moving.set()
            try:
                result = self.arm.move_to(
                    target, req.max_speed, req.max_angular_speed, self._abort, req.timeout_s
                )
            finally:
                self._moving.clear()
            trip = self.guard.end() if self.guard is not None else None
            if trip is not None:
                return self._after_trip(req, trip)
        finally:
            self._guard_busy.clear()
            self._motion_lock.release()
        pose = m.Pose.from_matrix(result.reading.T_base_wrist)
        code = {"reached": "OK", "stopped": "ERROR", "timeout": "TIMEOUT"}.get(result.outcome, "ERROR")
        message = result.message or result.outcome
        return bus.reply(
            req.request_id, code, message, pose=pose, stamp=m.Time.from_ns(result.reading.time_ns)
        )

    def _after_trip(self, req: m.MoveRequest, trip: GuardTrip) -> m.CommandReply:
        """The guard stopped the motion: for a limit violation retract upward by ``safety.retract_m`` here
        (recovering first where ``auto_recover`` allows), then answer with what happened."""
        assert self.guard is not None
        note = ""
        if trip.retracts:
            note = "; " + self._retract()
        reading = self.arm.read_state()
        self.last_guard_message = f"{GUARD_PREFIX}: {trip.reason}{note}"
        return bus.reply(
            req.request_id,
            "ERROR",
            self.last_guard_message,
            pose=m.Pose.from_matrix(reading.T_base_wrist),
            stamp=m.Time.from_ns(reading.time_ns),
        )

    def _retract(self) -> str:
        """Move straight up by ``safety.retract_m`` (kept inside the workspace), slowly; says how it went."""
        assert self.guard is not None
        s = self.safety
        reading = self.arm.read_state()
        if reading.error:
            if not self.auto_recover:
                return (
                    f"not retracted: the arm is in error ({reading.error}) and safety.auto_recover is off; "
                    "recover it by hand after checking the rig"
                )
            self.arm.recover()
            reading = self.arm.read_state()
            if reading.error:
                return f"not retracted: recovery failed ({reading.error})"
        target = reading.T_base_wrist.copy()
        target[2, 3] = min(target[2, 3] + s.retract_m, s.workspace.max[2])
        rise = float(target[2, 3] - reading.T_base_wrist[2, 3])
        speed = min(0.05, s.max_speed_m_s)
        self._abort.clear()
        self.guard.begin_retract()
        self._moving.set()
        try:
            res = self.arm.move_to(target, speed, s.max_angular_speed_rad_s, self._abort, rise / speed + 10.0)
        finally:
            self._moving.clear()
            again = self.guard.end()
        if again is not None:
            return f"the retract was stopped too: {again.reason}"
        if res.outcome != "reached":
            return f"the retract did not finish ({res.outcome}: {res.message})"
        return f"retracted {rise:.3f} m up"

    def _on_stop(self, req: m.StopRequest) -> m.CommandReply:
        if self._guard_busy.is_set():
            # the guard already stopped this motion and is making the arm safe: let its retract finish (a
            # stop now would abort it), then say what it did, so the caller does not retract a second time
            if self._motion_lock.acquire(timeout=60.0):
                self._motion_lock.release()
            reading = self.arm.read_state()
            return bus.reply(
                req.request_id, "OK", self.last_guard_message, pose=m.Pose.from_matrix(reading.T_base_wrist)
            )
        self._abort.set()
        self.arm.stop()
        reading = self.arm.read_state()
        return bus.reply(
            req.request_id,
            "OK",
            f"stopped ({req.reason})" if req.reason else "stopped",
            pose=m.Pose.from_matrix(reading.T_base_wrist),
        )

    def _on_recover(self, req: m.StopRequest) -> m.CommandReply:
        self.arm.recover()
        reading = self.arm.read_state()
        if reading.error:
            return bus.reply(req.request_id, "ERROR", f"still in error: {reading.error}")
        return bus.reply(req.request_id, "OK", "recovered", pose=m.Pose.from_matrix(reading.T_base_wrist))

    def device_timed(self, reading: ArmReading) -> ArmReading:
        """``reading`` with ``time_ns`` the arm's own clock (``robot_time_ms``) mapped to the host clock by
        :attr:`clock` (no jumps; it tracks a drifting arm clock), kept after the stamp before. A reading
        without robot time (a backend without one, or a lost connection) keeps its host read time, but never
        runs before the stamp before. Call it from one thread, in reading order (the state loop)."""
        if reading.robot_time_ms is not None:
            stamp = self.clock.stamp(reading.robot_time_ms, reading.time_ns)
        else:
            stamp = reading.time_ns
        stamp = max(stamp, self._last_stamp_ns + 1)
        self._last_stamp_ns = stamp
        return dataclasses.replace(reading, time_ns=stamp)

    def _run(self) -> None:
        pub = self.publishers["state"]
        next_t = time.monotonic()
        while not self.stopping.is_set():
            reading = self.device_timed(self.arm.read_state())
            if self.guard is not None:
                self.guard.on_state(reading.T_base_wrist, reading.time_ns)
            pub.publish(state_message(reading, self.device), reading.time_ns or None)
            next_t += self.period
            delay = next_t - time.monotonic()
            if delay > 0:
                self.stopping.wait(delay)
            elif delay < -0.1:  # far behind (machine busy): resynchronize instead of bursting
                next_t = time.monotonic()


@dataclass
class _Claim:
    token: str
    holder: str
    since: float
    seen: bool


def tilt_angle(R_start: np.ndarray, R: np.ndarray) -> float:
    """The angle (rad) between the tool axis (the wrist's z axis) of two orientations: rotations about the
    axis itself are no tilt."""
    c = float(np.clip(np.asarray(R_start)[:, 2] @ np.asarray(R)[:, 2], -1.0, 1.0))
    return float(np.arccos(c))


def state_message(r: ArmReading, frame: str = "base") -> m.ArmState:
    mode = m.ArmState.ERROR if r.error else (m.ArmState.MOVING if r.moving else m.ArmState.IDLE)
    return m.ArmState(
        m.Header.now("base", r.time_ns or None),
        m.Pose.from_matrix(r.T_base_wrist),
        np.asarray(r.q, dtype=float),
        np.asarray(r.dq, dtype=float),
        m.Wrench.from_array(r.external_wrench),
        mode,
        r.error,
    )


def reading_from_message(msg: m.ArmState) -> ArmReading:
    return ArmReading(
        msg.pose.to_matrix(),
        np.array(msg.q),
        np.array(msg.dq),
        msg.external_wrench.to_array(),
        msg.mode == m.ArmState.MOVING,
        msg.error,
        msg.header.stamp.to_ns(),
    )


__all__ = ["ArmNode", "ArmReading", "reading_from_message", "resolve_target", "state_message", "tilt_angle"]
