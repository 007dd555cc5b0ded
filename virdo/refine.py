"""The Refine step of the particle filter (paper Alg. 1): gradient descent on L_geo for every particle.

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
  ops where no C compiler is found), in bfloat16 and in float32 (AVX2 CPUs: one pass instead of a
  GEMM call with an inner dimension of 3 and a mask pass). ``dtype="float32"`` gives the exact path.
- O can come from a tabulated grid instead of the network (``RefineConfig.object_grid``,
  :mod:`virdo.sdf_grid`): it is frozen during filtering, so its value and gradient at the deformed points
  are interpolated from nodes evaluated once per object, near the surface; D, which depends on the
  particle, stays a network. Particles the filter already refined at the previous step (*warm*) can run
  fewer epochs, or none (``RefineConfig.warm_epochs``; with 0 they are only evaluated), and the explorers
  drawn beside them fewer than ``epochs`` (``RefineConfig.explorer_epochs``); Adam then keeps a step count
  per particle (:class:`_Adam`). ``RefineConfig.fast()`` is the grid with both, what live estimation uses.
- On CPU the SDF pass runs a cache-sized chunk of particles at a time (forward, loss and backward
  together; ``RefineConfig.chunk``). With ``torch.get_num_threads() > 1`` the chunks are split over that
  many threads, each running its products on one intra-op thread (``RefineEngine.split_particles``): the
  threads meet once per epoch instead of at every product, and one thread's Python overlaps the other's
  products. The hyper-networks and Adam keep all intra-op threads. Same numbers as one thread (up to
  rounding: the chunks differ).
- On Linux/glibc an application may let the allocator keep freed blocks (:func:`keep_freed_memory`,
  ``mallopt``, once per process): otherwise every chunk's few-MB activations are returned to the OS when
  freed and page-faulted in again (~45k faults per filter step with one thread, ~160k with two; then ~10).
  That is a process-wide setting, so this library never makes it on import or on building an engine: the
  caller asks (``rig eval``, ``rig collect --live``, ``rig estimate`` and ``bench/filter.py`` do).
- Nearest nominal points for the correspondence term come from a k-d tree built once, queried once per
  epoch for the cloud points' 16 nearest candidates (every particle moves the same points by its own
  small correction; a distance bound says when the best candidate is provably the nearest, the rest are
  queried: :class:`_NearestNominal`).

The refined particles' losses reported (and used by ``"min_loss"``) are those of the last epoch's forward
pass, i.e. just before its update step.

The filter around it (weights, resampling, propagation, the point estimate) is :mod:`virdo.filter`.
"""

from __future__ import annotations

import ctypes
import hashlib
import itertools
import math
import platform
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from rig.errors import RigError
from virdo.losses import (
    LossOptions,
    LossWeights,
    clamped_sdf_error,
    normal_alignment,
)
from virdo.model import Virdo
from virdo.native import NativeKernels, kernels
from virdo.sdf_grid import BRICK, TabulatedObject

