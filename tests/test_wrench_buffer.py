"""The client's F/T buffer: a wrench window is cut by device time, a stream that arrives late (a loaded
reader) still fills it, and a stream that stops or only lags ends the wait with a message saying which."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from rig.client import WrenchBuffer
from rig.errors import DeviceTimeoutError

MS = 1_000_000


def fill(buf: WrenchBuffer, stamps_ms: range, first_seq: int = 1) -> None:
    for k, t in enumerate(stamps_ms):
        buf.add(t * MS, np.full(6, float(t)), first_seq + k, 0)


def test_a_window_holds_the_samples_stamped_inside_it() -> None:
    buf = WrenchBuffer(seconds=1.0, rate_hz=1000.0)
    fill(buf, range(0, 100))
    t, w = buf.window(20 * MS, 70 * MS)
    assert list(t // MS) == list(range(20, 70))
    assert np.array_equal(w[:, 0], np.arange(20, 70, dtype=float))


def test_a_late_stream_that_keeps_arriving_is_waited_for() -> None:
    """Samples stamped before the window's end keep arriving for longer than ``timeout_s``: the wait goes
    on, and the window is filled once the end's sample came."""
    buf = WrenchBuffer(seconds=1.0, rate_hz=1000.0)
    fill(buf, range(0, 10))
    feeding = threading.Event()
    result: dict = {}

    def reader() -> None:
        feeding.set()
        result["window"] = buf.window(40 * MS, 60 * MS, timeout_s=0.5, max_wait_s=60.0)

    th = threading.Thread(target=reader)
    th.start()
    assert feeding.wait(5.0)
    # 0.5 s without the end's sample would have ended the old wait; here the samples before it take 1.25 s
    stop = threading.Event()
    for k, t in enumerate(range(10, 80)):
        buf.add(t * MS, np.full(6, float(t)), 11 + k, 0)
        if t < 60:
            stop.wait(0.025)  # the stream's pace: 25 ms per sample, 20x inside the 0.5 s between any two
    th.join(10.0)
    assert not th.is_alive()
    t, _ = result["window"]
    assert list(t // MS) == list(range(40, 60))


def test_a_stream_that_stops_says_so() -> None:
    buf = WrenchBuffer(seconds=1.0, rate_hz=1000.0)
    fill(buf, range(0, 10))
    with pytest.raises(DeviceTimeoutError, match=r"no F/T sample arrived for 0\.2 s") as err:
        buf.window(40 * MS, 60 * MS, timeout_s=0.2, max_wait_s=10.0)
    assert "newest sample arrived" in str(err.value) and "sequence 10" in str(err.value)


def test_a_stream_with_no_sample_yet_says_so() -> None:
    with pytest.raises(DeviceTimeoutError, match="no sample has arrived yet"):
        WrenchBuffer(seconds=1.0, rate_hz=1000.0).window(0, MS, timeout_s=0.1, max_wait_s=1.0)


def test_a_stream_that_only_lags_ends_at_the_overall_limit() -> None:
    """Samples keep coming, but all stamped long before the window's end: the wait ends at ``max_wait_s``
    and the message names the lag, not a stopped device."""
    buf = WrenchBuffer(seconds=1.0, rate_hz=1000.0)
    fill(buf, range(0, 10))
    waiting = threading.Event()
    done = threading.Event()
    errors: list[BaseException] = []

    def reader() -> None:
        waiting.set()
        try:
            buf.window(40_000 * MS, 40_020 * MS, timeout_s=0.3, max_wait_s=0.6)
        except DeviceTimeoutError as err:
            errors.append(err)
        finally:
            done.set()

    th = threading.Thread(target=reader)
    th.start()
    assert waiting.wait(5.0)
    t = 10
    while not done.wait(0.02):  # a sample every 20 ms, stamped far before the window
        buf.add(t * MS, np.zeros(6), t + 1, 0)
        t += 1
    th.join(5.0)
    assert len(errors) == 1
    assert "the F/T stream lags" in str(errors[0]) and "samples kept arriving" in str(errors[0])
