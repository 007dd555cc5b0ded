"""Tests of the step processing library (rig.processing): wrench window, registration, segmentation,
normalization, occlusion, and the chain on a simulated scan."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.sim.geometry import look_at, make_transform, rotation_about_axis, transform_points
from rig import messages as m
from rig.errors import RigError
from rig.processing import (
    UNDERFILLED_FRACTION,
    Normalization,
    ProcessingError,
    average_wrench,
    bottom_band_mask,
    cloud_to_wrist,
    cloud_xyz_view,
    normalization_from_nominal,
    occlude_bottom,
    process_scan,
    segment_tool,
    table_up_in_wrist,
    wrench_arrays,
)

T0 = 1_700_000_000_123_456_789  # an epoch time in ns, far beyond float64's exact integers


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


# ------------------------------------------------------------------------------------------------------------
# average_wrench
# ------------------------------------------------------------------------------------------------------------


def test_average_is_mean_of_samples_in_half_open_window() -> None:
    rng = np.random.default_rng(1)
    times = T0 + np.arange(-20, 80, dtype=np.int64) * 1_000_000  # 1 kHz, one sample exactly at start and end
    wrenches = rng.normal(size=(times.size, 6))
    win = average_wrench(times, wrenches, T0, 0.05)
    # t = start .. start + 49 ms; the sample at start + 50 ms belongs to the next window
    assert win.count == 50
    assert (win.first_index, win.last_index) == (20, 69)
    assert win.start_ns == T0 and win.end_ns == T0 + 50_000_000
    np.testing.assert_allclose(win.mean, wrenches[20:70].mean(axis=0), rtol=0, atol=1e-12)
    assert win.rate_hz == pytest.approx(1000.0)
    # the next window starts where this one ended and shares no sample
    nxt = average_wrench(times, wrenches, win.end_ns, 0.02)
    assert nxt.first_index == win.last_index + 1


def test_a_window_short_of_its_rate_is_flagged_underfilled() -> None:
    """Fewer than 80 % of the samples the sensor's rate implies: averaged all the same, but marked."""
    times = T0 + np.arange(0, 100, dtype=np.int64) * 1_000_000  # 1 kHz
    w = np.zeros((times.size, 6))
    full = average_wrench(times, w, T0, 0.05, rate_hz=1000.0)
    assert (full.count, full.expected, full.underfilled) == (50, pytest.approx(50.0), False)
    assert not average_wrench(times, w, T0, 0.05).underfilled, "no rate given: nothing to compare with"
    thin = np.delete(times, np.arange(5, 16))  # 11 of the window's 50 samples lost: 39 = 78 %
    win = average_wrench(thin, np.zeros((thin.size, 6)), T0, 0.05, rate_hz=1000.0)
    assert win.count == 39 and win.underfilled
    edge = np.delete(times, np.arange(5, 15))  # 40 of 50 = exactly 80 %: not under-filled
    assert not average_wrench(edge, np.zeros((edge.size, 6)), T0, 0.05, rate_hz=1000.0).underfilled
    assert UNDERFILLED_FRACTION == 0.8
    with pytest.raises(ProcessingError, match="rate_hz"):
        average_wrench(times, w, T0, 0.05, rate_hz=0.0)


def test_average_matches_brute_force_on_irregular_stamps() -> None:
    rng = np.random.default_rng(2)
    times = np.sort(T0 + rng.integers(0, 200_000_000, size=1400)).astype(np.int64)  # ~7 kHz, jittered
    times[100:103] = times[100]  # duplicate stamps are fine
    wrenches = rng.normal(scale=5.0, size=(times.size, 6))
    start = int(times[300])
    win = average_wrench(times, wrenches, start)
    inside = (times >= start) & (times < start + 50_000_000)
    assert win.count == int(inside.sum())
    np.testing.assert_allclose(win.mean, wrenches[inside].mean(axis=0), rtol=1e-12, atol=1e-12)
    assert win.last_index - win.first_index + 1 == win.count


