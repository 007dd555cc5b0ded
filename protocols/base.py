"""What every protocol shares: parameters from YAML defaults, the per-step pipeline, contact keeping.

A protocol runs one episode at a time against a :class:`~rig.client.RigClient` (Zenoh only) with the
:class:`~rig.client.SafetyMonitor` always on, and hands each finished step to a sink (the recorder) as a
:class:`~rig.messages.StepRecord`. Randomness comes only from the ``numpy.random.Generator`` it is given,
built from the seed on the command line and saved with the recording: the same seed gives the same actions.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import yaml

from rig import messages as m
from rig.client import RigClient, SafetyMonitor
from rig.errors import ConfigError, DeviceError, SafetyError

StepSink = Callable[[m.StepRecord], None]


def load_params(cls: type, name: str, overrides: dict[str, Any] | None = None) -> Any:
    """Parameters of protocol ``name``: ``protocols/<name>.yaml`` defaults, then ``overrides``."""
    path = Path(__file__).with_name(f"{name}.yaml")
    raw = yaml.safe_load(path.read_text()) or {}
    raw.update(overrides or {})
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - fields)
    if unknown:
        raise ConfigError(f"{name}: unknown protocol parameter(s) {unknown}; known: {sorted(fields)}")
    try:
        return cls(**raw)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{name}: bad protocol parameters: {err}") from err


@dataclass
class EpisodeOutcome:
    """How an episode ended: ``completed`` steps, ``aborted`` with a reason (safety, device), counters."""

    steps: int = 0
    aborted: str | None = None
    contact_corrections: int = 0
    notes: list[str] = field(default_factory=list)


@dataclass
class EpisodeContext:
    client: RigClient
    monitor: SafetyMonitor
    rng: np.random.Generator
    object_id: str
    episode: int
    sink: StepSink
    normalization: Any  # rig.processing.Normalization
    T_base_camera: np.ndarray
    progress: Callable[[int, str], None] = lambda step, note: None


class Protocol:
    """Base of the protocols. Subclasses set ``name`` and ``Params`` and implement :meth:`run_episode`."""

    name: ClassVar[str] = ""
    Params: ClassVar[type]
    needs_contact: ClassVar[bool] = True
    surface: ClassVar[str] = "table"

    def __init__(self, params: Any) -> None:
        self.params = params

    @classmethod
    def from_overrides(cls, overrides: dict[str, Any] | None = None) -> Protocol:
        return cls(load_params(cls.Params, cls.name, overrides))

    def params_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self.params)

    def run_episode(self, ctx: EpisodeContext) -> EpisodeOutcome:
        raise NotImplementedError

    # --- shared motion helpers ---------------------------------------------------------------------------
    @staticmethod
    def move(ctx: EpisodeContext, T: np.ndarray, speed: float, angular_speed: float) -> np.ndarray:
        """Move and return the pose reached; raises on a refusal, a device error or a safety stop."""
        ctx.monitor.check()
        reply = ctx.client.move_to(T, speed, angular_speed)
        ctx.monitor.check()
        if not reply.ok:
            raise DeviceError(f"arm move refused or failed: {reply.message}")
        return reply.pose.to_matrix()


# --- per-step pipeline: settle, wrench window, scan, register, segment ----------------------------
def settle_and_measure(ctx: EpisodeContext, settle_s: float, window_s: float) -> tuple[Any, np.ndarray]:
    """Wait ``settle_s`` after the motion, then average the wrench over the next ``window_s`` from sample
    timestamps (``start <= t < end``). Returns the :class:`rig.processing.WrenchWindow` (``underfilled``
    when it holds fewer samples than the F/T device's configured rate implies) and the wrist pose then."""
    from rig.processing import average_wrench

    state = ctx.client.arm_state()
    start = max(state.header.stamp.to_ns(), time.time_ns()) + int(settle_s * 1e9)
    end = start + round(window_s * 1e9)
    times, wrenches = ctx.client.wrenches.window(start, end)
    ctx.monitor.check()
    window = average_wrench(times, wrenches, start, window_s, rate_hz=ctx.client.ft_rate_hz)
    return window, ctx.client.pose()


def measure_step(
    ctx: EpisodeContext,
    step: int,
    commanded: np.ndarray,
    executed: np.ndarray,
    crop: tuple[np.ndarray, np.ndarray],
    voxel: float,
    settle_s: float,
    window_s: float,
    contact_force_n: float | None,
    flags: str = "",
    segment_options: dict | None = None,
) -> m.StepRecord:
    """One step's measurements, processed into the record the trainer consumes, and handed to the sink.

    ``in_contact`` is recorded from the measured wrench: its force norm is at least ``contact_force_n``
    (None: free space, never in contact). A wrench window with too few samples adds
    :data:`rig.messages.STEP_FLAG_WRENCH_UNDERFILLED` to ``flags``."""
    from rig.processing import cloud_to_wrist, segment_tool

    window, _ = settle_and_measure(ctx, settle_s, window_s)
    if window.underfilled:
        flags = ",".join(f for f in (flags, m.STEP_FLAG_WRENCH_UNDERFILLED) if f)
    scan = ctx.client.scan()
    ctx.monitor.check()
    T_bw = scan.T_base_wrist
    pts_wrist = cloud_to_wrist(scan.cloud.xyz(), ctx.T_base_camera, T_bw)
    seg = segment_tool(
        pts_wrist, T_bw, crop, T_base_camera=ctx.T_base_camera, voxel=voxel, **(segment_options or {})
    )
    cloud = m.PointCloud2.from_arrays(
        m.Header.now("wrist", scan.raw.device_time_ns),
        seg.points.astype(np.float32),
        normal=seg.normals.astype(np.float32),
    )
    record = m.StepRecord(
        header=m.Header.now("wrist", scan.raw.device_time_ns),
        object_id=ctx.object_id,
        episode=ctx.episode,
        step=step,
        wrist_pose=m.Pose.from_matrix(T_bw),
        action_commanded=np.asarray(commanded, dtype=float),
        action_executed=np.asarray(executed, dtype=float),
        wrench=m.Wrench.from_array(window.mean),
        wrench_samples=int(window.count),
        window_start=m.Time.from_ns(int(window.start_ns)),
        window_end=m.Time.from_ns(int(window.end_ns)),
        cloud=cloud,
        cloud_sequence=scan.raw.sequence,
        norm_scale=float(ctx.normalization.scale),
        norm_offset=np.asarray(ctx.normalization.offset, dtype=float),
        in_contact=contact_force_n is not None and float(np.linalg.norm(window.mean[:3])) >= contact_force_n,
        flags=flags,
    )
    ctx.sink(record)
    return record


# --- pose algebra ---------------------------------------------------------------------------------
def apply_action(T: np.ndarray, a: np.ndarray) -> np.ndarray:
    """``a`` = (dx, dy, dz, rx, ry, rz) in the base frame: translation added, rotation applied about the base
    axes at the wrist (``R_new = R(rx, ry, rz) @ R``)."""
    out = T.copy()
    out[:3, 3] = T[:3, 3] + a[:3]
    if len(a) > 3:
        out[:3, :3] = m.rpy_to_matrix(*a[3:6]) @ T[:3, :3]
    return out


def executed_action(T0: np.ndarray, T1: np.ndarray) -> np.ndarray:
    """The action that takes ``T0`` to ``T1`` in the same parametrization as :func:`apply_action`."""
    return np.concatenate([T1[:3, 3] - T0[:3, 3], m.matrix_to_rpy(T1[:3, :3] @ T0[:3, :3].T)])


__all__ = [
    "EpisodeContext",
    "EpisodeOutcome",
    "Protocol",
    "SafetyError",
    "apply_action",
    "executed_action",
    "load_params",
    "measure_step",
]
