"""Triangle meshes and rigid transforms shared by the simulated world, the scanner and the mechanics.

Conventions (fixed for the whole sim):

- Base frame: z up, the table plane is z = 0. SI units (metres) everywhere; only the scanner's output is in
  millimetres, as the real PhoXi's.
- A transform ``T_a_b`` is a 4x4 homogeneous matrix that maps coordinates in frame ``b`` to frame ``a``:
  ``p_a = T_a_b @ [p_b, 1]``.
- Euler angles (``rpy_to_matrix``) are roll-pitch-yaw about fixed x, y, z axes:
  ``R = Rz(yaw) Ry(pitch) Rx(roll)``.
- Camera frames follow OpenCV: z forward along the optical axis, x right, y down (see ``look_at``).
- Mesh triangles are wound counter-clockwise seen from outside, so face normals point outward on closed
  meshes.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from rig.geometry import rotation_about_axis  # one implementation, shared with the protocols

if TYPE_CHECKING:
    import open3d as o3d

__all__ = [
    "TriMesh",
    "box_mesh",
    "capsule_mesh",
    "check_transform",
    "cylinder_between",
    "cylinder_mesh",
    "invert_transform",
    "is_rigid",
    "look_at",
    "make_transform",
    "matrix_to_rpy",
    "merge",
    "rotation_about_axis",
    "rotation_between",
    "rpy_to_matrix",
    "table_mesh",
    "transform_points",
    "transform_vectors",
]


# ------------------------------------------------------------------------------------------------------------
# Rigid transforms
# ------------------------------------------------------------------------------------------------------------


def make_transform(R: np.ndarray | None = None, t: Sequence[float] | np.ndarray | None = None) -> np.ndarray:
    """A 4x4 homogeneous transform from a 3x3 rotation ``R`` (default identity) and a translation ``t``."""
    T = np.eye(4)
    if R is not None:
        R = np.asarray(R, dtype=np.float64)
        if R.shape != (3, 3):
            raise ValueError(f"rotation must be a 3x3 matrix, got shape {R.shape}")
        T[:3, :3] = R
    if t is not None:
        t = np.asarray(t, dtype=np.float64)
        if t.shape != (3,):
            raise ValueError(f"translation must be a 3-vector, got shape {t.shape}")
        T[:3, 3] = t
    return T


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation matrix ``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (fixed-axis x-y-z, radians)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def matrix_to_rpy(R: np.ndarray) -> tuple[float, float, float]:
    """Inverse of ``rpy_to_matrix`` (pitch in [-pi/2, pi/2]; at the singularity roll is set to 0)."""
    R = np.asarray(R, dtype=np.float64)
    pitch = float(np.arcsin(np.clip(-R[2, 0], -1.0, 1.0)))
    if abs(R[2, 0]) < 1.0 - 1e-9:
        roll = float(np.arctan2(R[2, 1], R[2, 2]))
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    else:
        roll = 0.0
        yaw = float(np.arctan2(-R[0, 1], R[1, 1]))
    return roll, pitch, yaw


def rotation_between(a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray) -> np.ndarray:
    """The smallest rotation taking direction ``a`` onto direction ``b``."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if a.shape != (3,) or b.shape != (3,) or na == 0.0 or nb == 0.0:
        raise ValueError("rotation_between needs two non-zero 3-vectors")
    a, b = a / na, b / nb
    c = float(np.dot(a, b))
    v = np.cross(a, b)
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        if c > 0.0:
            return np.eye(3)
        # Opposite directions: rotate pi about any axis perpendicular to a.
        perp = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(a, [0.0, 1.0, 0.0])
        return rotation_about_axis(perp, np.pi)
    return rotation_about_axis(v, float(np.arctan2(s, c)))


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (uses the transpose of the rotation; no general matrix inverse)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"transform must be 4x4, got shape {T.shape}")
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def is_rigid(T: np.ndarray, tol: float = 1e-6) -> bool:
    """True when ``T`` is a finite 4x4 rigid transform: orthonormal rotation, det +1, last row [0 0 0 1]."""
    T = np.asarray(T)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3].astype(np.float64)
    return bool(
        np.allclose(R.T @ R, np.eye(3), atol=tol)
        and abs(np.linalg.det(R) - 1.0) <= tol
        and np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=tol)
    )


