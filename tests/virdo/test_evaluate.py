"""``rig eval``: the whole evaluation on small recordings (sim-style with /sim/truth, and real-style without),
the train/test/unseen split, the report's layout, and clear errors for bad input."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from rig import messages as m
from rig.cli import app
from rig.errors import RecordingError
from rig.recorder import TOPIC_NOMINAL, TOPIC_STEPS, EpisodeWriter, write_session_yaml
from tests.support import box_cloud, cloud_message, minimal_raw_config
from virdo.dataset import DatasetOptions, build_training_data, trajectory_fingerprint, write_split
from virdo.evaluate import (
    PAPER,
    TOPIC_TRUTH,
    EvalConfig,
    EvalError,
    evaluate,
    format_main_tables,
    load_trajectories,
)
from virdo.train import TrainConfig, train

SCALE, OFFSET = 1 / 0.13, np.array([0.0, 0.0, 0.12])
# the wrist 0.22 m above the table, tool axis (wrist +z) pointing down: the blade tip touches z = 0
T_BASE_WRIST = np.array([[1.0, 0, 0, 0.5], [0, -1.0, 0, 0.0], [0, 0, -1.0, 0.22], [0, 0, 0, 1]])
FAST = EvalConfig(
    particles=6, epochs=2, refine_points=100, surface_points=800, resolution=32, object_code_steps=15
)


def _nominal_session(root: Path, cfg: dict, obj: str, rng: np.random.Generator) -> None:
    d = root / f"20260101-000000_nominal_scan_{obj}"
    d.mkdir(parents=True)
    write_session_yaml(d, rig_config=cfg, protocol="nominal_scan", parameters={}, seed=0, object_id=obj)
    w = EpisodeWriter(d / "episode_0000.mcap", {"protocol": "nominal_scan"})
    w.write(TOPIC_NOMINAL, cloud_message(*box_cloud(rng, 3000)))
    w.write_metadata(
        "normalization", {"scale": repr(SCALE), "offset": ",".join(repr(float(v)) for v in OFFSET)}
    )
    w.close()


def _contact_session(
    root: Path,
    cfg: dict,
    obj: str,
    episodes: int,
    steps: int,
    rng: np.random.Generator,
    truth: bool,
    protocol: str = "spatula_table",
) -> None:
    d = root / f"20260101-000100_{protocol}_{obj}"
    d.mkdir(parents=True)
    write_session_yaml(d, rig_config=cfg, protocol=protocol, parameters={}, seed=0, object_id=obj)
    for e in range(episodes):
        w = EpisodeWriter(d / f"episode_{e:04d}.mcap", {"protocol": protocol})
        for s in range(steps):
            bend = 0.3 * s + 0.1 * e
            seq = 100 * e + s
            if truth:
                surface, sn = box_cloud(rng, 3000, bend)
                w.write(
                    TOPIC_TRUTH,
                    m.SimTruth(m.Header.now("wrist"), obj, cloud_message(surface, sn), scan_sequence=seq),
                )
            p, n = box_cloud(rng, 400, bend)
            keep = n[:, 1] >= 0  # the scanner sees one side
            rec = m.StepRecord(
                m.Header.now("wrist"),
                obj,
                e,
                s,
                m.Pose.from_matrix(T_BASE_WRIST),
                np.full(6, 0.01),
                np.array([0.002 * s, 0.0, -0.001, 0.0, 0.01, 0.0]),
                m.Wrench.from_array([0, 0, s + 1.0 + 0.1 * e, 0, 0.01 * s, 0]),
                50,
                cloud=cloud_message(p[keep], n[keep]),
                cloud_sequence=seq,
                norm_scale=SCALE,
                norm_offset=OFFSET,
                in_contact=True,
            )
            w.write(TOPIC_STEPS, rec)
        w.close()


def make_eval_recordings(root: Path, *, truth: bool = True, unseen: bool = True) -> Path:
    rng = np.random.default_rng(0)
    cfg = minimal_raw_config("test")
    cfg["objects"] = {
        "spatula_1": {"kind": "spatula", "split": "train"},
        "spatula_5": {"kind": "spatula", "split": "test"},
    }
    _nominal_session(root / "a", cfg, "spatula_1", rng)
    _contact_session(root / "a", cfg, "spatula_1", 4, 3, rng, truth)
    if unseen:
        _nominal_session(root / "b", cfg, "spatula_5", rng)
        _contact_session(root / "b", cfg, "spatula_5", 1, 3, rng, truth)
    return root


def _train(root: Path, run: Path, contact_dim: int | None = None) -> Path:
    data, norms = build_training_data(
        root, DatasetOptions(n_off_near=400, n_off_uniform=200), say=lambda _m: None
    )
    over = {
        "progress": False,
        "plot": False,
        "stage1": {"epochs": 3, "passes_per_epoch": 10},
        "stage2": {"epochs": 1},
        "n_on": 200,
        "n_off": 400,
        "n_nominal": 200,
    }
    if contact_dim is not None:
        over["model"] = {"contact_dim": contact_dim}
    write_split(run, data, root)
    train(data, TrainConfig.preset("tiny", over), run, "cpu", normalization=norms)
    return run


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = make_eval_recordings(tmp_path_factory.mktemp("rec"))
    run = _train(root, tmp_path_factory.mktemp("runs") / "run")
    _train(root, run / "wo_contact", contact_dim=0)
    return root, run


def _digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*.mcap")) + sorted(root.rglob("session.yaml"))
    }


def test_evaluate_writes_the_paper_layout_report(trained: tuple[Path, Path], tmp_path: Path) -> None:
    root, run = trained
    before = _digest(root)
    report = evaluate(run, root, tmp_path / "report", FAST, progress=False, say=lambda _m: None)
    assert _digest(root) == before, "evaluation must not touch the recordings"

    assert report["groups"] == ["train", "test", "unseen:spatula_5"]
    assert report["methods"] == ["virdo", "wo_contact", "rigid"]
    assert report["ground_truth"] == ["sim"]
    objects = report["objects"]
    # of the 4 trajectories one is a validation one: not evaluated unless asked (include_validation)
    assert objects["spatula_1"]["trajectories"]["validation"] == 0
    assert sum(objects["spatula_1"]["trajectories"][k] for k in ("train", "test")) == 3
    assert objects["spatula_5"]["unseen"] and objects["spatula_5"]["object_code_loss"]
    # every trajectory has 3 steps: 3 estimations and 2 predictions per method
    for method in report["methods"]:
        for group in report["groups"]:
            unseen = group.startswith("unseen")
            n_traj = 1 if unseen else sum(objects[o]["trajectories"][group] for o in objects)
            est = report["chamfer_x1e3"][method][group]["estimation"]
            pred = report["chamfer_x1e3"][method][group]["prediction"]
            assert est["count"] + est["failed"] == 3 * n_traj
            assert pred["count"] + pred["failed"] == 2 * n_traj
            assert report["wrench_prediction"][method][group]["count"] == 2 * n_traj
    rows = report["steps"]
    assert {r["kind"] for r in rows} == {"estimation", "prediction"}
    assert all(r["step"] >= 1 for r in rows if r["kind"] == "prediction")
    # the rigid body holds the last wrench: its prediction error is exactly the change of the measured wrench
    rigid = [r for r in rows if r["method"] == "rigid" and r["kind"] == "prediction"]
    assert all(abs(r["wrench_true"][2] - r["wrench_pred"][2] - 1.0) < 1e-6 for r in rigid)

    out = tmp_path / "report"
    saved = json.loads((out / "report.json").read_text())
    assert saved["groups"] == report["groups"]
    md = (out / "report.md").read_text()
    for needle in (
        "Tab. 1",
        "Tab. 3",
        "Tab. 2",
        "Tab. 5",
        "Train Est.",
        "Test Pred.",
        "Geo. - S.E.",
        "w/o c_t",
    ):
        assert needle in md
    # the comparison on the same steps comes first; the paper's real-robot figures follow, as context
    assert md.index("VIRDO++ against its baselines") < md.index("the paper's real-robot figures")
    assert f"{PAPER['table1']['spatula']['test', 'estimation'][0]:.3f}" in md
    main = format_main_tables(report)
    assert "Test Obj. spatula_5" in main and "rigid / VIRDO++" in main
    assert main.index("against its baselines") < main.index("For context only")
    for png in ("reconstruction.png", "errors.png", "contact_line.png"):
        assert (out / png).stat().st_size > 10_000, png
        assert png in report["figures"]


def test_split_follows_the_runs_dataset_json(trained: tuple[Path, Path]) -> None:
    root, run = trained
    doc = json.loads((run / "dataset.json").read_text())
    objects, trajs = load_trajectories(root, ["spatula_1"], doc, FAST, say=lambda _m: None)
    assert objects["spatula_5"].unseen and not objects["spatula_1"].unseen
    for t in trajs:
        fp = trajectory_fingerprint(t)
        if t.object_id == "spatula_1":
            assert (fp in doc["train"]["spatula_1"]) == (t.split == "train")
            assert (fp in doc["test"]["spatula_1"]) == (t.split == "test")
        else:
            assert t.split == "unseen"
    # the truth of each step is the /sim/truth surface, in the normalized frame, with a contact line
    t = trajs[0]
    assert t.truth[0].source == "sim" and t.truth[0].surface.shape == (3000, 3)
    assert np.abs(t.truth[0].surface).max() <= 1.0
    line = t.truth[0].contact_line
    assert line is not None and np.allclose(line[:, 2], 0.0, atol=0.0021)
    # an object the run never saw is unseen even when the rig config calls it a train object
    objects, trajs = load_trajectories(root, [], doc, FAST, say=lambda _m: None)
    assert {t.split for t in trajs} == {"unseen"}


def test_occlusion_hides_the_bottom_of_test_clouds_only(trained: tuple[Path, Path]) -> None:
    from virdo.evaluate import _visible

    root, run = trained
    doc = json.loads((run / "dataset.json").read_text())
    objects, trajs = load_trajectories(root, ["spatula_1"], doc, FAST, say=lambda _m: None)
    for t in trajs:
        obj = objects[t.object_id]
        vis = _visible(t, obj, FAST)
        for s, (cloud, normals) in zip(t.steps, vis, strict=True):
            assert cloud.shape == normals.shape
            if t.split == "train":
                assert cloud.shape[0] == s.cloud.shape[0]
            else:  # the tip end (wrist +z, far from the wrist) is gone: 15 % of the nominal's height
                lo, hi = obj.points[:, 2].min(), obj.points[:, 2].max()
                assert cloud[:, 2].max() <= hi - 0.15 * (hi - lo) + 1e-9
                assert cloud.shape[0] < s.cloud.shape[0]
    none = EvalConfig(occlusion=0.0)
    t = next(t for t in trajs if t.split != "train")
    assert all(
        c.shape[0] == s.cloud.shape[0]
        for s, (c, _) in zip(t.steps, _visible(t, objects[t.object_id], none), strict=True)
    )


def test_real_recordings_use_the_observed_cloud_as_truth(trained: tuple[Path, Path], tmp_path: Path) -> None:
    _, run = trained
    root = make_eval_recordings(tmp_path / "rec", truth=False, unseen=False)
    report = evaluate(
        run, root, tmp_path / "out", FAST, ablation=run / "wo_contact", progress=False, say=lambda _m: None
    )
    assert report["ground_truth"] == ["observed"]
    assert (tmp_path / "out" / "report.md").is_file()


def test_ablation_column_says_how_to_get_it(trained: tuple[Path, Path], tmp_path: Path) -> None:
    root, run = trained
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "checkpoint.pt").write_bytes((run / "checkpoint.pt").read_bytes())
    (bare / "dataset.json").write_bytes((run / "dataset.json").read_bytes())
    cfg = EvalConfig(**{**FAST.__dict__, "max_trajectories": 1})
    report = evaluate(bare, root, tmp_path / "out", cfg, progress=False, say=lambda _m: None)
    assert "wo_contact" not in report["chamfer_x1e3"]
    assert "--with-ablation" in report["missing_methods"]["wo_contact"]
    assert "not trained" in format_main_tables(report)


def test_bad_settings_and_mismatched_runs_are_clear_errors(
    trained: tuple[Path, Path], tmp_path: Path
) -> None:
    root, run = trained
    with pytest.raises(EvalError, match="--particles must be an integer >= 1"):
        EvalConfig(particles=0)
    with pytest.raises(EvalError, match="--occlusion must be in"):
        EvalConfig(occlusion=1.0)
    with pytest.raises(EvalError, match="--explore"):
        EvalConfig(explore=1.5)
    with pytest.raises(EvalError, match="has a contact latent"):
        evaluate(run, root, tmp_path / "o", FAST, ablation=run, progress=False, say=lambda _m: None)
    with pytest.raises(EvalError, match="w/o-c_t model"):
        evaluate(run / "wo_contact", root, tmp_path / "o", FAST, progress=False, say=lambda _m: None)
    with pytest.raises(RecordingError, match="no such folder"):
        evaluate(run, tmp_path / "missing", tmp_path / "o", FAST, progress=False, say=lambda _m: None)


def test_damaged_truth_and_missing_nominal_are_reported(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    cfg = minimal_raw_config("test")
    cfg["objects"] = {"spatula_5": {"kind": "spatula", "split": "test"}}
    _contact_session(tmp_path / "r", cfg, "spatula_5", 1, 2, rng, True)
    with pytest.raises(RecordingError, match="no nominal scan to infer its object code"):
        load_trajectories(tmp_path / "r", [], None, FAST, say=lambda _m: None)

    d = tmp_path / "s" / "20260101-000100_spatula_table_spatula_5"
    d.mkdir(parents=True)
    write_session_yaml(
        d, rig_config=cfg, protocol="spatula_table", parameters={}, seed=0, object_id="spatula_5"
    )
    _nominal_session(tmp_path / "s", cfg, "spatula_5", rng)
    w = EpisodeWriter(d / "episode_0000.mcap", {"protocol": "spatula_table"})
    p, n = box_cloud(rng, 100)
    w.write(TOPIC_TRUTH, m.SimTruth(m.Header.now("wrist"), "spatula_5", cloud_message(p, n), scan_sequence=7))
    rec = m.StepRecord(
        m.Header.now("wrist"),
        "spatula_5",
        0,
        0,
        m.Pose.from_matrix(T_BASE_WRIST),
        np.zeros(6),
        np.zeros(6),
        m.Wrench.from_array([0, 0, 1.0, 0, 0, 0]),
        50,
        cloud=cloud_message(p, n),
        cloud_sequence=8,
        norm_scale=SCALE,
        norm_offset=OFFSET,
        in_contact=True,
    )
    w.write(TOPIC_STEPS, rec)
    w.close()
    with pytest.raises(RecordingError, match=r"step 0 \(scan 8\) has no /sim/truth"):
        load_trajectories(tmp_path / "s", [], None, FAST, say=lambda _m: None)


def test_cli_eval_and_its_errors(trained: tuple[Path, Path], tmp_path: Path) -> None:
    root, run = trained
    runner = CliRunner()
    res = runner.invoke(
        app,
        [
            "eval",
            str(run),
            str(root),
            "--out",
            str(tmp_path / "cli"),
            "--particles",
            "4",
            "--epochs",
            "1",
            "--resolution",
            "24",
            "--max-trajectories",
            "1",
            "--object-code-steps",
            "10",
            "--no-progress",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "Train Est." in res.output and "reconstruction.png" in res.output
    assert (tmp_path / "cli" / "report.md").is_file()
    res = runner.invoke(app, ["eval", str(tmp_path / "nope"), str(root)])
    assert res.exit_code != 0
    assert "no checkpoint" in str(res.exception) or "no checkpoint" in res.output


def test_a_damaged_dataset_json_is_a_clear_error(trained: tuple[Path, Path], tmp_path: Path) -> None:
    root, run = trained
    bad = tmp_path / "run"
    bad.mkdir()
    (bad / "checkpoint.pt").write_bytes((run / "checkpoint.pt").read_bytes())
    (bad / "dataset.json").write_text('{"train": ')
    with pytest.raises(RecordingError, match=r"dataset.json: not valid JSON .*delete it"):
        evaluate(bad, root, tmp_path / "out", FAST, progress=False, say=lambda _m: None)
    (bad / "dataset.json").write_text('["not", "a", "split"]')
    with pytest.raises(RecordingError, match="not a rig dataset split"):
        evaluate(bad, root, tmp_path / "out", FAST, progress=False, say=lambda _m: None)
    assert not (tmp_path / "out" / "report.json").exists()


def test_eval_reads_complete_episodes_and_aborted_ones_as_the_run_did(tmp_path: Path) -> None:
    root = make_eval_recordings(tmp_path / "rec", truth=False, unseen=False)
    session = next(root.glob("a/*_spatula_table_*"))
    w = EpisodeWriter(session / "episode_0004.mcap", {"protocol": "spatula_table"})
    p, n = box_cloud(np.random.default_rng(4), 400)
    w.write(
        TOPIC_STEPS,
        m.StepRecord(
            m.Header.now("wrist"),
            "spatula_1",
            4,
            0,
            m.Pose.from_matrix(T_BASE_WRIST),
            np.full(6, 0.01),
            np.full(6, 0.01),
            m.Wrench.from_array([0, 0, 3.0, 0, 0, 0]),
            50,
            cloud=cloud_message(p, n),
            norm_scale=SCALE,
            norm_offset=OFFSET,
            in_contact=True,
        ),
    )
    w.close(status="aborted", reason="safety: stopped")
    said: list[str] = []
    doc = {"train": {}, "test": {}, "include_aborted": False}
    _, trajs = load_trajectories(root, ["spatula_1"], doc, FAST, say=said.append)
    assert len(trajs) == 4 and all(t.episode.name != "episode_0004.mcap" for t in trajs)
    assert any("eval: skipped 1 of 6 episode file(s): 1 aborted" in x for x in said), said
    _, trajs = load_trajectories(root, ["spatula_1"], {**doc, "include_aborted": True}, FAST, say=said.append)
    assert len(trajs) == 5


def test_wok_steps_are_left_out_of_the_contact_line_table_and_counted(
    trained: tuple[Path, Path], tmp_path: Path
) -> None:
    """The same truth as the table recordings (points at z = 0), but recorded by the wok protocol: the
    contact line is not scored against the table plane for them, and the report says how many there are."""
    _, run = trained
    rng = np.random.default_rng(0)
    cfg = minimal_raw_config("test")
    cfg["objects"] = {"spatula_1": {"kind": "spatula", "split": "train"}}
    root = tmp_path / "wok"
    _nominal_session(root, cfg, "spatula_1", rng)
    _contact_session(root, cfg, "spatula_1", 1, 3, rng, True, protocol="wok")
    cfg_eval = EvalConfig(**{**FAST.__dict__, "max_trajectories": 1})
    doc = json.loads((run / "dataset.json").read_text())
    _, trajs = load_trajectories(root, ["spatula_1"], doc, cfg_eval, say=lambda _m: None)
    assert [t.surface for t in trajs] == ["wok"] and all(g.contact_line is None for g in trajs[0].truth)
    report = evaluate(run, root, tmp_path / "report", cfg_eval, progress=False, say=lambda _m: None)
    assert report["contact_line_left_out"] == {"wok": 3}
    assert all(r["contact_mm"] is None for r in report["steps"]), "no contact line scored on the wok"
    assert all(math.isfinite(r["chamfer_x1e3"]) for r in report["steps"] if r["mesh_error"] is None)
    md = (tmp_path / "report" / "report.md").read_text()
    assert "Left out of this table: 3 step(s) recorded on the wok" in md
