"""Consistency of the spatula contact mechanics (drivers.sim.spatula) against independent physics."""

from __future__ import annotations

import dataclasses
import math
from collections import Counter

import numpy as np
import pytest

from drivers.sim.catalogue import SPATULAS, BladeOutline
from drivers.sim.geometry import make_transform, rotation_about_axis, transform_points
from drivers.sim.spatula import GRAVITY, InvalidPoseError, SimContactError, SpatulaMechanics
from drivers.sim.surfaces import Wok
from drivers.sim.world import SpatulaWorld, force_deflection_curve, press, press_orientation, touch_pose


def _frictionless(sid: str):
    return dataclasses.replace(SPATULAS[sid], friction=0.0)


def _com_tool(spec) -> np.ndarray:
    """Centre of mass of the undeformed tool in the tool frame, integrated from the spec alone."""
    m_h = spec.handle_density * math.pi * spec.handle_radius**2 * spec.handle_length
    c_h = np.array([0.0, 0.0, spec.handle_length / 2])
    s = np.linspace(0.0, spec.blade_length, 4001)
    lo, hi = spec.extent(s)
    dm = spec.blade_density * (hi - lo) * spec.thickness(s)
    b = spec.blade_bend_rad
    t0 = np.array([0.0, -math.sin(b), math.cos(b)])
    pos = np.array([0.0, 0.0, spec.handle_length]) + s[:, None] * t0 + (0.5 * (lo + hi))[:, None] * [1, 0, 0]
    m_b = np.trapezoid(dm, s)
    c_b = np.trapezoid(dm[:, None] * pos, s, axis=0) / m_b
    return (m_h * c_h + m_b * c_b) / (m_h + m_b)


# --- the discretized blade against beam theory ------------------------------------------------------------


def test_cantilever_bending_and_twist_match_beam_theory():
    spec = dataclasses.replace(
        SPATULAS["spatula_2"], outline=BladeOutline(0.06, 0.06), thickness_root=0.002, thickness_tip=0.002
    )
    mech = SpatulaMechanics(spec)
    frame = mech._frame(np.eye(4))
    kin = mech._kin(np.zeros(mech.n_dof), frame)
    tip = np.flatnonzero(mech.node == mech.N)
    E, nu, w, t, L = spec.youngs_modulus, spec.poisson_ratio, 0.06, 0.002, spec.blade_length
    # small tip force along the face normal (tool y): delta = P L^3 / (3 E I)
    P = 1e-3
    f = np.tile([0.0, P / len(tip), 0.0], (len(tip), 1))
    q = mech.Q @ mech.project(kin, tip, f).sum(axis=0)
    defl = mech.points(q, frame)[tip, 1].mean()
    assert defl == pytest.approx(P * L**3 / (3 * E * w * t**3 / 12), rel=2e-3)
    # small tip torque about the blade axis: theta = T L / (G J)
    Tq = 1e-4
    u = mech.u[tip]
    f = np.zeros((len(tip), 3))
    f[:, 1] = Tq * u / np.sum(u**2)
    q = mech.Q @ mech.project(kin, tip, f).sum(axis=0)
    G = E / (2 * (1 + nu))
    J = w * t**3 / 3 * (1 - 0.63 * t / w)
    assert q[-1] == pytest.approx(Tq * L / (G * J), rel=2e-3)


def test_tool_mesh_is_closed_and_outward():
    mech = SpatulaMechanics(SPATULAS["spatula_5"])
    mesh = mech.nominal_mesh_tool()
    edges = Counter()
    for a, b, c in mesh.triangles:
        for e in ((a, b), (b, c), (c, a)):
            edges[e] += 1
    assert all(v == 1 and edges[(e[1], e[0])] == 1 for e, v in edges.items())
    spec = mech.spec
    s = np.linspace(0.0, spec.blade_length, 2001)
    lo, hi = spec.extent(s)
    blade_vol = np.trapezoid((hi - lo) * spec.thickness(s), s)
    handle_vol = math.pi * spec.handle_radius**2 * spec.handle_length
    assert mesh.signed_volume() == pytest.approx(blade_vol + handle_vol, rel=0.01)


# --- gravity only without contact ------------------------------------------------------------------------