def test_too_few_samples_says_how_many_and_what_rate() -> None:
    times = T0 + np.arange(0, 20, dtype=np.int64) * 10_000_000  # 100 Hz: 5 samples in 50 ms
    with pytest.raises(ProcessingError, match=r"only 5 wrench sample\(s\).*100 Hz.*min_samples=10"):
        average_wrench(times, np.zeros((20, 6)), T0)
    assert average_wrench(times, np.zeros((20, 6)), T0, min_samples=5).count == 5
    with pytest.raises(ProcessingError, match=r"only 0 .*span"):
        average_wrench(times, np.zeros((20, 6)), T0 + 10**10)
    with pytest.raises(ProcessingError, match="no samples were given"):
        average_wrench(np.zeros(0, dtype=np.int64), np.zeros((0, 6)), T0)
    assert issubclass(ProcessingError, RigError) and issubclass(ProcessingError, ValueError)


@pytest.mark.parametrize(
    ("times", "wrenches", "start", "kwargs", "match"),
    [
        (np.arange(20.0), np.zeros((20, 6)), 0, {}, "integer nanoseconds"),
        (np.arange(20)[::-1].copy(), np.zeros((20, 6)), 0, {}, "non-decreasing"),
        (np.arange(20), np.zeros((19, 6)), 0, {}, "20 timestamps but wrenches has 19"),
        (np.arange(20), np.zeros((20, 3)), 0, {}, r"shape \(N, 6\)"),
        (np.zeros((2, 10), dtype=np.int64), np.zeros((20, 6)), 0, {}, "1-D"),
        (np.arange(20), np.zeros((20, 6)), 0.5, {}, "start_ns must be an integer"),
        (np.arange(20), np.zeros((20, 6)), 0, {"window_s": 0.0}, "window_s"),
        (np.arange(20), np.zeros((20, 6)), 0, {"window_s": float("nan")}, "window_s"),
        (np.arange(20), np.zeros((20, 6)), 0, {"min_samples": 0}, "min_samples"),
    ],
)
def test_average_bad_input(times, wrenches, start, kwargs, match) -> None:
    with pytest.raises(ProcessingError, match=match):
        average_wrench(times, wrenches, start, **kwargs)


def test_nan_wrench_in_window_is_an_error() -> None:
    times = np.arange(100, dtype=np.int64) * 1_000_000
    w = np.zeros((100, 6))
    w[80, 2] = np.nan  # outside the window: fine
    assert average_wrench(times, w, 0).count == 50
    w[10, 2] = np.nan
    with pytest.raises(ProcessingError, match="NaN"):
        average_wrench(times, w, 0)


def test_wrench_arrays_from_messages_sorted_by_stamp() -> None:
    stamps = [T0 + 3000, T0 + 1000, T0 + 2000, T0 + 1000]
    samples = [
        m.WrenchSample(header=m.Header.now("ft", s), wrench=m.Wrench.from_array([i, 0, 0, 0, 0, -i]))
        for i, s in enumerate(stamps)
    ]
    t, w = wrench_arrays(samples)
    assert t.dtype == np.int64 and t.tolist() == sorted(stamps)
    assert w[:, 0].tolist() == [1.0, 3.0, 2.0, 0.0]  # stable: equal stamps keep arrival order
    np.testing.assert_array_equal(w[:, 5], -w[:, 0])
    with pytest.raises(ProcessingError, match=r"not a rig\.messages\.WrenchSample"):
        wrench_arrays([object()])


# ------------------------------------------------------------------------------------------------------------
# cloud_to_wrist
# ------------------------------------------------------------------------------------------------------------


def _frames() -> tuple[np.ndarray, np.ndarray]:
    T_base_camera = look_at([1.4, 0.4, 0.7], [0.5, 0.0, 0.1])
    T_base_wrist = make_transform(
        rotation_about_axis([0.3, -0.2, 1.0], 2.1) @ rotation_about_axis([1.0, 0.0, 0.0], math.pi),
        [0.45, -0.05, 0.3],
    )
    return T_base_camera, T_base_wrist


