"""Particle filter: weights and resampling, the hand-written batched SDF gradient, Refine, the filter loop,
pose composition, object-code inference."""

from __future__ import annotations

import itertools
import platform
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from protocols.base import apply_action as protocol_apply_action
from tests.support import frozen_tiny_model
from virdo import losses as virdo_losses
from virdo.data import NominalSampler, synthetic_training_data
from virdo.filter import (
    DeformedSDF,
    FilterConfig,
    FilterError,
    NominalSDF,
    ObjectCodeResult,
    ParticleFilter,
    RefineConfig,
    RefineEngine,
    apply_action,
    infer_object_code,
    particle_weights,
    refine,
    resample,
)
from virdo.losses import LossOptions, LossWeights, nominal_loss
from virdo.model import Virdo, VirdoConfig
from virdo.refine import _native_bf16, _NearestNominal, _PackedLinear, _sdf_backward, _sdf_forward
from virdo.train import TrainConfig, load_run, train


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


SMALL = {
    "model": {"object_hidden": [24, 24, 24], "deform_hidden": [16, 16], "hyper_hidden": 8},
    "stage1": {"epochs": 4, "batch_size": 2, "passes_per_epoch": 10, "lr": 2e-3},
    "stage2": {"epochs": 3, "batch_size": 2},
    "n_on": 128,
    "n_off": 384,
    "n_nominal": 128,
    "horizon": 1,
    "progress": False,
    "plot": False,
}


@pytest.fixture(scope="module")
def data():
    return synthetic_training_data(2, 2, 1, 4, surface_points=800, off_points=1600, cloud_points=200, seed=5)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory, data) -> Virdo:
    run = Path(tmp_path_factory.mktemp("filter")) / "run"
    train(data, TrainConfig.preset("tiny", SMALL), run, "cpu")
    model, _ = load_run(run, "cpu")
    return model


# ------------------------------------------------------------------------------------------------------------
# Weights and resampling
# ------------------------------------------------------------------------------------------------------------


