"""The Zenoh bus: sessions from the rig config, key expressions, streams, commands and liveliness.

Keys (``<rig>`` is ``rig.name`` from the config)::

    rig/<rig>/<device>/<stream>     data streams, e.g. rig/sim/ft/wrench, rig/sim/arm/state
    rig/<rig>/<device>/<command>    command queryables, e.g. rig/sim/arm/move, rig/sim/ft/bias
    rig/<rig>/alive/<device>        liveliness tokens, one per running device node
    rig/<rig>/<device>/sequences    every node: its streams' last sequence numbers (the stop handshake)
    rig/<rig>/<device>/owner        every node of a device host: which process serves it (ProcessInfo)
    rig/<rig>/<arm>/claim           the arm node: claim the commanding role (one commander per rig)
    rig/<rig>/commander/<id>        liveliness token of the process that holds the commanding role

Sessions are peers with multicast and gossip scouting off: a process finds the others only through the
endpoints the config lists. A device host (``rig up --host NAME``) listens on its host's endpoints and
connects to every other host's; a tool with no host of its own (``rig devices``, ``rig collect``) listens on
an ephemeral loopback port and connects to every host. With ``zenoh.tls`` set, every link is mutual TLS;
with ``zenoh.access_control`` only the listed hosts may command the arm (see docs/lab_network.md).

Every published message has an *envelope*: the Zenoh attachment packs ``(sequence, device_time_ns)`` as two
little-endian uint64. The payload is the message's CDR bytes, exactly what the recorder writes to MCAP
(sequence -> MCAP ``sequence``, device time -> ``publish_time``, arrival -> ``log_time``).
Streams are
published RELIABLE (no loss on the wire) with congestion control DROP: a slow or stuck subscriber, on any
host, loses samples on its own link only (its sequence numbers count them as gaps) and never delays the
publisher, the device's own loops or the other subscribers. With BLOCK, one stuck reader on a read-only host
held the device host's publisher for Zenoh's 5 s ``wait_before_close`` and starved every other host
(issue 14). Each link's data queue holds :data:`DATA_QUEUE_BATCHES` batches, so a reader that stalls
briefly loses nothing. Clouds (:data:`BULK_TYPES`) go at a lower priority with BLOCK, in their own queue
behind the small streams: a stuck reader can delay clouds (for up to Zenoh's 5 s, after which its link is
closed), never the wrench and arm state. Commands and their replies (queries) keep Zenoh's default, BLOCK.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import struct
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from rig.cdr import decode, encode, schema_of
from rig.config import RigConfig
from rig.errors import BusError, BusTimeoutError, LinkLostError, MessageError
from rig.messages import (
    REPLY_CODES,
    CommandReply,
    OwnerRequest,
    PointCloud2,
    ProcessInfo,
    SequencesRequest,
    StreamSequence,
    StreamSequences,
    Time,
)

ENVELOPE = struct.Struct("<QQ")
#: Every device node serves ``rig/<rig>/<device>/sequences``: its streams' last sequence numbers.
SEQUENCES_COMMAND = "sequences"
#: Every device host serves ``rig/<rig>/<device>/owner`` for its devices: which process serves them.
OWNER_COMMAND = "owner"
#: The arm node serves ``rig/<rig>/<arm>/claim``: the commanding role of the rig (one commander at a time).
CLAIM_COMMAND = "claim"
#: Key segments that are not device names (``rig/<rig>/alive/...``, ``rig/<rig>/commander/...``).
RESERVED_NAMES = ("alive", "commander")
_LOOPBACK_EPHEMERAL = "tcp/127.0.0.1:0"


#: Key chunks under ``rig/<rig>/`` that carry derived data, not device streams (no device may be named so;
#: rig/config.py refuses it): the steps of the collecting process and the live estimates.
DERIVED_STEPS = "steps"
DERIVED_ESTIMATE = "estimate"


class Keys:
    """Key expressions of one rig."""

    def __init__(self, rig: str) -> None:
        self.rig = rig
        self.prefix = f"rig/{rig}"

    def stream(self, device: str, stream: str) -> str:
        return f"{self.prefix}/{device}/{stream}"

    def command(self, device: str, command: str) -> str:
        return f"{self.prefix}/{device}/{command}"

    def alive(self, device: str) -> str:
        return f"{self.prefix}/alive/{device}"

    def commander(self, token_id: str) -> str:
        """The liveliness token of a process holding the commanding role."""
        return f"{self.prefix}/commander/{token_id}"

    @property
    def all_commanders(self) -> str:
        return f"{self.prefix}/commander/*"

    @property
    def all_alive(self) -> str:
        return f"{self.prefix}/alive/*"

    @property
    def everything(self) -> str:
        return f"{self.prefix}/**"

    @property
    def steps(self) -> str:
        """The collecting process's ``StepRecord`` of every step (``rig collect``), for ``rig estimate``."""
        return f"{self.prefix}/{DERIVED_STEPS}"

    def estimate(self, name: str) -> str:
        """A live estimate stream (``rig collect --live``, ``rig estimate``): ``rig/<rig>/estimate/<n>``."""
        return f"{self.prefix}/{DERIVED_ESTIMATE}/{name}"

    @property
    def all_estimates(self) -> str:
        return f"{self.prefix}/{DERIVED_ESTIMATE}/**"

    def is_derived(self, key: str) -> bool:
        """Whether ``key`` carries what a process derived from the recording (steps, estimates), not a
        device's stream: the recorder writes those itself as derived channels and does not copy them."""
        rest = key[len(self.prefix) + 1 :] if key.startswith(self.prefix + "/") else ""
        return rest == DERIVED_STEPS or rest.startswith(DERIVED_ESTIMATE + "/")

    def device_of_alive(self, key: str) -> str:
        return key.rsplit("/", 1)[-1]


