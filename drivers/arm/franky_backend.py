"""The Franka Research 3 through ``franky`` (franky-control 2.0.0, libfranka 0.21).

The FR3 speaks a newer research-interface protocol than the Panda, so it needs a libfranka >= 0.10; franky
bundles 0.21 and plans motions itself (Ruckig, time-optimal under velocity/acceleration/jerk limits scaled
by a *relative dynamics factor*). The backend uses:

* ``Robot(ip, relative_dynamics_factor=..., realtime_config=...)``; ``realtime_config`` is ``Ignore``
  unless ``realtime=True`` (a lab PC with a PREEMPT_RT kernel should pass ``True``).
* ``robot.state`` for the reading: ``O_T_EE`` (an ``Affine``), ``q``, ``dq``, ``O_F_ext_hat_K``,
  ``robot_mode`` and the error flags.
* Absolute ``CartesianMotion(Affine(T), ReferenceType.Absolute, relative_dynamics_factor=...)`` executed
  with ``move(motion, asynchronous=True)`` and polled with ``join_motion(poll_s)`` (which raises the
  motion's exception), checking the abort event, the stop flag and the deadline between polls. franky's
  velocity limits apply per Cartesian axis (measured against franky-sim: a diagonal move reaches sqrt(3) x
  the per-axis limit), so the velocity factor is chosen such that even a diagonal motion keeps the
  Euclidean speed under ``max_speed`` and the angular speed under ``max_angular_speed``, with 5 % margin.
* Stop: a ``CartesianStopMotion`` takes over the running motion (a smooth stop within the dynamics
  limits); ``robot.stop()`` (a hard preemption) only when that fails.
* Errors: any franky/libfranka exception from the motion ends it with outcome ``error`` and the SDK's
  message; the arm reports the error until :meth:`recover` (``recover_from_errors()``). A lost connection
  (``NetworkException``) leaves franky's ``Robot`` unusable: readings keep the last pose and the error,
  the backend connects anew every ``RETRY_S`` while no motion runs (the error stays until ``recover()``),
  and if the robot stays silent for ``gone_after_s`` readings raise, so the node dies and drops its
  liveliness token.
"""

from __future__ import annotations

import contextlib
import math
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from drivers.arm.base import ArmReading, MotionResult
from drivers.arm.franka import FrankaBackend
from drivers.arm.franka import flat_message as _flat
from drivers.arm.panda import import_sdk, pose_error
from rig.errors import DeviceError

SPEED_MARGIN = 0.95


