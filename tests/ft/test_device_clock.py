"""The F/T device clock (``drivers.clock.DeviceClock``): stamps on the host clock from the sensor's sample
counter that stay monotonic, never step by more than a sample period, ride out a busy host, and track a
drifting clock; synthetic arrival patterns first, then the simulated Net F/T box with injected jitter and
drift over loopback."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.clock import DeviceClock

RATE = 1000.0
PERIOD = 1e9 / RATE
T0 = 1_797_000_000_000_000_000  # an epoch time, ns: offsets must stay exact at this magnitude


def arrivals(
    seconds: float, *, ppm: float = 0.0, busy: tuple[float, float, float] | None = None, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ft_sequence, true sample time, arrival time) of a 1 kHz sensor whose clock runs ``ppm`` slow; each
    sample is delayed 0.1 ms + exponential(0.4 ms), and by ``extra`` ms more during ``busy = (from_s, to_s,
    extra_ms)`` (a host too busy to read promptly). Samples are read in 50 ms batches."""
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE)
    seq = 5000 + np.arange(n, dtype=np.int64)
    true = T0 + np.round(np.arange(n) * PERIOD * (1 + ppm * 1e-6)).astype(np.int64)
    delay = 0.1e6 + rng.exponential(0.4e6, n)
    if busy is not None:
        t = np.arange(n) / RATE
        delay[(t >= busy[0]) & (t < busy[1])] += busy[2] * 1e6
    arrive = true + delay.astype(np.int64)
    # a batch is read when its last sample arrived; all of its samples get that datagram's arrival order
    return seq, true, np.maximum.accumulate(arrive)


def run_clock(clock: DeviceClock, seq: np.ndarray, arrive: np.ndarray, batch: int = 50) -> np.ndarray:
    out = [
        clock.stamps(seq[i : i + batch].astype(np.uint32), arrive[i : i + batch])
        for i in range(0, len(seq), batch)
    ]
    return np.concatenate(out)


def check_steps(stamps: np.ndarray, drift: float = 1000e-6, catch_up: float = 0.25) -> np.ndarray:
    steps = np.diff(stamps)
    assert steps.min() > 0, "stamps must be strictly increasing"
    assert steps.min() >= (1 - catch_up) * PERIOD - 1, steps.min()
    assert steps.max() <= (1 + drift) * PERIOD + 1, steps.max()
    return steps


def test_a_busy_host_never_makes_the_stamps_jump() -> None:
    """Four seconds in which every sample arrives 80 ms late: the old sliding minimum stepped the stamps by
    ~80 ms when the last prompt arrival aged out of its 2 s window (a 50 ms averaging window could then hold
    no sample at all); now the estimate slews at most 1000 ppm up, so it trails the truth by at most ~2 ms
    more, and catches up when prompt samples return."""
    seq, true, arrive = arrivals(20.0, busy=(6.0, 10.0, 80.0))
    clock = DeviceClock(RATE)
    stamps = run_clock(clock, seq, arrive)
    check_steps(stamps)
    error = stamps - true
    assert error[1000:].max() < 3.5e6, error.max()  # never more than 3.5 ms after the true instant
    assert error[1000:].min() > -0.5e6, error.min()  # and never before it by more than the jitter
    assert clock.resyncs == 0
    # every 50 ms window after the first second holds its 50 samples, give or take one
    for start in range(int(true[1000]), int(true[-1000]), int(37e6)):
        count = np.count_nonzero((stamps >= start) & (stamps < start + 50_000_000))
        assert 49 <= count <= 51 or 10.0e9 <= start - T0 <= 10.3e9, (start - T0, count)


@pytest.mark.parametrize("ppm", [-300.0, 300.0])
def test_a_drifting_device_clock_is_tracked(ppm: float) -> None:
    """A crystal 300 ppm fast or slow: after 60 s the untracked stamps would be 18 ms off; these stay within
    the delay of the least delayed samples."""
    seq, true, arrive = arrivals(60.0, ppm=ppm, seed=1)
    clock = DeviceClock(RATE)
    stamps = run_clock(clock, seq, arrive)
    check_steps(stamps)
    error = stamps - true
    assert np.abs(error[2000:]).max() < 1.5e6, (error[2000:].min(), error[2000:].max())
    # the stamps' rate follows the device: slope within 20 ppm of the injected drift
    slope = np.polyfit((seq - seq[0]).astype(float), (stamps - stamps[0]).astype(float), 1)[0]
    assert abs((slope / PERIOD - 1) * 1e6 - ppm) < 20, slope


def test_a_new_stream_and_a_stepped_host_clock_resync_and_are_counted() -> None:
    seq, true, arrive = arrivals(6.0)
    clock = DeviceClock(RATE)
    first = run_clock(clock, seq[:3000], arrive[:3000])
    # the box restarts its counter (a power cycle): the estimate restarts, time still runs forward
    later = run_clock(clock, seq[3000:] - 4000, arrive[3000:])
    assert clock.resyncs == 1
    stamps = np.concatenate([first, later])
    assert np.diff(stamps).min() > 0
    assert np.abs(later[200:] - true[3200:]).max() < 1.5e6
    # the host clock stepped 2 s forward (NTP): slewing that would take half an hour, so once it has held
    # for resync_hold_s (10 s) it steps, counted
    seq, true, arrive = arrivals(20.0)
    clock2 = DeviceClock(RATE)
    stepped = arrive.copy()
    stepped[3000:] += 2_000_000_000
    stamps2 = run_clock(clock2, seq, stepped)
    assert clock2.resyncs == 1
    assert np.diff(stamps2).min() > 0
    assert np.abs(stamps2[-500:] - (true[-500:] + 2_000_000_000)).max() < 1.5e6


