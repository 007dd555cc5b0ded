"""The safety monitor's stop-and-retract: every step's reply is checked, a failure stops the run with the
reason, automatic recovery after a reflex is a config choice; and the same end to end through a real
ArmNode serving the fake Panda over loopback Zenoh."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import numpy as np
import pytest

from drivers.arm.fake_panda import FakePandaModule
from drivers.arm.node import ArmNode
from drivers.arm.panda import PandaBackend
from rig import bus
from rig import messages as m
from rig.client import RigClient, SafetyMonitor
from rig.config import parse_config
from rig.errors import RetractFailedError, SafetyError
from tests.support import minimal_raw_config

HOME = np.array([[1.0, 0, 0, 0.5], [0, -1.0, 0, 0.0], [0, 0, -1.0, 0.35], [0, 0, 0, 1.0]])


def rig_config(arm_backend: str = "sim", auto_recover: bool | None = None, **safety):
    raw = minimal_raw_config()
    arm = {"kind": "arm", "backend": arm_backend}
    if arm_backend == "panda":
        arm["ip"] = "panda-fake"
    raw["devices"] = {
        "arm": arm,
        "ft": {"kind": "ft", "backend": "sim"},
        "scanner": {"kind": "scanner", "backend": "sim"},
    }
    raw["safety"].update(safety)
    if auto_recover is not None:
        raw["safety"]["auto_recover"] = auto_recover
    return parse_config(raw)


def reply(code: str = "OK", message: str = "") -> m.CommandReply:
    return bus.reply(0, code, message)


class FakeClient:
    """What the monitor uses of a RigClient; ``replies`` says how each command answers."""

    def __init__(self, cfg, error: str = "", **replies) -> None:
        self.cfg = cfg
        self.wrench_listeners: list = []
        self.state_listeners: list = []
        self.error = error
        self.replies = {"stop": reply(), "recover": reply(), "move": reply(), **replies}
        self.calls: list[str] = []

    def _answer(self, name: str) -> m.CommandReply:
        self.calls.append(name)
        r = self.replies[name]
        if isinstance(r, BaseException):
            raise r
        return r

    def stop(self, reason: str = "") -> m.CommandReply:
        return self._answer("stop")

    def recover(self) -> m.CommandReply:
        return self._answer("recover")

    def move_to(self, T: np.ndarray, speed: float | None = None, **_kw) -> m.CommandReply:
        self.moved_to = T
        return self._answer("move")

    def arm_state(self) -> m.ArmState:
        mode = m.ArmState.ERROR if self.error else m.ArmState.IDLE
        return m.ArmState(m.Header.now("base"), m.Pose.from_matrix(HOME), mode=mode, error=self.error)

    def pose(self) -> np.ndarray:
        return HOME.copy()


def trip(monitor: SafetyMonitor) -> None:
    monitor._on_wrench(np.array([0.0, 0.0, 100.0, 0.0, 0.0, 0.0]))  # over every force limit


def test_auto_recover_defaults_to_on_for_the_sim_arm_only() -> None:
    assert rig_config("sim").auto_recover is True
    assert rig_config("panda").auto_recover is False
    assert rig_config("panda", auto_recover=True).auto_recover is True
    assert rig_config("sim", auto_recover=False).auto_recover is False


def test_a_clean_retract_is_a_safety_error_for_the_episode() -> None:
    client = FakeClient(rig_config())
    monitor = SafetyMonitor(client)  # type: ignore[arg-type]
    trip(monitor)
    with pytest.raises(SafetyError, match=r"force 100\.0 N over the limit") as err:
        monitor.check()
    assert not isinstance(err.value, RetractFailedError)
    assert client.calls == ["stop", "move"] and client.moved_to[2, 3] == pytest.approx(0.35 + 0.05)


def test_when_the_arm_host_already_retracted_the_monitor_does_not_retract_again() -> None:
    """The arm host's guard saw the violation first (no network in its loop), stopped and retracted: the
    monitor's stop waits for that and says so, and the monitor does not move the arm a second time."""
    done = f"{m.GUARD_PREFIX}: force 41.0 N over the limit 30 N (safety.max_force_n); retracted 0.050 m up"
    client = FakeClient(rig_config(), stop=reply("OK", done))
    monitor = SafetyMonitor(client)  # type: ignore[arg-type]
    trip(monitor)
    with pytest.raises(SafetyError, match=r"force 100\.0 N over the limit") as err:
        monitor.check()
    assert not isinstance(err.value, RetractFailedError)
    assert client.calls == ["stop"]
    # a guard stop without a retract (its F/T stream went stale): the monitor still makes the arm safe
    stale = f"{m.GUARD_PREFIX}: the F/T stream on the arm's host is 0.300 s old during the motion"
    client = FakeClient(rig_config(), stop=reply("OK", stale))
    monitor = SafetyMonitor(client)  # type: ignore[arg-type]
    trip(monitor)
    with pytest.raises(SafetyError):
        monitor.check()
    assert client.calls == ["stop", "move"]
    # the monitor's own retract is stopped by the guard for the same violation, which retracts itself: safe
    client = FakeClient(rig_config(), move=reply("ERROR", done))
    monitor = SafetyMonitor(client)  # type: ignore[arg-type]
    trip(monitor)
    with pytest.raises(SafetyError) as err:
        monitor.check()
    assert not isinstance(err.value, RetractFailedError) and client.calls == ["stop", "move"]


