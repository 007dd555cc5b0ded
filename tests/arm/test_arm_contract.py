"""One contract for every arm backend: the sim arm, the Panda (against the faithful panda-py fake) and the
FR3 (against franky-sim, when franky-control and franky-sim are installed; required under CI=true).

Lifecycle, streams declared before connecting, message validity, command replies through a real ArmNode
on loopback Zenoh, timeouts, the node's safety refusals (nothing moves), and an error mid-motion that is
reported and cleared by recover.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import pytest

from drivers.arm.base import ArmBackend, MotionResult
from drivers.arm.fake_panda import FakePandaModule
from drivers.arm.node import ArmNode, reading_from_message, state_message
from drivers.arm.panda import PandaBackend, pose_error
from rig import bus
from rig import messages as m
from rig.cdr import decode, encode
from rig.config import SafetyConfig, load_config, repo_configs_dir
from rig.errors import BusTimeoutError, DeviceError

HOME = np.array([[1.0, 0, 0, 0.5], [0, -1.0, 0, 0.0], [0, 0, -1.0, 0.35], [0, 0, 0, 1.0]])


@dataclass
class ArmKind:
    """How to build one kind of backend, and how to make its next motion fail mid-way."""

    name: str
    make: Callable[[], ArmBackend]
    fail_mid_motion: Callable[[ArmBackend], MotionResult]


# --- the kinds --------------------------------------------------------------------------------------------
def sim_kind() -> ArmKind:
    from drivers.arm.sim import SimArmBackend
    from drivers.sim.host import SimWorldHost

    T_wrist_sensor = load_config(repo_configs_dir() / "sim.yaml").frames.sensor_to_wrist.matrix()
    world = SimWorldHost(T_wrist_sensor)

    def fail(backend: ArmBackend) -> MotionResult:  # drive the spatula through the table
        target = backend.read_state().T_base_wrist.copy()
        target[2, 3] = 0.0
        return backend.move_to(target, 0.1, 0.5, threading.Event(), 10.0)

    return ArmKind("sim", lambda: SimArmBackend(world), fail)


def panda_kind() -> ArmKind:
    fake = FakePandaModule()
    control = fake.add_robot("panda-fake", initial_pose=HOME, F_T_EE=np.eye(4))

    def fail(backend: ArmBackend) -> MotionResult:  # a reflex 0.3 s into a 3 cm motion
        control.inject_reflex("joint_reflex", after_s=0.3)
        target = backend.read_state().T_base_wrist.copy()
        target[0, 3] += 0.03
        return backend.move_to(target, 0.05, 0.3, threading.Event(), 10.0)

    return ArmKind("panda", lambda: PandaBackend("panda-fake", panda_module=fake), fail)


def fr3_kind(sim) -> ArmKind:
    from drivers.arm.franky_backend import FrankyBackend

    def fail(backend: ArmBackend) -> MotionResult:  # the robot stops answering 0.3 s into the motion
        target = backend.read_state().T_base_wrist.copy()
        target[0, 3] += 0.03
        timer = threading.Timer(0.3, sim.pause)
        timer.start()
        try:
            return backend.move_to(target, 0.02, 0.3, threading.Event(), 20.0)
        finally:
            timer.cancel()
            sim.resume()

    return ArmKind("fr3", lambda: FrankyBackend(sim.host, relative_dynamics_factor=0.1), fail)


@pytest.fixture(scope="module")
def franky_sim() -> Iterator[object]:
    for module in ("franky", "franky_sim"):
        try:
            importlib.import_module(module)
        except ImportError:
            if os.environ.get("CI") == "true":
                pytest.fail(f"{module} is not installed: CI must install franky-control and franky-sim")
            pytest.skip(f"{module} is not installed (pip install franky-control==2.0.0 franky-sim==1.0.4)")
    from drivers.arm.franky_backend import FrankySimProcess

    with FrankySimProcess() as proc:
        yield proc


@pytest.fixture(params=["sim", "panda", "fr3"])
def kind(request) -> ArmKind:
    if request.param == "sim":
        return sim_kind()
    if request.param == "panda":
        return panda_kind()
    return fr3_kind(request.getfixturevalue("franky_sim"))


@pytest.fixture
def arm(kind: ArmKind) -> Iterator[ArmBackend]:
    backend = kind.make()
    backend.connect()
    try:
        yield backend
    finally:
        backend.close()


def safety_around(p: np.ndarray, half: float = 0.1, **limits: float) -> SafetyConfig:
    lo, hi = np.asarray(p) - half, np.asarray(p) + half
    lo[2] = max(lo[2], 0.0)
    return SafetyConfig(
        workspace={"min": lo.tolist(), "max": hi.tolist()},
        max_force_n=30,
        max_torque_nm=3,
        max_speed_m_s=0.1,
        max_angular_speed_rad_s=0.5,
        **limits,
    )


def offset(T: np.ndarray, dx: float = 0.0, dy: float = 0.0, dz: float = 0.0) -> np.ndarray:
    out = T.copy()
    out[:3, 3] += [dx, dy, dz]
    return out


# --- lifecycle --------------------------------------------------------------------------------------------
def test_lifecycle(kind: ArmKind) -> None:
    backend = kind.make()
    with pytest.raises(DeviceError, match="not connected yet"):
        backend.read_state()
    backend.connect()
    backend.connect()  # a second connect is a no-op
    assert backend.connected and backend.read_state().T_base_wrist.shape == (4, 4)
    backend.close()
    backend.close()  # and so is a second close
    assert backend.closed
    with pytest.raises(DeviceError, match="is closed"):
        backend.read_state()
    with pytest.raises(DeviceError, match="is closed"):
        backend.move_to(HOME, 0.05, 0.3, threading.Event(), 5.0)
    with pytest.raises(DeviceError, match="was closed"):
        backend.connect()
    with kind.make() as again:  # a context manager; a fresh backend reconnects
        assert again.connected
    assert again.closed


def test_streams_are_declared_before_connect(kind: ArmKind, peers) -> None:
    device, _, keys = peers
    assert ArmNode.declared_streams(keys, "arm") == {keys.stream("arm", "state"): m.ArmState}
    backend = kind.make()
    node = ArmNode(device, keys, "arm", backend, safety_around(HOME[:3, 3]))
    try:
        assert set(node.publishers) == {"state"} and not backend.connected and not node.alive
    finally:
        node.close()


# --- readings and messages ----------------------------------------------------------------------------------
def test_reading_is_valid_and_encodes(arm: ArmBackend) -> None:
    r = arm.read_state()
    T = r.T_base_wrist
    assert T.shape == (4, 4) and np.all(np.isfinite(T))
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-6)
    assert r.q.shape == (7,) and r.dq.shape == (7,) and r.external_wrench.shape == (6,)
    assert np.all(np.isfinite(r.q)) and np.all(np.isfinite(r.external_wrench))
    assert r.error == "" and not r.moving and abs(r.time_ns - time.time_ns()) < 1e9
    msg = state_message(r)
    back = decode(m.ArmState, encode(msg))
    q = back.pose.orientation
    assert np.linalg.norm([q.x, q.y, q.z, q.w]) == pytest.approx(1.0, abs=1e-9)
    again = reading_from_message(back)
    np.testing.assert_allclose(again.T_base_wrist, T, atol=1e-9)
    np.testing.assert_allclose(again.q, r.q)
    assert again.time_ns == r.time_ns and back.mode == m.ArmState.IDLE


def test_move_reaches_the_target(arm: ArmBackend) -> None:
    T0 = arm.read_state().T_base_wrist
    target = offset(T0, dx=0.01, dz=-0.01)
    result = arm.move_to(target, 0.05, 0.3, threading.Event(), 10.0)
    assert result.outcome == "reached", result.message
    dist, angle = pose_error(result.reading.T_base_wrist, target)
    assert dist < 1e-3 and angle < 0.01
    assert not arm.read_state().moving


def test_move_timeout_leaves_the_arm_where_it_was(arm: ArmBackend) -> None:
    T0 = arm.read_state().T_base_wrist
    result = arm.move_to(offset(T0, dx=0.05), 0.05, 0.3, threading.Event(), 0.2)
    assert result.outcome == "timeout" and "timeout is 0.2 s" in result.message
    assert pose_error(arm.read_state().T_base_wrist, T0)[0] < 1e-4


# --- through the node on Zenoh ------------------------------------------------------------------------------
@contextlib.contextmanager
def serving(
    arm_backend: ArmBackend, peers, rate_hz: float = 200.0, **limits: float
) -> Iterator[tuple[ArmNode, object, object]]:
    device, tool, keys = peers
    T0 = arm_backend.read_state().T_base_wrist
    safety = safety_around(T0[:3, 3], **limits)
    node = ArmNode(device, keys, "arm", arm_backend, safety, state_rate_hz=rate_hz)
    watcher = bus.AliveWatcher(tool, keys)
    node.start()
    try:
        watcher.wait_for(["arm"], 10)
        yield node, tool, keys
    finally:
        node.close()
        watcher.close()


def call_move(tool, keys, target: m.Pose, **kw) -> m.CommandReply:
    return bus.call(tool, keys.command("arm", "move"), m.MoveRequest(target=target, **kw), 30)


def test_node_streams_and_answers_commands(arm: ArmBackend, peers) -> None:
    with serving(arm, peers) as (_, tool, keys):
        states: list[bus.RawMessage] = []
        got = threading.Event()

        def on_state(raw: bus.RawMessage) -> None:
            states.append(raw)
            if len(states) >= 20:
                got.set()

        sub = bus.subscribe(tool, keys.stream("arm", "state"), on_state)
        try:
            assert got.wait(10), f"only {len(states)} state messages"
            first = states[0].decode(m.ArmState)
            assert first.header.frame_id == "base" and len(first.q) == 7
            seqs = [r.sequence for r in states[:20]]
            assert seqs == sorted(seqs) and len(set(seqs)) == 20
            T0 = arm.read_state().T_base_wrist
            np.testing.assert_allclose(first.pose.to_matrix()[:3, 3], T0[:3, 3], atol=1e-3)

            reply = call_move(
                tool,
                keys,
                m.Pose(m.Point(0.0, 0.01, 0.0)),
                reference=m.MoveRequest.RELATIVE,
                max_speed=0.05,
                max_angular_speed=0.3,
            )
            assert reply.ok, reply.message
            T1 = arm.read_state().T_base_wrist
            np.testing.assert_allclose(T1[:3, 3] - T0[:3, 3], [0, 0.01, 0], atol=1e-3)
            np.testing.assert_allclose(reply.pose.to_matrix(), T1, atol=1e-3)

            stop = bus.call(tool, keys.command("arm", "stop"), m.StopRequest(reason="contract"))
            assert stop.ok and stop.message == "stopped (contract)"
            rec = bus.call(tool, keys.command("arm", "recover"), m.StopRequest())
            assert rec.ok and rec.message == "recovered"
        finally:
            sub.undeclare()
    with pytest.raises(BusTimeoutError, match="no reply"):  # node closed: its commands time out
        bus.call(peers[1], peers[2].command("arm", "stop"), m.StopRequest(), 0.5)


def test_stop_command_interrupts_a_running_move(arm: ArmBackend, peers) -> None:
    with serving(arm, peers) as (_, tool, keys):
        T0 = arm.read_state().T_base_wrist
        replies: list[m.CommandReply] = []
        mover = threading.Thread(
            target=lambda: replies.append(
                call_move(tool, keys, m.Pose.from_matrix(offset(T0, dx=0.05)), max_speed=0.02)
            )
        )
        mover.start()
        deadline = time.monotonic() + 5
        while arm.read_state().T_base_wrist[0, 3] - T0[0, 3] < 0.002 and time.monotonic() < deadline:
            mover.join(0.01)
        assert arm.read_state().moving, f"the move is not under way: {replies}"
        t_stop = time.monotonic()
        assert bus.call(tool, keys.command("arm", "stop"), m.StopRequest()).ok
        mover.join(10)
        assert time.monotonic() - t_stop < 1.5
        (reply,) = replies
        assert reply.code == m.CommandReply.ERROR and "stopped" in reply.message
        x = arm.read_state().T_base_wrist[0, 3] - T0[0, 3]
        assert 0.002 < x < 0.045, "stopped part-way"


def test_safety_refusals_move_nothing(arm: ArmBackend, peers) -> None:
    with serving(arm, peers) as (_, tool, keys):
        T0 = arm.read_state().T_base_wrist
        outside = call_move(tool, keys, m.Pose.from_matrix(offset(T0, dz=0.5)))
        assert outside.code == m.CommandReply.REFUSED
        assert "target outside the workspace box: z=" in outside.message and "not in" in outside.message
        relative_out = call_move(
            tool, keys, m.Pose(m.Point(-0.3, 0.0, 0.0)), reference=m.MoveRequest.RELATIVE
        )
        assert relative_out.code == m.CommandReply.REFUSED and "x=" in relative_out.message
        fast = call_move(tool, keys, m.Pose.from_matrix(offset(T0, dx=0.01)), max_speed=0.5)
        assert fast.code == m.CommandReply.REFUSED
        assert "max_speed 0.5 m/s is outside (0, 0.1]" in fast.message
        spin = call_move(tool, keys, m.Pose.from_matrix(offset(T0, dx=0.01)), max_angular_speed=2.0)
        assert spin.code == m.CommandReply.REFUSED and "max_angular_speed 2 rad/s" in spin.message
        slow = call_move(tool, keys, m.Pose.from_matrix(offset(T0, dx=0.05)), max_speed=0.05, timeout_s=0.1)
        assert slow.code == m.CommandReply.TIMEOUT
        for reply in (outside, relative_out, fast, spin):
            np.testing.assert_allclose(reply.pose.to_matrix(), T0, atol=1e-4)
        assert pose_error(arm.read_state().T_base_wrist, T0)[0] < 1e-4, "nothing moved"


def test_step_and_tilt_limits_move_nothing(arm: ArmBackend, peers) -> None:
    """One move may not travel farther than safety.max_step_m, nor tilt the tool axis more than
    safety.max_tilt_rad from where it pointed when the node started; a turn about the axis is no tilt."""
    from drivers.arm.node import tilt_angle
    from rig.messages import rpy_to_matrix

    def turned(T: np.ndarray, rx: float = 0.0, rz: float = 0.0) -> np.ndarray:
        out = T.copy()
        out[:3, :3] = T[:3, :3] @ rpy_to_matrix(rx, 0.0, rz)  # about the wrist's own x (tilt) or z (no tilt)
        return out

    with serving(arm, peers, max_step_m=0.05, max_tilt_rad=0.3) as (node, tool, keys):
        T0 = arm.read_state().T_base_wrist
        far = call_move(tool, keys, m.Pose.from_matrix(offset(T0, dx=0.04, dy=0.04)), max_speed=0.05)
        assert far.code == m.CommandReply.REFUSED, far.message
        assert "travels 0.057 m, more than one move may (0.05 m, safety.max_step_m)" in far.message
        steep = call_move(tool, keys, m.Pose.from_matrix(turned(T0, rx=0.35)), max_angular_speed=0.3)
        assert steep.code == m.CommandReply.REFUSED and "safety.max_tilt_rad" in steep.message, steep.message
        assert "tilts the tool axis 0.350 rad" in steep.message
        assert pose_error(arm.read_state().T_base_wrist, T0)[0] < 1e-4, "nothing moved"
        near = call_move(tool, keys, m.Pose.from_matrix(offset(T0, dx=0.03)), max_speed=0.05)
        assert near.ok, near.message
        # franky-sim at relative dynamics 0.1 takes ~11 s for this turn (its acceleration and jerk limits,
        # not the 0.3 rad/s speed, set the time): the default 10 s timeout would test the simulator's pace
        spun = call_move(
            tool, keys, m.Pose.from_matrix(turned(near.pose.to_matrix(), rz=0.35)), timeout_s=25.0
        )
        assert spun.ok, f"a turn about the tool axis is no tilt: {spun.message}"
        tilted = turned(spun.pose.to_matrix(), rx=0.2)
        assert call_move(tool, keys, m.Pose.from_matrix(tilted), max_angular_speed=0.3, timeout_s=25.0).ok
        # a further 0.15 rad is only 0.15 from here, but 0.35 from the start orientation: refused
        more = call_move(tool, keys, m.Pose.from_matrix(turned(tilted, rx=0.15)), max_angular_speed=0.3)
        assert more.code == m.CommandReply.REFUSED and "from its start orientation" in more.message
        assert node.start_orientation is not None
        assert tilt_angle(node.start_orientation, arm.read_state().T_base_wrist[:3, :3]) < 0.3


def test_error_mid_motion_is_reported_refused_and_recovered(kind: ArmKind, arm: ArmBackend, peers) -> None:
    """A motion fails mid-way; the arm reports the error, the node refuses moves until a recover command."""
    with serving(arm, peers) as (_, tool, keys):
        T_start = arm.read_state().T_base_wrist
        result = kind.fail_mid_motion(arm)
        assert result.outcome == "error" and result.message, result
        reading = arm.read_state()
        assert reading.error and not reading.moving
        # a backend that lost its connection reports its last pose until it has reconnected: wait for that
        deadline = time.monotonic() + 20  # a loaded machine reconnects slowly
        while getattr(arm, "_lost_since", None) is not None and time.monotonic() < deadline:
            arm.read_state()
            threading.Event().wait(0.01)
        assert getattr(arm, "_lost_since", None) is None, "reconnected"
        here = arm.read_state().T_base_wrist
        refused = call_move(tool, keys, m.Pose.from_matrix(T_start), max_speed=0.05)
        assert refused.code == m.CommandReply.REFUSED and "send recover first" in refused.message
        assert pose_error(arm.read_state().T_base_wrist, here)[0] < 1e-4, "a refused move does not move"
        rec = bus.call(tool, keys.command("arm", "recover"), m.StopRequest(), 20)
        assert rec.ok, rec.message
        assert arm.read_state().error == ""
        back = call_move(tool, keys, m.Pose.from_matrix(T_start), max_speed=0.05)
        assert back.ok, back.message
        assert pose_error(arm.read_state().T_base_wrist, T_start)[0] < 1e-3
