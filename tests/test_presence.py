"""A liveliness token is unsigned: alone it marks a departure, never an arrival. An outsider
without the mission key who declares a killed robot's token must not stall a signed lockstep
mission (real processes over Zenoh)."""

from __future__ import annotations

import json
import os
import re
import signal

import pytest
import yaml

from miucb_world.kernel.keys import new_keys, write_key_dir
from miucb_world.kernel.wire import Keys
from miucb_world.kernel.zenoh_bus import ZenohBus, zenoh_config

from .conftest import small_scenario
from .procs import Team, wait_for
from .test_faults import BASE


def closed(t: Team) -> int:
    """The last step the world has closed, from its log."""
    return max((int(n) for n in re.findall(r"step (\d+)/\d+ done", t.log("world"))), default=-1)


def test_a_request_sent_before_a_robot_left_does_not_count_it_heard_again():
    """In process: green's request for the step open when it left, delivered after its token
    went, and a token forged for green then: the world waits only for red. (A fresh clone's
    suite once stalled so, 40 s a step: the late request had counted green heard again.) Its
    request for a later step, as a restarted green sends, does count."""
    import msgpack

    from miucb_world.kernel.bus import MemoryBus
    from miucb_world.kernel.scenario import RuntimeSpec
    from miucb_world.server import WorldServer

    sc = small_scenario(robots=[{"id": "red", "roles": ["scout", "task"], "start": [1.0, 1.0]},
                                {"id": "green", "roles": ["task"], "start": [5.0, 5.0]}])
    srv = WorldServer(sc, 1, MemoryBus(), "presence", RuntimeSpec())
    keys = Keys("presence")

    def request(robot: str, step: int) -> None:
        action = -1 if step == 0 else 0
        assert srv.on_step(keys.step(robot), msgpack.packb(
            {"v": 1, "robot": robot, "step": step, "action": action})) is not None

    with srv.lock:
        for r in ("red", "green"):
            srv._presence("join", r)
        srv.state, srv.heard = "running", {"red", "green"}
    for r in ("red", "green"):
        request(r, 0)
    with srv.lock:
        srv._close_step()
        srv._presence("leave", "green")
    request("green", 1)  # sent before it was killed
    with srv.lock:
        srv._presence("join", "green")  # an outsider's token
        assert srv.alive & srv.heard == {"red"}
    request("red", 1)
    with srv.lock:
        srv._close_step()
    request("green", 2)  # green started again, acting in the open step
    with srv.lock:
        assert srv.alive & srv.heard == {"red", "green"}


@pytest.mark.processes
def test_an_outsiders_token_for_a_killed_robot_stalls_nothing(tmp_path):
    team = tmp_path / "team.yaml"
    # paced, so that it outlives the checks (over by about step 10 of its 40)
    team.write_text(yaml.safe_dump({**BASE, "mission": {"steps": 40, "headings": 8},
                                    "planner": {**BASE["planner"], "iterations": 300},
                                    "runtime": {"min_step_seconds": 0.2}}))
    keys = write_key_dir(tmp_path / "keys", new_keys(["red", "green"]))
    with Team(team, tmp_path, 1, ["red", "green"], keys=keys) as t:
        t.start_world()
        t.start_agent("red")
        green = t.start_agent("green")
        wait_for(lambda: closed(t) >= 4, 90, "step 4")
        os.kill(green.pid, signal.SIGKILL)  # killed for good: no restart
        green.wait(timeout=10)
        wait_for(lambda: "robot green left" in t.log("world"), 15, "the world to see it leave")
        before = closed(t)
        outsider = ZenohBus(zenoh_config(mode="client", listen=[], connect=[t.endpoint]))
        try:  # no key: it can declare a token, but sign nothing
            outsider.declare_token(Keys(BASE["name"]).alive("green"))
            wait_for(lambda: t.log("world").count("robot green joined") >= 2, 15,
                     "the world to see the forged token")
            held = closed(t)
            # with the token held, the mission goes on as it did without green
            wait_for(lambda: closed(t) >= held + 5, 60, "steps closed while the token is held")
        finally:
            outsider.close()
        codes = {n: p.wait(timeout=120) for n, p in t.procs.items() if n != "green"}
        logs = {n: t.log(n) for n in t.procs}
    assert codes == {"world": 0, "red": 0}, (codes, logs)
    res = json.loads(t.results.read_text())
    assert res["steps"] == 40 or res["confirmed"] == len(BASE["targets"]["cells"]) - 1, res
    assert before >= 4
    assert "teammate green is back" not in logs["red"]  # red never took the token for green
    assert "Traceback" not in "".join(logs.values())
