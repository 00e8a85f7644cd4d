"""After a partition heals, the two halves of a team reconcile: every robot fetches the readings
it missed from their senders' outboxes, so the belief digests agree again within a few steps and
every robot holds the confirmations the world credited (real processes over Zenoh)."""

from __future__ import annotations

import json
import subprocess
import threading
import time

import yaml

from miucb_agent.protocol import StateMsg
from miucb_world.transport import ZenohBus, zenoh_config
from miucb_world.wire import decode
from tests.procs import Team, cli, wait_for

HALVES = (("r1", "r2"), ("r3", "r4"))
TEAM = {
    "name": "reconcile-four",
    # the far target is walled in: never confirmed, so the mission runs all its steps
    "map": {"size": [24, 24], "cell": 1.0,
            "obstacles": [[18, 18, 23, 20], [18, 21, 23, 23], [18, 20, 20, 21],
                          [21, 20, 23, 21]]},
    "targets": {"cells": [[8, 5], [4, 12], [15, 10], [12, 18], [20, 20]]},
    "prior": 0.02,
    "sensors": {
        "longrange": {"kind": "scout", "range": 8.0, "visibility": [[0, 0.9], [8, 0.3]],
                      "line_of_sight": True, "p_detect": 0.9, "p_false": 0.03},
        "camera": {"kind": "task", "radius": 2.0, "p_visible": 1.0, "line_of_sight": True},
    },
    "robots": [
        {"id": "r1", "roles": ["scout", "task"], "start": [3.0, 3.0], "step": 2.0},
        {"id": "r2", "roles": ["task"], "start": [6.0, 3.0], "step": 2.0},
        {"id": "r3", "roles": ["scout", "task"], "start": [17.0, 3.0], "step": 2.0},
        {"id": "r4", "roles": ["task"], "start": [14.0, 3.0], "step": 2.0},
    ],
    "mission": {"steps": 40, "headings": 8},
    "planner": {"horizon": 5, "iterations": 400, "rounds": 1},
}


class StateLog:
    """Every robot's (belief digest, confirmed count) per step, from its StateMsg."""

    def __init__(self, endpoint: str):
        self.by_step: dict[tuple[str, int], tuple[str, int]] = {}
        self.lock = threading.Lock()
        self.bus = ZenohBus(zenoh_config(mode="client", listen=[], connect=[endpoint]))
        self.bus.subscribe("miucb/**/robot/*/state", self._on)

    def _on(self, key, payload, attachment):
        m = decode(StateMsg, payload)
        with self.lock:
            self.by_step[(m.robot, m.step)] = (m.belief_digest, m.confirmed)

    def step(self) -> int:
        with self.lock:
            return max((s for _, s in self.by_step), default=-1)

    def close(self):
        self.bus.close()


def fault(t: Team, *argv: str) -> str:
    r = subprocess.run(cli("fault", "--mission", TEAM["name"], *argv, "--connect", t.endpoint),
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stdout + r.stderr
    return r.stdout


def test_halves_reconcile_after_a_partition_heals(tmp_path):
    team = tmp_path / "team.yaml"
    team.write_text(yaml.safe_dump(TEAM))
    robots = [r["id"] for r in TEAM["robots"]]
    with Team(team, tmp_path, 1, robots) as t:
        t.start_world()
        for r in robots:
            t.start_agent(r)
        states = None
        end = time.monotonic() + 20
        while states is None:  # the world may not listen yet
            try:
                states = StateLog(t.endpoint)
            except Exception:
                assert time.monotonic() < end, "cannot reach the world"
                time.sleep(0.1)
        try:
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
        finally:
            states.close()
        logs = {n: t.log(n) for n in t.procs}
    assert all(c == 0 for c in codes.values()), (codes, logs)
    res = json.loads(t.results.read_text())
    assert res["steps"] == TEAM["mission"]["steps"], res
    seen = states.by_step

    def digests(s: int) -> dict[str, str]:
        return {r: seen[(r, s)][0] for r in robots if (r, s) in seen}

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
    assert {r: seen[(r, last)][1] for r in robots} == {r: res["confirmed"] for r in robots}
    assert any("reconciled: fused" in logs[r] for r in robots), logs
