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

**Refine** (:func:`refine`, :class:`RefineConfig`) minimizes, per particle, L_geo of Eq. 3 on the visible
cloud (``points`` of it per epoch, the same subsample for every particle, drawn afresh each epoch):
``lambda_8`` clipped SDF regression (on-surface s* = 0, plus ``n_off`` near-surface offsets along the normals
at +-eps), ``lambda_5`` minimum correction ``||D(x)||``, ``lambda_6`` one-sided correspondence Chamfer of
``P + D(P)`` to the nominal points, ``lambda_7`` normal aligning ``1 - cos(grad SDF, n*)``; Adam on the
particles only, the networks frozen. All particles share each epoch's batched passes, and the computation
is organised around what actually changes (:class:`RefineEngine`):

- O's weights do not depend on ``c``: generated once per filter (``alpha`` is fixed) and applied as one
  shared matrix product over all particles' points, instead of ``n`` copies in a batched product.
- D's weights ``Psi_d(z, alpha)`` depend on ``c`` through ``z``: generated once per epoch for all particles
  (one product per weight tensor, and one backward through Psi_d and F per epoch); D runs as per-particle
  ``bmm`` in a feature-major layout (no transposed big operand).
- The SDF, its input gradient (normal term) and their backward are written out by hand for the ReLU
  networks (:class:`_DeformedSdfFunction`): ``grad O`` is piecewise constant in its input, so the second
  derivative of the normal term reaches ``c`` only through D's generated weights; autograd's double
  backward computes the same numbers with extra products. Checked against autograd in the tests.
- The 256-wide products run in ``bfloat16`` where the hardware has it natively (AVX512-BF16 / AMX on CPU,
  compute capability >= 8 on CUDA), accumulating in float32; coordinates go through the first layer and the
  SDF and displacement out of the last layer as hi + lo bf16 pairs (float32 accuracy), and the loss is
  float32. On CPU, ReLU and its mask run on the bf16 bit patterns as int16 (4x faster than bf16
  elementwise kernels), and the masks of backpropagated products are applied in place. The first layers
  take their bias inside the product (a constant-1 input row), and Psi_d's wide last layers have a
  backward of one product (:class:`_FrozenLinear`). Constant bf16 weights (O's hidden layers, Psi_d's wide
  last layer and its transpose) are reordered once into oneDNN's blocked layout instead of at every
  product (:class:`_PackedLinear`; ReLU fused). On CPU the products with 3 terms per output (D's first
  layer, ``W_{L-1}^T v``, two in the backward) and their ReLU or mask, and the hidden layers' bias + ReLU,
  are fused kernels compiled on first use (:mod:`virdo.native`; ``RefineConfig.fused_kernels``; PyTorch
  ops where no C compiler is found). ``dtype="float32"`` gives the exact path.
- On CPU the SDF pass runs a cache-sized chunk of particles at a time (forward, loss and backward
  together; ``RefineConfig.chunk``). With ``torch.get_num_threads() > 1`` the chunks are split over that
  many threads, each running its products on one intra-op thread (``RefineEngine.split_particles``): the
  threads meet once per epoch instead of at every product, and one thread's Python overlaps the other's
  products. The hyper-networks and Adam keep all intra-op threads. Same numbers as one thread (up to
  rounding: the chunks differ).
- On Linux/glibc the engine lets the allocator keep freed blocks (``mallopt``, once per process,
  :func:`_keep_freed_memory`): otherwise every chunk's few-MB activations are returned to the OS when freed
  and page-faulted in again (~45k faults per filter step with one thread, ~160k with two; then ~10).
- Nearest nominal points for the correspondence term come from a k-d tree built once, queried once per
  epoch for the cloud points' 16 nearest candidates (every particle moves the same points by its own
  small correction; a distance bound says when the best candidate is provably the nearest, the rest are
  queried: :class:`_NearestNominal`).

The refined particles' losses reported (and used by ``"min_loss"``) are those of the last epoch's forward
pass, i.e. just before its update step.

