"""Tool-orientation geometry that protocols (which drive a real arm) and the simulated world share.

Conventions as in ``drivers/sim/geometry.py`` and ``rig/messages.py``: base frame z up, the table plane
z = 0, rotations as 3x3 matrices ``R_base_wrist``, radians. Nothing here knows about a device or a backend:
the protocols use it to command poses and the simulator to place its tool the same way.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["PRESS_TILT_RAD", "press_orientation", "rotation_about_axis"]

#: Default tilt of the tool axis from the downward vertical for pressing: the blade meets the table at 40 deg.
PRESS_TILT_RAD = math.radians(50.0)


def rotation_about_axis(axis: Sequence[float] | np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues rotation of ``angle`` radians about ``axis`` (any non-zero length)."""
    a = np.asarray(axis, dtype=np.float64)
    n = np.linalg.norm(a)
    if a.shape != (3,) or n == 0.0:
        raise ValueError(f"rotation axis must be a non-zero 3-vector, got {axis!r}")
    a = a / n
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


def press_orientation(
    tilt_rad: float = PRESS_TILT_RAD, roll_rad: float = 0.0, yaw_rad: float = -math.pi / 2
) -> np.ndarray:
    """``R_base_wrist`` for pressing: the wrist z axis down (pi about base x), tilted by ``tilt_rad`` about
    the blade's width axis (the tool axis then makes ``tilt_rad`` with the downward vertical), rolled by
    ``roll_rad`` about the tool axis, and turned by ``yaw_rad`` about base z. The default yaw (-90 deg) leans
    the tool towards +x, so the blade's top face looks at the default scanner (``drivers.sim.scanner``)."""
    R = rotation_about_axis([0.0, 0.0, 1.0], yaw_rad) @ rotation_about_axis(
        [1.0, 0.0, 0.0], math.pi + tilt_rad
    )
    return R @ rotation_about_axis([0.0, 0.0, 1.0], roll_rad)
