"""Particle-filter state estimation and prediction with a trained VIRDO++ model (paper Alg. 1 and 2).

Each particle is a contact latent ``c`` (``l_c`` numbers). One filter step at time ``t``::

    C_t   = Refine(P_t, C_hat_t, f_t, p_t)         gradient descent on L_geo with the visible cloud P_t
    w_t   = exp(-gamma * ||f_hat_t^i - f_t||)        f_hat_t^i: particle i's wrench predicted at t-1
    C_bar = Resample(w_t, C_t)                       beta*n explorers ~ N(0, prior_std^2), the rest by w_t
    Z_t   = F(f_t, C_bar, p_t)                       force module, measured wrench and pose
    (f_hat_{t+1}^i, c_hat_{t+1}^i) = A(alpha, Z_t, a_t);  c_hat += N(0, noise_std^2)

:meth:`ParticleFilter.estimate` does the first three lines with the measurement of step ``t`` (cloud, wrench,
pose); :meth:`ParticleFilter.predict` the last two with the action ``a_t`` only, and returns the prediction
of step ``t + 1`` (geometry and wrench) made from the state at ``t``; :meth:`ParticleFilter.run` alternates
them over a trajectory.

**Readings of the paper** (each a :class:`FilterConfig` field):

- ``N(0, 0.01)`` (initial particles, explorers, propagation noise) is read as *standard deviation* 0.01:
  the training's contact latents are initialised with std 0.01 (``VirdoConfig.contact_init_std``) and this
  prior should match them. ``prior_std`` / ``noise_std`` change it.
- ``|f_hat - f|`` is the Euclidean norm of the 6-D wrench error (N and N*m together, as L_pred).
- At ``t = 0`` no particle has a wrench prediction yet: the weights are uniform (resampling then only
  mixes in explorers).
- Resampling is multinomial (each exploitation particle an independent draw proportional to the weights);
  ``round(explore * n)`` particles are explorers (the paper's beta, default 25 %).
- The point estimate (``estimator``): ``"min_loss"`` (default) is the refined particle with the smallest
  L_geo, i.e. the best fit to the measured cloud; ``"max_weight"`` the particle with the best wrench
  agreement; ``"weighted_mean"`` the weighted mean of the refined particles. The estimate's geometry is
  ``SDF(x) = O(x + D(x | Psi_d(z_t, alpha)))`` with ``z_t = F(f_t, c_t, p_t)`` and the *measured* ``f_t``.
- The prediction of step ``t + 1`` propagates the point estimate without noise: ``(f_hat, c_hat) =
  A(alpha, F(f_t, c_t, p_t), a_t)``; its geometry uses ``z = F(f_hat_{t+1}, c_hat_{t+1}, p_{t+1})`` with the
  pose after the action (:func:`apply_action`, or the recorded next pose, which is the same kinematic
  quantity and no measurement of the object).

The Refine step itself (L_geo, Adam on the particles, the batched engine that runs it fast) is
:mod:`virdo.refine`; this module is the filter's logic around it. The filter tells Refine which particles
are *warm* (:attr:`ParticleFilter.warm`: resampled at the step before, so already refined once; the
explorers and every particle at ``t = 0`` are cold): with ``RefineConfig.warm_epochs`` (as in
``RefineConfig.fast()``, what live estimation runs) they take fewer epochs or none, and with
``RefineConfig.explorer_epochs`` the explorers beside them fewer than ``epochs``.

**Unseen objects** (paper sec. 4.5.1): :func:`infer_object_code` fits a new object code by gradient descent on
L_nominal (Eq. 1 and its regularizers) with the object module frozen, from ``alpha ~ N(0, 0.01^2)``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torch import Tensor

from virdo.data import StepData, TrajectoryData
from virdo.losses import (
    LossOptions,
    LossWeights,
    clamped_sdf_error,
    code_regularizer,
    hyper_regularizer,
    normal_alignment,
)
from virdo.model import Virdo
from virdo.refine import FilterError, RefineConfig, RefineEngine, RefineResult, _as_tensor, refine

__all__ = [
    "DeformedSDF",
    "Estimate",
    "FilterConfig",
    "FilterError",
    "FilterStep",
    "NominalSDF",
    "ObjectCodeResult",
    "ParticleFilter",
    "Prediction",
    "RefineConfig",
    "RefineEngine",
    "RefineResult",
    "apply_action",
    "infer_object_code",
    "particle_weights",
    "refine",
    "resample",
]


@dataclass(frozen=True)
class FilterConfig:
    """The particle filter (module doc): ``particles`` n, ``gamma``, ``explore`` beta, prior and noise std."""

    particles: int = 40
    gamma: float = 0.7
    explore: float = 0.25
    prior_std: float = 0.01
    noise_std: float = 0.01
    estimator: Literal["min_loss", "max_weight", "weighted_mean"] = "min_loss"
    refine: RefineConfig = field(default_factory=RefineConfig)

    def __post_init__(self) -> None:
        if isinstance(self.particles, bool) or not isinstance(self.particles, int) or self.particles < 1:
            raise FilterError(f"FilterConfig.particles must be an integer >= 1, got {self.particles!r}")
        for name in ("gamma", "prior_std", "noise_std"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
                raise FilterError(f"FilterConfig.{name} must be a finite number >= 0, got {v!r}")
        if not isinstance(self.explore, int | float) or not 0.0 <= self.explore <= 1.0:
            raise FilterError(f"FilterConfig.explore must be in [0, 1] (0.25 = 25 %), got {self.explore!r}")
        if self.estimator not in ("min_loss", "max_weight", "weighted_mean"):
            raise FilterError(
                "FilterConfig.estimator must be min_loss, max_weight or weighted_mean, "
                f"got {self.estimator!r}"
            )
        if not isinstance(self.refine, RefineConfig):
            raise FilterError(f"FilterConfig.refine must be a RefineConfig, got {type(self.refine).__name__}")

    def with_overrides(self, **overrides: Any) -> FilterConfig:
        """A copy with fields replaced; ``refine`` may be a dict of :class:`RefineConfig` fields."""
        known = {f.name for f in fields(self)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise FilterError(f"unknown FilterConfig field(s) {unknown}; known: {sorted(known)}")
        if isinstance(overrides.get("refine"), dict):
            rk = {f.name for f in fields(RefineConfig)}
            bad = sorted(set(overrides["refine"]) - rk)
            if bad:
                raise FilterError(f"unknown RefineConfig field(s) {bad}; known: {sorted(rk)}")
            overrides["refine"] = replace(self.refine, **overrides["refine"])
        return replace(self, **overrides)


# ------------------------------------------------------------------------------------------------------------
# SDF callables
# ------------------------------------------------------------------------------------------------------------


class NominalSDF:
    """The undeformed shape ``O(x | Psi_o(alpha))`` as ``(K, 3) -> (K,)``: the rigid-body baseline.

    O's generated weights are computed on first use, once (:attr:`object_params`)."""

    def __init__(self, model: Virdo, alpha: Tensor) -> None:
        self.model = model
        self.alpha = alpha.detach().reshape(1, -1)
        self._op: dict[str, Tensor] | None = None

    @property
    def object_params(self) -> dict[str, Tensor]:
        """Psi_o(alpha): O's weights and biases."""
        if self._op is None:
            with torch.no_grad():
                self._op = self.model.object_params(self.alpha)
        return self._op

    def __call__(self, x: Tensor) -> Tensor:
        return self.model.object_sdf(x.reshape(1, -1, 3), self.alpha, self.object_params)[0]


