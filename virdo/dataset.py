"""Recordings -> :class:`virdo.data.TrainingData`, through the data contract in ``recordings/README.md``.

Only what a real rig records is read: per object its nominal scan (``/nominal`` cloud with normals and the
``normalization`` metadata of a ``nominal_scan`` session) and per step the ``/steps`` records (partial cloud
in the wrist frame with normals, averaged wrench, wrist pose, executed action). The simulated rig's
``/sim/truth`` channel is never opened here: it is for evaluation only.

Nominal shapes -> signed distances: on-surface points are the nominal cloud (normalized); off-surface
points are drawn near the surface (offsets along a normal-jittered direction, Gaussian with
``near_sigma`` in normalized units) and uniformly in [-1, 1]^3; their signed distance is the distance to
the nearest nominal point, signed by the side of that point's outward normal (negative inside, only when
clearly on the inner side: :data:`INSIDE_COS`). This is exact near the surface and a good approximation
away from it for the tools we scan; the nominal cloud has normals on both faces of a thin blade
(``nominal_scan`` shows both and merges them apart), so the sign flips correctly across it.

Trajectories (episodes) are split 9:1 into train/test per object, in episode order after a seeded shuffle
(the paper: 25 train + 3 test of 28). Held-out objects (``split: test`` in the rig config) are excluded.
A cache (``<recordings>/.virdo_cache/<key>.pkl``, keyed on the files' paths, sizes and modification times
and the options) makes a second run start fast.
"""

from __future__ import annotations

import hashlib
import json
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial import cKDTree

from rig.errors import RecordingError
from rig.messages import STEP_FLAG_WRENCH_UNDERFILLED
from virdo.data import ObjectData, StepData, TrainingData, TrajectoryData

CACHE_DIR = ".virdo_cache"
CACHE_VERSION = 2

#: Farther from the cloud than its sampling scale (the median distance of a sample to its 8th neighbour),
#: a point is inside only when the direction from its nearest cloud point makes an angle with that point's
#: normal whose cosine is below ``-INSIDE_COS``. Beyond a blade's rim the nearest point is on the rim, the
#: direction is nearly perpendicular to the face normals there and the plain sign test flips at random,
#: calling free space "inside" (0.17 % of uniform samples in the box of a sim spatula, against its true
#: surface, some 0.5 units from it); with 0.1, 0.04 %. Closer than that scale the nearest sample is too
#: coarse a proxy of the surface for an angle test, and its side alone decides.
INSIDE_COS = 0.1


@dataclass(frozen=True)
class DatasetOptions:
    """How recordings become training data."""

    n_off_near: int = 20000
    n_off_uniform: int = 10000
    near_sigma: float = 0.02
    test_fraction: float = 0.1
    seed: int = 0
    max_cloud_points: int = 4000
    include_test_objects: bool = False


@dataclass(frozen=True)
class SessionRef:
    path: Path
    protocol: str
    object_id: str
    split: str
    episodes: tuple[Path, ...]


def find_sessions(root: Path) -> list[SessionRef]:
    """Every session folder under ``root``, at any depth (``root`` itself may be one; hidden folders are
    skipped), with its complete episodes."""
    root = Path(root)
    if not root.is_dir():
        raise RecordingError(f"{root}: no such folder; record with `rig collect` first")
    metas = (
        [root / "session.yaml"]
        if (root / "session.yaml").is_file()
        else sorted(
            p
            for p in root.rglob("session.yaml")
            if not any(part.startswith(".") for part in p.relative_to(root).parts)
        )
    )
    out = []
    for meta in metas:
        try:
            info = yaml.safe_load(meta.read_text()) or {}
        except yaml.YAMLError as err:
            raise RecordingError(f"{meta}: unreadable session.yaml: {err}") from err
        obj = info.get("object")
        rig_objects = (info.get("rig") or {}).get("objects") or {}
        split = (rig_objects.get(obj) or {}).get("split", "train")
        episodes = tuple(sorted(p for p in meta.parent.glob("episode_*.mcap") if p.name.count(".") == 1))
        from rig.collect import session_protocol

        out.append(SessionRef(meta.parent, str(session_protocol(info)), str(obj), split, episodes))
    return out


CONTACT_PROTOCOLS = ("spatula_table", "wok", "bike_chain")


def sort_sessions(
    sessions: list[SessionRef],
) -> tuple[dict[str, Path], dict[str, list[Path]], dict[str, str]]:
    """``(nominal, contact, splits)`` of some sessions: per object its nominal_scan episode, its contact
    episodes in trajectory order (trajectory ``k`` of an object is ``contact[object][k]``), and its split
    (``train``/``test`` as the rig config named it)."""
    nominal: dict[str, Path] = {}
    contact: dict[str, list[Path]] = {}
    splits: dict[str, str] = {}
    for s in sessions:
        splits[s.object_id] = s.split
        if s.protocol == "nominal_scan":
            if s.episodes:
                nominal[s.object_id] = s.episodes[0]
        elif s.protocol in CONTACT_PROTOCOLS:
            contact.setdefault(s.object_id, []).extend(s.episodes)
    return nominal, {k: sorted(v) for k, v in contact.items()}, splits


