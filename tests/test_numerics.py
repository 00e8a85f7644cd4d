"""A seed is the same mission on every CPU and whatever a process imported first: every float a
plan depends on goes through miucb_world/kernel/numerics.py. Its functions against brute force
(the C library through Python's math module, exact rational arithmetic), and whole missions
with numpy's SIMD kernels and numba's target changed under them."""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
from fractions import Fraction

import numpy as np
import pytest

from miucb_world.kernel import numerics

from .conftest import ROOT

RNG = np.random.default_rng(7)


@pytest.mark.parametrize("name, x", [
    ("exp", np.concatenate([RNG.uniform(-745, 709, 3000), RNG.uniform(-1e-9, 1e-9, 100),
                            [0.0, -0.0, -np.inf, np.inf]])),
    ("log", np.concatenate([RNG.exponential(10.0, 3000), RNG.uniform(0, 1e-300, 50),
                            [1.0, np.inf]])),
    ("log1p", np.concatenate([-RNG.uniform(0, 1, 3000), RNG.exponential(5.0, 1000),
                              RNG.uniform(-1e-12, 1e-12, 100), [0.0]])),
    ("expm1", np.concatenate([RNG.uniform(-40, 5, 3000), RNG.uniform(-1e-9, 1e-9, 100),
                              [0.0, -np.inf]])),
])
def test_each_function_is_the_c_librarys(name, x):
    want = np.array([getattr(math, name)(v) for v in x.tolist()])
    got = getattr(numerics, name)(x)
    assert got.shape == x.shape and got.tobytes() == want.tobytes()
    assert getattr(numerics, name)(float(x[3])) == want[3]  # a scalar in, a float out
    grid = x[:12].reshape(3, 4)
    assert getattr(numerics, name)(grid).tobytes() == want[:12].reshape(3, 4).tobytes()
    out = np.empty(12)
    assert getattr(numerics, name)(x[:12], out=out) is out and out.tobytes() == want[
        :12].tobytes()


def test_log_edges_and_logaddexp_as_numpy_defines_it():
    with np.errstate(divide="ignore", invalid="ignore"):
        assert numerics.log(np.array([0.0]))[0] == -math.inf
        assert math.isnan(numerics.log(np.array([-1.0]))[0])
        assert numerics.log1p(np.array([-1.0]))[0] == -math.inf
        assert numerics.exp(800.0) == math.inf and numerics.expm1(-math.inf) == -1.0
    x, y = RNG.normal(0, 30, 2000), RNG.normal(0, 30, 2000)
    y[:10] = x[:10]
    want = [a + math.log(2) if a == b else max(a, b) + math.log1p(math.exp(-abs(a - b)))
            for a, b in zip(x.tolist(), y.tolist(), strict=True)]
    assert numerics.logaddexp(x, y).tolist() == want
    assert numerics.logaddexp(x[:6].reshape(2, 3), 0.5).shape == (2, 3)


def _fma(a: float, b: float, c: float) -> float:
    return float(Fraction(a) * Fraction(b) + Fraction(c))  # rounded once, as fma is


def _dot_in_haswell_order(x: list[float], y: list[float]) -> float:
    """The documented order, written out: 16 at a time into four accumulators of four lanes
    by fused multiply-add, each accumulator's halves, the four, the two lanes; then the tail."""
    n1 = len(x) & -16
    acc = [0.0] * 16
    for i in range(0, n1, 16):
        for k in range(16):
            acc[k] = _fma(x[i + k], y[i + k], acc[k])
    s = 0.0
    if n1:
        lane = [((acc[j] + acc[j + 2]) + (acc[j + 4] + acc[j + 6]))
                + ((acc[j + 8] + acc[j + 10]) + (acc[j + 12] + acc[j + 14])) for j in (0, 1)]
        s = lane[0] + lane[1]
    for i in range(n1, len(x)):
        s += y[i] * x[i]
    return s


def test_dot_adds_in_the_documented_order_and_to_rounding_of_the_exact_sum():
    for n in [*range(0, 40), 47, 64, 100, 333]:
        x = RNG.standard_normal(n) * RNG.random(n)
        y = RNG.random(n) * 10 ** RNG.uniform(-3, 3, n)
        got = numerics.dot(x, y)
        assert got == _dot_in_haswell_order(x.tolist(), y.tolist())
        exact = float(sum(Fraction(a) * Fraction(b) for a, b in zip(x.tolist(), y.tolist(),
                                                                      strict=True)))
        assert got == pytest.approx(exact, rel=1e-12, abs=1e-300)
    with pytest.raises(ValueError, match="1-D arrays of one length"):
        numerics.dot(np.zeros(3), np.zeros(4))