class DeformedSDF:
    """``SDF(x) = O(x + D(x | Psi_d(z, alpha)))`` as a callable ``(K, 3) -> (K,)`` (float32, the exact path).

    The generated weights of D are computed on first use, once; O's come from ``nominal`` (the object's
    :class:`NominalSDF`, shared by every estimate and prediction of a filter; its own by default). A filter
    step that is not meshed or queried never generates them (~10 ms of hyper-network products at the
    paper's sizes).
    """

    def __init__(self, model: Virdo, alpha: Tensor, z: Tensor, nominal: NominalSDF | None = None) -> None:
        self.model = model
        self.alpha = alpha.detach().reshape(1, -1)
        self.z = z.detach().reshape(1, -1)
        self.nominal = nominal if nominal is not None else NominalSDF(model, self.alpha)
        self._dp: dict[str, Tensor] | None = None

    @property
    def deform_params(self) -> dict[str, Tensor]:
        """Psi_d(z, alpha): D's weights and biases."""
        if self._dp is None:
            with torch.no_grad():
                self._dp = self.model.deform_params(self.alpha, self.z)
        return self._dp

    def __call__(self, x: Tensor) -> Tensor:
        op = self.nominal.object_params
        s, _ = self.model.deformed_sdf(x.reshape(1, -1, 3), self.alpha, self.z, op, self.deform_params)
        return s[0]

    def deformation(self, x: Tensor) -> Tensor:
        """``D(x)``: ``(K, 3) -> (K, 3)``."""
        return self.model.deformation(x.reshape(1, -1, 3), self.alpha, self.z, self.deform_params)[0]


