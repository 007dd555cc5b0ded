"""The recorder: bytes copied into MCAP, envelopes as MCAP fields, gaps, never overwriting, the Zenoh
recorder with its stop handshake, session folders, resume, and a SIGKILL in the middle of an episode."""

from __future__ import annotations

import dataclasses
import io
import json
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Footer, Message, MessageIndex, SummaryOffset
from mcap.stream_reader import StreamReader, get_chunk_data_stream
from mcap_ros2.decoder import DecoderFactory

from rig import bus
from rig import messages as m
from rig.cdr import encode, schema_of
from rig.errors import RecordingError
from rig.recorder import (
    MCAP_MAGIC,
    META_EPISODE,
    META_EPISODE_END,
    SESSION_FILE,
    TOPIC_STEPS,
    TOPIC_TF,
    TOPIC_TF_STATIC,
    EpisodeWriter,
    McapChunkWriter,
    Recorder,
    episode_filename,
    load_session,
    new_session_dir,
    static_frames_from_config,
    topic_for_key,
    write_session_yaml,
)
from rig.recording import (
    COMPLETE,
    INTERRUPTED,
    UNFINISHED,
    episode_state,
    info,
    next_episode_index,
    read_episode,
    recover,
    resume_plan,
)
from tests.support import free_port, minimal_raw_config, wait_matched

ROOT = Path(__file__).resolve().parents[1]
WRENCH_KEY = "rig/t/ft/wrench"


def wrench_raw(seq: int, *, lost: int = 0, status: int = 0, key: str = WRENCH_KEY) -> bus.RawMessage:
    dev = 1_700_000_000_000_000_000 + seq * 142_857
    sample = m.WrenchSample(
        m.Header(m.Time.from_ns(dev), "ft_sensor"),
        m.Wrench.from_array([0.1 * seq, -0.2, 5.0, 0.01, 0.02, -0.03]),
        seq,
        seq,
        status,
        lost,
    )
    return bus.RawMessage(key, encode(sample), schema_of(m.WrenchSample).zenoh_schema, seq, dev, dev + 40_000)


def raw_of(msg: object, key: str, seq: int, dev: int, recv: int) -> bus.RawMessage:
    return bus.RawMessage(key, encode(msg), schema_of(type(msg)).zenoh_schema, seq, dev, recv)


def sample_messages() -> list[bus.RawMessage]:
    cloud = m.PointCloud2.from_arrays(
        m.Header(m.Time(5, 6), "scanner"), np.arange(4 * 5 * 3, dtype=np.float32).reshape(4, 5, 3) / 100
    )
    state = m.ArmState(m.Header(m.Time(7, 8), "base"), m.Pose(m.Point(0.5, 0.0, 0.2)), np.arange(7.0))
    truth = m.SimTruth(m.Header(m.Time(9, 10), "wrist"), "spatula_1", contact_kind="line")
    return [
        wrench_raw(1),
        raw_of(state, "rig/t/arm/state", 1, 1_000, 2_000),
        raw_of(cloud, "rig/t/scanner/cloud", 1, 3_000, 4_000),
        raw_of(truth, "rig/t/sim/truth", 1, 5_000, 6_000),
        wrench_raw(2),
        raw_of(state, "rig/t/arm/state", 2**32 + 5, 7_000, 8_000),
    ]


