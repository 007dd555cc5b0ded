"""A tabulated nominal SDF for Refine: O's value and input gradient from a lazily built grid.

During filtering the object network ``O(. | Psi_o(alpha))`` is frozen (``alpha`` is fixed per filter), and
each Refine epoch asks it for ``O(x')`` and ``grad O(x')`` at ``n x N`` deformed points ``x' = x + D(x)``.
At the paper's sizes that is a 3-256-256-256-1 network (two 256 x 256 products forward and two for the
gradient) per point and epoch. :class:`TabulatedObject` answers the same two queries from a grid instead:

- The grid covers ``[-bound, bound]^3`` (the 2 x 2 x 2 normalized box plus a margin) with ``cells`` cells per
  axis, in bricks of ``8^3`` cells. A brick's ``9^3`` nodes hold O's value and exact input gradient (from
  the network, :meth:`ObjectNet.forward_and_gradient`), computed the first time a query point lands in
  the brick: only the bricks near the surface that the particles' points reach are ever built (a few
  hundred of the 32^3 at 256 cells), each once per filter. Building the nominal points' bricks up front
  (:meth:`TabulatedObject.prefetch`) moves most of that work out of the first filter step.
- A query is trilinear interpolation of the value and of the gradient over the point's cell (8 nodes).
  As with the ReLU network itself (whose gradient is piecewise constant), the gradient is treated as
  constant in ``x'`` by Refine's backward: ``dO/dx' = grad O``, no second derivative.
- Points outside the grid go to the network (exact).

The interpolation error is that of trilinear interpolation at the node spacing ``h = 2 bound / cells``
(``h = 0.0094`` normalized units at the default 256 cells, about 0.5 % of the object's length): second order
in ``h`` where O is smooth, first order across the kinks of the ReLU network's linear pieces. The filter's
estimation Chamfer with and without the grid is compared in ``bench/filter.py --chamfer``.

Thread-safe: Refine's chunk passes run on two threads, each querying the same grid; a lock covers the brick
table and the storage (queries interpolate outside the lock, from a storage tensor that growth never
changes in place).
"""

from __future__ import annotations

import math
import threading
import time
from typing import Protocol

import torch
from torch import Tensor

__all__ = ["BRICK", "ObjectNet", "TabulatedObject"]

#: cells per brick edge (a brick stores (BRICK + 1)^3 nodes, its faces duplicated in its neighbours)
BRICK = 8
_NODES = (BRICK + 1) ** 3


class ObjectNet(Protocol):
    """What the grid tabulates: ``xp (P, 3)`` float32 -> ``O(xp) (P,)`` and ``grad_x O (P, 3)``."""

    def forward_and_gradient(self, xp: Tensor) -> tuple[Tensor, Tensor]: ...


