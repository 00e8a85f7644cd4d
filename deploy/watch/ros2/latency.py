"""What the bridge costs and how late ROS 2 hears a plan: a script, not a test (timings on a
shared machine are for reading, not for asserting).

    python3 -m deploy.watch.ros2.latency [TEAM] [--seed S] [--out DIR]

Runs `miucb up TEAM` (default demo-station) as processes with `miucb ros2` and a subscriber
process (`listen.py`) attached, then prints:

- latency from the bridge's receipt of each robot's PlanMsg (the Path's stamp, taken in the
  Zenoh callback) to the subscriber's receipt of the Path (rclpy callback, the same clock):
  median and 95th percentile over every plan; the Zenoh hop before it (robot to bridge on
  loopback) is not in it (about 0.1 ms, docs/ros2.md);
- the bridge's CPU time (user + system, from /proc) over the mission, its start-up before the
  mission left out, as a share of one core and of the CPU time of all the mission's processes
  (the world, the agents, the launcher) sampled the same way.

ROS 2 discovery is kept on this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) in a domain
of its own. Every process it starts is ended by its PID.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

TICK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of a live process (None once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / TICK  # utime, stime


def percentile(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m deploy.watch.ros2.latency",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("team", nargs="?", default="demo-station")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="runs/ros2-latency")
    a = ap.parse_args(argv)
    from deploy.teamfile import load_team

    scenario = load_team(a.team)[0]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    run = out / "run"
    domain = random.Random(os.getpid()).randrange(30, 200)
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
           "ROS_DOMAIN_ID": str(domain)}
    me = [sys.executable, "-m"]
    procs: dict[str, subprocess.Popen] = {}

    def start(name: str, args: list[str]) -> subprocess.Popen:
        with open(out / f"{name}.out", "wb") as o, open(out / f"{name}.err", "wb") as e:
            p = subprocess.Popen(args, stdout=o, stderr=e, stdin=subprocess.DEVNULL, env=env,
                                 start_new_session=True)
        procs[name] = p
        return p

    heard = out / "heard.json"
    for f in (heard, Path(f"{heard}.ready")):
        f.unlink(missing_ok=True)
    cpu: dict[int, float] = {}
    try:
        listener = start("listen", me + ["deploy.watch.ros2.listen", a.team, str(heard),
                                         str(domain)])
        bridge = start("bridge", me + ["deploy.cli", "ros2", "--run", str(run), "--team",
                                       a.team, "--domain-id", str(domain)])
        while not Path(f"{heard}.ready").exists():
            if listener.poll() is not None:
                raise SystemExit((out / "listen.err").read_text())
            time.sleep(0.1)
        while "ROS 2 node" not in (out / "bridge.err").read_text(errors="replace"):
            if bridge.poll() is not None:
                raise SystemExit((out / "bridge.err").read_text())
            time.sleep(0.1)
        time.sleep(1.0)  # its first wait for the mission logged: it is up
        bridge_start = cpu_seconds(bridge.pid) or 0.0  # its start-up, left out below
        t0 = time.monotonic()
        up = start("up", me + ["deploy.cli", "up", a.team, "--seed", str(a.seed), "--port", "0",
                               "--out", str(run)])
        while up.poll() is None or bridge.poll() is None:
            text = (out / "up.out").read_text(errors="replace")
            pids = [up.pid, bridge.pid] + [int(p) for p in re.findall(
                r"^miucb: started \S+ \(pid (\d+)\)", text, re.M)]
            for pid in pids:
                c = cpu_seconds(pid)
                if c is not None:
                    cpu[pid] = c
            time.sleep(0.2)
        wall = time.monotonic() - t0
        listener.send_signal(signal.SIGTERM)
        listener.wait(timeout=30)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
    got = json.loads(heard.read_text())
    lat = [(now - stamp) / 1e6 for r in scenario.robots
           for stamp, now in got.get(f"/miucb/{r.id}/plan", {}).get("received", [])]
    bridge_cpu = cpu.get(bridge.pid, 0.0) - bridge_start  # over the mission's wall time only
    total = sum(cpu.values()) - bridge_start
    print(f"{a.team} seed {a.seed}: {len(scenario.robots)} robots, mission {wall:.1f} s wall "
          f"(up {procs['up'].returncode}, bridge {bridge.returncode})")
    print(f"PlanMsg -> ROS 2 Path: {len(lat)} plans, median {statistics.median(lat):.2f} ms, "
          f"p95 {percentile(lat, 0.95):.2f} ms, max {max(lat):.2f} ms")
    print(f"bridge CPU {bridge_cpu:.2f} s during the mission (start-up {bridge_start:.2f} s "
          f"before it, left out): {bridge_cpu / wall:.1%} of one core, {bridge_cpu / total:.1%} "
          f"of the mission's processes' {total:.1f} s")
    counts = {t: g["count"] for t, g in sorted(got.items())}
    print(f"topics heard: {len(counts)}; messages: {sum(counts.values())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