# --- EpisodeWriter ----------------------------------------------------------------------------------------
def test_bytes_sequence_and_times_are_copied_exactly(tmp_path: Path) -> None:
    raws = sample_messages()
    path = tmp_path / episode_filename(0)
    with EpisodeWriter(path, {"object": "spatula_1", "seed": 7}) as w:
        for raw in raws:
            w.write_raw(raw)
    with open(path, "rb") as f:
        reader = make_reader(f)
        got = [(c.topic, msg) for _s, c, msg in reader.iter_messages(log_time_order=False)]
        summary = reader.get_summary()
    assert len(got) == len(raws)
    for (topic, msg), raw in zip(got, raws, strict=True):
        assert topic == topic_for_key(raw.key)
        assert msg.data == raw.payload, "the recorder copies the bus bytes, never re-encodes"
        assert msg.sequence == raw.sequence % 2**32
        assert msg.publish_time == raw.device_time_ns
        assert msg.log_time == raw.recv_time_ns
    schemas = {summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert schemas == {
        "rig_msgs/msg/WrenchSample",
        "rig_msgs/msg/ArmState",
        "sensor_msgs/msg/PointCloud2",
        "rig_msgs/msg/SimTruth",
    }
    for c in summary.channels.values():
        assert c.message_encoding == "cdr"
        assert summary.schemas[c.schema_id].encoding == "ros2msg"
        assert c.metadata["source"] == "bus"
        assert c.metadata["zenoh_key"].startswith("rig/t/")


def test_channels_decode_with_the_mcap_ros2_decoder(tmp_path: Path) -> None:
    path = tmp_path / episode_filename(0)
    with EpisodeWriter(path, {}) as w:
        for raw in sample_messages():
            w.write_raw(raw)
        w.write(TOPIC_STEPS, m.StepRecord(object_id="spatula_1", step=3, action_executed=np.ones(6)))
        w.write(TOPIC_TF, m.TFMessage([m.TransformStamped(m.Header(m.Time(1, 0), "base"), "wrist")]))
    decoded = {}
    with open(path, "rb") as f:
        for _s, channel, _msg, obj in make_reader(
            f, decoder_factories=[DecoderFactory()]
        ).iter_decoded_messages():
            decoded.setdefault(channel.topic, obj)
    assert decoded["/ft/wrench"].wrench.force.x == pytest.approx(0.1)
    assert decoded["/ft/wrench"].header.frame_id == "ft_sensor"
    assert list(decoded["/arm/state"].q) == list(np.arange(7.0))
    assert decoded["/scanner/cloud"].width == 5 and decoded["/scanner/cloud"].height == 4
    assert decoded["/sim/truth"].contact_kind == "line"
    assert decoded[TOPIC_STEPS].step == 3 and list(decoded[TOPIC_STEPS].action_executed) == [1.0] * 6
    assert decoded[TOPIC_TF].transforms[0].child_frame_id == "wrist"


def test_derived_messages_get_times_and_sequences(tmp_path: Path) -> None:
    path = tmp_path / episode_filename(0)
    stamp = m.Header(m.Time(100, 5), "base")
    with EpisodeWriter(path, {}) as w:
        w.write(TOPIC_STEPS, m.StepRecord(header=stamp, step=0), log_time_ns=200_000_000_000)
        w.write(TOPIC_STEPS, m.StepRecord(header=stamp, step=1), log_time_ns=201_000_000_000, sequence=41)
        w.write(TOPIC_TF, m.TFMessage([]), log_time_ns=202_000_000_000, publish_time_ns=7)
    with open(path, "rb") as f:
        msgs = [msg for _s, _c, msg in make_reader(f).iter_messages(log_time_order=False)]
    assert [(x.sequence, x.log_time, x.publish_time) for x in msgs] == [
        (1, 200_000_000_000, 100_000_000_005),
        (41, 201_000_000_000, 100_000_000_005),
        (1, 202_000_000_000, 7),
    ]


def test_gaps_duplicates_and_sensor_losses_are_counted_and_flagged(tmp_path: Path) -> None:
    path = tmp_path / episode_filename(4)
    w = EpisodeWriter(path, {})
    for seq in [1, 2, 3, 6, 7, 7, 5, 8, 12]:  # missing 4, 5 (5 arrives late), 9-11; 7 twice
        w.write_raw(wrench_raw(seq, lost=3 if seq == 2 else 0, status=1 if seq == 8 else 0))
    for seq in (1, 2, 3):
        w.write_raw(raw_of(m.ArmState(), "rig/t/arm/state", seq, seq, seq))
    stats = w.close()
    st = stats.streams["/ft/wrench"]
    assert (st.received, st.written) == (9, 9)
    assert st.missing == 5 and st.gap_events == 2 and st.out_of_order == 2
    assert (st.first_sequence, st.last_sequence) == (1, 12)
    assert (st.lost_before_samples, st.lost_before_total, st.status_faults) == (1, 3, 1)
    assert stats.streams["/arm/state"].missing == 0
    assert stats.gaps == {"/ft/wrench": 5}
    assert stats.wrench_gaps and not stats.ok
    assert {"wrench_gaps", "wrench_sensor_gaps", "wrench_status_faults", "out_of_order"} <= set(stats.flags)
    assert stats.index == 4
    ep = read_episode(path)
    end = ep.meta(META_EPISODE_END)
    assert end is not None and end["status"] == "complete"
    assert "wrench_gaps" in end["flags"].split(",")
    assert json.loads(end["streams"])["/ft/wrench"]["missing"] == 5


def test_a_jump_of_the_device_time_is_flagged_and_shown(tmp_path: Path) -> None:
    """No sequence missing, but the device time of one sample steps 40 ms (the F/T node's clock mapping
    jumped, issue 14): rig info shows the range of the steps and names the episode."""
    from rig.recording import format_info, info

    w = EpisodeWriter(tmp_path / episode_filename(0), {})
    for seq in range(1, 101):
        raw = wrench_raw(seq)
        if seq > 50:
            raw = dataclasses.replace(raw, device_time_ns=raw.device_time_ns + 40_000_000)
        w.write_raw(raw)
    stats = w.close()
    st = stats.streams["/ft/wrench"]
    assert (st.min_step_ns, st.max_step_ns) == (142_857, 142_857 + 40_000_000)
    assert st.device_time_jumps and stats.gaps == {}
    text = format_info(info(tmp_path / episode_filename(0)))
    assert "device time steps 0.14-40.14 ms" in text and "device time stepped more than 3" in text, text
    # the same when rig info reads every message (an unfinished file, or --verify)
    assert "device time steps 0.14-40.14 ms" in format_info(info(tmp_path, verify=True))


def _counted_wrench(env: int, counter: int, dev: int, lost: int = 0) -> bus.RawMessage:
    """A wrench sample: envelope sequence ``env``, the sensor's counters at ``counter``, stamped ``dev``."""
    sample = m.WrenchSample(m.Header(m.Time.from_ns(dev), "ft_sensor"), m.Wrench(), counter, counter, 0, lost)
    return bus.RawMessage(
        WRENCH_KEY, encode(sample), schema_of(m.WrenchSample).zenoh_schema, env, dev, dev + 40_000
    )


def test_rig_info_tells_samples_lost_at_the_sensor_from_a_clock_jump(tmp_path: Path) -> None:
    """Issue 14: two episodes at 1 kHz whose envelope sequences have no gap. In the first the sensor's counter
    skips 12 samples (lost on the UDP link before the F/T node) and the device time steps 13 ms with it: that
    is sensor loss, not a clock jump. In the second the same loss, and later a 40 ms step with the counter
    consecutive: a clock jump as well. rig info says which, from the index and when it reads every message."""
    from rig.recording import format_info, info

    t0 = 1_700_000_000_000_000_000

    def episode(index: int, jump_at: int | None) -> None:
        w = EpisodeWriter(tmp_path / episode_filename(index), {})
        counter, dev = 100, t0
        for env in range(1, 301):
            lost = 12 if env == 101 else 0
            counter += 1 + lost
            dev += (1 + lost) * 1_000_000 + (40_000_000 if env == jump_at else 0)
            w.write_raw(_counted_wrench(env, counter, dev, lost))
        st = w.close().streams["/ft/wrench"]
        assert (st.min_step_ns, st.max_step_ns)[1] >= 13_000_000 and st.device_time_jumps
        assert st.clock_jumps == (jump_at is not None)
        assert (st.min_count_step_ns, st.max_count_step_ns) == (
            1_000_000,
            41_000_000 if jump_at else 1_000_000,
        )

    episode(0, None)
    episode(1, 200)
    for verify in (False, True):
        rep = info(tmp_path, verify=verify)
        lossy, jumpy = (next(c for c in e.channels if c.topic == "/ft/wrench") for e in rep.episodes)
        assert (lossy.lost_before_samples, lossy.lost_before_total) == (1, 12)
        assert not lossy.time_jumps and jumpy.time_jumps
        text = format_info(rep)
        assert (
            "sensor-lost samples 12 (in 1 gap(s)), device time steps 1.00-13.00 ms (1.00-1.00 ms per" in text
        )
        assert "device time steps 1.00-41.00 ms, stamp lag" in text, text  # per count: the same range
        jump_line = next(line for line in text.splitlines() if "device time stepped" in line)
        assert episode_filename(1) in jump_line and episode_filename(0) not in jump_line, jump_line
        loss_line = next(
            line for line in text.splitlines() if "lost before they reached the F/T node" in line
        )
        assert loss_line.startswith("  24 wrench sample(s)"), loss_line
        assert episode_filename(0) in loss_line and episode_filename(1) in loss_line


def test_datagrams_lost_from_the_sim_box_are_sensor_loss_in_rig_info(peers, tmp_path: Path) -> None:
    """The simulated Net F/T box drops 15 consecutive records (rdt_sequence 301-315) on its way to the UDP
    backend; the F/T node stamps the samples with its device clock and publishes them, the recorder writes
    them. No envelope sequence is missing, the device time steps 16 ms over the hole, and rig info reports
    15 sensor-lost samples and no clock jump."""
    from drivers.ft.backends import NetFTUdpBackend
    from drivers.ft.node import FTNode
    from drivers.sim.netft_server import NetFTFaults, SimNetFTServer
    from rig.recording import format_info, info

    device, tool, keys = peers
    server = SimNetFTServer(
        lambda _t: np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]),
        rate_hz=1000.0,
        faults=NetFTFaults(drop=set(range(301, 316))),
    )
    backend = NetFTUdpBackend("127.0.0.1", rdt_port=server.rdt_port, http_port=server.http_port)
    node = FTNode(device, keys, "ft", backend, rate_hz=1000.0)
    key = keys.stream("ft", "wrench")
    try:
        with Recorder(tool, keys, tmp_path) as rec:
            wait_matched(node.publishers["wrench"])
            path = rec.start_episode(0)
            node.start()
            assert rec.wait_seen({key: 800}, 60.0), "the F/T node published fewer than 800 samples in 60 s"
            node.close()
            stats = rec.end_episode({key: node.publishers["wrench"].sequence})
    finally:
        node.close()
        server.close()
    st = stats.streams["/ft/wrench"]
    assert st.missing == 0 and st.lost_before_total >= 15, (st.missing, st.lost_before_total)
    assert st.max_step_ns >= 15_000_000 and st.device_time_jumps  # the hole, seen in the raw steps
    assert not st.clock_jumps, (st.min_count_step_ns, st.max_count_step_ns)
    (ch,) = [c for c in info(path).episodes[0].channels if c.topic == "/ft/wrench"]
    assert not ch.time_jumps and ch.lost_before_total == st.lost_before_total
    text = format_info(info(tmp_path))
    assert "device time stepped" not in text and "lost before they reached the F/T node" in text, text