# --- sessions ---------------------------------------------------------------------------------------
#: Message types too big for DROP (a 38 MB cloud is hundreds of fragments; DROP would lose whole clouds to a
#: healthy reader): sent at priority DATA_LOW, in their own queue behind the small streams, with BLOCK.
BULK_TYPES: frozenset[type] = frozenset({PointCloud2})

#: Batches (of up to 64 KiB) each link queues for the DATA priority before DROP drops (Zenoh's default 2; 16
#: is the most Zenoh 1.10 accepts):
#: about 1 MiB, a second of every stream of the sim rig, so a reader that stalls briefly loses nothing.
DATA_QUEUE_BATCHES = 16


def session_config(
    cfg: RigConfig,
    host: str | None = None,
    *,
    listen: Iterable[str] | None = None,
    connect: Iterable[str] | None = None,
) -> dict[str, Any]:
    """The Zenoh configuration (as a dict) for a process of this rig.

    ``host``: the rig host this process runs as (listens on its endpoints, connects to the others).
    ``None``: a tool without endpoints of its own (ephemeral loopback listener, connects to all hosts).
    ``listen``/``connect`` replace the computed endpoints (tests use them for free ports).
    """
    if host is not None and host not in cfg.hosts:
        raise BusError(f"host {host!r} is not in the rig config; hosts: {', '.join(cfg.hosts)}")
    own = list(cfg.hosts[host].listen) if host is not None else [_ephemeral_for(cfg)]
    others = [ep for name, h in cfg.hosts.items() if name != host for ep in h.listen]
    z = cfg.zenoh
    conf: dict[str, Any] = {
        "mode": z.mode,
        "listen": {"endpoints": list(listen) if listen is not None else own},
        "connect": {"endpoints": list(connect) if connect is not None else others},
        "scouting": {
            "multicast": {"enabled": z.multicast_scouting},
            "gossip": {"enabled": z.gossip_scouting},
        },
        "transport": {
            "link": {"tx": {"queue": {"size": {"data": DATA_QUEUE_BATCHES}}}},
            "shared_memory": {
                "enabled": z.shared_memory,
                "transport_optimization": {"pool_size": z.shm_pool_mib * 1024 * 1024},
            },
        },
    }
    if z.tls is not None:
        from rig.zenoh_security import acl_fragment, tls_fragment, validate_tls_files

        ca, cert, key = tls_files(cfg, host)
        fields = {
            "root_ca": "zenoh.tls.root_ca",
            "certificate": "zenoh.tls.certificate",
            "private_key": "zenoh.tls.private_key",
        }
        validate_tls_files(ca, cert, key, fields=fields)
        _merge(conf, tls_fragment(ca, cert, key))
        if z.access_control is not None and z.access_control.enabled:
            names = {n: h.certificate_name or n for n, h in cfg.hosts.items()}
            host_devices: dict[str, list[str]] = {cn: [] for cn in names.values()}
            for dev_name, dev in cfg.devices.items():
                host_devices[names[dev.host]].append(dev_name)
            if cfg.sim_host is not None:  # only the host that runs the sim world writes rig/<rig>/sim/**
                host_devices[names[cfg.sim_host]].append("sim")
            arms = [n for n, d in cfg.devices.items() if d.kind == "arm"]  # type: ignore[attr-defined]
            _merge(
                conf,
                acl_fragment(
                    cfg.rig.name,
                    list(z.access_control.command_hosts),
                    list(names.values()),
                    host_devices=host_devices,
                    protected_devices=arms or ("arm",),
                ),
            )
    return conf


