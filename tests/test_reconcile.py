"""After a partition heals, the two halves of a team reconcile: every robot fetches the readings
it missed from their senders' outboxes, so the belief digests agree again within a few steps and
every robot holds the confirmations the world credited (real processes over Zenoh)."""

from __future__ import annotations

import contextlib
import json
import math
import re
import subprocess
import threading
import time
import uuid

import numpy as np
import pytest
import yaml

from miucb_agent.fault_rules import FaultCommand
from miucb_world.kernel.wire import Clock, Keys, decode, encode

from .conftest import TEAMS
from .procs import TOPOLOGIES, BeliefDigests, Team, cli, wait_for

pytestmark = pytest.mark.processes

HALVES = (("r1", "r2"), ("r3", "r4"))
# the shipped demo team (its far target walled in, so the mission runs all its steps), planning
# less per step so that the test is short
TEAM = yaml.safe_load((TEAMS / "demo-partition.yaml").read_text())
TEAM["planner"]["iterations"] = 400
# steps last at least 0.4 s, for the test that acts on the mission while it runs (a partition,
# a heal), which a fast planner would otherwise outrun; the others run unpaced (range faults
# follow the positions, step by step; a partition from the team file is cleared at the end).
# 30 steps: the heal comes at about step 13 (later on a loaded machine), and the rest of the
# mission shows the beliefs agreeing again
PACED = {**TEAM, "mission": {**TEAM["mission"], "steps": 30},
         "runtime": {**TEAM.get("runtime", {}), "min_step_seconds": 0.4}}


RANGE = 14.0  # metres, on a 24 m map: links come and go, and the team rarely ends apart


@contextlib.contextmanager
def _mission(tmp_path, data: dict, topology: str = "mesh"):
    """The world and an agent per robot of team `data`, and a watcher of their states; routed:
    two routers, the robots alternately the clients of each (so each half of `HALVES` has a
    robot on each router: the partition cuts across the routers' link too)."""
    team = tmp_path / "team.yaml"
    if topology == "routed":
        data = {**data, "zenoh": {**data.get("zenoh", {}), "topology": "routed",
                                  "robots_per_router": 2}}
    team.write_text(yaml.safe_dump(data))
    with Team(team, tmp_path, 1, [r["id"] for r in data["robots"]], topology=topology,
              routers=2) as t:
        t.start_world()
        for r in data["robots"]:
            t.start_agent(r["id"])
        states = BeliefDigests(t.endpoint)
        try:
            yield t, states
        finally:
            states.close()