def test_a_clean_stream_is_not_flagged(tmp_path: Path) -> None:
    w = EpisodeWriter(tmp_path / episode_filename(0), {})
    for seq in range(1, 101):
        w.write_raw(wrench_raw(seq))
    stats = w.close()
    assert stats.ok and stats.flags == [] and stats.gaps == {}
    assert stats.streams["/ft/wrench"].rate_hz == pytest.approx(1e9 / 142_857, rel=1e-6)
    assert (
        stats.streams["/ft/wrench"].max_step_ns == 142_857
        and not stats.streams["/ft/wrench"].device_time_jumps
    )


def test_metadata_records(tmp_path: Path) -> None:
    path = tmp_path / episode_filename(2)
    with EpisodeWriter(
        path, {"protocol": "spatula_table", "seed": 5, "ok": True, "ranges": [0.02, 0.01]}
    ) as w:
        w.write_metadata("normalization", {"object_id": "spatula_1", "norm_scale": "3.5"})
        with pytest.raises(RecordingError, match="keys must be strings"):
            w.write_metadata("bad", {1: "x"})  # type: ignore[dict-item]
    ep = read_episode(path)
    head = ep.meta(META_EPISODE)
    assert head is not None
    assert (head["protocol"], head["seed"], head["ok"], head["index"]) == ("spatula_table", "5", "true", "2")
    assert json.loads(head["ranges"]) == [0.02, 0.01]
    assert json.loads(head["software"])["rig"]
    assert ep.meta("normalization") == {"object_id": "spatula_1", "norm_scale": "3.5"}