def test_cloud_to_wrist_known_transform_drops_missing_returns() -> None:
    rng = np.random.default_rng(3)
    T_bc, T_bw = _frames()
    p_base = rng.uniform([0.3, -0.2, 0.0], [0.7, 0.2, 0.4], size=(12, 10, 3))
    p_cam = transform_points(_inv(T_bc), p_base).astype(np.float32)
    missing = rng.random((12, 10)) < 0.3
    p_cam[missing] = np.nan
    p_cam[0, 0, 1] = np.nan  # a single NaN coordinate is a missing point too
    missing[0, 0] = True
    out = cloud_to_wrist(p_cam, T_bc, T_bw)
    assert out.shape == (int((~missing).sum()), 3) and out.dtype == np.float32
    expected = transform_points(_inv(T_bw), p_base[~missing])  # row-major order kept
    np.testing.assert_allclose(out, expected, atol=2e-6)
    # unorganized input, float64 input: same result
    np.testing.assert_allclose(cloud_to_wrist(p_cam.reshape(-1, 3).astype(np.float64), T_bc, T_bw), out)


def test_cloud_to_wrist_crop_is_the_box_of_the_full_result() -> None:
    rng = np.random.default_rng(4)
    T_bc, T_bw = _frames()
    p_cam = rng.uniform([-0.3, -0.3, 0.8], [0.3, 0.3, 1.6], size=(5000, 3)).astype(np.float32)
    p_cam[::7] = np.nan
    full = cloud_to_wrist(p_cam, T_bc, T_bw)
    lo, hi = full.mean(axis=0) - 0.1003, full.mean(axis=0) + 0.0801
    cropped = cloud_to_wrist(p_cam, T_bc, T_bw, crop_box_wrist=(lo, hi))
    inside = ((full >= lo) & (full <= hi)).all(axis=1)
    near_face = (np.minimum(np.abs(full - lo), np.abs(full - hi)) < 1e-6).any(axis=1)
    assert not near_face.any()  # so float32 rounding cannot move a point across a face
    assert 50 < cropped.shape[0] == int(inside.sum()) < full.shape[0]
    np.testing.assert_allclose(cropped, full[inside], atol=2e-6)


def test_cloud_xyz_view_of_a_message() -> None:
    rng = np.random.default_rng(5)
    xyz = rng.normal(size=(4, 6, 3)).astype(np.float32)
    xyz[1, 2] = np.nan
    cloud = m.decode(
        m.PointCloud2,
        m.encode(m.PointCloud2.from_arrays(m.Header.now("cam"), xyz, normal=xyz, confidence=xyz[..., 0])),
    )
    v = cloud_xyz_view(cloud)
    np.testing.assert_array_equal(v, cloud.xyz())
    assert not v.flags.writeable
    bad = m.PointCloud2.from_arrays(m.Header.now("cam"), xyz)
    bad.fields = [f for f in bad.fields if f.name != "z"]
    with pytest.raises(ProcessingError, match="float32 x, y, z"):
        cloud_xyz_view(bad)
    with pytest.raises(ProcessingError, match="PointCloud2"):
        cloud_xyz_view(xyz)


@pytest.mark.parametrize(
    ("xyz", "T_bc", "T_bw", "kwargs", "match"),
    [
        (np.zeros((5, 4)), np.eye(4), np.eye(4), {}, r"shape \(N, 3\) or \(H, W, 3\)"),
        (np.zeros((5, 3), dtype=np.int32), np.eye(4), np.eye(4), {}, "floating point"),
        (np.zeros((5, 3)), np.eye(3), np.eye(4), {}, "T_base_camera must be a 4x4"),
        (np.zeros((5, 3)), np.eye(4), 2.0 * np.eye(4), {}, "T_base_wrist is not a rigid transform"),
        (np.zeros((5, 3)), np.diag([1.0, 1.0, -1.0, 1.0]), np.eye(4), {}, "not a rigid"),
        (np.zeros((5, 3)), np.full((4, 4), np.nan), np.eye(4), {}, "NaN"),
        (np.zeros((5, 3)), np.eye(4), np.eye(4), {"crop_box_wrist": ([0, 0, 0], [1, -1, 1])}, "min < max"),
        (np.zeros((5, 3)), np.eye(4), np.eye(4), {"crop_box_wrist": [0, 0, 0]}, "pair"),
    ],
)
def test_cloud_to_wrist_bad_input(xyz, T_bc, T_bw, kwargs, match) -> None:
    with pytest.raises(ProcessingError, match=match):
        cloud_to_wrist(xyz, T_bc, T_bw, **kwargs)


