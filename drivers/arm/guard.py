"""Limits enforced where the arm is: the guard that runs in the device host process that owns the arm.

The collect-side :class:`rig.client.SafetyMonitor` watches the bus; when the network stalls or the
collect process is frozen it sees nothing, and the arm would finish its move unwatched. The guard sees the
same things with no network in the loop: the F/T node of the same host hands it every batch of samples
before publishing them (:meth:`ArmGuard.on_wrench_batch`), and the arm node hands it every state it reads
(:meth:`ArmGuard.on_state`, at the state rate, 1 kHz). During a motion it trips on

* a force or torque norm over ``safety.max_force_n`` / ``safety.max_torque_nm``,
* the wrist leaving the workspace box (5 mm margin, as the monitor),
* the wrist moving faster than 1.5 x ``safety.max_speed_m_s`` + 2 cm/s over 50 ms (a backstop against a
  backend that does not honour the speed it was given: the node already refuses commands over the limit;
  not for the sim arm, whose solver steps the wrist in jumps: ``ArmBackend.measured_speed_is_physical``),
* the host's own F/T stream being older than ``safety.ft_max_age_s`` (the sensor or its node stalled:
  the force limit cannot be enforced),
* the commanding process's liveliness token disappearing (it died, or its link is gone).

A trip stops the motion at once from the thread that saw it (the arm node's abort event and the backend's
``stop``); the arm node then retracts upward by ``safety.retract_m`` for a limit violation (force, torque,
workspace, speed) before it answers the move, and the reply's message starts with :data:`GUARD_PREFIX`, so
the protocol raises :class:`rig.errors.SafetyError`. Each trip keeps when the violating sample was taken
and when the guard acted (``latency_s``), for ``bench`` and tests.

The guard needs the F/T sensor on the arm's host. Where a config puts it elsewhere, ``rig up`` says so
and the arm node refuses every move (``ft_local`` False): a force limit enforced only across the network
is not enforced.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from rig.config import SafetyConfig
from rig.messages import GUARD_PREFIX

#: Trips that are limit violations: the arm node retracts after them (the others only stop).
RETRACT_KINDS = frozenset({"force", "torque", "workspace", "speed"})

#: The speed check's window (s), factor and allowance over ``safety.max_speed_m_s``.
SPEED_WINDOW_S = 0.05
SPEED_FACTOR = 1.5
SPEED_ALLOWANCE_M_S = 0.02


@dataclass(frozen=True)
class GuardTrip:
    """One trip: what (``kind``), why (``reason``), when the violating sample was taken (``sample_ns``: an
    F/T sample's device time mapped to the host clock) and reached this host (``received_ns``), and when the
    guard called stop (``acted_ns``); all on the ``time.time_ns()`` clock."""

    kind: str
    reason: str
    sample_ns: int
    received_ns: int
    acted_ns: int

    @property
    def latency_s(self) -> float:
        """From the violating sample's arrival on this host to the stop call (s): the guard's own delay."""
        return (self.acted_ns - self.received_ns) / 1e9

    @property
    def since_sample_s(self) -> float:
        """From the instant the violating sample was taken to the stop call (s): adds the sensor's and the
        network's delay (and, on the sim rig, the simulated box's own lateness on a busy machine)."""
        return (self.acted_ns - self.sample_ns) / 1e9

    @property
    def retracts(self) -> bool:
        return self.kind in RETRACT_KINDS


class ArmGuard:
    """The arm host's own limits (see the module docstring). ``stop`` is called on a trip (the arm node
    sets it to abort its motion); ``ft_local``: whether this host's F/T node feeds the guard."""

    def __init__(
        self,
        safety: SafetyConfig,
        *,
        ft_local: bool,
        stop: Callable[[], None] | None = None,
        check_speed: bool = True,
    ) -> None:
        self.safety = safety
        self.ft_local = ft_local
        #: Whether the measured wrist speed is checked (off for an arm whose measured speed is not physical,
        #: the sim arm: ``ArmBackend.measured_speed_is_physical``).
        self.check_speed = check_speed
        self.stop = stop
        self.max_age_ns = int(safety.ft_max_age_s * 1e9)
        self._lock = threading.Lock()
        self._active = False
        self._retracting = False
        self._trip: GuardTrip | None = None
        self._last_ft_mono = 0  # time.monotonic_ns() of the last F/T batch from this host's node
        self._poses: deque[tuple[int, np.ndarray]] = deque()
        #: Every trip so far (newest last).
        self.trips: list[GuardTrip] = []
        self.max_force_seen = 0.0

    # --- the motion's life ------------------------------------------------------------------------------
    def why_not_move(self) -> str | None:
        """Why a motion must not start now (None: it may)."""
        if not self.ft_local:
            return (
                "the F/T sensor is not on the arm's host, so the force limit cannot be enforced where the "
                "arm is: put the ft device on the arm's host (devices.<ft>.host) and run `rig up` there"
            )
        age = self.ft_age_s()
        if age is None:
            return "no F/T sample has reached the arm's host yet: is the ft device streaming? (`rig devices`)"
        if age * 1e9 > self.max_age_ns:
            return (
                f"the F/T stream on the arm's host is {age:.3f} s old (safety.ft_max_age_s "
                f"{self.safety.ft_max_age_s:g} s): the sensor or its node stalled"
            )
        return None

    def begin(self) -> None:
        with self._lock:
            self._active, self._retracting, self._trip = True, False, None
            self._poses.clear()

    def begin_retract(self) -> None:
        """The retract after a trip: moving away from the contact, so force, torque and the F/T watchdog do
        not stop it (workspace and speed still do)."""
        with self._lock:
            self._active, self._retracting, self._trip = True, True, None
            self._poses.clear()

    def end(self) -> GuardTrip | None:
        """The motion ended: stop guarding; returns its trip, if any."""
        with self._lock:
            self._active = False
            trip, self._trip = self._trip, None
            return trip

    def ft_age_s(self) -> float | None:
        last = self._last_ft_mono
        return None if last == 0 else (time.monotonic_ns() - last) / 1e9

    # --- what the host's nodes hand it ---------------------------------------------------------------------
    def on_wrench_batch(
        self, stamps_ns: np.ndarray, wrenches: np.ndarray, received_ns: np.ndarray | None = None
    ) -> None:
        """Every batch the host's F/T node read (before it publishes it): ``stamps_ns`` (N,) host-clock
        device times, ``wrenches`` (N, 6), ``received_ns`` (N,) when each reached this host (default: now)."""
        if len(wrenches) == 0:
            return  # an empty read (the sensor is silent) is no sign of life
        self._last_ft_mono = time.monotonic_ns()
        if not self._active or self._retracting:
            return
        w = np.asarray(wrenches, dtype=np.float64)
        f = np.linalg.norm(w[:, :3], axis=1)
        t = np.linalg.norm(w[:, 3:], axis=1)
        self.max_force_seen = max(self.max_force_seen, float(f.max()))
        s = self.safety
        over_f = np.flatnonzero(f > s.max_force_n)
        over_t = np.flatnonzero(t > s.max_torque_nm)
        if over_f.size and (not over_t.size or over_f[0] <= over_t[0]):
            i = int(over_f[0])
            self._fire(
                "force",
                f"force {f[i]:.1f} N over the limit {s.max_force_n:g} N (safety.max_force_n)",
                int(stamps_ns[i]),
                None if received_ns is None else int(received_ns[i]),
            )
        elif over_t.size:
            i = int(over_t[0])
            self._fire(
                "torque",
                f"torque {t[i]:.2f} N*m over the limit {s.max_torque_nm:g} N*m (safety.max_torque_nm)",
                int(stamps_ns[i]),
                None if received_ns is None else int(received_ns[i]),
            )

    def on_state(self, T_base_wrist: np.ndarray, time_ns: int) -> None:
        """Every state the arm node read (its state loop)."""
        if not self._active:
            return
        s = self.safety
        p = np.asarray(T_base_wrist, dtype=np.float64)[:3, 3]
        now = time_ns or time.time_ns()
        if not s.workspace.contains(p, margin=0.005):
            self._fire("workspace", f"wrist at {np.round(p, 3).tolist()} left the workspace box", now)
            return
        if self.check_speed and self._too_fast(p, now):
            return
        self._stale_check(now)

    def _too_fast(self, p: np.ndarray, now: int) -> bool:
        """Trip (and say True) if the wrist moved faster than the limit over the last 50 ms."""
        self._poses.append((now, p.copy()))
        while len(self._poses) > 2 and now - self._poses[1][0] >= SPEED_WINDOW_S * 1e9:
            self._poses.popleft()
        t0, p0 = self._poses[0]
        if now - t0 < SPEED_WINDOW_S * 1e9:
            return False
        v = float(np.linalg.norm(p - p0)) / ((now - t0) / 1e9)
        limit = SPEED_FACTOR * self.safety.max_speed_m_s + SPEED_ALLOWANCE_M_S
        if v <= limit:
            return False
        self._fire(
            "speed",
            f"the wrist moved at {v:.3f} m/s, more than {limit:.3f} m/s "
            f"({SPEED_FACTOR:g} x safety.max_speed_m_s + {SPEED_ALLOWANCE_M_S:g})",
            now,
        )
        return True

    def _stale_check(self, now: int) -> None:
        if self.ft_local and not self._retracting:
            age = self.ft_age_s()
            if age is not None and age * 1e9 > self.max_age_ns:
                self._fire(
                    "ft_stale",
                    f"the F/T stream on the arm's host is {age:.3f} s old during the motion "
                    f"(safety.ft_max_age_s {self.safety.ft_max_age_s:g} s)",
                    now,
                )

    def commander_gone(self, holder: str) -> None:
        """The commanding process's liveliness token ended: stop the motion it asked for."""
        if self._active:
            self._fire(
                "commander",
                f"the commanding process ({holder}) left the bus during the motion",
                time.time_ns(),
            )

    def _fire(self, kind: str, reason: str, sample_ns: int, received_ns: int | None = None) -> None:
        with self._lock:
            if not self._active or self._trip is not None:
                return
            now = time.time_ns()
            trip = GuardTrip(kind, reason, sample_ns, sample_ns if received_ns is None else received_ns, now)
            self._trip = trip
            self.trips.append(trip)
        if self.stop is not None:
            self.stop()


__all__ = ["GUARD_PREFIX", "RETRACT_KINDS", "ArmGuard", "GuardTrip"]
