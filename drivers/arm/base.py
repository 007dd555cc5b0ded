"""What every arm backend provides. Safety refusals, streaming and commands live in the shared node."""

from __future__ import annotations

import threading
from abc import abstractmethod
from dataclasses import dataclass, field

import numpy as np

from drivers.base import Backend


@dataclass(frozen=True)
class ArmReading:
    """The arm at one instant. ``T_base_wrist`` is the flange pose (libfranka ``O_T_EE``).

    ``time_ns``: when the host read it (``time.time_ns``); the arm node's state stream replaces it with the
    device time mapped to the host clock where the backend gives ``robot_time_ms``, the arm's own clock
    (libfranka ``RobotState.time``, ms; None when the backend has none, or the reading is not fresh).
    """

    T_base_wrist: np.ndarray
    q: np.ndarray = field(default_factory=lambda: np.zeros(7))
    dq: np.ndarray = field(default_factory=lambda: np.zeros(7))
    external_wrench: np.ndarray = field(default_factory=lambda: np.zeros(6))
    moving: bool = False
    error: str = ""
    time_ns: int = 0
    robot_time_ms: int | None = None


@dataclass(frozen=True)
class MotionResult:
    """How a motion ended: ``reached`` the target, or ``stopped`` (by a stop request) or ``error``."""

    outcome: str
    reading: ArmReading
    message: str = ""


class ArmBackend(Backend):
    """An arm. The node calls these from its threads; implementations must be thread-safe.

    ``move_to`` blocks until the motion ends and must return early with outcome ``stopped`` as soon as
    ``abort`` is set. Speeds given are already checked against the rig's limits by the node.
    """

    #: Whether the wrist speed measured from successive states is the arm's real speed (a real-time
    #: controller), so that the arm host's guard may stop a motion that is too fast (drivers/arm/guard.py).
    measured_speed_is_physical: bool = True

    @abstractmethod
    def read_state(self) -> ArmReading: ...

    @abstractmethod
    def move_to(
        self,
        T_target: np.ndarray,
        max_speed: float,
        max_angular_speed: float,
        abort: threading.Event,
        timeout_s: float,
    ) -> MotionResult: ...

    @abstractmethod
    def stop(self) -> None:
        """Stop any motion now (the node also sets the motion's abort event)."""

    @abstractmethod
    def recover(self) -> None:
        """Clear an error state (libfranka ``automaticErrorRecovery``)."""
