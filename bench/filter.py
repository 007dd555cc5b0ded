"""Benchmark of one particle-filter step (paper Alg. 1): Refine, e epochs, n particles, paper-size networks.

Run: ``python bench/filter.py [--device cpu|cuda] [--threads T] [--repeats R] [--particles 40] [--points 500]
[--epochs 10] [--no-baseline] [--chamfer]``

**Timing** (paper-size networks, ``VirdoConfig.preset("paper")``, weights as initialised -- the cost does not
depend on training; the visible cloud of a synthetic paddle, ``--points`` of it per particle and epoch; the
full L_geo of Eq. 3 including the normal-aligning term, so the SDF's input gradient and its second
derivative):

- ``baseline``: the straightforward batched PyTorch step -- ``Virdo.deformed_sdf`` on the ``(n, N, 3)``
  replicated points with ``alpha`` expanded to ``n`` (so Psi_o runs per particle), the input gradient by
  autograd with ``create_graph``, Chamfer by ``cdist``, Adam on the particles (frozen networks).
- ``engine``: :class:`virdo.filter.RefineEngine` (O's weights once per filter, D per epoch for all
  particles, hand-written ReLU SDF gradients, bf16 products where native), in ``float32`` and in the
  default ``auto`` dtype; also without the normal term. With ``--threads`` > 1 the engine splits the
  particle chunks over the threads (``RefineEngine.split_particles``, the default); ``intra-op threads``
  is the same engine with every product spread over the threads instead; ``PyTorch ops for the fused
  kernels`` is the engine without :mod:`virdo.native`'s kernels (``RefineConfig(fused_kernels=False)``;
  listed where they were built).
- ``filter step``: a whole :meth:`ParticleFilter.estimate` + :meth:`ParticleFilter.predict` (Refine plus
  weights, resampling, propagation); its breakdown is its engine's (``other`` also holds the filter's own
  work outside Refine).

Variants are interleaved over ``--repeats`` rounds (median and min of wall time, and process CPU time per
thread: on a shared machine other processes inflate the wall time; the load average is printed). The
breakdown columns: ``hyper`` (F and Psi_d, plus Psi_o in the baseline), ``sdf`` (SDF queries with the input
gradient), ``backward`` (to the particles), ``other`` (the rest of the wall time: loss terms incl. nearest
neighbours, Adam, glue), ``faults`` (minor page faults of the process, median per step).

**Chamfer** (``--chamfer``): trains the ``tiny`` preset on synthetic paddles (about a minute, ``--stage2``
epochs of stage 2), runs the
filter on the test trajectories with the 15 % bottom occlusion and reports the estimation and prediction
Chamfer x1e3 (5600 marching-cubes points vs 5600 points of the true deformed surface) for e = 0, 10 and 30
Refine epochs and the rigid-body baseline, with the time of one filter step at that size.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from machine import describe  # bench/machine.py (a script's folder is on sys.path)

from virdo import losses as L
from virdo.data import StepData, TrainingData, synthetic_training_data
from virdo.filter import (
    FilterConfig,
    NominalSDF,
    ParticleFilter,
    RefineConfig,
    RefineEngine,
)
from virdo.mesh import MeshError, surface_points
from virdo.metrics import chamfer_terms_x1e3, wrench_errors
from virdo.model import Virdo, VirdoConfig
from virdo.refine import _native_bf16, keep_freed_memory


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class _Clock:
    """Wall and process CPU time and minor page faults of a block (CUDA synchronized)."""

    def __init__(self, device: torch.device) -> None:
        self.device = device

    def __enter__(self) -> _Clock:
        _sync(self.device)
        self.f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        self.t0, self.c0 = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc: Any) -> None:
        _sync(self.device)
        self.wall = time.perf_counter() - self.t0
        self.cpu = time.process_time() - self.c0
        self.faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - self.f0


# ------------------------------------------------------------------------------------------------------------
# The straightforward batched step (the reference the engine is measured against)
# ------------------------------------------------------------------------------------------------------------


def baseline_refine(
    model: Virdo,
    alpha: torch.Tensor,
    particles: torch.Tensor,
    f: torch.Tensor,
    p: torch.Tensor,
    cloud: torch.Tensor,
    normals: torch.Tensor,
    nominal: torch.Tensor,
    cfg: RefineConfig,
    rng: np.random.Generator,
    device: torch.device,
) -> dict[str, float]:
    """Refine by the model's public API and autograd; returns seconds per part (synchronized)."""
    n = particles.shape[0]
    w = cfg.weights
    c = particles.clone().requires_grad_(True)
    opt = torch.optim.Adam([c], lr=cfg.lr)
    a = alpha[None].expand(n, -1)
    nom = nominal[None].expand(n, -1, -1)
    parts = dict.fromkeys(("hyper", "sdf", "backward", "other"), 0.0)

    def mark() -> float:
        _sync(device)
        return time.perf_counter()

    for _ in range(cfg.epochs):
        k = torch.from_numpy(rng.choice(cloud.shape[0], cfg.points, replace=False)).to(device)
        x, nrm = cloud[k][None].expand(n, -1, -1), normals[k][None].expand(n, -1, -1)
        t0 = mark()
        z = model.force_code(f[None].expand(n, 6), c, p[None].expand(n, -1))
        op = model.object_params(a)
        dp = model.deform_params(a, z)
        t1 = mark()
        s, dx, g = L._with_input_gradient(lambda q, z=z, op=op, dp=dp: model.deformed_sdf(q, a, z, op, dp), x)
        t2 = mark()
        loss = (
            w.sdf_regression * L.clamped_sdf_error(s, torch.zeros_like(s), cfg.loss.delta)
            + w.min_correction * L.minimum_correction(dx)
            + w.correspondence * L.chamfer_distance(x + dx, nom, "one_sided")
            + w.normal_aligning * L.normal_alignment(g, nrm)
        ).sum()
        t3 = mark()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        t4 = mark()
        opt.step()
        t5 = mark()
        parts["hyper"] += t1 - t0
        parts["sdf"] += t2 - t1
        parts["backward"] += t4 - t3
        parts["other"] += (t3 - t2) + (t5 - t4)
    return parts


