"""Two-stage VIRDO++ training (paper section 3.3) with exact resume, metrics, plots and DDP.

Stage 1 pretrains the object module (Psi_o) and the object codes alpha on the nominal shapes (L_nominal).
Stage 2 freezes both and trains the force module F, the deformation module's hyper-network Psi_d, the action
module A and the contact latents on horizon windows of the training trajectories (L_tot, Eq. 2).

**Contact latents.** c_t is a learned latent (auto-decoder), one row per training step (``(object,
trajectory, step)``, see :func:`virdo.data.contact_index`), initialised N(0, 0.01). A window starting at
step t0 uses the row of t0; later steps of the window use the *predicted* c_hat (paper sec. 3.3), so each row
is the state from which the dynamics is rolled out. Test trajectories get no rows: their c_t is inferred (the
particle filter).

**Epochs.** Stage 1: an epoch is ``passes_per_epoch`` passes over the objects (each draws a fresh 2000 + 20000
points per object). The paper gives "200 epochs" without saying what an epoch of pretraining on 4 shapes is;
the ``paper`` preset uses 50 passes, so 200 epochs are 10000 presentations of each shape, the original VIRDO
code's pretraining length (10000 epochs of one pass). Stage 2: an epoch is ``passes_per_epoch`` passes over
all windows (every training step that starts a full window of w + 1 steps).

**Run folder** (``run_dir``):

- ``checkpoint.pt``: model state, optimizer state, model and train configs, stage / epoch / step, RNG states
  (torch, numpy, python, every rank's sampler), the caller's ``normalization`` dict, object ids and the
  contact-latent index. Written atomically (temp file + ``os.replace``) at every epoch end, every
  ``checkpoint_every_steps`` and when ``max_steps`` stops a run; resuming reproduces the uninterrupted run's
  next loss exactly (same device and process count). :func:`load_run` rebuilds the model from it.
- ``metrics.jsonl``: one JSON object per optimizer step: ``stage, epoch, step, lr, grad_norm,
  points_per_s, time_s`` and every loss term (unweighted; ``total`` weighted).
- ``loss_curves.png``: the loss terms over the steps of each stage.

A non-finite loss or gradient stops training with :class:`NonFiniteLossError` before the optimizer step;
the checkpoint on disk stays the last good one.

**Multi-GPU / multi-process** with ``torch.nn.parallel.DistributedDataParallel``: start one process per device
with ``torchrun``; :func:`train` reads ``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK`` and opens the process group
itself (NCCL on CUDA, gloo on CPU), or uses one the caller already opened::

    torchrun --standalone --nproc_per_node=4 -m virdo.train --synthetic 4 --preset paper --device cuda \\
        --out runs/ddp_demo

(``rig train DIR`` is meant to call this same :func:`train`; then ``torchrun --nproc_per_node=4
$(which rig) train DIR --device cuda`` works the same way). On CPU, ``--device cpu`` uses gloo. Each rank
takes its share of every epoch's shuffled items; the batch size is per process. Rank 0 alone writes the run
folder.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import random
import re
import sys
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from tqdm import tqdm

from rig.errors import RigError
from virdo import losses as _losses
from virdo.data import (
    NominalSampler,
    SupervisionConfig,
    TrainingData,
    WindowSampler,
    contact_index,
    synthetic_training_data,
)
from virdo.losses import LossOptions, LossWeights
from virdo.model import Virdo, VirdoConfig

__all__ = [
    "CHECKPOINT_NAME",
    "CPU_MIN_CORRECTION",
    "METRICS_NAME",
    "PLOT_NAME",
    "PRESETS",
    "TRAIN_MIN_CORRECTION",
    "NonFiniteLossError",
    "StageConfig",
    "TrainConfig",
    "TrainResult",
    "TrainingError",
    "describe_stage",
    "load_run",
    "make_adam",
    "train",
]

CHECKPOINT_NAME = "checkpoint.pt"
METRICS_NAME = "metrics.jsonl"
PLOT_NAME = "loss_curves.png"
CHECKPOINT_FORMAT = 1


class TrainingError(RigError, RuntimeError):
    """Training cannot start or continue (bad data, bad run folder, incompatible checkpoint)."""


class NonFiniteLossError(TrainingError):
    """A loss term or the gradient became NaN/inf; the last good checkpoint was kept."""


# ------------------------------------------------------------------------------------------------------------
# Configuration
# ------------------------------------------------------------------------------------------------------------


TRAIN_MIN_CORRECTION = 3e3
"""lambda_5 of stage 2 (the table: 1e2). With partial clouds the minimum correction is the only term that
constrains D where no scan looked: the deformation has a null space there (sliding the blade of a spatula
along itself keeps every observed point on the surface and only moves its unobserved tip face), and with
lambda_5 = 1e2 against lambda_8 = 3e6 the trained D drifts into it, extending the tip into free space.
Measured on the synthetic paddles (tiny preset, 30 stage-2 epochs, free-space supervision of
:class:`virdo.data.SupervisionConfig`): estimation Chamfer x1e3 2.74 with 1e3, 2.25 with 3e3, 2.80 with 1e4
(rigid body 2.44). Only training uses it; the filter's Refine keeps the table's weights
(``RefineConfig.weights``). A run's weights are stored in its checkpoint (``train_config``), so runs
written before keep theirs."""

CPU_MIN_CORRECTION = 3e5
"""lambda_5 of the ``cpu`` preset's stage 2. The partial clouds of the sim scanner cover about 14 % of a
tool's true surface; on the rest only the minimum correction holds D, and the trained D drifted there (the
estimate's |SDF| at true surface points 0.03-0.04 normalized units on the unscanned back of the tool's
thicker parts, against 0.001-0.003 on the scanned face), which decided every run's estimate and made the
ordering of VIRDO++ and w/o c_t a matter of the seed. Measured on the standard fidelity dataset (seed 1's
object module, 12 stage-2 epochs, ``rig eval``): test estimation Chamfer x1e3 0.484 (the seed-1 run with
3e4) -> 0.185, w/o c_t 0.339 -> 0.166, rigid body 1.404; held-out tools 0.603 -> 0.329 (rigid 2.451); the
residual |SDF| on the unscanned part 11-14e-3 -> 4-6e-3, on the scanned part 0.8-2.9e-3 -> 1.3-3.4e-3. The
write-up is in ``docs/results/fidelity.md`` ("What limits VIRDO++ against w/o c_t"). Before: 3e3 -> 3e4 on
the small set (measurements beside the preset)."""


@dataclass(frozen=True)
class StageConfig:
    """Schedule of one stage.

    Attributes:
        epochs: the epoch budget (at most this many epochs).
        batch_size: per-process batch (objects in stage 1, windows in stage 2).
        lr: Adam's initial learning rate.
        passes_per_epoch: passes over the items per epoch (module doc).
        max_minutes: the stage's time budget (wall time of its steps and validations, kept across a
            resume); ``None``: epochs only.
        patience: stop the stage once the validation loss has not improved for this many validations in a
            row (*converged*); 0: never stop early. Needs validation data (stage 2: validation
            trajectories); without it the stage runs its budget.
        lr_patience: multiply the learning rate by ``lr_factor`` after this many validations without
            improvement (reduce on plateau, down to ``min_lr``); 0: constant learning rate.
        lr_factor / min_lr: see ``lr_patience``.
        validate_every: epochs between validations (also at the last epoch of the budget).
        min_delta: an improvement counts when the validation loss falls below ``(1 - min_delta)`` times the
            best so far.

    At the end of a stage the model goes back to the weights of its best validation (when validation ran).
    """

    epochs: int
    batch_size: int
    lr: float
    passes_per_epoch: int = 1
    max_minutes: float | None = None
    patience: int = 0
    lr_patience: int = 0
    lr_factor: float = 0.5
    min_lr: float = 0.0
    validate_every: int = 1
    min_delta: float = 1e-3

    def __post_init__(self) -> None:
        if not isinstance(self.epochs, int) or self.epochs < 0:
            raise ValueError(f"epochs must be an integer >= 0, got {self.epochs!r}")
        if not isinstance(self.batch_size, int) or self.batch_size < 1:
            raise ValueError(f"batch_size must be an integer >= 1, got {self.batch_size!r}")
        if not isinstance(self.passes_per_epoch, int) or self.passes_per_epoch < 1:
            raise ValueError(f"passes_per_epoch must be an integer >= 1, got {self.passes_per_epoch!r}")
        if not isinstance(self.lr, int | float) or not self.lr > 0 or not math.isfinite(self.lr):
            raise ValueError(f"lr must be a finite number > 0, got {self.lr!r}")
        if self.max_minutes is not None and (
            isinstance(self.max_minutes, bool)
            or not isinstance(self.max_minutes, int | float)
            or not self.max_minutes > 0
        ):
            raise ValueError(f"max_minutes must be None or a number > 0, got {self.max_minutes!r}")
        for name in ("patience", "lr_patience"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {v!r}")
        if isinstance(self.validate_every, bool) or not isinstance(self.validate_every, int):
            raise ValueError(f"validate_every must be an integer >= 1, got {self.validate_every!r}")
        if self.validate_every < 1:
            raise ValueError(f"validate_every must be an integer >= 1, got {self.validate_every!r}")
        if not isinstance(self.lr_factor, int | float) or not 0 < self.lr_factor < 1:
            raise ValueError(f"lr_factor must be in (0, 1), got {self.lr_factor!r}")
        if not isinstance(self.min_lr, int | float) or not 0 <= self.min_lr < self.lr:
            raise ValueError(f"min_lr must be >= 0 and below lr ({self.lr}), got {self.min_lr!r}")
        if not isinstance(self.min_delta, int | float) or not 0 <= self.min_delta < 1:
            raise ValueError(f"min_delta must be in [0, 1), got {self.min_delta!r}")


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run: :meth:`preset`, then :meth:`with_overrides`.

    Attributes:
        model: network sizes (``num_objects``, ``num_contact_latents``, ``pose_dim``, ``action_dim`` are
            replaced from the data).
        stage1 / stage2: schedules of pretraining and dynamics training.
        weights / loss: the lambda table and the readings of the paper's equations (:mod:`virdo.losses`).
            One deviation from the table (:data:`TRAIN_MIN_CORRECTION`): stage 2 trains with lambda_5 =
            3e3 instead of 1e2, see below.
        supervision: how deformed steps get signed distances from their partial clouds.
        n_on / n_off: on- and off-surface points per shape or step (paper: 2000 / 20000).
        n_nominal: nominal points per window for the correspondence term.
        horizon: w of Eq. 2 (a window has w + 1 steps; not given in the paper).
        val_windows / val_points / val_code_steps / val_code_lr: validation (see :func:`train`): at most
            ``val_windows`` windows of the validation trajectories, evenly spread, drawn once with
            ``val_points`` times the training's point counts; their first contact latent inferred with
            ``val_code_steps`` Adam steps of size ``val_code_lr`` (:func:`virdo.losses.validation_loss`).
        seed: seeds model init, shuffling and point sampling.
        grad_clip: clip the global gradient norm (None: no clipping; the norm is logged either way).
        checkpoint_every_steps: also checkpoint every N optimizer steps (0: epoch ends only).
        max_steps: stop after this many optimizer steps in total (checkpointing first); None: run to the end.
        progress / plot: show the tqdm bar / write ``loss_curves.png`` at epoch ends.
        contact_lr_scale: stage 2's learning rate of the contact latents, as a multiple of the stage's. An
            auto-decoded latent row (one per training step) gets a gradient only when its step starts a
            window, once per epoch, while the networks get one every optimizer step: at the networks' rate
            the rows barely leave their N(0, 0.01^2) init in a CPU-sized run (25 updates of at most lr
            each), and the force module learns to ignore latents that are noise. DeepSDF likewise gives its
            auto-decoded codes their own rate.
        sample_pool: stage 2 draws each step's off-surface points from a pool of this many times ``n_off``
            made once per step (:class:`virdo.data.WindowSampler`); 0: fresh points for every draw.
        object_module_from: a run folder (or checkpoint) trained on the same objects whose object module
            (object codes and Psi_o) this run takes instead of training its own: stage 1 is skipped
            (``status: shared``). ``rig train --with-ablation`` gives the w/o-c_t model the full model's,
            so both stand on the same nominal shapes and the second stage 1 (identical by construction)
            costs nothing.
    """

    model: VirdoConfig = field(default_factory=VirdoConfig)
    stage1: StageConfig = field(default_factory=lambda: StageConfig(200, 4, 1e-4, 50))
    stage2: StageConfig = field(default_factory=lambda: StageConfig(200, 4, 1e-4, 1))
    weights: LossWeights = field(default_factory=lambda: LossWeights(min_correction=TRAIN_MIN_CORRECTION))
    loss: LossOptions = field(default_factory=LossOptions)
    supervision: SupervisionConfig = field(default_factory=SupervisionConfig)
    n_on: int = 2000
    n_off: int = 20000
    n_nominal: int = 2000
    horizon: int = 3
    val_windows: int = 32
    val_points: float = 0.25
    val_code_steps: int = 20
    val_code_lr: float = 0.01
    seed: int = 0
    grad_clip: float | None = None
    checkpoint_every_steps: int = 0
    max_steps: int | None = None
    progress: bool = True
    plot: bool = True
    object_module_from: str | None = None
    contact_lr_scale: float = 1.0
    sample_pool: int = 0

    def __post_init__(self) -> None:
        for name in ("n_on", "n_nominal"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be an integer >= 1, got {getattr(self, name)!r}")
        for name in (
            "n_off",
            "horizon",
            "seed",
            "checkpoint_every_steps",
            "val_windows",
            "val_code_steps",
            "sample_pool",
        ):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 0:
                raise ValueError(f"TrainConfig.{name} must be an integer >= 0, got {getattr(self, name)!r}")
        if self.max_steps is not None and (not isinstance(self.max_steps, int) or self.max_steps < 0):
            raise ValueError(f"TrainConfig.max_steps must be None or an integer >= 0, got {self.max_steps!r}")
        if not isinstance(self.val_points, int | float) or not 0 < self.val_points <= 1:
            raise ValueError(f"TrainConfig.val_points must be in (0, 1], got {self.val_points!r}")
        if not isinstance(self.contact_lr_scale, int | float) or not self.contact_lr_scale > 0:
            raise ValueError(f"TrainConfig.contact_lr_scale must be > 0, got {self.contact_lr_scale!r}")
        if not isinstance(self.val_code_lr, int | float) or not self.val_code_lr > 0:
            raise ValueError(f"TrainConfig.val_code_lr must be > 0, got {self.val_code_lr!r}")
        if self.grad_clip is not None and not self.grad_clip > 0:
            raise ValueError(f"TrainConfig.grad_clip must be None or > 0, got {self.grad_clip!r}")

    # -- (de)serialization ---------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        return _to_plain(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainConfig:
        return _merge(cls(), d, "TrainConfig")

    def with_overrides(self, overrides: Mapping[str, Any] | None) -> TrainConfig:
        """A copy with nested fields replaced, e.g. ``{"stage1": {"epochs": 3}, "loss": {"delta": 0.1}}``.

        Unknown keys raise ``ValueError`` naming the full path and the known fields.
        """
        return _merge(self, overrides or {}, "TrainConfig")

    @classmethod
    def preset(cls, name: str, overrides: Mapping[str, Any] | None = None) -> TrainConfig:
        if name not in PRESETS:
            raise ValueError(f"unknown training preset {name!r}; choose one of {sorted(PRESETS)}")
        return PRESETS[name].with_overrides(overrides)


def _to_plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, tuple | list):
        return [_to_plain(v) for v in obj]
    return obj


