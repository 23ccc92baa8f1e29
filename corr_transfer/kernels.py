"""The same figures on every x86-64 machine with AVX2: pin the numeric libraries' CPU kernels.

torch (its own vectorised kernels, and MKL for matrix products) and numpy (its ufuncs, and
OpenBLAS) choose their kernels by the CPU they find, and kernels of different vector widths round differently.
Training amplifies a last-bit difference over thousands of steps into another model: forcing
torch's kernels from AVX2 to its oldest set, on one machine, moved experiment C's weights after
200 steps, and the whole demo's report differed between two machines running the same code. So
corr_transfer asks every library for its AVX2 path, which every x86-64 CPU of the last decade
has. A value the user set wins; nothing is pinned on a CPU without AVX2 or off x86-64.

The libraries read these variables when they load, so pin_cpu_kernels must run before numpy or
torch are imported: the console scripts do it first (corr_transfer.entry_points), as does the test
suite (test/conftest.py), whose subprocesses inherit the variables. Importing corr_transfer does
not: a library that changed its host process on import would surprise. A program of your own that
wants the same figures calls pin_cpu_kernels() before importing numpy or torch.
"""

from __future__ import annotations

import os
import platform
from collections.abc import MutableMapping

PINNED = {
    "ATEN_CPU_CAPABILITY": "avx2",  # torch's own kernels (elementwise, reductions, the fused Adam)
    "MKL_CBWR": "AVX2,STRICT",  # MKL's matrix products; STRICT: independent of memory alignment
    "ONEDNN_MAX_CPU_ISA": "AVX2",  # oneDNN, which torch uses for some operators
    "OPENBLAS_CORETYPE": "Haswell",  # numpy's OpenBLAS (the first AVX2 core it knows)
    "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR",  # numpy's own ufunc kernels: AVX2 at most
}


def cpu_has_avx2(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """Whether this is an x86-64 CPU with AVX2 and FMA (False where that cannot be read)."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return False
    try:
        with open(cpuinfo, encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return {"avx2", "fma"} <= flags
    except OSError:
        return False
    return False


def pin_cpu_kernels(environ: MutableMapping[str, str] = os.environ, cpuinfo: str = "/proc/cpuinfo") -> dict[str, str]:
    """Set each of PINNED that is not set yet; return what was set (nothing without AVX2)."""
    if not cpu_has_avx2(cpuinfo):
        return {}
    added = {k: v for k, v in PINNED.items() if k not in environ}
    environ.update(added)
    return added


def cpu_model(cpuinfo: str = "/proc/cpuinfo") -> str:
    """The CPU's model name ('' where it cannot be read)."""
    try:
        with open(cpuinfo, encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def kernel_description() -> str:
    """Which kernels this process uses, for a report: torch's capability and the pinned variables."""
    import torch

    settings = ", ".join(f"{k}={os.environ[k]}" for k in PINNED if k in os.environ) or "none pinned"
    return f"torch CPU kernels {torch.backends.cpu.get_cpu_capability()} ({settings})"
