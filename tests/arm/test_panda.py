"""The Panda backend against the faithful fake of panda-py (drivers/arm/fake_panda.py), and the fake against
the real panda-py where it is installed: same names, same conventions, same kinematics, same errors."""

from __future__ import annotations

import sys
import threading
import time

import numpy as np
import pytest

from drivers.arm import fake_panda
from drivers.arm.fake_panda import FakePandaModule
from drivers.arm.node import ArmNode
from drivers.arm.panda import PandaBackend, StraightLinePath, column_major_pose, pose_error
from rig import bus
from rig import messages as m
from rig.config import SafetyConfig
from rig.errors import DeviceError, MissingExtraError
from rig.messages import rotvec_to_matrix as rotation

HOME = np.array([[1.0, 0, 0, 0.5], [0, -1.0, 0, 0.0], [0, 0, -1.0, 0.35], [0, 0, 0, 1.0]])
HOST = "172.16.0.2"  # a name in the fake's registry; nothing is sent anywhere


def make(
    table_z: float | None = None, z: float = 0.35, **kwargs
) -> tuple[PandaBackend, fake_panda.FakeFrankaControl]:
    """A backend and its fake robot, the flange pointing down at (0.5, 0, z)."""
    fake = FakePandaModule()
    start = HOME.copy()
    start[2, 3] = z
    control = fake.add_robot(HOST, initial_pose=start, F_T_EE=np.eye(4), table_z=table_z)
    return PandaBackend(HOST, panda_module=fake, **kwargs), control


@pytest.fixture
def panda():
    backend, control = make()
    backend.connect()
    yield backend, control
    backend.close()


def shifted(T: np.ndarray, dx: float = 0.0, dy: float = 0.0, dz: float = 0.0, rz: float = 0.0) -> np.ndarray:
    out = T.copy()
    out[:3, 3] += [dx, dy, dz]
    out[:3, :3] = rotation(np.array([0.0, 0.0, rz])) @ T[:3, :3]
    return out


class Sampler:
    """Reads the fake robot in a thread while a motion runs: (robot time [s], pose) pairs."""

    def __init__(self, control: fake_panda.FakeFrankaControl) -> None:
        self.control, self.samples, self.stop = control, [], threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self.stop.is_set():
            st = self.control.state()
            self.samples.append((st.time.to_sec(), column_major_pose(st.O_T_EE)))
            self.stop.wait(0.004)

    def __enter__(self) -> Sampler:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join()

    def peak_speeds(self) -> tuple[float, float]:
        """Peak linear [m/s] and angular [rad/s] speed between samples, timed by the robot's clock."""
        pairs = [(a, b) for a, b in zip(self.samples[:-1], self.samples[1:], strict=True) if b[0] > a[0]]
        dt = np.array([b[0] - a[0] for a, b in pairs])
        lin = np.array([np.linalg.norm(b[1][:3, 3] - a[1][:3, 3]) for a, b in pairs])
        ang = np.array([pose_error(a[1], b[1])[1] for a, b in pairs])
        return float(np.max(lin / dt)), float(np.max(ang / dt))


# --- the fake against the real panda-py ---------------------------------------------------------------------
def test_fake_matches_real_panda_py_surface() -> None:
    real = pytest.importorskip("panda_py")
    import panda_py.controllers
    import panda_py.libfranka  # noqa: F401 - submodules, not loaded by `import panda_py`

    fake = FakePandaModule()
    for cls_fake, cls_real in (
        (fake_panda.Panda, real.Panda),
        (fake.controllers.CartesianImpedance, real.controllers.CartesianImpedance),
        (fake.libfranka.Robot, real.libfranka.Robot),
        (fake.libfranka.Duration, real.libfranka.Duration),
    ):
        public = {n for n in vars(cls_fake) if not n.startswith("_")}
        missing = sorted(n for n in public if not hasattr(cls_real, n))
        assert not missing, f"{cls_fake.__name__} has {missing}, which real panda-py lacks"
    state_fields = set(fake_panda.RobotState.__slots__)
    assert state_fields <= set(dir(real.libfranka.RobotState)), state_fields - set(
        dir(real.libfranka.RobotState)
    )
    assert {m.name: m.value for m in fake_panda.RobotMode} == {
        n: int(v) for n, v in real.libfranka.RobotMode.__members__.items()
    }
    real_flags = {n for n in dir(real.libfranka.Errors) if not n.startswith("_")}
    assert set(fake_panda.ERROR_FLAGS) == real_flags
    assert repr(fake_panda.Errors()) == repr(real.libfranka.Errors()) == "[]"