# ------------------------------------------------------------------------------------------------------------
# Weights, resampling, poses
# ------------------------------------------------------------------------------------------------------------


def particle_weights(
    predicted: Tensor | None, measured: Tensor, gamma: float, n: int | None = None
) -> Tensor:
    """Normalized ``exp(-gamma * ||f_hat^i - f||)`` over particles: ``predicted (n, 6)``, ``measured (6,)``.

    ``predicted=None`` (no prediction yet, t = 0) gives uniform weights over ``n`` particles.
    """
    if predicted is None:
        if n is None or n < 1:
            raise FilterError("uniform weights need the particle count n >= 1")
        return torch.full((n,), 1.0 / n, device=measured.device)
    if predicted.dim() != 2 or predicted.shape[1] != 6 or measured.shape != (6,):
        raise FilterError(
            f"weights need predicted (n, 6) and measured (6,), got {tuple(predicted.shape)}, "
            f"{tuple(measured.shape)}"
        )
    err = (predicted - measured[None]).norm(dim=1)
    return torch.softmax(-gamma * err, dim=0)  # = exp(-gamma err) / sum, computed stably


def resample(
    particles: Tensor, weights: Tensor, explore: float, prior_std: float, rng: np.random.Generator
) -> tuple[Tensor, Tensor]:
    """Paper Alg. 2: ``round(explore * n)`` explorers ~ N(0, prior_std^2), the rest drawn with ``weights``.

    Returns ``(new particles (n, l_c), source index (n,))``; explorers have index -1 and come first.
    """
    n, lc = particles.shape
    if weights.shape != (n,):
        raise FilterError(f"weights must be ({n},), got {tuple(weights.shape)}")
    wn = weights.detach().double().cpu().numpy()
    if not np.isfinite(wn).all() or (wn < 0).any() or wn.sum() <= 0:
        raise FilterError("resampling weights must be finite, >= 0 and not all zero")
    k = round(explore * n)
    explorers = torch.from_numpy(rng.normal(0.0, prior_std, size=(k, lc)).astype(np.float32))
    src = rng.choice(n, size=n - k, replace=True, p=wn / wn.sum())
    kept = particles[torch.from_numpy(src).to(particles.device)]
    out = torch.cat([explorers.to(particles.device), kept])
    return out, torch.from_numpy(np.concatenate([np.full(k, -1), src]).astype(np.int64))


def apply_action(pose: Any, action: Any) -> np.ndarray:
    """The wrist pose after action ``a``, in the recorded convention (``protocols.base.apply_action``).

    ``pose`` ``(7,)`` position + quaternion (x, y, z, w), ``action`` ``(6,)`` translation (m, base frame) +
    roll, pitch, yaw (rad) about the base axes at the wrist: ``R_new = Rz(yaw) Ry(pitch) Rx(roll) R``. A
    ``(3,)`` pose with a ``(3,)`` action is a translation.
    """
    p = np.asarray(pose.detach().cpu() if isinstance(pose, Tensor) else pose, dtype=np.float64).reshape(-1)
    a = np.asarray(action.detach().cpu() if isinstance(action, Tensor) else action, dtype=np.float64)
    a = a.reshape(-1)
    if p.shape == (3,) and a.shape[0] >= 3:
        return p + a[:3]
    if p.shape != (7,) or a.shape not in ((3,), (6,)):
        raise FilterError(
            f"apply_action needs a (7,) or (3,) pose and a (6,) or (3,) action, got {p.shape}, {a.shape}"
        )
    out = p.copy()
    out[:3] += a[:3]
    if a.shape[0] == 6:
        r = Rotation.from_euler("xyz", a[3:6]) * Rotation.from_quat(p[3:])
        q = r.as_quat()
        out[3:] = q if q[3] >= 0 else -q
    return out


