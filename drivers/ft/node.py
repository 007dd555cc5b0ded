"""The F/T node: every sample on ``rig/<rig>/<ft>/wrench`` (one message per sample, up to 7 kHz), and
the ``bias`` command.

Samples keep the sensor's own counters (``rdt_sequence``, ``ft_sequence``), its status word and the number
of samples found missing just before each (``lost_before``), so gaps are never silent.

Time stamps: the Net F/T sends no clock, but its ``ft_sequence`` advances at the configured sampling rate.
With ``rate_hz`` given, ``header.stamp`` is the *device time* ``ft_sequence / rate + offset``, where the
offset follows the smallest ``host receive time - ft_sequence / rate`` seen over the last seconds (the least
delayed sample bounds the network and scheduling delay from above), carried along the fitted drift of the
device clock and approached with a bounded slew (:class:`DeviceClock`). So samples that a busy host reads in
a burst keep their true spacing, the stamps never jump (a sliding minimum that aged out used to move them
16-127 ms at once, and an averaging window in that hole found no sample), and a 0.05 s averaging window
holds the samples taken in those 0.05 s.
Without ``rate_hz`` (a polled CAN box) the host receive time is used.
"""

from __future__ import annotations

import queue
from typing import ClassVar

import numpy as np
import zenoh

from drivers.base import DeviceNode
from drivers.ft.base import FTBackend, WrenchBatch
from rig import bus
from rig import messages as m
from rig.cdr import encode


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
    """Device time of a sensor that counts samples at a known rate (see the module docstring).

    Each batch gives one observation: its least delayed sample's ``host_ns - seq * period`` (an upper bound
    of the offset between the device counter and host time). Over the last ``window_s`` the estimator fits
    the drift of those offsets per count (a least-squares slope, bounded by ``max_slew``) and takes as the
    target offset the smallest observation carried forward along that drift, so an old minimum that ages
    out of the window no longer makes the offset jump. The stamps then follow the target with a bounded
    slew: consecutive samples are stamped ``period * (1 +- max_slew)`` apart, never less, never more, so
    time neither jumps nor runs backwards while it converges on a less delayed sample or tracks a device
    clock that runs fast or slow. A jump of the sequence backwards (a new stream) or by more than 10 s
    restarts the estimate.

    ``jumps`` counts the batches (once the drift is fitted, after 0.5 s) whose target moved by more than one
    sample period from where the stamps were heading (a correction that was spread out instead of applied
    at once); ``drift_ppm`` is the fitted drift of the offset against the count (a device clock that runs
    1 % slow: +10000).
    """

    def __init__(self, rate_hz: float, window_s: float = 2.0, max_slew: float = 0.05) -> None:
        if not 0 < max_slew < 1:
            raise ValueError(f"DeviceClock: max_slew must be in (0, 1), got {max_slew!r}")
        self.period_ns = 1e9 / rate_hz
        self.window_ns = int(window_s * 1e9)
        self.max_slew = float(max_slew)
        # per batch: (host time, count, offset) of its least delayed sample
        self._minima: list[tuple[int, int, float]] = []
        self._unwrapped: int | None = None
        self._last_raw: int | None = None
        self._last: tuple[int, float] | None = None  # (count, stamp) of the last stamped sample
        self.jumps = 0
        self.drift_ppm = 0.0

    def _restart(self) -> None:
        self._minima.clear()
        self._last = None

    def _unwrap(self, seq: np.ndarray) -> np.ndarray:
        """uint32 sequence numbers -> a monotone int64 count; a backwards step or a jump of more than 10 s
        is a new stream and restarts the estimate."""
        raw = np.asarray(seq, dtype=np.int64)
        prev = np.concatenate([[raw[0] if self._last_raw is None else self._last_raw], raw[:-1]])
        d = (raw - prev) & 0xFFFFFFFF
        restart = (d > 0x7FFFFFFF) | (d > 10 * 1e9 / self.period_ns)
        if self._last_raw is None:
            restart[0] = True
        out = np.empty_like(raw)
        base = self._unwrapped if self._unwrapped is not None else int(raw[0])
        start = 0
        for i in [*np.flatnonzero(restart), len(raw)]:
            if i > start:
                out[start:i] = base + np.cumsum(d[start:i])
                base = int(out[i - 1])
            if i < len(raw):
                self._restart()
                base = int(raw[i])
                out[i] = base
                start = i + 1
        self._unwrapped, self._last_raw = int(out[-1]), int(raw[-1])
        return out

    def _drift(self) -> float | None:
        """Fitted drift of the offset per count (ns), bounded by ``max_slew`` periods; None (not known yet)
        while the window spans less than 0.5 s."""
        if len(self._minima) < 3:
            return None
        k = np.array([c for _t, c, _o in self._minima], dtype=np.float64)
        o = np.array([v for _t, _c, v in self._minima], dtype=np.float64)
        if (k[-1] - k[0]) * self.period_ns < 0.5e9:
            return None
        slope = float(np.polyfit(k - k[0], o, 1)[0])
        bound = 0.5 * self.max_slew * self.period_ns
        return float(np.clip(slope, -bound, bound))

    def stamps(self, ft_sequence: np.ndarray, host_ns: np.ndarray) -> np.ndarray:
        if len(ft_sequence) == 0:
            return np.asarray(host_ns, dtype=np.int64)
        seq = self._unwrap(ft_sequence)
        host = np.asarray(host_ns, dtype=np.int64)
        offsets = host - seq * self.period_ns
        i = int(np.argmin(offsets))
        now = int(host[-1])
        self._minima.append((now, int(seq[i]), float(offsets[i])))
        self._minima = [e for e in self._minima if now - e[0] <= self.window_ns]
        fitted = self._drift()
        drift = 0.0 if fitted is None else fitted
        self.drift_ppm = drift / self.period_ns * 1e6
        end = int(seq[-1])
        target = min(o + drift * (end - c) for _t, c, o in self._minima)  # the offset at the batch's end
        if self._last is None or end <= self._last[0]:
            out = seq * self.period_ns + target
        else:
            k0, s0 = self._last
            held = s0 - k0 * self.period_ns  # the offset the stamps have now
            span = end - k0
            if fitted is not None and abs(target - (held + drift * span)) > self.period_ns:
                self.jumps += 1
            # per count: the period, plus the change that reaches the target at the batch's end, bounded
            step = self.period_ns + (target - held) / span
            lo, hi = self.period_ns * (1 - self.max_slew), self.period_ns * (1 + self.max_slew)
            step = min(max(step, lo), hi)
            out = s0 + (seq - k0) * step
        self._last = (end, float(out[-1]))
        return np.round(out).astype(np.int64)
