"""``rig eval``: state estimation and prediction with a trained VIRDO++ run, scored as the paper scores it.

From a run folder (``rig train``) and a recordings folder it runs, for every contact trajectory:

- **VIRDO++** -- the particle filter of :mod:`virdo.filter` (paper Alg. 1): estimation at ``t`` from the
  measurement at ``t`` (the visible, occluded cloud, the wrench and the pose), prediction of ``t + 1``
  from the state at ``t`` and the action ``a_t`` only;
- **w/o c_t** -- the ablation trained without the contact latent (``rig train --with-ablation`` puts it in
  ``<run>/wo_contact/``): deterministic, ``z_t = F(f_t, p_t)``; prediction
  ``f_hat_{t+1} = A(alpha, z_t, a_t)`` and ``z_{t+1} = F(f_hat_{t+1}, p_{t+1})`` (no particles: nothing to
  filter);
- **rigid** -- the rigid-body assumption: the nominal shape ``O(x | alpha)`` held in the wrist frame at the
  measured pose, for estimation and prediction alike; its wrench prediction is the last measurement held
  (``f_hat_{t+1} = f_t``), the best a model without dynamics can do.

**Splits.** A trajectory of an object the run was trained on is ``train`` when its content key
(:func:`virdo.dataset.trajectory_fingerprint`) is among the run's training trajectories
(``<run>/dataset.json``; without it, the split :func:`virdo.dataset.build_training_data` makes of these
recordings), ``validation`` when it is among the run's validation trajectories (held out of training to
decide convergence; reported in ``report.json``, not in the paper's tables), else ``test`` (the paper's
"unseen trajectories" of train objects). Objects the run does not
know, or that the rig config holds out (``split: test``), are **unseen objects**: their object code is
inferred from their nominal scan (:func:`virdo.filter.infer_object_code`, object module frozen), then the
same estimation and prediction run on all their trajectories (the paper's "Test Obj." columns).

**Ground truth.** On the simulated rig, the ``/sim/truth`` message of each scan (matched by
``scan_sequence`` = the step's ``cloud_sequence``): the full deformed surface, normalized with the step's
normalization. On a real rig, as in the paper: the step's unoccluded observed cloud. On both, the contact
line is the paper's: the two farthest ground-truth points with base ``z <= table_height + contact_eps``;
the estimate's is the two farthest table-plane points where the SDF is ``<= contact_tolerance`` (the same
2 mm band by default). The contact line is defined on the table plane: steps of episodes recorded on another
surface (the ``surface`` an episode records, ``wok`` for the wok protocol) are left out of the contact-line
table and counted (``contact_line_left_out`` in ``report.json``, a sentence under Tab. 2 in ``report.md``);
their Chamfer and wrench numbers are scored as every other step's.

**The filter's prior** (paper: N(0, 0.01) for the initial particles, the explorers and the propagation
noise): N(0, s^2) with s the std of the run's trained contact latents (:func:`latent_std`), unless
``prior_std`` says otherwise; Refine's step is :data:`REFINE_LR_PER_PRIOR_STD` times s (2e-3 at s = 0.01).
The latents' scale is arbitrary to the networks and depends on the training (0.015-0.04 measured here): a
prior narrower than the latents the dynamics were trained on leaves the particles where no trained state
is.

**Occlusion** (paper: "occlusions at the bottom 0.15 x spatula-height"): the filter sees the step's cloud
without the points in the bottom ``occlusion`` fraction of the tool's height, height measured along the tool
axis (:data:`rig.processing.TOOL_UP_WRIST`) over the object's nominal scan
(:func:`rig.processing.bottom_band_mask` with the nominal as reference). Applied to test trajectories and
unseen objects, as the paper's test sets; training trajectories are seen whole (``occlude_train``).

**Metrics** (:mod:`virdo.metrics`): Chamfer x1e3 of 5600 marching-cubes points (``resolution`` per axis over
[-1, 1]^3) against 5600 ground-truth points; the contact line from the SDF on the table plane (endpoint
error in mm); wrench prediction errors (signed per component, and force/torque/6-D norms) against the
measured averaged wrench of step ``t + 1``. A step whose SDF has no surface in the box cannot be meshed: it
is counted (``failed``) and left out of the means, never silently.

**Output** (``out``): ``report.json`` (configuration, every step's numbers, the summaries), ``report.md`` (the
paper's tables with its numbers beside ours) and ``reconstruction.png``, ``errors.png``,
``contact_line.png``.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from rig.contract import EPISODE_SURFACE, META_EPISODE, PROTOCOL_SURFACES
from rig.errors import RecordingError, RigError
from rig.processing import TOOL_UP_WRIST, Normalization, bottom_band_mask
from virdo.data import StepData, TrajectoryData
from virdo.dataset import (
    build_training_data,
    describe_skipped,
    find_sessions,
    load_nominal,
    needs_nominal,
    read_split,
    record_pose,
    resolve_nominal,
    sort_sessions,
    step_from_record,
    trajectory_fingerprint,
)
from virdo.filter import (
    DeformedSDF,
    FilterConfig,
    NominalSDF,
    ParticleFilter,
    RefineConfig,
    infer_object_code,
)
from virdo.mesh import MeshError, surface_points
from virdo.metrics import (
    COMPONENTS,
    MetricError,
    chamfer_x1e3,
    contact_cluster_from_points,
    contact_cluster_from_sdf,
    contact_line,
    contact_line_error_mm,
    normalized_to_base,
    summarize,
)
from virdo.model import Virdo
from virdo.train import load_run

__all__ = [
    "ABLATION_DIR",
    "METHODS",
    "PAPER",
    "EvalConfig",
    "EvalError",
    "EvalTrajectory",
    "GroundTruth",
    "comparison",
    "comparison_block",
    "evaluate",
    "format_comparison",
    "format_main_tables",
    "latent_std",
    "load_trajectories",
]

TOPIC_STEPS = "/steps"
TOPIC_TRUTH = "/sim/truth"
ABLATION_DIR = "wo_contact"
METHODS = ("virdo", "wo_contact", "rigid")
METHOD_TITLES = {"virdo": "VIRDO++", "wo_contact": "w/o c_t", "rigid": "Rigid"}
KINDS = ("estimation", "prediction")

#: The paper's numbers (CoRL 2022), mean (std), for the tables of the report.
PAPER: dict[str, Any] = {
    # Tab. 1: CD x1e3, spatula w/ table and bike chain
    "table1": {
        "spatula": {
            ("train", "estimation"): (0.777, 0.215),
            ("train", "prediction"): (0.830, 0.330),
            ("test", "estimation"): (0.934, 0.210),
            ("test", "prediction"): (1.041, 0.348),
        },
        "chain": {
            ("train", "estimation"): (0.708, 0.331),
            ("train", "prediction"): (0.762, 0.224),
            ("test", "estimation"): (0.760, 0.234),
            ("test", "prediction"): (1.247, 0.391),
        },
    },
    # Tab. 3: ablation (train objects' unseen trajectories) and unseen objects
    "table3": {
        "nominal": {"virdo": (0.65, 0.08), "unseen": [(1.08, None), (1.29, None)]},
        "estimation": {
            "virdo": (0.93, 0.21),
            "wo_contact": (1.18, 0.35),
            "rigid": (16.66, 11.51),
            "unseen": [(1.39, 0.20), (1.56, 0.29)],
        },
        "prediction": {
            "virdo": (1.04, 0.35),
            "wo_contact": (1.09, 0.25),
            "rigid": (15.16, 10.57),
            "unseen": [(1.54, 0.45), (2.40, 1.08)],
        },
        "wrench": {
            "virdo": (1.14, 1.05),
            "wo_contact": (1.04, 1.01),
            "rigid": (1.63, 0.89),
            "unseen": [(1.50, 1.00), (2.14, 1.75)],
        },
    },
    # Tab. 2: contact line L2 error [mm]
    "table2": {
        "estimation": {"virdo": (6.647, 4.806), "wo_contact": (9.872, 5.725), "rigid": (21.203, 7.031)},
        "prediction": {"virdo": (7.198, 4.439), "wo_contact": (9.356, 5.978), "rigid": (22.572, 6.990)},
    },
    # Tab. 5 (appendix): signed wrench prediction error per component, mean (std)
    "table5": {
        "spatula train": [
            (0.01, 0.31),
            (-0.00, 0.36),
            (0.03, 0.65),
            (-0.00, 0.11),
            (0.00, 0.09),
            (0.00, 0.02),
        ],
        "spatula test": [
            (-0.03, 0.35),
            (0.08, 0.54),
            (-0.28, 1.60),
            (-0.02, 0.16),
            (-0.01, 0.11),
            (-0.00, 0.02),
        ],
        "chain train": [(0.02, 0.01), (0.01, 0.01), (0.02, 0.01), (-0.01, 0.00), (0.00, 0.01), (0.01, 0.00)],
        "chain test": [(0.02, 0.06), (0.01, 0.03), (0.03, 0.01), (-0.00, 0.00), (0.00, 0.01), (0.00, 0.00)],
    },
}


#: Refine's Adam step size per unit of the prior's std: 2e-3 at the paper's N(0, 0.01) (RefineConfig's
#: default), so that e = 10 epochs reach about two prior stds whatever scale the run's latents have.
REFINE_LR_PER_PRIOR_STD = 0.2


def latent_std(model: Virdo) -> float:
    """The std of a model's trained contact latents (all rows and components), the filter's prior by
    default (``EvalConfig.prior_std``); 0.01 (the paper's) for a model without any."""
    w = model.contact_latents.weight.detach()
    return float(w.std()) if w.numel() > 1 else 0.01


class EvalError(RigError, ValueError):
    """Inputs evaluation cannot work from (a run that does not match the recordings, bad settings)."""


# ------------------------------------------------------------------------------------------------------------
# Configuration
# ------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EvalConfig:
    """How ``rig eval`` runs (module doc). The first five are the paper's filter settings (appendix)."""

    particles: int = 40
    gamma: float = 0.7
    epochs: int = 10
    explore: float = 0.25
    occlusion: float = 0.15
    occlude_train: bool = False
    refine_points: int = 500
    surface_points: int = 5600
    resolution: int = 256
    contact_eps: float = 0.002
    contact_tolerance: float = 0.002
    contact_spacing: float = 0.01
    table_height: float = 0.0
    object_code_steps: int = 500
    prior_std: float | None = None
    refine_lr: float | None = None
    max_trajectories: int | None = None
    train_trajectories: int | None = None
    include_validation: bool = False
    max_cloud_points: int = 4000
    figure_steps: int = 4
    seed: int = 0

    def __post_init__(self) -> None:
        def integer(name: str, lo: int) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise EvalError(f"{_flag(name)} must be an integer >= {lo}, got {v!r}")

        for name, lo in (
            ("particles", 1),
            ("epochs", 0),
            ("refine_points", 1),
            ("surface_points", 1),
            ("resolution", 8),
            ("object_code_steps", 1),
            ("max_cloud_points", 1),
            ("figure_steps", 1),
            ("seed", 0),
        ):
            integer(name, lo)
        if self.max_trajectories is not None:
            integer("max_trajectories", 1)
        if self.train_trajectories is not None:
            integer("train_trajectories", 0)
        if not isinstance(self.include_validation, bool):
            raise EvalError(f"include_validation must be true or false, got {self.include_validation!r}")
        for name in ("prior_std", "refine_lr"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise EvalError(f"{_flag(name)} must be a number > 0 (or left out: auto), got {v!r}")
        if not (isinstance(self.gamma, int | float) and math.isfinite(self.gamma) and self.gamma >= 0):
            raise EvalError(f"--gamma must be a finite number >= 0, got {self.gamma!r}")
        if not (isinstance(self.explore, int | float) and 0.0 <= self.explore <= 1.0):
            raise EvalError(f"--explore must be a fraction in [0, 1] (0.25 = 25 %), got {self.explore!r}")
        if not (isinstance(self.occlusion, int | float) and 0.0 <= self.occlusion < 1.0):
            raise EvalError(
                f"--occlusion must be in [0, 1) (0.15 = the bottom 15 % of the tool), got {self.occlusion!r}"
            )
        for name in ("contact_eps", "contact_tolerance", "contact_spacing"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise EvalError(f"{_flag(name)} must be a number > 0, got {v!r}")

    def filter_config(self, latent_std: float = 0.01) -> FilterConfig:
        """The filter's settings; ``latent_std`` is the std of the run's trained contact latents, the prior
        when ``prior_std`` is ``None``."""
        prior = self.prior_std if self.prior_std is not None else latent_std
        lr = self.refine_lr if self.refine_lr is not None else REFINE_LR_PER_PRIOR_STD * prior
        return FilterConfig(
            particles=self.particles,
            gamma=self.gamma,
            explore=self.explore,
            prior_std=prior,
            noise_std=prior,
            refine=RefineConfig(epochs=self.epochs, points=self.refine_points, lr=lr),
        )


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


# ------------------------------------------------------------------------------------------------------------
# Data: trajectories with their ground truth
# ------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GroundTruth:
    """What one step really looked like: ``surface (K, 3)`` normalized, ``contact_line (2, 3)`` base frame
    metres (``None``: no contact or no contact line to compare), ``source``: ``"sim"`` or ``"observed"``."""

    surface: np.ndarray
    contact_line: np.ndarray | None
    source: str


@dataclass
class EvalTrajectory:
    """One recorded trajectory to evaluate: its steps as the model sees them and their ground truth."""

    object_id: str
    episode: Path
    split: str  # "train", "test" or "unseen"
    steps: list[StepData]
    truth: list[GroundTruth]
    normalization: Normalization
    surface: str | None = "table"  # what the tool touched (episode metadata): the contact line needs "table"


@dataclass
class EvalObject:
    """An object of the recordings: its nominal scan (normalized), normalization and role."""

    object_id: str
    points: np.ndarray
    normals: np.ndarray
    normalization: Normalization
    unseen: bool
    model_index: int | None  # the run's object index (None: unseen)


def _truth_of(
    rec: Any,
    sim: Any | None,
    norm: Normalization,
    cfg: EvalConfig,
    contact_surface: str | None = "table",
) -> GroundTruth:
    """Ground truth of one step. The contact line is the paper's on both rigs: the two farthest truth points
    with base ``z <= table_height + contact_eps`` (the sim's exact contact set is often a single point of a
    stiff blade, which a band of the same width on the reconstruction would never match). It is defined on
    the table plane only: for a step recorded on another surface (``contact_surface``, e.g. the wok) there is
    none (the step is left out of the contact-line table and counted)."""
    if sim is not None:
        surface = norm.apply(sim.surface.valid_xyz())
        source = "sim"
    else:
        surface = norm.apply(rec.cloud.valid_xyz())
        source = "observed"
    line = None
    if contact_surface == "table":
        cluster = contact_cluster_from_points(
            normalized_to_base(surface, record_pose(rec), norm), cfg.contact_eps, cfg.table_height
        )
        line = None if cluster.empty else contact_line(cluster.points)
    return GroundTruth(surface, line, source)


def episode_surface(path: Path) -> str | None:
    """The surface an episode's tool touched: its ``episode`` record's ``surface``; for files recorded before
    rig recorded it, the protocol's (``spatula_table``: table, ``wok``: wok); ``None`` for protocols without
    contact (``bike_chain``, ``nominal_scan``) or an unknown one."""
    from rig.recording import read_episode

    meta = read_episode(path).meta(META_EPISODE) or {}
    return meta.get(EPISODE_SURFACE) or PROTOCOL_SURFACES.get(meta.get("protocol", ""))


def read_trajectory(
    path: Path,
    object_index: int,
    trajectory: int,
    cfg: EvalConfig,
    rng: np.random.Generator,
    contact_surface: str | None = "table",
) -> tuple[list[StepData], list[GroundTruth], Normalization | None]:
    """The steps of one episode (as :func:`virdo.dataset.step_from_record` makes them) and their truth;
    ``contact_surface``: what the tool touched (:func:`episode_surface`)."""
    from rig.recording import read_episode

    ep = read_episode(path)
    has_sim = TOPIC_TRUTH in ep.channels
    sims: dict[int, Any] = {}
    records = []
    for rec, msg in ep.decoded([TOPIC_STEPS, TOPIC_TRUTH] if has_sim else [TOPIC_STEPS]):
        if rec.topic == TOPIC_TRUTH:
            sims[int(msg.scan_sequence)] = msg
        else:
            records.append(msg)
    steps, truth = [], []
    norm = None
    for i, r in enumerate(records):
        steps.append(step_from_record(r, object_index, trajectory, i, rng, cfg.max_cloud_points))
        norm = Normalization(float(r.norm_scale), np.asarray(r.norm_offset, dtype=float))
        sim = sims.get(int(r.cloud_sequence)) if has_sim else None
        if has_sim and sim is None:
            raise RecordingError(
                f"{path}: step {i} (scan {r.cloud_sequence}) has no {TOPIC_TRUTH} message although the file "
                "has that channel; the recording is damaged (rig info shows its gaps)"
            )
        truth.append(_truth_of(r, sim, norm, cfg, contact_surface))
    return steps, truth, norm


def load_trajectories(
    recordings: Path,
    object_ids: Sequence[str],
    split_doc: dict | None,
    cfg: EvalConfig,
    say: Callable[[str], None] = print,
) -> tuple[dict[str, EvalObject], list[EvalTrajectory]]:
    """Every contact trajectory under ``recordings`` with ground truth, split as the module doc says."""
    include_aborted = bool((split_doc or {}).get("include_aborted", False))  # as the run was trained
    sessions = find_sessions(Path(recordings), include_aborted=include_aborted)
    if not sessions:
        raise RecordingError(
            f"{recordings}: no recordings (no session folder with a session.yaml); record test trajectories "
            "with `rig collect --protocol spatula_table`"
        )
    skipped = describe_skipped(sessions)
    if skipped is not None:
        say(f"eval: {skipped}")
    nominal, contact, splits = sort_sessions(sessions)
    if not contact:
        raise RecordingError(
            f"{recordings}: no contact trajectories (spatula_table, wok, bike_chain) to evaluate"
        )
    known = {o: i for i, o in enumerate(object_ids)}
    if split_doc is None:
        trained: set[str] = set()
        validated: set[str] = set()
        if any(o in known and splits.get(o) != "test" for o in contact):
            data, _ = build_training_data(Path(recordings), say=lambda _m: None)
            trained = {trajectory_fingerprint(t) for t in data.train_trajectories}
            validated = {trajectory_fingerprint(t) for t in data.validation_trajectories}
            say("eval: the run folder has no dataset.json; using the split these recordings give")
    else:
        trained = {fp for fps in split_doc["train"].values() for fp in fps}
        validated = {fp for fps in (split_doc.get("validation") or {}).values() for fp in fps}
    rng = np.random.default_rng(cfg.seed)
    objects: dict[str, EvalObject] = {}
    out: list[EvalTrajectory] = []
    for obj in sorted(contact):
        if not contact[obj]:
            continue  # every episode of it was skipped (said above)
        unseen = obj not in known or splits.get(obj) == "test"
        scan = None
        if nominal.get(obj) and needs_nominal(contact[obj], sessions):
            scan = resolve_nominal(obj, nominal[obj], contact[obj], sessions, Path(recordings))
        if scan is not None:
            p, n, scale, offset = load_nominal(scan)
            norm = Normalization(scale, offset)
            pts = norm.apply(p)
        elif unseen:
            raise RecordingError(
                f"{recordings}: unseen object {obj!r} has no nominal scan to infer its object code from; "
                f"record one with `rig collect --protocol nominal_scan --object {obj}`"
            )
        else:
            pts = n = None
            norm = None
        index = len(objects)
        per_split: dict[str, int] = {}
        for k, ep in enumerate(contact[obj]):
            surface = episode_surface(ep)
            steps, truth, step_norm = read_trajectory(ep, index, k, cfg, rng, surface)
            if not steps:
                continue
            norm = norm or step_norm
            if unseen:
                split = "unseen"
            else:
                fp = trajectory_fingerprint(TrajectoryData(steps))
                split = "train" if fp in trained else "validation" if fp in validated else "test"
            if split == "validation" and not cfg.include_validation:
                continue
            limit = cfg.max_trajectories
            if split == "train" and cfg.train_trajectories is not None:
                limit = cfg.train_trajectories if limit is None else min(limit, cfg.train_trajectories)
            if limit is not None and per_split.get(split, 0) >= limit:
                continue
            per_split[split] = per_split.get(split, 0) + 1
            out.append(EvalTrajectory(obj, ep, split, steps, truth, step_norm, surface))
        if pts is None:  # the chain: its first observed configuration is its nominal shape
            first = next(t for t in out if t.object_id == obj)
            pts, n = first.steps[0].cloud.astype(np.float64), first.steps[0].normals.astype(np.float64)
        objects[obj] = EvalObject(obj, pts, n, norm, unseen, None if unseen else known[obj])
        say(
            f"eval: {obj}{' (unseen object)' if unseen else ''}: "
            + ", ".join(f"{v} {k}" for k, v in sorted(per_split.items()))
            + " trajectories"
        )
    if not out:
        raise RecordingError(f"{recordings}: the contact episodes hold no steps")
    return objects, out


# ------------------------------------------------------------------------------------------------------------
# The three estimators
# ------------------------------------------------------------------------------------------------------------


@dataclass
class _StepOutput:
    estimate: Callable[[Tensor], Tensor]
    prediction: Callable[[Tensor], Tensor] | None
    wrench_pred: np.ndarray | None  # f_hat_{t+1}
    seconds: float


def _run_filter(
    model: Virdo,
    alpha: Tensor,
    obj: EvalObject,
    traj: EvalTrajectory,
    cfg: EvalConfig,
    visible: Any,
    tick: Any,
) -> list[_StepOutput]:
    pf = ParticleFilter(model, alpha, obj.points, cfg.filter_config(latent_std(model)), seed=cfg.seed)
    out = []
    for t, s in enumerate(traj.steps):
        t0 = time.perf_counter()
        est = pf.estimate(s, cloud=visible[t][0], normals=visible[t][1])
        pred = None
        if t + 1 < len(traj.steps):
            nxt = traj.steps[t + 1]
            pred = pf.predict(nxt.action, next_pose=nxt.pose)
        out.append(
            _StepOutput(
                est.sdf,
                pred.sdf if pred is not None else None,
                pred.wrench.detach().cpu().numpy().astype(np.float64) if pred is not None else None,
                time.perf_counter() - t0,
            )
        )
        tick()
    return out


def _run_deterministic(model: Virdo, alpha: Tensor, traj: EvalTrajectory, tick: Any) -> list[_StepOutput]:
    """w/o c_t: z_t = F(f_t, p_t), prediction through A with the action (module doc)."""
    dev = alpha.device
    empty = torch.zeros(1, 0, device=dev)
    nominal = NominalSDF(model, alpha)  # O's weights, generated once for every step's SDFs
    out = []
    for t, s in enumerate(traj.steps):
        t0 = time.perf_counter()
        f = torch.as_tensor(s.wrench, dtype=torch.float32, device=dev)[None]
        p = torch.as_tensor(s.pose, dtype=torch.float32, device=dev)[None]
        with torch.no_grad():
            z = model.force_code(f, empty, p)
            est = DeformedSDF(model, alpha, z[0], nominal)
            pred = wrench = None
            if t + 1 < len(traj.steps):
                nxt = traj.steps[t + 1]
                a = torch.as_tensor(nxt.action, dtype=torch.float32, device=dev)[None]
                f1, _ = model.predict(alpha[None], z, a)
                p1 = torch.as_tensor(nxt.pose, dtype=torch.float32, device=dev)[None]
                pred = DeformedSDF(model, alpha, model.force_code(f1, empty, p1)[0], nominal)
                wrench = f1[0].cpu().numpy().astype(np.float64)
        out.append(_StepOutput(est, pred, wrench, time.perf_counter() - t0))
        tick()
    return out


def _run_rigid(model: Virdo, alpha: Tensor, traj: EvalTrajectory, tick: Any) -> list[_StepOutput]:
    sdf = NominalSDF(model, alpha)
    out = []
    for t, s in enumerate(traj.steps):
        last = t + 1 >= len(traj.steps)
        out.append(
            _StepOutput(sdf, None if last else sdf, None if last else s.wrench.astype(np.float64), 0.0)
        )
        tick()
    return out


# ------------------------------------------------------------------------------------------------------------
# Scoring
# ------------------------------------------------------------------------------------------------------------


@dataclass
class _Scored:
    chamfer: float
    contact_mm: float | None
    error: str | None
    points: np.ndarray | None
    line: np.ndarray | None


class _Scorer:
    """Chamfer and contact line of one SDF against one step's truth. ``key`` names an SDF that several scores
    share (an object's nominal shape: its nominal Chamfer and every rigid-baseline step), meshed once."""

    def __init__(self, cfg: EvalConfig, device: torch.device) -> None:
        self.cfg = cfg
        self.device = device
        self._mesh_cache: dict[str, np.ndarray | str] = {}

    def surface(self, sdf: Any, key: str | None) -> np.ndarray | str:
        if key is not None and key in self._mesh_cache:
            return self._mesh_cache[key]
        try:
            pts: np.ndarray | str = surface_points(
                sdf,
                self.cfg.surface_points,
                self.cfg.resolution,
                rng=np.random.default_rng(self.cfg.seed),
                device=self.device,
            )
        except MeshError as err:
            pts = str(err)
        if key is not None:
            self._mesh_cache[key] = pts
        return pts

    def score(
        self, sdf: Any, truth: GroundTruth, pose: np.ndarray, norm: Normalization, key: str | None = None
    ) -> _Scored:
        cfg = self.cfg
        pts = self.surface(sdf, key)
        if isinstance(pts, str):
            return _Scored(float("nan"), None, pts, None, None)
        gt = _sample(truth.surface, cfg.surface_points, cfg.seed)
        cd = chamfer_x1e3(pts, gt)
        mm = line = None
        if truth.contact_line is not None and pose.shape[0] == 7:
            cluster = contact_cluster_from_sdf(
                sdf,
                pose,
                norm,
                tolerance=cfg.contact_tolerance,
                spacing=cfg.contact_spacing,
                table_height=cfg.table_height,
                device=self.device,
            )
            if cluster.empty:
                mm = float("nan")  # no contact found where there is one: counted, not averaged
            else:
                line = contact_line(cluster.points)
                mm = contact_line_error_mm(line, truth.contact_line)
        return _Scored(cd, mm, None, pts, line)


def _sample(points: np.ndarray, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if points.shape[0] == 0:
        raise MetricError("the ground-truth surface is empty")
    idx = rng.choice(points.shape[0], n, replace=points.shape[0] < n)
    return points[idx]


def _visible(traj: EvalTrajectory, obj: EvalObject, cfg: EvalConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    occlude = cfg.occlusion > 0 and (traj.split != "train" or cfg.occlude_train)
    out = []
    for s in traj.steps:
        if not occlude:
            out.append((s.cloud, s.normals))
            continue
        mask = bottom_band_mask(s.cloud, cfg.occlusion, TOOL_UP_WRIST, reference=obj.points)
        if mask.all():
            raise EvalError(
                f"{traj.episode}: step {s.step}: the {cfg.occlusion:.0%} occlusion hides the whole cloud; "
                "lower --occlusion"
            )
        out.append((s.cloud[~mask], s.normals[~mask]))
    return out


# ------------------------------------------------------------------------------------------------------------
# The evaluation
# ------------------------------------------------------------------------------------------------------------


def _group(obj: EvalObject, traj: EvalTrajectory) -> str:
    return f"unseen:{obj.object_id}" if traj.split == "unseen" else traj.split


def evaluate(
    run_dir: str | Path,
    recordings: str | Path,
    out_dir: str | Path,
    cfg: EvalConfig | None = None,
    *,
    ablation: str | Path | None = None,
    device: str | torch.device = "cpu",
    progress: bool = True,
    say: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Evaluate a run on recorded trajectories (module doc); writes the report to ``out_dir`` and returns it.

    ``ablation``: the w/o-c_t run (default ``<run_dir>/wo_contact`` when it exists; without it that column
    says how to train one).
    """
    cfg = cfg or EvalConfig()
    run_dir, recordings, out_dir = Path(run_dir), Path(recordings), Path(out_dir)
    dev = torch.device(device)
    t_start = time.perf_counter()
    model, ckpt = load_run(run_dir, dev)
    if model.cfg.contact_dim == 0:
        raise EvalError(
            f"{run_dir} is a w/o-c_t model (contact_dim 0); pass the full run as RUN_DIR and this one with "
            "--ablation"
        )
    object_ids = list(ckpt.get("object_ids") or [])
    abl_path = Path(ablation) if ablation is not None else run_dir / ABLATION_DIR
    models: dict[str, Virdo] = {"virdo": model}
    if ablation is not None or (abl_path / "checkpoint.pt").is_file():
        abl, abl_ckpt = load_run(abl_path, dev)
        if abl.cfg.contact_dim != 0:
            raise EvalError(
                f"--ablation {abl_path}: that run has a contact latent (contact_dim {abl.cfg.contact_dim}); "
                "train the ablation with `rig train DIR --with-ablation`"
            )
        if list(abl_ckpt.get("object_ids") or []) != object_ids:
            raise EvalError(
                f"--ablation {abl_path}: trained on objects {abl_ckpt.get('object_ids')}, the run on "
                f"{object_ids}; train both on the same recordings"
            )
        models["wo_contact"] = abl
    split_doc = read_split(run_dir)
    objects, trajs = load_trajectories(recordings, object_ids, split_doc, cfg, say)

    # object codes: learned for known objects, inferred for unseen ones (per model)
    alphas: dict[tuple[str, str], Tensor] = {}
    code_fit: dict[str, dict[str, float]] = {}
    for name, m in models.items():
        for obj in objects.values():
            if obj.model_index is not None:
                alphas[name, obj.object_id] = m.object_code(obj.model_index).detach()
            else:
                say(f"eval: inferring the object code of {obj.object_id} ({METHOD_TITLES[name]} model)")
                res = infer_object_code(
                    m, obj.points, obj.normals, steps=cfg.object_code_steps, seed=cfg.seed
                )
                alphas[name, obj.object_id] = res.alpha
                code_fit.setdefault(obj.object_id, {})[name] = res.final_loss

    scorer = _Scorer(cfg, dev)
    nominal_cd: dict[str, float | None] = {}
    for obj in objects.values():
        sdf = NominalSDF(model, alphas["virdo", obj.object_id])
        pts = scorer.surface(sdf, obj.object_id)
        nominal_cd[obj.object_id] = (
            None
            if isinstance(pts, str)
            else chamfer_x1e3(pts, _sample(obj.points, cfg.surface_points, cfg.seed))
        )

    total = sum(len(t.steps) for t in trajs) * (len(models) + 2)  # the estimators, rigid, scoring
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="step", desc="eval", dynamic_ncols=True)

    def tick() -> None:
        if bar is not None:
            bar.update(1)

    rows: list[dict[str, Any]] = []
    figure: dict[str, Any] | None = None
    figure_traj = _figure_trajectory(trajs)
    filter_seconds: list[float] = []
    try:
        for traj in trajs:
            obj = objects[traj.object_id]
            visible = _visible(traj, obj, cfg)
            group = _group(obj, traj)
            outputs: dict[str, list[_StepOutput]] = {}
            if bar is not None:
                bar.set_description(f"eval {traj.object_id} {traj.episode.stem} ({group})")
            outputs["virdo"] = _run_filter(
                model, alphas["virdo", obj.object_id], obj, traj, cfg, visible, tick
            )
            filter_seconds += [o.seconds for o in outputs["virdo"]]
            if "wo_contact" in models:
                outputs["wo_contact"] = _run_deterministic(
                    models["wo_contact"], alphas["wo_contact", obj.object_id], traj, tick
                )
            outputs["rigid"] = _run_rigid(model, alphas["virdo", obj.object_id], traj, tick)
            keep = traj is figure_traj
            fig_steps: dict[int, dict[str, _Scored]] = {}
            for t, step in enumerate(traj.steps):
                for name, outs in outputs.items():
                    o = outs[t]
                    rigid_key = obj.object_id if name == "rigid" else None
                    sc = scorer.score(o.estimate, traj.truth[t], step.pose, traj.normalization, rigid_key)
                    rows.append(_row(traj, group, t, name, "estimation", sc, None, None))
                    if keep and name == "virdo":
                        fig_steps.setdefault(t, {})["estimation"] = sc
                    if keep and name == "rigid":
                        fig_steps.setdefault(t, {})["nominal"] = sc
                    if o.prediction is not None:
                        nxt = traj.steps[t + 1]
                        sp = scorer.score(
                            o.prediction, traj.truth[t + 1], nxt.pose, traj.normalization, rigid_key
                        )
                        rows.append(
                            _row(traj, group, t + 1, name, "prediction", sp, o.wrench_pred, nxt.wrench)
                        )
                        if keep and name == "virdo":
                            fig_steps.setdefault(t + 1, {})["prediction"] = sp
                tick()
            if keep:
                figure = {"trajectory": traj, "steps": fig_steps}
    finally:
        if bar is not None:
            bar.close()

    report = _summarize(rows, cfg, objects, trajs, models, nominal_cd, code_fit, filter_seconds)
    fc = cfg.filter_config(latent_std(model))
    report["filter"] = {
        "prior_std": fc.prior_std,
        "noise_std": fc.noise_std,
        "refine_lr": fc.refine.lr,
        "latent_std": latent_std(model),
    }
    report["run"] = str(run_dir)
    report["recordings"] = str(recordings)
    report["ablation"] = str(abl_path) if "wo_contact" in models else None
    report["seconds"] = time.perf_counter() - t_start
    out_dir.mkdir(parents=True, exist_ok=True)
    report["figures"] = _figures(out_dir, rows, figure, cfg)
    (out_dir / "report.json").write_text(json.dumps(_jsonable(report), indent=1, allow_nan=False) + "\n")
    (out_dir / "report.md").write_text(format_report(report))
    return report


def _figure_trajectory(trajs: list[EvalTrajectory]) -> EvalTrajectory:
    for split in ("test", "unseen", "train"):
        for t in trajs:
            if t.split == split:
                return t
    return trajs[0]


def _row(
    traj: EvalTrajectory,
    group: str,
    step: int,
    method: str,
    kind: str,
    sc: _Scored,
    wrench_pred: np.ndarray | None,
    wrench_true: np.ndarray | None,
) -> dict[str, Any]:
    return {
        "object": traj.object_id,
        "episode": traj.episode.name,
        "session": traj.episode.parent.name,
        "group": group,
        "step": step,
        "method": method,
        "kind": kind,
        "chamfer_x1e3": sc.chamfer,
        "contact_mm": sc.contact_mm,
        "mesh_error": sc.error,
        "wrench_pred": None if wrench_pred is None else [float(v) for v in wrench_pred],
        "wrench_true": None if wrench_true is None else [float(v) for v in wrench_true],
    }


def _stat(values: Sequence[float | None]) -> dict[str, Any]:
    vals = [v for v in values if v is not None]
    s = summarize(vals)
    s["failed"] = sum(1 for v in vals if not math.isfinite(v))
    return s


def _wrench_stats(rows: list[dict[str, Any]]) -> dict[str, Any] | None:
    pairs = [(r["wrench_pred"], r["wrench_true"]) for r in rows if r["wrench_pred"] is not None]
    if not pairs:
        return None
    e = np.array([p for p, _ in pairs]) - np.array([t for _, t in pairs])
    out: dict[str, Any] = {"count": int(e.shape[0])}
    for i, c in enumerate(COMPONENTS):
        out[c] = {"mean": float(e[:, i].mean()), "std": float(e[:, i].std())}
    for name, part in (("force_norm", e[:, :3]), ("torque_norm", e[:, 3:]), ("wrench_norm", e)):
        n = np.linalg.norm(part, axis=1)
        out[name] = {"mean": float(n.mean()), "std": float(n.std())}
    return out


def _summarize(
    rows: list[dict[str, Any]],
    cfg: EvalConfig,
    objects: dict[str, EvalObject],
    trajs: list[EvalTrajectory],
    models: dict[str, Virdo],
    nominal_cd: dict[str, float | None],
    code_fit: dict[str, dict[str, float]],
    filter_seconds: list[float],
) -> dict[str, Any]:
    groups = sorted({r["group"] for r in rows}, key=lambda g: (g.startswith("unseen"), g != "train", g))
    chamfer: dict[str, Any] = {}
    contact: dict[str, Any] = {}
    wrench: dict[str, Any] = {}
    for method in models.keys() | {"rigid"}:
        for g in groups:
            sel = [r for r in rows if r["method"] == method and r["group"] == g]
            if not sel:
                continue
            for kind in KINDS:
                ks = [r for r in sel if r["kind"] == kind]
                chamfer.setdefault(method, {}).setdefault(g, {})[kind] = _stat(
                    [r["chamfer_x1e3"] for r in ks]
                )
                contact.setdefault(method, {}).setdefault(g, {})[kind] = _stat([r["contact_mm"] for r in ks])
            ws = _wrench_stats([r for r in sel if r["kind"] == "prediction"])
            if ws is not None:
                wrench.setdefault(method, {})[g] = ws
    left_out: dict[str, int] = {}  # steps whose contact line is not scored: recorded on another surface
    for t in trajs:
        if t.surface not in ("table", None) and t.steps and t.steps[0].pose.shape[0] == 7:
            left_out[str(t.surface)] = left_out.get(str(t.surface), 0) + len(t.steps)
    sources = sorted({t.truth[0].source for t in trajs})
    kinds = {t.episode.parent.name for t in trajs}
    chain = all("bike_chain" in k for k in kinds)
    return {
        "config": asdict(cfg),
        "methods": [m for m in METHODS if m in models or m == "rigid"],
        "missing_methods": {
            m: "train it with `rig train DIR --with-ablation` (or pass --ablation RUN)"
            for m in METHODS
            if m not in models and m != "rigid"
        },
        "groups": groups,
        "objects": {
            o.object_id: {
                "unseen": o.unseen,
                "nominal_chamfer_x1e3": nominal_cd[o.object_id],
                "object_code_loss": code_fit.get(o.object_id),
                "trajectories": {
                    s: sum(1 for t in trajs if t.object_id == o.object_id and t.split == s)
                    for s in ("train", "validation", "test", "unseen")
                },
            }
            for o in objects.values()
        },
        "ground_truth": sources,
        "paper_column": "chain" if chain else "spatula",
        "chamfer_x1e3": chamfer,
        "contact_line_mm": contact,
        "contact_line_left_out": left_out,
        "wrench_prediction": wrench,
        "filter_step_seconds": summarize(filter_seconds),
        "steps": rows,
    }


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, np.floating | np.integer):
        return _jsonable(obj.item())
    if isinstance(obj, Path):
        return str(obj)
    return obj


# ------------------------------------------------------------------------------------------------------------
# Report: Markdown in the paper's layout
# ------------------------------------------------------------------------------------------------------------


def _ms(stat: dict[str, Any] | None, digits: int = 3) -> str:
    """``mean (std)`` of a summary, with its failures; ``-`` when there is nothing."""
    if not stat or not stat.get("count"):
        if stat and stat.get("failed"):
            return f"all {stat['failed']} failed"
        return "-"
    text = f"{stat['mean']:.{digits}f} ({stat['std']:.{digits}f})"
    if stat.get("failed"):
        text += f" [{stat['failed']} failed]"
    return text


def _pp(pair: tuple[float, float | None] | None, digits: int = 3) -> str:
    if pair is None:
        return "-"
    mean, std = pair
    return f"{mean:.{digits}f}" if std is None else f"{mean:.{digits}f} ({std:.{digits}f})"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _ablation_group(report: dict[str, Any]) -> str:
    """The trajectories of the ablation columns: the train objects' unseen (test) trajectories, as the paper;
    the training ones when the recordings hold no test trajectory."""
    return "test" if "test" in report["groups"] else "train"


def _unseen_groups(report: dict[str, Any]) -> list[str]:
    return [g for g in report["groups"] if g.startswith("unseen:")]


def _nominal_stat(report: dict[str, Any], unseen: bool) -> dict[str, Any]:
    vals = [o["nominal_chamfer_x1e3"] for o in report["objects"].values() if o["unseen"] == unseen]
    return _stat([float("nan") if v is None else v for v in vals])


def table1(report: dict[str, Any]) -> str:
    """Paper Tab. 1's layout with this run's numbers: CD x1e3 of estimation and prediction on train and test
    trajectories (VIRDO++); the paper's own figures are :func:`paper_table1`."""
    ch = report["chamfer_x1e3"].get("virdo", {})
    rows = []
    for split in ("train", "test"):
        for kind, short in (("estimation", "Est."), ("prediction", "Pred.")):
            stat = ch.get(split, {}).get(kind)
            n = stat["count"] if stat else 0
            rows.append([f"{split.title()} {short}", _ms(stat), str(n)])
    return _table(["CD (x1e3)", "VIRDO++ (this run)", "steps"], rows)


def paper_table1(report: dict[str, Any]) -> str:
    """The paper's Tab. 1 (real robot), the column of the report's task (spatula or chain)."""
    col = report["paper_column"]
    paper = PAPER["table1"][col]
    rows = [
        [f"{split.title()} {short}", _pp(paper[split, kind])]
        for split in ("train", "test")
        for kind, short in (("estimation", "Est."), ("prediction", "Pred."))
    ]
    title = "Spatula w/ table" if col == "spatula" else "Bike chain"
    return _table(["CD (x1e3)", f"paper: {title}"], rows)


def table3(report: dict[str, Any]) -> tuple[str, str]:
    """Paper Tab. 3: ablation (full, w/o c_t, rigid) and unseen objects; ours, then the paper's."""
    g = _ablation_group(report)
    unseen = _unseen_groups(report)
    ch, wr = report["chamfer_x1e3"], report["wrench_prediction"]
    header = ["CD (x1e3)", "VIRDO++", "w/o c_t", "Rigid Asm."] + [
        f"Test Obj. {u.split(':', 1)[1]}" for u in unseen
    ]

    def cell(method: str, group: str, kind: str) -> str:
        if method not in ch:
            return "not trained" if method == "wo_contact" else "-"
        return _ms(ch[method].get(group, {}).get(kind))

    def wcell(method: str, group: str) -> str:
        if method not in wr:
            return "not trained" if method == "wo_contact" else "-"
        w = wr[method].get(group)
        return _ms(w["wrench_norm"] | {"count": w["count"], "failed": 0}) if w else "-"

    rows = [
        ["Geo. - Nom.", _ms(_nominal_stat(report, False)), "-", "-"]
        + [
            _ms(_stat([report["objects"][u.split(":", 1)[1]]["nominal_chamfer_x1e3"] or float("nan")]))
            for u in unseen
        ],
        ["Geo. - S.E."]
        + [cell(m, g, "estimation") for m in METHODS]
        + [cell("virdo", u, "estimation") for u in unseen],
        ["Geo. - Pred."]
        + [cell(m, g, "prediction") for m in METHODS]
        + [cell("virdo", u, "prediction") for u in unseen],
        ["Wr. - Pred."] + [wcell(m, g) for m in METHODS] + [wcell("virdo", u) for u in unseen],
    ]
    ours = _table(header, rows)
    p = PAPER["table3"]
    pun = lambda key, i: _pp(p[key]["unseen"][i], 2) if i < 2 else "-"  # noqa: E731
    n_un = max(len(unseen), 2)
    paper_header = ["CD (x1e3)", "VIRDO++", "w/o c_t", "Rigid Asm."] + [
        f"Test Obj. {i + 1}" for i in range(n_un)
    ]
    paper_rows = [
        ["Geo. - Nom.", _pp(p["nominal"]["virdo"], 2), "-", "-"] + [pun("nominal", i) for i in range(n_un)],
        ["Geo. - S.E."]
        + [_pp(p["estimation"][m], 2) for m in METHODS]
        + [pun("estimation", i) for i in range(n_un)],
        ["Geo. - Pred."]
        + [_pp(p["prediction"][m], 2) for m in METHODS]
        + [pun("prediction", i) for i in range(n_un)],
        ["Wr. - Pred."] + [_pp(p["wrench"][m], 2) for m in METHODS] + [pun("wrench", i) for i in range(n_un)],
    ]
    return ours, _table(paper_header, paper_rows)


def table2(report: dict[str, Any]) -> str:
    """Paper Tab. 2's layout with this run's numbers: contact-line endpoint error (mm), estimation and
    prediction, full / w/o c_t / rigid; the paper's own figures are :func:`paper_table2`."""
    g = _ablation_group(report)
    ct = report["contact_line_mm"]
    rows = []
    for kind, name in (("estimation", "Contact Est."), ("prediction", "Contact Pred.")):
        ours = [
            ("not trained" if m == "wo_contact" else "-")
            if m not in ct
            else _ms(ct[m].get(g, {}).get(kind), 2)
            for m in METHODS
        ]
        rows.append([name, *ours])
    return _table(["L2 error [mm]", "VIRDO++", "w/o c_t", "Rigid"], rows)


def paper_table2() -> str:
    """The paper's Tab. 2 (real robot)."""
    p = PAPER["table2"]
    rows = [
        [name, *[_pp(p[kind][m]) for m in METHODS]]
        for kind, name in (("estimation", "Contact Est."), ("prediction", "Contact Pred."))
    ]
    return _table(["L2 error [mm]", "paper VIRDO++", "paper w/o c_t", "paper Rigid"], rows)


def _left_out_note(report: dict[str, Any]) -> str:
    """The sentence that counts the steps left out of the contact-line table (recorded on a surface other
    than the table: the contact line is defined on the table plane)."""
    left = report.get("contact_line_left_out") or {}
    if not left:
        return ""
    parts = ", ".join(f"{n} step(s) recorded on the {surface}" for surface, n in sorted(left.items()))
    return (
        f" Left out of this table: {parts}: the contact line is scored against the table plane only, so "
        "these steps enter the Chamfer and wrench tables but not this one."
    )


def table5(report: dict[str, Any]) -> str:
    """Paper Tab. 5: signed wrench prediction error per component, mean (std)."""
    wr = report["wrench_prediction"].get("virdo", {})
    rows = []
    for g in report["groups"]:
        w = wr.get(g)
        if w is None:
            continue
        rows.append(
            [f"rig {g}"]
            + [f"{w[c]['mean']:.2f} ({w[c]['std']:.2f})" for c in COMPONENTS]
            + [f"{w['force_norm']['mean']:.3f}", f"{w['torque_norm']['mean']:.3f}", str(w["count"])]
        )
    return _table(_TABLE5_HEADER, rows)


def paper_table5(report: dict[str, Any]) -> str:
    """The paper's Tab. 5 (real robot), the rows of the report's task."""
    col = "spatula" if report["paper_column"] == "spatula" else "chain"
    rows = []
    for split in ("train", "test"):
        vals = PAPER["table5"][f"{col} {split}"]
        rows.append([f"paper {col} {split}"] + [_pp(v, 2) for v in vals] + ["-", "-", "-"])
    return _table(_TABLE5_HEADER, rows)


_TABLE5_HEADER = [
    "f_hat - f",
    "fx [N]",
    "fy [N]",
    "fz [N]",
    "tx [Nm]",
    "ty [Nm]",
    "tz [Nm]",
    "force norm [N]",
    "torque norm [Nm]",
    "n",
]


#: the comparison's metrics: key, title, digits
COMPARISON_METRICS = (
    ("est", "estimation CD x1e3", 3),
    ("pred", "prediction CD x1e3", 3),
    ("line_est", "contact line est. [mm]", 2),
    ("line_pred", "contact line pred. [mm]", 2),
    ("force", "wrench pred. force [N]", 3),
    ("torque", "wrench pred. torque [Nm]", 4),
)


def _finite_mean(values: Sequence[float | None]) -> float:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(vals)) if vals else float("nan")


def comparison_block(rows: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per method, the comparison's figures over ``rows`` (report step rows): mean estimation and prediction
    CD x1e3, contact-line error (mm; steps without a line left out), wrench prediction force and torque
    error norms, meshing failures and the number of estimated steps."""
    out: dict[str, dict[str, Any]] = {}
    for m in METHODS:
        rs = [r for r in rows if r["method"] == m]
        if not rs:
            continue
        est = [r for r in rs if r["kind"] == "estimation"]
        pred = [r for r in rs if r["kind"] == "prediction"]
        e = np.array([np.subtract(r["wrench_pred"], r["wrench_true"]) for r in pred if r["wrench_pred"]])
        out[m] = {
            "est": _finite_mean([r["chamfer_x1e3"] for r in est]),
            "pred": _finite_mean([r["chamfer_x1e3"] for r in pred]),
            "line_est": _finite_mean([r["contact_mm"] for r in est]),
            "line_pred": _finite_mean([r["contact_mm"] for r in pred]),
            "force": float(np.linalg.norm(e[:, :3], axis=1).mean()) if len(e) else float("nan"),
            "torque": float(np.linalg.norm(e[:, 3:], axis=1).mean()) if len(e) else float("nan"),
            "failed": sum(1 for r in rs if r["mesh_error"]),
            "steps": len(est),
        }
    return out


def comparison(report: dict[str, Any]) -> dict[str, Any]:
    """VIRDO++ against its baselines on the same trajectories: :func:`comparison_block` of the training
    objects' test trajectories (``test``), of all held-out objects together (``held_out``), of the training
    trajectories (``train``), and per object over its test or held-out trajectories (``objects``)."""
    rows = report["steps"]
    objects = sorted({r["object"] for r in rows})
    return {
        "test": comparison_block([r for r in rows if r["group"] == "test"]),
        "held_out": comparison_block([r for r in rows if r["group"].startswith("unseen:")]),
        "train": comparison_block([r for r in rows if r["group"] == "train"]),
        "objects": {
            o: comparison_block(
                [r for r in rows if r["object"] == o and r["group"] not in ("train", "validation")]
            )
            for o in objects
        },
    }


def _cmp(v: float | None, digits: int) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def format_comparison(block: dict[str, dict[str, Any]]) -> str:
    """A :func:`comparison_block` as a Markdown table with the ratios rigid / VIRDO++ and w/o c_t / VIRDO++
    (above 1: VIRDO++ is better)."""
    cols = [m for m in METHODS if m in block]
    header = ["metric", *(METHOD_TITLES[m] for m in cols), "rigid / VIRDO++", "w/o c_t / VIRDO++"]
    rows = []
    for key, name, digits in COMPARISON_METRICS:
        ours = block.get("virdo", {}).get(key)
        ratios = [
            _cmp(block[m][key] / ours, 2) if m in block and ours and math.isfinite(ours) else "-"
            for m in ("rigid", "wo_contact")
        ]
        rows.append([name, *(_cmp(block[m][key], digits) for m in cols), *ratios])
    failed = {METHOD_TITLES[m]: block[m]["failed"] for m in cols if block[m]["failed"]}
    note = f"{block.get('virdo', {}).get('steps', 0)} estimated steps per method" + (
        f"; steps with no surface to mesh (left out of the means): {failed}" if failed else ""
    )
    return _table(header, rows) + "\n\n" + note


def format_main_tables(report: dict[str, Any]) -> str:
    """What ``rig eval`` prints: first VIRDO++ against w/o c_t and the rigid body on the same trajectories
    (the comparison that decides whether the model helps), then the paper's real-robot figures as context."""
    cmp = comparison(report)
    parts = []
    for key, title in (
        ("test", "Training objects, test trajectories"),
        ("held_out", "Held-out objects (object code inferred)"),
        ("train", "Training objects, training trajectories"),
    ):
        if cmp[key]:
            parts += [
                f"{title}: VIRDO++ against its baselines on the same steps",
                format_comparison(cmp[key]),
            ]
    if "wo_contact" not in cmp["test"] and "wo_contact" not in cmp["held_out"]:
        parts.append("w/o c_t: not trained (train it with `rig train DIR --with-ablation`)")
    ours3, paper3 = table3(report)
    parts += [
        "The paper's layout (Tab. 1 and Tab. 3) of the same numbers, rig:",
        table1(report),
        ours3,
        "For context only: the paper's figures, measured on a real Franka Panda with real spatulas that bend "
        "by centimetres (not this data; not comparable figure by figure):",
        paper3,
    ]
    return "\n\n".join(parts)


def format_report(report: dict[str, Any]) -> str:
    """The whole ``report.md``."""
    cfg = report["config"]
    ours3, paper3 = table3(report)
    fs = report["filter_step_seconds"]
    lines = [
        "# rig eval report",
        "",
        f"- run: `{report['run']}`; w/o c_t ablation: "
        + (
            f"`{report['ablation']}`"
            if report["ablation"]
            else "not trained (`rig train DIR --with-ablation`)"
        ),
        f"- recordings: `{report['recordings']}`; ground truth: {', '.join(report['ground_truth'])} "
        "(sim: the simulator's full deformed surface; observed: the unoccluded cloud; the contact line of "
        "either by the paper's z <= eps mask)",
        f"- filter: n = {cfg['particles']} particles, e = {cfg['epochs']} Refine epochs on "
        f"{cfg['refine_points']} points (Adam step {report['filter']['refine_lr']:.3g}), gamma = "
        f"{cfg['gamma']}, beta = {cfg['explore']}, prior and propagation noise N(0, "
        f"{report['filter']['prior_std']:.3g}^2) ("
        + ("the std of the run's trained contact latents" if cfg["prior_std"] is None else "--prior-std")
        + f"); occlusion "
        f"{cfg['occlusion']:.0%} of the tool's height on test trajectories and unseen objects"
        + (" and on training trajectories" if cfg["occlude_train"] else ""),
        f"- Chamfer: {cfg['surface_points']} marching-cubes points ({cfg['resolution']}^3 grid over "
        f"[-1, 1]^3) vs {cfg['surface_points']} ground-truth points, squared distances in the normalized "
        "frame, both one-way means summed, x1e3",
        f"- one filter step (estimate + predict): {fs['mean']:.3f} s mean over {fs['count']} steps; "
        f"whole evaluation {report['seconds']:.0f} s",
        "",
        "## VIRDO++ against its baselines, on the same steps",
        "",
        "The result of this run: the full model (particle filter over c_t), the model without c_t and the "
        "rigid nominal shape, scored on the same trajectories. Ratios above 1: VIRDO++ is better.",
        "",
    ]
    cmp = comparison(report)
    for key, title in (
        ("test", "Training objects, test trajectories"),
        ("held_out", "Held-out objects (object code inferred)"),
        ("train", "Training objects, training trajectories"),
    ):
        if cmp[key]:
            lines += [f"### {title}", "", format_comparison(cmp[key]), ""]
    lines += ["### Per object (test or held-out trajectories): estimation / prediction CD x1e3", ""]
    obj_rows = []
    for oid, block in cmp["objects"].items():
        if "virdo" not in block:
            continue
        obj_rows.append(
            [oid]
            + [
                f"{_cmp(block[m]['est'], 3)} / {_cmp(block[m]['pred'], 3)}" if m in block else "-"
                for m in METHODS
            ]
            + [_cmp(report["objects"][oid]["nominal_chamfer_x1e3"], 3)]
        )
    lines += [_table(["object", "VIRDO++", "w/o c_t", "rigid", "nominal CD"], obj_rows), ""]
    lines += [
        "## This run in the paper's layout",
        "",
        "State estimation and prediction (paper Tab. 1):",
        "",
        table1(report),
        "",
        f"Ablation and unseen objects (paper Tab. 3; ablation columns on the {_ablation_group(report)} "
        "trajectories of the training objects):",
        "",
        ours3,
        "",
        "Wr. - Pred. is the 6-D norm ||f_hat_{t+1} - f_{t+1}|| (N and N*m together); the rigid body has no "
        "dynamics, so its wrench prediction holds the last measurement.",
        "",
        "Contact line (paper Tab. 2):",
        "",
        table2(report),
        "",
        f"The contact cluster is where the reconstructed SDF is <= {cfg['contact_tolerance'] * 1e3:.1f} mm "
        f"on the table plane (sampled every {cfg['contact_spacing']} normalized units); the line is its two "
        "farthest points; the error is the mean distance of matched endpoints. A step where no contact is "
        "found although there is one counts as failed." + _left_out_note(report),
        "",
        "Wrench prediction errors (paper Tab. 5, appendix):",
        "",
        table5(report),
        "",
        "## For context: the paper's real-robot figures",
        "",
        "Measured by the paper on a real Franka Panda with real spatulas that bend by centimetres: other "
        "objects, other data, other ground truth. They show the scale of the method's results, not a "
        "figure to compare this run with one by one; the comparison above is the result.",
        "",
        paper_table1(report),
        "",
        paper3,
        "",
        paper_table2(),
        "",
        paper_table5(report),
        "",
        "## Objects",
        "",
    ]
    for oid, o in report["objects"].items():
        tr = o["trajectories"]
        cd = o["nominal_chamfer_x1e3"]
        lines.append(
            f"- {oid}{' (unseen, object code inferred)' if o['unseen'] else ''}: nominal CD x1e3 "
            f"{'-' if cd is None else f'{cd:.3f}'}; trajectories train {tr['train']}, validation "
            f"{tr.get('validation', 0)}, test {tr['test']}, unseen {tr['unseen']}"
        )
    lines += ["", "## Figures", ""]
    for name, text in report["figures"].items():
        lines.append(f"- `{name}`: {text}")
    fails = [r for r in report["steps"] if r["mesh_error"]]
    if fails:
        lines += [
            "",
            f"{len(fails)} reconstruction(s) had no surface to mesh, for example: {fails[0]['mesh_error']}",
        ]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------------------------
# Figures
# ------------------------------------------------------------------------------------------------------------


def _thin(points: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    if points.shape[0] <= n:
        return points
    return points[np.random.default_rng(seed).choice(points.shape[0], n, replace=False)]


def _figures(
    out_dir: Path, rows: list[dict[str, Any]], figure: dict[str, Any] | None, cfg: EvalConfig
) -> dict[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made: dict[str, str] = {}
    if figure is not None:
        traj: EvalTrajectory = figure["trajectory"]
        steps: dict[int, dict[str, _Scored]] = figure["steps"]
        shown = list(range(min(cfg.figure_steps, len(traj.steps))))
        # side views (along the blade's width, wrist x: the bending shows as the blade's profile) of the
        # nominal shape (the rigid body), the estimate and the prediction; then the estimate from the face
        panels = [
            ("nominal", "nominal (rigid)", (0.0, 0.0)),
            ("estimation", "estimation", (0.0, 0.0)),
            ("prediction", "prediction", (0.0, 0.0)),
            ("estimation", "estimation, face", (15.0, -70.0)),
        ]
        fig = plt.figure(figsize=(3.2 * len(shown), 3.0 * len(panels)))
        for col, t in enumerate(shown):
            truth = _thin(traj.truth[t].surface, 2500)
            lo, hi = truth.min(axis=0) - 0.1, truth.max(axis=0) + 0.1
            for row, (kind, label, (elev, azim)) in enumerate(panels):
                ax = fig.add_subplot(len(panels), len(shown), row * len(shown) + col + 1, projection="3d")
                ax.scatter(*truth.T, s=0.3, c="black", alpha=0.5, linewidths=0)
                sc = steps.get(t, {}).get(kind)
                if sc is not None and sc.points is not None:
                    ax.scatter(*_thin(sc.points, 2500, 1).T, s=0.3, c="magenta", alpha=0.6, linewidths=0)
                    ax.set_title(f"t={t} {label}: CD {sc.chamfer:.2f}", fontsize=8)
                else:
                    ax.set_title(f"t={t} {label}: " + ("no surface" if sc else "none at t=0"), fontsize=8)
                ax.set_xlim(lo[0], hi[0])
                ax.set_ylim(lo[1], hi[1])
                ax.set_zlim(lo[2], hi[2])
                ax.set_box_aspect(tuple(hi - lo))
                ax.view_init(elev=elev, azim=azim)
                ax.tick_params(labelsize=5)
        fig.suptitle(
            f"{traj.object_id} {traj.episode.parent.name}/{traj.episode.name} ({traj.split}): reconstruction "
            "(magenta) over the true deformed surface (black), normalized wrist frame; rows 1-3 from the "
            "side of the blade (its bending is the profile), row 4 from its face",
            fontsize=9,
        )
        fig.tight_layout()
        fig.savefig(out_dir / "reconstruction.png", dpi=110)
        plt.close(fig)
        made["reconstruction.png"] = (
            f"the first {len(shown)} steps of {traj.object_id} {traj.episode.name} ({traj.split}): the "
            "nominal shape (rigid body), the estimate and the prediction seen from the side of the blade, "
            "and the estimate from its face; reconstruction magenta over the true deformed surface black"
        )
        if any(tr.contact_line is not None for tr in traj.truth) and traj.steps[0].pose.shape[0] == 7:
            _contact_figure(out_dir / "contact_line.png", traj, steps, shown, plt)
            made["contact_line.png"] = (
                "estimation -> prediction -> estimation ...: reconstruction (magenta) near the table "
                "(yellow), detected contact line (red), ground truth (blue, dashed), base frame [m]"
            )

    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    series = [("chamfer_x1e3", "Chamfer distance x1e3"), ("contact_mm", "contact line error [mm]")]
    colors = {"virdo": "tab:green", "wo_contact": "tab:orange", "rigid": "tab:gray"}
    for ax, (key, label) in zip(axes[:2], series, strict=True):
        for method in METHODS:
            for kind, style in (("estimation", "-"), ("prediction", "--")):
                v = [r[key] for r in rows if r["method"] == method and r["kind"] == kind]
                v = [x for x in v if x is not None and math.isfinite(x)]
                if v:
                    ax.hist(
                        v,
                        bins=20,
                        histtype="step",
                        linestyle=style,
                        color=colors[method],
                        label=f"{METHOD_TITLES[method]} {kind[:4]}. (n={len(v)})",
                    )
        ax.set_xlabel(label)
        ax.set_ylabel("steps")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6)
        else:
            ax.text(0.5, 0.5, "no values", ha="center", va="center", transform=ax.transAxes)
    ax = axes[2]
    for method in METHODS:
        e = [
            np.linalg.norm(np.subtract(r["wrench_pred"], r["wrench_true"]))
            for r in rows
            if r["method"] == method and r["wrench_pred"] is not None
        ]
        if e:
            ax.hist(
                e,
                bins=20,
                histtype="step",
                color=colors[method],
                label=f"{METHOD_TITLES[method]} (n={len(e)})",
            )
    ax.set_xlabel("wrench prediction error ||f_hat - f|| [N, N*m]")
    ax.set_ylabel("steps")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=6)
    fig.suptitle(
        "error distributions over all evaluated steps (solid: estimation, dashed: prediction)", fontsize=9
    )
    fig.tight_layout()
    fig.savefig(out_dir / "errors.png", dpi=110)
    plt.close(fig)
    made["errors.png"] = "distributions of Chamfer distance, contact-line error and wrench prediction error"
    return made


def _contact_figure(
    path: Path, traj: EvalTrajectory, steps: dict[int, dict[str, _Scored]], shown: list[int], plt: Any
) -> None:
    panels = [(t, k) for t in shown for k in KINDS if steps.get(t, {}).get(k) is not None]
    panels = panels[: 2 * len(shown)]
    fig = plt.figure(figsize=(3.4 * max(len(panels), 1), 3.6))
    for i, (t, kind) in enumerate(panels):
        sc = steps[t][kind]
        ax = fig.add_subplot(1, len(panels), i + 1, projection="3d")
        pose = traj.steps[t].pose
        truth_line = traj.truth[t].contact_line
        lines = [ln for ln in (sc.line, truth_line) if ln is not None]
        centre = np.mean(np.concatenate(lines), axis=0) if lines else None
        if sc.points is not None:
            base = normalized_to_base(sc.points, pose, traj.normalization)
            low = base[base[:, 2] < 0.04]
            if centre is None and low.shape[0]:
                centre = low.mean(axis=0)
            ax.scatter(*_thin(low, 3000).T, s=1.0, c="magenta", alpha=0.6, linewidths=0)
        if centre is not None:
            h = 0.06
            xx, yy = np.meshgrid([centre[0] - h, centre[0] + h], [centre[1] - h, centre[1] + h])
            ax.plot_surface(xx, yy, np.zeros_like(xx), color="yellow", alpha=0.3)
            ax.set_xlim(centre[0] - h, centre[0] + h)
            ax.set_ylim(centre[1] - h, centre[1] + h)
            ax.set_zlim(-0.005, 0.04)
        if sc.line is not None:
            ax.plot(*sc.line.T, color="red", linewidth=2)
        if truth_line is not None:
            ax.plot(*truth_line.T, color="blue", linestyle="--", linewidth=1.5)
        err = "-" if sc.contact_mm is None or not math.isfinite(sc.contact_mm) else f"{sc.contact_mm:.1f} mm"
        ax.set_title(f"t={t} {kind[:4]}. {err}", fontsize=8)
        ax.tick_params(labelsize=5)
    fig.suptitle(f"contact line, {traj.object_id} {traj.episode.name} ({traj.split})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