# ------------------------------------------------------------------------------------------------------------
# The filter
# ------------------------------------------------------------------------------------------------------------


@dataclass
class Estimate:
    """The state estimate at step ``t`` (from the measurement at ``t``).

    Attributes:
        step: t (0 for the first estimate of a run).
        contact: ``(l_c,)`` the point estimate c_t (``FilterConfig.estimator``).
        force_code: ``(dz,)`` z_t = F(f_t, c_t, p_t).
        particles: ``(n, l_c)`` the refined particles C_t (before resampling).
        weights: ``(n,)`` normalized weights w_t.
        loss: ``(n,)`` L_geo of each particle (last refine epoch).
        particle_wrench: ``(n, 6)`` f_hat_t^i that weighted the particles (``None`` at t = 0).
        wrench_hat: ``(6,)`` the wrench predicted for this step at t - 1 (``None`` at t = 0).
        wrench: ``(6,)`` the measured f_t. pose: ``(pose_dim,)`` p_t.
        index: the chosen particle (``None`` for ``weighted_mean``).
        sdf: the estimated geometry, ``(K, 3) -> (K,)`` (:class:`DeformedSDF`).
        seconds: wall time of this estimate (refine, weights, resampling).
    """

    step: int
    contact: Tensor
    force_code: Tensor
    particles: Tensor
    weights: Tensor
    loss: Tensor
    particle_wrench: Tensor | None
    wrench_hat: Tensor | None
    wrench: Tensor
    pose: Tensor
    index: int | None
    sdf: DeformedSDF
    seconds: float


@dataclass
class Prediction:
    """The prediction of step ``t + 1`` from the state at ``t`` and the action ``a_t`` only.

    Attributes:
        step: t + 1.
        contact: ``(l_c,)`` c_hat_{t+1} (from the point estimate, no noise).
        wrench: ``(6,)`` f_hat_{t+1} (N, N*m).
        force_code: ``(dz,)`` F(f_hat_{t+1}, c_hat_{t+1}, p_{t+1}).
        pose: ``(pose_dim,)`` p_{t+1}, the pose after the action.
        particles: ``(n, l_c)`` the propagated particles with noise (the next step's prior C_hat_{t+1}).
        particle_wrench: ``(n, 6)`` their predicted wrenches (the next step's f_hat^i).
        sdf: the predicted geometry (:class:`DeformedSDF`).
    """

    step: int
    contact: Tensor
    wrench: Tensor
    force_code: Tensor
    pose: Tensor
    particles: Tensor
    particle_wrench: Tensor
    sdf: DeformedSDF


@dataclass
class FilterStep:
    """One step of :meth:`ParticleFilter.run`: estimate at t, prediction of t + 1 (None at the last step)."""

    estimate: Estimate
    prediction: Prediction | None


