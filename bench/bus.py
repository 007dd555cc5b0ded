"""Benchmark: the rig's Zenoh bus between two processes on loopback.

Two processes, each with one session opened by ``rig.bus`` from a rig config built here (peer mode,
multicast and gossip scouting off, TCP on 127.0.0.1 with a free port): a *sink* process (spawned with
``multiprocessing``'s "spawn" start method) listens on the rig host's endpoint and runs the subscribers and
queryables; this process opens a tool session that connects to it and publishes. The sink declares a
liveliness token after all its subscribers and queryables; publishing starts only once this process sees
that token. Data messages go through ``StreamPublisher`` (RELIABLE + DROP, the rig envelope with a
per-stream sequence number) and arrive through ``subscribe`` as ``RawMessage``s, exactly as a driver and the
recorder use the bus. ``--netns`` (root) runs the sink in another network namespace, over a veth link.

Every data phase ends with a **drain handshake**: the publisher sends the last sequence number it published
in a query to the sink, whose handler replies only once its subscriber has seen that sequence (or after a
timeout). The publisher closes nothing before that reply, so messages lost at the tail are counted too.
The reply carries the sink's counters (a small JSON control plane outside the measured traffic).

Figures printed:

* **wrench paced**: ``WrenchSample`` messages (84-byte CDR payload), each built and encoded as a driver
  would, published at the Net F/T's top rate of 7000 Hz for ``--seconds`` (default 10). The schedule is
  ``t0 + i/7000`` on the monotonic clock; when the loop wakes late it publishes every message that is due
  (a batch) instead of drifting. Printed: messages published and received, the rate at the receiver
  (first to last arrival), **lost** (gaps in the envelope sequences plus the tail missing at the drain
  reply), duplicated/out-of-order arrivals, the largest batch and the worst lateness of the schedule, the
  one-way delay from ``publish`` to the subscriber callback (wall clock of the same host, median and p99),
  and the CPU time of each process (``getrusage``, all threads) over the phase. A bystander process
  sleeping 1 ms at a time meanwhile reports how late it woke: stalls it sees too belong to the machine
  (a shared VM), not to the bus.
* **wrench unpaced**: the same messages published as fast as one Python thread can build, encode and
  publish them for 3 s (the ceiling of the stack, not a sensor rate), then one encoded sample published
  again and again with ``publish_bytes`` (the bus alone, without the encoder); rate = messages / (first
  publish to drain reply).
* **cloud 1.2 MB / 38 MB**: ``PointCloud2`` of 100k and 3.2M float32 xyz points, encoded once and
  published repeatedly with ``publish_bytes`` for a fixed time; **MB/s** (1 MB = 1e6 bytes) = payload bytes
  delivered / (first publish to drain reply), plus the rate between first and last arrival at the sink,
  after two warm-up messages (drained, not counted).
  Run with ``zenoh.shared_memory`` on (the rig config's default) and off, each in a fresh pair of
  sessions. A last line repeats 38 MB with Zenoh's implicit shared-memory pool raised from its 16 MiB
  default to 256 MiB (set in the session config dict; the rig config has no field for it): a 38 MB message
  never fits the default pool, so "shm on" falls back to TCP for it.
* **round trip**: ``call()`` of a ``BiasRequest`` to a ``serve_command`` queryable in the sink (request and
  ``CommandReply`` encoded, decoded, request ids checked), and a ping-pong: a ``WrenchSample`` published,
  echoed by the sink's subscriber on its own ``StreamPublisher``, received here. Median, p99 and max of the
  samples counted (after a warm-up), with the number of samples.

Exit status: 0; 1 when any phase lost messages (the goal is 0 lost at 7000 Hz); 2 on an error (the sink
did not start, a handshake timed out).

    python bench/bus.py             # the full run, about 35 s
    python bench/bus.py --quick     # a smoke check, about 10 s: 1 s of wrench, short runs, 200 round trips
    python bench/bus.py --seconds 30
    python bench/bus.py --netns     # the same phases between two network namespaces (root), shm off
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import multiprocessing as mp
import os
import platform
import resource
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from rig import bus  # noqa: E402
from rig.cdr import decode, encode  # noqa: E402
from rig.config import parse_config  # noqa: E402
from rig.errors import RigError  # noqa: E402
from rig.messages import (  # noqa: E402
    BiasRequest,
    CommandReply,
    Header,
    PointCloud2,
    Time,
    Wrench,
    WrenchSample,
)

RIG = "bench"
SINK = "sink"
SRC = "src"
WRENCH_RATE_HZ = 7000.0
BIG_POOL_BYTES = 256 * 1024 * 1024
MAX_TRACKED = 100_000
STREAMS: dict[str, type] = {
    "wrench": WrenchSample,
    "wrench_max": WrenchSample,
    "wrench_bytes": WrenchSample,
    "cloud_1m": PointCloud2,
    "cloud_38m": PointCloud2,
}


# A bystander process run during the paced wrench phase: how late a bare 1 ms sleep wakes up on this machine
# at the same time, with no Zenoh involved. Stalls it sees too are the machine's (shared VM), not the bus's.
JITTER_PROBE = """
import json, sys, time
print("ready", flush=True)
late = []
t_end = time.monotonic() + float(sys.argv[1])
while time.monotonic() < t_end:
    t = time.monotonic()
    time.sleep(0.001)
    late.append(time.monotonic() - t - 0.001)