def test_fake_kinematics_match_panda_py_fk() -> None:
    """Same joint conventions as panda_py.fk (Franka Hand as end effector). panda-py's analytical model puts
    the Hand 0.4 mm shorter (0.1030 m) than Desk's 0.1034 m, the value the fake uses."""
    real = pytest.importorskip("panda_py")
    rng = np.random.default_rng(3)
    lo, hi = fake_panda.JOINT_LIMITS_LOWER, fake_panda.JOINT_LIMITS_UPPER
    for _ in range(20):
        q = rng.uniform(lo + 0.1, hi - 0.1)
        mine, theirs = fake_panda.fk(q), real.fk(q)
        np.testing.assert_allclose(mine[:3, :3], theirs[:3, :3], atol=1e-9)
        along_z = (theirs[:3, 3] - mine[:3, 3]) @ mine[:3, 2]
        assert np.linalg.norm(theirs[:3, 3] - mine[:3, 3]) < 4.5e-4 and along_z == pytest.approx(
            -4e-4, abs=1e-6
        )


def test_backend_resolves_its_names_on_the_real_panda_py() -> None:
    real = pytest.importorskip("panda_py")
    sdk = PandaBackend(HOST).load_sdk()
    assert sdk.Panda is real.Panda
    assert sdk.CartesianImpedance is real.controllers.CartesianImpedance
    assert sdk.RobotMode is real.libfranka.RobotMode


def test_real_panda_py_unreachable_host_is_a_clear_device_error() -> None:
    """The real SDK's error path: nothing listens on 127.0.0.254:1337, libfranka raises RuntimeError."""
    pytest.importorskip("panda_py")
    backend = PandaBackend("127.0.0.254")
    with pytest.raises(
        DeviceError, match=r"cannot connect to the Panda at 127\.0\.0\.254: libfranka: Connection"
    ):
        backend.connect()


def test_missing_sdk_names_the_extra(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "panda_py", None)  # import panda_py -> ImportError
    with pytest.raises(MissingExtraError) as info:
        PandaBackend(HOST).connect()
    assert info.value.extra == "panda" and info.value.module == "panda_py"
    assert "pip install 'rig[panda]'" in str(info.value)


