"""The simulated rig as Zenoh nodes: `rig up` starts arm, ft, scanner (and sim); `rig devices` lists them;
the devices stream and answer commands exactly as real ones would."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import yaml

from drivers.host import DeviceHost
from drivers.sim.world import touch_pose
from rig import bus
from rig import messages as m
from rig.config import load_config, repo_configs_dir
from tests.support import free_port, lab_example_with_certs


@pytest.fixture
def sim_rig():
    """The default sim config on a free loopback port, its device host, and a tool session."""
    cfg = load_config(repo_configs_dir() / "sim.yaml")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with DeviceHost(cfg, listen=[endpoint]) as host:
        session = bus.open_session(cfg, None, connect=[endpoint])
        keys = bus.Keys(cfg.rig.name)
        watcher = bus.AliveWatcher(session, keys)
        try:
            watcher.wait_for(["arm", "ft", "scanner", "sim"], 10)
            yield host, session, keys
        finally:
            watcher.close()
            session.close()


class Collector:
    """Subscriber callback that keeps every message and lets a test wait on a condition over them."""

    def __init__(self) -> None:
        self.items: list[bus.RawMessage] = []
        self.cond = threading.Condition()

    def __call__(self, raw: bus.RawMessage) -> None:
        with self.cond:
            self.items.append(raw)
            self.cond.notify_all()

    def wait(self, n: int, timeout: float = 10) -> list[bus.RawMessage]:
        """The next ``n`` messages from now."""
        with self.cond:
            start = len(self.items)
            assert self.cond.wait_for(lambda: len(self.items) >= start + n, timeout), (
                f"only {len(self.items)}"
            )
            return list(self.items[start : start + n])

    def first(self, pred, timeout: float = 10) -> bus.RawMessage:
        """The first message (received so far or later) for which ``pred`` holds."""
        with self.cond:
            assert self.cond.wait_for(lambda: any(pred(r) for r in self.items), timeout), "no such message"
            return next(r for r in self.items if pred(r))


def test_streams_and_commands(sim_rig) -> None:
    host, s, keys = sim_rig
    wrench, state, cloud, truth = Collector(), Collector(), Collector(), Collector()
    bus.subscribe(s, keys.stream("ft", "wrench"), wrench)
    bus.subscribe(s, keys.stream("arm", "state"), state)
    bus.subscribe(s, keys.stream("scanner", "cloud"), cloud)
    bus.subscribe(s, keys.stream("sim", "truth"), truth)

    samples = wrench.wait(700)
    seqs = [r.sequence for r in samples]
    assert seqs == list(range(seqs[0], seqs[0] + 700)), "wrench stream has no gaps"
    first = samples[0].decode(m.WrenchSample)
    assert first.header.frame_id == "ft_sensor" and first.status == 0
    pose = state.wait(10)[-1].decode(m.ArmState).pose.to_matrix()
    np.testing.assert_allclose(pose[:3, 3], [0.5, 0.0, 0.35], atol=1e-9)

    biased = bus.call(s, keys.command("ft", "bias"), m.BiasRequest())
    assert biased.ok and biased.sequence > seqs[-1]
    wrench.first(lambda r: r.sequence >= biased.sequence + 300)
    after = [
        r.decode(m.WrenchSample).wrench.to_array()
        for r in wrench.items
        if biased.sequence <= r.sequence < biased.sequence + 300
    ]
    assert len(after) > 100
    # the bias subtracts one reading, its noise included (sigma per force axis in the config): what is left
    # is that one sample's noise, so the bound is 5 sigma (a 0.05 N bound failed ~4 % of runs at 0.02 N)
    sigma = host.cfg.devices["ft"].noise_force_n
    assert np.abs(np.mean(after, axis=0)[:3]).max() < 5 * sigma, "bias zeroes the reading"

    assert bus.call(s, keys.command("sim", "mount"), m.MountRequest(object_id="spatula_3")).ok
    target = touch_pose(host.world.world)
    target[2, 3] -= 0.012
    reply = bus.call(
        s,
        keys.command("arm", "move"),
        m.MoveRequest(target=m.Pose.from_matrix(target), max_speed=0.2, max_angular_speed=1.0),
        30,
    )
    assert reply.ok, reply.message
    reached = reply.pose.to_matrix()
    # Cartesian impedance: the wrist stops short of a target inside the table, where the spring balances
    # the contact: stiffness * (z_reached - z_target) = vertical contact force
    np.testing.assert_allclose(reached[:3, :3], target[:3, :3], atol=1e-9)
    np.testing.assert_allclose(reached[:2, 3], target[:2, 3], atol=1e-9)
    fz = host.world.external_wrench_base()[2]
    assert fz > 1.0 and reached[2, 3] > target[2, 3]
    assert abs(2000.0 * (reached[2, 3] - target[2, 3]) - fz) < 0.05
    pressed = np.mean([r.decode(m.WrenchSample).wrench.to_array() for r in wrench.wait(300)], axis=0)
    true = host.world.wrench()
    assert np.linalg.norm(pressed[:3]) > 1.0, "contact shows in the sensor"
    assert np.linalg.norm(pressed[:3] - (true[:3] - _gravity_at_bias(host))) < 0.2

    trig = bus.call(s, keys.command("scanner", "trigger"), m.TriggerRequest())
    assert trig.ok
    c = cloud.first(lambda r: r.sequence == trig.sequence).decode(m.PointCloud2)
    assert (c.height, c.width) == (386, 516) and c.has_field("normal_x")
    pts = c.valid_xyz()
    assert 1000 < len(pts) < 386 * 516
    assert np.all((pts[:, 2] > 0.86) & (pts[:, 2] < 2.16)), "metres, inside the PhoXi L depth range"
    in_base = (
        pts @ host.cfg.frames.camera_to_base.matrix()[:3, :3].T
        + host.cfg.frames.camera_to_base.matrix()[:3, 3]
    )
    assert (in_base[:, 2] > 0.01).sum() > 200, "the tool above the table is in view"
    t = truth.first(lambda r: r.decode(m.SimTruth).scan_sequence == trig.sequence).decode(m.SimTruth)
    assert t.scan_sequence == trig.sequence and t.object_id == "spatula_3" and t.contact_kind != "none"

    refused = bus.call(s, keys.command("arm", "move"), m.MoveRequest(target=m.Pose(m.Point(0.5, 0.0, -0.2))))
    assert refused.code == m.CommandReply.REFUSED and "outside the workspace" in refused.message
    fast = bus.call(s, keys.command("arm", "move"), m.MoveRequest(target=reply.pose, max_speed=5.0))
    assert fast.code == m.CommandReply.REFUSED and "max_speed" in fast.message
    np.testing.assert_allclose(host.world.pose, reached, atol=1e-9)  # nothing moved


def _gravity_at_bias(host) -> np.ndarray:
    """The reading was zeroed at home: the sensor reports (wrench - wrench at home)."""
    from drivers.sim.world import SpatulaWorld

    w = SpatulaWorld("spatula_1", frames=host.world.frames)
    home = np.array([[1.0, 0, 0, 0.5], [0, -1.0, 0, 0.0], [0, 0, -1.0, 0.35], [0, 0, 0, 1.0]])
    return w.solve(home).wrench[:3]


def test_rig_up_then_rig_devices(tmp_path: Path) -> None:
    raw = yaml.safe_load((repo_configs_dir() / "sim.yaml").read_text())
    raw["hosts"]["local"]["listen"] = [f"tcp/127.0.0.1:{free_port()}"]
    cfg_path = tmp_path / "sim.yaml"
    cfg_path.write_text(yaml.safe_dump(raw))
    up = subprocess.Popen(
        [sys.executable, "-m", "rig.cli", "up", "--rig", str(cfg_path)], stderr=subprocess.PIPE, text=True
    )
    try:
        line = up.stderr.readline()
        assert "serving arm, ft, scanner, sim" in line, line
        out = subprocess.run(
            [sys.executable, "-m", "rig.cli", "devices", "--rig", str(cfg_path)],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert out.returncode == 0, out.stdout + out.stderr
        for dev in ("arm", "ft", "scanner"):
            assert any(ln.split()[:2] == [dev, "alive"] for ln in out.stdout.splitlines()), out.stdout
    finally:
        up.terminate()
        up.wait(timeout=20)
    assert up.returncode == 0


def test_unknown_host_and_missing_producer_are_clear(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from rig.errors import DeviceError

    cfg = load_config(repo_configs_dir() / "sim.yaml")
    with pytest.raises(DeviceError, match="host 'rt-pc' is not in"):
        DeviceHost(cfg, "rt-pc")
    monkeypatch.delenv("GENICAM_GENTL64_PATH", raising=False)
    lab = load_config(lab_example_with_certs(tmp_path))
    host = DeviceHost(lab, "camera-pc", listen=[f"tls/127.0.0.1:{free_port()}"])
    with pytest.raises(DeviceError, match=r"no GenTL producer.*GENICAM_GENTL64_PATH"):
        host.start()
    assert host.session is None, "a failed start closes what it opened"
