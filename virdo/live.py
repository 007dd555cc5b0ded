"""Live estimation: the particle filter on every step of a running protocol (``rig collect --live RUN``,
``rig estimate RUN``).

A trained run (:func:`virdo.train.load_run`) is applied to each ``StepRecord`` as it is recorded, the way
``rig eval`` applies it to a recorded trajectory (:func:`virdo.evaluate._run_filter`): the record becomes a
:class:`~virdo.data.StepData` with :func:`virdo.dataset.step_from_record` (the cloud normalized by the
step's own ``norm_scale``/``norm_offset``), then

1. **prediction** of this step from the state of the step before and this step's action (``StepRecord``
   ``t`` carries ``a_{t-1}``, the action that led to its pose: ``ParticleFilter.predict(rec_t.action,
   next_pose=rec_t.pose)``, as ``rig eval`` does): the predicted surface and wrench of step ``t``, made
   before its measurement is used, so they are published with step ``t``'s stamp next to what was
   measured;
2. **estimation** from the step's cloud and wrench (``ParticleFilter.estimate``): the estimated surface,
   the contact line on the table plane (:func:`virdo.metrics.contact_cluster_from_sdf` and
   :func:`virdo.metrics.contact_line`, as ``rig eval`` scores it), the particles' spread.

Surfaces are meshed with marching cubes (:func:`virdo.mesh.reconstruct`) in the normalized wrist frame and
mapped into ``base`` with the step's wrist pose (:func:`virdo.metrics.normalized_to_base`). Everything goes
out as the messages of :data:`TOPICS` (schemas in ``recordings/README.md``) through the ``sinks`` the
caller gives: the episode's MCAP file, the bus, a Foxglove live view.

**Never blocking the protocol.** :class:`LiveEstimator` runs the filter on one background thread with a
slot of depth one: :meth:`LiveEstimator.submit` stores the step and returns at once; a step that arrives
while another still waits replaces it, and the replaced one is counted as skipped (so the estimate lags at
most one step). The filter needs consecutive steps (the prediction of ``t`` uses ``a_{t-1}`` from the
state at ``t - 1``): after a skip it restarts from its prior at the next step it processes, and that step
has no prediction. The filter's state is per episode (:meth:`LiveEstimator.start_episode` resets it);
:meth:`LiveEstimator.finish_episode` waits for the last submitted step, so every processed step's messages
are in that episode's file before it is closed.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rig import messages as m
from rig.contract import (
    TOPIC_ESTIMATE_CONTACT_LINE,
    TOPIC_ESTIMATE_MEASURED_WRENCH,
    TOPIC_ESTIMATE_MESH,
    TOPIC_ESTIMATE_PREDICTED_MESH,
    TOPIC_ESTIMATE_PREDICTED_WRENCH,
    TOPIC_ESTIMATE_STATUS,
)
from rig.errors import RigError
from rig.processing import Normalization
from virdo.dataset import load_nominal, record_pose, step_from_record
from virdo.evaluate import EvalConfig, latent_std
from virdo.filter import FilterConfig, ParticleFilter, RefineConfig
from virdo.mesh import MeshError, reconstruct
from virdo.metrics import contact_cluster_from_sdf, contact_line, normalized_to_base

#: Every live-estimate topic and its message type (the MCAP channels; on the bus ``rig/<rig>`` + topic).
TOPICS: dict[str, type] = {
    TOPIC_ESTIMATE_MESH: m.Marker,
    TOPIC_ESTIMATE_PREDICTED_MESH: m.Marker,
    TOPIC_ESTIMATE_CONTACT_LINE: m.Marker,
    TOPIC_ESTIMATE_PREDICTED_WRENCH: m.WrenchStamped,
    TOPIC_ESTIMATE_MEASURED_WRENCH: m.WrenchStamped,
    TOPIC_ESTIMATE_STATUS: m.EstimateStatus,
}

#: ``sink(episode, topic, message, stamp_ns)``: where the estimator's messages go.
Sink = Callable[[int, str, Any, int], None]

_MESH_COLOR = m.ColorRGBA(0.2, 0.6, 1.0, 0.7)
_PREDICTED_COLOR = m.ColorRGBA(1.0, 0.6, 0.1, 0.4)
_LINE_COLOR = m.ColorRGBA(1.0, 0.1, 0.1, 1.0)


class LiveError(RigError, ValueError):
    """A run that cannot estimate this collection (bad folder, other objects, other dimensions)."""


@dataclass(frozen=True)
class LiveConfig:
    """How the live filter runs. ``particles``/``epochs``/``refine_points``: the filter (the paper's 40 and 10
    by default, as ``rig eval``; fewer for a slow machine); ``resolution``: marching-cubes samples per axis
    of the [-1, 1]^3 box (the mesh only; the filter never meshes); ``contact_*``/``table_height``: the
    contact line as ``rig eval`` finds it (metres); ``max_cloud_points``: the step's cloud subsample;
    ``fast``: Refine as :meth:`virdo.refine.RefineConfig.fast` (O from a grid, fewer epochs for particles
    the filter refined at the step before; the estimation Chamfer of the exact step within 2 %, measured
    in ``bench/filter.py``), else exactly as ``rig eval``."""

    particles: int = 40
    epochs: int = 10
    refine_points: int = 500
    resolution: int = 48
    contact_tolerance: float = 0.002
    contact_spacing: float = 0.01
    table_height: float = 0.0
    max_cloud_points: int = 4000
    seed: int = 0
    fast: bool = True

    def filter_config(self, prior_std: float) -> FilterConfig:
        """The filter's settings with ``rig eval``'s reading of the paper (prior = the run's latent std)."""
        try:
            cfg = EvalConfig(
                particles=self.particles,
                epochs=self.epochs,
                refine_points=self.refine_points,
                resolution=max(self.resolution, 8),
                seed=self.seed,
            )
        except RigError as err:
            raise LiveError(f"live estimation: {err}") from err
        if self.resolution < 8:
            raise LiveError(f"the live mesh resolution must be >= 8 samples per axis, got {self.resolution}")
        fc = cfg.filter_config(prior_std)
        if not self.fast:
            return fc
        fast = RefineConfig.fast()
        keep = ("object_grid", "warm_epochs", "explorer_epochs")
        return fc.with_overrides(refine={k: getattr(fast, k) for k in keep})


@dataclass
class LiveRun:
    """A trained run checked against what is being collected (:meth:`load`)."""

    run_dir: Path
    model: Any
    object_id: str
    object_index: int
    nominal: np.ndarray | None  # normalized nominal points (the correspondence term), or None
    normalization: Normalization
    filter_config: FilterConfig
    config: LiveConfig

    @classmethod
    def load(
        cls,
        run_dir: str | Path,
        object_id: str,
        *,
        normalization: Normalization | None,
        nominal_episode: Path | None = None,
        action_dim: int | None = None,
        config: LiveConfig | None = None,
    ) -> LiveRun:
        """Load ``run_dir`` and check it against the collection, before anything moves.

        ``normalization``: the one the steps will carry (the nominal scan's); ``nominal_episode``: that
        scan (its points go into Refine's correspondence term); ``action_dim``: the protocol's (6 for the
        tools, 3 for the chain). Raises :class:`LiveError` saying what does not match and what to do.
        """
        from virdo.train import load_run

        config = config or LiveConfig()
        run_dir = Path(run_dir)
        if not run_dir.exists():
            raise LiveError(f"--live {run_dir}: no such run folder; give a folder that `rig train` wrote")
        try:
            model, ckpt = load_run(run_dir, "cpu")
        except RigError as err:
            raise LiveError(f"--live {run_dir}: not a trained run: {err}") from err
        except Exception as err:  # a damaged or foreign checkpoint file
            raise LiveError(
                f"--live {run_dir}: its checkpoint cannot be read ({type(err).__name__}: {err}); "
                "train the run again (rig train)"
            ) from err
        if model.cfg.contact_dim == 0:
            raise LiveError(
                f"--live {run_dir}: a w/o-c_t ablation (contact_dim 0) has no contact latent to filter; "
                "pass the full run"
            )
        objects = list(ckpt.get("object_ids") or [])
        if object_id not in objects:
            raise LiveError(
                f"--live {run_dir}: the run was trained on {objects or 'no objects'}, not on {object_id!r} "
                "(a run of another rig or other objects); collect one of its objects (--object) or train a "
                f"run on recordings of {object_id}"
            )
        if action_dim is not None and model.cfg.action_dim != action_dim:
            raise LiveError(
                f"--live {run_dir}: the model takes {model.cfg.action_dim}-D actions, this protocol's are "
                f"{action_dim}-D; use a run trained on this protocol's recordings"
            )
        expected_pose = 7 if model.cfg.action_dim == 6 else 3
        if model.cfg.pose_dim != expected_pose:
            raise LiveError(
                f"--live {run_dir}: the model's poses have {model.cfg.pose_dim} values, the steps give "
                f"{expected_pose}; use a run trained on this protocol's recordings"
            )
        trained = (ckpt.get("normalization") or {}).get(object_id)
        if normalization is None and trained:
            normalization = Normalization(float(trained["scale"]), np.asarray(trained["offset"], dtype=float))
        if normalization is None:
            raise LiveError(
                f"--live {run_dir}: no normalization for {object_id} (no nominal scan, none in the run)"
            )
        if trained:
            t_scale, t_off = float(trained["scale"]), np.asarray(trained["offset"], dtype=float)
            rel = abs(normalization.scale - t_scale) / t_scale
            shift_mm = 1000.0 * float(np.linalg.norm(normalization.offset - t_off))
            if rel > 0.02 or shift_mm > 2.0:
                raise LiveError(
                    f"--live {run_dir}: the run normalized {object_id} with scale {t_scale:.5g}, offset "
                    f"{np.round(t_off, 4).tolist()}; this collection's nominal scan gives scale "
                    f"{normalization.scale:.5g}, offset {np.round(normalization.offset, 4).tolist()} "
                    f"({100 * rel:.1f} %, {shift_mm:.1f} mm apart): the model's box would not be the steps'; "
                    "collect into the recordings folder (--out) the run was trained from, so the same "
                    "nominal scan is used"
                )
        nominal = None
        if nominal_episode is not None:
            pts, _n, _scale, _offset = load_nominal(nominal_episode)
            nominal = normalization.apply(pts)
        return cls(
            run_dir,
            model,
            object_id,
            objects.index(object_id),
            nominal,
            normalization,
            config.filter_config(latent_std(model)),
            config,
        )


@dataclass
class LiveOutput:
    """What one live filter step produced: ``messages`` as ``(topic, message)`` and its numbers."""

    step: int
    messages: list[tuple[str, Any]]
    filter_s: float
    predicted: bool
    contact: bool
    notes: list[str] = field(default_factory=list)


def _marker(
    header: m.Header, ns: str, kind: int, points: np.ndarray, color: m.ColorRGBA, scale: float = 1.0
) -> m.Marker:
    if points.shape[0] == 0:
        return m.Marker(header, ns, 0, kind, m.Marker.DELETE)
    pts = [m.Point(float(x), float(y), float(z)) for x, y, z in np.asarray(points, dtype=float)]
    return m.Marker(
        header, ns, 0, kind, m.Marker.ADD, scale=m.Vector3(scale, scale, scale), color=color, points=pts
    )


class LiveFilter:
    """The particle filter of one object over the steps of one episode at a time (module doc)."""

    def __init__(self, run: LiveRun, surface: str | None = "table") -> None:
        self.run = run
        self.surface = surface
        self.rng = np.random.default_rng(run.config.seed)
        self.pf = ParticleFilter(
            run.model, run.object_index, run.nominal, run.filter_config, seed=run.config.seed
        )
        self._last_step: int | None = None

    def reset(self, surface: str | None = None) -> None:
        """A new episode: the filter back to its prior."""
        self.pf.reset()
        self._last_step = None
        if surface is not None:
            self.surface = surface

    def step(self, rec: m.StepRecord) -> LiveOutput:
        """Predict this step from the one before (if that was the previous step), then estimate it."""
        cfg = self.run.config
        sd = step_from_record(rec, self.run.object_index, 0, int(rec.step), self.rng, cfg.max_cloud_points)
        norm = Normalization(float(rec.norm_scale), np.asarray(rec.norm_offset, dtype=float))
        pose = record_pose(rec)
        base = m.Header(rec.header.stamp, "base")
        out: list[tuple[str, Any]] = []
        notes: list[str] = []
        t0 = time.perf_counter()
        prediction = None
        if self._last_step is not None and int(rec.step) == self._last_step + 1:
            prediction = self.pf.predict(sd.action, next_pose=sd.pose)
        elif self._last_step is not None:
            self.pf.reset()  # a skipped step: no action from the last estimate to this one
        estimate = self.pf.estimate(sd)
        filter_s = time.perf_counter() - t0
        self._last_step = int(rec.step)

        def mesh(sdf: Any, what: str) -> np.ndarray:
            try:
                surf = reconstruct(sdf, cfg.resolution)
            except MeshError as err:
                notes.append(f"{what}: {err}")
                return np.zeros((0, 3))
            tri = surf.vertices[surf.faces.reshape(-1)]
            return normalized_to_base(tri, pose, norm)

        out.append(
            (
                TOPIC_ESTIMATE_MESH,
                _marker(
                    base, "estimate", m.Marker.TRIANGLE_LIST, mesh(estimate.sdf, "estimate"), _MESH_COLOR
                ),
            )
        )
        wrench_frame = "ft_sensor"
        out.append(
            (
                TOPIC_ESTIMATE_MEASURED_WRENCH,
                m.WrenchStamped(m.Header(rec.header.stamp, wrench_frame), rec.wrench),
            )
        )
        if prediction is not None:
            out.append(
                (
                    TOPIC_ESTIMATE_PREDICTED_MESH,
                    _marker(
                        base,
                        "prediction",
                        m.Marker.TRIANGLE_LIST,
                        mesh(prediction.sdf, "prediction"),
                        _PREDICTED_COLOR,
                    ),
                )
            )
            f = prediction.wrench.detach().cpu().numpy().astype(float)
            out.append(
                (
                    TOPIC_ESTIMATE_PREDICTED_WRENCH,
                    m.WrenchStamped(m.Header(rec.header.stamp, wrench_frame), m.Wrench.from_array(f)),
                )
            )
        line = np.zeros((0, 3))
        if self.surface == "table" and pose.shape == (7,):
            cluster = contact_cluster_from_sdf(
                estimate.sdf,
                pose,
                norm,
                tolerance=cfg.contact_tolerance,
                spacing=cfg.contact_spacing,
                table_height=cfg.table_height,
            )
            if not cluster.empty:
                line = contact_line(cluster.points)
        out.append(
            (
                TOPIC_ESTIMATE_CONTACT_LINE,
                _marker(base, "contact_line", m.Marker.LINE_LIST, line, _LINE_COLOR, scale=0.003),
            )
        )
        particles = estimate.particles.detach().double().cpu().numpy()
        std = particles.std(axis=0) if particles.shape[0] > 1 else np.zeros(particles.shape[1])
        w = estimate.weights.detach().double().cpu().numpy()
        status = m.EstimateStatus(
            base,
            int(rec.episode),
            int(rec.step),
            0.0,  # latency_s: set by the estimator when the messages go out
            filter_s,
            float(math.sqrt(float(np.mean(std**2)))) if std.size else 0.0,
            std,
            float(1.0 / max(float(np.sum(w**2)), 1e-300)),
            float(estimate.loss.detach().min()),
            int(particles.shape[0]),
            0,
            prediction is not None,
            line.shape[0] > 0,
        )
        out.append((TOPIC_ESTIMATE_STATUS, status))
        return LiveOutput(int(rec.step), out, filter_s, prediction is not None, line.shape[0] > 0, notes)


@dataclass
class EpisodeLiveStats:
    """What the estimator did in one episode (recorded in the episode's ``live`` metadata)."""

    episode: int
    submitted: int = 0
    processed: int = 0
    skipped: int = 0
    failed: int = 0
    latency_s: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)

    def metadata(self, run_dir: Path) -> dict[str, str]:
        lat = self.latency_s
        return {
            "run": str(run_dir),
            "submitted_steps": str(self.submitted),
            "estimated_steps": str(self.processed),
            "live_skipped_steps": str(self.skipped),
            "failed_steps": str(self.failed),
            "latency_mean_s": repr(float(np.mean(lat))) if lat else "",
            "latency_max_s": repr(float(np.max(lat))) if lat else "",
            "errors": "; ".join(self.errors[:5]),
        }


