"""Crash-safe MCAP recording: one file per episode, one folder per session, bytes copied from the bus.

On-disk layout (the data contract is ``recordings/README.md``; every on-disk name is a constant of
:mod:`rig.contract`, which this module and the readers import)::

    recordings/<YYYYmmdd-HHMMSS>_<protocol>_<object>/   one session (``new_session_dir``)
        session.yaml                                   rig config, protocol, seed, object, versions
        episode_0000.mcap                              one MCAP file per episode (trajectory)
        episode_0001.mcap
        episode_0002.interrupted.mcap                  an unfinished episode set aside by ``--resume``
        episode_0002.mcap                              ... and recorded again

**Writer.** Not foxglove-sdk: its ``Channel.log(msg, log_time=...)`` (0.30.3) takes only the log time and
writes its own per-channel counter as ``sequence`` and the log time as ``publish_time``, while the contract
needs ``sequence`` = the bus envelope's sequence number and ``publish_time`` = the device time on every
message. Not the ``mcap`` package's ``Writer`` either (which can set both): at 2 Hz full-resolution clouds
its fixed zstd level 3 and per-chunk copies cost a writer thread 0.36 s per 38 MB cloud and it fell behind by
tens of seconds on a 2-core machine (``bench/recorder.py``). :class:`McapChunkWriter` writes the same
format with one copy per chunk and zstd level 1 (same ratio on clouds), serializing records with the
``mcap`` package's record classes; ``mcap`` also does all the reading. Channels use ``ros2msg`` schemas
(``rig.cdr``) with ``cdr`` messages and the file uses the ``ros2`` profile, so Foxglove decodes and plots
everything.

**Completeness.** A file is named ``episode_NNNN.mcap`` from its first byte (opened with ``O_EXCL``: an
existing file is never overwritten). It is *complete* when it ends with the MCAP footer and holds an
``episode_end`` metadata record (status ``complete`` or ``aborted``, with the recorder's per-stream counts
and gaps); :meth:`EpisodeWriter.close` writes both and ``fsync``\\ s. A file without a footer is
*unfinished* (the process died); it stays readable up to its last closed chunk because the writer closes the
open chunk and flushes it to the OS every ``flush_interval_s`` (0.1 s): a SIGKILL loses at most that much
plus whatever was still queued (the OS keeps what was written; ``fsync`` only matters for a power cut).
``rig.recording`` reads, reports and recovers such files.

**Recorder.** :class:`Recorder` subscribes to ``rig/<rig>/**``; the Zenoh callbacks only put the
:class:`~rig.bus.RawMessage` on an unbounded queue (nothing is ever dropped); one writer thread does all
the file I/O, flushes on time, counts gaps by envelope sequence per stream, and answers the stop handshake
(:meth:`Recorder.end_episode` with the last sequence numbers the devices published).

**Resume** (``rig collect --resume DIR``) needs to tell finished files from unfinished ones, which is
reading: it is :func:`rig.recording.next_episode_index`. This module never imports :mod:`rig.recording`
(the reader imports the writer's chunk writer for recovery, so the dependency goes one way).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import platform
import queue
import re
import socket
import struct
import threading
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _pkg_version
from pathlib import Path
from typing import Any

import yaml
from mcap.data_stream import RecordBuilder
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Header,
    McapRecord,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from rig import __version__
from rig.bus import Keys, RawMessage, subscribe
from rig.cdr import REGISTRY, encode, schema_of
from rig.contract import (  # the on-disk names (re-exported: rig.recorder.TOPIC_STEPS etc. stay valid)
    EPISODE_RE,
    INTERRUPTED_RE,
    META_EPISODE,
    META_EPISODE_END,
    META_RECOVERY,
    META_SESSION,
    PROFILE,
    RECORDING_FORMAT,
    RECOVERED_SUFFIX,
    SESSION_FILE,
    STATUS_ABORTED,
    STATUS_COMPLETE,
    TOPIC_NOMINAL,
    TOPIC_STEPS,
    TOPIC_TF,
    TOPIC_TF_STATIC,
    episode_filename,
    episode_files,
)
from rig.errors import RecordingError
from rig.messages import STEP_FLAG_WRENCH_UNDERFILLED, StepRecord, TFMessage, TransformStamped, WrenchSample

DEFAULT_CHUNK_SIZE = 1 << 20
DEFAULT_FLUSH_INTERVAL_S = 0.1
DEFAULT_ZSTD_LEVEL = 1
_COMPRESSIONS = ("zstd", "lz4", "none")
_WRENCH_SCHEMA = schema_of(WrenchSample)
#: WrenchSample v1's last 16 bytes: uint32 rdt_sequence, ft_sequence, status, lost_before.
WRENCH_TAIL = struct.Struct("<IIII")


def topic_for_key(key: str) -> str:
    """The MCAP topic of a bus key: ``rig/<rig>/<device>/<stream>`` -> ``/<device>/<stream>``."""
    parts = key.split("/")
    if len(parts) >= 4 and parts[0] == "rig":
        return "/" + "/".join(parts[2:])
    return key if key.startswith("/") else "/" + key


def software_versions() -> dict[str, str]:
    """Versions written into every recording (session.yaml and each episode's metadata)."""
    out = {"rig": __version__, "python": platform.python_version()}
    for pkg in ("mcap", "eclipse-zenoh"):
        try:
            out[pkg] = _pkg_version(pkg)
        except PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def _utc_now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _stringify(data: Mapping[str, Any], what: str) -> dict[str, str]:
    """MCAP metadata values are strings: bool -> true/false, numbers -> str, containers -> JSON."""
    out: dict[str, str] = {}
    for k, v in data.items():
        if not isinstance(k, str):
            raise RecordingError(f"{what}: metadata keys must be strings, got {k!r}")
        if hasattr(v, "item") and not isinstance(v, str | bytes):
            try:
                v = v.item()  # numpy scalar -> Python scalar
            except (ValueError, TypeError):
                v = v.tolist()  # numpy array
        if isinstance(v, str):
            out[k] = v
        elif isinstance(v, bool):
            out[k] = "true" if v else "false"
        elif isinstance(v, int | float):
            out[k] = repr(v)
        elif v is None:
            out[k] = ""
        else:
            try:
                out[k] = json.dumps(v, sort_keys=True, default=str)
            except (TypeError, ValueError) as err:
                raise RecordingError(f"{what}: metadata value of {k!r} cannot be stored: {err}") from err
    return out


# --- statistics -----------------------------------------------------------------------------------------
def time_jumped(max_step_ns: int, first_ns: int, last_ns: int, count: int) -> bool:
    """Whether the largest step between consecutive samples exceeds 3 mean periods of ``count`` samples
    from ``first_ns`` to ``last_ns`` (fewer than 10 samples: never)."""
    if count < 10 or last_ns <= first_ns:
        return False
    return max_step_ns > 3 * (last_ns - first_ns) / (count - 1)


def count_time_jumped(max_count_step_ns: int, steps_ns: int, counts: int, received: int) -> bool:
    """Whether the largest device-time step per sample count exceeds 3 mean periods per count (the sums
    ``steps_ns`` over ``counts``; fewer than 10 samples: never)."""
    if received < 10 or counts <= 0 or steps_ns <= 0:
        return False
    return max_count_step_ns > 3 * steps_ns / counts


@dataclass
class StreamStats:
    """What one recorded bus stream delivered during an episode.

    ``missing`` counts envelope sequence numbers that never arrived (``gap_events`` gaps), ``out_of_order``
    messages whose sequence was not above the last one (duplicate, reordered, or a restarted publisher).
    For ``WrenchSample`` streams, ``lost_before_samples`` counts samples whose ``lost_before`` is non-zero
    (the driver saw the sensor's own counter jump; ``lost_before_total`` sums them) and ``status_faults``
    samples with a non-zero sensor status word.
    """

    topic: str
    key: str
    schema: str
    received: int = 0
    written: int = 0
    bytes: int = 0
    first_sequence: int = 0
    last_sequence: int = 0
    missing: int = 0
    gap_events: int = 0
    out_of_order: int = 0
    no_envelope: int = 0
    first_log_ns: int = 0
    last_log_ns: int = 0
    first_publish_ns: int = 0
    last_publish_ns: int = 0
    lost_before_samples: int = 0
    lost_before_total: int = 0
    status_faults: int = 0
    #: The distinct publishers seen (``RawMessage.source``): more than one is a second process publishing
    #: on this stream (flag ``multiple_publishers``), e.g. another rig's devices on the same keys.
    publishers: list[str] = field(default_factory=list)
    #: The largest and smallest step of the device time (``publish`` time, ns) between two consecutive
    #: sequence numbers: at a steady rate both stay near one period; a step of several periods with no
    #: sequence missing is a jump of the device clock's mapping (flag ``device_time_jumps``).
    max_step_ns: int = 0
    min_step_ns: int = 0
    #: The smallest and largest *stamp lag*, arrival (``log``) minus device time (``publish``), ns: how long
    #: after the stamped instant a message reached the recorder. Negative: stamped after it arrived (a device
    #: clock mapping ahead of the host's clock).
    min_lag_ns: int = 0
    max_lag_ns: int = 0
    #: Sums for the least-squares slope of the stamp lag against arrival time (``clock_drift_ppm``).
    lag_fit: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0, 0.0])
    #: Wrench streams: the device-time step between two consecutive sequence numbers *per count of the
    #: sensor's sample counter* (``ft_sequence``) between them, smallest and largest (ns). Samples lost at the
    #: sensor or on its UDP link make the counter skip and the device time step over them: per count the
    #: step stays one period. A step this does not explain is a jump of the device clock (``clock_jumps``).
    min_count_step_ns: int = 0
    max_count_step_ns: int = 0
    #: The sums of those steps (ns) and of the counter's advances over them: the mean period per count.
    count_fit: list[int] = field(default_factory=lambda: [0, 0])
    #: The sample counter of the last message received (-1: none, or not a wrench stream).
    last_counter: int = -1

    def observe(self, seq: int, log_ns: int, pub_ns: int, counter: int | None = None) -> None:
        """Account for one message: envelope ``seq``, arrival ``log_ns``, device time ``pub_ns`` and, for
        wrench streams, the sensor's sample counter ``counter`` (``ft_sequence``, uint32)."""
        prev_counter = self.last_counter
        if counter is not None:
            self.last_counter = int(counter) & 0xFFFFFFFF
        if self.received == 0:
            self.first_log_ns, self.first_publish_ns = log_ns, pub_ns
            self.first_sequence = seq
            self.min_lag_ns = self.max_lag_ns = log_ns - pub_ns
        lag = log_ns - pub_ns
        self.min_lag_ns = min(self.min_lag_ns, lag)
        self.max_lag_ns = max(self.max_lag_ns, lag)
        x, y = (log_ns - self.first_log_ns) * 1e-9, (lag - (self.first_log_ns - self.first_publish_ns)) * 1e-9
        f = self.lag_fit
        f[0] += 1.0
        f[1] += x
        f[2] += y
        f[3] += x * x
        f[4] += x * y
        self.received += 1
        prev_pub = self.last_publish_ns
        self.last_log_ns, self.last_publish_ns = log_ns, pub_ns
        if seq == 0:
            self.no_envelope += 1
            return
        last = self.last_sequence
        if last != 0 and seq == last + 1:
            step = pub_ns - prev_pub
            if self.max_step_ns == 0 and self.min_step_ns == 0:
                self.max_step_ns = self.min_step_ns = step
            else:
                self.max_step_ns = max(self.max_step_ns, step)
                self.min_step_ns = min(self.min_step_ns, step)
            advance = (self.last_counter - prev_counter) & 0xFFFFFFFF if counter is not None else 0
            if prev_counter >= 0 and 0 < advance <= 0x7FFFFFFF:  # not a repeat, restart or reordering
                per_count = round(step / advance)
                if self.count_fit[1] == 0:
                    self.max_count_step_ns = self.min_count_step_ns = per_count
                else:
                    self.max_count_step_ns = max(self.max_count_step_ns, per_count)
                    self.min_count_step_ns = min(self.min_count_step_ns, per_count)
                self.count_fit[0] += step
                self.count_fit[1] += advance
        if last == 0 or seq == last + 1:
            self.last_sequence = seq
        elif seq > last:
            self.missing += seq - last - 1
            self.gap_events += 1
            self.last_sequence = seq
        else:
            self.out_of_order += 1

    @property
    def duration_s(self) -> float:
        return (self.last_log_ns - self.first_log_ns) / 1e9

    @property
    def rate_hz(self) -> float:
        """Arrival rate between the first and the last message (nan with fewer than two)."""
        span = self.duration_s
        return (self.received - 1) / span if self.received > 1 and span > 0 else math.nan

    @property
    def device_time_jumps(self) -> bool:
        """A step of the device time of more than 3 mean periods between consecutive samples (lost sensor
        samples included: see :attr:`clock_jumps`)."""
        return time_jumped(self.max_step_ns, self.first_publish_ns, self.last_publish_ns, self.received)

    @property
    def clock_jumps(self) -> bool:
        """A step of the device time that the sensor's sample counter does not explain: more than 3 mean
        periods per count (:func:`count_time_jumped`). Without counters (not a wrench stream, or recorded
        before they were kept): :attr:`device_time_jumps`."""
        if self.count_fit[1] == 0:
            return self.device_time_jumps
        return count_time_jumped(self.max_count_step_ns, *self.count_fit, self.received)

    @property
    def clock_drift_ppm(self) -> float | None:
        """How fast the stamps drift from the recorder's clock, parts per million (the least-squares slope
        of the stamp lag over arrival time; positive: the stamps fall behind). A device clock mapping that
        tracks its device stays near 0 whatever the device's own drift; None over less than 1 s."""
        n, sx, sy, sxx, sxy = self.lag_fit
        if n < 10 or self.duration_s < 1.0:
            return None
        den = n * sxx - sx * sx
        return None if den <= 0 else (n * sxy - sx * sy) / den * 1e6

    @property
    def dropped(self) -> int:
        """Received but not written (only after a write error)."""
        return self.received - self.written

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> StreamStats:
        names = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass
class EpisodeStats:
    """The outcome of one episode, returned by :meth:`EpisodeWriter.close` / :meth:`Recorder.end_episode`.

    ``streams`` are the bus streams by topic, ``derived`` the counts of messages the recorder was handed
    (``/steps``, ``/tf``, ...). ``flags``: ``wrench_gaps`` (a WrenchSample stream has envelope gaps),
    ``wrench_sensor_gaps`` (samples with ``lost_before`` > 0), ``wrench_status_faults``, ``tail_lost`` (the
    stop handshake timed out; see ``tail_missing``), ``out_of_order``, ``unknown_schema``, ``schema_changed``
    (a stream changed schema mid-episode; the new one went to ``<topic>@<schema>``), ``rejected_messages``
    (derived messages or metadata the writer refused; see ``problems``), ``multiple_publishers`` (a bus stream
    came from more than one publisher: see its ``publishers``), ``wrench_underfilled`` (steps whose wrench
    window held too few samples; ``step_flags`` counts the steps per ``StepRecord`` flag),
    ``refused_messages`` (bus messages the bus layer refused, e.g. a bad envelope; ``refused`` counts them per
    topic, ``problems`` says why), ``write_error``. ``max_lag_s`` is the longest a bus message waited between
    its arrival and its write (with ``max_backlog``, the queue's peak length): a SIGKILL loses at most about
    that plus the flush interval.
    """

    path: Path
    index: int | None
    status: str = STATUS_COMPLETE
    reason: str = ""
    flags: list[str] = field(default_factory=list)
    streams: dict[str, StreamStats] = field(default_factory=dict)
    derived: dict[str, int] = field(default_factory=dict)
    tail_missing: dict[str, int] = field(default_factory=dict)
    started_ns: int = 0
    ended_ns: int = 0
    messages: int = 0
    max_backlog: int = 0
    max_lag_s: float = 0.0
    error: str = ""
    problems: list[str] = field(default_factory=list)
    step_flags: dict[str, int] = field(default_factory=dict)
    refused: dict[str, int] = field(default_factory=dict)
    #: The stop handshake: per topic the last sequence number its publisher sent (what the writer waited for).
    expected_last: dict[str, int] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return self.derived.get(TOPIC_STEPS, 0)

    @property
    def wrench_gaps(self) -> bool:
        return "wrench_gaps" in self.flags

    @property
    def gaps(self) -> dict[str, int]:
        """Missing envelope sequence numbers per topic (only topics with gaps)."""
        return {t: s.missing for t, s in self.streams.items() if s.missing}

    @property
    def duration_s(self) -> float:
        return (self.ended_ns - self.started_ns) / 1e9

    @property
    def ok(self) -> bool:
        """Complete, nothing missing anywhere, no write error."""
        return self.status == STATUS_COMPLETE and not self.flags and not self.error