# ------------------------------------------------------------------------------------------------------------
# segment_tool on a synthetic scene
# ------------------------------------------------------------------------------------------------------------

BOX_HALF = np.array([0.03, 0.01, 0.075])  # the 'tool': 60 x 20 x 150 mm, wrist frame
BOX_CENTRE = np.array([0.0, 0.0, 0.125])  # from 50 mm to 200 mm along the wrist z axis


def _box_sdf(p: np.ndarray) -> np.ndarray:
    q = np.abs(p - BOX_CENTRE) - BOX_HALF
    return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)


def _box_surface(rng: np.random.Generator, n: int) -> np.ndarray:
    """Area-uniform samples of the box's six faces (wrist frame)."""
    h = BOX_HALF
    areas = np.array([h[1] * h[2], h[0] * h[2], h[0] * h[1]]).repeat(2)
    face = rng.choice(6, size=n, p=areas / areas.sum())
    u = rng.uniform(-1.0, 1.0, size=(n, 3)) * h
    axis = face // 2
    u[np.arange(n), axis] = np.where(face % 2 == 0, -1.0, 1.0) * h[axis]
    return u + BOX_CENTRE


def _scene(table_z: float = 0.0, clearance: float = 0.012, seed: int = 0) -> dict:
    """A box 'tool' at the wrist, tilted, its lowest corner ``clearance`` above a noisy table at
    ``table_z``, plus uniform outliers in the crop box; all in the wrist frame."""
    rng = np.random.default_rng(seed)
    R = rotation_about_axis([0.0, 0.0, 1.0], 0.4) @ rotation_about_axis([1.0, 0.0, 0.0], math.pi + 0.5)
    T_bw = make_transform(R, [0.5, 0.0, 0.0])
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * BOX_HALF + BOX_CENTRE
    T_bw[2, 3] = -transform_points(T_bw, corners)[:, 2].min() + clearance
    tool = _box_surface(rng, 20000) + rng.normal(scale=0.0002, size=(20000, 3))
    tip = transform_points(T_bw, BOX_CENTRE[None])[0]
    table_b = np.column_stack(
        [
            rng.uniform(tip[0] - 0.25, tip[0] + 0.25, 40000),
            rng.uniform(tip[1] - 0.25, tip[1] + 0.25, 40000),
            table_z + rng.normal(scale=0.0002, size=40000),
        ]
    )
    table = transform_points(_inv(T_bw), table_b)
    lo, hi = BOX_CENTRE - BOX_HALF.max() - 0.03, BOX_CENTRE + BOX_HALF.max() + 0.03
    outliers = rng.uniform(lo, hi, size=(150, 3))
    outliers = outliers[np.abs(_box_sdf(outliers)) > 0.01]
    pts = np.vstack([tool, table, outliers])
    T_bc = look_at(tip + np.array([0.9, 0.3, 0.6]), tip)
    return {
        "points": pts[rng.permutation(len(pts))],
        "T_bw": T_bw,
        "T_bc": T_bc,
        "box": (lo, hi),
        "n_outliers": len(outliers),
    }


