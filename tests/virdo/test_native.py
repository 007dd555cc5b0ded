"""The fused Refine kernels (virdo/native.py, virdo/kernels.c): numbers, argument checks, build, fallback."""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.support import frozen_tiny_model
from virdo import native
from virdo.refine import RefineConfig, RefineEngine, _mask_, _native_bf16

needs_cc = pytest.mark.skipif(native._compiler() is None, reason="no C compiler on this machine")


@pytest.fixture(scope="module")
def kern() -> native.NativeKernels:
    k = native.kernels()
    if k is None:
        pytest.skip("native kernels not available here")
    return k


def _bf16_close(got: torch.Tensor, want: torch.Tensor) -> None:
    """Equal up to one bfloat16 rounding of the float32 result (2^-8 relative)."""
    assert got.dtype == torch.bfloat16 and got.shape == want.shape
    err = (got.float() - want).abs()
    assert (err <= want.abs() * 2**-8 + 1e-30).all(), err.max().item()


@pytest.mark.parametrize("k", [3, 4, 1])
def test_small_k_matches_float32_products(kern: native.NativeKernels, k: int) -> None:
    gen = torch.Generator().manual_seed(k)
    b, r, p = 3, 17, 600  # p > the kernel's block of 512 points
    w = torch.randn(b, r, k, generator=gen)
    u = torch.randn(b, k, p, generator=gen)
    bias = torch.randn(b, r, generator=gen)
    h = torch.randn(b, r, p, generator=gen).to(torch.bfloat16)
    prod = torch.bmm(w, u)
    _bf16_close(kern.small_k(w, u), prod)
    _bf16_close(kern.small_k(w, u, bias=bias, relu=True), (prod + bias[:, :, None]).relu())
    masked = kern.small_k(w, u, mask=h)
    _bf16_close(masked, prod * (h.float() > 0))
    assert (masked.float()[h.float() <= 0] == 0).all()
    shared = u[:1]
    _bf16_close(kern.small_k(w, shared), torch.bmm(w, shared.expand(b, -1, -1)))


def test_small_k_mask_is_the_torch_mask(kern: native.NativeKernels) -> None:
    """Where the filter uses it, the fused product + mask equals the PyTorch ops it replaces, up to the
    bf16 rounding of the inputs those ops use."""
    gen = torch.Generator().manual_seed(5)
    w, u = torch.randn(4, 64, 3, generator=gen), torch.randn(4, 3, 100, generator=gen)
    h = torch.randn(4, 64, 100, generator=gen).to(torch.bfloat16)
    ref = _mask_(torch.bmm(w.to(torch.bfloat16), u.to(torch.bfloat16)), h).float()
    got = kern.small_k(w, u, mask=h).float()
    assert torch.equal(got == 0, ref == 0)
    assert (got - ref).abs().max().item() <= 0.02 * ref.abs().max().item()


@pytest.mark.parametrize("k", [3, 4])
def test_small_k_in_float32_is_the_float32_product(kern: native.NativeKernels, k: int) -> None:
    """The float32 path's kernels: the same sums as PyTorch's float32 product, mask and ReLU."""
    gen = torch.Generator().manual_seed(10 + k)
    b, r, p = 3, 17, 600
    w, u = torch.randn(b, r, k, generator=gen), torch.randn(b, k, p, generator=gen)
    bias, h = torch.randn(b, r, generator=gen), torch.randn(b, r, p, generator=gen)
    prod = torch.bmm(w, u)
    f32 = torch.float32
    for got, want in (
        (kern.small_k(w, u, dtype=f32), prod),
        (kern.small_k(w, u, bias=bias, relu=True, dtype=f32), (prod + bias[:, :, None]).relu()),
        (kern.small_k(w, u, mask=h, dtype=f32), prod * (h > 0)),
        (kern.small_k(w, u[:1], dtype=f32), torch.bmm(w, u[:1].expand(b, -1, -1))),
    ):
        assert got.dtype == f32 and torch.allclose(got, want, rtol=1e-5, atol=1e-5)
    x = torch.randn(b, r, p, generator=gen)
    want = (x + bias[:, :, None]).relu()
    assert torch.allclose(kern.bias_relu_(x, bias), want, rtol=1e-6, atol=1e-6)


