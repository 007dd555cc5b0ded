"""Every message the system exchanges, in one module: one encoding (CDR), one schema (ros2msg) each.

The same bytes travel on Zenoh and sit in MCAP: a device node encodes a message once, the recorder copies
the payload into the file untouched. Foxglove reads every channel: clouds are ``sensor_msgs/msg/PointCloud2``
(shown by the 3D panel), frames ``tf2_msgs/msg/TFMessage``, and every numeric field of the ``rig_msgs``
types plots. rig's own types carry ``SCHEMA_VERSION`` in their schema text; standard ROS types are frozen.

Conventions: SI units (metres, newtons, N*m, radians, seconds); times are nanoseconds since the Unix epoch
(``header.stamp`` is the device's time); wrenches are ``[Fx, Fy, Fz, Tx, Ty, Tz]`` in the frame named by
``header.frame_id``. Point clouds are in metres: the PhoXi (and the sim scanner) measure millimetres and the
scanner backend converts once, so every cloud on the bus, in MCAP and in Foxglove has the same unit.

Each message on the bus also has an envelope (see :mod:`rig.bus`): a per-stream sequence number and the
device time, carried as the Zenoh attachment and recorded as the MCAP message's ``sequence`` and
``publish_time``.

Messages (``rig_msgs`` unless noted):

=====================  ====================================================================
WrenchSample           one F/T sample: wrench, sensor sequences (RDT and F/T), status word
ArmState               wrist pose O_T_EE, joints q/dq, external wrench estimate, mode, error
PointCloud2 (sensor)   organized XYZ (+ normals, confidence), NaN where the scanner saw nothing
MoveRequest            Cartesian move of the wrist (absolute or relative) with speed limits
StopRequest            stop the arm now
BiasRequest            zero the F/T sensor
TriggerRequest         take one scan
MountRequest           sim only: which tool is in the gripper, table or wok
SequencesRequest       the stop handshake: ask a node for its streams' last sequence numbers
StreamSequences        its answer: per stream key the last sequence number published
ClaimRequest           claim the commanding role of a rig at its arm node (one commander per rig)
OwnerRequest           which process serves a device?  ProcessInfo: its answer
CommandReply           the answer to any request: ok / refused / error / timeout, what happened
StepRecord             the per-step record the trainer consumes
SimTruth               sim only: ground-truth deformed surface, contact set, contact line, wrench
TFMessage (tf2)        frame transforms for Foxglove and for re-registration
Marker (visualization) live estimation: estimated/predicted surface (triangle list), contact line
WrenchStamped (geom.)  live estimation: the predicted wrench (and the measured one it is compared with)
EstimateStatus         live estimation: filter step latency, particle spread, skipped steps
=====================  ====================================================================

The live-estimation types (``rig collect --live``, ``rig estimate``) are standard ROS 2 types where one
exists, so Foxglove's 3D panel draws them without any extension: ``visualization_msgs/msg/Marker`` is the
ROS 2 Humble definition (the version without textures), which Foxglove decodes from the schema text.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np

from rig.cdr import boolean, decode, encode, f32, f64, i32, message, schema_of, u8, u32, u64
from rig.errors import MessageError

__all__ = [
    "GUARD_PREFIX",
    "STEP_FLAG_WRENCH_UNDERFILLED",
    "ArmState",
    "BiasRequest",
    "ClaimRequest",
    "ColorRGBA",
    "CommandReply",
    "Duration",
    "EstimateStatus",
    "Header",
    "Marker",
    "MountRequest",
    "MoveRequest",
    "OwnerRequest",
    "Point",
    "PointCloud2",
    "PointField",
    "Pose",
    "ProcessInfo",
    "Quaternion",
    "SequencesRequest",
    "SimTruth",
    "StepRecord",
    "StopRequest",
    "StreamSequence",
    "StreamSequences",
    "TFMessage",
    "Time",
    "Transform",
    "TransformStamped",
    "TriggerRequest",
    "Vector3",
    "Wrench",
    "WrenchSample",
    "WrenchStamped",
    "decode",
    "encode",
    "schema_of",
]


# --- standard ROS 2 types (definitions exactly as in ROS 2) -----------------------------------------------
@message("builtin_interfaces/msg/Time")
@dataclass(slots=True)
class Time:
    sec: i32 = 0
    nanosec: u32 = 0

    @classmethod
    def from_ns(cls, ns: int) -> Time:
        return cls(ns // 1_000_000_000, ns % 1_000_000_000)

    def to_ns(self) -> int:
        return self.sec * 1_000_000_000 + self.nanosec


@message("std_msgs/msg/Header")
@dataclass(slots=True)
class Header:
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""

    @classmethod
    def now(cls, frame_id: str, ns: int | None = None) -> Header:
        return cls(Time.from_ns(time.time_ns() if ns is None else ns), frame_id)


@message("geometry_msgs/msg/Vector3")
@dataclass(slots=True)
class Vector3:
    x: f64 = 0.0
    y: f64 = 0.0
    z: f64 = 0.0

    def to_array(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z])

    @classmethod
    def from_array(cls, v: np.ndarray | list[float]) -> Vector3:
        return cls(float(v[0]), float(v[1]), float(v[2]))


@message("geometry_msgs/msg/Point")
@dataclass(slots=True)
class Point:
    x: f64 = 0.0
    y: f64 = 0.0
    z: f64 = 0.0

    def to_array(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z])

    @classmethod
    def from_array(cls, v: np.ndarray | list[float]) -> Point:
        return cls(float(v[0]), float(v[1]), float(v[2]))


@message("geometry_msgs/msg/Quaternion")
@dataclass(slots=True)
class Quaternion:
    x: f64 = 0.0
    y: f64 = 0.0
    z: f64 = 0.0
    w: f64 = 1.0


@message("geometry_msgs/msg/Pose")
@dataclass(slots=True)
class Pose:
    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)

    @classmethod
    def from_matrix(cls, T: np.ndarray) -> Pose:
        """A pose from a 4x4 homogeneous transform."""
        x, y, z, w = matrix_to_quaternion(np.asarray(T)[:3, :3])
        return cls(Point.from_array(np.asarray(T)[:3, 3]), Quaternion(x, y, z, w))

    def to_matrix(self) -> np.ndarray:
        q = self.orientation
        T = np.eye(4)
        T[:3, :3] = quaternion_to_matrix((q.x, q.y, q.z, q.w))
        T[:3, 3] = self.position.to_array()
        return T


@message("geometry_msgs/msg/Transform")
@dataclass(slots=True)
class Transform:
    translation: Vector3 = field(default_factory=Vector3)
    rotation: Quaternion = field(default_factory=Quaternion)

    @classmethod
    def from_matrix(cls, T: np.ndarray) -> Transform:
        x, y, z, w = matrix_to_quaternion(np.asarray(T)[:3, :3])
        return cls(Vector3.from_array(np.asarray(T)[:3, 3]), Quaternion(x, y, z, w))

    def to_matrix(self) -> np.ndarray:
        q = self.rotation
        T = np.eye(4)
        T[:3, :3] = quaternion_to_matrix((q.x, q.y, q.z, q.w))
        T[:3, 3] = self.translation.to_array()
        return T


@message("geometry_msgs/msg/TransformStamped")
@dataclass(slots=True)
class TransformStamped:
    header: Header = field(default_factory=Header)
    child_frame_id: str = ""
    transform: Transform = field(default_factory=Transform)


@message("tf2_msgs/msg/TFMessage")
@dataclass(slots=True)
class TFMessage:
    transforms: list[TransformStamped] = field(default_factory=list)


@message("geometry_msgs/msg/Wrench")
@dataclass(slots=True)
class Wrench:
    force: Vector3 = field(default_factory=Vector3)
    torque: Vector3 = field(default_factory=Vector3)

    @classmethod
    def from_array(cls, w: np.ndarray | list[float]) -> Wrench:
        """From ``[Fx, Fy, Fz, Tx, Ty, Tz]``."""
        return cls(Vector3.from_array(w[:3]), Vector3.from_array(w[3:6]))

    def to_array(self) -> np.ndarray:
        f, t = self.force, self.torque
        return np.array([f.x, f.y, f.z, t.x, t.y, t.z])


_POINTFIELD_TYPES = {
    "INT8": 1,
    "UINT8": 2,
    "INT16": 3,
    "UINT16": 4,
    "INT32": 5,
    "UINT32": 6,
    "FLOAT32": 7,
    "FLOAT64": 8,
}


@message("sensor_msgs/msg/PointField", constants={k: ("uint8", v) for k, v in _POINTFIELD_TYPES.items()})
@dataclass(slots=True)
class PointField:
    name: str = ""
    offset: u32 = 0
    datatype: u8 = 7
    count: u32 = 1


_FIELD_DTYPES = {1: "i1", 2: "u1", 3: "<i2", 4: "<u2", 5: "<i4", 6: "<u4", 7: "<f4", 8: "<f8"}
_DTYPE_CODES = {np.dtype(v).str: k for k, v in _FIELD_DTYPES.items()}


@message("sensor_msgs/msg/PointCloud2")
@dataclass(slots=True)
class PointCloud2:
    """An organized (``height`` x ``width``) or unorganized (``height`` = 1) point cloud.

    Build one with :meth:`from_arrays`, read it with :meth:`xyz` / :meth:`field_array`. Points the sensor
    did not see are NaN (``is_dense`` false). Units: metres in ``header.frame_id``.
    """

    header: Header = field(default_factory=Header)
    height: u32 = 0
    width: u32 = 0
    fields: list[PointField] = field(default_factory=list)
    is_bigendian: boolean = False
    point_step: u32 = 0
    row_step: u32 = 0
    data: Annotated[bytes, "uint8[]"] = b""
    is_dense: boolean = False

    @classmethod
    def from_arrays(cls, header: Header, xyz: np.ndarray, **extra: np.ndarray) -> PointCloud2:
        """Pack ``xyz`` ((H, W, 3) organized or (N, 3)) and extra per-point channels into one cloud.

        ``extra`` channels are arrays of shape (H, W) / (N,) or (H, W, k) / (N, k); a k-vector channel
        named ``normal`` becomes fields ``normal_x, normal_y, normal_z``.
        """
        xyz = np.asarray(xyz)
        if xyz.ndim not in (2, 3) or xyz.shape[-1] != 3:
            raise MessageError(f"xyz must have shape (N, 3) or (H, W, 3), got {xyz.shape}")
        height, width = (xyz.shape[0], xyz.shape[1]) if xyz.ndim == 3 else (1, xyz.shape[0])
        n = height * width
        columns: list[tuple[str, np.ndarray]] = [("xyz", xyz.reshape(n, 3).astype("<f4", copy=False))]
        for name, arr in extra.items():
            arr = np.asarray(arr)
            if arr.size % n:
                raise MessageError(f"channel {name!r} has {arr.size} values, not a multiple of {n} points")
            arr = arr.reshape(n, -1)
            if arr.dtype.str not in _DTYPE_CODES:
                arr = arr.astype("<f4")
            columns.append((name, arr))
        fields: list[PointField] = []
        descr = []
        offset = 0
        for name, arr in columns:
            code = _DTYPE_CODES[arr.dtype.str]
            k = arr.shape[1]
            names = ("x", "y", "z") if name == "xyz" else ([name] if k == 1 else _suffixed(name, k))
            for sub in names:
                fields.append(PointField(sub, offset, code, 1))
                descr.append((sub, arr.dtype.str))
                offset += arr.dtype.itemsize
        packed = np.empty(
            n, dtype=np.dtype({"names": [d[0] for d in descr], "formats": [d[1] for d in descr]})
        )
        col = 0
        for _name, arr in columns:
            for j in range(arr.shape[1]):
                packed[descr[col][0]] = arr[:, j]
                col += 1
        finite = bool(np.isfinite(columns[0][1]).all())
        return cls(header, height, width, fields, False, offset, offset * width, packed.tobytes(), finite)

    def _structured(self) -> np.ndarray:
        if self.is_bigendian:
            raise MessageError("big-endian point clouds are not supported")
        dtype = np.dtype(
            {
                "names": [f.name for f in self.fields],
                "formats": [_FIELD_DTYPES[f.datatype] for f in self.fields],
                "offsets": [f.offset for f in self.fields],
                "itemsize": self.point_step,
            }
        )
        n = self.height * self.width
        if len(self.data) < n * self.point_step:
            raise MessageError(f"cloud data has {len(self.data)} bytes, needs {n * self.point_step}")
        return np.frombuffer(self.data, dtype=dtype, count=n)

    def field_array(self, name: str) -> np.ndarray:
        """One channel, shaped (H, W) for organized clouds or (N,) otherwise."""
        names = [f.name for f in self.fields]
        if name not in names:
            raise MessageError(f"cloud has no field {name!r}; it has {names}")
        arr = self._structured()[name]
        return arr.reshape(self.height, self.width) if self.height > 1 else arr

    def xyz(self, organized: bool = False) -> np.ndarray:
        """XYZ as float32, (H, W, 3) if ``organized`` else (N, 3) including NaN points."""
        s = self._structured()
        out = np.stack([s["x"], s["y"], s["z"]], axis=-1)
        return out.reshape(self.height, self.width, 3) if organized else out

    def valid_xyz(self) -> np.ndarray:
        """(M, 3) points with no NaN coordinate."""
        p = self.xyz()
        return p[np.isfinite(p).all(axis=1)]

    def has_field(self, name: str) -> bool:
        return any(f.name == name for f in self.fields)


def _suffixed(name: str, k: int) -> list[str]:
    if k == 3:
        return [f"{name}_x", f"{name}_y", f"{name}_z"]
    return [f"{name}_{i}" for i in range(k)]


# --- rig messages -------------------------------------------------------------------------------------
@message("rig_msgs/msg/WrenchSample", version=1)
@dataclass(slots=True)
class WrenchSample:
    """One calibrated F/T sample in the sensor frame (N, N*m).

    ``rdt_sequence``/``ft_sequence`` are the Net F/T's own counters; ``lost_before`` is how many samples the
    driver saw missing (by ``rdt_sequence``) just before this one; ``status`` is the sensor's status word,
    non-zero meaning a fault the sensor reports.
    """

    header: Header = field(default_factory=Header)
    wrench: Wrench = field(default_factory=Wrench)
    rdt_sequence: u32 = 0
    ft_sequence: u32 = 0
    status: u32 = 0
    lost_before: u32 = 0


ARM_MODES = {"IDLE": 0, "MOVING": 1, "ERROR": 2, "STOPPED": 3}


@message("rig_msgs/msg/ArmState", version=1, constants={k: ("uint8", v) for k, v in ARM_MODES.items()})
@dataclass(slots=True)
class ArmState:
    """The arm at one instant: wrist (flange) pose in the base frame, joints, external wrench estimate.

    ``external_wrench`` is the arm's own estimate of the wrench at the end effector in the base frame
    (libfranka ``O_F_ext_hat_K``); the F/T sensor is the measurement of record.
    """

    header: Header = field(default_factory=Header)
    pose: Pose = field(default_factory=Pose)
    q: Annotated[np.ndarray, "float64[7]"] = field(default_factory=lambda: np.zeros(7))
    dq: Annotated[np.ndarray, "float64[7]"] = field(default_factory=lambda: np.zeros(7))
    external_wrench: Wrench = field(default_factory=Wrench)
    mode: u8 = 0
    error: str = ""


@message(
    "rig_msgs/msg/MoveRequest", version=1, constants={"ABSOLUTE": ("uint8", 0), "RELATIVE": ("uint8", 1)}
)
@dataclass(slots=True)
class MoveRequest:
    """Move the wrist to ``target`` (base frame). RELATIVE: translation added to the current position and
    rotation applied in the base frame (``R_new = R_delta @ R_current``)."""

    request_id: u32 = 0
    target: Pose = field(default_factory=Pose)
    reference: u8 = 0
    max_speed: f64 = 0.05
    max_angular_speed: f64 = 0.3
    timeout_s: f64 = 10.0


@message("rig_msgs/msg/StopRequest", version=1)
@dataclass(slots=True)
class StopRequest:
    request_id: u32 = 0
    reason: str = ""


@message("rig_msgs/msg/SequencesRequest", version=1)
@dataclass(slots=True)
class SequencesRequest:
    """Ask a device node for the last sequence number each of its streams published (the stop handshake)."""

    request_id: u32 = 0


@message("rig_msgs/msg/StreamSequence", version=1)
@dataclass(slots=True)
class StreamSequence:
    """One stream's full bus key and the envelope sequence number of its last published message (0: none)."""

    key: str = ""
    sequence: u64 = 0


