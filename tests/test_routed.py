"""`zenoh.topology: routed`: the team file's setting (pure), the plan `miucb up` makes of it
(pure), and a routed mission of real processes: two routers (`miucb router`, linked), the world
and the robots their clients (one link each), which plays exactly `miucb simulate`'s mission,
while `miucb monitor`, `miucb record` and `miucb fault` attach to it through the running
registry as they do to a mesh. The fault, partition, kill and rejoin tests that also run on a
routed team are parametrized on the topology where they live (tests/procs.py `TOPOLOGIES`)."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import pytest
import yaml

from deploy.bench.scale import scale_team, tcp_links
from deploy.launch.plan import default_command, make_plan
from deploy.simulate import simulate
from deploy.teamfile import DeployError, parse_deploy
from miucb_world.kernel.scenario import load_scenario

from .conftest import TEAMS
from .procs import cli, stop_all, write_team
from .test_chaos import Up, service_lines

ROBOTS = ["red", "green"]


# ---------------------------------------------------------------- the team file (pure)


@pytest.mark.parametrize("zenoh, expected", [
    ({"topology": "star"}, "zenoh.topology: Input should be 'mesh' or 'routed'"),
    ({"topology": "routed", "robots_per_router": 0},
     "zenoh.robots_per_router: Input should be greater than or equal to 1"),
    ({"robots_per_router": "4"}, "zenoh.robots_per_router: Input should be a valid integer"),
    ({"topology": "routed", "routers": 2}, "zenoh.routers: Extra inputs are not permitted"),
])
def test_zenoh_section_errors_name_the_field(zenoh, expected):
    with pytest.raises(DeployError) as e:
        parse_deploy({"zenoh": zenoh}, ROBOTS, "team.yaml")
    assert str(e.value).startswith("team.yaml: invalid team file\n")
    assert expected in str(e.value), str(e.value)


def test_routers_are_ups_and_take_no_settings():
    with pytest.raises(DeployError, match="services.router1: the routers are started by 'miucb "
                                          "up'"):
        parse_deploy({"zenoh": {"topology": "routed"},
                      "services": {"router1": {"restart": "no"}}}, ROBOTS)
    with pytest.raises(DeployError, match="robots: 'router2' is the name of one of the team's "
                                          "routers"):
        parse_deploy({"zenoh": {"topology": "routed", "robots_per_router": 1}},
                     ["red", "router2"])
    # on a mesh there are no routers: such a robot is any robot
    assert "router2" in parse_deploy({}, ["red", "router2"]).services


def test_mesh_is_the_default_and_a_router_serves_n_robots():
    mesh = parse_deploy({}, ROBOTS)
    assert mesh.topology == "mesh" and mesh.routers == () and list(mesh.services) == [
        "world", *ROBOTS]
    robots = [f"r{k}" for k in range(1, 18)]
    routed = parse_deploy({"zenoh": {"topology": "routed"}}, robots)
    assert routed.routers == ("router1", "router2")  # 16 a router by default: 17 need two
    assert routed.router_of["r16"] == "router1" and routed.router_of["r17"] == "router2"
    assert list(routed.services)[:3] == ["router1", "router2", "world"]
    assert routed.services["world"].depends_on == ["router1", "router2"]
    assert routed.services["router1"].restart == "on-failure"


# ---------------------------------------------------------------- the plan (pure)


def test_routed_plan_links_every_router_and_makes_clients(tmp_path):
    team = tmp_path / "five.yaml"
    team.write_text(yaml.safe_dump(scale_team(5, 4, 50, "routed", robots_per_router=2)))
    plan = make_plan(team, 1, 0, tmp_path / "out")
    assert plan.topology == "routed" and list(plan.routers) == ["router1", "router2", "router3"]
    assert plan.routers["router1"] == plan.endpoint  # where the tools attach
    assert len(set(plan.routers.values())) == 3
    eps = list(plan.routers.values())

    def flags(argv: list[str], flag: str) -> list[str]:
        return [argv[i + 1] for i, a in enumerate(argv) if a == flag]

    for k, name in enumerate(plan.routers):  # each links to the ones before it: all to all
        argv = default_command(plan, name, False)
        assert argv[3:5] == ["router", str(team)] and flags(argv, "--listen") == [eps[k]]
        assert flags(argv, "--connect") == eps[:k]
    world = default_command(plan, "world", False)
    assert flags(world, "--mode") == ["client"] and "--listen" not in world
    assert flags(world, "--connect") == eps  # router1 first, the others for failover
    for robot, first in (("r1", 0), ("r2", 0), ("r3", 1), ("r5", 2)):
        argv = default_command(plan, robot, True)
        assert flags(argv, "--mode") == ["client"] and "--rejoin" in argv
        assert flags(argv, "--connect")[0] == eps[first]
        assert sorted(flags(argv, "--connect")) == sorted(eps)
    # a mesh plan is what it always was: the world listens, the robots connect to it
    mesh = tmp_path / "mesh.yaml"
    mesh.write_text(yaml.safe_dump(scale_team(2, 4, 50)))
    mplan = make_plan(mesh, 1, 0, tmp_path / "out2")
    assert mplan.topology == "mesh" and mplan.routers is None
    assert flags(default_command(mplan, "world", False), "--listen") == [mplan.endpoint]
    agent = default_command(mplan, "r1", False)
    assert flags(agent, "--connect") == [mplan.endpoint] and "--mode" not in agent


# ---------------------------------------------------------------- a routed mission


def _spawn(args: list[str], base: Path) -> subprocess.Popen:
    with open(base.with_suffix(".out"), "wb") as o, open(base.with_suffix(".err"), "wb") as e:
        return subprocess.Popen(args, stdout=o, stderr=e, start_new_session=True)


def _text(path: Path) -> str:
    return path.read_text(errors="replace") if path.exists() else ""


@pytest.mark.processes
@pytest.mark.routed
def test_routed_mission_equals_simulate_and_the_tools_attach_as_to_a_mesh(tmp_path):
    """`miucb up` of a routed team, a router per robot: router1 (the world's and red's) and
    router2 (green's), linked. It plays `simulate`'s mission bit for bit; the world and each
    robot hold one TCP link; `monitor`, `record` and `fault`, given only the team file, find
    the mission in the running registry and attach to router1 as clients: they see both robots
    (green's traffic through both routers), and `fault` is answered by both."""
    from mcap.reader import make_reader

    # paced (at least 12 s after step 1), so that the tools attach, `fault` is answered and
    # the links are counted while the mission runs, however loaded the machine
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", mission={"steps": 30},
                      planner={"iterations": 300, "rounds": 2},
                      runtime={"min_step_seconds": 0.4},
                      zenoh={"topology": "routed", "robots_per_router": 1})
    mon, rec, mcap = tmp_path / "monitor", tmp_path / "record", tmp_path / "m.mcap"
    tools: list[subprocess.Popen] = []
    try:
        with Up(tmp_path, team) as up:
            up.wait_for(r"world INFO world up", 60)
            tools.append(_spawn(cli("record", "-o", str(mcap), "--team", str(team)), rec))
            tools.append(_spawn(cli("monitor", "--json", "--team", str(team)), mon))
            up.wait_for(r"step 1/30 done", 60)
            fault = subprocess.Popen(cli("fault", str(team), "clear"), stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, start_new_session=True)
            tools.append(fault)
            up.wait_for(r"step 2/30 done", 60)
            pids = {n: int(p) for n, p in re.findall(r"^miucb: started (\S+) \(pid (\d+)\)",
                                                     up.text(), re.M)}
            links = {n: tcp_links(p) for n, p in pids.items()}
            said = fault.communicate(timeout=60)
            code = up.wait(timeout=120)
            text = up.text() + up.stderr.read_text()
            waited = {i: t.wait(timeout=60) for i, t in enumerate(tools[:2])}
    finally:
        stop_all(tools)
    assert code == 0, text
    assert set(pids) == {"router1", "router2", "world", "red", "green"}, text
    assert "router up on" in "\n".join(service_lines(text, "router2")) and "linked to" in text
    # clients: one link each (a mesh: each to every other process)
    assert {n: links[n] for n in ("world", "red", "green")} == {"world": 1, "red": 1,
                                                                "green": 1}, links
    # the same mission as simulate's, bit for bit
    results = json.loads((up.out_dir / "results.json").read_text())
    sim = json.loads(json.dumps(simulate(load_scenario(team), 1).to_json()))
    assert results["history"] == sim["history"]
    assert results["confirmations"] == sim["confirmations"]
    for k in ("steps", "confirmed", "fraction", "distance", "reward_per_distance", "targets",
              "mechanism"):
        assert results[k] == sim[k], k
    # the tools: found it by the team file alone, and ended with it
    assert fault.returncode == 0 and "applied by green, red" in said[0], said
    assert waited == {0: 0, 1: 0}, (_text(rec.with_suffix(".err")),
                                    _text(mon.with_suffix(".err")))
    objs = [json.loads(line) for line in _text(mon.with_suffix(".out")).splitlines()]
    seen = {(o.get("robot"), o["kind"]) for o in objs}
    for r in ROBOTS:
        assert (r, "StateMsg") in seen and (r, "ReadingMsg") in seen, sorted(seen, key=str)
    assert "the mission is over" in _text(mon.with_suffix(".err"))
    with open(mcap, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count > 0
    assert "Traceback" not in text


def test_a_client_waits_for_its_router_and_its_token_goes_through_it():
    """`open_bus`: a client session does not open while no router answers, so it is tried
    again until one does (here, a router opened 0.5 s later in this process); a client's
    liveliness token reaches another client through the router, and is gone when it closes."""
    import queue
    import threading

    import zenoh

    from miucb_world.kernel.zenoh_bus import ZenohBus, free_port, open_bus, zenoh_config

    ep = f"tcp/127.0.0.1:{free_port()}"
    client = zenoh_config(mode="client", listen=[], connect=[ep], gossip=False)
    with pytest.raises(zenoh.ZError):
        open_bus(client, timeout=0.0)
    routers: list[ZenohBus] = []
    later = threading.Timer(0.5, lambda: routers.append(
        ZenohBus(zenoh_config(mode="router", listen=[ep], gossip=False))))
    later.start()
    refused: list[Exception] = []
    try:
        with open_bus(client, timeout=30, waiting=refused.append) as a:
            assert refused, "it opened before the router was up"
            seen: queue.Queue = queue.Queue()
            with open_bus(client, timeout=30) as b:
                b.watch("t/**", lambda k: seen.put(("join", k)), lambda k: seen.put(("leave", k)))
                token = a.declare_token("t/a")
                assert seen.get(timeout=10) == ("join", "t/a")
                token.undeclare()
                assert seen.get(timeout=10) == ("leave", "t/a")
    finally:
        later.join()
        for r in routers:
            r.close()
