"""The per-step pipeline of protocols/base.py against a stub rig: the wrench window it averages and the
flag an under-filled window leaves on the StepRecord."""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np
import pytest

import rig.processing
from protocols.base import EpisodeContext, measure_step
from rig import messages as m
from rig.processing import Normalization, Segmentation


class StubWrenches:
    """The client's wrench buffer: ``rate_hz`` samples per second, ``keep`` of every 10 delivered."""

    def __init__(self, rate_hz: float, keep: int) -> None:
        self.rate_hz, self.keep, self.asked = rate_hz, keep, []

    def window(self, start: int, end: int) -> tuple[np.ndarray, np.ndarray]:
        self.asked.append((start, end))
        t = np.arange(start, end + 10_000_000, int(1e9 / self.rate_hz), dtype=np.int64)
        t = t[np.arange(t.size) % 10 < self.keep]
        t = t[(t >= start) & (t < end)]
        return t, np.tile([0.0, 0.0, 5.0, 0.0, 0.0, 0.0], (t.size, 1))


def stub_context(rate_hz: float, keep: int, steps: list) -> EpisodeContext:
    cloud = m.PointCloud2.from_arrays(m.Header.now("scanner"), np.zeros((4, 4, 3), np.float32))
    raw = SimpleNamespace(device_time_ns=time.time_ns(), sequence=7)
    client = SimpleNamespace(
        arm_state=lambda: m.ArmState(m.Header.now("base")),
        wrenches=StubWrenches(rate_hz, keep),
        ft_rate_hz=rate_hz,
        pose=lambda: np.eye(4),
        scan=lambda: SimpleNamespace(cloud=cloud, raw=raw, T_base_wrist=np.eye(4)),
    )
    monitor = SimpleNamespace(check=lambda: None)
    return EpisodeContext(
        client,
        monitor,
        np.random.default_rng(0),
        "spatula_1",
        0,
        steps.append,  # type: ignore[arg-type]
        Normalization(1.0, np.zeros(3)),
        np.eye(4),
    )


@pytest.fixture
def no_segmentation(monkeypatch: pytest.MonkeyPatch) -> None:
    pts = np.zeros((10, 3))
    monkeypatch.setattr(rig.processing, "cloud_to_wrist", lambda *a, **k: pts)
    monkeypatch.setattr(
        rig.processing, "segment_tool", lambda *a, **k: Segmentation(pts, np.tile([0.0, 0, 1], (10, 1)), None)
    )


@pytest.mark.parametrize("keep, flagged", [(10, False), (8, False), (7, True)])
def test_an_underfilled_wrench_window_is_flagged_on_the_step(
    no_segmentation, keep: int, flagged: bool
) -> None:
    steps: list[m.StepRecord] = []
    ctx = stub_context(1000.0, keep, steps)
    crop = (np.full(3, -1.0), np.full(3, 1.0))
    rec = measure_step(ctx, 0, np.zeros(6), np.zeros(6), crop, 0.002, 0.0, 0.05, 1.0, flags="contact_lost")
    assert steps == [rec]
    assert rec.wrench_samples == 5 * keep  # 50 samples in 0.05 s at 1 kHz, `keep` of every 10 delivered
    start, end = ctx.client.wrenches.asked[0]  # type: ignore[attr-defined]
    assert (rec.window_start.to_ns(), rec.window_end.to_ns()) == (start, end) and end - start == 50_000_000
    assert rec.flags.split(",") == (
        ["contact_lost", m.STEP_FLAG_WRENCH_UNDERFILLED] if flagged else ["contact_lost"]
    )


def test_a_window_one_sample_short_is_a_flag_not_an_abort() -> None:
    """The nominal scan's 10 ms windows at the sim's 1 kHz expect 10 samples: 9 (a sample on the window's
    edge) must average and be flagged underfilled only below 80 %, not abort the episode as a stall."""
    from protocols.base import stalled_below
    from rig.processing import average_wrench

    assert stalled_below(0.01, 1000.0) == 5
    assert stalled_below(0.05, 7000.0) == 10
    assert stalled_below(0.05, None) == 10
    assert stalled_below(0.001, 100.0) == 1
    t = 1_000_000 + np.arange(9, dtype=np.int64) * 1_000_000
    w = np.ones((9, 6))
    window = average_wrench(t, w, 1_000_000, 0.01, min_samples=stalled_below(0.01, 1000.0), rate_hz=1000.0)
    assert window.count == 9 and not window.underfilled