def record_pose(rec) -> np.ndarray:
    """A ``StepRecord``'s wrist pose p_t, ``(7,)``: position (m, base frame), quaternion ``(x, y, z, w)``."""
    q = rec.wrist_pose.orientation
    return np.array([*rec.wrist_pose.position.to_array(), q.x, q.y, q.z, q.w])


def step_from_record(
    rec, object_index: int, trajectory: int, step: int, rng: np.random.Generator, max_points: int
) -> StepData:
    """One recorded ``StepRecord`` as :class:`StepData`: the cloud (at most ``max_points``, drawn with
    ``rng``) and its normals normalized with the step's recorded normalization; pose as position +
    quaternion (position only for 3-D actions, the chain)."""
    scale, offset = rec.norm_scale, np.asarray(rec.norm_offset, dtype=float)
    pts = rec.cloud.valid_xyz().astype(np.float64)
    nrm = np.stack([rec.cloud.field_array(f"normal_{a}") for a in "xyz"], axis=-1).reshape(-1, 3)
    pts, nrm = _subsample(pts, nrm, max_points, rng)
    pose = record_pose(rec)
    action = np.asarray(rec.action_executed, dtype=float)
    if action.shape[0] == 3:
        pose = pose[:3]
    return StepData(
        object_index, trajectory, step, (pts - offset) * scale, nrm, rec.wrench.to_array(), pose, action
    )


def trajectory_fingerprint(trajectory: TrajectoryData) -> str:
    """A content key of a trajectory (its poses, wrenches and actions as float32), the same however the
    recordings are re-read: ``rig train`` stores the keys of its train/test split in the run folder and
    ``rig eval`` uses them to tell trained-on trajectories from unseen ones."""
    h = hashlib.sha256()
    for s in trajectory.steps:
        for a in (s.pose, s.wrench, s.action):
            h.update(np.ascontiguousarray(a, dtype=np.float32).tobytes())
    return h.hexdigest()[:32]