def test_never_overwrites_an_episode(tmp_path: Path) -> None:
    path = tmp_path / episode_filename(0)
    EpisodeWriter(path, {}).close()
    before = path.read_bytes()
    with pytest.raises(RecordingError, match="already exists; an episode file is never overwritten"):
        EpisodeWriter(path, {})
    assert path.read_bytes() == before
    with pytest.raises(RecordingError, match="does not exist"):
        EpisodeWriter(tmp_path / "nope" / episode_filename(0), {})
    with pytest.raises(RecordingError, match="compression must be one of"):
        EpisodeWriter(tmp_path / episode_filename(1), {}, compression="gzip")
    with pytest.raises(RecordingError, match=r"must end in \.mcap"):
        EpisodeWriter(tmp_path / "episode_0001.bag", {})


def test_close_is_idempotent_and_closed_writers_refuse(tmp_path: Path) -> None:
    w = EpisodeWriter(tmp_path / episode_filename(0), {})
    w.write_raw(wrench_raw(1))
    first = w.close()
    assert w.close() is first
    with pytest.raises(RecordingError, match="is closed"):
        w.write_raw(wrench_raw(2))
    with pytest.raises(RecordingError, match="status must be"):
        EpisodeWriter(tmp_path / episode_filename(1), {}).close("done")


def test_an_exception_inside_the_context_aborts_the_episode(tmp_path: Path) -> None:
    path = tmp_path / episode_filename(0)
    with pytest.raises(ValueError), EpisodeWriter(path, {}) as w:
        w.write_raw(wrench_raw(1))
        raise ValueError("force limit")
    end = read_episode(path).meta(META_EPISODE_END)
    assert end is not None and end["status"] == "aborted" and "force limit" in end["reason"]


def test_a_schema_this_rig_does_not_know_is_kept_but_flagged(tmp_path: Path) -> None:
    path = tmp_path / episode_filename(0)
    w = EpisodeWriter(path, {})
    w.write_raw(bus.RawMessage("rig/t/x/future", b"\x00\x01\x00\x00abc", "rig_msgs/msg/Future@1", 1, 1, 2))
    w.write_raw(
        bus.RawMessage("rig/t/x/old", b"\x00\x01\x00\x00abcd", "rig_msgs/msg/WrenchSample@9", 1, 1, 2)
    )
    stats = w.close()
    assert "unknown_schema" in stats.flags
    with open(path, "rb") as f:
        rows = [(c.topic, s, c.metadata, msg.data) for s, c, msg in make_reader(f).iter_messages()]
    assert [(t, s) for t, s, _md, _d in rows] == [("/x/future", None), ("/x/old", None)]
    assert rows[1][2]["zenoh_schema"] == "rig_msgs/msg/WrenchSample@9"
    assert rows[0][3] == b"\x00\x01\x00\x00abc"


def test_periodic_flush_puts_chunks_on_disk_before_close(tmp_path: Path) -> None:
    now = [0.0]
    path = tmp_path / episode_filename(0)
    w = EpisodeWriter(path, {}, flush_interval_s=0.1, clock=lambda: now[0])
    for seq in range(1, 51):
        w.write_raw(wrench_raw(seq))
    assert _recoverable(path) == 0, "the open chunk is not on disk yet"
    now[0] = 0.1
    w.write_raw(wrench_raw(51))  # the interval has passed: this write closes and flushes the chunk
    assert _recoverable(path) == 51
    w.write_raw(wrench_raw(52))
    now[0] = 0.15
    w.tick()
    assert _recoverable(path) == 51, "not yet due"
    now[0] = 0.25
    w.tick()
    assert _recoverable(path) == 52, "an idle tick flushes what is pending"
    w.close()
    assert episode_state(path) == COMPLETE


def _recoverable(path: Path) -> int:
    return sum(1 for _ in read_episode(path).messages())


# --- the Zenoh recorder ------------------------------------------------------------------------------------
def test_recorder_records_an_episode_over_zenoh(peers, rig_config, tmp_path: Path) -> None:
    device, tool, keys = peers
    frames = static_frames_from_config(rig_config)
    with Recorder(tool, keys, tmp_path, static_frames=frames) as rec:
        ft = bus.StreamPublisher(device, keys.stream("ft", "wrench"), m.WrenchSample)
        arm = bus.StreamPublisher(device, keys.stream("arm", "state"), m.ArmState)
        scanner = bus.StreamPublisher(device, keys.stream("scanner", "cloud"), m.PointCloud2)
        for p in (ft, arm, scanner):
            wait_matched(p)
        for _ in range(50):
            ft.publish(m.WrenchSample())
        assert rec.wait_seen({ft.key: 50}, 5.0)  # before the episode: seen, not recorded
        path = rec.start_episode(0, {"object": "spatula_1"})
        sent: dict[str, list[bytes]] = {ft.key: [], arm.key: [], scanner.key: []}
        for i in range(400):
            sample = m.WrenchSample(rdt_sequence=i, wrench=m.Wrench.from_array([i, 0, 0, 0, 0, 0]))
            sent[ft.key].append(encode(sample))
            ft.publish_bytes(sent[ft.key][-1], device_time_ns=1_000 + i)
            if i % 7 == 0:
                sent[arm.key].append(encode(m.ArmState(q=np.full(7, float(i)))))
                arm.publish_bytes(sent[arm.key][-1])
        cloud = m.PointCloud2.from_arrays(m.Header.now("scanner"), np.zeros((120, 160, 3), np.float32))
        sent[scanner.key].append(encode(cloud))
        scanner.publish_bytes(sent[scanner.key][-1])
        rec.add_step(m.StepRecord(object_id="spatula_1", step=0, cloud_sequence=scanner.sequence))
        rec.add_frames([m.TransformStamped(m.Header.now("base"), "wrist", m.Transform())])
        rec.add_metadata("normalization", {"norm_scale": 2.0})
        stats = rec.end_episode({ft.key: ft.sequence, arm.key: arm.sequence, scanner.key: scanner.sequence})
        assert rec.live().idle_discarded == 50
        with pytest.raises(RecordingError, match="no episode is open"):
            rec.add_step(m.StepRecord())
    assert stats.ok, stats.flags
    assert stats.streams["/ft/wrench"].written == 400 and stats.streams["/ft/wrench"].first_sequence == 51
    assert stats.streams["/arm/state"].written == len(sent[arm.key])
    assert stats.streams["/scanner/cloud"].written == 1
    assert stats.steps == 1 and stats.derived[TOPIC_TF] == 1 and stats.derived[TOPIC_TF_STATIC] == 1
    got: dict[str, list[bytes]] = {}
    ep = read_episode(path)
    assert ep.complete and not ep.recovered
    for msg in ep.messages():
        got.setdefault(msg.topic, []).append(msg.data)
    for key, payloads in sent.items():
        assert got[topic_for_key(key)] == payloads, f"{key}: bytes in the file == bytes published"
    tf_static = next(obj for _msg, obj in ep.decoded([TOPIC_TF_STATIC]))
    assert [t.child_frame_id for t in tf_static.transforms] == ["scanner", "ft_sensor"]
    assert ep.meta("normalization") == {"norm_scale": "2.0"}