late.sort()
print(json.dumps({"n": len(late), "over_5ms": sum(x > 0.005 for x in late), "worst_ms": late[-1] * 1e3}))
"""


class BenchError(RuntimeError):
    """The benchmark could not run (sink did not start, a handshake timed out)."""


# --- configuration ------------------------------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def raw_config(port: int, shared_memory: bool, address: str = "127.0.0.1") -> dict[str, Any]:
    """A minimal valid rig config: one host listening on ``address:port`` (not loopback: plain TCP on a
    network the benchmark made, ``zenoh.insecure``)."""
    return {
        "rig": {"name": RIG},
        "hosts": {"local": {"listen": [f"tcp/{address}:{port}"]}},
        "zenoh": {"shared_memory": shared_memory, **({"insecure": True} if address != "127.0.0.1" else {})},
        "safety": {
            "workspace": {"min": [0.2, -0.4, 0.0], "max": [0.8, 0.4, 0.6]},
            "max_force_n": 30,
            "max_torque_nm": 3,
            "max_speed_m_s": 0.2,
            "max_angular_speed_rad_s": 1.0,
        },
    }


def open_bench_session(raw: dict[str, Any], host: str | None, pool_bytes: int | None) -> zenoh.Session:
    cfg = parse_config(raw, "bench/bus.py")
    if pool_bytes is None:
        return bus.open_session(cfg, host)
    conf = bus.session_config(cfg, host)
    shm = conf["transport"]["shared_memory"]
    shm["transport_optimization"] = {"enabled": True, "pool_size": pool_bytes}
    return bus.open_raw_session(conf)


def cpu_seconds() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


# --- the sink process ---------------------------------------------------------------------------------
class StreamCounter:
    """Envelope-sequence accounting for one stream, fed from the subscriber's callback thread."""

    def __init__(self, msg_type: type, keep_delays: bool, check_rdt: bool) -> None:
        self.msg_type = msg_type
        self.keep_delays = keep_delays
        self.check_rdt = check_rdt
        self.cond = threading.Condition()
        self.reset()

    def reset(self, after: int = 0) -> None:
        """Start counting afresh; ``after``: the last sequence already published (a warm-up)."""
        with self.cond:
            self.received = 0
            self.bytes = 0
            self.last_seq = after
            self.gap_lost = 0
            self.missing: set[int] = (
                set()
            )  # sequences skipped by a gap (up to MAX_TRACKED), to tell late from dup
            self.reordered = 0
            self.duplicated = 0
            self.first_recv_ns = 0
            self.last_recv_ns = 0
            self.first: bus.RawMessage | None = None
            self.last: bus.RawMessage | None = None
            self.delays_ns: list[int] = []
            self.target = 0
            self.cpu0 = cpu_seconds()
            self.wall0 = time.monotonic()

    def on_message(self, raw: bus.RawMessage) -> None:
        with self.cond:
            self.received += 1
            self.bytes += len(raw.payload)
            seq = raw.sequence
            if seq == self.last_seq + 1:
                self.last_seq = seq
            elif seq > self.last_seq:
                self.gap_lost += seq - self.last_seq - 1
                if len(self.missing) < MAX_TRACKED:
                    self.missing.update(range(self.last_seq + 1, min(seq, self.last_seq + 1 + MAX_TRACKED)))
                self.last_seq = seq
            elif seq in self.missing:  # a late arrival fills its gap
                self.missing.discard(seq)
                self.gap_lost -= 1
                self.reordered += 1
            else:
                self.duplicated += 1
            if self.first is None:
                self.first = raw
                self.first_recv_ns = raw.recv_time_ns
            self.last = raw
            self.last_recv_ns = raw.recv_time_ns
            if self.keep_delays:
                self.delays_ns.append(raw.recv_time_ns - raw.device_time_ns)
            if self.target and self.last_seq >= self.target:
                self.cond.notify_all()

    def drain(self, last: int, timeout_s: float) -> dict[str, Any]:
        """Wait until sequence ``last`` has arrived (or the timeout), then report the counters."""
        with self.cond:
            self.target = last
            confirmed = self.cond.wait_for(lambda: self.last_seq >= last, timeout=timeout_s)
            report: dict[str, Any] = {
                "confirmed": confirmed,
                "received": self.received,
                "bytes": self.bytes,
                "last_seq": self.last_seq,
                "lost": self.gap_lost + max(0, last - self.last_seq),
                "reordered": self.reordered,
                "duplicated": self.duplicated,
                "first_recv_ns": self.first_recv_ns,
                "last_recv_ns": self.last_recv_ns,
                "cpu_s": cpu_seconds() - self.cpu0,
                "wall_s": time.monotonic() - self.wall0,
            }
            if self.delays_ns:
                d = np.asarray(self.delays_ns, dtype=np.float64) / 1e3
                report["delay_us"] = [float(np.median(d)), float(np.percentile(d, 99)), float(d.max())]
            first, final = self.first, self.last
        report["content"] = check_content(self.msg_type, first, final, self.check_rdt)
        return report