def tls_files(cfg: RigConfig, host: str | None) -> tuple[Path, Path, Path]:
    """The TLS files this process uses: the config's, or ``<ca dir>/<certificate name>.pem/.key`` of the
    host (``host``, else ``$RIG_HOST``) as ``rig bus certs`` writes them: one lab.yaml serves every host."""
    tls = cfg.zenoh.tls
    if tls is None:
        raise BusError("zenoh.tls is not configured")
    if tls.certificate is not None and tls.private_key is not None:
        return tls.root_ca, tls.certificate, tls.private_key
    who = host or os.environ.get("RIG_HOST")
    if who is None or who not in cfg.hosts:
        raise BusError(
            f"{cfg.source}: zenoh.tls names no certificate, so rig must know which host this is: "
            f"pass --host or set RIG_HOST to one of {', '.join(cfg.hosts)}"
        )
    cn = cfg.hosts[who].certificate_name or who
    return tls.root_ca, tls.root_ca.parent / f"{cn}.pem", tls.root_ca.parent / f"{cn}.key"


def _ephemeral_for(cfg: RigConfig) -> str:
    proto = "tls" if cfg.zenoh.tls is not None else "tcp"
    return _LOOPBACK_EPHEMERAL.replace("tcp", proto, 1)


def _merge(into: dict, extra: dict) -> None:
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(into.get(k), dict):
            _merge(into[k], v)
        else:
            into[k] = v


def open_session(
    cfg: RigConfig,
    host: str | None = None,
    *,
    listen: Iterable[str] | None = None,
    connect: Iterable[str] | None = None,
) -> zenoh.Session:
    """Open a Zenoh session for this rig (see :func:`session_config`)."""
    conf = session_config(cfg, host, listen=listen, connect=connect)
    return open_raw_session(conf)


def tool_host(cfg: RigConfig, host: str | None = None) -> str | None:
    """The rig host a tool (``rig collect``, ``rig devices``) runs on: ``host`` (``--host``), else
    ``$RIG_HOST``, else None (a tool of a single-machine rig). A name the config does not know is an error."""
    who = host or os.environ.get("RIG_HOST") or None
    if who is not None and who not in cfg.hosts:
        origin = "--host" if host else "RIG_HOST"
        raise BusError(
            f"{origin} {who!r} is not a host of {cfg.source or 'the rig config'}: {', '.join(cfg.hosts)}"
        )
    return who


def tool_session_config(cfg: RigConfig, host: str | None = None) -> dict[str, Any]:
    """The Zenoh configuration of a tool on rig host ``host`` (see :func:`tool_host`), with that host's
    certificate.

    A host that runs no device (the workstation of a lab) listens on its own ``listen:`` endpoints, where
    the other hosts dial in, and dials them. A host whose devices ``rig up`` serves already holds those
    endpoints, so the tool listens on an ephemeral loopback port and dials every host, its own included.
    Without a host: an ephemeral loopback listener that dials every host (a single-machine rig)."""
    who = tool_host(cfg, host)
    if who is None:
        return session_config(cfg)
    if any(d.host == who for d in cfg.devices.values()):
        everyone = [ep for h in cfg.hosts.values() for ep in h.listen]
        return session_config(cfg, who, listen=[_ephemeral_for(cfg)], connect=everyone)
    return session_config(cfg, who)


def open_tool_session(
    cfg: RigConfig,
    host: str | None = None,
    *,
    extra_listen: Iterable[str] = (),
    extra_connect: Iterable[str] = (),
) -> zenoh.Session:
    """Open the session of a tool on rig host ``host`` (:func:`tool_session_config`).

    ``extra_listen`` / ``extra_connect``: endpoints added to the computed ones, for two tools on one
    machine that must reach each other (``rig estimate --listen E`` and ``rig collect --connect E``): Zenoh
    peers do not route between two peers that are linked only through a third (the device host)."""
    conf = tool_session_config(cfg, host)
    conf["listen"]["endpoints"] = [*conf["listen"]["endpoints"], *extra_listen]
    conf["connect"]["endpoints"] = [*conf["connect"]["endpoints"], *extra_connect]
    return open_raw_session(conf)


