"""Device clocks on the host's clock: :class:`DeviceClock` maps a device's sample counter (the Net F/T's
``ft_sequence``, libfranka's robot time in ms) to host time without jumps, for the F/T node
(``drivers/ft/node.py``) and the arm node (``drivers/arm/node.py``)."""

from __future__ import annotations

import itertools
from collections import deque

import numpy as np

__all__ = ["DeviceClock"]


class DeviceClock:
    """Device time of a sensor that counts samples at a known rate, on the host's clock, without jumps.

    A sample's *raw offset* is ``host receive time - seq * period``: the true offset (device count to host
    time) plus that sample's network and scheduling delay, which is never negative. So the least raw offset
    seen over the last ``window_s`` is an upper bound of the true offset, and the estimate follows it with a
    bounded slew instead of stepping to it:

    * **down**, as soon as a sample arrives earlier than the estimate allows (a less delayed sample proves
      the estimate late), by at most ``catch_up`` of the device time elapsed (0.25: consecutive stamps are
      at least 0.75 periods apart while it catches up);
    * **up**, only as fast as a clock can drift, ``max_drift_ppm`` of the elapsed device time (consecutive
      stamps at most 1.001 periods apart at 1000 ppm). A busy host that delays every sample for seconds
      (which made the minimum of the old sliding window jump by 16-127 ms when it aged out) moves the estimate
      by at most that, and a device crystal or host clock that drifts by less is tracked.

    Each sample's offset is ramped linearly over the batch, so stamps stay monotonic and no step between two
    consecutive samples differs from a period by more than those fractions. Two cases step instead, counted
    in ``resyncs``: a new stream (the sequence jumps backwards or by more than 10 s), and the window's least
    offset lying more than ``resync_s`` above the estimate for ``resync_hold_s`` on end (the host clock was
    stepped forward, e.g. by NTP; slewing 0.5 s at 1000 ppm would take more than 8 minutes). A reader that
    stalls for seconds (a busy host: every arrival late, then a burst) does not last that long, and is
    ridden out: stepping to its late arrivals would put the stamps that much after the true instants.
    ``offset_error_ns`` is the last batch's window minimum minus the estimate (how far the estimate trails
    the least delayed arrivals).
    """

    def __init__(
        self,
        rate_hz: float,
        window_s: float = 2.0,
        *,
        max_drift_ppm: float = 1000.0,
        catch_up: float = 0.25,
        resync_s: float = 0.5,
        resync_hold_s: float = 10.0,
    ) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        if not 0 < catch_up < 1:
            raise ValueError(f"catch_up must be in (0, 1), got {catch_up!r}")
        if not max_drift_ppm > 0:
            raise ValueError(f"max_drift_ppm must be > 0, got {max_drift_ppm!r}")
        self.period_ns = 1e9 / rate_hz
        self.window_ns = int(window_s * 1e9)
        self.max_drift = max_drift_ppm * 1e-6
        self.catch_up = catch_up
        self.resync_ns = resync_s * 1e9
        self.resync_hold_ns = int(resync_hold_s * 1e9)
        self._far_since: int | None = None  # host time since which the estimate trails by > resync_s
        #: (host time of a batch, its least offset), increasing in both: a batch whose offset is not below a
        #: later one's can never be the window's minimum again, so it is dropped (O(1) per batch on average,
        #: which the arm node's one-reading batches at 1 kHz need).
        self._minima: deque[tuple[int, float]] = deque()
        self._unwrapped: int | None = None
        self._last_raw: int | None = None
        self._last_stamp: int | None = None
        self._base: tuple[int, int] | None = None  # (sequence, host ns) the offsets are relative to
        self._offset: float | None = None  # the estimate, ns, relative to the base
        self._last_seq = 0
        self.resyncs = 0
        self.offset_error_ns = 0.0

    def _unwrap(self, seq: np.ndarray) -> tuple[np.ndarray, list[int]]:
        """uint32 sequence numbers -> a monotone int64 count, and the indices where a new stream starts
        (a backwards step or a jump of more than 10 s)."""
        raw = np.asarray(seq, dtype=np.int64)
        prev = np.concatenate([[raw[0] if self._last_raw is None else self._last_raw], raw[:-1]])
        d = (raw - prev) & 0xFFFFFFFF
        restart = (d > 0x7FFFFFFF) | (d > 10 * 1e9 / self.period_ns)
        if self._last_raw is None:
            restart[0] = True
        out = np.empty_like(raw)
        base = self._unwrapped if self._unwrapped is not None else int(raw[0])
        starts = [int(i) for i in np.flatnonzero(restart)]
        start = 0
        for i in [*starts, len(raw)]:
            if i > start:
                out[start:i] = base + np.cumsum(d[start:i])
                base = int(out[i - 1])
            if i < len(raw):
                base = int(raw[i])
                out[i] = base
                start = i + 1
        self._unwrapped, self._last_raw = int(out[-1]), int(raw[-1])
        return out, starts

    def stamps(self, ft_sequence: np.ndarray, host_ns: np.ndarray) -> np.ndarray:
        """Host-clock stamps (int64 ns) of one batch: ``ft_sequence`` (uint32 counters) received at
        ``host_ns``."""
        if len(ft_sequence) == 0:
            return np.asarray(host_ns, dtype=np.int64)
        seq, starts = self._unwrap(ft_sequence)
        host = np.asarray(host_ns, dtype=np.int64)
        out = np.empty(len(seq), dtype=np.int64)
        bounds = sorted({0, *starts, len(seq)})
        for a, b in itertools.pairwise(bounds):
            if a in starts:
                self._restart()
            out[a:b] = self._segment(seq[a:b], host[a:b])
        return out

    def stamp(self, sequence: int, host_ns: int) -> int:
        """:meth:`stamps` of a batch of one (the arm's state loop, 1 kHz): the same arithmetic in plain
        Python, ~10x cheaper than the array path for one sample."""
        raw = int(sequence) & 0xFFFFFFFF
        if self._last_raw is None:
            restart, seq = True, raw
        else:
            d = (raw - self._last_raw) & 0xFFFFFFFF
            restart = d > 0x7FFFFFFF or d > 10 * 1e9 / self.period_ns
            seq = raw if restart else self._unwrapped + d  # type: ignore[operator]
        self._unwrapped, self._last_raw = seq, raw
        if restart:
            self._restart()
        host = int(host_ns)
        if self._base is None:
            self._base = (seq, host)
        base_seq, base_host = self._base
        device = float(seq - base_seq) * self.period_ns
        last_seq = self._last_seq
        previous, new = self._follow(seq, host, float(host - base_host) - device)
        ramp = 1.0 if seq > last_seq else 0.0  # the batch's share of the step (irrelevant if previous == new)
        out = base_host + int(np.round(device + previous + (new - previous) * ramp))
        if self._last_stamp is not None:
            out = max(out, self._last_stamp + 1)
        self._last_stamp = out
        return out

    def _follow(self, seq: int, now: int, least: float) -> tuple[float, float]:
        """One batch's step of the estimate (the class doc): ``least``, the batch's least raw offset, joins
        the window; returns the offset before and after (equal for the first batch of a stream). ``seq``:
        the batch's last count, received at ``now``."""
        while self._minima and self._minima[-1][1] >= least:
            self._minima.pop()
        self._minima.append((now, least))
        while now - self._minima[0][0] > self.window_ns:
            self._minima.popleft()
        target = self._minima[0][1]  # the least offset of the window
        if self._offset is None:
            previous = new = target
        else:
            previous = self._offset
            elapsed = float(seq - self._last_seq) * self.period_ns
            far = target - previous > self.resync_ns
            if not far:
                self._far_since = None
            elif self._far_since is None:
                self._far_since = now
            if far and now - self._far_since >= self.resync_hold_ns:  # type: ignore[operator]
                self.resyncs += 1
                self._far_since = None
                new = target
            else:
                lo, hi = previous - self.catch_up * elapsed, previous + self.max_drift * elapsed
                new = min(max(target, lo), hi)
        self._offset = new
        self._last_seq = seq
        self.offset_error_ns = target - new
        return previous, new

    def _restart(self) -> None:
        if self._offset is not None:
            self.resyncs += 1
        self._minima.clear()
        self._base = None
        self._offset = None
        self._far_since = None

    def _segment(self, seq: np.ndarray, host: np.ndarray) -> np.ndarray:
        if self._base is None:
            self._base = (int(seq[0]), int(host[0]))
        base_seq, base_host = self._base
        device = (seq - base_seq).astype(np.float64) * self.period_ns  # device time since the base, ns
        offsets = (host - base_host).astype(np.float64) - device
        last_seq = self._last_seq
        previous, new = self._follow(int(seq[-1]), int(host[-1]), float(offsets.min()))
        span = max(1, int(seq[-1] - last_seq))
        ramp = np.clip((seq - last_seq) / span, 0.0, 1.0)  # each sample's share of the step (none if first)
        out = base_host + np.round(device + previous + (new - previous) * ramp).astype(np.int64)
        if self._last_stamp is not None:  # a repeated or reordered counter: never let time run backwards
            out = np.maximum(out, self._last_stamp + 1 + np.arange(len(out)))
        else:
            out = np.maximum.accumulate(out)
        self._last_stamp = int(out[-1])
        return out
