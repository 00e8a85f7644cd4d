"""Process faults over real processes: an agent killed and restarted, the world killed and
resumed from its ledger."""

from __future__ import annotations

import datetime
import json
import re
import signal
import sqlite3
import time

import pytest

from .conftest import TEAMS
from .procs import BeliefDigests, Team, wait_for, write_team

pytestmark = pytest.mark.processes  # every test here starts processes

# steps last at least 0.3 s: a restarted process must find the mission still running
LONG = dict(mission={"steps": 25}, planner={"iterations": 600, "rounds": 2},
            runtime={"lease_ms": 1000, "min_step_seconds": 0.3})


def log_time(line: str) -> float:
    hms = re.match(r"(\d\d):(\d\d):(\d\d)\.(\d\d\d)", line).groups()
    h, m, s, ms = map(int, hms)
    return h * 3600 + m * 60 + s + ms / 1000


def test_killed_agent_is_noticed_and_rejoins_with_the_team_belief(tmp_path):
    # 0.6 s a step: the 20 steps after the kill leave a restarted red 12 s to start and
    # rejoin with steps to go (at 0.3 s, under a loaded suite, the mission once ended first)
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml",
                      **{**LONG, "runtime": {**LONG["runtime"], "min_step_seconds": 0.6}})
    with Team(team, tmp_path, 2, ["red", "green"]) as t:
        t.start_world()
        red = t.start_agent("red")
        t.start_agent("green")
        wait_for(lambda: "world up" in t.log("world"), 20, "the world")
        states = BeliefDigests(t.endpoint)
        try:
            wait_for(lambda: "step 5/25 done" in t.log("world"), 60, "step 5")
            red.send_signal(signal.SIGKILL)
            now = datetime.datetime.now()
            killed = now.hour * 3600 + now.minute * 60 + now.second + now.microsecond / 1e6
            red.wait(timeout=5)
            wait_for(lambda: "teammate red is gone" in t.log("green"), 5, "green to notice")
            gone = [ln for ln in t.log("green").splitlines() if "teammate red is gone" in ln]
            assert log_time(gone[0]) - killed < 1.0
            t.start_agent("red", "--rejoin")  # the mission went on without red meanwhile
            codes = t.wait_all(timeout=120)
        finally:
            states.close()
        logs = {n: t.log(n) for n in t.procs}
    assert codes["world"] == 0 and codes["green"] == 0, logs
    assert "recovered the team's belief from green" in logs["red"]
    results = json.loads(t.results.read_text())
    assert results["completed"] and results["steps"] >= 6
    # after red is back, both robots hold the same belief after every step
    back = min(s for (r, s) in states.digests if r == "red" and s > 5)
    common = [s for (r, s) in states.digests if r == "red" and s > back
              and ("green", s) in states.digests]
    assert common, states.digests
    for s in common:
        assert states.digests[("red", s)] == states.digests[("green", s)], s


def test_world_killed_and_resumed_loses_and_doubles_nothing(tmp_path):
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", **LONG)
    with Team(team, tmp_path, 4, ["red", "green"]) as t:
        world = t.start_world()
        for r in t.robots:
            t.start_agent(r)
        wait_for(lambda: "step 8/25 done" in t.log("world"), 60, "step 8")
        world.send_signal(signal.SIGKILL)
        world.wait(timeout=5)
        db = sqlite3.connect(t.ledger)
        before = db.execute("SELECT cell, robot, step FROM confirmations").fetchall()
        steps_before = db.execute("SELECT count(*) FROM steps").fetchone()[0]
        db.close()
        time.sleep(1.0)  # the agents retry meanwhile
        t.extra.append("--resume")
        t.start_world()
        codes = t.wait_all(timeout=120)
        logs = {n: t.log(n) for n in t.procs}
    assert all(c == 0 for c in codes.values()), (codes, logs)
    assert "resuming mission at step" in logs["world"]
    results = json.loads(t.results.read_text())
    final = [(c["cell"], c["robot"], c["step"]) for c in results["confirmations"]]
    assert len({c for c, _, _ in final}) == len(final)  # nothing doubled
    assert set(before) <= set(final)  # nothing lost
    db = sqlite3.connect(t.ledger)
    after = db.execute("SELECT cell, robot, step FROM confirmations ORDER BY step, cell").fetchall()
    rows = db.execute("SELECT step, robot FROM steps").fetchall()
    assert sorted(final, key=lambda c: (c[2], c[0])) == after
    # the mechanism metrics re-derived by the resumed world agree with its ledger
    credit = db.execute("SELECT cell, robot, step, cue_step, delegated FROM confirmations "
                        "ORDER BY step, cell").fetchall()
    assert credit == [(c["cell"], c["robot"], c["step"], c["cue_step"], int(c["delegated"]))
                      for c in results["mechanism"]["confirmations"]]
    assert len(rows) == len(set(rows)) >= steps_before  # each (step, robot) once
    assert results["completed"] and len(results["history"]) == results["steps"]