@pytest.mark.parametrize("sid", ["spatula_1", "spatula_5"])
def test_no_contact_wrench_is_gravity_only(sid):
    spec = SPATULAS[sid]
    world = SpatulaWorld(spec)
    rng = np.random.default_rng(3)
    com_t = _com_tool(spec)
    for _ in range(5):
        R = rotation_about_axis(rng.normal(size=3), rng.uniform(0, np.pi))
        T = make_transform(R, [0.4, 0.1, 0.6])
        st = world.solve(T)
        assert not st.in_contact and st.contact_kind == "none"
        assert st.max_deflection == 0.0
        T_bs = T @ world.frames.T_wrist_sensor
        F = T_bs[:3, :3].T @ np.array([0.0, 0.0, -spec.mass * GRAVITY])
        r = transform_points(spec.T_sensor_tool, com_t)
        np.testing.assert_allclose(st.wrench[:3], F, rtol=2e-3, atol=1e-6)
        np.testing.assert_allclose(st.wrench[3:], np.cross(r, F), rtol=2e-3, atol=2e-6)
    # default orientation (wrist z down): the weight pulls along +z of the sensor
    st = world.solve(make_transform(rotation_about_axis([1, 0, 0], np.pi), [0.5, 0.0, 0.5]))
    assert st.wrench[2] == pytest.approx(spec.mass * GRAVITY, rel=2e-3)
    np.testing.assert_allclose(st.wrench[:2], 0.0, atol=1e-9)
    assert st.wrench[5] == pytest.approx(0.0, abs=1e-12)  # the weight has no moment about the vertical


# --- loading --------------------------------------------------------------------------------------------


def _sweep(world, R, depths, contact_xy=(0.5, 0.0)):
    T0 = touch_pose(world, R, contact_xy)
    world.reset()
    out = []
    for d in depths:
        T = T0.copy()
        T[2, 3] -= d
        out.append(world.solve(T))
    return out


@pytest.mark.parametrize("sid", list(SPATULAS))
def test_force_grows_monotonically_and_blade_never_penetrates(sid):
    world = SpatulaWorld(sid)
    flexible = {f"spatula_{i}": 0.02 for i in (7, 8, 9, 10)}  # bend by centimetres: press deeper
    depth_max = {"spatula_1": 3e-4, "spatula_3": 0.04, **flexible}.get(sid, 4e-3)
    states = _sweep(world, press_orientation(), np.linspace(0.0, depth_max, 12))
    forces = np.array([s.total_normal_force for s in states])
    assert forces[0] < 1e-6 < forces[1]
    assert np.all(np.diff(forces) > 0.0)
    assert forces[-1] > 4.0
    for s in states:
        assert s.residual_penetration <= 1e-4
        assert s.surface_base().vertices[:, 2].min() >= -1e-4
        assert np.all(s.contact_normal_forces > 0.0)
    # the deflection grows with the force too
    assert np.all(np.diff([s.max_deflection for s in states[1:]]) > 0.0)


def test_rolled_and_steep_poses_keep_monotonic_force_without_penetration():
    world = SpatulaWorld("spatula_2")
    for tilt, roll in ((0.6, 0.3), (1.1, -0.2), (0.45, 0.0)):
        states = _sweep(world, press_orientation(tilt, roll), np.linspace(0.0, 3e-3, 8))
        forces = np.array([s.total_normal_force for s in states])
        assert np.all(np.diff(forces) > 0.0), (tilt, roll)
        assert max(s.residual_penetration for s in states) <= 1e-4
    # steeper than the friction angle only without friction: a steep tool with friction jams (next test)
    world = SpatulaWorld(_frictionless("spatula_2"))
    states = _sweep(world, press_orientation(0.3, 0.0), np.linspace(0.0, 3e-3, 8))
    assert np.all(np.diff([s.total_normal_force for s in states]) > 0.0)


def test_steep_tool_jams_with_friction():
    """Tool axis 17 deg from the normal, friction angle atan(0.3) = 16.7 deg: the tip cannot slide, so the
    blade is loaded nearly along its axis and the force rises far faster than without friction."""
    depths = np.linspace(0.0, 1.5e-3, 4)
    with_f = _sweep(SpatulaWorld("spatula_2"), press_orientation(0.3, 0.0), depths)
    without = _sweep(SpatulaWorld(_frictionless("spatula_2")), press_orientation(0.3, 0.0), depths)
    assert with_f[-1].total_normal_force > 3 * without[-1].total_normal_force
    ft = (
        with_f[-1].contact_forces_base
        - with_f[-1].contact_normal_forces[:, None] * with_f[-1].contact_normals_base
    )
    assert np.linalg.norm(ft.sum(axis=0)) <= 0.3 * with_f[-1].total_normal_force * (1 + 1e-9)


def test_stiffer_blade_deflects_less_under_the_same_force():
    base = SPATULAS["spatula_2"]
    stiff = dataclasses.replace(base, youngs_modulus=2 * base.youngs_modulus)
    d_base = press(base, 8.0).state.max_deflection
    d_stiff = press(stiff, 8.0).state.max_deflection
    assert d_stiff < 0.7 * d_base
    thick = dataclasses.replace(
        base, thickness_root=base.thickness_root * 1.3, thickness_tip=base.thickness_tip * 1.3
    )
    assert press(thick, 8.0).state.max_deflection < 0.6 * d_base


