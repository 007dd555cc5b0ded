"""The FR3 backend against franky-sim, a MuJoCo FR3 that speaks libfranka 0.21's protocol on loopback:
read the pose, a 2 cm relative move through the arm node, stop, recover, and a connection lost mid-motion.

franky-control and franky-sim are not core dependencies; without them these tests skip locally, but under
CI (``CI=true``) a missing package fails them: CI must install both.
"""

from __future__ import annotations

import importlib
import os
import sys
import threading
import time

import numpy as np
import pytest

from drivers.arm.franky_backend import FrankyBackend, FrankySimProcess
from drivers.arm.node import ArmNode, reading_from_message
from drivers.arm.panda import PandaBackend, pose_error
from rig import bus
from rig import messages as m
from rig.config import SafetyConfig
from rig.errors import DeviceError, MissingExtraError


def need(module: str) -> None:
    try:
        importlib.import_module(module)
    except ImportError:
        if os.environ.get("CI") == "true":
            pytest.fail(
                f"{module} is not installed: CI must install franky-control==2.0.0 and franky-sim==1.0.4"
            )
        pytest.skip(f"{module} is not installed (pip install franky-control==2.0.0 franky-sim==1.0.4)")


@pytest.fixture(scope="module")
def sim():
    need("franky")
    need("franky_sim")
    with FrankySimProcess() as proc:
        print(f"franky-sim on {proc.host} accepted connections after {proc.startup_s:.2f} s")
        yield proc


@pytest.fixture
def fr3(sim):
    backend = FrankyBackend(sim.host, relative_dynamics_factor=0.1)
    with backend:
        yield backend


def _dz(dz: float) -> np.ndarray:
    out = np.zeros((4, 4))
    out[2, 3] = dz
    return out


def safety_around(p: np.ndarray, half: float = 0.1) -> SafetyConfig:
    lo, hi = np.asarray(p) - half, np.asarray(p) + half
    lo[2] = max(lo[2], 0.0)
    return SafetyConfig(
        workspace={"min": lo.tolist(), "max": hi.tolist()},
        max_force_n=30,
        max_torque_nm=3,
        max_speed_m_s=0.1,
        max_angular_speed_rad_s=0.5,
    )


def test_missing_franky_names_the_extra(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "franky", None)
    with pytest.raises(MissingExtraError) as info:
        FrankyBackend("127.0.0.1").connect()
    assert info.value.extra == "fr3" and "pip install 'rig[fr3]'" in str(info.value)


def test_unreachable_fr3_is_a_clear_device_error() -> None:
    need("franky")
    with pytest.raises(
        DeviceError, match=r"cannot connect to the FR3 at 127\.0\.0\.254: libfranka: Connection"
    ):
        FrankyBackend("127.0.0.254").connect()


def test_reads_the_pose(fr3) -> None:
    r = fr3.read_state()
    T = r.T_base_wrist
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    assert 0.3 < T[0, 3] < 0.7 and 0.3 < T[2, 3] < 0.7 and T[2, 2] < -0.99, "franky-sim's home: flange down"
    assert r.q.shape == (7,) and r.dq.shape == (7,) and r.error == "" and not r.moving
    np.testing.assert_array_equal(r.external_wrench, np.zeros(6))  # franky-sim never estimates a wrench
    assert abs(r.time_ns - time.time_ns()) < 1e9