def open_raw_session(conf: dict[str, Any]) -> zenoh.Session:
    """Open a session from a config dict, turning Zenoh's errors into :class:`BusError`."""
    try:
        return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    except zenoh.ZError as err:
        endpoints = conf.get("listen", {}).get("endpoints")
        raise BusError(
            f"cannot open a Zenoh session (listen {endpoints}): {err}; is another process already using "
            f"that port? (`rig devices` shows who is up)"
        ) from err


# --- streams ------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class RawMessage:
    """One received message: the payload bytes as published and its envelope."""

    key: str
    payload: bytes
    schema: str
    sequence: int
    device_time_ns: int
    recv_time_ns: int
    #: The publishing entity (``<zenoh id>/<entity id>``) when the publisher said (rig's publishers do), or
    #: "": two sources on one stream are two publishers (another rig's devices on the same keys).
    source: str = ""

    def decode(self, msg_type: type) -> Any:
        expected = schema_of(msg_type).zenoh_schema
        if self.schema and self.schema != expected:
            raise MessageError(f"{self.key}: carries {self.schema!r}, not {expected!r}")
        return decode(msg_type, self.payload)


def _encoding_for(msg_type: type) -> zenoh.Encoding:
    return zenoh.Encoding.APPLICATION_CDR.with_schema(schema_of(msg_type).zenoh_schema)


def _schema_from_encoding(enc: zenoh.Encoding) -> str:
    text = str(enc)
    _, sep, schema = text.partition(";")
    return schema if sep else ""


class StreamPublisher:
    """Publishes one stream of one message type with a sequence-numbered envelope.

    ``reliable=True`` (the default, for everything recorded) uses RELIABLE + DROP (see the module
    docstring: a stuck reader loses samples on its own link, nobody else waits for it); ``reliable=False``
    leaves the reliability to Zenoh's default.
    """

    def __init__(self, session: zenoh.Session, key: str, msg_type: type, *, reliable: bool = True) -> None:
        self.key = key
        self.msg_type = msg_type
        self.schema = schema_of(msg_type)
        self.sequence = 0
        self._lock = threading.Lock()
        kwargs: dict[str, Any] = {"encoding": _encoding_for(msg_type)}
        if reliable:
            kwargs["reliability"] = zenoh.Reliability.RELIABLE
        if msg_type in BULK_TYPES:
            kwargs["priority"] = zenoh.Priority.DATA_LOW
            kwargs["congestion_control"] = zenoh.CongestionControl.BLOCK
        else:
            kwargs["congestion_control"] = zenoh.CongestionControl.DROP
        self._pub = session.declare_publisher(key, **kwargs)
        self._id = self._pub.id  # names this publisher in every sample (SourceInfo), so a second is seen
        self.source = f"{self._id.zid}/{self._id.eid}"
        self._closed = False

    def publish(self, msg: Any, device_time_ns: int | None = None) -> int:
        """Encode and publish ``msg``; returns its sequence number (1, 2, ...)."""
        if not isinstance(msg, self.msg_type):
            raise MessageError(f"{self.key} publishes {self.msg_type.__name__}, got {type(msg).__name__}")
        return self.publish_bytes(encode(msg), device_time_ns)

    @property
    def last_sequence(self) -> int:
        """The sequence number of the last message this publisher has handed to Zenoh (0: none yet)."""
        with self._lock:
            return self.sequence

    def publish_bytes(self, payload: bytes, device_time_ns: int | None = None) -> int:
        """Publish already-encoded CDR bytes of this stream's type; returns the sequence number."""
        if self._closed:
            raise BusError(f"publisher {self.key} is closed")
        with self._lock:
            self.sequence += 1
            seq = self.sequence
            stamp = time.time_ns() if device_time_ns is None else device_time_ns
            self._pub.put(
                payload, attachment=ENVELOPE.pack(seq, stamp), source_info=zenoh.SourceInfo(self._id, seq)
            )
        return seq

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._pub.undeclare()