@message("rig_msgs/msg/StreamSequences", version=1)
@dataclass(slots=True)
class StreamSequences:
    """A device node's answer to :class:`SequencesRequest`: every stream it publishes, and when it looked."""

    request_id: u32 = 0
    stamp: Time = field(default_factory=Time)
    streams: list[StreamSequence] = field(default_factory=list)


@message("rig_msgs/msg/ClaimRequest", version=1)
@dataclass(slots=True)
class ClaimRequest:
    """Claim the commanding role of a rig at its arm node (one commander per rig).

    ``holder`` describes the claimant for error messages (``rig collect (pid 123 on ws, ...)``); ``token``
    is the key of the liveliness token the claimant holds while it commands (``rig/<rig>/commander/...``):
    the claim ends when that token disappears (the process ended or died)."""

    request_id: u32 = 0
    holder: str = ""
    token: str = ""


@message("rig_msgs/msg/OwnerRequest", version=1)
@dataclass(slots=True)
class OwnerRequest:
    """Ask a device node which process serves it (answered with :class:`ProcessInfo`)."""

    request_id: u32 = 0


@message("rig_msgs/msg/ProcessInfo", version=1)
@dataclass(slots=True)
class ProcessInfo:
    """Which process serves a device: its host name, pid, command line and start time, the rig host it runs
    as, and who started it (``started_by``/``started_by_pid``: e.g. the ``rig collect`` that started its
    simulated rig; empty when started by hand)."""

    request_id: u32 = 0
    hostname: str = ""
    pid: u32 = 0
    command: str = ""
    rig_host: str = ""
    started: Time = field(default_factory=Time)
    started_by: str = ""
    started_by_pid: u32 = 0

    def describe(self) -> str:
        """E.g. ``rig up (pid 4321 on host ws, since 2026-01-01 12:00:00, started by rig collect pid 43)``."""
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(self.started.to_ns() / 1e9))
        who = f", started by {self.started_by}" if self.started_by else ""
        what = self.command or "a device host"
        return f"{what} (pid {self.pid} on host {self.hostname}, since {since}{who})"


