"""VIRDO++ losses (paper Eq. 1-3 and section 3.3), returned as named terms.

Stage 1 (pretraining, :func:`nominal_loss`)::

    L_nominal = w_sdf * L_sdf + lambda_1 L_latent + lambda_2 L_hyper                      (sec. 3.3)
    L_sdf     = sum_{x in Omega} |clamp(O(x), delta) - clamp(s*, delta)|
                + lambda sum_{x in Omega_0} (1 - <grad O(x), n*>)                           (Eq. 1)

Stage 2 (:func:`dynamics_loss`), with Psi_o and alpha frozen::

    L_tot  = sum_{t=t0}^{t0+w} (L_geo_t + lambda_3 L_pred_t + lambda_4 L_reg_t)          (Eq. 2)
    L_geo  = lambda_5 sum_Omega ||D(x)||  +  lambda_6 CD(P + D(P), P*_nominal)
             + lambda_7 sum_Omega_0 (1 - <grad_x O(x + D(x)), n*>)
             + lambda_8 sum_Omega |clip(O(x + D(x)), delta) - clip(s*, delta)|              (Eq. 3)
    L_pred = ||f_{t+1} - f_hat_{t+1}||
    L_reg  = lambda_9 ||z_t|| + lambda_10 ||c_t|| + lambda_11 ||Psi_d(alpha, z_t)||

Horizon (sec. 3.3): c_{t0} is the learned latent of the window's first step; every later step uses the
*predicted* c_hat_t = A(...) of the step before (so the c prediction is trained through L_geo), while the
force module always gets the *measured* wrench f_t, never f_hat_t. ``L_pred_t`` counts where step t+1 exists.

Readings where the paper is ambiguous (each configurable, :class:`LossOptions` or :class:`LossWeights`):

1. **Sums over points (Eq. 1, 3) are means** over the point set (``point_reduction="mean"``). The lambda table
   (lambda_8 = 3e6, lambda_6 = 1e5) matches the original VIRDO code's weights (k_sdf = 6e6, k_cd = 5e4), which
   multiply *means*; with sums over 22000 points lambda_8 would outweigh everything else by ~10^4. Sums over
   objects i (Eq. 1) and over the batch become a mean over the batch's samples: a constant factor on every
   term. The sum over the horizon (Eq. 2) is kept a sum.
2. **||.||_2 in the regularizers (L_latent, L_hyper, L_reg) is the mean of squares** (``regularizer=
   "mean_square"``): the paper says L_nominal is "as in [VIRDO]", whose code regularizes the codes and the
   generated weights by their mean square; a plain L2 norm of ~130k generated weights times lambda = 10 would
   dominate every data term by orders of magnitude. ``"l2"`` gives the literal Euclidean norm.
3. **Eq. 1's first sum runs over Omega = Omega_0 + off-surface points** (on-surface s* = 0). Eq. 1 prints no
   weight on it and the table lists none; taken as 1 it is 50x weaker than the normal term and pretraining
   does not converge (measured on a synthetic paddle, tiny network, 600-1500 Adam steps: nominal Chamfer x1e3
   11.5 with weight 1, 0.70 with 3e6). The default ``LossWeights.sdf = 3e6`` is lambda_8, the weight the same
   clamped-SDF term carries in Eq. 3, and the magnitude of the original code's k_sdf = 6e6; set 1 for the
   literal reading.
4. **<grad O, n*> is the cosine similarity** (``normal_similarity="cosine"``; the original code uses
   ``F.cosine_similarity``): the raw inner product would be minimized by inflating the gradient norm without
   bound. ``"dot"`` gives the literal inner product.
5. **CD in Eq. 3 is one-sided** (``chamfer="one_sided"``): mean over the observed, partial cloud P mapped to
   the nominal frame of the squared distance to the nearest nominal point; a symmetric CD would also pull the
   partial cloud to cover the occluded nominal surface. Distances are squared, as in pytorch3d's
   ``chamfer_distance`` the original code used. ``"symmetric"`` adds the nominal -> P direction.
6. **delta** (not in the table) is 0.3, the original code's clip. Eq. 3's misplaced parenthesis is read as
   ``clip(O(x + D(x)), delta)``. Omega for the SDF regression is every point with a signed distance (cloud
   points with s* = 0 and the off-surface points derived from the scan, including the free space its lines
   of sight carve, :class:`virdo.data.SupervisionConfig`) plus the bounded points of reading 9; Omega for
   the minimum correction also includes the unsupervised points (``off_mask = 0``). ``||D(x)||`` is each
   point's Euclidean norm.
7. **L_pred is the Euclidean norm of the 6-D wrench error** in physical units (N and N*m mixed), as written.
8. **lambda_10 ||c_t|| is measured against the filter's prior** (``contact_prior_std = 0.01``): the term is
   ``mean(c^2) / sigma^2``, the auto-decoder's Gaussian prior c ~ N(0, sigma^2) (DeepSDF's 1/sigma^2 ||z||^2)
   with sigma the std of Alg. 1's N(0, 0.01) (read as std, see :mod:`virdo.filter`). The plain mean square
   with lambda_10 = 10 is ~1e-2 against L_geo's ~1e2-1e3 and has no effect: the learned latents spread with
   std 0.05-0.1 (measured on the synthetic paddles), 5-10 prior stds, where the filter's particles
   (initialised, explored and perturbed with std 0.01) rarely go. The scale of c is arbitrary to F and A
   (their first layer can absorb any factor), so tying it to the prior costs no expressiveness. ``None``
   gives reading 2 unscaled. The same term covers the predicted c_hat of later window steps, so A's
   predictions stay on the prior's scale too.
9. **Unobserved points with a known lower bound** (``WindowBatch.off_lower``, see
   :class:`virdo.data.SupervisionConfig` ``shadow``): the target s* is only known to be >= the bound, so
   they enter the signed distance regression one-sided, ``max(0, clip(lower) - clip(O(x + D(x))))``, in
   the same mean as the supervised points (and with lambda_8).

Terms in the returned dict are *unweighted* (averaged over the batch; stage-2 terms summed over the horizon);
``"total"`` is the weighted sum that is optimized.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

import torch
from torch import Tensor

from virdo.data import NominalBatch, WindowBatch
from virdo.model import HypoParams, Virdo

__all__ = [
    "LossOptions",
    "LossWeights",
    "chamfer_distance",
    "clamped_sdf_error",
    "code_regularizer",
    "dynamics_loss",
    "geo_loss",
    "hyper_regularizer",
    "minimum_correction",
    "nominal_loss",
    "normal_alignment",
    "validation_loss",
    "window_terms",
    "wrench_prediction",
]


@dataclass(frozen=True)
class LossWeights:
    """The paper's training-details table (defaults) plus the weight of Eq. 1's clamped SDF sum (see 3.)."""

    normal: float = 5e1  # lambda: normal alignment in L_sdf (Eq. 1)
    latent: float = 1e1  # lambda_1: L_latent
    hyper: float = 1e1  # lambda_2: L_hyper
    pred: float = 1e4  # lambda_3: L_pred
    reg: float = 1.0  # lambda_4: L_reg
    min_correction: float = 1e2  # lambda_5
    correspondence: float = 1e5  # lambda_6
    normal_aligning: float = 5e1  # lambda_7
    sdf_regression: float = 3e6  # lambda_8
    force_code: float = 1e1  # lambda_9: ||z_t||
    contact: float = 1e1  # lambda_10: ||c_t||
    deform_hyper: float = 1e1  # lambda_11: ||Psi_d(alpha, z_t)||
    sdf: float = 3e6  # weight of Eq. 1's clamped-SDF sum (printed as 1; = lambda_8, see reading 3)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, int | float) or isinstance(v, bool) or not v >= 0 or v == float("inf"):
                raise ValueError(f"LossWeights.{f.name} must be a finite number >= 0, got {v!r}")

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass(frozen=True)
class LossOptions:
    """The readings of the paper's ambiguous points (module docstring, items 1-6)."""

    delta: float = 0.3
    point_reduction: Literal["mean", "sum"] = "mean"
    regularizer: Literal["mean_square", "l2"] = "mean_square"
    normal_similarity: Literal["cosine", "dot"] = "cosine"
    chamfer: Literal["one_sided", "symmetric"] = "one_sided"
    contact_prior_std: float | None = 0.01

    def __post_init__(self) -> None:
        if not self.delta > 0:
            raise ValueError(f"LossOptions.delta must be > 0, got {self.delta!r}")
        v = self.contact_prior_std
        if v is not None and (
            isinstance(v, bool) or not isinstance(v, int | float) or not 0 < v < float("inf")
        ):
            raise ValueError(f"LossOptions.contact_prior_std must be None or a finite number > 0, got {v!r}")
        for name, allowed in (
            ("point_reduction", ("mean", "sum")),
            ("regularizer", ("mean_square", "l2")),
            ("normal_similarity", ("cosine", "dot")),
            ("chamfer", ("one_sided", "symmetric")),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(f"LossOptions.{name} must be one of {allowed}, got {getattr(self, name)!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ------------------------------------------------------------------------------------------------------------
# Building blocks: each returns one value per sample, (B,)
# ------------------------------------------------------------------------------------------------------------


def _reduce(values: Tensor, mask: Tensor | None, reduction: str) -> Tensor:
    """``values (B, N)`` (optionally weighted by ``mask (B, N)``) -> ``(B,)`` mean or sum over points."""
    if mask is None:
        return values.mean(dim=1) if reduction == "mean" else values.sum(dim=1)
    s = (values * mask).sum(dim=1)
    return s / mask.sum(dim=1).clamp_min(1.0) if reduction == "mean" else s


def clamped_sdf_error(
    pred: Tensor, target: Tensor, delta: float, mask: Tensor | None = None, reduction: str = "mean"
) -> Tensor:
    """``|clamp(pred, delta) - clamp(target, delta)|`` over points: ``(B, N)`` -> ``(B,)``."""
    err = (pred.clamp(-delta, delta) - target.clamp(-delta, delta)).abs()
    return _reduce(err, mask, reduction)


def normal_alignment(
    grad: Tensor, normals: Tensor, similarity: str = "cosine", reduction: str = "mean"
) -> Tensor:
    """``1 - <grad, n*>`` over points: ``grad, normals (B, N, 3)`` -> ``(B,)``."""
    if similarity == "cosine":
        sim = torch.nn.functional.cosine_similarity(grad, normals, dim=-1, eps=1e-8)
    else:
        sim = (grad * normals).sum(dim=-1)
    return _reduce(1.0 - sim, None, reduction)


def code_regularizer(code: Tensor, mode: str = "mean_square") -> Tensor:
    """``code (B, k)`` -> ``(B,)``: mean of squares or the Euclidean norm (``k = 0`` gives zeros)."""
    if code.shape[1] == 0:
        return code.new_zeros(code.shape[0])
    if mode == "mean_square":
        return (code * code).mean(dim=1)
    return code.norm(dim=1)


def hyper_regularizer(params: HypoParams, mode: str = "mean_square") -> Tensor:
    """Generated weights ``name -> (B, *shape)`` -> ``(B,)``: mean of squares over all, or the L2 norm."""
    sq = sum(p.pow(2).flatten(1).sum(dim=1) for p in params.values())
    if mode == "mean_square":
        return sq / sum(p[0].numel() for p in params.values())
    return torch.sqrt(sq + 1e-12)


def minimum_correction(dx: Tensor, mask: Tensor | None = None, reduction: str = "mean") -> Tensor:
    """``||D(x)||`` per point: ``dx (B, N, 3)`` -> ``(B,)``."""
    return _reduce(dx.norm(dim=-1), mask, reduction)


def _nearest_sq(a: Tensor, b: Tensor, chunk: int = 4096) -> Tensor:
    """Squared distance from each point of ``a (B, N, 3)`` to its nearest in ``b (B, M, 3)``: ``(B, N)``.

    The nearest neighbour is searched without autograd (chunked, so memory stays O(chunk * M)); the distance
    to it is recomputed with autograd, so gradients flow to both ``a`` and ``b``.
    """
    with torch.no_grad():
        idx = torch.cat(
            [
                torch.cdist(a[:, i : i + chunk].detach(), b.detach()).argmin(dim=2)
                for i in range(0, a.shape[1], chunk)
            ],
            dim=1,
        )
    nearest = torch.gather(b, 1, idx.unsqueeze(-1).expand(-1, -1, 3))
    return (a - nearest).pow(2).sum(dim=-1)


def chamfer_distance(a: Tensor, b: Tensor, mode: str = "symmetric") -> Tensor:
    """Chamfer distance with squared distances: ``a (B, N, 3)``, ``b (B, M, 3)`` -> ``(B,)``.

    ``one_sided``: mean over ``a`` of the squared distance to the nearest point of ``b``. ``symmetric``: that
    plus the same from ``b`` to ``a`` (pytorch3d's ``chamfer_distance`` definition).
    """
    d = _nearest_sq(a, b).mean(dim=1)
    if mode == "symmetric":
        d = d + _nearest_sq(b, a).mean(dim=1)
    return d


def wrench_prediction(pred: Tensor, target: Tensor) -> Tensor:
    """``||f - f_hat||`` (Euclidean over the 6 components): ``(B, 6)`` -> ``(B,)``."""
    return (pred - target).norm(dim=-1)


def _with_input_gradient(fn: Any, points: Tensor) -> tuple[Tensor, ...]:
    """``fn(x)`` -> ``(sdf, *rest)`` evaluated at ``points`` plus ``grad_x sdf`` appended.

    The gradient is always computed (also under ``torch.no_grad()``, e.g. for evaluation); it keeps its own
    graph (``create_graph``) only when the caller records gradients, so the normal terms can be trained.
    """
    record = torch.is_grad_enabled()
    with torch.enable_grad():
        x = points.detach().requires_grad_(True)
        out = fn(x)
        out = out if isinstance(out, tuple) else (out,)
        (g,) = torch.autograd.grad(out[0].sum(), x, create_graph=record)
    if not record:
        out = tuple(o.detach() for o in out)
    return (*out, g)


def deformed_sdf_with_gradient(
    model: Virdo,
    points: Tensor,
    alpha: Tensor,
    z: Tensor,
    object_params: HypoParams,
    deform_params: HypoParams,
) -> tuple[Tensor, Tensor, Tensor]:
    """``SDF(x) = O(x + D(x))``, ``D(x)`` and ``grad_x SDF`` at ``points (B, N, 3)``, for a *frozen* O.

    ``grad_x SDF = (I + J_D(x))^T grad O(x')`` with ``x' = x + D(x)``. O is a ReLU network, so ``grad O``
    is piecewise constant in ``x'`` and its own derivative is zero almost everywhere: the normal term's
    gradient reaches the trainable weights only through D's Jacobian. So ``grad O(x')`` is computed once
    without a graph and ``J_D^T grad O`` as a vector-Jacobian product through D with one; the values and
    the gradients are those of the full double backward through O (the same numbers up to rounding; tested)
    at a fraction of its cost. Like :func:`_with_input_gradient`, the gradient keeps a graph only when the
    caller records gradients.
    """
    record = torch.is_grad_enabled()
    with torch.enable_grad():
        x = points.detach().requires_grad_(True)
        dx = model.deformation(x, alpha, z, deform_params)
        xp = x + dx
        s = model.object_sdf(xp, alpha, object_params)
        (g_o,) = torch.autograd.grad(s.sum(), xp, retain_graph=True)
        (jt,) = torch.autograd.grad(dx, x, grad_outputs=g_o, create_graph=record, retain_graph=record)
        g = g_o + jt
    if not record:
        s, dx, g = s.detach(), dx.detach(), g.detach()
    return s, dx, g


# ------------------------------------------------------------------------------------------------------------
# Stage 1
# ------------------------------------------------------------------------------------------------------------


def nominal_loss(
    model: Virdo, batch: NominalBatch, weights: LossWeights, options: LossOptions
) -> dict[str, Tensor]:
    """L_nominal on a stage-1 batch (Eq. 1). Terms: ``sdf``, ``normal``, ``latent``, ``hyper``, ``total``."""
    red = options.point_reduction
    alpha = model.object_codes(batch.object_index)
    params = model.object_params(alpha)
    s_on, g_on = _with_input_gradient(lambda x: model.object_sdf(x, alpha, params), batch.on_points)
    s_off = model.object_sdf(batch.off_points, alpha, params)
    pred = torch.cat([s_on, s_off], dim=1)
    target = torch.cat([torch.zeros_like(s_on), batch.off_sdf], dim=1)
    terms = {
        "sdf": clamped_sdf_error(pred, target, options.delta, reduction=red),
        "normal": normal_alignment(g_on, batch.on_normals, options.normal_similarity, red),
        "latent": code_regularizer(alpha, options.regularizer),
        "hyper": hyper_regularizer(params, options.regularizer),
    }
    terms = {k: v.mean() for k, v in terms.items()}
    terms["total"] = (
        weights.sdf * terms["sdf"]
        + weights.normal * terms["normal"]
        + weights.latent * terms["latent"]
        + weights.hyper * terms["hyper"]
    )
    return terms


# ------------------------------------------------------------------------------------------------------------
# Stage 2
# ------------------------------------------------------------------------------------------------------------


def _sdf_regression(
    s_on: Tensor,
    s_off: Tensor,
    target: Tensor,
    mask: Tensor,
    lower: Tensor | None,
    delta: float,
    reduction: str,
) -> Tensor:
    """Eq. 3's clipped SDF regression (B,): cloud points (s* = 0) and supervised off-surface points (``mask``)
    with ``|clip(s) - clip(s*)|``; unsupervised points with a finite lower bound (``lower``, reading 9) with
    the one-sided ``max(0, clip(lower) - clip(s))``. One mean over all these points."""
    pred = torch.cat([s_on, s_off], dim=1)
    full_target = torch.cat([torch.zeros_like(s_on), target], dim=1)
    weight = torch.cat([torch.ones_like(s_on), mask], dim=1)
    err = (pred.clamp(-delta, delta) - full_target.clamp(-delta, delta)).abs() * weight
    if lower is not None:
        bounded = torch.isfinite(lower) & (mask == 0)
        lo = torch.where(bounded, lower, torch.zeros_like(lower)).clamp(-delta, delta)
        hinge = torch.relu(lo - s_off.clamp(-delta, delta)) * bounded
        err = err + torch.cat([torch.zeros_like(s_on), hinge], dim=1)
        weight = weight + torch.cat([torch.zeros_like(s_on), bounded.to(weight.dtype)], dim=1)
    s = err.sum(dim=1)
    return s / weight.sum(dim=1).clamp_min(1.0) if reduction == "mean" else s


def _prior_scale(options: LossOptions) -> float:
    """Divisor of the contact regularizer (reading 8): sigma^2 for the mean square, sigma for the L2 norm."""
    sigma = options.contact_prior_std
    if sigma is None:
        return 1.0
    return float(sigma) ** 2 if options.regularizer == "mean_square" else float(sigma)


def _repeat_params(params: HypoParams, t: int) -> HypoParams:
    return {k: v.repeat_interleave(t, dim=0) for k, v in params.items()}


def window_terms(
    model: Virdo,
    batch: WindowBatch,
    options: LossOptions,
    contact: Tensor | None = None,
) -> tuple[dict[str, Tensor], Tensor]:
    """The unweighted per-step terms of L_tot on a batch of windows, before any reduction.

    Returns ``(terms, pred)``: ``terms`` maps ``min_correction``, ``correspondence``, ``normal_aligning``,
    ``sdf_regression``, ``force_code``, ``contact``, ``deform_hyper`` to ``(B, T)`` tensors; ``pred`` is
    the wrench prediction error ``(B, T)`` (zero where step t + 1 does not exist). ``contact`` ``(B, l_c)``
    replaces the learned latents of the windows' first steps (validation and inference infer it instead).
    """
    red = options.point_reduction
    b, T = batch.wrench.shape[:2]
    alpha = model.object_codes(batch.object_index).detach()
    c = model.contact_latents(batch.contact_index) if contact is None else contact
    zs, cs, f_err = [], [], []
    for t in range(T):
        z = model.force_code(batch.wrench[:, t], c, batch.pose[:, t])
        f_next, c_next = model.predict(alpha, z, batch.action[:, t])
        zs.append(z)
        cs.append(c)
        f_err.append(wrench_prediction(f_next, batch.next_wrench[:, t]) * batch.pred_mask[:, t])
        c = c_next  # the predicted contact latent feeds the next step (sec. 3.3)
    z_all = torch.stack(zs, dim=1).reshape(b * T, -1)  # (B*T, dz), window-major
    c_all = torch.stack(cs, dim=1).reshape(b * T, -1)
    alpha_all = alpha.repeat_interleave(T, dim=0)
    with torch.no_grad():  # Psi_o and alpha are frozen: their weights are constants here
        obj_params = _repeat_params(model.object_params(alpha), T)
    def_params = model.deform_params(alpha_all, z_all)

    x_on = batch.on_points.reshape(b * T, -1, 3)
    s_on, dx_on, g_on = deformed_sdf_with_gradient(model, x_on, alpha_all, z_all, obj_params, def_params)
    x_off = batch.off_points.reshape(b * T, -1, 3)
    s_off, dx_off = model.deformed_sdf(x_off, alpha_all, z_all, obj_params, def_params)
    off_mask = batch.off_mask.reshape(b * T, -1)
    lower = None if batch.off_lower is None else batch.off_lower.reshape(b * T, -1)
    nominal = batch.nominal.repeat_interleave(T, dim=0)

    per_step = {  # each (B*T,)
        "min_correction": minimum_correction(torch.cat([dx_on, dx_off], dim=1), None, red),
        "correspondence": chamfer_distance(x_on + dx_on, nominal, options.chamfer),
        "normal_aligning": normal_alignment(
            g_on, batch.on_normals.reshape(b * T, -1, 3), options.normal_similarity, red
        ),
        "sdf_regression": _sdf_regression(
            s_on, s_off, batch.off_sdf.reshape(b * T, -1), off_mask, lower, options.delta, red
        ),
        "force_code": code_regularizer(z_all, options.regularizer),
        "contact": code_regularizer(c_all, options.regularizer) / _prior_scale(options),
        "deform_hyper": hyper_regularizer(def_params, options.regularizer),
    }
    return {k: v.reshape(b, T) for k, v in per_step.items()}, torch.stack(f_err, dim=1)


def geo_loss(terms: dict[str, Tensor], weights: LossWeights) -> Tensor:
    """L_geo (Eq. 3) from :func:`window_terms`' terms, elementwise (same shape as each term)."""
    w = weights
    return (
        w.min_correction * terms["min_correction"]
        + w.correspondence * terms["correspondence"]
        + w.normal_aligning * terms["normal_aligning"]
        + w.sdf_regression * terms["sdf_regression"]
    )


def dynamics_loss(
    model: Virdo,
    batch: WindowBatch,
    weights: LossWeights,
    options: LossOptions,
    contact: Tensor | None = None,
) -> dict[str, Tensor]:
    """L_tot on a stage-2 batch of horizon windows (Eq. 2-3, section 3.3).

    Terms (unweighted, summed over the horizon, mean over windows): ``min_correction``, ``correspondence``,
    ``normal_aligning``, ``sdf_regression``, ``pred``, ``force_code``, ``contact``, ``deform_hyper``; plus
    ``geo``, ``reg`` (their weighted sums) and ``total``. ``contact``: see :func:`window_terms`.
    """
    per_step, f_err = window_terms(model, batch, options, contact)
    terms = {k: v.sum(dim=1).mean() for k, v in per_step.items()}
    terms["pred"] = f_err.sum(dim=1).mean()
    w = weights
    terms["geo"] = geo_loss(terms, w)
    terms["reg"] = (
        w.force_code * terms["force_code"]
        + w.contact * terms["contact"]
        + w.deform_hyper * terms["deform_hyper"]
    )
    terms["total"] = terms["geo"] + w.pred * terms["pred"] + w.reg * terms["reg"]
    return terms


def validation_loss(
    model: Virdo,
    batch: WindowBatch,
    weights: LossWeights,
    options: LossOptions,
    *,
    code_steps: int = 20,
    code_lr: float = 0.01,
    code_init: Tensor | None = None,
) -> dict[str, Tensor]:
    """How well the model estimates and predicts windows it was not trained on (stage-2 validation).

    Windows of held-out trajectories have no learned contact latent, so ``c_{t0}`` is inferred as the
    particle filter's Refine does, but for one candidate per window: ``code_steps`` Adam steps of size
    ``code_lr`` on L_geo of the window's first step (the measured cloud, wrench and pose), from
    ``code_init`` (``(B, l_c)``; default the prior mean 0), the networks frozen. Then the window is
    rolled out as in training (``c_hat`` from A for later steps). A model without a contact latent
    (w/o c_t) needs no inference.

    Returns per-window means (scalars): ``est_geo`` (L_geo of the first step, after inference),
    ``pred_geo`` (L_geo of the later steps, predicted from the inferred state and the actions; mean over
    steps), ``pred_wrench`` (||f_hat_{t+1} - f_{t+1}|| over the steps that have a next step, N and N*m),
    and ``total = pred_geo + lambda_3 * pred_wrench``: the prediction terms that validation watches.
    """
    b, T = batch.wrench.shape[:2]
    lc = model.cfg.contact_dim
    params = list(model.parameters())
    req = [p.requires_grad for p in params]
    try:
        for p in params:
            p.requires_grad_(False)
        c = None
        if lc > 0:
            first = batch.first_steps(1)
            c = (
                torch.zeros(b, lc, device=batch.wrench.device)
                if code_init is None
                else code_init.detach().clone()
            ).requires_grad_(True)
            opt = torch.optim.Adam([c], lr=code_lr)
            for _ in range(code_steps):
                with torch.enable_grad():
                    terms, _ = window_terms(model, first, options, contact=c)
                    loss = geo_loss(terms, weights).sum()
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                opt.step()
            c = c.detach()
        with torch.no_grad():
            terms, f_err = window_terms(model, batch, options, contact=c)
            geo = geo_loss(terms, weights)  # (B, T)
    finally:
        for p, r in zip(params, req, strict=True):
            p.requires_grad_(r)
    out = {"est_geo": geo[:, 0].mean()}
    out["pred_geo"] = geo[:, 1:].mean() if T > 1 else geo.new_zeros(())
    n_pred = batch.pred_mask.sum().clamp_min(1.0)
    out["pred_wrench"] = f_err.sum() / n_pred
    out["total"] = out["pred_geo"] + weights.pred * out["pred_wrench"]
    return out