class LiveEstimator:
    """A :class:`LiveFilter` on a background thread; :meth:`submit` never blocks (module doc).

    ``sinks`` get every message (``sink(episode, topic, msg, stamp_ns)``) on the estimator's thread; an
    exception in a sink is counted and reported, never raised into the protocol. ``say`` reports problems.
    ``torch_threads``: PyTorch's intra-op threads while the estimator runs (1 by default, so the protocol,
    the recorder and the devices keep the other cores; PyTorch's setting is process-wide, restored by
    :meth:`close`); ``None`` leaves it alone.
    """

    def __init__(
        self,
        run: LiveRun,
        sinks: Sequence[Sink],
        *,
        surface: str | None = "table",
        say: Callable[[str], None] = print,
        torch_threads: int | None = 1,
    ) -> None:
        self.run = run
        self.sinks = list(sinks)
        self.say = say
        self._torch_threads = torch_threads
        self._cond = threading.Condition()
        self._pending: tuple[m.StepRecord, float] | None = None
        self._busy = False
        self._episode: int | None = None
        self._stats: EpisodeLiveStats | None = None
        self._surface = surface
        self._filter: LiveFilter | None = None
        self._reset = True
        self._stop = False
        self._threads_before = torch.get_num_threads()  # process-wide: restored by close()
        self._thread = threading.Thread(target=self._run, name="live-estimator", daemon=True)
        self._thread.start()

    # -- caller side (the protocol's thread) --
    def start_episode(self, episode: int, surface: str | None = None) -> None:
        """A new episode: the filter is reset before its first step."""
        with self._cond:
            self._episode = episode
            self._stats = EpisodeLiveStats(episode)
            self._pending = None
            if surface is not None:
                self._surface = surface
            self._reset = True

    def submit(self, rec: m.StepRecord) -> None:
        """Hand over a step; returns at once. A step still waiting is replaced (counted as skipped)."""
        with self._cond:
            if self._stats is None:
                return
            self._stats.submitted += 1
            if self._pending is not None:
                self._stats.skipped += 1
            self._pending = (rec, time.perf_counter())
            self._cond.notify_all()

    @property
    def skipped(self) -> int:
        """Steps of the current episode skipped so far."""
        return self._stats.skipped if self._stats is not None else 0

    def finish_episode(self, timeout_s: float = 120.0) -> EpisodeLiveStats:
        """Wait until the last submitted step is processed (up to ``timeout_s``: a step still waiting then is
        counted as skipped), and end the episode: later messages of it are refused by the sinks."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while (self._pending is not None or self._busy) and self._thread.is_alive():
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(min(left, 1.0))
            stats = self._stats or EpisodeLiveStats(-1)
            if self._pending is not None:
                stats.skipped += 1
                self._pending = None
            if self._busy:
                stats.errors.append(f"the last step was still being estimated after {timeout_s:.0f} s")
            self._stats = None
            self._episode = None
        return stats

    def close(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        self._thread.join(60)
        if self._torch_threads is not None:
            torch.set_num_threads(self._threads_before)

    def __enter__(self) -> LiveEstimator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the estimator's thread --
    def _run(self) -> None:
        if self._torch_threads is not None:
            torch.set_num_threads(self._torch_threads)  # the protocol and recorder keep the other cores
        try:  # built here, before the first step arrives: the engine's set-up is not a step's latency
            self._filter = LiveFilter(self.run, self._surface)
        except Exception as err:
            self.say(f"live: the filter could not be built ({type(err).__name__}: {err}); retrying per step")
        while True:
            with self._cond:
                while self._pending is None and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                assert self._pending is not None
                rec, t_submit = self._pending
                self._pending = None
                self._busy = True
                episode, stats, reset, surface = self._episode, self._stats, self._reset, self._surface
                self._reset = False
            try:
                self._process(rec, t_submit, episode, stats, reset, surface)
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()

    def _process(
        self,
        rec: m.StepRecord,
        t_submit: float,
        episode: int | None,
        stats: EpisodeLiveStats | None,
        reset: bool,
        surface: str | None,
    ) -> None:
        if episode is None or stats is None:
            return
        try:
            if self._filter is None:
                self._filter = LiveFilter(self.run, surface)
            elif reset:
                self._filter.reset(surface)
            result = self._filter.step(rec)
        except Exception as err:
            stats.failed += 1
            text = f"step {rec.step}: {type(err).__name__}: {err}"
            stats.errors.append(text)
            if stats.failed == 1:
                self.say(f"live: episode {episode} {text} (the protocol goes on; later failures are counted)")
            if self._filter is not None:
                self._filter.reset()
            return
        stamp = rec.header.stamp.to_ns()
        for topic, msg in result.messages:
            if isinstance(msg, m.EstimateStatus):
                msg.latency_s = time.perf_counter() - t_submit
                msg.skipped_steps = stats.skipped
            for sink in self.sinks:
                try:
                    sink(episode, topic, msg, stamp)
                except Exception as err:
                    stats.errors.append(f"sink {topic}: {type(err).__name__}: {err}")
        stats.processed += 1
        stats.latency_s.append(time.perf_counter() - t_submit)
        for note in result.notes:
            if len(stats.errors) < 20:
                stats.errors.append(f"step {rec.step} {note}")
