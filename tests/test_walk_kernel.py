"""The compiled tree walk (kernels.py, decmcts_compiled.py) against the Python walk scored by
the same kernel (`decmcts_scored.KernelScoredDecMCTS`): Python's random stream draw for draw,
and the same plans, trees, evaluations and actions through whole missions, for every objective,
with lost plans, learnt obstacles, teammates that leave and come back, and a robot that moves
elsewhere than planned."""

from __future__ import annotations

import random

import numpy as np
import pytest

from deploy.bench.scenarios import scaling_scenario
from deploy.simulate import lockstep
from deploy.teamfile import shipped_team
from miucb_agent.core import AgentCore
from miucb_agent.decmcts_compiled import CompiledDecMCTS, planner_class
from miucb_agent.decmcts_scored import KernelScoredDecMCTS
from miucb_agent.mersenne import SharedRandom
from miucb_agent.objectives import CellValues
from miucb_world.kernel.scenario import load_scenario

from .test_bruteforce import random_belief


def test_the_shared_stream_is_pythons_draw_for_draw():
    for seed in ("decmcts:1:red", 7):
        py, shared = random.Random(seed), SharedRandom(random.Random(seed))
        for i in range(3000):  # several twists of the 624-word state
            if i % 5 == 2:
                a = list(range(i % 11))
                b = list(a)
                py.shuffle(a)
                shared.shuffle(b)
                assert a == b
            else:
                assert py.random() == shared.random()
        assert py.getstate() == shared.getstate()
        assert shared.as_random().random() == py.random()


def _state(pl: KernelScoredDecMCTS) -> tuple:
    return (pl.X, pl.q, pl.tree_size, pl.evaluations, pl.fmin, pl.fmax, pl.resamples,
            pl.x_changes, pl.rng.getstate()[1], pl.best_action())


def _team(name: str, **overrides):
    sc = load_scenario(shipped_team(name))
    return sc.with_overrides(**overrides) if overrides else sc


CASES = {
    "two robots": (lambda: _team("paper-two-robots", mission={"steps": 10}), 0.0),
    "composition": (lambda: _team("paper-composition", mission={"steps": 8}), 0.0),
    "lost plans": (lambda: _team("paper-composition", mission={"steps": 8}), 0.4),
    "expectimax": (lambda: _team("paper-two-robots", mission={"steps": 8,
                                                              "objective": "expectimax"}), 0.0),
    "info": (lambda: _team("paper-two-robots", mission={"steps": 8, "objective": "info"}), 0.0),
    "exact MI": (lambda: _team("paper-two-robots-faithful",
                               mission={"steps": 6, "objective": "mi_ucb_exact"},
                               planner={"iterations": 300}), 0.0),
    "learnt obstacles": (lambda: _team("demo-perception", mission={"steps": 10}), 0.0),
    "eight robots": (lambda: scaling_scenario(40, 8, 8).with_overrides(
        mission={"steps": 5}, planner={"iterations": 300}), 0.0),
}


@pytest.mark.parametrize("case", list(CASES))
def test_the_compiled_walk_plays_whole_missions_as_the_python_walk(case):
    make, drop = CASES[case]
    sc = make()
    robots = [r.id for r in sc.robots]
    compiled = lockstep(sc, 3, drop)
    python = lockstep(sc, 3, drop, planner=KernelScoredDecMCTS)
    steps = 0
    for (rec_c, _, agents_c), (rec_p, _, agents_p) in zip(compiled, python, strict=True):
        for r in robots:
            assert type(agents_c[r].planner) is CompiledDecMCTS
            assert type(agents_p[r].planner) is KernelScoredDecMCTS
            assert _state(agents_c[r].planner) == _state(agents_p[r].planner), (case, steps, r)
        if rec_c is not None:
            assert rec_c == rec_p
            steps += 1
    assert steps >= 5


class _SmallTables(CompiledDecMCTS):
    pose_table_max = 40  # made again at almost every step


def test_pose_tables_made_again_when_full_change_no_plan():
    """The compiled walk's pose tables are bounded (a long mission visits ever new poses):
    made again from the kept tree when full, the same plans as the Python walk's, step for
    step; and they were made again."""
    sc = _team("paper-composition", mission={"steps": 10})
    small = lockstep(sc, 3, 0.0, planner=_SmallTables)
    python = lockstep(sc, 3, 0.0, planner=KernelScoredDecMCTS)
    steps = 0
    for (rec_s, _, agents_s), (rec_p, _, agents_p) in zip(small, python, strict=True):
        for r in agents_s:
            assert _state(agents_s[r].planner) == _state(agents_p[r].planner), (steps, r)
        if rec_s is not None:
            assert rec_s == rec_p
            steps += 1
    assert steps >= 5
    assert all(a.planner.tables_made >= 4 for a in agents_s.values())
    assert max(len(a.planner._poses) for a in agents_s.values()) < 40 + 5000  # bounded


def test_teammates_that_leave_come_back_and_move_change_both_walks_alike():
    sc = _team("paper-composition")
    for robot in ("r1", "r3"):  # scout-and-task, task-only
        _play_events(sc, robot)


def _play_events(sc, robot: str) -> None:
    pair = [AgentCore(sc, robot, 5, planner=cls) for cls in (CompiledDecMCTS, KernelScoredDecMCTS)]
    others = [AgentCore(sc, r.id, 5) for r in sc.robots if r.id != robot]
    for a in others:
        a.think(200)
    # new beliefs where the next q update comes before the next X resample (an odd one)
    events = [("think", 150), ("belief", 1), ("think", 77), ("plans",), ("think", 63),
              ("belief", 2), ("think", 200), ("forget", others[0].robot),
              ("think", 300), ("rejoin", others[0].robot), ("think", 40), ("plans",),
              ("moved",), ("think", 250), ("advance",), ("think", 300), ("elsewhere",),
              ("think", 120)]
    for ev in events:
        for a in pair:
            pl = a.planner
            if ev[0] == "think":
                a.think(ev[1])
            elif ev[0] == "plans":
                for o in others:
                    a.on_plan(o.plan())
            elif ev[0] == "belief":  # new cell values mid-step, the same teammates' plans
                b = random_belief(pl.grid, np.random.default_rng(ev[1]), p_detect=0.9,
                                  p_false=0.05)
                m = sc.mission
                pl.set_values(CellValues.from_belief(b, m.objective, m.delta))
            elif ev[0] == "forget":
                pl.forget(ev[1])
            elif ev[0] == "rejoin":
                pl.rejoin(ev[1])
            elif ev[0] == "moved":
                o = others[1]
                pl.teammate_moved(o.robot, 1, o.pose)
            elif ev[0] == "advance":
                act = pl.best_action()
                pl.advance(act, pl.motion.apply(pl.root_pose, act), pl.root_step + 1)
            elif ev[0] == "elsewhere":  # the world put the robot elsewhere: a fresh tree
                pl.advance(pl.best_action(), (3.5, 3.5), pl.root_step + 1)
        assert _state(pair[0].planner) == _state(pair[1].planner), ev


def test_every_robot_plans_with_the_compiled_walk():
    sc = _team("paper-two-robots")
    assert {r.id: planner_class(r) for r in sc.robots} == {"red": CompiledDecMCTS,
                                                           "green": CompiledDecMCTS}
