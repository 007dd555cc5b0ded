"""Live estimation (issue 15): the Foxglove live view over its WebSocket protocol, the recorder's per-episode
derived channels, clear errors for a wrong run before anything moves; and, on the simulated rig (slow),
``rig collect --live`` recording the estimates of every step and ``rig estimate`` following a collect that
another caller drives."""

from __future__ import annotations

import json
import struct
import threading
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml
from websockets.sync.client import connect

from rig import bus
from rig import messages as m
from rig.cdr import decode
from rig.config import parse_config
from rig.contract import (
    META_LIVE,
    TOPIC_ESTIMATE_CONTACT_LINE,
    TOPIC_ESTIMATE_MEASURED_WRENCH,
    TOPIC_ESTIMATE_MESH,
    TOPIC_ESTIMATE_PREDICTED_MESH,
    TOPIC_ESTIMATE_PREDICTED_WRENCH,
    TOPIC_ESTIMATE_STATUS,
    TOPIC_STEPS,
)
from rig.errors import ConfigError
from rig.liveview import LiveView
from rig.recorder import Recorder
from rig.recording import read_episode
from tests.support import free_port

#: The WebSocket subprotocol of foxglove-sdk 0.30.3's server (its docs: "foxglove.sdk.v1"; the older
#: ws-protocol servers spoke "foxglove.websocket.v1").
SUBPROTOCOL = "foxglove.sdk.v1"
OP_MESSAGE_DATA = 0x01


class FoxgloveClient:
    """A minimal Foxglove WebSocket client: subscribes to ``topics`` as they are advertised and keeps each
    topic's payloads (CDR bytes) until it has ``want`` of every topic or ``stop`` is set."""

    def __init__(self, url: str, topics: Iterable[str], want: int = 1) -> None:
        self.url = url
        self.topics = set(topics)
        self.want = want
        self.server_info: dict | None = None
        self.advertised: dict[str, dict] = {}
        self.payloads: dict[str, list[bytes]] = {t: [] for t in self.topics}
        self.stop = threading.Event()
        self.done = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            with connect(self.url, subprotocols=[SUBPROTOCOL], open_timeout=30) as ws:
                assert ws.subprotocol == SUBPROTOCOL
                subs: dict[int, str] = {}
                while not self.stop.is_set():
                    try:
                        frame = ws.recv(timeout=0.5)
                    except TimeoutError:
                        continue
                    if isinstance(frame, str):
                        msg = json.loads(frame)
                        if msg["op"] == "serverInfo":
                            self.server_info = msg
                        elif msg["op"] == "advertise":
                            new = []
                            for ch in msg["channels"]:
                                self.advertised[ch["topic"]] = ch
                                if ch["topic"] in self.topics:
                                    sid = len(subs) + 1
                                    subs[sid] = ch["topic"]
                                    new.append({"id": sid, "channelId": ch["id"]})
                            if new:
                                ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                    elif frame[0] == OP_MESSAGE_DATA:
                        sid, _log_time = struct.unpack_from("<IQ", frame, 1)
                        self.payloads[subs[sid]].append(bytes(frame[13:]))
                        if all(len(v) >= self.want for v in self.payloads.values()):
                            self.done.set()
                            return
        except BaseException as err:
            self.error = err
        finally:
            self.done.set()

    def start(self) -> threading.Thread:
        t = threading.Thread(target=self.run, daemon=True)
        t.start()
        return t