def check_content(
    msg_type: type, first: bus.RawMessage | None, last: bus.RawMessage | None, check_rdt: bool
) -> str:
    """Decode the first and last message received; wrench samples built per message carry their
    envelope sequence as ``rdt_sequence`` (``check_rdt``)."""
    if first is None or last is None:
        return "nothing received"
    problems = []
    for raw in (first, last):
        msg = raw.decode(msg_type)
        if check_rdt and isinstance(msg, WrenchSample) and msg.rdt_sequence != raw.sequence:
            problems.append(f"sample {raw.sequence} carries rdt_sequence {msg.rdt_sequence}")
        if isinstance(msg, PointCloud2) and len(msg.data) != msg.width * msg.height * msg.point_step:
            problems.append(f"cloud {raw.sequence} has {len(msg.data)} data bytes for {msg.width} points")
    return "; ".join(problems) or "ok"


def sink_main(raw: dict[str, Any], pool_bytes: int | None, ready: Any, netns: str | None = None) -> None:
    """The other process: counting subscribers, the bias command, the ping echo, the control queryable
    (``netns``: in that network namespace, the other end of the veth link)."""
    if netns is not None:
        from bench.netns import enter

        enter(netns)
    keys = bus.Keys(RIG)
    session = open_bench_session(raw, "local", pool_bytes)
    quit_event = threading.Event()
    counters = {
        name: StreamCounter(t, keep_delays=name == "wrench", check_rdt=name != "wrench_bytes")
        for name, t in STREAMS.items()
    }
    handles: list[Any] = [
        bus.subscribe(session, keys.stream(SRC, name), c.on_message) for name, c in counters.items()
    ]
    bias_count = [0]

    def on_bias(request: BiasRequest) -> CommandReply:
        bias_count[0] += 1
        return bus.reply(request.request_id, "OK", sequence=bias_count[0])

    handles.append(bus.serve_command(session, keys.command(SINK, "bias"), BiasRequest, on_bias))
    pong = bus.StreamPublisher(session, keys.stream(SINK, "pong"), WrenchSample)

    def on_ping(msg: bus.RawMessage) -> None:
        pong.publish_bytes(msg.payload, msg.device_time_ns)

    handles.append(bus.subscribe(session, keys.stream(SRC, "ping"), on_ping))

    def on_control(query: zenoh.Query) -> None:
        op = None
        try:
            request = json.loads(query.payload.to_bytes()) if query.payload is not None else {}
            op = request.get("op")
            if op == "begin":
                counters[request["stream"]].reset(int(request.get("after", 0)))
                answer: dict[str, Any] = {"ok": True}
            elif op == "drain":
                answer = counters[request["stream"]].drain(int(request["last"]), float(request["timeout_s"]))
            elif op == "quit":
                answer = {"ok": True, "cpu_s": cpu_seconds()}
            else:
                answer = {"error": f"unknown control op {op!r}"}
        except Exception as err:  # the other side must learn why, not time out
            answer = {"error": f"{type(err).__name__}: {err}"}
        query.reply(query.key_expr, json.dumps(answer).encode())
        if op == "quit":
            quit_event.set()  # after the reply: closing the session first would lose it

    handles.append(session.declare_queryable(keys.command(SINK, "control"), on_control))
    token = bus.declare_alive(session, keys, SINK)  # last: everything above is declared before it
    ready.set()
    quit_event.wait()
    token.undeclare()
    pong.close()
    for h in handles:
        h.undeclare()
    session.close()


