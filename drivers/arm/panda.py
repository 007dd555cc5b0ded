"""The Franka Panda (FER) through ``panda_py`` (panda-python 1.1.1, which bundles libfranka 0.9.2).

The Panda speaks research-interface protocol 5, which only libfranka < 0.10 talks, and panda-python is the
one maintained Python binding of such a libfranka. The backend uses:

* ``Panda(ip)``, then at connect ``set_default_behavior()`` followed by the rig's collision thresholds via
  ``get_robot().set_collision_behavior(lower_torque[7], upper_torque[7], lower_force[6], upper_force[6])``:
  the configured force threshold for x/y/z, the torque threshold for the joints and the three Cartesian
  torques, contact (lower) thresholds at half of them.
* ``get_state()`` for the reading: ``O_T_EE`` (16 values, **column-major** as libfranka/Eigen store it:
  element ``[row, col]`` is ``O_T_EE[4 * col + row]``), ``q``, ``dq``, ``O_F_ext_hat_K`` (external wrench
  estimate on the stiffness frame, base frame), ``robot_mode`` and the error flags. While a controller runs,
  panda-py refreshes that copy from its 1 kHz loop, so the state is available at up to 1 kHz.
* Motions under impedance: ``controllers.CartesianImpedance`` (stiffness from the config, critically
  damped) started with ``start_controller``; this backend time-parametrizes the straight-line path itself
  (position linear, orientation along the shortest rotation, a minimum-jerk time law whose peak speeds equal
  ``max_speed`` and ``max_angular_speed``) and streams it with ``set_control`` at ``control_rate_hz``,
  checking the abort event, its stop flag, the deadline and ``raise_error()`` (the control loop's libfranka
  exception) on every tick. If the Python loop is held up, the path time advances by at most three periods
  per tick, so the reference slows down rather than jumps (a jump would exceed the speed limits).
  panda-py's own ``move_to_pose`` is not used: it blocks, cannot be aborted and takes a speed *factor*,
  not a speed.
* A libfranka error mid-motion (a reflex, a user stop) ends the motion with outcome ``error`` and the SDK's
  message; the arm then reports the error in every reading and refuses motions until :meth:`recover`
  (``Panda.recover()``, libfranka ``automaticErrorRecovery``). A robot that stops answering (libfranka's
  network errors) is reported the same way: readings keep the last pose and the error, the backend tries to
  connect anew every ``RETRY_S`` while no motion runs (the error stays until ``recover()``), and if the
  robot stays silent for ``gone_after_s`` readings raise, so the node dies and its liveliness token
  disappears.

Under impedance control the arm settles where the spring balances the contact: a target pressed into a
surface is *reached* when the arm comes to rest; the reply says how far from the target and under which
contact force.
"""

from __future__ import annotations

import contextlib
import importlib
import math
import threading
import time
from types import ModuleType, SimpleNamespace
from typing import Any

import numpy as np

from drivers.arm.base import ArmReading, MotionResult
from drivers.arm.franka import FrankaBackend, errors_text, flat_message
from rig.errors import DeviceError, MissingExtraError
from rig.messages import matrix_to_rotvec, rotvec_to_matrix


# --- pose helpers (shared with the FR3 backend) -----------------------------------------------------------
def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(distance in metres, rotation angle in radians) between two poses."""
    return (
        float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3])),
        float(np.linalg.norm(matrix_to_rotvec(T_a[:3, :3] @ T_b[:3, :3].T))),
    )


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix."""
    t = float(np.trace(R))
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    out = np.array(q, dtype=float)
    return out / np.linalg.norm(out)


def column_major_pose(values: Any) -> np.ndarray:
    """libfranka's 16-value column-major ``O_T_EE`` as a 4x4 matrix (checked to be homogeneous)."""
    arr = np.asarray(values, dtype=float)
    if arr.shape != (16,):
        raise DeviceError(f"O_T_EE must have 16 values, got shape {arr.shape}")
    T = arr.reshape(4, 4).T
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise DeviceError(f"O_T_EE is not a homogeneous transform (last row {T[3].tolist()})")
    return T


