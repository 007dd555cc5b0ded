"""The F/T node: every sample on ``rig/<rig>/<ft>/wrench`` (one message per sample, up to 7 kHz), and
the ``bias`` command.

Samples keep the sensor's own counters (``rdt_sequence``, ``ft_sequence``), its status word and the number
of samples found missing just before each (``lost_before``), so gaps are never silent.

Time stamps: the Net F/T sends no clock, but its ``ft_sequence`` advances at the configured sampling rate.
With ``rate_hz`` given, ``header.stamp`` is the *device time* ``ft_sequence / rate + offset``, where the
offset follows the smallest ``host receive time - ft_sequence / rate`` seen over the last seconds (the least
delayed sample bounds the network and scheduling delay from above) with a bounded slew, never a step
(:class:`DeviceClock`). So samples that a busy host reads in a burst keep their true spacing, a 0.05 s
averaging window holds the samples taken in those 0.05 s, and a drifting device clock is tracked.
Without ``rate_hz`` (a polled CAN box) the host receive time is used.
"""

from __future__ import annotations

import itertools
import logging
import queue
from collections import deque
from collections.abc import Callable
from typing import ClassVar

import numpy as np
import zenoh

from drivers.base import DeviceNode
from drivers.ft.base import FTBackend, WrenchBatch
from rig import bus
from rig import messages as m
from rig.cdr import encode

log = logging.getLogger(__name__)


class FTNode(DeviceNode):
    KIND = "ft"
    STREAMS: ClassVar[dict[str, type]] = {"wrench": m.WrenchSample}
    COMMANDS: ClassVar[dict[str, type]] = {"bias": m.BiasRequest}

    def __init__(
        self,
        session: zenoh.Session,
        keys: bus.Keys,
        device: str,
        backend: FTBackend,
        frame_id: str = "ft_sensor",
        rate_hz: float | None = None,
    ) -> None:
        super().__init__(session, keys, device, backend)
        self.ft = backend
        self.frame_id = frame_id
        self._bias_requests: queue.Queue = queue.Queue()
        self.clock = DeviceClock(rate_hz) if rate_hz else None
        #: Called with ``(stamps_ns, wrenches, received_ns)`` of every batch before it is published, in this
        #: process and on this node's thread (the arm host's safety guard): keep them short; an exception is
        #: logged.
        self.batch_listeners: list[Callable[[np.ndarray, np.ndarray, np.ndarray], None]] = []

    def _handlers(self) -> dict:
        return {"bias": self._on_bias}

    def _on_bias(self, req: m.BiasRequest) -> m.CommandReply:
        """Bias between two batches, on the publishing thread, so the reply's ``sequence`` is exactly the
        first biased sample."""
        done: queue.Queue = queue.Queue(maxsize=1)
        self._bias_requests.put(done)
        try:
            outcome = done.get(timeout=5.0)
        except queue.Empty:
            return bus.reply(req.request_id, "TIMEOUT", "the F/T node did not get to the bias within 5 s")
        if isinstance(outcome, BaseException):
            return bus.reply(req.request_id, "ERROR", f"bias failed: {outcome}")
        return bus.reply(req.request_id, "OK", "biased", sequence=outcome)

    def _run(self) -> None:
        pub = self.publishers["wrench"]
        sample = m.WrenchSample(m.Header(m.Time(), self.frame_id), m.Wrench())
        while not self.stopping.is_set():
            while not self._bias_requests.empty():
                done = self._bias_requests.get_nowait()
                try:
                    self.ft.bias()
                    done.put(pub.sequence + 1)
                except Exception as err:  # reported to the caller of the bias command
                    done.put(err)
            self._publish(pub, sample, self.ft.read_batch(0.05))

    def _publish(self, pub: bus.StreamPublisher, sample: m.WrenchSample, batch: WrenchBatch) -> None:
        f, t = sample.wrench.force, sample.wrench.torque
        times = batch.time_ns if self.clock is None else self.clock.stamps(batch.ft_sequence, batch.time_ns)
        for listener in self.batch_listeners:
            try:
                listener(times, batch.wrench, batch.time_ns)
            except Exception:  # a listener must never stop the stream
                log.exception("F/T batch listener %r failed", listener)
        for i in range(len(batch)):
            ns = int(times[i])
            sample.header.stamp = m.Time.from_ns(ns)
            f.x, f.y, f.z, t.x, t.y, t.z = (float(v) for v in batch.wrench[i])
            sample.rdt_sequence = int(batch.rdt_sequence[i]) & 0xFFFFFFFF
            sample.ft_sequence = int(batch.ft_sequence[i]) & 0xFFFFFFFF
            sample.status = int(batch.status[i]) & 0xFFFFFFFF
            sample.lost_before = max(0, int(batch.lost_before[i]))
            pub.publish_bytes(encode(sample), ns)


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
        self._minima: deque[tuple[int, float]] = deque()  # (host time of the batch, batch least offset)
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
        now = int(host[-1])
        self._minima.append((now, float(offsets.min())))
        while now - self._minima[0][0] > self.window_ns:
            self._minima.popleft()
        target = min(o for _t, o in self._minima)
        if self._offset is None:
            previous = new = target
            ramp = np.ones(len(seq))
        else:
            previous = self._offset
            elapsed = float(seq[-1] - self._last_seq) * self.period_ns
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
            span = max(1, int(seq[-1] - self._last_seq))
            ramp = np.clip((seq - self._last_seq) / span, 0.0, 1.0)
        self._offset = new
        self._last_seq = int(seq[-1])
        self.offset_error_ns = target - new
        out = base_host + np.round(device + previous + (new - previous) * ramp).astype(np.int64)
        if self._last_stamp is not None:  # a repeated or reordered counter: never let time run backwards
            out = np.maximum(out, self._last_stamp + 1 + np.arange(len(out)))
        else:
            out = np.maximum.accumulate(out)
        self._last_stamp = int(out[-1])
        return out