@message("rig_msgs/msg/BiasRequest", version=1)
@dataclass(slots=True)
class BiasRequest:
    request_id: u32 = 0


@message("rig_msgs/msg/TriggerRequest", version=1)
@dataclass(slots=True)
class TriggerRequest:
    request_id: u32 = 0
    timeout_s: f64 = 5.0


REPLY_CODES = {"OK": 0, "REFUSED": 1, "ERROR": 2, "TIMEOUT": 3}
#: How the message of a move reply begins when the arm host's own safety guard stopped the motion
#: (drivers/arm/guard.py; code ERROR): the protocol raises :class:`rig.errors.SafetyError` with it.
GUARD_PREFIX = "stopped by the arm host's safety guard"


@message("rig_msgs/msg/CommandReply", version=1, constants={k: ("uint8", v) for k, v in REPLY_CODES.items()})
@dataclass(slots=True)
class CommandReply:
    """The answer to a request. ``code`` is one of the constants; ``message`` explains anything not OK.

    ``pose`` is the wrist pose reached (move) and ``sequence`` the sequence number of the message the command
    produced (trigger: the cloud; bias: the first biased sample), 0 when not applicable.
    """

    request_id: u32 = 0
    code: u8 = 0
    message: str = ""
    pose: Pose = field(default_factory=Pose)
    sequence: u64 = 0
    stamp: Time = field(default_factory=Time)

    @property
    def ok(self) -> bool:
        return self.code == REPLY_CODES["OK"]


