"""A real network partition: the world server and two robots in three network namespaces joined
by veth links to a bridge in a fourth; one robot's link goes down mid-mission and comes back.

Needs root and a working `ip netns` (probed by creating and deleting a namespace); skipped
otherwise. Everything it creates is named `miucbt<pid>...`: the namespaces, and inside them the
bridge and the veth links. Addresses (10.200.N.x/24) exist only inside those namespaces, nothing
is routed outside. Every process is ended by its PID and every namespace deleted in `finally`,
pass or fail.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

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


def test_mission_survives_a_real_link_partition(tmp_path: Path):
    why = netns_unavailable()
    if why:
        pytest.skip(why)
    base = tmp_path / "base.yaml"
    base.write_text(yaml.safe_dump(BASE))
    # paced (at least 9 s for the 30 steps), so the mission outlasts the 2 s cut however fast
    # the planner: unpaced, the compiled walk's world ran the 27 steps left without green
    # while it was cut off, and green, back, waited for a world that had ended
    team = write_team(tmp_path, base, mission={"steps": 30},
                      planner={"iterations": 600, "rounds": 2},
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
        for name in ns.values():
            ip("netns", "add", name)
            made.append(name)
            ip("-n", name, "link", "set", "lo", "up")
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
