"""The multi-process runtime: a world server and agents as separate processes over Zenoh."""

from __future__ import annotations

import json
import signal
import sqlite3
import time

import pytest

from deploy.simulate import simulate
from miucb_world.kernel.scenario import load_scenario

from .conftest import TEAMS
from .procs import Team, alive, wait_for, write_team

pytestmark = pytest.mark.processes  # every test here starts processes

def run_team(tmp_path, team, seed=3):
    sc = load_scenario(team)
    with Team(team, tmp_path, seed, [r.id for r in sc.robots]) as t:
        t.start_world()
        for r in t.robots:
            t.start_agent(r)
        codes = t.wait_all(timeout=90)
        logs = {n: t.log(n) for n in t.procs}
    assert all(c == 0 for c in codes.values()), (codes, logs)
    return json.loads(t.results.read_text()), t.ledger, logs


@pytest.mark.xdist_group("watched-mission")  # the session's fixture runs once
def test_processes_reproduce_simulate_and_ledger_agrees(watched_mission):
    # the session's short mission of processes (tests/shared_mission.py; its watchers change
    # nothing)
    m = watched_mission
    m.check()
    results, ledger, logs = m.results, m.team_run.ledger, m.logs()
    # same team file and seed, in one process: the same actions, confirmations and metrics
    sim = json.loads(json.dumps(simulate(load_scenario(m.team), m.seed).to_json()))
    assert results["history"] == sim["history"]
    assert results["confirmations"] == sim["confirmations"]
    for k in ("steps", "confirmed", "fraction", "distance", "reward_per_distance", "targets"):
        assert results[k] == sim[k], k
    assert results["completed"] is True
    # the ledger holds every step of every robot and the same confirmations
    db = sqlite3.connect(ledger)
    rows = db.execute("SELECT step, robot, action FROM steps ORDER BY step, robot").fetchall()
    assert len(rows) == 2 * (results["steps"] + 1)
    for h in results["history"]:
        for robot, action in h["actions"].items():
            assert (h["step"], robot, action) in rows
    conf = db.execute("SELECT cell, robot, step FROM confirmations ORDER BY step, cell").fetchall()
    assert [tuple(c.values()) for c in results["confirmations"]] == conf
    # the mechanism metrics: the same in the results, the simulation and the ledger
    assert results["mechanism"] == sim["mechanism"]
    terms = {(s, r): [mi, cgf] for s, r, mi, cgf in db.execute(
        "SELECT step, robot, mi, cgf FROM steps WHERE step > 0")}
    assert terms == {(h["step"], r): t for h in results["history"] for r, t in h["terms"].items()}
    credit = db.execute("SELECT cell, robot, step, task_only, first_look, cue_step, delegated "
                        "FROM confirmations ORDER BY step, cell").fetchall()
    assert credit == [(c["cell"], c["robot"], c["step"], int(c["task_only"]), c["first_look"],
                       c["cue_step"], int(c["delegated"]))
                      for c in results["mechanism"]["confirmations"]]
    meta = dict(db.execute("SELECT key, value FROM meta").fetchall())
    assert json.loads(meta["mechanism"]) == results["mechanism"]
    assert "Traceback" not in "".join(logs.values())


def test_a_fixed_length_mission_of_processes_runs_every_step(tmp_path):
    # one target next to the starts: found in a few steps, after which the world would end an
    # ordinary mission; with end_when_all_confirmed false it opens every step to the last
    over = {"targets": {"count": None, "cells": [[4, 2]]}, "planner": {"iterations": 60}}
    early = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", mission={"steps": 8}, **over)
    ended = simulate(load_scenario(early), 2)
    assert ended.confirmed == 1 and ended.steps < 8
    (tmp_path / "fixed").mkdir()
    team = write_team(tmp_path / "fixed", TEAMS / "paper-two-robots.yaml",
                      mission={"steps": 8, "end_when_all_confirmed": False}, **over)
    results, _, logs = run_team(tmp_path / "fixed", team, seed=2)
    assert results["steps"] == 8 and len(results["history"]) == 8, logs["world"]
    sim = json.loads(json.dumps(simulate(load_scenario(team), 2).to_json()))
    assert results["history"] == sim["history"]
    assert results["confirmed"] == 1 and results["completed"] is True


def test_realtime_mission_completes(tmp_path):
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", mission={"steps": 6},
                      runtime={"clock": "realtime", "period": 0.4})
    t0 = time.monotonic()
    results, _, logs = run_team(tmp_path, team, seed=2)
    assert results["steps"] == 6 or results["confirmed"] == results["targets"]
    assert time.monotonic() - t0 >= 6 * 0.4
    # real time: a robot late for a step holds still in it (how many are late depends on the
    # machine's load: on a loaded one the first steps pass while the agents warm up), but
    # every robot acts in the mission
    acted = {r for h in results["history"] for r in h["actions"]}
    assert acted == {"red", "green"}, results["history"]


def test_agent_outlives_a_dead_world_and_stops_on_sigterm(tmp_path):
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", mission={"steps": 40},
                      planner={"iterations": 3000})
    with Team(team, tmp_path, 1, ["red", "green"]) as t:
        world = t.start_world()
        agents = [t.start_agent(r) for r in t.robots]
        deadline = time.monotonic() + 30
        while "step 2/40 done" not in t.log("world"):
            assert time.monotonic() < deadline, t.log("world")
            time.sleep(0.1)
        world.send_signal(signal.SIGKILL)
        world.wait(timeout=5)
        # the agents keep retrying and planning; none crashes for it (waited for, not slept:
        # a loaded machine may still be planning the step when the world dies). An agent that
        # was waiting for the next step's clock notices the world's token vanish instead of an
        # unanswered step request: either is noticing.
        noticed = ("did not answer", "the world is gone")
        wait_for(lambda: any(n in t.log("red") + t.log("green") for n in noticed), 60,
                 "an agent to notice that the world does not answer")
        assert all(a.poll() is None for a in agents), [t.log(r) for r in t.robots]
        for a in agents:
            a.send_signal(signal.SIGTERM)
        t0 = time.monotonic()
        for a in agents:
            a.wait(timeout=5)
        assert time.monotonic() - t0 < 5
        pids = [p.pid for p in t.procs.values()]
    assert not any(alive(p) for p in pids)


def test_world_waits_for_robots_then_gives_up(tmp_path):
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml",
                      runtime={"startup_timeout": 1.5})
    with Team(team, tmp_path, 1, ["red", "green"]) as t:
        t.start_world()
        code = t.wait_world(timeout=20)
        log = t.log("world")
    assert code == 1 and "robots never joined: green, red" in log