def test_the_live_view_serves_rig_messages_to_a_foxglove_client() -> None:
    """The view's server speaks the SDK's protocol: serverInfo, advertise with our ros2msg schemas,
    subscribe, then binary message data that is exactly our CDR bytes."""
    marker = m.Marker(
        m.Header.now("base"),
        "estimate",
        0,
        m.Marker.TRIANGLE_LIST,
        m.Marker.ADD,
        points=[m.Point(0, 0, 0), m.Point(0.1, 0, 0), m.Point(0, 0.1, 0)],
    )
    line = m.Marker(
        m.Header.now("base"), "contact_line", 0, m.Marker.LINE_LIST, points=[m.Point(), m.Point(1)]
    )
    with LiveView(0) as view:
        assert view.url.startswith("ws://127.0.0.1:")
        view.advertise(TOPIC_ESTIMATE_MESH, m.Marker)
        view.advertise(TOPIC_ESTIMATE_CONTACT_LINE, m.Marker)
        client = FoxgloveClient(view.url, [TOPIC_ESTIMATE_MESH, TOPIC_ESTIMATE_CONTACT_LINE])
        thread = client.start()
        # the server sends only to subscribed clients: publish until the client has both (it subscribes
        # as soon as it sees the advertisement, an event the test cannot observe from outside)
        while not client.done.wait(0.05):
            view.publish(TOPIC_ESTIMATE_MESH, marker)
            view.publish(TOPIC_ESTIMATE_CONTACT_LINE, line)
        thread.join(10)
    assert client.error is None, client.error
    assert client.server_info is not None
    ad = client.advertised[TOPIC_ESTIMATE_MESH]
    assert ad["encoding"] == "cdr" and ad["schemaName"] == "visualization_msgs/msg/Marker"
    assert ad["schemaEncoding"] == "ros2msg" and "geometry_msgs/Point[] points" in ad["schema"]
    got = decode(m.Marker, client.payloads[TOPIC_ESTIMATE_MESH][0])
    assert got.type == m.Marker.TRIANGLE_LIST and got.vertices().shape == (3, 3)
    assert decode(m.Marker, client.payloads[TOPIC_ESTIMATE_CONTACT_LINE][0]).type == m.Marker.LINE_LIST


def test_the_shipped_layout_is_the_generated_one() -> None:
    """docs/foxglove_layout.json is what rig.liveview.foxglove_layout() builds with the SDK's layout types
    (regenerate: python -c "from rig.liveview import foxglove_layout; print(foxglove_layout(), end='')"
    > docs/foxglove_layout.json), and it shows the topics the live view and the recorder write."""
    from rig.liveview import LAYOUT_FILE, foxglove_layout

    text = (Path(__file__).parents[1] / LAYOUT_FILE).read_text()
    assert text == foxglove_layout()
    for topic in (
        "/live/cloud",
        TOPIC_ESTIMATE_MESH,
        TOPIC_ESTIMATE_CONTACT_LINE,
        TOPIC_ESTIMATE_PREDICTED_MESH,
    ):
        assert f'"{topic}"' in text
    for path in (
        f"{TOPIC_ESTIMATE_MEASURED_WRENCH}.wrench.force.z",
        f"{TOPIC_ESTIMATE_PREDICTED_WRENCH}.wrench.force.z",
    ):
        assert f'"{path}"' in text
    assert json.loads(text)["content"]["items"][0]["content"]["panelType"] == "ThreeDee"


def test_a_taken_port_is_a_clear_error() -> None:
    from rig.liveview import LiveViewError

    with LiveView(0) as view, pytest.raises(LiveViewError, match="give a free port"):
        LiveView(view.port)


def test_estimates_go_into_their_own_episode_only_and_bus_copies_are_not_recorded(
    peers, tmp_path: Path
) -> None:
    device, tool, keys = peers
    with Recorder(tool, keys, tmp_path) as rec:
        steps = bus.StreamPublisher(device, keys.steps, m.StepRecord)
        status = bus.StreamPublisher(device, keys.estimate("status"), m.EstimateStatus)
        ft = bus.StreamPublisher(device, keys.stream("ft", "wrench"), m.WrenchSample)
        got = threading.Event()
        seen: list[str] = []

        def on_any(raw: bus.RawMessage) -> None:
            seen.append(raw.key)
            if raw.key == ft.key:
                got.set()

        sub = bus.subscribe(tool, keys.everything, on_any)
        path = rec.start_episode(0)
        assert rec.add_to_episode(0, TOPIC_ESTIMATE_STATUS, m.EstimateStatus(step=3))
        assert not rec.add_to_episode(1, TOPIC_ESTIMATE_STATUS, m.EstimateStatus(step=4)), "not episode 1"
        while not got.is_set():  # the bus copies must reach the recorder's subscriber too
            steps.publish(m.StepRecord())
            status.publish(m.EstimateStatus())
            ft.publish(m.WrenchSample())
            got.wait(0.05)
        stats = rec.end_episode({ft.key: ft.sequence}, timeout_s=5.0)
        assert not rec.add_to_episode(0, TOPIC_ESTIMATE_STATUS, m.EstimateStatus()), "episode 0 is closed"
        sub.undeclare()
    assert keys.steps in seen and keys.estimate("status") in seen
    assert stats.derived == {TOPIC_ESTIMATE_STATUS: 1}
    assert "/steps" not in stats.streams and "/estimate/status" not in stats.streams
    ep = read_episode(path)
    assert [s.step for _r, s in ep.decoded([TOPIC_ESTIMATE_STATUS])] == [3]
    assert TOPIC_STEPS not in ep.channels


