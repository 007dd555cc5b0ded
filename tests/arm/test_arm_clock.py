"""The arm's own clock on the host clock (issue 14): the arm node stamps every state with the arm's robot
time (libfranka ``RobotState.time``, ms; the sim arm's, running ``clock_error_ppm`` off) mapped through
``drivers.clock.DeviceClock``, as the F/T node does its samples. The stamps stay monotonic, never step by
more than a period per tick of the robot clock although each state reaches the host up to 3 ms late (host
read times would not), and track a drifting arm clock where stamps counted from the robot clock alone drift
away from the host's."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from drivers.arm.fake_panda import Duration
from drivers.arm.franka import robot_time_ms
from drivers.arm.node import ArmNode
from drivers.arm.sim import SimArmBackend
from drivers.sim.host import SimWorldHost
from rig import bus
from rig.config import load_config, repo_configs_dir

TICK_NS = 1_000_000  # robot time counts milliseconds
JITTER_S = 0.003  # each state reaches the host 0..3 ms after the arm stamped it
MIN_STATES = 1000  # states received before the run ends (a loaded machine reads slower than 1 kHz)
SETTLE_NS = 3_000_000_000  # the clock's 2 s window, filled and aged out once, and 1 s more


@pytest.mark.parametrize(("ppm", "seconds"), [(2000.0, 5.0), (-800.0, 8.0)])
def test_arm_state_stamps_follow_a_drifting_sim_arm_clock(peers, ppm: float, seconds: float) -> None:
    device, tool, keys = peers
    cfg = load_config(repo_configs_dir() / "sim.yaml")
    world = SimWorldHost(cfg.frames.sensor_to_wrist.matrix())
    backend = SimArmBackend(world, clock_error_ppm=ppm, state_jitter_s=JITTER_S, seed=1)
    reads: list[tuple[int, int]] = []  # (robot time ms, host read ns) of the state loop's readings, in order
    enough = threading.Event()
    plain = backend.read_state

    def read_state():  # the state loop's readings, logged in order (the i-th is published as sequence i)
        r = plain()
        if threading.current_thread().name == "node-arm":
            reads.append((r.robot_time_ms, r.time_ns))
            if r.robot_time_ms - reads[0][0] >= seconds * 1000 and len(got) >= MIN_STATES:
                enough.set()
        return r

    backend.read_state = read_state  # type: ignore[method-assign]
    got: dict[int, int] = {}  # envelope sequence -> device time (the stamp)
    sub = bus.subscribe(
        tool, keys.stream("arm", "state"), lambda raw: got.__setitem__(raw.sequence, raw.device_time_ns)
    )
    node = ArmNode(device, keys, "arm", backend, cfg.safety, state_rate_hz=1000.0)
    node.start()
    try:
        assert enough.wait(seconds * 30), f"fewer than {MIN_STATES} states or {seconds} s of robot time"
    finally:
        node.close()
        sub.undeclare()
    seqs = np.array(sorted(s for s in got if s <= len(reads)))
    assert len(seqs) >= MIN_STATES, len(seqs)
    stamp = np.array([got[s] for s in seqs], dtype=np.int64)
    robot_ms = np.array([reads[s - 1][0] for s in seqs], dtype=np.int64)
    host = np.array([reads[s - 1][1] for s in seqs], dtype=np.int64)
    # monotonic, and per tick of the robot clock never more than a period (+1000 ppm of slew)
    consecutive = np.diff(seqs) == 1
    steps, ticks = np.diff(stamp)[consecutive], np.diff(robot_ms)[consecutive]
    assert steps.min() > 0
    assert np.all(steps[ticks == 0] <= 1_000), "a repeated robot time moved the stamp"
    per_tick = steps[ticks > 0] / ticks[ticks > 0]
    # (1 us of slack: a repeated robot time moves the stamp by 1 ns, which the next step gives back)
    assert per_tick.max() <= 1.001 * TICK_NS + 1_000 and per_tick.min() >= 0.75 * TICK_NS - 1_000, (
        per_tick.min(),
        per_tick.max(),
    )
    # the host read times themselves jitter by the 3 ms: as stamps, they would step far off a period
    host_steps = np.diff(host)[consecutive][ticks > 0] / ticks[ticks > 0]
    assert host_steps.min() < 0.75 * TICK_NS or host_steps.max() > 1.001 * TICK_NS
    # it tracks the drifting arm clock: a stamp stays within a tick after the instant the arm's clock reached
    # that tick (for a slow clock, up to the 2 s window's drift before it: the least delayed arrival of the
    # window is that old), and that error does not grow; stamps counted from the robot clock alone drift by
    # ppm * elapsed
    wall_minus_mono = time.time_ns() - time.monotonic_ns()
    tick_at = wall_minus_mono + backend._clock_origin_ns + robot_ms * TICK_NS / (1 + ppm * 1e-6)
    error = stamp - tick_at
    late = host >= host[0] + (host[-1] - host[0]) // 2
    window_drift = 2e9 * -ppm * 1e-6 if ppm < 0 else 0.0
    assert error[late].min() > -(window_drift + 0.5e6) and error[late].max() < TICK_NS + 0.5e6, (
        error[late].min() / 1e6,
        error[late].max() / 1e6,
    )
    naive = stamp[0] + (robot_ms - robot_ms[0]) * TICK_NS - tick_at
    # "does not grow" is judged once the estimate has settled: until the first 2 s window has aged out, a slow
    # clock's estimate still holds that window's least offset, so its error falls at ppm for 2-3 s (by up to
    # 2.4 ms at -800 ppm, depending on how late the first readings came); then compare the first and last
    # thirds of what follows
    settled = host >= host[0] + SETTLE_NS
    t0, span = host[settled][0], host[-1] - host[settled][0]
    first = settled & (host < t0 + span // 3)
    last = host >= t0 + 2 * span // 3
    growth = abs(error[last].mean() - error[first].mean())
    naive_growth = abs(naive[last].mean() - naive[first].mean())
    expected = abs(ppm) * 1e-6 * (host[last].mean() - host[first].mean())
    assert growth < 0.5e6 and naive_growth > 0.6 * expected, (growth / 1e6, naive_growth / 1e6)


def test_robot_time_is_read_from_both_sdk_bindings() -> None:
    """panda-py's ``Duration`` has ``to_msec``; franky's ``to_sec``; a state without ``time`` gives None."""

    class FrankyDuration:
        def to_sec(self) -> float:
            return 12.345

    class State:
        def __init__(self, t: object) -> None:
            self.time = t

    assert robot_time_ms(State(Duration(4321))) == 4321
    assert robot_time_ms(State(FrankyDuration())) == 12345
    assert robot_time_ms(object()) is None


def test_sim_arm_clock_error_is_checked() -> None:
    world = SimWorldHost(np.eye(4))
    with pytest.raises(ValueError, match="clock_error_ppm"):
        SimArmBackend(world, clock_error_ppm=20_000)