def test_a_reader_stalled_for_seconds_is_ridden_out_not_resynced() -> None:
    """The F/T node's thread stalls 3 s (a busy device host), then reads everything in a burst: every
    arrival in the 2 s window is late by up to 3 s, but that does not last 10 s, so the stamps keep the
    true instants (a resync would have put them up to 3 s late, and stepped)."""
    seq, true, arrive = arrivals(20.0, seed=4)
    t = (true - true[0]) / 1e9
    stalled = (t >= 8.0) & (t < 11.0)
    arrive = arrive.copy()
    arrive[stalled] = np.maximum(arrive[stalled], true[np.flatnonzero(stalled)[-1]] + 1_000_000)
    arrive = np.maximum.accumulate(arrive)
    clock = DeviceClock(RATE)
    stamps = run_clock(clock, seq, arrive)
    assert clock.resyncs == 0
    check_steps(stamps)
    assert np.abs(stamps - true)[1000:].max() < 5e6


def test_reordered_and_repeated_counters_keep_time_monotonic() -> None:
    seq, _true, arrive = arrivals(2.0)
    seq = seq.copy()
    seq[[500, 501]] = seq[[501, 500]]  # one pair reordered
    seq[900] = seq[899]  # one repeated
    stamps = run_clock(DeviceClock(RATE), seq, arrive)
    assert np.diff(stamps).min() > 0


def test_bad_parameters_are_refused() -> None:
    with pytest.raises(ValueError, match="rate_hz"):
        DeviceClock(0.0)
    with pytest.raises(ValueError, match="catch_up"):
        DeviceClock(RATE, catch_up=1.5)


@pytest.mark.parametrize("ppm", [0.0, 500.0])
def test_the_sim_box_under_jitter_and_drift(ppm: float) -> None:
    """The simulated Net F/T at 1 kHz, its clock ``ppm`` slow, each datagram up to 8 ms late: the stamps of
    3 s of samples read through the real UDP backend are monotonic, never step more than a fraction of a
    period from the device's own period, and stay within the jitter of the box's true sample instants."""
    from drivers.ft.backends import NetFTUdpBackend
    from drivers.sim.netft_server import NetFTFaults, SimNetFTServer

    wrench = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    server = SimNetFTServer(
        lambda _t: wrench, rate_hz=RATE, clock_error_ppm=ppm, faults=NetFTFaults(send_jitter_s=0.008), seed=3
    )
    backend = NetFTUdpBackend("127.0.0.1", rdt_port=server.rdt_port, http_port=server.http_port)
    clock = DeviceClock(RATE)
    seqs, stamps, arrivals_ = [], [], []
    try:
        backend.connect()
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            b = backend.read_batch(0.05)
            if len(b):
                seqs.append(b.ft_sequence)
                stamps.append(clock.stamps(b.ft_sequence, b.time_ns))
                arrivals_.append(b.time_ns)
        stream = server._stream  # the box's own schedule: record k of the stream is due at start + k period
        assert stream is not None
        start_mono, ft_base = stream.start_ns, stream.ft_base
    finally:
        backend.close()
        server.close()
    seq = np.concatenate(seqs).astype(np.int64)
    stamp = np.concatenate(stamps)
    arrive = np.concatenate(arrivals_)
    assert len(seq) > 2000
    steps = np.diff(stamp)
    assert steps.min() > 0
    device_period = PERIOD * (1 + ppm * 1e-6)
    gaps = np.diff(seq)  # a lost datagram (loopback under load) is a gap of several periods, not a jump
    per_sample = steps / np.maximum(gaps, 1)
    assert per_sample.min() >= 0.75 * PERIOD - 1 and per_sample.max() <= 1.001 * device_period + 1, (
        per_sample.min(),
        per_sample.max(),
    )
    realtime_minus_mono = time.time_ns() - time.monotonic_ns()
    true = realtime_minus_mono + start_mono + np.round((seq - ft_base) * device_period).astype(np.int64)
    error = (stamp - true)[len(seq) // 3 :]
    assert error.min() > -2e6 and error.max() < 10e6, (error.min() / 1e6, error.max() / 1e6)
    assert (arrive - stamp)[len(seq) // 3 :].min() > -2e6  # never stamped well after it arrived


def test_one_sample_path_gives_the_array_paths_stamps() -> None:
    """``DeviceClock.stamp`` (the arm's one reading at a time) is ``stamps`` of a batch of one: through a
    counter wrap, drift and jitter, a host clock step, a new stream and a reordered pair."""
    rng = np.random.default_rng(0)
    n = 30000
    seq = np.arange(n, dtype=np.int64) + 0xFFFFFFFF - 15000  # wraps at 15000
    seq[20000:] = np.arange(n - 20000) + 5  # a new stream
    seq[25000], seq[25001] = seq[25001], seq[25000]
    host = (np.arange(n) * 1e6 * (1 + 300e-6)).astype(np.int64) + rng.integers(0, 8_000_000, n) + 10**12
    host[12000:] += 2_000_000_000  # the host clock stepped forward by 2 s
    host = np.maximum.accumulate(host)
    arr, one = DeviceClock(1000.0), DeviceClock(1000.0)
    pairs = list(zip((seq & 0xFFFFFFFF).tolist(), host.tolist(), strict=True))
    a = [int(arr.stamps(np.array([q], dtype=np.uint32), np.array([h]))[0]) for q, h in pairs]
    b = [one.stamp(q, h) for q, h in pairs]
    assert a == b
    assert arr.resyncs == one.resyncs == 2 and arr.offset_error_ns == one.offset_error_ns
