"""The experiment report on synthetic runs with known values and known MI-UCB terms (nothing is
simulated): the scouts' MI / delta x CGF ratio per configuration, '-' where runs lack the
terms, and the paper's statistic (10-run medians) in summary.json and the printed table."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deploy import experiment as ex
from deploy.experiment import report, stats
from miucb_world.kernel.scenario import load_team_file
from miucb_world.mechanism import terms_summary

N = 12  # seeds per method: more than the paper's 10, so the 10-run ranges are computed


def mechanism(terms: list[dict[str, tuple[float, float]]]) -> dict:
    """A run's mechanism section with these chosen-plan terms (red scouts, green does not)."""
    return {"confirmations": [], "delegations": 0, "task_only_confirmations": 0,
            "scout_coverage": 0.5, "dithering": {"robot_steps": 10, "dithering": 1},
            "terms": terms_summary(terms, {"red"})}


def record(cfg: str, method: str, seed: int, fraction: float, mech: dict | None) -> dict:
    result = {} if mech is None else {"mechanism": mech}
    return {"config": cfg, "method": method, "seed": seed, "metrics": {"fraction": fraction},
            "wall_seconds": 1.0, "result": result}


@pytest.fixture(scope="module")
def sweep() -> tuple[dict, dict]:
    """sweep-delta's cells with synthetic runs: at delta 0.1 every run has terms (red's MI part
    2.0 + s, its delta x CGF part 0.5 in each of two steps; green's MI 0); at 0.25 only the even
    seeds have terms; at 0.5 none; at 1.0 red's delta x CGF parts are all 0; expectimax (the
    reference) has none."""
    exp = ex.EXPERIMENTS["sweep-delta"]
    base, _ = load_team_file(ex.team_path(exp.team))
    cells = ex.plan_cells(exp, base, ["mi_ucb", "expectimax"])
    seeds = list(range(10_000, 10_000 + N))
    rng = np.random.default_rng(7)
    recs: dict[tuple[str, str, int], dict] = {}
    for k, s in enumerate(seeds):
        steps = [{"red": (2.0 + k, 0.5), "green": (0.0, 0.25)}, {"red": (2.0 + k, 0.5)}]
        terms = {"delta-0.1": steps, "delta-0.25": steps if k % 2 == 0 else None,
                 "delta-0.5": None, "delta-1.0": [{"red": (1.0, 0.0), "green": (0.0, 0.3)}]}
        for cfg, t in terms.items():
            recs[(cfg, "mi_ucb", s)] = record(cfg, "mi_ucb", s, rng.integers(0, 4) / 3,
                                              None if t is None else mechanism(t))
        recs[("reference", "expectimax", s)] = record("reference", "expectimax", s,
                                                      rng.integers(0, 4) / 3, None)
    summary = json.loads(json.dumps(report._finite(report.summarize(exp, cells, recs, seeds))))
    return summary, recs


def test_scout_ratio_is_pooled_over_every_scout_robot_step(sweep):
    summary, _ = sweep
    methods = {cfg: e["methods"] for cfg, e in summary["configs"].items()}
    # delta 0.1: red's MI parts sum to 2 * sum(2 + k), its delta x CGF parts to 2 * 0.5 * N;
    # green (no scout) is left out of the ratio, though not of the all-robot means
    want = 2 * sum(2.0 + k for k in range(N)) / (2 * 0.5 * N)
    m = methods["delta-0.1"]["mi_ucb"]["mechanism"]
    assert m["scout_mi_cgf_ratio"] == pytest.approx(want, rel=1e-12)
    assert m["scout_mi_cgf_ratio"] == pytest.approx(m["scout_mi_mean"] / m["scout_cgf_mean"])
    assert m["cgf_mean"] == pytest.approx((2 * 0.5 * N + 0.25 * N) / (3 * N))
    # delta 0.25: the runs without terms are left out (and counted out in `runs`)
    m = methods["delta-0.25"]["mi_ucb"]["mechanism"]
    even = [k for k in range(N) if k % 2 == 0]
    assert m["runs"] == len(even)
    assert m["scout_mi_cgf_ratio"] == pytest.approx(sum(2.0 + k for k in even) / (0.5 * len(even)))
    # no terms at all, or no delta x CGF part to divide by: no ratio
    assert methods["delta-0.5"]["mi_ucb"]["mechanism"] is None
    assert methods["delta-1.0"]["mi_ucb"]["mechanism"]["scout_mi_cgf_ratio"] is None
    assert methods["reference"]["expectimax"]["mechanism"] is None


