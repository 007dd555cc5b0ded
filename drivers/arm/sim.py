"""The simulated arm: a Cartesian impedance-controlled arm that follows commanded motions in real time.

Motions interpolate the *commanded* pose (position linearly, orientation along the shortest rotation), timed
so that neither ``max_speed`` nor ``max_angular_speed`` is exceeded. Like the Panda under Cartesian
impedance, the wrist does not reach a commanded pose that pushes the tool into the table: it settles where
the translational spring ``stiffness * (z - z_commanded)`` balances the vertical contact force (solved by
bracketing and bisection on the quasi-static world, every motion step). So pressing a stiff tool 1 cm too
deep gives ``stiffness * 1 cm`` (20 N at 2000 N/m), not hundreds of newtons. Rotational compliance and
tangential compliance are not modelled (the arm is stiff there). If even that would drive the handle into
the surface the arm stops with an error, as a Franka reflex would, and needs ``recover``. The sim arm has no
joint model: ``q`` and ``dq`` are zeros; the external wrench estimate is the world's true contact wrench.
"""

from __future__ import annotations

import math
import random
import threading
import time

import numpy as np

from drivers.arm.base import ArmBackend, ArmReading, MotionResult
from drivers.sim.host import SimWorldHost
from drivers.sim.spatula import SimContactError
from rig.messages import matrix_to_rotvec, rotvec_to_matrix


def interpolate(T0: np.ndarray, T1: np.ndarray, s: float) -> np.ndarray:
    """Pose a fraction ``s`` of the way from ``T0`` to ``T1``."""
    out = np.eye(4)
    out[:3, 3] = (1 - s) * T0[:3, 3] + s * T1[:3, 3]
    rv = matrix_to_rotvec(T1[:3, :3] @ T0[:3, :3].T)
    out[:3, :3] = rotvec_to_matrix(rv * s) @ T0[:3, :3]
    return out