**Unseen objects** (paper sec. 4.5.1): :func:`infer_object_code` fits a new object code by gradient descent on
L_nominal (Eq. 1 and its regularizers) with the object module frozen, from ``alpha ~ N(0, 0.01^2)``.
"""

from __future__ import annotations

import ctypes
import itertools
import math
import platform
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal

import numpy as np
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from torch import Tensor

from rig.errors import RigError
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
from virdo.native import NativeKernels, kernels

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


class FilterError(RigError, ValueError):
    """Bad filter input (shapes, config) or a call out of order (predict before estimate)."""


# ------------------------------------------------------------------------------------------------------------
# Configuration
# ------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RefineConfig:
    """The Refine step (module doc).

    Attributes:
        epochs: gradient steps per filter step (the paper's e = 10).
        lr: Adam step size on the particles (contact latents are O(0.01); see the module doc).
        points: visible-cloud points per particle and epoch (subsampled; all if the cloud has fewer).
        n_off: near-surface offsets per epoch (half outside at ``+eps_out``, half inside at ``-eps_in``
            along the normals), supervised with those signed distances; 0 = the cloud points only.
        eps_out / eps_in: the offsets (normalized units; ``virdo.data.SupervisionConfig`` defaults).
        nominal_points: nominal points kept for the correspondence term (k-d tree).
        normal_term: include lambda_7's normal aligning term (needs the SDF's input gradient).
        chunk: particles per SDF pass (forward, loss and backward together); 0 = all; ``None``: on CPU
            as many as keep ~64 MB of activations (32 at the paper's sizes: 40 particles go as 2 x 20), all
            on CUDA. Fewer, larger passes win on CPU (each pass costs ~100 op dispatches; 20 particles per
            pass ran ~8 % faster than 8 on 2 cores), past that size the passes outgrow the caches. With
            particles split over threads the chunk count is rounded up to a multiple of the threads.
        dtype: ``"auto"`` (bfloat16 where native and the networks are at least 128 wide, else float32),
            ``"bfloat16"`` or ``"float32"``.
        fused_kernels: with bfloat16 on CPU, run the short products and their ReLU masks as fused
            kernels (:mod:`virdo.native`; PyTorch ops where they cannot be built).
        weights / loss: lambda_5..lambda_8 and delta (:mod:`virdo.losses`).
    """

    epochs: int = 10
    lr: float = 2e-3
    points: int = 500
    n_off: int = 0
    eps_out: float = 0.01
    eps_in: float = 0.005
    nominal_points: int = 2000
    normal_term: bool = True
    chunk: int | None = None
    dtype: Literal["auto", "bfloat16", "float32"] = "auto"
    fused_kernels: bool = True
    weights: LossWeights = field(default_factory=LossWeights)
    loss: LossOptions = field(default_factory=LossOptions)

    def __post_init__(self) -> None:
        for name, lo in (("epochs", 0), ("points", 1), ("n_off", 0), ("nominal_points", 1), ("chunk", 0)):
            v = getattr(self, name)
            if name == "chunk" and v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise FilterError(f"RefineConfig.{name} must be an integer >= {lo}, got {v!r}")
        for name in ("lr", "eps_out", "eps_in"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise FilterError(f"RefineConfig.{name} must be a finite number > 0, got {v!r}")
        if self.dtype not in ("auto", "bfloat16", "float32"):
            raise FilterError(f"RefineConfig.dtype must be auto, bfloat16 or float32, got {self.dtype!r}")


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
# The batched SDF with hand-written backward
# ------------------------------------------------------------------------------------------------------------


def _native_bf16(device: torch.device) -> bool:
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.get_device_capability(device)[0] >= 8
    if device.type == "cpu":
        try:
            return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
        except (AttributeError, RuntimeError):
            return False
    return False


def _relu_(t: Tensor) -> Tensor:
    """In-place ReLU. bfloat16 goes through its int16 view: a bf16 is negative exactly when its bit pattern
    is a negative int16, so ``clamp_min_(0)`` on the bits is ReLU (4x faster than bf16 ``relu_`` on CPU)."""
    if t.dtype == torch.bfloat16 and t.device.type == "cpu":
        t.view(torch.int16).clamp_min_(0)
        return t
    return t.relu_()


def _masked(grad: Tensor, h: Tensor) -> Tensor:
    """``grad`` where the ReLU output ``h > 0``, else 0 (ReLU's backward; bf16 via the int16 bit patterns)."""
    if grad.dtype == torch.bfloat16 and grad.device.type == "cpu":
        out = torch.ops.aten.threshold_backward(grad.view(torch.int16), h.view(torch.int16), 0)
        return out.view(torch.bfloat16)
    return torch.ops.aten.threshold_backward(grad, h, 0)


def _mask_(grad: Tensor, h: Tensor) -> Tensor:
    """:func:`_masked` in place on a fresh ``grad`` (the product just computed): writing back into the lines
    just read saves a new buffer's memory traffic (~25 % of a 256 x 500 x 8 product + mask on CPU)."""
    if grad.dtype == torch.bfloat16 and grad.device.type == "cpu":
        g16 = grad.view(torch.int16)
        torch.ops.aten.threshold_backward.grad_input(g16, h.view(torch.int16), 0, grad_input=g16)
        return grad
    return torch.ops.aten.threshold_backward.grad_input(grad, h, 0, grad_input=grad)


class _PackedLinear:
    """``x @ W^T + b`` (then ReLU if asked) for a constant ``W (out, in)`` used many times.

    bfloat16 on CPU: oneDNN's linear with ``W`` reordered once into its blocked layout
    (``mkldnn._reorder_linear_weight`` / ``_linear_pointwise``, what PyTorch's own compiler uses for frozen
    weights; ReLU fused into the product). A plain ``linear`` reorders ``W`` on every call: for Psi_d's
    (65536, 256) layer that is most of its time (~2.5x). Anywhere else, or where the build lacks those
    operators, a plain ``linear``."""

    def __init__(self, w: Tensor, b: Tensor | None, rows: int) -> None:
        self.w, self.b = w.contiguous(), b
        self.packed: Tensor | None = None
        if w.dtype == torch.bfloat16 and w.device.type == "cpu" and torch.backends.mkldnn.is_available():
            try:
                self.packed = torch.ops.mkldnn._reorder_linear_weight(self.w, rows)
            except (AttributeError, RuntimeError):
                self.packed = None

    def __call__(self, x: Tensor, relu: bool = False) -> Tensor:
        if self.packed is not None:
            attr = "relu" if relu else "none"
            return torch.ops.mkldnn._linear_pointwise(x, self.packed, self.b, attr, [], "")
        y = torch.nn.functional.linear(x, self.w, self.b)
        return _relu_(y) if relu else y


def _hi_lo(t: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor | None]:
    """``t = hi + lo``, both in ``dtype`` (``lo = None`` in float32): float32 accuracy from two bf16 parts."""
    if dtype == torch.float32:
        return t.float(), None
    hi = t.to(dtype)
    return hi, (t.float() - hi.float()).to(dtype)


def _first_layer_input(x: Tensor, dtype: torch.dtype, dim_x: int) -> Tensor:
    """The ``x`` operand of ``x . w + b`` over the 3 coordinates with ~float32 accuracy in one ``dtype``
    product: ``[x_hi, x_lo, x_hi, 1, 1]`` against :func:`_first_layer_weights`' ``[w_hi, w_hi, w_lo, b_hi,
    b_lo]`` (the ``x_lo w_lo`` term is below float32 rounding); float32: ``[x, 1] . [w, b]``. The bias rides
    in the product (no separate broadcast pass, and its gradient comes out of the weight-gradient product:
    :func:`_split_first_layer_grad`)."""
    xh, xl = _hi_lo(x, dtype)
    one = torch.ones_like(xh.narrow(dim_x, 0, 1))
    return torch.cat([xh, one] if xl is None else [xh, xl, xh, one, one], dim=dim_x)


def _first_layer_weights(w: Tensor, b: Tensor, dtype: torch.dtype, dim_w: int) -> Tensor:
    """The ``[w, b]`` operand for :func:`_first_layer_input`; ``b`` has ``w``'s shape without ``dim_w``."""
    wh, wl = _hi_lo(w, dtype)
    bh, bl = _hi_lo(b.unsqueeze(dim_w), dtype)
    return torch.cat([wh, bh] if wl is None or bl is None else [wh, wh, wl, bh, bl], dim=dim_w)


def _split_first_layer_grad(g: Tensor) -> tuple[Tensor, Tensor]:
    """The gradient ``(..., 4 | 11)`` for :func:`_first_layer_weights`' operand -> ``dW (..., 3), db``."""
    if g.shape[-1] == 4:
        return g[..., :3], g[..., 3]
    return g[..., :3] + g[..., 3:6] + g[..., 6:9], g[..., 9]


def _output_layer(h: Tensor, w: Tensor, b: Tensor, dtype: torch.dtype) -> Tensor:
    """``w @ h + b`` for a narrow output layer, float32 result; bf16 weights split into hi + lo parts.

    ``h (n, in, N)``, ``w (n, out, in)``, ``b (n, out)`` -> ``(n, out, N)``.
    """
    wh, wl = _hi_lo(w, dtype)
    if wl is None:
        return torch.baddbmm(b.float()[:, :, None], wh, h)
    out = torch.bmm(torch.cat([wh, wl], dim=1), h).float()
    k = w.shape[1]
    return out[:, :k] + out[:, k:] + b.float()[:, :, None]


class _ObjectNet:
    """O's generated weights for one alpha, prepared once for the compute dtype (points row-major ``(P, 3)``).

    The first layer takes ``[x_hi, x_lo, x_hi]`` against ``[W_hi, W_hi, W_lo]`` and the output layer is
    split into hi and lo parts: float32 accuracy of coordinates and SDF values with bf16 products.
    """

    def __init__(
        self, model: Virdo, alpha: Tensor, dtype: torch.dtype, kern: NativeKernels | None = None
    ) -> None:
        with torch.no_grad():
            params = model.object_params(alpha.reshape(1, -1))
        n_layers = len(model.object_hypo.layer_sizes)
        self.dtype = dtype
        ws = [params[f"layers.{i}.weight"][0].detach().float() for i in range(n_layers)]
        bs = [params[f"layers.{i}.bias"][0].detach().float() for i in range(n_layers)]
        w0 = ws[0]  # (H0, 3)
        self.first_t = (
            _first_layer_weights(w0, bs[0], dtype, 1).t().contiguous()
        )  # (4|11, H0): [x, 1] @ [W, b]^T
        #: fused kernels for D's products with this net (bf16 on CPU; :func:`_sdf_forward`)
        self.kernels = kern if dtype == torch.bfloat16 else None
        self.hidden = [ws[i].contiguous().to(dtype) for i in range(1, n_layers - 1)]  # (out, in)
        self.hidden_fw = [_PackedLinear(w, bs[i + 1].to(dtype), 4096) for i, w in enumerate(self.hidden)]
        lh, ll = _hi_lo(ws[-1], dtype)  # (1, H)
        self.last_t = (lh if ll is None else torch.cat([lh, ll])).t().contiguous()  # (H, 1 | 2)
        self.last_b = bs[-1]
        self.last_row = lh[0]  # (H,) its gradient pass
        gh, gl = _hi_lo(w0, dtype)
        self.first_grad = gh.contiguous() if gl is None else torch.cat([gh, gl], dim=1).contiguous()

    def forward_and_gradient(self, xp: Tensor) -> tuple[Tensor, Tensor]:
        """``xp (P, 3)`` float32 -> ``O(xp) (P,)`` and ``grad_x O (P, 3)``, float32 (exact for ReLU)."""
        h = _relu_(torch.mm(_first_layer_input(xp, self.dtype, 1), self.first_t))
        hs = [h]
        for layer in self.hidden_fw:
            h = layer(h, relu=True)
            hs.append(h)
        out = torch.mm(h, self.last_t).float()
        s = (out[:, 0] + out[:, 1] if out.shape[1] == 2 else out[:, 0]) + self.last_b
        # grad: W_last row -> mask -> @ W_{last-1} -> mask ... -> @ W_0
        r = _masked(self.last_row.expand_as(hs[-1]), hs[-1])
        for i in range(len(self.hidden) - 1, -1, -1):
            r = _mask_(torch.mm(r, self.hidden[i]), hs[i])
        g = torch.mm(r, self.first_grad).float()  # (P, 3) or hi and lo parts (P, 6)
        return s, (g if g.shape[1] == 3 else g[:, :3] + g[:, 3:])


@dataclass
class _SdfTape:
    """What :func:`_sdf_forward` keeps for :func:`_sdf_backward` (compute dtype unless noted): ``xt`` the
    first layer's operand ``(1, 4 | 11, N)``, ``vt = grad O(x')`` ``(n, 3, N)`` float32, D's weights
    ``ws[i] (n, out, in)`` and contiguous transposes ``wts[i] = W_i^T`` (``i >= 1``), the activations
    ``hs[i] = h_i`` and ``us[i] = u~_i`` of ``J_D^T v`` (feature-major). With the fused kernels ``ws[0]``
    and ``wts[L-1]`` (their operands, ``(n, width, 3)``) are float32."""

    dtype: torch.dtype
    need_grad_x: bool
    xt: Tensor
    vt: Tensor
    ws: list[Tensor]
    wts: list[Tensor]
    hs: list[Tensor]
    us: list[Tensor]
    kernels: NativeKernels | None = None


def _sdf_forward(
    x: Tensor, obj: _ObjectNet, need_grad_x: bool, wb: Sequence[Tensor]
) -> tuple[Tensor, Tensor, Tensor, _SdfTape]:
    """``(s, dx, g)`` of ``SDF(x) = O(x + D(x))`` for ``n`` particles' D weights, and the tape for their
    backward (:func:`_sdf_backward`, differentiated by hand).

    Inputs: ``x (N, 3)`` (shared by all particles) and D's weights/biases ``(n, out, in)`` / ``(n, out)``,
    layer by layer. Outputs: ``s (n, N)``, ``dx (n, N, 3)``, ``g (n, N, 3)`` (``grad_x SDF``; zeros when
    ``need_grad_x`` is false), float32. The backward gives gradients for D's weights only (x and O are
    constants). D runs feature-major (activations ``(n, width, N)``: every product is a plain or
    right-transposed ``bmm``). With ``h_i = relu(a_i)``, ``dx = a_{L-1}``, ``x' = x + dx``,
    ``v = grad O(x')``:

    - ``ds/dx' = v`` and ``v`` is piecewise constant in ``x'`` (ReLU), so ``g = v + J_D^T v`` depends on
      ``c`` only through D's weights in ``J_D^T v = W_0^T m_0 W_1^T m_1 ... W_{L-1}^T v`` (``m_i``: the ReLU
      masks);
    - (A) ``delta = dL/ddx + dL/ds * v`` is backpropagated through D as usual;
    - (B) ``dL/dg`` is backpropagated through the linear chain ``J_D^T v`` (weights only).

    With the object net's fused kernels (bf16 on CPU, :mod:`virdo.native`) the products with 3 terms and
    their ReLU or mask (D's first layer, ``W_{L-1}^T v`` here, two in the backward) and the hidden layers'
    bias + ReLU are one pass each, in float32 from the float32 weights.
    """
    dt = obj.dtype
    kern = obj.kernels
    n_layers = len(wb) // 2
    last = n_layers - 1
    raw = list(wb[0::2])  # (n, out, in), as generated
    ws = [w.to(dt) for w in raw]
    bs = list(wb[1::2])
    n, npts = ws[0].shape[0], x.shape[0]
    xt = _first_layer_input(x.t()[None], dt, 1)  # (1, 4|11, N); also W_0's gradient product
    hs: list[Tensor] = []  # D's hidden activations h_0 .. h_{L-2}, (n, width, N)
    if kern is not None:
        ws[0] = raw[0].float().contiguous()  # the kernels' operand
        h = kern.small_k(ws[0], x.t().contiguous()[None], bias=bs[0].float().contiguous(), relu=True)
    else:
        w0 = _first_layer_weights(raw[0], bs[0], dt, 2)  # (n, H0, 4|11)
        h = _relu_(torch.bmm(w0, xt.expand(n, -1, -1)))
    hs.append(h)
    for i in range(1, last):
        if kern is not None:
            h = kern.bias_relu_(torch.bmm(ws[i], h), bs[i].float().contiguous())
        else:
            h = _relu_(torch.baddbmm(bs[i].to(dt)[:, :, None], ws[i], h))
        hs.append(h)
    dxt = _output_layer(h, raw[last], bs[last], dt)  # (n, 3, N) float32
    dx = dxt.transpose(1, 2)
    s, v = obj.forward_and_gradient((x[None] + dx).reshape(n * npts, 3))
    s = s.reshape(n, npts)
    vt = v.reshape(n, npts, 3).transpose(1, 2)  # (n, 3, N)
    us: list[Tensor] = []  # u~_{L-1} .. u~_0 of J_D^T v, feature-major
    # W_i^T as contiguous copies, made once for the J_D^T v chain here and (A) in the backward (K = 3
    # products are ~2x slower on a transposed view); wts[0] unused, wts[L-1] the kernels' float32 operand
    last_w = raw[last].float() if kern is not None else ws[last]
    wts = [torch.empty(0)] + [w.transpose(1, 2).contiguous() for w in [*ws[1:last], last_w]]
    if need_grad_x:
        u = vt.to(dt)
        us.append(u)  # u~_{L-1} = v (the output layer is linear: no mask)
        if kern is not None:
            u = kern.small_k(wts[last], vt.contiguous(), mask=hs[last - 1])
        else:
            u = _mask_(torch.bmm(wts[last], u), hs[last - 1])
        for i in range(last - 1, 0, -1):  # u = u~_i
            us.append(u)
            u = _mask_(torch.bmm(wts[i], u), hs[i - 1])
        us.append(u)  # u~_0
        w0h, w0l = _hi_lo(raw[0].transpose(1, 2), dt)  # (n, 3, H0)
        if w0l is None:
            gdt = torch.bmm(w0h.contiguous(), u)
        else:
            both = torch.bmm(torch.cat([w0h, w0l], dim=1), u).float()  # contiguous (n, 6, H0)
            gdt = both[:, :3] + both[:, 3:]
        g = (vt + gdt.float()).transpose(1, 2).contiguous()
    else:
        g = torch.zeros(n, npts, 3, device=x.device)
    us.reverse()  # us[i] = u~_i
    tape = _SdfTape(dt, need_grad_x, xt, vt, ws, wts, hs, us, kern)
    return s, dx.contiguous(), g, tape


def _sdf_backward(
    tape: _SdfTape,
    grad_s: Tensor | None,
    grad_dx: Tensor | None,
    grad_g: Tensor | None,
    out: Sequence[Tensor] | None = None,
) -> list[Tensor]:
    """Gradients of D's weights and biases (in ``wb``'s order) from those of :func:`_sdf_forward`'s
    outputs (``None``: zero).

    ``out``: tensors of the weights' shapes to write them into, returned instead (a contiguous hidden
    weight's of the compute dtype takes its products directly: no copy of the ``(n, 256, 256)`` gradient).
    """
    dt = tape.dtype
    xt, vt, ws, wts, hs, us = tape.xt, tape.vt, tape.ws, tape.wts, tape.hs, tape.us
    kern = tape.kernels
    n_layers = len(ws)
    last = n_layers - 1
    n = ws[0].shape[0]
    gw: list[Tensor] = [torch.empty(0)] * n_layers
    gb: list[Tensor] = [torch.empty(0)] * n_layers

    # (A): delta = dL/ddx + dL/ds * v, backpropagated through D (feature-major)
    delta = torch.zeros_like(vt) if grad_s is None else vt * grad_s[:, None, :]
    if grad_dx is not None:
        delta = delta + grad_dx.transpose(1, 2)
    d_a = delta.to(dt)  # (n, 3, N)
    for i in range(last, -1, -1):
        if i == 0:  # [x, 1] operand: W_0's and b_0's gradients from one product
            gw[0], gb[0] = _split_first_layer_grad(torch.bmm(d_a, xt.transpose(1, 2).expand(n, -1, -1)))
            break
        dst = None if out is None or i == last else out[2 * i]
        if dst is not None and dst.dtype == dt and dst.is_contiguous():
            gw[i] = torch.bmm(d_a, hs[i - 1].transpose(1, 2), out=dst)
        else:
            gw[i] = torch.bmm(d_a, hs[i - 1].transpose(1, 2))
        gb[i] = d_a.sum(dim=2)
        if i == last and kern is not None:
            d_a = kern.small_k(wts[i], delta.contiguous(), mask=hs[i - 1])
        else:
            d_a = _mask_(torch.bmm(wts[i], d_a), hs[i - 1])
    # (B): dL/dg through y_i = W_i^T u~_i (u~_i = m_i u_i for i < L-1), g = v + y_0
    if tape.need_grad_x and grad_g is not None:
        d_y = grad_g.transpose(1, 2).to(dt)  # (n, 3, N)
        for i in range(n_layers):
            gw[i] = gw[i].contiguous() if i == 0 else gw[i]  # W_0's: a sum of slices, fresh
            gw[i].baddbmm_(us[i].to(gw[i].dtype), d_y.transpose(1, 2).to(gw[i].dtype))
            if i == last:
                break
            if i == 0 and kern is not None:
                d_y = kern.small_k(ws[0], grad_g.transpose(1, 2).contiguous(), mask=hs[0])
            else:
                d_y = _mask_(torch.bmm(ws[i], d_y), hs[i])
    grads = [t for i in range(n_layers) for t in (gw[i], gb[i])]
    if out is None:
        return grads
    for dst, got in zip(out, grads, strict=True):
        if dst.data_ptr() != got.data_ptr():
            dst.copy_(got)
    return list(out)


class _DeformedSdfFunction(torch.autograd.Function):
    """:func:`_sdf_forward` / :func:`_sdf_backward` for autograd: inputs ``x``, the object net,
    ``need_grad_x`` and D's weights/biases; outputs ``s, dx, g``."""

    @staticmethod
    def forward(ctx: Any, x: Tensor, obj: _ObjectNet, need_grad_x: bool, *wb: Tensor) -> Any:
        s, dx, g, tape = _sdf_forward(x, obj, need_grad_x, wb)
        if not need_grad_x:
            ctx.mark_non_differentiable(g)
        ctx.tape = tape
        return s, dx, g

    @staticmethod
    def backward(ctx: Any, grad_s: Tensor | None, grad_dx: Tensor | None, grad_g: Tensor | None) -> Any:
        return (None, None, None, *_sdf_backward(ctx.tape, grad_s, grad_dx, grad_g))


class _FrozenLayer:
    """A frozen layer ``relu(h) @ W^T + b`` in its compute dtype (Psi_d's wide last layers, bf16): ``W`` and
    ``W^T`` prepacked (:class:`_PackedLinear`) for the forward product and the backward one."""

    def __init__(self, w: Tensor, b: Tensor, rows: int) -> None:
        self.dtype = w.dtype
        self.forward = _PackedLinear(w, b, rows)
        self.backward = _PackedLinear(w.t().contiguous(), None, rows)


#: a layer of Psi_d after its first: float32 ``(W, b)`` or a wide frozen one
_HyperLayer = tuple[Tensor, Tensor] | _FrozenLayer


class _FrozenLinear(torch.autograd.Function):
    """:class:`_FrozenLayer` applied: the backward is the one product ``grad @ W`` (nothing for ``W``/``b``);
    autograd's own linear backward does the same product but adds a float32 -> bf16 cast node and copies of
    the (n, 65536) gradient."""

    @staticmethod
    def forward(ctx: Any, h: Tensor, layer: _FrozenLayer) -> Tensor:
        a = h.relu()
        ctx.save_for_backward(a)
        ctx.layer = layer
        return layer.forward(a.to(layer.dtype))

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> Any:
        (a,) = ctx.saved_tensors
        layer: _FrozenLayer = ctx.layer
        return torch.ops.aten.threshold_backward(layer.backward(grad.to(layer.dtype)).to(a.dtype), a, 0), None


# ------------------------------------------------------------------------------------------------------------
# Refine
# ------------------------------------------------------------------------------------------------------------


class _NearestNominal:
    """Exact nearest nominal points of ``x + dx`` for one epoch's cloud points ``x`` (shared by every
    particle), without a k-d tree query per particle point.

    Once per epoch each ``x`` gets its ``k`` nearest nominal points (one tree query for the ``N`` cloud
    points instead of ``n N``); the ``k``-th distance ``R``. A point ``y`` outside that set has
    ``|y - x| >= R``, so ``|y - (x + dx)| >= R - |dx|``: when the best candidate is nearer than that, it is
    the nearest point. The others (large corrections) go to the tree.
    """

    def __init__(self, tree: cKDTree, nominal: Tensor, x: Tensor, k: int = 16) -> None:
        self.tree = tree
        kk = min(k, int(tree.n))
        d, i = tree.query(x.detach().cpu().numpy(), k=kk)
        d, i = np.asarray(d, dtype=np.float32).reshape(-1, kk), np.asarray(i).reshape(-1, kk)
        dev = nominal.device
        self.idx = torch.from_numpy(i.astype(np.int64)).to(dev)  # (N, k)
        self.points = nominal[self.idx]  # (N, k, 3)
        self.coords = [self.points[..., j].contiguous() for j in range(3)]  # (N, k) each
        radius = torch.from_numpy(d[:, -1].copy()).to(dev)
        self.radius = torch.full_like(radius, math.inf) if kk == tree.n else radius

    def __call__(self, moved: Tensor, shift: Tensor) -> Tensor:
        """``moved (c, N, 3)`` = ``x + dx``, ``shift (c, N)`` = ``|dx|`` -> nominal indices ``(c, N)``."""
        # (c, N, k) squared distances, one coordinate at a time: (c, N, k) temporaries instead of
        # (c, N, k, 3) ones and a reduction over their short last axis (~8x less time)
        d2 = torch.zeros(moved.shape[0], *self.idx.shape, device=moved.device)
        for j in range(3):
            diff = moved[:, :, j, None] - self.coords[j][None]
            d2.addcmul_(diff, diff)
        best, j = d2.min(dim=2)
        idx = self.idx[None].expand(moved.shape[0], -1, -1).gather(2, j[..., None])[..., 0]
        unsure = best.sqrt() + 1e-5 >= self.radius[None] - shift  # float32 rounding margin
        if bool(unsure.any()):
            q = moved[unsure].cpu().numpy()
            idx[unsure] = torch.from_numpy(self.tree.query(q)[1].astype(np.int64)).to(idx.device)
        return idx


_POOL_LOCK = threading.Lock()
_POOL: dict[int, ThreadPoolExecutor] = {}


def _chunk_pool(workers: int) -> ThreadPoolExecutor:
    """The process's threads for split chunk passes (one pool per size, started once, shared by engines):
    each runs its products on one intra-op thread (``torch``'s thread count is per thread; the caller's
    own setting is restored)."""
    with _POOL_LOCK:
        pool = _POOL.get(workers)
        if pool is not None:
            return pool
        before = torch.get_num_threads()
        ready = threading.Barrier(workers, timeout=30)
        pool = ThreadPoolExecutor(
            workers, thread_name_prefix="refine", initializer=torch.set_num_threads, initargs=(1,)
        )
        for f in [pool.submit(ready.wait) for _ in range(workers)]:  # start every thread (initializer) now
            f.result()
        torch.set_num_threads(before)  # the initializers set the process default too
        _POOL[workers] = pool
        return pool


_MALLOC_TUNED = False

#: glibc ``mallopt`` parameters and the values :func:`_keep_freed_memory` sets (bytes)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD, _M_ARENA_MAX = -1, -3, -8
_MMAP_THRESHOLD = 32 << 20  # glibc's own upper limit for the dynamic threshold (64-bit)
_TRIM_THRESHOLD = 1 << 30


def _keep_freed_memory() -> None:
    """Let glibc's allocator keep freed blocks for reuse instead of returning them to the OS (once per
    process, Linux/glibc only; a no-op elsewhere or when ``mallopt`` is not available).

    Every chunk pass allocates and frees MBs of activations (5 MB per ``(20, 256, 500)`` bf16 tensor).
    With glibc's defaults blocks of that size are ``mmap``-ed or trimmed back to the OS when freed, so
    the next pass takes a page fault per 4 KB page it touches (measured: ~45k faults per filter step with
    one thread, ~160k with the particles split over two threads, whose arenas shrink and grow too).
    ``M_MMAP_THRESHOLD`` = 32 MB (serve those blocks from the heap) and ``M_TRIM_THRESHOLD`` = 1 GB
    (keep up to that much free memory at a heap's top: one paper-size step frees ~160 MB at once, a float32
    one more, and 256 MB still let a process alternating between engines re-fault ~40k pages a step) remove
    them, and ``M_ARENA_MAX`` = 1 keeps the
    chunk threads' blocks in the main heap too: a thread's own arena grows in heaps of at most 64 MB that
    are unmapped again when emptied (~30k faults per step with 20-particle passes). The cost is memory the
    process keeps after a Refine (bounded by the peak of one epoch's tensors, ~160 MB at the paper's sizes)
    and one allocator lock for all threads (the passes allocate a few hundred blocks each).
    """
    global _MALLOC_TUNED
    with _POOL_LOCK:
        if _MALLOC_TUNED:
            return
        _MALLOC_TUNED = True
        if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
            return
        try:
            mallopt = ctypes.CDLL(None).mallopt
        except (OSError, AttributeError):
            return
        mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        mallopt.restype = ctypes.c_int
        mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD)
        mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD)
        mallopt(_M_ARENA_MAX, 1)


