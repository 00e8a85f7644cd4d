"""Baselines: greedy information gain, lawnmower, random walk; and plan-message loss."""

from __future__ import annotations

import numpy as np
import pytest

from deploy.simulate import simulate
from miucb_agent import core as core_mod
from miucb_agent.objectives import (
    CellValues,
    TeamField,
    dense_team_objective,
    plan_footprint,
)
from miucb_world.kernel.geometry import Footprints, GridMap

from .conftest import small_scenario


def test_info_objective_scouts_value_information_task_robots_reward():
    sc = small_scenario()
    grid = GridMap(sc.map)
    rng = np.random.default_rng(0)
    p = rng.uniform(0.0, 0.6, grid.n)
    from miucb_agent.objectives import cell_information_gain
    info = cell_information_gain(p, 0.9, 0.05)
    scout = Footprints(grid, sc.sensors["lr"])
    task = Footprints(grid, sc.sensors["cam"])
    vals = lambda kind, delta: CellValues(kind, delta, info, p, p * (np.e - 1))  # noqa: E731
    own_cells, other_cells = [22, 43, 64], [120, 141]
    for own_scout, own_task, ref in ((scout, task, vals("mi_ucb", 0.0)),
                                     (None, task, vals("expectimax", 1.0))):
        own = plan_footprint(own_cells, own_scout, own_task, grid.n)
        other = plan_footprint(other_cells, scout, task, grid.n)
        fast = TeamField(vals("info", 1.0), [other]).difference(own)
        others = [(other_cells, scout, task)]
        dense = (dense_team_objective(ref, [(own_cells, own_scout, own_task)] + others)
                 - dense_team_objective(ref, others))
        assert fast == pytest.approx(dense, rel=1e-9) and fast > 0


def test_random_walk_is_seeded_and_legal():
    sc = small_scenario(mission={"steps": 15, "objective": "random"})
    a, b = simulate(sc, 3), simulate(sc, 3)
    assert [h.actions for h in a.history] == [h.actions for h in b.history]
    assert all(r["red"] >= 0 for r in (h.actions for h in a.history))
    assert simulate(sc, 4).history != a.history


def test_lawnmower_sweeps_its_own_strip():
    sc = small_scenario(mission={"steps": 60, "objective": "lawnmower"},
                        map={"obstacles": []})
    res = simulate(sc, 1)
    xs = {r: [h.poses[r][0] for h in res.history] for r in ("red", "green")}
    ys = [h.poses["red"][1] for h in res.history]
    assert max(xs["red"]) < 10 + 2.5 and min(xs["green"]) > 10 - 2.5  # strips [0,10), [10,20)
    assert max(ys) - min(ys) > 12  # it runs up and down its lanes
    assert len({round(x) for x in xs["red"]}) >= 3  # and moves across to new lanes


@pytest.mark.slow
@pytest.mark.parametrize("drop, lo, hi", [(0.0, 1.0, 1.0), (1.0, 0.0, 0.0), (0.5, 0.4, 0.6)])
def test_plan_loss_rate(monkeypatch, drop, lo, hi):
    sc = small_scenario(mission={"steps": 10}, planner={"iterations": 100, "rounds": 5})
    got = []
    real = core_mod.AgentCore.on_plan
    monkeypatch.setattr(core_mod.AgentCore, "on_plan",
                        lambda self, plan: got.append(plan.robot) or real(self, plan))
    res = simulate(sc, 2, drop=drop)
    sent = res.steps * sc.planner.rounds * 2  # each of 2 robots to 1 teammate per round
    assert lo <= len(got) / sent <= hi, (len(got), sent)