# --- the MCAP file writer --------------------------------------------------------------------------------
MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_CHUNK, _OP_MESSAGE, _OP_MESSAGE_INDEX = 0x06, 0x05, 0x07
_OP_SCHEMA, _OP_CHANNEL, _OP_STATISTICS, _OP_CHUNK_INDEX, _OP_METADATA_INDEX = 0x03, 0x04, 0x0B, 0x08, 0x0D
_MSG_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_MSG_FIXED = 2 + 4 + 8 + 8
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, length, start, end, uncompressed size, uncompressed crc
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, length, channel id, byte length of the (time, offset) pairs


def _record_bytes(record: McapRecord) -> bytes:
    rb = RecordBuilder()
    record.write(rb)
    return rb.end()


class McapChunkWriter:
    """A chunked, indexed MCAP writer (format of mcap.dev/spec) for recording at sensor rates.

    Why not ``mcap.writer.Writer``: it compresses with zstd level 3 (not configurable) and copies each chunk
    about five times through ``BytesIO``; a 38 MB full-resolution cloud costs 0.36 s of CPU there
    (zstd-3 0.27 s of it) against 0.14 s here (one join, CRC32, zstd level 1 at the same ratio, 1.28 vs
    1.29 on a scanner cloud), which is what lets one writer thread keep up with 7 kHz wrench + 1 kHz state +
    2 Hz full-resolution clouds on a 2-core machine. Record layouts are serialized with the ``mcap``
    package's record classes except the hot ones (message, chunk, message index), packed here; the tests
    read every file back with ``mcap``'s readers (indexed and streaming, CRCs checked) and ``mcap_ros2``.

    Layout: header; schema, channel and metadata records at top level as they are registered (so a file
    cut anywhere is readable front to back up to its last complete chunk); chunks of message records, each
    followed by its message indexes; on :meth:`finish` a data end record and a summary section (schemas,
    channels, statistics, chunk indexes, metadata indexes, summary offsets) and the footer with its CRC.
    Single-threaded: use from one thread.
    """

    def __init__(
        self,
        f: Any,
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str = "zstd",
        compression_level: int = DEFAULT_ZSTD_LEVEL,
        chunk_crcs: bool = True,
    ) -> None:
        if compression not in _COMPRESSIONS:
            raise RecordingError(
                f"compression must be one of {', '.join(_COMPRESSIONS)}, got {compression!r}"
            )
        self._f = f
        self._pos = 0
        self._chunk_size = chunk_size
        self._compression = "" if compression == "none" else compression
        self._compress = _compressor(compression, compression_level)
        self._crcs = chunk_crcs
        self._parts: list[bytes] = []
        self._size = 0
        self._start = 0
        self._end = 0
        self._index: dict[int, list[int]] = {}
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = {}
        self._messages = 0
        self._first = 0
        self._last = 0
        self._finished = False

    def _write(self, data: bytes | memoryview) -> None:
        self._f.write(data)
        self._pos += len(data)

    def start(self, profile: str, library: str) -> None:
        self._write(MCAP_MAGIC)
        self._write(_record_bytes(Header(profile=profile, library=library)))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._write(_record_bytes(schema))
        return schema.id

    def register_channel(
        self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]
    ) -> int:
        channel = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata),
        )
        self._channels.append(channel)
        self._write(_record_bytes(channel))
        return channel.id

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int
    ) -> None:
        if self._parts:
            if log_time < self._start:
                self._start = log_time
            if log_time > self._end:
                self._end = log_time
        else:
            self._start = self._end = log_time
        idx = self._index.get(channel_id)
        if idx is None:
            idx = self._index[channel_id] = []
        idx.append(log_time)
        idx.append(self._size)
        self._parts.append(
            _MSG_HEAD.pack(_OP_MESSAGE, _MSG_FIXED + len(data), channel_id, sequence, log_time, publish_time)
        )
        self._parts.append(data)
        self._size += _MSG_HEAD.size + len(data)
        self._counts[channel_id] = self._counts.get(channel_id, 0) + 1
        if self._messages == 0 or log_time < self._first:
            self._first = log_time
        if log_time > self._last:
            self._last = log_time
        self._messages += 1
        if self._size >= self._chunk_size:
            self._close_chunk()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        offset = self._pos
        raw = _record_bytes(Metadata(name=name, metadata=dict(data)))
        self._write(raw)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(raw), name=name))

    def _close_chunk(self) -> None:
        if not self._parts:
            return
        raw = b"".join(self._parts)
        self._parts.clear()
        crc = zlib.crc32(raw) if self._crcs else 0
        packed = self._compress(raw) if self._compress is not None else raw
        comp = self._compression.encode()
        body = 8 + 8 + 8 + 4 + 4 + len(comp) + 8 + len(packed)
        chunk_start = self._pos
        self._write(
            _CHUNK_HEAD.pack(_OP_CHUNK, body, self._start, self._end, len(raw), crc)
            + _U32.pack(len(comp))
            + comp
            + _U64.pack(len(packed))
        )
        self._write(packed)
        chunk_length = self._pos - chunk_start
        index_start = self._pos
        offsets = {}
        for cid, flat in self._index.items():
            offsets[cid] = self._pos
            pairs = struct.pack(f"<{len(flat)}Q", *flat)
            self._write(_INDEX_HEAD.pack(_OP_MESSAGE_INDEX, 2 + 4 + len(pairs), cid, len(pairs)) + pairs)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=self._start,
                message_end_time=self._end,
                chunk_start_offset=chunk_start,
                chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=self._pos - index_start,
                compression=self._compression,
                compressed_size=len(packed),
                uncompressed_size=len(raw),
            )
        )
        self._index = {}
        self._size = 0

    def flush(self) -> None:
        """Close the open chunk and hand everything to the OS."""
        self._close_chunk()
        self._f.flush()

    def finish(self) -> None:
        """Close the open chunk; write data end, the summary section, the footer and the closing magic."""
        if self._finished:
            return
        self._close_chunk()
        self._write(_record_bytes(DataEnd(data_section_crc=0)))
        summary_start = self._pos
        summary = bytearray()
        groups: list[SummaryOffset] = []
        stats = Statistics(
            message_count=self._messages,
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=0,
            metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._first,
            message_end_time=self._last,
            channel_message_counts=dict(self._counts),
        )
        for opcode, records in (
            (_OP_SCHEMA, self._schemas),
            (_OP_CHANNEL, self._channels),
            (_OP_STATISTICS, [stats]),
            (_OP_CHUNK_INDEX, self._chunk_indexes),
            (_OP_METADATA_INDEX, self._metadata_indexes),
        ):
            if not records:
                continue
            start = summary_start + len(summary)
            for rec in records:
                summary += _record_bytes(rec)
            groups.append(
                SummaryOffset(
                    group_opcode=opcode, group_start=start, group_length=len(summary) - start + summary_start
                )
            )
        summary_offset_start = summary_start + len(summary)
        for g in groups:
            summary += _record_bytes(g)
        footer_head = struct.pack("<BQQQ", 0x02, 8 + 8 + 4, summary_start, summary_offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary))
        self._write(bytes(summary))
        self._write(footer_head + _U32.pack(crc))
        self._write(MCAP_MAGIC)
        self._f.flush()
        self._finished = True