# ------------------------------------------------------------------------------------------------------------
# Timing
# ------------------------------------------------------------------------------------------------------------


def _paper_model(device: torch.device) -> Virdo:
    torch.manual_seed(0)
    model = Virdo(VirdoConfig.preset("paper", num_objects=4, num_contact_latents=16), device=device).eval()
    for q in model.parameters():
        q.requires_grad_(False)
    return model


def _fast_label(fast: RefineConfig) -> str:
    """``RefineConfig.fast()``'s settings in a few words."""
    we = "evaluated only" if fast.warm_epochs == 0 else f"{fast.warm_epochs} epochs"
    xe = fast.explorer_epochs if fast.explorer_epochs is not None else fast.epochs
    return f"grid, warm: {we}, explorers: {min(xe, fast.epochs)}"


def bench_step(args: argparse.Namespace, device: torch.device) -> None:
    data = synthetic_training_data(
        1, 1, 0, 4, surface_points=4000, off_points=2000, cloud_points=3000, seed=0
    )
    traj = data.train_trajectories[0]
    step, step2 = traj.steps[1], traj.steps[2]
    model = _paper_model(device)
    alpha = model.object_code(0).detach()
    nominal = data.objects[0].points
    n, lc = args.particles, model.cfg.contact_dim
    rng = np.random.default_rng(0)
    c0 = torch.from_numpy(rng.normal(0, 0.01, (n, lc)).astype(np.float32)).to(device)
    rcfg = RefineConfig(epochs=args.epochs, points=args.points)
    fast = RefineConfig.fast(epochs=args.epochs, points=args.points, object_grid=args.grid)
    cloud_t = torch.from_numpy(step.cloud).to(device)
    normals_t = torch.from_numpy(step.normals).to(device)
    f_t, p_t = torch.from_numpy(step.wrench).to(device), torch.from_numpy(step.pose).to(device)
    nominal_t = torch.from_numpy(
        nominal[rng.choice(nominal.shape[0], rcfg.nominal_points, replace=False)]
    ).to(device)
    auto = "bfloat16" if _native_bf16(device) else "float32"
    variants: dict[str, Any] = {}
    if args.baseline:
        variants["baseline (float32, autograd)"] = "baseline"
    variants["engine float32"] = RefineEngine(model, alpha, nominal, replace(rcfg, dtype="float32"), rng)
    if auto != "float32":
        variants[f"engine {auto}"] = RefineEngine(model, alpha, nominal, replace(rcfg, dtype=auto), rng)
        if torch.get_num_threads() > 1 and device.type == "cpu":
            intra = RefineEngine(model, alpha, nominal, replace(rcfg, dtype=auto), rng)
            intra.split_particles = False
            variants[f"engine {auto}, intra-op threads"] = intra
        if device.type == "cpu":
            plain = RefineEngine(model, alpha, nominal, replace(rcfg, dtype=auto, fused_kernels=False), rng)
            if plain.obj.kernels is None and variants[f"engine {auto}"].obj.kernels is not None:
                variants[f"engine {auto}, PyTorch ops for the fused kernels"] = plain
        variants[f"engine {auto}, no normal term"] = RefineEngine(
            model, alpha, nominal, replace(rcfg, dtype=auto, normal_term=False), rng
        )
    t0 = time.perf_counter()
    gridded = RefineEngine(model, alpha, nominal, replace(rcfg, dtype=auto, object_grid=args.grid), rng)
    table = gridded.obj.table
    grid_build = time.perf_counter() - t0
    variants[f"engine {auto}, O from the {args.grid}^3 grid"] = gridded
    if auto != "float32":  # the bf16 products against float32: the same loss on the same points
        e0 = replace(rcfg, epochs=0)
        l32 = RefineEngine(model, alpha, nominal, replace(e0, dtype="float32"), np.random.default_rng(5))
        l16 = RefineEngine(model, alpha, nominal, replace(e0, dtype=auto), np.random.default_rng(5))
        a32 = l32.refine(c0, step.wrench, step.pose, step.cloud, step.normals).loss
        a16 = l16.refine(c0, step.wrench, step.pose, step.cloud, step.normals).loss
        print(
            f"L_geo per particle, {auto} vs float32: "
            f"max relative difference {((a16 - a32).abs() / a32).max():.2e}"
        )
    e0 = replace(rcfg, epochs=0, dtype=auto)
    ex = RefineEngine(model, alpha, nominal, e0, np.random.default_rng(5))
    gr = RefineEngine(model, alpha, nominal, replace(e0, object_grid=args.grid), np.random.default_rng(5))
    lx = ex.refine(c0, step.wrench, step.pose, step.cloud, step.normals).loss
    lg = gr.refine(c0, step.wrench, step.pose, step.cloud, step.normals).loss
    print(
        f"L_geo per particle, O from the {args.grid}^3 grid vs the network: max relative difference "
        f"{((lg - lx).abs() / lx).max():.2e}; grid built near the nominal surface in {grid_build:.1f} s "
        f"({table.built} bricks of 8^3 cells, {table.memory_bytes / 1e6:.0f} MB; once per object and model)"
    )
    variants[f"filter step (engine {auto})"] = ParticleFilter(
        model, alpha, nominal, FilterConfig(particles=n, refine=rcfg), seed=0
    )
    variants[f"filter step, fast ({_fast_label(fast)})"] = ParticleFilter(
        model, alpha, nominal, FilterConfig(particles=n, refine=replace(fast, dtype=auto)), seed=0
    )

    def run(v: Any) -> dict[str, float]:
        """One timed step of variant ``v``: its wall and CPU seconds, page faults and breakdown. A filter
        runs step t = 1 (after an untimed t = 0, so its propagated particles are warm)."""
        if v == "baseline":
            with _Clock(device) as clk:
                pr = baseline_refine(
                    model, alpha, c0, f_t, p_t, cloud_t, normals_t, nominal_t, rcfg, rng, device
                )
            return {"wall": clk.wall, "cpu": clk.cpu, "faults": clk.faults, **pr}
        eng = v.engine if isinstance(v, ParticleFilter) else v
        if isinstance(v, ParticleFilter):
            v.reset()
            v.estimate(step)
            v.predict(step2.action, next_pose=step2.pose)
        before = dict(eng.timings)
        with _Clock(device) as clk:
            if isinstance(v, ParticleFilter):
                v.estimate(step2)
                v.predict(traj.steps[3].action, next_pose=traj.steps[3].pose)
            else:
                v.refine(c0, step.wrench, step.pose, step.cloud, step.normals)
        d = {k: eng.timings[k] - before[k] for k in eng.timings}
        main = d["hyper"] + d["sdf"] + d["backward_sdf"] + d["backward_hyper"]
        return {
            "wall": clk.wall,
            "cpu": clk.cpu,
            "faults": clk.faults,
            "epochs": eng.last_particle_epochs / n,
            "hyper": d["hyper"],
            "sdf": d["sdf"],
            "backward": d["backward_sdf"] + d["backward_hyper"],
            "other": clk.wall - main,  # loss terms, Adam (and the filter's own work)
        }

    for v in variants.values():  # warm-up (allocator, oneDNN kernels, the grid's lazily built bricks)
        run(v)
    got: dict[str, dict[str, list[float]]] = {k: {} for k in variants}
    load0 = os.getloadavg()
    for _ in range(args.repeats):
        for name, v in variants.items():
            for k, val in run(v).items():
                got[name].setdefault(k, []).append(val)
    load1 = os.getloadavg()
    threads = torch.get_num_threads()
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {threads} threads"
    print(
        f"one filter step at paper sizes on {where}: n = {n} particles, e = {args.epochs} epochs, "
        f"{args.points} cloud points per particle, full L_geo (normal term included); "
        f"median (min) of {args.repeats}; load average {load0[0]:.1f} -> {load1[0]:.1f}"
    )
    print(
        f"  {'variant':62s} {'wall s':>15s} {'cpu s/thread':>12s} {'epochs':>6s} "
        f"{'hyper':>7s} {'sdf':>7s} {'backward':>8s} {'other':>7s} {'faults':>7s}"
    )
    base = statistics.median(got[next(iter(variants))]["wall"])
    for name in variants:
        g = got[name]
        w_med, w_min = statistics.median(g["wall"]), min(g["wall"])
        cpu = statistics.median(g["cpu"]) / (threads if device.type == "cpu" else 1)
        ep = f"{statistics.median(g['epochs']):6.2f}" if "epochs" in g else f"{args.epochs:6d}"
        br = "".join(
            f" {statistics.median(g[k]):{8 if k == 'backward' else 7}.3f}"
            for k in ("hyper", "sdf", "backward", "other")
            if k in g
        )
        br += f" {int(statistics.median(g['faults'])):7d}"
        speed = f"  x{base / w_med:.1f}" if args.baseline and name != next(iter(variants)) else ""
        print(f"  {name:62s} {w_med:7.3f} ({w_min:5.3f}) {cpu:12.3f} {ep} {br}{speed}")
    print(
        "  epochs: mean Refine passes per particle (a filter's warm particles run fewer, or only the last "
        "epoch's forward: RefineConfig.warm_epochs; its explorers RefineConfig.explorer_epochs); the filter "
        "rows time step t = 1"
    )
    print("  goal: <= 1.0 s per filter step on a 2-core AVX2 CPU (the paper: 0.7 s on an A6000)")


