"""Reading, inspecting and recovering recorded episodes (``rig info``), complete or not.

A complete episode file (footer present; see :mod:`rig.recorder`) is read through its index
(``mcap.reader.make_reader``). An unfinished one (the recording process was killed) has no footer and no
index; it is read front to back with ``mcap``'s ``StreamReader`` over a strict file wrapper that treats a
short read as the end: every chunk that was closed and flushed before the kill comes back (chunk CRCs
checked), the torn record at the tail is dropped, and the report says where and why reading stopped.

* :func:`read_episode` -> :class:`Episode`: channels, metadata records, :meth:`Episode.messages` (raw bytes
  and times) and :meth:`Episode.decoded` (``rig.cdr`` types, schema name and version checked).
* :func:`iter_steps`: the ``/steps`` records (``StepRecord``) of an episode, what the trainer reads.
* :func:`info` -> :class:`InfoReport` for a file, a session folder or a folder of sessions, and
  :func:`format_info` for the text ``rig info`` prints.
* :func:`recover`: rewrite an unfinished file into a complete, indexed ``<name>.recovered.mcap`` next to
  it; the original is never modified.
* :func:`next_episode_index` / :func:`resume_plan`: where ``rig collect --resume DIR`` continues a session,
  setting unfinished files aside as ``episode_NNNN.interrupted.mcap`` (renamed, never deleted).

The shared names (file patterns, metadata keys, episode states) are in :mod:`rig.contract`; this module
imports the writer (:mod:`rig.recorder`) for recovery, never the other way round.

An unknown schema name or version raises :class:`~rig.errors.SchemaVersionError` naming the file and the
channel. An unreadable file raises :class:`~rig.errors.RecordingError`.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import yaml
from mcap.exceptions import EndOfFile
from mcap.reader import SeekingReader
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from rig.cdr import decode, resolve, schema_version_in
from rig.contract import (
    ABORTED,
    CLOSED,
    COMPLETE,
    EPISODE_RE,
    INTERRUPTED,
    INTERRUPTED_RE,
    META_EPISODE,
    META_EPISODE_END,
    META_RECOVERY,
    PROFILE,
    RECOVERED,
    RECOVERED_SUFFIX,
    SESSION_FILE,
    STATUS_ABORTED,
    TOPIC_NOMINAL,
    TOPIC_STEPS,
    UNFINISHED,
    UNREADABLE,
    episode_files,
)
from rig.errors import RecordingError, SchemaVersionError
from rig.messages import STEP_FLAG_WRENCH_UNDERFILLED, StepRecord
from rig.recorder import (
    WRENCH_TAIL,
    McapChunkWriter,
    StreamStats,
    count_time_jumped,
    load_session,
    time_jumped,
)

MAGIC = b"\x89MCAP0\r\n"

# Episode states reported by info() (defined in rig.contract): COMPLETE, ABORTED, CLOSED, UNFINISHED,
# INTERRUPTED, RECOVERED, UNREADABLE.


class RecordedMessage(NamedTuple):
    """One message as stored: topic, schema name, ``sequence``, times (ns) and the CDR bytes."""

    topic: str
    schema_name: str
    sequence: int
    log_time_ns: int
    publish_time_ns: int
    data: bytes


@dataclass(frozen=True)
class ChannelInfo:
    """A channel of an episode file and its schema."""

    id: int
    topic: str
    schema_name: str
    schema_encoding: str
    schema_text: str
    message_encoding: str
    metadata: dict[str, str]

    @property
    def schema_version(self) -> int | None:
        return schema_version_in(self.schema_text) if self.schema_text else None

    @property
    def schema_label(self) -> str:
        if not self.schema_name:
            return f"(no schema: {self.metadata.get('zenoh_schema', '?')})"
        v = self.schema_version
        return self.schema_name if v is None else f"{self.schema_name}@{v}"

    def message_type(self, path: Path | str) -> type:
        """The ``rig.cdr`` type that decodes this channel; :class:`SchemaVersionError` if there is none."""
        if not self.schema_name:
            raise SchemaVersionError(
                f"{path}: channel {self.topic} was recorded without a schema (the bus said "
                f"{self.metadata.get('zenoh_schema', 'nothing')!r}, which that rig did not know)"
            )
        if self.message_encoding != "cdr" or self.schema_encoding != "ros2msg":
            raise SchemaVersionError(
                f"{path}: channel {self.topic} is {self.message_encoding}/{self.schema_encoding}, "
                f"rig reads cdr/ros2msg"
            )
        try:
            return resolve(self.schema_name, self.schema_text)
        except SchemaVersionError as err:
            raise SchemaVersionError(f"{path}: channel {self.topic}: {err}") from err


def _channel_info(channel: Channel, schema: Schema | None) -> ChannelInfo:
    return ChannelInfo(
        channel.id,
        channel.topic,
        schema.name if schema else "",
        schema.encoding if schema else "",
        schema.data.decode(errors="replace") if schema else "",
        channel.message_encoding,
        dict(channel.metadata),
    )


# --- low-level reading -------------------------------------------------------------------------------------
class _StrictFile:
    """A read-only file view that raises :class:`EndOfFile` on any short read (a torn tail), tracking the
    position, so the stream reader never parses a half-written record as a whole one."""

    def __init__(self, f: Any) -> None:
        self._f = f
        self.pos = 0

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        self.pos += len(data)
        if n is not None and n >= 0 and len(data) < n:
            raise EndOfFile()
        return data


@dataclass
class ScanResult:
    """How far an unfinished file could be read: ``bytes_ok`` of ``size`` bytes, and why it stopped."""

    size: int = 0
    bytes_ok: int = 0
    stop_reason: str = ""
    messages: int = 0
    chunks_lost_bytes: int = 0


def _scan(path: Path, result: ScanResult) -> Iterator[Any]:
    """Yield the Schema, Channel, Message and Metadata records of a file front to back, stopping quietly
    at a truncated or corrupt tail (recorded in ``result``)."""
    result.size = path.stat().st_size
    with open(path, "rb", buffering=1 << 20) as f:
        strict = _StrictFile(f)
        reader = StreamReader(strict, validate_crcs=True, record_size_limit=None)  # type: ignore[arg-type]
        it = reader.records
        while True:
            try:
                record = next(it)
            except StopIteration:
                result.bytes_ok = strict.pos
                result.stop_reason = ""
                break
            except EndOfFile:
                torn = strict.pos - result.bytes_ok
                result.stop_reason = (
                    "end of file without a footer: the recording was not closed"
                    if torn == 0
                    else f"truncated record: the last {torn} bytes are a record cut off by the crash"
                )
                break
            except Exception as err:  # a torn or corrupt tail: keep what came before, say why
                result.stop_reason = f"{type(err).__name__}: {err}"
                break
            result.bytes_ok = strict.pos
            if isinstance(record, Message):
                result.messages += 1
            if isinstance(record, Schema | Channel | Message | Metadata):
                yield record
            elif isinstance(record, Footer):
                result.stop_reason = ""
    result.chunks_lost_bytes = result.size - result.bytes_ok


def _has_footer(path: Path) -> bool:
    try:
        size = path.stat().st_size
        if size < 2 * len(MAGIC) + 29:
            return False
        with open(path, "rb") as f:
            if f.read(len(MAGIC)) != MAGIC:
                return False
            f.seek(-len(MAGIC), os.SEEK_END)
            return f.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


def _check_magic(path: Path) -> None:
    try:
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
    except OSError as err:
        raise RecordingError(f"{path}: cannot read: {err}") from err
    if head != MAGIC:
        raise RecordingError(f"{path}: not an MCAP file (it does not start with the MCAP magic)")


# --- one episode -------------------------------------------------------------------------------------------
class Episode:
    """One episode file opened for reading (see :func:`read_episode`).

    ``complete`` tells whether the file has its footer and index. For an unfinished file ``recovered`` is
    true and ``scan`` says how much was readable once a full pass has run (``channels`` and ``metadata``
    trigger one).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise RecordingError(f"{self.path}: no such file")
        _check_magic(self.path)
        self.complete = _has_footer(self.path)
        self.scan: ScanResult | None = None
        self._channels: dict[str, ChannelInfo] | None = None
        self._metadata: list[tuple[str, dict[str, str]]] | None = None
        self._counts: dict[str, int] | None = None
        self._summary: Any = None
        self.summary_error = ""
        if self.complete:
            try:
                with open(self.path, "rb") as f:
                    reader = SeekingReader(f)
                    self._summary = reader.get_summary()
                    self._metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
            except Exception as err:
                # a footer-like tail over a broken summary: read it as unfinished
                self.complete = False
                self._summary = None
                self._metadata = None
                self.summary_error = f"{type(err).__name__}: {err}"
            else:
                if self._summary is None:
                    self.complete = False  # no index: treat like unfinished (linear read)
                else:
                    schemas = self._summary.schemas
                    self._channels = {
                        c.topic: _channel_info(c, schemas.get(c.schema_id))
                        for c in self._summary.channels.values()
                    }
                    stats = self._summary.statistics
                    by_id = {c.id: c.topic for c in self._summary.channels.values()}
                    self._counts = (
                        {by_id[cid]: n for cid, n in stats.channel_message_counts.items() if cid in by_id}
                        if stats is not None
                        else None
                    )

    @property
    def recovered(self) -> bool:
        """True when the file is unfinished and is read by recovery (front to back, up to the torn tail)."""
        return not self.complete

    def _full_scan(self) -> None:
        if self._channels is not None and self._metadata is not None:
            return
        channels: dict[str, ChannelInfo] = {}
        metadata: list[tuple[str, dict[str, str]]] = []
        counts: dict[str, int] = {}
        schemas: dict[int, Schema] = {}
        by_id: dict[int, str] = {}
        result = ScanResult()
        for rec in _scan(self.path, result):
            if isinstance(rec, Message):
                t = by_id.get(rec.channel_id)
                if t is not None:
                    counts[t] = counts.get(t, 0) + 1
            elif isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                info = _channel_info(rec, schemas.get(rec.schema_id))
                channels[rec.topic] = info
                by_id[rec.id] = rec.topic
            elif isinstance(rec, Metadata):
                metadata.append((rec.name, dict(rec.metadata)))
        self._channels, self._metadata, self._counts, self.scan = channels, metadata, counts, result

    @property
    def channels(self) -> dict[str, ChannelInfo]:
        """Channels by topic."""
        self._full_scan()
        return dict(self._channels or {})

    @property
    def metadata(self) -> list[tuple[str, dict[str, str]]]:
        """Every metadata record in file order, as ``(name, mapping)``."""
        self._full_scan()
        return list(self._metadata or [])

    def meta(self, name: str) -> dict[str, str] | None:
        """The last metadata record called ``name``, or None."""
        found = None
        for n, d in self.metadata:
            if n == name:
                found = d
        return found

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages per topic (from the file's statistics, or counted by a scan)."""
        if self._counts is None:
            self._counts = {}
            for msg in self.messages():
                self._counts[msg.topic] = self._counts.get(msg.topic, 0) + 1
        return dict(self._counts)

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[RecordedMessage]:
        """Messages in file order (arrival order), optionally only some topics."""
        wanted = set(topics) if topics is not None else None
        if self.complete:
            with open(self.path, "rb") as f:
                reader = SeekingReader(f)
                for schema, channel, m in reader.iter_messages(
                    topics=sorted(wanted) if wanted is not None else None, log_time_order=False
                ):
                    yield RecordedMessage(
                        channel.topic,
                        schema.name if schema else "",
                        m.sequence,
                        m.log_time,
                        m.publish_time,
                        m.data,
                    )
            return
        schemas: dict[int, Schema] = {}
        chans: dict[int, Channel] = {}
        result = ScanResult()
        for rec in _scan(self.path, result):
            if isinstance(rec, Message):
                ch = chans.get(rec.channel_id)
                if ch is None:
                    raise RecordingError(
                        f"{self.path}: message on channel {rec.channel_id} before its channel record"
                    )
                if wanted is not None and ch.topic not in wanted:
                    continue
                sch = schemas.get(ch.schema_id)
                yield RecordedMessage(
                    ch.topic, sch.name if sch else "", rec.sequence, rec.log_time, rec.publish_time, rec.data
                )
            elif isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                chans[rec.id] = rec
        self.scan = result

    def decoded(self, topics: Iterable[str] | None = None) -> Iterator[tuple[RecordedMessage, Any]]:
        """``(message, decoded object)`` pairs; the schema of each channel is checked first."""
        channels = self.channels
        wanted = list(topics) if topics is not None else list(channels)
        types: dict[str, type] = {}
        for t in wanted:
            if t in channels:
                types[t] = channels[t].message_type(self.path)
        if not types:
            return
        for msg in self.messages(types):
            yield msg, decode(types[msg.topic], msg.data)


def read_episode(path: str | Path) -> Episode:
    """Open an episode file for reading, complete or unfinished. Raises :class:`RecordingError` if it is not
    an MCAP file."""
    return Episode(path)


def iter_steps(path: str | Path) -> Iterator[StepRecord]:
    """The ``StepRecord``\\ s of an episode's ``/steps`` channel, in recorded order (also from an unfinished
    file: every step in a closed chunk). :class:`SchemaVersionError` names file and channel if this rig
    cannot decode them."""
    ep = read_episode(path)
    ch = ep.channels.get(TOPIC_STEPS)
    if ch is None:
        return
    t = ch.message_type(ep.path)
    if t is not StepRecord:
        raise SchemaVersionError(
            f"{ep.path}: channel {TOPIC_STEPS} carries {ch.schema_label}, not a StepRecord"
        )
    for _msg, step in ep.decoded([TOPIC_STEPS]):
        yield step


def episode_state(path: str | Path) -> str:
    """``complete``, ``aborted``, ``closed`` (a complete MCAP without ``episode_end``), ``recovered``,
    ``unfinished`` or ``unreadable`` -- from the footer and the metadata index only (cheap)."""
    p = Path(path)
    try:
        ep = Episode(p)
    except RecordingError:
        return UNREADABLE
    if not ep.complete:
        return UNFINISHED
    return _closed_state(ep)


def _closed_state(ep: Episode) -> str:
    end = ep.meta(META_EPISODE_END)
    if end is not None:
        return ABORTED if end.get("status") == STATUS_ABORTED else COMPLETE
    if ep.meta(META_RECOVERY) is not None:
        return RECOVERED
    return CLOSED


# --- info ------------------------------------------------------------------------------------------
@dataclass
class ChannelSummary:
    """One channel in a report. ``missing`` is None when not known (derived channels, or no record)."""

    topic: str
    schema: str
    count: int
    rate_hz: float
    first_log_ns: int = 0
    last_log_ns: int = 0
    missing: int | None = None
    bytes: int | None = None
    lost_before_samples: int | None = None
    #: Distinct publishers the recorder saw on a bus stream (None when not known).
    publishers: int | None = None
    #: Wrench streams: the smallest and largest device-time step between consecutive samples (ns).
    time_steps_ns: tuple[int, int] | None = None
    #: Wrench streams: the smallest and largest stamp lag, arrival minus device time (ns).
    stamp_lag_ns: tuple[int, int] | None = None
    #: Wrench streams: how fast the stamps drift from the recorder's clock (ppm; None under 1 s).
    clock_drift_ppm: float | None = None
    #: Wrench streams: the smallest and largest device-time step per count of the sensor's sample counter
    #: (ns; None for a recording made before the recorder kept them): one period even over lost samples.
    count_steps_ns: tuple[int, int] | None = None
    #: Wrench streams: the sums behind the mean period per count (steps ns, counter advances).
    count_fit: tuple[int, int] | None = None
    #: Wrench streams: how many samples the sensor's counter says were lost before they reached the F/T
    #: node (the sum of ``lost_before``; ``lost_before_samples`` counts the samples that carry one).
    lost_before_total: int | None = None

    @property
    def time_jumps(self) -> bool:
        """A jump of the device clock: a device-time step of more than 3 mean periods that samples lost at
        the sensor (its counter skipping) do not explain. Recordings without the per-count steps: any step of
        more than 3 mean periods between consecutive samples."""
        if self.count_steps_ns is not None and self.count_fit is not None:
            return count_time_jumped(self.count_steps_ns[1], *self.count_fit, self.count)
        if self.time_steps_ns is None:
            return False
        return time_jumped(self.time_steps_ns[1], self.first_log_ns, self.last_log_ns, self.count)


@dataclass
class EpisodeInfo:
    """What ``rig info`` says about one file."""

    path: Path
    index: int | None
    state: str
    status: str = ""
    reason: str = ""
    flags: list[str] = field(default_factory=list)
    steps: int = 0
    messages: int = 0
    channels: list[ChannelSummary] = field(default_factory=list)
    start_ns: int = 0
    end_ns: int = 0
    recovered: bool = False
    scan: ScanResult | None = None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    size_bytes: int = 0
    error: str = ""
    #: Steps per ``StepRecord`` flag (``wrench_underfilled``, ``contact_lost``, ...).
    step_flags: dict[str, int] = field(default_factory=dict)
    #: Per topic: messages the stop handshake never saw (counted lost at the end of the episode).
    tail_missing: dict[str, int] = field(default_factory=dict)
    #: Per topic: bus messages the bus layer refused (a bad envelope).
    refused: dict[str, int] = field(default_factory=dict)

    @property
    def underfilled_steps(self) -> int:
        """Steps whose wrench window held too few samples (flag ``wrench_underfilled``)."""
        return self.step_flags.get(STEP_FLAG_WRENCH_UNDERFILLED, 0)

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9 if self.end_ns > self.start_ns else 0.0

    @property
    def gaps(self) -> dict[str, int]:
        """Missing envelope sequence numbers per topic (topics with gaps only)."""
        return {c.topic: c.missing for c in self.channels if c.missing}


@dataclass
class SessionInfo:
    """A session folder (``session`` = its session.yaml) or a loose folder of files (``session`` None)."""

    path: Path
    session: dict[str, Any] | None
    episodes: list[EpisodeInfo]
    error: str = ""


@dataclass
class InfoReport:
    path: Path
    sessions: list[SessionInfo]

    @property
    def episodes(self) -> list[EpisodeInfo]:
        return [e for s in self.sessions for e in s.episodes]


def _index_of(name: str) -> int | None:
    for rx in (EPISODE_RE, INTERRUPTED_RE):
        m = rx.match(name)
        if m:
            return int(m.group(1))
    if name.startswith("episode_") and name.endswith(RECOVERED_SUFFIX):
        digits = name[len("episode_") :].split(".", 1)[0]
        return int(digits) if digits.isdigit() else None
    return None


def _rate(count: int, first: int, last: int) -> float:
    span = (last - first) / 1e9
    return (count - 1) / span if count > 1 and span > 0 else math.nan


def episode_info(path: str | Path, *, verify: bool = False) -> EpisodeInfo:
    """Report on one file. Complete files are summarized from their index and the recorder's
    ``episode_end`` record; unfinished ones (and all with ``verify``) by reading every message, which also
    recounts gaps from the stored sequence numbers."""
    p = Path(path)
    info = EpisodeInfo(p, _index_of(p.name), UNREADABLE)
    try:
        info.size_bytes = p.stat().st_size
        ep = Episode(p)
    except (RecordingError, OSError) as err:
        info.error = str(err)
        return info
    info.recovered = ep.recovered
    try:
        if ep.complete and not verify:
            _summarize_indexed(ep, info)
        else:
            _summarize_scanned(ep, info)
    except Exception as err:  # a report must say what is wrong with a file, not stop at it
        info.error = f"{type(err).__name__}: {err}"
        if not info.state or info.state == UNREADABLE:
            info.state = UNREADABLE
        return info
    if ep.complete:
        info.state = _closed_state(ep)
    else:
        info.state = INTERRUPTED if INTERRUPTED_RE.match(p.name) else UNFINISHED
    meta = {}
    for name, d in ep.metadata:
        meta[name] = d
    info.metadata = meta
    end = meta.get(META_EPISODE_END)
    if end is not None:
        info.status = end.get("status", "")
        info.reason = end.get("reason", "")
        info.flags += [f for f in end.get("flags", "").split(",") if f]
        for name in ("step_flags", "tail_missing", "refused"):
            try:
                counts = json.loads(end.get(name) or "{}")
            except ValueError as err:
                info.error = f"episode_end.{name} is not valid JSON: {err}"
                continue
            if isinstance(counts, dict):
                setattr(info, name, {str(k): int(v) for k, v in counts.items()})
    info.flags = sorted(set(info.flags))
    rec = meta.get(META_RECOVERY)
    if rec is not None and not info.reason:
        info.reason = f"recovered from {rec.get('source', '?')}: {rec.get('stop_reason', '')}"
    info.steps = next((c.count for c in info.channels if c.topic == TOPIC_STEPS), 0)
    info.messages = sum(c.count for c in info.channels)
    return info


def _summarize_indexed(ep: Episode, info: EpisodeInfo) -> None:
    summary = ep._summary
    counts = ep.message_counts
    stats = summary.statistics
    info.start_ns = stats.message_start_time if stats is not None else 0
    info.end_ns = stats.message_end_time if stats is not None else 0
    end = ep.meta(META_EPISODE_END) or {}
    try:
        streams = {t: StreamStats.from_dict(d) for t, d in json.loads(end.get("streams", "{}")).items()}
    except (ValueError, TypeError) as err:
        raise RecordingError(f"{ep.path}: episode_end.streams is not valid JSON: {err}") from err
    # per-channel time range from the chunk index (chunk granularity) where the recorder left none
    ranges: dict[int, list[int]] = {}
    for ci in summary.chunk_indexes:
        for cid in ci.message_index_offsets:
            r = ranges.setdefault(cid, [ci.message_start_time, ci.message_end_time])
            r[0] = min(r[0], ci.message_start_time)
            r[1] = max(r[1], ci.message_end_time)
    for topic, ch in sorted(ep.channels.items()):
        n = counts.get(topic, 0)
        st = streams.get(topic)
        if st is not None:
            first, last = st.first_log_ns, st.last_log_ns
            cs = ChannelSummary(
                topic,
                ch.schema_label,
                n,
                _rate(n, first, last),
                first,
                last,
                st.missing,
                st.bytes,
                st.lost_before_samples if _is_wrench(ch) else None,
                len(st.publishers) or None,
                _time_steps(st, ch),
                *_clock(st, ch),
                *_count_steps(st, ch),
            )
        else:
            first, last = ranges.get(ch.id, [0, 0])
            cs = ChannelSummary(topic, ch.schema_label, n, _rate(n, first, last), first, last)
        info.channels.append(cs)


def _count_steps(
    st: StreamStats, ch: ChannelInfo
) -> tuple[tuple[int, int] | None, tuple[int, int] | None, int | None]:
    """A wrench stream's device-time steps per counter count, their sums, and its sensor-lost samples."""
    if not _is_wrench(ch):
        return None, None, None
    if not st.count_fit[1]:
        return None, None, st.lost_before_total
    return (
        (st.min_count_step_ns, st.max_count_step_ns),
        (st.count_fit[0], st.count_fit[1]),
        st.lost_before_total,
    )


def _time_steps(st: StreamStats, ch: ChannelInfo) -> tuple[int, int] | None:
    """A wrench stream's smallest and largest device-time step (None elsewhere, or when not recorded)."""
    return (st.min_step_ns, st.max_step_ns) if _is_wrench(ch) and st.max_step_ns else None


#: A wrench sample stamped this much after it reached the recorder is named in ``rig info`` (the device
#: clock mapping can run ahead of arrivals by a fraction of a period while it catches up; never by this).
STAMP_AHEAD_NS = 2_000_000


def _clock(st: StreamStats, ch: ChannelInfo) -> tuple[tuple[int, int] | None, float | None]:
    """The stamp lag range and clock drift of a stream stamped by a device clock, the wrench's and the arm
    state's (None, None elsewhere or when not recorded: an episode recorded before the recorder kept them
    has all-zero lags)."""
    if ch.schema_name not in DEVICE_CLOCK_SCHEMAS or not st.received or st.lag_fit[0] == 0:
        return None, None
    return (st.min_lag_ns, st.max_lag_ns), st.clock_drift_ppm


#: Streams stamped with a device clock mapped to the host's (``drivers.clock.DeviceClock``): the F/T
#: samples (the Net F/T's ``ft_sequence``) and the arm states (libfranka's robot time).
DEVICE_CLOCK_SCHEMAS = ("rig_msgs/msg/WrenchSample", "rig_msgs/msg/ArmState")


def _is_wrench(ch: ChannelInfo) -> bool:
    return ch.schema_name == "rig_msgs/msg/WrenchSample"


def _summarize_scanned(ep: Episode, info: EpisodeInfo) -> None:

    tallies: dict[str, StreamStats] = {}
    channels = ep.channels  # one pass (for unfinished files this also fills ep.scan)
    step_flags: dict[str, int] = {}
    for msg in ep.messages():
        if msg.topic == TOPIC_STEPS and msg.schema_name == "rig_msgs/msg/StepRecord":
            try:
                flags = decode(StepRecord, msg.data).flags
            except Exception:  # a report counts what it can read
                flags = ""
            for f in filter(None, (x.strip() for x in flags.split(","))):
                step_flags[f] = step_flags.get(f, 0) + 1
        st = tallies.get(msg.topic)
        if st is None:
            st = tallies[msg.topic] = StreamStats(msg.topic, "", channels[msg.topic].schema_label)
        st.written += 1
        st.bytes += len(msg.data)
        if msg.schema_name != "rig_msgs/msg/WrenchSample" or len(msg.data) < 24:
            st.observe(msg.sequence, msg.log_time_ns, msg.publish_time_ns)
        else:
            _rdt, counter, status, lost = WRENCH_TAIL.unpack_from(msg.data, len(msg.data) - 16)
            st.observe(msg.sequence, msg.log_time_ns, msg.publish_time_ns, counter)
            if lost:
                st.lost_before_samples += 1
                st.lost_before_total += lost
            if status:
                st.status_faults += 1
    info.scan = ep.scan
    info.step_flags = step_flags
    starts = [s.first_log_ns for s in tallies.values()]
    ends = [s.last_log_ns for s in tallies.values()]
    info.start_ns, info.end_ns = (min(starts), max(ends)) if starts else (0, 0)
    for topic, ch in sorted(channels.items()):
        st = tallies.get(topic)
        is_bus = ch.metadata.get("source") == "bus"
        if st is None:
            info.channels.append(
                ChannelSummary(topic, ch.schema_label, 0, math.nan, missing=0 if is_bus else None)
            )
            continue
        lag, drift = _clock(st, ch)
        count_steps, count_fit, lost_total = _count_steps(st, ch)
        info.channels.append(
            ChannelSummary(
                topic,
                ch.schema_label,
                st.received,
                st.rate_hz,
                st.first_log_ns,
                st.last_log_ns,
                st.missing if is_bus else None,
                st.bytes,
                st.lost_before_samples if _is_wrench(ch) else None,
                time_steps_ns=_time_steps(st, ch),
                stamp_lag_ns=lag,
                clock_drift_ppm=drift,
                count_steps_ns=count_steps,
                count_fit=count_fit,
                lost_before_total=lost_total,
            )
        )
        if is_bus and _is_wrench(ch) and st.missing:
            info.flags.append("wrench_gaps")
        if is_bus and _is_wrench(ch) and st.lost_before_samples:
            info.flags.append("wrench_sensor_gaps")


def _session_files(d: Path) -> list[Path]:
    return sorted(p for p in d.iterdir() if p.is_file() and p.suffix == ".mcap")


def info(path: str | Path, *, verify: bool = False) -> InfoReport:
    """Report on a file, a session folder, or a folder of session folders (e.g. ``recordings/``)."""
    p = Path(path)
    if not p.exists():
        raise RecordingError(f"{p}: no such file or folder")
    if p.is_file():
        session = _try_session(p.parent)
        return InfoReport(
            p, [SessionInfo(p.parent, session[0], [episode_info(p, verify=verify)], session[1])]
        )
    sessions: list[SessionInfo] = []
    dirs = (
        [p] if (p / SESSION_FILE).exists() else sorted(d for d in p.iterdir() if (d / SESSION_FILE).is_file())
    )
    for d in dirs:
        doc, err = _try_session(d)
        sessions.append(SessionInfo(d, doc, [episode_info(f, verify=verify) for f in _session_files(d)], err))
    if p not in dirs:
        loose = _session_files(p)
        if loose:
            sessions.append(SessionInfo(p, None, [episode_info(f, verify=verify) for f in loose]))
    if not sessions:
        raise RecordingError(
            f"{p}: no recordings here (no session folder with {SESSION_FILE}, no .mcap file)"
        )
    return InfoReport(p, sessions)


def _try_session(d: Path) -> tuple[dict[str, Any] | None, str]:
    if not (d / SESSION_FILE).exists():
        return None, ""
    try:
        return load_session(d), ""
    except RecordingError as err:
        return None, str(err)


def _fmt_rate(r: float) -> str:
    if math.isnan(r):
        return "-"
    return f"{r:.0f} Hz" if r >= 10 else f"{r:.2f} Hz"


def _fmt_size(n: int) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n} B"


