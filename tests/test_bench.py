"""`miucb bench`'s rows run on the planner as it is (figures are not asserted: only that each
row is measured and its fast evaluation agrees with the dense one)."""

from __future__ import annotations

import math

import pytest

from deploy.bench.scenarios import scaling_scenario
from deploy.bench.speed import bench_row, format_row


@pytest.mark.slow
def test_a_bench_row_measures_both_paths_and_the_evaluations_agree():
    sc = scaling_scenario(40, 2, 4).with_overrides(planner={"iterations": 200})
    r = bench_row("scale-40-2-4", sc, 0.05)
    assert r["max_abs_err"] < 1e-9  # the compiled kernel against the dense objective
    for k in ("iter_per_s", "fast_eval_per_s", "dense_eval_per_s", "step_iter_per_s",
              "walk_iter_per_s", "numpy_iter_per_s"):
        assert math.isfinite(r[k]) and r[k] > 0, k
    assert r["same_plan"]  # the compiled walk and the Python walk planned alike
    assert format_row(r).startswith("scale-40-2-4")


@pytest.mark.slow
def test_the_exact_mi_row_runs_and_its_fast_evaluation_is_the_dense_one():
    from deploy.teamfile import shipped_team
    from miucb_world.kernel.scenario import load_scenario

    sc = load_scenario(shipped_team("paper-two-robots")).with_overrides(
        mission={"objective": "mi_ucb_exact"}, planner={"iterations": 200})
    r = bench_row("paper-two-robots/exact", sc, 0.05)
    assert r["max_abs_err"] < 1e-9  # the compiled kernel against the dense exact objective
    assert math.isfinite(r["step_iter_per_s"]) and r["numpy_iter_per_s"] > 0
    assert r["same_plan"]
