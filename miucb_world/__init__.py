"""miucb's world side, and the numerics every miucb process shares.

numpy chooses its SIMD kernels by CPU when it loads: its AVX-512 kernels round some float64
results (exp, log and their kin) differently in the last bit from its AVX2 ones, and the BLAS
kernels OpenBLAS picks for np.dot differ likewise. A last bit decides a tie between two plans,
and one tie broken the other way sends a robot elsewhere, so the same seed gave another mission
on an AVX-512 machine. Every miucb package, before numpy loads, asks for the AVX2 kernels
(`NPY_DISABLE_CPU_FEATURES`, `OPENBLAS_CORETYPE`; read once, at numpy's import): a seed is the
same mission on any x86-64 machine with AVX2. A program that imports numpy before miucb keeps
what numpy chose; the processes it starts do not (docs/architecture.md, "Numerics")."""

from __future__ import annotations

import os
import platform
import sys

# numpy >= 2.4 names the level X86_V4; older numpy the single AVX-512 features. Names a numpy
# does not know are ignored by it; baseline features cannot be disabled and are not listed.
AVX512 = ("X86_V4", "AVX512F", "AVX512CD", "AVX512_KNL", "AVX512_KNM", "AVX512_SKX",
          "AVX512_CLX", "AVX512_CNL", "AVX512_ICL", "AVX512_SPR")
NUMPY_ENV = "NPY_DISABLE_CPU_FEATURES"
OPENBLAS_ENV = "OPENBLAS_CORETYPE"  # numpy's BLAS (np.dot, @) picks its kernels by CPU too


def openblas_core() -> str | None:
    """The OpenBLAS core miucb asks for: Haswell (its AVX2 kernels) on an x86-64 CPU with AVX2;
    None elsewhere, where there is no such core to ask for."""
    if platform.machine() not in ("x86_64", "AMD64"):
        return None
    try:
        with open("/proc/cpuinfo") as f:
            return "Haswell" if " avx2" in f.read(1 << 16) else None
    except OSError:
        return None


def pin_numpy_simd() -> bool:
    """Add the AVX-512 features to numpy's disabled list, for this process if numpy has not
    loaded yet and for every process it starts; True if this process's numpy is (or will
    be) without them."""
    have = [f for f in os.environ.get(NUMPY_ENV, "").replace(",", " ").split() if f]
    pinned = "numpy" not in sys.modules or not avx512_in_use()
    os.environ[NUMPY_ENV] = ",".join(dict.fromkeys([*have, *AVX512]))
    core = openblas_core()
    if core:
        os.environ.setdefault(OPENBLAS_ENV, core)
    return pinned


def avx512_in_use() -> list[str]:
    """The AVX-512 targets this process's numpy dispatches to (empty when pinned, or on a CPU
    without them)."""
    from numpy._core import _multiarray_umath as m

    return [f for f in m.__cpu_dispatch__ if f in AVX512 and m.__cpu_features__.get(f)]


pin_numpy_simd()