def test_the_printed_table_has_the_ratio_per_configuration_and_dashes_without_terms(sweep):
    summary, _ = sweep
    lines = report.format_table(summary).splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.startswith("config"))
    assert lines[head].split()[-1] == "MI/dCGF"
    rows = {tuple(ln.split()[:2]): ln.split()[-1] for ln in lines[head + 1:head + 6]}
    want = 2 * sum(2.0 + k for k in range(N)) / (2 * 0.5 * N)
    assert rows[("delta-0.1", "mi_ucb")] == f"{want:.3g}"
    assert rows[("delta-0.5", "mi_ucb")] == "-" and rows[("delta-1.0", "mi_ucb")] == "-"
    assert rows[("reference", "expectimax")] == "-"
    assert rows[("delta-0.25", "mi_ucb")] != "-"


def test_paper_median_is_the_baseline_pair_paired_by_seed(sweep):
    summary, recs = sweep
    pm = summary["paper_median"]
    assert (pm["a"], pm["b"], pm["runs"], pm["gain"]) == ("mi_ucb", "expectimax", 10, 0.5)
    assert list(pm["configs"]) == ["delta-0.1", "delta-0.25", "delta-0.5", "delta-1.0"]
    seeds = range(10_000, 10_000 + N)
    b = [recs[("reference", "expectimax", s)]["metrics"]["fraction"] for s in seeds]
    for cfg, x in pm["configs"].items():
        a = [recs[(cfg, "mi_ucb", s)]["metrics"]["fraction"] for s in seeds]
        assert x["baseline_config"] == "reference" and x["n"] == N
        assert (x["median_a"], x["median_b"]) == (float(np.median(a)), float(np.median(b)))
        assert x["median_diff"] == x["median_a"] - x["median_b"]
        cmp = summary["configs"][cfg]["comparisons"]["mi_ucb_vs_expectimax"]
        assert x["median_diff"] == cmp["median_diff"]
        want = stats.k_run_medians(a, b, seed=report.COMPARE_SEED)
        assert {k: x[k] for k in want} == pytest.approx(want)
    row = paper_rows(summary)["delta-0.1"]
    x = pm["configs"]["delta-0.1"]
    assert row[-1] == f"{100 * x['gain_share']:.1f}%" and row[1] == str(N)
    assert " ".join(row[-3:-1]) == f"[{x['median_diff_range'][0]:.3g}, " \
        f"{x['median_diff_range'][1]:.3g}]"


def paper_rows(summary: dict) -> dict[str, list[str]]:
    """The printed paper's-statistic lines, split, by configuration."""
    lines = report.format_table(summary).splitlines()
    at = next(i for i, ln in enumerate(lines) if ln.startswith("the paper's statistic, the "
                                                                "median of 10 runs"))
    assert lines[at + 1].split()[:2] == ["config", "n"]
    rows = {}
    for ln in lines[at + 2:]:
        if not ln.strip():
            break
        rows[ln.split()[0]] = ln.split()
    return rows


def test_paper_median_needs_more_runs_than_the_paper(sweep):
    """With 10 runs or fewer a 10-run median cannot move: the medians, but no ranges."""
    _, recs = sweep
    exp = ex.EXPERIMENTS["sweep-delta"]
    base, _ = load_team_file(ex.team_path(exp.team))
    cells = ex.plan_cells(exp, base, ["mi_ucb", "expectimax"])
    seeds = list(range(10_000, 10_010))
    summary = report.summarize(exp, cells, recs, seeds)
    x = summary["paper_median"]["configs"]["delta-0.1"]
    assert x["n"] == 10 and x["median_a"] is not None
    assert x["median_diff_range"] is None and x["gain_share"] is None
    assert paper_rows(summary)["delta-0.1"][-4:] == ["-", "-", "-", "-"]
