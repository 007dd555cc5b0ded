"""Loss terms (paper Eq. 1-3): building blocks, named terms, the horizon's recursion and frozen modules."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from virdo.data import (
    NominalSampler,
    SupervisionConfig,
    WindowSampler,
    contact_index,
    synthetic_training_data,
)
from virdo.losses import (
    LossOptions,
    LossWeights,
    chamfer_distance,
    clamped_sdf_error,
    code_regularizer,
    dynamics_loss,
    hyper_regularizer,
    minimum_correction,
    nominal_loss,
    normal_alignment,
    wrench_prediction,
)
from virdo.model import Virdo, VirdoConfig


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Small tensors: one intra-op thread is faster, and on a busy 2-core machine ~20x faster than two."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def data():
    return synthetic_training_data(2, 2, 0, 4, surface_points=800, off_points=1600, cloud_points=200, seed=1)


def _model(data, **kw) -> Virdo:
    torch.manual_seed(0)
    rows = contact_index(data.train_trajectories)
    cfg = VirdoConfig.preset("tiny", num_objects=len(data.objects), num_contact_latents=len(rows), **kw)
    model = Virdo(cfg, device="cpu")
    model.set_input_statistics(**data.input_statistics())
    return model


def _windows(data, horizon: int = 2) -> WindowSampler:
    rows = contact_index(data.train_trajectories)
    return WindowSampler(data, data.train_trajectories, horizon, 64, 256, 128, SupervisionConfig(), rows)


def test_paper_table_is_the_default() -> None:
    w = LossWeights()
    table = dict(
        normal=5e1,
        latent=1e1,
        hyper=1e1,
        pred=1e4,
        reg=1.0,
        min_correction=1e2,
        correspondence=1e5,
        normal_aligning=5e1,
        sdf_regression=3e6,
        force_code=1e1,
        contact=1e1,
        deform_hyper=1e1,
    )
    for k, v in table.items():
        assert getattr(w, k) == v, k
    with pytest.raises(ValueError, match=r"LossWeights\.pred"):
        LossWeights(pred=-1.0)
    with pytest.raises(ValueError, match=r"LossOptions\.chamfer"):
        LossOptions(chamfer="both")


def test_chamfer_distance_is_zero_for_itself_and_grows_with_offset() -> None:
    grid = torch.stack(torch.meshgrid(*[torch.arange(4.0)] * 3, indexing="ij"), -1).reshape(1, -1, 3)
    assert chamfer_distance(grid, grid).item() == 0.0
    shifted = grid + torch.tensor([0.1, 0.0, 0.0])
    assert chamfer_distance(grid, shifted, "one_sided").item() == pytest.approx(0.01, rel=1e-5)
    assert chamfer_distance(grid, shifted, "symmetric").item() == pytest.approx(0.02, rel=1e-5)
    # One-sided: a partial set that lies on the full one costs nothing, the other way round it does.
    part = grid[:, :10]
    assert chamfer_distance(part, grid, "one_sided").item() == 0.0
    assert chamfer_distance(grid, part, "one_sided").item() > 0.5
    # Gradients reach the moving set.
    a = shifted.clone().requires_grad_(True)
    chamfer_distance(a, grid, "one_sided").backward()
    torch.testing.assert_close(a.grad[0, :, 0], torch.full((64,), 2 * 0.1 / 64))


def test_building_blocks() -> None:
    pred = torch.tensor([[0.0, 1.0, -0.1]])
    target = torch.tensor([[0.05, 0.5, -0.1]])
    # |0 - .05| = .05; both beyond delta = .3 -> 0; equal -> 0
    assert clamped_sdf_error(pred, target, 0.3).item() == pytest.approx(0.05 / 3)
    assert clamped_sdf_error(pred, target, 0.3, reduction="sum").item() == pytest.approx(0.05)
    assert clamped_sdf_error(pred, target, 0.3, torch.tensor([[0.0, 1.0, 1.0]])).item() == 0.0
    n = torch.tensor([[[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]])
    g = torch.tensor([[[0.0, 0.0, 5.0], [-2.0, 0.0, 0.0]]])
    assert normal_alignment(g, n).item() == pytest.approx(1.0)  # (0 + 2) / 2
    assert normal_alignment(g, n, "dot").item() == pytest.approx(((1 - 5) + (1 + 2)) / 2)
    code = torch.tensor([[3.0, 4.0]])
    assert code_regularizer(code).item() == pytest.approx(12.5)
    assert code_regularizer(code, "l2").item() == pytest.approx(5.0)
    assert code_regularizer(torch.zeros(2, 0)).shape == (2,)
    params = {"a": torch.full((1, 2, 2), 2.0), "b": torch.ones(1, 4)}
    assert hyper_regularizer(params).item() == pytest.approx((16 + 4) / 8)
    assert hyper_regularizer(params, "l2").item() == pytest.approx(np.sqrt(20.0))
    assert minimum_correction(torch.tensor([[[3.0, 4.0, 0.0], [0.0, 0.0, 0.0]]])).item() == pytest.approx(2.5)
    assert wrench_prediction(
        torch.zeros(1, 6), torch.tensor([[3.0, 0, 0, 0, 4.0, 0]])
    ).item() == pytest.approx(5)


def test_nominal_loss_terms_and_total(data) -> None:
    model = _model(data)
    batch = NominalSampler(data.objects, 100, 300).sample([0, 1], np.random.default_rng(0))
    w = LossWeights()
    terms = nominal_loss(model, batch, w, LossOptions())
    assert set(terms) == {"sdf", "normal", "latent", "hyper", "total"}
    expect = (
        w.sdf * terms["sdf"]
        + w.normal * terms["normal"]
        + w.latent * terms["latent"]
        + w.hyper * terms["hyper"]
    )
    torch.testing.assert_close(terms["total"], expect)
    model.set_stage(1)
    terms["total"].backward()
    assert model.object_hyper.nets[0][0].weight.grad is not None
    assert model.object_codes.weight.grad is not None
    # The normal term uses the autograd gradient of the SDF: a correct analytic field gives ~0 there.
    sphere_grad = batch.on_normals * 3.0
    assert normal_alignment(sphere_grad, batch.on_normals).abs().max().item() < 1e-6


def test_dynamics_loss_terms_total_and_frozen_object_module(data) -> None:
    model = _model(data)
    model.set_stage(2)
    model.freeze_object_module(False)  # even when trainable, stage 2 sends no gradient into Psi_o or alpha
    batch = _windows(data).sample([0, 1, 2], np.random.default_rng(0))
    w = LossWeights()
    terms = dynamics_loss(model, batch, w, LossOptions())
    geo = w.min_correction * terms["min_correction"] + w.correspondence * terms["correspondence"]
    geo = geo + w.normal_aligning * terms["normal_aligning"] + w.sdf_regression * terms["sdf_regression"]
    reg = (
        w.force_code * terms["force_code"]
        + w.contact * terms["contact"]
        + w.deform_hyper * terms["deform_hyper"]
    )
    torch.testing.assert_close(terms["geo"], geo)
    torch.testing.assert_close(terms["reg"], reg)
    torch.testing.assert_close(terms["total"], geo + w.pred * terms["pred"] + w.reg * reg)
    terms["total"].backward()
    assert all(p.grad is None for p in model.object_parameters())
    assert model.contact_latents.weight.grad is not None
    assert model.deform_hyper.nets[0][0].weight.grad is not None


def test_horizon_feeds_predicted_contact_and_measured_wrench(data) -> None:
    """Sec. 3.3: c_hat_{t+1} from A feeds step t+1 (trained through L_geo); f_hat never replaces f."""
    model = _model(data)
    model.set_stage(2)
    batch = _windows(data, horizon=1).sample([0, 3], np.random.default_rng(0))
    no_pred = dataclasses.replace(LossWeights(), pred=0.0)
    opts = LossOptions()
    dynamics_loss(model, batch, no_pred, opts)["total"].backward()
    last = model.action[-1]
    lc = model.cfg.contact_dim
    # Without L_pred the action module still learns, only through the predicted c (its last lc outputs) ...
    assert last.weight.grad[6:].abs().sum() > 0
    # ... and its wrench outputs get no gradient at all: the next step's force code used the measured f.
    assert last.weight.grad[:6].abs().sum() == 0
    assert lc == last.out_features - 6
    # The measured wrench of step t0 + 1 enters F there: the loss depends on it.
    batch.wrench.requires_grad_(True)
    dynamics_loss(model, batch, no_pred, opts)["total"].backward()
    assert batch.wrench.grad[:, 1].abs().sum() > 0


def test_prediction_term_masks_missing_next_steps(data) -> None:
    model = _model(data)
    sampler = _windows(data, horizon=1)
    last_window = next(
        i for i, (j, t0) in enumerate(sampler.windows) if t0 + 2 == len(sampler.trajectories[j])
    )
    batch = sampler.sample([last_window], np.random.default_rng(0))
    assert batch.pred_mask.tolist() == [[1.0, 0.0]]
    with torch.no_grad():
        terms = dynamics_loss(model, batch, LossWeights(), LossOptions())
        batch.next_wrench[:, 1] += 100.0  # no step after the trajectory's end: must not matter
        again = dynamics_loss(model, batch, LossWeights(), LossOptions())
    assert again["pred"].item() == pytest.approx(terms["pred"].item())


def test_contact_regularizer_is_measured_against_the_filter_prior(data) -> None:
    """Reading 8: lambda_10's term is mean(c^2) / sigma^2 with sigma = 0.01 (the filter's prior std)."""
    model = _model(data)
    batch = _windows(data).sample([0, 1], np.random.default_rng(0))
    with torch.no_grad():
        prior = dynamics_loss(model, batch, LossWeights(), LossOptions())["contact"]
        plain = dynamics_loss(model, batch, LossWeights(), LossOptions(contact_prior_std=None))["contact"]
        wide = dynamics_loss(model, batch, LossWeights(), LossOptions(contact_prior_std=0.1))["contact"]
    assert prior.item() == pytest.approx(plain.item() * 1e4, rel=1e-5)
    assert wide.item() == pytest.approx(plain.item() * 1e2, rel=1e-5)
    with pytest.raises(ValueError, match="contact_prior_std"):
        LossOptions(contact_prior_std=0.0)


def test_lower_bounds_enter_the_sdf_regression_one_sided(data) -> None:
    """Reading 9: an unsupervised point with a lower bound costs max(0, clip(lower) - clip(s)), one mean."""
    model = _model(data)
    batch = _windows(data).sample([0, 1], np.random.default_rng(0))
    opts, w = LossOptions(), LossWeights()
    none = dataclasses.replace(batch, off_lower=None)
    inf = dataclasses.replace(batch, off_lower=torch.full_like(batch.off_sdf, -float("inf")))
    with torch.no_grad():
        base = dynamics_loss(model, none, w, opts)["sdf_regression"]
        assert dynamics_loss(model, inf, w, opts)["sdf_regression"].item() == pytest.approx(base.item())
        # Bounds on supervised points are ignored; on unsupervised ones they add their hinge to the mean.
        free = batch.off_mask == 0
        assert free.any()
        high = torch.where(free, torch.full_like(batch.off_sdf, 10.0), torch.full_like(batch.off_sdf, 5.0))
        bounded = dynamics_loss(model, dataclasses.replace(batch, off_lower=high), w, opts)["sdf_regression"]
        low = torch.where(free, torch.full_like(batch.off_sdf, -opts.delta), batch.off_sdf)
        loose = dynamics_loss(model, dataclasses.replace(batch, off_lower=low), w, opts)["sdf_regression"]
    assert bounded.item() > base.item()
    assert loose.item() < base.item()  # more points in the mean, none of them costing anything
    # A bound above delta (so clipped to delta) on every unsupervised point, by hand (horizon 0: one step).
    single = _windows(data, horizon=0).sample([0, 1], np.random.default_rng(0))
    single = dataclasses.replace(single, off_lower=torch.where(single.off_mask == 0, 10.0, -float("inf")))
    with torch.no_grad():
        got = dynamics_loss(model, single, w, opts)["sdf_regression"]
        alpha = model.object_codes(single.object_index)
        c = model.contact_latents(single.contact_index)
        z = model.force_code(single.wrench[:, 0], c, single.pose[:, 0])
        s_on, _ = model.deformed_sdf(single.on_points[:, 0], alpha, z)
        s_off, _ = model.deformed_sdf(single.off_points[:, 0], alpha, z)
        d, m = opts.delta, single.off_mask[:, 0]
        err = (s_off.clamp(-d, d) - single.off_sdf[:, 0].clamp(-d, d)).abs() * m
        hinge = torch.relu(d - s_off.clamp(-d, d)) * (1 - m)
        n = s_on.shape[1] + single.off_sdf.shape[2]
        expect = (s_on.clamp(-d, d).abs().sum(1) + err.sum(1) + hinge.sum(1)) / n
    assert got.item() == pytest.approx(expect.mean().item(), rel=1e-4)
