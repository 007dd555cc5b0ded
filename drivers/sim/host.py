"""The simulated rig in one host process: one world shared by the sim arm, F/T and scanner.

:class:`SimWorldHost` holds the mounted object's world and the wrist pose the sim arm is at. The sim arm
moves the pose; each pose change is one quasi-static world step. The sim F/T box (a real Net F/T protocol
server on loopback, :mod:`drivers.sim.netft_server`) samples the current reaction wrench; the sim scanner
ray-casts the current deformed scene. The ``sim`` node serves ``rig/<rig>/sim/mount`` (which tool is in the
gripper) and publishes ``rig/<rig>/sim/truth`` with the ground truth of every scan.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import zlib
from dataclasses import dataclass

import numpy as np

from drivers.sim.catalogue import SPATULAS, SpatulaSpec
from drivers.sim.chain import ChainState, ChainWorld
from drivers.sim.geometry import TriMesh, make_transform, matrix_to_rpy, rpy_to_matrix
from drivers.sim.spatula import SimContactError
from drivers.sim.surfaces import Surface, Table
from drivers.sim.world import GroundTruth, SimFrames, SpatulaWorld
from rig.errors import DeviceError

#: Wrist above the table, flange pointing down.
DEFAULT_HOME = np.array([[1.0, 0, 0, 0.5], [0, -1.0, 0, 0.0], [0, 0, -1.0, 0.35], [0, 0, 0, 1.0]])


CHAIN_ID = "bike_chain"
#: The bike chain's fixed gripper (base frame, m) and the moving end's offset from the wrist (m).
CHAIN_FIXED_END = (0.5, -0.15, 0.30)
CHAIN_END_OFFSET = np.array([0.0, 0.0, -0.10])


@dataclass(frozen=True)
class ChainContact:
    """The chain's solved state in the terms the sim host uses for every world (see ContactState)."""

    T_base_wrist: np.ndarray
    chain: ChainState
    wrench: np.ndarray
    in_contact: bool
    contact_points_base: np.ndarray
    contact_forces_base: np.ndarray


class ChainSimWorld:
    """The bike chain: one end in a fixed gripper, the other in the arm's, behind the SpatulaWorld interface.

    The moving end is the wrist position plus :data:`CHAIN_END_OFFSET`; the reaction wrench is the chain's
    pull
    on the moving gripper, in the F/T sensor frame. Only a table surface is supported.
    """

    class spec:
        id = CHAIN_ID

    def __init__(self, frames: SimFrames, seed: int = 0, surface: Surface | None = None) -> None:
        if surface is not None and not isinstance(surface, Table):
            raise DeviceError("the sim bike chain only lies on the table, not in a wok")
        self.frames = frames
        self.chain = ChainWorld(CHAIN_FIXED_END, seed=seed)
        self._state: ChainContact | None = None
        self._truth_spacing = 0.0015

    @property
    def state(self) -> ChainContact | None:
        return self._state

    def solve(self, T_base_wrist: np.ndarray) -> ChainContact:
        T = np.asarray(T_base_wrist, dtype=float)
        try:
            cs = self.chain.solve(T[:3, 3] + CHAIN_END_OFFSET)
        except ValueError as err:
            raise SimContactError(f"bike chain: {err}") from err
        T_base_sensor = T @ self.frames.T_wrist_sensor
        on = cs.on_table
        forces = np.zeros((int(on.sum()), 3))
        forces[:, 2] = cs.table_forces[on]
        self._state = ChainContact(
            T.copy(), cs, cs.wrench_in(T_base_sensor), bool(on.any()), cs.link_positions[on].copy(), forces
        )
        return self._state

    def snapshot(self) -> tuple:
        return (self._state, self.chain.state)

    def restore(self, snap: tuple) -> None:
        self._state = snap[0]
        if snap[1] is None:
            self.chain.reset()
        else:
            self.chain._last = snap[1]

    def _require(self) -> ChainContact:
        if self._state is None:
            raise DeviceError("the sim chain has no solved pose yet")
        return self._state

    def scene_meshes(self) -> list[TriMesh]:
        return [self.chain.mesh(self._require().chain), Table().mesh()]

    def truth(self) -> GroundTruth:
        st = self._require()
        pts, nrm = self.chain.truth(st.chain, spacing=self._truth_spacing)
        T_wb = np.linalg.inv(st.T_base_wrist)
        pts_w = pts @ T_wb[:3, :3].T + T_wb[:3, 3]
        nrm_w = nrm @ T_wb[:3, :3].T
        contact = st.contact_points_base
        line = None
        if len(contact):
            d = np.linalg.norm(contact[:, None] - contact[None], axis=-1)
            i, j = np.unravel_index(np.argmax(d), d.shape)
            line = np.stack([contact[i], contact[j]])
        ends = st.chain.link_positions[[0, -1]]
        seg = ends[1] - ends[0]
        rel = st.chain.link_positions - ends[0]
        off_line = rel - np.outer(rel @ seg / max(seg @ seg, 1e-12), seg)
        return GroundTruth(
            CHAIN_ID,
            st.T_base_wrist.copy(),
            pts_w,
            nrm_w,
            contact.copy(),
            st.contact_forces_base.copy(),
            line,
            "line" if len(contact) > 1 else ("point" if len(contact) else "none"),
            st.wrench.copy(),
            float(np.linalg.norm(off_line, axis=1).max()),
        )


