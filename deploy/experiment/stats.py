"""Statistics for paired experiments: summaries (numpy), and the paired bootstrap interval, the
sign-flip permutation test and the Wilcoxon signed-rank test from `scipy.stats`, so that the
tests a reader checks are the library's, not this project's own.

Conventions. `a` and `b` are paired samples, `a[i]` and `b[i]` from the same seed; the per-seed
differences are `d = a - b`, so a positive difference means `a` scored higher.

- Quantiles (median, IQR, percentile intervals) use linear interpolation (numpy's and
  `scipy.stats.quantile`'s default).
- Bootstrap (`scipy.stats.bootstrap`, `method="percentile"`, `paired=True` for two samples):
  resample *pairs* (seeds) with replacement, 10,000 resamples drawn by
  `numpy.random.default_rng(seed)`; the interval is the percentile interval of the resampled
  statistic. "Difference of medians" is `median(a*) - median(b*)` (not the median of the
  differences), so it matches the relative improvement of the median. Percentile, not scipy's
  default BCa: it is what summary.json has always reported (the figures up to this change were
  made by a hand-written percentile bootstrap drawing the very same indices, and are
  reproduced to the last bit; tests/test_stats.py checks it on the committed runs).
- Sign-flip test (`scipy.stats.permutation_test`, `permutation_type="samples"`: each pair's
  members swap, i.e. each difference's sign flips): two-sided through its statistic
  `|mean(d)|` and the upper tail, `p = P(|T*| >= |T|)`. Exact (all 2^n sign vectors) when
  n <= 16, else 20,000 random sign vectors with p = (1 + k) / (1 + R) (never 0). scipy's own
  `alternative="two-sided"` doubles the smaller tail of `mean(d)`: the same p for an exact test
  (the null is symmetric), but a Monte Carlo floor of 2 / (1 + R) instead of 1 / (1 + R).
- Wilcoxon signed-rank (`scipy.stats.wilcoxon`, `method="asymptotic"`): normal approximation,
  average ranks for ties with the tie correction of the variance, no continuity correction
  unless asked. Zeros: `zero_method="wilcox"` (the default) drops zero differences before
  ranking; `"pratt"` ranks them with the others and then drops their ranks (Pratt 1959), the
  mean and variance adjusted accordingly. p = 1 when every difference is 0 (scipy gives NaN).
- Relative improvement: `(s(a) - s(b)) / |s(b)|`, None when `s(b) == 0`.
- The paper's statistic, a median over a few runs (`subsample_medians`): `k` of the `n` paired
  seeds drawn without replacement (each draw a uniformly random k-subset: the first k of a
  random permutation, `numpy.random.default_rng(seed)`), each method's median of its k runs
  and their difference, over `draws` draws; reported as the percentile ranges of the three
  and the share of draws whose relative improvement of the median is >= +50%. Drawn from the
  n runs themselves, so it understates a fresh k-run experiment's spread when n is not much
  larger than k (each draw shares k of n runs with the next).
- Fewer than two pairs: scipy's resampling functions refuse them; the bootstrap interval of one
  pair is its own difference (every resample is that pair) and the sign-flip p is 1 (both sign
  vectors give the same |d|).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np
import scipy
from scipy import stats as sps

EXACT_SIGN_FLIP_MAX_N = 16
SIGN_FLIP_SAMPLES = 20_000
BOOTSTRAP_SAMPLES = 10_000
ArrayLike = Sequence[float] | np.ndarray
ZeroMethod = Literal["wilcox", "pratt"]
# what summary.json's notes name as the source of its tests (the figures depend on the version)
IMPLEMENTATION = (f"scipy {scipy.__version__}: scipy.stats.bootstrap (percentile, paired), "
                  "permutation_test (samples: sign flips), wilcoxon (asymptotic)")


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


# -- bootstrap (scipy.stats.bootstrap)


STATISTICS: dict[str, Callable[..., Any]] = {"mean": np.mean, "median": np.median}


def _statistic(stat: str) -> Callable[..., Any]:
    if stat not in STATISTICS:
        raise ValueError(f"stat must be one of {', '.join(STATISTICS)}, got {stat!r}")
    return STATISTICS[stat]


def paired_bootstrap(a: ArrayLike, b: ArrayLike, stat: str = "mean", *,
                     resamples: int = BOOTSTRAP_SAMPLES, seed: int = 0,
                     level: float = 0.95) -> Any:
    """scipy's percentile bootstrap of stat(a) - stat(b), resampling pairs (seeded); its
    result keeps the bootstrap distribution, which the tests check against brute force."""
    a, b = _pair(a, b)
    f = _statistic(stat)

    def difference(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
        return f(x, axis=axis) - f(y, axis=axis)

    return sps.bootstrap((a, b), difference, paired=True, vectorized=True,
                         n_resamples=resamples, confidence_level=level, method="percentile",
                         rng=np.random.default_rng(seed))


def paired_bootstrap_ci(a: ArrayLike, b: ArrayLike, stat: str = "mean", *,
                        resamples: int = BOOTSTRAP_SAMPLES, seed: int = 0,
                        level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of stat(a) - stat(b), resampling pairs (seeded)."""
    a, b = _pair(a, b)
    if a.size == 0:
        return math.nan, math.nan
    if a.size == 1:  # every resample is the one pair
        d = float(a[0] - b[0])
        return d, d
    ci = paired_bootstrap(a, b, stat, resamples=resamples, seed=seed,
                          level=level).confidence_interval
    return float(ci.low), float(ci.high)