# --- this process ---------------------------------------------------------------------------------------
@dataclass
class Sink:
    """A sink process and this process's session connected to it."""

    shared_memory: bool
    pool_bytes: int | None = None
    keys: bus.Keys = field(default_factory=lambda: bus.Keys(RIG))
    #: (namespace, address) of the sink's end of a veth link (``--netns``), or None: loopback.
    netns: tuple[str, str] | None = None

    def __enter__(self) -> Sink:
        address = self.netns[1] if self.netns else "127.0.0.1"
        raw = raw_config(free_port(), self.shared_memory, address)
        ctx = mp.get_context("spawn")
        ready = ctx.Event()
        ns = self.netns[0] if self.netns else None
        self.proc = ctx.Process(target=sink_main, args=(raw, self.pool_bytes, ready, ns), daemon=True)
        self.proc.start()
        if not ready.wait(60):
            self.proc.kill()
            raise BenchError(
                f"the sink process did not open its session in 60 s (exit code {self.proc.exitcode})"
            )
        try:
            self.session = open_bench_session(raw, None, self.pool_bytes)
        except RigError:
            self.proc.kill()
            raise
        try:
            watcher = bus.AliveWatcher(self.session, self.keys)
            try:
                watcher.wait_for([SINK], timeout_s=30)
            finally:
                watcher.close()
        except BaseException:
            # an unclosed session keeps Zenoh's callback threads, and so this interpreter, alive
            self.session.close()
            self.proc.kill()
            raise
        return self

    def control(self, query_timeout_s: float = 10.0, /, **request: Any) -> dict[str, Any]:
        key = self.keys.command(SINK, "control")
        for r in self.session.get(key, payload=json.dumps(request).encode(), timeout=query_timeout_s):
            if r.ok is None:
                raise BenchError(f"control {request}: error reply {r.err.payload.to_string()}")
            answer = json.loads(r.ok.payload.to_bytes())
            if "error" in answer:
                raise BenchError(f"control {request}: {answer['error']}")
            return answer
        state = "is still running" if self.proc.is_alive() else f"exited with code {self.proc.exitcode}"
        raise BenchError(
            f"control {request}: no reply (timeout {query_timeout_s:g} s); the sink process {state}"
        )

    def drain(self, stream: str, last: int, timeout_s: float = 30.0) -> dict[str, Any]:
        answer = self.control(timeout_s + 10.0, op="drain", stream=stream, last=last, timeout_s=timeout_s)
        return answer

    def __exit__(self, *exc: object) -> None:
        try:
            if self.proc.is_alive():
                self.control(op="quit")
        except BenchError as err:
            print(f"  (sink did not acknowledge quit: {err})", file=sys.stderr)
        self.session.close()
        self.proc.join(20)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5)


