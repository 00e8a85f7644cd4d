"""Exact neighbour pruning (miucb_agent/decmcts.py, `DecMCTS._in_reach`): a teammate none of
whose plans can see a cell of the robot's planning window is neither sampled nor scored, and
that changes no evaluation. Checked against the plain dense scorer over the whole grid
(`dense_team_objective`), with and without the far teammate's plans."""

from __future__ import annotations

import itertools
import math

import pytest

from miucb_agent.core import AgentCore
from miucb_agent.decmcts import DecMCTS, PlanDistribution
from miucb_agent.decmcts_compiled import CompiledDecMCTS
from miucb_agent.objectives import dense_team_objective
from miucb_world.world import World

from .conftest import small_scenario

SEQS = ((0, 0, 0, 0), (2, 2, 2, 2), (4, 4, 1, 1))


def wide(kind: str):
    """A 60 m x 20 m strip: red and green in the west, blue 50 m east of them. Red's window
    (horizon 4 of 2.5 m, scout range 6 m) ends 19 m east of it; blue's plans reach 16 m west."""
    return small_scenario(
        map={"size": [60, 20], "cell": 1.0, "obstacles": [[8, 8, 12, 12]]},
        robots=[{"id": "red", "roles": ["scout", "task"], "start": [2.5, 2.5]},
                {"id": "green", "roles": ["task"], "start": [5.5, 2.5]},
                {"id": "blue", "roles": ["scout", "task"], "start": [55.5, 10.5]}],
        mission={"steps": 8, "objective": kind})


def planner(scenario, cls=DecMCTS):
    core = AgentCore(scenario, "red", 3, planner=cls)
    core.observe(World(scenario, 3).start("red"))
    core.refresh()
    pl = core.planner
    for robot in ("green", "blue"):
        tm = pl.teammates[robot]
        pl.receive(PlanDistribution(robot, 0, tm.pose, SEQS, (0.5, 0.3, 0.2)))
    return pl


def cells_of(motion, grid, pose, seq):
    return [grid.cell_of(p) for p in motion.rollout_poses(pose, seq)]


@pytest.mark.parametrize("kind", ["mi_ucb", "mi_ucb_exact", "expectimax"])
def test_a_teammate_out_of_reach_changes_no_evaluation(kind):
    pl = planner(wide(kind))
    assert [tm.robot for tm in pl._in_reach()] == ["green"]
    assert {r for r, _, _ in pl.sample_teammates()} == {"green"}
    green, blue = pl.teammates["green"], pl.teammates["blue"]
    values = pl.values
    for own_seq, i, j in itertools.product(SEQS, range(3), range(3)):
        own = (cells_of(pl.motion, pl.grid, pl.root_pose, own_seq), pl.scout, pl.task)
        g = (cells_of(green.motion, pl.grid, green.pose, SEQS[i]), green.scout, green.task)
        b = (cells_of(blue.motion, pl.grid, blue.pose, SEQS[j]), blue.scout, blue.task)
        with_blue = dense_team_objective(values, [own, g, b]) - dense_team_objective(
            values, [g, b])
        without = dense_team_objective(values, [own, g]) - dense_team_objective(values, [g])
        assert math.isclose(with_blue, without, rel_tol=1e-12, abs_tol=1e-12)
        scored = pl.plan_value(own[0], (("green", green.version, i),))
        assert math.isclose(scored, with_blue, rel_tol=1e-9, abs_tol=1e-12)


def test_a_teammate_in_reach_is_sampled_and_changes_evaluations():
    # the same check must be able to fail: green is in reach and its plans matter
    pl = planner(wide("mi_ucb"))
    green = pl.teammates["green"]
    own = cells_of(pl.motion, pl.grid, pl.root_pose, SEQS[0])
    values = {pl.plan_value(own, (("green", green.version, i),)) for i in range(3)}
    assert len(values) > 1


@pytest.mark.parametrize("cls", [DecMCTS, CompiledDecMCTS])
def test_a_teammate_coming_into_reach_is_sampled_with_its_latest_plan(cls):
    pl = planner(wide("mi_ucb"), cls)
    pl.iterate(40)
    assert "blue" not in {r for r, _, _ in pl.sample_teammates()}
    # blue flies west: its latest plan, from where it is now, can see red's window
    pl.receive(PlanDistribution("blue", 1, (20.5, 4.5), SEQS[1:], (0.6, 0.4)))
    blue = pl.teammates["blue"]
    assert [tm.robot for tm in pl._in_reach()] == ["green", "blue"]
    pl.iterate(40)  # the compiled walk draws its teammates in the kernel: from the same list
    drawn = pl.sample_teammates()
    assert [r for r, _, _ in drawn] == ["green", "blue"]
    assert drawn[1][1] == blue.version and blue.probs == [0.6, 0.4]
    # and it leaves again: out of reach, unsampled
    pl.receive(PlanDistribution("blue", 2, (55.5, 10.5), SEQS, (0.5, 0.3, 0.2)))
    pl.iterate(40)
    assert [r for r, _, _ in pl.sample_teammates()] == ["green"]
