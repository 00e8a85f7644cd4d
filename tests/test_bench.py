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


@pytest.mark.slow
def test_the_security_bench_measures_both_signature_modes(capsys):
    """`bench --security`'s per-message table (no teams: sizes=()); each mode of the per-step
    table is one entry of MODES (a third, Ed25519 + TLS, is one more)."""
    from deploy.bench.security import MODES, message_costs, plan_payload, run_security

    assert 150 < len(plan_payload()) < 1024
    assert [m.name for m in MODES] == ["hmac", "ed25519", "ed25519+tls"] \
        and MODES[0].commit is not None and MODES[2].runtime == {"tls": True}
    rows = message_costs()
    assert [(m, n) for m, n, _, _ in rows] == [("hmac-sha256", len(plan_payload())),
                                               ("ed25519", len(plan_payload())),
                                               ("hmac-sha256", 1024), ("ed25519", 1024)]
    assert all(math.isfinite(s) and s > 0 and math.isfinite(v) and v > 0 for _, _, s, v in rows)
    assert run_security(sizes=(), modes=[]) == 0
    assert "ed25519" in capsys.readouterr().out
