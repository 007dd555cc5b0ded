"""`rig collect` -> `rig train` -> `rig eval` for the protocols other than spatula_table, on the simulated
rig: `bike_chain` (the grid, then `--split test`'s random positions) and `wok`.

Each test starts one `rig up` with the sim devices on a free loopback port, records a few steps (a small
grid through `--params`), trains the `tiny` preset with a tiny budget (`--config`) and evaluates with a small
filter. They run the full stack and take minutes on two cores: marked slow, run by `make test`.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml

from rig import bus
from rig.collect import collect
from rig.config import load_config, repo_configs_dir
from rig.recording import iter_steps, nominal_sha256, read_episode
from tests.support import free_port
from virdo.data import TrajectoryData
from virdo.dataset import step_from_record, trajectory_fingerprint

pytestmark = pytest.mark.slow

FAST_TRAIN = {"stage1": {"epochs": 2, "passes_per_epoch": 5}, "stage2": {"epochs": 1}, "progress": False}
FAST_EVAL = ["--particles", "4", "--epochs", "1", "--resolution", "24", "--object-code-steps", "10"]


def quiet(*_a) -> None:
    return None


def _rig(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    done = subprocess.run(
        [sys.executable, "-m", "rig.cli", *args], capture_output=True, text=True, timeout=timeout
    )
    assert done.returncode == 0, f"rig {' '.join(args)}:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done


@pytest.fixture
def sim_rig(tmp_path: Path) -> Iterator[Path]:
    """A copy of the default sim config on a free port, with its devices up (one `rig up` for the test)."""
    raw = yaml.safe_load((repo_configs_dir() / "sim.yaml").read_text())
    raw["hosts"]["local"]["listen"] = [f"tcp/127.0.0.1:{free_port()}"]
    raw["devices"]["scanner"]["timeout_s"] = 60.0  # a loaded test machine ray-casts slowly; not under test
    cfg = tmp_path / "sim.yaml"
    cfg.write_text(yaml.safe_dump(raw))
    log = (tmp_path / "rig-up.log").open("w")
    up = subprocess.Popen(
        [sys.executable, "-m", "rig.cli", "up", "--rig", str(cfg)],
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        rig_cfg = load_config(cfg)
        session = bus.open_session(rig_cfg)
        watcher = bus.AliveWatcher(session, bus.Keys(rig_cfg.rig.name))
        try:  # collect would start its own devices if these were not up yet
            watcher.wait_for(set(rig_cfg.devices) | {"sim"}, 180.0)
        finally:
            watcher.close()
            session.close()
        yield cfg
    finally:
        log.close()
        os.killpg(up.pid, signal.SIGTERM)
        try:
            up.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(up.pid, signal.SIGKILL)
            up.wait()


def _fingerprints(session: Path) -> set[str]:
    """The content keys (as `rig train` records them) of a session's episodes."""
    out = set()
    for ep in sorted(session.glob("episode_*.mcap")):
        rng = np.random.default_rng(0)
        steps = [step_from_record(r, 0, 0, i, rng, 10) for i, r in enumerate(iter_steps(ep))]
        out.add(trajectory_fingerprint(TrajectoryData(steps)))
    return out


def _train_and_eval(tmp_path: Path, rec: Path) -> tuple[dict, dict, str]:
    fast = tmp_path / "fast.yaml"
    fast.write_text(yaml.safe_dump(FAST_TRAIN))
    run = tmp_path / "run"
    done = _rig("train", str(rec), "--preset", "tiny", "--config", str(fast), "--out", str(run))
    assert "train: done" in done.stdout
    split = json.loads((run / "dataset.json").read_text())
    _rig("eval", str(run), str(rec), "--out", str(tmp_path / "report"), *FAST_EVAL, "--no-progress")
    report = json.loads((tmp_path / "report" / "report.json").read_text())
    return split, report, done.stderr


def test_bike_chain_grid_trains_and_its_random_positions_test(sim_rig: Path, tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    params = tmp_path / "chain.yaml"
    params.write_text(yaml.safe_dump({"grid_n": 2, "test_positions": 2, "split": "train"}))
    grid = collect("bike_chain", rig=sim_rig, params=params, out=rec, progress=False, say=quiet)
    assert not grid.aborted and [e["steps"] for e in grid.episodes] == [8], grid.episodes
    # the CLI: --split overrides the file's split
    cli = ["collect", "--protocol", "bike_chain", "--split", "test", "--params", str(params)]
    _rig(*cli, "--rig", str(sim_rig), "--out", str(rec), timeout=600)
    (random,) = [d for d in rec.iterdir() if d.is_dir() and d != grid.session_dir]
    assert len(list(iter_steps(random / "episode_0000.mcap"))) == 2
    for session, split in ((grid.session_dir, "train"), (random, "test")):
        assert read_episode(session / "episode_0000.mcap").meta("episode")["split"] == split
        assert (
            yaml.safe_load((session / "session.yaml").read_text())["protocol"]["parameters"]["split"] == split
        )

    doc, report, said = _train_and_eval(tmp_path, rec)
    assert "2 trajectories (1 train, 0 validation, 1 test; 2 by the split the protocol recorded)" in said, (
        said
    )
    assert set(doc["train"]["bike_chain"]) == _fingerprints(grid.session_dir), "the grid is what it trains on"
    assert set(doc["test"]["bike_chain"]) == _fingerprints(random), "the random positions are its test set"
    counts = {"train": 1, "validation": 0, "test": 1, "unseen": 0}
    assert report["objects"]["bike_chain"]["trajectories"] == counts
    groups = {(r["session"], r["group"]) for r in report["steps"]}
    assert groups == {(grid.session_dir.name, "train"), (random.name, "test")}
    assert report["paper_column"] == "chain"


def test_wok_collects_trains_and_evaluates(sim_rig: Path, tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    res = collect("wok", rig=sim_rig, episodes=2, steps=3, seed=1, out=rec, progress=False, say=quiet)
    assert not res.aborted and [e["steps"] for e in res.episodes] == [3, 3], res.episodes
    assert res.nominal_session is not None, "collect scanned the spatula first"
    nominal = res.nominal_session / "episode_0000.mcap"
    meta = read_episode(res.session_dir / "episode_0000.mcap").meta("episode")
    assert meta["surface"] == "wok" and meta["nominal_sha256"] == nominal_sha256(nominal)
    extra = yaml.safe_load((res.session_dir / "session.yaml").read_text())["extra"]
    assert extra["nominal"]["sha256"] == nominal_sha256(nominal)

    doc, report, said = _train_and_eval(tmp_path, rec)
    assert "2 trajectories (1 train, 0 validation, 1 test)" in said, said
    assert set(doc["train"]["spatula_1"]) | set(doc["test"]["spatula_1"]) == _fingerprints(res.session_dir)
    counts = {"train": 1, "validation": 0, "test": 1, "unseen": 0}
    assert report["objects"]["spatula_1"]["trajectories"] == counts
    assert report["contact_line_left_out"] == {"wok": 6}, "every wok step, counted"
    assert all(r["contact_mm"] is None for r in report["steps"])
    # every wok step enters the Chamfer table: scored, or its mesh failure recorded (a tiny budget's SDF
    # may not reach zero anywhere)
    assert all((r["chamfer_x1e3"] is not None) != bool(r["mesh_error"]) for r in report["steps"])
    assert (
        "Left out of this table: 6 step(s) recorded on the wok"
        in (tmp_path / "report" / "report.md").read_text()
    )