@dataclass
class Outcome:
    """Messages lost over all phases, and the printer of result lines."""

    lost: int = 0

    def say(self, text: str) -> None:
        print(text, flush=True)


def wrench_sample(seq: int, wrench: Wrench, now_ns: int) -> WrenchSample:
    return WrenchSample(Header(Time.from_ns(now_ns), "ft_sensor"), wrench, seq, seq, 0, 0)


def run_stream(
    sink: Sink,
    out: Outcome,
    stream: str,
    msg_type: type,
    publish: Callable[[bus.StreamPublisher], tuple[int, dict[str, Any]]],
    warmup: bytes | None = None,
) -> tuple[dict[str, Any], dict[str, Any], float, float]:
    """Begin, publish with ``publish`` (returns last sequence + its own figures), drain.

    ``warmup``: a payload published (and drained) twice before the clock starts, so that one-off costs
    (allocating the shared-memory pool, growing socket buffers) stay out of the figures.
    Returns the sink's report, the publisher's figures, wall seconds from first publish to the drain reply,
    and this process's CPU seconds over the same span.
    """
    pub = bus.StreamPublisher(sink.session, sink.keys.stream(SRC, stream), msg_type)
    try:
        after = 0
        if warmup is not None:
            sink.control(op="begin", stream=stream)
            pub.publish_bytes(warmup)
            after = pub.publish_bytes(warmup)
            out.lost += sink.drain(stream, after)["lost"]
        sink.control(op="begin", stream=stream, after=after)
        cpu0 = cpu_seconds()
        t0 = time.monotonic()
        last, figures = publish(pub)
        report = sink.drain(stream, last)
        wall = time.monotonic() - t0
        cpu = cpu_seconds() - cpu0
    finally:
        pub.close()
    if not report["confirmed"]:
        out.say(
            f"  !! {stream}: the sink saw sequence {report['last_seq']} of {last} before the drain timeout"
        )
    if report["content"] != "ok":
        out.say(f"  !! {stream}: content check: {report['content']}")
    out.lost += report["lost"]
    return report, figures, wall, cpu


def arrival_rate(report: dict[str, Any]) -> float:
    span = (report["last_recv_ns"] - report["first_recv_ns"]) / 1e9
    return (report["received"] - 1) / span if span > 0 and report["received"] > 1 else float("nan")