class FrankyBackend(FrankaBackend):
    """A Franka Research 3 through franky. ``franky_module`` replaces ``franky`` (for tests).

    Args:
        ip: the robot's FCI address.
        relative_dynamics_factor: franky's global factor on velocity, acceleration and jerk limits (0, 1].
        realtime: require a realtime kernel (libfranka ``RealtimeConfig.Enforce``).
        poll_s: how often a running motion is checked for abort, stop and deadline.
        gone_after_s: how long the robot may stay silent before readings raise (the device is gone).
    """

    backend_name = "fr3"
    robot_name = "FR3"
    MODES = ("Reflex", "UserStopped", "Guiding", "Other")
    NOT_READY = "joints locked or FCI not active?"
    STOP_TIMEOUT_S = 3.0

    def __init__(
        self,
        ip: str,
        relative_dynamics_factor: float = 0.1,
        *,
        franky_module: Any = None,
        realtime: bool = False,
        poll_s: float = 0.002,
        gone_after_s: float = 3.0,
    ) -> None:
        super().__init__(ip, franky_module, gone_after_s)
        if not (isinstance(relative_dynamics_factor, (int, float)) and 0 < relative_dynamics_factor <= 1):
            raise DeviceError(
                f"FrankyBackend: relative_dynamics_factor must be in (0, 1], got {relative_dynamics_factor!r}"
            )
        self.relative_dynamics_factor = float(relative_dynamics_factor)
        self.realtime = realtime
        self.poll_s = poll_s

    # --- lifecycle ----------------------------------------------------------------------------------------
    def load_sdk(self) -> Any:
        return self._module_given or import_sdk("franky", "fr3", "fr3")

    def _connection_errors(self) -> tuple[type[BaseException], ...]:
        return (self._sdk.Exception, RuntimeError)

    def _open_robot(self) -> Any:
        sdk = self._sdk
        config = sdk.RealtimeConfig.Enforce if self.realtime else sdk.RealtimeConfig.Ignore
        try:
            return sdk.Robot(
                self.ip, relative_dynamics_factor=self.relative_dynamics_factor, realtime_config=config
            )
        except (sdk.Exception, RuntimeError) as err:
            hint = ""
            if isinstance(err, sdk.IncompatibleVersionException):
                hint = " (a Panda/FER needs backend 'panda', whose libfranka 0.9 speaks its protocol)"
            elif isinstance(err, sdk.RealtimeException):
                hint = " (FrankyBackend(realtime=True) needs a PREEMPT_RT kernel)"
            raise DeviceError(
                f"cannot connect to the FR3 at {self.ip}: {_flat(err)}{hint}; check the IP, that the joints "
                "are unlocked and that FCI is activated in Desk"
            ) from err

    def _close(self) -> None:
        self._stop.set()
        self._idle.wait(5.0)
        with self._lock:
            self._robot = None  # franky disconnects when its Robot is destroyed

    # --- state and motion ---------------------------------------------------------------------------------
    def _state(self, robot: Any) -> tuple[Any, np.ndarray]:
        st = robot.state
        return st, np.array(st.O_T_EE.matrix, dtype=float)

    def velocity_factor(self, max_speed: float, max_angular_speed: float) -> float:
        """The motion's velocity factor: franky's per-axis limits times global x motion factor stay under
        ``max_speed / sqrt(3)`` and ``max_angular_speed / sqrt(3)`` (margin included), capped at 1."""
        with self._lock:
            v_lim = float(self._robot.translation_velocity_limit.get())
            w_lim = float(self._robot.rotation_velocity_limit.get())
        g = self.relative_dynamics_factor
        f = min(
            1.0,
            SPEED_MARGIN * max_speed / (math.sqrt(3) * v_lim * g),
            SPEED_MARGIN * max_angular_speed / (math.sqrt(3) * w_lim * g),
        )
        return max(f, 1e-4)

    def _plan(
        self,
        start: ArmReading,
        T_target: np.ndarray,
        max_speed: float,
        max_angular_speed: float,
        timeout_s: float,
    ) -> tuple[tuple[float, float], str]:
        dist, angle = pose_error(start.T_base_wrist, T_target)
        shortest = max(dist / max_speed, angle / max_angular_speed)
        if shortest > timeout_s:
            return (max_speed, max_angular_speed), (
                f"the motion needs at least {shortest:.2f} s at the given speeds, timeout is {timeout_s:g} s"
            )
        return (max_speed, max_angular_speed), ""

    def _run_motion(
        self, plan: tuple[float, float], T_target: np.ndarray, abort: threading.Event, timeout_s: float
    ) -> MotionResult:
        max_speed, max_angular_speed = plan
        sdk = self._sdk
        deadline = time.monotonic() + timeout_s
        try:
            settle = min(1.0, timeout_s)
            moving = self._wait_for_rest(settle, abort)
            if moving:
                return MotionResult(
                    "error", self.read_state(), f"the arm did not come to rest within {settle:g} s ({moving})"
                )
            factor = sdk.RelativeDynamicsFactor(self.velocity_factor(max_speed, max_angular_speed), 1.0, 1.0)
            motion = sdk.CartesianMotion(
                sdk.Affine(np.asarray(T_target, dtype=float)),
                sdk.ReferenceType.Absolute,
                relative_dynamics_factor=factor,
            )
            with self._lock:
                robot = self._robot
            robot.move(motion, asynchronous=True)
            while not robot.join_motion(self.poll_s):
                if abort.is_set() or self._stop.is_set():
                    self._smooth_stop(robot)
                    return MotionResult("stopped", self.read_state(), "stopped by request")
                if time.monotonic() >= deadline:
                    self._smooth_stop(robot)
                    dist, _ = pose_error(self.read_state().T_base_wrist, T_target)
                    return MotionResult(
                        "timeout",
                        self.read_state(),
                        f"not arrived after {timeout_s:g} s ({dist * 1e3:.1f} mm from the target); stopped",
                    )
        except (sdk.Exception, RuntimeError) as err:
            self._error = _flat(err)
            return MotionResult("error", self.read_state(), self._error)
        return MotionResult("reached", self.read_state())

    def _wait_for_rest(self, timeout_s: float, abort: threading.Event) -> str:
        """Wait until the commanded Cartesian velocity and acceleration and the measured twist are ~0.

        franky plans each motion from the robot's last *commanded* state (``O_dP_EE_c``, ``O_ddP_EE_c``).
        A motion started while those are not zero starts with that velocity: against franky-sim, right
        after a reconnect (stale values for a few hundred ms) the first motion then ran at 10x the
        requested speed. On a robot at rest this returns at once. Returns "" when at rest (or aborted: the
        motion then stops at its first poll), else what still moved at the deadline.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                st = self._robot.state
                measured = self._robot.current_cartesian_velocity.end_effector_twist
            v = float(np.linalg.norm(np.asarray(st.O_dP_EE_c.linear)))
            w = float(np.linalg.norm(np.asarray(st.O_dP_EE_c.angular)))
            a = float(np.linalg.norm(np.asarray(st.O_ddP_EE_c.linear)))
            vm = float(np.linalg.norm(np.asarray(measured.linear)))
            wm = float(np.linalg.norm(np.asarray(measured.angular)))
            if (v < 1e-3 and w < 1e-2 and a < 1e-2 and vm < 2e-3 and wm < 2e-2) or abort.is_set():
                return ""
            if time.monotonic() > deadline:
                return (
                    f"commanded {v:.4f} m/s, {w:.4f} rad/s, {a:.4f} m/s^2; "
                    f"measured {vm:.4f} m/s, {wm:.4f} rad/s"
                )
            abort.wait(0.005)

    def _smooth_stop(self, robot: Any) -> None:
        sdk = self._sdk
        try:
            robot.move(sdk.CartesianStopMotion(), asynchronous=True)
            robot.join_motion(2.0)
        except (sdk.Exception, RuntimeError):
            try:
                robot.stop()
                robot.join_motion(2.0)
            except (sdk.Exception, RuntimeError) as err:  # preemption itself surfaces as an exception
                if "preempted" not in str(err):
                    self._error = _flat(err)

    def recover(self) -> None:
        self.require_connected()
        self.stop()
        sdk = self._sdk
        with self._lock:
            try:
                if self._robot is None:
                    raise DeviceError("no connection")
                self._robot.has_errors  # noqa: B018 - probes the connection
            except (sdk.Exception, RuntimeError):
                self._robot = None  # franky's Robot is dead after a network error: release it, reconnect
                self._robot = self._open_robot()
            try:
                ok = self._robot.recover_from_errors()
            except (sdk.Exception, RuntimeError) as err:
                raise DeviceError(f"error recovery failed: {_flat(err)}") from err
        if not ok:
            raise DeviceError("error recovery failed: franky's recover_from_errors() returned False")
        self._recovered()


class FrankySimProcess:
    """``franky-sim`` (a MuJoCo FR3 that speaks libfranka 0.21's protocol) as a child process on loopback.

    franky-sim listens on fixed TCP ports (1337 robot, 1338 gripper), so one instance per address: without
    ``host``, the first of 127.0.0.1 ... 127.0.0.9 whose two ports are free is used. :meth:`start` returns
    once the robot port accepts connections (polled within ``startup_timeout_s``), or raises
    :class:`DeviceError` with the simulator's output. Use as a context manager::

        with FrankySimProcess() as sim:
            backend = FrankyBackend(sim.host)
    """

    PORTS = (1337, 1338)
    CANDIDATES = tuple(f"127.0.0.{i}" for i in range(1, 10))

    def __init__(
        self, host: str | None = None, simulator: str = "mujoco", startup_timeout_s: float = 60.0
    ) -> None:
        self.host = host
        self.simulator = simulator
        self.startup_timeout_s = startup_timeout_s
        self.proc: Any = None
        self._log: Any = None
        self.startup_s = 0.0

    @staticmethod
    def command() -> list[str]:
        """How to run franky-sim: the console script beside this interpreter, else the one on PATH."""
        local = Path(sys.executable).with_name("franky-sim")
        found = str(local) if local.exists() else shutil.which("franky-sim")
        if found is None:
            raise DeviceError("franky-sim is not installed; install it with: pip install franky-sim==1.0.4")
        return [found]

    @classmethod
    def free_host(cls) -> str:
        for host in cls.CANDIDATES:
            ok = True
            for port in cls.PORTS:
                with socket.socket() as s:
                    try:
                        s.bind((host, port))
                    except OSError:
                        ok = False
                        break
            if ok:
                return host
        raise DeviceError(
            f"franky-sim needs TCP ports {cls.PORTS} free on one of {', '.join(cls.CANDIDATES)}"
        )

    def start(self) -> str:
        host = self.host or self.free_host()
        self._log = tempfile.TemporaryFile()  # noqa: SIM115 - lives as long as the process; closed in stop()
        argv = [*self.command(), "--simulator", self.simulator, "--hostname", host]
        t0 = time.monotonic()
        self.proc = subprocess.Popen(
            argv, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT
        )
        deadline = t0 + self.startup_timeout_s
        while True:
            if self.proc.poll() is not None:
                raise DeviceError(f"franky-sim exited with {self.proc.returncode}: {self.output()}")
            try:
                with socket.create_connection((host, self.PORTS[0]), timeout=0.2):
                    break
            except OSError:
                pass
            if time.monotonic() > deadline:
                self.stop()
                raise DeviceError(
                    f"franky-sim did not accept connections on {host}:{self.PORTS[0]} within "
                    f"{self.startup_timeout_s:g} s: {self.output()}"
                )
            with contextlib.suppress(subprocess.TimeoutExpired):  # bounded wait on the child: ends if it dies
                self.proc.wait(timeout=0.05)
        self.startup_s = time.monotonic() - t0
        self.host = host
        return host

    def output(self) -> str:
        """The simulator's output so far (last 2000 characters)."""
        if self._log is None:
            return ""
        self._log.seek(0)
        return self._log.read().decode(errors="replace")[-2000:].strip()

    def pause(self) -> None:
        """Freeze the simulator (SIGSTOP): the robot stops answering, as a cut cable would."""
        self.proc.send_signal(signal.SIGSTOP)

    def resume(self) -> None:
        self.proc.send_signal(signal.SIGCONT)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.resume()
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> FrankySimProcess:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


__all__ = ["FrankyBackend", "FrankySimProcess"]