def test_relative_2cm_move_through_the_node_stop_and_recover(sim, rig_config, peers) -> None:
    """The whole chain: a RELATIVE move on Zenoh -> ArmNode (safety) -> FrankyBackend -> franky-sim."""
    device, tool, keys = peers
    backend = FrankyBackend(sim.host, relative_dynamics_factor=0.1)
    backend.connect()
    T0 = backend.read_state().T_base_wrist
    node = ArmNode(device, keys, "arm", backend, safety_around(T0[:3, 3]), state_rate_hz=200)
    watcher = bus.AliveWatcher(tool, keys)
    states: list[bus.RawMessage] = []
    sub = bus.subscribe(tool, keys.stream("arm", "state"), states.append)
    node.start()
    try:
        watcher.wait_for(["arm"], 10)
        delta = m.Pose(m.Point(0.0, 0.0, -0.02))
        t0 = time.monotonic()
        reply = bus.call(
            tool,
            keys.command("arm", "move"),
            m.MoveRequest(
                target=delta, reference=m.MoveRequest.RELATIVE, max_speed=0.05, max_angular_speed=0.3
            ),
            20,
        )
        took = time.monotonic() - t0
        assert reply.ok, reply.message
        T1 = backend.read_state().T_base_wrist
        moved = T1[:3, 3] - T0[:3, 3]
        print(f"2 cm relative move: {took:.2f} s, moved {np.round(moved * 1e3, 3).tolist()} mm")
        np.testing.assert_allclose(moved, [0.0, 0.0, -0.02], atol=1e-3)
        assert pose_error(T1, T0)[1] < 0.01, "orientation kept"
        np.testing.assert_allclose(reply.pose.to_matrix()[:3, 3], T1[:3, 3], atol=1e-3)
        assert took > 0.02 / 0.05, "no faster than max_speed allows"

        seen = [reading_from_message(r.decode(m.ArmState)) for r in list(states)]
        assert len(seen) > 50 and any(s.moving for s in seen)
        zs = [s.T_base_wrist[2, 3] for s in seen]
        assert max(zs) > T0[2, 3] - 1e-3 and min(zs) < T1[2, 3] + 1e-3, "the stream shows the motion"

        stopped = bus.call(tool, keys.command("arm", "stop"), m.StopRequest(reason="test"))
        assert stopped.ok and "stopped (test)" in stopped.message
        recovered = bus.call(tool, keys.command("arm", "recover"), m.StopRequest())
        assert recovered.ok, recovered.message
    finally:
        sub.undeclare()
        node.close()
        watcher.close()
    assert backend.closed, "closing the node closes the backend"


def test_abort_stops_smoothly_where_the_arm_is(fr3) -> None:
    T0 = fr3.read_state().T_base_wrist
    target = T0.copy()
    target[1, 3] += 0.04
    abort = threading.Event()

    def abort_under_way() -> None:  # abort once the arm has covered 5 mm
        deadline = time.monotonic() + 10
        while fr3.read_state().T_base_wrist[1, 3] - T0[1, 3] < 0.005 and time.monotonic() < deadline:
            abort.wait(0.002)
        abort.set()

    watcher = threading.Thread(target=abort_under_way)
    watcher.start()
    result = fr3.move_to(target, 0.05, 0.3, abort, 10.0)
    watcher.join()
    assert result.outcome == "stopped", result.message
    y = result.reading.T_base_wrist[1, 3] - T0[1, 3]
    assert 0.005 < y < 0.035
    a = fr3.read_state().T_base_wrist
    time.sleep(0.1)  # the arm must stay put: compare two readings 0.1 s apart
    b = fr3.read_state().T_base_wrist
    assert pose_error(a, b)[0] < 5e-4 and fr3.read_state().error == ""
    back = fr3.move_to(T0, 0.05, 0.3, threading.Event(), 10.0)
    assert back.outcome == "reached" and pose_error(back.reading.T_base_wrist, T0)[0] < 1e-3