def test_bias_relu_in_place(kern: native.NativeKernels) -> None:
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(2, 5, 700, generator=gen).to(torch.bfloat16)
    bias = torch.randn(2, 5, generator=gen)
    want = (x.float() + bias[:, :, None]).relu()
    out = kern.bias_relu_(x, bias)
    assert out is x
    _bf16_close(x, want)


def test_bad_arguments_are_refused_before_any_memory_is_touched(kern: native.NativeKernels) -> None:
    w, u = torch.randn(2, 4, 3), torch.randn(2, 3, 10)
    with pytest.raises(ValueError, match="u must be"):
        kern.small_k(w, torch.randn(2, 4, 10))
    with pytest.raises(ValueError, match=r"argument w: need a contiguous CPU torch\.float32"):
        kern.small_k(w.double(), u)
    with pytest.raises(ValueError, match=r"argument u: .*contiguous: False"):
        kern.small_k(w, torch.randn(2, 10, 3).transpose(1, 2))
    with pytest.raises(ValueError, match="argument mask"):
        kern.small_k(w, u, mask=torch.zeros(2, 4, 10))  # float32, not bf16
    with pytest.raises(ValueError, match="argument bias"):
        kern.small_k(w, u, bias=torch.zeros(2, 5))
    with pytest.raises(ValueError, match="not supported"):
        kern.small_k(torch.randn(1, 2, 9), torch.randn(1, 9, 4))
    with pytest.raises(ValueError, match="argument x"):
        kern.bias_relu_(torch.zeros(1, 2, 3, dtype=torch.float64), torch.zeros(1, 2))
    with pytest.raises(ValueError, match="argument mask"):
        kern.small_k(w, u, mask=torch.zeros(2, 4, 10).to(torch.bfloat16), dtype=torch.float32)
    with pytest.raises(ValueError, match="dtype must be"):
        kern.small_k(w, u, dtype=torch.float16)


