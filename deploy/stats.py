"""Statistics for paired experiments (numpy only): summaries, paired bootstrap intervals, the
sign-flip permutation test and the Wilcoxon signed-rank test.

Conventions. `a` and `b` are paired samples, `a[i]` and `b[i]` from the same seed; the per-seed
differences are `d = a - b`, so a positive difference means `a` scored higher.

- Quantiles (median, IQR, percentile intervals) use numpy's default linear interpolation.
- Bootstrap: resample *pairs* (seeds) with replacement; the interval is the percentile interval
  of the resampled statistic. "Difference of medians" is `median(a*) - median(b*)` (not the
  median of the differences), so it matches the relative improvement of the median.
- Sign-flip test: under H0 (no difference) each per-seed difference is as likely to have either
  sign; the statistic is `|sum(d)|` (equivalently `|mean(d)|`), two-sided. Exact enumeration of
  all 2^n sign vectors when n <= 16, else 20,000 random sign vectors with p = (1 + k) / (1 + R)
  (never 0, valid for a Monte Carlo test).
- Wilcoxon signed-rank: normal approximation, average ranks for ties with the tie correction of
  the variance, no continuity correction unless asked. Zeros: `zero_method="wilcox"` (the default,
  as in scipy) drops zero differences before ranking; `"pratt"` ranks them with the others and
  then drops their ranks (Pratt 1959), the mean and variance adjusted accordingly.
- Relative improvement: `(s(a) - s(b)) / |s(b)|`, None when `s(b) == 0`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Literal

import numpy as np

EXACT_SIGN_FLIP_MAX_N = 16
SIGN_FLIP_SAMPLES = 20_000
BOOTSTRAP_SAMPLES = 10_000
ArrayLike = Sequence[float] | np.ndarray


def _arr(x: ArrayLike) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 1:
        raise ValueError(f"expected a 1-D sample, got shape {a.shape}")
    return a


def _pair(a: ArrayLike, b: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    a, b = _arr(a), _arr(b)
    if a.shape != b.shape:
        raise ValueError(f"paired samples must have the same length, got {len(a)} and {len(b)}")
    return a, b


# -- descriptive


def median(x: ArrayLike) -> float:
    x = _arr(x)
    return float(np.median(x)) if x.size else math.nan


def mean(x: ArrayLike) -> float:
    x = _arr(x)
    return float(np.mean(x)) if x.size else math.nan


def quartiles(x: ArrayLike) -> tuple[float, float]:
    x = _arr(x)
    if not x.size:
        return math.nan, math.nan
    q25, q75 = np.quantile(x, [0.25, 0.75])
    return float(q25), float(q75)


def iqr(x: ArrayLike) -> float:
    q25, q75 = quartiles(x)
    return q75 - q25


def describe(x: ArrayLike) -> dict:
    """n, median, mean, q25, q75, IQR, min and max of a sample (NaN for an empty one)."""
    x = _arr(x)
    q25, q75 = quartiles(x)
    return {"n": int(x.size), "median": median(x), "mean": mean(x), "q25": q25, "q75": q75,
            "iqr": q75 - q25,
            "min": float(x.min()) if x.size else math.nan,
            "max": float(x.max()) if x.size else math.nan}


def relative_improvement(new: float, reference: float) -> float | None:
    """(new - reference) / |reference|, or None when the reference is 0 (or not a number)."""
    if reference == 0 or not math.isfinite(reference) or not math.isfinite(new):
        return None
    return (new - reference) / abs(reference)


# -- bootstrap


def _median_rows(x: np.ndarray) -> np.ndarray:
    return np.median(x, axis=-1)


def _mean_rows(x: np.ndarray) -> np.ndarray:
    return np.mean(x, axis=-1)


STATISTICS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "mean": _mean_rows, "median": _median_rows}


def bootstrap_indices(n: int, resamples: int = BOOTSTRAP_SAMPLES, seed: int = 0) -> np.ndarray:
    """`resamples` rows of n indices drawn with replacement (seeded)."""
    return np.random.default_rng(seed).integers(0, n, size=(resamples, n))


def paired_differences_from_indices(a: ArrayLike, b: ArrayLike, idx: np.ndarray,
                                    stat: str = "mean") -> np.ndarray:
    """stat(a[rows]) - stat(b[rows]) for every row of resampled indices `idx`."""
    a, b = _pair(a, b)
    f = STATISTICS[stat]
    return f(a[idx]) - f(b[idx])


def percentile_interval(values: np.ndarray, level: float = 0.95) -> tuple[float, float]:
    lo, hi = np.quantile(values, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def paired_bootstrap_ci(a: ArrayLike, b: ArrayLike, stat: str = "mean", *,
                        resamples: int = BOOTSTRAP_SAMPLES, seed: int = 0,
                        level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of stat(a) - stat(b), resampling pairs (seeded)."""
    a, b = _pair(a, b)
    if a.size == 0:
        return math.nan, math.nan
    idx = bootstrap_indices(a.size, resamples, seed)
    return percentile_interval(paired_differences_from_indices(a, b, idx, stat), level)