def raw_message(sample: zenoh.Sample) -> RawMessage:
    """Unpack a Zenoh sample into a :class:`RawMessage` (envelope read from the attachment)."""
    recv = time.time_ns()
    att = sample.attachment
    if att is not None:
        raw_att = att.to_bytes()
        if len(raw_att) != ENVELOPE.size:
            raise MessageError(f"{sample.key_expr}: attachment of {len(raw_att)} bytes is not a rig envelope")
        seq, stamp = ENVELOPE.unpack(raw_att)
    else:
        seq, stamp = 0, recv
    si = sample.source_info
    source = "" if si is None else f"{si.source_id.zid}/{si.source_id.eid}"
    return RawMessage(
        str(sample.key_expr),
        sample.payload.to_bytes(),
        _schema_from_encoding(sample.encoding),
        seq,
        stamp,
        recv,
        source,
    )


#: Called with (key, reason, receive time ns) for a message :func:`subscribe` refused.
RefusedCallback = Callable[[str, str, int], None]


def _log_refused(key: str, reason: str, recv_ns: int) -> None:
    logging.getLogger("rig.bus").warning("refused a message on %s: %s", key, reason)


def subscribe(
    session: zenoh.Session,
    key: str,
    callback: Callable[[RawMessage], None],
    *,
    on_refused: RefusedCallback | None = None,
) -> zenoh.Subscriber:
    """Subscribe to ``key`` (may contain wildcards). ``callback`` runs on a Zenoh thread: keep it short
    (enqueue, don't do I/O).

    A message the bus layer refuses (its attachment is not a rig envelope) never reaches ``callback``: it
    goes to ``on_refused(key, reason, recv_ns)`` (the recorder counts them per episode), by default a
    one-line warning on the ``rig.bus`` logger. Exceptions in the callback itself are printed with their
    traceback, never lost silently."""
    refused = on_refused or _log_refused

    def handler(sample: zenoh.Sample) -> None:
        try:
            raw = raw_message(sample)
        except MessageError as err:  # a bad envelope: counted by whoever cares, never a traceback
            refused(str(sample.key_expr), str(err), time.time_ns())
            return
        try:
            callback(raw)
        except Exception as err:  # a callback must not kill Zenoh's thread; report it
            import traceback

            traceback.print_exception(err)

    return session.declare_subscriber(key, handler)


# --- commands -----------------------------------------------------------------------------------------
def reply(request_id: int, code: str = "OK", message: str = "", **fields: Any) -> CommandReply:
    """Build a :class:`CommandReply` with a named code (OK, REFUSED, ERROR, TIMEOUT)."""
    return CommandReply(request_id=request_id, code=REPLY_CODES[code], message=message, **fields)


def serve_command(
    session: zenoh.Session,
    key: str,
    request_type: type,
    handler: Callable[[Any], CommandReply],
) -> zenoh.Queryable:
    """Serve a command: decode the request, call ``handler``, reply with its :class:`CommandReply`.

    A handler that raises produces an ERROR reply naming the exception, so the caller always learns why.
    """
    encoding = _encoding_for(CommandReply)

    def on_query(query: zenoh.Query) -> None:
        request_id = 0
        try:
            if query.payload is None:
                raise MessageError(f"{key}: query carries no {request_type.__name__} payload")
            request = decode(request_type, query.payload.to_bytes())
            request_id = getattr(request, "request_id", 0)
            answer = handler(request)
        except TimeoutError as err:
            answer = reply(request_id, "TIMEOUT", f"{type(err).__name__}: {err}")
        except Exception as err:
            answer = reply(request_id, "ERROR", f"{type(err).__name__}: {err}")
        query.reply(key, encode(answer), encoding=encoding)
        query.drop()  # finalize now: a frame kept alive by a traceback must not stall the caller

    return session.declare_queryable(key, on_query)


def serve_sequences(
    session: zenoh.Session, keys: Keys, device: str, publishers: Iterable[StreamPublisher]
) -> zenoh.Queryable:
    """Serve the stop handshake of one device node: ``rig/<rig>/<device>/sequences`` answers a
    :class:`SequencesRequest` with every publisher's key and last sequence number."""
    key = keys.command(device, SEQUENCES_COMMAND)
    pubs = list(publishers)
    encoding = _encoding_for(StreamSequences)

    def on_query(query: zenoh.Query) -> None:
        request_id = 0
        if query.payload is not None:
            try:
                request_id = decode(SequencesRequest, query.payload.to_bytes()).request_id
            except MessageError:
                request_id = 0
        now = time.time_ns()
        answer = StreamSequences(
            request_id,
            Time.from_ns(now),
            [StreamSequence(p.key, p.last_sequence) for p in pubs],
        )
        query.reply(key, encode(answer), encoding=encoding)
        query.drop()

    return session.declare_queryable(key, on_query)


