"""One commander per rig and who serves what: the arm node's claim, device hosts that name themselves and
refuse to run a rig's devices twice, and the recorder's notice of a second publisher on a stream it records
(another process publishing on the same key: here a Zenoh session of its own)."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml

from drivers.arm.node import ArmNode
from drivers.arm.sim import SimArmBackend
from drivers.host import DeviceHost
from drivers.sim.host import SimWorldHost
from rig import bus
from rig import messages as m
from rig.collect import command_rig
from rig.config import load_config, parse_config, repo_configs_dir
from rig.errors import DeviceError
from rig.recorder import Recorder
from tests.support import free_port, minimal_raw_config, wait_matched


def sim_cfg(tmp: Path, **hosts: list[str]):
    raw = yaml.safe_load((repo_configs_dir() / "sim.yaml").read_text())
    raw["hosts"] = {name: {"listen": eps} for name, eps in hosts.items()} or {
        "local": {"listen": [f"tcp/127.0.0.1:{free_port()}"]}
    }
    path = tmp / "sim.yaml"
    path.write_text(yaml.safe_dump(raw))
    return load_config(path)


@pytest.fixture
def arm_node(peers) -> Iterator[tuple[ArmNode, object, bus.Keys]]:
    device, tool, keys = peers
    world = SimWorldHost(np.eye(4))
    cfg = parse_config(minimal_raw_config())
    node = ArmNode(device, keys, "arm", SimArmBackend(world), cfg.safety, state_rate_hz=50)
    watcher = bus.AliveWatcher(tool, keys)
    node.start()
    try:
        watcher.wait_for(["arm"], 10)
        yield node, tool, keys
    finally:
        watcher.close()
        node.close()


def claim(session, keys: bus.Keys, holder: str, token: str) -> m.CommandReply:
    return bus.call(
        session, keys.command("arm", bus.CLAIM_COMMAND), m.ClaimRequest(holder=holder, token=token), 10
    )


def test_one_commander_at_a_time(arm_node, rig_config) -> None:
    node, tool, keys = arm_node
    other = bus.open_session(rig_config, None, connect=list(rig_config.hosts["local"].listen))
    try:
        first_key = keys.commander("first")
        first = tool.liveliness().declare_token(first_key)
        assert claim(tool, keys, "collect A (pid 1)", first_key).ok
        assert claim(tool, keys, "collect A (pid 1)", first_key).ok, "the holder may claim again"
        second_key = keys.commander("second")
        second = other.liveliness().declare_token(second_key)
        refused = claim(other, keys, "collect B (pid 2)", second_key)
        assert refused.code == m.CommandReply.REFUSED
        assert "rig 'test' is already commanded by collect A (pid 1)" in refused.message
        assert node.holder == "collect A (pid 1)"
        first.undeclare()  # A ends: its token goes, and with it the role
        for _ in range(400):  # the node learns of it from the liveliness DELETE (no event to await here)
            if node.holder is None:
                break
            threading.Event().wait(0.05)
        assert node.holder is None
        assert claim(other, keys, "collect B (pid 2)", second_key).ok
        second.undeclare()
        bad = claim(other, keys, "x", "somewhere/else")
        assert bad.code == m.CommandReply.REFUSED and "needs a token under rig/test/commander/" in bad.message
    finally:
        other.close()


def test_a_claim_whose_token_never_appears_lapses(arm_node, monkeypatch) -> None:
    _node, tool, keys = arm_node
    monkeypatch.setattr(ArmNode, "CLAIM_GRACE_S", 0.2)
    assert claim(tool, keys, "a crashed collect", keys.commander("never-declared")).ok
    held = claim(tool, keys, "collect B", keys.commander("b"))
    assert held.code == m.CommandReply.REFUSED, "within the grace period the claim holds"
    threading.Event().wait(0.3)
    assert claim(tool, keys, "collect B", keys.commander("b")).ok


def test_command_rig_refuses_before_anything_moves(arm_node, rig_config) -> None:
    node, tool, _keys = arm_node
    cfg = rig_config.model_copy(update={"devices": {"arm": parse_config(_with_sim_arm()).devices["arm"]}})
    T0 = node.arm.read_state().T_base_wrist
    with command_rig(cfg, tool, "rig collect (pid 10 on host a)") as token:
        assert token.startswith("rig/test/commander/") and node.holder == "rig collect (pid 10 on host a)"
        other = bus.open_session(rig_config, None, connect=list(rig_config.hosts["local"].listen))
        try:
            with (
                pytest.raises(
                    DeviceError,
                    match=r"refused before anything moved: rig 'test' is already commanded by "
                    r"rig collect \(pid 10 on host a\)",
                ),
                command_rig(cfg, other, "rig collect (pid 11 on host b)"),
            ):
                pass
        finally:
            other.close()
    np.testing.assert_allclose(node.arm.read_state().T_base_wrist, T0, atol=1e-9)


def _with_sim_arm() -> dict:
    raw = minimal_raw_config()
    raw["devices"] = {"arm": {"kind": "arm", "backend": "sim"}}
    return raw


def test_a_device_host_names_itself_and_refuses_to_run_the_rigs_devices_twice(tmp_path: Path) -> None:
    p1, p2 = free_port(), free_port()
    cfg = sim_cfg(tmp_path, local=[f"tcp/127.0.0.1:{p1}"], other=[f"tcp/127.0.0.1:{p2}"])
    # the first host serves the rig's devices where the second one will look (the other host's endpoint)
    with DeviceHost(cfg, "local", listen=[f"tcp/127.0.0.1:{p2}"], command="rig up (first)") as first:
        probe = bus.open_session(cfg, None, connect=[f"tcp/127.0.0.1:{p2}"])
        watcher = bus.AliveWatcher(probe, first.keys)
        try:
            watcher.wait_for(["arm", "ft", "scanner", "sim"], 60)
            owners = bus.device_owners(probe, first.keys)
        finally:
            watcher.close()
            probe.close()
        assert set(owners) == {"arm", "ft", "scanner", "sim"}
        assert {o.pid for o in owners.values()} == {first.info.pid} and owners[
            "arm"
        ].command == "rig up (first)"
        second = DeviceHost(cfg, "local")
        with pytest.raises(DeviceError) as err:
            second.start()
        assert "device(s) arm, ft, scanner, sim of rig 'sim' already run" in str(err.value)
        assert f"rig up (first) (pid {first.info.pid} on host" in str(err.value)
        assert second.session is None and not second.nodes, "a refused start opens nothing"
        third = DeviceHost(cfg, "local", listen=[f"tcp/127.0.0.1:{p2}"])  # the same endpoint: taken
        with pytest.raises(
            DeviceError, match=r"its endpoint is in use by arm, ft, scanner, sim: rig up \(first\)"
        ):
            third.start()


def test_the_recorder_flags_a_second_publisher_on_a_stream(peers, rig_config, tmp_path: Path) -> None:
    """A second publisher on a recorded stream, on a session of its own (another process to the recorder:
    another Zenoh session id, so another source), is flagged in the live stats, the stats and ``rig info``."""
    device, _tool, keys = peers
    # the recorder's session listens where the second session connects (peers route nothing between the
    # sessions they are connected to) and dials the device's
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    tool = bus.open_session(
        rig_config, None, listen=[endpoint], connect=list(rig_config.hosts["local"].listen)
    )
    second = bus.open_session(rig_config, None, connect=[endpoint])
    with Recorder(tool, keys, tmp_path) as rec:
        ft = bus.StreamPublisher(device, keys.stream("ft", "wrench"), m.WrenchSample)
        other_pub = bus.StreamPublisher(second, keys.stream("ft", "wrench"), m.WrenchSample)
        rec.start_episode(0)
        # a sample published before the recorder's subscription has reached its publisher's session goes
        # nowhere: on a loaded machine that lost the device's first burst in about 1 run in 20
        wait_matched(ft, 30.0)
        wait_matched(other_pub, 30.0)
        for _ in range(50):
            ft.publish(m.WrenchSample())
            other_pub.publish(m.WrenchSample())
        for _ in range(1200):  # the writer notices within its snapshot interval
            if rec.live().multiple_publishers:
                break
            threading.Event().wait(0.05)
        live = rec.live()
        assert live.multiple_publishers == ("/ft/wrench",), (
            f"two publishers were not seen in 60 s: they published {ft.last_sequence} and "
            f"{other_pub.last_sequence} samples; the recorder saw {live.streams}"
        )
        stats = rec.end_episode({ft.key: ft.last_sequence})
    other = other_pub.source
    other_pub.close()
    second.close()
    tool.close()
    st = stats.streams["/ft/wrench"]
    assert set(st.publishers) == {ft.source, other} and "multiple_publishers" in stats.flags
    assert any("a second publisher" in p for p in stats.problems)
    from rig.recording import format_info, info

    assert "2 PUBLISHERS" in format_info(info(tmp_path / "episode_0000.mcap"))
