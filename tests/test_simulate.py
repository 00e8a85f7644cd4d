"""The in-process team runner and the `miucb simulate` command."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from deploy.simulate import simulate, split_budget
from miucb_world.world import World

from .conftest import TEAMS, small_scenario
from .procs import write_team


def test_split_budget():
    assert split_budget(10, 3) == [4, 3, 3] and sum(split_budget(1000, 4)) == 1000


@pytest.mark.slow
def test_mission_metrics_are_consistent(small):
    res = simulate(small, 4)
    assert 1 <= res.steps <= small.mission.steps
    assert len(res.history) == res.steps
    w = World(small, 4)
    assert res.targets == w.targets.tolist()
    assert {c["cell"] for c in res.confirmations} <= set(res.targets)
    assert res.fraction == res.confirmed / 3
    for r, d in res.distance.items():
        moved = sum(1 for h in res.history if h.actions[r] >= 0)
        assert d <= moved * 2.5 + 1e-9
    if sum(res.distance.values()):
        assert res.reward_per_distance == res.confirmed / sum(res.distance.values())


def test_mission_ends_when_every_target_is_confirmed():
    sc = small_scenario(targets={"count": None, "cells": [[4, 2]]}, mission={"steps": 30})
    res = simulate(sc, 1)
    assert res.confirmed == 1 and res.steps < 30


def test_a_fixed_length_mission_runs_every_step():
    """end_when_all_confirmed false: the same mission, on past its last confirmation, so every
    method's confirmations and distance are counted over the same steps."""
    one = {"count": None, "cells": [[4, 2]]}
    early = simulate(small_scenario(targets=one, mission={"steps": 12}), 1)
    fixed = simulate(small_scenario(targets=one, mission={
        "steps": 12, "end_when_all_confirmed": False}), 1)
    assert early.confirmed == fixed.confirmed == 1 and early.steps < 12
    assert fixed.steps == 12 and len(fixed.history) == 12
    assert ([h.actions for h in fixed.history[:early.steps]]
            == [h.actions for h in early.history])
    assert fixed.distance["red"] > early.distance["red"]


@pytest.mark.slow
def test_same_seed_same_mission(small):
    a, b = simulate(small, 9), simulate(small, 9)
    assert a.to_json() | {"history": None} == b.to_json() | {"history": None}
    assert [h.actions for h in a.history] == [h.actions for h in b.history]


@pytest.mark.processes
def test_cli_simulate_twice_identical_output(tmp_path):
    # the shipped paper team, shortened: determinism does not need the full budget
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", mission={"steps": 12},
                      planner={"iterations": 300})
    outs = []
    for k in range(2):
        js = tmp_path / f"run{k}.json"
        p = subprocess.run([sys.executable, "-m", "deploy.cli", "simulate", str(team),
                            "--seed", "1", "--json", str(js)],
                           capture_output=True, text=True, timeout=300, check=True)
        outs.append((p.stdout.replace(str(js), "X"), json.loads(js.read_text())))
    assert outs[0] == outs[1]
    assert "targets confirmed" in outs[0][0] and "reward per distance" in outs[0][0]
    assert "step   1/12" in outs[0][0]
    data = outs[0][1]
    assert data["seed"] == 1 and data["targets"] == 3 and len(data["history"]) == data["steps"]