def _check_tool(seg, sc: dict, min_height: float) -> None:
    p, n = seg.points, seg.normals
    assert p.shape[0] > 1000 and n.shape == p.shape
    # every kept point is on the tool (voxel averaging moves points by well under 1.5 mm)
    assert np.abs(_box_sdf(p)).max() < 0.0015
    # no table: nothing near or below the table
    assert transform_points(sc["T_bw"], p)[:, 2].min() >= min_height
    # the whole tool is kept: its extent matches the box's within a few mm
    np.testing.assert_allclose(p.min(axis=0), BOX_CENTRE - BOX_HALF, atol=0.003)
    np.testing.assert_allclose(p.max(axis=0), BOX_CENTRE + BOX_HALF, atol=0.003)
    # unit normals facing the camera
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
    cam = (_inv(sc["T_bw"]) @ sc["T_bc"])[:3, 3]
    assert (np.einsum("ij,ij->i", n, cam - p) > 0.0).all()


def test_segmentation_keeps_tool_drops_table_and_outliers() -> None:
    sc = _scene()
    seg = segment_tool(sc["points"], sc["T_bw"], sc["box"], T_base_camera=sc["T_bc"])
    _check_tool(seg, sc, min_height=0.002)
    s = seg.stats
    assert s.n_input == sc["points"].shape[0]
    assert s.n_input > s.n_cropped > s.n_above_table >= s.n_downsampled >= s.n_cluster >= s.n_output
    assert s.n_cropped - s.n_above_table > 2000  # the table under the tool was cut by height
    assert s.n_downsampled - s.n_cluster > 0  # the outliers were not in the tool's cluster
    assert s.plane is None  # nothing of the table was left for RANSAC
    assert set(s.timings_s) >= {"crop", "table_height", "downsample", "cluster", "outliers", "normals"}
    assert s.as_dict()["n_output"] == s.n_output


def test_segmentation_ransac_removes_a_table_the_height_cut_missed() -> None:
    # The tool touches the real table, which is 4 mm above where the config says (z = 0): the height cut
    # misses the table, and DBSCAN alone joins the table and the tool into one cluster.
    sc = _scene(table_z=0.004, clearance=0.004)
    seg_off = segment_tool(sc["points"], sc["T_bw"], sc["box"], T_base_camera=sc["T_bc"], plane_ransac=False)
    assert seg_off.stats.plane_note == "plane search off"
    assert np.abs(_box_sdf(seg_off.points)).max() > 0.01  # table points kept with the tool
    seg = segment_tool(sc["points"], sc["T_bw"], sc["box"], T_base_camera=sc["T_bc"])
    s = seg.stats
    assert s.plane is not None and "table plane removed" in s.plane_note, s.plane_note
    normal = np.array(s.plane[:3])
    assert normal @ table_up_in_wrist(sc["T_bw"]) > math.cos(math.radians(1.0))
    assert s.n_plane_removed > 500
    p = seg.points
    assert np.abs(_box_sdf(p)).max() < 0.0015  # only the tool is left
    assert transform_points(sc["T_bw"], p)[:, 2].min() >= 0.004 + 0.002 - 0.0005  # margin above the plane
    np.testing.assert_allclose(p.max(axis=0), BOX_CENTRE + BOX_HALF, atol=0.003)  # the tool is still whole
    # repeatable, although open3d's RANSAC is not on its own
    again = segment_tool(sc["points"], sc["T_bw"], sc["box"], T_base_camera=sc["T_bc"])
    assert again.stats.plane == s.plane
    np.testing.assert_array_equal(again.points, p)
    np.testing.assert_array_equal(again.normals, seg.normals)


def test_segmentation_ransac_leaves_a_tilted_blade_alone() -> None:
    sc = _scene(clearance=0.004)  # the tool's tip is in the plane search band
    seg = segment_tool(sc["points"], sc["T_bw"], sc["box"], T_base_camera=sc["T_bc"], plane_min_points=20)
    assert seg.stats.plane is None and "plane kept" in seg.stats.plane_note
    assert np.abs(_box_sdf(seg.points)).max() < 0.0015