def test_six_newton_press_matches_the_papers_appendix():
    """spatula_1 barely deforms, spatula_3 bends a lot, spatula_6 is as stiff as spatula_2 (not spatula_4)."""
    d = {sid: press(sid, 6.0).state.max_deflection for sid in SPATULAS}
    assert d["spatula_1"] < 0.5e-3
    assert d["spatula_3"] > 10e-3
    assert d["spatula_3"] > 50 * d["spatula_1"]
    assert d["spatula_6"] == pytest.approx(d["spatula_2"], rel=0.15)
    assert d["spatula_6"] > 2 * d["spatula_4"]
    for sid, v in d.items():
        assert 0.05e-3 < v < 40e-3, sid
    # the flexible family (bench/fidelity.py, make demo) visibly bends, as the paper's tools did
    for sid in ("spatula_7", "spatula_8", "spatula_9", "spatula_10"):
        assert 5e-3 < d[sid] < 25e-3, sid


def test_force_deflection_curve_is_monotonic_in_mm_to_cm_range():
    c = force_deflection_curve("spatula_3", max_force_n=15.0)
    assert np.all(np.diff(c.force) > 0.0) and np.all(np.diff(c.deflection[1:]) > 0.0)
    assert 5e-3 < c.deflection_at(5.0) < c.deflection_at(15.0) < 0.08
    with pytest.raises(ValueError, match="outside"):
        c.deflection_at(100.0)


def test_press_reaches_the_requested_force():
    r = press("spatula_4", 7.5)
    assert r.state.total_normal_force == pytest.approx(7.5, abs=2e-3)
    assert r.depth > 0.0
    assert press("spatula_4", 12.0).depth > r.depth


# --- statics: the blade and the whole tool are in equilibrium ----------------------------------------------


@pytest.mark.parametrize("sid", ["spatula_2", "spatula_3", "spatula_5"])
def test_root_bending_moment_balances_contact_forces(sid):
    world = SpatulaWorld(sid)
    st = press(world, 8.0, R_base_wrist=press_orientation(0.8, 0.15)).state
    mech = world.mechanics
    T_bt = st.T_base_sensor @ mech.spec.T_sensor_tool
    root, _, _, b0 = mech._frame(T_bt)
    M = np.cross(st.contact_points_base - root, st.contact_forces_base).sum(axis=0)
    # phi rotates the blade from t0 towards n0, i.e. about -b0; the clamp's spring carries k0 * phi_0
    spec = mech.spec
    lo, hi = spec.extent(np.array([0.0]))
    EI_root = spec.youngs_modulus * (hi - lo)[0] * spec.thickness_root**3 / 12.0
    k0 = 2.0 * EI_root / (spec.blade_length / mech.N)  # trapezoid weight 1/2 at the clamp
    assert k0 * st.q[0] == pytest.approx(float(M @ -b0), rel=1e-3)


def test_wrench_is_weight_plus_contact_forces():
    spec = SPATULAS["spatula_2"]
    world = SpatulaWorld(spec)
    st = press(world, 6.0, R_base_wrist=press_orientation(0.9, 0.2)).state
    R, o = st.T_base_sensor[:3, :3], st.T_base_sensor[:3, 3]
    F_base, tau_base = R @ st.wrench[:3], R @ st.wrench[3:]
    weight = np.array([0.0, 0.0, -spec.mass * GRAVITY])
    np.testing.assert_allclose(F_base, st.contact_forces_base.sum(axis=0) + weight, rtol=1e-3, atol=1e-9)
    # the table pushes only up (friction is horizontal): Fz is the pressing force minus the weight
    assert F_base[2] == pytest.approx(6.0 - spec.mass * GRAVITY, abs=2e-3)
    # torque about the sensor: contact forces at the contact points + the weight at the (undeformed) centre
    # of mass, integrated from the spec; the 2 mm blade deflection moves the latter by far less than 1 mN m
    com = transform_points(st.T_base_sensor @ spec.T_sensor_tool, _com_tool(spec))
    expected = np.cross(st.contact_points_base - o, st.contact_forces_base).sum(axis=0) + np.cross(
        com - o, weight
    )
    np.testing.assert_allclose(tau_base, expected, atol=1e-3)
    assert np.linalg.norm(tau_base) > 0.3


# --- friction --------------------------------------------------------------------------------------------