class SimArmBackend(ArmBackend):
    backend_name = "sim"
    #: The motion follows the wall clock, stepped by a quasi-static solver that takes up to hundreds of ms
    #: per step in contact: the wrist jumps between steps, so its measured speed is no sign of a fault.
    measured_speed_is_physical = False

    def __init__(
        self,
        world: SimWorldHost,
        step_s: float = 0.002,
        stiffness: float = 2000.0,
        *,
        clock_error_ppm: float = 0.0,
        state_jitter_s: float = 0.0,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if not (math.isfinite(clock_error_ppm) and abs(clock_error_ppm) <= 10_000):
            raise ValueError(f"clock_error_ppm must be within +-10000, got {clock_error_ppm}")
        if not (math.isfinite(state_jitter_s) and 0.0 <= state_jitter_s <= 1.0):
            raise ValueError(f"state_jitter_s must be within 0..1 s, got {state_jitter_s}")
        #: How far the arm's own clock (``robot_time_ms``, as libfranka's ``RobotState.time``) runs from the
        #: host's (parts per million; positive: fast), to test the device-clock mapping.
        self.clock_error_ppm = float(clock_error_ppm)
        #: Each reading reaches the host a random 0..``state_jitter_s`` s after the arm stamped it (its
        #: ``robot_time_ms`` is that much older than ``time_ns``), as a real arm's state over a busy link.
        self.state_jitter_s = float(state_jitter_s)
        self._rng = random.Random(seed)
        #: A test fault: the arm moves this many times faster than it was told (a backend that does not
        #: honour the speed it was given, what the arm host's guard checks the measured speed against); 1 =
        #: as told.
        self.speed_fault = 1.0
        self._clock_lock = threading.Lock()
        self._last_robot_ms = 0
        self._clock_origin_ns = time.monotonic_ns()
        self.world = world
        self.step_s = step_s
        self.stiffness = stiffness
        self._commanded: np.ndarray | None = None
        self._lock = threading.Lock()
        self._moving = False
        self._error = ""
        self._stop = threading.Event()

    def _connect(self) -> None:
        return None

    def _close(self) -> None:
        self._stop.set()

    def robot_time_ms(self, age_s: float = 0.0) -> int:
        """The sim arm's own clock ``age_s`` ago, ms since it was made (libfranka's ``RobotState.time``),
        running ``clock_error_ppm`` fast."""
        elapsed = time.monotonic_ns() - self._clock_origin_ns - int(age_s * 1e9)
        return max(0, int(elapsed * (1.0 + self.clock_error_ppm * 1e-6)) // 1_000_000)

    def read_state(self) -> ArmReading:
        self.require_connected()
        robot_ms = self._delivered_robot_time_ms()  # the arm stamps its state before the host reads it
        return ArmReading(
            self.world.pose,
            external_wrench=self.world.external_wrench_base(),
            moving=self._moving,
            error=self._error,
            time_ns=time.time_ns(),
            robot_time_ms=robot_ms,
        )

    def _delivered_robot_time_ms(self) -> int:
        """The robot time of the state this reading delivers: up to ``state_jitter_s`` old, never older
        than the one delivered before (states arrive in order)."""
        age = self._rng.uniform(0.0, self.state_jitter_s) if self.state_jitter_s else 0.0
        with self._clock_lock:
            self._last_robot_ms = max(self._last_robot_ms, self.robot_time_ms(age))
            return self._last_robot_ms

    def move_to(self, T_target, max_speed, max_angular_speed, abort, timeout_s) -> MotionResult:
        self.require_connected()
        with self._lock:
            self._stop.clear()
            T0 = self._commanded if self._commanded is not None else self.world.pose
            dist = float(np.linalg.norm(T_target[:3, 3] - T0[:3, 3]))
            angle = float(np.linalg.norm(matrix_to_rotvec(T_target[:3, :3] @ T0[:3, :3].T)))
            if not (math.isfinite(self.speed_fault) and self.speed_fault > 0):
                raise ValueError(f"speed_fault must be a finite factor > 0, got {self.speed_fault!r}")
            duration = max(dist / max_speed, angle / max_angular_speed, self.step_s) / self.speed_fault
            if duration > timeout_s:
                return MotionResult(
                    "timeout",
                    self.read_state(),
                    f"the motion needs {duration:.2f} s at the given speeds, timeout is {timeout_s:g} s",
                )
            self._moving = True
            start = time.monotonic()
            try:
                while True:
                    s = min(1.0, (time.monotonic() - start) / duration)
                    try:
                        self._commanded = interpolate(T0, T_target, s)
                        self.world.set_pose(self.settle(self._commanded))
                    except SimContactError as err:
                        self._error = f"reflex: {err}"
                        return MotionResult("error", self.read_state(), self._error)
                    if s >= 1.0:
                        return MotionResult("reached", self.read_state())
                    if abort.wait(self.step_s) or self._stop.is_set():
                        return MotionResult("stopped", self.read_state(), "stopped by request")
            finally:
                self._moving = False

    def settle(self, T_cmd: np.ndarray, tol: float = 2e-6) -> np.ndarray:
        """The wrist pose where the impedance spring balances the vertical contact force, for ``T_cmd``."""
        k, zc = self.stiffness, float(T_cmd[2, 3])

        def g(z: float) -> float:
            T = T_cmd.copy()
            T[2, 3] = z
            fz = self.world.trial_force_z(T)
            return float("-inf") if fz is None else k * (z - zc) - fz

        lo, g_lo = zc, g(zc)
        if g_lo >= 0.0:
            return T_cmd  # no contact pushing up: the arm is where it is told
        step = 0.001 if g_lo == float("-inf") else -g_lo / k
        hi = zc + step
        g_hi = g(hi)
        while g_hi < 0.0:  # the handle would be in the table, or the bound was too tight: widen
            lo, g_lo, step = hi, g_hi, step * 2
            hi = zc + step
            g_hi = g(hi)
            if step > 0.2:
                raise SimContactError("the impedance cannot balance the contact within 20 cm")
        for _ in range(40):
            if hi - lo < tol:
                break
            if np.isfinite(g_lo):  # regula falsi, kept inside the bracket
                mid = hi - g_hi * (hi - lo) / (g_hi - g_lo)
                mid = min(max(mid, lo + 0.1 * (hi - lo)), hi - 0.1 * (hi - lo))
            else:
                mid = 0.5 * (lo + hi)
            g_mid = g(mid)
            if g_mid < 0.0:
                lo, g_lo = mid, g_mid
            else:
                hi, g_hi = mid, g_mid
        T = T_cmd.copy()
        T[2, 3] = hi
        return T

    def stop(self) -> None:
        self._stop.set()

    def recover(self) -> None:
        self.require_connected()
        self._error = ""
        self._commanded = None  # the failed command is forgotten: the next motion starts where the arm is
