"""Fused CPU kernels for Refine (``virdo/kernels.c``), compiled on first use and called through ctypes.

The filter's bfloat16 path on CPU spends much of its time in passes over few-MB activation tensors that a
GEMM library handles badly or that PyTorch runs as separate ops: products with an inner dimension of 3
(D's first layer, ``W_{L-1}^T v`` and the like) each followed by a ReLU mask. The kernels do such a chain in
one pass (``kernels.c`` says what each computes); :mod:`virdo.filter` uses them where they apply and falls
back to PyTorch ops when they are not available.

**Build.** On first use :func:`kernels` compiles ``kernels.c`` with the C compiler (``$CC``, else ``cc``,
``gcc`` or ``clang``; ``-O3 -march=native``, or ``-march=x86-64-v3`` under ``ATEN_CPU_CAPABILITY=avx2``:
:func:`build_flags`) into a shared library in the cache directory
(``$RIG_CACHE_DIR``, else ``$XDG_CACHE_HOME/rig``, else ``~/.cache/rig``), named by a hash of the source,
the compiler's version, the flags and this CPU's model and feature flags, so a library is never loaded on a
machine it was not built for. It takes well under a second; later processes load the built file.

**Trust.** The cache folder and its ``kernels`` folder are created ``0700``; an existing one owned by another
user, or writable by group or others, is refused (no kernels, a warning that says how to fix it), since
whoever can write there could put code into this process. Next to each library its SHA-256 is kept
(``<name>.so.sha256``, written after the build); before ``ctypes`` loads a library its content is hashed
(through the same open file that is then loaded, on Linux) and must match, else it is rebuilt. Without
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
import stat
import subprocess
import tempfile
import threading
from pathlib import Path

import torch
from torch import Tensor

__all__ = ["NativeKernels", "build_flags", "cache_dir", "kernels", "private_folder"]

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
        self._small_k_f32 = lib.rig_small_k_f32
        self._small_k_f32.argtypes = self._small_k.argtypes
        self._small_k_f32.restype = ctypes.c_int
        self._bias_relu_f32 = lib.rig_bias_relu_f32
        self._bias_relu_f32.argtypes = self._bias_relu.argtypes
        self._bias_relu_f32.restype = None

    def small_k(
        self,
        w: Tensor,
        u: Tensor,
        bias: Tensor | None = None,
        mask: Tensor | None = None,
        relu: bool = False,
        dtype: torch.dtype = torch.bfloat16,
    ) -> Tensor:
        """``post(bias + w @ u)`` as a new ``(B, R, P)`` tensor of ``dtype`` (bfloat16 or float32), computed
        in float32.

        ``w (B, R, K)`` float32 with ``K <= 8``; ``u (B, K, P)`` or ``(1, K, P)`` (shared) float32; ``bias
        (B, R)`` float32; ``post``: keep where ``mask (B, R, P)`` (of ``dtype``) ``> 0`` (ReLU's backward),
        else ``relu``, else nothing."""
        if dtype not in (torch.bfloat16, torch.float32):
            raise ValueError(f"small_k: dtype must be bfloat16 or float32, got {dtype}")
        b, r, k = w.shape
        if u.dim() != 3 or u.shape[1] != k or u.shape[0] not in (1, b):
            raise ValueError(f"small_k: u must be (B | 1, {k}, P), got {tuple(u.shape)}")
        p = u.shape[2]
        _check(w, torch.float32, (b, r, k), "w")
        _check(u, torch.float32, tuple(u.shape), "u")
        if bias is not None:
            _check(bias, torch.float32, (b, r), "bias")
        if mask is not None:
            _check(mask, dtype, (b, r, p), "mask")
        out = torch.empty(b, r, p, dtype=dtype)
        rc = (self._small_k if dtype == torch.bfloat16 else self._small_k_f32)(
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
        """``x = relu(x + bias[..., None])`` in place: ``x (B, R, P)`` bfloat16 or float32, ``bias (B, R)``
        float32."""
        b, r, p = x.shape
        f32 = x.dtype == torch.float32
        _check(x, torch.float32 if f32 else torch.bfloat16, (b, r, p), "x")
        _check(bias, torch.float32, (b, r), "bias")
        (self._bias_relu_f32 if f32 else self._bias_relu)(b, r, p, x.data_ptr(), bias.data_ptr())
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


def build_flags() -> list[str]:
    """The compiler flags: :data:`FLAGS`, or with ``ATEN_CPU_CAPABILITY=avx2`` (PyTorch's own cap, how a
    benchmark measures the AVX2 figure on a newer CPU) built for x86-64-v3 (AVX2 + FMA) instead of this
    CPU's every extension."""
    flags = list(FLAGS)
    if platform.machine() in ("arm64", "aarch64"):
        flags = [f for f in flags if not f.startswith("-mprefer-vector-width")]
    elif os.environ.get("ATEN_CPU_CAPABILITY", "").lower() == "avx2":
        flags = ["-march=x86-64-v3" if f == "-march=native" else f for f in flags]
        flags = [f for f in flags if not f.startswith("-mprefer-vector-width")]
    return flags


def _load() -> NativeKernels | None:
    if platform.system() not in ("Linux", "Darwin") or platform.machine() not in _MACHINES:
        return None
    cc = _compiler()
    if cc is None or not SOURCE.is_file():
        return None
    flags = build_flags()
    try:
        version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    digest = hashlib.sha256()
    for part in (SOURCE.read_bytes(), version.encode(), " ".join(flags).encode(), _machine_id().encode()):
        digest.update(part)
        digest.update(b"\0")
    folder = cache_dir() / "kernels"
    try:
        private_folder(cache_dir())
        private_folder(folder)
    except OSError as err:
        log.warning("native Refine kernels not built or loaded (%s; the filter uses PyTorch ops)", err)
        return None
    target = folder / f"virdo-{digest.hexdigest()[:20]}.so"
    if target.is_file():
        try:
            return _load_verified(target)
        except _Unverified as err:
            log.warning("native Refine kernels: %s; rebuilding it", err)
        except OSError as err:
            log.warning(
                "native Refine kernels not loaded from %s (%s; the filter uses PyTorch ops)", target, err
            )
            return None
    try:
        with tempfile.TemporaryDirectory(dir=folder) as tmp:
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
            os.chmod(built, 0o700)  # whatever the umask: writable by this user only
            sidecar = Path(tmp) / (target.name + HASH_SUFFIX)
            sidecar.write_text(hashlib.sha256(built.read_bytes()).hexdigest() + "\n")
            os.chmod(sidecar, 0o600)
            # hash first, then the library: a concurrent process sees a pair that matches, or a mismatch it
            # rebuilds; each rename is atomic
            os.replace(sidecar, target.with_name(target.name + HASH_SUFFIX))
            os.replace(built, target)
    except (OSError, subprocess.SubprocessError) as err:
        log.warning("native Refine kernels not built (%s; the filter uses PyTorch ops)", err)
        return None
    try:
        return _load_verified(target)
    except (OSError, _Unverified) as err:
        log.warning("native Refine kernels not loaded from %s (%s; the filter uses PyTorch ops)", target, err)
        return None


HASH_SUFFIX = ".sha256"


class _Unverified(Exception):
    """A library whose content does not match the hash recorded when it was built (or has none)."""


def private_folder(path: Path) -> Path:
    """Make ``path`` (mode ``0700``, parents as needed) or check an existing one: a directory owned by this
    user and not writable by group or others. Raises :class:`OSError` saying what is wrong and what to do."""
    path = Path(path)
    if not path.exists():
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(path, 0o700)  # the umask may only take bits away; make it exactly 0700
    st = os.stat(path)
    if not stat.S_ISDIR(st.st_mode):
        raise OSError(f"{path} is not a folder")
    if st.st_uid != os.getuid():
        raise OSError(
            f"the cache folder {path} belongs to user id {st.st_uid}, not to this user ({os.getuid()}); "
            "whoever owns it could put code into this process: set RIG_CACHE_DIR to a folder of your own"
        )
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise OSError(
            f"the cache folder {path} is writable by others (mode {stat.S_IMODE(st.st_mode):o}); "
            f"run `chmod 700 {path}` or set RIG_CACHE_DIR to a private folder"
        )
    return path


def _load_verified(target: Path) -> NativeKernels:
    """Load ``target`` after checking that its content matches ``<target>.sha256``. On Linux the very file
    that was hashed is loaded (through ``/proc/self/fd``), so it cannot be swapped in between."""
    sidecar = target.with_name(target.name + HASH_SUFFIX)
    try:
        expected = sidecar.read_text().strip()
    except OSError as err:
        raise _Unverified(f"{target} has no recorded hash ({sidecar.name})") from err
    fd = os.open(target, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0))
    try:
        st = os.fstat(fd)
        if (
            not stat.S_ISREG(st.st_mode)
            or st.st_uid != os.getuid()
            or st.st_mode & (stat.S_IWGRP | stat.S_IWOTH)
        ):
            raise _Unverified(f"{target} is not a regular file of this user writable only by it")
        h = hashlib.sha256()
        with os.fdopen(os.dup(fd), "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        if h.hexdigest() != expected:
            raise _Unverified(f"{target} does not match the hash recorded when it was built")
        via_fd = f"/proc/self/fd/{fd}"
        name = via_fd if platform.system() == "Linux" and os.path.exists(via_fd) else str(target)
        return NativeKernels(ctypes.CDLL(name), target)
    finally:
        os.close(fd)
