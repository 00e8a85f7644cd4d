"""deploy.experiment.stats (scipy.stats underneath) against brute force on small samples, against
known values, and against the figures the hand-written statistics it replaced left in the committed
docs/results/*/summary.json."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest

from deploy import experiment as ex
from deploy.experiment import report, stats
from miucb_world.kernel.scenario import load_team_file

from .conftest import ROOT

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


def sign_vectors(n: int) -> np.ndarray:
    """Every vector in {-1, +1}^n, shape (2^n, n)."""
    bits = (np.arange(2 ** n)[:, None] >> np.arange(n)[None, :]) & 1
    return 1 - 2 * bits.astype(np.int8)


def brute_sign_flip(a, b) -> float:
    d = [x - y for x, y in zip(a, b, strict=True)]
    obs = abs(sum(d))
    hits = total = 0
    for signs in itertools.product((1, -1), repeat=len(d)):
        total += 1
        hits += abs(sum(s * x for s, x in zip(signs, d, strict=True))) >= obs - 1e-9
    return hits / total


def exact_sign_flip(a, b) -> float:
    """brute_sign_flip, vectorised over all 2^n sign vectors (for n up to about 20)."""
    d = np.asarray(a, float) - np.asarray(b, float)
    t = np.abs(sign_vectors(d.size) @ d)
    return float(np.count_nonzero(t >= abs(d.sum()) - 1e-9)) / t.size


@pytest.mark.parametrize("n", [4, 5, 6])
@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("ties", [True, False])
def test_sign_flip_exact_equals_brute_force(n, seed, ties):
    a, b = samples(n, seed, ties)
    assert stats.sign_flip_p(a, b) == pytest.approx(brute_sign_flip(a, b), abs=1e-12)


@pytest.mark.slow  # 2^16 sign vectors, twice: about 2 s
def test_sign_flip_exact_up_to_16_pairs():
    a, b = samples(16, 3, ties=True)  # ties: many sign vectors hit |T| exactly
    res = stats.sign_flip_test(a, b)
    assert res.null_distribution.size == 2 ** 16  # every sign vector, no Monte Carlo
    assert res.pvalue == exact_sign_flip(a, b)


def test_sign_flip_known_value_fisher():
    # Fisher's randomisation test on Darwin's data: 1726 of the 2^15 sign patterns give a sum
    # at least as extreme, two-sided
    assert stats.sign_flip_p(DARWIN, [0] * 15) == 1726 / 2 ** 15


def test_sign_flip_is_scipys_two_sided_test_when_exact():
    """|mean d| with the upper tail is scipy's alternative="two-sided" on mean d (twice the
    smaller tail) whenever the null is enumerated: sign flips make it symmetric."""
    from scipy.stats import permutation_test

    for seed in range(3):
        a, b = samples(9, 40 + seed, ties=True)
        two = permutation_test((a, b), lambda x, y, axis: np.mean(x - y, axis=axis),
                               permutation_type="samples", n_resamples=np.inf,
                               alternative="two-sided").pvalue
        assert stats.sign_flip_p(a, b) == pytest.approx(two, abs=1e-12)


def test_sign_flip_edge_cases():
    assert stats.sign_flip_p([1, 2, 3], [1, 2, 3]) == 1.0  # all differences zero
    assert stats.sign_flip_p([], []) == 1.0
    assert stats.sign_flip_p([3], [1]) == 1.0  # one pair: both sign vectors give |d|
    assert stats.sign_flip_p([1, 1, 1, 1], [0, 0, 0, 0]) == 2 / 16  # all + or all -
    with pytest.raises(ValueError):
        stats.sign_flip_p([1, 2], [1])


def test_sign_flip_monte_carlo_close_to_exact():
    a, b = samples(17, 7, ties=False)
    b = b - 0.4
    exact = exact_sign_flip(a, b)
    mc = stats.sign_flip_p(a, b)  # n > 16: 20,000 random flips
    assert abs(mc - exact) < 0.01
    assert stats.sign_flip_p(a, b) == mc  # seeded
    assert mc > 0
    # never 0: an observed difference no flip reaches gives (1 + 0) / (1 + 20,000)
    assert stats.sign_flip_p([1.0] * 40, [0.0] * 40) == 1 / (1 + stats.SIGN_FLIP_SAMPLES)


# -- bootstrap


def all_resamples(n: int) -> np.ndarray:
    return np.array(list(itertools.product(range(n), repeat=n)))


def resampled_differences(a, b, idx: np.ndarray, stat: str) -> np.ndarray:
    """stat(a[row]) - stat(b[row]) for every row of indices (numpy, row by row in effect)."""
    f = np.mean if stat == "mean" else np.median
    a, b = np.asarray(a), np.asarray(b)
    return f(a[idx], axis=1) - f(b[idx], axis=1)


@pytest.mark.parametrize("n", [4, 5, pytest.param(6, marks=pytest.mark.slow)])
@pytest.mark.parametrize("stat", ["mean", "median"])
def test_bootstrap_statistic_equals_brute_force(n, stat):
    """Every resampled statistic is stat(a*) - stat(b*) of a resample of whole pairs, and the
    resamples are the rows numpy.random.default_rng(seed).integers(0, n, (R, n)) draws (the
    definition the summaries have always used)."""
    a, b = samples(n, n, ties=False)
    got = stats.paired_bootstrap(a, b, stat, resamples=2000, seed=4).bootstrap_distribution
    support = np.sort(resampled_differences(a, b, all_resamples(n), stat))  # all n^n resamples
    at = np.clip(np.searchsorted(support, got), 1, support.size - 1)
    nearest = np.minimum(np.abs(support[at] - got), np.abs(support[at - 1] - got))
    assert np.all(nearest < 1e-12)
    rows = np.random.default_rng(4).integers(0, n, size=(2000, n))
    want = [(np.mean if stat == "mean" else np.median)([a[i] for i in row])
            - (np.mean if stat == "mean" else np.median)([b[i] for i in row]) for row in rows]
    assert np.allclose(got, want, atol=1e-12)


@pytest.mark.parametrize("n", [4, 5, 6])
@pytest.mark.parametrize("stat", ["mean", "median"])
def test_bootstrap_ci_matches_the_exact_bootstrap_distribution(n, stat):
    """The 10,000-resample interval's ends are the 2.5% and 97.5% points of the exact bootstrap
    distribution (all n^n resamples, each of probability n^-n), to Monte Carlo accuracy."""
    a, b = samples(n, 10 + n, ties=False)
    exact = np.sort(resampled_differences(a, b, all_resamples(n), stat))
    lo, hi = stats.paired_bootstrap_ci(a, b, stat, seed=3)
    for end, q in ((lo, 0.025), (hi, 0.975)):
        below = np.searchsorted(exact, end - 1e-12, side="left") / exact.size   # P(T < end)
        upto = np.searchsorted(exact, end + 1e-12, side="right") / exact.size  # P(T <= end)
        assert below <= q + 0.01 and upto >= q - 0.01, (end, q, below, upto)


def test_bootstrap_interval_is_the_percentile_interval():
    """The interval is the linear-interpolation 2.5% / 97.5% quantiles of the bootstrap
    distribution (percentile method, not scipy's default BCa)."""
    a, b = samples(30, 2, ties=True)
    res = stats.paired_bootstrap(a, b, "mean", seed=1)
    want = np.quantile(res.bootstrap_distribution, [0.025, 0.975])
    assert [res.confidence_interval.low, res.confidence_interval.high] == pytest.approx(
        want, rel=1e-12, abs=1e-15)
    x = a[:12]
    want = np.quantile(np.mean(x[np.random.default_rng(0).integers(0, 12, (10_000, 12))],
                               axis=1), [0.025, 0.975])
    assert stats.bootstrap_ci(x, seed=0) == pytest.approx(tuple(want), rel=1e-12, abs=1e-15)


def test_bootstrap_is_seeded_and_degenerate_cases():
    a, b = samples(8, 1, ties=False)
    assert stats.paired_bootstrap_ci(a, b, seed=5) == stats.paired_bootstrap_ci(a, b, seed=5)
    assert stats.paired_bootstrap_ci(a, b, seed=5) != stats.paired_bootstrap_ci(a, b, seed=6)
    assert stats.paired_bootstrap_ci([2, 2, 2], [1, 1, 1], "median") == (1.0, 1.0)
    assert stats.paired_bootstrap_ci([2.5], [1.0]) == (1.5, 1.5)  # one pair
    assert all(math.isnan(x) for x in stats.paired_bootstrap_ci([], []))
    lo, hi = stats.bootstrap_ci([1.0, 2.0, 3.0, 4.0], seed=0)
    assert 1.0 <= lo < 2.5 < hi <= 4.0
    assert stats.bootstrap_ci([7.0]) == (7.0, 7.0)
    with pytest.raises(ValueError):
        stats.bootstrap_ci([1.0, 2.0], "mode")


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
def test_wilcoxon_equals_the_normal_approximation_of_the_brute_force_moments(n, seed,
                                                                             zero_method):
    """z = (T+ - E T+) / sd T+ with the exact mean and variance under sign flips (so the tie
    and zero corrections are right), p = P(|Z| >= |z|), no continuity correction."""
    a, b = samples(n, 100 + seed, ties=True)
    d = a - b
    if not np.any(d):
        d[0] = 1.0
        a = b + d
    t_obs, bmu, bvar = brute_signed_rank_moments(d, zero_method)
    res = stats.wilcoxon(a, b, zero_method)
    assert res is not None
    if bvar == 0:
        return
    z = (t_obs - bmu) / math.sqrt(bvar)
    assert res.zstatistic == pytest.approx(-abs(z), rel=1e-12, abs=1e-12)
    assert stats.wilcoxon_p(a, b, zero_method) == pytest.approx(
        math.erfc(abs(z) / math.sqrt(2)), rel=1e-12)


def test_wilcoxon_known_values():
    # Darwin's data: no ties, no zeros; T+ = 96, mean 15*16/4 = 60, var 15*16*31/24 = 310
    assert stats.wilcoxon_p(DARWIN, [0] * 15) == pytest.approx(
        math.erfc(36 / math.sqrt(310) / math.sqrt(2)), rel=1e-12)
    assert stats.wilcoxon_p(DARWIN, [0] * 15) == pytest.approx(0.0408881, abs=1e-7)
    # by hand, with a tie and a zero: d = [0, 2, -2, 3, 4]
    d = [0, 2, -2, 3, 4]
    # wilcox: drop 0; ranks 1.5 1.5 3 4; T+ = 8.5; mean 5; var 4*5*9/24 - (2^3-2)/48 = 7.375
    assert stats.wilcoxon_p(d, [0] * 5, "wilcox") == pytest.approx(
        math.erfc(3.5 / math.sqrt(7.375) / math.sqrt(2)), rel=1e-12)
    # pratt: ranks 1 2.5 2.5 4 5; T+ = 11.5; mean (30-2)/4 = 7; var (330-6)/24 - 6/48 = 13.375
    assert stats.wilcoxon_p(d, [0] * 5, "pratt") == pytest.approx(
        math.erfc(4.5 / math.sqrt(13.375) / math.sqrt(2)), rel=1e-12)
    # continuity correction: |T+ - mean| - 0.5
    assert stats.wilcoxon_p(d, [0] * 5, "wilcox", continuity=True) == pytest.approx(
        math.erfc(3.0 / math.sqrt(7.375) / math.sqrt(2)), rel=1e-12)


def test_wilcoxon_ties_that_are_exact_stay_tied_in_floating_point():
    """Fractions of 3 or 5 targets and targets per metre are counts divided by a constant; the
    signed-rank test of their differences is that of the integer counts' (where ties are
    exact), equal to the brute-force moments of the counts: 2/3 - 1/3 != 1/3 - 0 in floating
    point, and without the snapping the two would rank apart (the p-values differed by up to
    2x on the committed experiments)."""
    rng = np.random.default_rng(7)
    for targets, per in ((3, 1.0), (5, 1.0), (5, 100.0)):
        ca, cb = rng.integers(0, targets + 1, 40), rng.integers(0, targets + 1, 40)
        a, b = ca / targets / per, cb / targets / per
        if per == 1.0:  # the bits: more distinct |differences| than the counts have
            assert len(set(np.abs(a - b)[a != b])) > len(set(np.abs(ca - cb)[ca != cb]))
        t_obs, mu, var = brute_signed_rank_moments((ca - cb).astype(float)[:14], "wilcox")
        z = (t_obs - mu) / math.sqrt(var)
        assert stats.wilcoxon_p(a[:14], b[:14]) == pytest.approx(
            math.erfc(abs(z) / math.sqrt(2)), rel=1e-12)
        assert stats.wilcoxon_p(a, b) == stats.wilcoxon_p(ca, cb)


def test_wilcoxon_degenerate():
    assert stats.wilcoxon_p([1, 2, 3], [1, 2, 3]) == 1.0
    assert stats.wilcoxon_p([1, 2, 3], [1, 2, 3], "pratt") == 1.0
    with pytest.raises(ValueError):
        stats.wilcoxon_p([1], [0], "zsplit")  # type: ignore[arg-type]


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


# -- the paper's statistic: medians of 10 of the n runs


def all_k_subsets(n: int, k: int) -> np.ndarray:
    return np.array(list(itertools.combinations(range(n), k)))


def test_subsample_indices_are_uniform_k_subsets():
    """Every row is k distinct indices, and over 10,000 draws each of the C(12, 10) = 66
    subsets comes up as often as a uniform choice would (chi-square, seeded: deterministic)."""
    from scipy.stats import chisquare

    idx = stats.subsample_indices(12, 10, seed=2)
    assert idx.shape == (stats.SUBSAMPLE_DRAWS, 10)
    rows = np.sort(idx, axis=1)
    assert np.all(np.diff(rows, axis=1) > 0) and rows.min() >= 0 and rows.max() <= 11
    counts = {tuple(c): 0 for c in all_k_subsets(12, 10)}
    for r in rows:
        counts[tuple(r)] += 1
    assert len(counts) == 66 and min(counts.values()) > 0
    assert chisquare(list(counts.values())).pvalue > 1e-3
    assert np.array_equal(idx, stats.subsample_indices(12, 10, seed=2))  # seeded
    assert not np.array_equal(idx, stats.subsample_indices(12, 10, seed=3))
    for bad in (0, 13):
        with pytest.raises(ValueError):
            stats.subsample_indices(12, bad)


def brute_k_run_medians(a, b, k: int) -> tuple[np.ndarray, np.ndarray]:
    """median(a[S]) and median(b[S]) over every k-subset S (each equally likely)."""
    s = all_k_subsets(len(a), k)
    return np.median(np.asarray(a)[s], axis=1), np.median(np.asarray(b)[s], axis=1)


@pytest.mark.parametrize("ties", [True, False])
@pytest.mark.parametrize("seed", range(3))
def test_k_run_medians_match_the_enumeration_of_every_subset(ties, seed):
    """10-of-14 draws: each range's ends are the 2.5% and 97.5% points of the exact
    distribution over all C(14, 10) = 1001 subsets, and the share of draws at >= +50% is the
    exact share, both to Monte Carlo accuracy (10,000 draws: 4 sd of a share is < 0.01)."""
    rng = np.random.default_rng(50 + seed)
    if ties:  # fractions of three targets, as the paper team's: medians tie, and +50% happens
        a, b = rng.integers(0, 4, 14) / 3, rng.integers(1, 4, 14) / 3
    else:
        a, b = rng.normal(1.2, 0.4, 14), rng.normal(1.0, 0.4, 14)
    got = stats.k_run_medians(a, b, 10, seed=seed)
    ma, mb = brute_k_run_medians(a, b, 10)
    for key, exact in (("median_a_range", ma), ("median_b_range", mb),
                       ("median_diff_range", ma - mb)):
        exact = np.sort(exact)
        for end, q in zip(got[key], (0.025, 0.975), strict=True):
            below = np.searchsorted(exact, end - 1e-12, side="left") / exact.size
            upto = np.searchsorted(exact, end + 1e-12, side="right") / exact.size
            assert below <= q + 0.01 and upto >= q - 0.01, (key, end, q, below, upto)
    share = np.mean((mb != 0) & (ma - mb >= 0.5 * np.abs(mb) - 1e-9))
    assert abs(got["gain_share"] - share) < 0.01
    assert got["baseline_zero_share"] == pytest.approx(np.mean(mb == 0), abs=0.01)
    # the draws themselves: each pair of medians is that of one 10-subset of the 14
    da, db = stats.subsample_medians(a, b, 10, seed=seed)
    support = set(zip(ma.round(12), mb.round(12), strict=True))
    assert set(zip(da.round(12), db.round(12), strict=True)) <= support


def test_k_run_medians_exact_properties():
    a, b = samples(12, 9, ties=False)
    # k = n: every draw is the whole sample
    got = stats.k_run_medians(a, b, 12)
    assert got["median_a_range"] == [stats.median(a)] * 2
    assert got["median_diff_range"] == [stats.median(a) - stats.median(b)] * 2
    # k = 1: a draw is one pair, so its difference is one seed's own, a[i] - b[i] (paired)
    da, db = stats.subsample_medians(a, b, 1)
    assert set((da - db).round(12)) == set((a - b).round(12))
    # a 2/3 against 1/3 (or 1 against 2/3) is +50%, rounding aside; b = 0 never counts
    assert stats.k_run_medians([1.0] * 11, [2 / 3] * 11)["gain_share"] == 1.0
    assert stats.k_run_medians([2 / 3] * 11, [1 / 3] * 11)["gain_share"] == 1.0
    assert stats.k_run_medians([0.99] * 11, [2 / 3] * 11)["gain_share"] == 0.0
    z = stats.k_run_medians([1.0] * 11, [0.0] * 11)
    assert (z["gain_share"], z["baseline_zero_share"]) == (0.0, 1.0)
    assert stats.k_run_medians(a, b, seed=4) == stats.k_run_medians(a, b, seed=4)


# -- the committed experiments: the figures of the hand-written statistics, made again


def _close(new: float | None, old: float | None, rel: float) -> bool:
    if new is None or old is None:
        return new is old
    return abs(new - old) <= rel * max(abs(old), 1e-300) + 1e-15


def _sign_flip_close(new: float, old: float, exact: bool) -> bool:
    """Exact tests agree exactly; Monte Carlo ones (other random sign vectors than the old
    code's) within 5 standard deviations of the difference of two independent estimates."""
    if exact:
        return new == pytest.approx(old, rel=1e-12)
    r = stats.SIGN_FLIP_SAMPLES
    return abs(new - old) <= 5 * math.sqrt(2 * old * (1 - old) / r) + 2 / (1 + r)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper-two-robots", "paper-two-robots-faithful",
                                  "paper-composition", "paper-composition-faithful",
                                  "sweep-delta", "sweep-budget", "sweep-drops"])
