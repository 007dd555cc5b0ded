"""Two-stage training: stage-1 overfit, exact resume, NaN handling, run folder, configs, DDP (gloo)."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from tests.support import free_port
from virdo import losses as virdo_losses
from virdo.data import synthetic_training_data
from virdo.losses import chamfer_distance
from virdo.model import zero_level_points
from virdo.train import (
    CHECKPOINT_NAME,
    METRICS_NAME,
    PLOT_NAME,
    NonFiniteLossError,
    TrainConfig,
    TrainingError,
    load_run,
    train,
)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Small tensors: one intra-op thread is faster, and on a busy 2-core machine ~20x faster than two."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# Small enough for seconds on 2 cores; the structure is the tiny preset's.
SMALL = {
    "model": {"object_hidden": [24, 24, 24], "deform_hidden": [16, 16], "hyper_hidden": 8},
    "stage1": {"epochs": 2, "batch_size": 2, "passes_per_epoch": 2},
    "stage2": {"epochs": 2, "batch_size": 2},
    "n_on": 64,
    "n_off": 192,
    "n_nominal": 64,
    "horizon": 1,
    "progress": False,
    "plot": False,
}


@pytest.fixture(scope="module")
def small_data():
    return synthetic_training_data(2, 2, 1, 3, surface_points=600, off_points=1200, cloud_points=150, seed=3)


def _rows(run: Path, kind: str | None = None) -> list[dict]:
    """The metrics lines of a run: optimizer steps (``kind=None``) or ``"validation"`` rows."""
    rows = [json.loads(line) for line in (run / METRICS_NAME).read_text().splitlines()]
    return [r for r in rows if r.get("kind") == kind]


def test_yaml_numbers_without_an_exponent_sign_are_numbers() -> None:
    # PyYAML (YAML 1.1) reads 3e4 and 1.0e-3 without a sign in the exponent as strings
    import yaml

    over = yaml.safe_load("weights: {min_correction: 3.0e4}\nstage2: {lr: 1e-3}\n")
    assert over["weights"]["min_correction"] == "3.0e4"
    cfg = TrainConfig.preset("cpu", over)
    assert cfg.weights.min_correction == 3.0e4 and cfg.stage2.lr == 1e-3
    with pytest.raises(ValueError, match="min_correction"):
        TrainConfig.preset("cpu", {"weights": {"min_correction": "lots"}})


def test_presets_and_overrides() -> None:
    paper = TrainConfig.preset("paper")
    assert (paper.n_on, paper.n_off) == (2000, 20000)
    assert paper.stage1.lr == paper.stage2.lr == 1e-4
    assert paper.stage1.epochs == paper.stage2.epochs == 200
    assert paper.model.object_hidden == (256, 256, 256) and paper.model.contact_dim == 6
    cfg = paper.with_overrides(
        {"stage1": {"epochs": 3}, "model": {"hyper_hidden": 64}, "loss": {"delta": 0.1}}
    )
    assert (cfg.stage1.epochs, cfg.model.hyper_hidden, cfg.loss.delta) == (3, 64, 0.1)
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match=r"TrainConfig\.stage1\.epoch"):
        paper.with_overrides({"stage1": {"epoch": 3}})
    with pytest.raises(ValueError, match=r"TrainConfig\.stage2.*batch_size"):
        paper.with_overrides({"stage2": {"batch_size": 0}})
    with pytest.raises(ValueError, match="unknown training preset"):
        TrainConfig.preset("huge")


def test_stage1_overfits_one_shape(tmp_path: Path) -> None:
    data = synthetic_training_data(1, 0, 0, 1, surface_points=3000, off_points=6000, seed=0)
    cfg = TrainConfig.preset(
        "tiny",
        {
            "stage1": {"epochs": 1, "batch_size": 1, "passes_per_epoch": 300, "lr": 2e-3},
            "stage2": {"epochs": 0},
            "n_on": 500,
            "n_off": 2000,
            "progress": False,
            "plot": False,
        },
    )
    res = train(data, cfg, tmp_path / "run", "cpu")
    assert res.complete and res.global_step == 300
    model, ckpt = load_run(tmp_path / "run", "cpu")
    assert ckpt["object_ids"] == ["paddle_0"]
    alpha = model.object_code(torch.tensor([0]))
    g = torch.Generator().manual_seed(0)
    pts = zero_level_points(lambda x: model.object_sdf(x[None], alpha)[0], 2000, generator=g, device="cpu")
    truth = torch.from_numpy(data.objects[0].points[:2000])
    cd = 1e3 * chamfer_distance(pts[None], truth[None]).item()  # symmetric, squared distances, x1e3
    assert cd < 2.0, f"nominal Chamfer x1e3 = {cd:.3f} after 300 steps"


def test_resume_gives_the_same_next_loss(tmp_path: Path) -> None:
    # with validation trajectories: validation (stage 1 and 2) and its best-weight restore resume exactly too
    small_data = synthetic_training_data(
        2, 2, 1, 3, surface_points=600, off_points=1200, cloud_points=150, seed=3, validation_trajectories=1
    )
    cfg = TrainConfig.preset("tiny", SMALL)
    full = tmp_path / "full"
    train(small_data, cfg, full, "cpu")
    reference = _rows(full)
    reference_val = _rows(full, "validation")
    assert {r["stage"] for r in reference_val} == {1, 2} and len(reference_val) == 4
    n = len(reference)
    assert n > 6 and {r["stage"] for r in reference} == {1, 2}

    run = tmp_path / "interrupted"
    per_epoch = {(r["stage"], r["epoch"]): 0 for r in reference}
    for r in reference:
        per_epoch[(r["stage"], r["epoch"])] += 1
    assert per_epoch[(1, 1)] == 2 and per_epoch[(2, 1)] == 4
    cut_stage1 = 3  # stage 1, second epoch, after its first step
    cut_stage2 = n - 2  # stage 2, last epoch, after two of its four steps
    res = train(small_data, cfg.with_overrides({"max_steps": cut_stage1}), run, "cpu")
    assert not res.complete and res.global_step == cut_stage1
    # Steps logged after the checkpoint by a crashed process are dropped on resume.
    with open(run / METRICS_NAME, "a") as fh:
        fh.write(json.dumps({"stage": 1, "epoch": 1, "step": cut_stage1 + 1, "total": -1.0}) + "\n")
    train(small_data, cfg.with_overrides({"max_steps": cut_stage2}), run, "cpu", resume=True)
    res = train(small_data, cfg, run, "cpu", resume=True)
    assert res.complete
    rows = _rows(run)
    assert [r["step"] for r in rows] == list(range(1, n + 1))
    for a, b in zip(rows + _rows(run, "validation"), reference + reference_val, strict=True):
        for k in a:
            if k not in ("time_s", "points_per_s"):
                assert a[k] == b[k], (a["step"], k)
    m_full, _ = load_run(full, "cpu")
    m_run, _ = load_run(run, "cpu")
    for (name, p), q in zip(m_full.state_dict().items(), m_run.state_dict().values(), strict=True):
        assert torch.equal(p, q), name


def test_run_folder_contents_and_refusals(tmp_path: Path, small_data) -> None:
    run = tmp_path / "run"
    norm = {"paddle_0": {"scale": 5.0, "offset": [0.0, 0.0, 0.1]}}
    train(
        small_data,
        TrainConfig.preset("tiny", SMALL).with_overrides({"plot": True}),
        run,
        "cpu",
        normalization=norm,
    )
    assert (run / PLOT_NAME).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = _rows(run)
    s1 = next(r for r in rows if r["stage"] == 1)
    s2 = next(r for r in rows if r["stage"] == 2)
    assert {"sdf", "normal", "latent", "hyper", "total", "grad_norm", "points_per_s", "epoch"} <= set(s1)
    assert {
        "min_correction",
        "correspondence",
        "normal_aligning",
        "sdf_regression",
        "pred",
        "contact",
    } <= set(s2)
    ckpt = torch.load(run / CHECKPOINT_NAME, weights_only=True)
    assert ckpt["normalization"] == norm and ckpt["complete"]
    assert {"torch", "numpy", "python", "sampler"} <= set(ckpt["rng"])
    assert ckpt["model_config"]["num_contact_latents"] == len(ckpt["contact_index"]) == 2 * 2 * 3
    assert "optimizer" in ckpt and ckpt["train_config"]["n_on"] == SMALL["n_on"]
    assert not [p for p in run.iterdir() if p.name.startswith(".")]  # no temp files left behind
    with pytest.raises(TrainingError, match="already holds a training run"):
        train(small_data, TrainConfig.preset("tiny", SMALL), run, "cpu")
    with pytest.raises(TrainingError, match=r"no checkpoint\.pt"):
        train(small_data, TrainConfig.preset("tiny", SMALL), tmp_path / "empty", "cpu", resume=True)
    other = TrainConfig.preset("tiny", SMALL).with_overrides({"model": {"hyper_hidden": 12}})
    with pytest.raises(TrainingError, match="hyper_hidden"):
        train(small_data, other, run, "cpu", resume=True)
    no_traj = synthetic_training_data(1, 0, 0, 1, surface_points=200, off_points=400)
    with pytest.raises(TrainingError, match="stage 2 needs training trajectories"):
        train(no_traj, TrainConfig.preset("tiny", SMALL), tmp_path / "nt", "cpu")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / CHECKPOINT_NAME).write_bytes(b"not a checkpoint")
    with pytest.raises(TrainingError, match="cannot read checkpoint"):
        load_run(tmp_path / "bad", "cpu")


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path: Path, small_data, monkeypatch) -> None:
    run = tmp_path / "run"
    cfg = TrainConfig.preset("tiny", SMALL).with_overrides({"stage2": {"epochs": 0}})
    train(small_data, cfg.with_overrides({"max_steps": 2}), run, "cpu")  # one of two stage-1 epochs
    good = (run / CHECKPOINT_NAME).read_bytes()
    n_rows = len(_rows(run))

    real = virdo_losses.nominal_loss

    def poisoned(*args, **kwargs):
        terms = real(*args, **kwargs)
        terms["normal"] = terms["normal"] * float("nan")
        terms["total"] = terms["total"] + terms["normal"]
        return terms

    monkeypatch.setattr(virdo_losses, "nominal_loss", poisoned)
    with pytest.raises(NonFiniteLossError, match=r"'normal'.*last good checkpoint"):
        train(small_data, cfg, run, "cpu", resume=True)
    assert (run / CHECKPOINT_NAME).read_bytes() == good
    assert len(_rows(run)) == n_rows
    model, ckpt = load_run(run, "cpu")
    assert all(torch.isfinite(p).all() for p in model.parameters()) and ckpt["epoch"] == 1


def _ddp_worker(rank: int, port: int, run: str, out: str) -> None:
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    try:
        data = synthetic_training_data(
            2, 2, 0, 3, surface_points=600, off_points=1200, cloud_points=150, seed=3
        )
        cfg = TrainConfig.preset("tiny", SMALL).with_overrides(
            {"stage1": {"epochs": 1}, "stage2": {"epochs": 1}}
        )
        res = train(data, cfg, Path(run), "cpu")
        torch.save(
            {"state": res.model.state_dict(), "steps": res.global_step, "terms": res.last_terms},
            os.path.join(out, f"{rank}.pt"),
        )
    finally:
        dist.destroy_process_group()


def test_ddp_two_gloo_processes_end_identical(tmp_path: Path) -> None:
    run, out = tmp_path / "run", tmp_path / "out"
    out.mkdir()
    mp.spawn(_ddp_worker, args=(free_port(), str(run), str(out)), nprocs=2, join=True)
    r0 = torch.load(out / "0.pt", weights_only=True)
    r1 = torch.load(out / "1.pt", weights_only=True)
    assert r0["steps"] == r1["steps"] > 0
    assert r0["terms"] == r1["terms"]  # logged terms are averaged over the ranks
    changed = False
    init = synthetic_training_data(2, 2, 0, 3, surface_points=600, off_points=1200, cloud_points=150, seed=3)
    del init
    for name, p in r0["state"].items():
        assert torch.equal(p, r1["state"][name]), name
    model, ckpt = load_run(run, "cpu")
    assert ckpt["world_size"] == 2 and ckpt["complete"]
    for name, p in model.state_dict().items():
        assert torch.equal(p, r0["state"][name]), name
        changed = changed or name.startswith("deform_hyper")
    assert changed
    # Each rank trained on its own share of the data: the rank-0 log holds one row per step.
    assert len(_rows(run)) == r0["steps"]


# ------------------------------------------------------------------------------------------------------------
# The in-memory data interface and its samplers
# ------------------------------------------------------------------------------------------------------------


def test_bad_data_gives_clear_errors(small_data) -> None:
    from virdo.data import DataError, StepData, TrainingData, TrajectoryData

    s = small_data.train_trajectories[0].steps[0]
    cloud = s.cloud.copy()
    cloud[3, 1] = np.nan
    with pytest.raises(DataError, match="cloud contains NaN"):
        StepData(0, 0, 0, cloud, s.normals, s.wrench, s.pose, s.action)
    with pytest.raises(DataError, match=r"pose must have 7 values"):
        StepData(0, 0, 0, s.cloud, s.normals, s.wrench, s.pose[:6], s.action)
    with pytest.raises(DataError, match="unit length"):
        StepData(0, 0, 0, s.cloud, s.normals, s.wrench, np.r_[s.pose[:3], 0, 0, 0, 2.0], s.action)
    steps = small_data.train_trajectories[0].steps
    with pytest.raises(DataError, match="steps must be 0, 1, 2"):
        TrajectoryData([steps[1], steps[0]])
    with pytest.raises(DataError, match="needs at least one object"):
        TrainingData([], small_data.train_trajectories, [])
    with pytest.raises(DataError, match="appears twice"):
        TrainingData(small_data.objects, small_data.train_trajectories[:1] * 2, [])


def test_step_supervision_matches_the_true_signed_distance() -> None:
    """On an undeformed step the signed distances derived from the partial cloud agree with the exact SDF."""
    from virdo.data import (
        StepData,
        SupervisionConfig,
        TrainingData,
        TrajectoryData,
        WindowSampler,
        _paddles,
        contact_index,
    )

    rng = np.random.default_rng(0)
    shape = _paddles(1, rng)[0]
    data0 = synthetic_training_data(1, 0, 0, 1, surface_points=500, off_points=500, seed=0)
    p, n = shape.surface(8000, rng)
    view = np.array([0.3, -2.0, 2.5])
    # A real partial scan: facing the scanner and unoccluded along the ray (marched against the exact SDF).
    vis = ((view - p) * n).sum(axis=1) > 0
    ray = (view - p) / np.linalg.norm(view - p, axis=1, keepdims=True)
    for t in np.geomspace(0.003, 2.0, 120):
        vis &= shape.sdf(p + t * ray) > 0
    step = StepData(0, 0, 0, p[vis], n[vis], np.zeros(6), [0.4, 0, 0.1, 0, 0, 0, 1.0], np.zeros(6), view)
    traj = TrajectoryData([step])
    data = TrainingData(data0.objects, [traj], [])
    sup = SupervisionConfig(eps_out=0.01, eps_in=0.004, ray_range=(0.02, 0.2))
    sampler = WindowSampler(data, [traj], 0, 100, 2000, 100, sup, contact_index([traj]))
    b = sampler.sample([0], rng)
    pts, sdf, mask = b.off_points[0, 0].numpy(), b.off_sdf[0, 0].numpy(), b.off_mask[0, 0].numpy()
    true = shape.sdf(pts.astype(np.float64))
    n_out, n_in, n_ray, n_uni = sup.counts(2000)
    # +eps_out outside, -eps_in inside: exact on faces; only creases (blade meets handle) differ a little.
    for part in (slice(0, n_out), slice(n_out, n_out + n_in)):
        err = np.abs(sdf[part] - true[part])
        assert np.median(err) < 1e-4 and np.quantile(err, 0.95) < 2e-3 and err.max() < 6e-3
    ray = slice(n_out + n_in, n_out + n_in + n_ray)
    assert (true[ray] > 0).all()  # free space between the surface and the scanner
    assert (sdf[ray] >= true[ray] - 2e-3).all()  # the nearest visible point bounds the distance from above
    assert np.median(sdf[ray] - true[ray]) < 0.01
    assert mask[:-n_uni].all()
    # Uniform points: line of sight carves free space (positive, bounded above by the nearest cloud point);
    # the rest (inside, in the shadow, near the cloud) stays unsupervised.
    uni = slice(n_out + n_in + n_ray, None)
    carved = mask[uni] > 0
    assert 0.3 < carved.mean() < 1.0
    # Carving errs only where the cloud has a hole (here: the crease where the handle meets the blade).
    assert (true[uni][carved] <= 0.0).mean() < 0.005 and true[uni][carved].min() > -0.05
    outside = true[uni][carved] > 0
    assert (sdf[uni][carved][outside] >= true[uni][carved][outside] - 2e-3).all()
    assert (true[uni][~carved] < 0).any()  # points inside the object are never carved
    # Unobserved points far outside the nominal shape get a lower bound, never above the true distance.
    lower = b.off_lower[0, 0].numpy()
    bounded = np.isfinite(lower)
    assert bounded.any() and not (bounded & (mask > 0)).any()
    assert (lower[bounded] > 0).all() and (lower[bounded] <= true[bounded] + 2e-3).all()
    assert np.abs(shape.sdf(b.on_points[0, 0].numpy().astype(np.float64))).max() < 1e-5
    # Without carving and shadow bounds the uniform points carry nothing (the former behaviour).
    off = dataclasses.replace(sup, carve=False, shadow=False)
    b0 = WindowSampler(data, [traj], 0, 100, 2000, 100, off, contact_index([traj])).sample([0], rng)
    assert not b0.off_mask[0, 0, uni].numpy().any() and not torch.isfinite(b0.off_lower).any()


def test_line_of_sight_without_viewpoint_uses_the_normals() -> None:
    """A flat square seen from +z: points above it are free, points below it are not (orthographic)."""
    from virdo.data import _LineOfSight

    rng = np.random.default_rng(0)
    cloud = np.c_[rng.uniform(-0.5, 0.5, (2000, 2)), np.zeros(2000)]
    normals = np.tile([0.0, 0.0, 1.0], (2000, 1))
    for view in (None, np.array([0.0, 0.0, 3.0])):
        sight = _LineOfSight(cloud, normals, view, 4.0)
        above = np.c_[rng.uniform(-0.4, 0.4, (200, 2)), rng.uniform(0.05, 0.5, 200)]
        below = above * [1, 1, -1]
        beside = np.c_[
            rng.uniform(0.7, 0.9, (200, 1)), rng.uniform(-0.4, 0.4, (200, 1)), rng.uniform(-0.5, 0.5, 200)
        ]
        assert sight.free(above, 0.02).all()
        assert not sight.free(below, 0.02).any()
        assert sight.free(beside, 0.02).mean() > 0.95


def test_configs_written_before_the_free_space_options_still_load() -> None:
    """A train_config dict of an older checkpoint (no carve/shadow/shell fields, no contact prior)."""
    old = TrainConfig.preset("tiny").to_dict()
    for k in ("carve", "carve_radius", "carve_margin", "shadow", "shadow_slack", "shell", "shell_std"):
        del old["supervision"][k]
    for k in ("local", "box_margin"):
        del old["supervision"][k]
    del old["loss"]["contact_prior_std"]
    old["weights"]["min_correction"] = 100.0
    cfg = TrainConfig.from_dict(old)
    assert cfg.weights.min_correction == 100.0 and cfg.supervision.carve
    assert cfg.loss.contact_prior_std == 0.01


def test_synthetic_ground_truth_surfaces() -> None:
    """``truth_points`` adds the full deformed surface per step and leaves everything else unchanged."""
    from scipy.spatial import cKDTree

    from virdo.data import _paddles

    plain = synthetic_training_data(1, 1, 1, 3, surface_points=500, off_points=500, cloud_points=300, seed=3)
    full = synthetic_training_data(
        1, 1, 1, 3, surface_points=500, off_points=500, cloud_points=300, seed=3, truth_points=2000
    )
    shape = _paddles(1, np.random.default_rng(3))[0]
    pairs = zip(
        plain.train_trajectories + plain.test_trajectories,
        full.train_trajectories + full.test_trajectories,
        strict=True,
    )
    for a, b in pairs:
        for sa, sb in zip(a.steps, b.steps, strict=True):
            assert sa.true_surface is None and sb.true_surface.shape == (2000, 3)
            np.testing.assert_array_equal(sa.cloud, sb.cloud)
            np.testing.assert_array_equal(sa.wrench, sb.wrench)
            # Undo the known bend: the points lie on the nominal surface.
            lift = shape.bend_per_newton * sb.wrench[2]  # the recorded F_z: 0.02 N of noise
            u = np.clip((sb.true_surface[:, 0] - shape.x0) / (shape.x1 - shape.x0), 0, None)
            back = sb.true_surface.astype(np.float64).copy()
            back[:, 2] -= lift * u**2
            assert np.quantile(np.abs(shape.sdf(back)), 0.99) < 2e-3
            # The partial cloud (2e-3 noise) lies on the true surface; the truth covers more than the cloud.
            assert np.median(cKDTree(sb.true_surface).query(sb.cloud)[0]) < 0.03
            assert (cKDTree(sb.cloud).query(sb.true_surface)[0] > 0.05).mean() > 0.2  # the unseen side
    with pytest.raises(ValueError, match="truth_points"):
        synthetic_training_data(1, 1, 0, 2, truth_points=-1)
