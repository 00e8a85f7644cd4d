"""The plan-quality bench's machinery: probe states, the exact judge, the reference search."""

from __future__ import annotations

import itertools
import math

import pytest

from deploy import quality
from deploy.quality import Scorer, fresh_planner, probe, probe_states, reference

from .conftest import small_scenario

pytestmark = pytest.mark.slow  # probe missions, fresh planners per seed, reference searches


def test_probe_states_and_exhaustive_reference():
    sc = small_scenario(mission={"steps": 12}, planner={"horizon": 3, "iterations": 60})
    states = probe_states(sc)
    assert [s.label for s in states] == ["start", "mid", "late"]
    assert states[0].step == 0 and states[2].step > states[0].step
    for st in states:
        assert st.plans  # every teammate's plan for this very step is held
        assert all(p.step == st.step for p in st.plans)
    st = states[0]
    pl = fresh_planner(sc, st, 0)
    score = Scorer(pl)
    ref, how = reference(pl, score)
    assert how == "exhaustive"  # 8^3 sequences
    # brute force: every legal sequence from the root, scored the same way
    best: dict[int, float] = {}
    for seq in itertools.product(range(sc.mission.headings), repeat=pl.max_depth):
        if len(pl.motion.rollout_poses(pl.root_pose, seq)) < len(seq):
            continue
        best[seq[0]] = max(best.get(seq[0], -math.inf), score(seq))
    assert {m: v for m, (v, _) in ref.items()} == best


def test_probe_figures_are_shares_of_the_reference():
    sc = small_scenario(mission={"steps": 12}, planner={"horizon": 3, "iterations": 60})
    st = probe_states(sc)[1]
    r = probe(sc, st, seeds=3, budgets=(20, 200))
    assert r["reference"] > 0 and len(r["rows"]) == 2
    for row in r["rows"]:
        assert 0 <= row["worst_ratio"] <= row["mean_ratio"] <= 1.0 + 1e-12
        assert 1 / 3 <= row["agree"] <= 1 and 0 < row["max_q"] <= 1
    assert r["resamples"] > 0 and 0 <= r["x_changed"] <= r["resamples"]
    lines = quality.summary([{**r, "row": "small", "team_budget": 200}])
    assert lines[1].startswith("small / mid")