_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")


def _merge(obj: Any, overrides: Mapping[str, Any], path: str) -> Any:
    if not isinstance(overrides, Mapping):
        raise ValueError(f"{path} must be a mapping of field names to values, got {type(overrides).__name__}")
    by_name = {f.name: f for f in fields(obj)}
    changes: dict[str, Any] = {}
    for key, value in overrides.items():
        if key not in by_name:
            raise ValueError(f"unknown field {path}.{key}; known fields: {sorted(by_name)}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            changes[key] = _merge(current, value, f"{path}.{key}")
        elif isinstance(current, tuple) and isinstance(value, list | tuple):
            changes[key] = tuple(value)
        elif isinstance(current, float) and isinstance(value, str) and _FLOAT.fullmatch(value.strip()):
            # YAML 1.1 (PyYAML) reads 3e4 or 1.0e-3 without a sign in the exponent as a string
            changes[key] = float(value)
        else:
            changes[key] = value
    try:
        return replace(obj, **changes)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: {err}") from err


PRESETS: dict[str, TrainConfig] = {
    "paper": TrainConfig(),
    # what `rig train --preset auto` picks without CUDA: trains until validation stops improving, within a
    # budget that keeps the standard fidelity dataset (bench/fidelity.py) under 45 min on 2 cores
    "cpu": TrainConfig(
        model=VirdoConfig.preset("cpu"),
        stage1=StageConfig(
            epochs=60,
            batch_size=4,
            lr=1e-3,
            passes_per_epoch=25,
            max_minutes=8.0,
            patience=6,
            lr_patience=3,
            min_lr=5e-5,
        ),
        stage2=StageConfig(
            epochs=100,
            batch_size=4,
            lr=5e-4,
            passes_per_epoch=1,
            max_minutes=30.0,
            patience=6,
            lr_patience=3,
            min_lr=2e-5,
        ),
        n_on=800,
        n_off=3200,
        n_nominal=800,
        horizon=3,
        sample_pool=4,
        # measured on the small flexible sim set (spatula_2/7/8 trained, spatula_9 held out; stage 2 of
        # 12 min from one stage 1; test estimation Chamfer x1e3 of 2/7/8, then 9): contact latents at the
        # networks' rate and lambda_5 3e3 0.579/0.452/0.548, 1.16 (latents stay at std 0.017 and the
        # ablation without them is as good); latents at 20x 0.437/0.364/0.428, 0.94; at 60x 0.558/0.454/
        # 0.539, 1.05; 20x with lambda_5 3e4 0.405/0.303/0.414, 0.86 (the least drift of D where no scan
        # looked, which had made the stiff spatula_2 worse than its rigid nominal shape)
        contact_lr_scale=20.0,
        weights=LossWeights(min_correction=CPU_MIN_CORRECTION),
    ),
    # CPU-sized: 40 stage-1 epochs bring a sim spatula's nominal Chamfer x1e3 to 0.4 in about 15 s on one
    # core (10 epochs: 2.8)
    "tiny": TrainConfig(
        model=VirdoConfig.preset("tiny"),
        stage1=StageConfig(epochs=40, batch_size=4, lr=1e-3, passes_per_epoch=50),
        stage2=StageConfig(epochs=2, batch_size=4, lr=1e-3, passes_per_epoch=1),
        n_on=500,
        n_off=2000,
        n_nominal=500,
        horizon=2,
    ),
}


# ------------------------------------------------------------------------------------------------------------
# Results, checkpoints
# ------------------------------------------------------------------------------------------------------------


@dataclass
class TrainResult:
    """What :func:`train` did: the run folder, the checkpoint, steps, the last logged terms per stage, and the
    trained model as this process holds it (on the training device)."""

    run_dir: Path
    checkpoint: Path
    global_step: int
    stage: int
    epoch: int
    complete: bool
    last_terms: dict[int, dict[str, float]]
    model: Virdo
    #: per stage: how it ended (``status``: ``converged``, ``time budget`` or ``epoch budget``), epochs,
    #: seconds, best validation loss and its epoch (:func:`describe_stage` puts it in words)
    stages: dict[int, dict[str, Any]] = field(default_factory=dict)


def _rng_states(sampler_state: dict[str, Any]) -> dict[str, Any]:
    name, keys, pos, has_gauss, cached = np.random.get_state()
    states: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": [name, keys.tolist(), int(pos), int(has_gauss), float(cached)],
        "python": random.getstate(),
        "sampler": sampler_state,
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def _restore_rng(states: Mapping[str, Any]) -> None:
    torch.set_rng_state(states["torch"])
    name, keys, pos, has_gauss, cached = states["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    py = states["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


def _rig_version() -> str:
    try:
        from rig import __version__
    except ImportError:  # pragma: no cover - rig is part of this distribution
        return "unknown"
    return str(__version__)


def _atomic_save(obj: Any, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            torch.save(obj, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _load_checkpoint(path: Path, map_location: torch.device | str) -> dict[str, Any]:
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # torch raises many kinds for a damaged file
        raise TrainingError(
            f"cannot read checkpoint {path}: {err}; the file is damaged or not a checkpoint"
        ) from err
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise TrainingError(
            f"{path} is not a rig VIRDO++ checkpoint of format {CHECKPOINT_FORMAT} "
            f"(found format {ckpt.get('format') if isinstance(ckpt, dict) else type(ckpt).__name__!r})"
        )
    return ckpt


def load_run(run_dir: str | Path, device: torch.device | str) -> tuple[Virdo, dict[str, Any]]:
    """Rebuild the trained model from a run folder (or a checkpoint file) on ``device``.

    Returns ``(model in eval mode, checkpoint dict)``; the dict holds ``normalization``, ``object_ids``,
    ``contact_index`` (rows as ``[object, trajectory, step]``), ``train_config`` and training progress.
    """
    path = Path(run_dir)
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    if not path.is_file():
        raise TrainingError(f"no checkpoint at {path}; train first (rig train) or pass the run folder")
    ckpt = _load_checkpoint(path, device)
    model = Virdo(VirdoConfig.from_dict(ckpt["model_config"]), device=device)
    model.load_state_dict(ckpt["model"])
    model.eval()
    return model, ckpt


# ------------------------------------------------------------------------------------------------------------
# Distributed helpers
# ------------------------------------------------------------------------------------------------------------


@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    owns_group: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0


def _setup_distributed(device: torch.device) -> tuple[_Dist, torch.device]:
    if dist.is_available() and dist.is_initialized():
        d = _Dist(dist.get_rank(), dist.get_world_size(), False)
    elif int(os.environ.get("WORLD_SIZE", "1")) > 1:
        if not dist.is_available():
            raise TrainingError("WORLD_SIZE > 1 but this torch build has no torch.distributed")
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
        d = _Dist(dist.get_rank(), dist.get_world_size(), True)
    else:
        return _Dist(), device
    if device.type == "cuda":
        local = int(os.environ.get("LOCAL_RANK", d.rank % max(torch.cuda.device_count(), 1)))
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    return d, device


def _all_gather(obj: Any, d: _Dist) -> list[Any]:
    if d.world == 1:
        return [obj]
    out: list[Any] = [None] * d.world
    dist.all_gather_object(out, obj)
    return out


class _StageLoss(nn.Module):
    """The loss of one stage as a module, so DistributedDataParallel can wrap it."""

    def __init__(self, model: Virdo, stage: int, weights: LossWeights, options: LossOptions) -> None:
        super().__init__()
        self.model = model
        self.stage = stage
        self.weights = weights
        self.options = options

    def forward(self, batch: Any) -> dict[str, torch.Tensor]:
        if self.stage == 1:
            return _losses.nominal_loss(self.model, batch, self.weights, self.options)
        return _losses.dynamics_loss(self.model, batch, self.weights, self.options)


# ------------------------------------------------------------------------------------------------------------
# Metrics and plots
# ------------------------------------------------------------------------------------------------------------


def _read_metrics(path: Path, upto_step: int) -> list[dict[str, Any]]:
    """Metrics lines with ``step <= upto_step`` (a resumed run drops what came after its checkpoint)."""
    if not path.exists():
        return []
    rows = []
    with open(path) as fh:
        for line in fh:
            line = line.strip()
            if not line:
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                break  # a line cut by a crash: everything after it is gone anyway
            if row.get("step", 0) <= upto_step:
                rows.append(row)
    return rows


def _write_metrics(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w") as fh:
        for r in rows:
            fh.write(json.dumps(r) + "\n")
    os.replace(tmp, path)


_META = {"stage", "epoch", "step", "lr", "grad_norm", "points_per_s", "time_s"}


class _History:
    """The loss terms of every logged step, per stage, as compact columns (for the plot)."""

    def __init__(self, rows: Sequence[Mapping[str, Any]] = ()) -> None:
        self.columns: dict[int, dict[str, list[float]]] = {}
        self.validation: dict[int, list[tuple[float, float]]] = {}
        for r in rows:
            self.add(r)

    def add(self, row: Mapping[str, Any]) -> None:
        if row.get("kind") == "validation":
            self.validation.setdefault(int(row["stage"]), []).append(
                (float(row["step"]), float(row["val_total"]))
            )
            return
        cols = self.columns.setdefault(int(row["stage"]), {})
        for k, v in row.items():
            if k == "step" or k not in _META:
                cols.setdefault(k, []).append(float(v))

    def __bool__(self) -> bool:
        return bool(self.columns)


def _plot(history: _History, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stages = sorted(history.columns)
    if not stages:
        return
    fig, axes = plt.subplots(1, len(stages), figsize=(7 * len(stages), 4.5), squeeze=False)
    for ax, stage in zip(axes[0], stages, strict=True):
        ax.set_prop_cycle(color=plt.get_cmap("tab20").colors)
        cols = history.columns[stage]
        steps = cols["step"]
        for name, column in cols.items():
            if name == "step" or len(column) != len(steps):
                continue
            vals = np.array(column, dtype=float)
            vals = np.where(vals > 0, vals, np.nan)
            if np.isfinite(vals).any():
                ax.plot(steps, vals, label=name, lw=2.0 if name == "total" else 1.0)
        val = history.validation.get(stage)
        if val:
            vs, vv = zip(*val, strict=True)
            ax.plot(vs, vv, "k--o", ms=3, lw=1.2, label="validation (total)")
        ax.set_yscale("log")
        ax.set_xlabel("optimizer step")
        ax.set_title(f"stage {stage}: " + ("L_nominal" if stage == 1 else "L_tot (sum over the horizon)"))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


# ------------------------------------------------------------------------------------------------------------
# Training
# ------------------------------------------------------------------------------------------------------------


_OBJECT_FIELDS = ("object_code_dim", "object_hidden", "hyper_hidden", "hyper_layers", "hyper_last_scale")


def _copy_object_module(model: Virdo, source: Path, object_ids: list[str], dev: torch.device) -> None:
    """Load the object codes and Psi_o of the run at ``source`` into ``model`` (``object_module_from``)."""
    path = source / CHECKPOINT_NAME if source.is_dir() else source
    if not path.is_file():
        raise TrainingError(f"object_module_from {source}: no checkpoint there; train that run first")
    ckpt = _load_checkpoint(path, dev)
    if ckpt.get("object_ids") != object_ids:
        raise TrainingError(
            f"object_module_from {source}: trained on objects {ckpt.get('object_ids')}, this run has "
            f"{object_ids}; both must use the same recordings"
        )
    theirs = ckpt["model_config"]
    mine = model.cfg.to_dict()
    diff = [f"{k}: {theirs.get(k)!r} vs {mine[k]!r}" for k in _OBJECT_FIELDS if theirs.get(k) != mine[k]]
    if diff:
        raise TrainingError(
            f"object_module_from {source}: its object module has other sizes ({'; '.join(diff)})"
        )
    if (ckpt.get("tracking") or {}).get(1, {}).get("status") is None:
        raise TrainingError(f"object_module_from {source}: its stage 1 has not finished; train it first")
    state = {k: v for k, v in ckpt["model"].items() if k.startswith(("object_codes.", "object_hyper."))}
    missing, _unexpected = model.load_state_dict(state, strict=False)
    if any(k.startswith(("object_codes.", "object_hyper.")) for k in missing):
        raise TrainingError(f"object_module_from {source}: its checkpoint lacks object-module weights")


def _new_tracking(sc: StageConfig) -> dict[str, Any]:
    return {
        "status": None,
        "epochs": 0,
        "seconds": 0.0,
        "best": None,
        "best_epoch": None,
        "best_step": None,
        "bad": 0,
        "since_lr": 0,
        "patience": sc.patience,
        "max_minutes": sc.max_minutes,
        "history": [],
    }


def _update_tracking(track: dict[str, Any], value: float, epoch: int, step: int, sc: StageConfig) -> bool:
    """Record one validation; ``True`` when it improved on the best so far by more than ``min_delta``."""
    track["history"].append([epoch, step, float(value)])
    best = track["best"]
    if best is None or value < best - sc.min_delta * abs(best):
        track.update(best=float(value), best_epoch=epoch, best_step=step, bad=0, since_lr=0)
        return True
    track["bad"] += 1
    track["since_lr"] += 1
    return False


def describe_stage(track: Mapping[str, Any]) -> str:
    """How a stage ended, in words (from :attr:`TrainResult.stages` or the checkpoint's ``tracking``)."""
    epochs, minutes = track.get("epochs", 0), track.get("seconds", 0.0) / 60.0
    best = track.get("best")
    val = (
        f"best validation {best:.5g} at epoch {track['best_epoch']}"
        if best is not None
        else "no validation data (its budget decides)"
    )
    status = track.get("status")
    if status == "shared":
        return f"skipped: the object module comes from {track.get('source')}"
    if status == "converged":
        head = (
            f"converged: validation stopped improving for {track['patience']} validations ({val}), "
            f"after {epochs} epochs"
        )
    elif status == "time budget":
        head = f"hit its time budget ({track['max_minutes']:g} min) after {epochs} epochs; {val}"
        if best is not None and track.get("bad", 0) == 0:
            head += ", still improving"
    elif status == "epoch budget":
        head = f"ran its whole epoch budget ({epochs} epochs); {val}"
        if best is not None and track.get("bad", 0) == 0:
            head += ", still improving"
    else:
        head = f"running ({epochs} epochs so far)"
    return f"{head}; {minutes:.1f} min"


class _Validation:
    """Fixed validation batches (drawn once, seeded) and their losses (see :func:`train`).

    Stage 1: every nominal shape's on- and off-surface points (a fresh draw from its samples), scored by
    L_sdf's data terms. Stage 2: windows of the validation trajectories (never trained on), scored by
    :func:`virdo.losses.validation_loss`: infer the first step's contact latent from its cloud, then predict
    the window's later steps (geometry and wrench) from it and the actions.
    """

    def __init__(self, data: TrainingData, cfg: TrainConfig, dev: torch.device) -> None:
        rng = np.random.default_rng([cfg.seed, 99])
        n_on = max(1, round(cfg.n_on * cfg.val_points))
        n_off = round(cfg.n_off * cfg.val_points)
        self.stage1 = NominalSampler(data.objects, n_on, n_off).sample(range(len(data.objects)), rng).to(dev)
        self.stage2: list[Any] = []
        trajs = data.validation_trajectories
        if not trajs or cfg.stage2.epochs == 0:
            return
        sampler = WindowSampler(
            data, trajs, cfg.horizon, n_on, n_off, cfg.n_nominal, cfg.supervision, contact_rows=None
        )
        n = len(sampler)
        if n == 0:
            return
        ids = np.unique(np.linspace(0, n - 1, min(n, cfg.val_windows)).round().astype(int))
        chunk = max(1, cfg.stage2.batch_size)
        self.stage2 = [
            sampler.sample([int(i) for i in ids[k : k + chunk]], rng).to(dev)
            for k in range(0, len(ids), chunk)
        ]

    def available(self, stage: int) -> bool:
        return stage == 1 or bool(self.stage2)

    def run(self, model: Virdo, stage: int, cfg: TrainConfig) -> dict[str, float]:
        w = cfg.weights
        if stage == 1:
            with torch.no_grad():
                t = _losses.nominal_loss(model, self.stage1, w, cfg.loss)
            sdf, normal = float(t["sdf"]), float(t["normal"])
            return {"sdf": sdf, "normal": normal, "total": w.sdf * sdf + w.normal * normal}
        sums: dict[str, float] = {}
        count = 0
        for batch in self.stage2:
            b = int(batch.wrench.shape[0])
            terms = _losses.validation_loss(
                model, batch, w, cfg.loss, code_steps=cfg.val_code_steps, code_lr=cfg.val_code_lr
            )
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + float(v) * b
            count += b
        return {k: v / count for k, v in sums.items()}


def make_adam(params: Sequence[nn.Parameter] | Sequence[dict[str, Any]], lr: float) -> torch.optim.Adam:
    """Adam (the paper's optimizer), fused where the device supports it: on CPU the fused step over the 34 M
    parameters of the paper-size Psi_o takes ~40 ms instead of ~490 ms for the default loop (measured here).
    ``params``: parameters, or parameter groups (dicts with their own ``lr``).
    """
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(params, lr=lr)


def _param_groups(model: Virdo, stage: int, sc: StageConfig, cfg: TrainConfig) -> list[dict[str, Any]]:
    """The trainable parameters of ``stage`` as Adam groups: in stage 2 the contact latents get
    ``cfg.contact_lr_scale`` times the stage's learning rate (``TrainConfig.contact_lr_scale``)."""
    latents = {id(p) for p in model.contact_latents.parameters()}
    params = [p for p in model.parameters() if p.requires_grad]
    rest = [p for p in params if id(p) not in latents]
    own = [p for p in params if id(p) in latents]
    groups = [{"params": rest, "lr": sc.lr, "scale": 1.0}]
    if own:
        scale = cfg.contact_lr_scale if stage == 2 else 1.0
        groups.append({"params": own, "lr": sc.lr * scale, "scale": scale})
    return [g for g in groups if g["params"]]


def _epoch_order(seed: int, stage: int, epoch: int, n_items: int, per_step: int) -> np.ndarray:
    """Shuffled item indices of one epoch, wrapped to a whole number of steps (same on every rank)."""
    order = np.random.default_rng([seed, stage, epoch]).permutation(n_items)
    steps = max(1, math.ceil(n_items / per_step))
    return np.resize(order, steps * per_step)


def _model_config(cfg: TrainConfig, data: TrainingData, n_contact: int) -> VirdoConfig:
    return replace(
        cfg.model,
        num_objects=len(data.objects),
        num_contact_latents=n_contact,
        pose_dim=data.pose_dim,
        action_dim=data.action_dim,
    )


_RUN_ONLY = {"max_steps", "progress", "plot", "checkpoint_every_steps"}  # may change on resume silently


def _config_diff(a: Mapping[str, Any], b: Mapping[str, Any], prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, Mapping) and isinstance(vb, Mapping):
            out += _config_diff(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: {va!r} -> {vb!r}")
    return out


def train(
    data: TrainingData,
    cfg: TrainConfig,
    run_dir: str | Path,
    device: torch.device | str,
    resume: bool = False,
    *,
    normalization: Mapping[str, Any] | None = None,
) -> TrainResult:
    """Train VIRDO++ on ``data`` into ``run_dir`` (see the module docstring for the folder's contents).

    Args:
        data: nominal shapes and trajectories (:class:`virdo.data.TrainingData`).
        cfg: the run's configuration (:class:`TrainConfig`).
        run_dir: the run folder; created if missing. Without ``resume`` it must not hold a checkpoint.
        device: ``"cpu"``, ``"cuda"``, ``"cuda:1"``, ... (under torchrun, CUDA ranks use ``LOCAL_RANK``).
        resume: continue from ``run_dir/checkpoint.pt`` (exactly: same next loss as without the break).
        normalization: the caller's per-object normalization (e.g. ``{object_id: {"scale", "offset"}}``),
            stored in the checkpoint so evaluation can map back to metres.

    Raises:
        TrainingError: bad data for the configured stages, a run folder that already holds a run (without
            ``resume``) or none (with it), an incompatible checkpoint.
        NonFiniteLossError: a loss term or the gradient became NaN/inf (the last good checkpoint is kept).
    """
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise TrainingError(f"device {device!r} asked for, but CUDA is not available here; use --device cpu")
    d, dev = _setup_distributed(dev)
    try:
        return _train(data, cfg, Path(run_dir), dev, resume, dict(normalization or {}), d)
    finally:
        if d.owns_group:
            dist.destroy_process_group()


def _train(
    data: TrainingData,
    cfg: TrainConfig,
    run_dir: Path,
    dev: torch.device,
    resume: bool,
    normalization: dict[str, Any],
    d: _Dist,
) -> TrainResult:
    if not isinstance(data, TrainingData):
        raise TrainingError(f"train() needs a virdo.data.TrainingData, got {type(data).__name__}")
    if not isinstance(cfg, TrainConfig):
        raise TrainingError(f"train() needs a virdo.train.TrainConfig, got {type(cfg).__name__}")
    ckpt_path = run_dir / CHECKPOINT_NAME
    metrics_path = run_dir / METRICS_NAME
    plot_path = run_dir / PLOT_NAME
    if d.main:
        run_dir.mkdir(parents=True, exist_ok=True)
    if not resume and ckpt_path.exists():
        raise TrainingError(
            f"{run_dir} already holds a training run ({CHECKPOINT_NAME}); resume it or choose another folder"
        )
    if resume and not ckpt_path.exists():
        raise TrainingError(f"cannot resume: no {CHECKPOINT_NAME} in {run_dir}")

    rows = contact_index(data.train_trajectories)
    model_cfg = _model_config(cfg, data, len(rows))
    windows = WindowSampler(
        data,
        data.train_trajectories,
        cfg.horizon,
        cfg.n_on,
        cfg.n_off,
        cfg.n_nominal,
        cfg.supervision,
        rows,
        pool=cfg.sample_pool,
        pool_seed=cfg.seed,
    )
    if cfg.stage2.epochs > 0 and len(windows) == 0:
        raise TrainingError(
            f"stage 2 needs training trajectories with at least w + 1 = {cfg.horizon + 1} steps; the data "
            f"has {len(data.train_trajectories)} training trajectories and no full window "
            "(set stage2.epochs = 0 to pretrain the object module only)"
        )
    nominal = NominalSampler(data.objects, cfg.n_on, cfg.n_off)

    torch.manual_seed(cfg.seed)
    model = Virdo(model_cfg, device=dev)
    model.set_input_statistics(**data.input_statistics())
    sampler_rng = np.random.default_rng([cfg.seed, d.rank, 7])
    stage, epoch, step_in_epoch, global_step = 1, 0, 0, 0
    opt_state: dict[str, Any] | None = None
    history = _History()
    contact_list = [list(k) for k in rows]
    validation = _Validation(data, cfg, dev)
    tracking: dict[int, dict[str, Any]] = {}
    best_state: dict[str, torch.Tensor] | None = None

    if resume:
        ckpt = _load_checkpoint(ckpt_path, dev)
        if ckpt["model_config"] != model_cfg.to_dict():
            diff = _config_diff(ckpt["model_config"], model_cfg.to_dict())
            raise TrainingError(
                f"the checkpoint in {run_dir} was trained with another model or data layout "
                f"({'; '.join(diff)}); "
                "resume with the same data and model config"
            )
        if ckpt["object_ids"] != data.object_ids or ckpt["contact_index"] != contact_list:
            raise TrainingError(
                f"the data differ from the run in {run_dir} "
                f"(objects {ckpt['object_ids']} vs {data.object_ids}, "
                "or other training trajectories); resume with the data the run started with"
            )
        if ckpt["world_size"] != d.world:
            raise TrainingError(
                f"the run in {run_dir} was trained with {ckpt['world_size']} process(es); "
                "resume it with the same "
                f"number (now {d.world}) so that it continues exactly"
            )
        changed = [
            c for c in _config_diff(ckpt["train_config"], cfg.to_dict()) if c.split(":")[0] not in _RUN_ONLY
        ]
        if changed and d.main:
            warnings.warn(
                f"resuming {run_dir} with changed training settings: {'; '.join(changed)}", stacklevel=3
            )
        model.load_state_dict(ckpt["model"])
        stage, epoch, step_in_epoch, global_step = (
            ckpt["stage"],
            ckpt["epoch"],
            ckpt["step_in_epoch"],
            ckpt["global_step"],
        )
        opt_state = ckpt["optimizer"]
        tracking = {int(k): dict(v) for k, v in (ckpt.get("tracking") or {}).items()}
        best_state = ckpt.get("best_model")
        _restore_rng(ckpt["rng"])
        sampler_rng.bit_generator.state = ckpt["rng"]["sampler"][d.rank]
        normalization = normalization or dict(ckpt.get("normalization", {}))
        if d.main:
            kept = _read_metrics(metrics_path, global_step)
            _write_metrics(metrics_path, kept)
            history = _History(kept)
    else:
        if d.main:
            metrics_path.unlink(missing_ok=True)
        if cfg.object_module_from is not None:
            _copy_object_module(model, Path(cfg.object_module_from), data.object_ids, dev)
            tracking[1] = _new_tracking(cfg.stage1) | {
                "status": "shared",
                "source": str(cfg.object_module_from),
            }

    last_terms: dict[int, dict[str, float]] = {}
    opt: torch.optim.Optimizer | None = None

    def save(complete: bool = False) -> None:
        if not all(torch.isfinite(p).all() for p in model.parameters()):
            raise NonFiniteLossError(
                f"stage {stage}, step {global_step}: the parameters became non-finite; nothing was saved, "
                f"the last good checkpoint {ckpt_path} was kept"
            )
        states = _all_gather(sampler_rng.bit_generator.state, d)
        if not d.main:
            return
        _atomic_save(
            {
                "format": CHECKPOINT_FORMAT,
                "model": model.state_dict(),
                "model_config": model_cfg.to_dict(),
                "train_config": cfg.to_dict(),
                "optimizer": opt.state_dict() if opt is not None else {},
                "stage": stage,
                "epoch": epoch,
                "step_in_epoch": step_in_epoch,
                "global_step": global_step,
                "complete": complete,
                "world_size": d.world,
                "rng": _rng_states(states),
                "normalization": normalization,
                "object_ids": data.object_ids,
                "contact_index": contact_list,
                "tracking": tracking,
                "best_model": best_state,
                "software": {"torch": str(torch.__version__), "rig": _rig_version()},
            },
            ckpt_path,
        )

    def result(complete: bool) -> TrainResult:
        return TrainResult(
            run_dir, ckpt_path, global_step, stage, epoch, complete, last_terms, model, dict(tracking)
        )

    def log_row(row: dict[str, Any]) -> None:
        if not d.main:
            return
        history.add(row)
        with open(metrics_path, "a") as fh:
            fh.write(json.dumps(row) + "\n")

    stages = {1: cfg.stage1, 2: cfg.stage2}
    while stage <= 2:
        sc = stages[stage]
        track = tracking.setdefault(stage, _new_tracking(sc))
        model.set_stage(stage)
        params = [p for p in model.parameters() if p.requires_grad]
        groups = _param_groups(model, stage, sc, cfg)
        if opt_state and len(opt_state.get("param_groups", [])) != len(groups):
            groups = [{"params": params, "lr": sc.lr, "scale": 1.0}]  # a run saved with one group: keep it
        opt = make_adam(groups, sc.lr)
        if opt_state:
            opt.load_state_dict(opt_state)
            for g in opt.param_groups:
                g.setdefault("scale", 1.0)
            opt_state = None
        module: nn.Module = _StageLoss(model, stage, cfg.weights, cfg.loss)
        if d.world > 1:
            module = nn.parallel.DistributedDataParallel(
                module, device_ids=[dev.index] if dev.type == "cuda" else None
            )
        n_items = (len(data.objects) if stage == 1 else len(windows)) * sc.passes_per_epoch
        per_step = sc.batch_size * d.world
        while epoch < sc.epochs and track["status"] is None:
            order = _epoch_order(cfg.seed, stage, epoch, n_items, per_step)
            n_steps = len(order) // per_step
            bar = tqdm(
                total=n_steps,
                initial=step_in_epoch,
                desc=f"stage {stage} epoch {epoch + 1}/{sc.epochs}",
                disable=not (cfg.progress and d.main),
                dynamic_ncols=True,
                leave=False,
                file=sys.stderr,
            )
            epoch_loss, epoch_points, epoch_time, epoch_steps = 0.0, 0, 0.0, 0
            while step_in_epoch < n_steps:
                if cfg.max_steps is not None and global_step >= cfg.max_steps:
                    bar.close()
                    save()
                    return result(False)
                t0 = time.perf_counter()
                mine = order[(step_in_epoch * d.world + d.rank) * sc.batch_size :][: sc.batch_size]
                if stage == 1:
                    batch = nominal.sample([int(i) % len(data.objects) for i in mine], sampler_rng).to(dev)
                else:
                    batch = windows.sample([int(i) % len(windows) for i in mine], sampler_rng).to(dev)
                terms = module(batch)
                names = list(terms)
                values = torch.stack([terms[k].detach().float() for k in names])
                if d.world > 1:
                    dist.all_reduce(values)
                    values /= d.world
                if not torch.isfinite(values).all():
                    bad = [n for n, v in zip(names, values.tolist(), strict=True) if not math.isfinite(v)]
                    bar.close()
                    raise NonFiniteLossError(
                        f"stage {stage}, epoch {epoch + 1}, step {global_step + 1}: "
                        f"loss term(s) {bad} became "
                        f"non-finite; stopped before the update. "
                        + (
                            f"The last good checkpoint {ckpt_path} was kept; resume from it with a lower lr "
                            "or grad_clip."
                            if ckpt_path.exists()
                            else "No checkpoint had been written yet."
                        )
                    )
                opt.zero_grad(set_to_none=True)
                terms["total"].backward()
                gnorm = torch.nn.utils.clip_grad_norm_(
                    params, cfg.grad_clip if cfg.grad_clip else float("inf")
                )
                if not torch.isfinite(gnorm):
                    bar.close()
                    raise NonFiniteLossError(
                        f"stage {stage}, epoch {epoch + 1}, step {global_step + 1}: "
                        "the gradient became non-finite "
                        f"(loss {values[names.index('total')].item():.4g}); stopped before the update. "
                        + (f"The last good checkpoint {ckpt_path} was kept." if ckpt_path.exists() else "")
                    )
                opt.step()
                global_step += 1
                step_in_epoch += 1
                dt = time.perf_counter() - t0
                track["seconds"] += dt
                vals = dict(zip(names, values.tolist(), strict=True))
                last_terms[stage] = vals
                pts = batch.num_points * d.world / dt
                epoch_loss += vals["total"]
                epoch_points += batch.num_points * d.world
                epoch_time += dt
                epoch_steps += 1
                lr_now = opt.param_groups[0]["lr"]
                row = {"stage": stage, "epoch": epoch, "step": global_step, "lr": lr_now, **vals}
                row.update(grad_norm=float(gnorm), points_per_s=pts, time_s=dt)
                log_row(row)
                if d.main:
                    shown = ("sdf", "normal") if stage == 1 else ("geo", "pred")
                    bar.set_postfix_str(
                        f"loss {vals['total']:.4g} "
                        + " ".join(f"{k} {vals[k]:.3g}" for k in shown)
                        + f" | {pts / 1e3:.1f}k pts/s"
                    )
                bar.update(1)
                if cfg.checkpoint_every_steps and global_step % cfg.checkpoint_every_steps == 0:
                    save()
            bar.close()
            epoch += 1
            step_in_epoch = 0
            out_of_time = sc.max_minutes is not None and track["seconds"] >= 60.0 * sc.max_minutes
            val_text = ""
            if validation.available(stage) and (
                epoch % sc.validate_every == 0 or epoch >= sc.epochs or out_of_time
            ):
                t0 = time.perf_counter()
                val = validation.run(model, stage, cfg)
                track["seconds"] += time.perf_counter() - t0
                improved = _update_tracking(track, val["total"], epoch, global_step, sc)
                if improved:
                    best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
                elif sc.lr_patience and track["since_lr"] >= sc.lr_patience:
                    track["since_lr"] = 0
                    for g in opt.param_groups:
                        g["lr"] = max(sc.min_lr * g["scale"], g["lr"] * sc.lr_factor)
                log_row(
                    {"stage": stage, "epoch": epoch - 1, "step": global_step, "kind": "validation"}
                    | {"lr": opt.param_groups[0]["lr"]}
                    | {f"val_{k}": v for k, v in val.items()}
                )
                val_text = f", validation {val['total']:.5g}" + (" (best)" if improved else "")
                if sc.patience and track["bad"] >= sc.patience:
                    track["status"] = "converged"
            if track["status"] is None and out_of_time:
                track["status"] = "time budget"
            if track["status"] is None and epoch >= sc.epochs:
                track["status"] = "epoch budget"
            if cfg.progress and d.main and epoch_steps:
                tqdm.write(
                    f"stage {stage} epoch {epoch}/{sc.epochs}: "
                    f"mean loss {epoch_loss / epoch_steps:.5g} over {epoch_steps} steps, "
                    f"{epoch_points / max(epoch_time, 1e-9) / 1e3:.1f}k points/s{val_text}",
                    file=sys.stderr,
                )
            if track["status"] is not None:
                track["epochs"] = epoch
                if best_state is not None:
                    model.load_state_dict(best_state)  # back to the best validation of this stage
                if cfg.progress and d.main:
                    tqdm.write(f"stage {stage}: {describe_stage(track)}", file=sys.stderr)
            save()
            if cfg.plot and d.main:
                _plot(history, plot_path)
        if track["status"] is None:  # a stage with nothing to do (epochs = 0)
            track["status"] = "epoch budget"
            track["epochs"] = epoch
        stage += 1
        epoch = 0
        step_in_epoch = 0
        best_state = None
        opt = None
    save(complete=True)
    if cfg.plot and d.main and history:
        _plot(history, plot_path)
    return result(True)


# ------------------------------------------------------------------------------------------------------------
# Command line (synthetic data; ``rig train DIR`` is the entry point for recordings)
# ------------------------------------------------------------------------------------------------------------


def _load_overrides(path: str | None) -> dict[str, Any]:
    if not path:
        return {}
    import yaml

    with open(path) as fh:
        loaded = yaml.safe_load(fh) or {}
    if not isinstance(loaded, dict):
        raise SystemExit(f"{path}: a config file must hold a mapping of TrainConfig fields")
    return loaded


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m virdo.train --synthetic N --out RUN_DIR`` (also under ``torchrun``), see the module doc."""
    ap = argparse.ArgumentParser(
        description="Train VIRDO++ on synthetic shapes (recordings: use `rig train DIR`)."
    )
    ap.add_argument(
        "--synthetic", type=int, default=2, metavar="N", help="number of synthetic objects (default 2)"
    )
    ap.add_argument(
        "--trajectories", type=int, default=4, help="training trajectories per object (default 4)"
    )
    ap.add_argument("--steps", type=int, default=8, help="steps per trajectory (default 8)")
    ap.add_argument("--preset", default="tiny", choices=sorted(PRESETS))
    ap.add_argument("--config", help="YAML file of TrainConfig overrides, e.g. {stage1: {epochs: 5}}")
    ap.add_argument("--out", required=True, help="run folder")
    ap.add_argument("--resume", action="store_true", help="continue the run in --out")
    ap.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N (default cpu)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    cfg = TrainConfig.preset(args.preset, _load_overrides(args.config)).with_overrides({"seed": args.seed})
    data = synthetic_training_data(args.synthetic, args.trajectories, 1, args.steps, seed=args.seed)
    res = train(data, cfg, Path(args.out), args.device, args.resume)
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"trained {res.global_step} steps -> {res.checkpoint}")
        for stage, terms in sorted(res.last_terms.items()):
            print(f"  stage {stage} last loss: " + ", ".join(f"{k} {v:.4g}" for k, v in terms.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