class ParticleFilter:
    """Paper Alg. 1 for one object (module doc).

    Args:
        model: a trained :class:`~virdo.model.Virdo` (put in eval mode; its parameters are not changed).
        alpha: the object code ``(d,)``, or the index of a training object.
        nominal: the object's nominal surface points ``(K, 3)`` (normalized) for the correspondence term;
            ``None`` leaves that term out of Refine.
        config: :class:`FilterConfig`.
        seed: seeds every random draw (particles, resampling, noise, cloud subsampling).
    """

    def __init__(
        self,
        model: Virdo,
        alpha: int | Tensor,
        nominal: Any | None = None,
        config: FilterConfig | None = None,
        seed: int = 0,
    ) -> None:
        self.model = model.eval()
        self.config = config or FilterConfig()
        self.device = next(model.parameters()).device
        if isinstance(alpha, int | np.integer) and not isinstance(alpha, bool):
            a = model.object_code(int(alpha)).detach()
        elif isinstance(alpha, Tensor):
            a = alpha.detach().to(self.device, torch.float32).reshape(-1)
        else:
            raise FilterError(f"alpha must be an object index or a (d,) tensor, got {type(alpha).__name__}")
        if a.shape != (model.cfg.object_code_dim,):
            raise FilterError(f"alpha must have {model.cfg.object_code_dim} values, got {tuple(a.shape)}")
        self.alpha = a
        self.rng = np.random.default_rng(seed)
        self.engine = RefineEngine(model, a, nominal, self.config.refine, self.rng)
        #: the object's undeformed shape; its O weights are shared by every estimate's and prediction's SDF
        self.nominal_sdf = NominalSDF(model, a)
        self.reset()

    def reset(self) -> None:
        """Forget the state: particles back to the prior N(0, prior_std^2), no wrench prediction."""
        n, lc = self.config.particles, self.model.cfg.contact_dim
        self.particles = torch.from_numpy(
            self.rng.normal(0.0, self.config.prior_std, size=(n, lc)).astype(np.float32)
        ).to(self.device)
        self.particle_wrench: Tensor | None = None
        self.wrench_hat: Tensor | None = None
        self.t = 0
        self._resampled: Tensor | None = None
        self._last: Estimate | None = None
        #: which particles were refined at the previous step (resampled, not explorers): ``None`` at t = 0
        self.warm: Tensor | None = None
        self._resampled_warm: Tensor | None = None

    def _sdf(self, z: Tensor) -> DeformedSDF:
        return DeformedSDF(self.model, self.alpha, z, self.nominal_sdf)

    def estimate(
        self,
        step: StepData | None = None,
        *,
        cloud: Any | None = None,
        normals: Any | None = None,
        wrench: Any | None = None,
        pose: Any | None = None,
    ) -> Estimate:
        """Refine, weight and resample with the measurement at t: a :class:`StepData` or the four arrays.

        ``cloud``/``normals`` (the visible, possibly occluded cloud) override the step's when given.
        """
        if self._resampled is not None:
            raise FilterError(
                "estimate() was called twice without predict(action) in between; the filter needs the action "
                "that led to the next measurement (or reset())"
            )
        if step is not None:
            cloud = step.cloud if cloud is None else cloud
            normals = step.normals if normals is None else normals
            wrench = step.wrench if wrench is None else wrench
            pose = step.pose if pose is None else pose
        if cloud is None or normals is None or wrench is None or pose is None:
            raise FilterError("estimate() needs a StepData or all of cloud, normals, wrench and pose")
        t0 = time.perf_counter()
        cfg = self.config
        model = self.model
        dev = self.device
        f = _as_tensor(wrench, dev, "wrench", (6,))
        p = _as_tensor(pose, dev, "pose", (model.cfg.pose_dim,))
        res = self.engine.refine(self.particles, f, p, cloud, normals, warm=self.warm)
        c_ref = res.particles
        n = c_ref.shape[0]
        w = particle_weights(self.particle_wrench, f, cfg.gamma, n)
        if cfg.estimator == "min_loss":
            idx: int | None = int(torch.argmin(res.loss))
            c_hat = c_ref[idx]
        elif cfg.estimator == "max_weight":
            idx = int(torch.argmax(w))
            c_hat = c_ref[idx]
        else:
            idx = None
            c_hat = (w[:, None] * c_ref).sum(dim=0)
        with torch.no_grad():
            z = model.force_code(f[None], c_hat[None], p[None])[0]
        self._resampled, src = resample(c_ref, w, cfg.explore, cfg.prior_std, self.rng)
        self._resampled_warm = src >= 0
        est = Estimate(
            step=self.t,
            contact=c_hat.detach(),
            force_code=z,
            particles=c_ref,
            weights=w,
            loss=res.loss,
            particle_wrench=self.particle_wrench,
            wrench_hat=self.wrench_hat,
            wrench=f,
            pose=p,
            index=idx,
            sdf=self._sdf(z),
            seconds=time.perf_counter() - t0,
        )
        self._last = est
        return est

    def predict(self, action: Any, next_pose: Any | None = None) -> Prediction:
        """Propagate through F and A with the action ``a_t``; predict step ``t + 1`` (module doc).

        ``next_pose`` (p_{t+1}) defaults to :func:`apply_action` of the estimate's pose and ``action``.
        """
        if self._last is None or self._resampled is None:
            raise FilterError("predict() needs an estimate() first (the state at t)")
        model = self.model
        dev = self.device
        cfg = self.config
        a = _as_tensor(action, dev, "action", (model.cfg.action_dim,))
        est = self._last
        if next_pose is None:
            next_pose = apply_action(est.pose.cpu().numpy(), a.cpu().numpy())
        p1 = _as_tensor(next_pose, dev, "next_pose", (model.cfg.pose_dim,))
        n = self._resampled.shape[0]
        alpha = self.alpha[None]
        with torch.no_grad():
            zs = model.force_code(
                est.wrench[None].expand(n, 6), self._resampled, est.pose[None].expand(n, -1)
            )
            f_next, c_next = model.predict(alpha.expand(n, -1), zs, a[None].expand(n, -1))
            noise = self.rng.normal(0.0, cfg.noise_std, size=tuple(c_next.shape)).astype(np.float32)
            c_next = c_next + torch.from_numpy(noise).to(dev)
            f1, c1 = model.predict(alpha, est.force_code[None], a[None])
            z1 = model.force_code(f1, c1, p1[None])[0]
        self.particles = c_next
        self.warm = self._resampled_warm
        self.particle_wrench = f_next
        self.wrench_hat = f1[0]
        self.t += 1
        self._resampled = None
        return Prediction(
            step=self.t,
            contact=c1[0],
            wrench=f1[0],
            force_code=z1,
            pose=p1,
            particles=c_next,
            particle_wrench=f_next,
            sdf=self._sdf(z1),
        )

    def run(
        self,
        trajectory: TrajectoryData | Sequence[StepData],
        visible: Callable[[StepData], tuple[Any, Any]] | None = None,
        *,
        progress: Callable[[int, int], None] | None = None,
    ) -> list[FilterStep]:
        """Estimate every step and predict the next one (from ``steps[t + 1].action`` and its pose).

        ``visible(step) -> (cloud, normals)`` gives the cloud the filter sees (e.g. the occluded one);
        default: the step's own cloud. The filter is :meth:`reset` first. ``progress(done, total)`` is called
        after each step.
        """
        steps = list(trajectory.steps if isinstance(trajectory, TrajectoryData) else trajectory)
        if not steps:
            raise FilterError("the trajectory has no steps")
        self.reset()
        out: list[FilterStep] = []
        for t, s in enumerate(steps):
            cloud, normals = visible(s) if visible is not None else (s.cloud, s.normals)
            est = self.estimate(s, cloud=cloud, normals=normals)
            pred = None
            if t + 1 < len(steps):
                nxt = steps[t + 1]
                pred = self.predict(nxt.action, next_pose=nxt.pose)
            out.append(FilterStep(est, pred))
            if progress is not None:
                progress(t + 1, len(steps))
        return out


