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

Only complete episodes are read (``episode_end`` status ``complete``; :func:`rig.recording.episode_state`):
aborted ones only with ``include_aborted`` (``rig train --include-aborted``), unfinished, unreadable and
foreign files never; :func:`build_training_data` says how many it left out and why. A nominal scan is
always a complete one.

A split the protocol recorded decides train/test (``bike_chain``: the grid is ``train``, ``--split test``'s
random positions ``test``; the episode's ``split`` metadata, else the session's
``protocol.parameters.split``). Trajectories without one are split 9:1 into train/test per object, in episode
order after a seeded shuffle (the paper: 25 train + 3 test of 28). Of each object's training trajectories
``validation_fraction`` (at least one of three or more) are held out for validation
(:func:`validation_count`): training never fits them and stops a stage when their prediction losses stop
improving. Held-out objects (``split: test`` in the rig config) are excluded.
A cache (``<recordings>/.virdo_cache/<key>.npz``, keyed on the files' paths, sizes and modification times,
the options and a hash of this code, :func:`dataset_code_version`) makes a second run start fast. It holds
arrays and a JSON description only (``numpy.load(..., allow_pickle=False)``): a copied or shared recordings
folder cannot run code through it, and a damaged cache is rebuilt with a message.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from rig.contract import (
    ABORTED,
    CLOSED,
    COMPLETE,
    EPISODE_NOMINAL_EPISODE,
    EPISODE_NOMINAL_SHA256,
    EPISODE_SPLIT,
    META_EPISODE,
    META_NORMALIZATION,
    SESSION_NOMINAL,
    SPLITS,
    UNFINISHED,
    UNREADABLE,
    episode_files,
    session_extra,
    session_parameters,
    session_protocol,
)
from rig.errors import RecordingError
from rig.messages import STEP_FLAG_WRENCH_UNDERFILLED
from virdo.data import ObjectData, StepData, TrainingData, TrajectoryData

CACHE_DIR = ".virdo_cache"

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
    """How recordings become training data. ``include_aborted``: also read aborted episodes (closed
    cleanly but stopped early; their steps up to the stop are valid), which are left out by default."""

    n_off_near: int = 20000
    n_off_uniform: int = 10000
    near_sigma: float = 0.02
    test_fraction: float = 0.1
    #: of each object's training trajectories, this share (at least one where it has three or more) is
    #: held out for validation: training watches its prediction losses to stop when a stage converges
    validation_fraction: float = 0.1
    seed: int = 0
    max_cloud_points: int = 4000
    include_test_objects: bool = False
    #: give each step the scanner's viewpoint (from the session's rig frames and the wrist pose), so the
    #: free-space supervision casts its rays towards the real scanner (off: an orthographic guess)
    viewpoint: bool = True
    include_aborted: bool = False


#: Why an ``episode_NNNN.mcap`` file is left out (its state, :func:`rig.recording.episode_state`).
SKIP_REASONS = {
    ABORTED: "aborted (stopped early; pass --include-aborted to keep them)",
    UNFINISHED: "unfinished (the recording process died; `rig info --recover` makes a readable copy)",
    CLOSED: "closed without an episode_end record (not written by rig's recorder)",
    UNREADABLE: "unreadable (not an MCAP file)",
}


@dataclass(frozen=True)
class SessionRef:
    """A session folder: its protocol and object, the object's split in the rig config (``train``/``test``),
    the episodes a dataset reads (complete ones, and aborted ones with ``include_aborted``) and the
    ``episode_NNNN.mcap`` files it leaves out, each with its state."""

    path: Path
    protocol: str
    object_id: str
    split: str
    episodes: tuple[Path, ...]
    skipped: tuple[tuple[Path, str], ...] = ()
    nominal_sha256: str | None = None  # the nominal scan session.yaml says normalized it (extra.nominal)
    protocol_split: str | None = None  # the split the protocol recorded (protocol.parameters.split)
    #: the scanner's position in the base frame (m), from the session's rig config (``frames.camera_to_base``)
    camera: tuple[float, float, float] | None = None


