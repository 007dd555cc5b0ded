"""Benchmark of VIRDO++ training: query points per second (forward + backward + Adam step) at paper sizes.

Run: ``python bench/train.py [--preset cpu,paper] [--device cpu|cuda] [--stage 1|2|both] [--batch B]
[--repeats N] [--threads T]``: steps per second and query points per second of each preset at its own sizes
(networks, points per step, horizon, batch; the paper preset with batch 1 on CPU).

- Stage 1 step: ``B`` objects x (2000 on-surface + 20000 off-surface) points through O (3->256->256->256->1)
  with weights generated per object by Psi_o, L_nominal with the SDF-gradient normal term (double backward).
- Stage 2 step: ``B`` windows x (w + 1 = 4) steps x 22000 points through D (3->256->256->3) and O, the full
  L_tot (Eq. 2-3), with F and A rolled over the horizon.

The figure is the median over ``--repeats`` timed steps after two warm-up steps; batches are drawn before
timing (the sampler's own cost is printed separately). Default batch: 1 on CPU (paper-size activations of
a 4-window stage-2 batch need several GB), 4 (the ``paper`` preset) on CUDA.

``--synthetic-chamfer`` also pretrains the tiny preset on synthetic shapes and prints the per-object nominal
Chamfer x1e3 through :func:`nominal_chamfer_report`; ``--sim-nominal DIR`` does the same on the nominal scans
recorded in ``DIR`` (``rig collect --protocol nominal_scan``), read through the recordings -> dataset path
(:mod:`virdo.dataset`) that ``rig train`` uses.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from machine import describe  # bench/machine.py

from virdo.data import NominalSampler, TrainingData, WindowSampler, contact_index, synthetic_training_data
from virdo.losses import chamfer_distance, dynamics_loss, nominal_loss
from virdo.model import Virdo, zero_level_points
from virdo.train import TrainConfig, make_adam, train


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bench_stage(
    stage: int,
    device: torch.device,
    batch: int,
    repeats: int,
    horizon: int | None = None,
    preset: str = "paper",
) -> dict[str, float]:
    """Median seconds and query points per second of one training step of ``stage`` at ``preset``'s sizes
    (networks, points per step, horizon; ``horizon`` overrides the preset's)."""
    cfg = TrainConfig.preset(preset)
    if horizon is not None:
        cfg = cfg.with_overrides({"horizon": horizon})
    horizon = cfg.horizon
    data = synthetic_training_data(
        4, 2, 0, horizon + 2, surface_points=4000, off_points=25000, cloud_points=3000, seed=0
    )
    rows = contact_index(data.train_trajectories)
    torch.manual_seed(0)
    model = Virdo(replace(cfg.model, num_objects=4, num_contact_latents=len(rows)), device=device)
    model.set_input_statistics(**data.input_statistics())
    model.set_stage(stage)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = make_adam(params, 1e-4)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    if stage == 1:
        sampler = NominalSampler(data.objects, cfg.n_on, cfg.n_off)
        batches = [sampler.sample([i % 4 for i in range(batch)], rng) for _ in range(repeats + 2)]
    else:
        sampler = WindowSampler(
            data, data.train_trajectories, horizon, cfg.n_on, cfg.n_off, cfg.n_nominal, cfg.supervision, rows
        )
        batches = [sampler.sample([i % len(sampler) for i in range(batch)], rng) for _ in range(repeats + 2)]
    sample_s = (time.perf_counter() - t0) / len(batches)
    batches = [b.to(device) for b in batches]
    loss_fn = nominal_loss if stage == 1 else dynamics_loss
    times = []
    for i, b in enumerate(batches):
        _sync(device)
        t = time.perf_counter()
        terms = loss_fn(model, b, cfg.weights, cfg.loss)
        opt.zero_grad(set_to_none=True)
        terms["total"].backward()
        opt.step()
        _sync(device)
        if i >= 2:
            times.append(time.perf_counter() - t)
    med = statistics.median(times)
    n_points = batches[0].num_points
    out = {"seconds": med, "points": n_points, "points_per_s": n_points / med, "sample_s": sample_s}
    if device.type == "cuda":
        out["peak_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
    return out


def nominal_chamfer_x1e3(
    model: Virdo, data: TrainingData, device: torch.device | str, n_points: int = 5600, seed: int = 0
) -> dict[str, float]:
    """Per-object nominal Chamfer distance x1e3 of a pretrained model against ``data.objects``.

    Definition: ``n_points`` points on the model's zero level set (:func:`virdo.model.zero_level_points`) and
    ``n_points`` of the object's nominal surface points (with replacement if it has fewer); symmetric Chamfer
    with squared distances in normalized units (mean nearest-neighbour squared distance each way, summed),
    times 1e3 -- the paper's "CD (x1e3)" on 5600 points.
    """
    g = torch.Generator(device=device).manual_seed(seed)
    rng = np.random.default_rng(seed)
    out = {}
    model.eval()
    for i, obj in enumerate(data.objects):
        alpha = model.object_code(torch.tensor([i], device=device))
        pts = zero_level_points(
            lambda x, a=alpha: model.object_sdf(x[None], a)[0], n_points, generator=g, device=device
        )
        k = rng.choice(obj.points.shape[0], n_points, replace=obj.points.shape[0] < n_points)
        truth = torch.from_numpy(obj.points[k]).to(device)
        out[obj.object_id] = 1e3 * chamfer_distance(pts[None], truth[None], "symmetric").item()
    return out


def nominal_chamfer_report(
    data: TrainingData,
    device: torch.device | str,
    cfg: TrainConfig | None = None,
    run_dir: Path | None = None,
    n_points: int = 5600,
) -> dict[str, float]:
    """Stage 1 only on ``data`` (``cfg`` default: the ``paper`` preset), then print and return the per-object
    nominal Chamfer x1e3 (:func:`nominal_chamfer_x1e3`). ``run_dir`` default: a temporary folder."""
    cfg = (cfg or TrainConfig.preset("paper")).with_overrides({"stage2": {"epochs": 0}})
    with tempfile.TemporaryDirectory() as tmp:
        res = train(data, cfg, Path(run_dir) if run_dir else Path(tmp) / "run", device)
        cds = nominal_chamfer_x1e3(res.model, data, device, n_points)
    print(f"nominal Chamfer x1e3 after stage 1 ({res.global_step} steps), {n_points} points:")
    for name, cd in cds.items():
        print(f"  {name:20s} {cd:8.3f}")
    print(f"  {'mean':20s} {np.mean(list(cds.values())):8.3f}")
    return cds


def sim_nominal_data(root: Path) -> TrainingData:
    """Normalized nominal shapes with signed-distance samples of the nominal_scan sessions in ``root``."""
    from virdo.data import ObjectData
    from virdo.dataset import find_sessions, load_nominal, signed_distance_samples

    rng = np.random.default_rng(0)
    objects = []
    for s in find_sessions(root):
        if s.protocol == "nominal_scan" and s.episodes and s.object_id not in [o.object_id for o in objects]:
            p, n, scale, offset = load_nominal(s.episodes[0])
            p = (p - offset) * scale
            off, sdf = signed_distance_samples(p, n, rng, 20000, 10000, 0.02)
            objects.append(ObjectData(s.object_id, p, n, off, sdf))
    if not objects:
        raise SystemExit(
            f"{root}: no nominal_scan sessions; record them with rig collect --protocol nominal_scan"
        )
    return TrainingData(sorted(objects, key=lambda o: o.object_id), [], [])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    ap.add_argument("--stage", default="both", choices=["1", "2", "both"])
    ap.add_argument(
        "--preset",
        default="cpu,paper",
        help="comma-separated training presets to measure (default cpu,paper; also tiny)",
    )
    ap.add_argument(
        "--batch", type=int, default=None, help="objects / windows per step (default: the preset's)"
    )
    ap.add_argument("--horizon", type=int, default=None, help="w of Eq. 2 (default: the preset's)")
    ap.add_argument("--repeats", type=int, default=5, help="timed steps per stage (default 5)")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--synthetic-chamfer", action="store_true", help="also run nominal_chamfer_report (tiny)")
    ap.add_argument(
        "--sim-nominal",
        type=Path,
        default=None,
        help="a recordings folder with nominal_scan sessions (e.g. of the 6 sim spatulas): stage 1 on them, "
        "then their nominal Chamfer x1e3",
    )
    ap.add_argument(
        "--chamfer-preset", default="tiny", help="training preset for the Chamfer runs (tiny/cpu/paper)"
    )
    args = ap.parse_args()
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: CUDA is not available on this machine")
    if args.threads:
        torch.set_num_threads(args.threads)
    print(describe())
    for preset in [p.strip() for p in args.preset.split(",") if p.strip()]:
        cfg = TrainConfig.preset(preset)
        horizon = cfg.horizon if args.horizon is None else args.horizon
        for stage in (1, 2) if args.stage == "both" else (int(args.stage),):
            sc = cfg.stage1 if stage == 1 else cfg.stage2
            batch = args.batch or sc.batch_size
            if device.type == "cpu" and preset == "paper" and args.batch is None:
                batch = 1  # paper-size activations of a 4-window batch need several GB
            r = bench_stage(stage, device, batch, args.repeats, horizon, preset)
            per = cfg.n_on + cfg.n_off
            what = (
                f"{batch} objects x {per}" if stage == 1 else f"{batch} windows x {horizon + 1} steps x {per}"
            )
            extra = f", peak {r['peak_gib']:.1f} GiB" if "peak_gib" in r else ""
            print(
                f"  {preset:5s} stage {stage}: {r['seconds'] * 1e3:8.1f} ms/step = {1 / r['seconds']:6.2f} "
                f"steps/s for {r['points']:,} query points ({what}) -> {r['points_per_s'] / 1e3:7.1f} k "
                f"points/s (fwd+bwd+Adam){extra}; batch sampling {r['sample_s'] * 1e3:.1f} ms",
                flush=True,
            )
    if args.sim_nominal is not None:
        data = sim_nominal_data(args.sim_nominal)
        print(f"sim nominal scans from {args.sim_nominal}: {', '.join(data.object_ids)}")
        nominal_chamfer_report(data, device, TrainConfig.preset(args.chamfer_preset, {"progress": False}))
    if args.synthetic_chamfer:
        data = synthetic_training_data(4, 0, 0, 1, surface_points=6000, off_points=20000, seed=0)
        nominal_chamfer_report(data, device, TrainConfig.preset("tiny", {"progress": False, "plot": False}))


if __name__ == "__main__":
    main()
