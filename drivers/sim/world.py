"""The simulated spatula world: one tool held at the wrist, one rigid surface, a friction history.

``SpatulaWorld.solve(T_base_wrist)`` is one quasi-static world step: it returns the tool's
:class:`~drivers.sim.spatula.ContactState` (deformed shape, contacts, wrench at the F/T sensor) and remembers
the friction anchors for the next step. The world is deterministic: the same spec, surface, frames, seed and
sequence of poses give bit-identical results. ``truth()`` is the per-step ground truth for evaluation (the
trainer never reads it): a dense sampling of the deformed surface in the wrist frame, the true contacts and
contact line in the base frame, the true wrench.

Helpers for force-controlled experiments: :func:`press_orientation`, :func:`touch_pose`, :func:`press` (the
wrist pose that presses with a given normal force, by bisection on depth along a loading path) and
:func:`force_deflection_curve`.
"""

from __future__ import annotations

import functools
import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from drivers.sim.catalogue import SpatulaSpec, get_object
from drivers.sim.geometry import (
    TriMesh,
    check_transform,
    make_transform,
    transform_points,
)
from drivers.sim.spatula import (
    ContactState,
    FrictionState,
    InvalidPoseError,
    SimContactError,
    SpatulaMechanics,
)
from drivers.sim.surfaces import Surface, Table
from rig.errors import DeviceError
from rig.geometry import PRESS_TILT_RAD, press_orientation  # shared with the protocols (re-exported)

__all__ = [
    "DEFAULT_T_WRIST_SENSOR",
    "PRESS_TILT_RAD",
    "ForceDeflectionCurve",
    "GroundTruth",
    "PressResult",
    "SimFrames",
    "SpatulaWorld",
    "force_deflection_curve",
    "mechanics_for",
    "press",
    "press_orientation",
    "touch_pose",
]

#: F/T sensor frame in the wrist (flange) frame: 33.3 mm along the flange axis (an ATI Gamma with its mount).
DEFAULT_T_WRIST_SENSOR = make_transform(t=[0.0, 0.0, 0.0333])


@dataclass(frozen=True)
class SimFrames:
    """Fixed frames of the simulated rig. ``T_wrist_sensor``: the F/T sensor frame in the wrist frame."""

    T_wrist_sensor: np.ndarray = field(default_factory=lambda: DEFAULT_T_WRIST_SENSOR.copy())

    def __post_init__(self) -> None:
        try:
            T = check_transform(self.T_wrist_sensor, "SimFrames.T_wrist_sensor")
        except ValueError as err:
            raise InvalidPoseError(str(err)) from err
        T.setflags(write=False)
        object.__setattr__(self, "T_wrist_sensor", T)


@dataclass(frozen=True)
class GroundTruth:
    """What really happened at one step (sim only; for evaluation, never for training).

    Attributes:
        object_id: the spatula.
        T_base_wrist: the wrist pose of the step.
        points_wrist: (n, 3) dense sample of the full deformed tool surface, wrist frame (m). The samples are
            material points: the same index is the same point of the tool at every step of a world.
        normals_wrist: (n, 3) outward unit normals there.
        contact_points_base: (M, 3) true contact points, base frame.
        contact_forces_base: (M, 3) contact forces on the tool (N, base frame).
        contact_line_base: (2, 3) the two contact points farthest apart, or ``None`` without contact.
        contact_kind: "none", "point", "line" or "patch".
        wrench: (6,) true wrench at the sensor (sensor frame).
        max_deflection: largest blade displacement from the undeformed shape (m).
    """

    object_id: str
    T_base_wrist: np.ndarray
    points_wrist: np.ndarray
    normals_wrist: np.ndarray
    contact_points_base: np.ndarray
    contact_forces_base: np.ndarray
    contact_line_base: np.ndarray | None
    contact_kind: str
    wrench: np.ndarray
    max_deflection: float