def camera_position(info: dict) -> tuple[float, float, float] | None:
    """The scanner's position in the base frame from a session.yaml mapping (its rig config's
    ``frames.camera_to_base`` translation), or ``None`` when the session does not say."""
    frames = (info.get("rig") or {}).get("frames") or {}
    t = (frames.get("camera_to_base") or {}).get("translation")
    if t is None:
        return None
    try:
        v = tuple(float(x) for x in t)
    except (TypeError, ValueError):
        return None
    return v if len(v) == 3 and all(np.isfinite(v)) else None  # type: ignore[return-value]


def find_sessions(root: Path, *, include_aborted: bool = False) -> list[SessionRef]:
    """Every session folder under ``root``, at any depth (``root`` itself may be one; hidden folders are
    skipped), with its complete episodes (and aborted ones with ``include_aborted``). Unfinished,
    unreadable and foreign files are never read: they are listed in :attr:`SessionRef.skipped`."""
    from rig.recording import episode_state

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
        keep, skipped = [], []
        for ep in episode_files(meta.parent).values():
            state = episode_state(ep)
            if state == COMPLETE or (state == ABORTED and include_aborted):
                keep.append(ep)
            else:
                skipped.append((ep, state))
        ref = session_extra(info).get(SESSION_NOMINAL)
        sha = str(ref["sha256"]) if isinstance(ref, dict) and ref.get("sha256") else None
        protocol_split = session_parameters(info).get("split")
        if protocol_split is not None and protocol_split not in SPLITS:
            raise RecordingError(
                f"{meta}: protocol.parameters.split is {protocol_split!r}; "
                f"it must be one of {', '.join(SPLITS)}"
            )
        out.append(
            SessionRef(
                meta.parent,
                str(session_protocol(info)),
                str(obj),
                split,
                tuple(keep),
                tuple(skipped),
                sha,
                protocol_split,
                camera_position(info),
            )
        )
    return out


def describe_skipped(sessions: list[SessionRef]) -> str | None:
    """One line on the episodes :func:`find_sessions` left out, by reason, e.g. ``skipped 3 of 12 episode(s):
    2 aborted (...), 1 unfinished (...)``; ``None`` when none was."""
    skipped = [(p, st) for s in sessions for p, st in s.skipped]
    if not skipped:
        return None
    total = len(skipped) + sum(len(s.episodes) for s in sessions)
    counts: dict[str, int] = {}
    for _p, st in skipped:
        counts[st] = counts.get(st, 0) + 1
    parts = [f"{n} {SKIP_REASONS.get(st, st)}" for st, n in sorted(counts.items())]
    return f"skipped {len(skipped)} of {total} episode file(s): " + ", ".join(parts)


CONTACT_PROTOCOLS = ("spatula_table", "wok", "bike_chain")


def sort_sessions(
    sessions: list[SessionRef],
) -> tuple[dict[str, list[Path]], dict[str, list[Path]], dict[str, str]]:
    """``(nominal, contact, splits)`` of some sessions: per object its complete nominal_scan episodes (the
    candidates :func:`resolve_nominal` picks from; also with ``include_aborted`` only complete ones: an
    aborted scan has no merged cloud), its contact episodes in trajectory order (trajectory ``k`` of an
    object is ``contact[object][k]``), and its split (``train``/``test`` as the rig config named it)."""
    from rig.recording import episode_state

    nominal: dict[str, list[Path]] = {}
    contact: dict[str, list[Path]] = {}
    splits: dict[str, str] = {}
    for s in sessions:
        splits[s.object_id] = s.split
        if s.protocol == "nominal_scan":
            scans = [ep for ep in s.episodes if episode_state(ep) == COMPLETE]
            nominal.setdefault(s.object_id, []).extend(scans)
        elif s.protocol in CONTACT_PROTOCOLS:
            contact.setdefault(s.object_id, []).extend(s.episodes)
    return nominal, {k: sorted(v) for k, v in contact.items()}, splits


def episode_cameras(sessions: list[SessionRef]) -> dict[Path, tuple[float, float, float] | None]:
    """The scanner position (base frame, m) each episode was recorded with (its session's rig config)."""
    return {ep: s.camera for s in sessions for ep in s.episodes}