def bench_wrench_paced(sink: Sink, out: Outcome, seconds: float, rate: float) -> None:
    wrench = Wrench.from_array([0.12, -0.34, 5.6, 0.01, -0.02, 0.003])
    total = max(1, round(rate * seconds))

    def publish(pub: bus.StreamPublisher) -> tuple[int, dict[str, Any]]:
        t0 = time.monotonic()
        sent = 0
        max_batch = 0
        max_late = 0.0
        while sent < total:
            now = time.monotonic()
            due = min(total, int((now - t0) * rate) + 1)
            if due > sent:
                max_late = max(max_late, now - (t0 + sent / rate))
                max_batch = max(max_batch, due - sent)
                while sent < due:
                    sent += 1
                    stamp = time.time_ns()
                    pub.publish(wrench_sample(sent, wrench, stamp), stamp)
            delay = t0 + sent / rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        return sent, {"publish_s": time.monotonic() - t0, "max_batch": max_batch, "max_late_s": max_late}

    probe = subprocess.Popen(
        [sys.executable, "-c", JITTER_PROBE, str(seconds + 0.5)], stdout=subprocess.PIPE, text=True
    )
    if probe.stdout is None or probe.stdout.readline().strip() != "ready":  # its start-up out of the way
        raise BenchError("the bystander jitter probe did not start")
    try:
        rep, fig, wall, cpu = run_stream(sink, out, "wrench", WrenchSample, publish)
    finally:
        probe_out, _ = probe.communicate(timeout=seconds + 30)
    jitter = json.loads(probe_out)
    med, p99, worst = rep.get("delay_us", [float("nan")] * 3)
    out.say(
        f"wrench paced   {rate:.0f} Hz for {seconds:g} s: published {total}, received {rep['received']}, "
        f"lost {rep['lost']}, reordered {rep['reordered']}, duplicated {rep['duplicated']}; "
        f"publisher {total / fig['publish_s']:.0f} msg/s, receiver {arrival_rate(rep):.0f} msg/s"
    )
    out.say(
        f"               schedule: largest batch {fig['max_batch']}, worst lateness "
        f"{fig['max_late_s'] * 1e3:.2f} ms; publish->callback delay median {med:.0f} us, p99 {p99:.0f} us, "
        f"max {worst / 1e3:.1f} ms"
    )
    out.say(
        f"               bystander process meanwhile: {jitter['over_5ms']} of {jitter['n']} sleep(1 ms) "
        f"wake-ups > 5 ms late, worst {jitter['worst_ms']:.1f} ms (stalls it sees are the machine's)"
    )
    out.say(
        f"               CPU: publisher {cpu:.2f} s, subscriber {rep['cpu_s']:.2f} s over {wall:.2f} s "
        f"({100 * cpu / wall:.0f} % / {100 * rep['cpu_s'] / wall:.0f} % of one core)"
    )


def bench_wrench_unpaced(sink: Sink, out: Outcome, seconds: float, pre_encoded: bool) -> None:
    wrench = Wrench.from_array([0.12, -0.34, 5.6, 0.01, -0.02, 0.003])
    payload = encode(wrench_sample(1, wrench, time.time_ns()))

    def publish(pub: bus.StreamPublisher) -> tuple[int, dict[str, Any]]:
        t_end = time.monotonic() + seconds
        sent = 0
        while True:
            if pre_encoded:
                for _ in range(64):
                    sent = pub.publish_bytes(payload)
            else:
                for _ in range(64):
                    sent += 1
                    stamp = time.time_ns()
                    pub.publish(wrench_sample(sent, wrench, stamp), stamp)
            if time.monotonic() >= t_end:
                return sent, {}

    stream = "wrench_bytes" if pre_encoded else "wrench_max"
    rep, _fig, wall, cpu = run_stream(sink, out, stream, WrenchSample, publish)
    how = "publish_bytes of one encoded sample" if pre_encoded else "build + encode + publish each"
    out.say(
        f"wrench unpaced {seconds:g} s ({how}): "
        f"published {rep['last_seq'] if rep['confirmed'] else '?'}, "
        f"received {rep['received']}, lost {rep['lost']}; {rep['received'] / wall:.0f} msg/s delivered "
        f"(first publish to drain reply), receiver {arrival_rate(rep):.0f} msg/s; "
        f"CPU publisher {cpu:.2f} s, subscriber {rep['cpu_s']:.2f} s over {wall:.2f} s"
    )


def encoded_cloud(points: int) -> bytes:
    xyz = np.random.default_rng(points).uniform(-0.5, 0.5, size=(points, 3)).astype(np.float32)
    return encode(PointCloud2.from_arrays(Header(Time.from_ns(time.time_ns()), "camera"), xyz))


def bench_cloud(sink: Sink, out: Outcome, label: str, stream: str, payload: bytes, seconds: float) -> None:
    def publish(pub: bus.StreamPublisher) -> tuple[int, dict[str, Any]]:
        t_end = time.monotonic() + seconds
        first = pub.sequence
        seq = first
        while seq - first < 3 or time.monotonic() < t_end:
            seq = pub.publish_bytes(payload)
        return seq, {}

    rep, _fig, wall, cpu = run_stream(sink, out, stream, PointCloud2, publish, warmup=payload)
    mb = len(payload) / 1e6
    out.say(
        f"cloud {mb:5.1f} MB  {label:<26}: {rep['received']:5d} msgs, lost {rep['lost']}, "
        f"{rep['bytes'] / 1e6 / wall:7.0f} MB/s delivered ({rep['received'] / wall:6.1f} msg/s), "
        f"receiver {arrival_rate(rep) * mb:7.0f} MB/s; CPU publisher {cpu:.2f} s, "
        f"subscriber {rep['cpu_s']:.2f} s over {wall:.2f} s"
    )