__all__ = [
    "FilterError",
    "RefineConfig",
    "RefineEngine",
    "RefineResult",
    "keep_freed_memory",
    "refine",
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
        fused_kernels: on CPU, run the short products and their ReLU masks as fused kernels
            (:mod:`virdo.native`; bfloat16 or float32; PyTorch ops where they cannot be built).
        object_grid: O's value and gradient from a grid of this many cells per axis over the normalized
            box (:mod:`virdo.sdf_grid`, trilinear, built lazily near the surface, shared by every engine of
            the same object network in the process); 0 = the network for every query (exact).
        warm_epochs: epochs for *warm* particles, those the filter refined at the previous step and
            propagated (its explorers and every particle at t = 0 are cold and run ``epochs``); a warm one
            takes part in the first ``warm_epochs - 1`` epochs and in the last, whose forward pass gives
            every particle's reported loss on the same subsample. 0: warm particles are not moved, only
            evaluated in the last epoch (a forward pass, no backward). ``None`` = ``epochs`` for all (the
            paper).
        explorer_epochs: epochs for cold particles refined beside warm ones (the filter's explorers, drawn
            fresh from the prior at t >= 1), in the same pattern: the first ``explorer_epochs - 1`` and the
            last. Every particle at t = 0 is cold with no warm one beside it and runs ``epochs``. ``None`` =
            ``epochs``. Only with ``warm_epochs`` set.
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
    object_grid: int = 0
    warm_epochs: int | None = None
    explorer_epochs: int | None = None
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
        g = self.object_grid
        if isinstance(g, bool) or not isinstance(g, int) or g < 0 or g % BRICK:
            raise FilterError(
                f"RefineConfig.object_grid must be 0 (off) or a positive multiple of {BRICK} "
                f"(cells per axis, e.g. 256), got {g!r}"
            )
        for name, lo in (("warm_epochs", 0), ("explorer_epochs", 1)):
            we = getattr(self, name)
            if we is not None and (isinstance(we, bool) or not isinstance(we, int) or we < lo):
                raise FilterError(f"RefineConfig.{name} must be an integer >= {lo} or None, got {we!r}")
        if self.explorer_epochs is not None and self.warm_epochs is None:
            raise FilterError(
                "RefineConfig.explorer_epochs needs warm_epochs: explorers are the cold particles refined "
                "beside warm ones; set warm_epochs too (RefineConfig.fast() does), or leave it None"
            )

    @classmethod
    def fast(cls, **overrides: Any) -> RefineConfig:
        """The settings that keep pace with a running rig (``rig collect --live``, ``rig estimate``): O from
        a 256-cell grid; warm particles only evaluated (``warm_epochs = 0``), the explorers beside them 8
        epochs, every particle at t = 0 ``epochs``. ``bench/filter.py`` measures their time and their
        Chamfer against the exact step's (synthetic paddles and recorded trajectories); the figures behind
        the choice are in ``docs/results/filter_speed.md`` (on recorded trajectories one Adam step more for
        the warm particles changed the estimation Chamfer by < 0.1 %, 8 explorer epochs instead of 10 by
        +0.4 %)."""
        return cls(**{"object_grid": 256, "warm_epochs": 0, "explorer_epochs": 8, **overrides})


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

    bfloat16 or float32 on CPU: oneDNN's linear with ``W`` reordered once into its blocked layout
    (``mkldnn._reorder_linear_weight`` / ``_linear_pointwise``, what PyTorch's own compiler uses for frozen
    weights; ReLU fused into the product). A plain bf16 ``linear`` reorders ``W`` on every call: for Psi_d's
    (65536, 256) layer that is most of its time (~2.5x); in float32 the blocked layout halves that layer's
    time for the filter's 10 to 40 rows (measured on an AVX2 CPU, 2 threads: 10 rows 18 -> 5.8 ms, 40 rows
    29 -> 14 ms; its transpose for the backward 17 -> 7 and 22 -> 14 ms). Anywhere else, or where the build
    lacks those operators, a plain ``linear``."""

    def __init__(self, w: Tensor, b: Tensor | None, rows: int) -> None:
        self.w: Tensor | None = w.contiguous()
        self.b = b
        self.packed: Tensor | None = None
        packable = w.dtype in (torch.bfloat16, torch.float32) and w.device.type == "cpu"
        if packable and torch.backends.mkldnn.is_available():
            try:
                self.packed = torch.ops.mkldnn._reorder_linear_weight(self.w, rows)
            except (AttributeError, RuntimeError):
                self.packed = None
        if self.packed is not None:
            self.w = None  # the blocked copy is all a call needs (Psi_d's layer: 67 MB in float32)

    def __call__(self, x: Tensor, relu: bool = False) -> Tensor:
        if self.packed is not None:
            attr = "relu" if relu else "none"
            return torch.ops.mkldnn._linear_pointwise(x, self.packed, self.b, attr, [], "")
        assert self.w is not None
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
        #: fused kernels for D's products with this net (CPU; :func:`_sdf_forward`)
        self.kernels = kern
        self.hidden = [ws[i].contiguous().to(dtype) for i in range(1, n_layers - 1)]  # (out, in)
        self.hidden_fw = [_PackedLinear(w, bs[i + 1].to(dtype), 4096) for i, w in enumerate(self.hidden)]
        lh, ll = _hi_lo(ws[-1], dtype)  # (1, H)
        self.last_t = (lh if ll is None else torch.cat([lh, ll])).t().contiguous()  # (H, 1 | 2)
        self.last_b = bs[-1]
        self.last_row = lh[0]  # (H,) its gradient pass
        gh, gl = _hi_lo(w0, dtype)
        self.first_grad = gh.contiguous() if gl is None else torch.cat([gh, gl], dim=1).contiguous()
        self.table: Any = None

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

    With the object net's fused kernels (CPU, :mod:`virdo.native`) the products with 3 terms and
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
        h = kern.small_k(
            ws[0], x.t().contiguous()[None], bias=bs[0].float().contiguous(), relu=True, dtype=dt
        )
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
    src = obj.table if obj.table is not None else obj
    s, v = src.forward_and_gradient((x[None] + dx).reshape(n * npts, 3))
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
            u = kern.small_k(wts[last], vt.contiguous(), mask=hs[last - 1], dtype=dt)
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
            d_a = kern.small_k(wts[i], delta.contiguous(), mask=hs[i - 1], dtype=dt)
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
                d_y = kern.small_k(ws[0], grad_g.transpose(1, 2).contiguous(), mask=hs[0], dtype=dt)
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

#: glibc ``mallopt`` parameters and the values :func:`keep_freed_memory` sets (bytes)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD, _M_ARENA_MAX = -1, -3, -8
_MMAP_THRESHOLD = 32 << 20  # glibc's own upper limit for the dynamic threshold (64-bit)
_TRIM_THRESHOLD = 1 << 30


def keep_freed_memory() -> None:
    """A process-wide allocator setting for applications that run Refine (never made by this library on
    its own): let glibc's allocator keep freed blocks for reuse instead of returning them to the OS (once per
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