def test_stop_handshake_waits_and_reports_a_lost_tail(peers, tmp_path: Path) -> None:
    device, tool, keys = peers
    with Recorder(tool, keys, tmp_path) as rec:
        ft = bus.StreamPublisher(device, keys.stream("ft", "wrench"), m.WrenchSample)
        wait_matched(ft)
        rec.start_episode(0)
        for _ in range(200):
            ft.publish(m.WrenchSample())
        stats = rec.end_episode({ft.key: ft.sequence}, timeout_s=10)  # waits for the tail in flight
        assert stats.streams["/ft/wrench"].written == 200 and stats.ok
        rec.start_episode(1)
        ft.publish(m.WrenchSample())
        t0 = time.monotonic()
        stats = rec.end_episode({ft.key: ft.sequence + 5}, timeout_s=0.3)
        # it waited for the tail until the timeout (the monotonic clock never runs short), then gave up and
        # counted the shortfall; the upper bound only catches a hang
        assert 0.3 <= time.monotonic() - t0 < 60
    assert stats.tail_missing == {"/ft/wrench": 5} and stats.expected_last == {"/ft/wrench": 206}
    assert "tail_lost" in stats.flags and not stats.ok
    end = read_episode(tmp_path / episode_filename(1)).meta(META_EPISODE_END)
    assert end is not None and json.loads(end["tail_missing"]) == {"/ft/wrench": 5}
    assert json.loads(end["expected_last"]) == {"/ft/wrench": 206}


def test_recorder_refuses_misuse(peers, tmp_path: Path) -> None:
    _device, tool, keys = peers
    EpisodeWriter(tmp_path / episode_filename(0), {}).close()
    with Recorder(tool, keys, tmp_path) as rec:
        with pytest.raises(RecordingError, match="never overwritten"):
            rec.start_episode(0)
        with pytest.raises(RecordingError, match="no episode is open"):
            rec.end_episode()
        rec.start_episode(1)
        with pytest.raises(RecordingError, match="still open"):
            rec.start_episode(2)
        with pytest.raises(RecordingError, match="takes a StepRecord"):
            rec.add_step(m.WrenchSample())  # type: ignore[arg-type]
    # closing with an open episode ends it as aborted
    end = read_episode(tmp_path / episode_filename(1)).meta(META_EPISODE_END)
    assert end is not None and end["status"] == "aborted" and "recorder closed" in end["reason"]
    with pytest.raises(RecordingError, match="does not exist"):
        Recorder(tool, keys, tmp_path / "missing")


# --- session folders and resume ----------------------------------------------------------------------------
def test_new_session_dirs_are_unique_and_never_reused(tmp_path: Path) -> None:
    a = new_session_dir(tmp_path / "rec", "spatula_table", "spatula_1", now=1_700_000_000)
    b = new_session_dir(tmp_path / "rec", "spatula_table", "spatula_1", now=1_700_000_000)
    assert a != b and a.is_dir() and b.is_dir()
    assert a.name.endswith("_spatula_table_spatula_1") and b.name == a.name + "-2"
    c = new_session_dir(tmp_path / "rec", "nominal scan/x", "a b", now=1_700_000_000)
    assert "/" not in c.name and " " not in c.name


def test_session_yaml_round_trip(rig_config, tmp_path: Path) -> None:
    path = write_session_yaml(
        tmp_path, rig_config=rig_config, protocol="spatula_table",
        parameters={"k": 24, "ranges": np.array([0.02, 0.01])}, seed=3, object_id="spatula_1",
    )  # fmt: skip
    assert path.name == SESSION_FILE
    doc = load_session(tmp_path)
    assert doc["protocol"] == {"name": "spatula_table", "parameters": {"k": 24, "ranges": [0.02, 0.01]}}
    assert (doc["seed"], doc["object"], doc["rig"]["rig"]["name"]) == (3, "spatula_1", rig_config.rig.name)
    assert doc["software"]["rig"] and doc["created"].endswith("Z")
    with pytest.raises(RecordingError, match="written once"):
        write_session_yaml(
            tmp_path, rig_config=rig_config, protocol="x", parameters={}, seed=0, object_id="o"
        )


def test_load_session_rejects_non_sessions(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match=r"is not a recording session: it has no session\.yaml"):
        load_session(tmp_path)
    (tmp_path / SESSION_FILE).write_text("just: text\n")
    with pytest.raises(RecordingError, match="missing key"):
        load_session(tmp_path)
    with pytest.raises(RecordingError, match="is not a folder"):
        load_session(tmp_path / "nope")


