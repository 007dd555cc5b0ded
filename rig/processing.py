"""Step processing: what a protocol does with one step's raw measurements before it records the step.

The paper (VIRDO++, Experiments, "Spatula Manipulation Dataset"): "Wrench measurements are averaged over
0.05 [s] and the point cloud is registered to the wrist frame. [...] P is then the result of segmenting
the object pointcloud and normalizing the scale into a bounding box of size 2x2x2 centered around
(0,0,0). The test dataset point clouds P contain occlusions at the bottom 0.15 x spatula-height". Each
piece is one function here, with its own tests; :func:`process_scan` chains the cloud stages of a step.

Frames and units (the project's conventions): SI units; clouds arrive in metres in the camera frame,
organized (H, W, 3) with NaN where the scanner saw nothing; ``T_base_camera`` is the rig config's
``frames.camera_to_base``; ``T_base_wrist`` is the arm's ``ArmState.pose`` (the flange); the table top is
z = 0 in the base frame. A transform ``T_a_b`` maps frame-``b`` coordinates into frame ``a``.

Functions:

======================================  ================================================================
:func:`average_wrench`                  mean of the raw F/T samples in a half-open time window
:func:`wrench_arrays`                   (times, wrenches) arrays from ``WrenchSample`` messages
:func:`cloud_xyz_view`                  zero-copy (N, 3) view of a ``PointCloud2``'s xyz
:func:`cloud_to_wrist`                  drop missing points, camera frame -> wrist frame (optionally crop)
:func:`segment_tool`                    crop, remove the table, keep the tool's cluster, clean, normals
:func:`process_scan`                    :func:`cloud_to_wrist` + :func:`segment_tool` (+ normalization)
:class:`Normalization`                  the per-object map of wrist-frame metres into [-1, 1]^3
:func:`normalization_from_nominal`      that map, from the object's nominal scan
:func:`occlude_bottom`                  the paper's artificial occlusion of the bottom 15 % of the tool
:func:`bottom_band_mask`                which points that occlusion removes (to drop normals with them)
======================================  ================================================================

Errors are :class:`ProcessingError` (a :class:`~rig.errors.RigError` and a ``ValueError``): bad input, and
data that cannot be processed (too few wrench samples, no tool in view); the message says what was found
and what to check.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rig.errors import RigError

__all__ = [
    "DEFAULT_NORMALIZATION_MARGIN_M",
    "DEFAULT_OCCLUSION_FRACTION",
    "DEFAULT_WRENCH_WINDOW_S",
    "TOOL_UP_WRIST",
    "UNDERFILLED_FRACTION",
    "Normalization",
    "ProcessedScan",
    "ProcessingError",
    "Segmentation",
    "SegmentationStats",
    "WrenchWindow",
    "average_wrench",
    "bottom_band_mask",
    "cloud_to_wrist",
    "cloud_xyz_view",
    "normalization_from_nominal",
    "occlude_bottom",
    "process_scan",
    "segment_tool",
    "table_up_in_wrist",
    "wrench_arrays",
]

#: The paper's wrench averaging window (s).
DEFAULT_WRENCH_WINDOW_S = 0.05
#: A wrench window holding fewer than this fraction of the samples its length and the sensor's rate imply is
#: *under-filled*: averaged all the same, but flagged (``StepRecord.flags`` gets
#: :data:`rig.messages.STEP_FLAG_WRENCH_UNDERFILLED`) so training can leave the step out.
UNDERFILLED_FRACTION = 0.8
#: Room left around the nominal shape by :func:`normalization_from_nominal` (m); see there.
DEFAULT_NORMALIZATION_MARGIN_M = 0.025
#: The paper's test-time occlusion: the bottom 15 % of the tool's height.
DEFAULT_OCCLUSION_FRACTION = 0.15


class ProcessingError(RigError, ValueError):
    """Step processing got bad input, or data it cannot process (too few samples, no tool in view)."""


# ------------------------------------------------------------------------------------------------------------
# Input checks
# ------------------------------------------------------------------------------------------------------------


def _transform(T: Any, name: str, tol: float = 1e-6) -> np.ndarray:
    """``T`` as a float64 (4, 4) rigid transform, or a ProcessingError naming ``name``."""
    try:
        arr = np.array(T, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ProcessingError(f"{name} must be a 4x4 numeric transform, got {type(T).__name__}") from err
    if arr.shape != (4, 4):
        raise ProcessingError(f"{name} must be a 4x4 homogeneous transform, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ProcessingError(f"{name} contains NaN or infinite entries")
    R = arr[:3, :3]
    ortho = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if ortho > tol or abs(det - 1.0) > tol or np.abs(arr[3] - [0.0, 0.0, 0.0, 1.0]).max() > tol:
        raise ProcessingError(
            f"{name} is not a rigid transform (R^T R - I max {ortho:.2e}, det R {det:.6f}, last row "
            f"{arr[3].tolist()}); it must be [[R, t], [0, 0, 0, 1]] with R a proper rotation"
        )
    return arr


def _rigid_inverse(T: np.ndarray) -> np.ndarray:
    inv = np.eye(4)
    inv[:3, :3] = T[:3, :3].T
    inv[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return inv


def _points(points: Any, name: str, *, finite: bool = True, min_count: int = 0) -> np.ndarray:
    """``points`` as an (N, 3) float array (float32 kept, anything else float64)."""
    try:
        arr = np.asarray(points)
    except (TypeError, ValueError) as err:
        raise ProcessingError(f"{name} must be an (N, 3) array of points") from err
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ProcessingError(f"{name} must have shape (N, 3), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise ProcessingError(f"{name} must hold real numbers, got dtype {arr.dtype}")
    if arr.dtype != np.float32:
        arr = arr.astype(np.float64, copy=False)
    if finite and not np.isfinite(arr).all():
        bad = int((~np.isfinite(arr).all(axis=1)).sum())
        raise ProcessingError(
            f"{name} has {bad} point(s) with NaN or infinite coordinates; drop missing returns first "
            f"(cloud_to_wrist does)"
        )
    if arr.shape[0] < min_count:
        raise ProcessingError(f"{name} has {arr.shape[0]} point(s); at least {min_count} are needed")
    return arr


def _vector3(v: Any, name: str, *, unit: bool = False) -> np.ndarray:
    try:
        arr = np.array(v, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as err:
        raise ProcessingError(f"{name} must be 3 numbers, got {v!r}") from err
    if arr.shape != (3,) or not np.isfinite(arr).all():
        raise ProcessingError(f"{name} must be 3 finite numbers, got {v!r}")
    if unit:
        n = float(np.linalg.norm(arr))
        if n < 1e-12:
            raise ProcessingError(f"{name} must be a non-zero direction, got {v!r}")
        arr = arr / n
    return arr


def _box(box: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        lo, hi = box
    except (TypeError, ValueError) as err:
        raise ProcessingError(f"{name} must be a pair (min_xyz, max_xyz), got {box!r}") from err
    lo, hi = _vector3(lo, f"{name} min"), _vector3(hi, f"{name} max")
    if not (lo < hi).all():
        raise ProcessingError(f"{name} must have min < max on every axis, got min {lo} max {hi}")
    return lo, hi


def _positive(value: Any, name: str, *, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ProcessingError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v < 0.0 or (v == 0.0 and not allow_zero):
        raise ProcessingError(f"{name} must be {'>= 0' if allow_zero else '> 0'} and finite, got {value!r}")
    return v


def _count(value: Any, name: str, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ProcessingError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


# ------------------------------------------------------------------------------------------------------------
# Wrench averaging
# ------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WrenchWindow:
    """The wrench of one step: the mean of the raw samples with ``start_ns <= t < end_ns``.

    Attributes:
        mean: (6,) float64 mean ``[Fx, Fy, Fz, Tx, Ty, Tz]`` (N, N*m, the samples' frame).
        count: how many samples fell in the window.
        start_ns, end_ns: the half-open window ``[start_ns, end_ns)`` (ns, the samples' clock).
        first_index, last_index: the first and last (inclusive) indices of the averaged samples in the
            arrays given to :func:`average_wrench`; ``count == last_index - first_index + 1``.
        expected: the samples the sensor's rate implies for the window (``rate_hz * window_s``), or None
            when the rate was not given.
    """

    mean: np.ndarray
    count: int
    start_ns: int
    end_ns: int
    first_index: int
    last_index: int
    expected: float | None = None

    @property
    def window_s(self) -> float:
        return (self.end_ns - self.start_ns) * 1e-9

    @property
    def rate_hz(self) -> float:
        """The sample rate the window saw (count / window length)."""
        return self.count / self.window_s

    @property
    def underfilled(self) -> bool:
        """Fewer than :data:`UNDERFILLED_FRACTION` of the :attr:`expected` samples (False without a rate)."""
        return self.expected is not None and self.count < UNDERFILLED_FRACTION * self.expected


def average_wrench(
    times_ns: np.ndarray,
    wrenches: np.ndarray,
    start_ns: int,
    window_s: float = DEFAULT_WRENCH_WINDOW_S,
    *,
    min_samples: int = 10,
    rate_hz: float | None = None,
) -> WrenchWindow:
    """Average the raw F/T samples whose timestamps fall in ``[start_ns, start_ns + window_s)``.

    The window is half-open: a sample stamped exactly ``start_ns`` is in, one stamped exactly at the end
    is out (it belongs to the next window), so back-to-back windows never share a sample. The end is
    ``start_ns + round(window_s * 1e9)``.

    Args:
        times_ns: (N,) integer sample timestamps in nanoseconds (the device time of each sample),
            non-decreasing (sort a reordered stream first; :func:`wrench_arrays` does).
        wrenches: (N, 6) ``[Fx, Fy, Fz, Tx, Ty, Tz]`` per sample.
        start_ns: window start (ns, same clock), e.g. the time the arm reported it had settled.
        window_s: window length in seconds (the paper's 0.05 s by default).
        min_samples: fewer samples than this in the window is an error (a stalled or slow F/T stream).
        rate_hz: the sensor's sample rate, if known: the result's ``expected`` is ``rate_hz * window_s``
            and ``underfilled`` tells whether fewer than :data:`UNDERFILLED_FRACTION` of that arrived.

    Raises:
        ProcessingError: bad arrays, or fewer than ``min_samples`` samples in the window; the message gives
            the count, the rate it implies and where the samples given actually lie.
    """
    t = np.asarray(times_ns)
    if t.ndim != 1:
        raise ProcessingError(f"times_ns must be a 1-D array of timestamps, got shape {t.shape}")
    if t.size and not np.issubdtype(t.dtype, np.integer):
        raise ProcessingError(
            f"times_ns must be integer nanoseconds (dtype int64), got {t.dtype}: float64 cannot hold "
            f"epoch nanoseconds exactly"
        )
    t = t.astype(np.int64, copy=False)
    w = np.asarray(wrenches, dtype=np.float64) if np.asarray(wrenches).size else np.zeros((0, 6))
    if w.ndim != 2 or w.shape[1] != 6:
        raise ProcessingError(f"wrenches must have shape (N, 6) [Fx, Fy, Fz, Tx, Ty, Tz], got {w.shape}")
    if w.shape[0] != t.shape[0]:
        raise ProcessingError(f"times_ns has {t.shape[0]} timestamps but wrenches has {w.shape[0]} rows")
    if t.size > 1:
        back = np.flatnonzero(np.diff(t) < 0)
        if back.size:
            i = int(back[0])
            raise ProcessingError(
                f"times_ns must be non-decreasing, but sample {i + 1} ({int(t[i + 1])} ns) is earlier than "
                f"sample {i} ({int(t[i])} ns); sort the samples by timestamp first (wrench_arrays does)"
            )
    if isinstance(start_ns, bool) or not isinstance(start_ns, int | np.integer):
        raise ProcessingError(f"start_ns must be an integer number of nanoseconds, got {start_ns!r}")
    window = _positive(window_s, "window_s")
    min_samples = _count(min_samples, "min_samples")
    expected = None if rate_hz is None else _positive(rate_hz, "rate_hz") * window
    start = int(start_ns)
    end = start + round(window * 1e9)
    if end <= start:
        raise ProcessingError(f"window_s={window_s!r} is shorter than one nanosecond")

    i0 = int(np.searchsorted(t, start, side="left"))
    i1 = int(np.searchsorted(t, end, side="left"))
    count = i1 - i0
    if count < min_samples:
        if t.size:
            span = (
                f"the {t.size} samples given span {(int(t[0]) - start) * 1e-6:+.1f} ms to "
                f"{(int(t[-1]) - start) * 1e-6:+.1f} ms from the window start"
            )
        else:
            span = "no samples were given"
        raise ProcessingError(
            f"only {count} wrench sample(s) in the {window * 1e3:g} ms window starting at {start} ns "
            f"(that is {count / window:.0f} Hz; min_samples={min_samples} needs >= "
            f"{min_samples / window:.0f} Hz); {span}. Is the F/T sensor streaming, and are the timestamps on "
            f"the same clock as start_ns?"
        )
    seg = w[i0:i1]
    if not np.isfinite(seg).all():
        raise ProcessingError(f"wrench samples {i0}..{i1 - 1} in the window contain NaN or infinite values")
    return WrenchWindow(
        mean=seg.mean(axis=0),
        count=count,
        start_ns=start,
        end_ns=end,
        first_index=i0,
        last_index=i1 - 1,
        expected=expected,
    )


def wrench_arrays(samples: Sequence[Any]) -> tuple[np.ndarray, np.ndarray]:
    """``(times_ns (N,) int64, wrenches (N, 6) float64)`` from ``WrenchSample`` messages, sorted by time.

    The timestamp is each sample's ``header.stamp`` (the device time, also the bus envelope's
    ``device_time_ns``). The sort is stable, so samples with equal stamps keep their arrival order.
    """
    n = len(samples)
    times = np.empty(n, dtype=np.int64)
    wrenches = np.empty((n, 6), dtype=np.float64)
    for i, s in enumerate(samples):
        try:
            times[i] = s.header.stamp.to_ns()
            wr = s.wrench
            wrenches[i] = (wr.force.x, wr.force.y, wr.force.z, wr.torque.x, wr.torque.y, wr.torque.z)
        except AttributeError as err:
            raise ProcessingError(
                f"samples[{i}] is a {type(s).__name__}, not a rig.messages.WrenchSample"
            ) from err
    order = np.argsort(times, kind="stable")
    return times[order], wrenches[order]


# ------------------------------------------------------------------------------------------------------------
# Cloud registration
# ------------------------------------------------------------------------------------------------------------


def _flat_cloud(xyz: Any) -> np.ndarray:
    arr = np.asarray(xyz)
    if arr.ndim not in (2, 3) or arr.shape[-1] != 3:
        raise ProcessingError(f"xyz_camera must have shape (N, 3) or (H, W, 3), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.floating):
        raise ProcessingError(f"xyz_camera must be floating point (metres, NaN = no return), got {arr.dtype}")
    if arr.dtype != np.float32:
        arr = arr.astype(np.float32)
    return arr.reshape(-1, 3)


def cloud_xyz_view(cloud: Any) -> np.ndarray:
    """A zero-copy, read-only (N, 3) float32 view of a ``PointCloud2``'s x, y, z (NaN = no return).

    Cheaper than ``cloud.xyz()`` (which copies) for :func:`cloud_to_wrist` / :func:`process_scan`, whose
    first pass reads each point once anyway. Needs little-endian float32 ``x, y, z`` fields at consecutive
    offsets (what ``PointCloud2.from_arrays`` writes); otherwise use ``cloud.xyz()``.
    """
    try:
        fields = {f.name: f for f in cloud.fields}
        n = int(cloud.height) * int(cloud.width)
        step, data, big = int(cloud.point_step), cloud.data, bool(cloud.is_bigendian)
    except AttributeError as err:
        raise ProcessingError(f"expected a rig.messages.PointCloud2, got {type(cloud).__name__}") from err
    float32 = 7  # sensor_msgs/PointField FLOAT32
    names = ("x", "y", "z")
    if big or any(k not in fields or fields[k].datatype != float32 for k in names):
        raise ProcessingError("cloud_xyz_view needs little-endian float32 x, y, z fields; use cloud.xyz()")
    off = fields["x"].offset
    if fields["y"].offset != off + 4 or fields["z"].offset != off + 8 or step < off + 12:
        raise ProcessingError("cloud_xyz_view needs x, y, z at consecutive offsets; use cloud.xyz()")
    if len(data) < n * step:
        raise ProcessingError(f"cloud data has {len(data)} bytes, needs {n * step} for {n} points")
    view = np.ndarray((n, 3), dtype="<f4", buffer=data, offset=off, strides=(step, 4))
    view.flags.writeable = False
    return view


def _box_mask(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Points with lo <= p <= hi on every axis; NaN coordinates compare false, so they are dropped too."""
    lo32, hi32 = lo.astype(p.dtype), hi.astype(p.dtype)
    m = p[:, 0] >= lo32[0]
    m &= p[:, 0] <= hi32[0]
    m &= p[:, 1] >= lo32[1]
    m &= p[:, 1] <= hi32[1]
    m &= p[:, 2] >= lo32[2]
    m &= p[:, 2] <= hi32[2]
    return m


def _to_wrist(
    xyz_camera: Any,
    T_base_camera: Any,
    T_base_wrist: Any,
    crop_box_wrist: Any,
    timings: dict[str, float] | None,
) -> np.ndarray:
    t0 = time.perf_counter()
    p = _flat_cloud(xyz_camera)
    T_bc = _transform(T_base_camera, "T_base_camera")
    T_bw = _transform(T_base_wrist, "T_base_wrist")
    box = None if crop_box_wrist is None else _box(crop_box_wrist, "crop_box_wrist")
    T_wc = _rigid_inverse(T_bw) @ T_bc
    R = T_wc[:3, :3].astype(np.float32)
    t = T_wc[:3, 3].astype(np.float32)
    n = p.shape[0]
    if box is None:
        keep = np.isfinite(p[:, 0])
        keep &= np.isfinite(p[:, 1])
        keep &= np.isfinite(p[:, 2])
        t1 = time.perf_counter()
    else:
        # One wrist coordinate at a time (a matrix-vector product gives a contiguous column, far cheaper
        # than an (N, 3) @ (3, 3) product plus a broadcast add at 3.2 M points), tested against the box
        # shifted by -t so the translation is added only to the points kept. Missing returns are NaN in
        # every coordinate; NaN compares false, so the box test drops them too.
        lo, hi = box
        keep = np.empty(n, dtype=bool)
        tmp = np.empty(n, dtype=bool)
        col = np.empty(n, dtype=np.float32)
        for i in range(3):
            np.matmul(p, np.ascontiguousarray(R[i]), out=col)
            if i == 0:
                np.greater_equal(col, np.float32(lo[i] - t[i]), out=keep)
            else:
                np.greater_equal(col, np.float32(lo[i] - t[i]), out=tmp)
                keep &= tmp
            np.less_equal(col, np.float32(hi[i] - t[i]), out=tmp)
            keep &= tmp
        t1 = time.perf_counter()
    idx = np.flatnonzero(keep)
    out = p[idx] @ R.T
    out += t
    if timings is not None:
        # "transform" is the pass over the full cloud (the box test included when cropping), "crop" the
        # selection and the transform of the points kept
        timings["transform"] = timings.get("transform", 0.0) + (t1 - t0)
        timings["crop"] = timings.get("crop", 0.0) + (time.perf_counter() - t1)
    return out


def cloud_to_wrist(
    xyz_camera: np.ndarray,
    T_base_camera: np.ndarray,
    T_base_wrist: np.ndarray,
    *,
    crop_box_wrist: tuple[Sequence[float], Sequence[float]] | None = None,
) -> np.ndarray:
    """Register a camera-frame cloud to the wrist frame: ``p_wrist = T_base_wrist^-1 T_base_camera p_cam``.

    Args:
        xyz_camera: (H, W, 3) organized or (N, 3) points in metres in the camera frame; a point with any
            NaN/inf coordinate is a missing return and is dropped.
        T_base_camera: the camera extrinsics (rig config ``frames.camera_to_base``).
        T_base_wrist: the wrist (flange) pose at scan time (``ArmState.pose``).
        crop_box_wrist: optional ``(min_xyz, max_xyz)`` in the wrist frame (inclusive bounds); only the
            points inside are returned. Cropping here is the cheap way to start :func:`segment_tool` on a
            full-resolution scan: one pass selects the points, and no intermediate (M, 3) copy of every
            valid point is made.

    Returns:
        (M, 3) float32 points in the wrist frame (metres), in the cloud's (row-major) order.
    """
    return _to_wrist(xyz_camera, T_base_camera, T_base_wrist, crop_box_wrist, None)


# ------------------------------------------------------------------------------------------------------------
# Segmentation
# ------------------------------------------------------------------------------------------------------------


def table_up_in_wrist(T_base_wrist: np.ndarray) -> np.ndarray:
    """The table normal (base +z) expressed in the wrist frame: ``R_base_wrist^T [0, 0, 1]``."""
    return _transform(T_base_wrist, "T_base_wrist")[2, :3].copy()


@dataclass
class SegmentationStats:
    """What :func:`segment_tool` did, stage by stage (counts of points after each stage).

    ``plane`` is the table plane RANSAC removed, ``(a, b, c, d)`` with ``a x + b y + c z + d = 0`` in the
    wrist frame and ``(a, b, c)`` the unit normal pointing up, or ``None``; ``plane_note`` says why a plane
    was or was not removed. ``timings_s`` holds the seconds spent per stage.
    """

    n_input: int = 0
    n_cropped: int = 0
    n_above_table: int = 0
    n_downsampled: int = 0
    n_plane_removed: int = 0
    plane: tuple[float, float, float, float] | None = None
    plane_note: str = ""
    n_clusters: int = 0
    n_cluster: int = 0
    n_outliers_removed: int = 0
    n_output: int = 0
    timings_s: dict[str, float] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "timings_s"}
        d["plane"] = None if self.plane is None else [float(x) for x in self.plane]
        d["timings_s"] = {k: float(v) for k, v in self.timings_s.items()}
        return d


@dataclass(frozen=True)
class Segmentation:
    """The segmented tool: (K, 3) float64 points and unit normals (facing the camera) in the wrist frame."""

    points: np.ndarray
    normals: np.ndarray
    stats: SegmentationStats


def _o3d() -> Any:
    import open3d as o3d

    return o3d


def _pcd(points: np.ndarray) -> Any:
    o3d = _o3d()
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


def _too_few(stage: str, n: int, need: int, before: str, hint: str) -> ProcessingError:
    return ProcessingError(
        f"segment_tool: {n} point(s) left after {stage} ({before}), need >= {need}; {hint}"
    )


@dataclass(frozen=True)
class _PlaneSearch:
    plane: tuple[np.ndarray, float] | None
    note: str


def _find_table_plane(
    q: np.ndarray,
    up: np.ndarray,
    h0: float,
    *,
    band: float,
    distance: float,
    max_tilt: float,
    min_points: int,
    iterations: int,
    seed: int,
    attempts: int = 3,
) -> _PlaneSearch:
    """The table plane among the points within ``band`` of the table height, or why none was taken.

    Up to ``attempts`` planes are tried, largest first: a plane that is not table-like (too few inliers,
    tilted: e.g. the blade's face near the contact) has its inliers set aside and the search goes on.
    """
    o3d = _o3d()
    cand = q[np.flatnonzero(q @ up + h0 < band)]
    notes: list[str] = []
    for _ in range(attempts):
        if cand.shape[0] < min_points:
            notes.append(f"{cand.shape[0]} points left within {band} m of the table, < {min_points}")
            break
        o3d.utility.random.seed(seed)
        model, idx = _pcd(cand).segment_plane(distance, 3, iterations)
        normal = np.asarray(model[:3], dtype=np.float64)
        normal, d = normal / float(np.linalg.norm(normal)), float(model[3]) / float(np.linalg.norm(normal))
        inliers = np.asarray(idx, dtype=np.int64)
        # open3d's RANSAC runs threads in parallel and is not repeatable to the last inlier; two
        # least-squares refits on the inliers make the plane (and what it removes) repeatable and more
        # accurate than a 3-point sample
        for _ in range(2):
            if inliers.size < 3:
                break
            centre = cand[inliers].mean(axis=0)
            normal = np.linalg.svd(cand[inliers] - centre, full_matrices=False)[2][2]
            d = -float(normal @ centre)
            inliers = np.flatnonzero(np.abs(cand @ normal + d) <= distance)
        if normal @ up < 0.0:
            normal, d = -normal, -d
        tilt = math.degrees(math.acos(min(1.0, float(normal @ up))))
        if inliers.size < min_points:
            notes.append(f"plane kept: {inliers.size} inliers < plane_min_points={min_points}")
            break
        if tilt > math.degrees(max_tilt):
            notes.append(f"plane kept: tilted {tilt:.1f} deg from the table normal, not the table")
            cand = np.delete(cand, inliers, axis=0)
            continue
        height = float(cand[inliers].mean(axis=0) @ up + h0)
        notes.append(
            f"table plane removed: {inliers.size} inliers, tilt {tilt:.2f} deg, {height * 1e3:+.1f} mm "
            f"from table_z"
        )
        return _PlaneSearch((normal, d), "; ".join(notes))
    return _PlaneSearch(None, "; ".join(notes) if notes else "no plane search")


def segment_tool(
    points_wrist: np.ndarray,
    T_base_wrist: np.ndarray,
    crop_box_wrist: tuple[Sequence[float], Sequence[float]],
    *,
    T_base_camera: np.ndarray,
    table_z: float = 0.0,
    table_margin: float = 0.002,
    voxel: float = 0.002,
    plane_ransac: bool = True,
    plane_band: float = 0.02,
    plane_distance: float = 0.001,
    plane_max_tilt_deg: float = 10.0,
    plane_min_points: int = 200,
    plane_iterations: int = 200,
    cluster_eps: float | None = None,
    cluster_min_points: int = 10,
    tool_axis: Sequence[float] = (0.0, 0.0, 1.0),
    tool_axis_radius: float = 0.05,
    outlier_neighbors: int = 20,
    outlier_std_ratio: float = 3.0,
    normal_radius: float | None = None,
    normal_max_nn: int = 30,
    min_points: int = 50,
    seed: int = 0,
) -> Segmentation:
    """Cut the held tool out of a wrist-frame cloud, with open3d.

    Stages, in order (each records its count in :class:`SegmentationStats`):

    1. **crop**: keep the points inside ``crop_box_wrist`` (wrist frame, inclusive); a box around the tool
       (e.g. :meth:`Normalization.box_wrist` of the object, or its nominal bounding box plus a margin).
    2. **table (height)**: drop points less than ``table_margin`` above the table plane ``z = table_z``
       of the base frame (the height of a wrist-frame point is ``R[2] . p + t[2]`` of ``T_base_wrist``).
    3. **downsample**: open3d ``voxel_down_sample`` to ``voxel`` metres. It comes before clustering and
       outlier removal (not after) so that their neighbourhood parameters, given in voxels, mean the same
       at any scanner resolution and their cost stays small at full resolution (~30 k tool points).
    4. **table (plane)**, when ``plane_ransac``: a table the height cut missed (extrinsics or table height
       a few mm off) is found by open3d ``segment_plane`` (RANSAC, ``plane_distance`` inlier threshold,
       seeded by ``seed``) among the points within ``plane_band`` of the table height. The plane is
       refitted by least squares on its inliers (twice, which also makes the result repeatable: open3d's
       parallel RANSAC is not, to the last inlier), and removed, with every point less than
       ``table_margin`` above it, when it has at least ``plane_min_points`` inliers and its normal is
       within ``plane_max_tilt_deg`` of the table normal. A plane that is tilted (e.g. the blade's face
       near the contact) is set aside and the search goes on, up to three planes; ``plane_note`` says
       what was found and why it was or was not removed. A blade lying flat on the table cannot be told from
       the table by geometry; the protocols never pose it so.
    5. **cluster**: open3d ``cluster_dbscan`` (``cluster_eps``, default 3 voxels; ``cluster_min_points``).
       The tool's cluster is the largest of the clusters that come within ``tool_axis_radius`` of the
       tool axis (the line through the wrist origin along ``tool_axis``, wrist frame): the handle sits on
       that axis, while table remnants, occluders and stray returns are elsewhere or small.
    6. **outliers**: open3d ``remove_statistical_outlier`` (``outlier_neighbors``, ``outlier_std_ratio``).
    7. **normals**: open3d ``estimate_normals`` (hybrid radius ``normal_radius``, default 3 voxels, at most
       ``normal_max_nn`` neighbours), then ``orient_normals_towards_camera_location`` with the camera
       position in the wrist frame (from ``T_base_camera``): every normal faces the scanner.

    Raises:
        ProcessingError: bad arguments, or fewer than ``min_points`` points left after a stage (the message
            names the stage and what to check: tool out of view, wrong frames, crop box, margins).
    """
    t_start = time.perf_counter()
    o3d = _o3d()
    timings: dict[str, float] = {}
    p = _points(points_wrist, "points_wrist", finite=False)
    T_bw = _transform(T_base_wrist, "T_base_wrist")
    T_bc = _transform(T_base_camera, "T_base_camera")
    lo, hi = _box(crop_box_wrist, "crop_box_wrist")
    if not math.isfinite(float(table_z)):
        raise ProcessingError(f"table_z must be finite, got {table_z!r}")
    table_margin = _positive(table_margin, "table_margin", allow_zero=True)
    voxel = _positive(voxel, "voxel")
    plane_band = _positive(plane_band, "plane_band")
    plane_distance = _positive(plane_distance, "plane_distance")
    plane_max_tilt = math.radians(_positive(plane_max_tilt_deg, "plane_max_tilt_deg"))
    plane_min_points = _count(plane_min_points, "plane_min_points", 3)
    plane_iterations = _count(plane_iterations, "plane_iterations")
    eps = 3.0 * voxel if cluster_eps is None else _positive(cluster_eps, "cluster_eps")
    cluster_min_points = _count(cluster_min_points, "cluster_min_points")
    axis = _vector3(tool_axis, "tool_axis", unit=True)
    axis_radius = _positive(tool_axis_radius, "tool_axis_radius")
    outlier_neighbors = _count(outlier_neighbors, "outlier_neighbors")
    outlier_std_ratio = _positive(outlier_std_ratio, "outlier_std_ratio")
    n_radius = 3.0 * voxel if normal_radius is None else _positive(normal_radius, "normal_radius")
    normal_max_nn = _count(normal_max_nn, "normal_max_nn", 3)
    min_points = _count(min_points, "min_points")
    seed = _count(seed, "seed", 0)
    stats = SegmentationStats(n_input=int(p.shape[0]), timings_s=timings)
    up = T_bw[2, :3]  # table normal in the wrist frame
    h0 = T_bw[2, 3] - float(table_z)  # height above the table of the wrist origin
    timings["setup"] = time.perf_counter() - t_start

    # 1. crop
    t0 = time.perf_counter()
    p = p[_box_mask(p, lo, hi)].astype(np.float64)
    stats.n_cropped = int(p.shape[0])
    timings["crop"] = time.perf_counter() - t0
    if stats.n_cropped < min_points:
        raise _too_few(
            "the crop box",
            stats.n_cropped,
            min_points,
            f"of {stats.n_input} valid points; box min {lo.tolist()} max {hi.tolist()} m, wrist frame",
            "is the tool in the scanner's view, and are T_base_camera (frames.camera_to_base) and "
            "T_base_wrist (the arm pose at scan time) right?",
        )

    # 2. table by height
    t0 = time.perf_counter()
    p = p[p @ up + h0 >= table_margin]
    stats.n_above_table = int(p.shape[0])
    timings["table_height"] = time.perf_counter() - t0
    if stats.n_above_table < min_points:
        raise _too_few(
            "removing the table",
            stats.n_above_table,
            min_points,
            f"of {stats.n_cropped} in the crop box; table_z={table_z} m, table_margin={table_margin} m",
            "only the table is in the crop box: is the tool in view, and is the arm pose from scan time?",
        )

    # 3. voxel downsample
    t0 = time.perf_counter()
    pcd = _pcd(p).voxel_down_sample(voxel)
    q = np.asarray(pcd.points)
    stats.n_downsampled = int(q.shape[0])
    timings["downsample"] = time.perf_counter() - t0

    # 4. table plane by RANSAC
    t0 = time.perf_counter()
    if plane_ransac:
        found = _find_table_plane(
            q,
            up,
            h0,
            band=plane_band,
            distance=plane_distance,
            max_tilt=plane_max_tilt,
            min_points=plane_min_points,
            iterations=plane_iterations,
            seed=seed,
        )
        stats.plane_note = found.note
        if found.plane is not None:
            normal, d = found.plane
            keep = q @ normal + d >= table_margin
            stats.n_plane_removed = int((~keep).sum())
            stats.plane = (float(normal[0]), float(normal[1]), float(normal[2]), d)
            q = q[keep]
    else:
        stats.plane_note = "plane search off"
    timings["table_plane"] = time.perf_counter() - t0
    if q.shape[0] < min_points:
        raise _too_few(
            "removing the table plane",
            int(q.shape[0]),
            min_points,
            stats.plane_note,
            "only a plane was left in the crop box: is the tool in view?",
        )

    # 5. the tool's cluster
    t0 = time.perf_counter()
    labels = np.asarray(_pcd(q).cluster_dbscan(eps, cluster_min_points, print_progress=False))
    n_clusters = int(labels.max()) + 1 if labels.size else 0
    stats.n_clusters = n_clusters
    # distance of every point to the tool axis line
    along = q @ axis
    radial = np.linalg.norm(q - along[:, None] * axis, axis=1)
    best, best_size, nearest = -1, 0, math.inf
    for k in range(n_clusters):
        members = labels == k
        size = int(members.sum())
        r = float(radial[members].min())
        nearest = min(nearest, r)
        if r <= axis_radius and size > best_size:
            best, best_size = k, size
    timings["cluster"] = time.perf_counter() - t0
    if best < 0:
        why = (
            "DBSCAN found no cluster (every point is noise)"
            if n_clusters == 0
            else f"none of the {n_clusters} clusters comes within {axis_radius} m of the tool axis "
            f"(nearest {nearest:.3f} m)"
        )
        raise ProcessingError(
            f"segment_tool: {why}, among {q.shape[0]} points (voxel {voxel} m, cluster_eps {eps} m); "
            f"is the tool in view, is tool_axis {axis.tolist()} the tool's direction in the wrist frame, and "
            f"is T_base_wrist the pose at scan time?"
        )
    q = q[labels == best]
    stats.n_cluster = int(q.shape[0])

    # 6. outliers
    t0 = time.perf_counter()
    pcd = _pcd(q)
    if q.shape[0] > outlier_neighbors:
        pcd, _ = pcd.remove_statistical_outlier(outlier_neighbors, outlier_std_ratio)
    n_clean = len(pcd.points)
    stats.n_outliers_removed = stats.n_cluster - n_clean
    timings["outliers"] = time.perf_counter() - t0
    if n_clean < min_points:
        raise _too_few(
            "keeping the tool's cluster and removing outliers",
            n_clean,
            min_points,
            f"cluster of {stats.n_cluster}",
            "too little of the tool is visible; check the crop box and the scanner's view",
        )

    # 7. normals facing the camera
    t0 = time.perf_counter()
    camera_wrist = (_rigid_inverse(T_bw) @ T_bc)[:3, 3]
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=n_radius, max_nn=normal_max_nn))
    pcd.orient_normals_towards_camera_location(camera_wrist)
    points = np.asarray(pcd.points).copy()
    normals = np.asarray(pcd.normals).copy()
    timings["normals"] = time.perf_counter() - t0
    stats.n_output = int(points.shape[0])
    timings["total"] = time.perf_counter() - t_start
    return Segmentation(points=points, normals=normals, stats=stats)


