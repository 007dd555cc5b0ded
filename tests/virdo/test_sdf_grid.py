"""The tabulated nominal SDF (virdo.sdf_grid): interpolation against the network, lazy bricks, the outside,
thread safety, and its sharing between engines."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from tests.support import frozen_tiny_model
from virdo.data import synthetic_training_data
from virdo.refine import FilterError, RefineConfig, RefineEngine, _ObjectNet
from virdo.sdf_grid import BRICK, TabulatedObject


@pytest.fixture(scope="module")
def net():
    model = frozen_tiny_model()
    return _ObjectNet(model, model.object_code(0).detach().reshape(1, -1), torch.float32)


def _near_surface(rng: np.random.Generator, n: int) -> torch.Tensor:
    return torch.from_numpy(rng.uniform(-0.9, 0.9, (n, 3)).astype(np.float32))


def test_nodes_are_exact_and_cells_interpolate_the_network(net) -> None:
    grid = TabulatedObject(net, cells=64)
    h = grid.h
    # grid nodes: the network's own values (trilinear weights 1 at the node)
    idx = torch.tensor([[10, 20, 30], [31, 32, 33], [5, 60, 12]])
    nodes = idx.float() * h - grid.bound
    s_grid, g_grid = grid.forward_and_gradient(nodes)
    s_net, g_net = net.forward_and_gradient(nodes)
    assert torch.allclose(s_grid, s_net, atol=1e-5) and torch.allclose(g_grid, g_net, atol=1e-5)
    # inside cells: within the interpolation error of a 64-cell grid (h = 0.0375) of a smooth-ish ReLU net
    x = _near_surface(np.random.default_rng(0), 4000)
    s_grid, g_grid = grid.forward_and_gradient(x)
    s_net, g_net = net.forward_and_gradient(x)
    ds = (s_grid - s_net).abs()
    assert float(ds.max()) < 0.05 * float(s_net.abs().max()), float(ds.max())
    assert float(ds.mean()) < 1e-2 * float(s_net.abs().mean())
    cos = torch.nn.functional.cosine_similarity(g_grid, g_net, dim=1)
    assert float(cos.mean()) > 0.99
    # a finer grid is closer
    fine = TabulatedObject(net, cells=256)
    s_fine, _ = fine.forward_and_gradient(x)
    assert float((s_fine - s_net).abs().mean()) < float(ds.mean())


def test_bricks_are_built_once_on_first_query_and_outside_points_go_to_the_network(net) -> None:
    grid = TabulatedObject(net, cells=64)
    assert grid.built == 0 and grid.memory_bytes == 0
    x = torch.tensor([[0.1, 0.2, 0.3], [0.11, 0.21, 0.31]])  # one brick
    grid.forward_and_gradient(x)
    assert grid.built == 1
    grid.forward_and_gradient(x + 1e-3)
    assert grid.built == 1  # the same brick: no new evaluation
    far = torch.tensor([[5.0, 0.0, 0.0], [0.0, -1.3, 0.0], [0.1, 0.2, 0.3]])
    s, g = grid.forward_and_gradient(far)
    s_net, g_net = net.forward_and_gradient(far[:2])
    assert torch.equal(s[:2], s_net) and torch.equal(g[:2], g_net)  # exact outside the grid
    assert grid.outside == 2 and grid.built == 1
    grid.prefetch(_near_surface(np.random.default_rng(1), 500))
    built = grid.built
    assert built > 1
    grid.prefetch(_near_surface(np.random.default_rng(1), 500))
    assert grid.built == built


def test_concurrent_queries_build_each_brick_once_and_agree_with_one_thread(net) -> None:
    x = _near_surface(np.random.default_rng(2), 3000)
    alone = TabulatedObject(net, cells=128)
    want = alone.forward_and_gradient(x)
    shared = TabulatedObject(net, cells=128)
    barrier = threading.Barrier(4)
    out: list[tuple[torch.Tensor, torch.Tensor]] = []

    def worker() -> None:
        barrier.wait()
        out.append(shared.forward_and_gradient(x))

    threads = [threading.Thread(target=worker) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(out) == 4 and shared.built == alone.built
    for s, g in out:
        assert torch.equal(s, want[0]) and torch.equal(g, want[1])


def test_bad_grid_settings_are_refused_with_the_rule() -> None:
    model = frozen_tiny_model()
    net = _ObjectNet(model, model.object_code(0).detach().reshape(1, -1), torch.float32)
    with pytest.raises(ValueError, match=f"multiple of {BRICK}"):
        TabulatedObject(net, cells=100)
    with pytest.raises(ValueError, match="bound"):
        TabulatedObject(net, cells=64, bound=-1.0)
    with pytest.raises(FilterError, match="object_grid must be 0"):
        RefineConfig(object_grid=100)
    with pytest.raises(FilterError, match="warm_epochs must be an integer >= 0"):
        RefineConfig(warm_epochs=-1)
    fast = RefineConfig.fast(epochs=6)
    assert fast.object_grid == 256 and fast.warm_epochs == 0 and fast.explorer_epochs == 8
    assert fast.epochs == 6


def test_engines_of_one_object_share_its_grid_and_a_changed_model_gets_a_new_one() -> None:
    data = synthetic_training_data(1, 1, 0, 2, surface_points=400, off_points=400, cloud_points=300, seed=1)
    model = frozen_tiny_model()
    alpha = model.object_code(0).detach()
    cfg = RefineConfig(epochs=0, object_grid=64, dtype="float32")
    a = RefineEngine(model, alpha, data.objects[0].points, cfg)
    b = RefineEngine(model, alpha, data.objects[0].points, cfg)
    assert a.obj.table is b.obj.table and a.obj.table.built > 0  # built near the nominal points up front
    other = RefineEngine(model, alpha + 0.5, data.objects[0].points, cfg)  # another object code
    assert other.obj.table is not a.obj.table
    with torch.no_grad():
        next(model.object_hyper.parameters()).add_(0.01)  # the model changed: its O differs
    changed = RefineEngine(model, alpha, data.objects[0].points, cfg)
    assert changed.obj.table is not a.obj.table
