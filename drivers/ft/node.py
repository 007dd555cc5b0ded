"""The F/T node: every sample on ``rig/<rig>/<ft>/wrench`` (one message per sample, up to 7 kHz), and
the ``bias`` command.

Samples keep the sensor's own counters (``rdt_sequence``, ``ft_sequence``), its status word and the number
of samples found missing just before each (``lost_before``), so gaps are never silent.

Time stamps: the Net F/T sends no clock, but its ``ft_sequence`` advances at the configured sampling rate.
With ``rate_hz`` given, ``header.stamp`` is the *device time* ``ft_sequence / rate + offset``, where the
offset follows the smallest ``host receive time - ft_sequence / rate`` seen over the last seconds (the least
delayed sample bounds the network and scheduling delay from above) with a bounded slew, never a step
(:class:`drivers.clock.DeviceClock`, the arm node's too). So samples that a busy host reads in a burst
keep their true spacing, a 0.05 s averaging window holds the samples taken in those 0.05 s, and a drifting
device clock is tracked.
Without ``rate_hz`` (a polled CAN box) the host receive time is used.
"""

from __future__ import annotations

import logging
import queue
from collections.abc import Callable
from typing import ClassVar

import numpy as np
import zenoh

from drivers.base import DeviceNode
from drivers.clock import DeviceClock  # drivers.ft.node.DeviceClock: where it was before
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
