"""spatula_table: random contact-keeping actions of a spatula on a table (the paper's spatula dataset).

Each trajectory: move to a random wrist position in the start box (tool tilted so the blade meets the table
at about 40 degrees), bias the F/T sensor in free space, bring the tool into contact with a guarded
approach and press to ``press_force_n``; then ``steps`` times: draw a random action within ``action_range``
(redrawn if it would leave the wander limits), execute it, keep contact (lower the tool when the normal
force fell under ``contact_min_n``, raise it when over ``contact_max_n``), settle, average the wrench over
0.05 s, scan, register and segment the cloud, and record the step with both the commanded and the executed
action (the pose change that really happened, corrections included). Finally lift the tool clear.
``wok`` runs the same loop over the sim wok.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocols.base import (
    EpisodeContext,
    EpisodeOutcome,
    Protocol,
    apply_action,
    executed_action,
    measure_step,
)
from rig import messages as m
from rig.errors import DeviceError
from rig.geometry import press_orientation


@dataclass(frozen=True)
class SpatulaTableParams:
    episodes: int = 28
    steps: int = 24
    start_box_center: tuple[float, float, float] = (0.36, -0.03, 0.20)
    start_box_size: tuple[float, float, float] = (0.10, 0.24, 0.06)
    start_tilt_rad: float = 0.8727
    start_yaw_rad: float = -1.5707963
    action_range: tuple[float, ...] = (0.02, 0.02, 0.01, 0.05, 0.04, 0.04)
    max_rotation_from_start_rad: float = 0.35
    max_wander_m: float = 0.08
    contact_min_n: float = 1.5
    contact_max_n: float = 12.0
    press_force_n: float = 5.0
    approach_speed_m_s: float = 0.03
    touch_force_n: float = 0.8
    action_speed_m_s: float = 0.05
    action_angular_speed_rad_s: float = 0.3
    settle_s: float = 0.05
    wrench_window_s: float = 0.05
    voxel_m: float = 0.002

    def __post_init__(self) -> None:
        if len(self.action_range) != 6 or min(self.action_range) < 0:
            raise ValueError(
                f"action_range needs 6 non-negative values (x y z roll pitch yaw), got {self.action_range}"
            )
        if not 0 < self.contact_min_n < self.press_force_n < self.contact_max_n:
            raise ValueError("need 0 < contact_min_n < press_force_n < contact_max_n")
        if self.episodes < 1 or self.steps < 1:
            raise ValueError("episodes and steps must be at least 1")


def start_orientation(tilt: float, yaw: float) -> np.ndarray:
    """Wrist pointing down (flange z to -base z), tilted by ``tilt`` about the blade's width axis, then
    yawed: the sim's press orientation."""
    return press_orientation(tilt_rad=tilt, yaw_rad=yaw)