@message("rig_msgs/msg/MountRequest", version=2)
@dataclass(slots=True)
class MountRequest:
    """Simulated rig only: put ``object_id`` in the gripper and set the environment (``table`` or ``wok``).

    ``grasp``: -1 grips the tool as the sim catalogue says; ``k >= 0`` in the rig's ``k``-th random grasp
    (the sim arm's ``regrasp_mm`` / ``regrasp_deg``; the catalogue's grasp when those are 0). Version 2
    added it."""

    request_id: u32 = 0
    object_id: str = ""
    surface: str = "table"
    grasp: i32 = -1


#: ``StepRecord.flags`` entry of a step whose wrench window held fewer than 80 % of the samples the F/T
#: sensor's rate implies (``rig.processing.UNDERFILLED_FRACTION``); the dataset leaves such steps out.
STEP_FLAG_WRENCH_UNDERFILLED = "wrench_underfilled"


@message("rig_msgs/msg/StepRecord", version=1)
@dataclass(slots=True)
class StepRecord:
    """What one protocol step produced; the trainer reads only these.

    ``wrist_pose`` is p_t (base frame) when the scan was taken; ``action_commanded``/``action_executed`` are
    a_t (translation m then rotation rad, base frame; 6 values for tools, 3 for the chain's end point);
    ``wrench`` is the mean of the ``wrench_samples`` raw samples whose device time ``t`` lies in the
    half-open window ``window_start <= t < window_end`` (sensor frame); ``cloud`` is the segmented partial
    cloud in the wrist frame (metres); the normalized cloud is ``(p - norm_offset) * norm_scale`` (one
    scale/offset per object, from its nominal scan); ``flags`` holds comma-separated notes, among them
    :data:`STEP_FLAG_WRENCH_UNDERFILLED`.
    """

    header: Header = field(default_factory=Header)
    object_id: str = ""
    episode: u32 = 0
    step: u32 = 0
    wrist_pose: Pose = field(default_factory=Pose)
    action_commanded: Annotated[np.ndarray, "float64[]"] = field(default_factory=lambda: np.zeros(0))
    action_executed: Annotated[np.ndarray, "float64[]"] = field(default_factory=lambda: np.zeros(0))
    wrench: Wrench = field(default_factory=Wrench)
    wrench_samples: u32 = 0
    window_start: Time = field(default_factory=Time)
    window_end: Time = field(default_factory=Time)
    cloud: PointCloud2 = field(default_factory=PointCloud2)
    cloud_sequence: u64 = 0
    norm_scale: f64 = 1.0
    norm_offset: Annotated[np.ndarray, "float64[3]"] = field(default_factory=lambda: np.zeros(3))
    in_contact: boolean = False
    flags: str = ""


