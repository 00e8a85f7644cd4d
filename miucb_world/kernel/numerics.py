"""The float64 functions whose last bit decides between plans, computed the same on every CPU.

numpy picks SIMD kernels by CPU when it loads: with AVX-512 its exp, log, log1p and expm1
round some results differently in the last bit from the C library's, and the BLAS behind
np.dot picks its kernel by CPU too. A last bit decides a tie between two plans, and one tie
broken the other way sends a robot elsewhere, so a seed gave another mission on another CPU,
or in a process that had loaded numpy before miucb could ask for the AVX2 kernels (a Dask
worker, a notebook). Every value a plan depends on goes through these functions instead:

- `exp`, `log`, `log1p`, `expm1`, `logaddexp`: the C library's, element by element (what
  numpy computes without AVX-512, so a seed's mission is what it was when numpy was pinned);
- `dot`: the order of OpenBLAS's Haswell kernel (16 products at a time in four fused
  multiply-add accumulators of four lanes, then the tail one by one), the BLAS numpy used here;
- `vecmat` and `convolve`: plain loops in a fixed order, where numpy's BLAS and FFT choose
  kernels by CPU (its FFT gives other bits without AVX2).

They are compiled by numba with no fast-math, so LLVM may neither reassociate nor contract:
the same bits whatever CPU numba compiles for (tests/test_numerics.py compiles them for a
generic x86-64 and compares). numba is imported on the first call, not at import.
"""

from __future__ import annotations

import numpy as np

_k = None  # the compiled functions, once built


def _load():
    global _k
    if _k is None:
        from . import _numerics_compiled

        _k = _numerics_compiled
    return _k


def _unary(name: str, x, out: np.ndarray | None):
    f = getattr(_load(), name)
    if out is None and type(x) is np.ndarray and x.ndim == 1 and x.dtype == np.float64:
        return f(x)  # the common case, without copies
    if np.ndim(x) == 0 and out is None:
        return float(f(np.array([x], dtype=np.float64))[0])
    a = np.ascontiguousarray(x, dtype=np.float64)
    r = f(a.reshape(-1)).reshape(a.shape)
    if out is None:
        return r
    out[...] = r
    return out


def exp(x, out: np.ndarray | None = None):
    """e**x per element (the C library's exp)."""
    return _unary("exp", x, out)


def log(x, out: np.ndarray | None = None):
    """ln x per element (the C library's log; -inf at 0, nan below)."""
    return _unary("log", x, out)


def log1p(x, out: np.ndarray | None = None):
    """ln(1 + x) per element (the C library's log1p)."""
    return _unary("log1p", x, out)


def expm1(x, out: np.ndarray | None = None):
    """e**x - 1 per element (the C library's expm1)."""
    return _unary("expm1", x, out)


def logaddexp(x, y) -> np.ndarray:
    """ln(e**x + e**y) per element, as numpy's npy_logaddexp computes it from the C
    library's exp and log1p."""
    a, b = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
    shape = a.shape
    r = _load().logaddexp(np.ascontiguousarray(a).reshape(-1),
                          np.ascontiguousarray(b).reshape(-1))
    return r.reshape(shape)


def dot(x, y) -> float:
    """sum x_i y_i of two 1-D arrays, in OpenBLAS's Haswell order."""
    a = np.ascontiguousarray(x, dtype=np.float64)
    b = np.ascontiguousarray(y, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"dot takes two 1-D arrays of one length, not {a.shape} and {b.shape}")
    return float(_load().dot(a, b))


def vecmat(w, m) -> np.ndarray:
    """w @ m for w of shape (k,) and m of shape (k, n): the rows of m weighted and added in
    row order, per column (a fixed order; numpy's BLAS gemv picks its own by CPU)."""
    w = np.ascontiguousarray(w, dtype=np.float64)
    m = np.ascontiguousarray(m, dtype=np.float64)
    if w.ndim != 1 or m.ndim != 2 or m.shape[0] != len(w):
        raise ValueError(f"vecmat takes (k,) and (k, n), not {w.shape} and {m.shape}")
    return _load().vecmat(w, m)


def convolve(a, k) -> np.ndarray:
    """The 2-D convolution of `a` with an odd-sized kernel `k`, the same size as `a`, zero
    outside: each nonzero cell of `a` adds its share to the outputs, in raster order."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    k = np.ascontiguousarray(k, dtype=np.float64)
    if a.ndim != 2 or k.ndim != 2 or k.shape[0] % 2 == 0 or k.shape[1] % 2 == 0:
        raise ValueError(f"convolve takes a 2-D array and an odd-sized 2-D kernel, not "
                         f"{a.shape} and {k.shape}")
    return _load().convolve(a, k)


def warm_up() -> None:
    """Load every compiled function now (numba's import and its cache, about 0.7 s here), so
    that a process pays it at start-up and not in its first step."""
    x = np.ones(2)
    for f in (exp, log, log1p, expm1):
        f(x)
    logaddexp(x, x)
    dot(x, x)
    vecmat(x, np.ones((2, 2)))
    convolve(np.ones((1, 1)), np.ones((1, 1)))