class _Adam:
    """Adam on the rows of ``c (n, l_c)`` in place, each row with its own step count (torch.optim.Adam's
    update and defaults: betas (0.9, 0.999), eps 1e-8): rows that sit out an epoch keep their moments."""

    def __init__(
        self, c: Tensor, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8
    ) -> None:
        self.c, self.lr, self.betas, self.eps = c, lr, betas, eps
        self.m = torch.zeros_like(c)
        self.v = torch.zeros_like(c)
        self.steps = torch.zeros(c.shape[0], 1, dtype=torch.float64, device=c.device)

    def step(self, grad: Tensor, rows: Tensor | None) -> None:
        """One Adam step on ``rows`` (``None``: every row) with their gradient ``grad``."""
        b1, b2 = self.betas
        sel = slice(None) if rows is None else rows
        m = self.m[sel] * b1 + grad * (1 - b1)
        v = self.v[sel] * b2 + grad * grad * (1 - b2)
        k = self.steps[sel] + 1
        self.m[sel], self.v[sel], self.steps[sel] = m, v, k
        bc1 = (1 - b1**k).float()
        bc2 = (1 - b2**k).float()
        self.c[sel] -= (self.lr / bc1) * m / (v.sqrt() / bc2.sqrt() + self.eps)


_GRIDS: OrderedDict[tuple[Any, ...], TabulatedObject] = OrderedDict()
_GRIDS_KEPT = 4