def format_info(report: InfoReport) -> str:
    """The text ``rig info`` prints."""
    lines: list[str] = []
    for s in report.sessions:
        if s.session is not None:
            doc = s.session
            proto = doc.get("protocol", {})
            rig = doc.get("rig", {}).get("rig", {}).get("name", "?")
            lines.append(
                f"session {s.path}: protocol {proto.get('name', '?')}, object {doc.get('object', '?')}, "
                f"seed {doc.get('seed', '?')}, rig {rig!r}, recorded with rig "
                f"{doc.get('software', {}).get('rig', '?')}, "
                f"created {doc.get('created', '?')}"
            )
        else:
            lines.append(f"folder {s.path}" + (f" (session.yaml: {s.error})" if s.error else ""))
        for e in s.episodes:
            head = f"  {e.path.name}: {e.state.upper() if e.state not in (COMPLETE,) else e.state}"
            head += (
                f", {e.steps} steps, {e.duration_s:.1f} s, {e.messages} messages, {_fmt_size(e.size_bytes)}"
            )
            if e.reason:
                head += f"; reason: {e.reason}"
            if e.flags:
                head += f"; flags: {', '.join(e.flags)}"
            if e.underfilled_steps:
                head += f"; {e.underfilled_steps} step(s) with an under-filled wrench window"
            if e.tail_missing:
                lost = ", ".join(f"{t} {n}" for t, n in sorted(e.tail_missing.items()))
                head += f"; lost at the stop (never arrived): {lost}"
            if e.refused:
                head += (
                    f"; refused (bad envelope): {', '.join(f'{t} {n}' for t, n in sorted(e.refused.items()))}"
                )
            lines.append(head)
            if e.error:
                lines.append(f"    error: {e.error}")
            if e.recovered and e.scan is not None:
                sc = e.scan
                lines.append(
                    f"    recovered {sc.messages} messages from {_fmt_size(sc.bytes_ok)} of "
                    f"{_fmt_size(sc.size)} (lost tail {_fmt_size(sc.chunks_lost_bytes)}): "
                    f"{sc.stop_reason or 'read to the end'}; `recover` writes an indexed copy"
                )
            for c in e.channels:
                extra = ""
                if c.missing is not None:
                    extra += f", gaps {c.missing}"
                if c.lost_before_samples:
                    total = c.lost_before_total or c.lost_before_samples
                    extra += f", sensor-lost samples {total} (in {c.lost_before_samples} gap(s))"
                if c.publishers and c.publishers > 1:
                    extra += f", {c.publishers} PUBLISHERS"
                if c.time_steps_ns is not None:
                    lo, hi = (v / 1e6 for v in c.time_steps_ns)
                    extra += f", device time steps {lo:.2f}-{hi:.2f} ms"
                    if c.count_steps_ns is not None and c.count_steps_ns != c.time_steps_ns:
                        lo, hi = (v / 1e6 for v in c.count_steps_ns)
                        extra += f" ({lo:.2f}-{hi:.2f} ms per sample count)"
                if c.stamp_lag_ns is not None:
                    lo, hi = (v / 1e6 for v in c.stamp_lag_ns)
                    extra += f", stamp lag {lo:.2f}-{hi:.2f} ms"
                if c.clock_drift_ppm is not None:
                    extra += f", clock drift {c.clock_drift_ppm:+.0f} ppm"
                if c.bytes is not None:
                    extra += f", {_fmt_size(c.bytes)}"
                rate = _fmt_rate(c.rate_hz)
                lines.append(f"    {c.topic:<16s} {c.schema:<34s} {c.count:>8d} msgs  {rate:>9s}{extra}")
    eps = report.episodes
    by_state: dict[str, int] = {}
    for e in eps:
        by_state[e.state] = by_state.get(e.state, 0) + 1
    states = ", ".join(f"{n} {st}" for st, n in sorted(by_state.items()))
    total_steps = sum(e.steps for e in eps if e.state in (COMPLETE, ABORTED))
    lines.append(f"{len(eps)} file(s): {states}; {total_steps} steps in closed episodes")
    aborted = [e for e in eps if e.state == ABORTED]
    for e in aborted:
        lines.append(f"  aborted: {e.path.name}: {e.reason}")
    gappy = [e for e in eps if "wrench_gaps" in e.flags]
    if gappy:
        lines.append(f"  wrench gaps in: {', '.join(e.path.name for e in gappy)}")
    jumpy = [e for e in eps if any(c.time_jumps for c in e.channels)]
    if jumpy:
        lines.append(
            "  device time stepped more than 3 mean periods between consecutive wrench samples, more than "
            "samples lost at the sensor explain (a jump of the F/T node's clock mapping; with a polled "
            "sensor, its host times) in: " + ", ".join(e.path.name for e in jumpy)
        )
    lossy = [e for e in eps if any(c.lost_before_samples for c in e.channels)]
    if lossy:
        total = sum(c.lost_before_total or c.lost_before_samples or 0 for e in lossy for c in e.channels)
        lines.append(
            f"  {total} wrench sample(s) lost before they reached the F/T node (the sensor's sample counter "
            "skips: lost at the sensor or on its UDP link; the device time steps over them, not a clock "
            "jump) in: " + ", ".join(e.path.name for e in lossy)
        )
    ahead = [
        e for e in eps if any(c.stamp_lag_ns and c.stamp_lag_ns[0] < -STAMP_AHEAD_NS for c in e.channels)
    ]
    if ahead:
        lines.append(
            f"  wrench samples or arm states stamped more than {STAMP_AHEAD_NS / 1e6:g} ms after they "
            "reached the recorder (a device clock mapping ran ahead of the host's: a stepped clock?) in: "
            + ", ".join(e.path.name for e in ahead)
        )
    thin = [e for e in eps if e.underfilled_steps]
    if thin:
        lines.append(
            f"  under-filled wrench windows: {sum(e.underfilled_steps for e in thin)} step(s) in "
            f"{', '.join(e.path.name for e in thin)} (training leaves them out)"
        )
    tails = [e for e in eps if e.tail_missing]
    if tails:
        lines.append(
            f"  lost at the stop: {sum(sum(e.tail_missing.values()) for e in tails)} message(s) in "
            f"{', '.join(e.path.name for e in tails)}"
        )
    refused = [e for e in eps if e.refused]
    if refused:
        lines.append(
            f"  refused bus messages: {sum(sum(e.refused.values()) for e in refused)} in "
            f"{', '.join(e.path.name for e in refused)}"
        )
    return "\n".join(lines)


