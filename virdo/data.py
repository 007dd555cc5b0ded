"""VIRDO++ training data held in memory, the samplers that turn it into batches, and synthetic shapes.

This module is the seam between recordings and training: whoever reads MCAP sessions builds a
:class:`TrainingData` (the recording -> dataset path fills it); :func:`virdo.train.train` consumes it.

Contents (all coordinates are the per-object *normalized* wrist frame, the 2x2x2 box around the origin):

- :class:`ObjectData`: a nominal (undeformed) shape: on-surface points with outward unit normals and
  off-surface points with signed distances (positive outside).
- :class:`StepData` / :class:`TrajectoryData` / :class:`TrainingData`: the deformed observations.
- :class:`NominalSampler`: per batch, ``n_on`` on-surface + ``n_off`` off-surface points per object (the
  paper: 2000 + 20000).
- :class:`SupervisionConfig` / :class:`WindowSampler`: horizon windows of steps for stage 2 with
  signed-distance supervision derived *only from the partial cloud* (no ground truth), see
  :class:`SupervisionConfig`.
- :func:`synthetic_training_data`: analytic shapes (a box blade on a capsule handle) bent by a known
  parametric deformation driven by a fake press, for tests and demos.

Randomness: every sampler takes a ``numpy.random.Generator`` from the caller (the trainer saves its state).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from torch import Tensor

from rig.errors import RigError

__all__ = [
    "DataError",
    "NominalBatch",
    "NominalSampler",
    "ObjectData",
    "StepData",
    "SupervisionConfig",
    "TrainingData",
    "TrajectoryData",
    "WindowBatch",
    "WindowSampler",
    "contact_index",
    "synthetic_training_data",
]


class DataError(RigError, ValueError):
    """Training data with a wrong shape, a non-finite value or an inconsistent index."""


def _array(value: Any, name: str, shape: tuple[int | None, ...], *, min_rows: int = 0) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError) as err:
        raise DataError(
            f"{name} must be a numeric array of shape {_fmt(shape)}, got {type(value).__name__}"
        ) from err
    if a.ndim != len(shape) or any(s is not None and a.shape[i] != s for i, s in enumerate(shape)):
        raise DataError(f"{name} must have shape {_fmt(shape)}, got {a.shape}")
    if a.ndim and a.shape[0] < min_rows:
        raise DataError(f"{name} needs at least {min_rows} rows, got {a.shape[0]}")
    if not np.isfinite(a).all():
        raise DataError(
            f"{name} contains NaN or infinite values; drop or repair those points before training"
        )
    return np.ascontiguousarray(a)


def _fmt(shape: tuple[int | None, ...]) -> str:
    return (
        "(" + ", ".join("N" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
    )


def _unit_normals(n: np.ndarray, name: str) -> np.ndarray:
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    if (norm < 1e-6).any():
        raise DataError(f"{name} has {(norm < 1e-6).sum()} zero-length normals; every point needs a normal")
    return (n / norm).astype(np.float32)


# ------------------------------------------------------------------------------------------------------------
# Containers
# ------------------------------------------------------------------------------------------------------------


@dataclass
class ObjectData:
    """A nominal shape in its normalized frame.

    Attributes:
        object_id: the catalogue name (e.g. ``"spatula_1"``).
        points: ``(Ns, 3)`` on-surface points.
        normals: ``(Ns, 3)`` outward normals (normalized on construction).
        off_points: ``(No, 3)`` off-surface points.
        off_sdf: ``(No,)`` their signed distances (negative inside).
    """

    object_id: str
    points: np.ndarray
    normals: np.ndarray
    off_points: np.ndarray
    off_sdf: np.ndarray

    def __post_init__(self) -> None:
        if not isinstance(self.object_id, str) or not self.object_id:
            raise DataError(f"ObjectData.object_id must be a non-empty string, got {self.object_id!r}")
        who = f"object {self.object_id!r}"
        self.points = _array(self.points, f"{who} points", (None, 3), min_rows=1)
        self.normals = _unit_normals(_array(self.normals, f"{who} normals", (self.points.shape[0], 3)), who)
        self.off_points = _array(self.off_points, f"{who} off_points", (None, 3), min_rows=1)
        self.off_sdf = _array(self.off_sdf, f"{who} off_sdf", (self.off_points.shape[0],))


@dataclass
class StepData:
    """One observation of a deformed object.

    Attributes:
        object_index: index into :attr:`TrainingData.objects`.
        trajectory: trajectory (episode) number, unique per object.
        step: position in the trajectory, 0..k-1.
        cloud: ``(M, 3)`` the segmented partial cloud, normalized with the object's nominal normalization.
        normals: ``(M, 3)`` its normals, oriented towards the scanner (= outward on the visible side).
        wrench: ``(6,)`` f_t, force (N) then torque (N*m) in the sensor frame, averaged over the step window.
        pose: p_t, ``(7,)`` wrist position (m, base frame) + quaternion ``(x, y, z, w)``, or ``(3,)``
            position only.
        action: ``(6,)`` or ``(3,)`` the *executed* action that led from step ``t-1`` to this step, as
            recorded (``StepRecord.action_executed``; ignored at step 0). So a_t of the paper, the action
            taken after observing step ``t``, is ``steps[t + 1].action``.
        viewpoint: ``(3,)`` the scanner's position in the same normalized frame, or ``None``. Free-space
            supervision is drawn along the rays towards it; without it, along the (camera-facing) normals.
        true_surface: ``(K, 3)`` points of the *full* deformed surface (ground truth, e.g. from
            :func:`synthetic_training_data` with ``truth_points``), or ``None``. Only for measuring accuracy;
            training never reads it.
    """

    object_index: int
    trajectory: int
    step: int
    cloud: np.ndarray
    normals: np.ndarray
    wrench: np.ndarray
    pose: np.ndarray
    action: np.ndarray
    viewpoint: np.ndarray | None = None
    true_surface: np.ndarray | None = None

    def __post_init__(self) -> None:
        who = f"step {self.step} of trajectory {self.trajectory} (object {self.object_index})"
        for name in ("object_index", "trajectory", "step"):
            v = getattr(self, name)
            if not isinstance(v, int | np.integer) or isinstance(v, bool) or v < 0:
                raise DataError(f"StepData.{name} must be an integer >= 0, got {v!r} ({who})")
            setattr(self, name, int(v))
        self.cloud = _array(self.cloud, f"{who} cloud", (None, 3), min_rows=1)
        self.normals = _unit_normals(_array(self.normals, f"{who} normals", (self.cloud.shape[0], 3)), who)
        self.wrench = _array(self.wrench, f"{who} wrench", (6,))
        pose = np.asarray(self.pose, dtype=np.float32).reshape(-1)
        if pose.shape[0] not in (3, 7):
            raise DataError(
                f"{who} pose must have 7 values (position + quaternion x, y, z, w) or 3, got {pose.shape}"
            )
        self.pose = _array(pose, f"{who} pose", (pose.shape[0],))
        if pose.shape[0] == 7:
            qn = float(np.linalg.norm(self.pose[3:]))
            if abs(qn - 1.0) > 1e-3:
                raise DataError(f"{who} pose quaternion must be unit length, has norm {qn:.6f}")
        action = np.asarray(self.action, dtype=np.float32).reshape(-1)
        if action.shape[0] not in (3, 6):
            raise DataError(
                f"{who} action must have 6 values (translation, rotation) or 3, got {action.shape}"
            )
        self.action = _array(action, f"{who} action", (action.shape[0],))
        if self.viewpoint is not None:
            self.viewpoint = _array(self.viewpoint, f"{who} viewpoint", (3,))
        if self.true_surface is not None:
            self.true_surface = _array(self.true_surface, f"{who} true_surface", (None, 3), min_rows=1)


@dataclass
class TrajectoryData:
    """The steps of one trajectory, in order (steps 0..k-1 of one object)."""

    steps: list[StepData]

    def __post_init__(self) -> None:
        if not self.steps:
            raise DataError("a trajectory needs at least one step")
        first = self.steps[0]
        for i, s in enumerate(self.steps):
            if not isinstance(s, StepData):
                raise DataError(f"trajectory steps must be StepData, got {type(s).__name__} at position {i}")
            if (s.object_index, s.trajectory) != (first.object_index, first.trajectory):
                raise DataError(
                    f"trajectory {first.trajectory} of object {first.object_index} contains step {s.step} of "
                    f"trajectory {s.trajectory} of object {s.object_index}; "
                    "keep one trajectory per TrajectoryData"
                )
            if s.step != i:
                raise DataError(
                    f"trajectory {first.trajectory} of object {first.object_index}: position {i} holds step "
                    f"{s.step}; steps must be 0, 1, 2, ... in order"
                )
            if s.pose.shape != first.pose.shape or s.action.shape != first.action.shape:
                raise DataError(f"trajectory {first.trajectory}: pose/action sizes change at step {s.step}")

    @property
    def object_index(self) -> int:
        return self.steps[0].object_index

    @property
    def trajectory(self) -> int:
        return self.steps[0].trajectory

    def __len__(self) -> int:
        return len(self.steps)


@dataclass
class TrainingData:
    """Everything training needs: nominal shapes and train/validation/test trajectories (held-out objects
    excluded). Validation trajectories are trajectories of the training objects that training never fits
    (no contact latents): it watches their prediction losses to decide when a stage has converged."""

    objects: list[ObjectData]
    train_trajectories: list[TrajectoryData]
    test_trajectories: list[TrajectoryData]
    validation_trajectories: list[TrajectoryData] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.objects:
            raise DataError("TrainingData needs at least one object with a nominal shape")
        ids = [o.object_id for o in self.objects]
        if len(set(ids)) != len(ids):
            raise DataError(f"object ids must be unique, got {ids}")
        seen: set[tuple[int, int]] = set()
        dims: set[tuple[int, int]] = set()
        for split, trajs in (
            ("train", self.train_trajectories),
            ("validation", self.validation_trajectories),
            ("test", self.test_trajectories),
        ):
            for t in trajs:
                if not isinstance(t, TrajectoryData):
                    raise DataError(f"{split}_trajectories must hold TrajectoryData, got {type(t).__name__}")
                if not 0 <= t.object_index < len(self.objects):
                    raise DataError(
                        f"{split} trajectory {t.trajectory} refers to object index {t.object_index}, "
                        "but there "
                        f"are {len(self.objects)} objects"
                    )
                key = (t.object_index, t.trajectory)
                if key in seen:
                    raise DataError(f"trajectory {t.trajectory} of object {t.object_index} appears twice")
                seen.add(key)
                dims.add((t.steps[0].pose.shape[0], t.steps[0].action.shape[0]))
        if len(dims) > 1:
            raise DataError(
                f"all trajectories must share pose and action sizes, got (pose, action) sizes {dims}"
            )

    @property
    def pose_dim(self) -> int:
        trajs = self.train_trajectories or self.test_trajectories
        return trajs[0].steps[0].pose.shape[0] if trajs else 7

    @property
    def action_dim(self) -> int:
        trajs = self.train_trajectories or self.test_trajectories
        return trajs[0].steps[0].action.shape[0] if trajs else 6

    @property
    def object_ids(self) -> list[str]:
        return [o.object_id for o in self.objects]

    def input_statistics(self) -> dict[str, list[float]]:
        """Mean/std of wrench, position and action over the training steps (``Virdo.set_input_statistics``).

        Actions are taken from steps 1.. (step 0's recorded action is the approach, not a_t). Without training
        trajectories the identity standardization is returned.
        """
        steps = [s for t in self.train_trajectories for s in t.steps]
        if not steps:
            return {
                "wrench_mean": [0.0] * 6,
                "wrench_std": [1.0] * 6,
                "position_mean": [0.0] * 3,
                "position_std": [1.0] * 3,
                "action_mean": [0.0] * self.action_dim,
                "action_std": [1.0] * self.action_dim,
            }
        w = np.stack([s.wrench for s in steps]).astype(np.float64)
        p = np.stack([s.pose[:3] for s in steps]).astype(np.float64)
        acts = [s.action for t in self.train_trajectories for s in t.steps[1:]]
        a = np.stack(acts).astype(np.float64) if acts else np.zeros((1, self.action_dim))

        def std(x: np.ndarray) -> list[float]:
            return [float(v) if v > 1e-9 else 1.0 for v in x.std(axis=0)]

        return {
            "wrench_mean": w.mean(axis=0).tolist(),
            "wrench_std": std(w),
            "position_mean": p.mean(axis=0).tolist(),
            "position_std": std(p),
            "action_mean": a.mean(axis=0).tolist(),
            "action_std": std(a),
        }


def contact_index(trajectories: Sequence[TrajectoryData]) -> dict[tuple[int, int, int], int]:
    """One contact-latent row per training step: ``(object_index, trajectory, step) -> row``, data order."""
    index: dict[tuple[int, int, int], int] = {}
    for t in trajectories:
        for s in t.steps:
            index[(s.object_index, s.trajectory, s.step)] = len(index)
    return index


def _pick(rng: np.random.Generator, n_have: int, n_want: int) -> np.ndarray:
    """Indices of ``n_want`` samples out of ``n_have``: without replacement when possible."""
    if n_want <= n_have:
        return rng.choice(n_have, size=n_want, replace=False)
    return rng.integers(0, n_have, size=n_want)


# ------------------------------------------------------------------------------------------------------------
# Stage 1: nominal shapes
# ------------------------------------------------------------------------------------------------------------


@dataclass
class NominalBatch:
    """Stage-1 batch: ``object_index (B,)``, ``on_points / on_normals (B, Ns, 3)``, ``off_points (B, No, 3)``,
    ``off_sdf (B, No)``."""

    object_index: Tensor
    on_points: Tensor
    on_normals: Tensor
    off_points: Tensor
    off_sdf: Tensor

    def to(self, device: torch.device | str) -> NominalBatch:
        return NominalBatch(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    @property
    def num_points(self) -> int:
        return int(self.on_points.shape[0] * (self.on_points.shape[1] + self.off_points.shape[1]))


class NominalSampler:
    """Draws ``n_on`` on-surface and ``n_off`` off-surface points of each requested object."""

    def __init__(self, objects: Sequence[ObjectData], n_on: int, n_off: int) -> None:
        if n_on <= 0 or n_off < 0:
            raise ValueError(f"need n_on > 0 and n_off >= 0, got {n_on}, {n_off}")
        self.objects = list(objects)
        self.n_on = n_on
        self.n_off = n_off

    def sample(self, object_indices: Sequence[int], rng: np.random.Generator) -> NominalBatch:
        on, nrm, off, sdf = [], [], [], []
        for i in object_indices:
            o = self.objects[int(i)]
            k = _pick(rng, o.points.shape[0], self.n_on)
            on.append(o.points[k])
            nrm.append(o.normals[k])
            k = _pick(rng, o.off_points.shape[0], self.n_off)
            off.append(o.off_points[k])
            sdf.append(o.off_sdf[k])
        return NominalBatch(
            object_index=torch.as_tensor(np.asarray(object_indices, dtype=np.int64)),
            on_points=torch.from_numpy(np.stack(on)),
            on_normals=torch.from_numpy(np.stack(nrm)),
            off_points=torch.from_numpy(np.stack(off)),
            off_sdf=torch.from_numpy(np.stack(sdf)),
        )


# ------------------------------------------------------------------------------------------------------------
# Stage 2: horizon windows with supervision derived from partial clouds
# ------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SupervisionConfig:
    """How signed distances of a *deformed* step are derived from its partial cloud alone.

    The off-surface set of a step is a mix (fractions must sum to 1):

    - ``near_out``: cloud point + ``eps_out`` * normal, signed distance ``+eps_out``.
    - ``near_in``: cloud point - ``eps_in`` * normal, signed distance ``-eps_in`` (keep ``eps_in`` below half
      the thinnest wall: a spatula blade of 2 mm is ~0.02 in normalized units).
    - ``ray``: free space between the surface and the scanner: cloud point + ``t`` * unit ray to the viewpoint
      (the normal when the step has no viewpoint), ``t`` uniform in ``ray_range``; the signed distance is the
      distance to the nearest cloud point (an upper bound of the true distance, exact when the closest surface
      is the visible one; the loss clips it at delta anyway).
    - ``uniform``: points without a derived signed distance of their own: a fraction ``shell`` of them
      around the cloud (a cloud point plus isotropic Gaussian noise of std ``shell_std``, like the nominal
      shapes' near-surface points); of the rest a fraction ``local`` uniform in the cloud's bounding box
      grown by ``box_margin`` on every side, the others uniform in ``[-1, 1]^3`` (all clipped to it). The
      object fills a small part of the normalized box; most of ``[-1, 1]^3`` is trivially free, while the
      free space right next to the object (e.g. beyond a blade's unobserved tip face, where D sliding along
      the blade would extend it) needs the samples. With ``carve`` (default) each is tested against the
      scan's visibility (*space carving*): seen from the scanner, a point whose line of sight reaches no
      cloud point (the ray passed the object and saw the background) or that lies at least ``carve_margin``
      in front of the nearest observed surface along its line of sight is *known free space* and gets the
      distance to the nearest cloud point as its signed distance (positive; the same upper bound as the ray
      points). Points behind the observed surface (inside the object or in its shadow) and points within
      ``carve_margin`` of the cloud are *unobserved* (``off_mask = 0``). Without ``carve`` no uniform point
      carries a signed distance (the behaviour before this option).
    - ``shadow`` (default on): an unobserved uniform point far outside the *nominal* shape still gets a lower
      bound of its signed distance (``off_lower``; the loss penalizes only an SDF below it). The deformed
      surface lies within U of the nominal one, U the largest displacement; so a point with nominal signed
      distance s_nom > U is outside the deformed object, at distance >= s_nom - U. U is estimated from the
      data, per object: ``shadow_slack`` times the largest (over the object's steps) 99th percentile of the
      cloud points' distances to the nominal surface (which sees only the displacement's normal part, hence
      the slack). Nominal distances come from the nominal surface points (nearest point, signed by its
      normal). Everything else stays unbounded (``off_lower = -inf``: minimum correction only).

    **Why carve** (reading of Eq. 3): the paper's Omega is "the 3D querying space" with a target s* for
    every point; a deformed step only has a partial cloud, so s* is known only where the scan observed it.
    Trained on near-surface targets alone, D is free away from the cloud and maps free space onto the
    nominal surface: phantom surfaces. On the synthetic paddles (``bench/filter.py --chamfer``) estimation
    Chamfer x1e3 was 10.3 against 2.4 for the rigid nominal shape, 9.6 of it reconstruction -> truth; the
    phantom was mostly the blade continued beyond its tip to the box boundary (D slides the blade along
    itself, |D| ~0.3 there; both end faces are unobserved, so nothing near the cloud objects). Line of
    sight is what the scan does observe about free space (beyond the tip it is free), so it is the
    supervision we add; with it (and lambda_5 of :data:`virdo.train.TRAIN_MIN_CORRECTION`) the same
    benchmark gave 2.25 (other sampling fractions tried gave 2.5-3.0: the number carries roughly +-0.4
    of spread from one training run to the next).

    The line of sight: from ``StepData.viewpoint`` (perspective), or, for steps without one, orthographic
    along the mean of the cloud's camera-facing normals (a scanner far away in that direction). A line of
    sight "reaches" a cloud point when their directions (perspective) or their positions across the view
    direction (orthographic) are within ``carve_radius`` times the cloud's median point spacing (at the
    cloud's median range), so sparse sampling does not open false holes.
    """

    eps_out: float = 0.01
    eps_in: float = 0.005
    ray_range: tuple[float, float] = (0.02, 0.3)
    near_out: float = 0.2
    near_in: float = 0.15
    ray: float = 0.25
    uniform: float = 0.4
    carve: bool = True
    carve_radius: float = 4.0
    carve_margin: float = 0.03
    shell: float = 0.3
    shell_std: float = 0.05
    local: float = 0.6
    box_margin: float = 0.3
    shadow: bool = True
    shadow_slack: float = 1.5

    def __post_init__(self) -> None:
        fr = (self.near_out, self.near_in, self.ray, self.uniform)
        if any(f < 0 for f in fr) or abs(sum(fr) - 1.0) > 1e-6:
            raise ValueError(
                f"supervision fractions (near_out, near_in, ray, uniform) must be >= 0 and sum to 1, got {fr}"
            )
        if self.eps_out <= 0 or self.eps_in <= 0:
            raise ValueError(f"eps_out and eps_in must be > 0, got {self.eps_out}, {self.eps_in}")
        if not isinstance(self.carve, bool) or not isinstance(self.shadow, bool):
            raise ValueError(f"carve and shadow must be true or false, got {self.carve!r}, {self.shadow!r}")
        if not self.shadow_slack >= 1.0:
            raise ValueError(
                f"shadow_slack must be >= 1 (a factor on the displacement bound), got {self.shadow_slack}"
            )
        if not 0 <= self.shell <= 1 or not 0 <= self.local <= 1:
            raise ValueError(f"shell and local must be fractions in [0, 1], got {self.shell}, {self.local}")
        if not self.shell_std > 0 or not self.box_margin >= 0:
            raise ValueError(
                f"need shell_std > 0 and box_margin >= 0, got {self.shell_std}, {self.box_margin}"
            )
        if not self.carve_radius > 0 or not self.carve_margin >= 0:
            raise ValueError(
                f"need carve_radius > 0 and carve_margin >= 0, got {self.carve_radius}, {self.carve_margin}"
            )
        lo, hi = self.ray_range
        if not 0 < lo <= hi:
            raise ValueError(f"ray_range must be 0 < lo <= hi, got {self.ray_range}")
        object.__setattr__(self, "ray_range", (float(lo), float(hi)))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["ray_range"] = list(self.ray_range)
        return d

    def counts(self, n_off: int) -> tuple[int, int, int, int]:
        """How many of ``n_off`` points each kind gets (near_out, near_in, ray, uniform)."""
        a = round(self.near_out * n_off)
        b = round(self.near_in * n_off)
        c = round(self.ray * n_off)
        return a, b, c, max(0, n_off - a - b - c)


class _LineOfSight:
    """Which points a partial scan saw as free space (see :class:`SupervisionConfig`, ``carve``).

    Perspective from ``viewpoint``: a cloud point is ``(direction, range)`` from the scanner; orthographic
    (no viewpoint): ``(position across the view direction, depth along it)``. A query point is free when no
    cloud point lies within the footprint of its line of sight, or when it is at least ``margin`` nearer
    to the scanner than the nearest cloud point within the footprint.
    """

    _K = 16  # cloud points looked at per line of sight

    def __init__(self, cloud: np.ndarray, normals: np.ndarray, viewpoint: np.ndarray | None, radius: float):
        c = cloud.astype(np.float64)
        if viewpoint is not None:
            self.view = viewpoint.astype(np.float64)
            self.frame = None
        else:
            d = normals.astype(np.float64).mean(axis=0)
            if np.linalg.norm(d) < 1e-6:  # normals cancel out: no consistent scanner side
                d = np.array([0.0, 0.0, 1.0])
            d /= np.linalg.norm(d)
            e1 = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
            e1 /= np.linalg.norm(e1)
            self.view = None
            self.frame = np.stack([e1, np.cross(d, e1), d])  # rows: across, across, towards the scanner
        keys, self.depth = self._project(c)
        spacing = float(np.median(cKDTree(c).query(c, k=2)[0][:, 1])) if c.shape[0] > 1 else 0.05
        scale = float(np.median(self.depth)) if self.view is not None else 1.0
        self.radius = radius * max(spacing, 1e-4) / max(scale, 1e-6)
        self.tree = cKDTree(keys)

    def _project(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.view is not None:
            v = x - self.view
            r = np.linalg.norm(v, axis=1)
            return v / np.maximum(r, 1e-12)[:, None], r
        q = x @ self.frame.T
        return q[:, :2], -q[:, 2]  # depth grows away from the scanner

    def free(self, x: np.ndarray, margin: float) -> np.ndarray:
        """``(N,)`` bool: the scan observed ``x (N, 3)`` as free space."""
        if x.shape[0] == 0:
            return np.zeros(0, dtype=bool)
        keys, depth = self._project(x.astype(np.float64))
        k = min(self._K, self.depth.shape[0])
        dist, idx = self.tree.query(keys, k=k, distance_upper_bound=self.radius)
        dist, idx = dist.reshape(x.shape[0], k), idx.reshape(x.shape[0], k)
        hit = np.isfinite(dist)
        nearest = np.where(hit, self.depth[np.minimum(idx, self.depth.shape[0] - 1)], np.inf).min(axis=1)
        return depth < nearest - margin


@dataclass
class WindowBatch:
    """Stage-2 batch of B windows of T = w + 1 consecutive steps.

    Attributes:
        object_index: ``(B,)``.
        contact_index: ``(B,)`` contact-latent row of each window's first step.
        wrench: ``(B, T, 6)`` measured f_t. pose: ``(B, T, P)`` p_t. action: ``(B, T, A)`` a_t (t -> t+1).
        next_wrench: ``(B, T, 6)`` measured f_{t+1}; pred_mask ``(B, T)`` 1 where step t+1 exists.
        on_points / on_normals: ``(B, T, Ns, 3)`` cloud samples (signed distance 0) and their normals.
        off_points: ``(B, T, No, 3)``, off_sdf ``(B, T, No)``, off_mask ``(B, T, No)`` (1 = supervised).
        off_lower: ``(B, T, No)`` lower bounds of the signed distance of unsupervised points (``-inf``: none;
            see ``SupervisionConfig.shadow``), or ``None`` (no bounds).
        nominal: ``(B, Nr, 3)`` nominal surface points of the object (target of the correspondence term).
    """

    object_index: Tensor
    contact_index: Tensor
    wrench: Tensor
    pose: Tensor
    action: Tensor
    next_wrench: Tensor
    pred_mask: Tensor
    on_points: Tensor
    on_normals: Tensor
    off_points: Tensor
    off_sdf: Tensor
    off_mask: Tensor
    nominal: Tensor
    off_lower: Tensor | None = None

    def to(self, device: torch.device | str) -> WindowBatch:
        return WindowBatch(
            **{
                f.name: None if getattr(self, f.name) is None else getattr(self, f.name).to(device)
                for f in fields(self)
            }
        )

    @property
    def num_points(self) -> int:
        b, t, ns = self.on_points.shape[:3]
        return int(b * t * (ns + self.off_points.shape[2]))

    _PER_WINDOW = ("object_index", "contact_index", "nominal")

    def first_steps(self, k: int) -> WindowBatch:
        """The same windows cut to their first ``k`` steps (every per-step field sliced along T)."""
        return WindowBatch(
            **{
                f.name: (v if v is None or f.name in self._PER_WINDOW else v[:, :k])
                for f in fields(self)
                for v in (getattr(self, f.name),)
            }
        )


class WindowSampler:
    """Horizon windows over trajectories and their per-step supervision (see :class:`SupervisionConfig`).

    A window is ``(trajectory position, t0)`` with steps ``t0 .. t0 + w`` all present; trajectories shorter
    than ``w + 1`` steps give none. ``contact_rows`` maps each training step to its contact-latent row;
    ``None`` for held-out (validation) trajectories, whose windows carry row 0 and get their latent inferred.

    ``pool > 0``: the off-surface supervision of each step is computed once, ``pool`` times ``n_off`` points
    from a stream seeded by ``pool_seed`` and the step (so a resumed run draws the same pool), and every
    draw takes ``n_off`` of them (each kind in its share): the k-d tree and line-of-sight queries, half of
    a CPU training step's time when made afresh per draw, are made once (as DeepSDF precomputes its samples
    per shape). ``pool = 0``: fresh points every draw.
    """

    def __init__(
        self,
        data: TrainingData,
        trajectories: Sequence[TrajectoryData],
        horizon: int,
        n_on: int,
        n_off: int,
        n_nominal: int,
        supervision: SupervisionConfig,
        contact_rows: dict[tuple[int, int, int], int] | None,
        *,
        pool: int = 0,
        pool_seed: int = 0,
    ) -> None:
        if horizon < 0:
            raise ValueError(f"horizon w must be >= 0, got {horizon}")
        self.data = data
        self.trajectories = list(trajectories)
        self.horizon = horizon
        self.n_on, self.n_off, self.n_nominal = n_on, n_off, n_nominal
        self.supervision = supervision
        self.contact_rows = contact_rows
        if isinstance(pool, bool) or not isinstance(pool, int) or pool < 0:
            raise ValueError(f"pool must be an integer >= 0, got {pool!r}")
        self.pool, self.pool_seed = pool, pool_seed
        self._pools: dict[tuple[int, int, int], tuple] = {}
        self.windows: list[tuple[int, int]] = [
            (j, t0) for j, tr in enumerate(self.trajectories) for t0 in range(len(tr) - horizon)
        ]
        self._trees: dict[tuple[int, int, int], cKDTree] = {}
        self._sight: dict[tuple[int, int, int], _LineOfSight] = {}
        self._nominal_trees: dict[int, cKDTree] = {}
        #: U of ``SupervisionConfig.shadow`` per object index (``inf``: no bound)
        self.displacement_bound: dict[int, float] = self._displacement_bounds() if supervision.shadow else {}

    def __len__(self) -> int:
        return len(self.windows)

    def _tree(self, s: StepData) -> cKDTree:
        key = (s.object_index, s.trajectory, s.step)
        tree = self._trees.get(key)
        if tree is None:
            tree = self._trees[key] = cKDTree(s.cloud)
        return tree

    def _nominal_tree(self, obj: int) -> cKDTree:
        tree = self._nominal_trees.get(obj)
        if tree is None:
            tree = self._nominal_trees[obj] = cKDTree(self.data.objects[obj].points)
        return tree

    def _nominal_sdf(self, obj: int, x: np.ndarray) -> np.ndarray:
        """Signed distance to the nominal surface points (nearest point, sign from its outward normal)."""
        o = self.data.objects[obj]
        d, k = self._nominal_tree(obj).query(x)
        side = np.sign(((x - o.points[k]) * o.normals[k]).sum(axis=1))
        return (np.where(side == 0, 1.0, side) * d).astype(np.float32)

    def _displacement_bounds(self) -> dict[int, float]:
        """U of ``SupervisionConfig.shadow`` per object: slack x the largest per-step 99th percentile of its
        clouds' offsets from its nominal surface. Per object, not over all: a stiff tool's bound stays
        tight (its unobserved side cannot move farther than it bends) beside one that bends by centimetres."""
        worst: dict[int, float] = {}
        for tr in self.trajectories:
            for s in tr.steps:
                d = self._nominal_tree(s.object_index).query(s.cloud)[0]
                worst[s.object_index] = max(worst.get(s.object_index, 0.0), float(np.quantile(d, 0.99)))
        return {o: self.supervision.shadow_slack * w if w > 0 else math.inf for o, w in worst.items()}

    def _line_of_sight(self, s: StepData) -> _LineOfSight:
        key = (s.object_index, s.trajectory, s.step)
        sight = self._sight.get(key)
        if sight is None:
            sight = _LineOfSight(s.cloud, s.normals, s.viewpoint, self.supervision.carve_radius)
            self._sight[key] = sight
        return sight

    def _off_surface(
        self, s: StepData, rng: np.random.Generator, n_off: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple[int, int, int, int]]:
        """``n_off`` off-surface points of step ``s`` with their supervision (:class:`SupervisionConfig`):
        ``(points, sdf, mask, lower, counts)``, the kinds in the order near_out, near_in, ray, uniform."""
        sup = self.supervision
        m = s.cloud.shape[0]
        n_out, n_in, n_ray, n_uni = counts = sup.counts(n_off)
        k = rng.integers(0, m, size=n_out)
        p_out = s.cloud[k] + sup.eps_out * s.normals[k]
        k = rng.integers(0, m, size=n_in)
        p_in = s.cloud[k] - sup.eps_in * s.normals[k]
        k = rng.integers(0, m, size=n_ray)
        base = s.cloud[k]
        if s.viewpoint is not None:
            ray = s.viewpoint[None, :] - base
            ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-9)
        else:
            ray = s.normals[k]
        t = rng.uniform(sup.ray_range[0], sup.ray_range[1], size=(n_ray, 1))
        p_ray = (base + t * ray).astype(np.float32)
        d_ray = self._tree(s).query(p_ray)[0].astype(np.float32) if n_ray else np.zeros(0, np.float32)
        n_shell = round(sup.shell * n_uni)
        k = rng.integers(0, m, size=n_shell)
        p_shell = s.cloud[k] + rng.normal(0.0, sup.shell_std, size=(n_shell, 3))
        n_local = round(sup.local * (n_uni - n_shell))
        lo = np.maximum(s.cloud.min(axis=0) - sup.box_margin, -1.0)
        hi = np.minimum(s.cloud.max(axis=0) + sup.box_margin, 1.0)
        p_local = rng.uniform(lo, hi, size=(n_local, 3))
        p_box = rng.uniform(-1.0, 1.0, size=(n_uni - n_shell - n_local, 3))
        p_uni = np.clip(np.concatenate([p_shell, p_local, p_box]), -1.0, 1.0).astype(np.float32)
        d_uni = np.zeros(n_uni, np.float32)
        m_uni = np.zeros(n_uni, np.float32)
        if sup.carve and n_uni:
            d = self._tree(s).query(p_uni)[0].astype(np.float32)
            free = self._line_of_sight(s).free(p_uni, sup.carve_margin) & (d >= sup.carve_margin)
            d_uni[free], m_uni[free] = d[free], 1.0
        l_uni = np.full(n_uni, -np.inf, np.float32)
        bound = self.displacement_bound.get(s.object_index, math.inf)
        if sup.shadow and n_uni and math.isfinite(bound):
            s_nom = self._nominal_sdf(s.object_index, p_uni) - bound
            bounded = (m_uni == 0) & (s_nom > 0)
            l_uni[bounded] = s_nom[bounded]
        lower = np.concatenate([np.full(n_out + n_in + n_ray, -np.inf, np.float32), l_uni])
        off = np.concatenate([p_out, p_in, p_ray, p_uni]).astype(np.float32)
        sdf = np.concatenate([np.full(n_out, sup.eps_out), np.full(n_in, -sup.eps_in), d_ray, d_uni])
        mask = np.concatenate([np.ones(n_out + n_in + n_ray), m_uni])
        return off, sdf.astype(np.float32), mask.astype(np.float32), lower, counts

    def _pooled(self, s: StepData, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        """``n_off`` off-surface points drawn from the step's pool (``pool`` times as many, made once per
        step from its own seeded stream), each kind in its share, without replacement within a draw."""
        key = (s.object_index, s.trajectory, s.step)
        pooled = self._pools.get(key)
        if pooled is None:
            stream = np.random.default_rng([self.pool_seed, 17, *key])
            pooled = self._pools[key] = self._off_surface(s, stream, self.n_off * self.pool)
        off, sdf, mask, lower, have = pooled
        want = self.supervision.counts(self.n_off)
        starts = np.cumsum((0, *have[:-1]))
        idx = np.concatenate(
            [a + rng.choice(h, size=w, replace=w > h) for a, h, w in zip(starts, have, want, strict=True)]
        ).astype(np.int64)
        return off[idx], sdf[idx], mask[idx], lower[idx]

    def _step_points(
        self, s: StepData, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        m = s.cloud.shape[0]
        k = _pick(rng, m, self.n_on)
        on, nrm = s.cloud[k], s.normals[k]
        if self.pool:
            off, sdf, mask, lower = self._pooled(s, rng)
        else:
            off, sdf, mask, lower, _ = self._off_surface(s, rng, self.n_off)
        return on, nrm, off, sdf, mask, lower

    def sample(self, window_ids: Sequence[int], rng: np.random.Generator) -> WindowBatch:
        T = self.horizon + 1
        cols: dict[str, list[np.ndarray]] = {f.name: [] for f in fields(WindowBatch)}
        for wid in window_ids:
            j, t0 = self.windows[int(wid)]
            tr = self.trajectories[j]
            first = tr.steps[t0]
            key = (first.object_index, first.trajectory, first.step)
            if self.contact_rows is None:
                row = 0  # windows of held-out trajectories: their latent is inferred, never looked up
            elif key in self.contact_rows:
                row = self.contact_rows[key]
            else:
                raise DataError(
                    f"step {first.step} of trajectory {first.trajectory} (object {first.object_index}) "
                    "has no "
                    "contact latent; only training trajectories can be sampled for stage 2"
                )
            cols["object_index"].append(np.int64(first.object_index))
            cols["contact_index"].append(np.int64(row))
            per: dict[str, list[np.ndarray]] = {
                k: [] for k in ("w", "p", "a", "nw", "pm", "on", "nr", "of", "sd", "mk", "lo")
            }
            for t in range(t0, t0 + T):
                s = tr.steps[t]
                nxt = tr.steps[t + 1] if t + 1 < len(tr) else None
                per["w"].append(s.wrench)
                per["p"].append(s.pose)
                per["a"].append(nxt.action if nxt is not None else np.zeros_like(s.action))
                per["nw"].append(nxt.wrench if nxt is not None else np.zeros(6, np.float32))
                per["pm"].append(np.float32(nxt is not None))
                pts = self._step_points(s, rng)
                for k, v in zip(("on", "nr", "of", "sd", "mk", "lo"), pts, strict=True):
                    per[k].append(v)
            for name, k in (
                ("wrench", "w"),
                ("pose", "p"),
                ("action", "a"),
                ("next_wrench", "nw"),
                ("pred_mask", "pm"),
                ("on_points", "on"),
                ("on_normals", "nr"),
                ("off_points", "of"),
                ("off_sdf", "sd"),
                ("off_mask", "mk"),
                ("off_lower", "lo"),
            ):
                cols[name].append(np.stack(per[k]))
            obj = self.data.objects[first.object_index]
            cols["nominal"].append(obj.points[_pick(rng, obj.points.shape[0], self.n_nominal)])
        out = {}
        for name, vals in cols.items():
            arr = np.stack(vals)
            out[name] = torch.from_numpy(arr.astype(np.int64 if arr.dtype == np.int64 else np.float32))
        return WindowBatch(**out)


# ------------------------------------------------------------------------------------------------------------
# Synthetic shapes with a known deformation (tests, demos)
# ------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Paddle:
    """A box blade ``[x0, x1] x [-w, w] x [-h, h]`` on a capsule handle along x from ``hx`` to ``x0``."""

    x0: float
    x1: float
    w: float
    h: float
    hx: float
    r: float
    stiffness: float  # N per metre of press
    bend_per_newton: float  # tip lift (normalized units) per newton of press force

    def sdf(self, p: np.ndarray) -> np.ndarray:
        c = np.array([(self.x0 + self.x1) / 2, 0.0, 0.0])
        half = np.array([(self.x1 - self.x0) / 2, self.w, self.h])
        q = np.abs(p - c) - half
        box = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
        a, b = np.array([self.hx, 0.0, 0.0]), np.array([self.x0, 0.0, 0.0])
        pa, ba = p - a, b - a
        t = np.clip(pa @ ba / (ba @ ba), 0, 1)
        cap = np.linalg.norm(pa - t[:, None] * ba, axis=1) - self.r
        return np.minimum(box, cap)

    def surface(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """About ``n`` area-uniform surface points with outward normals (no points inside the other part)."""
        L, W, H = self.x1 - self.x0, 2 * self.w, 2 * self.h
        faces = [  # (area, axis, sign)
            (W * H, 0, -1),
            (W * H, 0, 1),
            (L * H, 1, -1),
            (L * H, 1, 1),
            (L * W, 2, -1),
            (L * W, 2, 1),
        ]
        cap_len = self.x0 - self.hx
        a_cyl, a_sph = 2 * math.pi * self.r * cap_len, 2 * math.pi * self.r**2  # one hemisphere (the far end)
        areas = np.array([f[0] for f in faces] + [a_cyl, a_sph])
        counts = rng.multinomial(int(n * 1.3), areas / areas.sum())
        pts, nrm = [], []
        lo = np.array([self.x0, -self.w, -self.h])
        size = np.array([L, W, H])
        for (_, axis, sign), k in zip(faces, counts[:6], strict=True):
            u = lo + rng.uniform(0, 1, (k, 3)) * size
            u[:, axis] = lo[axis] + (size[axis] if sign > 0 else 0.0)
            nn_ = np.zeros((k, 3))
            nn_[:, axis] = sign
            pts.append(u)
            nrm.append(nn_)
        k = counts[6]
        th = rng.uniform(0, 2 * math.pi, k)
        x = rng.uniform(self.hx, self.x0, k)
        d = np.stack([np.zeros(k), np.cos(th), np.sin(th)], 1)
        pts.append(np.stack([x, np.zeros(k), np.zeros(k)], 1) + self.r * d)
        nrm.append(d)
        k = counts[7]
        v = rng.normal(size=(k, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        v[:, 0] = -np.abs(v[:, 0])
        pts.append(np.array([self.hx, 0.0, 0.0]) + self.r * v)
        nrm.append(v)
        p, nn_ = np.concatenate(pts), np.concatenate(nrm)
        keep = np.abs(self.sdf(p)) < 1e-6  # drops points buried in the other primitive
        p, nn_ = p[keep], nn_[keep]
        k = _pick(rng, p.shape[0], n)
        return p[k], nn_[k]

    def bend(self, p: np.ndarray, n: np.ndarray, lift: float) -> tuple[np.ndarray, np.ndarray]:
        """The known deformation: the blade curls up, ``dz = lift * ((x - x0) / (x1 - x0))^2`` for x > x0."""
        L = self.x1 - self.x0
        u = np.clip((p[:, 0] - self.x0) / L, 0, None)
        q = p.copy()
        q[:, 2] += lift * u**2
        g = np.zeros_like(p)
        g[:, 0] = 2 * lift * u / L
        n2 = n - g * n[:, 2:3]  # J^{-T} n with J = I + e_z g^T
        return q, n2 / np.linalg.norm(n2, axis=1, keepdims=True)


def _paddles(num_objects: int, rng: np.random.Generator) -> list[_Paddle]:
    out = []
    for i in range(num_objects):
        out.append(
            _Paddle(
                x0=float(rng.uniform(-0.1, 0.1)),
                x1=float(rng.uniform(0.7, 0.85)),
                w=float(rng.uniform(0.25, 0.4)),
                h=float(rng.uniform(0.04, 0.07)),
                hx=-0.8,
                r=float(rng.uniform(0.06, 0.09)),
                stiffness=float([800.0, 400.0, 600.0, 300.0][i % 4]),
                bend_per_newton=float([0.004, 0.012, 0.007, 0.015][i % 4]),
            )
        )
    return out


def synthetic_training_data(
    num_objects: int = 2,
    train_trajectories: int = 3,
    test_trajectories: int = 1,
    steps: int = 6,
    *,
    surface_points: int = 4000,
    off_points: int = 8000,
    cloud_points: int = 600,
    seed: int = 0,
    truth_points: int = 0,
    validation_trajectories: int = 0,
) -> TrainingData:
    """Analytic paddles (box blade + capsule handle) pressed on a fake table, with exact nominal SDFs.

    Each trajectory starts at a random press depth and takes random actions within the paper's ranges
    (+-0.02, 0.02, 0.01 m, +-0.05, 0.04, 0.04 rad); the press depth follows the vertical motion and pitch,
    the force is ``stiffness * depth`` (plus friction-like tangential parts), the torque ``r x F`` about the
    sensor, and the blade bends by ``bend_per_newton * Fz`` (see ``_Paddle.bend``). Partial clouds are the
    deformed surface points facing a fixed viewpoint, with 2e-3 noise. Deterministic in ``seed``.

    ``validation_trajectories`` more per object (after the training ones) go to
    :attr:`TrainingData.validation_trajectories`.

    ``truth_points > 0`` also gives every step its ground truth, ``StepData.true_surface``: that many
    area-uniform points of the *whole* deformed surface (no occlusion, no noise), bent by the step's exact
    press force (the recorded ``F_z`` carries 0.02 N of noise). They come from a separate random stream
    (seeded by ``seed``, object, trajectory and step), so everything else is the same as with
    ``truth_points = 0``.
    """
    if not isinstance(truth_points, int) or isinstance(truth_points, bool) or truth_points < 0:
        raise ValueError(f"truth_points must be an integer >= 0, got {truth_points!r}")
    rng = np.random.default_rng(seed)
    shapes = _paddles(num_objects, rng)
    objects: list[ObjectData] = []
    for i, sh in enumerate(shapes):
        p, n = sh.surface(surface_points, rng)
        k_near = off_points // 2
        near = p[rng.integers(0, p.shape[0], k_near)] + rng.normal(0, 0.05, (k_near, 3))
        far = rng.uniform(-1, 1, (off_points - k_near, 3))
        off = np.concatenate([near, far])
        objects.append(ObjectData(f"paddle_{i}", p, n, off, sh.sdf(off)))

    viewpoint = np.array([0.3, -2.0, 2.5], dtype=np.float32)
    action_range = np.array([0.02, 0.02, 0.01, 0.05, 0.04, 0.04])
    lever = np.array([0.15, 0.0, -0.05])

    def trajectory(obj: int, traj: int) -> TrajectoryData:
        sh = shapes[obj]
        depth = float(rng.uniform(0.004, 0.015))
        pos = rng.uniform([0.4, -0.12, 0.05], [0.5, 0.12, 0.11])
        rot = Rotation.from_rotvec(rng.uniform(-0.1, 0.1, 3)) * Rotation.from_euler("x", np.pi)
        out = []
        action = np.zeros(6)
        for t in range(steps):
            if t > 0:
                action = rng.uniform(-action_range, action_range)
                pos = pos + action[:3]
                rot = Rotation.from_rotvec(action[3:]) * rot
                depth = float(np.clip(depth - action[2] + 0.05 * action[4], 0.002, 0.02))
            fz = sh.stiffness * depth
            force = np.array([0.2 * fz * math.tanh(10 * action[0]), 0.1 * fz * math.sin(action[3] * 10), fz])
            wrench = np.concatenate([force, np.cross(lever, force)]) + rng.normal(0, 0.02, 6)
            dense, dn = sh.surface(cloud_points * 4, rng)
            q, qn = sh.bend(dense, dn, sh.bend_per_newton * fz)
            vis = ((viewpoint[None] - q) * qn).sum(axis=1) > 0
            q, qn = q[vis], qn[vis]
            k = _pick(rng, q.shape[0], cloud_points)
            cloud = np.clip(q[k] + rng.normal(0, 2e-3, (k.shape[0], 3)), -1, 1)
            quat = rot.as_quat()  # x, y, z, w
            true_surface = None
            if truth_points:
                truth_rng = np.random.default_rng([seed, 1, obj, traj, t])
                p_true, n_true = sh.surface(truth_points, truth_rng)
                true_surface = sh.bend(p_true, n_true, sh.bend_per_newton * fz)[0]
            out.append(
                StepData(
                    obj,
                    traj,
                    t,
                    cloud,
                    qn[k],
                    wrench,
                    np.concatenate([pos, quat]),
                    action,
                    viewpoint,
                    true_surface,
                )
            )
        return TrajectoryData(out)

    train, test, validation = [], [], []
    n_tv = train_trajectories + validation_trajectories
    for obj in range(num_objects):
        for j in range(n_tv + test_trajectories):
            split = train if j < train_trajectories else validation if j < n_tv else test
            split.append(trajectory(obj, j))
    return TrainingData(objects, train, test, validation)
