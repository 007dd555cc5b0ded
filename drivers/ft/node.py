"""The F/T node: every sample on ``rig/<rig>/<ft>/wrench`` (one message per sample, up to 7 kHz), and
the ``bias`` command.

Samples keep the sensor's own counters (``rdt_sequence``, ``ft_sequence``), its status word and the number
of samples found missing just before each (``lost_before``), so gaps are never silent.

Time stamps: the Net F/T sends no clock, but its ``ft_sequence`` advances at the configured sampling rate.
With ``rate_hz`` given, ``header.stamp`` is the *device time* ``ft_sequence / rate + offset``, where the
offset is the smallest ``host receive time - ft_sequence / rate`` seen over the last seconds (the least
delayed sample bounds the network and scheduling delay from above). So samples that a busy host reads in a
burst keep their true spacing, and a 0.05 s averaging window holds the samples taken in those 0.05 s.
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

    The offset is the minimum of ``host_ns - seq * period`` over a sliding window of ``window_s``; a jump of
    the sequence backwards (a new stream) or a big jump forward restarts the estimate.
    """

    def __init__(self, rate_hz: float, window_s: float = 2.0) -> None:
        self.period_ns = 1e9 / rate_hz
        self.window_ns = int(window_s * 1e9)
        self._minima: list[tuple[int, float]] = []  # (host time of the batch, batch minimum offset)
        self._unwrapped: int | None = None
        self._last_raw: int | None = None
        self._last_stamp: int | None = None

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
                self._minima.clear()
                base = int(raw[i])
                out[i] = base
                start = i + 1
        self._unwrapped, self._last_raw = int(out[-1]), int(raw[-1])
        return out

    def stamps(self, ft_sequence: np.ndarray, host_ns: np.ndarray) -> np.ndarray:
        if len(ft_sequence) == 0:
            return np.asarray(host_ns, dtype=np.int64)
        seq = self._unwrap(ft_sequence)
        host = np.asarray(host_ns, dtype=np.int64)
        offsets = host - seq * self.period_ns
        now = int(host[-1])
        self._minima.append((now, float(offsets.min())))
        self._minima = [(t, o) for t, o in self._minima if now - t <= self.window_ns]
        offset = min(o for _t, o in self._minima)
        out = np.round(seq * self.period_ns + offset).astype(np.int64)
        # a less delayed sample can lower the offset: never let time run backwards across batches
        if self._last_stamp is not None:
            out = np.maximum(out, self._last_stamp + 1 + np.arange(len(out)))
        self._last_stamp = int(out[-1])
        return out