def percentiles(samples_ns: list[int]) -> str:
    us = np.asarray(samples_ns, dtype=np.float64) / 1e3
    return (
        f"median {np.median(us):.0f} us, p99 {np.percentile(us, 99):.0f} us, max {us.max():.0f} us "
        f"(n={us.size})"
    )


def bench_call(sink: Sink, out: Outcome, n: int) -> None:
    key = sink.keys.command(SINK, "bias")
    samples: list[int] = []
    for i in range(n + 50):
        request = BiasRequest()
        t = time.perf_counter_ns()
        answer = bus.call(sink.session, key, request, timeout_s=5.0)
        dt = time.perf_counter_ns() - t
        if not answer.ok or answer.request_id != request.request_id:
            raise BenchError(f"bias call {i}: reply {answer} does not answer request {request.request_id}")
        if i >= 50:
            samples.append(dt)
    out.say(f"round trip call(BiasRequest) -> CommandReply:   {percentiles(samples)}")


def bench_ping(sink: Sink, out: Outcome, n: int) -> None:
    wrench = Wrench.from_array([0.1, 0.2, 0.3, 0.0, 0.0, 0.0])
    expected = [0]
    answered = threading.Event()

    def on_pong(raw: bus.RawMessage) -> None:
        if raw.device_time_ns == expected[0]:
            answered.set()

    sub = bus.subscribe(sink.session, sink.keys.stream(SINK, "pong"), on_pong)
    pub = bus.StreamPublisher(sink.session, sink.keys.stream(SRC, "ping"), WrenchSample)
    try:
        # warm-up: the sink learns of this subscriber asynchronously, so early pongs may go nowhere
        streak = 0
        for _ in range(500):
            answered.clear()
            expected[0] = time.time_ns()
            pub.publish(wrench_sample(0, wrench, expected[0]), expected[0])
            streak = streak + 1 if answered.wait(0.5) else 0
            if streak == 20:
                break
        else:
            raise BenchError("ping-pong: the sink's echo never answered 20 pings in a row")
        samples: list[int] = []
        for i in range(n):
            msg = wrench_sample(0, wrench, 0)
            answered.clear()
            t = time.perf_counter_ns()
            expected[0] = stamp = time.time_ns()
            msg.header.stamp = Time.from_ns(stamp)
            pub.publish(msg, stamp)
            if not answered.wait(5.0):
                raise BenchError(f"ping {i}: no echo within 5 s")
            samples.append(time.perf_counter_ns() - t)
    finally:
        pub.close()
        sub.undeclare()
    out.say(f"round trip WrenchSample publish -> echo -> sub: {percentiles(samples)}")


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--seconds", type=float, default=None, help="paced wrench duration (default 10, quick 1)"
    )
    parser.add_argument("--quick", action="store_true", help="a short smoke run (about 10 s)")
    parser.add_argument(
        "--netns",
        action="store_true",
        help="run the sink in another network namespace, over a veth link (root; shared memory off)",
    )
    args = parser.parse_args()
    if args.netns:
        return main_netns(args)
    seconds = args.seconds if args.seconds is not None else (1.0 if args.quick else 10.0)
    if seconds <= 0:
        parser.error("--seconds must be > 0")
    unpaced_s = 0.5 if args.quick else 3.0
    cloud_s = {"cloud_1m": 0.3 if args.quick else 2.0, "cloud_38m": 0.5 if args.quick else 3.0}
    round_trips = 200 if args.quick else 2000

    print(
        f"bench/bus.py: eclipse-zenoh {importlib.metadata.version('eclipse-zenoh')}, "
        f"Python {platform.python_version()}, {os.cpu_count()} CPUs ({platform.machine()}), "
        f"loopback TCP, peer mode, scouting off",
        flush=True,
    )
    payloads = {"cloud_1m": encoded_cloud(100_000), "cloud_38m": encoded_cloud(3_200_000)}
    wrench = Wrench.from_array([0.12, -0.34, 5.6, 0.01, -0.02, 0.003])
    if decode(WrenchSample, encode(wrench_sample(7, wrench, 123))) != wrench_sample(7, wrench, 123):
        print("bench/bus.py: a WrenchSample does not survive encode/decode", file=sys.stderr)
        return 2
    t = time.perf_counter()
    for i in range(20000):
        encode(wrench_sample(i, wrench, i))
    print(
        f"(building + encoding one WrenchSample here: {(time.perf_counter() - t) / 20000 * 1e6:.1f} us; "
        f"cloud payloads {len(payloads['cloud_1m'])} and {len(payloads['cloud_38m'])} bytes)",
        flush=True,
    )
    out = Outcome()
    try:
        with Sink(shared_memory=True) as sink:
            bench_wrench_paced(sink, out, seconds, WRENCH_RATE_HZ)
            bench_wrench_unpaced(sink, out, unpaced_s, pre_encoded=False)
            bench_wrench_unpaced(sink, out, unpaced_s, pre_encoded=True)
            bench_call(sink, out, round_trips)
            bench_ping(sink, out, round_trips)
            for stream, payload in payloads.items():
                bench_cloud(sink, out, "shm on (config default)", stream, payload, cloud_s[stream])
        with Sink(shared_memory=False) as sink:
            for stream, payload in payloads.items():
                bench_cloud(sink, out, "shm off", stream, payload, cloud_s[stream])
        with Sink(shared_memory=True, pool_bytes=BIG_POOL_BYTES) as sink:
            stream = "cloud_38m"
            bench_cloud(sink, out, "shm on, pool 256 MiB", stream, payloads[stream], cloud_s[stream])
    except (BenchError, RigError) as err:
        print(f"bench/bus.py: {err}", file=sys.stderr)
        return 2
    if out.lost:
        print(f"FAIL: {out.lost} message(s) lost", file=sys.stderr)
        return 1
    print("0 messages lost")
    return 0