def _session(tmp_path: Path, rig_config) -> Path:
    d = tmp_path / "session"
    d.mkdir()
    write_session_yaml(d, rig_config=rig_config, protocol="p", parameters={}, seed=0, object_id="o")
    return d


def _unfinished(path: Path, n: int) -> None:
    """An episode whose writer flushed ``n`` messages and then vanished (no close)."""
    w = EpisodeWriter(path, {})
    for seq in range(1, n + 1):
        w.write_raw(wrench_raw(seq))
    w.flush()
    w._file.close()  # what a killed process leaves: no footer


def test_resume_continues_after_the_last_complete_episode(rig_config, tmp_path: Path) -> None:
    d = _session(tmp_path, rig_config)
    assert next_episode_index(d) == 0
    for i in (0, 1):
        EpisodeWriter(d / episode_filename(i), {}).close()
    aborted = EpisodeWriter(d / episode_filename(2), {})
    aborted.close("aborted", "force limit")
    _unfinished(d / episode_filename(3), 10)
    plan = resume_plan(d, set_aside=False)
    assert plan.next_index == 3 and plan.complete == (0, 1, 2)
    assert (d / episode_filename(3)).exists(), "set_aside=False renames nothing"
    assert next_episode_index(d) == 3
    assert not (d / episode_filename(3)).exists()
    kept = d / "episode_0003.interrupted.mcap"
    assert episode_state(kept) == UNFINISHED and _recoverable(kept) == 10
    # crash again in the same episode: the second unfinished file gets its own name
    _unfinished(d / episode_filename(3), 4)
    assert next_episode_index(d) == 3
    assert (d / "episode_0003.interrupted-2.mcap").exists() and _recoverable(kept) == 10
    EpisodeWriter(d / episode_filename(3), {}).close()
    assert next_episode_index(d) == 4
    states = {e.path.name: e.state for e in info(d).episodes}
    assert states["episode_0003.interrupted.mcap"] == INTERRUPTED and states["episode_0002.mcap"] == "aborted"
    with pytest.raises(RecordingError, match="not a recording session"):
        next_episode_index(tmp_path)


# --- SIGKILL ------------------------------------------------------------------------------------------------
CHILD = textwrap.dedent(
    """
    import json, sys, time
    from pathlib import Path
    from rig import bus, messages as m
    from rig.config import parse_config
    from rig.recorder import Recorder, write_session_yaml

    folder, raw = Path(sys.argv[1]), json.loads(sys.argv[2])
    cfg = parse_config(raw)
    session = bus.open_session(cfg, "local")
    keys = bus.Keys(cfg.rig.name)
    write_session_yaml(folder, rig_config=cfg, protocol="kill", parameters={}, seed=0, object_id="o")
    rec = Recorder(session, keys, folder, flush_interval_s=0.1)
    pub = bus.StreamPublisher(session, keys.stream("ft", "wrench"), m.WrenchSample)
    while not pub._pub.matching_status.matching:
        time.sleep(0.001)
    def say(**kw):
        print(json.dumps(kw), flush=True)
    for ep in (0, 1):
        rec.start_episode(ep, {"episode": ep})
        for _ in range(300):
            pub.publish(m.WrenchSample())
        rec.add_step(m.StepRecord(episode=ep, step=0))
        st = rec.end_episode({pub.key: pub.sequence})
        say(closed=ep, written=st.streams["/ft/wrench"].written)
    rec.start_episode(2, {"episode": 2})
    say(started=2, first_seq=pub.sequence + 1)
    while True:  # about 7 kHz until killed, with the recorder's own progress
        for _ in range(70):
            pub.publish(m.WrenchSample())
        time.sleep(0.01)
        live = rec.live()
        say(written=live.streams.get("/ft/wrench", (0, 0))[0], t=live.time_s)
    """
)


def test_sigkill_keeps_closed_episodes_and_the_flushed_part_of_the_open_one(tmp_path: Path) -> None:
    folder = tmp_path / "session"
    folder.mkdir()
    raw = minimal_raw_config("kill")
    raw["hosts"]["local"]["listen"] = [f"tcp/127.0.0.1:{free_port()}"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(folder), json.dumps(raw)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT,
    )  # fmt: skip
    closed: dict[int, int] = {}
    progress: list[tuple[float, int]] = []
    first_seq = 0
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            event = json.loads(line)
            if "closed" in event:
                closed[event["closed"]] = event["written"]
            elif "started" in event:
                first_seq = event["first_seq"]
            else:
                progress.append((event["t"], event["written"]))
                if event["written"] >= 3000 and progress[-1][0] - progress[0][0] >= 0.6:
                    break
        else:
            pytest.fail(f"the child stopped early: {proc.stderr.read() if proc.stderr else ''}")
        kill_t = time.monotonic()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    assert closed == {0: 300, 1: 300}
    for i in (0, 1):
        path = folder / episode_filename(i)
        ep = read_episode(path)
        assert ep.complete and episode_state(path) == COMPLETE, "a completed episode is intact"
        assert ep.message_counts == {"/ft/wrench": 300, TOPIC_STEPS: 1}
    open_path = folder / episode_filename(2)
    assert episode_state(open_path) == UNFINISHED
    seqs = [msg.sequence for msg in read_episode(open_path).messages(["/ft/wrench"])]
    due = max((n for t, n in progress if t <= kill_t - 0.2), default=0)
    assert due > 0
    assert len(seqs) >= due, f"recovered {len(seqs)} messages, but {due} were written 0.2 s before the kill"
    assert seqs == list(range(first_seq, first_seq + len(seqs))), "a gap-free prefix of what was sent"
    report = info(folder)
    states = {e.path.name: (e.state, e.recovered) for e in report.episodes}
    assert states[episode_filename(2)] == (UNFINISHED, True)
    assert states[episode_filename(0)] == (COMPLETE, False)
    result = recover(open_path)
    assert result.messages == len(seqs) and episode_state(result.output) == "recovered"
    assert next_episode_index(folder) == 2
    assert (folder / "episode_0002.interrupted.mcap").exists() and not open_path.exists()