def _check_regrasp(regrasp_mm: float, regrasp_deg: float) -> None:
    if not (math.isfinite(regrasp_mm) and math.isfinite(regrasp_deg)) or regrasp_mm < 0 or regrasp_deg < 0:
        raise ValueError(f"regrasp ranges must be finite and >= 0, got {regrasp_mm} mm, {regrasp_deg} deg")


def regrasped(spec: SpatulaSpec, regrasp_mm: float, regrasp_deg: float, seed: int, draw: int) -> SpatulaSpec:
    """``spec`` gripped again: its grasp ``T_sensor_tool`` moved by a random offset in the tool's own frame.

    The offset's translation is uniform within +-``regrasp_mm`` along each tool axis and its rotation
    (roll, pitch, yaw about the tool axes) uniform within +-``regrasp_deg`` each, drawn from a generator
    seeded by ``(seed, object id, draw)``: the same draw of the same tool is the same grasp in every run.
    ``draw < 0`` or a zero range is the catalogue's grasp. This is what a lab's regrasp between
    trajectories does: the model is told the wrist pose, not where in the gripper the tool now sits.
    """
    _check_regrasp(regrasp_mm, regrasp_deg)
    if draw < 0 or (regrasp_mm == 0 and regrasp_deg == 0):
        return spec
    rng = np.random.default_rng([int(seed), zlib.crc32(spec.id.encode()), int(draw)])
    t = rng.uniform(-1.0, 1.0, 3) * regrasp_mm * 1e-3
    rpy = rng.uniform(-1.0, 1.0, 3) * math.radians(regrasp_deg)
    T = spec.T_sensor_tool @ make_transform(rpy_to_matrix(*rpy), t)
    return dataclasses.replace(spec, tool_translation=tuple(T[:3, 3]), tool_rpy=matrix_to_rpy(T[:3, :3]))


