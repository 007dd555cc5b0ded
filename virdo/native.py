"""Fused CPU kernels for Refine (``virdo/kernels.c``), compiled on first use and called through ctypes.

The filter's bfloat16 path on CPU spends much of its time in passes over few-MB activation tensors that a
GEMM library handles badly or that PyTorch runs as separate ops: products with an inner dimension of 3
(D's first layer, ``W_{L-1}^T v`` and the like) each followed by a ReLU mask. The kernels do such a chain in
one pass (``kernels.c`` says what each computes); :mod:`virdo.filter` uses them where they apply and falls
back to PyTorch ops when they are not available.

**Build.** On first use :func:`kernels` compiles ``kernels.c`` with the C compiler (``$CC``, else ``cc``,
``gcc`` or ``clang``; ``-O3 -march=native``) into a shared library in the cache directory
(``$RIG_CACHE_DIR``, else ``$XDG_CACHE_HOME/rig``, else ``~/.cache/rig``), named by a hash of the source,
the compiler's version, the flags and this CPU's model and feature flags, so a library is never loaded on a
machine it was not built for. It takes well under a second; later processes load the built file. Without
a compiler, on a platform other than Linux/macOS x86_64 or arm64, or with ``RIG_NATIVE_KERNELS=0``, there
are no kernels (``None``) and the filter uses PyTorch ops for the same numbers (up to bfloat16 rounding).
A failed build is reported once as a warning with the compiler's message.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

import torch
from torch import Tensor

__all__ = ["NativeKernels", "cache_dir", "kernels"]

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("kernels.c")
FLAGS = ("-O3", "-march=native", "-mprefer-vector-width=512", "-fPIC", "-shared", "-std=c99")
_LOCK = threading.Lock()
_LOADED: dict[str, NativeKernels | None] = {}

_i64, _ptr = ctypes.c_int64, ctypes.c_void_p
_MACHINES = ("x86_64", "AMD64", "arm64", "aarch64")


def cache_dir() -> Path:
    """Where built kernels are kept: ``$RIG_CACHE_DIR``, ``$XDG_CACHE_HOME/rig`` or ``~/.cache/rig`` (a
    per-user folder in the temporary directory where there is no home)."""
    if os.environ.get("RIG_CACHE_DIR"):
        return Path(os.environ["RIG_CACHE_DIR"])
    if os.environ.get("XDG_CACHE_HOME"):
        return Path(os.environ["XDG_CACHE_HOME"]) / "rig"
    try:
        return Path.home() / ".cache" / "rig"
    except RuntimeError:  # no home directory to be found
        return Path(tempfile.gettempdir()) / f"rig-cache-{os.getuid() if hasattr(os, 'getuid') else 0}"


class NativeKernels:
    """The loaded library's functions, with the checks that make a call safe (dtypes, shapes,
    contiguity: a wrong pointer would read or write outside a tensor)."""

    def __init__(self, lib: ctypes.CDLL, path: Path) -> None:
        self.path = path
        self._small_k = lib.rig_small_k
        self._small_k.argtypes = [_i64, _i64, _i64, _i64, _ptr, _ptr, _i64, _ptr, _ptr, ctypes.c_int, _ptr]
        self._small_k.restype = ctypes.c_int
        self._bias_relu = lib.rig_bias_relu
        self._bias_relu.argtypes = [_i64, _i64, _i64, _ptr, _ptr]
        self._bias_relu.restype = None

    def small_k(
        self,
        w: Tensor,
        u: Tensor,
        bias: Tensor | None = None,
        mask: Tensor | None = None,
        relu: bool = False,
    ) -> Tensor:
        """``post(bias + w @ u)`` as a new bfloat16 ``(B, R, P)`` tensor, computed in float32.

        ``w (B, R, K)`` float32 with ``K <= 8``; ``u (B, K, P)`` or ``(1, K, P)`` (shared) float32; ``bias
        (B, R)`` float32; ``post``: keep where ``mask (B, R, P)`` bfloat16 ``> 0`` (ReLU's backward), else
        ``relu``, else nothing."""
        b, r, k = w.shape
        if u.dim() != 3 or u.shape[1] != k or u.shape[0] not in (1, b):
            raise ValueError(f"small_k: u must be (B | 1, {k}, P), got {tuple(u.shape)}")
        p = u.shape[2]
        _check(w, torch.float32, (b, r, k), "w")
        _check(u, torch.float32, tuple(u.shape), "u")
        if bias is not None:
            _check(bias, torch.float32, (b, r), "bias")
        if mask is not None:
            _check(mask, torch.bfloat16, (b, r, p), "mask")
        out = torch.empty(b, r, p, dtype=torch.bfloat16)
        rc = self._small_k(
            b,
            r,
            k,
            p,
            w.data_ptr(),
            u.data_ptr(),
            0 if u.shape[0] == 1 else k * p,
            None if bias is None else bias.data_ptr(),
            None if mask is None else mask.data_ptr(),
            int(relu),
            out.data_ptr(),
        )
        if rc != 0:
            raise ValueError(f"small_k: inner dimension K = {k} not supported (1..8)")
        return out

    def bias_relu_(self, x: Tensor, bias: Tensor) -> Tensor:
        """``x = relu(x + bias[..., None])`` in place: ``x (B, R, P)`` bfloat16, ``bias (B, R)`` float32."""
        b, r, p = x.shape
        _check(x, torch.bfloat16, (b, r, p), "x")
        _check(bias, torch.float32, (b, r), "bias")
        self._bias_relu(b, r, p, x.data_ptr(), bias.data_ptr())
        return x


def _check(t: Tensor, dtype: torch.dtype, shape: tuple[int, ...], name: str) -> None:
    if t.dtype != dtype or tuple(t.shape) != shape or not t.is_contiguous() or t.device.type != "cpu":
        raise ValueError(
            f"native kernel argument {name}: need a contiguous CPU {dtype} tensor of shape {shape}, got "
            f"{t.dtype} {tuple(t.shape)} (contiguous: {t.is_contiguous()}, device: {t.device})"
        )


def kernels() -> NativeKernels | None:
    """The kernels, built and loaded once per process; ``None`` where they are not available (module
    doc)."""
    if os.environ.get("RIG_NATIVE_KERNELS", "1").strip().lower() in ("0", "false", "no", "off"):
        return None
    key = str(SOURCE)
    with _LOCK:
        if key not in _LOADED:
            _LOADED[key] = _load()
        return _LOADED[key]


def _compiler() -> str | None:
    for cand in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if cand and shutil.which(cand):
            return cand
    return None


def _machine_id() -> str:
    """CPU model and feature flags (what ``-march=native`` compiles for)."""
    parts = [platform.system(), platform.machine()]
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("model name", "flags", "Features", "CPU part")):
                parts.append(line)
                if len(parts) > 5:
                    break
    except OSError:
        parts.append(platform.processor())
    return "\n".join(parts)


def _load() -> NativeKernels | None:
    if platform.system() not in ("Linux", "Darwin") or platform.machine() not in _MACHINES:
        return None
    cc = _compiler()
    if cc is None or not SOURCE.is_file():
        return None
    flags = list(FLAGS)
    if platform.machine() in ("arm64", "aarch64"):
        flags = [f for f in flags if not f.startswith("-mprefer-vector-width")]
    try:
        version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    digest = hashlib.sha256()
    for part in (SOURCE.read_bytes(), version.encode(), " ".join(flags).encode(), _machine_id().encode()):
        digest.update(part)
        digest.update(b"\0")
    target = cache_dir() / "kernels" / f"virdo-{digest.hexdigest()[:20]}.so"
    if not target.is_file():
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
                built = Path(tmp) / target.name
                proc = subprocess.run(
                    [cc, *flags, "-o", str(built), str(SOURCE)], capture_output=True, text=True, timeout=120
                )
                if proc.returncode != 0:
                    log.warning(
                        "native Refine kernels not built (%s failed; the filter uses PyTorch ops): %s",
                        cc,
                        (proc.stderr or proc.stdout).strip()[-2000:],
                    )
                    return None
                os.replace(built, target)  # atomic: a concurrent process sees the whole file or none
        except (OSError, subprocess.SubprocessError) as err:
            log.warning("native Refine kernels not built (%s; the filter uses PyTorch ops)", err)
            return None
    try:
        return NativeKernels(ctypes.CDLL(str(target)), target)
    except OSError as err:
        log.warning("native Refine kernels not loaded from %s (%s; the filter uses PyTorch ops)", target, err)
        return None
