"""Nominal scans: the undeformed object's full surface, scanned the way the paper does it.

VIRDO++ needs one complete point cloud of each object's nominal (undeformed) geometry, which the paper
collects "by holding the object in front of the camera and rotating". ``nominal_scan`` does the equivalent
with the simulated PhoXi: the object (given in its own frame) is held at a fixed distance in front of the
scanner and turned through ``n_views`` orientations whose viewing directions are spread evenly over the
sphere (a Fibonacci lattice, i.e. turning the object about two axes), each also rolled about the optical
axis by the golden angle. Every view is scanned alone (no table, nothing else in the scene), its points and
the scanner's normals are mapped back into the object frame with the known pose, and all views are merged.

The merged cloud is voxel-downsampled with open3d, separately for the points whose normals face each of
the six axis directions, so that the two faces of a thin blade (thinner than a voxel) are never averaged
into one point nor mixed in one normal estimate. Normals are then estimated from the downsampled points
of each side (open3d PCA over a 3-voxel radius) and oriented outward by agreement with the voxel-averaged
scanner normals (the simulated PhoXi's Normal component, which faces the camera and hence points out of
the object); where the two disagree by more than 30 degrees the averaged scanner normal is kept.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from drivers.sim.geometry import TriMesh, make_transform, rotation_about_axis, rotation_between
from drivers.sim.scanner import Scanner
from rig.processing import downsample_by_side

__all__ = ["NominalCloud", "nominal_scan", "view_rotations"]


@dataclass(frozen=True)
class NominalCloud:
    """The nominal (undeformed) full surface of an object.

    Attributes:
        points: (N, 3) float64 points in the object's own frame, metres.
        normals: (N, 3) float64 outward unit normals.
        n_views: number of scanned orientations.
        voxel_mm: voxel edge of the downsampling, millimetres.
        seed: noise seed of the scans.
    """

    points: np.ndarray
    normals: np.ndarray
    n_views: int
    voxel_mm: float
    seed: int


def view_rotations(n_views: int) -> list[np.ndarray]:
    """``n_views`` rotations ``R_camera_object`` that together show every side of an object.

    View ``j`` turns the object so that the object-frame direction ``v_j`` (a Fibonacci lattice on the unit
    sphere) faces the camera (camera -z), then rolls it by ``j`` golden angles about the optical axis.
    """
    if isinstance(n_views, bool) or not isinstance(n_views, int) or n_views < 2:
        raise ValueError(f"n_views must be an integer >= 2, got {n_views!r}")
    golden = math.pi * (3.0 - math.sqrt(5.0))
    out = []
    for j in range(n_views):
        z = 1.0 - 2.0 * (j + 0.5) / n_views
        phi = golden * j
        v = np.array([math.sqrt(1.0 - z * z) * math.cos(phi), math.sqrt(1.0 - z * z) * math.sin(phi), z])
        R = rotation_about_axis([0.0, 0.0, 1.0], golden * j) @ rotation_between(v, [0.0, 0.0, -1.0])
        out.append(R)
    return out


def nominal_scan(
    mesh_object_frame: TriMesh,
    scanner: Scanner | None = None,
    n_views: int = 18,
    voxel_mm: float = 2.0,
    seed: int = 0,
) -> NominalCloud:
    """Scan the undeformed object from ``n_views`` orientations and merge them in the object frame.

    Args:
        mesh_object_frame: the object's closed (or at least two-sided) surface in its own frame, metres.
        scanner: the scanner whose resolution, intrinsics, noise and range are used (its pose is irrelevant:
            the object is placed relative to the camera); default ``Scanner()``, 516 x 386.
        n_views: number of orientations.
        voxel_mm: voxel edge of the downsampling, millimetres.
        seed: noise seed; view ``j`` is scan index ``j`` of a scanner with this seed.
    """
    if not isinstance(mesh_object_frame, TriMesh):
        raise TypeError(f"nominal_scan needs a TriMesh, got {type(mesh_object_frame).__name__}")
    if mesh_object_frame.n_triangles == 0:
        raise ValueError("nominal_scan: the mesh has no triangles")
    if not (math.isfinite(voxel_mm) and voxel_mm > 0.0):
        raise ValueError(f"nominal_scan voxel_mm must be positive, got {voxel_mm!r}")
    scanner = Scanner(seed=seed) if scanner is None else dataclasses.replace(scanner, seed=seed)
    rotations = view_rotations(n_views)

    lo, hi = mesh_object_frame.bounds()
    centre = 0.5 * (lo + hi)
    radius = float(np.linalg.norm(mesh_object_frame.vertices - centre, axis=1).max())
    # Hold the object so that its bounding sphere lies inside the view cone and the depth range.
    half_fov = min(
        math.atan(min(scanner.cx, scanner.width - 1 - scanner.cx) / scanner.fx),
        math.atan(min(scanner.cy, scanner.height - 1 - scanner.cy) / scanner.fy),
    )
    distance = max(scanner.min_range_mm / 1000.0 + radius + 0.02, 1.05 * radius / math.sin(half_fov))
    if (distance + radius) * 1000.0 > scanner.max_range_mm:
        raise ValueError(
            f"nominal_scan: the object (bounding radius {radius:.3f} m) does not fit in the scanner's view "
            f"within its {scanner.max_range_mm:.0f} mm range; it would have to be held {distance:.3f} m away"
        )

    points, normals = [], []
    for j, R in enumerate(rotations):
        T_camera_object = make_transform(R, np.array([0.0, 0.0, distance]) - R @ centre)
        T_base_object = scanner.T_base_camera @ T_camera_object
        scan = scanner.scan([mesh_object_frame.transform(T_base_object)], scan_index=j)
        p_cam = scan.points_camera_mm().astype(np.float64) * 1e-3
        n_cam = scan.normals[scan.valid].astype(np.float64)
        points.append((p_cam - T_camera_object[:3, 3]) @ R)  # R^T (p - t), row-wise
        normals.append(n_cam @ R)
    merged_p = np.concatenate(points)
    merged_n = np.concatenate(normals)
    if merged_p.shape[0] < 10:
        raise ValueError(
            f"nominal_scan: only {merged_p.shape[0]} points came back; the object is too small for the "
            f"scanner's resolution ({scanner.width}x{scanner.height})"
        )
    p, n = downsample_by_side(merged_p, merged_n, voxel_mm * 1e-3)
    return NominalCloud(points=p, normals=n, n_views=n_views, voxel_mm=float(voxel_mm), seed=int(seed))
