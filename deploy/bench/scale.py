"""`miucb bench --scale`: how a team of robot processes grows on one machine.

Weak scaling (the default): lockstep teams of 4 to 64 robot processes plus the world, the map
growing with the team at the paper team's density (two robots per 40 m x 40 m: side 40 m x
sqrt(robots / 2), 2 m cells, robots on a lattice over it, 1.5 targets per robot). With
`--fixed-map`, the older table: 2 to 32 robots on one 100 x 100 grid. Each robot plans the
same budget per step, through the real launcher (`miucb up`, signed traffic, Zenoh on
loopback). Per team size: wall time per step (from the world's progress
events), messages and payload bytes per step (every agent's own count), peak RSS per process,
agent start-up time, and whether any lockstep wait timed out. Then how per-step time and
messages grow with the team (a power-law fit). Figures, not assertions: the machine is shared.
"""

from __future__ import annotations

import json
import math
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from deploy.teamfile import shipped_team

SIZES = (4, 8, 16, 32, 64)
FIXED_SIZES = (2, 4, 8, 16, 32)
DENSITY_M = 40.0 / math.sqrt(2.0)  # metres of map side per sqrt(robot): the paper team's
MISSION = re.compile(r"^(\S+)\s+\| .* mission over at step (\d+): [\d.]+ m travelled, (\d+) "
                     r"messages in, (\d+) out, \d+ rejected.*?, (\d+) waits timed out", re.M)
TRAFFIC = re.compile(r"^(\S+)\s+\| .* traffic: (\d+) payload bytes in, (\d+) out; peak RSS "
                     r"([\d.]+) MiB; CPU ([\d.]+) s", re.M)
STARTED = re.compile(r"^(\S+)\s+\| .* agent \S+ up .*; started in ([\d.]+) s", re.M)


def scale_team(robots: int, steps: int, iterations: int) -> dict:
    """The shipped eight-robot 100 x 100 team file with `robots` robots (every other one a
    scout-and-task robot), spread along the south edge, and the given length and budget."""
    data = yaml.safe_load(Path(shipped_team("scale-eight-100")).read_text())
    spacing = 100.0 / (robots + 1)
    data["name"] = f"scale-{robots}-100"
    data["description"] = f"{robots} robots on a 100 m x 100 m grid (miucb bench --scale)"
    data["robots"] = [{"id": f"r{k + 1}", "roles": ["scout", "task"] if k % 2 == 0 else ["task"],
                       "start": [round(spacing * (k + 1), 2), 2.0], "step": 2.5}
                      for k in range(robots)]
    data["mission"] = {**data["mission"], "steps": steps}
    data["planner"] = {**data["planner"], "iterations": iterations}
    return data