def test_segmentation_tool_not_in_view() -> None:
    sc = _scene()
    elsewhere = (np.array([1.0, 1.0, 1.0]), np.array([1.2, 1.2, 1.2]))
    with pytest.raises(ProcessingError, match=r"crop box.*is the tool in the scanner's view"):
        segment_tool(sc["points"], sc["T_bw"], elsewhere, T_base_camera=sc["T_bc"])
    table_only = sc["points"][transform_points(sc["T_bw"], sc["points"])[:, 2] < 0.001]
    with pytest.raises(ProcessingError, match="removing the table"):
        segment_tool(table_only, sc["T_bw"], sc["box"], T_base_camera=sc["T_bc"])
    # an object 150 mm to the side of the tool axis is not taken for the tool
    far = sc["points"][np.abs(_box_sdf(sc["points"])) < 0.001] + [0.15, 0.0, 0.0]
    with pytest.raises(ProcessingError, match=r"within 0\.05 m of the tool axis"):
        segment_tool(far, sc["T_bw"], (far.min(0) - 0.01, far.max(0) + 0.01), T_base_camera=sc["T_bc"])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"voxel": 0.0}, "voxel"),
        ({"table_margin": -0.001}, "table_margin"),
        ({"cluster_min_points": 0}, "cluster_min_points"),
        ({"tool_axis": (0.0, 0.0, 0.0)}, "tool_axis"),
        ({"outlier_std_ratio": float("inf")}, "outlier_std_ratio"),
        ({"plane_max_tilt_deg": "10"}, "plane_max_tilt_deg"),
        ({"T_base_camera": np.eye(3)}, "T_base_camera"),
    ],
)
def test_segmentation_bad_arguments(kwargs, match) -> None:
    sc = _scene()
    args = {"T_base_camera": sc["T_bc"], **kwargs}
    with pytest.raises(ProcessingError, match=match):
        segment_tool(sc["points"][:2000], sc["T_bw"], sc["box"], **args)


def test_segmentation_bad_points() -> None:
    with pytest.raises(ProcessingError, match=r"shape \(N, 3\)"):
        segment_tool(np.zeros((10, 2)), np.eye(4), ([0, 0, 0], [1, 1, 1]), T_base_camera=np.eye(4))


# ------------------------------------------------------------------------------------------------------------
# normalization
# ------------------------------------------------------------------------------------------------------------


def _spatula_like(rng: np.random.Generator, n: int = 6000) -> np.ndarray:
    """A 205 mm tool along the wrist z axis, 70 mm wide, 24 mm thick (the sim spatula_2's bounding box)."""
    lo, hi = np.array([-0.035, -0.012, 0.048]), np.array([0.035, 0.012, 0.253])
    return rng.uniform(lo, hi, size=(n, 3))


def test_normalization_fits_nominal_with_margin_and_a_2cm_deflection() -> None:
    rng = np.random.default_rng(6)
    nominal = _spatula_like(rng)
    norm = normalization_from_nominal(nominal)
    lo, hi = nominal.min(axis=0), nominal.max(axis=0)
    np.testing.assert_allclose(norm.offset, (lo + hi) / 2)
    h = (hi - lo).max() / 2
    assert norm.scale == pytest.approx(1.0 / (h + 0.025))
    q = norm.apply(nominal)
    assert np.abs(q).max() == pytest.approx(h / (h + 0.025))  # ~0.80: the margin is room left
    assert np.abs(q).max() < 0.81
    # bend the blade (the far 90 mm) by up to 20 mm sideways, as the most compliant spatula does
    s = np.clip((nominal[:, 2] - 0.163) / 0.09, 0.0, None)
    deformed = nominal + np.column_stack([np.zeros_like(s), 0.02 * s**2, -0.004 * s**2])
    assert norm.inside(norm.apply(deformed)).all()
    # the guarantee: anything within the margin of the nominal box, on every axis, stays inside
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
    padded = (lo - 0.025) + corners * (hi - lo + 0.05)
    assert np.abs(norm.apply(padded)).max() <= 1.0 + 1e-12
    # box_wrist is the cube that maps to [-1, 1]^3
    blo, bhi = norm.box_wrist()
    np.testing.assert_allclose(norm.apply(np.vstack([blo, bhi])), [[-1, -1, -1], [1, 1, 1]], atol=1e-12)