def serve_owner(session: zenoh.Session, keys: Keys, device: str, info: ProcessInfo) -> zenoh.Queryable:
    """Serve ``rig/<rig>/<device>/owner``: which process serves ``device`` (answers an OwnerRequest)."""
    key = keys.command(device, OWNER_COMMAND)
    encoding = _encoding_for(ProcessInfo)

    def on_query(query: zenoh.Query) -> None:
        request_id = 0
        if query.payload is not None:
            try:
                request_id = decode(OwnerRequest, query.payload.to_bytes()).request_id
            except MessageError:
                request_id = 0
        answer = dataclasses.replace(info, request_id=request_id)
        query.reply(key, encode(answer), encoding=encoding)
        query.drop()

    return session.declare_queryable(key, on_query)


def _ask_all_devices(
    session: zenoh.Session, keys: Keys, command: str, request: Any, answer_type: type, timeout_s: float
) -> Iterator[tuple[str, Any]]:
    """One wildcard query of ``command`` to every device of the rig: ``(device, decoded answer)`` for each
    device that answered within ``timeout_s`` with an ``answer_type`` (other replies are skipped)."""
    replies = session.get(
        keys.command("*", command),
        payload=encode(request),
        encoding=_encoding_for(type(request)),
        timeout=timeout_s,
        target=zenoh.QueryTarget.ALL,
    )
    for r in replies:
        if r.ok is None:
            continue
        try:
            answer = decode(answer_type, r.ok.payload.to_bytes())
        except MessageError:
            continue
        yield str(r.ok.key_expr)[len(keys.prefix) + 1 :].split("/", 1)[0], answer


def device_owners(session: zenoh.Session, keys: Keys, timeout_s: float = 2.0) -> dict[str, ProcessInfo]:
    """Which process serves each device of the rig that answers (``{device: ProcessInfo}``)."""
    request = OwnerRequest(next_request_id())
    return dict(_ask_all_devices(session, keys, OWNER_COMMAND, request, ProcessInfo, timeout_s))


def describe_owners(owners: dict[str, ProcessInfo]) -> str:
    """``arm, ft, scanner, sim: rig up (pid 4321 on host ws, ...)``, one entry per process."""
    by_process: dict[tuple[str, int, int], list[str]] = {}
    infos: dict[tuple[str, int, int], ProcessInfo] = {}
    for device, info in sorted(owners.items()):
        k = (info.hostname, info.pid, info.started.to_ns())
        by_process.setdefault(k, []).append(device)
        infos[k] = info
    return "; ".join(f"{', '.join(devs)}: {infos[k].describe()}" for k, devs in by_process.items())


def last_sequences(session: zenoh.Session, keys: Keys, timeout_s: float = 2.0) -> dict[str, int]:
    """The stop handshake's first half: ask every device node of the rig (one wildcard query) for the last
    sequence number each of its streams published. Returns ``{bus key: sequence}``; a node that does not
    answer within ``timeout_s`` (gone, or a device host of an older rig) is simply absent."""
    request = SequencesRequest(next_request_id())
    out: dict[str, int] = {}
    for _device, answer in _ask_all_devices(
        session, keys, SEQUENCES_COMMAND, request, StreamSequences, timeout_s
    ):
        for st in answer.streams:
            out[st.key] = max(out.get(st.key, 0), int(st.sequence))
    return out


_request_ids = iter(range(1, 2**32))
_request_lock = threading.Lock()


def next_request_id() -> int:
    with _request_lock:
        return next(_request_ids)


