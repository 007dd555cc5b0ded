"""What machine a benchmark ran on: CPU model, its vector extensions, cores, torch threads, GPU.

Every benchmark prints :func:`describe` beside its figures, so that figures from an AVX2-only CPU and one
with AVX-512 / AMX (several times faster bf16 products) are never confused. Also honours the caps a run
may have set: ``ATEN_CPU_CAPABILITY`` (PyTorch's kernels) and ``ONEDNN_MAX_CPU_ISA`` (oneDNN's).
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

#: vector extensions worth naming (what decides the speed of float32 and bf16 products here)
EXTENSIONS = ("avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_bf16", "amx_tile")


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_extensions() -> list[str]:
    """The :data:`EXTENSIONS` the CPU reports (Linux ``/proc/cpuinfo`` flags)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                return [e for e in EXTENSIONS if e in flags]
    except OSError:
        pass
    return []


def describe() -> str:
    """One line: CPU model, extensions, cores, torch threads, caps, and the GPU if CUDA has one."""
    import torch

    parts = [
        f"CPU {cpu_model()} ({', '.join(cpu_extensions()) or 'no AVX2'}), {os.cpu_count()} cores, "
        f"torch {torch.__version__} with {torch.get_num_threads()} threads"
    ]
    caps = [f"{k}={os.environ[k]}" for k in ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA") if k in os.environ]
    if caps:
        parts.append("capped: " + " ".join(caps))
    if torch.cuda.is_available():
        parts.append(f"GPU {torch.cuda.get_device_name(0)}")
    return "; ".join(parts)


if __name__ == "__main__":
    print(describe())
