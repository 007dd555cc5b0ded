"""The sim arm's regrasp: each contact trajectory may grip the tool a little differently (seeded, bounded)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.sim.catalogue import SPATULAS
from drivers.sim.geometry import invert_transform, matrix_to_rpy
from drivers.sim.host import SimWorldHost, regrasped
from drivers.sim.world import DEFAULT_T_WRIST_SENSOR, touch_pose
from rig.config import SimArmConfig
from rig.errors import DeviceError


def _offset(spec, new) -> tuple[np.ndarray, np.ndarray]:
    """The grasp change of ``new`` against ``spec`` in the tool frame: (translation m, rpy rad)."""
    T = invert_transform(spec.T_sensor_tool) @ new.T_sensor_tool
    return T[:3, 3], np.array(matrix_to_rpy(T[:3, :3]))


def test_a_draw_is_bounded_seeded_and_its_own() -> None:
    spec = SPATULAS["spatula_7"]
    grasps = [regrasped(spec, 2.0, 1.0, seed=0, draw=k) for k in range(40)]
    offsets = [_offset(spec, g) for g in grasps]
    t = np.array([o[0] for o in offsets])
    rpy = np.array([o[1] for o in offsets])
    assert np.abs(t).max() <= 2e-3 + 1e-12 and np.abs(rpy).max() <= math.radians(1.0) + 1e-9
    # the range is used, not a corner of it: each axis spreads over most of +-range
    assert np.all(t.max(axis=0) - t.min(axis=0) > 2e-3) and np.all(np.ptp(rpy, axis=0) > math.radians(1.0))
    assert len({g.tool_translation for g in grasps}) == 40, "every draw is a grasp of its own"
    assert regrasped(spec, 2.0, 1.0, seed=0, draw=5) == grasps[5], "the same draw is the same grasp"
    assert regrasped(spec, 2.0, 1.0, seed=1, draw=5) != grasps[5], "the rig's seed takes part"
    other = SPATULAS["spatula_8"]
    assert _offset(other, regrasped(other, 2.0, 1.0, 0, 5))[0].tolist() != offsets[5][0].tolist()
    # everything but the grasp is the catalogue's tool
    assert grasps[0].id == spec.id and grasps[0].youngs_modulus == spec.youngs_modulus


def test_no_draw_or_no_range_is_the_catalogue_grasp() -> None:
    spec = SPATULAS["spatula_2"]
    assert regrasped(spec, 2.0, 1.0, seed=0, draw=-1) is spec
    assert regrasped(spec, 0.0, 0.0, seed=0, draw=7) is spec


@pytest.mark.parametrize("mm, deg", [(-1.0, 0.0), (0.0, -0.5), (math.nan, 0.0), (0.0, math.inf)])
def test_a_bad_range_is_refused(mm: float, deg: float) -> None:
    with pytest.raises(ValueError, match="regrasp ranges must be finite and >= 0"):
        regrasped(SPATULAS["spatula_2"], mm, deg, 0, 1)
    with pytest.raises(ValueError, match="regrasp ranges"):
        SimWorldHost(DEFAULT_T_WRIST_SENSOR, regrasp_mm=mm, regrasp_deg=deg)


def test_mount_in_a_grasp_moves_the_tool_in_the_wrist_frame() -> None:
    host = SimWorldHost(DEFAULT_T_WRIST_SENSOR, regrasp_mm=2.0, regrasp_deg=1.0, object_id="spatula_7")
    nominal = host.world.nominal_mesh_wrist().vertices
    assert host.grasp == -1
    host.mount("spatula_7", grasp=3)
    assert host.grasp == 3
    moved = host.world.nominal_mesh_wrist().vertices
    assert nominal.shape == moved.shape
    shift = np.linalg.norm(moved - nominal, axis=1)
    # 2 mm and 1 degree over a tool some 25 cm long: millimetres, not microns and not centimetres
    assert 1e-4 < shift.max() < 1e-2, shift.max()
    host.mount("spatula_7", grasp=3)
    np.testing.assert_array_equal(host.world.nominal_mesh_wrist().vertices, moved)
    host.mount("spatula_7")
    np.testing.assert_array_equal(host.world.nominal_mesh_wrist().vertices, nominal)
    with pytest.raises(DeviceError, match="grasp must be an integer"):
        host.mount("spatula_7", grasp="3")  # type: ignore[arg-type]


def test_a_regrasp_changes_the_wrench_of_the_same_pose() -> None:
    """At one wrist pose in contact, each grasp presses differently; the tool is lifted between mounts."""
    host = SimWorldHost(DEFAULT_T_WRIST_SENSOR, regrasp_mm=2.0, regrasp_deg=1.0, object_id="spatula_7")
    pressed = touch_pose(host.world)
    pressed[2, 3] -= 0.004
    lifted = pressed.copy()
    lifted[2, 3] += 0.05
    wrenches = []
    for grasp in (-1, 0, 1):
        host.set_pose(lifted)
        host.mount("spatula_7", grasp=grasp)
        host.set_pose(pressed)
        wrenches.append(host.wrench())
    assert np.linalg.norm(wrenches[0][:3]) > 1.0, wrenches[0]
    assert np.linalg.norm(wrenches[1][:3] - wrenches[0][:3]) > 0.05, wrenches
    assert np.linalg.norm(wrenches[2][:3] - wrenches[1][:3]) > 0.05, wrenches


def test_the_config_bounds_the_range() -> None:
    assert SimArmConfig(backend="sim").regrasp_mm == 0.0 == SimArmConfig(backend="sim").regrasp_deg
    with pytest.raises(ValueError, match="regrasp_mm"):
        SimArmConfig(backend="sim", regrasp_mm=-1.0)
    with pytest.raises(ValueError, match="regrasp_deg"):
        SimArmConfig(backend="sim", regrasp_deg=10.0)