@dataclass
class RefineResult:
    """Refined particles ``(n, l_c)``, per-particle L_geo ``loss (n,)``, ``terms`` (last epoch), timings."""

    particles: Tensor
    loss: Tensor
    terms: dict[str, Tensor]
    timings: dict[str, float]


def _as_tensor(a: Any, device: torch.device, name: str, shape: tuple[int | None, ...]) -> Tensor:
    t = a.detach().to(device=device, dtype=torch.float32) if isinstance(a, Tensor) else None
    if t is None:
        try:
            t = torch.as_tensor(np.asarray(a, dtype=np.float32), device=device)
        except (TypeError, ValueError) as err:
            raise FilterError(f"{name} must be numeric, got {type(a).__name__}") from err
    if t.dim() != len(shape) or any(s is not None and t.shape[i] != s for i, s in enumerate(shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise FilterError(f"{name} must have shape {want}, got {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise FilterError(f"{name} contains NaN or infinite values")
    return t


class RefineEngine:
    """Everything Refine can prepare once per ``(model, alpha, nominal)`` (module doc).

    The generated weights of O and the (cast) weights of Psi_d are copied at construction: build a new
    engine (or filter) after changing the model.

    ``timings`` accumulates seconds per part over all :meth:`refine` calls: ``hyper`` (F and Psi_d forward),
    ``sdf`` (the batched SDF forward), ``backward_sdf`` (its backward), ``backward_hyper`` (through Psi_d
    and F to the particles), ``loss`` (terms incl. nearest neighbours), ``optimizer``. With the particles
    split over threads, ``sdf``, ``loss`` and ``backward_sdf`` are shares of the parallel section's wall time
    (each part's thread-seconds scaled so that the three add up to it).
    """

    def __init__(
        self,
        model: Virdo,
        alpha: Tensor,
        nominal: Any | None = None,
        config: RefineConfig | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        self.model = model
        self.config = config or RefineConfig()
        self.device = next(model.parameters()).device
        self.alpha = _as_tensor(alpha, self.device, "alpha", (model.cfg.object_code_dim,)).reshape(1, -1)
        want = self.config.dtype
        widest = max(*model.cfg.object_hidden, *model.cfg.deform_hidden)
        use_bf16 = want == "bfloat16" or (want == "auto" and widest >= 128 and _native_bf16(self.device))
        self.dtype = torch.bfloat16 if use_bf16 else torch.float32
        self.rng = rng if rng is not None else np.random.default_rng(0)
        if self.device.type == "cpu":
            _keep_freed_memory()
        fused = self.dtype == torch.bfloat16 and self.device.type == "cpu" and self.config.fused_kernels
        self.obj = _ObjectNet(model, self.alpha, self.dtype, kernels() if fused else None)
        self.tree: cKDTree | None = None
        self.nominal: Tensor | None = None
        if nominal is not None:
            nom = np.asarray(
                nominal.detach().cpu() if isinstance(nominal, Tensor) else nominal, dtype=np.float32
            )
            if nom.ndim != 2 or nom.shape[1] != 3 or nom.shape[0] == 0 or not np.isfinite(nom).all():
                raise FilterError(f"nominal points must be a finite (K, 3) array, K >= 1, got {nom.shape}")
            k = self.config.nominal_points
            if nom.shape[0] > k:
                nom = nom[self.rng.choice(nom.shape[0], k, replace=False)]
            self.tree = cKDTree(nom)
            self.nominal = torch.from_numpy(np.ascontiguousarray(nom)).to(self.device)
        # Psi_d: every hyper MLP, with alpha's share of the first layer folded into its bias
        hyper = model.deform_hyper
        dz = model.cfg.force_code_dim
        self._hyper: list[tuple[Tensor, Tensor, list[_HyperLayer], tuple[int, ...]]] = []
        rows = FilterConfig().particles
        with torch.no_grad():
            for net, shape in zip(hyper.nets, hyper.shapes, strict=True):
                lins = [m for m in net if isinstance(m, torch.nn.Linear)]
                w0 = lins[0].weight
                b0 = lins[0].bias + self.alpha[0] @ w0[:, dz:].t()
                rest: list[_HyperLayer] = []
                for j, lin in enumerate(lins[1:], start=1):
                    w, b = lin.weight.detach(), lin.bias.detach()
                    if j == len(lins) - 1 and w.shape[0] >= 4096:  # wide: in the compute dtype, prepacked
                        rest.append(_FrozenLayer(w.to(self.dtype), b.to(self.dtype), rows))
                    else:
                        rest.append((w, b))
                self._hyper.append((w0[:, :dz].detach().contiguous(), b0.detach(), rest, tuple(shape)))
        self.timings: dict[str, float] = dict.fromkeys(
            ("hyper", "sdf", "backward_sdf", "backward_hyper", "loss", "optimizer"), 0.0
        )
        self.calls = 0
        #: split the chunks of particles over ``torch.get_num_threads()`` threads on CPU (each with one
        #: intra-op thread) instead of running each product on all threads: the threads synchronize once per
        #: epoch instead of at every op, and one thread's Python overlaps the other's products.
        self.split_particles = True

    # -- pieces -------------------------------------------------------------------------------------------

    def deform_weights(self, z: Tensor) -> list[Tensor]:
        """Psi_d(z, alpha) for ``z (n, dz)``: D's weights and biases, layer by layer (float32 or bf16)."""
        out = []
        for w0, b0, rest, shape in self._hyper:
            h = torch.nn.functional.linear(z, w0, b0)
            for layer in rest:
                if isinstance(layer, _FrozenLayer):
                    h = _FrozenLinear.apply(h, layer)
                else:
                    h = torch.nn.functional.linear(h.relu(), *layer)
            out.append(h.reshape(z.shape[0], *shape))
        return out

    def sdf(self, x: Tensor, weights: Sequence[Tensor], need_grad_x: bool) -> tuple[Tensor, Tensor, Tensor]:
        """``x (N, 3)`` for every particle -> ``s (n, N)``, ``dx (n, N, 3)``, ``g (n, N, 3)``."""
        return _DeformedSdfFunction.apply(x, self.obj, need_grad_x, *weights)

    # -- the loop -----------------------------------------------------------------------------------------

    def refine(self, particles: Tensor, wrench: Any, pose: Any, cloud: Any, normals: Any) -> RefineResult:
        """Refine ``particles (n, l_c)`` on one observation (the module doc's L_geo); see :func:`refine`."""
        cfg = self.config
        model = self.model
        dev = self.device
        lc = model.cfg.contact_dim
        c = _as_tensor(particles, dev, "particles", (None, lc))
        n = c.shape[0]
        f = _as_tensor(wrench, dev, "wrench", (6,)).reshape(1, 6).expand(n, 6)
        p = _as_tensor(pose, dev, "pose", (model.cfg.pose_dim,)).reshape(1, -1).expand(n, -1)
        cloud_t = _as_tensor(cloud, dev, "cloud", (None, 3))
        normals_t = _as_tensor(normals, dev, "normals", (cloud_t.shape[0], 3))
        if cloud_t.shape[0] == 0:
            raise FilterError("the visible cloud is empty; nothing to refine on")
        w = cfg.weights
        t = self.timings
        c = c.clone().requires_grad_(lc > 0)
        opt = torch.optim.Adam([c], lr=cfg.lr) if lc > 0 else None
        last_terms: dict[str, Tensor] = {}
        loss_vec = torch.zeros(n, device=dev)
        train = lc > 0 and cfg.epochs > 0
        need_g = cfg.normal_term and w.normal_aligning > 0
        m = cloud_t.shape[0]
        for _ in range(cfg.epochs if train else 1):  # epochs = 0 (or no c): evaluate the loss only
            k = self.rng.choice(m, cfg.points, replace=False) if m > cfg.points else np.arange(m)
            kt = torch.from_numpy(k).to(dev)
            on, nrm = cloud_t[kt], normals_t[kt]
            x, target = on, None
            if cfg.n_off:
                n_out = cfg.n_off - cfg.n_off // 2
                ko = torch.from_numpy(self.rng.integers(0, m, cfg.n_off)).to(dev)
                off = torch.cat(
                    [torch.full((n_out,), cfg.eps_out), torch.full((cfg.n_off - n_out,), -cfg.eps_in)]
                ).to(dev)
                x = torch.cat([on, cloud_t[ko] + off[:, None] * normals_t[ko]])
                target = torch.cat([torch.zeros(on.shape[0], device=dev), off])
            t0 = self._now()
            with torch.enable_grad():
                z = model.force_code(f, c, p)
                wb = self.deform_weights(z)
                t1 = self._now()
                t["hyper"] += t1 - t0
                grads = [torch.empty_like(q) for q in wb] if train else []  # every chunk writes its rows
                step = (cfg.chunk if cfg.chunk is not None else self._auto_chunk(x.shape[0])) or n
                workers = self._workers(-(-n // step))
                bounds = self._chunks(n, step, workers)
                wbd = [q.detach() for q in wb]
                near = (
                    None
                    if self.tree is None or self.nominal is None
                    else _NearestNominal(self.tree, self.nominal, on)
                )
                args = (x, on.shape[0], nrm, target, need_g, train, wbd, grads, near)
                tp = self._now()
                if workers > 1:  # particles split over threads, one intra-op thread each
                    pool = _chunk_pool(workers)
                    results = list(pool.map(self._chunk_pass, bounds, *([a] * len(bounds) for a in args)))
                else:
                    results = [self._chunk_pass(b, *args) for b in bounds]
                wall = self._now() - tp
                busy = sum(sum(r[2]) for r in results)
                scale = wall / busy if workers > 1 and busy > 0 else 1.0  # thread-seconds -> wall share
                for r in results:
                    for key, dt_ in zip(("sdf", "loss", "backward_sdf"), r[2], strict=True):
                        t[key] += dt_ * scale
                loss_vec = torch.cat([r[0] for r in results])
                last_terms = {k_: torch.cat([r[1][k_] for r in results]) for k_ in results[0][1]}
                if not train or opt is None:
                    break
                t4 = self._now()
                opt.zero_grad(set_to_none=True)
                torch.autograd.backward(wb, grads)
                t5 = self._now()
            opt.step()
            t6 = self._now()
            t["backward_hyper"] += t5 - t4
            t["optimizer"] += t6 - t5
        self.calls += 1
        return RefineResult(c.detach(), loss_vec, last_terms, dict(t))

    def _chunk_pass(
        self,
        bounds: tuple[int, int],
        x: Tensor,
        n_on: int,
        nrm: Tensor,
        target: Tensor | None,
        need_g: bool,
        train: bool,
        wb: list[Tensor],
        grads: list[Tensor],
        near: _NearestNominal | None = None,
    ) -> tuple[Tensor, dict[str, Tensor], tuple[float, float, float]]:
        """One chunk's SDF pass, loss and backward: writes its rows of ``grads``; returns its losses, terms
        and seconds (sdf, loss, backward). Thread-safe for disjoint chunks (each has its own tensors)."""
        lo, hi = bounds
        with torch.enable_grad():
            ta = self._now()
            s, dx, g, tape = _sdf_forward(x, self.obj, need_g, [q[lo:hi] for q in wb])
            outs = [s, dx, g] if need_g else [s, dx]
            for t_ in outs if train else []:  # autograd from the loss to the SDF outputs only
                t_.requires_grad_(True)
            tb = self._now()
            terms = self._terms(n_on, x, s, dx, g, nrm, target, need_g, near)
            total = sum(terms[nm] * wt for nm, wt in self._weight_items() if nm in terms)
            tc = self._now()
            if train:
                got = torch.autograd.grad(total.sum(), outs, allow_unused=True)
                grad_g = got[2] if need_g else None
                _sdf_backward(tape, got[0], got[1], grad_g, out=[acc[lo:hi] for acc in grads])
            td = self._now()
        return total.detach(), {k_: v.detach() for k_, v in terms.items()}, (tb - ta, tc - tb, td - tc)

    @staticmethod
    def _chunks(n: int, step: int, workers: int = 1) -> list[tuple[int, int]]:
        """``n`` particles in ``ceil(n / step)`` near-equal chunks, their count rounded up to a multiple of
        ``workers`` (40 by 8: 5 x 8; with 2 workers 4 x 7 + 2 x 6)."""
        k = -(-n // max(step, 1))
        k = min(n, -(-k // workers) * workers)
        cuts = [round(i * n / k) for i in range(k + 1)]
        return [(a, b) for a, b in itertools.pairwise(cuts) if b > a]

    def _workers(self, chunks: int) -> int:
        """Threads for the chunk passes: on CPU with ``torch.get_num_threads() > 1`` and
        :attr:`split_particles`, one per intra-op thread (at most one per chunk); else 1 (intra-op)."""
        if self.device.type != "cpu" or not self.split_particles or chunks < 2:
            return 1
        return min(torch.get_num_threads(), chunks)

    def _auto_chunk(self, points: int) -> int:
        """Particles per SDF pass: all on CUDA; on CPU as many as keep ~64 MB of activations (8 tensors of
        ``points x width`` per particle), 32 for the paper's sizes with 500 points."""
        if self.device.type != "cpu":
            return 0
        widest = max(*self.model.cfg.object_hidden, *self.model.cfg.deform_hidden)
        per_particle = 8 * points * widest * (2 if self.dtype == torch.bfloat16 else 4)
        return max(1, (64 << 20) // per_particle)

    def _now(self) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    def _weight_items(self) -> list[tuple[str, float]]:
        w = self.config.weights
        return [
            ("sdf_regression", w.sdf_regression),
            ("min_correction", w.min_correction),
            ("correspondence", w.correspondence),
            ("normal_aligning", w.normal_aligning),
        ]

    def _terms(
        self,
        n_on: int,
        x: Tensor,
        s: Tensor,
        dx: Tensor,
        g: Tensor,
        normals: Tensor,
        target: Tensor | None,
        need_g: bool,
        near: _NearestNominal | None = None,
    ) -> dict[str, Tensor]:
        opts = self.config.loss
        red = opts.point_reduction
        tgt = torch.zeros_like(s) if target is None else target.expand_as(s)
        terms = {
            "sdf_regression": clamped_sdf_error(s, tgt, opts.delta, reduction=red),
            "min_correction": dx.norm(dim=-1).mean(dim=1) if red == "mean" else dx.norm(dim=-1).sum(dim=1),
        }
        if self.tree is not None and self.nominal is not None:
            moved = x[None, :n_on] + dx[:, :n_on]
            with torch.no_grad():
                if near is not None:
                    idx_t = near(moved.detach(), dx[:, :n_on].detach().norm(dim=-1))
                else:
                    q = moved.detach().reshape(-1, 3).cpu().numpy()
                    idx = self.tree.query(q, workers=-1 if q.shape[0] > 50000 else 1)[1]
                    idx_t = torch.from_numpy(idx).to(self.device).reshape(moved.shape[:2])
            nearest = self.nominal[idx_t]
            sq = (moved - nearest).pow(2).sum(dim=-1)
            terms["correspondence"] = sq.mean(dim=1)
        if need_g:
            terms["normal_aligning"] = normal_alignment(
                g[:, :n_on], normals[None].expand(s.shape[0], -1, -1), opts.normal_similarity, red
            )
        return terms


def refine(
    model: Virdo,
    alpha: Tensor,
    particles: Tensor,
    wrench: Any,
    pose: Any,
    cloud: Any,
    normals: Any,
    *,
    nominal: Any | None = None,
    config: RefineConfig | None = None,
    rng: np.random.Generator | None = None,
    engine: RefineEngine | None = None,
) -> RefineResult:
    """Refine (paper Alg. 1): ``cfg.epochs`` Adam steps on L_geo for every particle, in one batched pass each.

    Args:
        model: the trained network (frozen here: only the particles get gradients).
        alpha: ``(d,)`` the object code.
        particles: ``(n, l_c)`` contact latents.
        wrench: ``(6,)`` the measured f_t. pose: ``(pose_dim,)`` p_t.
        cloud, normals: ``(M, 3)`` the visible cloud and its normals, normalized wrist frame.
        nominal: ``(K, 3)`` nominal surface points for the correspondence term (``None``: term left out).
        config: :class:`RefineConfig`. rng: subsampling. engine: reuse a :class:`RefineEngine` (it must have
            been built for the same model, alpha and nominal); the filter keeps one.
    """
    if engine is None:
        engine = RefineEngine(model, alpha, nominal, config, rng)
    return engine.refine(particles, wrench, pose, cloud, normals)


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
        res = self.engine.refine(self.particles, f, p, cloud, normals)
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
        self._resampled, _ = resample(c_ref, w, cfg.explore, cfg.prior_std, self.rng)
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