def weak_team(robots: int, steps: int, iterations: int) -> dict:
    """scale-eight-100's sensors and planner on an open map whose side grows as sqrt(robots)
    (the paper team's density), `robots` robots (every other one a scout-and-task robot) on a
    lattice of cols x rows over it."""
    data = yaml.safe_load(Path(shipped_team("scale-eight-100")).read_text())
    side = DENSITY_M * math.sqrt(robots)
    cells = int(round(side / 2.0))
    cols = int(math.ceil(math.sqrt(robots)))
    rows = int(math.ceil(robots / cols))
    gap_x, gap_y = cells * 2.0 / cols, cells * 2.0 / rows
    data["name"] = f"weak-{robots}"
    data["description"] = (f"{robots} robots on {cells * 2} m x {cells * 2} m (miucb bench "
                           "--scale: the paper team's density)")
    data["map"] = {"size": [cells, cells], "cell": 2.0, "obstacles": []}
    data["targets"] = {"count": int(math.ceil(1.5 * robots))}
    data["robots"] = [{"id": f"r{k + 1}", "roles": ["scout", "task"] if k % 2 == 0 else ["task"],
                       "start": [round(gap_x * (k % cols + 0.5), 2),
                                 round(gap_y * (k // cols + 0.5), 2)], "step": 2.5}
                      for k in range(robots)]
    data["mission"] = {**data["mission"], "steps": steps}
    data["planner"] = {**data["planner"], "iterations": iterations}
    return data


def run_team(robots: int, steps: int, iterations: int, out: Path, weak: bool = True) -> dict:
    """One `miucb up` of a team of `robots` processes; its figures, parsed from its output."""
    team = out / f"scale-{robots}.yaml"
    make = weak_team if weak else scale_team
    team.write_text(yaml.safe_dump(make(robots, steps, iterations), sort_keys=False))
    run_dir = out / f"run-{robots}"
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "deploy.cli", "up", str(team), "--port", "0",
                        "--out", str(run_dir)], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    text = p.stdout + p.stderr
    events = [json.loads(x) for x in (run_dir / "events.jsonl").read_text().splitlines()] \
        if (run_dir / "events.jsonl").exists() else []
    done = [e["time"] for e in events if e["event"] == "step"]
    per_step = list(np.diff(done)) if len(done) > 1 else []
    agents = {m[0]: m for m in MISSION.findall(text)}
    traffic = {m[0]: m for m in TRAFFIC.findall(text)}
    started = {m[0]: float(m[1]) for m in STARTED.findall(text)}
    n_steps = len(done)
    row = {"robots": robots, "exit": p.returncode, "wall_s": wall, "steps": n_steps,
           "step_s": statistics.median(per_step) if per_step else math.nan,
           "agents_reporting": len(agents),
           "timeouts": sum(int(m[4]) for m in agents.values())}
    if n_steps and agents:
        row["msgs_per_agent"] = sum(int(m[2]) for m in agents.values()) / n_steps / len(agents)
        row["sent_per_agent"] = sum(int(m[3]) for m in agents.values()) / n_steps / len(agents)
    if n_steps and traffic:
        row["kb_in_per_agent"] = sum(int(m[1]) for m in traffic.values()) / n_steps / 1024 / len(
            traffic)
        rss = [float(m[3]) for m in traffic.values()]
        row["rss_mib_median"], row["rss_mib_max"] = statistics.median(rss), max(rss)
        row["cpu_s_median"] = statistics.median(float(m[4]) for m in traffic.values())
    if started:
        row["start_s_median"], row["start_s_max"] = (statistics.median(started.values()),
                                                     max(started.values()))
    if p.returncode != 0:
        row["tail"] = text.splitlines()[-15:]
    return row


def kernel_start() -> tuple[float, float]:
    """Seconds to an agent's compiled planner loaded in a new process (`core.warm_up`, what an
    agent runs in a thread at its start: imports, numba, the tree walk and scorers, a few
    rollouts): with an empty numba cache (the first run on a machine) and then with the cache
    that run left (every later start)."""
    code = ("import time; t = time.perf_counter(); from miucb_agent import core; "
            "from miucb_world.kernel.scenario import load_scenario; "
            f"core.warm_up(load_scenario({str(shipped_team('paper-two-robots'))!r}), 'red'); "
            "print(time.perf_counter() - t)")
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        times = [float(subprocess.run([sys.executable, "-c", code], env=env, check=True,
                                      capture_output=True, text=True).stdout) for _ in range(2)]
    return times[0], times[1]


def _fit(xs: list[float], ys: list[float]) -> float:
    """Exponent k of y ~ x^k, least squares in log-log."""
    lx, ly = np.log(xs), np.log(ys)
    return float(np.polyfit(lx, ly, 1)[0])


def planning_seconds(team: dict, iterations: int, repeats: int = 3) -> float:
    """Seconds one robot of `team` takes to plan `iterations` rollouts at its start (the
    compiled planner in this process, its kernels loaded, the tree warm: median of `repeats`
    after a first): the planning floor of a lockstep step is robots x this / 2 cores."""
    from miucb_agent.core import AgentCore
    from miucb_world.kernel.scenario import Scenario
    from miucb_world.world import World

    sc = Scenario.model_validate(team)
    core = AgentCore(sc, "r1", 1)
    core.observe(World(sc, 1).start("r1"))
    core.refresh()
    times = []
    for _ in range(repeats + 1):
        t = time.perf_counter()
        core.planner.iterate(iterations)
        times.append(time.perf_counter() - t)
    return statistics.median(times[1:])


def run_scale(sizes: tuple[int, ...] = SIZES, steps: int = 30, iterations: int = 500,
              weak: bool = True) -> int:
    """Print the growth table; exit status 1 if any team's mission failed."""
    first, warm = kernel_start()
    print(f"planner start-up in a new process (core.warm_up): {first:.2f} s with an empty "
          f"numba cache (first run on a machine), {warm:.2f} s from the cache", flush=True)
    where = ("on a map growing with the team (side 40 m x sqrt(robots / 2), 2 m cells)"
             if weak else "on a 100 x 100 grid")
    print(f"lockstep teams {where}, {steps} steps, {iterations} rollouts per robot "
          "per step, through `miucb up` (signed traffic, Zenoh peers on loopback)\n"
          "s/step: median wall time per step; floor: robots x one robot's planning time for "
          "the budget (measured here) / 2 cores; msgs and KiB in: per agent per step; RSS: "
          "peak per agent process;\nCPU: per agent, whole mission; start: an agent's start-up "
          "(process start to 'agent up': imports, numba, Zenoh session; the kernel may still "
          "be loading in its thread);\ntimeouts: lockstep waits that gave up", flush=True)
    head = (f"{'robots':>6}{'map m':>6}{'exit':>5}{'steps':>6}{'s/step':>8}{'floor':>7}"
            f"{'wall s':>8}{'msgs in':>9}{'KiB in':>8}{'RSS MiB med/max':>16}"
            f"{'CPU s med':>10}{'start s med/max':>16}{'timeouts':>9}")
    print(head, flush=True)
    rows, failed = [], False
    with tempfile.TemporaryDirectory() as d:
        for n in sizes:
            team = (weak_team if weak else scale_team)(n, steps, iterations)
            floor = n * planning_seconds(team, iterations) / 2
            r = run_team(n, steps, iterations, Path(d), weak)
            r["floor_s"], r["map_m"] = floor, team["map"]["size"][0] * team["map"]["cell"]
            rows.append(r)
            failed |= r["exit"] != 0
            g = lambda k, r=r: r.get(k, math.nan)  # noqa: E731
            print(f"{n:>6}{r['map_m']:>6.0f}{r['exit']:>5}{r['steps']:>6}{r['step_s']:>8.2f}"
                  f"{floor:>7.2f}{r['wall_s']:>8.0f}{g('msgs_per_agent'):>9.0f}"
                  f"{g('kb_in_per_agent'):>8.1f}{g('rss_mib_median'):>9.0f}/"
                  f"{g('rss_mib_max'):<6.0f}{g('cpu_s_median'):>10.1f}"
                  f"{g('start_s_median'):>10.2f}/{g('start_s_max'):<5.2f}{r['timeouts']:>9}",
                  flush=True)
            if r["exit"] != 0:
                print("  mission failed; its last lines:\n    " + "\n    ".join(r["tail"]))
    ok = [r for r in rows if r["exit"] == 0 and r["steps"] > 1 and "msgs_per_agent" in r]
    if len(ok) >= 3:
        ns = [r["robots"] for r in ok]
        fits = ", ".join(f"{label} k = {_fit(ns, [r[key] for r in ok]):.2f}" for label, key in (
            ("s/step", "step_s"), ("msgs in per agent", "msgs_per_agent"),
            ("KiB in per agent", "kb_in_per_agent"), ("RSS", "rss_mib_median")))
        print(f"\ngrowth with the team (fit y ~ robots^k over {len(ok)} sizes): {fits}")
        for r in ok:
            if r["robots"] == 32:
                print(f"at 32 robots a step takes {r['step_s'] / r['floor_s']:.1f}x its "
                      "planning floor")
    return 1 if failed else 0