# --- the MCAP writer itself ---------------------------------------------------------------------------------
def _top_level_records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, total length) of every top-level record; the framing must end exactly at the
    closing magic."""
    assert data[:8] == MCAP_MAGIC and data[-8:] == MCAP_MAGIC
    out, pos = [], 8
    while pos < len(data) - 8:
        opcode = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        out.append((pos, opcode, 9 + length))
        pos += 9 + length
    assert pos == len(data) - 8, "record lengths add up to the file"
    return out


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_the_writer_produces_a_valid_indexed_mcap(tmp_path: Path, compression: str) -> None:
    path = tmp_path / episode_filename(0)
    w = EpisodeWriter(path, {"k": "v"}, chunk_size=4096, compression=compression)
    raws = [wrench_raw(s) for s in range(1, 301)] + sample_messages()[1:4]
    for raw in raws:
        w.write_raw(raw)
    w.write_metadata("extra", {"a": "b"})
    w.write(TOPIC_STEPS, m.StepRecord(step=0), log_time_ns=5)  # earliest log time, in the last chunk
    w.close()
    data = path.read_bytes()
    records = _top_level_records(data)
    at = {off: (op, n) for off, op, n in records}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        msgs = [
            (c.topic, x.sequence, x.log_time, x.publish_time, x.data) for _s, c, x in reader.iter_messages()
        ]
    assert len(msgs) == len(raws) + 1
    assert [x[2] for x in msgs] == sorted(x[2] for x in msgs), "log-time order through the index"
    with open(path, "rb") as f:
        streamed = list(StreamReader(f, validate_crcs=True).records)
    assert isinstance(streamed[-1], Footer)
    stats = summary.statistics
    assert (stats.message_count, stats.channel_count, stats.metadata_count) == (len(raws) + 1, 5, 3)
    assert stats.chunk_count == len(summary.chunk_indexes) > 3
    assert (stats.message_start_time, stats.message_end_time) == (5, max(r.recv_time_ns for r in raws))
    by_topic = {c.topic: c.id for c in summary.channels.values()}
    assert stats.channel_message_counts[by_topic["/ft/wrench"]] == 300
    for ci in summary.chunk_indexes:
        assert at[ci.chunk_start_offset] == (0x06, ci.chunk_length)
        chunk = Chunk.read(ReadDataStream(io.BytesIO(data[ci.chunk_start_offset + 9 :])))
        assert (chunk.message_start_time, chunk.message_end_time) == (
            ci.message_start_time,
            ci.message_end_time,
        )
        raw_records, _n = get_chunk_data_stream(chunk, validate_crc=True)
        body = raw_records.read(chunk.uncompressed_size)
        total = 0
        for cid, off in ci.message_index_offsets.items():
            op, n = at[off]
            assert op == 0x07
            total += n
            index = MessageIndex.read(ReadDataStream(io.BytesIO(data[off + 9 : off + n])))
            assert index.channel_id == cid
            for log_time, rel in index.records:
                assert body[rel] == 0x05
                msg = Message.read(
                    ReadDataStream(io.BytesIO(body[rel + 9 :])), struct.unpack_from("<Q", body, rel + 1)[0]
                )
                assert (msg.channel_id, msg.log_time) == (cid, log_time)
        assert total == ci.message_index_length
        assert ci.uncompressed_size == chunk.uncompressed_size and ci.compression == chunk.compression
    names = []
    for mi in summary.metadata_indexes:
        assert at[mi.offset] == (0x0C, mi.length)
        names.append(mi.name)
    assert names[0] == META_EPISODE and names[-1] == META_EPISODE_END and "extra" in names
    footer_off = next(off for off, op, _n in records if op == 0x02)
    (summary_start, summary_offset_start, crc) = struct.unpack_from("<QQI", data, footer_off + 9)
    assert at[summary_start][0] == 0x03, "the summary starts with the schemas"
    assert crc == zlib.crc32(data[summary_start : footer_off + 9 + 16])
    for off, op, n in records:
        if op == 0x0E:
            so = SummaryOffset.read(ReadDataStream(io.BytesIO(data[off + 9 : off + n])))
            group = [o for o, p, _ in records if so.group_start <= o < so.group_start + so.group_length]
            assert group and all(at[o][0] == so.group_opcode for o in group)
            assert sum(at[o][1] for o in group) == so.group_length
    assert summary_offset_start == min(o for o, p, _ in records if p == 0x0E)


def test_hot_records_match_the_mcap_serializers() -> None:
    from mcap.data_stream import RecordBuilder

    buf = io.BytesIO()
    w = McapChunkWriter(buf, compression="none", chunk_size=1 << 20)
    w.add_message(3, 1_000, b"payload", 2_000, 77)
    w.add_message(3, 900, b"xy", 2_100, 78)
    w._close_chunk()
    ours = buf.getvalue()
    msgs = [
        Message(channel_id=3, log_time=1_000, data=b"payload", publish_time=2_000, sequence=77),
        Message(channel_id=3, log_time=900, data=b"xy", publish_time=2_100, sequence=78),
    ]
    rb = RecordBuilder()
    for x in msgs:
        x.write(rb)
    body = rb.end()
    chunk = Chunk(
        compression="", data=body, message_start_time=900, message_end_time=1_000,
        uncompressed_crc=zlib.crc32(body), uncompressed_size=len(body),
    )  # fmt: skip
    chunk.write(rb)
    MessageIndex(channel_id=3, records=[(1_000, 0), (900, 9 + 22 + 7)]).write(rb)
    assert ours == rb.end()


def test_a_refused_derived_message_is_reported_not_lost_silently(peers, tmp_path: Path) -> None:
    device, tool, keys = peers
    with Recorder(tool, keys, tmp_path) as rec:
        ft = bus.StreamPublisher(device, keys.stream("ft", "wrench"), m.WrenchSample)
        wait_matched(ft)
        rec.start_episode(0)
        ft.publish(m.WrenchSample())
        assert rec.wait_seen({ft.key: 1}, 5.0)
        rec.add_message("/ft/wrench", m.StepRecord())  # clashes with the bus stream's channel
        stats = rec.end_episode({ft.key: 1})
    assert "rejected_messages" in stats.flags and "cannot also carry" in stats.problems[0]
    assert stats.streams["/ft/wrench"].written == 1


def test_a_message_with_a_bad_envelope_is_counted_not_printed(peers, tmp_path: Path, capfd) -> None:
    """The bus layer refuses an attachment that is not a rig envelope: the recorder counts it in the
    episode's statistics (and says why) instead of a traceback on stderr."""
    device, tool, keys = peers
    key = keys.stream("ft", "wrench")
    with Recorder(tool, keys, tmp_path) as rec:
        ft = bus.StreamPublisher(device, key, m.WrenchSample)
        wait_matched(ft)
        rec.start_episode(0)
        ft.publish(m.WrenchSample())
        device.put(key, encode(m.WrenchSample()), attachment=b"\x01\x02\x03")  # a foreign publisher
        device.put(key, encode(m.WrenchSample()), attachment=b"\x01" * 40)
        ft.publish(m.WrenchSample())
        assert rec.wait_seen({ft.key: 2}, 5.0)
        stats = rec.end_episode({ft.key: 2})
    assert stats.refused == {"/ft/wrench": 2} and "refused_messages" in stats.flags and not stats.ok
    assert any("attachment of 3 bytes is not a rig envelope" in p for p in stats.problems), stats.problems
    assert stats.streams["/ft/wrench"].written == 2
    end = read_episode(tmp_path / episode_filename(0)).meta(META_EPISODE_END)
    assert end is not None and json.loads(end["refused"]) == {"/ft/wrench": 2}
    assert "Traceback" not in capfd.readouterr().err