@message("rig_msgs/msg/SimTruth", version=1)
@dataclass(slots=True)
class SimTruth:
    """Simulated rig only: what really happened at one instant. Never read by training.

    ``surface`` is the full deformed object surface in the wrist frame (metres, with normals);
    ``contact_points`` the true contact set in the base frame; ``contact_line`` its two farthest points
    (empty without contact); ``wrench`` the noise-free reaction wrench in the sensor frame.
    """

    header: Header = field(default_factory=Header)
    object_id: str = ""
    surface: PointCloud2 = field(default_factory=PointCloud2)
    contact_points: list[Point] = field(default_factory=list)
    contact_line: list[Point] = field(default_factory=list)
    contact_kind: str = ""
    wrench: Wrench = field(default_factory=Wrench)
    max_deflection: f64 = 0.0
    scan_sequence: u64 = 0
    wrist_pose: Pose = field(default_factory=Pose)


@message("builtin_interfaces/msg/Duration")
@dataclass(slots=True)
class Duration:
    sec: i32 = 0
    nanosec: u32 = 0


@message("std_msgs/msg/ColorRGBA")
@dataclass(slots=True)
class ColorRGBA:
    r: f32 = 0.0
    g: f32 = 0.0
    b: f32 = 0.0
    a: f32 = 1.0