def test_fake_is_stricter_than_hardware() -> None:
    fake = FakePandaModule()
    control = fake.add_robot(HOST, initial_pose=HOME, F_T_EE=np.eye(4))
    with pytest.raises(RuntimeError, match="libfranka: Connection to FCI refused"):
        fake.Panda("10.0.0.99")
    with pytest.raises(TypeError):
        fake.Panda(1234)
    ctrl = fake.controllers.CartesianImpedance(np.diag([2000.0] * 3 + [200.0] * 3))
    with pytest.raises(ValueError, match="unit quaternion"):
        ctrl.set_control([0.5, 0, 0.3], [0.0, 1.0, 0.0, 0.1])
    with pytest.raises(TypeError, match="expected 3 floats"):
        ctrl.set_control([0.5, 0], [0.0, 1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="positive definite"):
        fake.controllers.CartesianImpedance(np.diag([2000.0] * 3 + [200.0, 0.0, 200.0]))
    panda = fake.Panda(HOST)
    robot = panda.get_robot()
    with pytest.raises(TypeError, match="4 or 8 expected"):
        robot.set_collision_behavior([1.0] * 7, [2.0] * 7)
    with pytest.raises(RuntimeError, match="lower <= upper"):
        robot.set_collision_behavior([30.0] * 7, [20.0] * 7, [10.0] * 6, [20.0] * 6)
    panda.start_controller(ctrl)
    with pytest.raises(RuntimeError, match="not possible in the current mode"):
        robot.set_collision_behavior([10.0] * 7, [20.0] * 7, [10.0] * 6, [20.0] * 6)
    with pytest.raises(RuntimeError, match="another control or motion loop is active"):
        robot.read_once()
    panda.stop_controller()
    assert control.controller is None and robot.read_once().robot_mode == fake_panda.RobotMode.kIdle


def test_o_t_ee_is_column_major() -> None:
    """libfranka flattens O_T_EE column by column: the translation is at indices 12, 13, 14."""
    fake = FakePandaModule()
    T = HOME.copy()
    T[:3, :3] = rotation(np.array([0.3, -0.2, 0.5])) @ T[:3, :3]
    T[:3, 3] = [0.45, 0.1, 0.3]
    fake.add_robot(HOST, initial_pose=T, F_T_EE=np.eye(4))
    raw = fake.Panda(HOST).get_state().O_T_EE
    assert raw[12:15] == pytest.approx([0.45, 0.1, 0.3], abs=1e-6) and raw[3] == raw[7] == raw[11] == 0.0
    np.testing.assert_allclose(column_major_pose(raw), T, atol=1e-6)
    with pytest.raises(DeviceError, match="not a homogeneous transform"):
        column_major_pose(np.asarray(raw).reshape(4, 4).T.reshape(16))  # read row-major by mistake
    backend = PandaBackend(HOST, panda_module=fake)
    with backend:
        np.testing.assert_allclose(backend.read_state().T_base_wrist, T, atol=1e-6)


# --- the backend ------------------------------------------------------------------------------------------
def test_connect_sets_default_behavior_then_the_configured_collision_thresholds() -> None:
    backend, control = make(collision_force_n=35.0, collision_torque_nm=12.0)
    with backend:
        assert control.connected == 1
        np.testing.assert_allclose(control.upper_force, [35, 35, 35, 12, 12, 12])
        np.testing.assert_allclose(control.lower_force, [17.5, 17.5, 17.5, 6, 6, 6])
        np.testing.assert_allclose(control.upper_torque, [12] * 7)
        np.testing.assert_allclose(control.lower_torque, [6] * 7)
        assert control.commands[-1] == "Set Collision Behavior"  # after set_default_behavior's own


def test_state_reading_and_rate(panda) -> None:
    backend, control = panda
    r = backend.read_state()
    np.testing.assert_allclose(r.T_base_wrist, HOME, atol=1e-6)
    np.testing.assert_allclose(r.q, control.q)
    assert r.dq.shape == (7,) and r.external_wrench.shape == (6,) and not r.moving and r.error == ""
    assert abs(r.time_ns - time.time_ns()) < 1e9
    n, t0 = 0, time.monotonic()
    while time.monotonic() - t0 < 0.25:
        backend.read_state()
        n += 1
    assert n / 0.25 > 1000, f"only {n / 0.25:.0f} readings/s"


def test_move_honours_speed_limits_and_arrives(panda) -> None:
    backend, control = panda
    T0 = backend.read_state().T_base_wrist
    target = shifted(T0, dx=0.04, dy=-0.03, rz=0.3)
    path = StraightLinePath(T0, target, 0.05, 0.4)
    with Sampler(control) as sampler:
        t0 = time.monotonic()
        result = backend.move_to(target, 0.05, 0.4, threading.Event(), 10.0)
        took = time.monotonic() - t0
    assert result.outcome == "reached", result.message
    dist, angle = pose_error(result.reading.T_base_wrist, target)
    assert dist < 1e-3 and angle < 0.01
    lin, ang = sampler.peak_speeds()
    print(f"peak speeds {lin:.4f} m/s, {ang:.4f} rad/s; took {took:.2f} s for a {path.duration:.3f} s path")
    assert 0.9 * 0.05 < lin < 0.05 * 1.03, f"peak {lin:.4f} m/s for a 0.05 m/s limit"
    assert ang < 0.4 * 1.03, f"peak {ang:.3f} rad/s for a 0.4 rad/s limit"
    # the path's timing is checked on the robot's clock (peak speeds above); the wall clock only bounds a hang
    assert path.duration <= took < path.duration + 60.0
    assert path.duration == pytest.approx(15 / 8 * 0.05 / 0.05)


def test_abort_and_stop_end_the_motion_where_the_arm_is(panda) -> None:
    backend, _ = panda
    T0 = backend.read_state().T_base_wrist
    target = shifted(T0, dx=0.05)
    abort = threading.Event()
    threading.Timer(0.4, abort.set).start()
    result = backend.move_to(target, 0.05, 0.4, abort, 10.0)
    assert result.outcome == "stopped", result.message
    x = result.reading.T_base_wrist[0, 3]
    # the abort, not the clock, ended it: the arm stopped part-way (a 5 cm path at 5 cm/s takes 1.9 s, so
    # even a 1 s stall before the abort is seen leaves it short of the target)
    assert T0[0, 3] + 2e-4 < x < target[0, 3] - 0.01, "stopped part-way"
    later = backend.read_state()
    assert not later.moving and float(np.max(np.abs(later.dq))) == 0.0  # held where it stopped

    threading.Timer(0.3, backend.stop).start()
    result = backend.move_to(target, 0.05, 0.4, threading.Event(), 10.0)
    assert result.outcome == "stopped"
    assert backend.move_to(target, 0.05, 0.4, threading.Event(), 10.0).outcome == "reached"


def test_timeouts(panda) -> None:
    backend, _ = panda
    T0 = backend.read_state().T_base_wrist
    far = shifted(T0, dx=0.05)
    result = backend.move_to(far, 0.05, 0.4, threading.Event(), 0.5)
    assert result.outcome == "timeout" and "needs 1.88 s" in result.message
    np.testing.assert_allclose(backend.read_state().T_base_wrist, T0, atol=1e-9)  # nothing moved
    assert not backend.read_state().moving
    picky, _ = make(tolerance_m=1e-9, settle_speed=1e-12)  # can never count as arrived
    with picky:
        t0 = time.monotonic()
        result = picky.move_to(shifted(T0, dx=0.01), 0.05, 0.4, threading.Event(), 1.0)
        took = time.monotonic() - t0
        assert result.outcome == "timeout" and "not arrived after 1 s" in result.message, result.message
        # it waited out the timeout (the monotonic clock never runs short) and then stopped the arm; the upper
        # bound only catches a hang, a stall of the shared machine must not fail it
        assert took >= 1.0 and not picky.read_state().moving
        assert took < 60.0


def test_press_into_table_under_impedance() -> None:
    """Target 5 mm into the table: the impedance spring balances the contact; the reply says so."""
    backend, _ = make(table_z=0.30, z=0.31)
    with backend:
        T0 = backend.read_state().T_base_wrist
        result = backend.move_to(shifted(T0, dz=-0.015), 0.02, 0.4, threading.Event(), 10.0)
        assert result.outcome == "reached" and "under" in result.message, result.message
        fz = result.reading.external_wrench[2]
        assert 5.0 < fz < 10.0 and result.reading.T_base_wrist[2, 3] < 0.30  # ~2000 N/m x 4.5 mm
        np.testing.assert_allclose(result.reading.external_wrench[[0, 1, 3, 4, 5]], 0, atol=1e-9)


def test_collision_threshold_trips_a_reflex_and_recover_clears_it() -> None:
    """The same 2 cm press is a reflex at 20 N and fine at 60 N: the configured thresholds are in force."""
    for force, outcome in ((20.0, "error"), (60.0, "reached")):
        backend, control = make(table_z=0.30, z=0.305, collision_force_n=force)
        with backend:
            T0 = backend.read_state().T_base_wrist
            result = backend.move_to(shifted(T0, dz=-0.025), 0.03, 0.4, threading.Event(), 10.0)
            assert result.outcome == outcome, result.message
            if outcome == "error":
                assert 'motion aborted by reflex! ["cartesian_reflex"]' in result.message
                assert "cartesian_reflex" in backend.read_state().error
                assert control.mode == fake_panda.RobotMode.kReflex
                refused = backend.move_to(T0, 0.05, 0.4, threading.Event(), 10.0)
                assert refused.outcome == "error" and "recover first" in refused.message
                backend.recover()
                assert backend.read_state().error == "" and control.mode == fake_panda.RobotMode.kIdle
                assert backend.move_to(T0, 0.05, 0.4, threading.Event(), 10.0).outcome == "reached"


def test_error_mid_motion_stops_reports_and_recovers(panda) -> None:
    backend, control = panda
    T0 = backend.read_state().T_base_wrist
    control.inject_reflex("communication_constraints_violation", after_s=0.8)
    result = backend.move_to(shifted(T0, dy=0.05), 0.05, 0.4, threading.Event(), 10.0)
    assert result.outcome == "error"
    assert result.message.startswith('libfranka: Move command aborted: motion aborted by reflex! ["communic')
    stopped_at = result.reading.T_base_wrist
    # moved, but not all the way (~18 mm at 0.8 s; a starved control loop slows the reference: 4 mm seen)
    assert 0.001 < stopped_at[1, 3] - T0[1, 3] < 0.045
    reading = backend.read_state()
    assert "communication_constraints_violation" in reading.error and not reading.moving
    np.testing.assert_allclose(reading.T_base_wrist, stopped_at, atol=1e-6)  # it stays where it stopped
    backend.recover()
    assert backend.read_state().error == ""
    assert backend.move_to(T0, 0.05, 0.4, threading.Event(), 10.0).outcome == "reached"


def test_user_stop_blocks_recovery_until_released(panda) -> None:
    backend, control = panda
    T0 = backend.read_state().T_base_wrist
    threading.Timer(0.3, control.press_user_stop).start()
    result = backend.move_to(shifted(T0, dx=0.05), 0.05, 0.4, threading.Event(), 10.0)
    assert result.outcome == "error" and "User Stop pressed" in result.message
    with pytest.raises(DeviceError, match="user stop pressed"):
        backend.recover()
    control.release_user_stop()
    backend.recover()
    assert backend.read_state().error == ""


def test_bad_arguments_are_clear() -> None:
    with pytest.raises(DeviceError, match="collision_force_n must be a positive number"):
        PandaBackend(HOST, collision_force_n=-1)
    backend, _ = make(collision_force_n=20.0)
    with pytest.raises(DeviceError, match="is not connected yet"):
        backend.read_state()


def test_robot_that_stops_answering_then_comes_back(panda) -> None:
    """libfranka's network error: reported in every reading (last pose kept), recover() reconnects."""
    backend, control = panda
    T0 = backend.read_state().T_base_wrist
    control.vanish()
    r = backend.read_state()
    assert "stopped answering: libfranka: UDP receive: Timeout" in r.error
    np.testing.assert_allclose(r.T_base_wrist, T0)
    with pytest.raises(
        DeviceError, match=r"cannot connect to the Panda at 172\.16\.0\.2: libfranka: Connection timeout"
    ):
        backend.recover()
    assert "stopped answering" in backend.read_state().error
    control.reappear()
    backend.recover()
    assert backend.read_state().error == "" and control.connected == 2
    np.testing.assert_allclose(control.upper_force[:3], [20.0] * 3)  # configured again on reconnect
    assert backend.move_to(shifted(T0, dx=0.01), 0.05, 0.4, threading.Event(), 10.0).outcome == "reached"


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the node dies loudly
def test_vanished_robot_ends_its_motion_and_then_its_node(peers) -> None:
    """A motion under way ends with the network error; silent past gone_after_s, the node dies and its
    liveliness token disappears (the recorder relies on that)."""
    device, tool, keys = peers
    backend, control = make(gone_after_s=0.5)
    backend.connect()
    T0 = backend.read_state().T_base_wrist
    safety = SafetyConfig(
        workspace={"min": (T0[:3, 3] - 0.1).tolist(), "max": (T0[:3, 3] + 0.1).tolist()},
        max_force_n=30,
        max_torque_nm=3,
        max_speed_m_s=0.1,
        max_angular_speed_rad_s=0.5,
    )
    node = ArmNode(device, keys, "arm", backend, safety, state_rate_hz=200)
    watcher = bus.AliveWatcher(tool, keys)
    node.start()
    try:
        watcher.wait_for(["arm"], 10)
        threading.Timer(0.3, control.vanish).start()
        target = m.Pose.from_matrix(shifted(T0, dx=0.03))
        reply = bus.call(tool, keys.command("arm", "move"), m.MoveRequest(target=target, max_speed=0.05), 10)
        assert reply.code == m.CommandReply.ERROR and "UDP receive: Timeout" in reply.message
        watcher.wait_gone("arm", 60)  # the node drops its token when the robot is gone (only a hang fails)
        assert isinstance(node.error, DeviceError) and "it is gone" in str(node.error)
    finally:
        node.close()
        watcher.close()