def bootstrap_ci(x: ArrayLike, stat: str = "mean", *, resamples: int = BOOTSTRAP_SAMPLES,
                 seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of stat(x) for one sample (seeded)."""
    x = _arr(x)
    if x.size == 0:
        return math.nan, math.nan
    idx = bootstrap_indices(x.size, resamples, seed)
    return percentile_interval(STATISTICS[stat](x[idx]), level)


# -- sign-flip permutation test


def all_sign_vectors(n: int) -> np.ndarray:
    """Every vector in {-1, +1}^n, shape (2^n, n)."""
    bits = (np.arange(2 ** n)[:, None] >> np.arange(n)[None, :]) & 1
    return 1 - 2 * bits.astype(np.int8)


def sign_flip_p(a: ArrayLike, b: ArrayLike, *, seed: int = 0,
                samples: int = SIGN_FLIP_SAMPLES,
                exact_max_n: int = EXACT_SIGN_FLIP_MAX_N) -> float:
    """Two-sided paired permutation (sign-flip) p-value of the mean difference.

    Exact (all 2^n sign vectors, the observed one included) when n <= `exact_max_n`; otherwise
    `samples` random sign vectors, p = (1 + #{|T*| >= |T|}) / (1 + samples)."""
    a, b = _pair(a, b)
    d = a - b
    n = d.size
    if n == 0:
        return 1.0
    observed = abs(float(d.sum()))
    tol = 1e-9 * max(1.0, float(np.abs(d).sum()))  # sums of the same numbers in another order
    if n <= exact_max_n:
        t = np.abs(all_sign_vectors(n) @ d)
        return float(np.count_nonzero(t >= observed - tol)) / t.size
    rng = np.random.default_rng(seed)
    hits = 0
    for start in range(0, samples, 2000):
        m = min(2000, samples - start)
        signs = rng.integers(0, 2, size=(m, n), dtype=np.int8) * 2 - 1
        hits += int(np.count_nonzero(np.abs(signs @ d) >= observed - tol))
    return (1 + hits) / (1 + samples)


# -- Wilcoxon signed-rank, normal approximation


def rank_average(x: ArrayLike) -> np.ndarray:
    """Ranks 1..n of x, ties given their average rank."""
    x = _arr(x)
    order = np.argsort(x, kind="mergesort")
    xs = x[order]
    ranks = np.empty(x.size)
    i = 0
    while i < x.size:
        j = i
        while j + 1 < x.size and xs[j + 1] == xs[i]:
            j += 1
        ranks[order[i:j + 1]] = (i + j) / 2 + 1
        i = j + 1
    return ranks


def wilcoxon_z(a: ArrayLike, b: ArrayLike,
               zero_method: Literal["wilcox", "pratt"] = "wilcox",
               continuity: bool = False) -> tuple[float, float, float, float]:
    """(T+, mean, sd, z) of the signed-rank statistic T+ (sum of ranks of positive d)."""
    a, b = _pair(a, b)
    d = a - b
    if zero_method == "wilcox":
        d = d[d != 0]
    elif zero_method != "pratt":
        raise ValueError(f"zero_method must be 'wilcox' or 'pratt', got {zero_method!r}")
    n = d.size
    if n == 0:
        return 0.0, 0.0, 0.0, 0.0
    r = rank_average(np.abs(d))
    n0 = int(np.count_nonzero(d == 0))  # 0 for "wilcox"
    t_plus = float(r[d > 0].sum())
    mu = (n * (n + 1) - n0 * (n0 + 1)) / 4
    var = (n * (n + 1) * (2 * n + 1) - n0 * (n0 + 1) * (2 * n0 + 1)) / 24
    _, counts = np.unique(r[d != 0], return_counts=True)  # ties among the non-zero ranks
    var -= float((counts ** 3 - counts).sum()) / 48
    sd = math.sqrt(max(var, 0.0))
    if sd == 0:
        return t_plus, mu, 0.0, 0.0
    diff = t_plus - mu
    if continuity:
        diff = math.copysign(max(abs(diff) - 0.5, 0.0), diff)
    return t_plus, mu, sd, diff / sd


def wilcoxon_p(a: ArrayLike, b: ArrayLike,
               zero_method: Literal["wilcox", "pratt"] = "wilcox",
               continuity: bool = False) -> float:
    """Two-sided Wilcoxon signed-rank p-value, normal approximation (1.0 if every d is 0)."""
    _, _, sd, z = wilcoxon_z(a, b, zero_method, continuity)
    if sd == 0:
        return 1.0
    return math.erfc(abs(z) / math.sqrt(2))


# -- everything for one paired comparison


def paired_comparison(a: ArrayLike, b: ArrayLike, *, seed: int = 0,
                      resamples: int = BOOTSTRAP_SAMPLES, level: float = 0.95,
                      zero_method: Literal["wilcox", "pratt"] = "wilcox") -> dict:
    """a vs b, paired: differences of means and medians with bootstrap CIs, sign-flip and
    Wilcoxon p-values, relative improvements, wins / losses / ties (a above / below / equal)."""
    a, b = _pair(a, b)
    d = a - b
    n = int(a.size)
    out: dict = {"n": n}
    if n == 0:
        return {**out, "mean_diff": None, "mean_diff_ci": None, "median_diff": None,
                "median_diff_ci": None, "sign_flip_p": None, "wilcoxon_p": None,
                "rel_improvement_mean": None, "rel_improvement_median": None,
                "wins": 0, "losses": 0, "ties": 0}
    idx = bootstrap_indices(n, resamples, seed)
    ma, mb, meda, medb = mean(a), mean(b), median(a), median(b)
    out.update(
        mean_a=ma, mean_b=mb, median_a=meda, median_b=medb,
        mean_diff=ma - mb,
        mean_diff_ci=list(percentile_interval(
            paired_differences_from_indices(a, b, idx, "mean"), level)),
        median_diff=meda - medb,
        median_diff_ci=list(percentile_interval(
            paired_differences_from_indices(a, b, idx, "median"), level)),
        sign_flip_p=sign_flip_p(a, b, seed=seed),
        sign_flip_exact=n <= EXACT_SIGN_FLIP_MAX_N,
        wilcoxon_p=wilcoxon_p(a, b, zero_method),
        wilcoxon_zero_method=zero_method,
        rel_improvement_mean=relative_improvement(ma, mb),
        rel_improvement_median=relative_improvement(meda, medb),
        wins=int(np.count_nonzero(d > 0)), losses=int(np.count_nonzero(d < 0)),
        ties=int(np.count_nonzero(d == 0)),
        ci_level=level, bootstrap_resamples=resamples, seed=seed,
    )
    return out


__all__ = [
    "median", "mean", "quartiles", "iqr", "describe", "relative_improvement",
    "bootstrap_indices", "paired_differences_from_indices", "percentile_interval",
    "paired_bootstrap_ci", "bootstrap_ci", "all_sign_vectors", "sign_flip_p", "rank_average",
    "wilcoxon_z", "wilcoxon_p", "paired_comparison",
]