def fault(t: Team, *argv: str) -> str:
    # the team file names the robots: `fault` ends once all four have answered, instead of
    # waiting out its --ack-wait as with a bare --mission
    r = subprocess.run(cli("fault", str(t.team), *argv, "--connect", t.endpoint),
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stdout + r.stderr
    return r.stdout


@pytest.mark.parametrize("topology", TOPOLOGIES)
def test_halves_reconcile_after_a_partition_heals(tmp_path, topology):
    robots = [r["id"] for r in TEAM["robots"]]
    with _mission(tmp_path, PACED, topology) as (t, states):
        wait_for(lambda: states.step() >= 3, 60, "step 3")
        out = fault(t, "set", "--partition", "/".join(",".join(h) for h in HALVES))
        assert "applied by r1, r2, r3, r4" in out, out
        wait_for(lambda: "teammate r3 is gone" in t.log("r1")
                 and "teammate r1 is gone" in t.log("r3"), 15, "the partition")
        cut = states.step()
        wait_for(lambda: states.step() >= cut + 5, 60, "five partitioned steps")
        fault(t, "clear")
        healed = states.step() + 1  # the first step that may begin after the heal
        codes = t.wait_all(timeout=120)
        time.sleep(0.5)
        logs = {n: t.log(n) for n in t.procs}
    assert all(c == 0 for c in codes.values()), (codes, logs)
    res = json.loads(t.results.read_text())
    assert res["steps"] == PACED["mission"]["steps"], res
    # the world paced the steps (runtime.min_step_seconds): none closed sooner after the last
    done = [_clock(m) for m in re.findall(r"^(\S+) world INFO step \d+/\d+ done", logs["world"],
                                          re.M)]
    gaps = np.diff(done) % 86400  # across midnight too
    assert len(done) == res["steps"] and gaps.min() >= 0.39, gaps
    seen = states.digests

    def digests(s: int) -> dict[str, str]:
        return {r: seen[(r, s)] for r in robots if (r, s) in seen}

    # the partition did split the team's beliefs: the halves fused different readings
    split = [s for s in range(cut + 1, healed)
             if len(set(digests(s).values())) > 1 and len(digests(s)) == 4]
    assert split, seen
    # ... and within 3 steps of the heal every robot holds the same belief, to the end
    for s in range(healed + 3, res["steps"] + 1):
        d = digests(s)
        assert len(d) == 4 and len(set(d.values())) == 1, (s, d)
    # every robot ends knowing exactly the confirmations the world credited
    last = res["steps"]
    assert {r: states.confirmed[(r, last)] for r in robots} == {r: res["confirmed"]
                                                                 for r in robots}
    assert any("reconciled: fused" in logs[r] for r in robots), logs


def test_range_limited_links_flap_and_the_team_ends_agreeing(tmp_path):
    # links are up only within RANGE m (by the world's positions): they come and go all
    # mission long; what a robot missed while out of range it fetches once back in range
    robots = [r["id"] for r in TEAM["robots"]]
    with _mission(tmp_path, {**TEAM, "faults": [{"range_m": RANGE}]}) as (t, states):
        codes = t.wait_all(timeout=180)
        time.sleep(0.5)
        logs = {n: t.log(n) for n in t.procs}
    assert all(c == 0 for c in codes.values()), (codes, logs)
    res = json.loads(t.results.read_text())
    last = res["steps"]
    assert last == TEAM["mission"]["steps"], res
    # links flapped: some robot saw a teammate go out of range and come back
    assert any("is gone" in logs[r] and "is back" in logs[r] for r in robots), logs
    assert any("reconciled: fused" in logs[r] for r in robots), logs
    # each robot's own last word (its final state message may not outlive the process)
    final = {r: re.findall(r"belief (\w+), (\d+) confirmed$", logs[r], re.M)[-1]
             for r in robots}
    # robots that end in radio reach of each other, directly or through teammates, agree; a
    # group out of reach of the rest cannot hear what it lacks (nothing crosses the gap)
    groups = _groups(res["history"][-1]["poses"], RANGE)
    tails = {r: logs[r].splitlines()[-12:] for r in robots}  # why, if they disagree
    for g in groups:
        assert len({final[r][0] for r in g}) == 1, (groups, final, tails)
        if len(groups) == 1:
            assert {int(final[r][1]) for r in g} == {res["confirmed"]}, (final, res)
    print(f"radio groups at the end: {groups}; beliefs {final}")


def test_a_teammate_out_of_reach_until_after_the_last_step_is_reconciled_at_the_end(tmp_path):
    # r3 is cut off from the rest for the whole mission (the team file's partition) and back in
    # reach only once the world has ended: nobody has any of its readings, nor it any of
    # theirs, and nobody heard it act. Each robot learns from the world's last clock that every
    # teammate acted in the last step, so it does not stop settling until it holds their
    # readings; when the partition is cleared, they are fetched and all four beliefs agree.
    robots = [r["id"] for r in TEAM["robots"]]
    cut_off = {**TEAM, "faults": [{"partition": [["r1", "r2", "r4"], ["r3"]]}]}
    keys = Keys(TEAM["name"])
    done = threading.Event()

    def on_clock(key, payload, attachment):
        if decode(Clock, payload).state == "done":
            done.set()

    with _mission(tmp_path, cut_off) as (t, states):
        states.bus.subscribe(keys.clock, on_clock)
        assert done.wait(timeout=180), "the mission never ended"
        # the robots settle for up to SETTLE s (5) after the end: clear the partition now,
        # while the world (this client's link to the team) is still there; an injector
        # applies one command id once
        clear = encode(FaultCommand(op="clear", id=uuid.uuid4().hex))
        while t.procs["world"].poll() is None:
            states.bus.publish(keys.faults, clear, reliable=True)
            time.sleep(0.05)
        codes = t.wait_all(timeout=60)
        logs = {n: t.log(n) for n in t.procs}
    assert all(c == 0 for c in codes.values()), (codes, logs)
    res = json.loads(t.results.read_text())
    assert res["steps"] == TEAM["mission"]["steps"], res
    assert "teammate r3 is gone" in logs["r1"] and "teammate r1 is gone" in logs["r3"], logs
    final = {r: re.findall(r"belief (\w+), (\d+) confirmed$", logs[r], re.M)[-1]
             for r in robots}
    tails = {r: logs[r].splitlines()[-8:] for r in robots}
    assert len({final[r][0] for r in robots}) == 1, (final, tails)
    assert {int(final[r][1]) for r in robots} == {res["confirmed"]}, (final, res)
    # r3's 41 readings were fetched by each of the others, and theirs by r3, all at the end
    assert all("reconciled: fused" in logs[r] for r in robots), tails
    assert not any("readings never fused" in logs[r] for r in robots), tails


def _clock(stamp: str) -> float:
    """Seconds since midnight of a log line's HH:MM:SS.mmm stamp."""
    h, m, sec = stamp.split(":")
    return 3600 * int(h) + 60 * int(m) + float(sec)


def _groups(poses: dict[str, list[float]], reach: float) -> list[set[str]]:
    """The robots' connected groups when each links to those within `reach` metres."""
    groups: list[set[str]] = []
    for r in poses:
        linked = [g for g in groups if any(math.dist(poses[r], poses[o]) <= reach for o in g)]
        merged = {r}.union(*linked)
        groups = [g for g in groups if g not in linked] + [merged]
    return sorted(groups, key=sorted)