# ------------------------------------------------------------------------------------------------------------
# Chamfer within the budget (synthetic paddles, tiny preset)
# ------------------------------------------------------------------------------------------------------------


def _synthetic_truth(num_objects: int, seed: int) -> Any:
    """Ground-truth deformed surfaces of ``synthetic_training_data(num_objects, ..., seed=seed)``.

    The synthetic data has no ground-truth channel yet; this rebuilds the same paddles (``_paddles`` is the
    first draw of the generator's RNG) and bends a dense surface sample by the step's press force (the
    synthetic bend is ``bend_per_newton * F_z``; the recorded F_z carries 0.02 N of noise, i.e. 3e-4 of tip
    lift at most).
    """
    from virdo.data import _paddles

    shapes = _paddles(num_objects, np.random.default_rng(seed))

    def truth(step: StepData, n: int = 5600) -> np.ndarray:
        sh = shapes[step.object_index]
        rng = np.random.default_rng(1000 + step.step)
        p, nn = sh.surface(n, rng)
        q, _ = sh.bend(p, nn, sh.bend_per_newton * float(step.wrench[2]))
        return q

    return truth


def _visible(step: StepData, fraction: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """The paper's test occlusion on the paddles: the bottom 15 % of the tool's length (blade tip, +x)."""
    from rig.processing import bottom_band_mask

    mask = bottom_band_mask(step.cloud, fraction, axis=(-1.0, 0.0, 0.0))
    return step.cloud[~mask], step.normals[~mask]


def bench_chamfer(args: argparse.Namespace, device: torch.device) -> None:
    from virdo.train import TrainConfig, load_run, train

    seed = 0
    data: TrainingData = synthetic_training_data(2, 6, 2, 8, cloud_points=1500, seed=seed)
    truth = _synthetic_truth(2, seed)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        cfg = TrainConfig.preset(
            "tiny", {"progress": False, "plot": False, "stage2": {"epochs": args.stage2}}
        )
        train(data, cfg, Path(tmp) / "run", device)
        model, _ = load_run(Path(tmp) / "run", device)
        train_s = time.perf_counter() - t0

    def cd(sdf: Any, gt: np.ndarray) -> tuple[float, float]:
        """(CD x1e3, its truth -> reconstruction term)."""
        try:
            pts = surface_points(sdf, 5600, args.resolution, rng=np.random.default_rng(0), device=device)
        except MeshError:
            return float("nan"), float("nan")
        ab, ba = chamfer_terms_x1e3(pts, gt)
        return ab + ba, ba

    def fmt(values: list[tuple[float, float]]) -> str:
        v = np.asarray(values)
        return (
            f"{np.nanmean(v[:, 0]):7.3f} ({np.nanstd(v[:, 0]):.3f}; truth->recon {np.nanmean(v[:, 1]):.3f})"
        )

    print(
        f"Chamfer x1e3 on synthetic paddles (tiny preset trained {train_s:.0f} s, "
        f"{len(data.test_trajectories)} test trajectories x {len(data.test_trajectories[0])} steps, "
        "15 % occlusion, marching cubes "
        f"{args.resolution}^3, 5600 vs 5600 points):"
    )
    rigid = []
    for tr in data.test_trajectories:
        alpha = model.object_code(tr.object_index).detach()
        rigid += [cd(NominalSDF(model, alpha), truth(s)) for s in tr.steps]
    print(f"  rigid body (nominal shape)               est {fmt(rigid)}")
    est_of: dict[str, float] = {}
    for label, rc in _chamfer_variants(args):
        fcfg = FilterConfig(particles=args.particles, refine=rc)
        est, pred, wr, secs = [], [], [], []
        for tr in data.test_trajectories:
            pf = ParticleFilter(model, tr.object_index, data.objects[tr.object_index].points, fcfg, seed=0)
            t0 = time.perf_counter()
            out = pf.run(tr, _visible)
            secs.append((time.perf_counter() - t0) / len(tr))
            for t, st in enumerate(out):
                est.append(cd(st.estimate.sdf, truth(tr.steps[t])))
                if st.prediction is not None:
                    pred.append(cd(st.prediction.sdf, truth(tr.steps[t + 1])))
                    wr.append((st.prediction.wrench.cpu().numpy(), tr.steps[t + 1].wrench))
        we = wrench_errors(np.stack([a for a, _ in wr]), np.stack([b for _, b in wr]))
        est_of[label] = float(np.nanmean(np.asarray(est)[:, 0]))
        print(
            f"  filter, {label:56s}est {fmt(est)}  pred {fmt(pred)}  "
            f"wrench pred {we.wrench_norm_mean:.3f}  ({np.mean(secs):.3f} s/step)"
        )
    _fast_vs_exact(est_of, args)


def _chamfer_variants(args: argparse.Namespace) -> list[tuple[str, RefineConfig]]:
    """The Refine settings the Chamfer checks compare: e = 0, the exact step, the fast one, e = 3e."""
    fast = RefineConfig.fast(epochs=args.epochs, points=args.points, object_grid=args.grid)
    return [
        ("e = 0 epochs", RefineConfig(epochs=0, points=args.points)),
        (f"e = {args.epochs} epochs (exact)", RefineConfig(epochs=args.epochs, points=args.points)),
        (f"e = {args.epochs}, fast ({_fast_label(fast)})", fast),
        (f"e = {3 * args.epochs} epochs", RefineConfig(epochs=3 * args.epochs, points=args.points)),
    ]


def _fast_vs_exact(est_of: dict[str, float], args: argparse.Namespace) -> None:
    labels = [label for label, _ in _chamfer_variants(args)]
    exact, fast = est_of[labels[1]], est_of[labels[2]]
    rel = (fast - exact) / exact
    verdict = "within" if abs(rel) <= 0.02 else "OUTSIDE"
    print(f"  fast vs exact estimation Chamfer: {rel:+.2%} ({verdict} the 2 % goal)")


def bench_recorded(args: argparse.Namespace, device: torch.device) -> None:
    """The Chamfer check on recorded trajectories with a trained run (``--recorded RUN DATA``): the test
    split as ``rig eval`` reads it (its occlusion), estimation Chamfer of each Refine setting and the rigid
    nominal shape beside them."""
    from virdo.dataset import read_split
    from virdo.evaluate import EvalConfig, _visible, latent_std, load_trajectories
    from virdo.train import load_run

    run, recordings = Path(args.recorded[0]), Path(args.recorded[1])
    model, ckpt = load_run(run, device)
    ecfg = EvalConfig(max_trajectories=args.max_trajectories, train_trajectories=0)
    objects, trajs = load_trajectories(
        recordings, list(ckpt["object_ids"]), read_split(run), ecfg, lambda _: None
    )
    trajs = [t for t in trajs if t.split == "test"]
    if not trajs:
        raise SystemExit(f"--recorded: {recordings} has no test trajectories for {run}")
    base = ecfg.filter_config(latent_std(model))

    def cd(sdf: Any, gt: np.ndarray) -> float:
        try:
            pts = surface_points(
                sdf, 5600, args.recorded_resolution, rng=np.random.default_rng(0), device=device
            )
        except MeshError:
            return float("nan")
        ab, ba = chamfer_terms_x1e3(pts, gt)
        return ab + ba

    print(
        f"Chamfer x1e3 on recorded test trajectories ({run.name} on {recordings.name}: {len(trajs)} "
        f"trajectories, {sum(len(t.steps) for t in trajs)} steps, {ecfg.occlusion:.0%} occlusion, marching "
        f"cubes {args.recorded_resolution}^3):"
    )
    rigid = [
        cd(
            NominalSDF(model, model.object_code(objects[tr.object_id].model_index).detach()),
            tr.truth[t].surface,
        )
        for tr in trajs
        for t in range(len(tr.steps))
    ]
    print(f"  rigid body (nominal shape)               est {np.nanmean(rigid):7.4f}")
    est_of: dict[str, float] = {}
    for label, rc in _chamfer_variants(args):
        fcfg = replace(base, refine=replace(rc, lr=base.refine.lr))
        est, secs, epochs = [], [], []
        for tr in trajs:
            obj = objects[tr.object_id]
            alpha = model.object_code(obj.model_index).detach()
            pf = ParticleFilter(model, alpha, obj.points, fcfg, seed=0)
            vis = _visible(tr, obj, ecfg)
            for t, s in enumerate(tr.steps):
                t0 = time.perf_counter()
                e = pf.estimate(s, cloud=vis[t][0], normals=vis[t][1])
                if t + 1 < len(tr.steps):
                    pf.predict(tr.steps[t + 1].action, next_pose=tr.steps[t + 1].pose)
                secs.append(time.perf_counter() - t0)
                epochs.append(pf.engine.last_particle_epochs / fcfg.particles)
                est.append(cd(e.sdf, tr.truth[t].surface))
        est_of[label] = float(np.nanmean(est))
        print(
            f"  filter, {label:56s}est {np.nanmean(est):7.4f} ({np.nanstd(est):.3f})  "
            f"{np.mean(secs):.3f} s/step, {np.mean(epochs):.2f} epochs per particle"
        )
    _fast_vs_exact(est_of, args)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--repeats", type=int, default=5, help="timed rounds (default 5)")
    ap.add_argument("--particles", type=int, default=40)
    ap.add_argument("--points", type=int, default=500, help="visible-cloud points per particle (default 500)")
    ap.add_argument("--epochs", type=int, default=10, help="Refine epochs e (default 10)")
    ap.add_argument("--no-baseline", dest="baseline", action="store_false", help="skip the baseline")
    ap.add_argument("--no-timing", dest="timing", action="store_false", help="skip the paper-size timing")
    ap.add_argument("--chamfer", action="store_true", help="also the synthetic Chamfer run (tiny preset)")
    ap.add_argument("--stage2", type=int, default=30, help="stage-2 epochs of the tiny model (--chamfer)")
    ap.add_argument("--resolution", type=int, default=96, help="marching-cubes grid for --chamfer")
    ap.add_argument("--grid", type=int, default=256, help="cells per axis of the fast step's O grid")
    ap.add_argument(
        "--recorded",
        nargs=2,
        metavar=("RUN", "DATA"),
        help="also the Chamfer check on recorded test trajectories with a trained run (rig train's folder)",
    )
    ap.add_argument("--max-trajectories", type=int, default=1, help="per object, for --recorded (default 1)")
    ap.add_argument(
        "--recorded-resolution",
        type=int,
        default=128,
        help="marching-cubes grid for --recorded (default 128; a thin blade needs >= 128, rig eval uses 256)",
    )
    args = ap.parse_args()
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: CUDA is not available on this machine")
    if args.threads:
        torch.set_num_threads(args.threads)
    keep_freed_memory()  # the allocator setting an application running Refine makes (virdo.refine)
    print(describe())
    if device.type == "cpu":
        from virdo.native import build_flags, kernels

        how = "built with " + " ".join(build_flags()) if kernels() is not None else "none (PyTorch ops)"
        print(f"fused Refine kernels: {how}")
    if args.timing:
        bench_step(args, device)
    if args.chamfer:
        bench_chamfer(args, device)
    if args.recorded:
        bench_recorded(args, device)


if __name__ == "__main__":
    main()