#: Contact protocols whose steps are normalized without a nominal scan (a fixed box around the object's
#: reach, recorded with every step): the chain has no undeformed shape to scan.
NO_NOMINAL_PROTOCOLS = ("bike_chain",)


def needs_nominal(episodes: list[Path], sessions: list[SessionRef]) -> bool:
    """Whether contact ``episodes`` were normalized by a nominal scan (not only ``bike_chain`` ones)."""
    protocols = {s.path: s.protocol for s in sessions}
    return any(protocols.get(ep.parent) not in NO_NOMINAL_PROTOCOLS for ep in episodes)


def recorded_split(episode: Path, session: SessionRef | None) -> str | None:
    """The split a protocol recorded for a contact episode: its ``episode`` record's ``split``, else its
    session's ``protocol.parameters.split``; ``None`` where none was recorded (then the 9:1 split decides)."""
    found = _episode_record(episode).get(EPISODE_SPLIT) or (session.protocol_split if session else None)
    if found is not None and found not in SPLITS:
        raise RecordingError(f"{episode}: recorded split {found!r}; it must be one of {', '.join(SPLITS)}")
    return found


def _episode_record(episode: Path) -> dict[str, str]:
    from rig.recording import read_episode

    return read_episode(episode).meta(META_EPISODE) or {}


def _normalization_of_steps(episode: Path) -> tuple[float, np.ndarray] | None:
    from rig.recording import iter_steps

    for rec in iter_steps(episode):
        return float(rec.norm_scale), np.asarray(rec.norm_offset, dtype=float)
    return None


def _normalization_of_scan(scan: Path) -> tuple[float, np.ndarray] | None:
    from rig.recording import read_episode

    norm = read_episode(scan).meta(META_NORMALIZATION)
    if norm is None:
        return None
    return float(norm["scale"]), np.array([float(v) for v in str(norm["offset"]).split(",")])


def same_normalization(a: tuple[float, np.ndarray] | None, b: tuple[float, np.ndarray] | None) -> bool:
    """Two ``(scale, offset)`` pairs are the same normalization (up to float64 text round trips)."""
    if a is None or b is None:
        return False
    return bool(
        np.isclose(a[0], b[0], rtol=1e-12, atol=0.0) and np.allclose(a[1], b[1], rtol=0.0, atol=1e-12)
    )


