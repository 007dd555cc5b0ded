"""Reading recorded episodes: complete and unfinished files, steps, info reports, recovery, schema checks."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer

from rig import messages as m
from rig.cdr import encode, schema_of
from rig.errors import RecordingError, SchemaVersionError
from rig.recorder import (
    META_EPISODE_END,
    TOPIC_STEPS,
    EpisodeWriter,
    episode_filename,
    write_session_yaml,
)
from rig.recording import (
    ABORTED,
    CLOSED,
    COMPLETE,
    RECOVERED,
    UNFINISHED,
    UNREADABLE,
    episode_info,
    episode_state,
    format_info,
    info,
    iter_steps,
    read_episode,
    recover,
)
from tests.test_recorder import wrench_raw


def step(i: int) -> m.StepRecord:
    cloud = m.PointCloud2.from_arrays(
        m.Header(m.Time(10 + i, 0), "wrist"), np.full((30, 3), 0.01 * i, dtype=np.float32)
    )
    return m.StepRecord(
        m.Header(m.Time(10 + i, 0), "base"),
        "spatula_1",
        episode=0,
        step=i,
        action_commanded=np.array([0.01, 0, 0, 0, 0, 0.02 * i]),
        action_executed=np.array([0.009, 0, 0, 0, 0, 0.02 * i]),
        wrench=m.Wrench.from_array([0, 0, -5.0 - i, 0, 0, 0]),
        wrench_samples=350,
        cloud=cloud,
        norm_scale=4.0,
        norm_offset=np.array([0.0, 0.0, 0.1]),
        in_contact=True,
    )


def write_episode(path: Path, n_wrench: int = 700, steps: int = 3, *, status: str = "complete") -> None:
    w = EpisodeWriter(path, {"object": "spatula_1"})
    for seq in range(1, n_wrench + 1):
        w.write_raw(wrench_raw(seq))
        if seq % (n_wrench // steps) == 0 and seq // (n_wrench // steps) <= steps:
            i = seq // (n_wrench // steps) - 1
            w.write(TOPIC_STEPS, step(i), log_time_ns=wrench_raw(seq).recv_time_ns)
    w.close(status, "force limit: 35 N > 30 N" if status == "aborted" else "")


def flushed_in_parts(path: Path, parts: list[int]) -> list[int]:
    """Write wrench samples in ``parts`` flushed chunks and leave the file unfinished; returns the file
    size after each flush."""
    w = EpisodeWriter(path, {"object": "spatula_1"})
    sizes, seq = [], 0
    for n in parts:
        for _ in range(n):
            seq += 1
            w.write_raw(wrench_raw(seq))
        w.flush()
        sizes.append(path.stat().st_size)
    w._file.close()  # no footer: what a SIGKILL leaves
    return sizes


def test_read_a_complete_episode(tmp_path: Path) -> None:
    path = tmp_path / episode_filename(0)
    write_episode(path)
    ep = read_episode(path)
    assert ep.complete and not ep.recovered
    assert set(ep.channels) == {"/ft/wrench", TOPIC_STEPS}
    assert ep.channels["/ft/wrench"].schema_label == "rig_msgs/msg/WrenchSample@1"
    assert ep.message_counts == {"/ft/wrench": 700, TOPIC_STEPS: 3}
    seqs = [msg.sequence for msg in ep.messages(["/ft/wrench"])]
    assert seqs == list(range(1, 701))
    first = next(obj for _msg, obj in ep.decoded(["/ft/wrench"]))
    assert isinstance(first, m.WrenchSample) and first.rdt_sequence == 1


def test_iter_steps_returns_the_records_written(tmp_path: Path) -> None:
    path = tmp_path / episode_filename(0)
    write_episode(path, steps=3)
    got = list(iter_steps(path))
    assert [s.step for s in got] == [0, 1, 2]
    for i, s in enumerate(got):
        want = step(i)
        assert encode(s) == encode(want), "decoded records re-encode to the same bytes"
        assert np.allclose(s.cloud.xyz(), want.cloud.xyz())
        assert s.norm_scale == 4.0 and s.in_contact


def test_an_unfinished_file_is_read_up_to_its_last_flushed_chunk(tmp_path: Path) -> None:
    path = tmp_path / episode_filename(0)
    sizes = flushed_in_parts(path, [100, 200, 300])
    ep = read_episode(path)
    assert not ep.complete and ep.recovered
    assert ep.message_counts == {"/ft/wrench": 600}
    assert ep.scan is not None and ep.scan.bytes_ok == sizes[-1] and ep.scan.chunks_lost_bytes == 0
    assert "without a footer" in ep.scan.stop_reason
    # torn in the middle of the third chunk: the first two chunks come back
    torn = tmp_path / "torn.mcap"
    shutil.copy(path, torn)
    with open(torn, "r+b") as f:
        f.truncate((sizes[1] + sizes[2]) // 2)
    ep = read_episode(torn)
    seqs = [msg.sequence for msg in ep.messages()]
    assert seqs == list(range(1, 301))
    assert ep.scan is not None and ep.scan.bytes_ok == sizes[1] and "truncated" in ep.scan.stop_reason
    # a corrupt tail (bytes overwritten in the last chunk) is caught by the chunk CRC
    bad = tmp_path / "bad.mcap"
    data = bytearray(path.read_bytes())
    mid = (sizes[1] + sizes[2]) // 2
    data[mid : mid + 20] = bytes(255 - b for b in data[mid : mid + 20])
    bad.write_bytes(bytes(data))
    ep = read_episode(bad)
    assert sum(1 for _ in ep.messages()) == 300
    assert ep.scan is not None and ep.scan.bytes_ok == sizes[1] and ep.scan.stop_reason
    assert episode_state(path) == UNFINISHED


def test_unfinished_metadata_is_read_too(tmp_path: Path) -> None:
    path = tmp_path / episode_filename(0)
    flushed_in_parts(path, [10])
    head = read_episode(path).meta("episode")
    assert head is not None and head["object"] == "spatula_1"


def test_recover_writes_a_complete_copy_and_never_touches_the_original(tmp_path: Path) -> None:
    path = tmp_path / episode_filename(0)
    flushed_in_parts(path, [100, 250])
    with open(path, "ab") as f:
        f.write(b"\x05" + (1000).to_bytes(8, "little") + b"torn")  # a half-written record at the tail
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    result = recover(path)
    assert result.output == tmp_path / "episode_0000.recovered.mcap"
    assert result.messages == 350 and result.channels == 1 and result.metadata_records == 1
    assert hashlib.sha256(path.read_bytes()).hexdigest() == digest
    out = read_episode(result.output)
    assert out.complete and episode_state(result.output) == RECOVERED
    assert [x.data for x in out.messages()] == [x.data for x in read_episode(path).messages()]
    rec = out.meta("recovery")
    assert rec is not None and rec["source"] == path.name and rec["messages"] == "350"
    assert out.meta("episode") is not None
    with pytest.raises(RecordingError, match="already exists"):
        recover(path)
    with pytest.raises(RecordingError, match="nothing to recover"):
        recover(result.output)


def test_info_on_a_session_folder(rig_config, tmp_path: Path) -> None:
    d = tmp_path / "20250101-120000_spatula_table_spatula_1"
    d.mkdir()
    write_session_yaml(
        d, rig_config=rig_config, protocol="spatula_table", parameters={"k": 3}, seed=4, object_id="spatula_1"
    )
    write_episode(d / episode_filename(0))
    write_episode(d / episode_filename(1), status="aborted")
    w = EpisodeWriter(d / episode_filename(2), {})
    for seq in [1, 2, 5, 6]:
        w.write_raw(wrench_raw(seq))
    w.close()
    flushed_in_parts(d / episode_filename(3), [70, 70])
    (d / "notes.txt").write_text("not a recording")
    report = info(d)
    assert len(report.sessions) == 1 and report.sessions[0].session is not None
    eps = {e.path.name: e for e in report.episodes}
    assert [eps[f"episode_000{i}.mcap"].state for i in range(4)] == [COMPLETE, ABORTED, COMPLETE, UNFINISHED]
    e0 = eps["episode_0000.mcap"]
    assert e0.steps == 3 and e0.messages == 703 and not e0.recovered and e0.index == 0
    wrench = next(c for c in e0.channels if c.topic == "/ft/wrench")
    assert wrench.count == 700 and wrench.missing == 0
    assert wrench.rate_hz == pytest.approx(1e9 / 142_857, rel=1e-3)
    assert e0.duration_s == pytest.approx(699 * 142_857 / 1e9, rel=1e-3)
    assert eps["episode_0001.mcap"].reason.startswith("force limit")
    assert (
        eps["episode_0002.mcap"].gaps == {"/ft/wrench": 2} and "wrench_gaps" in eps["episode_0002.mcap"].flags
    )
    e3 = eps["episode_0003.mcap"]
    assert e3.recovered and e3.messages == 140 and e3.scan is not None and e3.scan.messages == 140
    text = format_info(report)
    for needle in (
        "protocol spatula_table, object spatula_1, seed 4",
        "episode_0001.mcap: ABORTED",
        "reason: force limit",
        "episode_0003.mcap: UNFINISHED",
        "recovered 140 messages",
        "gaps 2",
        "wrench gaps in: episode_0002.mcap",
        "4 file(s): 1 aborted, 2 complete, 1 unfinished; 6 steps in closed episodes",
    ):
        assert needle in text, f"{needle!r} not in:\n{text}"
    # a folder of sessions, and one file
    assert [s.path for s in info(tmp_path).sessions] == [d]
    one = info(d / episode_filename(0))
    assert [e.path.name for e in one.episodes] == ["episode_0000.mcap"]


def test_info_counts_underfilled_windows_tail_losses_and_refused_messages(tmp_path: Path) -> None:
    """What the recorder counted at the end of an episode is in `rig info`: steps with an under-filled
    wrench window, messages the stop handshake never saw, messages with a bad envelope; the under-filled
    steps are counted in unfinished files too (read from /steps)."""
    path = tmp_path / episode_filename(0)
    w = EpisodeWriter(path, {})
    for seq in range(1, 11):
        w.write_raw(wrench_raw(seq))
    for i in range(3):
        rec = step(i)
        rec.flags = m.STEP_FLAG_WRENCH_UNDERFILLED if i else ""
        w.write(TOPIC_STEPS, rec)
    w.note_refused("rig/test/ft/wrench", "attachment of 3 bytes is not a rig envelope")
    w.stats.tail_missing["/ft/wrench"] = 4  # what Recorder.end_episode records when the tail never came
    w.close()
    e = episode_info(path)
    assert e.underfilled_steps == 2 and e.step_flags == {"wrench_underfilled": 2}
    assert e.tail_missing == {"/ft/wrench": 4} and e.refused == {"/ft/wrench": 1}
    assert {"wrench_underfilled", "tail_lost", "refused_messages"} <= set(e.flags)
    text = format_info(info(path))
    for needle in (
        "2 step(s) with an under-filled wrench window",
        "lost at the stop (never arrived): /ft/wrench 4",
        "refused (bad envelope): /ft/wrench 1",
        "under-filled wrench windows: 2 step(s) in episode_0000.mcap (training leaves them out)",
        "lost at the stop: 4 message(s) in episode_0000.mcap",
        "refused bus messages: 1 in episode_0000.mcap",
    ):
        assert needle in text, f"{needle!r} not in:\n{text}"
    unfinished = tmp_path / episode_filename(1)
    w = EpisodeWriter(unfinished, {})
    rec = step(0)
    rec.flags = f"contact_lost,{m.STEP_FLAG_WRENCH_UNDERFILLED}"
    w.write(TOPIC_STEPS, rec)
    w.flush()
    w._file.close()  # no footer: what a SIGKILL leaves
    e = episode_info(unfinished)
    assert e.state == UNFINISHED and e.underfilled_steps == 1


def test_info_verify_recounts_from_the_messages(tmp_path: Path) -> None:
    path = tmp_path / episode_filename(0)
    w = EpisodeWriter(path, {})
    for seq in [1, 2, 3, 7, 8, 9, 10]:
        w.write_raw(wrench_raw(seq, lost=1 if seq == 8 else 0))
    w.close()
    fast, slow = episode_info(path), episode_info(path, verify=True)
    for e in (fast, slow):
        c = next(c for c in e.channels if c.topic == "/ft/wrench")
        assert (c.count, c.missing, c.lost_before_samples) == (7, 3, 1)
    assert {"wrench_gaps", "wrench_sensor_gaps"} <= set(slow.flags)


def test_bad_files_and_folders(tmp_path: Path) -> None:
    junk = tmp_path / "episode_0000.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        read_episode(junk)
    assert episode_state(junk) == UNREADABLE
    e = episode_info(junk)
    assert e.state == UNREADABLE and "not an MCAP file" in e.error
    assert "episode_0000.mcap: UNREADABLE" in format_info(info(tmp_path))
    with pytest.raises(RecordingError, match="no such file"):
        info(tmp_path / "missing")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(RecordingError, match="no recordings here"):
        info(empty)


def _foreign_file(path: Path, schema_name: str, schema_text: str, topic: str = TOPIC_STEPS) -> None:
    """A complete MCAP written by something else (no episode_end), one message on ``topic``."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        sid = w.register_schema(schema_name, "ros2msg", schema_text.encode())
        cid = w.register_channel(topic, "cdr", sid)
        w.add_message(cid, 1, encode(step(0)), 1, 1)
        w.finish()