def _compressor(kind: str, level: int) -> Callable[[bytes], bytes] | None:
    if kind == "none":
        return None
    if kind == "zstd":
        import zstandard

        return zstandard.ZstdCompressor(level=level).compress
    import lz4.frame

    return lambda raw: lz4.frame.compress(raw, compression_level=max(0, level))


# --- one episode file -----------------------------------------------------------------------------------
@dataclass
class _Channel:
    id: int
    schema: str
    kind: str


class EpisodeWriter:
    """One episode's MCAP file. Use from one thread; :class:`Recorder` drives it from its writer thread.

    ``metadata`` is written at once as the ``episode`` metadata record (values stringified: see
    :func:`_stringify`), with the format and software versions added. Raw bus messages go in with
    :meth:`write_raw` (bytes copied, channel and schema taken from the message's ``name@version``), derived
    ones with :meth:`write` / :meth:`write_encoded`. Every write closes the open chunk once
    ``flush_interval_s`` has passed since the last flush (on ``clock``, monotonic seconds); call
    :meth:`tick` when idle so a quiet stream is flushed too. :meth:`close` (idempotent) writes
    ``episode_end``, the summary and the footer.

    Raises :class:`~rig.errors.RecordingError` when ``path`` exists (never overwritten), its folder is
    missing, or an argument is wrong.
    """

    def __init__(
        self,
        path: str | Path,
        metadata: Mapping[str, Any] | None = None,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str = "zstd",
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        *,
        compression_level: int = DEFAULT_ZSTD_LEVEL,
        index: int | None = None,
        fsync_on_close: bool = True,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.path = Path(path)
        self._clock = clock
        if compression not in _COMPRESSIONS:
            raise RecordingError(
                f"compression must be one of {', '.join(_COMPRESSIONS)}, got {compression!r}"
            )
        if chunk_size < 1024:
            raise RecordingError(f"chunk_size must be at least 1024 bytes, got {chunk_size}")
        if not flush_interval_s > 0:
            raise RecordingError(f"flush_interval_s must be > 0, got {flush_interval_s}")
        if self.path.suffix != ".mcap":
            raise RecordingError(f"{self.path}: an episode file must end in .mcap")
        if not self.path.parent.is_dir():
            raise RecordingError(f"{self.path}: folder {self.path.parent} does not exist")
        if index is None:
            m = EPISODE_RE.match(self.path.name)
            index = int(m.group(1)) if m else None
        self.index = index
        self.flush_interval_s = float(flush_interval_s)
        self.fsync_on_close = fsync_on_close
        meta = _stringify(metadata or {}, str(self.path))
        try:
            # O_EXCL: refuse to overwrite, even in a race; the writer owns the file until close()
            self._file = open(self.path, "xb", buffering=1 << 20)  # noqa: SIM115
        except FileExistsError:
            raise RecordingError(
                f"{self.path} already exists; an episode file is never overwritten (continue a session "
                f"with `rig collect --resume {self.path.parent}`, or record into a new folder)"
            ) from None
        except OSError as err:
            raise RecordingError(f"{self.path}: cannot create the episode file: {err}") from err
        self._writer = McapChunkWriter(
            self._file, chunk_size=chunk_size, compression=compression, compression_level=compression_level
        )
        self._writer.start(profile=PROFILE, library=f"rig {__version__}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, _Channel] = {}
        self._sequences: dict[str, int] = {}
        self._types: dict[str, type | None] = {}
        self.stats = EpisodeStats(self.path, index, started_ns=time.time_ns())
        self._unflushed = 0
        self._max_lag_ns = 0
        self._last_flush = clock()
        self._closed = False
        self._failed: BaseException | None = None
        head = {
            "format": str(RECORDING_FORMAT),
            "index": "" if index is None else str(index),
            "started_at": _utc_now(),
            "software": json.dumps(software_versions(), sort_keys=True),
        }
        head.update(meta)
        self.write_metadata(META_EPISODE, head)
        self.flush()

    # -- channels --
    def _schema_id(self, msg_type: type) -> int:
        schema = schema_of(msg_type)
        sid = self._schemas.get(schema.name)
        if sid is None:
            sid = self._writer.register_schema(schema.name, schema.encoding, schema.data)
            self._schemas[schema.name] = sid
        return sid

    def _channel(self, topic: str, msg_type: type | None, schema_str: str, kind: str, key: str = "") -> int:
        ch = self._channels.get(topic)
        if ch is not None:
            if ch.schema != schema_str:
                raise RecordingError(
                    f"{self.path}: topic {topic} carries {ch.schema}, cannot also carry {schema_str!r}"
                )
            return ch.id
        meta = {"source": kind}
        if key:
            meta["zenoh_key"] = key
        if msg_type is None:
            # a schema this software does not know: keep the bytes, say what they claimed to be
            meta["zenoh_schema"] = schema_str
            cid = self._writer.register_channel(topic, "cdr", 0, meta)
        else:
            version = schema_of(msg_type).version
            if version is not None:
                meta["schema_version"] = str(version)
            cid = self._writer.register_channel(topic, "cdr", self._schema_id(msg_type), meta)
        self._channels[topic] = _Channel(cid, schema_str, kind)
        return cid

    def _type_of(self, schema_str: str) -> type | None:
        try:
            return self._types[schema_str]
        except KeyError:
            name = schema_str.partition("@")[0]
            t = REGISTRY.get(name)
            if t is not None and schema_of(t).zenoh_schema != schema_str:
                t = None  # same name, another version: we do not have its schema text
            self._types[schema_str] = t
            return t

    # -- writing --
    def write_raw(self, raw: RawMessage, topic: str | None = None) -> None:
        """Copy one bus message into the file: its bytes, ``sequence`` (mod 2^32), device and receive time."""
        self._check_open()
        topic = topic or topic_for_key(raw.key)
        ch = self._channels.get(topic)
        if ch is not None and ch.schema != raw.schema:
            # the publisher changed schema mid-episode (e.g. a device restarted with other software):
            # keep its messages on a channel of their own instead of refusing them
            self._flag("schema_changed")
            topic = f"{topic}@{raw.schema}"
        st = self.stats.streams.get(topic)
        msg_type = self._type_of(raw.schema)
        if st is None:
            st = self.stats.streams[topic] = StreamStats(topic, raw.key, raw.schema)
            if msg_type is None:
                self._flag("unknown_schema")
        cid = self._channel(topic, msg_type, raw.schema, "bus", raw.key)
        source = raw.source
        if source and source not in st.publishers:
            st.publishers.append(source)
            if len(st.publishers) > 1:
                self._flag("multiple_publishers")
                if len(self.stats.problems) < 20:
                    self.stats.problems.append(
                        f"{topic}: a second publisher ({source}) besides {st.publishers[0]}: another process "
                        "publishes this stream (another rig's devices on the same keys?)"
                    )
        payload = raw.payload
        if msg_type is WrenchSample and len(payload) >= 24:
            _rdt, counter, status, lost = WRENCH_TAIL.unpack_from(payload, len(payload) - 16)
            st.observe(raw.sequence, raw.recv_time_ns, raw.device_time_ns, counter)
            if lost:
                st.lost_before_samples += 1
                st.lost_before_total += lost
            if status:
                st.status_faults += 1
        else:
            st.observe(raw.sequence, raw.recv_time_ns, raw.device_time_ns)
        self._add(cid, raw.recv_time_ns, payload, raw.device_time_ns, raw.sequence)
        st.written += 1
        st.bytes += len(payload)
        lag = time.time_ns() - raw.recv_time_ns
        if lag > self._max_lag_ns:
            self._max_lag_ns = lag

    def write(
        self,
        topic: str,
        msg: Any,
        *,
        log_time_ns: int | None = None,
        publish_time_ns: int | None = None,
        sequence: int | None = None,
    ) -> None:
        """Encode and write a derived message (a step record, frames, ...).

        ``log_time_ns`` defaults to now, ``publish_time_ns`` to the message's ``header.stamp`` (else the log
        time), ``sequence`` to a per-topic counter 1, 2, ... A ``StepRecord``'s flags are counted
        (``stats.step_flags``).
        """
        self.write_encoded(
            topic,
            type(msg),
            encode(msg),
            log_time_ns=log_time_ns,
            publish_time_ns=publish_time_ns if publish_time_ns is not None else _stamp_of(msg),
            sequence=sequence,
        )
        if isinstance(msg, StepRecord):
            self.note_step_flags(msg.flags)

    def note_step_flags(self, flags: str) -> None:
        """Count a written step's comma-separated ``StepRecord.flags`` (``stats.step_flags``)."""
        for f in flags.split(","):
            if f := f.strip():
                self.stats.step_flags[f] = self.stats.step_flags.get(f, 0) + 1

    def note_refused(self, key: str, reason: str) -> None:
        """Count a bus message the bus layer refused (e.g. a bad envelope) on ``key``'s topic."""
        topic = topic_for_key(key)
        self.stats.refused[topic] = self.stats.refused.get(topic, 0) + 1
        if len(self.stats.problems) < 20:
            self.stats.problems.append(f"refused on {topic}: {reason}")
        self._flag("refused_messages")

    def write_encoded(
        self,
        topic: str,
        msg_type: type,
        payload: bytes,
        *,
        log_time_ns: int | None = None,
        publish_time_ns: int | None = None,
        sequence: int | None = None,
    ) -> None:
        """Write already-encoded CDR bytes of ``msg_type`` on a derived topic."""
        self._check_open()
        schema = schema_of(msg_type)
        cid = self._channel(topic, msg_type, schema.zenoh_schema, "derived")
        log = time.time_ns() if log_time_ns is None else int(log_time_ns)
        if sequence is None:
            sequence = self._sequences.get(topic, 0) + 1
        self._sequences[topic] = sequence
        self._add(cid, log, payload, log if not publish_time_ns else int(publish_time_ns), sequence)
        self.stats.derived[topic] = self.stats.derived.get(topic, 0) + 1

    def _add(self, cid: int, log: int, payload: bytes, pub: int, seq: int) -> None:
        try:
            self._writer.add_message(cid, log, payload, pub, seq & 0xFFFFFFFF)
        except Exception as err:
            self._fail(err)
        self.stats.messages += 1
        self._unflushed += 1
        if self._clock() - self._last_flush >= self.flush_interval_s:
            self.flush()

    def write_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """A named metadata record (values stringified). Written outside chunks, at once."""
        self._check_open()
        if not name:
            raise RecordingError("a metadata record needs a name")
        try:
            self._writer.add_metadata(name, _stringify(data, f"{self.path} metadata {name!r}"))
        except RecordingError:
            raise
        except Exception as err:
            self._fail(err)
        self._unflushed += 1  # so the next tick hands it to the OS

    def tick(self) -> None:
        """Flush if the flush interval has passed and something is unflushed (call when idle)."""
        if not self._closed and self._unflushed and self._clock() - self._last_flush >= self.flush_interval_s:
            self.flush()

    def flush(self) -> None:
        """Close the open chunk and hand everything written to the OS (survives a SIGKILL)."""
        self._check_open()
        try:
            self._writer.flush()
        except Exception as err:
            self._fail(err)
        self._unflushed = 0
        self._last_flush = self._clock()

    # -- lifecycle --
    def _flag(self, flag: str) -> None:
        if flag not in self.stats.flags:
            self.stats.flags.append(flag)

    def _fail(self, err: BaseException) -> None:
        self._failed = err
        self.stats.error = f"{type(err).__name__}: {err}"
        self._flag("write_error")
        raise RecordingError(f"{self.path}: writing failed: {err}") from err

    def _check_open(self) -> None:
        if self._closed:
            raise RecordingError(f"{self.path} is closed")
        if self._failed is not None:
            raise RecordingError(f"{self.path}: an earlier write failed ({self.stats.error})")

    @property
    def closed(self) -> bool:
        return self._closed

    def _final_flags(self) -> None:
        for st in self.stats.streams.values():
            is_wrench = st.schema.partition("@")[0] == _WRENCH_SCHEMA.name
            if is_wrench and st.missing:
                self._flag("wrench_gaps")
            if is_wrench and st.lost_before_samples:
                self._flag("wrench_sensor_gaps")
            if is_wrench and st.status_faults:
                self._flag("wrench_status_faults")
            if st.out_of_order:
                self._flag("out_of_order")
        if self.stats.tail_missing:
            self._flag("tail_lost")
        if self.stats.step_flags.get(STEP_FLAG_WRENCH_UNDERFILLED):
            self._flag("wrench_underfilled")

    def close(self, status: str = STATUS_COMPLETE, reason: str = "") -> EpisodeStats:
        """Write ``episode_end``, the summary and the footer; fsync; close. A second call returns the stats.

        ``status`` is ``complete`` or ``aborted`` (give the ``reason``, e.g. the safety violation). After a
        write error the file is left as it is (unfinished, recoverable) and :class:`RecordingError` raised.
        """
        if self._closed:
            return self.stats
        if status not in (STATUS_COMPLETE, STATUS_ABORTED):
            raise RecordingError(
                f"episode status must be {STATUS_COMPLETE!r} or {STATUS_ABORTED!r}, got {status!r}"
            )
        if self._failed is not None:
            self._closed = True
            self._file.close()
            raise RecordingError(
                f"{self.path}: not closed cleanly because a write failed ({self.stats.error}); "
                f"`rig info {self.path}` recovers what reached the disk"
            )
        self.stats.status, self.stats.reason = status, reason
        self.stats.ended_ns = time.time_ns()
        self.stats.max_lag_s = self._max_lag_ns / 1e9
        self._final_flags()
        s = self.stats
        end = {
            "status": status,
            "reason": reason,
            "flags": ",".join(s.flags),
            "ended_at": _utc_now(),
            "duration_s": f"{s.duration_s:.3f}",
            "messages": str(s.messages),
            "steps": str(s.steps),
            "streams": json.dumps({t: st.to_dict() for t, st in s.streams.items()}, sort_keys=True),
            "derived": json.dumps(s.derived, sort_keys=True),
            "tail_missing": json.dumps(s.tail_missing, sort_keys=True),
            "expected_last": json.dumps(s.expected_last, sort_keys=True),
            "max_backlog": str(s.max_backlog),
            "max_lag_s": f"{s.max_lag_s:.3f}",
            "problems": json.dumps(s.problems),
            "step_flags": json.dumps(s.step_flags, sort_keys=True),
            "refused": json.dumps(s.refused, sort_keys=True),
        }
        try:
            self._writer.add_metadata(META_EPISODE_END, end)
            self._writer.finish()
            self._file.flush()
            if self.fsync_on_close:
                os.fsync(self._file.fileno())
        except Exception as err:
            self._closed = True
            self._file.close()
            raise RecordingError(f"{self.path}: closing failed: {err}") from err
        self._file.close()
        self._closed = True
        return self.stats

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, exc_type: type | None, exc: BaseException | None, tb: object) -> None:
        if self._closed:
            return
        if exc is None:
            self.close()
        elif self._failed is None:
            self.close(STATUS_ABORTED, f"{type(exc).__name__}: {exc}")


def _stamp_of(msg: Any) -> int | None:
    header = getattr(msg, "header", None)
    if header is not None:
        ns = header.stamp.to_ns()
        return ns or None
    return None


# --- the recorder ---------------------------------------------------------------------------------------
@dataclass
class _Open:
    writer: EpisodeWriter


@dataclass
class _Close:
    status: str
    reason: str
    expected: dict[str, int]
    deadline: float
    done: threading.Event = field(default_factory=threading.Event)
    result: EpisodeStats | None = None
    error: BaseException | None = None


@dataclass
class _Derived:
    topic: str
    msg_type: type
    payload: bytes
    log_ns: int
    pub_ns: int | None
    seq: int | None
    step_flags: str = ""


@dataclass
class _Refused:
    key: str
    reason: str


@dataclass
class _Meta:
    name: str
    data: dict[str, str]


_STOP = object()


@dataclass(frozen=True)
class LiveStats:
    """A snapshot for a progress display: per topic (received, missing), queue backlog, episode index,
    messages discarded outside episodes, when it was taken (``time.monotonic()``), and the topics of the
    open episode that more than one publisher feeds (``multiple_publishers``)."""

    episode: int | None
    streams: dict[str, tuple[int, int]]
    backlog: int
    idle_discarded: int
    time_s: float = 0.0
    multiple_publishers: tuple[str, ...] = ()


class Recorder:
    """Records a rig's bus streams into one MCAP file per episode under ``episode_dir``.

    Subscribes to ``rig/<rig>/**`` (or ``key_expr``) at once; messages that arrive outside an episode are
    counted (``idle_discarded``) and not written. Callbacks only enqueue; one writer thread does the I/O.
    ``start_episode`` opens ``episode_NNNN.mcap`` (raising at once if it exists), ``add_step`` /
    ``add_frames`` / ``add_message`` add derived channels, ``end_episode`` runs the stop handshake and
    closes the file. ``close()`` (idempotent; also the context manager's exit) aborts an open episode,
    stops the thread and the subscription.

    ``static_frames`` are written on ``/tf_static`` at the start of every episode (see
    :func:`static_frames_from_config`). When ``episode_dir`` holds a ``session.yaml``, each episode also
    gets a ``session`` metadata record with its text, so a file is self-describing.
    """

    def __init__(
        self,
        session: Any,
        keys: Keys,
        episode_dir: str | Path,
        *,
        key_expr: str | None = None,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str = "zstd",
        compression_level: int = DEFAULT_ZSTD_LEVEL,
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        static_frames: Sequence[TransformStamped] = (),
        fsync_on_close: bool = True,
    ) -> None:
        self.keys = keys
        self.episode_dir = Path(episode_dir)
        if not self.episode_dir.is_dir():
            raise RecordingError(f"episode folder {self.episode_dir} does not exist")
        if compression not in _COMPRESSIONS:
            raise RecordingError(
                f"compression must be one of {', '.join(_COMPRESSIONS)}, got {compression!r}"
            )
        self._writer_args = {
            "chunk_size": chunk_size,
            "compression": compression,
            "compression_level": compression_level,
            "flush_interval_s": flush_interval_s,
            "fsync_on_close": fsync_on_close,
        }
        self.flush_interval_s = flush_interval_s
        self.static_frames = list(static_frames)
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._writer: EpisodeWriter | None = None  # owned by the writer thread
        self._pending_close: _Close | None = None
        self._open_index: int | None = None  # the caller's view
        self._last_seen: dict[str, int] = {}
        self._idle_discarded = 0
        self._idle_refused = 0
        self._live = LiveStats(None, {}, 0, 0, time.monotonic())
        self._seen_cond = threading.Condition()
        self._watchers = 0
        self._thread_error: BaseException | None = None
        self._closed = False
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._thread.start()
        self._derived_types: dict[str, type] = {}
        try:
            self._sub = subscribe(
                session,
                key_expr or keys.everything,
                lambda raw: None if keys.is_derived(raw.key) else self._queue.put(raw),
                on_refused=lambda key, reason, _ns: self._queue.put(_Refused(key, reason)),
            )
        except Exception:
            self._queue.put(_STOP)
            self._thread.join(5)
            raise

    # -- caller side --
    def start_episode(self, index: int, metadata: Mapping[str, Any] | None = None) -> Path:
        """Open ``episode_dir/episode_NNNN.mcap``; messages received from now on belong to it."""
        with self._lock:
            self._check_usable()
            if self._open_index is not None:
                raise RecordingError(
                    f"episode {self._open_index} is still open; end_episode() it before starting {index}"
                )
            path = self.episode_dir / episode_filename(index)
            writer = EpisodeWriter(path, metadata or {}, index=index, **self._writer_args)
            session_file = self.episode_dir / SESSION_FILE
            if session_file.is_file():
                writer.write_metadata(
                    META_SESSION,
                    {"folder": self.episode_dir.name, "session_yaml": session_file.read_text()},
                )
            if self.static_frames:
                writer.write(TOPIC_TF_STATIC, TFMessage(list(self.static_frames)))
            self._open_index = index
            self._derived_types = {TOPIC_TF_STATIC: TFMessage} if self.static_frames else {}
            self._queue.put(_Open(writer))
            return path

    def add_step(self, step: StepRecord, *, log_time_ns: int | None = None) -> None:
        """Record a per-step record on ``/steps`` (sequence = step index, publish time = header stamp)."""
        if not isinstance(step, StepRecord):
            raise RecordingError(f"add_step takes a StepRecord, got {type(step).__name__}")
        self.add_message(TOPIC_STEPS, step, log_time_ns=log_time_ns, sequence=int(step.step))

    def add_frames(
        self,
        transforms: Sequence[TransformStamped],
        *,
        static: bool = False,
        log_time_ns: int | None = None,
    ) -> None:
        """Record frame transforms as one ``tf2_msgs/msg/TFMessage`` on ``/tf`` (or ``/tf_static``)."""
        if not transforms:
            raise RecordingError("add_frames needs at least one TransformStamped")
        for t in transforms:
            if not isinstance(t, TransformStamped):
                raise RecordingError(f"add_frames takes TransformStamped items, got {type(t).__name__}")
        stamp = max(t.header.stamp.to_ns() for t in transforms) or None
        self.add_message(
            TOPIC_TF_STATIC if static else TOPIC_TF,
            TFMessage(list(transforms)),
            log_time_ns=log_time_ns,
            publish_time_ns=stamp,
        )

    def add_message(
        self,
        topic: str,
        msg: Any,
        *,
        log_time_ns: int | None = None,
        publish_time_ns: int | None = None,
        sequence: int | None = None,
    ) -> None:
        """Record any derived message on ``topic`` (encoded here, written by the writer thread). A
        ``StepRecord``'s flags are counted in the episode's ``step_flags``."""
        self._check_episode("add a message")
        known = self._derived_types.setdefault(topic, type(msg))
        if known is not type(msg):
            raise RecordingError(
                f"topic {topic} carries {known.__name__} in this episode, not {type(msg).__name__}"
            )
        payload = encode(msg)
        log = time.time_ns() if log_time_ns is None else int(log_time_ns)
        pub = publish_time_ns if publish_time_ns is not None else _stamp_of(msg)
        flags = msg.flags if isinstance(msg, StepRecord) else ""
        self._queue.put(_Derived(topic, type(msg), payload, log, pub, sequence, flags))

    def add_to_episode(
        self,
        episode: int,
        topic: str,
        msg: Any,
        *,
        log_time_ns: int | None = None,
        publish_time_ns: int | None = None,
        sequence: int | None = None,
    ) -> bool:
        """:meth:`add_message` from another thread (the live estimator's): the message goes into episode
        ``episode`` only, and only while that episode is open; returns whether it was queued.

        Holds the caller-side lock that :meth:`end_episode` holds until the file is closed, so a message
        is either queued before the episode's close request (and written into that file) or refused
        (``False``): it can never land in the next episode, nor race the close. ``end_episode`` blocks
        this call until the file is closed; callers finish their work for an episode before ending it."""
        with self._lock:
            if self._closed or self._open_index != episode or not self._thread.is_alive():
                return False
            self.add_message(
                topic, msg, log_time_ns=log_time_ns, publish_time_ns=publish_time_ns, sequence=sequence
            )
            return True

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """A metadata record in the open episode (e.g. the protocol's normalization)."""
        self._check_episode("add metadata")
        self._queue.put(_Meta(name, _stringify(data, f"metadata {name!r}")))

    def end_episode(
        self,
        expected_last: Mapping[str, int] | None = None,
        *,
        status: str = STATUS_COMPLETE,
        reason: str = "",
        timeout_s: float = 5.0,
    ) -> EpisodeStats:
        """Stop handshake, then close the episode file.

        ``expected_last`` maps bus keys (``rig/<rig>/ft/wrench``) to the last sequence number their publisher
        sent; the writer keeps writing until it has seen each of them, or ``timeout_s`` passes, in which case
        the shortfall is recorded (``tail_missing``, flag ``tail_lost``) instead of being lost silently.
        Raises :class:`RecordingError` if writing failed (the file is then unfinished but recoverable).
        """
        if status not in (STATUS_COMPLETE, STATUS_ABORTED):
            raise RecordingError(
                f"episode status must be {STATUS_COMPLETE!r} or {STATUS_ABORTED!r}, got {status!r}"
            )
        with self._lock:
            self._check_episode("end an episode")
            request = _Close(
                status,
                reason,
                {k: int(v) for k, v in (expected_last or {}).items()},
                time.monotonic() + timeout_s,
            )
            self._queue.put(request)
            while not request.done.wait(0.5):
                if not self._thread.is_alive():
                    self._open_index = None
                    raise RecordingError(f"the recorder's writer thread died: {self._thread_error}")
            self._open_index = None
        if request.error is not None:
            raise RecordingError(str(request.error)) from request.error
        if request.result is None:
            raise RecordingError("the writer thread closed no episode")
        return request.result

    def last_seen(self, key: str) -> int:
        """The highest envelope sequence the writer thread has processed on ``key`` (0 if none)."""
        return self._last_seen.get(key, 0)

    def wait_seen(self, expected: Mapping[str, int], timeout_s: float) -> bool:
        """Block until the writer thread has processed sequence ``expected[key]`` on every key (written, if
        an episode is open), or ``timeout_s`` passes; returns whether it did."""
        want = {k: int(v) for k, v in expected.items()}

        def done() -> bool:
            return all(self._last_seen.get(k, 0) >= v for k, v in want.items())

        with self._seen_cond:
            self._watchers += 1
            try:
                return self._seen_cond.wait_for(done, timeout=timeout_s)
            finally:
                self._watchers -= 1

    def live(self) -> LiveStats:
        """Counts for a progress bar, refreshed by the writer thread at least every flush interval."""
        return self._live

    @property
    def episode_open(self) -> int | None:
        return self._open_index

    def close(self) -> None:
        """Abort an open episode (status ``aborted``), stop the subscription and the writer thread."""
        if self._closed:
            return
        try:
            if self._open_index is not None and self._thread.is_alive():
                self.end_episode(
                    status=STATUS_ABORTED, reason="recorder closed while the episode was open", timeout_s=0.0
                )
        finally:
            self._closed = True
            self._sub.undeclare()
            self._queue.put(_STOP)
            self._thread.join(30)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_usable(self) -> None:
        if self._closed:
            raise RecordingError("the recorder is closed")
        if not self._thread.is_alive():
            raise RecordingError(f"the recorder's writer thread died: {self._thread_error}")

    def _check_episode(self, what: str) -> None:
        self._check_usable()
        if self._open_index is None:
            raise RecordingError(f"cannot {what}: no episode is open (call start_episode first)")

    # -- writer thread --
    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as err:  # keep the reason for the caller; the file stays recoverable
            self._thread_error = err
            raise

    def _loop(self) -> None:
        get = self._queue.get
        last_seen = self._last_seen
        next_snapshot = time.monotonic()
        while True:
            w = self._writer
            if w is None:
                item = get()
            else:
                now = time.monotonic()
                wait = self.flush_interval_s
                if self._pending_close is not None:
                    wait = min(wait, max(0.0, self._pending_close.deadline - now))
                try:
                    item = get(timeout=wait)
                except queue.Empty:
                    item = None
            if item.__class__ is RawMessage:
                seq = item.sequence
                if w is None:
                    self._idle_discarded += 1
                else:
                    self._write(w, item)
                if seq > last_seen.get(item.key, 0):
                    last_seen[item.key] = seq
                if self._watchers:
                    with self._seen_cond:
                        self._seen_cond.notify_all()
            elif item is None:
                pass
            elif item is _STOP:
                return
            else:
                self._control(item)
            w = self._writer
            if w is not None:
                if not w.closed:
                    w.tick()
                pending = self._pending_close
                if pending is not None and (self._tail_seen(pending) or time.monotonic() >= pending.deadline):
                    self._finish(pending)
            now = time.monotonic()
            if now >= next_snapshot:
                self._snapshot()
                next_snapshot = now + self.flush_interval_s

    def _write(self, w: EpisodeWriter, item: Any) -> None:
        if w.closed or w.stats.error:
            st = w.stats.streams.get(topic_for_key(item.key)) if item.__class__ is RawMessage else None
            if st is not None:
                st.received += 1  # counted as dropped: received, not written
            return
        try:
            if item.__class__ is RawMessage:
                w.write_raw(item)
            else:
                w.write_encoded(
                    item.topic,
                    item.msg_type,
                    item.payload,
                    log_time_ns=item.log_ns,
                    publish_time_ns=item.pub_ns,
                    sequence=item.seq,
                )
                if item.step_flags:
                    w.note_step_flags(item.step_flags)
        except RecordingError as err:
            self._rejected(w, err)
        backlog = self._queue.qsize()
        if backlog > w.stats.max_backlog:
            w.stats.max_backlog = backlog

    @staticmethod
    def _rejected(w: EpisodeWriter, err: RecordingError) -> None:
        """A write the writer refused: a fatal write error is already in ``stats.error`` (end_episode raises
        it); anything else (e.g. a derived topic that clashes with a bus stream) is kept as a problem."""
        if not w.stats.error:
            if len(w.stats.problems) < 20:
                w.stats.problems.append(str(err))
            w._flag("rejected_messages")

    def _control(self, item: Any) -> None:
        if isinstance(item, _Open):
            self._writer = item.writer
        elif isinstance(item, _Derived):
            if self._writer is not None:
                self._write(self._writer, item)
        elif isinstance(item, _Meta):
            if self._writer is not None and not self._writer.stats.error:
                try:
                    self._writer.write_metadata(item.name, item.data)
                except RecordingError as err:
                    self._rejected(self._writer, err)
        elif isinstance(item, _Close):
            self._pending_close = item
        elif isinstance(item, _Refused):
            if self._writer is not None and not self._writer.closed:
                self._writer.note_refused(item.key, item.reason)
            else:
                self._idle_refused += 1

    def _tail_seen(self, pending: _Close) -> bool:
        return all(self._last_seen.get(k, 0) >= v for k, v in pending.expected.items())

    def _finish(self, pending: _Close) -> None:
        w = self._writer
        self._pending_close = None
        self._writer = None
        if w is None:
            pending.error = RecordingError("no episode was open")
            pending.done.set()
            return
        for k, v in pending.expected.items():
            w.stats.expected_last[topic_for_key(k)] = v
            seen = self._last_seen.get(k, 0)
            if seen < v:
                w.stats.tail_missing[topic_for_key(k)] = v - seen
        try:
            if w.stats.error:
                w.close()  # raises: the file stays unfinished
            pending.result = w.close(pending.status, pending.reason)
        except RecordingError as err:
            pending.error = err
            pending.result = w.stats
        pending.done.set()
        self._snapshot()

    def _snapshot(self) -> None:
        w = self._writer
        streams = {} if w is None else {t: (s.received, s.missing) for t, s in w.stats.streams.items()}
        multi = () if w is None else tuple(t for t, s in w.stats.streams.items() if len(s.publishers) > 1)
        self._live = LiveStats(
            None if w is None else w.index,
            streams,
            self._queue.qsize(),
            self._idle_discarded,
            time.monotonic(),
            multi,
        )


def static_frames_from_config(
    cfg: Any, scanner: str | None = None, stamp_ns: int = 0
) -> list[TransformStamped]:
    """The rig's fixed frames as transforms: ``base`` -> the scanner's frame (``frames.camera_to_base``;
    the scanner publishes clouds with ``frame_id`` = its device name) and ``wrist`` -> ``ft_sensor``
    (``frames.sensor_to_wrist``)."""
    from rig.messages import Header, Time, Transform

    if scanner is None:
        scanners = list(cfg.devices_of("scanner")) if hasattr(cfg, "devices_of") else []
        scanner = scanners[0] if scanners else "scanner"
    header = Header(Time.from_ns(stamp_ns), "base")
    return [
        TransformStamped(header, scanner, Transform.from_matrix(cfg.frames.camera_to_base.matrix())),
        TransformStamped(
            Header(Time.from_ns(stamp_ns), "wrist"),
            "ft_sensor",
            Transform.from_matrix(cfg.frames.sensor_to_wrist.matrix()),
        ),
    ]


# --- session folders ------------------------------------------------------------------------------------
_SAFE = re.compile(r"[^A-Za-z0-9_.-]+")


def new_session_dir(out_dir: str | Path, protocol: str, object_id: str, *, now: float | None = None) -> Path:
    """Create ``out_dir/<YYYYmmdd-HHMMSS>_<protocol>_<object>`` (``-2``, ``-3``, ... if taken); never reuse
    an existing folder. ``out_dir`` is created if needed."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise RecordingError(f"--out {out} exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise RecordingError(f"cannot create the recordings folder {out}: {err}") from err
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(now))
    base = f"{stamp}_{_SAFE.sub('-', protocol)}_{_SAFE.sub('-', object_id)}"
    for n in range(1, 10_000):
        candidate = out / (base if n == 1 else f"{base}-{n}")
        try:
            candidate.mkdir()
        except FileExistsError:
            continue
        except OSError as err:
            raise RecordingError(f"cannot create the session folder {candidate}: {err}") from err
        return candidate
    raise RecordingError(f"{out}: 9999 session folders named {base}; clean up")


def write_session_yaml(
    session_dir: str | Path,
    *,
    rig_config: Any,
    protocol: str,
    parameters: Mapping[str, Any],
    seed: int,
    object_id: str,
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``session.yaml`` (once: an existing one is never overwritten). ``rig_config`` is a
    :class:`~rig.config.RigConfig` (dumped in full) or a plain mapping."""
    path = Path(session_dir) / SESSION_FILE
    if hasattr(rig_config, "model_dump"):
        rig = rig_config.model_dump(mode="json")
        source = getattr(rig_config, "source", None)
    else:
        rig, source = dict(rig_config), None
    doc: dict[str, Any] = {
        "format": RECORDING_FORMAT,
        "created": _utc_now(),
        "host": socket.gethostname(),
        "software": software_versions(),
        "protocol": {"name": protocol, "parameters": _plain(dict(parameters))},
        "seed": int(seed),
        "object": object_id,
        "rig_config_file": str(source) if source else None,
        "rig": rig,
    }
    if extra:
        doc["extra"] = _plain(dict(extra))
    text = yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=110)
    try:
        with open(path, "x") as f:
            f.write(text)
    except FileExistsError:
        raise RecordingError(f"{path} already exists; a session's description is written once") from None
    return path