class SpatulaTable(Protocol):
    name = "spatula_table"
    Params = SpatulaTableParams

    def _normal_force(self, ctx: EpisodeContext) -> float:
        latest = ctx.client.wrenches.latest()
        return 0.0 if latest is None else float(np.linalg.norm(latest[1][:3]))

    def _measured_force(self, ctx: EpisodeContext) -> float:
        from protocols.base import settle_and_measure

        p = self.params
        window, _ = settle_and_measure(ctx, p.settle_s, p.wrench_window_s)
        return float(np.linalg.norm(window.mean[:3]))

    def _approach(self, ctx: EpisodeContext, T_cmd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Guarded descent in small steps until the tool touches, then press to ``press_force_n``.
        Returns ``(commanded, reached)`` poses (they differ by the arm's compliance in contact)."""
        p = self.params
        step = 0.002
        lowest = ctx.client.cfg.safety.workspace.min[2]
        for _ in range(400):
            if self._measured_force(ctx) >= p.touch_force_n:
                break
            T_cmd = T_cmd.copy()
            T_cmd[2, 3] -= step
            if T_cmd[2, 3] < lowest:
                raise DeviceError("no contact before the bottom of the workspace: is the tool mounted?")
            self.move(ctx, T_cmd, p.approach_speed_m_s, p.action_angular_speed_rad_s)
        else:
            raise DeviceError("guarded approach: no contact within 400 steps")
        return self._hold_force(ctx, T_cmd, p.press_force_n)

    def _hold_force(
        self, ctx: EpisodeContext, T_cmd: np.ndarray, target: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Move the commanded pose vertically until the normal force is near ``target`` (secant steps on
        force vs commanded height). Returns ``(commanded, reached)``."""
        p = self.params
        z_prev = f_prev = None
        reached = ctx.client.pose()
        tolerance = 0.5 * min(target - p.contact_min_n, p.contact_max_n - target)
        for _ in range(40):
            f = self._measured_force(ctx)
            if abs(f - target) < tolerance:
                return T_cmd, reached
            stiffness = 1500.0 if f >= p.touch_force_n else 300.0
            if z_prev is not None and abs(f - f_prev) > 0.05 and abs(z_prev - T_cmd[2, 3]) > 1e-7:
                stiffness = float(np.clip((f - f_prev) / (z_prev - T_cmd[2, 3]), 100.0, 1e5))
            dz = float(np.clip((target - f) / stiffness, -0.004, 0.004))
            z_prev, f_prev = T_cmd[2, 3], f
            T_cmd = T_cmd.copy()
            T_cmd[2, 3] -= dz
            reached = self.move(ctx, T_cmd, p.approach_speed_m_s, p.action_angular_speed_rad_s)
        raise DeviceError(f"could not bring the contact force to {target:g} N (last {f:.2f} N)")

    def _draw_action(self, ctx: EpisodeContext, T: np.ndarray, T_start: np.ndarray) -> np.ndarray:
        p = self.params
        rng_ = np.asarray(p.action_range)
        ws = ctx.client.cfg.safety.workspace
        for _ in range(100):
            a = ctx.rng.uniform(-rng_, rng_)
            T_new = apply_action(T, a)
            wander = np.linalg.norm(T_new[:2, 3] - T_start[:2, 3])
            rot = np.linalg.norm(m.matrix_to_rotvec(T_new[:3, :3] @ T_start[:3, :3].T))
            if (
                wander <= p.max_wander_m
                and rot <= p.max_rotation_from_start_rad
                and ws.contains(T_new[:3, 3])
            ):
                return a
        raise DeviceError("could not draw an action that stays inside the wander and workspace limits")

    def run_episode(self, ctx: EpisodeContext) -> EpisodeOutcome:
        p = self.params
        out = EpisodeOutcome()
        c = np.asarray(p.start_box_center)
        start = ctx.rng.uniform(c - np.asarray(p.start_box_size) / 2, c + np.asarray(p.start_box_size) / 2)
        T = np.eye(4)
        T[:3, :3] = start_orientation(p.start_tilt_rad, p.start_yaw_rad)
        T[:3, 3] = start
        T = self.move(ctx, T, ctx.client.cfg.safety.max_speed_m_s * 0.5, p.action_angular_speed_rad_s)
        ctx.client.bias()  # free space, at the working orientation: the reading is now the contact wrench
        T_cmd, T = self._approach(ctx, T)
        T_start = T
        # crop to the box that normalization maps onto [-1, 1]^3, so every normalized cloud lies inside it
        crop = ctx.normalization.box_wrist()
        for step in range(p.steps):
            a = self._draw_action(ctx, T_cmd, T_start)
            T_before = T
            T_cmd = apply_action(T_cmd, a)
            T = self.move(ctx, T_cmd, p.action_speed_m_s, p.action_angular_speed_rad_s)
            f = self._measured_force(ctx)
            flags = ""
            if f < p.contact_min_n or f > p.contact_max_n:
                flags = "contact_lost" if f < p.contact_min_n else "force_backed_off"
                T_cmd, T = self._hold_force(ctx, T_cmd, p.press_force_n)
                out.contact_corrections += 1
            record = measure_step(
                ctx,
                step,
                a,
                executed_action(T_before, T),
                crop,
                p.voxel_m,
                p.settle_s,
                p.wrench_window_s,
                contact_force_n=p.touch_force_n,
                flags=flags,
            )
            out.steps += 1
            ctx.progress(step, f"F={np.linalg.norm(record.wrench.to_array()[:3]):.1f} N {flags}")
        lift = T_cmd.copy()
        lift[2, 3] = min(T[2, 3] + 0.05, ctx.client.cfg.safety.workspace.max[2])
        self.move(ctx, lift, ctx.client.cfg.safety.max_speed_m_s * 0.5, p.action_angular_speed_rad_s)
        return out


class Wok(SpatulaTable):
    """Scraping in the sim wok: the same contact-keeping loop over a spherical bowl."""

    name = "wok"
    surface = "wok"
