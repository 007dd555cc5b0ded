"""The F/T node's device clock (drivers.ft.node.DeviceClock) under injected jitter, stalls and drift: stamps
stay monotonic, consecutive samples never land more than the bounded slew apart (no holes for an averaging
window to fall into), and the stamps track the device's true sampling times, also on a clock that runs
fast or slow."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.ft.node import DeviceClock

RATE = 1000.0
PERIOD = 1e9 / RATE


def simulate(
    drift: float,
    seconds: float = 12.0,
    seed: int = 0,
    stall_every_s: float = 2.5,
    busy_from_s: float | None = None,
):
    """A box counting at RATE * (1 + drift) host-time Hz; each sample arrives after 0.3 ms plus an
    exponential delay (mean 1 ms), and every ``stall_every_s`` the reader stalls 120 ms (what arrived in
    between comes in one burst); from ``busy_from_s`` on, every sample waits 30 ms more (a host that got
    busy). Batches are whatever arrived by each read (every 2-40 ms). Returns the clock, the stamps, the
    true sampling times and the arrival times."""
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE)
    k = np.arange(n)
    t_true = 5e9 + k * PERIOD / (1 + drift)
    arrive = t_true + 0.3e6 + rng.exponential(1e6, n)
    if busy_from_s is not None:
        arrive[t_true >= 5e9 + busy_from_s * 1e9] += 30e6
    for start in np.arange(stall_every_s, seconds, stall_every_s) * 1e9 + 5e9:
        inside = (arrive >= start) & (arrive < start + 120e6)
        arrive[inside] = start + 120e6
    arrive = np.maximum.accumulate(arrive)  # the box's datagrams arrive in order
    clock = DeviceClock(RATE)
    stamps = np.empty(n, dtype=np.int64)
    t, i = float(arrive[0]), 0
    while i < n:
        t += rng.uniform(2e6, 40e6)
        j = int(np.searchsorted(arrive, t, side="right"))
        if j > i:
            seq = (k[i:j] + 123_456) & 0xFFFFFFFF
            stamps[i:j] = clock.stamps(seq, arrive[i:j].astype(np.int64))
            i = j
    return clock, stamps, t_true, arrive


@pytest.mark.parametrize("drift", [0.0, 200e-6, -0.01, 0.01])
def test_stamps_are_monotonic_without_holes_and_track_the_device(drift: float) -> None:
    clock, stamps, t_true, arrive = simulate(drift)
    d = np.diff(stamps).astype(np.float64)
    assert np.all(d > 0), "device time never runs backwards"
    # consecutive samples: one period apart, give or take the bounded slew (and 1 ns of rounding)
    assert d.max() <= PERIOD * (1 + clock.max_slew) + 1 and d.min() >= PERIOD * (1 - clock.max_slew) - 1
    # a sample is not stamped after it arrived, but for the slewed approach to a less delayed sample
    assert np.all(stamps <= arrive + 0.5e6), (stamps - arrive).max()
    settled = slice(int(3 * RATE), None)  # once the window has seen a few stalls
    err = stamps[settled] - t_true[settled]
    # the stamps sit a little after the true sampling time: the least delay seen (0.3 ms + the minimum of
    # the exponential part), never wildly off
    assert np.percentile(err, 1) >= 0.0 and np.percentile(err, 99) < 2.0e6, (err.min(), err.max())
    assert abs(clock.drift_ppm - (-drift / (1 + drift)) * 1e6) < 500, clock.drift_ppm
    # every 50 ms averaging window holds its 50 samples (give or take the slew at its ends)
    starts = np.arange(stamps[settled][0], stamps[-1] - 50e6, 7e6)
    counts = np.searchsorted(stamps, starts + 50e6) - np.searchsorted(stamps, starts)
    assert counts.min() >= 47 and counts.max() <= 53, (counts.min(), counts.max())
    if abs(drift) < 1e-3:  # a crystal's drift: no correction of more than a period once fitted
        assert clock.jumps == 0, clock.jumps


def test_a_host_that_gets_busy_moves_the_stamps_without_a_hole() -> None:
    """The failure this estimator replaces: when every sample starts to arrive 30 ms later (a busy host),
    the sliding minimum of the offsets kept the old, lower offset for its 2 s window, then jumped 30 ms at
    once (an averaging window in that hole got no samples). Here the stamps move over at the bounded slew."""
    _clock, stamps, _t, arrive = simulate(0.0, seconds=8.0, seed=3, stall_every_s=100.0, busy_from_s=3.0)
    assert np.diff(stamps).max() <= 1.05 * PERIOD + 1
    # the estimator this one replaced, on the same arrivals: the minimum of the offsets over the last 2 s
    seq = np.arange(len(arrive))
    offsets = arrive - seq * PERIOD
    first = np.searchsorted(arrive, arrive - 2e9)
    old = np.array([offsets[first[i] : i + 1].min() for i in range(len(arrive))]) + seq * PERIOD
    assert np.diff(old).max() > 20 * PERIOD, "the sliding minimum jumped"


def test_a_new_stream_restarts_the_estimate() -> None:
    clock = DeviceClock(RATE)
    a = clock.stamps(np.arange(100, 150), (1e9 + np.arange(100, 150) * PERIOD + 1e6).astype(np.int64))
    assert np.all(np.diff(a) > 0)
    # the box restarted: its counter starts again from 0, 20 s later
    b = clock.stamps(np.arange(0, 50), (21e9 + np.arange(0, 50) * PERIOD + 1e6).astype(np.int64))
    np.testing.assert_allclose(b, 21e9 + np.arange(0, 50) * PERIOD + 1e6, atol=1)
    with pytest.raises(ValueError, match="max_slew"):
        DeviceClock(RATE, max_slew=1.5)
