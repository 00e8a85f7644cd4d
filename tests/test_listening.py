"""A listening radius (`zenoh: {listen_radius_m: R}`, docs/protocol.md "Listening radius"):
the region geometry against brute force, the rule that replaces "every belief equal" (over
every cell within R of a robot its belief equals the team's) in `simulate`, and a mission of
real processes that subscribe by region and pull what they missed, equal to `simulate`'s."""

from __future__ import annotations

import json
import math
import random
import re
import subprocess
import sys

import numpy as np
import pytest
import yaml

from deploy.bench.scale import BY_KIND, PLANNING, weak_team
from deploy.simulate import Listening, lockstep, simulate
from deploy.teamfile import DeployError, check_team, parse_deploy
from miucb_agent.core import AgentCore
from miucb_agent.listening import Hearing
from miucb_world.kernel.regions import Regions, regions_for
from miucb_world.kernel.scenario import ScenarioError, parse_scenario


def _team(radius: float | None = 8.0, steps: int = 8, iterations: int = 200) -> dict:
    data = weak_team(8, steps, iterations)  # 8 robots on 80 m x 80 m
    if radius is not None:
        data["zenoh"]["listen_radius_m"] = radius
    return data


def test_regions_near_is_every_region_within_the_distance():
    rg = Regions((50.0, 30.0), 7.0, 5.0, 9.0)
    assert rg.shape == (8, 5)
    rnd = random.Random(3)
    for _ in range(300):
        x, y, d = rnd.uniform(-2, 52), rnd.uniform(-2, 32), rnd.uniform(0, 20)
        brute = set()
        for ix in range(8):
            for iy in range(5):  # distance from (x, y) to the rectangle, by sampling its edge
                cx = min(max(x, ix * 7.0), (ix + 1) * 7.0)
                cy = min(max(y, iy * 7.0), (iy + 1) * 7.0)
                if math.hypot(cx - x, cy - y) <= d:
                    brute.add(f"{ix}_{iy}")
        assert rg.near((x, y), d) == brute
    assert rg.region_of((49.9, 29.9)) == "7_4" and rg.region_of((-1.0, 0.0)) == "0_0"
    assert rg.valid("7_4") and not rg.valid("8_0") and not rg.valid("07_4")
    assert rg.subscribed((10.0, 10.0)) >= rg.listening((10.0, 10.0))


def test_hearing_fuses_a_region_once_it_comes_within_hearing():
    """A reading made in a region not listened to is not due; once the robot comes near it is
    (with the earlier ones made there), and a teammate standing there is heard from then on."""
    rg = Regions((100.0, 10.0), 10.0, 5.0, 8.0)
    h = Hearing(rg, "a")
    near, earlier = h.step(0, (5.0, 5.0), {"a": "0_0", "b": "5_0"})
    assert near == frozenset() and earlier == [] and ("b", 0) not in h.due
    near, earlier = h.step(1, (5.0, 5.0), {"a": "0_0", "b": "5_0"})
    assert near == frozenset() and ("b", 1) not in h.due
    near, earlier = h.step(2, (45.0, 5.0), {"a": "4_0", "b": "5_0"})
    assert near == {"b"} and earlier == [("b", 0), ("b", 1)] and ("b", 2) in h.due
    covered = h.covered({("b", 2)})
    assert ("b", 2) in covered and ("b", 0) not in covered and ("c", 9) in covered


def _runs(where: list[dict[str, str]]) -> dict[str, list[tuple[int, str]]]:
    """Per-step regions as the world's `Where` runs."""
    runs: dict[str, list[tuple[int, str]]] = {}
    for t, w in enumerate(where):
        for r, g in w.items():
            rs = runs.setdefault(r, [])
            if not rs or rs[-1][1] != g:
                rs.append((t, g))
    return runs