def _shared_grid(obj: _ObjectNet, cells: int) -> TabulatedObject:
    """The process's grid for this object network (keyed by its weights' bytes, so a changed model never
    gets a stale grid; the last few are kept): every filter of one object and model shares its bricks."""
    h = hashlib.sha256()
    for t in (obj.first_t, *obj.hidden, obj.last_t, obj.last_b):
        h.update(t.detach().float().cpu().contiguous().numpy().tobytes())
    key = (cells, str(obj.first_t.device), str(obj.dtype), h.hexdigest())
    with _POOL_LOCK:
        grid = _GRIDS.get(key)
        if grid is None:
            grid = _GRIDS[key] = TabulatedObject(obj, cells, device=obj.first_t.device)
            while len(_GRIDS) > _GRIDS_KEPT:
                _GRIDS.popitem(last=False)
        else:
            _GRIDS.move_to_end(key)
        return grid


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
        fused = self.device.type == "cpu" and self.config.fused_kernels
        self.obj = _ObjectNet(model, self.alpha, self.dtype, kernels() if fused else None)
        if self.config.object_grid:
            self.obj.table = _shared_grid(self.obj, self.config.object_grid)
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
            if self.obj.table is not None:
                self.obj.table.prefetch(self.nominal)
        # Psi_d: every hyper MLP, with alpha's share of the first layer folded into its bias
        hyper = model.deform_hyper
        dz = model.cfg.force_code_dim
        self._hyper: list[tuple[Tensor, Tensor, list[_HyperLayer], tuple[int, ...]]] = []
        rows = 40  # the paper's particle count: the prepacked layout's row block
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

    def refine(
        self,
        particles: Tensor,
        wrench: Any,
        pose: Any,
        cloud: Any,
        normals: Any,
        warm: Any | None = None,
    ) -> RefineResult:
        """Refine ``particles (n, l_c)`` on one observation (the module doc's L_geo); see :func:`refine`.

        ``warm (n,)`` bool: the particles that were refined at the previous step (the filter's propagated
        ones); with ``RefineConfig.warm_epochs`` they run fewer epochs (the class doc). ``None``: all cold.
        """
        cfg = self.config
        model = self.model
        dev = self.device
        lc = model.cfg.contact_dim
        c = _as_tensor(particles, dev, "particles", (None, lc)).clone()
        n = c.shape[0]
        f = _as_tensor(wrench, dev, "wrench", (6,)).reshape(1, 6)
        p = _as_tensor(pose, dev, "pose", (model.cfg.pose_dim,)).reshape(1, -1)
        cloud_t = _as_tensor(cloud, dev, "cloud", (None, 3))
        normals_t = _as_tensor(normals, dev, "normals", (cloud_t.shape[0], 3))
        if cloud_t.shape[0] == 0:
            raise FilterError("the visible cloud is empty; nothing to refine on")
        epochs = cfg.epochs
        active_at = self._schedule(n, warm)
        w = cfg.weights
        t = self.timings
        adam = _Adam(c, cfg.lr)
        last_terms: dict[str, Tensor] = {}
        loss_vec = torch.zeros(n, device=dev)
        train = lc > 0 and epochs > 0
        need_g = cfg.normal_term and w.normal_aligning > 0
        m = cloud_t.shape[0]
        history: list[Tensor] = []
        #: every epoch's losses of the particles it refined (diagnostics), and the particle-epochs run
        self.last_history = history
        self.last_particle_epochs = 0
        for epoch in range(epochs if train else 1):  # epochs = 0 (or no c): evaluate the loss only
            # rows refined (None: every particle) and rows only evaluated (warm ones with warm_epochs = 0)
            rows, frozen = active_at(epoch) if train else (None, None)
            k = self.rng.choice(m, cfg.points, replace=False) if m > cfg.points else np.arange(m)
            if rows is not None and rows.numel() == 0 and frozen is None:
                continue  # every particle is warm and sits this epoch out (the draw keeps the rng stream)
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
            tree, nom = self.tree, self.nominal
            near = None if tree is None or nom is None else _NearestNominal(tree, nom, on)
            groups = [(rows, train)] if frozen is None else [(rows, True), (frozen, False)]
            for sel, trains in groups:
                if sel is not None and sel.numel() == 0:
                    continue
                ca = (c if sel is None else c[sel]).detach().requires_grad_(trains)
                got, terms = self._pass(
                    ca, f, p, x, on.shape[0], nrm, target, need_g, trains, near, sel, adam
                )
                if frozen is None:
                    history.append(got)
                if sel is None:
                    loss_vec, last_terms = got.clone(), terms  # history keeps its own epoch's
                else:
                    loss_vec[sel] = got
                    for k_, v_ in terms.items():
                        last_terms.setdefault(k_, torch.zeros(n, device=dev))[sel] = v_
            if frozen is not None:  # the refined and the evaluated rows together are every particle
                history.append(loss_vec.clone())
            if not train:
                break
        self.calls += 1
        return RefineResult(c, loss_vec, last_terms, dict(t))

    def _pass(
        self,
        ca: Tensor,
        f: Tensor,
        p: Tensor,
        x: Tensor,
        n_on: int,
        nrm: Tensor,
        target: Tensor | None,
        need_g: bool,
        train: bool,
        near: _NearestNominal | None,
        rows: Tensor | None,
        adam: _Adam,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """One epoch's pass over particles ``ca`` (rows ``rows`` of the refined set, ``None``: all): Psi_d,
        the chunked SDF passes with their losses and, when ``train``, the backward and the Adam step of
        those rows. Returns their losses and loss terms."""
        cfg = self.config
        t = self.timings
        na = ca.shape[0]
        self.last_particle_epochs += na
        t0 = self._now()
        with torch.enable_grad() if train else torch.no_grad():
            z = self.model.force_code(f.expand(na, 6), ca, p.expand(na, -1))
            wb = self.deform_weights(z)
            t1 = self._now()
            t["hyper"] += t1 - t0
            grads = [torch.empty_like(q) for q in wb] if train else []  # every chunk writes its rows
            step = (cfg.chunk if cfg.chunk is not None else self._auto_chunk(x.shape[0])) or na
            # at least one chunk per thread when there are particles enough (an epoch of the 10
            # explorers alone: 2 x 5 on two threads, not 10 on one)
            workers = self._workers(max(-(-na // step), na))
            bounds = self._chunks(na, step, workers)
            wbd = [q.detach() for q in wb]
            args = (x, n_on, nrm, target, need_g, train, wbd, grads, near)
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
            got = torch.cat([r[0] for r in results])
            terms = {k_: torch.cat([r[1][k_] for r in results]) for k_ in results[0][1]}
            if not train:
                return got, terms
            t4 = self._now()
            torch.autograd.backward(wb, grads)
            t5 = self._now()
        assert ca.grad is not None
        adam.step(ca.grad, rows)
        t6 = self._now()
        t["backward_hyper"] += t5 - t4
        t["optimizer"] += t6 - t5
        return got, terms

    def _schedule(self, n: int, warm: Any | None) -> Callable[[int], tuple[Tensor | None, Tensor | None]]:
        """``epoch -> (rows refined, rows only evaluated)`` (``None``: all / none): warm particles take part
        in the first ``warm_epochs - 1`` epochs and the last (with ``warm_epochs = 0`` they are only
        evaluated, in the last), cold ones beside them (explorers) in the first ``explorer_epochs - 1`` and
        the last, or in all (:class:`RefineConfig`)."""
        cfg = self.config
        last = cfg.epochs - 1
        we = cfg.warm_epochs
        if warm is None or we is None or we >= cfg.epochs:
            return lambda epoch: (None, None)
        wm = torch.as_tensor(warm, dtype=torch.bool, device=self.device).reshape(-1)
        if wm.shape[0] != n:
            raise FilterError(f"warm must have one flag per particle ({n}), got {wm.shape[0]}")
        if not bool(wm.any()):
            return lambda epoch: (None, None)
        xe = min(cfg.explorer_epochs or cfg.epochs, cfg.epochs)
        cold_rows = torch.nonzero(~wm).reshape(-1)
        warm_rows = torch.nonzero(wm).reshape(-1)

        def rows(epoch: int) -> tuple[Tensor | None, Tensor | None]:
            warm_in = epoch < we - 1 or (epoch == last and we >= 1)
            cold_in = epoch < xe - 1 or epoch == last
            frozen = warm_rows if epoch == last and we == 0 else None
            if warm_in and cold_in:
                return None, None
            if cold_in:
                return cold_rows, frozen
            return (warm_rows if warm_in else cold_rows[:0]), None

        return rows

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