def test_friction_opposes_sliding_and_is_bounded_by_coulomb():
    spec = SPATULAS["spatula_1"]
    world = SpatulaWorld(spec)
    r = press(world, 6.0)
    st0 = r.state
    # first loading from touch: the near-rigid tool barely slides, so friction is small but bounded
    ft0 = st0.contact_forces_base - st0.contact_normal_forces[:, None] * st0.contact_normals_base
    assert np.linalg.norm(ft0.sum(axis=0)) <= spec.friction * st0.total_normal_force + 1e-9
    T = r.T_base_wrist.copy()
    T[0, 3] += 0.005  # drag 5 mm along +x
    st = world.solve(T)
    N = st.total_normal_force
    ft = st.contact_forces_base - st.contact_normal_forces[:, None] * st.contact_normals_base
    per_point = np.linalg.norm(ft, axis=1)
    assert np.all(per_point <= spec.friction * st.contact_normal_forces * (1 + 1e-9))
    total = ft.sum(axis=0)
    assert total[0] == pytest.approx(-spec.friction * N, rel=1e-3)  # sliding: full Coulomb force, against +x
    # no motion: the same pose again gives the same state (static friction holds)
    st2 = world.solve(T)
    np.testing.assert_allclose(st2.wrench, st.wrench, atol=1e-8)
    # frictionless tool: purely normal contact forces
    w0 = SpatulaWorld(_frictionless("spatula_1"))
    r0 = press(w0, 6.0)
    T = r0.T_base_wrist.copy()
    T[0, 3] += 0.005
    s0 = w0.solve(T)
    np.testing.assert_allclose(
        s0.contact_forces_base, s0.contact_normal_forces[:, None] * s0.contact_normals_base, atol=1e-12
    )


def test_friction_history_gives_hysteresis():
    world = SpatulaWorld("spatula_2")
    r = press(world, 6.0)
    T = r.T_base_wrist.copy()
    T[1, 3] += 0.004
    a = world.solve(T)
    T[1, 3] -= 0.004
    b = world.solve(T)  # back at the press pose, friction now acts the other way
    assert not np.allclose(a.wrench, b.wrench, atol=1e-3)
    assert not np.allclose(b.wrench, r.state.wrench, atol=1e-3)
    world.reset()
    c = world.solve(r.T_base_wrist)
    assert c.total_normal_force > 0.0


# --- contact kinds ----------------------------------------------------------------------------------------


def test_contact_kinds_point_line_patch():
    flat = press("spatula_2", 4.0).state
    assert flat.contact_kind == "line"
    line = flat.contact_line_base()
    outline = SPATULAS["spatula_2"].outline  # the tip row, between the rounded corners
    assert np.linalg.norm(line[0] - line[1]) == pytest.approx(
        outline.tip_width - 2 * outline.corner_radius, rel=0.05
    )
    rolled = press("spatula_2", 3.0, R_base_wrist=press_orientation(math.radians(50), 0.25)).state
    assert rolled.contact_kind == "point"
    soft = press("spatula_3", 10.0, R_base_wrist=press_orientation(math.radians(65))).state
    assert soft.contact_kind == "patch"
    assert soft.residual_penetration <= 1e-4


# --- errors ---------------------------------------------------------------------------------------------


def test_rigid_handle_in_the_table_raises():
    world = SpatulaWorld("spatula_1")
    T = make_transform(
        rotation_about_axis([1, 0, 0], np.pi), [0.5, 0.0, 0.1]
    )  # tool straight down, 10 cm deep
    with pytest.raises(SimContactError, match="handle"):
        world.solve(T)
    assert world.state is None  # unchanged
    T = make_transform(
        rotation_about_axis([1, 0, 0], np.pi / 2), [0.5, 0.0, 0.0]
    )  # handle lying on the table
    with pytest.raises(SimContactError):
        world.solve(T)


def test_non_rigid_pose_is_rejected():
    world = SpatulaWorld("spatula_1")
    bad = np.eye(4)
    bad[0, 0] = 1.1
    with pytest.raises(InvalidPoseError, match="rigid"):
        world.solve(bad)
    with pytest.raises(InvalidPoseError, match="4x4"):
        world.solve(np.eye(3))
    nan = np.eye(4)
    nan[0, 3] = np.nan
    with pytest.raises(InvalidPoseError):
        world.solve(nan)
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(InvalidPoseError):
        world.solve(mirror)
    assert isinstance(InvalidPoseError("x"), ValueError)


# --- the wok ----------------------------------------------------------------------------------------------


def test_pressing_into_the_wok():
    wok = Wok()
    world = SpatulaWorld("spatula_2", surface=wok)
    for xy in ((0.55, 0.0), (0.62, 0.03)):
        st = press(world, 5.0, contact_xy=xy).state
        assert st.total_normal_force == pytest.approx(5.0, abs=1e-2)
        assert st.residual_penetration <= 1e-4
        assert wok.signed_distance(st.surface_base().vertices).min() >= -1e-4
        inward = (wok.centre - st.contact_points_base) / np.linalg.norm(
            wok.centre - st.contact_points_base, axis=1, keepdims=True
        )
        np.testing.assert_allclose(np.einsum("ij,ij->i", inward, st.contact_normals_base), 1.0, atol=1e-9)
