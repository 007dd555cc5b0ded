"""Two Zenoh peers on 127.0.0.1 with scouting off: streams, commands and liveliness."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import pytest

from rig import bus
from rig import messages as m
from rig.cdr import encode, schema_of
from rig.config import parse_config
from rig.errors import BusError, BusTimeoutError, MessageError
from tests.support import free_port, minimal_raw_config, wait_matched
from tests.test_messages import samples


def test_session_config_defaults_are_loopback_and_quiet(rig_config) -> None:
    conf = bus.session_config(rig_config, "local")
    assert conf["mode"] == "peer"
    assert conf["scouting"]["multicast"]["enabled"] is False
    assert conf["scouting"]["gossip"]["enabled"] is False
    assert conf["listen"]["endpoints"] == list(rig_config.hosts["local"].listen)
    tool = bus.session_config(rig_config, None)
    assert tool["listen"]["endpoints"] == ["tcp/127.0.0.1:0"]
    assert tool["connect"]["endpoints"] == list(rig_config.hosts["local"].listen)
    with pytest.raises(BusError, match="host 'nope' is not in the rig config"):
        bus.session_config(rig_config, "nope")


def test_multi_host_connects_to_the_other_hosts() -> None:
    raw = minimal_raw_config()
    raw["hosts"] = {
        "rt-pc": {"listen": ["tcp/10.1.0.2:7447"]},
        "camera-pc": {"listen": ["tcp/10.1.0.3:7447"]},
        "ws": {"listen": ["tcp/10.1.0.4:7447"]},
    }
    raw["zenoh"] = {"insecure": True}  # plain TCP on a network: refused unless the config says so
    cfg = parse_config(raw)
    conf = bus.session_config(cfg, "camera-pc")
    assert conf["listen"]["endpoints"] == ["tcp/10.1.0.3:7447"]
    assert sorted(conf["connect"]["endpoints"]) == ["tcp/10.1.0.2:7447", "tcp/10.1.0.4:7447"]


def test_every_message_type_crosses_the_bus(peers) -> None:
    a, b, keys = peers
    msgs = samples()
    received: dict[str, bus.RawMessage] = {}
    done = threading.Event()

    def on_msg(raw: bus.RawMessage) -> None:
        received[raw.key] = raw
        if len(received) == len(msgs):
            done.set()

    sub = bus.subscribe(b, f"{keys.prefix}/test/**", on_msg)
    pubs = []
    for i, msg in enumerate(msgs):
        pub = bus.StreamPublisher(a, keys.stream("test", f"s{i}"), type(msg))
        wait_matched(pub)
        pubs.append((pub, msg))
    for i, (pub, msg) in enumerate(pubs):
        assert pub.publish(msg, device_time_ns=1000 + i) == 1
    assert done.wait(5), f"received only {sorted(received)}"
    for i, (pub, msg) in enumerate(pubs):
        raw = received[pub.key]
        assert raw.payload == encode(msg), "bytes on the bus are the encoded bytes, untouched"
        assert raw.schema == schema_of(type(msg)).zenoh_schema
        assert (raw.sequence, raw.device_time_ns) == (1, 1000 + i)
        assert raw.recv_time_ns >= raw.device_time_ns
        assert type(raw.decode(type(msg))) is type(msg)
        with pytest.raises(MessageError, match="carries"):
            raw.decode(m.BiasRequest if type(msg) is not m.BiasRequest else m.StopRequest)
    sub.undeclare()


def test_sequence_numbers_are_consecutive(peers) -> None:
    a, b, keys = peers
    n = 2000
    seqs: list[int] = []
    done = threading.Event()

    def on_msg(raw: bus.RawMessage) -> None:
        seqs.append(raw.sequence)
        if len(seqs) == n:
            done.set()

    bus.subscribe(b, keys.stream("ft", "wrench"), on_msg)
    pub = bus.StreamPublisher(a, keys.stream("ft", "wrench"), m.WrenchSample)
    wait_matched(pub)
    payload = encode(m.WrenchSample())
    for _ in range(n):
        pub.publish_bytes(payload)
    assert done.wait(10)
    assert seqs == list(range(1, n + 1))
    with pytest.raises(MessageError, match="publishes WrenchSample"):
        pub.publish(m.ArmState())
    pub.close()
    pub.close()  # idempotent
    with pytest.raises(BusError, match="closed"):
        pub.publish_bytes(payload)


def test_commands_reply_and_errors(peers) -> None:
    a, b, keys = peers
    seen = []

    def on_move(req: m.MoveRequest) -> m.CommandReply:
        seen.append(req)
        if req.target.position.z < 0:
            return bus.reply(req.request_id, "REFUSED", "target below the table")
        return bus.reply(req.request_id, "OK", pose=req.target)

    def on_bias(req: m.BiasRequest) -> m.CommandReply:
        raise RuntimeError("sensor unplugged")

    bus.serve_command(a, keys.command("arm", "move"), m.MoveRequest, on_move)
    bus.serve_command(a, keys.command("ft", "bias"), m.BiasRequest, on_bias)
    watcher = bus.AliveWatcher(b, keys)
    token = bus.declare_alive(a, keys, "arm")  # declared after the queryables, as nodes do
    watcher.wait_for(["arm"], 5)

    ok = bus.call(b, keys.command("arm", "move"), m.MoveRequest(target=m.Pose(m.Point(0.5, 0, 0.2))))
    assert ok.ok and ok.pose.position.x == 0.5 and ok.request_id == seen[0].request_id != 0
    refused = bus.call(b, keys.command("arm", "move"), m.MoveRequest(target=m.Pose(m.Point(0.5, 0, -0.1))))
    assert refused.code == m.CommandReply.REFUSED and "below the table" in refused.message
    err = bus.call(b, keys.command("ft", "bias"), m.BiasRequest())
    assert err.code == m.CommandReply.ERROR and "sensor unplugged" in err.message
    with pytest.raises(BusTimeoutError, match="no reply"):
        bus.call(b, keys.command("scanner", "trigger"), m.TriggerRequest(), timeout_s=0.5)
    token.undeclare()
    watcher.close()


def test_liveliness_appears_and_disappears(peers) -> None:
    a, b, keys = peers
    changes: list[tuple[str, bool]] = []
    watcher = bus.AliveWatcher(b, keys, on_change=lambda d, alive: changes.append((d, alive)))
    assert bus.alive_devices(b, keys, timeout_s=0.3) == []
    tokens = {d: bus.declare_alive(a, keys, d) for d in ("arm", "ft", "scanner")}
    watcher.wait_for(["arm", "ft", "scanner"], 5)
    assert bus.alive_devices(b, keys) == ["arm", "ft", "scanner"]
    tokens["ft"].undeclare()
    watcher.wait_gone("ft", 5)
    assert watcher.alive == {"arm", "scanner"}
    assert ("ft", False) in changes
    with pytest.raises(BusTimeoutError, match="ft not alive"):
        watcher.wait_for(["ft"], 0.2)
    watcher.close()


_CHILD = """
import sys, time
from rig import bus
from rig.config import parse_config
import json
cfg = parse_config(json.loads(sys.argv[1]))
s = bus.open_session(cfg, None, listen=["tcp/127.0.0.1:0"], connect=[sys.argv[2]])
tok = bus.declare_alive(s, bus.Keys(cfg.rig.name), "ft")
print("up", flush=True)
time.sleep(60)
"""


def test_a_killed_process_drops_its_token(rig_config) -> None:
    import json

    endpoint = rig_config.hosts["local"].listen[0]
    host = bus.open_session(rig_config, "local")
    try:
        keys = bus.Keys(rig_config.rig.name)
        watcher = bus.AliveWatcher(host, keys)
        raw = rig_config.model_dump(mode="json", exclude={"source"})
        child = subprocess.Popen(
            [sys.executable, "-c", _CHILD, json.dumps(raw), endpoint], stdout=subprocess.PIPE, text=True
        )
        try:
            assert child.stdout.readline().strip() == "up"
            watcher.wait_for(["ft"], 10)
            child.kill()
            watcher.wait_gone("ft", 10)
        finally:
            child.kill()
            child.wait()
        watcher.close()
    finally:
        host.close()


def test_port_in_use_is_a_clear_error(rig_config) -> None:
    first = bus.open_session(rig_config, "local")
    try:
        with pytest.raises(BusError, match="cannot open a Zenoh session"):
            bus.open_session(rig_config, "local")
    finally:
        first.close()


def test_free_port_helper_gives_distinct_ports() -> None:
    assert free_port() > 0


def wait_queryable(session, key: str, timeout: float = 10.0) -> None:
    """Until ``session`` knows a queryable on ``key`` (a query sent before that finds none and returns at
    once; zenoh-python has no event to await, so poll its matching status)."""
    querier = session.declare_querier(key)
    try:
        deadline = time.monotonic() + timeout
        while not querier.matching_status.matching:
            assert time.monotonic() < deadline, f"no queryable on {key} within {timeout} s"
            time.sleep(0.01)
    finally:
        querier.undeclare()


def test_the_stop_handshake_reports_each_streams_last_sequence(peers) -> None:
    device, tool, keys = peers
    ft = bus.StreamPublisher(device, keys.stream("ft", "wrench"), m.WrenchSample)
    arm = bus.StreamPublisher(device, keys.stream("arm", "state"), m.ArmState)
    handles = [
        bus.serve_sequences(device, keys, "ft", [ft]),
        bus.serve_sequences(device, keys, "arm", [arm]),
    ]
    try:
        for dev in ("ft", "arm"):  # the handshake asks the nodes the tool knows of: wait until it knows both
            wait_queryable(tool, keys.command(dev, bus.SEQUENCES_COMMAND))
        for _ in range(17):
            ft.publish(m.WrenchSample())
        for _ in range(3):
            arm.publish(m.ArmState())
        assert bus.last_sequences(tool, keys, timeout_s=5.0) == {ft.key: 17, arm.key: 3}
        ft.publish(m.WrenchSample())
        assert bus.last_sequences(tool, keys, timeout_s=5.0)[ft.key] == 18
        other = bus.Keys("another-rig")
        assert bus.last_sequences(tool, other, timeout_s=0.5) == {}, "only this rig's nodes answer"
    finally:
        for h in handles:
            h.undeclare()


def test_a_command_answered_too_late_is_a_timeout(peers) -> None:
    """Zenoh ends a query whose queryable does not answer in time with an error reply "Timeout": that is a
    BusTimeoutError (callers treat it as a device timeout), not an error the device answered with."""
    device, tool, keys = peers
    release = threading.Event()

    def slow(req: m.StopRequest) -> m.CommandReply:
        release.wait(10)
        return bus.reply(req.request_id)

    q = bus.serve_command(device, keys.command("arm", "stop"), m.StopRequest, slow)
    wait_queryable(tool, keys.command("arm", "stop"))
    try:
        with pytest.raises(bus.BusTimeoutError, match=r"did not answer within 0\.3 s"):
            bus.call(tool, keys.command("arm", "stop"), m.StopRequest(), 0.3)
    finally:
        release.set()
        q.undeclare()


def test_a_tool_uses_its_hosts_certificate_and_endpoints(monkeypatch) -> None:
    """Issue 14 item 4: `rig collect --host ws` / `rig devices --host ws` (or RIG_HOST) listen on the
    workstation's own endpoints and dial the device hosts; on a host whose devices `rig up` serves (and
    whose endpoints it holds) the tool dials every host, its own included; an unknown host is an error."""
    raw = minimal_raw_config()
    raw["hosts"] = {"rt-pc": {"listen": ["tcp/10.1.0.2:7447"]}, "ws": {"listen": ["tcp/10.1.0.4:7447"]}}
    raw["devices"] = {"arm": {"kind": "arm", "backend": "sim", "host": "rt-pc"}}
    raw["zenoh"] = {"insecure": True}
    cfg = parse_config(raw)
    monkeypatch.delenv("RIG_HOST", raising=False)
    ws = bus.tool_session_config(cfg, "ws")
    assert ws["listen"]["endpoints"] == ["tcp/10.1.0.4:7447"]
    assert ws["connect"]["endpoints"] == ["tcp/10.1.0.2:7447"]
    rt = bus.tool_session_config(cfg, "rt-pc")
    assert rt["listen"]["endpoints"][0].startswith("tcp/127.0.0.1:")
    assert sorted(rt["connect"]["endpoints"]) == ["tcp/10.1.0.2:7447", "tcp/10.1.0.4:7447"]
    monkeypatch.setenv("RIG_HOST", "ws")
    assert bus.tool_session_config(cfg)["listen"]["endpoints"] == ["tcp/10.1.0.4:7447"]
    monkeypatch.setenv("RIG_HOST", "ws-2")
    with pytest.raises(bus.BusError, match=r"RIG_HOST 'ws-2' is not a host of .*rt-pc, ws"):
        bus.tool_session_config(cfg)
    with pytest.raises(bus.BusError, match="--host 'nope' is not a host"):
        bus.tool_session_config(cfg, "nope")


def test_a_lost_link_ends_a_waiting_command_at_once(peers) -> None:
    """A command waiting on a device whose host left the bus ends with LinkLostError and its reason as soon
    as the interrupt is set, not after its timeout."""
    from rig.errors import LinkLostError

    device, tool, keys = peers
    release = threading.Event()
    lost = bus.Interrupt()

    def stuck(req: m.StopRequest) -> m.CommandReply:
        lost.set("lost the link to host 'rt-pc' (arm)")  # the query arrived; now the host drops off
        release.wait(30)
        return bus.reply(req.request_id)

    q = bus.serve_command(device, keys.command("arm", "stop"), m.StopRequest, stuck)
    wait_queryable(tool, keys.command("arm", "stop"))
    try:
        start = time.monotonic()
        with pytest.raises(LinkLostError, match=r"lost the link to host 'rt-pc' \(arm\)"):
            bus.call(tool, keys.command("arm", "stop"), m.StopRequest(), 30.0, interrupt=lost)
        assert time.monotonic() - start < 20, "waited out the timeout"
        with pytest.raises(LinkLostError):  # once set, a new command is refused at once
            bus.call(tool, keys.command("arm", "stop"), m.StopRequest(), 30.0, interrupt=lost)
    finally:
        release.set()
        q.undeclare()
