"""The paper's mechanism (section VI-A, fig. 3c-d) on a crafted belief: a scout-and-task robot
next to a likely target, with a task-only robot that can also reach it. MI-UCB sends the scout
toward unexplored cells (it "delegates" the target); expectimax sends it to the target."""

from __future__ import annotations

import math

import pytest

from miucb_agent.core import AgentCore
from miucb_world.kernel.scenario import Scenario

pytestmark = pytest.mark.slow  # a full planning step, over ten seeds and two objectives

TARGET = (13, 5)


def scenario(objective: str) -> Scenario:
    return Scenario.model_validate({
        "name": "delegate", "map": {"size": [20, 30], "cell": 1.0},
        "targets": {"cells": [list(TARGET)]}, "prior": 0.05,
        "sensors": {
            "lr": {"kind": "scout", "range": 8.0, "visibility": [[0, 0.9], [8, 0.5]],
                   "p_detect": 0.9, "p_false": 0.03},
            "cam": {"kind": "task", "radius": 1.5}},
        "robots": [{"id": "red", "roles": ["scout", "task"], "start": [10.5, 5.5]},
                   {"id": "green", "roles": ["task"], "start": [5.5, 5.5]}],
        "mission": {"steps": 20, "objective": objective, "delta": 0.5},
        "planner": {"horizon": 6, "iterations": 600, "rounds": 4}})


def crafted_belief(core: AgentCore) -> None:
    """Rows below y=12 explored and empty-looking; one cell with three scout hits; the north
    unexplored at the prior."""
    b, g = core.belief, core.grid
    for c in range(g.n):
        if g.ij(c)[1] < 12:
            b.n_neg[c] = 6
    t = TARGET[1] * g.nx + TARGET[0]
    b.n_neg[t], b.n_pos[t] = 0, 3
    b._p = None
    core.refresh()


def first_moves(objective: str, seed: int) -> dict[str, int]:
    sc = scenario(objective)
    agents = {r.id: AgentCore(sc, r.id, seed) for r in sc.robots}
    for a in agents.values():
        crafted_belief(a)
    assert agents["red"].belief.p[TARGET[1] * 20 + TARGET[0]] > 0.99
    for _ in range(sc.planner.rounds):
        for a in agents.values():
            a.think(sc.planner.iterations // sc.planner.rounds)
        plans = [a.plan() for a in agents.values()]
        for a in agents.values():
            for p in plans:
                a.on_plan(p)
    return {r: a.decide() for r, a in agents.items()}


def heading_vector(k: int, headings: int = 8) -> tuple[float, float]:
    return math.cos(2 * math.pi * k / headings), math.sin(2 * math.pi * k / headings)


def test_mi_ucb_scout_explores_expectimax_scout_takes_target():
    """Over ten seeds: MI-UCB's scout heads north into the unexplored rows (nearly always);
    expectimax's heads for the target. Dec-MCTS may let green take the target under either
    objective now and then, so the claim is about the share of seeds, not each one."""
    start = (10.5, 5.5)
    target = (TARGET[0] + 0.5, TARGET[1] + 0.5)
    north = closer = 0
    for seed in range(1, 11):
        if heading_vector(first_moves("mi_ucb", seed)["red"])[1] > 0.5:
            north += 1
        dx, dy = heading_vector(first_moves("expectimax", seed)["red"])
        after = (start[0] + 2.5 * dx, start[1] + 2.5 * dy)
        if math.dist(after, target) < math.dist(start, target) - 0.5:
            closer += 1
    assert north >= 9, north
    assert closer >= 8, closer