def test_normalization_round_trip_and_record() -> None:
    rng = np.random.default_rng(7)
    norm = normalization_from_nominal(_spatula_like(rng), margin=0.01)
    p = rng.normal(scale=0.1, size=(100, 3))
    np.testing.assert_allclose(norm.invert(norm.apply(p)), p, atol=1e-15)
    np.testing.assert_allclose(norm.apply(norm.invert(p)), p, atol=1e-13)
    again = Normalization.from_dict(norm.as_dict())
    assert again.scale == norm.scale and np.array_equal(again.offset, norm.offset)
    np.testing.assert_array_equal(norm.apply(np.float32(p)), norm.apply(np.float32(p).astype(np.float64)))


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: Normalization(0.0, np.zeros(3)), "scale"),
        (lambda: Normalization(-2.0, np.zeros(3)), "scale"),
        (lambda: Normalization(1.0, [0.0, np.nan, 0.0]), "offset"),
        (lambda: Normalization(1.0, [0.0, 0.0]), "offset"),
        (lambda: Normalization.from_dict({"scale": 1.0}), "'scale' and 'offset'"),
        (lambda: normalization_from_nominal(np.zeros((3, 3)) + 1.0), "at least 4"),
        (lambda: normalization_from_nominal(np.ones((10, 3))), "all at one point"),
        (lambda: normalization_from_nominal(np.full((10, 3), np.nan)), "NaN"),
        (lambda: normalization_from_nominal(np.eye(5)[:, :3], margin=-0.01), "margin"),
        (lambda: Normalization(1.0, np.zeros(3)).apply(np.zeros((4, 2))), r"shape \(N, 3\)"),
    ],
)
def test_normalization_bad_input(call, match) -> None:
    with pytest.raises(ProcessingError, match=match):
        call()


# ------------------------------------------------------------------------------------------------------------
# occlusion
# ------------------------------------------------------------------------------------------------------------


def test_occlusion_removes_exactly_the_bottom_band() -> None:
    z = np.arange(101) / 100.0
    line = np.column_stack([np.zeros(101), np.zeros(101), z])
    kept = occlude_bottom(line, 0.15, axis=(0.0, 0.0, 1.0))  # up = +z: bottom is z < 0.15
    assert kept.shape[0] == 101 - 15 and kept[:, 2].min() == pytest.approx(0.15)
    # default: height along the tool axis in the wrist frame; the bottom is the tip (largest wrist z)
    rng = np.random.default_rng(8)
    p = _spatula_like(rng)
    band = bottom_band_mask(p)
    zmin, zmax = p[:, 2].min(), p[:, 2].max()
    np.testing.assert_array_equal(band, p[:, 2] > zmax - 0.15 * (zmax - zmin))
    kept = occlude_bottom(p)
    assert kept.shape[0] == int((~band).sum()) and kept[:, 2].max() <= zmax - 0.15 * (zmax - zmin)
    assert 0.12 < band.mean() < 0.18
    # any axis, e.g. the table normal in the wrist frame, and a reference cloud for the height
    T_bw = make_transform(rotation_about_axis([1.0, 0.0, 0.0], math.pi + 0.8), [0.5, 0.0, 0.3])
    up = table_up_in_wrist(T_bw)
    s = p @ up
    np.testing.assert_array_equal(bottom_band_mask(p, 0.3, up), s < s.min() + 0.3 * (s.max() - s.min()))
    part = p[s > np.median(s)]
    by_ref = bottom_band_mask(part, 0.15, up, reference=p)
    np.testing.assert_array_equal(by_ref, part @ up < s.min() + 0.15 * (s.max() - s.min()))
    # normalization (translate + positive scale) does not change which points are occluded
    norm = normalization_from_nominal(p)
    np.testing.assert_array_equal(bottom_band_mask(norm.apply(p)), band)
    assert occlude_bottom(p, 0.0).shape == p.shape


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"fraction": 1.0}, r"\[0, 1\)"),
        ({"fraction": -0.1}, r"\[0, 1\)"),
        ({"fraction": "0.15"}, "number"),
        ({"axis": (0.0, 0.0, 0.0)}, "non-zero"),
        ({"axis": (0.0, 1.0)}, "3 finite"),
        ({"reference": np.zeros((0, 3))}, "at least 1"),
    ],
)
def test_occlusion_bad_input(kwargs, match) -> None:
    with pytest.raises(ProcessingError, match=match):
        occlude_bottom(np.random.default_rng(0).normal(size=(10, 3)), **kwargs)


