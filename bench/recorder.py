"""Benchmark: the recorder holding a full rig's streams, against the bare ``mcap`` writer.

A *publisher* process (``multiprocessing`` "spawn") opens a device-host session with ``rig.bus`` (peer mode,
scouting off, TCP on 127.0.0.1 with a free port, the rig config's defaults otherwise, so the implicit
shared-memory pool is Zenoh's 16 MiB default and a 38 MB cloud goes over TCP) and publishes with
``StreamPublisher`` (RELIABLE; DROP, clouds BLOCK at low priority; the rig envelope), each stream from its
own thread on a ``t0 + i/rate`` schedule (a late wake-up publishes every message that is due):

* ``rig/bench/ft/wrench``: ``WrenchSample`` at 7000 Hz, each built and encoded as a driver does;
* ``rig/bench/arm/state``: ``ArmState`` at 1000 Hz, built and encoded each time;
* ``rig/bench/scanner/cloud``: ``PointCloud2`` of 2064 x 1544 = 3,186,816 points (xyz float32, the PhoXi
  3D L's full resolution, 38.2 MB) at 2 Hz: a tilted plane 1.2 m away with 0.2 mm noise and 12 % missing
  returns (NaN), two such clouds with different noise encoded once and published alternately
  (``publish_bytes``), so the payload bytes do not compress better than a real scan.

This process runs the real :class:`rig.recorder.Recorder` (subscriber callbacks enqueue, one writer thread,
zstd level 1 chunks of 1 MiB, a flush every 0.1 s) on a tool session connected to the publisher, inside one
episode: ``start_episode``, then the publisher runs for ``--seconds``, then ``end_episode`` with the last
sequence number of every stream (the stop handshake), so a lost tail is counted too.

Figures printed, per stream: messages published (publisher), received and written (recorder), dropped
(published - written), gaps (missing envelope sequences); then payload MB and MB/s (1 MB = 1e6 bytes,
payload bytes written / seconds from the first to the last message), the file size, the writer's largest
queue backlog, and CPU:

* **recorder CPU**: ``getrusage(RUSAGE_SELF)`` of this process (all threads: Zenoh's receive threads, the
  callbacks, the writer thread) from ``start_episode`` to the return of ``end_episode``;
* **bare writers**: the same messages (read back from the episode file, so exactly the ones recorded)
  written by ``mcap.writer.Writer`` (the ``mcap`` package: same chunk size, zstd at its fixed level 3, chunk
  CRCs; schemas and channels registered, ``add_message`` per message, ``finish``) with no flushing and with
  a ``flush()`` every 0.1 s of log time, and by the recorder's own :class:`rig.recorder.McapChunkWriter`
  alone (zstd level 1, no flushing). Only the writer calls are timed, with ``time.thread_time`` around
  batches of messages (reading and decompressing the source is not counted);
* **ratio** = recorder CPU / bare ``mcap`` writer CPU (goal <= 1.25, with 0 drops); the ratio to its own
  writer alone is the cost of Zenoh reception, the queue, accounting and crash-safe flushing.

    python bench/recorder.py              # 60 s (~3.5 GB per file in a temp folder, deleted)
    python bench/recorder.py --quick      # 5 s
    python bench/recorder.py --seconds 20 --keep /tmp/rec   # keep the episode file

Exit status: 0; 1 when anything was dropped or a gap seen; 2 when the run could not be made.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import resource
import shutil
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from mcap.writer import CompressionType, Writer  # noqa: E402

from rig import bus  # noqa: E402
from rig.cdr import encode  # noqa: E402
from rig.config import parse_config  # noqa: E402
from rig.errors import RigError  # noqa: E402
from rig.messages import ArmState, Header, PointCloud2, Pose, Time, Wrench, WrenchSample  # noqa: E402
from rig.recorder import (  # noqa: E402
    DEFAULT_CHUNK_SIZE,
    DEFAULT_FLUSH_INTERVAL_S,
    McapChunkWriter,
    Recorder,
    topic_for_key,
)

RIG = "bench"
WIDTH, HEIGHT = 2064, 1544
RATES = {"wrench": 7000.0, "state": 1000.0, "cloud": 2.0}
KEYS = {"wrench": ("ft", "wrench"), "state": ("arm", "state"), "cloud": ("scanner", "cloud")}
TYPES = {"wrench": WrenchSample, "state": ArmState, "cloud": PointCloud2}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def raw_config(port: int) -> dict[str, Any]:
    return {
        "rig": {"name": RIG},
        "hosts": {"local": {"listen": [f"tcp/127.0.0.1:{port}"]}},
        "safety": {
            "workspace": {"min": [0.2, -0.4, 0.0], "max": [0.8, 0.4, 0.6]},
            "max_force_n": 30,
            "max_torque_nm": 3,
            "max_speed_m_s": 0.2,
            "max_angular_speed_rad_s": 1.0,
        },
    }


def cpu_seconds() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def full_cloud(seed: int) -> bytes:
    """A full-resolution organized cloud in metres (camera frame), encoded."""
    rng = np.random.default_rng(seed)
    fx = fy = 2200.0
    u = (np.arange(WIDTH, dtype=np.float32) - WIDTH / 2) / fx
    v = (np.arange(HEIGHT, dtype=np.float32) - HEIGHT / 2) / fy
    uu, vv = np.meshgrid(u, v)
    z = 1.2 + 0.15 * vv + 0.05 * uu + rng.normal(0.0, 0.0002, uu.shape).astype(np.float32)
    xyz = np.stack([uu * z, vv * z, z], axis=-1).astype(np.float32)
    xyz[rng.random(uu.shape) < 0.12] = np.nan
    return encode(PointCloud2.from_arrays(Header(Time.from_ns(time.time_ns()), "scanner"), xyz))


# --- the publisher process --------------------------------------------------------------------------------
def publisher_main(raw: dict[str, Any], conn: Any) -> None:
    try:
        cfg = parse_config(raw, "bench/recorder.py")
        keys = bus.Keys(RIG)
        session = bus.open_session(cfg, "local")
        pubs = {n: bus.StreamPublisher(session, keys.stream(*KEYS[n]), TYPES[n]) for n in RATES}
        clouds = [full_cloud(1), full_cloud(2)]
        conn.send({"up": True, "cloud_bytes": len(clouds[0])})
        request = conn.recv()
        seconds = float(request["seconds"])
        deadline = time.monotonic() + 30
        while not all(p._pub.matching_status.matching for p in pubs.values()):
            if time.monotonic() > deadline:
                raise RuntimeError("the recorder's subscriber never matched the publishers")
            time.sleep(0.005)
        counts = dict.fromkeys(RATES, 0)
        lateness = dict.fromkeys(RATES, 0.0)
        wrench = Wrench.from_array([0.12, -0.34, 5.6, 0.01, -0.02, 0.003])
        q = np.linspace(-1.0, 1.0, 7)

        def make(name: str, i: int, now_ns: int) -> Any:
            if name == "wrench":
                return WrenchSample(Header(Time.from_ns(now_ns), "ft_sensor"), wrench, i, i, 0, 0)
            return ArmState(Header(Time.from_ns(now_ns), "base"), Pose(), q, q * 0.01, wrench, 1, "")

        def run(name: str, t0: float) -> None:
            pub, rate = pubs[name], RATES[name]
            total = max(1, round(rate * seconds))
            sent = 0
            while sent < total:
                now = time.monotonic()
                due = min(total, int((now - t0) * rate) + 1)
                if due > sent:
                    lateness[name] = max(lateness[name], now - (t0 + sent / rate))
                    while sent < due:
                        sent += 1
                        stamp = time.time_ns()
                        if name == "cloud":
                            pub.publish_bytes(clouds[sent % 2], stamp)
                        else:
                            pub.publish(make(name, sent, stamp), stamp)
                delay = t0 + sent / rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            counts[name] = sent

        cpu0 = cpu_seconds()
        t0 = time.monotonic() + 0.05
        threads = [threading.Thread(target=run, args=(n, t0), name=f"pub-{n}") for n in RATES]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        conn.send(
            {
                "published": counts,
                "last": {pubs[n].key: pubs[n].sequence for n in RATES},
                "late_s": lateness,
                "cpu_s": cpu_seconds() - cpu0,
                "wall_s": time.monotonic() - t0,
            }
        )
        conn.recv()  # released once the recorder confirmed the tail
        for p in pubs.values():
            p.close()
        session.close()
    except Exception as err:
        conn.send({"error": f"{type(err).__name__}: {err}"})


# --- the bare-writer baseline -----------------------------------------------------------------------------
def bare_writer_cpu(
    source: Path, out_dir: Path, flush_interval_s: float, compression: str
) -> dict[str, float]:
    """CPU seconds (``thread_time``) that bare writers spend writing the messages of ``source``:

    ``mcap``: ``mcap.writer.Writer`` (zstd at its fixed level 3, chunk CRCs), no flush; ``mcap_flush``: the
    same with a ``flush()`` every ``flush_interval_s`` of log time; ``rig``: :class:`McapChunkWriter`, the
    recorder's own writer, with the recorder's settings and no flush.
    """
    batch_bytes = 96 << 20
    kind = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[
        compression
    ]
    targets: dict[str, list[Any]] = {}
    for name in ("mcap", "mcap_flush", "rig"):
        f = open(out_dir / f"baseline_{name}.mcap", "wb")  # noqa: SIM115 - closed below
        if name == "rig":
            w: Any = McapChunkWriter(f, chunk_size=DEFAULT_CHUNK_SIZE, compression=compression)
        else:
            w = Writer(f, chunk_size=DEFAULT_CHUNK_SIZE, compression=kind)
        targets[name] = [f, w, 0.0]
    ids: dict[str, dict[int, int]] = {name: {} for name in targets}
    last_flush_log = 0
    with open(source, "rb") as src:
        reader = make_reader(src)
        summary = reader.get_summary()
        for name, (_f, w, _cpu) in targets.items():
            t = time.thread_time()
            w.start(profile="ros2", library="bench")
            for ch in summary.channels.values():
                sch = summary.schemas[ch.schema_id]
                sid = w.register_schema(sch.name, sch.encoding, sch.data)
                ids[name][ch.id] = w.register_channel(ch.topic, ch.message_encoding, sid, dict(ch.metadata))
            targets[name][2] += time.thread_time() - t
        batch: list[Any] = []
        size = 0

        def drain() -> None:
            nonlocal last_flush_log
            for name, entry in targets.items():
                w, cmap = entry[1], ids[name]
                t = time.thread_time()
                if name == "mcap_flush":
                    for m in batch:
                        w.add_message(cmap[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
                        if m.log_time - last_flush_log >= flush_interval_s * 1e9:
                            w.flush()
                            last_flush_log = m.log_time
                else:
                    for m in batch:
                        w.add_message(cmap[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
                entry[2] += time.thread_time() - t
            batch.clear()

        for _schema, _channel, msg in reader.iter_messages(log_time_order=False):
            batch.append(msg)
            size += len(msg.data)
            if size >= batch_bytes:
                drain()
                size = 0
        drain()
    out = {}
    for name, (f, w, cpu) in targets.items():
        t = time.thread_time()
        w.finish()
        f.close()
        out[name] = cpu + time.thread_time() - t
        out[f"{name}_bytes"] = float((out_dir / f"baseline_{name}.mcap").stat().st_size)
        (out_dir / f"baseline_{name}.mcap").unlink()
    return out


# --- this process -----------------------------------------------------------------------------------------
def run(seconds: float, keep: Path | None, compression: str) -> int:
    port = free_port()
    raw = raw_config(port)
    ctx = mp.get_context("spawn")
    here, there = ctx.Pipe()
    proc = ctx.Process(target=publisher_main, args=(raw, there), daemon=True)
    proc.start()
    if not here.poll(120):
        proc.kill()
        print("the publisher process did not start within 120 s", file=sys.stderr)
        return 2
    hello = here.recv()
    if "error" in hello:
        print(f"publisher failed: {hello['error']}", file=sys.stderr)
        return 2
    cfg = parse_config(raw, "bench/recorder.py")
    keys = bus.Keys(RIG)
    session = bus.open_session(cfg, None)
    work = Path(tempfile.mkdtemp(prefix="rig-bench-recorder-"))
    episode_dir = keep if keep is not None else work
    episode_dir.mkdir(parents=True, exist_ok=True)
    print(
        f"bench/recorder.py on {platform.node()} ({os.cpu_count()} CPUs), {seconds:g} s: "
        f"{RATES['wrench']:.0f} Hz WrenchSample + {RATES['state']:.0f} Hz ArmState + {RATES['cloud']:g} Hz "
        f"PointCloud2 {WIDTH}x{HEIGHT} ({WIDTH * HEIGHT} points, {hello['cloud_bytes'] / 1e6:.1f} MB); "
        f"{compression}, chunk {DEFAULT_CHUNK_SIZE >> 20} MiB, flush every {DEFAULT_FLUSH_INTERVAL_S:g} s",
        flush=True,
    )
    try:
        with Recorder(session, keys, episode_dir, compression=compression) as rec:
            path = rec.start_episode(0, {"bench": "recorder", "seconds": seconds})
            cpu0, wall0 = cpu_seconds(), time.monotonic()
            here.send({"seconds": seconds})
            if not here.poll(seconds + 300):
                print("the publisher did not finish in time", file=sys.stderr)
                return 2
            result = here.recv()
            if "error" in result:
                print(f"publisher failed: {result['error']}", file=sys.stderr)
                return 2
            stats = rec.end_episode(result["last"], timeout_s=120)
            rec_cpu, rec_wall = cpu_seconds() - cpu0, time.monotonic() - wall0
        here.send("done")
    finally:
        session.close()
        proc.join(30)
        if proc.is_alive():
            proc.kill()
    bad = 0
    print(
        f"{'stream':<16s} {'published':>10s} {'received':>10s} {'written':>10s} {'dropped':>8s} {'gaps':>6s} "
        f"{'payload MB':>11s} {'rate':>10s}"
    )
    total_bytes = 0
    first = min(s.first_log_ns for s in stats.streams.values())
    last = max(s.last_log_ns for s in stats.streams.values())
    for name in RATES:
        topic = topic_for_key(keys.stream(*KEYS[name]))
        st = stats.streams.get(topic)
        published = result["published"][name]
        received = st.received if st else 0
        written = st.written if st else 0
        missing = st.missing if st else published
        dropped = published - written
        bad += dropped + missing
        total_bytes += st.bytes if st else 0
        rate = st.rate_hz if st else float("nan")
        print(
            f"{topic:<16s} {published:>10d} {received:>10d} {written:>10d} {dropped:>8d} {missing:>6d} "
            f"{(st.bytes if st else 0) / 1e6:>11.1f} {rate:>8.1f}Hz"
        )
    span = (last - first) / 1e9
    file_bytes = path.stat().st_size
    print(
        f"payload {total_bytes / 1e6:.0f} MB in {span:.1f} s = {total_bytes / 1e6 / span:.1f} MB/s; "
        f"file {file_bytes / 1e6:.0f} MB ({file_bytes / 1e6 / span:.1f} MB/s written); "
        f"writer backlog max {stats.max_backlog} messages, longest wait {stats.max_lag_s * 1e3:.0f} ms; "
        f"flags: {', '.join(stats.flags) or 'none'}; "
        f"publisher max lateness {max(result['late_s'].values()) * 1e3:.1f} ms, CPU {result['cpu_s']:.1f} s"
    )
    print(f"recorder CPU {rec_cpu:.2f} s over {rec_wall:.1f} s ({rec_cpu / rec_wall:.2f} cores)", flush=True)
    base = bare_writer_cpu(path, work, DEFAULT_FLUSH_INTERVAL_S, compression)
    print(
        f"bare writers on the same {stats.messages} messages: mcap.writer.Writer {base['mcap']:.2f} s "
        f"(file {base['mcap_bytes'] / 1e6:.0f} MB), the same with a flush every "
        f"{DEFAULT_FLUSH_INTERVAL_S:g} s "
        f"{base['mcap_flush']:.2f} s, rig's McapChunkWriter alone {base['rig']:.2f} s "
        f"(file {base['rig_bytes'] / 1e6:.0f} MB)"
    )
    print(
        f"ratio recorder / bare mcap writer = {rec_cpu / base['mcap']:.2f}x (goal <= 1.25); "
        f"recorder / bare mcap writer with flush = {rec_cpu / base['mcap_flush']:.2f}x; "
        f"recorder / its own writer alone = {rec_cpu / base['rig']:.2f}x; dropped + gaps = {bad}"
    )
    shutil.rmtree(work, ignore_errors=True)
    return 1 if bad else 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="how long the publisher runs (default 60)")
    ap.add_argument("--quick", action="store_true", help="5 s instead")
    ap.add_argument("--keep", type=Path, default=None, help="record into this folder and keep the file")
    ap.add_argument("--compression", choices=["zstd", "lz4", "none"], default="zstd", help="(default zstd)")
    args = ap.parse_args()
    seconds = 5.0 if args.quick else args.seconds
    if seconds <= 0:
        ap.error("--seconds must be > 0")
    try:
        return run(seconds, args.keep, args.compression)
    except RigError as err:
        print(f"bench/recorder.py: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
