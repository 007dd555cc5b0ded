"""The VIRDO++ network (paper sections 3.1-3.2): object, deformation, force and action modules in one module.

::

    alpha  = object code of object i (auto-decoder embedding, one row per training object)
    z_t    = F(f_t, c_t, p_t)                        force module: wrench, contact latent, wrist pose
    dx     = D(x | Psi_d(z_t, alpha))                deformation module (hypo-network, weights from Psi_d)
    SDF(x) = O(x + dx | Psi_o(alpha))                object module (hypo-network, weights from Psi_o)
    (f_{t+1}, c_{t+1}) = A(alpha, z_t, a_t)          action module

**Hyper-networks.** O and D are plain ReLU MLPs (:class:`HypoMLP`) that own no parameters: their weights are
generated per sample. :class:`HyperNetwork` walks the hypo-network's parameter shapes (as SIREN's
hyper-network walks its hypo-module's parameters) and builds one small MLP per weight or bias tensor,
code -> hidden -> numel(tensor), with the last layer initialised small (kaiming-normal / 100; biases uniform
in +-1/fan_in, as the original VIRDO code does). Generated weights are applied batched with
``torch.baddbmm``: points ``(B, N, 3)`` with per-sample codes ``(B, ...)`` give ``(B, N, out)``; nothing is
limited to batch size 1.

**Sizes.** :data:`PRESETS` ``"paper"`` has the paper's / original code's sizes: O 3->256->256->256->1,
D 3->256->256->3, hyper-networks with one hidden layer of 256, object code 6 (original ``obj_code_size``),
force code 12 (original ``def_code_size``), contact latent l_c = 6 (paper table). The force and action MLP
widths are not given anywhere; we use two hidden layers of 128. ``"tiny"`` has the same structure with small
widths, for tests.

**Inputs.** ``f`` is the 6-D wrench (N, N*m; sensor frame), ``p`` the wrist pose and ``a`` the action.
Pose parametrization (``pose_dim``): 7 = position (m, base frame) + unit quaternion ``(x, y, z, w)`` as
recorded in ``StepRecord.wrist_pose``; the force module sees the position and the rotation as its first two
rotation-matrix columns (the continuous 6-D representation of Zhou et al. 2019, identical for ``q`` and
``-q``), 9 numbers. ``pose_dim=3`` is position only (the bike chain: fixed orientation). ``action_dim`` is 6
(translation m, rotation rad) or 3. Wrench, position and action are standardized by buffers
(:meth:`Virdo.set_input_statistics`, saved in the state dict) so that newtons and metres reach the MLPs on a
unit scale; ``predict`` returns the wrench in physical units again.

``contact_dim=0`` builds the w/o-c_t ablation (no contact latent in F, A predicts the wrench only).
The device is always passed in (``Virdo(cfg, device=...)``, default CPU); nothing assumes CUDA.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import torch
from torch import Tensor, nn

__all__ = [
    "PRESETS",
    "HyperNetwork",
    "HypoMLP",
    "HypoParams",
    "Virdo",
    "VirdoConfig",
    "pose_features",
    "zero_level_points",
]

HypoParams = dict[str, Tensor]
"""Generated hypo-network parameters: name -> tensor ``(B, *shape)`` (``layers.<i>.weight``: (B, out, in))."""


# ------------------------------------------------------------------------------------------------------------
# Configuration
# ------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VirdoConfig:
    """Every size of the network. ``num_objects`` / ``num_contact_latents`` are set from the training data.

    Attributes:
        num_objects: rows of the object-code embedding (one per training object).
        num_contact_latents: rows of the contact-latent embedding (one per training step; 0 = none).
        object_code_dim: size of alpha.
        object_hidden: hidden widths of O (input 3, output 1).
        deform_hidden: hidden widths of D (input 3, output 3).
        hyper_hidden: width of each per-tensor hyper MLP.
        hyper_layers: hidden layers of each per-tensor hyper MLP (the original code: 1).
        hyper_last_scale: factor on the kaiming-normal init of each hyper MLP's last layer (original: 1e-2).
        force_code_dim: size of z_t.
        contact_dim: l_c, size of c_t (0: the w/o-c_t ablation).
        force_hidden / action_hidden: hidden widths of F and A.
        pose_dim: 7 (position + quaternion x, y, z, w) or 3 (position only).
        action_dim: 6 (translation + rotation) or 3 (translation only).
        object_code_init_std: std of the normal init of alpha (original: 0.1).
        contact_init_std: std of the normal init of the contact latents (the filter's prior N(0, 0.01)).
    """

    num_objects: int = 1
    num_contact_latents: int = 0
    object_code_dim: int = 6
    object_hidden: tuple[int, ...] = (256, 256, 256)
    deform_hidden: tuple[int, ...] = (256, 256)
    hyper_hidden: int = 256
    hyper_layers: int = 1
    hyper_last_scale: float = 1e-2
    force_code_dim: int = 12
    contact_dim: int = 6
    force_hidden: tuple[int, ...] = (128, 128)
    action_hidden: tuple[int, ...] = (128, 128)
    pose_dim: int = 7
    action_dim: int = 6
    object_code_init_std: float = 0.1
    contact_init_std: float = 0.01

    def __post_init__(self) -> None:
        def positive(name: str, v: Any, allow_zero: bool = False) -> None:
            ok = isinstance(v, int) and not isinstance(v, bool) and (v >= 0 if allow_zero else v > 0)
            if not ok:
                need = "an integer >= 0" if allow_zero else "an integer > 0"
                raise ValueError(f"VirdoConfig.{name} must be {need}, got {v!r}")

        for name in ("num_objects", "object_code_dim", "hyper_hidden", "hyper_layers", "force_code_dim"):
            positive(name, getattr(self, name))
        positive("num_contact_latents", self.num_contact_latents, allow_zero=True)
        positive("contact_dim", self.contact_dim, allow_zero=True)
        for name in ("object_hidden", "deform_hidden", "force_hidden", "action_hidden"):
            widths = tuple(getattr(self, name))
            if not widths or any(not isinstance(w, int) or isinstance(w, bool) or w <= 0 for w in widths):
                raise ValueError(
                    f"VirdoConfig.{name} must be a non-empty list of positive widths, got {widths!r}"
                )
            object.__setattr__(self, name, widths)
        if self.pose_dim not in (3, 7):
            raise ValueError(
                f"VirdoConfig.pose_dim must be 7 (position + quaternion x, y, z, w) or 3 (position only), "
                f"got {self.pose_dim!r}"
            )
        if self.action_dim not in (3, 6):
            raise ValueError(f"VirdoConfig.action_dim must be 6 or 3, got {self.action_dim!r}")
        for name in ("hyper_last_scale", "object_code_init_std", "contact_init_std"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"VirdoConfig.{name} must be a finite number > 0, got {v!r}")

    @property
    def pose_feature_dim(self) -> int:
        """Numbers the force module sees for the pose: 9 (position + 6-D rotation) or 3."""
        return 9 if self.pose_dim == 7 else 3

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> VirdoConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown VirdoConfig field(s) {unknown}; known fields: {sorted(known)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> VirdoConfig:
        """A named preset (:data:`PRESETS`) with fields replaced by ``overrides``."""
        if name not in PRESETS:
            raise ValueError(f"unknown model preset {name!r}; choose one of {sorted(PRESETS)}")
        return replace(PRESETS[name], **overrides)


PRESETS: dict[str, VirdoConfig] = {
    "paper": VirdoConfig(),
    # what trains to convergence on a 2-core CPU (virdo.train's "cpu" preset): the paper's structure and
    # code sizes at half the widths
    "cpu": VirdoConfig(
        object_hidden=(128, 128, 128),
        deform_hidden=(128, 128),
        hyper_hidden=64,
        force_hidden=(64, 64),
        action_hidden=(64, 64),
    ),
    "tiny": VirdoConfig(
        object_code_dim=4,
        object_hidden=(32, 32, 32),
        deform_hidden=(32, 32),
        hyper_hidden=16,
        force_code_dim=6,
        force_hidden=(32,),
        action_hidden=(32,),
    ),
}


# ------------------------------------------------------------------------------------------------------------
# Hypo- and hyper-networks
# ------------------------------------------------------------------------------------------------------------


class HypoMLP:
    """A ReLU MLP whose parameters come from outside (one set per sample); it owns no parameters.

    ``in_features -> hidden[0] -> ... -> hidden[-1] -> out_features``, ReLU after every layer but the last.
    """

    def __init__(self, in_features: int, hidden: Sequence[int], out_features: int) -> None:
        widths = [in_features, *hidden, out_features]
        self.layer_sizes: list[tuple[int, int]] = list(itertools.pairwise(widths))

    def param_shapes(self) -> dict[str, tuple[int, ...]]:
        """Name -> shape of every parameter tensor, in application order (what the hyper-network walks)."""
        shapes: dict[str, tuple[int, ...]] = {}
        for i, (fan_in, fan_out) in enumerate(self.layer_sizes):
            shapes[f"layers.{i}.weight"] = (fan_out, fan_in)
            shapes[f"layers.{i}.bias"] = (fan_out,)
        return shapes

    def __call__(self, x: Tensor, params: HypoParams) -> Tensor:
        """Points ``(B, N, in)`` with per-sample parameters ``(B, *shape)`` -> ``(B, N, out)``."""
        h = x
        last = len(self.layer_sizes) - 1
        for i in range(len(self.layer_sizes)):
            w = params[f"layers.{i}.weight"]
            b = params[f"layers.{i}.bias"]
            h = torch.baddbmm(b.unsqueeze(1), h, w.transpose(1, 2))
            if i < last:
                h = torch.relu(h)
        return h


def _mlp(in_features: int, hidden: Sequence[int], out_features: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    widths = [in_features, *hidden]
    for a, b in itertools.pairwise(widths):
        layers += [nn.Linear(a, b), nn.ReLU()]
    layers.append(nn.Linear(widths[-1], out_features))
    return nn.Sequential(*layers)


class HyperNetwork(nn.Module):
    """One MLP per parameter tensor of a :class:`HypoMLP`, mapping a code ``(B, code_dim)`` to its values.

    Each MLP is ``code_dim -> hidden (x layers, ReLU) -> numel(tensor)``. Hidden layers get kaiming-normal
    weights; the last layer gets kaiming-normal weights times ``last_scale`` and a bias uniform in
    ``+-1/fan_in`` (``fan_in`` of the hypo layer for weight tensors, of the hyper layer for bias tensors), so
    that the generated hypo-network starts near a fixed, well-scaled network whatever the code.
    """

    def __init__(self, hypo: HypoMLP, code_dim: int, hidden: int, layers: int, last_scale: float) -> None:
        super().__init__()
        self.code_dim = code_dim
        shapes = hypo.param_shapes()
        self.names: list[str] = list(shapes)
        self.shapes: list[tuple[int, ...]] = [shapes[n] for n in self.names]
        self.nets = nn.ModuleList()
        for name, shape in zip(self.names, self.shapes, strict=True):
            net = _mlp(code_dim, [hidden] * layers, math.prod(shape))
            linears = [m for m in net if isinstance(m, nn.Linear)]
            for lin in linears[:-1]:
                nn.init.kaiming_normal_(lin.weight, a=0.0, nonlinearity="relu", mode="fan_in")
            out = linears[-1]
            with torch.no_grad():
                nn.init.kaiming_normal_(out.weight, a=0.0, nonlinearity="relu", mode="fan_in")
                out.weight.mul_(last_scale)
                bound = 1.0 / (shape[-1] if name.endswith("weight") else hidden)
                out.bias.uniform_(-bound, bound)
            self.nets.append(net)

    def forward(self, code: Tensor) -> HypoParams:
        """``code (B, code_dim)`` -> generated parameters, name -> ``(B, *shape)``."""
        if code.dim() != 2 or code.shape[1] != self.code_dim:
            raise ValueError(f"hyper-network code must be (B, {self.code_dim}), got {tuple(code.shape)}")
        b = code.shape[0]
        return {
            name: net(code).reshape(b, *shape)
            for name, shape, net in zip(self.names, self.shapes, self.nets, strict=True)
        }


# ------------------------------------------------------------------------------------------------------------
# Pose features
# ------------------------------------------------------------------------------------------------------------


def pose_features(pose: Tensor) -> Tensor:
    """``(B, 7)`` position + quaternion (x, y, z, w) -> ``(B, 9)`` position + first two rotation columns.

    ``(B, 3)`` positions pass through unchanged. The quaternion is normalized first; ``q`` and ``-q`` give the
    same features.
    """
    if pose.dim() != 2 or pose.shape[1] not in (3, 7):
        raise ValueError(
            f"pose must be (B, 7) position + quaternion or (B, 3) position, got {tuple(pose.shape)}"
        )
    if pose.shape[1] == 3:
        return pose
    pos, q = pose[:, :3], pose[:, 3:]
    q = q / q.norm(dim=1, keepdim=True).clamp_min(1e-12)
    x, y, z, w = q.unbind(1)
    col0 = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y + z * w), 2 * (x * z - y * w)], dim=1)
    col1 = torch.stack([2 * (x * y - z * w), 1 - 2 * (x * x + z * z), 2 * (y * z + x * w)], dim=1)
    return torch.cat([pos, col0, col1], dim=1)


# ------------------------------------------------------------------------------------------------------------
# The model
# ------------------------------------------------------------------------------------------------------------


class Virdo(nn.Module):
    """VIRDO++: ``Virdo(cfg, device=...)``. See the module docstring for the structure and shapes.

    Parameter groups: :meth:`object_parameters` (Psi_o and the object codes; stage 1) and
    :meth:`dynamics_parameters` (Psi_d, F, A and the contact latents; stage 2). :meth:`freeze_object_module`
    fixes the former for stage 2.
    """

    def __init__(self, cfg: VirdoConfig, device: torch.device | str | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        d, dz, lc = cfg.object_code_dim, cfg.force_code_dim, cfg.contact_dim
        self.object_codes = nn.Embedding(cfg.num_objects, d)
        self.contact_latents = nn.Embedding(cfg.num_contact_latents, lc)
        self.object_hypo = HypoMLP(3, cfg.object_hidden, 1)
        self.object_hyper = HyperNetwork(
            self.object_hypo, d, cfg.hyper_hidden, cfg.hyper_layers, cfg.hyper_last_scale
        )
        self.deform_hypo = HypoMLP(3, cfg.deform_hidden, 3)
        self.deform_hyper = HyperNetwork(
            self.deform_hypo, dz + d, cfg.hyper_hidden, cfg.hyper_layers, cfg.hyper_last_scale
        )
        self.force = _mlp(6 + lc + cfg.pose_feature_dim, cfg.force_hidden, dz)
        self.action = _mlp(d + dz + cfg.action_dim, cfg.action_hidden, 6 + lc)
        with torch.no_grad():
            nn.init.normal_(self.object_codes.weight, 0.0, cfg.object_code_init_std)
            nn.init.normal_(self.contact_latents.weight, 0.0, cfg.contact_init_std)
        self.register_buffer("wrench_mean", torch.zeros(6))
        self.register_buffer("wrench_std", torch.ones(6))
        self.register_buffer("position_mean", torch.zeros(3))
        self.register_buffer("position_std", torch.ones(3))
        self.register_buffer("action_mean", torch.zeros(cfg.action_dim))
        self.register_buffer("action_std", torch.ones(cfg.action_dim))
        self.to(torch.device("cpu") if device is None else torch.device(device))

    # -- parameter groups ---------------------------------------------------------------------------------

    def object_parameters(self) -> Iterator[nn.Parameter]:
        """Psi_o and the object codes (trained in stage 1)."""
        yield from self.object_codes.parameters()
        yield from self.object_hyper.parameters()

    def dynamics_parameters(self) -> Iterator[nn.Parameter]:
        """Psi_d, F, A and the contact latents (trained in stage 2)."""
        yield from self.deform_hyper.parameters()
        yield from self.force.parameters()
        yield from self.action.parameters()
        yield from self.contact_latents.parameters()

    def freeze_object_module(self, frozen: bool = True) -> None:
        """Stop (or restart) gradients into Psi_o and the object codes (stage 2 keeps them fixed)."""
        for p in self.object_parameters():
            p.requires_grad_(not frozen)

    def set_stage(self, stage: int) -> None:
        """``1``: only the object module and codes learn; ``2``: only the dynamics modules and latents."""
        if stage not in (1, 2):
            raise ValueError(f"stage must be 1 or 2, got {stage!r}")
        self.freeze_object_module(stage == 2)
        for p in self.dynamics_parameters():
            p.requires_grad_(stage == 2)

    def set_input_statistics(
        self,
        wrench_mean: Sequence[float] | Tensor,
        wrench_std: Sequence[float] | Tensor,
        position_mean: Sequence[float] | Tensor,
        position_std: Sequence[float] | Tensor,
        action_mean: Sequence[float] | Tensor,
        action_std: Sequence[float] | Tensor,
        min_std: float = 1e-6,
    ) -> None:
        """Set the standardization of wrench (6), position (3) and action (action_dim); stds floored."""
        for name, value, n in (
            ("wrench_mean", wrench_mean, 6),
            ("wrench_std", wrench_std, 6),
            ("position_mean", position_mean, 3),
            ("position_std", position_std, 3),
            ("action_mean", action_mean, self.cfg.action_dim),
            ("action_std", action_std, self.cfg.action_dim),
        ):
            t = torch.as_tensor(value, dtype=torch.float32).reshape(-1)
            if t.numel() != n or not torch.isfinite(t).all():
                raise ValueError(f"{name} must be {n} finite numbers, got {value!r}")
            if name.endswith("std"):
                t = t.clamp_min(min_std)
            getattr(self, name).copy_(t.to(getattr(self, name).device))

    # -- codes --------------------------------------------------------------------------------------------

    def object_code(self, index: int | Tensor) -> Tensor:
        """alpha of training object ``index``: an int gives ``(d,)``, an index tensor ``(B,)`` ``(B, d)``."""
        idx = torch.as_tensor(index, dtype=torch.long, device=self.object_codes.weight.device)
        if ((idx < 0) | (idx >= self.cfg.num_objects)).any():
            raise IndexError(
                f"object index {index!r} out of range: the model has {self.cfg.num_objects} objects"
            )
        return self.object_codes(idx)

    def contact_latent(self, index: int | Tensor) -> Tensor:
        """Learned c_t of training step ``index`` (``(l_c,)`` or ``(B, l_c)``)."""
        idx = torch.as_tensor(index, dtype=torch.long, device=self.contact_latents.weight.device)
        n = self.cfg.num_contact_latents
        if ((idx < 0) | (idx >= n)).any():
            raise IndexError(f"contact latent index {index!r} out of range: the model has {n} latents")
        return self.contact_latents(idx)

    # -- geometry -----------------------------------------------------------------------------------------

    @staticmethod
    def _check_points(points: Tensor, code: Tensor, name: str) -> None:
        if points.dim() != 3 or points.shape[2] != 3:
            raise ValueError(f"points must be (B, N, 3), got {tuple(points.shape)}")
        if code.dim() != 2 or code.shape[0] != points.shape[0]:
            raise ValueError(
                f"{name} must be (B, dim) with B = {points.shape[0]} (points' batch), got {tuple(code.shape)}"
            )

    def object_params(self, alpha: Tensor) -> HypoParams:
        """Psi_o(alpha): ``alpha (B, d)`` -> weights of O, name -> ``(B, *shape)``."""
        return self.object_hyper(alpha)

    def deform_params(self, alpha: Tensor, z: Tensor) -> HypoParams:
        """Psi_d(z, alpha): ``alpha (B, d)``, ``z (B, dz)`` -> weights of D."""
        if z.dim() != 2 or z.shape[0] != alpha.shape[0]:
            raise ValueError(
                f"z must be (B, {self.cfg.force_code_dim}) with B = {alpha.shape[0]}, got {tuple(z.shape)}"
            )
        return self.deform_hyper(torch.cat([z, alpha], dim=1))

    def object_sdf(self, points: Tensor, alpha: Tensor, params: HypoParams | None = None) -> Tensor:
        """Nominal SDF O(x): ``points (B, N, 3)``, ``alpha (B, d)`` -> ``(B, N)``.

        ``params`` (from :meth:`object_params`) skips re-generating the weights.
        """
        self._check_points(points, alpha, "alpha")
        if params is None:
            params = self.object_params(alpha)
        return self.object_hypo(points, params).squeeze(-1)

    def deformation(
        self, points: Tensor, alpha: Tensor, z: Tensor, params: HypoParams | None = None
    ) -> Tensor:
        """D(x): ``points (B, N, 3)`` -> ``dx (B, N, 3)`` such that ``x + dx`` lies in the nominal shape."""
        self._check_points(points, alpha, "alpha")
        if params is None:
            params = self.deform_params(alpha, z)
        return self.deform_hypo(points, params)

    def deformed_sdf(
        self,
        points: Tensor,
        alpha: Tensor,
        z: Tensor,
        object_params: HypoParams | None = None,
        deform_params: HypoParams | None = None,
    ) -> tuple[Tensor, Tensor]:
        """SDF(x) = O(x + D(x)): ``points (B, N, 3)``, ``alpha (B, d)``, ``z (B, dz)``.

        Returns ``(sdf (B, N), dx (B, N, 3))``.
        """
        dx = self.deformation(points, alpha, z, deform_params)
        sdf = self.object_sdf(points + dx, alpha, object_params)
        return sdf, dx

    # -- dynamics -----------------------------------------------------------------------------------------

    def force_code(self, f: Tensor, c: Tensor, p: Tensor) -> Tensor:
        """z_t = F(f_t, c_t, p_t): ``f (B, 6)``, ``c (B, l_c)``, ``p (B, pose_dim)`` -> ``z (B, dz)``."""
        cfg = self.cfg
        b = f.shape[0]
        if f.shape != (b, 6) or c.shape != (b, cfg.contact_dim) or p.shape != (b, cfg.pose_dim):
            raise ValueError(
                f"force_code needs f (B, 6), c (B, {cfg.contact_dim}), p (B, {cfg.pose_dim}); "
                f"got {tuple(f.shape)}, {tuple(c.shape)}, {tuple(p.shape)}"
            )
        fn = (f - self.wrench_mean) / self.wrench_std
        feats = pose_features(p)
        feats = torch.cat([(feats[:, :3] - self.position_mean) / self.position_std, feats[:, 3:]], dim=1)
        return self.force(torch.cat([fn, c, feats], dim=1))

    def predict(self, alpha: Tensor, z: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
        """A(alpha, z_t, a_t) -> ``(f_next (B, 6) in N / N*m, c_next (B, l_c))``."""
        cfg = self.cfg
        b = z.shape[0]
        if alpha.shape != (b, cfg.object_code_dim) or a.shape != (b, cfg.action_dim):
            raise ValueError(
                f"predict needs alpha (B, {cfg.object_code_dim}), z (B, {cfg.force_code_dim}), "
                f"a (B, {cfg.action_dim}); "
                f"got {tuple(alpha.shape)}, {tuple(z.shape)}, {tuple(a.shape)}"
            )
        an = (a - self.action_mean) / self.action_std
        out = self.action(torch.cat([alpha, z, an], dim=1))
        f_next = out[:, :6] * self.wrench_std + self.wrench_mean
        return f_next, out[:, 6:]

    def extra_repr(self) -> str:
        n = sum(p.numel() for p in self.parameters())
        return f"parameters={n:,}"


# ------------------------------------------------------------------------------------------------------------
# Zero level set sampling (for quick Chamfer checks; marching cubes lives with evaluation)
# ------------------------------------------------------------------------------------------------------------


def zero_level_points(
    sdf_fn: Any,
    n: int,
    *,
    generator: torch.Generator,
    device: torch.device | str,
    candidates: int = 16,
    iterations: int = 6,
    tolerance: float = 2e-3,
    bound: float = 1.0,
) -> Tensor:
    """``n`` points on the zero level set of ``sdf_fn`` (``(N, 3) -> (N,)``) inside ``[-bound, bound]^3``.

    Draws ``candidates * n`` uniform points, keeps the ``4 n`` with the smallest ``|sdf|``, moves them by
    Newton steps ``x <- x - s * g / |g|^2`` along the SDF gradient, and returns ``n`` of those that end with
    ``|sdf| < tolerance`` (drawn at random, with replacement if fewer converged). Raises ``ValueError`` when
    none converge (e.g. an untrained network with no surface in the box).
    """
    dev = torch.device(device)
    x = (torch.rand(candidates * n, 3, generator=generator, device=dev) * 2 - 1) * bound
    with torch.no_grad():
        s = sdf_fn(x)
    keep = torch.argsort(s.abs())[: 4 * n]
    x = x[keep]
    for _ in range(iterations):
        x = x.detach().requires_grad_(True)
        with torch.enable_grad():
            s = sdf_fn(x)
            (g,) = torch.autograd.grad(s.sum(), x)
        step = s.detach()[:, None] * g / (g * g).sum(dim=1, keepdim=True).clamp_min(1e-8)
        x = (x.detach() - step).clamp(-bound, bound)
    with torch.no_grad():
        s = sdf_fn(x)
    ok = x[s.abs() < tolerance]
    if ok.shape[0] == 0:
        raise ValueError(
            "no point converged onto the SDF's zero level set inside the box; the shape may be empty "
            "(untrained network?)"
        )
    pick = (
        torch.randint(ok.shape[0], (n,), generator=generator, device=dev)
        if ok.shape[0] < n
        else (torch.randperm(ok.shape[0], generator=generator, device=dev)[:n])
    )
    return ok[pick].detach()