@needs_cc
def test_build_from_scratch_into_the_cache_dir(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("RIG_CACHE_DIR", str(tmp_path))
    k = native._load()
    assert k is not None and k.path.parent == tmp_path / "kernels" and k.path.is_file()
    sidecar = k.path.with_name(k.path.name + ".sha256")
    assert sorted(k.path.parent.iterdir()) == sorted([k.path, sidecar])  # no temporary left behind
    again = native._load()  # the built file is reused
    assert again is not None and again.path == k.path
    w, u = torch.ones(1, 1, 3), torch.ones(1, 3, 2)
    assert again.small_k(w, u).float().tolist() == [[[3.0, 3.0]]]


def test_no_compiler_or_disabled_means_no_kernels(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("RIG_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(native, "_compiler", lambda: None)
    assert native._load() is None
    monkeypatch.setenv("RIG_NATIVE_KERNELS", "0")
    assert native.kernels() is None


@needs_cc
def test_a_failing_build_warns_once_and_leaves_nothing(tmp_path, monkeypatch, caplog) -> None:
    bad = tmp_path / "kernels.c"
    bad.write_text("this is not C\n")
    monkeypatch.setenv("RIG_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(native, "SOURCE", bad)
    with caplog.at_level(logging.WARNING, logger="virdo.native"):
        assert native._load() is None
    assert "native Refine kernels not built" in caplog.text and "PyTorch ops" in caplog.text
    assert not list((tmp_path / "cache" / "kernels").iterdir())


@needs_cc
def test_a_broken_compiler_is_a_warning_not_a_crash(tmp_path, monkeypatch, caplog) -> None:
    fake = tmp_path / "fakecc"
    fake.write_text("#!/bin/sh\necho 'fakecc 1.0'\nexit 0\n")  # --version works, builds nothing
    fake.chmod(0o755)
    monkeypatch.setenv("RIG_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(native, "_compiler", lambda: str(fake))
    with caplog.at_level(logging.WARNING, logger="virdo.native"):
        assert native._load() is None
    assert "not built" in caplog.text


@pytest.mark.parametrize("dtype", ["bfloat16", "float32"])
def test_refine_with_and_without_fused_kernels_agree(kern: native.NativeKernels, dtype: str) -> None:
    """Same particles with the kernels and with the PyTorch ops they replace (bfloat16: up to its rounding;
    float32: up to the order of the sums)."""
    if dtype == "bfloat16" and not _native_bf16(torch.device("cpu")):
        pytest.skip("no native bfloat16 on this CPU")
    model = frozen_tiny_model(num_objects=1, num_contact_latents=2)
    cfg = model.cfg
    rng = np.random.default_rng(0)
    cloud = rng.normal(0, 0.3, (300, 3)).astype(np.float32)
    normals = cloud / np.linalg.norm(cloud, axis=1, keepdims=True)
    c0 = rng.normal(0, 0.05, (6, cfg.contact_dim)).astype(np.float32)
    pose = np.array([0.4, 0, 0.1, 0, 0, 0, 1], np.float32)
    out = {}
    for fused in (True, False):
        rc = RefineConfig(epochs=3, points=100, dtype=dtype, fused_kernels=fused)
        eng = RefineEngine(model, model.object_code(0), cloud, rc, np.random.default_rng(1))
        assert (eng.obj.kernels is not None) == fused
        out[fused] = eng.refine(c0, np.ones(6, np.float32), pose, cloud, normals)
    moved = np.abs(out[False].particles.numpy() - c0).max()
    assert moved > 1e-4
    tol = 0.05 if dtype == "bfloat16" else 1e-3
    assert np.abs(out[True].particles.numpy() - out[False].particles.numpy()).max() <= tol * moved
    assert torch.allclose(out[True].loss, out[False].loss, rtol=0.02 if dtype == "bfloat16" else 1e-5)


def test_compiler_lookup_prefers_cc_env(monkeypatch) -> None:
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("CC", cc)
    assert native._compiler() == cc
    monkeypatch.setenv("CC", "/nonexistent/cc")
    assert native._compiler() != "/nonexistent/cc"


def test_rounding_is_torch_s_including_nan_and_inf(kern: native.NativeKernels) -> None:
    vals = torch.tensor(
        [
            1.0,
            -2.5,
            1 + 2**-8,
            1 + 3 * 2**-9,
            3.0e38,
            -3.4e38,
            float("inf"),
            float("-inf"),
            float("nan"),
            1e-40,
        ]
    )
    nan_all_ones = torch.tensor([0x7FFFFFFF], dtype=torch.int32).view(torch.float32)
    vals = torch.cat([vals, nan_all_ones])
    u = vals.reshape(1, 1, -1)
    got = kern.small_k(torch.ones(1, 1, 1), u)[0, 0]
    want = vals.to(torch.bfloat16)
    finite = torch.isfinite(want)
    assert torch.equal(got[finite].view(torch.int16), want[finite].view(torch.int16))
    assert torch.equal(torch.isnan(got), torch.isnan(want)) and torch.equal(
        torch.isinf(got), torch.isinf(want)
    )


def test_cache_dir_order(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("RIG_CACHE_DIR", str(tmp_path / "a"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "b"))
    assert native.cache_dir() == tmp_path / "a"
    monkeypatch.delenv("RIG_CACHE_DIR")
    assert native.cache_dir() == tmp_path / "b" / "rig"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert native.cache_dir() == tmp_path / "home" / ".cache" / "rig"


@needs_cc
def test_an_unwritable_cache_is_a_warning(tmp_path, monkeypatch, caplog) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("RIG_CACHE_DIR", str(blocker))  # mkdir under a file fails
    with caplog.at_level(logging.WARNING, logger="virdo.native"):
        assert native._load() is None
    assert "not built" in caplog.text


@needs_cc
def test_the_cache_folders_are_made_private(tmp_path, monkeypatch) -> None:
    import stat

    monkeypatch.setenv("RIG_CACHE_DIR", str(tmp_path / "cache"))
    old = os.umask(0o002)  # a permissive umask (user private groups): the folders are 0700 anyway
    try:
        k = native._load()
    finally:
        os.umask(old)
    assert k is not None
    for d in (tmp_path / "cache", tmp_path / "cache" / "kernels"):
        assert stat.S_IMODE(d.stat().st_mode) == 0o700, d


@needs_cc
@pytest.mark.parametrize("which", ["cache", "kernels"])
def test_a_cache_folder_writable_by_others_is_refused(tmp_path, monkeypatch, caplog, which) -> None:
    monkeypatch.setenv("RIG_CACHE_DIR", str(tmp_path / "cache"))
    (tmp_path / "cache" / "kernels").mkdir(parents=True)
    (tmp_path / "cache" / ("kernels" if which == "kernels" else "")).chmod(0o777)
    with caplog.at_level(logging.WARNING, logger="virdo.native"):
        assert native._load() is None
    assert "writable by others (mode 777)" in caplog.text and "chmod 700" in caplog.text
    assert not list((tmp_path / "cache" / "kernels").iterdir()), "nothing built or loaded there"


@needs_cc
def test_a_cache_folder_of_another_user_is_refused(tmp_path, monkeypatch, caplog) -> None:
    monkeypatch.setenv("RIG_CACHE_DIR", str(tmp_path / "cache"))
    (tmp_path / "cache").mkdir(mode=0o700)
    someone_else = os.stat(tmp_path / "cache").st_uid + 1
    monkeypatch.setattr(native.os, "getuid", lambda: someone_else)  # the folder now belongs to another user
    with caplog.at_level(logging.WARNING, logger="virdo.native"):
        assert native._load() is None
    assert "belongs to user id" in caplog.text and "RIG_CACHE_DIR" in caplog.text
    assert not (tmp_path / "cache" / "kernels").exists()


@needs_cc
@pytest.mark.parametrize("tamper", ["replaced", "no_hash"])
def test_a_library_that_does_not_match_its_hash_is_never_loaded(
    tmp_path, monkeypatch, caplog, tamper
) -> None:
    monkeypatch.setenv("RIG_CACHE_DIR", str(tmp_path / "cache"))
    k = native._load()
    assert k is not None
    good = k.path.read_bytes()
    sidecar = k.path.with_name(k.path.name + ".sha256")
    if tamper == "replaced":
        k.path.write_bytes(good[:-1] + bytes([good[-1] ^ 0xFF]))  # one byte changed after the build
    else:
        sidecar.unlink()
    loaded: list[bytes] = []
    real_cdll = native.ctypes.CDLL

    def spy(name, *a, **kw):
        loaded.append(Path(name).read_bytes())
        return real_cdll(name, *a, **kw)

    monkeypatch.setattr(native.ctypes, "CDLL", spy)
    with caplog.at_level(logging.WARNING, logger="virdo.native"):
        again = native._load()
    assert ("does not match" if tamper == "replaced" else "no recorded hash") in caplog.text
    assert "rebuilding" in caplog.text
    assert again is not None and len(loaded) == 1
    import hashlib

    assert hashlib.sha256(loaded[0]).hexdigest() == sidecar.read_text().strip(), (
        "only a verified file is loaded"
    )
    w, u = torch.ones(1, 1, 3), torch.ones(1, 3, 2)
    assert again.small_k(w, u).float().tolist() == [[[3.0, 3.0]]]


def test_the_avx2_cap_builds_for_x86_64_v3(monkeypatch) -> None:
    monkeypatch.delenv("ATEN_CPU_CAPABILITY", raising=False)
    native_flags = native.build_flags()
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "avx2")
    capped = native.build_flags()
    if native.platform.machine() in ("x86_64", "AMD64"):
        assert "-march=native" in native_flags and "-march=x86-64-v3" in capped
        assert not any(f.startswith("-mprefer-vector-width") for f in capped)
    else:
        assert capped == native_flags