def main_netns(args: argparse.Namespace) -> int:
    """The two-namespace variant: the sink on one end of a veth pair, this process on the other; shared
    memory off (both namespaces see the same /dev/shm, so it would bypass the link). Wrench paced, the
    round trips and the 1.2 MB cloud."""
    from bench.netns import TwoHosts, enter, why_not

    why = why_not()
    if why is not None:
        print(f"bench/bus.py --netns: {why}", file=sys.stderr)
        return 2
    seconds = args.seconds if args.seconds is not None else (1.0 if args.quick else 10.0)
    round_trips = 200 if args.quick else 2000
    hosts = TwoHosts()
    try:
        enter(hosts.b)  # this process (its Zenoh threads are made later, in here) on the other end
        print(
            f"bench/bus.py --netns: eclipse-zenoh {importlib.metadata.version('eclipse-zenoh')}, "
            f"Python {platform.python_version()}, {os.cpu_count()} CPUs; two network namespaces over a veth "
            f"pair ({hosts.addr_a} <-> {hosts.addr_b}), TCP, peer mode, scouting off, shared memory off",
            flush=True,
        )
        out = Outcome()
        with Sink(shared_memory=False, netns=(hosts.a, hosts.addr_a)) as sink:
            bench_wrench_paced(sink, out, seconds, WRENCH_RATE_HZ)
            bench_call(sink, out, round_trips)
            bench_ping(sink, out, round_trips)
            bench_cloud(sink, out, "veth", "cloud_1m", encoded_cloud(100_000), 0.3 if args.quick else 2.0)
    except (BenchError, RigError, OSError) as err:
        print(f"bench/bus.py --netns: {err}", file=sys.stderr)
        return 2
    finally:
        hosts.close()
    if out.lost:
        print(f"FAIL: {out.lost} message(s) lost", file=sys.stderr)
        return 1
    print("0 messages lost")
    return 0


if __name__ == "__main__":
    sys.exit(main())
