"""deploy.stats against brute force on small samples and against known values."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from deploy import stats

# Darwin's Zea mays data as Fisher analysed it (The Design of Experiments, 1935): differences
# in eighths of an inch, cross- minus self-fertilised, 15 pairs.
DARWIN = [49, -67, 8, 16, 6, 23, 28, 41, 14, 29, 56, 24, 75, 60, -48]


def samples(n: int, seed: int, ties: bool = True) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    if ties:  # small integers: ties among |d| and zero differences
        return rng.integers(0, 4, n).astype(float), rng.integers(0, 4, n).astype(float)
    return rng.normal(size=n), rng.normal(size=n)


# -- descriptive


def test_describe_known_values():
    d = stats.describe([4, 1, 3, 2])
    assert d["n"] == 4 and d["median"] == 2.5 and d["mean"] == 2.5
    assert (d["q25"], d["q75"], d["iqr"]) == (1.75, 3.25, 1.5)
    assert (d["min"], d["max"]) == (1.0, 4.0)
    assert stats.iqr([5, 5, 5]) == 0.0
    assert math.isnan(stats.describe([])["median"])


def test_relative_improvement():
    assert stats.relative_improvement(3.0, 2.0) == 0.5
    assert stats.relative_improvement(1.0, 2.0) == -0.5
    assert stats.relative_improvement(-1.0, -2.0) == 0.5  # higher is better, whatever the sign
    assert stats.relative_improvement(1.0, 0.0) is None
    assert stats.relative_improvement(0.0, 0.0) is None
    assert stats.relative_improvement(1.0, math.nan) is None


# -- sign-flip permutation test


def brute_sign_flip(a, b) -> float:
    d = [x - y for x, y in zip(a, b, strict=True)]
    obs = abs(sum(d))
    hits = total = 0
    for signs in itertools.product((1, -1), repeat=len(d)):
        total += 1
        hits += abs(sum(s * x for s, x in zip(signs, d, strict=True))) >= obs - 1e-9
    return hits / total


@pytest.mark.parametrize("n", [4, 5, 6])
@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("ties", [True, False])
def test_sign_flip_exact_equals_brute_force(n, seed, ties):
    a, b = samples(n, seed, ties)
    assert stats.sign_flip_p(a, b) == pytest.approx(brute_sign_flip(a, b), abs=1e-12)


def test_sign_flip_known_value_fisher():
    # Fisher's randomisation test on Darwin's data: 1726 of the 2^15 sign patterns give a sum
    # at least as extreme, two-sided
    assert stats.sign_flip_p(DARWIN, [0] * 15) == 1726 / 2 ** 15


def test_sign_flip_edge_cases():
    assert stats.sign_flip_p([1, 2, 3], [1, 2, 3]) == 1.0  # all differences zero
    assert stats.sign_flip_p([], []) == 1.0
    assert stats.sign_flip_p([1, 1, 1, 1], [0, 0, 0, 0]) == 2 / 16  # all + or all -
    with pytest.raises(ValueError):
        stats.sign_flip_p([1, 2], [1])


def test_sign_flip_monte_carlo_close_to_exact():
    a, b = samples(17, 7, ties=False)
    b = b - 0.4
    exact = stats.sign_flip_p(a, b, exact_max_n=17)
    mc = stats.sign_flip_p(a, b)  # n > 16: 20,000 random flips
    assert abs(mc - exact) < 0.01
    assert stats.sign_flip_p(a, b) == mc  # seeded
    assert mc > 0


def test_all_sign_vectors():
    v = stats.all_sign_vectors(3)
    assert v.shape == (8, 3)
    assert {tuple(r) for r in v.tolist()} == set(itertools.product((1, -1), repeat=3))


# -- bootstrap


def all_resamples(n: int) -> np.ndarray:
    return np.array(list(itertools.product(range(n), repeat=n)))


@pytest.mark.parametrize("n", [4, 5, pytest.param(6, marks=pytest.mark.slow)])
@pytest.mark.parametrize("stat", ["mean", "median"])
def test_bootstrap_statistic_equals_brute_force(n, stat):
    a, b = samples(n, n, ties=False)
    idx = all_resamples(n)
    got = stats.paired_differences_from_indices(a, b, idx, stat)
    f = np.mean if stat == "mean" else np.median
    want = [f([a[i] for i in row]) - f([b[i] for i in row]) for row in idx]
    assert np.allclose(got, want, atol=1e-12)


@pytest.mark.parametrize("n", [4, 5, 6])
@pytest.mark.parametrize("stat", ["mean", "median"])
def test_bootstrap_ci_matches_the_exact_bootstrap_distribution(n, stat):
    """The 10,000-resample interval's ends are the 2.5% and 97.5% points of the exact bootstrap
    distribution (all n^n resamples, each of probability n^-n), to Monte Carlo accuracy."""
    a, b = samples(n, 10 + n, ties=False)
    exact = np.sort(stats.paired_differences_from_indices(a, b, all_resamples(n), stat))
    lo, hi = stats.paired_bootstrap_ci(a, b, stat, seed=3)
    for end, q in ((lo, 0.025), (hi, 0.975)):
        below = np.searchsorted(exact, end - 1e-12, side="left") / exact.size   # P(T < end)
        upto = np.searchsorted(exact, end + 1e-12, side="right") / exact.size  # P(T <= end)
        assert below <= q + 0.01 and upto >= q - 0.01, (end, q, below, upto)


def test_bootstrap_is_seeded_and_degenerate_cases():
    a, b = samples(8, 1, ties=False)
    assert stats.paired_bootstrap_ci(a, b, seed=5) == stats.paired_bootstrap_ci(a, b, seed=5)
    assert stats.paired_bootstrap_ci([2, 2, 2], [1, 1, 1], "median") == (1.0, 1.0)
    assert all(math.isnan(x) for x in stats.paired_bootstrap_ci([], []))
    lo, hi = stats.bootstrap_ci([1.0, 2.0, 3.0, 4.0], seed=0)
    assert 1.0 <= lo < 2.5 < hi <= 4.0


# -- Wilcoxon signed-rank


def brute_signed_rank_moments(d: np.ndarray, zero_method: str) -> tuple[float, float, float]:
    """Observed T+, and the exact mean and variance of T+ over all 2^m sign patterns of the
    non-zero differences (ranks fixed), by enumeration."""
    if zero_method == "wilcox":
        d = d[d != 0]
    absd = np.abs(d)
    # average ranks, by definition: 1 + #{smaller} + (#{equal} - 1) / 2
    ranks = np.array([1 + np.sum(absd < x) + (np.sum(absd == x) - 1) / 2 for x in absd])
    nz = [r for r, x in zip(ranks, d, strict=True) if x != 0]
    t_obs = float(sum(r for r, x in zip(ranks, d, strict=True) if x > 0))
    ts = [sum(r for r, s in zip(nz, signs, strict=True) if s > 0)
          for signs in itertools.product((1, -1), repeat=len(nz))]
    return t_obs, float(np.mean(ts)), float(np.var(ts))


@pytest.mark.parametrize("n", [4, 5, 6])
@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("zero_method", ["wilcox", "pratt"])
def test_wilcoxon_mean_and_variance_equal_brute_force(n, seed, zero_method):
    a, b = samples(n, 100 + seed, ties=True)
    d = a - b
    if not np.any(d):
        d[0] = 1.0
        a = b + d
    t_plus, mu, sd, z = stats.wilcoxon_z(a, b, zero_method)
    t_obs, bmu, bvar = brute_signed_rank_moments(d, zero_method)
    assert t_plus == t_obs
    assert mu == pytest.approx(bmu, abs=1e-12)
    assert sd == pytest.approx(math.sqrt(bvar), abs=1e-12)
    if sd > 0:
        assert z == pytest.approx((t_obs - bmu) / math.sqrt(bvar))
        assert stats.wilcoxon_p(a, b, zero_method) == pytest.approx(
            math.erfc(abs(z) / math.sqrt(2)))


def test_wilcoxon_known_values():
    # Darwin's data: no ties, no zeros; T+ = 96, mean 15*16/4 = 60, var 15*16*31/24 = 310
    t, mu, sd, z = stats.wilcoxon_z(DARWIN, [0] * 15)
    assert (t, mu, sd ** 2) == (96.0, 60.0, pytest.approx(310.0))
    assert stats.wilcoxon_p(DARWIN, [0] * 15) == pytest.approx(
        math.erfc(36 / math.sqrt(310) / math.sqrt(2)), rel=1e-12)
    assert stats.wilcoxon_p(DARWIN, [0] * 15) == pytest.approx(0.0408881, abs=1e-7)
    # by hand, with a tie and a zero: d = [0, 2, -2, 3, 4]
    d = [0, 2, -2, 3, 4]
    # wilcox: drop 0; ranks 1.5 1.5 3 4; T+ = 8.5; mean 5; var 4*5*9/24 - (2^3-2)/48 = 7.375
    assert stats.wilcoxon_z(d, [0] * 5, "wilcox")[:3] == (8.5, 5.0, math.sqrt(7.375))
    # pratt: ranks 1 2.5 2.5 4 5; T+ = 11.5; mean (30-2)/4 = 7; var (330-6)/24 - 6/48 = 13.375
    assert stats.wilcoxon_z(d, [0] * 5, "pratt")[:3] == (11.5, 7.0, math.sqrt(13.375))
    assert stats.wilcoxon_p(d, [0] * 5, "pratt") == pytest.approx(
        math.erfc(4.5 / math.sqrt(13.375) / math.sqrt(2)))
    # continuity correction: |T+ - mean| - 0.5
    assert stats.wilcoxon_z(d, [0] * 5, "wilcox", continuity=True)[3] == pytest.approx(
        3.0 / math.sqrt(7.375))


def test_wilcoxon_degenerate():
    assert stats.wilcoxon_p([1, 2, 3], [1, 2, 3]) == 1.0
    assert stats.wilcoxon_p([1, 2, 3], [1, 2, 3], "pratt") == 1.0
    with pytest.raises(ValueError):
        stats.wilcoxon_p([1], [0], "zsplit")  # type: ignore[arg-type]


def test_rank_average():
    assert stats.rank_average([10, 20, 20, 5]).tolist() == [2.0, 3.5, 3.5, 1.0]


# -- the whole comparison


def test_paired_comparison():
    a = [0.5, 0.6, 0.4, 0.9, 0.7]
    b = [0.3, 0.6, 0.5, 0.4, 0.2]
    c = stats.paired_comparison(a, b)
    assert c["n"] == 5 and (c["wins"], c["losses"], c["ties"]) == (3, 1, 1)
    assert c["mean_diff"] == pytest.approx(0.22)
    assert c["median_diff"] == pytest.approx(0.6 - 0.4)
    assert c["rel_improvement_mean"] == pytest.approx(0.22 / 0.4)
    assert c["rel_improvement_median"] == pytest.approx(0.5)
    lo, hi = c["mean_diff_ci"]
    assert lo <= c["mean_diff"] <= hi
    assert c["sign_flip_p"] == pytest.approx(brute_sign_flip(a, b))
    assert c["wilcoxon_p"] == stats.wilcoxon_p(a, b)
    assert c == stats.paired_comparison(a, b)  # seeded: the same numbers every time
    z = stats.paired_comparison([1, 2], [0, 0])
    assert z["rel_improvement_mean"] is None and z["rel_improvement_median"] is None
    assert stats.paired_comparison([], [])["sign_flip_p"] is None
