"""The arm host's own safety guard (drivers/arm/guard.py) on synthetic inputs: which samples and states
trip it, what a trip records, and what a retract ignores."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.arm.guard import ArmGuard
from rig.config import parse_config
from tests.support import minimal_raw_config


def safety(**kw):
    raw = minimal_raw_config()
    raw["safety"].update(kw)
    return parse_config(raw).safety


def pose(x: float = 0.5, y: float = 0.0, z: float = 0.3) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def guard(**kw) -> tuple[ArmGuard, list[int]]:
    stops: list[int] = []
    g = ArmGuard(safety(**kw), ft_local=True, stop=lambda: stops.append(1))
    return g, stops


def wrenches(*forces_z: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    now = time.time_ns()
    w = np.zeros((len(forces_z), 6))
    w[:, 2] = forces_z
    stamps = now - 1_000_000 * np.arange(len(forces_z))[::-1]
    return stamps.astype(np.int64), w, stamps.astype(np.int64) + 200_000


def test_a_force_over_the_limit_during_a_motion_stops_it_once() -> None:
    g, stops = guard(max_force_n=30)
    g.on_wrench_batch(*wrenches(40.0))  # no motion: not the guard's to act on
    assert not stops
    g.begin()
    g.on_wrench_batch(*wrenches(5.0, 12.0, 31.5, 45.0))
    g.on_wrench_batch(*wrenches(50.0))
    assert stops == [1], "stopped once, at the first violating sample"
    trip = g.end()
    assert trip is not None and trip.kind == "force" and trip.retracts
    assert "force 31.5 N over the limit 30 N (safety.max_force_n)" in trip.reason
    assert 0 <= trip.latency_s < 1.0 and trip.since_sample_s >= trip.latency_s
    assert trip.received_ns - trip.sample_ns == 200_000, "reached the host 0.2 ms after it was taken"
    assert g.end() is None, "a trip is handed over once"


def test_torque_workspace_and_speed_trip_and_say_which() -> None:
    g, _ = guard(max_torque_nm=3)
    g.begin()
    s, w, r = wrenches(1.0)
    w[0, 3:] = (2.5, 2.5, 0.0)  # |T| = 3.54 N*m
    g.on_wrench_batch(s, w, r)
    trip = g.end()
    assert trip is not None and trip.kind == "torque" and "torque 3.54 N*m" in trip.reason

    g, _ = guard()
    g.begin()
    g.on_wrench_batch(*wrenches(1.0))
    g.on_state(pose(z=0.7), time.time_ns())  # the workspace's z max is 0.6
    trip = g.end()
    assert trip is not None and trip.kind == "workspace" and trip.retracts

    g, _ = guard(max_speed_m_s=0.1)  # trips above 1.5 * 0.1 + 0.02 = 0.17 m/s over 50 ms
    g.begin()
    t0 = time.time_ns()
    for i in range(11):  # 0.1 m/s: fine
        g.on_wrench_batch(*wrenches(1.0))
        g.on_state(pose(z=0.3 - 0.1 * i * 0.01), t0 + i * 10_000_000)
    assert g.end() is None
    g.begin()
    for i in range(11):  # 0.3 m/s: too fast
        g.on_wrench_batch(*wrenches(1.0))
        g.on_state(pose(z=0.3 - 0.3 * i * 0.01), t0 + i * 10_000_000)
    trip = g.end()
    assert trip is not None and trip.kind == "speed" and "0.300 m/s" in trip.reason
    # an arm whose measured speed is not physical (the sim arm's solver steps): no speed check
    g = ArmGuard(safety(max_speed_m_s=0.1), ft_local=True, check_speed=False)
    g.begin()
    for i in range(11):
        g.on_wrench_batch(*wrenches(1.0))
        g.on_state(pose(z=0.3 - 0.3 * i * 0.01), t0 + i * 10_000_000)
    assert g.end() is None


def test_a_stale_ft_stream_stops_the_motion_and_refuses_the_next() -> None:
    g, stops = guard(ft_max_age_s=0.05)
    assert "no F/T sample has reached the arm's host" in (g.why_not_move() or "")
    g.on_wrench_batch(np.zeros(0, np.int64), np.zeros((0, 6)), np.zeros(0, np.int64))  # an empty read
    assert "no F/T sample has reached the arm's host" in (g.why_not_move() or ""), "is no sign of life"
    g.on_wrench_batch(*wrenches(1.0))
    assert g.why_not_move() is None
    g.begin()
    g._last_ft_mono -= 80_000_000  # the stream stalled 80 ms ago
    g.on_state(pose(), time.time_ns())
    trip = g.end()
    assert stops and trip is not None and trip.kind == "ft_stale" and not trip.retracts
    assert "s old during the motion (safety.ft_max_age_s 0.05 s)" in trip.reason
    assert "s old (safety.ft_max_age_s 0.05 s): the sensor or its node stalled" in (g.why_not_move() or "")


def test_without_a_local_ft_sensor_every_move_is_refused() -> None:
    g = ArmGuard(safety(), ft_local=False)
    assert "F/T sensor is not on the arm's host" in (g.why_not_move() or "")


def test_the_retract_ignores_force_but_not_the_workspace() -> None:
    g, stops = guard(max_force_n=30)
    g.begin_retract()
    g.on_wrench_batch(*wrenches(45.0))  # still pressing while it lifts off: that is the point of it
    assert not stops and g.end() is None
    g.begin_retract()
    g.on_state(pose(x=0.95), time.time_ns())
    trip = g.end()
    assert trip is not None and trip.kind == "workspace"


def test_the_commander_leaving_stops_only_a_running_motion() -> None:
    g, stops = guard()
    g.commander_gone("rig collect (pid 1)")
    assert not stops
    g.begin()
    g.commander_gone("rig collect (pid 1)")
    trip = g.end()
    assert stops and trip is not None and trip.kind == "commander" and not trip.retracts
    assert "rig collect (pid 1)" in trip.reason


def test_ft_max_age_is_validated() -> None:
    with pytest.raises(Exception, match="ft_max_age_s"):
        safety(ft_max_age_s=0)