def test_vecmat_weights_rows_in_row_order():
    w, m = RNG.random(5), RNG.random((5, 7))
    want = np.zeros(7)
    for k in range(5):
        want = want + w[k] * m[k]
    assert numerics.vecmat(w, m).tobytes() == want.tobytes()


def test_convolve_is_the_direct_sum():
    a, k = RNG.random((7, 11)), RNG.random((5, 3))
    a[2] = 0.0
    want = np.zeros_like(a)
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            for di in range(k.shape[0]):
                for dj in range(k.shape[1]):
                    y, x = i + 2 - di, j + 1 - dj
                    if 0 <= y < a.shape[0] and 0 <= x < a.shape[1]:
                        want[i, j] += a[y, x] * k[di, dj]
    assert np.allclose(numerics.convolve(a, k), want, rtol=1e-13, atol=1e-15)
    with pytest.raises(ValueError, match="odd-sized"):
        numerics.convolve(a, np.ones((2, 3)))


# numpy with no SIMD kernel beyond its baseline (what a CPU without AVX2 or AVX-512 runs)
NO_SIMD = ",".join(["X86_V3", "X86_V4", "AVX2", "FMA3", "F16C", "AVX512F", "AVX512CD",
                    "AVX512_KNL", "AVX512_KNM", "AVX512_SKX", "AVX512_CLX", "AVX512_CNL",
                    "AVX512_ICL", "AVX512_SPR"])
NUMPY_FIRST = """import sys, numpy  # numpy first, as a notebook or a Dask worker loads it
from deploy.cli import main
main(['simulate', 'paper-two-robots-faithful', '--seed', '1', '--quiet', '--json', sys.argv[1]])
"""


def _clean_env() -> dict[str, str]:
    """This machine's environment without numpy's, OpenBLAS's or numba's settings."""
    return {k: v for k, v in os.environ.items()
            if not k.startswith(("NPY_", "OPENBLAS_", "NUMBA_"))}


def _mission(path) -> dict:
    res = json.loads(path.read_text())
    res.pop("wall_seconds", None)
    return res


@pytest.mark.processes
@pytest.mark.skipif(platform.machine() not in ("x86_64", "AMD64"), reason="x86-64 targets")
def test_numpy_first_and_any_simd_or_numba_target_give_miucb_simulates_mission(tmp_path):
    """`miucb simulate` of a shipped team, seed 1, run with numpy's SIMD kernels off, OpenBLAS
    on its oldest x86-64 kernel and numba compiling for a generic x86-64 (no AVX, no FMA),
    equals the same mission run in a fresh interpreter that imported numpy before miucb, with
    every kernel this CPU has (AVX-512 here): the same JSON, wall time aside."""
    old = tmp_path / "old-cpu.json"
    subprocess.run(
        [sys.executable, "-m", "deploy.cli", "simulate", "paper-two-robots-faithful",
         "--seed", "1", "--quiet", "--json", str(old)], cwd=ROOT, check=True, timeout=600,
        capture_output=True, env={**_clean_env(), "NPY_DISABLE_CPU_FEATURES": NO_SIMD,
                                  "OPENBLAS_CORETYPE": "Prescott", "NUMBA_CPU_NAME": "x86-64",
                                  "NUMBA_CACHE_DIR": str(tmp_path / "numba")})
    first = tmp_path / "numpy-first.json"
    subprocess.run([sys.executable, "-c", NUMPY_FIRST, str(first)], cwd=ROOT, check=True,
                   timeout=600, capture_output=True, env=_clean_env())
    a, b = _mission(old), _mission(first)
    assert a["confirmed"] >= 1 and a["history"]
    assert a == b


@pytest.mark.slow
def test_the_readmes_mission_is_what_the_readme_prints():
    """`miucb up paper-two-robots-faithful` on seed 1 as the README shows it (in-process, which
    equals it)."""
    from deploy.simulate import simulate
    from miucb_world.kernel.scenario import load_scenario

    from .conftest import TEAMS

    res = simulate(load_scenario(TEAMS / "paper-two-robots-faithful.yaml"), 1).to_json()
    assert res["steps"] == 16 and res["confirmed"] == 3
    got = sorted((c["robot"], c["step"]) for c in res["confirmations"])
    assert got == [("green", 2), ("red", 8), ("red", 12)], res["confirmations"]