def test_committed_summaries_are_reproduced(name):
    """Each docs/results/NAME/summary.json was written by the hand-written statistics this
    module replaced. Summarised again from its runs.jsonl: every descriptive figure is equal;
    the bootstrap intervals (scipy draws the same resampled seeds) and the Wilcoxon p-values (the
    same formula) are equal to 1e-12 relative (they differ in the last bits at most); the
    sign-flip p-values are equal where exact (n <= 16) and, where Monte Carlo (every committed
    experiment: n = 20, 50 or 100), within its noise (5 sd); 5e-5, the floor 1 / 20,001, stays."""
    d = ROOT / "docs" / "results" / name
    committed = json.loads((d / "summary.json").read_text())
    records: dict[tuple[str, str, int], dict] = {}
    for line in (d / "runs.jsonl").read_text().splitlines():
        r = json.loads(line)
        records.setdefault((r["config"], r["method"], int(r["seed"])), r)
    exp = ex.EXPERIMENTS[name]
    base, _ = load_team_file(ex.team_path(exp.team))
    cells = ex.plan_cells(exp, base, committed["methods"])
    seeds = list(range(committed["seeds"][0], committed["seeds"][1] + 1))
    new = json.loads(json.dumps(report._finite(report.summarize(exp, cells, records, seeds))))
    # notes added since some summaries were written (the statistics' implementation, the
    # mechanism metrics); a summary written since has them too
    assert new["notes"].pop("implementation").startswith("scipy ")
    assert new["notes"].pop("mechanism").startswith("per method")
    assert new["notes"].pop("paper_median").startswith("the paper's statistic")
    for added in ("implementation", "mechanism", "paper_median"):
        committed["notes"].pop(added, None)
    assert new["notes"] == committed["notes"]  # the same definitions
    assert new.get("fraction_over_time") == committed.get("fraction_over_time")
    checked = 0
    for cfg, entry in committed["configs"].items():
        got = new["configs"][cfg]
        for m, old in entry["methods"].items():
            g = got["methods"][m]
            skip = {"mean_ci"} | ({"mechanism"} - old.keys())  # added since, as the note
            assert {k: v for k, v in g.items() if k not in skip} == {
                k: v for k, v in old.items() if k not in skip}, (cfg, m)
            assert all(_close(x, y, 1e-12) for x, y in zip(g["mean_ci"], old["mean_ci"],
                                                           strict=True)), (cfg, m)
        assert set(got["comparisons"]) == set(entry["comparisons"])
        for c, old in entry["comparisons"].items():
            g = got["comparisons"][c]
            inexact = {"mean_diff_ci", "median_diff_ci", "sign_flip_p", "wilcoxon_p"}
            assert {k: v for k, v in g.items() if k not in inexact} == {
                k: v for k, v in old.items() if k not in inexact}, (cfg, c)
            for k in ("mean_diff_ci", "median_diff_ci"):
                assert all(_close(x, y, 1e-12) for x, y in zip(g[k], old[k], strict=True)), (
                    cfg, c, k, g[k], old[k])
            assert _close(g["wilcoxon_p"], old["wilcoxon_p"], 1e-12), (cfg, c, g, old)
            assert _sign_flip_close(g["sign_flip_p"], old["sign_flip_p"],
                                    old["sign_flip_exact"]), (cfg, c, g, old)
            checked += 1
    assert checked > 0
    # added since: the paper's statistic, whose medians are the committed comparison's
    paper = new["paper_median"]
    assert (paper["a"], paper["b"]) == (exp.compare, exp.baseline)
    assert set(paper["configs"]) == {c for c, e in committed["configs"].items()
                                     if f"{exp.compare}_vs_{exp.baseline}" in e["comparisons"]}
    for cfg, x in paper["configs"].items():
        old = committed["configs"][cfg]["comparisons"][f"{exp.compare}_vs_{exp.baseline}"]
        assert (x["n"], x["median_a"], x["median_b"], x["median_diff"]) == (
            old["n"], old["median_a"], old["median_b"], old["median_diff"])
        assert x["n"] > stats.PAPER_RUNS  # every committed experiment has 20, 50 or 100 runs
        lo, hi = x["median_diff_range"]
        assert lo <= hi and 0 <= x["gain_share"] <= 1