def test_speed_limit_holds_on_a_diagonal(fr3) -> None:
    """franky limits each Cartesian axis; the backend's factor keeps the Euclidean speed under max_speed
    (it aims at 95 % of it). Measured on the simulated arm's pose over 0.4 s windows of the robot's own
    clock (``RobotState.time``), so the host's scheduling on a loaded 2-core machine stays out of it: a
    starved franky-sim tick is followed by a short catch-up burst (0.2 s windows once read 0.053 m/s in a
    full CI run, with 8 % fewer state samples than usual), while the cruise of this 1.1 s motion fills any
    0.4 s window and still shows a sustained excess."""
    T0 = fr3.read_state().T_base_wrist
    # franky-sim keeps finite-difference history across client sessions: the first motion after a
    # reconnect starts from a stale commanded velocity (seen up to 10x the request). One short motion
    # first flushes it; a real robot reports zero commanded velocity at rest.
    assert fr3.move_to(T0 + _dz(0.002), 0.05, 0.3, threading.Event(), 5).outcome == "reached"
    assert fr3.move_to(T0, 0.05, 0.3, threading.Event(), 5).outcome == "reached"
    target = T0.copy()
    target[:3, 3] += [0.03, 0.03, -0.03]
    samples: list[tuple[float, np.ndarray]] = []
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            st = fr3._robot.state
            samples.append((st.time.to_sec(), np.array(st.O_T_EE.translation)))
            done.wait(0.002)

    thread = threading.Thread(target=sample)
    thread.start()
    try:
        result = fr3.move_to(target, 0.05, 0.3, threading.Event(), 20.0)
    finally:
        done.set()
        thread.join()
    assert result.outcome == "reached", result.message
    t = np.array([s[0] for s in samples])
    p = np.array([s[1] for s in samples])
    ends = np.searchsorted(t, t + 0.4)
    peak = max(np.linalg.norm(p[j] - p[i]) / (t[j] - t[i]) for i, j in enumerate(ends) if j < len(t))
    print(f"diagonal at 0.05 m/s: peak speed {peak:.4f} m/s over 0.4 s ({len(samples)} samples)")
    assert 0.8 * 0.05 < peak <= 0.05 * 1.02
    assert fr3.move_to(T0, 0.1, 0.5, threading.Event(), 20.0).outcome == "reached"


def test_connection_lost_mid_motion_then_recover_reconnects(sim, fr3) -> None:
    """franky-sim frozen (SIGSTOP) mid-motion: libfranka's UDP receive times out after about 1 s; the motion
    ends with that error, the arm reports it and refuses motions; recover() reconnects and clears it."""
    T0 = fr3.read_state().T_base_wrist
    target = T0.copy()
    target[0, 3] += 0.04
    timer = threading.Timer(0.3, sim.pause)
    timer.start()
    try:
        result = fr3.move_to(target, 0.02, 0.3, threading.Event(), 20.0)
    finally:
        timer.cancel()
        sim.resume()
    assert result.outcome == "error" and "UDP receive: Timeout" in result.message, result.message
    reading = fr3.read_state()
    assert "UDP receive: Timeout" in reading.error
    refused = fr3.move_to(T0, 0.05, 0.3, threading.Event(), 10.0)
    assert refused.outcome == "error" and "recover first" in refused.message
    fr3.recover()
    assert fr3.read_state().error == ""
    back = fr3.move_to(T0, 0.05, 0.3, threading.Event(), 10.0)
    assert back.outcome == "reached", back.message
    assert pose_error(back.reading.T_base_wrist, T0)[0] < 1e-3


def test_panda_backend_refuses_an_fr3(sim) -> None:
    """The real panda-py (libfranka 0.9) against a peer speaking the FR3's protocol: a clear error."""
    pytest.importorskip("panda_py")
    with pytest.raises(DeviceError, match=r"libfranka: incorrect object size.*needs backend 'fr3'"):
        PandaBackend(sim.host).connect()


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the node dies loudly
def test_fr3_that_disappears_drops_its_liveliness_token(sim, peers) -> None:
    """A second franky-sim (its own loopback address) is killed under a running node: the node reports the
    error, then, silent past gone_after_s, dies and its token disappears."""
    device, tool, keys = peers
    with FrankySimProcess() as doomed:
        assert doomed.host != sim.host
        backend = FrankyBackend(doomed.host, relative_dynamics_factor=0.1, gone_after_s=1.0)
        backend.connect()
        T0 = backend.read_state().T_base_wrist
        node = ArmNode(device, keys, "arm", backend, safety_around(T0[:3, 3]), state_rate_hz=100)
        watcher = bus.AliveWatcher(tool, keys)
        errors: list[str] = []
        sub = bus.subscribe(
            tool, keys.stream("arm", "state"), lambda r: errors.append(r.decode(m.ArmState).error)
        )
        node.start()
        try:
            watcher.wait_for(["arm"], 10)
            doomed.stop()
            t0 = time.monotonic()
            watcher.wait_gone("arm", 10)
            print(f"FR3 gone: token dropped {time.monotonic() - t0:.2f} s after the simulator was killed")
            assert isinstance(node.error, DeviceError) and "it is gone" in str(node.error)
            assert any("stopped answering" in e for e in errors), "the stream said so before the node died"
        finally:
            sub.undeclare()
            node.close()
            watcher.close()