def resolve_nominal(
    object_id: str, scans: list[Path], episodes: list[Path], sessions: list[SessionRef], root: Path
) -> Path:
    """The one nominal scan of ``object_id`` that normalized its contact ``episodes``, among the complete
    nominal_scan episodes ``scans`` under ``root``.

    Each contact episode records the content hash of its nominal scan (``nominal_sha256`` in its
    ``episode`` record and its session.yaml, :func:`rig.recording.nominal_sha256`): exactly that scan is
    used. Episodes recorded before rig recorded the hash are matched by the normalization their steps carry.
    Raises :class:`RecordingError` when the episodes name different scans (an object scanned twice, each scan
    normalizing some sessions), when the scan they name is not under ``root``, or when no scan (or more than
    one different scan) matches an older episode's normalization."""
    from rig.recording import nominal_sha256

    by_dir = {s.path: s for s in sessions}
    hashes: dict[Path, str] = {}

    def digest(scan: Path) -> str:
        if scan not in hashes:
            hashes[scan] = nominal_sha256(scan)
        return hashes[scan]

    named: dict[str, list[Path]] = {}  # hash -> the episodes that name it
    where: dict[str, str] = {}  # hash -> the path an episode recorded for it
    for ep in episodes:
        record = _episode_record(ep)
        session = by_dir.get(ep.parent)
        sha = record.get(EPISODE_NOMINAL_SHA256) or (session.nominal_sha256 if session else None)
        if sha:
            where.setdefault(sha, record.get(EPISODE_NOMINAL_EPISODE, "(path not recorded)"))
        else:  # recorded before the hash was: the scan whose normalization its steps carry
            norm = _normalization_of_steps(ep)
            if norm is None:
                continue  # no steps: nothing was normalized
            matches = sorted(
                {digest(sc) for sc in scans if same_normalization(_normalization_of_scan(sc), norm)}
            )
            if not matches:
                raise RecordingError(
                    f"{ep}: no complete nominal scan of {object_id!r} under {root} has the normalization its "
                    f"steps carry (scale {norm[0]:.6g}, offset {np.round(norm[1], 6).tolist()}); copy the "
                    "nominal_scan session it was recorded with into the recordings folder"
                )
            if len(matches) > 1:
                raise RecordingError(
                    f"{ep}: {len(matches)} different nominal scans of {object_id!r} under {root} have the "
                    "normalization its steps carry and the episode does not record which one it was; keep "
                    "only the one it was recorded with in the recordings folder"
                )
            sha = matches[0]
        named.setdefault(str(sha), []).append(ep)
    if not named:
        raise RecordingError(f"{root}: object {object_id!r}: its episodes hold no steps")
    if len(named) > 1:
        listed = "; ".join(
            f"{sha[:12]}... ({', '.join(sorted({e.parent.name for e in eps}))})"
            for sha, eps in sorted(named.items())
        )
        raise RecordingError(
            f"{root}: object {object_id!r} was normalized by {len(named)} different nominal scans: {listed}. "
            "An object has one nominal shape: train on the sessions of one scan (move the others out of the "
            "recordings folder) or record them again against one scan"
        )
    ((sha, eps),) = named.items()
    for scan in scans:
        if digest(scan) == sha:
            return scan
    raise RecordingError(
        f"{root}: object {object_id!r}: session {eps[0].parent.name} was normalized by the nominal scan "
        f"{where.get(sha, '(path not recorded)')} (sha256 {sha[:12]}...), which is not a complete "
        f"nominal_scan episode under {root} ({len(scans)} other scan(s) of it are); copy that nominal_scan "
        "session into the recordings folder"
    )


def record_pose(rec) -> np.ndarray:
    """A ``StepRecord``'s wrist pose p_t, ``(7,)``: position (m, base frame), quaternion ``(x, y, z, w)``."""
    q = rec.wrist_pose.orientation
    return np.array([*rec.wrist_pose.position.to_array(), q.x, q.y, q.z, q.w])