def check_transform(
    T: np.ndarray | Sequence[Sequence[float]], name: str = "transform", tol: float = 1e-6
) -> np.ndarray:
    """Check a rigid transform; return it as a float64 (4, 4) copy or raise ``ValueError`` naming ``name``."""
    arr = np.array(T, dtype=np.float64)
    if arr.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 homogeneous transform, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or infinite entries")
    if not is_rigid(arr, tol):
        R = arr[:3, :3]
        err = float(np.abs(R.T @ R - np.eye(3)).max())
        raise ValueError(
            f"{name} is not a rigid transform (rotation orthonormality error {err:.2e}, "
            f"det {np.linalg.det(R):.6f}, last row {arr[3].tolist()}); it must be [[R, t], [0, 0, 0, 1]] "
            f"with R a proper rotation (R^T R = I, det R = +1) within {tol:g}"
        )
    return arr


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (..., 3) points."""
    p = np.asarray(points, dtype=np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


def transform_vectors(T: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Rotate (..., 3) direction vectors by the rotation part of a 4x4 transform."""
    return np.asarray(vectors, dtype=np.float64) @ T[:3, :3].T


def look_at(
    eye: Sequence[float] | np.ndarray,
    target: Sequence[float] | np.ndarray,
    up: Sequence[float] | np.ndarray = (0.0, 0.0, 1.0),
) -> np.ndarray:
    """``T_world_camera`` of a camera at ``eye`` looking at ``target`` in OpenCV convention.

    Camera z points from ``eye`` to ``target``, camera y points "down" (opposite ``up`` projected onto the
    image plane) and x = y cross z points right.
    """
    eye = np.asarray(eye, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    up = np.asarray(up, dtype=np.float64)
    z = target - eye
    if np.linalg.norm(z) == 0.0:
        raise ValueError("look_at: eye and target are the same point")
    z /= np.linalg.norm(z)
    y = -(up - np.dot(up, z) * z)
    if np.linalg.norm(y) < 1e-9:
        raise ValueError(
            "look_at: the up vector is parallel to the viewing direction; pick another up vector"
        )
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return make_transform(np.column_stack([x, y, z]), eye)


# ------------------------------------------------------------------------------------------------------------
# Triangle mesh
# ------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TriMesh:
    """An immutable triangle mesh.

    Attributes:
        vertices: (V, 3) float64 vertex positions in metres.
        triangles: (F, 3) int32 vertex indices, counter-clockwise seen from outside (normals outward).
    """

    vertices: np.ndarray
    triangles: np.ndarray

    def __post_init__(self) -> None:
        v = np.array(self.vertices, dtype=np.float64)
        f = np.asarray(self.triangles)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"TriMesh vertices must have shape (V, 3), got {v.shape}")
        if f.size == 0:
            f = np.zeros((0, 3), dtype=np.int32)
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"TriMesh triangles must have shape (F, 3), got {f.shape}")
        if not np.issubdtype(f.dtype, np.integer):
            raise ValueError(f"TriMesh triangles must be integer vertex indices, got dtype {f.dtype}")
        if not np.all(np.isfinite(v)):
            raise ValueError("TriMesh vertices contain NaN or infinite coordinates")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(
                f"TriMesh triangle indices must lie in [0, {len(v) - 1}], got range [{f.min()}, {f.max()}]"
            )
        f = f.astype(np.int32)
        v.setflags(write=False)
        f.setflags(write=False)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "triangles", f)

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_triangles(self) -> int:
        return int(self.triangles.shape[0])

    def transform(self, T: np.ndarray) -> TriMesh:
        """The mesh with every vertex mapped by the rigid 4x4 transform ``T``."""
        T = check_transform(T, "TriMesh.transform T")
        return TriMesh(transform_points(T, self.vertices), self.triangles)

    @staticmethod
    def merge(meshes: Iterable[TriMesh]) -> TriMesh:
        """Concatenate meshes into one (triangle indices re-based; no vertex welding)."""
        meshes = list(meshes)
        if not meshes:
            return TriMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int32))
        for i, m in enumerate(meshes):
            if not isinstance(m, TriMesh):
                raise TypeError(f"merge: item {i} is a {type(m).__name__}, expected TriMesh")
        offsets = np.cumsum([0] + [m.n_vertices for m in meshes[:-1]])
        verts = np.concatenate([m.vertices for m in meshes], axis=0)
        tris = np.concatenate(
            [m.triangles.astype(np.int64) + o for m, o in zip(meshes, offsets, strict=True)]
        )
        return TriMesh(verts, tris)

    def triangle_corners(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The three (F, 3) corner arrays of every triangle."""
        t = self.triangles
        return self.vertices[t[:, 0]], self.vertices[t[:, 1]], self.vertices[t[:, 2]]

    def face_areas(self) -> np.ndarray:
        """(F,) triangle areas in m^2."""
        a, b, c = self.triangle_corners()
        return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)

    def face_normals(self) -> np.ndarray:
        """(F, 3) unit face normals (zero for degenerate triangles)."""
        a, b, c = self.triangle_corners()
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)

    def area(self) -> float:
        return float(self.face_areas().sum())

    def signed_volume(self) -> float:
        """Enclosed volume (positive for a closed, outward-wound mesh)."""
        a, b, c = self.triangle_corners()
        return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box (min corner, max corner)."""
        if self.n_vertices == 0:
            raise ValueError("bounds of an empty mesh are undefined")
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    def sample_surface(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Sample ``n`` points uniformly by area on the surface.

        Returns ``(points (n, 3), normals (n, 3))``, the normal being the outward face normal of the triangle
        each point lies on.
        Deterministic for a given ``rng`` state.
        """
        if not isinstance(rng, np.random.Generator):
            raise TypeError(
                "sample_surface needs a numpy.random.Generator (e.g. np.random.default_rng(seed))"
            )
        if n < 0:
            raise ValueError(f"sample_surface: n must be >= 0, got {n}")
        areas = self.face_areas()
        total = areas.sum()
        if self.n_triangles == 0 or total <= 0.0:
            raise ValueError("sample_surface: the mesh has no surface area")
        face = rng.choice(self.n_triangles, size=n, p=areas / total)
        r1 = np.sqrt(rng.random(n))
        r2 = rng.random(n)
        a, b, c = (x[face] for x in self.triangle_corners())
        pts = (1.0 - r1)[:, None] * a + (r1 * (1.0 - r2))[:, None] * b + (r1 * r2)[:, None] * c
        return pts, self.face_normals()[face]

    def to_open3d(self) -> o3d.t.geometry.TriangleMesh:
        """The mesh as an ``open3d.t.geometry.TriangleMesh`` (float32 vertices, as RaycastingScene needs)."""
        import open3d as o3d

        m = o3d.t.geometry.TriangleMesh()
        m.vertex.positions = o3d.core.Tensor(np.ascontiguousarray(self.vertices, dtype=np.float32))
        m.triangle.indices = o3d.core.Tensor(np.ascontiguousarray(self.triangles, dtype=np.int32))
        return m


def merge(meshes: Iterable[TriMesh]) -> TriMesh:
    """Concatenate meshes into one; see ``TriMesh.merge``."""
    return TriMesh.merge(meshes)


# ------------------------------------------------------------------------------------------------------------
# Primitive builders (all closed and outward-wound)
# ------------------------------------------------------------------------------------------------------------


def _revolve(profile_rz: np.ndarray, segments: int) -> TriMesh:
    """Revolve a (r, z) profile about the z axis. The first and last profile points must lie on the axis."""
    profile_rz = np.asarray(profile_rz, dtype=np.float64)
    if segments < 3:
        raise ValueError(f"segments must be >= 3, got {segments}")
    if profile_rz[0, 0] != 0.0 or profile_rz[-1, 0] != 0.0:
        raise ValueError("revolve profile must start and end on the axis (r = 0)")
    rings = profile_rz[1:-1]
    m = len(rings)
    ang = 2.0 * np.pi * np.arange(segments) / segments
    ring_xyz = np.stack(
        [
            rings[:, 0:1] * np.cos(ang)[None, :],
            rings[:, 0:1] * np.sin(ang)[None, :],
            np.repeat(rings[:, 1:2], segments, axis=1),
        ],
        axis=-1,
    ).reshape(-1, 3)
    verts = np.vstack([[0.0, 0.0, profile_rz[0, 1]], ring_xyz, [0.0, 0.0, profile_rz[-1, 1]]])
    top = len(verts) - 1
    j = np.arange(segments)
    jn = (j + 1) % segments
    tris = [np.stack([np.zeros(segments, dtype=np.int64), 1 + jn, 1 + j], axis=1)]
    for i in range(m - 1):
        a = 1 + i * segments + j
        b = 1 + i * segments + jn
        c = 1 + (i + 1) * segments + j
        d = 1 + (i + 1) * segments + jn
        tris.append(np.stack([a, b, d], axis=1))
        tris.append(np.stack([a, d, c], axis=1))
    last = 1 + (m - 1) * segments
    tris.append(np.stack([last + j, last + jn, np.full(segments, top)], axis=1))
    mesh = TriMesh(verts, np.concatenate(tris))
    if mesh.signed_volume() < 0.0:  # profile walked downward: flip winding
        mesh = TriMesh(mesh.vertices, mesh.triangles[:, ::-1])
    return mesh


def cylinder_mesh(radius: float, length: float, segments: int = 16) -> TriMesh:
    """Closed cylinder along z, centred at the origin, from z = -length/2 to +length/2, with flat caps."""
    if radius <= 0.0 or length <= 0.0:
        raise ValueError(f"cylinder needs radius > 0 and length > 0, got radius={radius}, length={length}")
    h = 0.5 * length
    return _revolve(np.array([[0.0, -h], [radius, -h], [radius, h], [0.0, h]]), segments)


def capsule_mesh(radius: float, length: float, segments: int = 16, cap_rings: int = 4) -> TriMesh:
    """Closed capsule along z centred at the origin: a cylinder of ``length`` (between the cap centres) plus
    two hemispherical caps of ``radius`` (total extent ``length + 2 * radius``); ``length`` 0 is a sphere.
    """
    if radius <= 0.0 or length < 0.0:
        raise ValueError(f"capsule needs radius > 0 and length >= 0, got radius={radius}, length={length}")
    if cap_rings < 1:
        raise ValueError(f"cap_rings must be >= 1, got {cap_rings}")
    h = 0.5 * length
    th = np.linspace(0.0, 0.5 * np.pi, cap_rings + 1)  # from the pole to the equator
    bottom = np.stack([radius * np.sin(th), -h - radius * np.cos(th)], axis=1)
    top = np.stack([radius * np.sin(th[::-1]), h + radius * np.cos(th[::-1])], axis=1)
    if length == 0.0:
        top = top[1:]  # the equator ring is shared
    return _revolve(np.vstack([bottom, top]), segments)


def box_mesh(
    size: Sequence[float] | np.ndarray, center: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0)
) -> TriMesh:
    """Closed axis-aligned box with edge lengths ``size`` = (sx, sy, sz) centred at ``center`` (12 faces)."""
    s = np.asarray(size, dtype=np.float64)
    if s.shape != (3,) or np.any(s <= 0.0):
        raise ValueError(f"box size must be three positive lengths, got {size!r}")
    c = np.asarray(center, dtype=np.float64)
    corners = np.array([[x, y, z] for z in (-0.5, 0.5) for y in (-0.5, 0.5) for x in (-0.5, 0.5)]) * s + c
    # index = 4*z + 2*y + x
    tris = np.array(
        [
            [0, 2, 1], [1, 2, 3],  # z-
            [4, 5, 6], [5, 7, 6],  # z+
            [0, 1, 4], [1, 5, 4],  # y-
            [2, 6, 3], [3, 6, 7],  # y+
            [0, 4, 2], [2, 4, 6],  # x-
            [1, 3, 5], [3, 7, 5],  # x+
        ]
    )  # fmt: skip
    return TriMesh(corners, tris)


def cylinder_between(
    p0: Sequence[float] | np.ndarray, p1: Sequence[float] | np.ndarray, radius: float, segments: int = 12
) -> TriMesh:
    """Closed cylinder of ``radius`` whose axis runs from ``p0`` to ``p1``."""
    p0 = np.asarray(p0, dtype=np.float64)
    p1 = np.asarray(p1, dtype=np.float64)
    d = p1 - p0
    length = float(np.linalg.norm(d))
    if length == 0.0:
        raise ValueError("cylinder_between: the two end points coincide")
    T = make_transform(rotation_between([0.0, 0.0, 1.0], d), 0.5 * (p0 + p1))
    return cylinder_mesh(radius, length, segments).transform(T)


def table_mesh(
    x_range: tuple[float, float] = (-0.5, 1.5),
    y_range: tuple[float, float] = (-1.0, 1.0),
    thickness: float = 0.03,
) -> TriMesh:
    """The table: a closed slab whose top face is the plane z = 0 over ``x_range`` x ``y_range`` (m)."""
    (x0, x1), (y0, y1) = x_range, y_range
    if x1 <= x0 or y1 <= y0 or thickness <= 0.0:
        raise ValueError(
            f"table needs increasing ranges and positive thickness, got {x_range}, {y_range}, {thickness}"
        )
    return box_mesh([x1 - x0, y1 - y0, thickness], [0.5 * (x0 + x1), 0.5 * (y0 + y1), -0.5 * thickness])