def test_an_unknown_schema_version_names_the_file_and_the_channel(tmp_path: Path) -> None:
    ours = schema_of(m.StepRecord).text
    newer = tmp_path / "newer.mcap"
    _foreign_file(newer, "rig_msgs/msg/StepRecord", ours.replace("SCHEMA_VERSION=1", "SCHEMA_VERSION=99", 1))
    assert episode_state(newer) == CLOSED
    with pytest.raises(SchemaVersionError, match=r"newer\.mcap: channel /steps: .*schema version 99"):
        list(iter_steps(newer))
    unknown = tmp_path / "unknown.mcap"
    _foreign_file(unknown, "other_msgs/msg/Step", ours)
    with pytest.raises(SchemaVersionError, match=r"unknown\.mcap: channel /steps: unknown message schema"):
        list(iter_steps(unknown))
    same = tmp_path / "same.mcap"
    _foreign_file(same, "rig_msgs/msg/StepRecord", ours)
    assert [s.step for s in iter_steps(same)] == [0]


def test_a_channel_recorded_without_schema_cannot_be_decoded(tmp_path: Path) -> None:
    from rig.bus import RawMessage

    path = tmp_path / episode_filename(0)
    w = EpisodeWriter(path, {})
    w.write_raw(RawMessage("rig/t/x/future", b"\x00\x01\x00\x00abc", "rig_msgs/msg/Future@1", 1, 1, 2))
    w.close()
    ep = read_episode(path)
    with pytest.raises(SchemaVersionError, match=r"channel /x/future was recorded without a schema"):
        list(ep.decoded())
    assert "unknown_schema" in json.dumps(ep.meta(META_EPISODE_END))
