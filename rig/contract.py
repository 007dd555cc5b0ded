"""The recording contract's shared names: what the writer (:mod:`rig.recorder`) and the readers
(:mod:`rig.recording`, :mod:`virdo.dataset`, :mod:`virdo.evaluate`) agree on.

``recordings/README.md`` is the contract in words; this module holds its names in code: the recording format,
on-disk file names and their patterns, topics, metadata record names and keys, episode statuses and the
states a reader reports, and the few helpers that read a parsed ``session.yaml``. It imports nothing of
rig but its errors, so every side of the recording can stand on it: the writer and the reader import it,
never each other the wrong way round (the reader uses the writer's chunk writer for recovery; the writer never
imports the reader).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from rig.errors import RecordingError

# --- on-disk names ------------------------------------------------------------------------------------
RECORDING_FORMAT = 1
SESSION_FILE = "session.yaml"
EPISODE_RE = re.compile(r"^episode_(\d{4,})\.mcap$")
INTERRUPTED_RE = re.compile(r"^episode_(\d{4,})\.interrupted(?:-\d+)?\.mcap$")
RECOVERED_SUFFIX = ".recovered.mcap"
PROFILE = "ros2"

# --- topics of derived channels --------------------------------------------------------------------------
TOPIC_STEPS = "/steps"
TOPIC_TF = "/tf"
TOPIC_TF_STATIC = "/tf_static"
TOPIC_NOMINAL = "/nominal"
# live estimation (rig collect --live): derived channels of the episode, on the bus rig/<rig>/estimate/...
TOPIC_ESTIMATE_MESH = "/estimate/mesh"
TOPIC_ESTIMATE_PREDICTED_MESH = "/estimate/predicted_mesh"
TOPIC_ESTIMATE_CONTACT_LINE = "/estimate/contact_line"
TOPIC_ESTIMATE_PREDICTED_WRENCH = "/estimate/predicted_wrench"
TOPIC_ESTIMATE_MEASURED_WRENCH = "/estimate/measured_wrench"
TOPIC_ESTIMATE_STATUS = "/estimate/status"
#: the episode metadata record of a live-estimated episode (rig collect --live)
META_LIVE = "live"

# --- metadata records ------------------------------------------------------------------------------------
META_EPISODE = "episode"
META_EPISODE_END = "episode_end"
META_SESSION = "session"
META_RECOVERY = "recovery"
META_NORMALIZATION = "normalization"

#: Key of the ``episode`` record with the split a protocol recorded (``train``/``test``: ``bike_chain``'s grid
#: or random positions); protocols without one record none. It decides train/test in training; the 9:1 split
#: applies only to episodes without it. ``session.yaml`` holds it as ``protocol.parameters.split``.
EPISODE_SPLIT = "split"
SPLITS = ("train", "test")

#: Key of the ``episode`` record with the surface a contact protocol's tool touched: ``table`` (the plane
#: z = 0 of the base frame) or ``wok``. ``rig eval`` scores the contact line on the table plane only.
EPISODE_SURFACE = "surface"
#: The surface of episodes recorded before rig recorded one, by protocol.
PROTOCOL_SURFACES = {"spatula_table": "table", "wok": "wok"}

#: Keys of the ``episode`` record that say which nominal scan a contact session's steps were normalized
#: by: ``nominal_sha256`` (:func:`rig.recording.nominal_sha256` of that nominal_scan episode) and
#: ``nominal_episode`` (its path relative to the recordings folder, for the message when it is missing).
#: ``session.yaml`` holds the same as ``extra.nominal: {sha256, episode}``.
EPISODE_NOMINAL_SHA256 = "nominal_sha256"
EPISODE_NOMINAL_EPISODE = "nominal_episode"
SESSION_NOMINAL = "nominal"

#: Key of the ``episode`` record of a sim contact episode whose tool was gripped again before it (the sim
#: arm's ``regrasp_mm`` / ``regrasp_deg``): the sim's description of the grasp (draw, tool pose in the sensor
#: frame). Ground truth for analysis, never a training input: a real rig does not know it either.
EPISODE_SIM_GRASP = "sim_grasp"

# --- episode statuses (``episode_end.status``) -------------------------------------------------------------
STATUS_COMPLETE = "complete"
STATUS_ABORTED = "aborted"

# --- episode states a reader reports (``rig info``, :func:`rig.recording.episode_state`) --------------------
COMPLETE = "complete"  # closed cleanly, status complete
ABORTED = "aborted"  # closed cleanly, status aborted (safety stop, exception, ...): see reason
CLOSED = "closed"  # a complete MCAP without an episode_end record (not written by rig's recorder)
UNFINISHED = "unfinished"  # no footer: the recording process died; readable up to its last closed chunk
INTERRUPTED = "interrupted"  # an unfinished file set aside by `rig collect --resume`
RECOVERED = "recovered"  # written by recover() from an unfinished file
UNREADABLE = "unreadable"  # not an MCAP file, or nothing could be read


def episode_filename(index: int) -> str:
    """``episode_0003.mcap`` for index 3."""
    if index < 0:
        raise RecordingError(f"episode index must be >= 0, got {index}")
    return f"episode_{index:04d}.mcap"


def episode_files(session_dir: str | Path) -> dict[int, Path]:
    """The ``episode_NNNN.mcap`` files of a folder by index (not the interrupted or recovered ones)."""
    out = {}
    for p in Path(session_dir).iterdir():
        m = EPISODE_RE.match(p.name)
        if m and p.is_file():
            out[int(m.group(1))] = p
    return dict(sorted(out.items()))


def session_extra(info: dict[str, Any]) -> dict[str, Any]:
    """The ``extra`` map of a parsed ``session.yaml`` (``{}`` if none)."""
    extra = info.get("extra")
    return extra if isinstance(extra, dict) else {}


def session_parameters(info: dict[str, Any]) -> dict[str, Any]:
    """The protocol parameters in a parsed ``session.yaml`` (``protocol.parameters``; ``{}`` if none)."""
    proto = info.get("protocol")
    params = proto.get("parameters") if isinstance(proto, dict) else None
    return params if isinstance(params, dict) else {}


def session_protocol(info: dict[str, Any]) -> str | None:
    """The protocol name in a parsed ``session.yaml`` (``protocol.name``; a bare string in early files)."""
    proto = info.get("protocol")
    return proto.get("name") if isinstance(proto, dict) else proto


__all__ = [
    "ABORTED",
    "CLOSED",
    "COMPLETE",
    "EPISODE_NOMINAL_EPISODE",
    "EPISODE_NOMINAL_SHA256",
    "EPISODE_RE",
    "EPISODE_SIM_GRASP",
    "EPISODE_SPLIT",
    "EPISODE_SURFACE",
    "INTERRUPTED",
    "INTERRUPTED_RE",
    "META_EPISODE",
    "META_EPISODE_END",
    "META_LIVE",
    "META_NORMALIZATION",
    "META_RECOVERY",
    "META_SESSION",
    "PROFILE",
    "PROTOCOL_SURFACES",
    "RECORDING_FORMAT",
    "RECOVERED",
    "RECOVERED_SUFFIX",
    "SESSION_FILE",
    "SESSION_NOMINAL",
    "SPLITS",
    "STATUS_ABORTED",
    "STATUS_COMPLETE",
    "TOPIC_ESTIMATE_CONTACT_LINE",
    "TOPIC_ESTIMATE_MEASURED_WRENCH",
    "TOPIC_ESTIMATE_MESH",
    "TOPIC_ESTIMATE_PREDICTED_MESH",
    "TOPIC_ESTIMATE_PREDICTED_WRENCH",
    "TOPIC_ESTIMATE_STATUS",
    "TOPIC_NOMINAL",
    "TOPIC_STEPS",
    "TOPIC_TF",
    "TOPIC_TF_STATIC",
    "UNFINISHED",
    "UNREADABLE",
    "episode_filename",
    "episode_files",
    "session_extra",
    "session_parameters",
    "session_protocol",
]