def test_derived_key_names_are_reserved() -> None:
    keys = bus.Keys("lab")
    assert keys.is_derived("rig/lab/steps") and keys.is_derived("rig/lab/estimate/mesh")
    assert not keys.is_derived("rig/lab/ft/wrench") and not keys.is_derived("rig/other/steps")
    raw = yaml.safe_load((Path(__file__).parents[1] / "configs" / "sim.yaml").read_text())
    raw["devices"]["estimate"] = raw["devices"].pop("ft")
    with pytest.raises(ConfigError, match="cannot be a device name"):
        parse_config(raw)


def test_a_bad_run_folder_is_refused_before_anything_starts(tmp_path: Path) -> None:
    """No device is reached, no session folder made: the error comes first and says what to do. (A run
    trained on other objects: test_a_run_of_other_objects_is_refused_before_anything_moves.)"""
    from rig.collect import collect
    from virdo.live import LiveError

    raw = yaml.safe_load((Path(__file__).parents[1] / "configs" / "sim.yaml").read_text())
    raw["hosts"]["local"]["listen"] = [f"tcp/127.0.0.1:{free_port()}"]
    cfg = tmp_path / "sim.yaml"
    cfg.write_text(yaml.safe_dump(raw))
    out = tmp_path / "rec"
    kw = {"rig": cfg, "out": out, "progress": False, "say": lambda *_a: None}
    with pytest.raises(LiveError, match="no such run folder"):
        collect("spatula_table", live=tmp_path / "nope", **kw)
    (tmp_path / "empty").mkdir()
    with pytest.raises(LiveError, match="not a trained run: no checkpoint"):
        collect("spatula_table", live=tmp_path / "empty", **kw)
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(LiveError, match=r"cannot be read|not a trained run"):
        collect("spatula_table", live=tmp_path / "junk", **kw)
    with pytest.raises(ConfigError, match="contact protocols"):
        collect("nominal_scan", live=tmp_path / "nope", **kw)
    assert not out.exists()


# --- on the simulated rig -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sim_rig(tmp_path_factory) -> Iterator[Path]:
    """The sim rig's devices in a ``rig up`` child process for the module (as ``rig collect`` starts them),
    on a free port; yields its config file. Every collect of the module uses them."""
    from rig.collect import reach_devices
    from rig.config import load_config
    from tests.test_collect import sim_config

    cfg = sim_config(tmp_path_factory.mktemp("sim"))
    rig_cfg = load_config(cfg)
    session = bus.open_tool_session(rig_cfg)
    try:
        with reach_devices(rig_cfg, session, 0, say=lambda *_a: None):
            yield cfg
    finally:
        session.close()


@pytest.fixture(scope="module")
def sim_run(sim_rig: Path, tmp_path_factory) -> tuple[Path, Path, Path]:
    """``(rig config, recordings, run)``: a short nominal scan (4 views) and 1 episode of spatula_1 on the
    sim rig, and a run trained on them in seconds (tiny preset; enough for a surface to mesh)."""
    from rig.collect import collect
    from virdo.dataset import build_training_data, write_split
    from virdo.train import TrainConfig, train

    tmp = tmp_path_factory.mktemp("live")
    cfg = sim_rig
    out = tmp / "rec"
    views = tmp / "views.yaml"
    views.write_text(
        yaml.safe_dump({"view_yaws": [0.0, 3.142], "view_tilts": [0.9], "view_rolls": [0.0, 3.142]})
    )
    quiet = {"progress": False, "say": lambda *_a: None}
    scan = collect("nominal_scan", rig=cfg, object_id="spatula_1", out=out, params=views, **quiet)
    assert not scan.aborted, scan.episodes
    table = collect("spatula_table", rig=cfg, episodes=1, steps=3, seed=1, out=out, **quiet)
    assert not table.aborted, table.episodes
    data, norms = build_training_data(out, say=lambda _m: None)
    run = tmp / "run"
    write_split(run, data, out)
    over = {
        "progress": False,
        "plot": False,
        "stage1": {"epochs": 3, "passes_per_epoch": 40},
        "stage2": {"epochs": 1},
    }
    train(data, TrainConfig.preset("tiny", over), run, "cpu", normalization=norms)
    return cfg, out, run


