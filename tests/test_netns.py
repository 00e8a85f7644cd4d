"""A real network partition: the world server and two robots in three network namespaces joined
by veth links to a bridge in a fourth; one robot's link goes down mid-mission and comes back.

Needs root and a working `ip netns` (probed by creating and deleting a namespace); skipped
otherwise. Everything it creates is named `miucbt<pid>...`: the namespaces, and inside them the
bridge and the veth links. Addresses (10.200.N.x/24) exist only inside those namespaces, nothing
is routed outside. Every process is ended by its PID and every namespace deleted in `finally`,
pass or fail.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml

from .procs import stop_all, wait_for, write_team
from .test_faults import BASE

pytestmark = pytest.mark.processes  # every test here starts processes

PREFIX = f"miucbt{os.getpid()}"
NET = f"10.200.{os.getpid() % 250 + 1}"


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
    if check and r.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")
    return r


def netns_unavailable() -> str | None:
    """Why this machine cannot run the test, or None."""
    if os.geteuid() != 0:
        return "needs root (network namespaces)"
    if shutil.which("ip") is None:
        return "no 'ip' command (iproute2)"
    probe = f"{PREFIX}probe"
    try:
        r = ip("netns", "add", probe, check=False)
        if r.returncode != 0:
            return f"'ip netns add' failed: {r.stderr.strip()}"
        r = ip("netns", "exec", probe, "ip", "link", "set", "lo", "up", check=False)
        if r.returncode != 0:
            return f"'ip netns exec' failed: {r.stderr.strip()}"
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"ip netns unusable: {e}"
    finally:
        ip("netns", "del", probe, check=False)
    return None


def our_namespaces() -> list[str]:
    out = ip("netns", "list", check=False).stdout
    return [line.split()[0] for line in out.splitlines()
            if line.split() and line.split()[0].startswith(PREFIX)]


def add_namespaces(names, made: list[str]) -> None:
    """Each namespace of `names`, its loopback up, noted in `made` as soon as it exists (the
    caller deletes what `made` holds, pass or fail)."""
    for name in names:
        ip("netns", "add", name)
        made.append(name)
        ip("-n", name, "link", "set", "lo", "up")


def netns_team(tmp_path: Path, **sections) -> Path:
    """The team file of a namespace test (BASE with `sections` over it); skips the test where
    network namespaces cannot be made."""
    why = netns_unavailable()
    if why:
        pytest.skip(why)
    base = tmp_path / "base.yaml"
    base.write_text(yaml.safe_dump(BASE))
    return write_team(tmp_path, base, **sections)


@contextlib.contextmanager
def two_hosts(tag: str, net: str):
    """Two "hosts", A and B: a network namespace each (`PREFIX` + tag + A / B), joined by a veth
    pair (A at net.1/24, B at net.2/24), both deleted on the way out, pass or fail (the
    processes in them must be stopped first: end them inside the `with`)."""
    ns = {"A": f"{PREFIX}{tag}A", "B": f"{PREFIX}{tag}B"}
    veth = {"A": f"{PREFIX}{tag.lower()}a", "B": f"{PREFIX}{tag.lower()}b"}
    made: list[str] = []
    try:
        add_namespaces(ns.values(), made)
        ip("-n", ns["A"], "link", "add", veth["A"], "type", "veth", "peer", "name", veth["B"],
           "netns", ns["B"])
        addr = {"A": f"{net}.1", "B": f"{net}.2"}
        for h in ns:
            ip("-n", ns[h], "addr", "add", f"{addr[h]}/24", "dev", veth[h])
            ip("-n", ns[h], "link", "set", veth[h], "up")
        yield SimpleNamespace(ns=ns, addr=addr, veth=veth)
    finally:
        if ns["A"] in made:
            ip("-n", ns["A"], "link", "del", veth["A"], check=False)
        for name in reversed(made):
            ip("netns", "del", name, check=False)


def test_mission_survives_a_real_link_partition(tmp_path: Path):
    # paced (at least 9 s for the 30 steps), so the mission outlasts the 2 s cut however fast
    # the planner: unpaced, the compiled walk's world ran the 27 steps left without green
    # while it was cut off, and green, back, waited for a world that had ended
    team = netns_team(tmp_path, mission={"steps": 30}, planner={"iterations": 600, "rounds": 2},
                      runtime={"lease_ms": 1000, "wait_timeout": 10, "min_step_seconds": 0.3})
    ns = {"bridge": f"{PREFIX}br", "world": f"{PREFIX}w", "red": f"{PREFIX}r",
          "green": f"{PREFIX}g"}
    addr = {"world": f"{NET}.1", "red": f"{NET}.2", "green": f"{NET}.3"}
    bridge = f"{PREFIX}b"
    veth = {who: f"{PREFIX}{who[0]}" for who in addr}  # the bridge's end of each link
    world_ep = f"tcp/{addr['world']}:7447"
    procs: dict[str, subprocess.Popen] = {}
    made: list[str] = []
    try:
        add_namespaces(ns.values(), made)
        br = ns["bridge"]
        ip("-n", br, "link", "add", bridge, "type", "bridge")
        ip("-n", br, "link", "set", bridge, "up")
        for who, a in addr.items():
            ip("-n", br, "link", "add", veth[who], "type", "veth", "peer", "name", "eth0",
               "netns", ns[who])
            ip("-n", br, "link", "set", veth[who], "master", bridge)
            ip("-n", br, "link", "set", veth[who], "up")
            ip("-n", ns[who], "addr", "add", f"{a}/24", "dev", "eth0")
            ip("-n", ns[who], "link", "set", "eth0", "up")

        def start(name: str, *args: str) -> None:
            log = open(tmp_path / f"{name}.log", "ab")  # noqa: SIM115 (closed below)
            procs[name] = subprocess.Popen(
                ["ip", "netns", "exec", ns[name], sys.executable, "-m", "deploy.cli", *args],
                stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                cwd=Path(__file__).resolve().parent.parent)
            log.close()

        def log(name: str) -> str:
            return (tmp_path / f"{name}.log").read_text()

        results = tmp_path / "results.json"
        start("world", "world", str(team), "--seed", "1", "--listen", world_ep,
              "--results", str(results))
        for robot in ("red", "green"):
            start(robot, "agent", str(team), "--robot", robot, "--seed", "1", "--connect",
                  world_ep, "--listen", f"tcp/{addr[robot]}:0")
        wait_for(lambda: "step 3/30 done" in log("world"), 45, "step 3")
        ip("-n", br, "link", "set", veth["green"], "down")  # green is cut off: a real partition
        time.sleep(2.0)
        ip("-n", br, "link", "set", veth["green"], "up")
        healed_at = len(log("world").splitlines())
        codes = {n: p.wait(timeout=60) for n, p in procs.items()}
        logs = {n: log(n) for n in procs}
    finally:
        stop_all(procs.values())
        for who in veth:
            if ns["bridge"] in made:
                ip("-n", ns["bridge"], "link", "del", veth[who], check=False)
        for name in reversed(made):
            ip("netns", "del", name, check=False)
        assert our_namespaces() == [], "namespaces left behind"
    assert codes["world"] == 0, logs
    res = json.loads(results.read_text())
    assert res["completed"] is True, res
    after = logs["world"].splitlines()[healed_at:]
    assert any("done" in line for line in after), "the mission was over before the heal"
    print("world:", *[ln for ln in logs["world"].splitlines() if "robot green" in ln], sep="\n  ")
    print(f"netns: {res['steps']} steps, {res['confirmed']}/{res['targets']} confirmed; "
          f"agents exited {codes['red']}, {codes['green']}")


@pytest.mark.routed
def test_routed_team_over_two_hosts_matches_simulate_and_heals_a_cut(tmp_path):
    """A routed team over two "hosts" (network namespaces joined by one veth pair), each with
    its own router: host A runs router A, the world and red, host B router B (linked to router
    A over the veth) and green; every process is a client of its own host's router, so
    everything between red and green, and between green and the world, crosses the routers'
    one link. A first mission plays `miucb simulate`'s, bit for bit; in a second (on the same
    routers) the veth goes down for 2 s, longer than the lease: green leaves and comes back,
    as after a partition, and the mission completes."""
    from deploy.simulate import simulate
    from miucb_world.kernel.scenario import load_scenario

    why = netns_unavailable()
    if why:
        pytest.skip(why)
    base = tmp_path / "base.yaml"
    base.write_text(yaml.safe_dump(BASE))
    # the second mission paced as the mesh test above, so that it outlasts the cut; the first
    # runs unpaced (pacing changes no result: the same team, mission and seed)
    runtime = {"lease_ms": 1000, "wait_timeout": 10}
    teams = {}
    for run, pace in ((1, 0.0), (2, 0.3)):
        (tmp_path / f"run{run}").mkdir()
        teams[run] = write_team(tmp_path / f"run{run}", base, mission={"steps": 30},
                                planner={"iterations": 600, "rounds": 2},
                                runtime={**runtime, "min_step_seconds": pace},
                                zenoh={"topology": "routed"})
    team = teams[2]
    host = {"routerA": "A", "world": "A", "red": "A", "routerB": "B", "green": "B"}
    procs: dict[str, subprocess.Popen] = {}
    runs: list[dict] = []
    with two_hosts("", f"10.201.{os.getpid() % 250 + 1}") as hosts:
        try:
            ns, veth = hosts.ns, hosts.veth
            router = {h: f"tcp/{hosts.addr[h]}:7447" for h in ns}

            def start(name: str, log_name: str, *args: str) -> None:
                log = open(tmp_path / f"{log_name}.log", "ab")  # noqa: SIM115 (closed below)
                procs[log_name] = subprocess.Popen(
                    ["ip", "netns", "exec", ns[host[name]], sys.executable, "-m", "deploy.cli",
                     *args], stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                    cwd=Path(__file__).resolve().parent.parent)
                log.close()

            def log(name: str) -> str:
                return (tmp_path / f"{name}.log").read_text()

            start("routerA", "routerA", "router", str(team), "--name", "routerA",
                  "--listen", router["A"])
            start("routerB", "routerB", "router", str(team), "--name", "routerB",
                  "--listen", router["B"], "--connect", router["A"])
            for run in (1, 2):
                results = tmp_path / f"results{run}.json"
                start("world", f"world{run}", "world", str(teams[run]), "--seed", "1", "--connect",
                      router["A"], "--results", str(results))
                for robot in ("red", "green"):
                    start(robot, f"{robot}{run}", "agent", str(teams[run]), "--robot", robot,
                          "--seed", "1", "--connect", router[host[robot]])
                healed_at = 0
                if run == 2:
                    wait_for(lambda: "step 3/30 done" in log("world2"), 45, "step 3")
                    ip("-n", ns["A"], "link", "set", veth["A"], "down")  # the hosts are cut apart
                    time.sleep(2.0)
                    ip("-n", ns["A"], "link", "set", veth["A"], "up")
                    healed_at = len(log("world2").splitlines())
                names = [f"world{run}", f"red{run}", f"green{run}"]
                codes = {n: procs[n].wait(timeout=90) for n in names}
                got = json.loads(results.read_text()) if results.exists() else None
                runs.append({"codes": codes, "logs": {n: log(n) for n in names},
                             "results": got, "healed_at": healed_at})
            routers_alive = all(procs[r].poll() is None for r in ("routerA", "routerB"))
            router_logs = log("routerA") + log("routerB")
        finally:
            stop_all(procs.values())
    assert our_namespaces() == [], "namespaces left behind"
    assert routers_alive, router_logs
    clean, cut = runs
    assert all(c == 0 for c in clean["codes"].values()), clean["logs"]
    sim = json.loads(json.dumps(simulate(load_scenario(teams[1]), 1).to_json()))
    res = clean["results"]
    assert res["history"] == sim["history"] and res["confirmations"] == sim["confirmations"]
    for k in ("steps", "confirmed", "distance", "mechanism"):
        assert res[k] == sim[k], k
    assert cut["codes"]["world2"] == 0, cut["logs"]
    assert cut["results"]["completed"] is True, cut["results"]
    world = cut["logs"]["world2"]
    assert "robot green left" in world, world  # the cut was a partition: green was gone
    after = world.splitlines()[cut["healed_at"]:]
    assert any("done" in line for line in after), "the mission was over before the heal"
    assert "teammate green is back" in cut["logs"]["red2"], cut["logs"]["red2"]
    print("routed netns, world:", *[ln for ln in world.splitlines() if "robot green" in ln],
          sep="\n  ")
