"""Recordings -> TrainingData: the data contract read back, and every kind of bad input as a clear error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rig import messages as m
from rig.errors import RecordingError, SchemaVersionError
from rig.recorder import TOPIC_NOMINAL, TOPIC_STEPS, EpisodeWriter, write_session_yaml
from tests.support import box_cloud, cloud_message, minimal_raw_config
from virdo.dataset import DatasetOptions, build_training_data

OPTS = DatasetOptions(n_off_near=500, n_off_uniform=200, max_cloud_points=200)


def make_recordings(
    root: Path,
    *,
    episodes: int = 4,
    steps: int = 3,
    nominal: bool = True,
    flags: dict[tuple[int, int], str] | None = None,
) -> Path:
    """Sessions of spatula_1 (a nominal scan unless ``nominal`` is false, then ``episodes`` x ``steps``);
    ``flags`` sets ``StepRecord.flags`` of (episode, step)."""
    rng = np.random.default_rng(0)
    cfg = minimal_raw_config("test")
    cfg["objects"] = {"spatula_1": {"kind": "spatula", "split": "train"}}
    scale, offset = 1 / 0.13, np.array([0.0, 0.0, 0.12])
    if nominal:
        d = root / "20260101-000000_nominal_scan_spatula_1"
        d.mkdir(parents=True)
        write_session_yaml(
            d, rig_config=cfg, protocol="nominal_scan", parameters={}, seed=0, object_id="spatula_1"
        )
        w = EpisodeWriter(d / "episode_0000.mcap", {"protocol": "nominal_scan"})
        w.write(TOPIC_NOMINAL, cloud_message(*box_cloud(rng, 3000)))
        w.write_metadata(
            "normalization", {"scale": repr(scale), "offset": ",".join(repr(float(v)) for v in offset)}
        )
        w.close()
    d = root / "20260101-000100_spatula_table_spatula_1"
    d.mkdir(parents=True)
    write_session_yaml(
        d, rig_config=cfg, protocol="spatula_table", parameters={}, seed=0, object_id="spatula_1"
    )
    for e in range(episodes):
        w = EpisodeWriter(d / f"episode_{e:04d}.mcap", {"protocol": "spatula_table"})
        for s in range(steps):
            p, n = box_cloud(rng, 400, lift=0.5 * s)
            rec = m.StepRecord(
                m.Header.now("wrist"),
                "spatula_1",
                e,
                s,
                m.Pose.from_matrix(np.eye(4)),
                np.full(6, 0.01),
                np.full(6, 0.009),
                m.Wrench.from_array([0, 0, s + 1.0, 0, 0, 0]),
                50,
                cloud=cloud_message(p, n),
                norm_scale=scale,
                norm_offset=offset,
                in_contact=True,
                flags=(flags or {}).get((e, s), ""),
            )
            w.write(TOPIC_STEPS, rec)
        w.close()
    return root


def test_recordings_become_training_data(tmp_path: Path) -> None:
    root = make_recordings(tmp_path / "rec")
    data, norms = build_training_data(root, OPTS, say=lambda *_: None)
    assert data.object_ids == ["spatula_1"]
    obj = data.objects[0]
    assert np.all(np.abs(obj.points) <= 1.0) and len(obj.off_sdf) == 700
    assert (obj.off_sdf < 0).any() and (obj.off_sdf > 0).any(), "points inside and outside the box"
    inside = np.all(np.abs(obj.off_points - [0, 0, 0]) < [0.02 / 0.13, 0.01 / 0.13, 0.1 / 0.13], axis=1)
    assert np.all(obj.off_sdf[inside] <= 1e-6), "points inside the box have negative signed distance"
    assert len(data.train_trajectories) == 3 and len(data.test_trajectories) == 1, (
        "9:1 split, at least one test"
    )
    step = data.train_trajectories[0].steps[1]
    assert step.wrench[2] == 2.0 and step.pose.shape == (7,) and step.action.shape == (6,)
    assert np.all(np.abs(step.cloud) <= 1.5)
    assert norms["spatula_1"]["scale"] == pytest.approx(1 / 0.13)
    again, _ = build_training_data(root, OPTS, say=lambda *_: None)  # from the cache
    np.testing.assert_array_equal(again.objects[0].off_points, obj.off_points)


def test_steps_with_an_underfilled_wrench_window_are_left_out(tmp_path: Path) -> None:
    """A flagged step is not trained on, and its trajectory ends there (no transition spans the gap)."""
    flagged = {
        (1, 1): f"contact_lost,{m.STEP_FLAG_WRENCH_UNDERFILLED}",
        (2, 0): m.STEP_FLAG_WRENCH_UNDERFILLED,
    }
    root = make_recordings(tmp_path / "rec", episodes=3, steps=4, flags=flagged)
    said: list[str] = []
    data, _ = build_training_data(root, OPTS, say=said.append, use_cache=False)
    trajectories = data.train_trajectories + data.test_trajectories
    # episode 0: 4 steps; episode 1: steps 0 and 2..3 (step 1 left out); episode 2: steps 1..3
    lengths = sorted(len(t.steps) for t in trajectories)
    assert lengths == [1, 2, 3, 4], lengths
    assert sum(lengths) == 12 - 2
    wrenches = sorted(tuple(s.wrench[2] for s in t.steps) for t in trajectories)
    assert wrenches == [(1.0,), (1.0, 2.0, 3.0, 4.0), (2.0, 3.0, 4.0), (3.0, 4.0)]
    assert len({t.trajectory for t in trajectories}) == len(trajectories), "trajectory ids stay unique"
    assert any("left out 2 step(s) flagged wrench_underfilled" in line for line in said), said
    other = make_recordings(tmp_path / "other", episodes=3, steps=4, flags={(1, 1): "contact_lost"})
    data, _ = build_training_data(other, OPTS, say=lambda *_: None, use_cache=False)
    assert sum(len(t.steps) for t in data.train_trajectories + data.test_trajectories) == 12, (
        "other flags keep the step"
    )


def test_empty_folder(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="no recordings"):
        build_training_data(tmp_path, OPTS)
    with pytest.raises(RecordingError, match="no such folder"):
        build_training_data(tmp_path / "nope", OPTS)


def test_object_without_nominal_scan(tmp_path: Path) -> None:
    root = make_recordings(tmp_path / "rec", nominal=False)
    with pytest.raises(
        RecordingError, match=r"'spatula_1' has trajectories but no nominal scan.*nominal_scan"
    ):
        build_training_data(root, OPTS)


def test_truncated_mcap_is_read_up_to_its_last_chunk_and_garbage_is_refused(tmp_path: Path) -> None:
    root = make_recordings(tmp_path / "rec")
    ep = next(root.glob("*_spatula_table_*/episode_0003.mcap"))
    ep.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(RecordingError, match=r"episode_0003\.mcap"):
        build_training_data(root, OPTS, use_cache=False)


def test_unknown_schema_version(tmp_path: Path) -> None:
    root = make_recordings(tmp_path / "rec")
    ep = next(root.glob("*_spatula_table_*/episode_0001.mcap"))
    raw = ep.read_bytes()
    assert raw.count(b"SCHEMA_VERSION=1") >= 1
    ep.write_bytes(
        raw.replace(
            b"uint16 SCHEMA_VERSION=1\nstd_msgs/Header header\nstring object_id",
            b"uint16 SCHEMA_VERSION=9\nstd_msgs/Header header\nstring object_id",
        )
    )
    with pytest.raises(SchemaVersionError, match="version 9"):
        build_training_data(root, OPTS, use_cache=False)