def test_weights_are_exp_of_minus_gamma_wrench_error() -> None:
    f = torch.tensor([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
    pred = f[None].repeat(4, 1)
    pred[1, 0] += 1.0
    pred[2, :3] += torch.tensor([3.0, 4.0, 0.0])  # error 5
    pred[3] += 0.5  # error 0.5 * sqrt(6)
    w = particle_weights(pred, f, gamma=0.7)
    err = torch.tensor([0.0, 1.0, 5.0, 0.5 * 6**0.5])
    expected = torch.exp(-0.7 * err)
    assert torch.allclose(w, expected / expected.sum())
    assert w.sum().item() == pytest.approx(1.0)
    assert torch.argmax(w).item() == 0
    assert torch.allclose(particle_weights(None, f, 0.7, n=5), torch.full((5,), 0.2))
    big = particle_weights(pred + 1e4, f, gamma=0.7)  # huge errors: still finite, still normalized
    assert torch.isfinite(big).all() and big.sum().item() == pytest.approx(1.0)
    with pytest.raises(FilterError):
        particle_weights(None, f, 0.7)


def test_resampling_keeps_the_count_and_prefers_low_wrench_error() -> None:
    n, lc = 40, 6
    rng = np.random.default_rng(0)
    particles = torch.arange(n, dtype=torch.float32)[:, None].repeat(1, lc)  # particle i is all i
    f = torch.zeros(6)
    err = torch.linspace(0.0, 20.0, n)  # particle 0 predicts best, 39 worst
    pred = torch.zeros(n, 6)
    pred[:, 0] = err
    w = particle_weights(pred, f, gamma=0.7)
    counts = np.zeros(n)
    for _ in range(50):
        out, src = resample(particles, w, explore=0.25, prior_std=0.01, rng=rng)
        assert out.shape == (n, lc) and src.shape == (n,)
        assert (src == -1).sum().item() == 10  # round(0.25 * 40) explorers, drawn from the prior
        assert out[:10].abs().max().item() < 0.1
        kept = src[src >= 0].numpy()
        assert torch.equal(out[10:], particles[torch.from_numpy(kept)])
        counts += np.bincount(kept, minlength=n)
    assert counts[:5].sum() > 0.8 * counts.sum()  # the exploitation draws concentrate on low errors
    assert counts[n // 2 :].sum() < 0.005 * counts.sum()  # relative weight <= exp(-0.7 * 10)
    out, src = resample(particles, w, explore=0.0, prior_std=0.01, rng=rng)
    assert (src >= 0).all() and out.shape == (n, lc)
    out, src = resample(particles, w, explore=1.0, prior_std=0.01, rng=rng)
    assert (src == -1).all()
    with pytest.raises(FilterError, match="weights"):
        resample(particles, torch.zeros(n), 0.25, 0.01, rng)


# ------------------------------------------------------------------------------------------------------------
# The batched SDF and its hand-written gradient
# ------------------------------------------------------------------------------------------------------------


def _autograd_reference(model: Virdo, alpha: torch.Tensor, c: torch.Tensor, f, p, pts):
    n = c.shape[0]
    a = alpha[None].expand(n, -1)
    op = {k: v.expand(n, *v.shape[1:]) for k, v in model.object_params(alpha[None]).items()}
    z = model.force_code(f[None].expand(n, 6), c, p[None].expand(n, -1))
    dp = model.deform_params(a, z)
    return virdo_losses._with_input_gradient(
        lambda q: model.deformed_sdf(q, a, z, op, dp), pts[None].expand(n, -1, -1)
    )


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_engine_sdf_and_gradients_match_autograd_double_backward(dtype: str) -> None:
    if dtype == "bfloat16" and not _native_bf16(torch.device("cpu")):
        pytest.skip("no native bfloat16 on this CPU")
    model = frozen_tiny_model(num_objects=2, num_contact_latents=3)
    cfg = model.cfg
    alpha = model.object_code(1)
    n, npts = 4, 50
    pts = torch.rand(npts, 3) * 1.6 - 0.8
    f, p = torch.randn(6), torch.tensor([0.4, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0])
    c0 = torch.randn(n, cfg.contact_dim) * 0.3
    eng = RefineEngine(model, alpha, None, RefineConfig(dtype=dtype))
    c = c0.clone().requires_grad_(True)
    s, dx, g = eng.sdf(
        pts, eng.deform_weights(model.force_code(f[None].expand(n, 6), c, p[None].expand(n, -1))), True
    )
    cr = c0.clone().requires_grad_(True)
    sr, dxr, gr = _autograd_reference(model, alpha, cr, f, p, pts)
    tol = 1e-5 if dtype == "float32" else 0.1
    for got, ref in ((s, sr), (dx, dxr), (g, gr)):
        assert (got - ref).abs().max().item() <= tol * max(ref.abs().max().item(), 1e-3)
    gen = torch.Generator().manual_seed(1)
    ws, wd, wg = (torch.randn(t.shape, generator=gen) for t in (s, dx, g))
    (gc,) = torch.autograd.grad((s * ws).sum() + (dx * wd).sum() + (g * wg).sum(), c)
    (gcr,) = torch.autograd.grad((sr * ws).sum() + (dxr * wd).sum() + (gr * wg).sum(), cr)
    rel = ((gc - gcr).norm() / gcr.norm()).item()
    assert rel < (1e-4 if dtype == "float32" else 0.1), rel
    # without the input gradient the outputs are the same and g is zero
    s2, _, g2 = eng.sdf(
        pts, eng.deform_weights(model.force_code(f[None].expand(n, 6), c0, p[None].expand(n, -1))), False
    )
    assert torch.allclose(s2, s.detach(), atol=1e-6) and torch.equal(g2, torch.zeros_like(g2))


def test_sdfs_generate_their_weights_on_first_use_and_share_the_object_net() -> None:
    torch.manual_seed(0)
    cfg = VirdoConfig.preset("tiny", num_objects=2, num_contact_latents=3)
    model = Virdo(cfg).eval()
    alpha, z = model.object_code(1).detach(), torch.randn(cfg.force_code_dim)
    x = torch.rand(30, 3) * 1.6 - 0.8
    nominal = NominalSDF(model, alpha)
    a, b = DeformedSDF(model, alpha, z, nominal), DeformedSDF(model, alpha, z * 0.5, nominal)
    assert nominal._op is None and a._dp is None  # nothing generated yet
    with torch.no_grad():
        want, _ = model.deformed_sdf(x[None], alpha[None], z[None])
    assert torch.allclose(a(x), want[0], atol=1e-6)
    assert a.deform_params is a.deform_params and b.nominal.object_params is a.nominal.object_params
    assert torch.allclose(DeformedSDF(model, alpha, z)(x), want[0], atol=1e-6)  # its own nominal
    assert torch.allclose(nominal(x), model.object_sdf(x[None], alpha[None])[0], atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_packed_linear_is_linear(dtype: torch.dtype) -> None:
    """The prepacked product (bf16 on CPU) gives ``linear``'s numbers, with and without the fused ReLU,
    for any number of rows (the reorder is told a typical one)."""
    gen = torch.Generator().manual_seed(0)
    w, b = (torch.randn(s, generator=gen).to(dtype) for s in ((96, 40), (96,)))
    layer, bare = _PackedLinear(w, b, 16), _PackedLinear(w, None, 16)
    if dtype == torch.bfloat16 and _native_bf16(torch.device("cpu")):
        assert layer.packed is not None
    for rows in (1, 16, 300):
        x = torch.randn(rows, 40, generator=gen).to(dtype)
        want = torch.nn.functional.linear(x.float(), w.float(), b.float())
        tol = 1e-5 if dtype == torch.float32 else 0.02 * want.abs().max().item()
        assert (layer(x).float() - want).abs().max().item() <= tol
        assert (layer(x, relu=True).float() - want.relu()).abs().max().item() <= tol
        assert (bare(x).float() - (want - b.float())).abs().max().item() <= tol
        assert layer(x).dtype == dtype


def test_sdf_backward_into_buffers_matches_autograd() -> None:
    """The chunk passes' direct backward (weight gradients written into slices of the epoch's buffers) equals
    autograd through the SDF function, in both dtypes."""
    model = frozen_tiny_model(num_objects=2, num_contact_latents=3)
    cfg = model.cfg
    n, npts = 5, 40
    pts = torch.rand(npts, 3) * 1.6 - 0.8
    f, p = torch.randn(6), torch.tensor([0.4, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0])
    c = torch.randn(n, cfg.contact_dim) * 0.3
    for dtype in ("float32", "bfloat16"):
        eng = RefineEngine(model, model.object_code(1), None, RefineConfig(dtype=dtype))
        z = model.force_code(f[None].expand(n, 6), c, p[None].expand(n, -1))
        wb = [q.detach() for q in eng.deform_weights(z)]  # the wide layer's in the compute dtype
        leaves = [q.clone().requires_grad_(True) for q in wb]
        s, dx, g = eng.sdf(pts, leaves, True)
        gen = torch.Generator().manual_seed(2)
        ws, wd, wg = (torch.randn(t.shape, generator=gen) for t in (s, dx, g))
        want = torch.autograd.grad((s * ws).sum() + (dx * wd).sum() + (g * wg).sum(), leaves)
        s2, dx2, g2, tape = _sdf_forward(pts, eng.obj, True, wb)
        assert torch.equal(s2, s.detach()) and torch.equal(dx2, dx.detach()) and torch.equal(g2, g.detach())
        bufs = [torch.full((n + 3, *q.shape[1:]), float("nan"), dtype=q.dtype) for q in wb]
        got = _sdf_backward(tape, ws, wd, wg, out=[b[2 : 2 + n] for b in bufs])
        for gw, w_, buf in zip(got, want, bufs, strict=True):
            assert torch.equal(gw, w_), dtype
            assert torch.equal(buf[2 : 2 + n], w_) and torch.isnan(buf[:2].float()).all()


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_refine_split_over_threads_matches_one_thread(dtype: str, data) -> None:
    """Chunks of particles on two threads (one intra-op thread each) give the single-thread result, and the
    caller's thread count is left as it was."""
    if dtype == "bfloat16" and not _native_bf16(torch.device("cpu")):
        pytest.skip("no native bfloat16 on this CPU")
    model = frozen_tiny_model(num_objects=2, num_contact_latents=3)
    cfg = model.cfg
    step = data.test_trajectories[0].steps[1]
    obj = data.objects[step.object_index]
    c0 = torch.from_numpy(np.random.default_rng(0).normal(0, 0.05, (7, cfg.contact_dim)).astype(np.float32))
    rcfg = RefineConfig(epochs=3, points=64, chunk=2, dtype=dtype)  # 7 particles: 4 chunks
    out = {}
    for split in (False, True):
        eng = RefineEngine(model, model.object_code(0), obj.points, rcfg, np.random.default_rng(3))
        eng.split_particles = split
        torch.set_num_threads(2)
        try:
            out[split] = eng.refine(c0, step.wrench, step.pose, step.cloud, step.normals)
            assert torch.get_num_threads() == 2
        finally:
            torch.set_num_threads(1)
    tol = 1e-6 if dtype == "float32" else 1e-3
    assert torch.allclose(out[True].particles, out[False].particles, atol=tol, rtol=0)
    assert torch.allclose(out[True].loss, out[False].loss, atol=tol, rtol=tol)
    assert set(out[True].terms) == set(out[False].terms)


def test_nearest_nominal_candidates_are_exact() -> None:
    """The per-epoch candidate search gives the k-d tree's nearest point, also for large corrections
    (which fall back to the tree)."""
    rng = np.random.default_rng(0)
    nominal = rng.normal(size=(500, 3)).astype(np.float32)
    x = rng.normal(size=(60, 3)).astype(np.float32)
    tree = cKDTree(nominal)
    near = _NearestNominal(tree, torch.from_numpy(nominal), torch.from_numpy(x), k=8)
    for scale in (0.01, 0.3, 2.0):
        dx = torch.from_numpy(rng.normal(0.0, scale, (4, 60, 3)).astype(np.float32))
        moved = torch.from_numpy(x)[None] + dx
        idx = near(moved, dx.norm(dim=-1))
        got = (moved - torch.from_numpy(nominal)[idx]).norm(dim=-1)
        ref = torch.from_numpy(tree.query(moved.reshape(-1, 3).numpy())[0].astype(np.float32)).reshape(4, 60)
        assert torch.allclose(got, ref, atol=1e-6, rtol=0), scale
    few = _NearestNominal(cKDTree(nominal[:5]), torch.from_numpy(nominal[:5]), torch.from_numpy(x), k=8)
    assert torch.isinf(few.radius).all()  # every point is a candidate: always exact


_FAULTS_SCRIPT = """
import ctypes, resource, sys
import torch
if sys.argv[1] == "tuned":
    from virdo.refine import keep_freed_memory
    keep_freed_memory()
    keep_freed_memory()  # once per process: the second call is a no-op
else:  # glibc's default thresholds, held fixed (its dynamic mmap threshold depends on the heap's history)
    mallopt = ctypes.CDLL(None).mallopt
    mallopt(-3, 128 * 1024)  # M_MMAP_THRESHOLD
    mallopt(-1, 128 * 1024)  # M_TRIM_THRESHOLD
def chunk_pass():  # a chunk pass's traffic: a dozen 1-5 MB activations, all freed at its end
    live = [torch.empty((1 + i % 5) << 18).fill_(1.0) for i in range(12)]
    live.clear()
for _ in range(3):
    chunk_pass()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    chunk_pass()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.slow  # two fresh interpreters (~10 s on two shared cores)
@pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc's mallopt only"
)
def test_freed_activations_are_reused_with_few_page_faults() -> None:
    """The allocator setting an application may make (:func:`virdo.refine.keep_freed_memory`) keeps freed
    few-MB buffers for reuse: repeated chunk passes page-fault on (nearly) every page with glibc's default
    thresholds and on next to none with it (each in a fresh process: the setting is process-wide)."""
    root = Path(__file__).resolve().parents[2]

    def faults(mode: str) -> int:
        out = subprocess.run(
            [sys.executable, "-c", _FAULTS_SCRIPT, mode], capture_output=True, text=True, check=True, cwd=root
        )
        return int(out.stdout.split()[-1])

    default, tuned = faults("default"), faults("tuned")
    touched = 10 * 33 * 256  # 4 KB pages of the 10 measured passes (33 MB each)
    assert default > touched // 2 and tuned < touched // 50, (default, tuned)


def test_chunks_cover_the_particles_evenly() -> None:
    assert RefineEngine._chunks(40, 8) == [(0, 8), (8, 16), (16, 24), (24, 32), (32, 40)]
    two = RefineEngine._chunks(40, 8, 2)  # a multiple of the workers, near-equal sizes
    assert len(two) == 6 and two[0][0] == 0 and two[-1][1] == 40
    assert all(a[1] == b[0] for a, b in itertools.pairwise(two))
    assert {b - a for a, b in two} == {6, 7}
    assert RefineEngine._chunks(1, 8, 2) == [(0, 1)]


def test_refine_lowers_the_geometry_loss_of_every_particle(trained: Virdo, data) -> None:
    step = data.test_trajectories[0].steps[1]
    obj = data.objects[step.object_index]
    alpha = trained.object_code(step.object_index)
    rng = np.random.default_rng(0)
    c0 = torch.from_numpy(rng.normal(0, 0.05, (8, trained.cfg.contact_dim)).astype(np.float32))
    before_params = [q.detach().clone() for q in trained.parameters()]
    cfg0 = RefineConfig(epochs=0, points=200, dtype="float32")
    eng0 = RefineEngine(trained, alpha, obj.points, cfg0, np.random.default_rng(1))
    base = eng0.refine(c0, step.wrench, step.pose, step.cloud, step.normals)
    assert torch.equal(base.particles, c0)  # epochs = 0 only evaluates
    res = refine(
        trained,
        alpha,
        c0,
        step.wrench,
        step.pose,
        step.cloud,
        step.normals,
        nominal=obj.points,
        config=replace(cfg0, epochs=25, lr=5e-3),
        rng=np.random.default_rng(1),
    )
    after = RefineEngine(trained, alpha, obj.points, cfg0, np.random.default_rng(1)).refine(
        res.particles, step.wrench, step.pose, step.cloud, step.normals
    )
    assert res.particles.shape == c0.shape and not torch.equal(res.particles, c0)
    assert (after.loss < base.loss).all(), (base.loss, after.loss)
    assert set(res.terms) == {"sdf_regression", "min_correction", "correspondence", "normal_aligning"}
    assert all(torch.equal(a, b) for a, b in zip(before_params, trained.parameters(), strict=True))
    assert set(res.timings) >= {"hyper", "sdf", "backward_sdf", "backward_hyper", "loss", "optimizer"}
    with pytest.raises(FilterError, match="cloud"):
        eng0.refine(c0, step.wrench, step.pose, np.zeros((5, 2)), np.zeros((5, 2)))


# ------------------------------------------------------------------------------------------------------------
# The filter
# ------------------------------------------------------------------------------------------------------------


def test_filter_run_gives_finite_estimates_and_predictions(trained: Virdo, data) -> None:
    traj = data.test_trajectories[0]
    obj = data.objects[traj.object_index]
    cfg = FilterConfig(particles=12, refine=RefineConfig(epochs=3, points=100))
    pf = ParticleFilter(trained, traj.object_index, obj.points, cfg, seed=0)
    calls = []
    out = pf.run(traj, lambda s: (s.cloud[::2], s.normals[::2]), progress=lambda d, t: calls.append((d, t)))
    assert len(out) == len(traj) and calls[-1] == (len(traj), len(traj))
    assert out[-1].prediction is None and all(s.prediction is not None for s in out[:-1])
    lc = trained.cfg.contact_dim
    x = torch.from_numpy(obj.points[:300])
    for t, st in enumerate(out):
        e = st.estimate
        assert e.step == t and e.particles.shape == (12, lc) and e.weights.shape == (12,)
        assert torch.isfinite(e.contact).all() and torch.isfinite(e.loss).all()
        assert e.weights.sum().item() == pytest.approx(1.0)
        assert torch.isfinite(e.sdf(x)).all()
        if t == 0:
            assert e.particle_wrench is None and e.wrench_hat is None
            assert torch.allclose(e.weights, torch.full((12,), 1 / 12))
        else:
            prev = out[t - 1].prediction
            assert torch.equal(e.wrench_hat, prev.wrench) and torch.equal(
                e.particle_wrench, prev.particle_wrench
            )
        p = st.prediction
        if p is not None:
            assert p.step == t + 1 and p.wrench.shape == (6,) and torch.isfinite(p.wrench).all()
            assert p.particles.shape == (12, lc) and torch.isfinite(p.sdf(x)).all()
            assert torch.equal(p.pose, torch.from_numpy(traj.steps[t + 1].pose))
    # the same seed gives the same run
    again = ParticleFilter(trained, traj.object_index, obj.points, cfg, seed=0).run(
        traj, lambda s: (s.cloud[::2], s.normals[::2])
    )
    assert all(torch.equal(a.estimate.contact, b.estimate.contact) for a, b in zip(out, again, strict=True))


def test_filter_call_order_and_prediction_uses_only_the_state(trained: Virdo, data) -> None:
    traj = data.test_trajectories[1]
    cfg = FilterConfig(particles=6, refine=RefineConfig(epochs=1, points=50))
    pf = ParticleFilter(trained, traj.object_index, None, cfg, seed=3)
    with pytest.raises(FilterError, match="estimate"):
        pf.predict(traj.steps[1].action)
    est = pf.estimate(traj.steps[0])
    with pytest.raises(FilterError, match="twice"):
        pf.estimate(traj.steps[1])
    pred = pf.predict(traj.steps[1].action)  # pose from apply_action: no measurement of step 1 used
    expected = apply_action(traj.steps[0].pose, traj.steps[1].action)
    assert np.allclose(pred.pose.numpy(), expected, atol=1e-6)
    with torch.no_grad():
        f1, _ = trained.predict(
            pf.alpha[None], est.force_code[None], torch.from_numpy(traj.steps[1].action)[None]
        )
    assert torch.allclose(pred.wrench, f1[0])
    with pytest.raises(FilterError, match="alpha"):
        ParticleFilter(trained, "paddle_0", None, cfg)  # type: ignore[arg-type]


def test_configs_validate_and_override() -> None:
    cfg = FilterConfig().with_overrides(particles=8, gamma=1.0, refine={"epochs": 3, "dtype": "float32"})
    assert (cfg.particles, cfg.gamma, cfg.refine.epochs, cfg.refine.dtype) == (8, 1.0, 3, "float32")
    assert (FilterConfig().particles, FilterConfig().gamma, FilterConfig().explore) == (40, 0.7, 0.25)
    assert FilterConfig().refine.epochs == 10 and FilterConfig().refine.points == 500
    with pytest.raises(FilterError, match="unknown FilterConfig"):
        FilterConfig().with_overrides(particle=8)
    with pytest.raises(FilterError, match="unknown RefineConfig"):
        FilterConfig().with_overrides(refine={"epoch": 3})
    with pytest.raises(FilterError, match="explore"):
        FilterConfig(explore=1.5)
    with pytest.raises(FilterError, match="dtype"):
        RefineConfig(dtype="float16")  # type: ignore[arg-type]
    with pytest.raises(FilterError, match="epochs"):
        RefineConfig(epochs=-1)


def test_filter_without_contact_latent_runs(data) -> None:
    torch.manual_seed(0)
    cfg = VirdoConfig.preset("tiny", num_objects=2, num_contact_latents=0, contact_dim=0)
    model = Virdo(cfg).eval()
    traj = data.test_trajectories[0]
    pf = ParticleFilter(model, 0, None, FilterConfig(particles=4, refine=RefineConfig(epochs=2, points=50)))
    out = pf.run(traj)
    assert all(s.estimate.contact.shape == (0,) for s in out)
    assert all(torch.isfinite(s.prediction.wrench).all() for s in out[:-1])


def test_apply_action_matches_the_protocols_convention() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        pose = np.concatenate([rng.uniform(-0.5, 0.5, 3), q])
        action = rng.uniform(-0.05, 0.05, 6)
        T = np.eye(4)
        T[:3, :3] = _quat_matrix(q)
        T[:3, 3] = pose[:3]
        T1 = protocol_apply_action(T, action)
        out = apply_action(pose, action)
        assert np.allclose(out[:3], T1[:3, 3])
        assert np.allclose(_quat_matrix(out[3:]), T1[:3, :3], atol=1e-12)
    assert np.allclose(
        apply_action(np.array([0.1, 0.2, 0.3]), np.array([0.01, 0.0, -0.01])), [0.11, 0.2, 0.29]
    )
    with pytest.raises(FilterError):
        apply_action(np.zeros(5), np.zeros(6))


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    return Rotation.from_quat(q).as_matrix()


# ------------------------------------------------------------------------------------------------------------
# Unseen objects
# ------------------------------------------------------------------------------------------------------------


def _loss_with_code(model: Virdo, batch, index: int, alpha: torch.Tensor) -> float:
    """L_nominal of ``batch`` with object ``index``'s code replaced by ``alpha`` (restored afterwards)."""
    emb = model.object_codes.weight.detach().clone()
    try:
        with torch.enable_grad():
            model.object_codes.weight.data[index] = alpha
            return nominal_loss(model, batch, LossWeights(), LossOptions())["total"].item()
    finally:
        model.object_codes.weight.data.copy_(emb)


def test_object_code_inference_reduces_the_nominal_loss(trained: Virdo, data) -> None:
    obj = data.objects[1]
    before_params = [q.detach().clone() for q in trained.parameters()]
    batch = NominalSampler(data.objects, 300, 600).sample([1], np.random.default_rng(0))
    res = infer_object_code(
        trained, obj.points, obj.normals, obj.off_points, obj.off_sdf, steps=60, lr=2e-2, n_on=300, n_off=600
    )
    assert isinstance(res, ObjectCodeResult) and res.alpha.shape == (trained.cfg.object_code_dim,)
    assert len(res.losses) == 60 and np.isfinite(res.losses).all()
    assert all(torch.equal(a, b) for a, b in zip(before_params, trained.parameters(), strict=True))
    start = torch.randn(1, trained.cfg.object_code_dim, generator=torch.Generator().manual_seed(0))[0] * 0.01
    initial = _loss_with_code(trained, batch, 1, start)  # the same initial code (seed 0, std 0.01)
    inferred = _loss_with_code(trained, batch, 1, res.alpha)
    trained_loss = _loss_with_code(trained, batch, 1, trained.object_code(1).detach())
    assert inferred < 0.9 * initial
    assert inferred < 1.1 * trained_loss, (inferred, trained_loss)  # as good as the code training found
    # off-surface samples derived from the cloud alone work too
    derived = infer_object_code(trained, obj.points, obj.normals, steps=60, lr=2e-2, n_on=300, n_off=600)
    assert _loss_with_code(trained, batch, 1, derived.alpha) < 0.9 * initial
    with pytest.raises(FilterError, match="points and normals"):
        infer_object_code(trained, obj.points, obj.normals[:10], steps=1)


# ------------------------------------------------------------------------------------------------------------
# The fast Refine: warm particles, the per-row Adam, the allocator left alone
# ------------------------------------------------------------------------------------------------------------


def test_per_row_adam_is_torch_adam_and_rows_that_sit_out_keep_their_state() -> None:
    from virdo.refine import _Adam

    rng = np.random.default_rng(3)
    grads = [torch.from_numpy(rng.normal(0, 1, (5, 3)).astype(np.float32)) for _ in range(6)]
    c0 = torch.from_numpy(rng.normal(0, 0.01, (5, 3)).astype(np.float32))
    ref = c0.clone().requires_grad_(True)
    opt = torch.optim.Adam([ref], lr=2e-3)
    mine = c0.clone()
    adam = _Adam(mine, 2e-3)
    for g in grads:
        ref.grad = g.clone()
        opt.step()
        adam.step(g, None)
    assert torch.allclose(mine, ref.detach(), rtol=0, atol=1e-7)
    # rows 0 and 1 take part in every step, the others only in the first and the last: each row is the
    # torch Adam of its own steps
    mine = c0.clone()
    adam = _Adam(mine, 2e-3)
    some = torch.tensor([0, 1])
    for i, g in enumerate(grads):
        rows = None if i in (0, len(grads) - 1) else some
        adam.step(g if rows is None else g[rows], rows)
    for r in range(5):
        steps = range(len(grads)) if r < 2 else (0, len(grads) - 1)
        one = c0[r : r + 1].clone().requires_grad_(True)
        o = torch.optim.Adam([one], lr=2e-3)
        for i in steps:
            one.grad = grads[i][r : r + 1].clone()
            o.step()
        assert torch.allclose(mine[r], one.detach()[0], rtol=0, atol=1e-7), r


def test_warm_particles_run_their_epochs_and_every_loss_is_the_last_epochs(trained: Virdo, data) -> None:
    step = data.test_trajectories[0].steps[1]
    obj = data.objects[step.object_index]
    alpha = trained.object_code(step.object_index)
    c0 = torch.from_numpy(
        np.random.default_rng(0).normal(0, 0.01, (6, trained.cfg.contact_dim)).astype(np.float32)
    )
    cfg = RefineConfig(epochs=5, warm_epochs=2, points=100, dtype="float32")
    warm = torch.tensor([True, True, True, False, False, False])
    eng = RefineEngine(trained, alpha, obj.points, cfg, np.random.default_rng(1))
    res = eng.refine(c0, step.wrench, step.pose, step.cloud, step.normals, warm=warm)
    assert [h.shape[0] for h in eng.last_history] == [6, 3, 3, 3, 6]  # warm: epoch 0 and the last
    assert eng.last_particle_epochs == 3 * 5 + 3 * 2
    assert torch.equal(res.loss, eng.last_history[-1])  # one subsample for every particle's loss
    assert all(v.shape == (6,) for v in res.terms.values())
    # the cold particles' epochs are the same computation as without the schedule
    full = RefineEngine(trained, alpha, obj.points, replace(cfg, warm_epochs=None), np.random.default_rng(1))
    ref = full.refine(c0, step.wrench, step.pose, step.cloud, step.normals, warm=warm)
    assert full.last_particle_epochs == 30
    assert torch.allclose(res.particles[3:], ref.particles[3:], atol=1e-6)
    assert not torch.allclose(res.particles[:3], ref.particles[:3], atol=1e-9)
    # every particle warm: the middle epochs have nobody to refine
    eng.refine(c0, step.wrench, step.pose, step.cloud, step.normals, warm=torch.ones(6, dtype=torch.bool))
    assert [h.shape[0] for h in eng.last_history] == [6, 6] and eng.last_particle_epochs == 12
    with pytest.raises(FilterError, match="one flag per particle"):
        eng.refine(c0, step.wrench, step.pose, step.cloud, step.normals, warm=torch.ones(4, dtype=torch.bool))


def test_explorers_run_their_own_epochs(trained: Virdo, data) -> None:
    step = data.test_trajectories[0].steps[1]
    obj = data.objects[step.object_index]
    alpha = trained.object_code(step.object_index)
    c0 = torch.from_numpy(
        np.random.default_rng(0).normal(0, 0.01, (6, trained.cfg.contact_dim)).astype(np.float32)
    )
    warm = torch.tensor([True, True, True, False, False, False])

    def sizes(**kw: int) -> tuple[list[int], int, torch.Tensor]:
        cfg = RefineConfig(epochs=5, points=100, dtype="float32", **kw)
        eng = RefineEngine(trained, alpha, obj.points, cfg, np.random.default_rng(1))
        res = eng.refine(c0, step.wrench, step.pose, step.cloud, step.normals, warm=warm)
        assert torch.equal(res.loss, eng.last_history[-1])  # every loss from the last epoch's subsample
        return [h.shape[0] for h in eng.last_history], eng.last_particle_epochs, res.particles

    # explorers: epochs 0, 1 and the last; warm ones: the last; epochs 2 and 3 have nobody
    assert sizes(warm_epochs=1, explorer_epochs=3)[:2] == ([3, 3, 6], 3 * 3 + 3 * 1)
    # warm particles with more epochs than the explorers: they have the middle epoch to themselves
    assert sizes(warm_epochs=3, explorer_epochs=2)[:2] == ([6, 3, 6], 3 * 3 + 3 * 2)
    # explorer_epochs = epochs is the schedule without it; more than epochs is capped
    plain = sizes(warm_epochs=2)
    for xe in (5, 9):
        same = sizes(warm_epochs=2, explorer_epochs=xe)
        assert same[:2] == plain[:2] == ([6, 3, 3, 3, 6], 3 * 5 + 3 * 2)
        assert torch.equal(same[2], plain[2])
    # at t = 0 (no warm particle) every particle runs every epoch
    cfg = RefineConfig(epochs=5, points=100, dtype="float32", warm_epochs=1, explorer_epochs=2)
    eng = RefineEngine(trained, alpha, obj.points, cfg, np.random.default_rng(1))
    eng.refine(c0, step.wrench, step.pose, step.cloud, step.normals, warm=torch.zeros(6, dtype=torch.bool))
    assert eng.last_particle_epochs == 30
    # warm_epochs = 0: the warm particles are not moved, only evaluated in the last epoch (forward only)
    hist, pe, moved = sizes(warm_epochs=0)
    assert hist == [3, 3, 3, 3, 6] and pe == 3 * 5 + 3
    assert torch.equal(moved[:3], c0[:3])
    assert torch.allclose(moved[3:], plain[2][3:], atol=1e-6)  # the cold ones as without the schedule
    assert sizes(warm_epochs=0, explorer_epochs=2)[:2] == ([3, 6], 3 * 2 + 3)
    with pytest.raises(FilterError, match="explorer_epochs needs warm_epochs"):
        RefineConfig(explorer_epochs=3)
    with pytest.raises(FilterError, match="explorer_epochs must be an integer >= 1"):
        RefineConfig(warm_epochs=1, explorer_epochs=0)


def test_filter_marks_resampled_particles_warm_and_explorers_cold(trained: Virdo, data) -> None:
    traj = data.test_trajectories[0]
    obj = data.objects[traj.object_index]
    fcfg = FilterConfig(particles=8, refine=RefineConfig.fast(epochs=3, points=100, object_grid=64))
    pf = ParticleFilter(trained, traj.object_index, obj.points, fcfg, seed=0)
    assert pf.warm is None
    pf.estimate(traj.steps[0])
    assert pf.engine.last_particle_epochs == 8 * 3  # t = 0: every particle cold
    pf.predict(traj.steps[1].action, next_pose=traj.steps[1].pose)
    assert pf.warm is not None and pf.warm.tolist() == [False, False] + [True] * 6  # 25 % explorers first
    before = pf.particles.clone()
    res = pf.engine.refine(before, traj.steps[1].wrench, traj.steps[1].pose, traj.steps[1].cloud,
                           traj.steps[1].normals, warm=pf.warm)  # fmt: skip
    assert pf.engine.last_particle_epochs == 2 * 3 + 6 * 1  # the warm ones: evaluated in the last epoch
    assert torch.equal(res.particles[2:], before[2:]) and not torch.equal(res.particles[:2], before[:2])
    pf.estimate(traj.steps[1])
    assert pf.engine.last_particle_epochs == 2 * 3 + 6 * 1
    pf.reset()
    assert pf.warm is None


_ALLOCATOR_SCRIPT = """
import sys
import numpy as np
from tests.support import frozen_tiny_model
from virdo.data import synthetic_training_data
from virdo.filter import FilterConfig, ParticleFilter, RefineConfig
import virdo.refine
data = synthetic_training_data(1, 1, 0, 2, surface_points=300, off_points=300, cloud_points=200, seed=0)
model = frozen_tiny_model()
cfg = FilterConfig(particles=4, refine=RefineConfig(epochs=1))
pf = ParticleFilter(model, 0, data.objects[0].points, cfg)
pf.estimate(data.train_trajectories[0].steps[0])
print(virdo.refine._MALLOC_TUNED)
"""


def test_the_library_leaves_the_process_allocator_alone() -> None:
    """Building and running a filter changes no process-wide malloc setting (a fresh process: the flag is
    set only by :func:`virdo.refine.keep_freed_memory`, which applications call)."""
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run(
        [sys.executable, "-c", _ALLOCATOR_SCRIPT], cwd=root, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "False"