@pytest.mark.parametrize(
    "client_kw, cfg_kw, calls, reason",
    [
        ({"stop": reply("ERROR", "brakes")}, {}, ["stop"], "the arm refused to stop: brakes"),
        (
            {"move": reply("REFUSED", "target outside the workspace box")},
            {},
            ["stop", "move"],
            "the retract of 0.05 m was refused or failed: target outside the workspace box",
        ),
        ({"move": reply("TIMEOUT", "not arrived")}, {}, ["stop", "move"], "refused or failed: not arrived"),
        (
            {"move": RuntimeError("bus gone")},
            {},
            ["stop", "move"],
            "the retract failed: RuntimeError: bus gone",
        ),
        (
            {"error": "cartesian_reflex"},
            {"arm_backend": "panda"},
            ["stop"],
            r"in error \(cartesian_reflex\) and safety.auto_recover is off, so it was not recovered or moved",
        ),
        (
            {"error": "cartesian_reflex", "recover": reply("ERROR", "still in error: joint_reflex")},
            {"arm_backend": "panda", "auto_recover": True},
            ["stop", "recover"],
            "recovering the arm after the violation failed: still in error: joint_reflex",
        ),
    ],
)
def test_a_failed_stop_recovery_or_retract_stops_the_run(
    client_kw: dict, cfg_kw: dict, calls: list[str], reason: str
) -> None:
    client = FakeClient(rig_config(**cfg_kw), **client_kw)
    monitor = SafetyMonitor(client)  # type: ignore[arg-type]
    trip(monitor)
    with pytest.raises(RetractFailedError, match=reason) as err:
        monitor.check()
    assert str(err.value).startswith("force 100.0 N over the limit")
    assert client.calls == calls
    monitor.clear()
    monitor.check()  # the next episode starts clean


def test_with_auto_recover_a_reflex_is_recovered_then_retracted() -> None:
    client = FakeClient(rig_config("panda", auto_recover=True), error="cartesian_reflex")
    monitor = SafetyMonitor(client)  # type: ignore[arg-type]
    trip(monitor)
    with pytest.raises(SafetyError) as err:
        monitor.check()
    assert not isinstance(err.value, RetractFailedError)
    assert client.calls == ["stop", "recover", "move"]


def test_a_retract_that_never_finishes_stops_the_run() -> None:
    release = threading.Event()

    class Stuck(FakeClient):
        def stop(self, reason: str = "") -> m.CommandReply:
            release.wait(30)
            return reply()

    monitor = SafetyMonitor(Stuck(rig_config()), retract_timeout_s=0.2)  # type: ignore[arg-type]
    trip(monitor)
    try:
        with pytest.raises(RetractFailedError, match=r"did not finish within 0\.2 s"):
            monitor.check()
    finally:
        release.set()


# --- end to end: the fake Panda's own reflex, through a real ArmNode over Zenoh -------------------------
@pytest.fixture
def panda_rig(peers) -> Iterator:
    device, tool, keys = peers

    def start(auto_recover: bool | None):
        fake = FakePandaModule()
        control = fake.add_robot("panda-fake", initial_pose=HOME, F_T_EE=np.eye(4))
        backend = PandaBackend("panda-fake", panda_module=fake)
        cfg = rig_config("panda", auto_recover, max_speed_m_s=0.1, retract_m=0.01)  # short: a busy machine
        node = ArmNode(device, keys, "arm", backend, cfg.safety, state_rate_hz=50)
        node.start()
        client = RigClient(tool, cfg)
        client.arm_state(30)
        made.append((node, client))
        return client, SafetyMonitor(client), control

    made: list = []
    yield start
    for node, client in made:
        client.close()
        node.close()


@pytest.mark.parametrize("auto_recover", [False, True])
def test_a_reflex_on_the_fake_panda(panda_rig, auto_recover: bool) -> None:
    """A reflex stops the Panda mid-motion: the monitor sees the arm's error state and stops; with
    auto_recover off nothing is moved and the run must stop; with it on the arm is recovered and retracted."""
    client, monitor, control = panda_rig(auto_recover)
    T0 = client.pose()
    target = T0.copy()
    target[0, 3] += 0.02
    control.inject_reflex("cartesian_reflex", after_s=0.2)
    result = client.move_to(target, speed=0.05)
    assert not result.ok and "reflex" in result.message, result.message
    for _ in range(1200):  # the monitor sees the error state in the next arm states (no event to await)
        if monitor.violation is not None:
            break
        threading.Event().wait(0.05)
    assert monitor.violation is not None and "the arm reports an error" in monitor.violation
    if auto_recover:
        with pytest.raises(SafetyError) as err:
            monitor.check()
        assert not isinstance(err.value, RetractFailedError), err.value
        assert client.arm_state().error == ""
        assert client.pose()[2, 3] == pytest.approx(T0[2, 3] + 0.01, abs=2e-3), "retracted upward"
    else:
        z_before = client.pose()[2, 3]
        with pytest.raises(RetractFailedError, match=r"safety\.auto_recover is off"):
            monitor.check()
        assert client.arm_state().mode == m.ArmState.ERROR, "left in error for the operator"
        assert abs(client.pose()[2, 3] - z_before) < 1e-4, "nothing moved"