def test_flagged_steps_are_counted_in_the_episode(tmp_path: Path) -> None:
    path = tmp_path / episode_filename(0)
    w = EpisodeWriter(path, {})
    for i, flags in enumerate(
        ["", f"contact_lost,{m.STEP_FLAG_WRENCH_UNDERFILLED}", m.STEP_FLAG_WRENCH_UNDERFILLED]
    ):
        w.write(TOPIC_STEPS, m.StepRecord(step=i, flags=flags))
    stats = w.close()
    assert stats.step_flags == {"contact_lost": 1, "wrench_underfilled": 2}
    assert "wrench_underfilled" in stats.flags
    end = read_episode(path).meta(META_EPISODE_END)
    assert end is not None and json.loads(end["step_flags"]) == {"contact_lost": 1, "wrench_underfilled": 2}


def test_rig_info_shows_stamp_lag_and_clock_drift(tmp_path: Path) -> None:
    """Three seconds of 1 kHz samples whose stamps fall behind the recorder's clock at 300 ppm (a device
    clock mapping that does not track its device): rig info shows the stamp lag range and the drift; a
    second episode stamped 5 ms after arrival is named."""
    from rig.recording import format_info, info

    def episode(index: int, lag_ns) -> None:
        w = EpisodeWriter(tmp_path / episode_filename(index), {})
        for seq in range(1, 3001):
            raw = wrench_raw(seq)
            dev = 1_700_000_000_000_000_000 + seq * 1_000_000
            raw = dataclasses.replace(raw, device_time_ns=dev, recv_time_ns=dev + lag_ns(seq))
            w.write_raw(raw)
        w.close()

    episode(0, lambda seq: 100_000 + seq * 300)  # 0.3 us more lag per 1 ms sample: 300 ppm
    episode(1, lambda seq: -5_000_000)
    # the arm's states, stamped by its own clock mapped to the host's (issue 14), get the same report
    w = EpisodeWriter(tmp_path / episode_filename(2), {})
    for seq in range(1, 3001):
        dev = 1_700_000_000_000_000_000 + seq * 1_000_000
        w.write_raw(raw_of(m.ArmState(), "rig/t/arm/state", seq, dev, dev + 200_000 - seq * 100))
    w.close()
    for verify in (False, True):
        (arm,) = [c for c in info(tmp_path, verify=verify).episodes[2].channels if c.topic == "/arm/state"]
        assert arm.stamp_lag_ns == (-100_000, 199_900) and arm.clock_drift_ppm is not None
        assert abs(arm.clock_drift_ppm + 100) < 1
    rep = info(tmp_path)
    (drifting,) = [c for c in rep.episodes[0].channels if c.topic == "/ft/wrench"]
    assert drifting.stamp_lag_ns == (100_300, 1_000_000)
    assert drifting.clock_drift_ppm is not None and abs(drifting.clock_drift_ppm - 300) < 1
    text = format_info(rep)
    assert "stamp lag 0.10-1.00 ms, clock drift +300 ppm" in text, text
    assert "stamp lag -0.10-0.20 ms, clock drift -100 ppm" in text, text  # the arm states
    assert "stamped more than 2 ms after they reached the recorder" in text and episode_filename(1) in text
    assert "stamp lag 0.10-1.00 ms, clock drift +300 ppm" in format_info(info(tmp_path, verify=True))
