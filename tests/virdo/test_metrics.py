"""Evaluation geometry: grid decoding, marching cubes, sampling, Chamfer x1e3, wrench errors, contact line."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from rig.processing import Normalization
from virdo import mesh
from virdo.metrics import (
    MetricError,
    chamfer_terms_x1e3,
    chamfer_x1e3,
    contact_cluster_from_points,
    contact_cluster_from_sdf,
    contact_line,
    contact_line_error_mm,
    normalized_to_base,
    table_plane_normalized,
    wrench_errors,
)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _sphere(centre: tuple[float, float, float], radius: float):
    c = torch.tensor(centre)
    return lambda x: (x - c).norm(dim=1) - radius


# ------------------------------------------------------------------------------------------------------------
# Grid and marching cubes
# ------------------------------------------------------------------------------------------------------------


def test_flat_index_decoding_matches_unravel_index() -> None:
    r = 37  # not a power of two: a float-division decoding would be visibly wrong
    q = np.random.default_rng(0).integers(0, r**3, 5000)
    i, j, k = mesh.decode_flat_index(q, r)
    ui, uj, uk = np.unravel_index(q, (r, r, r))
    assert np.array_equal(i, ui) and np.array_equal(j, uj) and np.array_equal(k, uk)
    axis = mesh.grid_coordinates(r)
    assert axis[0] == -1.0 and axis[-1] == 1.0 and np.allclose(np.diff(axis), 2 / (r - 1))
    pts = mesh.grid_points(r)
    assert np.array_equal(pts[q], np.stack([axis[ui], axis[uj], axis[uk]], axis=1))
    with pytest.raises(mesh.MeshError, match="lie in"):
        mesh.decode_flat_index(np.array([r**3]), r)
    with pytest.raises(mesh.MeshError, match="integers"):
        mesh.decode_flat_index(np.array([1.5]), r)


def test_marching_cubes_of_an_off_centre_sphere_lies_on_the_sphere() -> None:
    centre, radius = (0.25, -0.15, 0.35), 0.45
    r = 48
    h = 2.0 / (r - 1)
    m = mesh.reconstruct(_sphere(centre, radius), resolution=r, coarse=1)
    d = np.linalg.norm(m.vertices - np.array(centre), axis=1)
    assert np.abs(d - radius).max() < 0.05 * h  # linear interpolation of a smooth SDF: far below a cell
    assert np.allclose(m.vertices.mean(axis=0), centre, atol=0.01)  # axes are not permuted or sheared
    assert abs(m.area() - 4 * math.pi * radius**2) < 0.01 * 4 * math.pi * radius**2
    a, b, c = (m.vertices[m.faces[:, i]] for i in range(3))
    outward = (np.cross(b - a, c - a) * ((a + b + c) / 3 - np.array(centre))).sum(axis=1)
    assert (outward > 0).mean() > 0.99  # faces oriented outwards


def test_coarse_to_fine_evaluation_equals_the_dense_one_near_the_surface() -> None:
    sdf = _sphere((0.1, 0.0, -0.2), 0.5)
    dense = mesh.evaluate_grid(sdf, 65, coarse=1)
    sparse = mesh.evaluate_grid(sdf, 65, coarse=4)
    near = np.abs(dense) < 0.1
    assert np.array_equal(dense[near], sparse[near])
    assert np.array_equal(np.sign(dense), np.sign(sparse))
    m1, m2 = mesh.marching_cubes(dense), mesh.marching_cubes(sparse)
    assert np.allclose(m1.vertices, m2.vertices) and np.array_equal(m1.faces, m2.faces)
    # a resolution the coarse step does not divide (the last coarse cell is shorter)
    r = 64
    d2, s2 = mesh.evaluate_grid(sdf, r, coarse=1), mesh.evaluate_grid(sdf, r, coarse=5)
    assert np.array_equal(d2[np.abs(d2) < 0.1], s2[np.abs(d2) < 0.1])


def _plate(centre: tuple[float, float, float], half: tuple[float, float, float], tilt: float = 0.0):
    """Exact SDF of a box, turned by ``tilt`` (rad) about the x axis."""
    c, h = torch.tensor(centre), torch.tensor(half)
    rot = torch.tensor(Rotation.from_rotvec([tilt, 0.0, 0.0]).as_matrix(), dtype=torch.float32)

    def sdf(x: torch.Tensor) -> torch.Tensor:
        q = ((x - c) @ rot).abs() - h
        return q.clamp_min(0).norm(dim=1) + q.max(dim=1).values.clamp_max(0)

    return sdf


def test_refined_cropped_meshing_equals_the_dense_one_and_resolves_a_thin_blade() -> None:
    # a blade 0.012 thick: thinner than two steps of a 96 grid (0.021), resolved at 256 (0.0078)
    sdf = _plate((0.1, -0.05, 0.2), (0.3, 0.006, 0.5), tilt=0.5)
    calls = []
    counted = lambda x: calls.append(x.shape[0]) or sdf(x)  # noqa: E731
    for r in (129, 256):
        calls.clear()
        refined = mesh.reconstruct(counted, r)  # levels 8, 4, 2 times sparser, then the cropped fine grid
        evaluated = sum(calls)
        dense = mesh.reconstruct(sdf, r, coarse=1)
        key = lambda m: np.sort(np.round(m.vertices, 9), axis=0)  # noqa: E731
        assert refined.vertices.shape == dense.vertices.shape
        assert np.allclose(key(refined), key(dense), atol=1e-7)
        assert abs(refined.area() - dense.area()) < 1e-6 * dense.area()
        assert evaluated < 0.1 * r**3  # the point of it: a small part of the dense grid's samples
    true_area = 2 * (0.6 * 1.0 + 0.6 * 0.012 + 1.0 * 0.012)
    assert abs(mesh.reconstruct(sdf, 256).area() - true_area) < 0.02 * true_area
    # at 96 the blade falls between the samples: most of it is lost (the reason rig eval meshes at 256)
    assert mesh.reconstruct(sdf, 96).area() < 0.8 * true_area
    with pytest.raises(mesh.MeshError, match="does not come near 0"):
        mesh.refined_volume(lambda x: torch.ones(x.shape[0]), 129)


def test_surface_sampling_and_errors() -> None:
    centre = np.array([0.0, 0.2, 0.0])
    m = mesh.reconstruct(_sphere(tuple(centre), 0.5), resolution=40)
    pts = mesh.sample_surface(m.vertices, m.faces, 5600, np.random.default_rng(1))
    assert pts.shape == (5600, 3)
    assert np.abs(np.linalg.norm(pts - centre, axis=1) - 0.5).max() < 0.01
    assert np.allclose(pts.mean(axis=0), centre, atol=0.02)  # uniform by area: no side favoured
    again = mesh.sample_surface(m.vertices, m.faces, 5600, np.random.default_rng(1))
    assert np.array_equal(pts, again)
    with pytest.raises(mesh.MeshError, match="does not cross"):
        mesh.reconstruct(lambda x: x.norm(dim=1) + 1.0, resolution=16)
    with pytest.raises(mesh.MeshError, match=r"\(K,\) tensor"):
        mesh.evaluate_grid(lambda x: x, 8)
    with pytest.raises(mesh.MeshError, match="resolution"):
        mesh.grid_coordinates(1)


# ------------------------------------------------------------------------------------------------------------
# Chamfer distance
# ------------------------------------------------------------------------------------------------------------


def test_chamfer_is_zero_for_a_shape_with_itself() -> None:
    pts = np.random.default_rng(0).uniform(-1, 1, (5600, 3))
    assert chamfer_x1e3(pts, pts) == 0.0
    assert chamfer_x1e3(pts, pts[::-1].copy()) == 0.0  # order does not matter
    assert chamfer_x1e3(torch.from_numpy(pts), pts) == 0.0


def test_chamfer_of_a_translated_plane_is_two_squared_offsets_x1e3() -> None:
    g = np.linspace(-0.5, 0.5, 75)
    u, v = np.meshgrid(g, g)
    plane = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], axis=1)
    for d in (0.001, 0.01, 0.05, 0.2):  # along the normal: every nearest neighbour is the copy
        got = chamfer_x1e3(plane, plane + np.array([0.0, 0.0, d]))
        assert got == pytest.approx(2e3 * d * d, rel=1e-9)
    # a small shift in any direction (below half the spacing) on a 3-D grid: again 2 |t|^2 x 1e3
    c = np.linspace(-1, 1, 21)  # spacing 0.1
    grid = np.stack(np.meshgrid(c, c, c), axis=-1).reshape(-1, 3)
    t = np.array([0.012, -0.02, 0.009])
    assert chamfer_x1e3(grid, grid + t) == pytest.approx(2e3 * float(t @ t), rel=1e-9)
    # symmetric, and growing with the offset
    a, b = plane, plane + np.array([0.0, 0.0, 0.03])
    assert chamfer_x1e3(a, b) == pytest.approx(chamfer_x1e3(b, a))
    assert chamfer_x1e3(a, plane + np.array([0.0, 0.0, 0.01])) < chamfer_x1e3(a, b)
    # the one-way terms: a spurious far patch in the first set shows in the first term only
    spurious = np.concatenate([plane, plane[:100] + np.array([0.0, 0.0, 0.5])])
    ab, ba = chamfer_terms_x1e3(spurious, plane)
    assert ba == 0.0 and ab == pytest.approx(1e3 * 100 * 0.25 / spurious.shape[0])
    assert ab + ba == pytest.approx(chamfer_x1e3(spurious, plane))


def test_chamfer_rejects_bad_input() -> None:
    with pytest.raises(MetricError, match=r"\(N, 3\)"):
        chamfer_x1e3(np.zeros((4, 2)), np.zeros((4, 3)))
    with pytest.raises(MetricError, match="at least 1"):
        chamfer_x1e3(np.zeros((0, 3)), np.zeros((4, 3)))
    with pytest.raises(MetricError, match="NaN"):
        chamfer_x1e3(np.full((2, 3), np.nan), np.zeros((4, 3)))


# ------------------------------------------------------------------------------------------------------------
# Wrench errors
# ------------------------------------------------------------------------------------------------------------


def test_wrench_errors_per_component_and_norms() -> None:
    truth = np.zeros((2, 6))
    pred = np.array([[3.0, 4.0, 0.0, 0.0, 0.0, 0.1], [-3.0, 0.0, 4.0, 0.2, 0.0, 0.0]])
    e = wrench_errors(pred, truth)
    assert e.count == 2
    assert e.abs_mean == pytest.approx((3.0, 2.0, 2.0, 0.1, 0.0, 0.05))
    assert e.abs_std == pytest.approx((0.0, 2.0, 2.0, 0.1, 0.0, 0.05))
    assert e.bias == pytest.approx((0.0, 2.0, 2.0, 0.1, 0.0, 0.05))
    assert (e.force_norm_mean, e.force_norm_std) == pytest.approx((5.0, 0.0))
    assert (e.torque_norm_mean, e.torque_norm_std) == pytest.approx((0.15, 0.05))
    assert e.wrench_norm_mean == pytest.approx((math.sqrt(25.01) + math.sqrt(25.04)) / 2)
    assert e.as_dict()["fy"]["abs_mean"] == pytest.approx(2.0)
    with pytest.raises(MetricError, match=r"\(T, 6\)"):
        wrench_errors(np.zeros((2, 6)), np.zeros((3, 6)))


# ------------------------------------------------------------------------------------------------------------
# Contact line
# ------------------------------------------------------------------------------------------------------------


def _pose(position, rotation: Rotation) -> np.ndarray:
    return np.concatenate([position, rotation.as_quat()])


def test_table_plane_in_the_normalized_frame_maps_to_z_zero() -> None:
    norm = Normalization(scale=8.0, offset=np.array([0.02, -0.01, -0.09]))
    pose = _pose([0.45, 0.05, 0.16], Rotation.from_euler("xyz", [3.0, 0.2, 0.4]))
    n, d = table_plane_normalized(pose, norm)
    rng = np.random.default_rng(0)
    q = rng.uniform(-1, 1, (100, 3))
    q -= (q @ n - d)[:, None] * n  # project onto the plane
    base = normalized_to_base(q, pose, norm)
    assert np.abs(base[:, 2]).max() < 1e-12
    off = normalized_to_base(q + 0.08 * n, pose, norm)  # 0.08 normalized = 1 cm above
    assert np.allclose(off[:, 2], 0.01)


def test_contact_line_of_explicit_points_is_exact() -> None:
    ends = np.array([[0.40, -0.03, 0.0], [0.43, 0.05, 0.0]])
    t = np.random.default_rng(0).uniform(0, 1, 300)
    seg = ends[0] + t[:, None] * (ends[1] - ends[0])
    above = seg + np.array([0.0, 0.0, 0.02]) + np.random.default_rng(1).uniform(-0.05, 0.05, (300, 3))
    above[:, 2] = np.abs(above[:, 2]) + 0.01
    cloud = np.concatenate([ends, seg, above])
    cluster = contact_cluster_from_points(cloud, eps=0.002)
    assert cluster.points.shape[0] == 302
    line = contact_line(cluster.points)
    assert contact_line_error_mm(line, ends) == 0.0
    assert contact_line_error_mm(line[::-1], ends) == 0.0  # endpoints matched the better way round
    shifted = ends + np.array([0.003, -0.004, 0.0])  # 5 mm at both ends
    assert contact_line_error_mm(line, shifted) == pytest.approx(5.0)
    # a flat patch (all points on one plane: the 3-D hull degenerates) and many points (hull path)
    patch = np.random.default_rng(2).uniform([0.3, -0.1, 0.0], [0.5, 0.1, 0.0], (3000, 3))
    patch = np.concatenate([patch, [[0.29, -0.11, 0.0], [0.51, 0.11, 0.0]]])
    assert np.allclose(np.sort(contact_line(patch), axis=0), [[0.29, -0.11, 0.0], [0.51, 0.11, 0.0]])
    with pytest.raises(MetricError, match="2 endpoints"):
        contact_line_error_mm(np.zeros((3, 3)), ends)


def test_contact_line_of_a_synthetic_flat_contact_from_the_sdf() -> None:
    """A box whose bottom face rests on the table, tool frame rotated: the contact line is its diagonal."""
    norm = Normalization(scale=5.0, offset=np.array([0.0, 0.0, 0.12]))
    rot = Rotation.from_euler("xyz", [math.pi, 0.0, 0.3])  # tool pointing down, yawed
    half = np.array([0.04, 0.015, 0.02])  # box half extents in the wrist frame (m)
    centre_w = np.array([0.0, 0.0, 0.12])  # box centre in the wrist frame
    # the box's bottom face (lowest in base after the flip: wrist +z points down) must touch z = 0
    position = np.array([0.5, 0.1, 0.0])
    lowest = (rot.as_matrix() @ (centre_w + np.array([0.0, 0.0, half[2]])))[2]
    position[2] = -lowest - 1e-4  # 0.1 mm penetration: the face is the contact patch
    pose = _pose(position, rot)

    def box_sdf(x: torch.Tensor) -> torch.Tensor:  # normalized frame, exact box SDF
        w = x.double().numpy() / norm.scale + norm.offset
        q = np.abs(w - centre_w) - half
        d = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
        return torch.from_numpy(d * norm.scale).float()

    spacing = 0.004
    cluster = contact_cluster_from_sdf(box_sdf, pose, norm, tolerance=0.0, spacing=spacing)
    assert not cluster.empty and np.abs(cluster.points[:, 2]).max() < 1e-9
    line = contact_line(cluster.points)
    errs = []
    for diagonal in ([[-1, -1, 1], [1, 1, 1]], [[-1, 1, 1], [1, -1, 1]]):  # both are longest: either
        truth = normalized_to_base(norm.apply(centre_w + np.array(diagonal) * half), pose, norm)
        truth[:, 2] = 0.0
        errs.append(contact_line_error_mm(line, truth))
    assert min(errs) < 1e3 * spacing / norm.scale * math.sqrt(2)  # within one plane-grid cell of corners
    assert cluster.min_sdf < 0
    # lifted 1 cm: no contact at tolerance 2 mm, contact again at 15 mm
    lifted = pose.copy()
    lifted[2] += 0.01
    assert contact_cluster_from_sdf(box_sdf, lifted, norm, tolerance=0.002).empty
    assert not contact_cluster_from_sdf(box_sdf, lifted, norm, tolerance=0.015).empty
