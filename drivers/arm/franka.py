"""What the two Franka backends share: :class:`~drivers.arm.panda.PandaBackend` (panda-py, libfranka 0.9)
and :class:`~drivers.arm.franky_backend.FrankyBackend` (franky, libfranka 0.21).

Both hold one SDK robot object guarded by one lock and replaced on reconnect, report the robot mode's
errors in every reading, survive a lost connection (readings keep the last pose with the error, a new
connection is tried every ``RETRY_S`` while no motion runs, and after ``gone_after_s`` of silence readings
raise so the node dies and drops its liveliness token), run one motion at a time and end error recovery with
a fresh reading that must be clean. What differs (connecting, the state object, planning and running a
motion, the recovery call) is each backend's own.
"""

from __future__ import annotations

import contextlib
import threading
import time
from abc import abstractmethod
from typing import Any

import numpy as np

from drivers.arm.base import ArmBackend, ArmReading, MotionResult
from rig.errors import DeviceError


def errors_text(errors: Any) -> str:
    """libfranka error flags as text (``["cartesian_reflex"]``), or "" when none is set.

    Judged by the printed form: franky's ``Errors`` binding has no truth value (an empty one is truthy).
    """
    text = str(errors).strip()
    return "" if text in ("", "[]") else text


def robot_time_ms(state: Any) -> int | None:
    """libfranka's ``RobotState.time`` (the robot's clock, a ``franka::Duration``) in ms, or None when the
    binding does not expose it (``to_msec`` in panda-py, ``to_sec`` in franky)."""
    t = getattr(state, "time", None)
    if t is None:
        return None
    for name, scale in (("to_msec", 1.0), ("toMSec", 1.0), ("to_sec", 1000.0), ("toSec", 1000.0)):
        fn = getattr(t, name, None)
        if callable(fn):
            return round(float(fn()) * scale)
    return None


def flat_message(err: BaseException) -> str:
    """An SDK exception's message on one line (libfranka appends lines such as the command success rate)."""
    return "; ".join(line.strip() for line in str(err).splitlines() if line.strip()) or type(err).__name__


