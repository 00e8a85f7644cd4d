"""numerics.py's compiled loops (numba, cached beside this file). No fast-math anywhere: each
operation is rounded as written, so the bits do not depend on the CPU numba compiles for."""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import types
from numba.extending import intrinsic


@intrinsic
def _fma(typingctx, a, b, c):
    """a * b + c rounded once (llvm.fma: the instruction where the CPU has it, the C library's
    correctly rounded fma where it does not; the same bits either way)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        return builder.fma(*args)

    return sig, codegen


@numba.njit(cache=True, nogil=True)
def exp(x):
    out = np.empty_like(x)
    for i in range(len(x)):
        out[i] = math.exp(x[i])
    return out


@numba.njit(cache=True, nogil=True)
def log(x):
    out = np.empty_like(x)
    for i in range(len(x)):
        out[i] = math.log(x[i])
    return out


@numba.njit(cache=True, nogil=True)
def log1p(x):
    out = np.empty_like(x)
    for i in range(len(x)):
        out[i] = math.log1p(x[i])
    return out


@numba.njit(cache=True, nogil=True)
def expm1(x):
    out = np.empty_like(x)
    for i in range(len(x)):
        out[i] = math.expm1(x[i])
    return out


@numba.njit(cache=True, nogil=True)
def logaddexp(x, y):
    out = np.empty_like(x)
    for i in range(len(x)):
        a, b = x[i], y[i]
        if a == b:
            out[i] = a + 0.693147180559945309417232121458176568  # ln 2, as numpy's NPY_LOGE2
        else:
            d = a - b
            if d > 0:
                out[i] = a + math.log1p(math.exp(-d))
            elif d <= 0:
                out[i] = b + math.log1p(math.exp(d))
            else:  # nan
                out[i] = d
    return out


@numba.njit(cache=True, nogil=True)
def dot(x, y):
    n = len(x)
    n1 = n & -16
    acc = np.zeros(16)
    for i in range(0, n1, 16):  # four accumulators of four lanes, fused multiply-adds
        for k in range(16):
            acc[k] = _fma(x[i + k], y[i + k], acc[k])
    s = 0.0
    if n1:  # each accumulator's halves, then the four, then the two lanes
        s0 = ((acc[0] + acc[2]) + (acc[4] + acc[6])) + ((acc[8] + acc[10]) + (acc[12] + acc[14]))
        s1 = ((acc[1] + acc[3]) + (acc[5] + acc[7])) + ((acc[9] + acc[11]) + (acc[13] + acc[15]))
        s = s0 + s1
    for i in range(n1, n):
        s += y[i] * x[i]
    return s


@numba.njit(cache=True, nogil=True)
def vecmat(w, m):
    out = np.zeros(m.shape[1])
    for k in range(m.shape[0]):
        wk = w[k]
        for j in range(m.shape[1]):
            out[j] += wk * m[k, j]
    return out


@numba.njit(cache=True, nogil=True)
def convolve(a, k):
    ry, rx = k.shape[0] // 2, k.shape[1] // 2
    h, w = a.shape
    out = np.zeros((h, w))
    for y0 in range(h):  # each input cell's share added to the outputs in raster order
        for x0 in range(w):
            v = a[y0, x0]
            if v == 0.0:  # adds nothing
                continue
            for i in range(k.shape[0]):
                y = y0 + i - ry
                if y < 0 or y >= h:
                    continue
                for j in range(k.shape[1]):
                    x = x0 + j - rx
                    if 0 <= x < w:
                        out[y, x] += v * k[i, j]
    return out