#: ``visualization_msgs/msg/Marker`` constants (types and actions), as in ROS 2.
MARKER_CONSTANTS: dict[str, tuple[str, int]] = {
    "ARROW": ("int32", 0),
    "CUBE": ("int32", 1),
    "SPHERE": ("int32", 2),
    "CYLINDER": ("int32", 3),
    "LINE_STRIP": ("int32", 4),
    "LINE_LIST": ("int32", 5),
    "CUBE_LIST": ("int32", 6),
    "SPHERE_LIST": ("int32", 7),
    "POINTS": ("int32", 8),
    "TEXT_VIEW_FACING": ("int32", 9),
    "MESH_RESOURCE": ("int32", 10),
    "TRIANGLE_LIST": ("int32", 11),
    "ADD": ("int32", 0),
    "MODIFY": ("int32", 0),
    "DELETE": ("int32", 2),
    "DELETEALL": ("int32", 3),
}


@message("visualization_msgs/msg/Marker", constants=MARKER_CONSTANTS)
@dataclass(slots=True)
class Marker:
    """A shape for a 3D view (ROS 2 Humble's definition). Live estimation uses ``TRIANGLE_LIST`` (every three
    ``points`` one triangle, in ``header.frame_id`` after ``pose``) for surfaces and ``LINE_LIST`` for the
    contact line; ``action`` ``DELETE`` clears the marker with the same ``ns``/``id`` (no contact line)."""

    header: Header = field(default_factory=Header)
    ns: str = ""
    id: i32 = 0
    type: i32 = 0
    action: i32 = 0
    pose: Pose = field(default_factory=Pose)
    scale: Vector3 = field(default_factory=lambda: Vector3(1.0, 1.0, 1.0))
    color: ColorRGBA = field(default_factory=ColorRGBA)
    lifetime: Duration = field(default_factory=Duration)
    frame_locked: boolean = False
    points: list[Point] = field(default_factory=list)
    colors: list[ColorRGBA] = field(default_factory=list)
    text: str = ""
    mesh_resource: str = ""
    mesh_use_embedded_materials: boolean = False

    def vertices(self) -> np.ndarray:
        """``points`` as an ``(N, 3)`` array."""
        return np.array([[p.x, p.y, p.z] for p in self.points], dtype=float).reshape(-1, 3)