class SimWorldHost:
    """Thread-safe owner of the world state: mounted tool, wrist pose, last solution.

    ``regrasp_mm`` / ``regrasp_deg``: the range of the random grasp a :meth:`mount` with ``grasp >= 0`` puts
    the tool in (see :func:`regrasped`); 0 (the default) always grips it as the catalogue says.
    """

    def __init__(
        self,
        T_wrist_sensor: np.ndarray,
        home: np.ndarray | None = None,
        seed: int = 0,
        surface: Surface | None = None,
        object_id: str = "spatula_1",
        regrasp_mm: float = 0.0,
        regrasp_deg: float = 0.0,
    ) -> None:
        self.frames = SimFrames(T_wrist_sensor=np.asarray(T_wrist_sensor, dtype=float))
        self.seed = seed
        _check_regrasp(regrasp_mm, regrasp_deg)
        self.regrasp = (float(regrasp_mm), float(regrasp_deg))
        #: the grasp draw of the mounted tool (-1: the catalogue's grasp)
        self.grasp = -1
        self.surface: Surface = surface if surface is not None else Table()
        self._lock = threading.RLock()
        self._pose = np.asarray(home if home is not None else DEFAULT_HOME, dtype=float).copy()
        self._world: SpatulaWorld | None = None
        #: (pose, wrench at the sensor, external wrench in base) of the last committed state, swapped as one
        #: reference: the F/T box (1 kHz) and the arm's state loop read it without the lock, so the arm's
        #: physics (many trial solves under the lock while it presses) never starves them.
        self._committed: tuple[np.ndarray, np.ndarray, np.ndarray] = (
            self._pose.copy(),
            np.zeros(6),
            np.zeros(6),
        )
        self.mount(object_id)

    # --- tool --------------------------------------------------------------------------------------
    def mount(self, object_id: str, surface: Surface | None = None, grasp: int = -1) -> None:
        """Put ``object_id`` in the gripper (and optionally change the environment surface).

        ``grasp``: ``-1`` grips a spatula as the catalogue says; ``k >= 0`` grips it in the ``k``-th random
        grasp of this rig's regrasp range (:func:`regrasped`; the catalogue's grasp when the range is 0).
        The bike chain has one grasp. Raises :class:`DeviceError` for an unknown object and
        :class:`SimContactError` when the tool cannot be at the current wrist pose (move up first); the
        previous tool stays mounted then."""
        if object_id not in SPATULAS and object_id != CHAIN_ID:
            known = ", ".join([*sorted(SPATULAS), CHAIN_ID])
            raise DeviceError(f"the sim rig cannot mount {object_id!r}; it models: {known}")
        if isinstance(grasp, bool) or not isinstance(grasp, int | np.integer):
            raise DeviceError(f"grasp must be an integer (-1: the catalogue's grasp), got {grasp!r}")
        with self._lock:
            env = surface if surface is not None else self.surface
            world: SpatulaWorld | ChainSimWorld
            if object_id == CHAIN_ID:
                world = ChainSimWorld(self.frames, self.seed, surface=env)
            else:
                spec = regrasped(SPATULAS[object_id], *self.regrasp, self.seed, int(grasp))
                world = SpatulaWorld(spec, surface=env, frames=self.frames, seed=self.seed)
            world.solve(self._pose)
            self._world, self.surface = world, env
            self.grasp = int(grasp) if object_id != CHAIN_ID else -1
            self._commit()

    @property
    def object_id(self) -> str:
        return self.world.spec.id

    @property
    def world(self) -> SpatulaWorld | ChainSimWorld:
        if self._world is None:
            raise DeviceError("no tool mounted in the sim rig")
        return self._world

    # --- pose and physics ------------------------------------------------------------------------------
    @property
    def pose(self) -> np.ndarray:
        return self._committed[0].copy()

    def set_pose(self, T_base_wrist: np.ndarray) -> None:
        """Move the wrist (one world step). Raises :class:`SimContactError` for an impossible pose; the
        world then stays at the previous pose."""
        with self._lock:
            self.world.solve(T_base_wrist)
            self._pose = np.asarray(T_base_wrist, dtype=float).copy()
            self._commit()

    def _commit(self) -> None:
        """Publish the current state to the lock-free readers (called with the lock held)."""
        state = self.world.state
        wrench = np.zeros(6) if state is None else state.wrench.copy()
        if state is None or not state.in_contact:
            ext = np.zeros(6)
        else:
            f = state.contact_forces_base
            p = state.contact_points_base - state.T_base_wrist[:3, 3]
            ext = np.concatenate([f.sum(axis=0), np.cross(p, f).sum(axis=0)])
        self._committed = (self._pose.copy(), wrench, ext)

    def would_collide(self, T_base_wrist: np.ndarray) -> str | None:
        """Why the tool cannot take this pose, or None (the world is left unchanged)."""
        with self._lock:
            snap = self.world.snapshot()
            try:
                self.world.solve(T_base_wrist)
            except SimContactError as err:
                return str(err)
            finally:
                self.world.restore(snap)
        return None

    def trial_force_z(self, T_base_wrist: np.ndarray) -> float | None:
        """The vertical contact force on the tool (base frame, N) if the wrist were at ``T_base_wrist``, or
        None when the tool cannot be there; the world is left unchanged. A chain lying on the table pushes
        nothing back into the gripper: 0 for the chain."""
        with self._lock:
            if isinstance(self.world, ChainSimWorld):
                return 0.0
            snap = self.world.snapshot()
            try:
                state = self.world.solve(T_base_wrist)
            except SimContactError:
                return None
            finally:
                self.world.restore(snap)
            return float(state.contact_forces_base[:, 2].sum()) if state.in_contact else 0.0

    def wrench(self) -> np.ndarray:
        """The true reaction wrench at the sensor now (sensor frame)."""
        return self._committed[1].copy()

    def wrench_at(self, _time_ns: int) -> np.ndarray:
        """``wrench_source`` for the sim Net F/T box (quasi-static: the wrench of the current pose)."""
        return self.wrench()

    def external_wrench_base(self) -> np.ndarray:
        """What a Franka would estimate (``O_F_ext_hat_K``): contact force/torque on the tool, base frame,
        about the wrist origin."""
        return self._committed[2].copy()

    def scene(self) -> tuple[list, GroundTruth]:
        """Meshes to ray-cast (tool first) and the ground truth, from one consistent state."""
        with self._lock:
            return self.world.scene_meshes(), self.world.truth()