def test_a_robot_started_again_learns_where_the_team_stood_and_hears_as_if_it_had_lived():
    """A robot started again at step s0 under a radius heard no clock before: with the world's
    runs of where the team stood (`Hearing.learn`), the readings made in a region it comes to
    listen to later come due as they do for the robot that lived through the mission; without
    them some never do (the defect before `world/where`)."""
    data = _team(steps=24, iterations=60)
    scenario = parse_scenario(data)
    regions = regions_for(scenario, data)
    where, poses = [], []
    for _rec, world, _agents in lockstep(scenario, 1, regions=regions):
        where.append(regions.of_poses({r: st.pose for r, st in world.robots.items()}))
        poses.append({r: st.pose for r, st in world.robots.items()})
    s0, late_any = 6, 0
    for robot in where[0]:
        lived, learnt, fresh = (Hearing(regions, robot) for _ in range(3))
        for t in range(s0):
            lived.step(t, poses[t][robot], where[t])
        runs = _runs(where[:s0])
        assert learnt.learn(runs, s0 - 1) == sum(1 for w in where[:s0] for r in w if r != robot)
        for t in range(s0, len(where)):
            a = lived.step(t, poses[t][robot], where[t])
            b = learnt.step(t, poses[t][robot], where[t])
            c = fresh.step(t, poses[t][robot], where[t])
            if t == s0:  # all it listens to is new to it: what came before there comes due
                assert a[0] == b[0] and set(a[1]) <= set(b[1])
            else:
                assert a == b, (robot, t)
                late_any += a[1] != c[1]
        assert {k for k in lived.due if k[1] >= s0} <= learnt.due
        assert learnt._made == lived._made
    assert late_any  # without learning, some robot's earlier readings never came due
    # a robot the world went on without (behind, holding where it stood) for steps a..b-1:
    # the teammates' readings of those steps made where it listens come due at step b
    a, b, missed = 4, 9, 0
    for robot in where[0]:
        behind = Hearing(regions, robot)
        for t in range(a):
            behind.step(t, poses[t][robot], where[t])
        behind.learn(_runs(where[:b]), b - 1)
        pose = poses[a - 1][robot]
        behind.step(b, pose, where[b])
        gone = {(r, t) for t in range(a, b) for r, g in where[t].items()
                if r != robot and g in regions.listening(pose)}
        assert gone <= behind.due, (robot, gone - behind.due)
        missed += len(gone)
    assert missed
    # a run of region "" is steps a teammate did not act in: no reading of them comes due
    h = Hearing(Regions((100.0, 10.0), 10.0, 5.0, 8.0), "a")
    assert h.learn({"a": [(0, "0_0")], "b": [(0, "5_0"), (2, ""), (4, "5_0")]}, 5) == 4
    assert h.step(6, (45.0, 5.0), {"b": "5_0"})[1] == [("b", 0), ("b", 1), ("b", 4), ("b", 5)]


def test_unset_radius_hears_the_whole_team():
    data = _team(None)
    assert regions_for(parse_scenario(data), data) is None


@pytest.mark.parametrize("zenoh, expected", [
    ({"listen_radius_m": 0}, "zenoh.listen_radius_m: Input should be greater than 0"),
    ({"listen_radius_m": 5, "region_m": -1}, "zenoh.region_m: Input should be greater than 0"),
])
def test_radius_errors_name_the_field(zenoh, expected):
    with pytest.raises(DeployError) as e:
        parse_deploy({"zenoh": zenoh}, ["red"], "team.yaml")
    assert expected in str(e.value), str(e.value)