# ------------------------------------------------------------------------------------------------------------
# Normalization
# ------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Normalization:
    """The per-object map of wrist-frame metres into the model's box: ``apply(p) = (p - offset) * scale``.

    One per object, computed once from its nominal scan (:func:`normalization_from_nominal`) and recorded
    (``StepRecord.norm_scale`` / ``norm_offset``); never recomputed per step, so a deformation shows as a
    change of the normalized shape instead of being normalized away.
    """

    scale: float
    offset: np.ndarray

    def __post_init__(self) -> None:
        s = _positive(self.scale, "Normalization.scale")
        off = _vector3(self.offset, "Normalization.offset")
        off.setflags(write=False)
        object.__setattr__(self, "scale", s)
        object.__setattr__(self, "offset", off)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) wrist-frame metres -> (N, 3) float64 normalized coordinates."""
        return (_points(points, "points").astype(np.float64) - self.offset) * self.scale

    def invert(self, points_normalized: np.ndarray) -> np.ndarray:
        """(N, 3) normalized coordinates -> (N, 3) float64 wrist-frame metres."""
        return _points(points_normalized, "points_normalized").astype(np.float64) / self.scale + self.offset

    def box_wrist(self) -> tuple[np.ndarray, np.ndarray]:
        """The wrist-frame cube that maps onto [-1, 1]^3: ``(offset - 1/scale, offset + 1/scale)``.

        Used as :func:`segment_tool`'s crop box, it guarantees every normalized cloud lies in [-1, 1]^3.
        """
        h = 1.0 / self.scale
        return self.offset - h, self.offset + h

    def inside(self, points_normalized: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """(N,) bool: which normalized points lie in [-1 - tol, 1 + tol]^3."""
        q = _points(points_normalized, "points_normalized", finite=False)
        return (np.abs(q) <= 1.0 + tol).all(axis=1)

    def as_dict(self) -> dict[str, Any]:
        return {"scale": self.scale, "offset": [float(x) for x in self.offset]}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalization:
        try:
            return cls(scale=d["scale"], offset=np.asarray(d["offset"], dtype=np.float64))
        except (KeyError, TypeError) as err:
            raise ProcessingError(f"a normalization needs 'scale' and 'offset', got {d!r}") from err


def normalization_from_nominal(
    nominal_points_wrist: np.ndarray, margin: float = DEFAULT_NORMALIZATION_MARGIN_M
) -> Normalization:
    """The object's normalization from its nominal (undeformed, full) scan in the wrist frame.

    ``offset`` is the centre of the nominal axis-aligned bounding box; ``scale`` is one number for all
    axes (the shape is not distorted), ``1 / (h + margin)`` with ``h`` the largest half-extent of that box.
    Guarantee: every point within ``margin`` metres of the nominal bounding box, on every axis, maps into
    [-1, 1]^3, and the nominal shape itself spans at most ``h / (h + margin)`` of the half-box.

    The default margin, 25 mm, leaves room for a 20 mm blade deflection (the most the sim's compliant
    spatulas bend at the protocol's forces) plus 5 mm for scanner noise and segmentation residue. For a
    205 mm spatula (h = 0.1025 m) the nominal shape then spans +-0.80 along its length; sideways, where a
    blade bends, the room is much larger (its half-width ~0.03 m maps to ~0.24).

    Raises:
        ProcessingError: fewer than 4 finite points, a degenerate (single-point) cloud, or a bad margin.
    """
    p = _points(nominal_points_wrist, "nominal_points_wrist", min_count=4).astype(np.float64)
    margin = _positive(margin, "margin", allow_zero=True)
    lo, hi = p.min(axis=0), p.max(axis=0)
    h = float((hi - lo).max()) / 2.0
    if h <= 1e-9:
        raise ProcessingError("nominal_points_wrist are all at one point; a nominal scan spans the object")
    return Normalization(scale=1.0 / (h + margin), offset=(lo + hi) / 2.0)


# ------------------------------------------------------------------------------------------------------------
# Artificial occlusion
# ------------------------------------------------------------------------------------------------------------

#: "Up" along the tool axis in the wrist frame: the tool extends from the flange along wrist +z, so its
#: bottom (the blade tip, the end that meets the table) is the far end and "up" points back to the wrist.
TOOL_UP_WRIST = (0.0, 0.0, -1.0)


def bottom_band_mask(
    points: np.ndarray,
    fraction: float = DEFAULT_OCCLUSION_FRACTION,
    axis: Sequence[float] = TOOL_UP_WRIST,
    *,
    reference: np.ndarray | None = None,
) -> np.ndarray:
    """(N,) bool: the points in the bottom ``fraction`` of the tool's height (those to occlude).

    Height is measured along ``axis``, the "up" direction in the points' frame (unit-normalized here).
    The default is the tool axis in the wrist frame pointing back to the wrist (:data:`TOOL_UP_WRIST`), so
    the bottom is the blade's tip end, as for a tool held tip-down: "spatula height" is then a property
    of the tool, independent of the pose. For the table-normal definition pass
    ``axis=table_up_in_wrist(T_base_wrist)``. Works unchanged on normalized clouds (the normalization is a
    translation and a positive scale).

    With ``s = p . axis``, the height is ``[s_min, s_max]`` of ``reference`` (e.g. the nominal or the full
    ground-truth cloud, in the same frame) or, by default, of ``points`` themselves; a point is in the
    band when ``s < s_min + fraction * (s_max - s_min)`` (a point exactly on the boundary is kept).
    """
    p = _points(points, "points").astype(np.float64)
    if isinstance(fraction, bool) or not isinstance(fraction, int | float | np.integer | np.floating):
        raise ProcessingError(f"fraction must be a number in [0, 1), got {fraction!r}")
    if not 0.0 <= float(fraction) < 1.0:
        raise ProcessingError(f"fraction must be in [0, 1) (0.15 = the bottom 15 %), got {fraction!r}")
    a = _vector3(axis, "axis", unit=True)
    ref = p if reference is None else _points(reference, "reference", min_count=1).astype(np.float64)
    if ref.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    s_ref = ref @ a
    s_min, s_max = float(s_ref.min()), float(s_ref.max())
    return p @ a < s_min + float(fraction) * (s_max - s_min)


def downsample_by_side(
    points: np.ndarray, normals: np.ndarray, voxel: float
) -> tuple[np.ndarray, np.ndarray]:
    """Voxel-downsample and estimate normals, separately for each of the six dominant normal directions.

    Merging views of a tool: a plain voxel downsample averages every point of a voxel, normals included, so
    on a blade thinner than a voxel the two faces fall into the same voxels, their opposite normals cancel
    and the face seen in fewer views disappears (and the signed distances derived from the cloud then call
    free space "inside"). Grouping by the dominant normal direction keeps the faces apart.

    Returns the downsampled points and their outward normals: PCA normals over a 3-voxel radius oriented
    like the voxel-averaged scanner normals, or those averaged normals where the two disagree by more than
    30 degrees.
    """
    import open3d as o3d

    axis = np.argmax(np.abs(normals), axis=1)
    sign = np.take_along_axis(normals, axis[:, None], axis=1)[:, 0] >= 0.0
    group = 2 * axis + sign
    out_p, out_n = [], []
    search = o3d.geometry.KDTreeSearchParamHybrid(radius=3.0 * voxel, max_nn=30)
    for g in range(6):
        sel = group == g
        if not sel.any():
            continue
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[sel]))
        pcd.normals = o3d.utility.Vector3dVector(normals[sel])
        down = pcd.voxel_down_sample(voxel)
        measured = np.asarray(down.normals).copy()
        measured /= np.linalg.norm(measured, axis=1, keepdims=True)
        if len(down.points) >= 3:
            down.estimate_normals(search)
            est = np.asarray(down.normals).copy()
            dot = np.einsum("ij,ij->i", est, measured)
            est *= np.where(dot < 0.0, -1.0, 1.0)[:, None]
            bad = np.abs(dot) < math.cos(math.radians(30.0))
            est[bad] = measured[bad]
        else:
            est = measured
        out_p.append(np.asarray(down.points))
        out_n.append(est / np.linalg.norm(est, axis=1, keepdims=True))
    return np.concatenate(out_p), np.concatenate(out_n)


def occlude_bottom(
    points: np.ndarray,
    fraction: float = DEFAULT_OCCLUSION_FRACTION,
    axis: Sequence[float] = TOOL_UP_WRIST,
    *,
    reference: np.ndarray | None = None,
) -> np.ndarray:
    """The paper's test-time occlusion: ``points`` without the bottom ``fraction`` of the tool's height.

    See :func:`bottom_band_mask` for the definition of height and band; use the mask directly to drop the
    matching normals too.
    """
    p = _points(points, "points")
    return p[~bottom_band_mask(p, fraction, axis, reference=reference)]


# ------------------------------------------------------------------------------------------------------------
# The whole cloud chain of one step
# ------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ProcessedScan:
    """One scan after :func:`process_scan`.

    Attributes:
        segmentation: the tool's points and normals in the wrist frame (metres) and the stage counts.
        normalized: (K, 3) the same points normalized, or ``None`` when no normalization was given.
        timings_s: seconds per stage (transform, crop, table_height, downsample, table_plane, cluster,
            outliers, normals, normalize) and ``total``.
    """

    segmentation: Segmentation
    normalized: np.ndarray | None
    timings_s: dict[str, float]


def process_scan(
    xyz_camera: np.ndarray,
    T_base_camera: np.ndarray,
    T_base_wrist: np.ndarray,
    crop_box_wrist: tuple[Sequence[float], Sequence[float]],
    *,
    normalization: Normalization | None = None,
    **segment_options: Any,
) -> ProcessedScan:
    """One step's cloud chain: :func:`cloud_to_wrist` cropped to ``crop_box_wrist``, :func:`segment_tool`
    (``segment_options`` are its keyword arguments), then ``normalization.apply`` when given.

    Normalized points outside [-1, 1]^3 raise :class:`ProcessingError` (use ``normalization.box_wrist()``
    as the crop box, or a box inside it, and it cannot happen).
    """
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    pw = _to_wrist(xyz_camera, T_base_camera, T_base_wrist, crop_box_wrist, timings)
    seg = segment_tool(pw, T_base_wrist, crop_box_wrist, T_base_camera=T_base_camera, **segment_options)
    for k, v in seg.stats.timings_s.items():
        if k != "total":
            timings[k] = timings.get(k, 0.0) + v
    normalized = None
    if normalization is not None:
        t0 = time.perf_counter()
        if not isinstance(normalization, Normalization):
            raise ProcessingError(
                f"normalization must be a Normalization, got {type(normalization).__name__}"
            )
        normalized = normalization.apply(seg.points)
        outside = int((~normalization.inside(normalized)).sum())
        if outside:
            raise ProcessingError(
                f"{outside} of {normalized.shape[0]} segmented points fall outside [-1, 1]^3 after "
                f"normalization (max |coordinate| {float(np.abs(normalized).max()):.3f}); crop with "
                f"normalization.box_wrist() or a box inside it"
            )
        timings["normalize"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    return ProcessedScan(segmentation=seg, normalized=normalized, timings_s=timings)