def _cache_key(sessions: list[SessionRef], opts: DatasetOptions) -> str:
    h = hashlib.sha256(json.dumps([CACHE_VERSION, opts.__dict__], sort_keys=True, default=str).encode())
    for s in sessions:
        for ep in s.episodes:
            st = ep.stat()
            h.update(f"{ep.resolve()}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:24]


def load_nominal(episode: Path) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """``(points_wrist, normals, scale, offset)`` of a nominal_scan episode."""
    from rig import messages as m
    from rig.recorder import TOPIC_NOMINAL
    from rig.recording import read_episode

    ep = read_episode(episode)
    norm = ep.meta("normalization")
    if norm is None:
        raise RecordingError(
            f"{episode}: no 'normalization' metadata; it is not a finished nominal_scan episode"
        )
    cloud = None
    for _rec, msg in ep.decoded([TOPIC_NOMINAL]):
        cloud = msg
    if not isinstance(cloud, m.PointCloud2):
        raise RecordingError(
            f"{episode}: no {TOPIC_NOMINAL} cloud; re-run `rig collect --protocol nominal_scan`"
        )
    pts = cloud.xyz().astype(np.float64)
    nrm = (
        np.stack([cloud.field_array(f"normal_{a}") for a in "xyz"], axis=-1).reshape(-1, 3).astype(np.float64)
    )
    keep = np.isfinite(pts).all(axis=1) & np.isfinite(nrm).all(axis=1)
    offset = np.array([float(v) for v in str(norm["offset"]).split(",")])
    return pts[keep], nrm[keep], float(norm["scale"]), offset


def signed_distance_samples(
    points: np.ndarray,
    normals: np.ndarray,
    rng: np.random.Generator,
    n_near: int,
    n_uniform: int,
    sigma: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Off-surface points and their signed distances from an oriented cloud (normalized units)."""
    tree = cKDTree(points)
    idx = rng.integers(0, len(points), n_near)
    near = points[idx] + rng.normal(0.0, sigma, size=(n_near, 3))
    uniform = rng.uniform(-1.0, 1.0, size=(n_uniform, 3))
    q = np.concatenate([near, uniform])
    dist, nn = tree.query(q)
    side = np.einsum("ij,ij->i", q - points[nn], normals[nn])
    # the cloud's sampling scale: the median distance of a sample to its 8th neighbour; within it the
    # nearest sample's side decides, farther only a clear angle says "inside"
    reach = float(np.median(tree.query(points, k=min(9, len(points)))[0][:, -1]))
    inside = (side < 0) & ((dist <= reach) | (side < -INSIDE_COS * dist))
    sdf = np.where(inside, -dist, dist)
    return q.astype(np.float32), sdf.astype(np.float32)


def _subsample(
    a: np.ndarray, b: np.ndarray, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    if len(a) <= n:
        return a, b
    idx = rng.choice(len(a), n, replace=False)
    return a[idx], b[idx]


def build_training_data(
    root: Path, opts: DatasetOptions | None = None, *, use_cache: bool = True, say=print
) -> tuple[TrainingData, dict[str, dict]]:
    """Read every session under ``root`` into :class:`TrainingData`; returns it and the per-object
    normalization (``{object_id: {"scale": s, "offset": [x, y, z]}}``) that evaluation needs."""
    from rig.recording import iter_steps

    opts = opts or DatasetOptions()
    root = Path(root)
    sessions = find_sessions(root)
    if not sessions:
        raise RecordingError(
            f"{root}: no recordings (no session folder with a session.yaml); "
            "record some with `rig collect --protocol spatula_table`"
        )
    cache = root / CACHE_DIR / f"{_cache_key(sessions, opts)}.pkl"
    if use_cache and cache.is_file():
        with cache.open("rb") as f:
            return pickle.load(f)

    rng = np.random.default_rng(opts.seed)
    nominal, contact, splits = sort_sessions(sessions)
    wanted = sorted(o for o in contact if opts.include_test_objects or splits.get(o) != "test")
    if not wanted:
        raise RecordingError(
            f"{root}: no contact trajectories of training objects (spatula_table, wok, bike_chain)"
        )
    objects: list[ObjectData] = []
    norms: dict[str, dict] = {}
    train: list[TrajectoryData] = []
    test: list[TrajectoryData] = []
    for oi, obj in enumerate(wanted):
        if obj not in nominal and not obj.startswith("bike_chain"):
            raise RecordingError(
                f"{root}: object {obj!r} has trajectories but no nominal scan; record one with "
                f"`rig collect --protocol nominal_scan --object {obj}`"
            )
        trajectories: list[list[StepData]] = []
        scale = offset = None
        underfilled = 0
        for ep in contact[obj]:
            steps = []
            for rec in iter_steps(ep):
                scale, offset = rec.norm_scale, np.asarray(rec.norm_offset, dtype=float)
                if STEP_FLAG_WRENCH_UNDERFILLED in rec.flags.split(","):
                    # its wrench is an average of too few samples: leave the step out, and end the
                    # trajectory there so that no transition spans the gap
                    underfilled += 1
                    if steps:
                        trajectories.append(steps)
                    steps = []
                    continue
                tid = len(trajectories)
                steps.append(step_from_record(rec, oi, tid, len(steps), rng, opts.max_cloud_points))
            if steps:
                trajectories.append(steps)
        if underfilled:
            say(f"dataset: {obj}: left out {underfilled} step(s) flagged {STEP_FLAG_WRENCH_UNDERFILLED}")
        if not trajectories:
            raise RecordingError(f"{root}: object {obj!r}: its episodes hold no steps")
        if obj in nominal:
            p, n, scale, offset = load_nominal(nominal[obj])
            p = (p - offset) * scale
        else:  # the chain has no undeformed shape: its first observed configuration stands in
            first = trajectories[0][0]
            p, n = first.cloud.astype(np.float64), first.normals.astype(np.float64)
        off, sdf = signed_distance_samples(p, n, rng, opts.n_off_near, opts.n_off_uniform, opts.near_sigma)
        objects.append(ObjectData(obj, p, n, off, sdf))
        norms[obj] = {"scale": float(scale), "offset": [float(v) for v in offset]}
        order = rng.permutation(len(trajectories))
        n_test = max(1, round(len(trajectories) * opts.test_fraction)) if len(trajectories) > 1 else 0
        for rank, t in enumerate(order):
            (test if rank < n_test else train).append(TrajectoryData(trajectories[t]))
        say(
            f"dataset: {obj}: {len(p)} nominal points, {len(trajectories)} trajectories "
            f"({len(trajectories) - n_test} train, {n_test} test)"
        )
    data = TrainingData(objects, train, test)
    cache.parent.mkdir(parents=True, exist_ok=True)
    tmp = cache.with_suffix(".tmp")
    with tmp.open("wb") as f:
        pickle.dump((data, norms), f)
    tmp.replace(cache)
    return data, norms


SPLIT_FILE = "dataset.json"


def write_split(run_dir: Path, data: TrainingData, root: Path) -> Path:
    """Record which trajectories a run trains on: ``<run_dir>/dataset.json`` with the recordings folder, the
    object ids and per object the :func:`trajectory_fingerprint` of its train and test trajectories."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    ids = [o.object_id for o in data.objects]
    split: dict[str, dict[str, list[str]]] = {"train": {}, "test": {}}
    for name, trajs in (("train", data.train_trajectories), ("test", data.test_trajectories)):
        for t in trajs:
            split[name].setdefault(ids[t.object_index], []).append(trajectory_fingerprint(t))
    doc = {"recordings": str(Path(root).resolve()), "objects": ids, **split}
    path = run_dir / SPLIT_FILE
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    tmp.replace(path)
    return path


def read_split(run_dir: Path) -> dict | None:
    """The ``dataset.json`` of :func:`write_split`, or ``None`` when the run folder has none."""
    path = Path(run_dir) / SPLIT_FILE
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise RecordingError(
            f"{path}: not valid JSON ({err}); delete it to fall back to the dataset's split"
        ) from err
    if not isinstance(doc, dict) or not isinstance(doc.get("train"), dict):
        raise RecordingError(f"{path}: not a rig dataset split (no 'train' mapping); delete it or retrain")
    return doc