class StraightLinePath:
    """The straight-line path from ``T0`` to ``T1`` under a minimum-jerk time law.

    ``s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5`` has its peak rate 15/8 / duration at mid-path, so a duration of
    ``15/8 * max(distance / max_speed, angle / max_angular_speed)`` keeps both peak speeds at the limits, with
    zero velocity and acceleration at both ends.
    """

    PEAK = 15.0 / 8.0

    def __init__(self, T0: np.ndarray, T1: np.ndarray, max_speed: float, max_angular_speed: float) -> None:
        self.T0, self.T1 = np.asarray(T0, dtype=float), np.asarray(T1, dtype=float)
        self.distance = float(np.linalg.norm(self.T1[:3, 3] - self.T0[:3, 3]))
        self.rv = matrix_to_rotvec(self.T1[:3, :3] @ self.T0[:3, :3].T)
        self.angle = float(np.linalg.norm(self.rv))
        self.duration = self.PEAK * max(self.distance / max_speed, self.angle / max_angular_speed)

    def s(self, t: float) -> float:
        if self.duration <= 0.0 or t >= self.duration:
            return 1.0
        tau = max(0.0, t / self.duration)
        return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)

    def at(self, t: float) -> np.ndarray:
        s = self.s(t)
        out = np.eye(4)
        out[:3, 3] = (1 - s) * self.T0[:3, 3] + s * self.T1[:3, 3]
        out[:3, :3] = rotvec_to_matrix(self.rv * s) @ self.T0[:3, :3]
        return out


