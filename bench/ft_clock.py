"""Benchmark: the F/T device clock (``drivers.ft.node.DeviceClock``) against the simulated Net F/T box.

For each case the box streams over loopback at ``--rate`` with its clock ``ppm`` off nominal and every
datagram up to ``jitter`` late; the UDP backend reads it in 50 ms batches and the stamps are compared with
the box's true sample instants. Beside it, the same arrivals through the sliding minimum the node used
before (a baseline, defined here): how far the stamps are from the truth (clock error), the smallest and
largest step between consecutive samples in periods (a jump is a step far from 1), and how often a 50 ms
window holds fewer than 80 % of its samples. A last case replays a synthetic busy host (4 s in which every
sample arrives 80 ms late), the pattern that made the old estimator jump.

    python bench/ft_clock.py                      # 1000 Hz, 6 s per case
    python bench/ft_clock.py --rate 7000 --seconds 10
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.machine import describe  # noqa: E402
from drivers.clock import DeviceClock  # noqa: E402


class SlidingMinimum:
    """The baseline: offset = least ``host - seq * period`` over the last 2 s, stepped to as it changes."""

    def __init__(self, rate_hz: float, window_s: float = 2.0) -> None:
        self.period = 1e9 / rate_hz
        self.window = window_s * 1e9
        self.minima: list[tuple[int, float]] = []
        self.base: tuple[int, int] | None = None
        self.last: int | None = None

    def stamps(self, seq: np.ndarray, host: np.ndarray) -> np.ndarray:
        seq = seq.astype(np.int64)
        if self.base is None:
            self.base = (int(seq[0]), int(host[0]))
        dev = (seq - self.base[0]) * self.period
        off = (host - self.base[1]) - dev
        now = int(host[-1])
        self.minima = [(t, o) for t, o in [*self.minima, (now, float(off.min()))] if now - t <= self.window]
        out = self.base[1] + np.round(dev + min(o for _t, o in self.minima)).astype(np.int64)
        if self.last is not None:
            out = np.maximum(out, self.last + 1 + np.arange(len(out)))
        self.last = int(out[-1])
        return out


def summarize(name: str, stamps: np.ndarray, true: np.ndarray, seq: np.ndarray, period: float) -> str:
    skip = len(stamps) // 6  # leave out the first second or so (warm-up of both estimators)
    err = (stamps - true)[skip:] / 1e6
    gaps = np.maximum(np.diff(seq), 1)
    steps = (np.diff(stamps) / gaps)[skip:] / period
    n_win, thin = 0, 0
    for start in range(int(stamps[skip]), int(stamps[-1]) - 50_000_000, 23_000_000):
        n_win += 1
        thin += np.count_nonzero((stamps >= start) & (stamps < start + 50_000_000)) < 0.8 * 0.05e9 / period
    return (
        f"  {name:<16s} clock error median {np.median(err):+6.2f} ms, p99 {np.percentile(err, 99):+6.2f}, "
        f"range {err.min():+7.2f}..{err.max():+7.2f} ms; steps {steps.min():.3f}-{steps.max():.3f} periods; "
        f"under-filled 50 ms windows {thin}/{n_win}"
    )


def sim_box_case(rate: float, seconds: float, ppm: float, jitter_s: float) -> tuple:
    from drivers.ft.backends import NetFTUdpBackend
    from drivers.sim.netft_server import NetFTFaults, SimNetFTServer

    server = SimNetFTServer(
        lambda _t: np.zeros(6), rate_hz=rate, clock_error_ppm=ppm, faults=NetFTFaults(send_jitter_s=jitter_s)
    )
    backend = NetFTUdpBackend("127.0.0.1", rdt_port=server.rdt_port, http_port=server.http_port)
    seqs, hosts = [], []
    try:
        backend.connect()
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            b = backend.read_batch(0.05)
            if len(b):
                seqs.append(b.ft_sequence.copy())
                hosts.append(b.time_ns.copy())
        stream = server._stream  # the box's own schedule (bench only): record k is due at start + k period
        assert stream is not None
        start_mono, ft_base = stream.start_ns, stream.ft_base
    finally:
        backend.close()
        server.close()
    period = 1e9 / rate * (1 + ppm * 1e-6)
    seq = np.concatenate(seqs).astype(np.int64)
    true = (
        (time.time_ns() - time.monotonic_ns())
        + start_mono
        + np.round((seq - ft_base) * period).astype(np.int64)
    )
    return seqs, hosts, seq, true


def replay(clock, seqs: list[np.ndarray], hosts: list[np.ndarray]) -> np.ndarray:
    return np.concatenate([clock.stamps(s, h) for s, h in zip(seqs, hosts, strict=True)])


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--rate", type=float, default=1000.0, help="box rate, Hz (default 1000)")
    parser.add_argument("--seconds", type=float, default=6.0, help="seconds per case (default 6)")
    args = parser.parse_args()
    print(describe())
    period = 1e9 / args.rate
    for ppm, jitter in [(0.0, 0.0), (0.0, 0.008), (300.0, 0.008), (-300.0, 0.008)]:
        seqs, hosts, seq, true = sim_box_case(args.rate, args.seconds, ppm, jitter)
        print(
            f"sim box {args.rate:g} Hz, clock {ppm:+g} ppm, datagrams up to {jitter * 1e3:g} ms late, "
            f"{len(seq)} samples"
        )
        print(summarize("DeviceClock", replay(DeviceClock(args.rate), seqs, hosts), true, seq, period))
        print(summarize("sliding minimum", replay(SlidingMinimum(args.rate), seqs, hosts), true, seq, period))
    # a busy host: every sample 80 ms late for 4 s (synthetic arrivals, 50 ms batches)
    rng = np.random.default_rng(0)
    n = int(20 * args.rate)
    seq = np.arange(n, dtype=np.int64)
    true = 1_797_000_000_000_000_000 + np.round(seq * period).astype(np.int64)
    t = seq / args.rate
    delay = 0.1e6 + rng.exponential(0.4e6, n) + np.where((t >= 6) & (t < 10), 80e6, 0.0)
    arrive = np.maximum.accumulate(true + delay.astype(np.int64))
    b = max(1, int(0.05 * args.rate))
    seqs = [seq[i : i + b] for i in range(0, n, b)]
    hosts = [arrive[i : i + b] for i in range(0, n, b)]
    print(f"synthetic busy host: {args.rate:g} Hz, 20 s, every sample 80 ms late from 6 s to 10 s")
    print(summarize("DeviceClock", replay(DeviceClock(args.rate), seqs, hosts), true, seq, period))
    print(summarize("sliding minimum", replay(SlidingMinimum(args.rate), seqs, hosts), true, seq, period))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