def step_from_record(
    rec,
    object_index: int,
    trajectory: int,
    step: int,
    rng: np.random.Generator,
    max_points: int,
    camera: tuple[float, float, float] | np.ndarray | None = None,
) -> StepData:
    """One recorded ``StepRecord`` as :class:`StepData`: the cloud (at most ``max_points``, drawn with
    ``rng``) and its normals normalized with the step's recorded normalization; pose as position +
    quaternion (position only for 3-D actions, the chain). ``camera``: the scanner's position in the base
    frame (:func:`camera_position`); it becomes the step's ``viewpoint`` in the normalized wrist frame
    (the wrist pose at the scan), which the free-space supervision of training casts its rays towards."""
    scale, offset = rec.norm_scale, np.asarray(rec.norm_offset, dtype=float)
    pts = rec.cloud.valid_xyz().astype(np.float64)
    nrm = np.stack([rec.cloud.field_array(f"normal_{a}") for a in "xyz"], axis=-1).reshape(-1, 3)
    pts, nrm = _subsample(pts, nrm, max_points, rng)
    pose = record_pose(rec)
    viewpoint = None
    if camera is not None:
        R = Rotation.from_quat(pose[3:]).as_matrix()
        viewpoint = (R.T @ (np.asarray(camera, dtype=float) - pose[:3]) - offset) * scale
    action = np.asarray(rec.action_executed, dtype=float)
    if action.shape[0] == 3:
        pose = pose[:3]
    return StepData(
        object_index,
        trajectory,
        step,
        (pts - offset) * scale,
        nrm,
        rec.wrench.to_array(),
        pose,
        action,
        viewpoint,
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


# --- the dataset cache -----------------------------------------------------------------------------------
#: What the cache file holds and how; bump it when :func:`_save_cache`'s layout changes. The cache key also
#: holds :func:`dataset_code_version`, so any change to the code that builds the data starts a new cache.
CACHE_FORMAT = 3
#: The dataclasses a cache may name (decoding never looks a type up by an arbitrary name).
_CACHE_TYPES = {c.__name__: c for c in (ObjectData, StepData, TrajectoryData, TrainingData)}
_META = "__meta__"


def dataset_code_version() -> str:
    """A hash of the code that turns recordings into :class:`TrainingData` (this module and
    :mod:`virdo.data`): part of the cache key, so a cache made by other code is never read."""
    h = hashlib.sha256()
    for path in (Path(__file__), Path(__file__).with_name("data.py")):
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def _cache_key(sessions: list[SessionRef], opts: DatasetOptions) -> str:
    h = hashlib.sha256(
        json.dumps(
            [CACHE_FORMAT, dataset_code_version(), opts.__dict__], sort_keys=True, default=str
        ).encode()
    )
    for s in sessions:
        for ep in s.episodes:
            st = ep.stat()
            h.update(f"{ep.resolve()}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:24]


def _encode(value: Any, arrays: dict[str, np.ndarray]) -> Any:
    """A JSON-able description of ``value``; its arrays go into ``arrays`` (``a<N>``)."""
    if isinstance(value, np.ndarray):
        name = f"a{len(arrays)}"
        arrays[name] = value
        return {"__array__": name}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        kind = type(value).__name__
        if _CACHE_TYPES.get(kind) is not type(value):
            raise TypeError(f"the dataset cache cannot store a {kind}")
        return {
            "__dataclass__": kind,
            "fields": {f.name: _encode(getattr(value, f.name), arrays) for f in dataclasses.fields(value)},
        }
    if isinstance(value, list | tuple):
        return [_encode(v, arrays) for v in value]
    if isinstance(value, dict):
        return {str(k): _encode(v, arrays) for k, v in value.items()}
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, str | int | float | bool):
        return value
    raise TypeError(f"the dataset cache cannot store a {type(value).__name__}")


def _decode(doc: Any, arrays: Any) -> Any:
    if isinstance(doc, list):
        return [_decode(v, arrays) for v in doc]
    if isinstance(doc, dict) and "__array__" in doc:
        return np.ascontiguousarray(arrays[str(doc["__array__"])])
    if isinstance(doc, dict) and "__dataclass__" in doc:
        cls = _CACHE_TYPES[str(doc["__dataclass__"])]  # KeyError: not a type the cache writes
        fields = {k: _decode(v, arrays) for k, v in doc["fields"].items()}
        obj = cls(**fields)  # validated as when it was built (shapes, finite values, ...)
        for name, v in fields.items():
            if isinstance(v, np.ndarray):
                setattr(obj, name, v)  # the stored values exactly (validation renormalizes normals)
        return obj
    if isinstance(doc, dict):
        return {k: _decode(v, arrays) for k, v in doc.items()}
    return doc


def _save_cache(path: Path, data: TrainingData, norms: dict[str, dict]) -> None:
    """``(data, norms)`` as one ``.npz`` file (no pickle): the arrays, and a JSON description of the
    containers in the member ``__meta__``; written to a temporary file and renamed into place."""
    arrays: dict[str, np.ndarray] = {}
    doc = {"format": CACHE_FORMAT, "data": _encode(data, arrays), "norms": _encode(norms, arrays)}
    arrays[_META] = np.frombuffer(json.dumps(doc).encode(), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with tmp.open("wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _load_cache(path: Path) -> tuple[TrainingData, dict[str, dict]]:
    """The ``(data, norms)`` of :func:`_save_cache`; any damage raises (the caller rebuilds). Never
    unpickles anything (``allow_pickle=False``)."""
    with np.load(path, allow_pickle=False) as arrays:
        doc = json.loads(bytes(arrays[_META]).decode())
        if not isinstance(doc, dict) or doc.get("format") != CACHE_FORMAT:
            raise ValueError(f"cache format {doc.get('format') if isinstance(doc, dict) else doc!r}")
        data = _decode(doc["data"], arrays)
        norms = _decode(doc["norms"], arrays)
    if not isinstance(data, TrainingData) or not isinstance(norms, dict):
        raise ValueError("not a dataset cache")
    return data, norms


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


def validation_count(n_train: int, fraction: float) -> int:
    """How many of an object's ``n_train`` training trajectories validation takes: ``round(fraction *
    n_train)``, at least one when there are three or more (and ``fraction > 0``), none with fewer."""
    if fraction <= 0 or n_train < 3:
        return 0
    return min(n_train - 2, max(1, round(n_train * fraction)))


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
    sessions = find_sessions(root, include_aborted=opts.include_aborted)
    if not sessions:
        raise RecordingError(
            f"{root}: no recordings (no session folder with a session.yaml); "
            "record some with `rig collect --protocol spatula_table`"
        )
    skipped = describe_skipped(sessions)
    if skipped is not None:
        say(f"dataset: {skipped}")
    cache = root / CACHE_DIR / f"{_cache_key(sessions, opts)}.npz"
    if use_cache and cache.is_file():
        try:
            return _load_cache(cache)
        except Exception as err:  # damaged, truncated, foreign: never fatal, the recordings are the truth
            say(f"dataset: the cache {cache} is damaged ({type(err).__name__}: {err}); rebuilding it")

    rng = np.random.default_rng(opts.seed)
    nominal, contact, splits = sort_sessions(sessions)
    cameras = episode_cameras(sessions) if opts.viewpoint else {}
    wanted = sorted(o for o in contact if opts.include_test_objects or splits.get(o) != "test")
    empty = {}  # objects whose every episode was skipped: left out, said why
    for obj in [o for o in wanted if not contact[o]]:
        left_out = [st for se in sessions if se.object_id == obj for _p, st in se.skipped]
        if left_out:
            empty[obj] = f"{len(left_out)} skipped: {', '.join(sorted(set(left_out)))}"
            say(f"dataset: {obj}: no complete episode ({empty[obj]}); left out")
    wanted = [o for o in wanted if o not in empty]
    if not wanted:
        if empty:
            raise RecordingError(
                f"{root}: no complete episode of any training object ("
                + "; ".join(f"{o}: {why}" for o, why in empty.items())
                + "); pass --include-aborted to train on aborted ones"
            )
        raise RecordingError(
            f"{root}: no contact trajectories of training objects (spatula_table, wok, bike_chain)"
        )
    objects: list[ObjectData] = []
    norms: dict[str, dict] = {}
    train: list[TrajectoryData] = []
    test: list[TrajectoryData] = []
    validation: list[TrajectoryData] = []
    for oi, obj in enumerate(wanted):
        scan = scan_norm = None
        if needs_nominal(contact[obj], sessions):
            if not nominal.get(obj):
                raise RecordingError(
                    f"{root}: object {obj!r} has trajectories but no nominal scan; record one with "
                    f"`rig collect --protocol nominal_scan --object {obj}`"
                )
            scan = resolve_nominal(obj, nominal[obj], contact[obj], sessions, root)
            scan_norm = _normalization_of_scan(scan)
        by_dir = {se.path: se for se in sessions}
        trajectories: list[list[StepData]] = []
        recorded: list[str | None] = []  # per trajectory: the split its protocol recorded
        scale = offset = None
        underfilled = 0
        for ep in contact[obj]:
            steps = []
            for rec in iter_steps(ep):
                scale, offset = rec.norm_scale, np.asarray(rec.norm_offset, dtype=float)
                if scan is not None and not same_normalization((float(scale), offset), scan_norm):
                    raise RecordingError(
                        f"{ep}: step {rec.step} is normalized with scale {float(scale):.6g}, offset "
                        f"{np.round(offset, 6).tolist()}, but the nominal scan the episode names ({scan}) "
                        "has another normalization; the recording is inconsistent (record it again)"
                    )
                if STEP_FLAG_WRENCH_UNDERFILLED in rec.flags.split(","):
                    # its wrench is an average of too few samples: leave the step out, and end the
                    # trajectory there so that no transition spans the gap
                    underfilled += 1
                    if steps:
                        trajectories.append(steps)
                        recorded.append(recorded_split(ep, by_dir.get(ep.parent)))
                    steps = []
                    continue
                tid = len(trajectories)
                steps.append(
                    step_from_record(rec, oi, tid, len(steps), rng, opts.max_cloud_points, cameras.get(ep))
                )
            if steps:
                trajectories.append(steps)
                recorded.append(recorded_split(ep, by_dir.get(ep.parent)))
        if underfilled:
            say(f"dataset: {obj}: left out {underfilled} step(s) flagged {STEP_FLAG_WRENCH_UNDERFILLED}")
        if not trajectories:
            raise RecordingError(f"{root}: object {obj!r}: its episodes hold no steps")
        if scan is not None:
            p, n, scale, offset = load_nominal(scan)
            p = (p - offset) * scale
        else:  # the chain has no undeformed shape: its first observed configuration stands in
            first = trajectories[0][0]
            p, n = first.cloud.astype(np.float64), first.normals.astype(np.float64)
        off, sdf = signed_distance_samples(p, n, rng, opts.n_off_near, opts.n_off_uniform, opts.near_sigma)
        objects.append(ObjectData(obj, p, n, off, sdf))
        norms[obj] = {"scale": float(scale), "offset": [float(v) for v in offset]}
        # the split a protocol recorded decides; the seeded 9:1 split only the trajectories without one
        free = [k for k, sp in enumerate(recorded) if sp is None]
        order = rng.permutation(len(free))
        n_free_test = max(1, round(len(free) * opts.test_fraction)) if len(free) > 1 else 0
        split_of = {k: sp for k, sp in enumerate(recorded) if sp is not None}
        split_of.update({free[t]: "test" if rank < n_free_test else "train" for rank, t in enumerate(order)})
        ordered = [free[t] for t in order] + [k for k in range(len(trajectories)) if recorded[k] is not None]
        # of the training trajectories, validation holds some out (the first of the shuffled order)
        train_ks = [k for k in ordered if split_of[k] == "train"]
        n_val = validation_count(len(train_ks), opts.validation_fraction)
        for k in train_ks[:n_val]:
            split_of[k] = "validation"
        for k in ordered:
            {"test": test, "validation": validation, "train": train}[split_of[k]].append(
                TrajectoryData(trajectories[k])
            )
        n_test = sum(1 for sp in split_of.values() if sp == "test")
        n_recorded = len(trajectories) - len(free)
        say(
            f"dataset: {obj}: {len(p)} nominal points, {len(trajectories)} trajectories "
            f"({len(trajectories) - n_test - n_val} train, {n_val} validation, {n_test} test"
            + (f"; {n_recorded} by the split the protocol recorded" if n_recorded else "")
            + ")"
        )
    data = TrainingData(objects, train, test, validation)
    try:
        _save_cache(cache, data, norms)
    except OSError as err:  # a read-only recordings folder: train anyway, from scratch next time
        say(f"dataset: could not write the cache {cache} ({err}); the next run reads the recordings again")
    return data, norms


SPLIT_FILE = "dataset.json"


def write_split(run_dir: Path, data: TrainingData, root: Path, *, include_aborted: bool = False) -> Path:
    """Record which trajectories a run trains on: ``<run_dir>/dataset.json`` with the recordings folder, the
    object ids, whether aborted episodes were read (``include_aborted``: ``rig eval`` reads the same) and per
    object the :func:`trajectory_fingerprint` of its train and test trajectories."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    ids = [o.object_id for o in data.objects]
    split: dict[str, dict[str, list[str]]] = {"train": {}, "validation": {}, "test": {}}
    for name, trajs in (
        ("train", data.train_trajectories),
        ("validation", data.validation_trajectories),
        ("test", data.test_trajectories),
    ):
        for t in trajs:
            split[name].setdefault(ids[t.object_index], []).append(trajectory_fingerprint(t))
    doc = {
        "recordings": str(Path(root).resolve()),
        "objects": ids,
        "include_aborted": bool(include_aborted),
        **split,
    }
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