FAST_LIVE = {"particles": 6, "epochs": 2, "resolution": 32}


@pytest.mark.slow
def test_live_collect_records_every_step_and_serves_foxglove(sim_run, tmp_path: Path) -> None:
    """``rig collect --live RUN --foxglove PORT`` on the sim rig: every step is estimated or counted as
    skipped, the derived channels decode with Foxglove's reader (mcap_ros2), and a Foxglove WebSocket
    client receives the mesh and the contact line while the episode runs."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from rig.collect import collect
    from virdo.live import LiveConfig

    cfg, out, run = sim_run
    port = free_port()
    client = FoxgloveClient(f"ws://127.0.0.1:{port}", [TOPIC_ESTIMATE_MESH, TOPIC_ESTIMATE_CONTACT_LINE])
    threads: list[threading.Thread] = []

    def say(text: str) -> None:
        if "Foxglove live view on" in text:  # the server is up: connect now
            threads.append(client.start())

    steps = 4
    res = collect(
        "spatula_table",
        rig=cfg,
        episodes=1,
        steps=steps,
        seed=3,
        out=out,
        progress=False,
        say=say,
        live=run,
        live_config=LiveConfig(**FAST_LIVE),
        foxglove=port,
    )
    client.stop.set()
    for t in threads:
        t.join(10)
    (entry,) = res.episodes
    assert not entry["aborted"], entry
    assert entry["live_estimated_steps"] + entry["live_skipped_steps"] == steps, entry
    assert entry["live_failed_steps"] == 0 and entry["live_estimated_steps"] >= 2, entry

    assert client.error is None, client.error
    assert client.payloads[TOPIC_ESTIMATE_MESH] and client.payloads[TOPIC_ESTIMATE_CONTACT_LINE]
    mesh = decode(m.Marker, client.payloads[TOPIC_ESTIMATE_MESH][0])
    assert mesh.type == m.Marker.TRIANGLE_LIST and mesh.header.frame_id == "base"
    assert len(mesh.points) > 0 and len(mesh.points) % 3 == 0
    for topic in ("/live/cloud", "/tf", "/tf_static", "/ft/wrench", TOPIC_ESTIMATE_STATUS):
        assert topic in client.advertised, topic

    path = Path(entry["file"])
    ep = read_episode(path)
    live = ep.meta(META_LIVE)
    assert live is not None and int(live["live_skipped_steps"]) == entry["live_skipped_steps"]
    assert int(live["estimated_steps"]) == entry["live_estimated_steps"]
    recorded = {t: [s for _r, s in ep.decoded([t])] for t in ep.channels if t.startswith("/estimate/")}
    n = entry["live_estimated_steps"]
    for topic in (TOPIC_ESTIMATE_MESH, TOPIC_ESTIMATE_CONTACT_LINE, TOPIC_ESTIMATE_MEASURED_WRENCH):
        assert len(recorded[topic]) == n, topic
    status = recorded[TOPIC_ESTIMATE_STATUS]
    assert len(status) == n and [s.episode for s in status] == [0] * n
    assert sorted({s.step for s in status}) == [s.step for s in status], (
        "one status per estimated step, in order"
    )
    assert all(s.latency_s > 0 and s.particles == FAST_LIVE["particles"] for s in status)
    assert all(np.isfinite(s.spread) and s.contact_std.shape == (s.contact_std.size,) for s in status)
    predicted = sum(s.predicted for s in status)
    assert len(recorded.get(TOPIC_ESTIMATE_PREDICTED_WRENCH, [])) == predicted
    assert len(recorded.get(TOPIC_ESTIMATE_PREDICTED_MESH, [])) == predicted
    # the bus copies of the steps and estimates are not recorded again: /steps stays the derived one
    records = {s.step: s for _r, s in ep.decoded([TOPIC_STEPS])}
    assert len(records) == steps
    # the surfaces are in base: around the wrist of their step, reaching down to the table it presses
    for st, mk in zip(status, recorded[TOPIC_ESTIMATE_MESH], strict=True):
        if mk.action == m.Marker.ADD:
            v = mk.vertices()
            wrist = records[st.step].wrist_pose.position.to_array()
            assert np.linalg.norm(v.mean(axis=0) - wrist) < 0.3 and v[:, 2].min() < wrist[2]
    for line in recorded[TOPIC_ESTIMATE_CONTACT_LINE]:
        if line.action == m.Marker.ADD:
            assert line.vertices().shape == (2, 3) and np.abs(line.vertices()[:, 2]).max() < 0.01
    tf = [t for _r, msg in ep.decoded(["/tf"]) for t in msg.transforms]
    assert len(tf) == steps and all((t.header.frame_id, t.child_frame_id) == ("base", "wrist") for t in tf)

    # Foxglove's own reader decodes every derived channel from the schema in the file
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        channels = {c.topic: c for c in reader.get_summary().channels.values()}
        topics = [t for t in channels if t.startswith("/estimate/")]
        decoded = {t: 0 for t in topics}
        for _s, ch, _msg, obj in reader.iter_decoded_messages(topics=topics):
            decoded[ch.topic] += 1
            if ch.topic == TOPIC_ESTIMATE_MESH:
                assert obj.type == 11 and len(obj.points) % 3 == 0
    assert decoded == {t: len(v) for t, v in recorded.items()}
    assert all(channels[t].metadata["source"] == "derived" for t in topics)


@pytest.mark.slow
def test_rig_estimate_follows_a_collect_of_another_caller(sim_run) -> None:
    """``rig estimate RUN`` subscribes to the steps a collect publishes and publishes its estimates on the
    bus; the collecting side sees them on rig/<rig>/estimate/status."""
    from rig.collect import collect
    from rig.config import load_config
    from rig.estimate import estimate
    from virdo.live import LiveConfig

    cfg, out, run = sim_run
    rig_cfg = load_config(cfg)
    keys = bus.Keys(rig_cfg.rig.name)
    steps = 3
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # the two tools on one machine: collect dials rig estimate
    stop = threading.Event()
    result: dict = {}
    ready = threading.Event()
    failures: list[BaseException] = []

    def say(text: str) -> None:
        if text.startswith("estimate: waiting for the steps"):
            ready.set()

    def run_estimate() -> None:
        try:
            result.update(
                estimate(
                    run,
                    rig=cfg,
                    recordings=out,
                    live_config=LiveConfig(**FAST_LIVE),
                    max_steps=steps,
                    listen=[endpoint],
                    stop=stop,
                    say=say,
                )
            )
        except BaseException as err:
            failures.append(err)
            ready.set()

    statuses: list[m.EstimateStatus] = []
    arrived = threading.Condition()

    def on_status(raw: bus.RawMessage) -> None:
        with arrived:
            statuses.append(raw.decode(m.EstimateStatus))
            arrived.notify_all()

    thread = threading.Thread(target=run_estimate, daemon=True)
    thread.start()
    assert ready.wait(60) and not failures, failures
    watcher_session = bus.open_session(rig_cfg, None, connect=[endpoint])  # what any dialing tool sees
    sub = bus.subscribe(watcher_session, keys.estimate("status"), on_status)
    res = collect(
        "spatula_table",
        rig=cfg,
        episodes=1,
        steps=steps,
        seed=5,
        out=out,
        progress=False,
        say=lambda *_a: None,
        connect=[endpoint],
    )
    thread.join(120)
    stop.set()  # never leave it running, whatever happened
    thread.join(30)
    assert not failures, failures
    assert result["steps"] == steps and result["episodes"] == 1
    with arrived:  # the last status may still be on its way
        arrived.wait_for(lambda: len(statuses) + result["skipped"] >= steps, timeout=10)
    sub.undeclare()
    watcher_session.close()
    assert not res.aborted
    assert len(statuses) + result["skipped"] == steps and statuses, (len(statuses), result)
    assert all(s.episode == 0 for s in statuses)


@pytest.mark.slow
def test_a_run_of_other_objects_is_refused_before_anything_moves(sim_run, tmp_path: Path) -> None:
    """A run trained on spatula_1 cannot estimate spatula_2 (nor another rig's objects): the error names the
    run's objects, before collect reaches any device or makes any file."""
    from rig.collect import collect
    from virdo.live import LiveError

    cfg, out, run = sim_run
    before = sorted(p.name for p in out.iterdir())
    with pytest.raises(LiveError, match=r"trained on \['spatula_1'\], not on 'spatula_2'"):
        collect("spatula_table", rig=cfg, object_id="spatula_2", out=out, live=run, progress=False)
    assert sorted(p.name for p in out.iterdir()) == before