# ------------------------------------------------------------------------------------------------------------
# the chain on a simulated scan
# ------------------------------------------------------------------------------------------------------------


def test_process_scan_on_a_sim_scan() -> None:
    from scipy.spatial import cKDTree

    from drivers.sim.scanner import Scanner, default_camera_pose
    from drivers.sim.world import SpatulaWorld, touch_pose

    world = SpatulaWorld("spatula_2", n_truth_points=20000)
    T_bw = touch_pose(world)
    T_bw[2, 3] -= 0.004
    state = world.solve(T_bw)
    assert state.contact_kind != "none"
    T_bc = default_camera_pose()
    scan = Scanner(T_base_camera=T_bc).scan(world.scene_meshes())
    cloud = m.PointCloud2.from_arrays(m.Header.now("scanner"), scan.xyz_mm * np.float32(1e-3))
    norm = normalization_from_nominal(world.nominal_points_wrist()[0])
    res = process_scan(cloud_xyz_view(cloud), T_bc, T_bw, norm.box_wrist(), normalization=norm)
    seg = res.segmentation
    assert seg.points.shape[0] > 200
    d, _ = cKDTree(world.truth().points_wrist).query(seg.points)
    assert np.median(d) < 0.001 and d.max() < 0.003  # on the deformed tool, not on the table
    assert transform_points(T_bw, seg.points)[:, 2].min() >= 0.002
    assert norm.inside(res.normalized).all()
    np.testing.assert_allclose(norm.invert(res.normalized), seg.points, atol=1e-12)
    assert {"transform", "crop", "cluster", "normals", "normalize", "total"} <= set(res.timings_s)
    # a crop box larger than the normalization's box lets points fall outside [-1, 1]^3: refused
    big = (norm.box_wrist()[0] - 0.2, norm.box_wrist()[1] + 0.2)
    tight = Normalization(norm.scale * 3.0, norm.offset)
    with pytest.raises(ProcessingError, match=r"outside \[-1, 1\]\^3"):
        process_scan(cloud_xyz_view(cloud), T_bc, T_bw, big, normalization=tight)


def test_nominal_merge_keeps_both_faces_of_a_blade_thinner_than_a_voxel() -> None:
    """The nominal scan's merge: a 0.4 mm blade seen from both sides (more often from one, as a real scan
    is) keeps both faces, each with its own outward normals, after a 1.5 mm voxel downsample."""
    from protocols.nominal_scan import NominalScan

    rng = np.random.default_rng(0)

    def face(n: int, y: float, ny: float) -> tuple[np.ndarray, np.ndarray]:
        p = np.column_stack([rng.uniform(-0.02, 0.02, n), np.full(n, y), rng.uniform(0.1, 0.2, n)])
        return p, np.tile([0.0, ny, 0.0], (n, 1))

    proto = NominalScan.__new__(NominalScan)
    proto.params = NominalScan.Params(voxel_m=0.0015)
    front, back = face(6000, -0.0002, -1.0), face(800, 0.0002, 1.0)
    proto.views = [front[0], back[0]]
    proto.view_normals = [front[1], back[1]]
    pts, nrm = proto.merged()
    plus = nrm[:, 1] > 0.9
    minus = nrm[:, 1] < -0.9
    assert plus.sum() > 200 and minus.sum() > 200  # a plain voxel average keeps almost none of the back
    assert np.all(pts[plus, 1] > 0) and np.all(pts[minus, 1] < 0)
    assert plus.sum() + minus.sum() >= 0.95 * len(pts)
