"""Surfaces from signed distance functions: grid evaluation, marching cubes, surface sampling.

The evaluation protocol of the paper: mesh the SDF's zero level set over ``[-1, 1]^3`` (the normalized box)
with marching cubes, then draw 5600 points on the mesh for the Chamfer distance
(:func:`virdo.metrics.chamfer_x1e3`).

**Grid and index decoding.** The grid has ``R`` samples per axis, ``x_i = -bound + i * h`` with
``h = 2 * bound / (R - 1)``, so both faces of the box are sampled. The volume is stored C-ordered,
``volume[i, j, k] = sdf(x_i, y_j, z_k)``, and a flat index ``q`` decodes as ``i = q // R^2``,
``j = (q // R) % R``, ``k = q % R`` (:func:`decode_flat_index`). The original VIRDO code decoded flat indices
with a true division where an integer division belongs, which shears the grid; here the decoding is written
out once, used to build every query point, and tested against ``numpy.unravel_index``.

**Evaluation in chunks.** ``sdf_fn`` takes ``(K, 3)`` float32 tensors and returns ``(K,)``; the grid is fed in
chunks of ``chunk`` points under ``torch.inference_mode`` so memory stays bounded at any resolution.

**Coarse-to-fine** (``coarse``, on by default for ``R >= 64``): the SDF is first sampled on a grid ``coarse``
times sparser; only the fine cells of coarse cells whose ``|sdf|`` is below ``band`` coarse-cell diagonals
are evaluated at full resolution, the others take the coarse value (trilinearly upsampled). Where the SDF is
a (near) distance function this changes no vertex: a cell farther than one diagonal from the surface cannot
contain it. The network's SDF is trained as a clamped distance (|s| clipped at 0.3), so the default band of
2 diagonals leaves margin; pass ``coarse=1`` for the plain dense evaluation.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from rig.errors import RigError

__all__ = [
    "Mesh",
    "MeshError",
    "decode_flat_index",
    "evaluate_grid",
    "grid_coordinates",
    "grid_points",
    "marching_cubes",
    "marching_cubes_at",
    "reconstruct",
    "refined_volume",
    "sample_surface",
    "surface_points",
]

SdfFn = Callable[[Tensor], Tensor]
"""``(K, 3)`` float32 points -> ``(K,)`` signed distances (negative inside)."""


class MeshError(RigError, ValueError):
    """An SDF without a surface in the box, or bad mesh / grid arguments."""


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh: ``vertices (V, 3)`` float64 coordinates, ``faces (F, 3)`` int64 vertex indices.

    Faces are oriented with outward normals for an SDF that is negative inside.
    """

    vertices: np.ndarray
    faces: np.ndarray

    def area(self) -> float:
        return float(_triangle_areas(self.vertices, self.faces).sum())


# ------------------------------------------------------------------------------------------------------------
# Grid
# ------------------------------------------------------------------------------------------------------------


def _check_resolution(resolution: int) -> int:
    if isinstance(resolution, bool) or not isinstance(resolution, int | np.integer) or resolution < 2:
        raise MeshError(f"grid resolution must be an integer >= 2 (samples per axis), got {resolution!r}")
    return int(resolution)


def _check_bound(bound: float) -> float:
    if not isinstance(bound, int | float) or not math.isfinite(bound) or bound <= 0:
        raise MeshError(f"bound must be a finite number > 0 (the box is [-bound, bound]^3), got {bound!r}")
    return float(bound)