class Interrupt:
    """Set once, with a reason, to stop every :func:`call` waiting with it (e.g. the link to a host is lost:
    a command to that host's devices can no longer be answered, so it must not wait out its timeout)."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.reason = ""

    def set(self, reason: str) -> None:
        if not self.event.is_set():
            self.reason = reason
            self.event.set()

    def clear(self) -> None:
        self.reason = ""
        self.event.clear()


def _replies(handler: Any, interrupt: Interrupt | None) -> Iterator[Any]:
    """The replies of a query; with ``interrupt``, polled every 20 ms so that setting it ends the wait."""
    if interrupt is None:
        yield from handler
        return
    while True:
        try:
            r = handler.try_recv()
        except zenoh.ZError:  # "channel is empty and closed": the query is finished
            return
        if r is not None:
            yield r
        elif interrupt.event.wait(0.02):
            raise LinkLostError(interrupt.reason)


def call(
    session: zenoh.Session,
    key: str,
    request: Any,
    timeout_s: float = 5.0,
    *,
    interrupt: Interrupt | None = None,
) -> CommandReply:
    """Send a command request and wait for its reply. Raises :class:`BusTimeoutError` with no reply, and
    :class:`~rig.errors.LinkLostError` (with its reason) as soon as ``interrupt`` is set."""
    if interrupt is not None and interrupt.event.is_set():
        raise LinkLostError(interrupt.reason)
    if getattr(request, "request_id", 1) == 0:
        request.request_id = next_request_id()
    replies = session.get(
        key,
        payload=encode(request),
        encoding=_encoding_for(type(request)),
        timeout=timeout_s,
        target=zenoh.QueryTarget.ALL,
    )
    for r in _replies(replies, interrupt):
        if r.ok is not None:
            return decode(CommandReply, r.ok.payload.to_bytes())
        text = r.err.payload.to_string()
        if text == "Timeout":  # Zenoh's own reply when the queryable did not answer within the timeout
            raise BusTimeoutError(
                f"{key}: the device did not answer within {timeout_s:g} s (it is up, but busy or stuck)"
            )
        raise BusError(f"{key}: the device answered with an error: {text}")
    raise BusTimeoutError(f"{key}: no reply within {timeout_s:g} s; is the device up? (`rig devices`)")


# --- liveliness -------------------------------------------------------------------------------------
def declare_alive(session: zenoh.Session, keys: Keys, device: str) -> zenoh.LivelinessToken:
    """Announce that ``device``'s node is up; the token vanishes when the session closes or dies."""
    return session.liveliness().declare_token(keys.alive(device))


def alive_devices(session: zenoh.Session, keys: Keys, timeout_s: float = 1.0) -> list[str]:
    """Names of the devices whose liveliness tokens are visible now (sorted)."""
    names = set()
    for r in session.liveliness().get(keys.all_alive, timeout=timeout_s):
        if r.ok is not None:
            names.add(keys.device_of_alive(str(r.ok.key_expr)))
    return sorted(names)


class AliveWatcher:
    """Tracks which devices are alive, from liveliness PUT/DELETE events (with history).

    ``wait_for(names, timeout)`` blocks until all are alive; ``wait_gone(name, timeout)`` until one is gone;
    ``on_change`` (optional) is called with ``(device, alive)`` on every change.
    """

    def __init__(
        self, session: zenoh.Session, keys: Keys, on_change: Callable[[str, bool], None] | None = None
    ) -> None:
        self.keys = keys
        self._alive: set[str] = set()
        self._cond = threading.Condition()
        self._on_change = on_change
        self._sub = session.liveliness().declare_subscriber(keys.all_alive, self._event, history=True)

    def _event(self, sample: zenoh.Sample) -> None:
        device = self.keys.device_of_alive(str(sample.key_expr))
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            if alive:
                self._alive.add(device)
            else:
                self._alive.discard(device)
            self._cond.notify_all()
        if self._on_change is not None:
            self._on_change(device, alive)

    @property
    def alive(self) -> set[str]:
        with self._cond:
            return set(self._alive)

    def wait_for(self, names: Iterable[str], timeout_s: float) -> None:
        wanted = set(names)
        with self._cond:
            if not self._cond.wait_for(lambda: wanted <= self._alive, timeout=timeout_s):
                missing = sorted(wanted - self._alive)
                raise BusTimeoutError(
                    f"device(s) {', '.join(missing)} not alive after {timeout_s:g} s "
                    f"(alive: {', '.join(sorted(self._alive)) or 'none'}); start them with `rig up`"
                )

    def wait_gone(self, name: str, timeout_s: float) -> None:
        with self._cond:
            if not self._cond.wait_for(lambda: name not in self._alive, timeout=timeout_s):
                raise BusTimeoutError(f"device {name} still alive after {timeout_s:g} s")

    def close(self) -> None:
        self._sub.undeclare()