def test_a_radius_needs_the_lockstep_clock(tmp_path):
    data = _team()
    data["runtime"] = {"clock": "realtime", "period": 0.5}
    (tmp_path / "t.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(ScenarioError, match="listen_radius_m needs runtime.clock lockstep"):
        check_team(str(tmp_path / "t.yaml"))


def test_belief_within_the_radius_equals_the_teams(monkeypatch):
    """At every step, over every cell within R of a robot, its belief (counts, confirmations,
    known-empty cells) equals one that fused every reading the team made; beyond R it may
    differ, and does (robots do not hear the whole team)."""
    data = _team(steps=10, iterations=120)
    scenario = parse_scenario(data)
    regions = regions_for(scenario, data)
    made = []
    real = Listening.fuse

    def spy(self, agents, readings):
        made.extend(readings)
        return real(self, agents, readings)

    monkeypatch.setattr(Listening, "fuse", spy)
    differs = 0
    for _rec, _world, agents in lockstep(scenario, 1, regions=regions):
        for a in agents.values():
            team = AgentCore(scenario, a.robot, 1).belief
            for r in made:
                team.fuse(r)
            d = np.hypot(*(a.grid.centres - np.asarray(a.pose)).T)
            within = d <= regions.radius
            assert within.any()
            for field in ("n_pos", "n_neg", "confirmed", "empty"):
                mine, theirs = getattr(a.belief, field), getattr(team, field)
                assert np.array_equal(mine[within], theirs[within]), (a.robot, field)
            differs += not np.array_equal(a.belief.n_pos, team.n_pos)
    assert differs > 0  # the radius does leave far readings out


def test_a_radius_changes_whom_a_robot_hears_but_not_a_mission_without_one():
    """With R = 8 m on the 80 m map, robots hear a teammate or two, not seven; a radius
    larger than the map hears everyone and plays the mission of no radius at all."""
    data = _team(steps=4, iterations=100)
    scenario = parse_scenario(data)
    whole = simulate(scenario, 1).to_json()
    wide = dict(data, zenoh={"listen_radius_m": 500.0})
    assert simulate(scenario, 1, zenoh=wide["zenoh"]).to_json()["history"] == whole["history"]
    listening = Listening(regions_for(scenario, data), [r.id for r in scenario.robots])
    cores = {r.id: AgentCore(scenario, r.id, 1) for r in scenario.robots}
    from deploy.simulate import act
    from miucb_world.kernel.sensing import HOLD
    from miucb_world.world import World
    readings = [cores[r].observe(res) for r, res in
                act(World(scenario, 1), 0, dict.fromkeys(cores, HOLD)).items()]
    listening.fuse(cores, readings)
    heard = [len(h.near) for h in listening.hearing.values()]
    assert max(heard) < 7 and sum(heard) > 0, heard


def _up(tmp_path, data: dict) -> tuple[subprocess.CompletedProcess, dict]:
    """`miucb up` of the team `data` (it must succeed): its output and results."""
    team = tmp_path / "team.yaml"
    team.write_text(yaml.safe_dump(data))
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "deploy.cli", "up", str(team), "--port", "0",
                        "--out", str(out), "--timeout", "240"], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    return p, json.loads((out / "results.json").read_text())