class FrankaBackend(ArmBackend):
    """The shared part of a Franka arm backend (module doc).

    A subclass names the robot (:attr:`robot_name`, in messages), the SDK's ``RobotMode`` members for
    reflex, user stop, guiding and other (:attr:`MODES`), what mode Other usually means
    (:attr:`NOT_READY`), and provides :meth:`load_sdk`, :meth:`_open_robot`, :meth:`_state`,
    :meth:`_plan` and :meth:`_run_motion`; :meth:`_connection_errors` when its SDK raises more than
    ``RuntimeError``.
    """

    RETRY_S = 0.5
    STOP_TIMEOUT_S = 2.0
    robot_name = "arm"
    MODES: tuple[str, str, str, str] = ("Reflex", "UserStopped", "Guiding", "Other")
    NOT_READY = "FCI not active?"

    def __init__(self, ip: str, module: Any, gone_after_s: float) -> None:
        super().__init__()
        self.ip = ip
        self.gone_after_s = gone_after_s
        self._lost_since: float | None = None
        self._retry_at = 0.0
        self._module_given = module
        self._sdk: Any = None
        self._robot: Any = None
        self._lock = threading.RLock()  # guards self._robot (replaced on reconnect); one SDK call at a time
        self._motion_lock = threading.Lock()
        self._stop = threading.Event()
        self._idle = threading.Event()
        self._idle.set()
        self._moving = False
        self._error = ""
        self._last: ArmReading | None = None

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.ip!r})"

    # --- what a backend provides --------------------------------------------------------------------------
    @abstractmethod
    def load_sdk(self) -> Any:
        """The SDK module (or the names of it the backend uses)."""

    @abstractmethod
    def _open_robot(self) -> Any:
        """A connected, configured SDK robot; :class:`DeviceError` with a hint when that fails."""

    @abstractmethod
    def _state(self, robot: Any) -> tuple[Any, np.ndarray]:
        """The SDK's state of ``robot`` (``q``, ``dq``, ``O_F_ext_hat_K``, ``robot_mode``,
        ``current_errors``, ``last_motion_errors``) and its flange pose as a 4x4 matrix."""

    @abstractmethod
    def _plan(
        self,
        start: ArmReading,
        T_target: np.ndarray,
        max_speed: float,
        max_angular_speed: float,
        timeout_s: float,
    ) -> tuple[Any, str]:
        """What :meth:`_run_motion` needs, and "" or why the motion cannot end within ``timeout_s``."""

    @abstractmethod
    def _run_motion(
        self, plan: Any, T_target: np.ndarray, abort: threading.Event, timeout_s: float
    ) -> MotionResult:
        """Run the planned motion to its end (the bookkeeping is :meth:`move_to`'s)."""

    def _connection_errors(self) -> tuple[type[BaseException], ...]:
        """What the SDK raises when the robot does not answer."""
        return (RuntimeError,)

    # --- lifecycle ----------------------------------------------------------------------------------------
    def _connect(self) -> None:
        self._sdk = self.load_sdk()
        self._robot = self._open_robot()
        try:
            self._last = self._read()
        except self._connection_errors() as err:
            raise DeviceError(
                f"the {self.robot_name} at {self.ip} connected but its state cannot be read: {err}"
            ) from err

    # --- state ----------------------------------------------------------------------------------------------
    def _read(self) -> ArmReading:
        with self._lock:
            if self._robot is None:
                raise DeviceError(
                    f"not connected to the {self.robot_name} at {self.ip} (reconnecting failed); "
                    "recover again"
                )
            st, pose = self._state(self._robot)
        error = self._error or self._mode_error(st)
        reading = ArmReading(
            pose,
            np.asarray(st.q, dtype=float),
            np.asarray(st.dq, dtype=float),
            np.asarray(st.O_F_ext_hat_K, dtype=float),
            self._moving,
            error,
            time.time_ns(),
            robot_time_ms(st),
        )
        self._last = reading
        return reading

    def _mode_error(self, st: Any) -> str:
        """What the robot mode and error flags say is wrong ("" for a ready arm)."""
        reflex, user_stopped, guiding, other = (getattr(self._sdk.RobotMode, m) for m in self.MODES)
        flags = errors_text(st.current_errors)
        if st.robot_mode == reflex:
            return f"reflex: {errors_text(st.last_motion_errors) or flags or 'no flags reported'}"
        if st.robot_mode == user_stopped:
            return "user stop pressed (release the external activation device, then recover)"
        if st.robot_mode == guiding:
            return "the arm is being guided by hand (guiding mode)"
        if st.robot_mode == other:
            return f"the arm is not ready (mode Other: {self.NOT_READY})"
        return f"robot errors: {flags}" if flags else ""

    def read_state(self) -> ArmReading:
        """The arm now. If the robot stops answering, the last pose with the error; once that has lasted
        ``gone_after_s``, :class:`DeviceError` (the node then dies and drops its liveliness token)."""
        self.require_connected()
        if self._lost_since is not None and self._idle.is_set() and time.monotonic() >= self._retry_at:
            self._reconnect()
        try:
            reading = self._read()
        except self._connection_errors() as err:  # the connection broke: the last pose, with the error
            now = time.monotonic()
            if self._lost_since is None:
                self._lost_since, self._retry_at = now, now + self.RETRY_S
            self._error = self._error or f"the {self.robot_name} stopped answering: {flat_message(err)}"
            last = self._last
            if now - self._lost_since > self.gone_after_s or last is None:
                raise DeviceError(
                    f"the {self.robot_name} at {self.ip} has not answered for {now - self._lost_since:.1f} s "
                    f"({flat_message(err)}); it is gone"
                ) from err
            return ArmReading(
                last.T_base_wrist, last.q, last.dq, last.external_wrench, False, self._error, time.time_ns()
            )
        self._lost_since = None
        return reading

    def _reconnect(self) -> None:
        """Replace a dead connection (the SDK's robot is unusable after a network error), at most every
        ``RETRY_S``, never during a motion. The error stays reported until :meth:`recover`."""
        self._retry_at = time.monotonic() + self.RETRY_S
        with self._lock:
            self._robot = None  # release it first: the robot serves one FCI client at a time
            with contextlib.suppress(DeviceError):
                self._robot = self._open_robot()

    # --- motion ---------------------------------------------------------------------------------------------
    def move_to(
        self,
        T_target: np.ndarray,
        max_speed: float,
        max_angular_speed: float,
        abort: threading.Event,
        timeout_s: float,
    ) -> MotionResult:
        self.require_connected()
        if not self._motion_lock.acquire(blocking=False):
            return MotionResult("error", self.read_state(), "another motion is running")
        try:
            start = self.read_state()
            if start.error:
                return MotionResult("error", start, f"arm is in error ({start.error}); recover first")
            plan, too_long = self._plan(start, T_target, max_speed, max_angular_speed, timeout_s)
            if too_long:
                return MotionResult("timeout", start, too_long)
            self._stop.clear()
            self._idle.clear()
            self._moving = True
            try:
                return self._run_motion(plan, T_target, abort, timeout_s)
            finally:
                self._moving = False
                self._idle.set()
        finally:
            self._motion_lock.release()

    def stop(self) -> None:
        self._stop.set()
        if not self._idle.wait(self.STOP_TIMEOUT_S):
            raise DeviceError(f"the {self.robot_name}'s motion did not stop within {self.STOP_TIMEOUT_S:g} s")

    def _recovered(self) -> None:
        """After the SDK's recovery call: clear the reported error and require a clean reading."""
        self._error = ""
        self._lost_since = None
        reading = self._read()
        if reading.error:
            raise DeviceError(f"error recovery did not clear the error: {reading.error}")
