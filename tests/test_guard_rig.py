"""Issue 14 item 1 on the sim rig: the limits hold where the arm is, with nothing of the commanding process
or the network in the loop.

The device host (arm, F/T, scanner and the sim world) runs in this test's process; the commanding process is
a child (``COMMANDER`` below) that claims the rig and starts a downward move. Then

* it is frozen with SIGSTOP, and the tool meets an obstacle (the sim world's wrench gets +60 N, something
  the quasi-static model does not have): the arm host's guard stops and retracts the arm;
* the same with its link cut (it talks to the device host through a TCP proxy that stops forwarding, so
  nothing closes: a cable pulled);
* it is killed mid-move: its liveliness token ends and the arm stops;
* the arm moves faster than it was told (a sim arm test fault): the guard's speed check stops it.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from rig import bus
from rig.config import load_config, repo_configs_dir
from rig.messages import GUARD_PREFIX
from tests.support import free_port

pytestmark = pytest.mark.slow

OBSTACLE_N = 60.0  # the extra contact force below the obstacle's height (the sim config's limit is 20 N here)

COMMANDER = textwrap.dedent(
    """
    import os, signal, sys, threading
    import numpy as np
    from rig import bus
    from rig import messages as m
    from rig.client import RigClient
    from rig.collect import command_rig
    from rig.config import load_config

    cfg_path, endpoint, drop_m, speed, then = sys.argv[1:6]
    cfg = load_config(cfg_path)
    session = bus.open_session(cfg, None, connect=[endpoint])
    client = RigClient(session, cfg)
    moving = threading.Event()
    client.state_listeners.append(lambda s: moving.set() if s.mode == m.ArmState.MOVING else None)
    with command_rig(cfg, session, "guard test commander"):
        T = client.pose()
        T[2, 3] -= float(drop_m)
        threading.Thread(target=client.move_to, args=(T, float(speed), 0.5, 60.0), daemon=True).start()
        assert moving.wait(30), "the arm never reported MOVING"
        print("moving", flush=True)
        if then == "freeze":
            os.kill(os.getpid(), signal.SIGSTOP)
        sys.stdin.read()  # until the test kills it
    """
)


class FreezableProxy:
    """A TCP forwarder on 127.0.0.1; :meth:`freeze` stops forwarding in both directions without closing
    anything (a cut cable: no FIN, no RST, the peers only stop hearing each other)."""

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self.frozen = threading.Event()
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = self._server.getsockname()[1]
        self._socks: list[socket.socket] = [self._server]
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                a, _ = self._server.accept()
            except OSError:
                return
            b = socket.create_connection(("127.0.0.1", self.target_port))
            self._socks += [a, b]
            for src, dst in ((a, b), (b, a)):
                threading.Thread(target=self._pump, args=(src, dst), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        while True:
            try:
                data = src.recv(65536)
            except OSError:
                return
            if not data:
                return
            if self.frozen.is_set():
                continue  # dropped on the floor, as on a dead link
            try:
                dst.sendall(data)
            except OSError:
                return

    def close(self) -> None:
        for s in self._socks:
            with contextlib.suppress(OSError):
                s.close()


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[tuple]:
    """The sim device host in this process, with an obstacle the test can raise: (host, cfg path, port)."""
    from drivers.host import DeviceHost

    port = free_port()
    raw = yaml.safe_load((repo_configs_dir() / "sim.yaml").read_text())
    raw["hosts"]["local"]["listen"] = [f"tcp/127.0.0.1:{port}"]
    raw["safety"]["max_force_n"] = 20.0
    raw["safety"]["ft_max_age_s"] = 1.0  # a test run's load stalls the in-process F/T reads for ~0.6 s
    cfg_path = tmp_path / "sim.yaml"
    cfg_path.write_text(yaml.safe_dump(raw))
    with DeviceHost(load_config(cfg_path), seed=0) as host:
        obstacle = {"z": -1.0}  # wrist heights below this meet the obstacle
        plain = host.world.wrench_at

        def wrench_at(t_ns: int) -> np.ndarray:
            w = plain(t_ns)
            if host.world.pose[2, 3] < obstacle["z"]:
                w = w + np.array([0.0, 0.0, OBSTACLE_N, 0.0, 0.0, 0.0])
            return w

        for server in host.sim_ft_servers.values():
            server.sensor.wrench_source = wrench_at
        host.obstacle = obstacle  # type: ignore[attr-defined]
        yield host, cfg_path, port


def arm_of(host):
    return next(n for n in host.nodes if n.device == "arm")


def start_commander(
    cfg_path: Path, endpoint: str, drop_m: float, speed: float, then: str
) -> subprocess.Popen:
    child = subprocess.Popen(
        [sys.executable, "-c", COMMANDER, str(cfg_path), endpoint, str(drop_m), str(speed), then],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    line = child.stdout.readline() if child.stdout else ""
    if line.strip() != "moving":
        child.kill()
        raise AssertionError(f"the commander did not start its move: {line!r} {child.stderr.read()!r}")
    return child


def wait_motion_done(arm, timeout: float = 60.0) -> None:
    """Until the move (and any retract) has ended: the node holds its motion lock until it answered."""
    assert arm._motion_lock.acquire(timeout=timeout), "the motion never ended"
    arm._motion_lock.release()


@contextlib.contextmanager
def connected_client(cfg_path: Path, port: int) -> Iterator[Any]:
    """A ``RigClient`` of this process on the device host, once the arm and the F/T are up."""
    from rig.client import RigClient

    cfg = load_config(cfg_path)
    session = bus.open_session(cfg, None, connect=[f"tcp/127.0.0.1:{port}"])
    try:
        client = RigClient(session, cfg)
        try:
            watcher = bus.AliveWatcher(session, client.keys)
            watcher.wait_for(["arm", "ft"], 30)
            watcher.close()
            yield client
        finally:
            client.close()
    finally:
        session.close()


def stopped(pid: int) -> bool:
    return Path(f"/proc/{pid}/stat").read_text().split(") ", 1)[1].startswith("T")


@pytest.mark.parametrize("cut", ["sigstop", "link"])
def test_a_force_violation_stops_and_retracts_the_arm_without_the_commander(rig, cut: str) -> None:
    """The commander moves the wrist down 6 cm at 2 cm/s and is then frozen (SIGSTOP) or cut off; 1 cm down
    the tool meets the obstacle (+60 N against a 20 N limit). The arm host stops the motion there and
    retracts 5 cm, with no message from the commander or across its link."""
    host, cfg_path, port = rig
    arm = arm_of(host)
    z0 = float(host.world.pose[2, 3])
    host.obstacle["z"] = z0 - 0.01
    proxy = FreezableProxy(port) if cut == "link" else None
    endpoint = f"tcp/127.0.0.1:{proxy.port if proxy else port}"
    child = start_commander(cfg_path, endpoint, 0.06, 0.02, "freeze" if cut == "sigstop" else "wait")
    try:
        if proxy is not None:
            proxy.frozen.set()
        wait_motion_done(arm)
        trips = arm.guard.trips
        assert trips and trips[-1].kind == "force", trips
        assert "force" in trips[-1].reason and "over the limit 20 N" in trips[-1].reason
        assert arm.last_guard_message.endswith("retracted 0.050 m up"), arm.last_guard_message
        z_end = float(host.world.pose[2, 3])
        # stopped within 1 cm past the obstacle (1 cm below the start), then 5 cm up
        assert z0 - 0.02 < z_end - 0.05 < z0 - 0.0095, (z0, z_end)
        if cut == "sigstop":
            assert stopped(child.pid), "the commander stayed frozen throughout"
    finally:
        child.kill()
        child.wait()
        if proxy is not None:
            proxy.close()


def test_a_commander_killed_mid_move_stops_the_arm(rig) -> None:
    """A 6 cm move at 1 cm/s (6 s); the commander is killed (SIGKILL) once it runs: its liveliness token
    ends, and the arm stops where it is instead of finishing the move."""
    host, cfg_path, port = rig
    arm = arm_of(host)
    z0 = float(host.world.pose[2, 3])
    child = start_commander(cfg_path, f"tcp/127.0.0.1:{port}", 0.06, 0.01, "wait")
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    wait_motion_done(arm, timeout=30)
    trips = arm.guard.trips
    assert trips and trips[-1].kind == "commander", trips
    assert "guard test commander" in trips[-1].reason
    assert float(host.world.pose[2, 3]) > z0 - 0.05, "stopped well before the 6 cm target"


def test_a_stalled_ft_stream_stops_the_motion(rig, tmp_path: Path) -> None:
    """The F/T box goes silent for 3 s during a move: older than safety.ft_max_age_s (1 s), so the arm host
    stops the motion (no retract: nothing was violated, the force is just unknown) and says why."""
    host, cfg_path, port = rig
    with connected_client(cfg_path, port) as client:
        (server,) = host.sim_ft_servers.values()
        T = client.pose()
        T[2, 3] -= 0.06  # 3 s at 2 cm/s
        threading.Timer(0.5, server.go_silent, args=(3.0,)).start()
        reply = client.move_to(T, 0.02, 0.5, timeout_s=30.0)
        assert not reply.ok and reply.message.startswith(GUARD_PREFIX), reply.message
        assert "the F/T stream on the arm's host is" in reply.message and "retract" not in reply.message


def test_an_arm_faster_than_it_was_told_is_stopped_and_retracted(rig) -> None:
    """A backend that does not honour the speed it was given (the sim arm's test fault: 3x, so a 15 cm/s
    move runs at 45 cm/s, over 1.5 x safety.max_speed_m_s + 2 cm/s = 39.5 cm/s): the arm host's guard
    measures the wrist speed over 50 ms, stops the motion before its target and retracts. The sim arm's
    measured speed is physical in free space, where this move goes (sideways, 30 cm)."""
    host, cfg_path, port = rig
    arm = arm_of(host)
    arm.arm.speed_fault = 3.0
    arm.guard.check_speed = True  # off for the sim arm by default: its contact solver steps the wrist
    with connected_client(cfg_path, port) as client:
        T = client.pose()
        y0, z0 = float(T[1, 3]), float(T[2, 3])
        T[1, 3] += 0.30
        reply = client.move_to(T, 0.15, 0.5, timeout_s=30.0)
        assert not reply.ok and reply.message.startswith(GUARD_PREFIX), reply.message
        assert "the wrist moved at" in reply.message and "retracted 0.050 m up" in reply.message
        trips = arm.guard.trips
        assert trips and trips[-1].kind == "speed", trips
        y, z = float(host.world.pose[1, 3]), float(host.world.pose[2, 3])
        assert y0 + 0.01 < y < y0 + 0.29, (y0, y)  # stopped on the way
        assert abs(z - (z0 + 0.05)) < 1e-3, (z0, z)  # and retracted 5 cm up
        # the same move as told (the fault gone) is not stopped
        arm.arm.speed_fault = 1.0
        T2 = client.pose()
        T2[1, 3] -= 0.05
        assert client.move_to(T2, 0.15, 0.5, timeout_s=30.0).ok


def test_an_arm_without_a_local_ft_sensor_is_refused_every_move(tmp_path: Path) -> None:
    """A config with a sim arm and no F/T device: rig up warns, and the arm node refuses to move (a force
    limit enforced only across the network is not enforced)."""
    from drivers.host import DeviceHost
    from rig import messages as m

    raw = yaml.safe_load((repo_configs_dir() / "sim.yaml").read_text())
    raw["hosts"]["local"]["listen"] = [f"tcp/127.0.0.1:{free_port()}"]
    del raw["devices"]["ft"]
    cfg_path = tmp_path / "arm_only.yaml"
    cfg_path.write_text(yaml.safe_dump(raw))
    cfg = load_config(cfg_path)
    with DeviceHost(cfg, seed=0) as host:
        assert any("no F/T sensor does" in w for w in host.warnings), host.warnings
        session = bus.open_session(cfg)
        try:
            keys = bus.Keys(cfg.rig.name)
            watcher = bus.AliveWatcher(session, keys)
            watcher.wait_for(["arm"], 30)
            watcher.close()
            arm = arm_of(host)
            T = arm.arm.read_state().T_base_wrist.copy()
            T[2, 3] -= 0.01
            req = m.MoveRequest(
                target=m.Pose.from_matrix(T), max_speed=0.02, max_angular_speed=0.5, timeout_s=10.0
            )
            reply = bus.call(session, keys.command("arm", "move"), req, 10.0)
            assert (
                reply.code == m.CommandReply.REFUSED
                and "F/T sensor is not on the arm's host" in reply.message
            )
        finally:
            session.close()