def _plain(v: Any) -> Any:
    """Numpy scalars/arrays, tuples and paths into YAML-safe plain types."""
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if hasattr(v, "tolist"):
        return _plain(v.tolist())
    if isinstance(v, Path):
        return str(v)
    return v


SESSION_KEYS = ("format", "created", "software", "protocol", "seed", "object", "rig")


def load_session(session_dir: str | Path) -> dict[str, Any]:
    """Read ``session.yaml``; a folder without one (or with a broken one) is not a session."""
    d = Path(session_dir)
    path = d / SESSION_FILE
    if not d.is_dir():
        raise RecordingError(f"{d} is not a folder; a session is a folder made by `rig collect`")
    if not path.is_file():
        raise RecordingError(
            f"{d} is not a recording session: it has no {SESSION_FILE} (`--resume` takes a folder made by "
            f"`rig collect`, e.g. recordings/20250101-120000_spatula_table_spatula_1)"
        )
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise RecordingError(f"{path}: not valid YAML: {err}") from err
    if not isinstance(doc, dict):
        raise RecordingError(f"{path}: expected a mapping, got {type(doc).__name__}")
    missing = [k for k in SESSION_KEYS if k not in doc]
    if missing:
        raise RecordingError(f"{path}: missing key(s) {', '.join(missing)}; was it written by `rig collect`?")
    if doc["format"] != RECORDING_FORMAT:
        raise RecordingError(
            f"{path}: recording format {doc['format']!r}; this rig {__version__} reads "
            f"format {RECORDING_FORMAT}"
        )
    return doc


__all__ = [
    "DEFAULT_CHUNK_SIZE",
    "DEFAULT_FLUSH_INTERVAL_S",
    "DEFAULT_ZSTD_LEVEL",
    "EPISODE_RE",
    "INTERRUPTED_RE",
    "MCAP_MAGIC",
    "META_EPISODE",
    "META_EPISODE_END",
    "META_RECOVERY",
    "META_SESSION",
    "RECORDING_FORMAT",
    "RECOVERED_SUFFIX",
    "SESSION_FILE",
    "STATUS_ABORTED",
    "STATUS_COMPLETE",
    "TOPIC_NOMINAL",
    "TOPIC_STEPS",
    "TOPIC_TF",
    "TOPIC_TF_STATIC",
    "EpisodeStats",
    "EpisodeWriter",
    "LiveStats",
    "McapChunkWriter",
    "Recorder",
    "StreamStats",
    "episode_filename",
    "episode_files",
    "load_session",
    "new_session_dir",
    "software_versions",
    "static_frames_from_config",
    "time_jumped",
    "topic_for_key",
    "write_session_yaml",
]