def decode_flat_index(flat: np.ndarray, resolution: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """C-order flat grid indices ``q`` -> ``(i, j, k)``, ``q = (i * R + j) * R + k``, in integers."""
    r = _check_resolution(resolution)
    q = np.asarray(flat)
    if not np.issubdtype(q.dtype, np.integer):
        raise MeshError(f"flat grid indices must be integers, got dtype {q.dtype}")
    if q.size and (q.min() < 0 or q.max() >= r**3):
        raise MeshError(f"flat grid indices must lie in [0, {r**3}) for resolution {r}")
    q = q.astype(np.int64)
    return q // (r * r), (q // r) % r, q % r


def grid_coordinates(resolution: int, bound: float = 1.0) -> np.ndarray:
    """The ``R`` sample coordinates of one axis: ``-bound + i * 2 bound / (R - 1)``, both ends included."""
    r = _check_resolution(resolution)
    b = _check_bound(bound)
    return -b + np.arange(r, dtype=np.float64) * (2.0 * b / (r - 1))


def grid_points(resolution: int, bound: float = 1.0, flat: np.ndarray | None = None) -> np.ndarray:
    """Query points of the grid at the given flat indices (default: all ``R^3``, C order): ``(K, 3)``."""
    r = _check_resolution(resolution)
    axis = grid_coordinates(r, bound)
    q = np.arange(r**3, dtype=np.int64) if flat is None else np.asarray(flat)
    i, j, k = decode_flat_index(q, r)
    return np.stack([axis[i], axis[j], axis[k]], axis=1)


def _eval_points(sdf_fn: SdfFn, points: np.ndarray, chunk: int, device: torch.device | str) -> np.ndarray:
    if not isinstance(chunk, int) or chunk < 1:
        raise MeshError(f"chunk must be an integer >= 1, got {chunk!r}")
    out = np.empty(points.shape[0], dtype=np.float64)
    with torch.inference_mode():
        for a in range(0, points.shape[0], chunk):
            x = torch.as_tensor(points[a : a + chunk], dtype=torch.float32, device=device)
            s = sdf_fn(x)
            if not isinstance(s, Tensor) or s.shape != (x.shape[0],):
                got = tuple(s.shape) if isinstance(s, Tensor) else type(s).__name__
                raise MeshError(
                    f"sdf_fn must map (K, 3) points to a (K,) tensor, got {got} for K={x.shape[0]}"
                )
            out[a : a + chunk] = s.detach().double().cpu().numpy()
    if not np.isfinite(out).all():
        raise MeshError("the SDF returned NaN or infinite values on the grid")
    return out


def evaluate_grid(
    sdf_fn: SdfFn,
    resolution: int = 128,
    bound: float = 1.0,
    *,
    chunk: int = 65536,
    device: torch.device | str = "cpu",
    coarse: int | None = None,
    band: float = 2.0,
) -> np.ndarray:
    """``(R, R, R)`` float64 volume ``V[i, j, k] = sdf(x_i, y_j, z_k)`` (see the module doc for ``coarse``).

    ``coarse``: the sparsity factor of the first pass (``None``: 4 for ``R >= 64``, else dense; 1: dense).
    ``band``: fine cells are evaluated where the coarse ``|sdf|`` at a cell corner is below ``band``
    coarse-cell diagonals.
    """
    r = _check_resolution(resolution)
    b = _check_bound(bound)
    if coarse is None:
        coarse = 4 if r >= 64 else 1
    if isinstance(coarse, bool) or not isinstance(coarse, int) or coarse < 1:
        raise MeshError(f"coarse must be an integer >= 1, got {coarse!r}")
    if not isinstance(band, int | float) or not band > 0:
        raise MeshError(f"band must be a number > 0 (coarse-cell diagonals), got {band!r}")
    if coarse == 1 or r <= 2 * coarse:
        return _eval_points(sdf_fn, grid_points(r, b), chunk, device).reshape(r, r, r)

    # coarse samples: every coarse-th fine index, plus the last one (the last cell may be shorter)
    idx = np.unique(np.r_[np.arange(0, r, coarse), r - 1])
    nc = idx.size - 1  # coarse cells per axis
    coords = grid_coordinates(r, b)
    pts = np.stack(np.meshgrid(coords[idx], coords[idx], coords[idx], indexing="ij"), axis=-1)
    vc = _eval_points(sdf_fn, pts.reshape(-1, 3), chunk, device).reshape(idx.size, idx.size, idx.size)
    diag = math.sqrt(3.0) * coarse * (2.0 * b / (r - 1))
    small = np.abs(vc) < band * diag
    near = np.zeros((nc, nc, nc), dtype=bool)  # a cell is near when one of its 8 corners is
    for di in (0, 1):
        for dj in (0, 1):
            for dk in (0, 1):
                near |= small[di : nc + di, dj : nc + dj, dk : nc + dk]
    # per axis: the coarse cell of each fine index (lo corner) and its linear weight
    f = np.arange(r)
    cell = np.clip(np.searchsorted(idx, f, side="right") - 1, 0, nc - 1)
    w = (f - idx[cell]) / (idx[cell + 1] - idx[cell])
    volume = vc
    for ax in range(3):  # trilinear upsampling, one axis at a time
        lo = np.take(volume, cell, axis=ax)
        hi = np.take(volume, cell + 1, axis=ax)
        shape = [1, 1, 1]
        shape[ax] = r
        volume = lo + (hi - lo) * w.reshape(shape)
    volume = np.ascontiguousarray(volume)
    # fine samples on near cells (border samples belong to both neighbouring cells)
    incidence = ((f[:, None] >= idx[None, :-1]) & (f[:, None] <= idx[None, 1:])).astype(np.float64)
    hits = np.einsum(
        "ia,jb,kc,abc->ijk", incidence, incidence, incidence, near.astype(np.float64), optimize=True
    )
    flat = np.flatnonzero(hits.reshape(-1) > 0)
    if flat.size:
        volume.reshape(-1)[flat] = _eval_points(sdf_fn, grid_points(r, b, flat), chunk, device)
    return volume


# ------------------------------------------------------------------------------------------------------------
# Marching cubes, sampling
# ------------------------------------------------------------------------------------------------------------


def marching_cubes(volume: np.ndarray, bound: float = 1.0, level: float = 0.0) -> Mesh:
    """The ``level`` set of a volume ``V[i, j, k]`` sampled at ``(x_i, y_j, z_k)`` (:func:`grid_coordinates`).

    Raises :class:`MeshError` when the volume does not cross ``level`` (no surface in the box).
    """
    from skimage import measure

    v = np.asarray(volume, dtype=np.float64)
    if v.ndim != 3 or len(set(v.shape)) != 1 or v.shape[0] < 2:
        raise MeshError(f"volume must be a cube (R, R, R) with R >= 2, got shape {v.shape}")
    b = _check_bound(bound)
    lo, hi = float(v.min()), float(v.max())
    if not lo < level < hi:
        raise MeshError(
            f"the SDF does not cross {level} inside the box (values in [{lo:.4g}, {hi:.4g}]): no surface to "
            "mesh; an untrained or diverged network, or a shape outside [-1, 1]^3"
        )
    r = v.shape[0]
    h = 2.0 * b / (r - 1)
    verts, faces, _, _ = measure.marching_cubes(
        v, level=level, spacing=(h, h, h), gradient_direction="descent"
    )
    return Mesh(vertices=verts.astype(np.float64) - b, faces=faces.astype(np.int64))


def _level_indices(r: int, factor: int) -> np.ndarray:
    """Fine grid indices of a level ``factor`` times sparser: every ``factor``-th, plus the last one."""
    return np.unique(np.r_[np.arange(0, r, factor), r - 1])


def _upsample(values: np.ndarray, src: list[np.ndarray], dst: list[np.ndarray]) -> np.ndarray:
    """Trilinear interpolation of ``values`` sampled at fine indices ``src[a]`` (per axis) onto ``dst[a]``."""
    out = values
    for ax in range(3):
        s, d = src[ax], dst[ax]
        cell = np.clip(np.searchsorted(s, d, side="right") - 1, 0, s.size - 2)
        w = (d - s[cell]) / (s[cell + 1] - s[cell])
        lo, hi = np.take(out, cell, axis=ax), np.take(out, cell + 1, axis=ax)
        shape = [1, 1, 1]
        shape[ax] = d.size
        out = lo + (hi - lo) * w.reshape(shape)
    return out


def _near_cells(values: np.ndarray, limit: float) -> np.ndarray:
    """Cells (between neighbouring samples) with a corner whose ``|value|`` is below ``limit``."""
    small = np.abs(values) < limit
    n = [k - 1 for k in values.shape]
    near = np.zeros(n, dtype=bool)
    for di in (0, 1):
        for dj in (0, 1):
            for dk in (0, 1):
                near |= small[di : n[0] + di, dj : n[1] + dj, dk : n[2] + dk]
    return near


def _in_cells(cells: np.ndarray, src: list[np.ndarray], dst: list[np.ndarray]) -> np.ndarray:
    """``(len(dst[0]), len(dst[1]), len(dst[2]))`` bool: the sample lies in (or on the border of) a marked
    cell of the grid ``src``."""
    inc = [
        ((d[:, None] >= s[None, :-1]) & (d[:, None] <= s[None, 1:])).astype(np.float32)
        for s, d in zip(src, dst, strict=True)
    ]
    hits = np.einsum("ia,jb,kc,abc->ijk", *inc, cells.astype(np.float32), optimize=True)
    return hits > 0


def refined_volume(
    sdf_fn: SdfFn,
    resolution: int,
    bound: float = 1.0,
    *,
    factors: tuple[int, ...] = (8, 4, 2),
    band: float = 1.5,
    chunk: int = 65536,
    device: torch.device | str = "cpu",
) -> tuple[np.ndarray, np.ndarray]:
    """The SDF on the fine grid near its surface, refined level by level and cropped to where it can be.

    Level 0 samples every ``factors[0]``-th fine index; every later level (``factors[1:]``, then the fine
    grid) is sampled where a cell of the level before has a corner with ``|sdf|`` below ``band`` of its
    diagonals, and interpolated trilinearly elsewhere (where the surface cannot be: for a distance function
    a cell that holds the surface has every corner within one diagonal of it; ``band`` 1.5 leaves room for
    a learned SDF whose gradient norm exceeds 1 by up to 50 %). Measured on a trained object module at
    256 per axis: the same mesh as with band 2 or 1, from 330k SDF samples instead of 16.8M dense. The
    volume covers only the bounding box of the level-0 cells that may hold the surface, so marching cubes
    runs on a small part of the box at a fine resolution (the original VIRDO code meshes at 256 per axis).

    Returns ``(volume, lo)``: the fine samples ``volume[i, j, k]`` at fine indices ``lo + (i, j, k)``.
    Raises :class:`MeshError` when no cell may hold a surface.
    """
    r = _check_resolution(resolution)
    b = _check_bound(bound)
    if not factors or any(f < 2 for f in factors) or any(a % c for a, c in itertools.pairwise(factors)):
        raise MeshError(f"factors must be integers >= 2, each dividing the one before, got {factors!r}")
    h = 2.0 * b / (r - 1)
    coords = grid_coordinates(r, b)
    idx0 = _level_indices(r, factors[0])
    pts = np.stack(np.meshgrid(coords[idx0], coords[idx0], coords[idx0], indexing="ij"), axis=-1)
    v = _eval_points(sdf_fn, pts.reshape(-1, 3), chunk, device).reshape(idx0.size, idx0.size, idx0.size)
    near = _near_cells(v, band * math.sqrt(3.0) * factors[0] * h)
    if not near.any():
        raise MeshError(
            f"the SDF does not come near 0 inside the box (values in [{v.min():.4g}, {v.max():.4g}]): no "
            "surface to mesh; an untrained or diverged network, or a shape outside [-1, 1]^3"
        )
    cells = np.argwhere(near)
    c_lo, c_hi = cells.min(axis=0), cells.max(axis=0) + 1
    lo, hi = idx0[c_lo], idx0[c_hi]
    cur_idx = [idx0[c_lo[a] : c_hi[a] + 1] for a in range(3)]
    cur = v[c_lo[0] : c_hi[0] + 1, c_lo[1] : c_hi[1] + 1, c_lo[2] : c_hi[2] + 1]
    near = near[c_lo[0] : c_hi[0], c_lo[1] : c_hi[1], c_lo[2] : c_hi[2]]
    for f in (*factors[1:], 1):
        all_idx = _level_indices(r, f) if f > 1 else np.arange(r)
        new_idx = [all_idx[(all_idx >= lo[a]) & (all_idx <= hi[a])] for a in range(3)]
        new = _upsample(cur, cur_idx, new_idx)
        mask = _in_cells(near, cur_idx, new_idx)
        ii = np.nonzero(mask)
        if ii[0].size:
            p = np.stack([coords[new_idx[a][ii[a]]] for a in range(3)], axis=1)
            new[ii] = _eval_points(sdf_fn, p, chunk, device)
        if f > 1:  # interpolated samples lie in cells far from the surface: they never count as near
            near = _near_cells(new, band * math.sqrt(3.0) * f * h)
        cur, cur_idx = new, new_idx
    return np.ascontiguousarray(cur), lo


def reconstruct(
    sdf_fn: SdfFn,
    resolution: int = 128,
    bound: float = 1.0,
    *,
    chunk: int = 65536,
    device: torch.device | str = "cpu",
    coarse: int | None = None,
) -> Mesh:
    """Marching cubes of ``sdf_fn`` over ``[-bound, bound]^3`` at ``resolution`` samples per axis.

    ``coarse=None`` (default): for ``resolution >= 128`` the SDF is sampled level by level near its surface
    and meshed on the cropped fine volume (:func:`refined_volume`, levels 8, 4 and 2 times sparser), otherwise
    :func:`evaluate_grid`'s two-level scheme; ``coarse=k`` forces that scheme with factor ``k`` (1: dense).
    """
    r = _check_resolution(resolution)
    if coarse is None and r >= 128:
        volume, lo = refined_volume(sdf_fn, r, bound, chunk=chunk, device=device)
        mesh = marching_cubes_at(volume, lo, r, bound)
        return mesh
    volume = evaluate_grid(sdf_fn, resolution, bound, chunk=chunk, device=device, coarse=coarse)
    return marching_cubes(volume, bound)


def marching_cubes_at(volume: np.ndarray, lo: np.ndarray, resolution: int, bound: float = 1.0) -> Mesh:
    """Marching cubes of a sub-volume of the fine grid whose first sample has fine indices ``lo``."""
    from skimage import measure

    b = _check_bound(bound)
    v = np.asarray(volume, dtype=np.float64)
    lo_v, hi_v = float(v.min()), float(v.max())
    if v.ndim != 3 or min(v.shape) < 2 or not lo_v < 0.0 < hi_v:
        raise MeshError(
            f"the SDF does not cross 0 inside the box (values near the surface in [{lo_v:.4g}, "
            f"{hi_v:.4g}]): no surface to mesh; an untrained or diverged network, or a shape outside "
            "[-1, 1]^3"
        )
    h = 2.0 * b / (resolution - 1)
    verts, faces, _, _ = measure.marching_cubes(v, level=0.0, spacing=(h, h, h), gradient_direction="descent")
    origin = -b + h * np.asarray(lo, dtype=np.float64)
    return Mesh(vertices=verts.astype(np.float64) + origin, faces=faces.astype(np.int64))


def _triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, n: int = 5600, rng: np.random.Generator | None = None
) -> np.ndarray:
    """``n`` points uniform by area on the triangle mesh: ``(n, 3)`` float64.

    Triangles are drawn with probability proportional to their area, then a uniform point in the triangle
    (``a + u (b - a) + v (c - a)`` with the square-root trick). ``rng`` default: ``default_rng(0)``.
    """
    vert = np.asarray(vertices, dtype=np.float64)
    tri = np.asarray(faces)
    if vert.ndim != 2 or vert.shape[1] != 3 or tri.ndim != 2 or tri.shape[1] != 3:
        raise MeshError(f"need vertices (V, 3) and faces (F, 3), got {vert.shape} and {tri.shape}")
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise MeshError(f"n must be an integer >= 1, got {n!r}")
    if tri.shape[0] == 0:
        raise MeshError("the mesh has no faces to sample")
    if tri.min() < 0 or tri.max() >= vert.shape[0]:
        raise MeshError(f"faces index vertices outside [0, {vert.shape[0]})")
    areas = _triangle_areas(vert, tri)
    total = areas.sum()
    if not total > 0:
        raise MeshError("the mesh has zero area")
    rng = rng if rng is not None else np.random.default_rng(0)
    pick = rng.choice(tri.shape[0], size=int(n), p=areas / total)
    a, b, c = (vert[tri[pick, i]] for i in range(3))
    r1 = np.sqrt(rng.random((int(n), 1)))
    r2 = rng.random((int(n), 1))
    return (1 - r1) * a + r1 * (1 - r2) * b + r1 * r2 * c


def surface_points(
    sdf_fn: SdfFn,
    n: int = 5600,
    resolution: int = 128,
    *,
    rng: np.random.Generator | None = None,
    bound: float = 1.0,
    device: torch.device | str = "cpu",
    chunk: int = 65536,
    coarse: int | None = None,
) -> np.ndarray:
    """Marching cubes of ``sdf_fn`` then ``n`` area-uniform points on it (the paper's 5600): ``(n, 3)``."""
    mesh = reconstruct(sdf_fn, resolution, bound, chunk=chunk, device=device, coarse=coarse)
    return sample_surface(mesh.vertices, mesh.faces, n, rng)