def test_a_mission_of_processes_with_a_radius_equals_simulate(tmp_path):
    """`miucb up` of eight robot processes that listen within 8 m: each subscribes to the
    regions near it (re-declared as it moves), waits only for the teammates it hears, and
    pulls the readings made in a region before it came within hearing; the mission is
    `simulate`'s bit for bit, every robot's final belief its simulated core's, and each robot
    takes in fewer messages than the team sends."""
    data = _team(steps=8, iterations=200)
    p, results = _up(tmp_path, data)
    scenario = parse_scenario(data)
    sim = json.loads(json.dumps(simulate(scenario, 1, zenoh=data["zenoh"]).to_json()))
    assert results["history"] == sim["history"]
    assert results["confirmations"] == sim["confirmations"]
    assert not re.search(r"[1-9]\d* waits timed out", p.stdout)
    # and every robot ends with the belief its core has in simulate: the readings that came
    # due late (their region came within hearing) were all pulled, below the watermark too
    *_, (_rec, _world, agents) = lockstep(scenario, 1, regions=regions_for(scenario, data))
    logged = dict(re.findall(r"^(\S+)\s+\| .* mission over at step \d+: .*; belief (\w+),",
                             p.stdout, re.M))
    assert logged == {r: a.belief.digest() for r, a in agents.items()}, p.stdout
    assert "readings never fused" not in p.stdout and "still running" not in p.stdout
    ins = [int(n) for n in re.findall(r"mission over at step \d+: [\d.]+ m travelled, (\d+) "
                                      r"messages in", p.stdout)]
    outs = [int(n) for n in re.findall(r"messages in, (\d+) out", p.stdout)]
    assert len(ins) == 8 and max(ins) < sum(outs) - max(outs), (ins, outs)
    # what each took in while the mission ran, by kind (`miucb bench --scale` reads it): at
    # least a clock a step, and its neighbours' plans and readings
    assert len(BY_KIND.findall(p.stdout)) == 8
    for _, listed in BY_KIND.findall(p.stdout):
        kinds = {k: (int(m), int(b)) for k, m, b in re.findall(r"(\w+) (\d+) msgs (\d+) B",
                                                                listed)}
        assert kinds["clock"][0] >= 8 and kinds["plan"][0] and kinds["detections"][0], listed
    # and the CPU each spent in its planner (the bench's "plan" column sums it)
    planning = dict(PLANNING.findall(p.stdout))
    assert sorted(planning) == sorted(agents) and all(float(c) > 0 for c in planning.values())


def test_a_robot_that_loses_the_worlds_announcements_asks_for_the_full_clock(tmp_path):
    """Most of the world's clocks to r3 are lost (no heartbeat repeats the full one): after a
    step whose announcement it lost, r3 asks world/clock for the regions, and the mission is
    still `simulate`'s (without asking it would wait out its lockstep wait and fuse without
    them)."""
    data = _team(steps=4, iterations=60)  # 5 announcements: some 6 in 10 lost, as a rule
    data["faults"] = [{"drop": 0.6, "include_world": True, "links": [["world", "r3"]]}]
    p, results = _up(tmp_path, data)
    sim = json.loads(json.dumps(simulate(parse_scenario(data), 1, zenoh=data["zenoh"]).to_json()))
    assert results["history"] == sim["history"]
    assert "fusing without it" not in p.stdout and not re.search(r"[1-9]\d* waits timed out",
                                                                 p.stdout)


def test_a_robot_started_again_under_a_radius_learns_where_the_team_stood(tmp_path):
    """r2 is killed at step 4 and started again (`--rejoin`) at step 6 of a radius team's
    mission (paced: 25 s of it left for r2's start-up): before it fuses its first step back
    it asks the world where the team stood as each earlier step closed, and every reading
    that so came due (made in a region it then listens to, or comes to) is pulled and fused
    by the end. Its teammates neither wait for it while it is down (a wait for the teammates
    heard follows a departure) nor stall reconciling it (the relay watermark stops at the
    last step: before, it ran on through every step not due)."""
    data = _team(steps=56, iterations=150)
    data["runtime"] = {**data.get("runtime", {}), "min_step_seconds": 0.5, "lease_ms": 1000}
    data["services"] = {"r2": {"chaos": [{"at_step": 4, "action": "kill"},
                                         {"at_step": 6, "action": "start"}]}}
    p, results = _up(tmp_path, data)
    assert results["completed"], results
    assert re.search(r"^miucb: chaos: started r2 \(pid \d+\) at step 6", p.stdout, re.M)
    r2 = "\n".join(ln for ln in p.stdout.splitlines() if re.match(r"r2 +\| ", ln))
    learnt = re.search(r"learnt from the world where the team stood in steps 0 to (\d+): "
                       r"(\d+) readings", r2)
    assert learnt and int(learnt[1]) >= 7 and int(learnt[2]) >= 7 * 7, r2
    assert "readings never fused" not in p.stdout, p.stdout
    assert not re.search(r"[1-9]\d* waits timed out", p.stdout), p.stdout