@functools.lru_cache(maxsize=64)
def mechanics_for(spec: SpatulaSpec, n_segments: int = 32, n_width: int = 9) -> SpatulaMechanics:
    """The (immutable, shared) precomputed mechanics of ``spec``."""
    return SpatulaMechanics(spec, n_segments=n_segments, n_width=n_width)


@dataclass(frozen=True)
class _Snapshot:
    friction: FrictionState
    state: ContactState | None


class SpatulaWorld:
    """One spatula at the wrist above a surface.

    Args:
        spec: a catalogue entry or its id.
        surface: the environment (default the table plane z = 0).
        frames: fixed frames (default :class:`SimFrames`).
        seed: seeds the ground-truth surface sampling (the mechanics has no randomness).
        n_truth_points: how many surface points ``truth()`` returns.
    """

    def __init__(
        self,
        spec: SpatulaSpec | str,
        surface: Surface | None = None,
        frames: SimFrames | None = None,
        seed: int = 0,
        n_truth_points: int = 20000,
    ) -> None:
        if isinstance(spec, str):
            spec = get_object(spec)
        if not isinstance(spec, SpatulaSpec):
            raise TypeError(f"spec must be a SpatulaSpec or a catalogue id, got {type(spec).__name__}")
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        if not (isinstance(n_truth_points, int | np.integer) and n_truth_points > 0):
            raise ValueError(f"n_truth_points must be a positive integer, got {n_truth_points!r}")
        self.spec = spec
        self.surface: Surface = surface if surface is not None else Table()
        if not isinstance(self.surface, Surface):
            raise TypeError(
                f"surface must provide signed_distance/normal/closest_point/mesh, got {surface!r}"
            )
        self.frames = frames if frames is not None else SimFrames()
        self.seed = int(seed)
        self.mechanics = mechanics_for(spec)
        self.T_wrist_tool = self.frames.T_wrist_sensor @ spec.T_sensor_tool
        self._friction = FrictionState()
        self._state: ContactState | None = None
        self._surface_mesh: TriMesh | None = None
        self._truth_faces, self._truth_bary = self._sample_material_points(int(n_truth_points))

    def __repr__(self) -> str:
        return f"SpatulaWorld({self.spec.id!r}, surface={self.surface!r}, seed={self.seed})"

    # --- stepping --------------------------------------------------------------------------------------
    def solve(self, T_base_wrist: np.ndarray) -> ContactState:
        """One world step at the wrist pose ``T_base_wrist`` (4x4, base frame); updates the friction history.

        Raises :class:`InvalidPoseError` for a non-rigid pose, :class:`SimContactError` for a pose the tool
        cannot take (handle in the surface, absurd force); the world is unchanged then.
        """
        q0 = self._state.q if self._state is not None else None
        state, friction = self.mechanics.solve(
            T_base_wrist, self.frames.T_wrist_sensor, self.surface, self._friction, q0=q0
        )
        self._state, self._friction = state, friction
        return state

    @property
    def state(self) -> ContactState | None:
        """The last solved state (``None`` before the first step)."""
        return self._state

    def reset(self) -> None:
        """Forget the friction history and the last state (as if the tool had just been lifted)."""
        self._friction = FrictionState()
        self._state = None

    def snapshot(self) -> _Snapshot:
        """The world's mutable state, for :meth:`restore` (e.g. to try a pose and come back)."""
        return _Snapshot(self._friction.copy(), self._state)

    def restore(self, snap: _Snapshot) -> None:
        self._friction = snap.friction.copy()
        self._state = snap.state

    def _require_state(self) -> ContactState:
        if self._state is None:
            raise DeviceError("the sim world has no solved pose yet: call solve(T_base_wrist) first")
        return self._state

    # --- meshes ----------------------------------------------------------------------------------------
    def nominal_mesh_tool(self) -> TriMesh:
        """The undeformed tool (handle + blade) in the tool frame."""
        return self.mechanics.nominal_mesh_tool()

    def nominal_mesh_wrist(self) -> TriMesh:
        """The undeformed tool in the wrist frame (what a nominal scan sees, rigidly moved)."""
        return self.nominal_mesh_tool().transform(self.T_wrist_tool)

    def tool_mesh_wrist(self) -> TriMesh:
        """The deformed tool of the last step, wrist frame."""
        return self._require_state().surface_wrist

    def tool_mesh_base(self) -> TriMesh:
        """The deformed tool of the last step, base frame."""
        return self._require_state().surface_base()

    def surface_mesh(self) -> TriMesh:
        """The environment surface's mesh (base frame), cached."""
        if self._surface_mesh is None:
            self._surface_mesh = self.surface.mesh()
        return self._surface_mesh

    def scene_meshes(self) -> list[TriMesh]:
        """``[tool, surface]`` in the base frame, for the scanner (mesh index 0 is the tool)."""
        return [self.tool_mesh_base(), self.surface_mesh()]

    # --- ground truth ----------------------------------------------------------------------------------
    def _sample_material_points(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Area-uniform samples (face, barycentric) on the undeformed tool, without the faces hidden inside
        the handle/blade joint. Mapped through the deformed mesh they follow the material."""
        mech = self.mechanics
        mesh = mech.nominal_mesh_tool()
        areas = mesh.face_areas()
        rng = np.random.default_rng([self.seed, zlib.crc32(self.spec.id.encode())])
        n_handle_faces = mech.handle_mesh_tool.n_triangles
        r_h = self.spec.handle_radius
        root, t0, n0 = mech.root, mech.t0, mech.n0
        half_w = 0.5 * (mech.u_hi[0] - mech.u_lo[0])
        u_mid = 0.5 * (mech.u_hi[0] + mech.u_lo[0])
        faces_out: list[np.ndarray] = []
        bary_out: list[np.ndarray] = []
        have = 0
        a_, b_, c_ = mesh.triangle_corners()
        while have < n:
            k = int(1.2 * (n - have)) + 16
            f = rng.choice(mesh.n_triangles, size=k, p=areas / areas.sum())
            r1 = np.sqrt(rng.random(k))
            r2 = rng.random(k)
            bary = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1)
            p = bary[:, :1] * a_[f] + bary[:, 1:2] * b_[f] + bary[:, 2:] * c_[f]
            rel = p - root
            on_blade = f >= n_handle_faces
            blade_hidden = on_blade & (rel @ t0 < 1e-9) & (p[:, 0] ** 2 + p[:, 1] ** 2 < r_h**2)
            handle_hidden = (
                ~on_blade
                & (np.abs(p[:, 2] - root[2]) < 1e-9)
                & (np.abs(p[:, 0] - u_mid) <= half_w)
                & (np.abs(rel @ n0) <= 0.5 * mech.t[0])
            )
            keep = ~(blade_hidden | handle_hidden)
            faces_out.append(f[keep])
            bary_out.append(bary[keep])
            have += int(keep.sum())
        return np.concatenate(faces_out)[:n], np.concatenate(bary_out)[:n]

    def _surface_samples(self, mesh: TriMesh) -> tuple[np.ndarray, np.ndarray]:
        tri = mesh.triangles[self._truth_faces]
        v = mesh.vertices
        b = self._truth_bary
        pts = b[:, :1] * v[tri[:, 0]] + b[:, 1:2] * v[tri[:, 1]] + b[:, 2:] * v[tri[:, 2]]
        return pts, mesh.face_normals()[self._truth_faces]

    def nominal_points_wrist(self) -> tuple[np.ndarray, np.ndarray]:
        """The truth sample of the undeformed tool: ``(points, normals)`` in the wrist frame."""
        return self._surface_samples(self.nominal_mesh_wrist())

    def truth(self) -> GroundTruth:
        """Ground truth of the last step (see :class:`GroundTruth`)."""
        st = self._require_state()
        pts, nrm = self._surface_samples(st.surface_wrist)
        return GroundTruth(
            object_id=self.spec.id,
            T_base_wrist=st.T_base_wrist.copy(),
            points_wrist=pts,
            normals_wrist=nrm,
            contact_points_base=st.contact_points_base.copy(),
            contact_forces_base=st.contact_forces_base.copy(),
            contact_line_base=st.contact_line_base(),
            contact_kind=st.contact_kind,
            wrench=st.wrench.copy(),
            max_deflection=st.max_deflection,
        )


# ------------------------------------------------------------------------------------------------------------
# Force-controlled helpers
# ------------------------------------------------------------------------------------------------------------


def _lowest(world: SpatulaWorld, T_base_wrist: np.ndarray) -> tuple[float, np.ndarray]:
    """Smallest signed distance of the undeformed tool at the pose, and the point where it occurs."""
    mech = world.mechanics
    T_bt = T_base_wrist @ world.T_wrist_tool
    pts = np.vstack(
        [transform_points(T_bt, mech.reference_points_tool), transform_points(T_bt, mech.handle_samples_tool)]
    )
    sd = world.surface.signed_distance(pts)
    i = int(np.argmin(sd))
    return float(sd[i]), pts[i]


def touch_pose(
    world: SpatulaWorld,
    R_base_wrist: np.ndarray | None = None,
    contact_xy: Sequence[float] = (0.5, 0.0),
) -> np.ndarray:
    """The wrist pose with orientation ``R_base_wrist`` (default :func:`press_orientation`) at which the
    undeformed tool just touches the surface, its lowest point above ``contact_xy`` (base x, y)."""
    R = press_orientation() if R_base_wrist is None else np.asarray(R_base_wrist, dtype=np.float64)
    T = make_transform(R, [0.0, 0.0, 1.0])
    T = check_transform(T, "R_base_wrist")
    # horizontal placement: put the lowest point (w.r.t. -z) above contact_xy
    pts_t = transform_points(T @ world.T_wrist_tool, world.mechanics.reference_points_tool)
    low = pts_t[int(np.argmin(pts_t[:, 2]))]
    T[:2, 3] += np.asarray(contact_xy, dtype=np.float64) - low[:2]
    # vertical: bisection on the wrist height for min signed distance = 0
    hi, lo = 2.0, -1.0
    T[2, 3] = hi
    if _lowest(world, T)[0] <= 0.0:
        raise SimContactError("touch_pose: the tool touches the surface even 2 m above the table")
    for _ in range(80):
        mid = 0.5 * (hi + lo)
        T[2, 3] = mid
        if _lowest(world, T)[0] > 0.0:
            hi = mid
        else:
            lo = mid
    T[2, 3] = hi
    return T


@dataclass(frozen=True)
class PressResult:
    """A press: the wrist pose, its depth below the touch pose (m), and the solved state."""

    T_base_wrist: np.ndarray
    depth: float
    state: ContactState


def _pose_at(T_touch: np.ndarray, depth: float) -> np.ndarray:
    T = T_touch.copy()
    T[2, 3] -= depth
    return T


def _walk(
    world: SpatulaWorld, T_touch: np.ndarray, stop_force: float, max_depth: float, df: float
) -> list[PressResult]:
    """Load quasi-statically from the touch pose straight down until the normal force reaches ``stop_force``.
    Steps adapt so each adds about ``df`` newtons."""
    world.reset()
    out = [PressResult(T_touch, 0.0, world.solve(T_touch))]
    depth, step = 0.0, 2e-5
    while out[-1].state.total_normal_force < stop_force:
        depth += step
        if depth > max_depth:
            raise SimContactError(
                f"{world.spec.id}: no {stop_force:g} N within {max_depth * 1e3:.0f} mm of pressing "
                f"(reached {out[-1].state.total_normal_force:.2f} N)"
            )
        T = _pose_at(T_touch, depth)
        st = world.solve(T)
        gained = st.total_normal_force - out[-1].state.total_normal_force
        out.append(PressResult(T, depth, st))
        if gained < 0.5 * df:
            step *= 1.6
        elif gained > 1.5 * df:
            step *= 0.5
    return out


def press(
    spec: SpatulaSpec | str | SpatulaWorld,
    force_n: float,
    R_base_wrist: np.ndarray | None = None,
    contact_xy: Sequence[float] = (0.5, 0.0),
    surface: Surface | None = None,
    tol_n: float = 1e-3,
    max_depth: float = 0.08,
) -> PressResult:
    """Press the tool straight down (base -z) from first touch until the total normal force is ``force_n``.

    The loading is quasi-static and frictional (the world's friction history is reset at touch), found by
    stepping down and then bisecting on the depth within the last step. With a world given, that world is
    left at the found pose.
    """
    if not (math.isfinite(force_n) and force_n > 0.0):
        raise ValueError(f"force_n must be a positive number of newtons, got {force_n!r}")
    world = spec if isinstance(spec, SpatulaWorld) else SpatulaWorld(spec, surface=surface)
    T_touch = touch_pose(world, R_base_wrist, contact_xy)
    path = _walk(world, T_touch, force_n, max_depth, df=max(force_n / 10.0, 0.2))
    if len(path) == 1:
        return path[0]
    # bisection between the last two depths, re-loading from the lower one each time
    world.reset()
    for p in path[:-1]:
        world.solve(p.T_base_wrist)
    base = world.snapshot()
    lo, hi = path[-2].depth, path[-1].depth
    best = path[-1]
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        world.restore(base)
        st = world.solve(_pose_at(T_touch, mid))
        if st.total_normal_force < force_n:
            lo = mid
        else:
            hi = mid
            best = PressResult(_pose_at(T_touch, mid), mid, st)
        if abs(st.total_normal_force - force_n) <= tol_n:
            best = PressResult(_pose_at(T_touch, mid), mid, st)
            break
    world.restore(base)
    world.solve(best.T_base_wrist)
    return best


@dataclass(frozen=True)
class ForceDeflectionCurve:
    """Normal force versus largest blade deflection while pressing straight down at a fixed tilt."""

    object_id: str
    tilt_rad: float
    depth: np.ndarray  # (n,) m below first touch
    force: np.ndarray  # (n,) N, total normal force
    deflection: np.ndarray  # (n,) m, largest blade displacement

    def deflection_at(self, force_n: float) -> float:
        """Deflection (m) at a normal force (linear interpolation along the curve)."""
        if not self.force[0] <= force_n <= self.force[-1]:
            raise ValueError(
                f"{force_n} N lies outside the curve's range [{self.force[0]:.2f}, {self.force[-1]:.2f}] N"
            )
        return float(np.interp(force_n, self.force, self.deflection))


def force_deflection_curve(
    spec: SpatulaSpec | str,
    max_force_n: float = 16.0,
    tilt_rad: float = PRESS_TILT_RAD,
    surface: Surface | None = None,
    df: float = 0.25,
) -> ForceDeflectionCurve:
    """Press ``spec`` straight down from first touch at tool tilt ``tilt_rad`` until ``max_force_n``."""
    world = SpatulaWorld(spec, surface=surface)
    T_touch = touch_pose(world, press_orientation(tilt_rad))
    path = _walk(world, T_touch, max_force_n, 0.12, df)
    return ForceDeflectionCurve(
        object_id=world.spec.id,
        tilt_rad=float(tilt_rad),
        depth=np.array([p.depth for p in path]),
        force=np.array([p.state.total_normal_force for p in path]),
        deflection=np.array([p.state.max_deflection for p in path]),
    )
