"""What every protocol shares: parameters from YAML defaults, the per-step pipeline, contact keeping.

A protocol runs one episode at a time against a :class:`~rig.client.RigClient` (Zenoh only) with the
:class:`~rig.client.SafetyMonitor` always on, and hands each finished step to a sink (the recorder) as a
:class:`~rig.messages.StepRecord`. Randomness comes only from the ``numpy.random.Generator`` it is given,
built from the seed on the command line and saved with the recording: the same seed gives the same actions.
"""

from __future__ import annotations

import dataclasses
import time
import typing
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


def load_params(cls: type, name: str, overrides: dict[str, Any] | None = None, *, source: str = "") -> Any:
    """Parameters of protocol ``name``: ``protocols/<name>.yaml`` defaults, then ``overrides``, validated
    (types, lengths, the protocol's own checks). ``source`` says where the overrides came from, for the
    error message. Raises :class:`ConfigError` naming the parameter, e.g.
    ``spatula_table (--params run.yaml): steps: input should be a valid integer (got 'many')``."""
    from pydantic import TypeAdapter, ValidationError

    path = Path(__file__).with_name(f"{name}.yaml")
    raw = yaml.safe_load(path.read_text()) or {}
    raw.update(overrides or {})
    where = f"{name} ({source})" if source else name
    _refuse_unknown(cls, raw, f"{where}: unknown protocol parameter(s)")
    hints = typing.get_type_hints(cls)
    values = {}
    for key, value in raw.items():
        try:  # strict: no "4" for 4 and no true for 1; YAML lists become the tuples the fields are
            values[key] = TypeAdapter(hints[key]).validate_python(_tuples(value), strict=True)
        except ValidationError as err:
            raise ConfigError(f"{where}: {_param_problem(key, err, value)}") from err
    try:
        return cls(**values)
    except (TypeError, ValueError) as err:  # the protocol's own checks (__post_init__)
        raise ConfigError(f"{where}: bad protocol parameters: {err}") from err


def read_params_file(path: Path, cls: type, name: str) -> dict[str, Any]:
    """The protocol parameters of a ``--params FILE``: a YAML mapping of the keys of
    ``protocols/<name>.yaml``. An unreadable file, a file that is not a mapping, or an unknown key is a
    :class:`ConfigError` naming the file (values are checked by :func:`load_params`)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"--params {path}: no such file")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" line {mark.line + 1}, column {mark.column + 1}:" if mark else ""
        raise ConfigError(f"--params {path}:{where} not valid YAML: {getattr(err, 'problem', err)}") from err
    if raw is None:
        return {}
    if not isinstance(raw, dict) or not all(isinstance(k, str) for k in raw):
        raise ConfigError(
            f"--params {path}: must be a YAML mapping of {name} parameters (the keys of "
            f"protocols/{name}.yaml), got {type(raw).__name__}"
        )
    _refuse_unknown(cls, raw, f"--params {path}: unknown {name} parameter(s)")
    return dict(raw)


def _tuples(v: Any) -> Any:
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v


def _refuse_unknown(cls: type, raw: dict, what: str) -> None:
    """A :class:`ConfigError` naming the keys of ``raw`` that are no field of ``cls`` (``what`` leads)."""
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - fields)
    if unknown:
        raise ConfigError(f"{what} {unknown}{_did_you_mean(unknown, fields)}; known: {sorted(fields)}")


def _did_you_mean(unknown: list[str], fields: set[str]) -> str:
    import difflib

    close = difflib.get_close_matches(unknown[0], sorted(fields), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _param_problem(key: str, err: Any, value: Any) -> str:
    """The first problem of a pydantic ``ValidationError`` of parameter ``key`` as ``key: problem (got
    value)``."""
    e = err.errors()[0]
    msg = str(e["msg"])
    msg = msg[:1].lower() + msg[1:]
    if e["type"] == "missing" and e["loc"]:
        return f"{key}: too few values (got {value!r})"
    at = "".join(f"[{x}]" for x in e["loc"])
    return f"{key}{at}: {msg} (got {value!r})"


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
    def from_overrides(cls, overrides: dict[str, Any] | None = None, *, source: str = "") -> Protocol:
        return cls(load_params(cls.Params, cls.name, overrides, source=source))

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
        if not reply.ok and reply.message.startswith(m.GUARD_PREFIX):
            raise SafetyError(reply.message)  # the arm's host stopped it (and retracted): a safety abort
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
    window = average_wrench(
        times,
        wrenches,
        start,
        window_s,
        min_samples=stalled_below(window_s, ctx.client.ft_rate_hz),
        rate_hz=ctx.client.ft_rate_hz,
    )
    return window, ctx.client.pose()


def stalled_below(window_s: float, rate_hz: float | None) -> int:
    """The fewest wrench samples a window may hold before the step is an error (a stalled stream), not just
    ``underfilled``: 10, or half of what the sensor's rate puts in the window where that is fewer (a 10 ms
    window at 1 kHz expects 10 samples, and one short of that is a flag, not an abort)."""
    if rate_hz is None:
        return 10
    return max(1, min(10, int(0.5 * rate_hz * window_s)))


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
    "read_params_file",
]