@message("geometry_msgs/msg/WrenchStamped")
@dataclass(slots=True)
class WrenchStamped:
    header: Header = field(default_factory=Header)
    wrench: Wrench = field(default_factory=Wrench)


@message("rig_msgs/msg/EstimateStatus", version=1)
@dataclass(slots=True)
class EstimateStatus:
    """One live filter step (``rig collect --live``, ``rig estimate``): what it took and how sure it is.

    ``header.stamp`` is the estimated step's scan time; ``latency_s`` the wall time from the step's arrival
    at the estimator to its messages being out (queue wait + prediction + estimation + meshing);
    ``filter_s`` the filter's own time (predict + estimate); ``spread`` the particles' spread, the RMS over
    the contact-latent dimensions of the refined particles' standard deviation (``contact_std`` per
    dimension); ``effective_particles`` ``1 / sum(w^2)`` of the weights; ``min_loss`` the best particle's
    L_geo; ``skipped_steps`` the steps of this episode the estimator dropped so far (it lags at most one
    step); ``predicted`` whether this step's prediction (from the step before) was made; ``contact`` whether
    a contact line was found on the table plane.
    """

    header: Header = field(default_factory=Header)
    episode: u32 = 0
    step: u32 = 0
    latency_s: f64 = 0.0
    filter_s: f64 = 0.0
    spread: f64 = 0.0
    contact_std: Annotated[np.ndarray, "float64[]"] = field(default_factory=lambda: np.zeros(0))
    effective_particles: f64 = 0.0
    min_loss: f64 = 0.0
    particles: u32 = 0
    skipped_steps: u32 = 0
    predicted: boolean = False
    contact: boolean = False


ALL_MESSAGES: tuple[type, ...] = (
    WrenchSample,
    ArmState,
    PointCloud2,
    MoveRequest,
    StopRequest,
    BiasRequest,
    TriggerRequest,
    MountRequest,
    CommandReply,
    StepRecord,
    SimTruth,
    TFMessage,
    Marker,
    WrenchStamped,
    EstimateStatus,
)


# --- rotations ----------------------------------------------------------------------------------------
def quaternion_to_matrix(q: tuple[float, float, float, float] | np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion ``(x, y, z, w)`` (normalized first)."""
    x, y, z, w = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """Quaternion ``(x, y, z, w)`` with w >= 0 of a rotation matrix."""
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return float(q[0]), float(q[1]), float(q[2]), float(q[3])


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (fixed-axis roll, pitch, yaw about base x, y, z)."""
    cr, sr, cp, sp, cy, sy = (
        np.cos(roll),
        np.sin(roll),
        np.cos(pitch),
        np.sin(pitch),
        np.cos(yaw),
        np.sin(yaw),
    )
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def matrix_to_rpy(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rpy_to_matrix`: ``(roll, pitch, yaw)`` with pitch in [-pi/2, pi/2]."""
    R = np.asarray(R, dtype=float)
    pitch = float(np.arcsin(np.clip(-R[2, 0], -1.0, 1.0)))
    if abs(R[2, 0]) < 1 - 1e-9:
        roll = float(np.arctan2(R[2, 1], R[2, 2]))
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    else:  # gimbal lock: put everything into yaw
        roll = 0.0
        yaw = float(np.arctan2(-R[0, 1], R[1, 1]))
    return np.array([roll, pitch, yaw])


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle) of a rotation matrix."""
    cos = float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    angle = np.acos(cos)
    if angle < 1e-9:
        return 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle > np.pi - 1e-6:
        w, v = np.linalg.eigh(R + R.T)
        return v[:, int(np.argmax(w))] * angle
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2.0 * np.sin(angle))
    return axis * angle


def rotvec_to_matrix(rv: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues)."""
    angle = float(np.linalg.norm(rv))
    if angle < 1e-12:
        return np.eye(3)
    k = np.asarray(rv) / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
