"""nominal_scan: the object's full undeformed cloud, required once per object before training.

As in the paper, the arm holds the tool in free space in front of the camera and turns it: at every view
(roll x tilt x yaw) the tool is scanned, the cloud registered into the wrist frame with the camera
extrinsics and the arm pose, and segmented; the views are merged and voxel-downsampled into one cloud with
outward normals (each view's normals point to the camera, which is outside the tool). Turning about the
vertical (yaw) keeps the same face of a tilted blade towards a camera above it; the roll of pi about the
tool axis shows the other face, without which that face would be missing from the nominal cloud. The
episode records one step per view and the merged cloud; its normalization (one scale and offset per
object, so the nominal shape fits the 2x2x2 box with room for deformation) is computed from it and
recorded with it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocols.base import EpisodeContext, EpisodeOutcome, Protocol, measure_step
from rig.geometry import press_orientation


@dataclass(frozen=True)
class NominalScanParams:
    view_position: tuple[float, float, float] = (0.5, 0.0, 0.40)
    view_yaws: tuple[float, ...] = (0.0, 1.571, 3.142, 4.712)
    view_tilts: tuple[float, ...] = (0.6, 1.2)
    view_rolls: tuple[float, ...] = (0.0, 3.142)
    speed_m_s: float = 0.1
    angular_speed_rad_s: float = 0.8
    settle_s: float = 0.05
    crop_min: tuple[float, float, float] = (-0.12, -0.12, 0.0)
    crop_max: tuple[float, float, float] = (0.12, 0.12, 0.40)
    voxel_m: float = 0.0015
    episodes: int = 1

    def __post_init__(self) -> None:
        if not self.view_yaws or not self.view_tilts or not self.view_rolls:
            raise ValueError("nominal_scan needs at least one view yaw, one view tilt and one view roll")


class NominalScan(Protocol):
    name = "nominal_scan"
    Params = NominalScanParams
    needs_contact = False

    def view_poses(self) -> list[np.ndarray]:
        p = self.params
        poses = []
        for roll in p.view_rolls:
            for tilt in p.view_tilts:
                for yaw in p.view_yaws:
                    T = np.eye(4)
                    T[:3, :3] = press_orientation(tilt_rad=tilt, roll_rad=roll, yaw_rad=yaw)
                    T[:3, 3] = p.view_position
                    poses.append(T)
        return poses

    def run_episode(self, ctx: EpisodeContext) -> EpisodeOutcome:
        p = self.params
        out = EpisodeOutcome()
        crop = (np.asarray(p.crop_min), np.asarray(p.crop_max))
        self.views: list[np.ndarray] = []
        self.view_normals: list[np.ndarray] = []
        previous = ctx.client.pose()
        for i, T in enumerate(self.view_poses()):
            T_reached = self.move(ctx, T, p.speed_m_s, p.angular_speed_rad_s)
            record = measure_step(
                ctx,
                i,
                np.zeros(6),
                np.concatenate([T_reached[:3, 3] - previous[:3, 3], np.zeros(3)]),
                crop,
                p.voxel_m,
                p.settle_s,
                0.01,
                contact_force_n=None,
                flags="nominal_view",
            )
            previous = T_reached
            self.views.append(record.cloud.valid_xyz())
            self.view_normals.append(
                np.stack([record.cloud.field_array(f"normal_{a}") for a in "xyz"], axis=-1)
            )
            out.steps += 1
            ctx.progress(i, f"view {i + 1}: {len(self.views[-1])} points")
        return out

    def merged(self) -> tuple[np.ndarray, np.ndarray]:
        """All views merged and voxel-downsampled per normal direction, so both faces of a thin blade stay
        (:func:`rig.processing.downsample_by_side`): ``(points, normals)`` in the wrist frame."""
        from rig.processing import downsample_by_side

        pts = np.concatenate(self.views).astype(np.float64)
        nrm = np.concatenate(self.view_normals).astype(np.float64).reshape(-1, 3)
        ok = np.isfinite(pts).all(axis=1) & np.isfinite(nrm).all(axis=1)
        nrm = nrm[ok] / np.maximum(np.linalg.norm(nrm[ok], axis=1, keepdims=True), 1e-12)
        return downsample_by_side(pts[ok], nrm, self.params.voxel_m)
