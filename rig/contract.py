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

# --- metadata records ------------------------------------------------------------------------------------
META_EPISODE = "episode"
META_EPISODE_END = "episode_end"
META_SESSION = "session"
META_RECOVERY = "recovery"
META_NORMALIZATION = "normalization"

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


def session_protocol(info: dict[str, Any]) -> str | None:
    """The protocol name in a parsed ``session.yaml`` (``protocol.name``; a bare string in early files)."""
    proto = info.get("protocol")
    return proto.get("name") if isinstance(proto, dict) else proto


__all__ = [
    "ABORTED",
    "CLOSED",
    "COMPLETE",
    "EPISODE_RE",
    "INTERRUPTED",
    "INTERRUPTED_RE",
    "META_EPISODE",
    "META_EPISODE_END",
    "META_NORMALIZATION",
    "META_RECOVERY",
    "META_SESSION",
    "PROFILE",
    "RECORDING_FORMAT",
    "RECOVERED",
    "RECOVERED_SUFFIX",
    "SESSION_FILE",
    "STATUS_ABORTED",
    "STATUS_COMPLETE",
    "TOPIC_NOMINAL",
    "TOPIC_STEPS",
    "TOPIC_TF",
    "TOPIC_TF_STATIC",
    "UNFINISHED",
    "UNREADABLE",
    "episode_filename",
    "episode_files",
    "session_protocol",
]