class TabulatedObject:
    """O's value and gradient by trilinear interpolation on a lazily built brick grid (module doc).

    Args:
        net: the exact object network (its :meth:`ObjectNet.forward_and_gradient` fills the nodes).
        cells: grid cells per axis (a multiple of :data:`BRICK`).
        bound: the grid covers ``[-bound, bound]^3`` (normalized units).
        build_batch: nodes per network call when building bricks.
    """

    def __init__(
        self,
        net: ObjectNet,
        cells: int = 256,
        bound: float = 1.2,
        build_batch: int = 32768,
        device: torch.device | str = "cpu",
    ) -> None:
        if isinstance(cells, bool) or not isinstance(cells, int) or cells < BRICK or cells % BRICK:
            raise ValueError(f"grid cells must be a positive multiple of {BRICK}, got {cells!r}")
        if not isinstance(bound, int | float) or not math.isfinite(bound) or bound <= 0:
            raise ValueError(f"grid bound must be a finite number > 0, got {bound!r}")
        self.net = net
        self.cells = cells
        self.bound = float(bound)
        self.h = 2.0 * self.bound / cells
        self.bricks = cells // BRICK
        self.build_batch = build_batch
        self.device = dev = torch.device(device)
        self._slot = torch.full((self.bricks**3,), -1, dtype=torch.int64, device=dev)
        self._values = torch.empty(0, 4, device=dev)  # (slots * _NODES, 4): O, dO/dx, dO/dy, dO/dz
        self._used = 0
        self._lock = threading.Lock()
        r = torch.arange(BRICK + 1, device=dev)
        node = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1).reshape(-1, 3)  # (729, 3)
        self._node = node
        c = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], device=dev)
        self._corner = c  # (8, 3)
        self._corner_offset = c @ torch.tensor([(BRICK + 1) ** 2, BRICK + 1, 1], device=dev)  # (8,)
        #: bricks built so far, the network nodes evaluated and the seconds spent building
        self.built = 0
        self.build_seconds = 0.0
        #: points that fell outside the grid (answered by the network)
        self.outside = 0

    # -- building -------------------------------------------------------------------------------------------

    def _build(self, brick_ids: Tensor) -> None:
        """Evaluate the network on the nodes of ``brick_ids`` (unique, not built) and store them (locked)."""
        t0 = time.perf_counter()
        k = brick_ids.shape[0]
        nb = self.bricks
        b3 = torch.stack([brick_ids // (nb * nb), (brick_ids // nb) % nb, brick_ids % nb], dim=1)  # (k, 3)
        idx = b3[:, None, :] * BRICK + self._node[None]  # (k, 729, 3) node indices
        xyz = (idx.reshape(-1, 3).float() * self.h - self.bound).contiguous()
        vals = torch.empty(xyz.shape[0], 4, device=self.device)
        with torch.no_grad():
            for a in range(0, xyz.shape[0], self.build_batch):
                s, g = self.net.forward_and_gradient(xyz[a : a + self.build_batch])
                vals[a : a + self.build_batch, 0] = s
                vals[a : a + self.build_batch, 1:] = g
        need = (self._used + k) * _NODES
        if need > self._values.shape[0]:  # grow into a new tensor: readers keep the old one, still valid
            grown = torch.empty(max(need, 2 * self._values.shape[0]), 4, device=self.device)
            grown[: self._used * _NODES] = self._values[: self._used * _NODES]
            self._values = grown
        self._values[self._used * _NODES : need] = vals
        self._slot[brick_ids] = torch.arange(self._used, self._used + k, device=self.device)
        self._used += k
        self.built += k
        self.build_seconds += time.perf_counter() - t0

    def _cells(self, y: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``y (P, 3)`` -> inside mask, integer cell ``(P_in, 3)`` and fraction ``(P_in, 3)`` of the inside
        points."""
        u = (y + self.bound) / self.h
        inside = ((u >= 0) & (u < self.cells)).all(dim=1)
        u = u[inside] if not bool(inside.all()) else u
        cell = u.floor().long().clamp_(0, self.cells - 1)
        return inside, cell, u - cell

    def prefetch(self, points: Tensor, margin: int = 1) -> None:
        """Build the bricks holding ``points (P, 3)`` and their neighbours within ``margin`` bricks (e.g.
        the nominal surface: the bricks most queries land in)."""
        _, cell, _ = self._cells(points.float())
        b = cell // BRICK
        r = torch.arange(-margin, margin + 1, device=self.device)
        shifts = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1).reshape(-1, 3)
        nb = self.bricks
        bb = (b[:, None, :] + shifts[None]).reshape(-1, 3)
        bb = bb[((bb >= 0) & (bb < nb)).all(dim=1)]
        ids = torch.unique(bb[:, 0] * nb * nb + bb[:, 1] * nb + bb[:, 2])
        with self._lock:
            ids = ids[self._slot[ids] < 0]
            if ids.numel():
                self._build(ids)

    # -- queries --------------------------------------------------------------------------------------------

    def forward_and_gradient(self, xp: Tensor) -> tuple[Tensor, Tensor]:
        """``xp (P, 3)`` float32 -> interpolated ``O(xp) (P,)`` and ``grad O (P, 3)`` (the network's outside
        the grid)."""
        inside, cell, frac = self._cells(xp)
        nb = self.bricks
        b = cell // BRICK
        loc = cell - b * BRICK
        bid = (b[:, 0] * nb + b[:, 1]) * nb + b[:, 2]
        with self._lock:
            slot = self._slot[bid]
            missing = slot < 0
            if bool(missing.any()):
                self._build(torch.unique(bid[missing]))
                slot = self._slot[bid]
            values = self._values
        base = slot * _NODES + (loc[:, 0] * (BRICK + 1) + loc[:, 1]) * (BRICK + 1) + loc[:, 2]
        v = values[base[:, None] + self._corner_offset[None]]  # (P, 8, 4)
        # trilinear weights: prod over axes of (f if corner bit else 1 - f)
        c = self._corner[None]  # (1, 8, 3)
        f = frac[:, None, :]
        w = torch.where(c.bool(), f, 1.0 - f).prod(dim=2)  # (P, 8)
        out = (w[:, :, None] * v).sum(dim=1)  # (P, 4) (a batched 1 x 8 product is ~20x slower)
        if bool(inside.all()):
            return out[:, 0], out[:, 1:]
        s = torch.empty(xp.shape[0], device=xp.device)
        g = torch.empty(xp.shape[0], 3, device=xp.device)
        s[inside], g[inside] = out[:, 0], out[:, 1:]
        far = ~inside
        self.outside += int(far.sum())
        with torch.no_grad():
            s_far, g_far = self.net.forward_and_gradient(xp[far].contiguous())
        s[far], g[far] = s_far, g_far
        return s, g

    @property
    def memory_bytes(self) -> int:
        """Bytes of node storage allocated (values of the built bricks and the spare capacity)."""
        return self._values.numel() * self._values.element_size()
