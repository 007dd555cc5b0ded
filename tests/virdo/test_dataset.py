"""Recordings -> TrainingData: the data contract read back, and every kind of bad input as a clear error."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from rig import messages as m
from rig.errors import RecordingError, SchemaVersionError
from rig.recorder import TOPIC_NOMINAL, TOPIC_STEPS, EpisodeWriter, write_session_yaml
from rig.recording import episode_state, iter_steps
from tests.support import box_cloud, cloud_message, minimal_raw_config
from virdo.dataset import DatasetOptions, build_training_data, find_sessions, sort_sessions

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
    cfg["frames"] = {"camera_to_base": {"translation": [1.0, 0.5, 0.7], "rpy": [0.0, 0.0, 0.0]}}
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


def _trajectories(data):
    """Every trajectory of a dataset, whatever its split."""
    return data.train_trajectories + data.validation_trajectories + data.test_trajectories


def test_recordings_become_training_data(tmp_path: Path) -> None:
    root = make_recordings(tmp_path / "rec")
    data, norms = build_training_data(root, OPTS, say=lambda *_: None)
    assert data.object_ids == ["spatula_1"]
    obj = data.objects[0]
    assert np.all(np.abs(obj.points) <= 1.0) and len(obj.off_sdf) == 700
    assert (obj.off_sdf < 0).any() and (obj.off_sdf > 0).any(), "points inside and outside the box"
    inside = np.all(np.abs(obj.off_points - [0, 0, 0]) < [0.02 / 0.13, 0.01 / 0.13, 0.1 / 0.13], axis=1)
    assert np.all(obj.off_sdf[inside] <= 1e-6), "points inside the box have negative signed distance"
    # 9:1 split with at least one test trajectory; one of the three training ones held out for validation
    assert len(data.test_trajectories) == 1
    assert len(data.train_trajectories) == 2 and len(data.validation_trajectories) == 1
    step = data.train_trajectories[0].steps[1]
    # the scanner's viewpoint in the step's normalized wrist frame (wrist pose = identity here)
    np.testing.assert_allclose(
        step.viewpoint, (np.array([1.0, 0.5, 0.7]) - [0.0, 0.0, 0.12]) / 0.13, rtol=1e-6
    )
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
    trajectories = data.train_trajectories + data.validation_trajectories + data.test_trajectories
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
    assert (
        sum(
            len(t.steps)
            for t in data.train_trajectories + data.validation_trajectories + data.test_trajectories
        )
        == 12
    ), "other flags keep the step"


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


def _odd_episode(
    session: Path, index: int, steps: int = 2, *, fz: float = 7.0, status: str = "aborted"
) -> Path:
    """An episode with ``steps`` steps of force ``fz``, closed as ``status``, one chunk per step."""
    rng = np.random.default_rng(index)
    path = session / f"episode_{index:04d}.mcap"
    w = EpisodeWriter(path, {"protocol": "spatula_table"}, chunk_size=1024)
    for s in range(steps):
        p, n = box_cloud(rng, 400)
        rec = m.StepRecord(
            m.Header.now("wrist"),
            "spatula_1",
            index,
            s,
            m.Pose.from_matrix(np.eye(4)),
            np.full(6, 0.01),
            np.full(6, 0.009),
            m.Wrench.from_array([0, 0, fz, 0, 0, 0]),
            50,
            cloud=cloud_message(p, n),
            norm_scale=1 / 0.13,
            norm_offset=np.array([0.0, 0.0, 0.12]),
        )
        w.write(TOPIC_STEPS, rec)
    w.close(status=status, reason="safety: force 31 N over safety.max_force_n" if status == "aborted" else "")
    return path


def test_only_complete_episodes_are_read_and_the_rest_is_counted(tmp_path: Path) -> None:
    root = make_recordings(tmp_path / "rec", episodes=4)
    session = next(root.glob("*_spatula_table_*"))
    _odd_episode(session, 4)
    unfinished = _odd_episode(session, 5, steps=4, fz=9.0, status="complete")
    whole = unfinished.read_bytes()
    unfinished.write_bytes(whole[: len(whole) * 2 // 3])  # a crash mid-episode: the head of a file, no footer
    (session / "episode_0006.mcap").write_bytes(b"this is not an mcap file at all")
    assert episode_state(unfinished) == "unfinished" and len(list(iter_steps(unfinished))) >= 1
    said: list[str] = []
    data, _ = build_training_data(root, OPTS, say=said.append)
    assert len(_trajectories(data)) == 4, "the four complete episodes only"
    line = next(x for x in said if "skipped" in x)
    assert "skipped 3 of 8 episode file(s)" in line, line
    assert "1 aborted" in line and "--include-aborted" in line, line
    assert "1 unfinished" in line and "1 unreadable" in line, line
    wrenches = {float(st.wrench[2]) for t in _trajectories(data) for st in t.steps}
    assert 7.0 not in wrenches and 9.0 not in wrenches, "no step of the aborted or the unfinished episode"
    said.clear()
    data, _ = build_training_data(root, replace(OPTS, include_aborted=True), say=said.append)
    trajs = _trajectories(data)
    assert len(trajs) == 5 and any(st.wrench[2] == 7.0 for t in trajs for st in t.steps)
    assert not any(st.wrench[2] == 9.0 for t in trajs for st in t.steps)
    assert "skipped 2 of 8" in next(x for x in said if "skipped" in x), "unfinished and unreadable stay out"
    assert unfinished.read_bytes() == whole[: len(whole) * 2 // 3], "nothing is changed on disk"


def test_an_object_with_only_aborted_episodes_says_so(tmp_path: Path) -> None:
    root = make_recordings(tmp_path / "rec", episodes=0)
    _odd_episode(next(root.glob("*_spatula_table_*")), 0)
    said: list[str] = []
    with pytest.raises(
        RecordingError, match=r"no complete episode .*spatula_1: 1 skipped: aborted.*--include-aborted"
    ):
        build_training_data(root, OPTS, say=said.append)
    assert "dataset: spatula_1: no complete episode (1 skipped: aborted); left out" in said
    data, _ = build_training_data(root, replace(OPTS, include_aborted=True), say=lambda *_: None)
    assert len(data.train_trajectories) == 1
    # with another object that has complete episodes, this one is left out (and said so), not fatal
    _chain_session(root, "20260101-000900_bike_chain_bike_chain", None, 2)
    said.clear()
    data, _ = build_training_data(root, OPTS, say=said.append)
    assert data.object_ids == ["bike_chain"]
    assert "dataset: spatula_1: no complete episode (1 skipped: aborted); left out" in said


def test_an_aborted_nominal_scan_is_never_the_nominal_shape(tmp_path: Path) -> None:
    root = make_recordings(tmp_path / "rec")
    newer = root / "20260101-000050_nominal_scan_spatula_1"
    newer.mkdir()
    write_session_yaml(
        newer,
        rig_config=minimal_raw_config("test"),
        protocol="nominal_scan",
        parameters={},
        seed=0,
        object_id="spatula_1",
    )
    w = EpisodeWriter(newer / "episode_0000.mcap", {"protocol": "nominal_scan"})
    w.close(status="aborted", reason="safety: stopped")
    for include in (False, True):
        sessions = find_sessions(root, include_aborted=include)
        nominal, _, _ = sort_sessions(sessions)
        assert [p.parent.name for p in nominal["spatula_1"]] == ["20260101-000000_nominal_scan_spatula_1"]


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


def test_rig_train_says_what_it_skipped_and_include_aborted_reaches_the_dataset(
    tmp_path: Path, monkeypatch
) -> None:
    from typer.testing import CliRunner

    from rig.cli import app

    root = make_recordings(tmp_path / "rec", episodes=0)
    _odd_episode(next(root.glob("*_spatula_table_*")), 0)
    res = CliRunner().invoke(app, ["train", str(root), "--preset", "tiny", "--out", str(tmp_path / "run")])
    assert res.exit_code != 0 and isinstance(res.exception, RecordingError)
    assert "dataset: skipped 1 of 2 episode file(s): 1 aborted" in res.output, res.output
    assert "--include-aborted" in str(res.exception)
    assert not (tmp_path / "run").exists(), "nothing is written before the dataset is there"
    # --include-aborted reaches the dataset and the run's dataset.json (training itself stubbed out here)
    import json
    from types import SimpleNamespace

    import virdo.train

    seen = []

    def fake_train(data, cfg, run_dir, device, resume=False, normalization=None):
        seen.append(data)
        return SimpleNamespace(global_step=0, run_dir=run_dir, stages={})

    monkeypatch.setattr(virdo.train, "train", fake_train)
    run = tmp_path / "run"
    res = CliRunner().invoke(
        app, ["train", str(root), "--preset", "tiny", "--out", str(run), "--include-aborted"]
    )
    assert res.exit_code == 0, res.output
    assert len(seen[0].train_trajectories) == 1
    assert json.loads((run / "dataset.json").read_text())["include_aborted"] is True
    res = CliRunner().invoke(app, ["train", str(root), "--preset", "tiny", "--resume", str(run)])
    assert res.exit_code == 0 and len(seen[1].train_trajectories) == 1, (
        "a resumed run reads what it began with"
    )


# --- one nominal shape per object -----------------------------------------------------------------------
def _scan(root: Path, name: str, scale: float, n: int = 3000) -> Path:
    """A complete nominal_scan session ``name`` of spatula_1 with ``n`` points and normalization ``scale``."""
    d = root / name
    d.mkdir(parents=True)
    write_session_yaml(
        d,
        rig_config=minimal_raw_config("test"),
        protocol="nominal_scan",
        parameters={},
        seed=0,
        object_id="spatula_1",
    )
    w = EpisodeWriter(d / "episode_0000.mcap", {"protocol": "nominal_scan"})
    w.write(TOPIC_NOMINAL, cloud_message(*box_cloud(np.random.default_rng(n), n)))
    w.write_metadata("normalization", {"scale": repr(scale), "offset": "0.0,0.0,0.12"})
    w.close()
    return d / "episode_0000.mcap"


def _contact(root: Path, name: str, scale: float, nominal: Path | None, episodes: int = 2) -> Path:
    """A spatula_table session ``name`` whose steps carry normalization ``scale`` and which records
    ``nominal`` as its nominal scan (None: recorded before rig recorded one)."""
    from rig.recording import nominal_sha256

    d = root / name
    d.mkdir(parents=True)
    ref = {"sha256": nominal_sha256(nominal), "episode": str(nominal.relative_to(root))} if nominal else None
    cfg = minimal_raw_config("test")
    cfg["objects"] = {"spatula_1": {"kind": "spatula", "split": "train"}}
    write_session_yaml(
        d,
        rig_config=cfg,
        protocol="spatula_table",
        parameters={},
        seed=0,
        object_id="spatula_1",
        extra={"nominal": ref} if ref else None,
    )
    rng = np.random.default_rng(1)
    for e in range(episodes):
        meta = {"protocol": "spatula_table"}
        if ref:
            meta |= {"nominal_sha256": ref["sha256"], "nominal_episode": ref["episode"]}
        w = EpisodeWriter(d / f"episode_{e:04d}.mcap", meta)
        for s in range(2):
            p, nrm = box_cloud(rng, 300)
            rec = m.StepRecord(
                m.Header.now("wrist"),
                "spatula_1",
                e,
                s,
                m.Pose.from_matrix(np.eye(4)),
                np.full(6, 0.01),
                np.full(6, 0.01),
                m.Wrench.from_array([0, 0, 1.0, 0, 0, 0]),
                50,
                cloud=cloud_message(p, nrm),
                norm_scale=scale,
                norm_offset=np.array([0.0, 0.0, 0.12]),
                in_contact=True,
            )
            w.write(TOPIC_STEPS, rec)
        w.close()
    return d


def test_training_uses_exactly_the_nominal_scan_the_sessions_name(tmp_path: Path) -> None:
    root = tmp_path / "rec"
    first = _scan(root, "20260101-000000_nominal_scan_spatula_1", 7.0, n=3000)
    _scan(root, "20260101-000500_nominal_scan_spatula_1", 8.0, n=2000)  # newer, sorts last: the old pick
    _contact(root, "20260101-000100_spatula_table_spatula_1", 7.0, first)
    data, norms = build_training_data(root, OPTS, say=lambda *_: None)
    assert norms["spatula_1"]["scale"] == 7.0 and len(data.objects[0].points) == 3000


def test_sessions_normalized_by_different_scans_are_a_clear_error(tmp_path: Path) -> None:
    root = tmp_path / "rec"
    a = _scan(root, "20260101-000000_nominal_scan_spatula_1", 7.0)
    b = _scan(root, "20260101-000500_nominal_scan_spatula_1", 8.0, n=2000)
    _contact(root, "20260101-000100_spatula_table_spatula_1", 7.0, a)
    _contact(root, "20260101-000600_spatula_table_spatula_1", 8.0, b)
    with pytest.raises(
        RecordingError, match=r"'spatula_1' was normalized by 2 different nominal scans.*000600"
    ):
        build_training_data(root, OPTS, say=lambda *_: None)


def test_a_named_scan_that_is_not_there_is_a_clear_error(tmp_path: Path) -> None:
    root = tmp_path / "rec"
    a = _scan(root, "20260101-000000_nominal_scan_spatula_1", 7.0)
    _contact(root, "20260101-000100_spatula_table_spatula_1", 7.0, a)
    other = tmp_path / "elsewhere"
    (root / "20260101-000000_nominal_scan_spatula_1").rename(other)
    _scan(root, "20260101-000500_nominal_scan_spatula_1", 7.0, n=2000)  # same normalization, another scan
    with pytest.raises(
        RecordingError, match=r"20260101-000000_nominal_scan_spatula_1/episode_0000\.mcap.*not a"
    ):
        build_training_data(root, OPTS, say=lambda *_: None)


def test_older_sessions_are_matched_by_their_normalization(tmp_path: Path) -> None:
    root = tmp_path / "rec"
    _scan(root, "20260101-000000_nominal_scan_spatula_1", 7.0, n=3000)
    _scan(root, "20260101-000500_nominal_scan_spatula_1", 8.0, n=2000)
    _contact(root, "20260101-000100_spatula_table_spatula_1", 7.0, None)
    data, norms = build_training_data(root, OPTS, say=lambda *_: None)
    assert norms["spatula_1"]["scale"] == 7.0 and len(data.objects[0].points) == 3000
    _contact(root, "20260101-000200_spatula_table_spatula_1", 9.0, None)
    with pytest.raises(RecordingError, match=r"000200.*no complete nominal scan .* has the normalization"):
        build_training_data(root, OPTS, say=lambda *_: None)


def test_steps_that_disagree_with_their_named_scan_are_a_clear_error(tmp_path: Path) -> None:
    root = tmp_path / "rec"
    a = _scan(root, "20260101-000000_nominal_scan_spatula_1", 7.0)
    _contact(root, "20260101-000100_spatula_table_spatula_1", 7.5, a)
    with pytest.raises(RecordingError, match=r"step 0 is normalized with scale 7\.5.*inconsistent"):
        build_training_data(root, OPTS, say=lambda *_: None)


# --- the split a protocol records -----------------------------------------------------------------------
def _chain_session(
    root: Path, name: str, split: str | None, episodes: int, *, in_episode: bool = True
) -> Path:
    """A bike_chain session of ``episodes`` 3-step episodes recorded with ``split`` (in the episode record
    when ``in_episode``, always in session.yaml's protocol parameters; None: neither)."""
    d = root / name
    d.mkdir(parents=True)
    cfg = minimal_raw_config("test")
    cfg["objects"] = {"bike_chain": {"kind": "chain", "split": "train"}}
    params = {} if split is None else {"split": split}
    write_session_yaml(
        d, rig_config=cfg, protocol="bike_chain", parameters=params, seed=0, object_id="bike_chain"
    )
    rng = np.random.default_rng(len(name) + episodes)
    for e in range(episodes):
        meta = {"protocol": "bike_chain"} | ({"split": split} if split and in_episode else {})
        w = EpisodeWriter(d / f"episode_{e:04d}.mcap", meta)
        for s in range(3):
            p, nrm = box_cloud(rng, 300)
            rec = m.StepRecord(
                m.Header.now("wrist"),
                "bike_chain",
                e,
                s,
                m.Pose.from_matrix(np.eye(4)),
                np.full(3, 0.01),
                np.full(3, 0.01 * (e + 1)),
                m.Wrench.from_array([0, 0, 1.0 + e, 0, 0, 0]),
                50,
                cloud=cloud_message(p, nrm),
                norm_scale=1 / 0.45,
                norm_offset=np.array([0.0, 0.12, 0.15]),
            )
            w.write(TOPIC_STEPS, rec)
        w.close()
    return d


def _episode_keys(root: Path, pattern: str) -> set[str]:
    from virdo.data import TrajectoryData
    from virdo.dataset import step_from_record, trajectory_fingerprint

    out = set()
    for ep in root.glob(f"{pattern}/episode_*.mcap"):
        rng = np.random.default_rng(0)
        steps = [step_from_record(r, 0, 0, i, rng, 10) for i, r in enumerate(iter_steps(ep))]
        out.add(trajectory_fingerprint(TrajectoryData(steps)))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_the_split_a_protocol_recorded_decides_train_and_test(tmp_path: Path, seed: int) -> None:
    from virdo.dataset import trajectory_fingerprint

    root = tmp_path / "rec"
    _chain_session(root, "20260101-000000_bike_chain_bike_chain", "train", 3)
    _chain_session(root, "20260101-000100_bike_chain_bike_chain", "test", 1, in_episode=False)  # session only
    said: list[str] = []
    data, _ = build_training_data(root, replace(OPTS, seed=seed), use_cache=False, say=said.append)
    # the grid trains (one of its three trajectories held out for validation: a part of the training side)
    train = {trajectory_fingerprint(t) for t in data.train_trajectories + data.validation_trajectories}
    test = {trajectory_fingerprint(t) for t in data.test_trajectories}
    assert train == _episode_keys(root, "*000000_bike_chain*"), "the grid trains, whatever the seed"
    assert test == _episode_keys(root, "*000100_bike_chain*"), "the random positions test"
    assert len(data.validation_trajectories) == 1
    assert any("2 train, 1 validation, 1 test; 4 by the split the protocol recorded" in x for x in said), said


def test_without_a_recorded_split_the_9_to_1_split_applies(tmp_path: Path) -> None:
    root = tmp_path / "rec"
    _chain_session(root, "20260101-000000_bike_chain_bike_chain", None, 4)
    data, _ = build_training_data(root, OPTS, use_cache=False, say=lambda *_: None)
    counts = (len(data.train_trajectories), len(data.validation_trajectories), len(data.test_trajectories))
    assert counts == (2, 1, 1)


def test_a_bad_recorded_split_is_a_clear_error(tmp_path: Path) -> None:
    root = tmp_path / "rec"
    _chain_session(root, "20260101-000000_bike_chain_bike_chain", "holdout", 1)
    with pytest.raises(RecordingError, match=r"split is 'holdout'; it must be one of train, test"):
        build_training_data(root, OPTS, use_cache=False, say=lambda *_: None)


# --- the cache -------------------------------------------------------------------------------------------
def _all_arrays(data) -> list[np.ndarray]:
    out = []
    for o in data.objects:
        out += [o.points, o.normals, o.off_points, o.off_sdf]
    for t in _trajectories(data):
        for s in t.steps:
            out += [s.cloud, s.normals, s.wrench, s.pose, s.action]
    return out


def test_the_cache_is_npz_without_pickle_and_reads_back_exactly(tmp_path: Path, monkeypatch) -> None:
    import virdo.dataset as ds

    root = make_recordings(tmp_path / "rec")
    data, norms = build_training_data(root, OPTS, say=lambda *_: None)
    (cache,) = (root / ".virdo_cache").iterdir()
    assert cache.suffix == ".npz"
    with np.load(cache, allow_pickle=False) as z:  # nothing in it needs pickle
        assert "__meta__" in z.files
    monkeypatch.setattr("rig.recording.iter_steps", lambda *_a: pytest.fail("read the recordings again"))
    again, norms2 = build_training_data(root, OPTS, say=lambda *_: None)
    assert norms2 == norms and again.object_ids == data.object_ids
    assert len(again.train_trajectories) == len(data.train_trajectories)
    for a, b in zip(_all_arrays(again), _all_arrays(data), strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b), "bit for bit what was built"
    monkeypatch.undo()  # the recordings may be read again: the key changes with the dataset code
    monkeypatch.setattr(ds, "dataset_code_version", lambda: "other code")
    build_training_data(root, OPTS, say=lambda *_: None)
    assert len(list((root / ".virdo_cache").iterdir())) == 2, "other dataset code: another cache key"


@pytest.mark.parametrize("damage", ["truncate", "garbage", "pickle", "wrong_json"])
def test_a_damaged_cache_is_rebuilt_with_a_message(tmp_path: Path, damage: str) -> None:
    import pickle

    root = make_recordings(tmp_path / "rec")
    data, _ = build_training_data(root, OPTS, say=lambda *_: None)
    (cache,) = (root / ".virdo_cache").iterdir()
    marker = tmp_path / "pwned"
    if damage == "truncate":
        cache.write_bytes(cache.read_bytes()[: cache.stat().st_size // 2])
    elif damage == "garbage":
        cache.write_bytes(b"\0" * 100)
    elif damage == "pickle":  # a shared recordings folder with a booby-trapped cache: never executed

        class Trap:
            def __reduce__(self):
                return (marker.write_text, ("ran code from the cache",))

        cache.write_bytes(pickle.dumps(Trap()))
    else:
        with np.load(cache, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        arrays["__meta__"] = np.frombuffer(b'{"format": 3, "data": {"__dataclass__": "os.system"}}', np.uint8)
        with cache.open("wb") as f:
            np.savez(f, **arrays)
    said: list[str] = []
    again, _ = build_training_data(root, OPTS, say=said.append)
    assert any("is damaged" in x and "rebuilding it" in x for x in said), said
    assert not marker.exists()
    for a, b in zip(_all_arrays(again), _all_arrays(data), strict=True):
        assert np.array_equal(a, b)
    said.clear()
    build_training_data(root, OPTS, say=said.append)
    assert not any("damaged" in x for x in said), "the rebuilt cache is whole"