# ------------------------------------------------------------------------------------------------------------
# Object codes of unseen objects
# ------------------------------------------------------------------------------------------------------------


@dataclass
class ObjectCodeResult:
    """The inferred object code ``alpha (d,)`` and the L_nominal of every step (``losses``)."""

    alpha: Tensor
    losses: list[float]

    @property
    def initial_loss(self) -> float:
        return self.losses[0]

    @property
    def final_loss(self) -> float:
        return self.losses[-1]


def infer_object_code(
    model: Virdo,
    points: Any,
    normals: Any,
    off_points: Any | None = None,
    off_sdf: Any | None = None,
    *,
    steps: int = 500,
    lr: float = 1e-2,
    n_on: int = 2000,
    n_off: int = 4000,
    init_std: float = 0.01,
    near_sigma: float = 0.02,
    seed: int = 0,
    weights: LossWeights | None = None,
    options: LossOptions | None = None,
) -> ObjectCodeResult:
    """Fit the object code of an unseen object to its nominal cloud with the object module frozen.

    Adam on ``alpha`` (initialised ``N(0, init_std^2)``, the paper's N(0, 0.01)) minimizing L_nominal (Eq. 1
    plus lambda_1 ||alpha|| and lambda_2 ||Psi_o(alpha)||, :func:`virdo.losses.nominal_loss`'s terms and
    weights). ``points``/``normals`` ``(Ns, 3)``: the nominal cloud (normalized); ``off_points``/``off_sdf``:
    signed-distance samples, derived from the cloud when not given (as training derives them,
    :func:`virdo.dataset.signed_distance_samples`: half near the surface, half uniform in the box).
    Each step draws ``n_on`` + ``n_off`` of them.
    """
    w = weights or LossWeights()
    opts = options or LossOptions()
    for name, v in (("steps", steps), ("n_on", n_on), ("n_off", n_off)):
        if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name == "n_off" else 1):
            raise FilterError(f"infer_object_code: {name} must be a positive integer, got {v!r}")
    dev = next(model.parameters()).device
    pts = np.asarray(points.detach().cpu() if isinstance(points, Tensor) else points, dtype=np.float32)
    nrm = np.asarray(normals.detach().cpu() if isinstance(normals, Tensor) else normals, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0 or nrm.shape != pts.shape:
        raise FilterError(f"points and normals must both be (Ns, 3), Ns >= 1, got {pts.shape}, {nrm.shape}")
    if not (np.isfinite(pts).all() and np.isfinite(nrm).all()):
        raise FilterError("points or normals contain NaN or infinite values")
    nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-9)
    rng = np.random.default_rng(seed)
    if off_points is None:
        from virdo.dataset import signed_distance_samples

        n_samples = max(n_off * 4, 2)
        off_p, off_s = signed_distance_samples(
            pts.astype(np.float64),
            nrm.astype(np.float64),
            rng,
            n_samples // 2,
            n_samples - n_samples // 2,
            near_sigma,
        )
    else:
        off_p = np.asarray(off_points, dtype=np.float32)
        off_s = np.asarray(off_sdf, dtype=np.float32)
        if off_p.ndim != 2 or off_p.shape[1] != 3 or off_s.shape != (off_p.shape[0],):
            raise FilterError(
                f"off_points (No, 3) and off_sdf (No,) do not match: {off_p.shape}, {off_s.shape}"
            )
    was_training = model.training
    model.eval()
    req = [q.requires_grad for q in model.parameters()]
    for q in model.parameters():
        q.requires_grad_(False)
    gen = torch.Generator().manual_seed(seed)
    alpha = (torch.randn(1, model.cfg.object_code_dim, generator=gen) * init_std).to(dev).requires_grad_(True)
    opt = torch.optim.Adam([alpha], lr=lr)
    losses: list[float] = []
    try:
        for _ in range(steps):
            k = rng.choice(pts.shape[0], n_on, replace=pts.shape[0] < n_on)
            on = torch.from_numpy(pts[k]).to(dev)[None]
            on_n = torch.from_numpy(nrm[k]).to(dev)[None]
            ko = rng.choice(off_p.shape[0], n_off, replace=off_p.shape[0] < n_off) if n_off else None
            with torch.enable_grad():
                params = model.object_params(alpha)
                x = on.clone().requires_grad_(True)
                s_on = model.object_sdf(x, alpha, params)
                (g_on,) = torch.autograd.grad(s_on.sum(), x, create_graph=True)
                if ko is not None:
                    xo = torch.from_numpy(off_p[ko]).to(dev)[None]
                    s_off = model.object_sdf(xo, alpha, params)
                    pred = torch.cat([s_on, s_off], dim=1)
                    target = torch.cat(
                        [torch.zeros_like(s_on), torch.from_numpy(off_s[ko]).to(dev)[None]], dim=1
                    )
                else:
                    pred, target = s_on, torch.zeros_like(s_on)
                loss = (
                    w.sdf * clamped_sdf_error(pred, target, opts.delta, reduction=opts.point_reduction)
                    + w.normal * normal_alignment(g_on, on_n, opts.normal_similarity, opts.point_reduction)
                    + w.latent * code_regularizer(alpha, opts.regularizer)
                    + w.hyper * hyper_regularizer(params, opts.regularizer)
                ).sum()
                opt.zero_grad(set_to_none=True)
                loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            if not math.isfinite(losses[-1]):
                raise FilterError(f"object-code inference diverged (loss {losses[-1]}); lower lr")
    finally:
        for q, r in zip(model.parameters(), req, strict=True):
            q.requires_grad_(r)
        model.train(was_training)
    return ObjectCodeResult(alpha.detach()[0], losses)