def import_sdk(module: str, backend: str, extra: str) -> ModuleType:
    """Import a device SDK, or raise :class:`MissingExtraError` naming the extra that installs it."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise MissingExtraError(backend, module, extra) from err


class PandaBackend(FrankaBackend):
    """A Franka Panda through panda-py. ``panda_module`` replaces ``panda_py`` (tests inject the fake of
    :mod:`drivers.arm.fake_panda`).

    Args:
        ip: the robot's FCI address (the control box's shop-floor IP).
        collision_force_n / collision_torque_nm: reflex (upper) thresholds for the Cartesian force and for
            joint and Cartesian torques; contact (lower) thresholds are half of them.
        impedance_translational / impedance_rotational: stiffness of the motion's impedance [N/m, Nm/rad].
        control_rate_hz: how often the path is streamed to the impedance controller.
        gone_after_s: how long the robot may stay silent before readings raise (the device is gone).
        tolerance_m / tolerance_rad: a motion counts as arrived once this close to the target.
        settle_speed: joint speed [rad/s] under which the arm counts as at rest.
    """

    backend_name = "panda"
    robot_name = "Panda"
    MODES = ("kReflex", "kUserStopped", "kGuiding", "kOther")
    NOT_READY = "brakes closed or FCI not active?"

    def __init__(
        self,
        ip: str,
        collision_force_n: float = 20.0,
        collision_torque_nm: float = 20.0,
        impedance_translational: float = 2000.0,
        impedance_rotational: float = 200.0,
        *,
        panda_module: Any = None,
        control_rate_hz: float = 500.0,
        tolerance_m: float = 0.001,
        tolerance_rad: float = 0.01,
        settle_speed: float = 0.005,
        gone_after_s: float = 3.0,
    ) -> None:
        super().__init__(ip, panda_module, gone_after_s)
        for name, value in (
            ("collision_force_n", collision_force_n),
            ("collision_torque_nm", collision_torque_nm),
            ("impedance_translational", impedance_translational),
            ("impedance_rotational", impedance_rotational),
            ("control_rate_hz", control_rate_hz),
        ):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise DeviceError(f"PandaBackend: {name} must be a positive number, got {value!r}")
        self.collision_force_n = float(collision_force_n)
        self.collision_torque_nm = float(collision_torque_nm)
        self.impedance = np.diag([float(impedance_translational)] * 3 + [float(impedance_rotational)] * 3)
        self.control_period = 1.0 / control_rate_hz
        self.tolerance_m = tolerance_m
        self.tolerance_rad = tolerance_rad
        self.settle_speed = settle_speed

    # --- lifecycle ----------------------------------------------------------------------------------------
    def load_sdk(self) -> SimpleNamespace:
        """The panda-py names this backend uses (``panda_py.controllers`` and ``panda_py.libfranka`` are
        submodules that ``import panda_py`` alone does not load)."""
        if self._module_given is not None:
            mod = self._module_given
            controllers, libfranka = mod.controllers, mod.libfranka
        else:
            mod = import_sdk("panda_py", "panda", "panda")
            controllers = import_sdk("panda_py.controllers", "panda", "panda")
            libfranka = import_sdk("panda_py.libfranka", "panda", "panda")
        return SimpleNamespace(
            Panda=mod.Panda, CartesianImpedance=controllers.CartesianImpedance, RobotMode=libfranka.RobotMode
        )

    def _open_robot(self) -> Any:
        """Connect and configure: panda-py's default behaviour, then the rig's collision thresholds."""
        sdk = self._sdk
        try:
            panda = sdk.Panda(self.ip)
        except RuntimeError as err:
            hint = ""
            if "incorrect object size" in str(err) or "version" in str(err).lower():
                hint = (
                    " (the robot speaks another research-interface protocol than libfranka 0.9: an FR3 "
                    "needs backend 'fr3', a Panda on another system version a matching panda-python build)"
                )
            raise DeviceError(
                f"cannot connect to the Panda at {self.ip}: {flat_message(err).rstrip('.')}{hint}; check the "
                "IP, that the brakes are open and that FCI is activated in Desk"
            ) from err
        lower_t = [0.5 * self.collision_torque_nm] * 7
        upper_t = [self.collision_torque_nm] * 7
        lower_f = [0.5 * self.collision_force_n] * 3 + [0.5 * self.collision_torque_nm] * 3
        upper_f = [self.collision_force_n] * 3 + [self.collision_torque_nm] * 3
        try:
            panda.set_default_behavior()
            panda.get_robot().set_collision_behavior(lower_t, upper_t, lower_f, upper_f)
        except RuntimeError as err:
            raise DeviceError(f"the Panda at {self.ip} refused the collision thresholds: {err}") from err
        return panda

    def _close(self) -> None:
        self._stop.set()
        self._idle.wait(5.0)
        with self._lock:
            if self._robot is not None:
                with contextlib.suppress(RuntimeError):  # the connection may be gone; closing must not fail
                    self._robot.stop_controller()
            self._robot = None  # panda-py's destructor stops its control thread and disconnects

    # --- state and motion ---------------------------------------------------------------------------------
    def _state(self, robot: Any) -> tuple[Any, np.ndarray]:
        st = robot.get_state()
        return st, column_major_pose(st.O_T_EE)

    def _plan(
        self,
        start: ArmReading,
        T_target: np.ndarray,
        max_speed: float,
        max_angular_speed: float,
        timeout_s: float,
    ) -> tuple[StraightLinePath, str]:
        path = StraightLinePath(start.T_base_wrist, T_target, max_speed, max_angular_speed)
        if path.duration > timeout_s:
            return (
                path,
                f"the motion needs {path.duration:.2f} s at the given speeds, timeout is {timeout_s:g} s",
            )
        return path, ""

    def _run_motion(
        self, path: StraightLinePath, T_target: np.ndarray, abort: threading.Event, timeout_s: float
    ) -> MotionResult:
        ctrl = self._sdk.CartesianImpedance(
            impedance=self.impedance, damping_ratio=1.0, nullspace_stiffness=0.5, filter_coeff=1.0
        )
        try:
            with self._lock:
                self._drain_loop_error()
                self._robot.start_controller(ctrl)
                q_rest = np.asarray(self._robot.get_state().q, dtype=float)
        except RuntimeError as err:
            self._error = flat_message(err)
            return MotionResult("error", self.read_state(), f"the Panda refused the motion: {self._error}")
        t0 = last = time.monotonic()
        deadline = t0 + timeout_s
        t_path = 0.0  # path time: follows the clock, but never jumps more than 3 periods after a hiccup
        rest_since: float | None = None
        while True:
            now = time.monotonic()
            t_path += min(now - last, 3 * self.control_period)
            last = now
            T_ref = path.at(t_path)
            try:
                with self._lock:
                    self._robot.raise_error()
                    ctrl.set_control(T_ref[:3, 3], matrix_to_quaternion(T_ref[:3, :3]), q_rest)
            except RuntimeError as err:  # the control loop ended with a libfranka error (reflex, user stop)
                self._error = flat_message(err)
                self._finish()
                return MotionResult("error", self.read_state(), self._error)
            reading = self.read_state()
            if abort.is_set() or self._stop.is_set():
                self._hold(ctrl, reading, q_rest)
                return MotionResult("stopped", self.read_state(), "stopped by request")
            if t_path >= path.duration:
                dist, angle = pose_error(reading.T_base_wrist, T_target)
                at_rest = float(np.max(np.abs(reading.dq))) < self.settle_speed
                rest_since = (rest_since or now) if at_rest else None
                if dist <= self.tolerance_m and angle <= self.tolerance_rad and at_rest:
                    self._finish()
                    return MotionResult("reached", self.read_state())
                if rest_since is not None and now - rest_since >= 0.1:  # at rest, held off by contact
                    self._finish()
                    force = float(np.linalg.norm(reading.external_wrench[:3]))
                    return MotionResult(
                        "reached",
                        self.read_state(),
                        f"settled {dist * 1e3:.1f} mm and {math.degrees(angle):.2f} deg from the target "
                        f"under {force:.1f} N of external force (impedance control)",
                    )
            if now >= deadline:
                self._hold(ctrl, reading, q_rest)
                dist, _ = pose_error(reading.T_base_wrist, T_target)
                return MotionResult(
                    "timeout",
                    self.read_state(),
                    f"not arrived after {timeout_s:g} s ({dist * 1e3:.1f} mm from the target); stopped",
                )
            wait = self.control_period - (time.monotonic() - now)
            if wait > 0 and abort.wait(wait):
                continue  # handled at the top of the next tick

    def _hold(self, ctrl: Any, reading: ArmReading, q_rest: np.ndarray) -> None:
        """Stop where the arm is: target the measured pose, then end the controller."""
        T = reading.T_base_wrist
        try:
            with self._lock:
                ctrl.set_control(T[:3, 3], matrix_to_quaternion(T[:3, :3]), q_rest)
        except RuntimeError:
            pass  # the loop already ended; _finish reports nothing more either
        self._finish()

    def _finish(self) -> None:
        with self._lock:
            try:
                self._robot.stop_controller()
            except RuntimeError as err:
                self._error = self._error or f"stopping the controller failed: {err}"

    def _drain_loop_error(self) -> None:
        """Drop a control-loop error panda-py still holds: it was reported with the motion it ended."""
        with contextlib.suppress(RuntimeError):
            self._robot.raise_error()

    def recover(self) -> None:
        self.require_connected()
        self.stop()
        with self._lock:
            try:
                if self._robot is None:
                    raise DeviceError("no connection")
                self._robot.get_state()
            except RuntimeError:  # the connection died (libfranka network error): connect anew
                self._robot = None  # release the dead one first: the robot takes one FCI client
                self._robot = self._open_robot()
            try:
                self._drain_loop_error()
                self._robot.stop_controller()
                self._robot.recover()
            except RuntimeError as err:
                raise DeviceError(f"error recovery failed: {flat_message(err)}") from err
        self._recovered()


__all__ = [
    "PandaBackend",
    "StraightLinePath",
    "column_major_pose",
    "errors_text",
    "flat_message",
    "import_sdk",
    "matrix_to_quaternion",
    "pose_error",
]