def bootstrap_ci(x: ArrayLike, stat: str = "mean", *, resamples: int = BOOTSTRAP_SAMPLES,
                 seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of stat(x) for one sample (seeded)."""
    x = _arr(x)
    if x.size == 0:
        return math.nan, math.nan
    if x.size == 1:
        return float(x[0]), float(x[0])
    ci = sps.bootstrap((x,), _statistic(stat), vectorized=True, n_resamples=resamples,
                       confidence_level=level, method="percentile",
                       rng=np.random.default_rng(seed)).confidence_interval
    return float(ci.low), float(ci.high)


# -- sign-flip permutation test (scipy.stats.permutation_test)


def _abs_mean_difference(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.abs(np.mean(x - y, axis=axis))


def sign_flip_test(a: ArrayLike, b: ArrayLike, *, seed: int = 0,
                   samples: int = SIGN_FLIP_SAMPLES,
                   exact_max_n: int = EXACT_SIGN_FLIP_MAX_N) -> Any:
    """scipy's paired permutation test of |mean(a - b)| (sign flips), upper tail: exact when
    n <= `exact_max_n`, else `samples` random sign vectors. Needs n >= 2."""
    a, b = _pair(a, b)
    return sps.permutation_test(
        (a, b), _abs_mean_difference, permutation_type="samples", vectorized=True,
        n_resamples=np.inf if a.size <= exact_max_n else samples, alternative="greater",
        rng=np.random.default_rng(seed))


def sign_flip_p(a: ArrayLike, b: ArrayLike, *, seed: int = 0,
                samples: int = SIGN_FLIP_SAMPLES,
                exact_max_n: int = EXACT_SIGN_FLIP_MAX_N) -> float:
    """Two-sided paired permutation (sign-flip) p-value of the mean difference.

    Exact (all 2^n sign vectors, the observed one included) when n <= `exact_max_n`; otherwise
    `samples` random sign vectors, p = (1 + #{|T*| >= |T|}) / (1 + samples)."""
    a, b = _pair(a, b)
    if a.size < 2:  # both sign vectors of one pair give the same |d|
        return 1.0
    return float(sign_flip_test(a, b, seed=seed, samples=samples,
                                exact_max_n=exact_max_n).pvalue)


# -- Wilcoxon signed-rank, normal approximation (scipy.stats.wilcoxon)


TIE_TOLERANCE = 1e-9  # relative to the largest |value|: far below any metric's resolution


def _snap_ties(d: np.ndarray, scale: float) -> np.ndarray:
    """Differences rounded to a grid of TIE_TOLERANCE x scale, so that differences equal in
    exact arithmetic are equal here: 2/3 - 1/3 and 1/3 - 0 (or 0.04 - 0.03 and 0.03 - 0.02)
    differ in their last bits, and signed ranks would otherwise break ties that are real."""
    step = TIE_TOLERANCE * scale
    return d if step == 0 else np.round(d / step) * step


def wilcoxon(a: ArrayLike, b: ArrayLike, zero_method: ZeroMethod = "wilcox",
             continuity: bool = False) -> Any | None:
    """scipy's two-sided signed-rank test of a - b by the normal approximation (its
    `zstatistic` is -|z|); None when every difference is 0 (no ranks to test)."""
    if zero_method not in ("wilcox", "pratt"):
        raise ValueError(f"zero_method must be 'wilcox' or 'pratt', got {zero_method!r}")
    a, b = _pair(a, b)
    d = _snap_ties(a - b, max(np.max(np.abs(a), initial=0.0), np.max(np.abs(b), initial=0.0)))
    if not np.any(d):
        return None
    return sps.wilcoxon(d, zero_method=zero_method, correction=continuity,
                        method="asymptotic", alternative="two-sided")


def wilcoxon_p(a: ArrayLike, b: ArrayLike, zero_method: ZeroMethod = "wilcox",
               continuity: bool = False) -> float:
    """Two-sided Wilcoxon signed-rank p-value, normal approximation (1.0 if every d is 0)."""
    res = wilcoxon(a, b, zero_method, continuity)
    return 1.0 if res is None else float(res.pvalue)


# -- the paper's statistic: what a median over k runs can move by


PAPER_RUNS = 10  # the paper reports medians over 10 runs
SUBSAMPLE_DRAWS = 10_000


def subsample_indices(n: int, k: int, *, draws: int = SUBSAMPLE_DRAWS,
                      seed: int = 0) -> np.ndarray:
    """`draws` uniformly random k-subsets of range(n), one a row (shape (draws, k)): the first
    k of a random permutation each, drawn by default_rng(seed)."""
    if not 1 <= k <= n:
        raise ValueError(f"k must be in 1..{n} (the number of pairs), got {k}")
    rng = np.random.default_rng(seed)
    return np.argsort(rng.random((draws, n)), axis=1)[:, :k]


def subsample_medians(a: ArrayLike, b: ArrayLike, k: int = PAPER_RUNS, *,
                      draws: int = SUBSAMPLE_DRAWS,
                      seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """median(a[S]) and median(b[S]) for the random k-subsets S of `subsample_indices` (the
    same S for both: paired by seed)."""
    a, b = _pair(a, b)
    idx = subsample_indices(a.size, k, draws=draws, seed=seed)
    return np.median(a[idx], axis=1), np.median(b[idx], axis=1)


def _range(x: np.ndarray, level: float) -> list[float]:
    lo, hi = np.quantile(x, [(1 - level) / 2, (1 + level) / 2])
    return [float(lo), float(hi)]


def k_run_medians(a: ArrayLike, b: ArrayLike, k: int = PAPER_RUNS, *,
                  draws: int = SUBSAMPLE_DRAWS, seed: int = 0, level: float = 0.95,
                  gain: float = 0.5) -> dict:
    """What a k-run median of a, of b and their difference can move by, given these n paired
    runs (`subsample_medians`): the `level` percentile range of each over the draws, and the
    share of draws where the k-run median of a is at least `gain` above b's, relative (as
    `relative_improvement`; a draw where b's median is 0 never counts, and its share is
    given). Compared to within 1e-9, for rounding: a median of 2/3 against 1 is +50%."""
    ma, mb = subsample_medians(a, b, k, draws=draws, seed=seed)
    zero = mb == 0
    rel = np.where(zero, -np.inf, (ma - mb) / np.where(zero, 1.0, np.abs(mb)))
    return {"median_a_range": _range(ma, level), "median_b_range": _range(mb, level),
            "median_diff_range": _range(ma - mb, level),
            "gain_share": float(np.mean(rel >= gain - 1e-9)),
            "baseline_zero_share": float(np.mean(zero))}


# -- everything for one paired comparison


def paired_comparison(a: ArrayLike, b: ArrayLike, *, seed: int = 0,
                      resamples: int = BOOTSTRAP_SAMPLES, level: float = 0.95,
                      zero_method: ZeroMethod = "wilcox") -> dict:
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
    ma, mb, meda, medb = mean(a), mean(b), median(a), median(b)
    out.update(
        mean_a=ma, mean_b=mb, median_a=meda, median_b=medb,
        mean_diff=ma - mb,
        # the same seed: both intervals come from the same resampled seeds
        mean_diff_ci=list(paired_bootstrap_ci(a, b, "mean", resamples=resamples, seed=seed,
                                              level=level)),
        median_diff=meda - medb,
        median_diff_ci=list(paired_bootstrap_ci(a, b, "median", resamples=resamples,
                                                seed=seed, level=level)),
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


# -- which of several paired samples is best (numpy; scipy has no such test)


def best_share(values: np.ndarray | Sequence[Sequence[float]], *,
               resamples: int = BOOTSTRAP_SAMPLES, seed: int = 0) -> dict:
    """Which row of VALUES (one row per configuration, one column per seed, paired) has the
    highest mean, the runner-up, and how sure that choice is: the share of bootstrap resamples
    of the columns (seeds drawn with replacement by `numpy.random.default_rng(seed)`, the same
    draw for every row) in which each row has the highest mean. A resample in which t rows tie
    for the highest counts 1/t for each; a tie of the means themselves goes to the earlier row.
    """
    v = np.asarray(values, dtype=float)
    if v.ndim != 2 or v.shape[0] < 2 or v.shape[1] < 1:
        raise ValueError(f"expected at least 2 rows of at least 1 paired value, got {v.shape}")
    k, n = v.shape

    def highest(m: np.ndarray, axis: int = 0) -> np.ndarray:  # equal sums in another order tie
        top = m.max(axis=axis, keepdims=True)
        return m >= top - 1e-12 * np.maximum(1.0, np.abs(top))

    means = v.mean(axis=1)
    best = int(np.argmax(highest(means)))
    runner_up = int(np.argmax(highest(np.where(np.arange(k) == best, -np.inf, means))))
    rng = np.random.default_rng(seed)
    wins = np.zeros(k)
    chunk = max(1, 2_000_000 // (k * n))  # resamples at a time: bounded memory for any n
    for start in range(0, resamples, chunk):
        idx = rng.integers(0, n, size=(min(chunk, resamples - start), n))
        tied = highest(v[:, idx].mean(axis=2))  # rows x resamples
        wins += (tied / tied.sum(axis=0)).sum(axis=1)
    return {"best": best, "runner_up": runner_up, "means": means.tolist(),
            "shares": (wins / resamples).tolist(), "resamples": resamples, "seed": seed}


__all__ = [
    "IMPLEMENTATION", "median", "mean", "quartiles", "iqr", "describe", "relative_improvement",
    "paired_bootstrap", "paired_bootstrap_ci", "bootstrap_ci", "sign_flip_test", "sign_flip_p",
    "wilcoxon", "wilcoxon_p", "paired_comparison", "PAPER_RUNS", "subsample_indices",
    "subsample_medians", "k_run_medians", "best_share",
]
