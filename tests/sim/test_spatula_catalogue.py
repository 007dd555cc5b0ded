"""The simulated spatula catalogue: ids, splits, geometry, hidden stiffness, errors."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from drivers.sim.catalogue import (
    SPATULAS,
    BladeOutline,
    SpatulaSpec,
    UnknownObjectError,
    get_object,
    object_ids,
)
from rig.errors import RigError


def test_ten_tools_six_train_four_held_out():
    assert object_ids("train") == [f"spatula_{i}" for i in (1, 2, 3, 4, 7, 8)]
    assert object_ids("test") == [f"spatula_{i}" for i in (5, 6, 9, 10)]
    assert object_ids() == [f"spatula_{i}" for i in range(1, 11)]
    for sid, spec in SPATULAS.items():
        assert spec.id == sid


@pytest.mark.parametrize("sid", list(SPATULAS))
def test_realistic_geometry_and_mass(sid):
    spec = SPATULAS[sid]
    assert 0.18 <= spec.total_length <= 0.22
    assert 0.03 <= spec.mass <= 0.12  # kitchen spatulas weigh tens of grams
    T = spec.T_sensor_tool
    assert T.shape == (4, 4)
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
    with pytest.raises(ValueError):
        T[0, 3] = 1.0  # read-only


def test_blade_mass_matches_volume_integral():
    spec = SPATULAS["spatula_2"]
    s = np.linspace(0.0, spec.blade_length, 20001)
    lo, hi = spec.extent(s)
    vol = np.sum(0.5 * ((hi - lo) * spec.thickness(s))[1:] + 0.5 * ((hi - lo) * spec.thickness(s))[:-1]) * (
        s[1] - s[0]
    )
    assert spec.blade_mass == pytest.approx(spec.blade_density * vol, rel=1e-4)


def test_spatula_6_looks_like_spatula_4():
    a, b = SPATULAS["spatula_4"], SPATULAS["spatula_6"]
    for name in ("handle_length", "handle_radius", "blade_length", "thickness_root", "thickness_tip"):
        assert getattr(b, name) == pytest.approx(getattr(a, name), rel=0.03), name
    assert b.outline.root_width == pytest.approx(a.outline.root_width, rel=0.03)
    assert b.outline.tip_width == pytest.approx(a.outline.tip_width, rel=0.03)
    assert b.outline.kind == a.outline.kind
    assert b.youngs_modulus < a.youngs_modulus / 2  # but a softer material


def test_stiffness_is_hidden_from_public_view():
    for spec in SPATULAS.values():
        d = spec.public_dict()
        assert "youngs_modulus" not in d and "poisson_ratio" not in d
        assert d["id"] == spec.id and d["blade_length"] == spec.blade_length
        assert d["mass"] == pytest.approx(spec.mass)
        assert "kind" in d["outline"]


def test_unknown_object_lists_valid_ids():
    with pytest.raises(UnknownObjectError) as exc:
        get_object("spatula_99")
    msg = str(exc.value)
    assert "spatula_99" in msg and "spatula_1" in msg and "spatula_6" in msg
    assert isinstance(exc.value, KeyError) and isinstance(exc.value, RigError)
    with pytest.raises(UnknownObjectError):
        get_object(None)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="split"):
        object_ids("validation")


def test_outline_shapes():
    L = 0.1
    s = np.linspace(0.0, L, 101)
    rect = BladeOutline(0.06, 0.06)
    lo, hi = rect.extent(s, L)
    np.testing.assert_allclose(hi - lo, 0.06)
    assert rect.kind == "rectangular"
    taper = BladeOutline(0.04, 0.06)
    lo, hi = taper.extent(s, L)
    assert taper.kind == "tapered"
    np.testing.assert_allclose(hi - lo, np.linspace(0.04, 0.06, 101), atol=1e-12)
    rnd = BladeOutline(0.05, 0.05, corner_radius=0.025)
    lo, hi = rnd.extent(s, L)
    assert rnd.kind == "round-tip"
    assert hi[-1] - lo[-1] == pytest.approx(1e-3)  # 1 mm flat at the very tip
    assert hi[-11] - lo[-11] == pytest.approx(2 * math.sqrt(0.025**2 - 0.015**2), abs=1e-9)
    bev = BladeOutline(0.06, 0.06, bevel_deg=20.0)
    lo, hi = bev.extent(s, L)
    assert bev.kind == "bevelled"
    np.testing.assert_allclose(lo[:-1], -0.03)  # the u < 0 corner reaches the full length
    assert hi[-1] - lo[-1] == pytest.approx(1e-3)  # (ending in the 1 mm flat)
    setback = 0.06 * math.tan(math.radians(20.0))
    k = np.searchsorted(s, L - setback) - 1
    assert hi[k] == pytest.approx(0.03)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"blade_length": -0.1}, "blade_length"),
        ({"split": "val"}, "split"),
        ({"poisson_ratio": 0.5}, "poisson_ratio"),
        ({"friction": -0.1}, "friction"),
        ({"youngs_modulus": float("nan")}, "youngs_modulus"),
        ({"tool_translation": (0.0, 0.0)}, "tool_translation"),
        ({"thickness_root": 0.03}, "thin"),
    ],
)
def test_spec_validation(change, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(SPATULAS["spatula_2"], **change)


def test_outline_validation():
    with pytest.raises(ValueError, match="either"):
        BladeOutline(0.05, 0.05, corner_radius=0.01, bevel_deg=10.0)
    with pytest.raises(ValueError, match="corner_radius"):
        BladeOutline(0.05, 0.05, corner_radius=0.03)
    with pytest.raises(ValueError, match="root_width"):
        BladeOutline(0.0, 0.05)


def test_specs_are_hashable_and_comparable():
    a = SPATULAS["spatula_1"]
    b = dataclasses.replace(a)
    assert a == b and hash(a) == hash(b)
    assert isinstance(a, SpatulaSpec)