# --- recovery ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RecoveryResult:
    source: Path
    output: Path
    messages: int
    channels: int
    metadata_records: int
    bytes_ok: int
    size: int
    stop_reason: str


def recovered_path(path: Path) -> Path:
    """``episode_0003.mcap`` -> ``episode_0003.recovered.mcap`` (same folder)."""
    return path.with_name(
        path.name[: -len(".mcap")] + RECOVERED_SUFFIX
        if path.suffix == ".mcap"
        else path.name + RECOVERED_SUFFIX
    )


def recover(path: str | Path, out: str | Path | None = None) -> RecoveryResult:
    """Rewrite an unfinished episode into a complete, indexed MCAP file (default: ``<name>.recovered.mcap``
    next to it), with every message of every closed chunk, the original schemas, channels and metadata,
    plus a ``recovery`` metadata record. The original is never modified; an existing output is never
    overwritten. A complete file is refused (nothing to recover)."""
    src = Path(path)
    ep = read_episode(src)
    if ep.complete:
        raise RecordingError(f"{src} is complete (it has its footer and index); there is nothing to recover")
    dst = Path(out) if out is not None else recovered_path(src)
    if dst.exists():
        raise RecordingError(f"{dst} already exists; delete it to recover {src.name} again")
    tmp = dst.with_name(dst.name + ".tmp")
    result = ScanResult()
    n_msgs = n_meta = 0
    schema_map: dict[int, int] = {}
    channel_map: dict[int, int] = {}
    with open(tmp, "wb") as f:
        w = McapChunkWriter(f)
        w.start(profile=PROFILE, library="rig recover")
        for rec in _scan(src, result):
            if isinstance(rec, Schema):
                schema_map[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel):
                channel_map[rec.id] = w.register_channel(
                    rec.topic, rec.message_encoding, schema_map.get(rec.schema_id, 0), dict(rec.metadata)
                )
            elif isinstance(rec, Message):
                cid = channel_map.get(rec.channel_id)
                if cid is None:
                    raise RecordingError(
                        f"{src}: message on channel {rec.channel_id} before its channel record"
                    )
                w.add_message(cid, rec.log_time, rec.data, rec.publish_time, rec.sequence)
                n_msgs += 1
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, dict(rec.metadata))
                n_meta += 1
        w.add_metadata(
            META_RECOVERY,
            {
                "source": src.name,
                "source_bytes": str(result.size),
                "bytes_recovered": str(result.bytes_ok),
                "messages": str(n_msgs),
                "stop_reason": result.stop_reason,
                "recovered_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            },
        )
        w.finish()
        f.flush()
        os.fsync(f.fileno())
    try:
        os.link(tmp, dst)  # never overwrites
    except FileExistsError:
        os.unlink(tmp)
        raise RecordingError(f"{dst} appeared while recovering; kept it, discarded the new copy") from None
    os.unlink(tmp)
    return RecoveryResult(
        src, dst, n_msgs, len(channel_map), n_meta, result.bytes_ok, result.size, result.stop_reason
    )


# --- nominal scans ---------------------------------------------------------------------------------------
def nominal_sha256(path: str | Path) -> str:
    """The content hash of a nominal_scan episode: SHA-256 (hex) of the CDR bytes of its last ``/nominal``
    message, the merged cloud its normalization was computed from. The same for any copy of the file,
    different for every scan (the cloud's header carries its time). A contact session records it
    (``nominal_sha256``) so training uses exactly the nominal shape its steps were normalized by."""
    ep = read_episode(path)
    data = None
    for msg in ep.messages([TOPIC_NOMINAL]):
        data = msg.data
    if data is None:
        raise RecordingError(
            f"{ep.path}: no {TOPIC_NOMINAL} cloud; it is not a finished nominal_scan episode "
            "(re-run `rig collect --protocol nominal_scan`)"
        )
    return hashlib.sha256(data).hexdigest()


# --- resume ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ResumePlan:
    """Where a resumed session continues: ``next_index``, the complete episodes found, and the unfinished
    files that were (or, with ``set_aside=False``, would be) renamed ``*.interrupted.mcap``."""

    next_index: int
    complete: tuple[int, ...]
    set_aside: tuple[tuple[Path, Path], ...]


def interrupted_name(path: Path) -> Path:
    """A free name ``episode_NNNN.interrupted.mcap`` (then ``-2``, ``-3``, ...) next to ``path``."""
    stem = path.name[: -len(".mcap")]
    n = 1
    while True:
        cand = path.with_name(f"{stem}.interrupted.mcap" if n == 1 else f"{stem}.interrupted-{n}.mcap")
        if not cand.exists():
            return cand
        n += 1


def _rename_no_clobber(src: Path, dst: Path) -> None:
    os.link(src, dst)  # fails if dst exists: nothing is ever overwritten
    os.unlink(src)


def resume_plan(session_dir: str | Path, *, set_aside: bool = True) -> ResumePlan:
    """Plan (and with ``set_aside`` carry out) the continuation of a session; see
    :func:`next_episode_index`."""
    d = Path(session_dir)
    load_session(d)
    complete, unfinished = [], []
    for idx, path in episode_files(d).items():
        state = episode_state(path)
        (unfinished if state in (UNFINISHED, UNREADABLE) else complete).append((idx, path))
    next_index = max((i for i, _ in complete), default=-1) + 1
    moves: list[tuple[Path, Path]] = []
    for _idx, path in unfinished:
        dst = interrupted_name(path)
        if set_aside:
            try:
                _rename_no_clobber(path, dst)
            except OSError as err:
                raise RecordingError(f"cannot set aside the unfinished {path} as {dst.name}: {err}") from err
        moves.append((path, dst))
    return ResumePlan(next_index, tuple(i for i, _ in complete), tuple(moves))


def next_episode_index(session_dir: str | Path, *, set_aside: bool = True) -> int:
    """The index ``rig collect --resume`` continues at: one past the highest complete (or aborted, i.e.
    cleanly closed) episode. Unfinished ``episode_NNNN.mcap`` files are renamed
    ``episode_NNNN.interrupted.mcap`` (never deleted or overwritten) unless ``set_aside`` is false, so the
    index is free to record again. Raises :class:`RecordingError` for a folder that is not a session."""
    return resume_plan(session_dir, set_aside=set_aside).next_index


__all__ = [
    "ABORTED",
    "CLOSED",
    "COMPLETE",
    "INTERRUPTED",
    "META_EPISODE",
    "RECOVERED",
    "UNFINISHED",
    "UNREADABLE",
    "ChannelInfo",
    "ChannelSummary",
    "Episode",
    "EpisodeInfo",
    "InfoReport",
    "RecordedMessage",
    "RecoveryResult",
    "ResumePlan",
    "ScanResult",
    "SessionInfo",
    "episode_info",
    "episode_state",
    "find_nominal",
    "format_info",
    "info",
    "interrupted_name",
    "iter_steps",
    "next_episode_index",
    "nominal_scans",
    "nominal_sha256",
    "read_episode",
    "recover",
    "recovered_path",
    "resume_plan",
]


# ------------------------------------------------------------------------------------------------------------
# Nominal scans in a recordings folder (rig collect and rig estimate find them)
# ------------------------------------------------------------------------------------------------------------


def nominal_scans(out_dir: Path, object_id: str) -> list[Path]:
    """The complete nominal_scan episodes of ``object_id`` in the sessions of ``out_dir``, oldest first (by
    the session's ``created`` time, then by episode index). Aborted, unfinished or unreadable scans are
    never among them."""
    from rig.contract import COMPLETE, episode_files, session_protocol

    if not out_dir.is_dir():
        return []
    found = []
    for meta in out_dir.glob("*/session.yaml"):
        try:
            info = yaml.safe_load(meta.read_text()) or {}
        except yaml.YAMLError:
            continue
        if session_protocol(info) == "nominal_scan" and info.get("object") == object_id:
            for index, ep in episode_files(meta.parent).items():
                if episode_state(ep) == COMPLETE:
                    found.append((str(info.get("created", "")), str(meta.parent), index, ep))
    return [ep for *_key, ep in sorted(found)]


def find_nominal(out_dir: Path, object_id: str) -> Path | None:
    """The newest complete nominal_scan episode of ``object_id`` under ``out_dir`` (:func:`nominal_scans`):
    an aborted newer scan never hides an older complete one."""
    scans = nominal_scans(out_dir, object_id)
    return scans[-1] if scans else None
