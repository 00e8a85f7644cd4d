"""`miucb bench --scale`: how a team of robot processes grows on one machine.

Weak scaling (the default): lockstep teams of 4 to 64 robot processes plus the world, the map
growing with the team at the paper team's density (two robots per 40 m x 40 m: side 40 m x
sqrt(robots / 2), 2 m cells, robots on a lattice over it, 1.5 targets per robot). With
`--fixed-map`, the older table: 2 to 32 robots on one 100 x 100 grid. Each robot plans the
same budget per step, through the real launcher (`miucb up`, signed traffic, on loopback),
with each topology asked for (`zenoh.topology`: `mesh`, Zenoh peers in a full
mesh, or `routed`, clients of a router per `robots_per_router` robots). Per team size: wall
time per step (from the world's progress events) beside its planning floor (robots x one
robot's planning time for the budget at its start, measured in the same run, / 2 cores) and
the team's own planning (the CPU the agents spent in their planners in the mission, per step,
/ 2 cores: mid-mission plans weigh teammates' plans the start's do not), messages and
payload bytes received per agent per step (every agent's own count), the TCP links each
process holds (sampled from /proc while the mission runs: robots' median and max, the
world's, the routers' max), the bytes all the mission's processes wrote per step
(/proc/PID/io: sockets, and their few log lines), peak RSS per process, agent start-up time,
and whether any lockstep wait timed out. Then how each grows with the team (power-law fits).
Figures, not assertions: the machine is shared.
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

from deploy.teamfile import ROBOTS_PER_ROUTER, ROUTER, WORLD, shipped_team

SIZES = (4, 8, 16, 32, 64)
FIXED_SIZES = (2, 4, 8, 16, 32)
DENSITY_M = 40.0 / math.sqrt(2.0)  # metres of map side per sqrt(robot): the paper team's
TOPOLOGIES = ("mesh", "routed")
CHILD = re.compile(r"^miucb: (?:chaos: )?started (\S+) \(pid (\d+)\)", re.M)
MISSION = re.compile(r"^(\S+)\s+\| .* mission over at step (\d+): [\d.]+ m travelled, (\d+) "
                     r"messages in, (\d+) out, \d+ rejected.*?, (\d+) waits timed out", re.M)
TRAFFIC = re.compile(r"^(\S+)\s+\| .* traffic: (\d+) payload bytes in, (\d+) out; peak RSS "
                     r"([\d.]+) MiB", re.M)
BY_KIND = re.compile(r"^(\S+)\s+\| .* traffic in while the mission ran: \d+ messages, \d+ "
                     r"payload bytes \((.*)\)$", re.M)
PLANNING = re.compile(r"^(\S+)\s+\| .* planning: ([\d.]+) s of CPU in the planner", re.M)
STARTED = re.compile(r"^(\S+)\s+\| .* agent \S+ up .*; started in ([\d.]+) s", re.M)


def tcp_links(pid: int) -> int | None:
    """How many established TCP connections process `pid` holds (its socket inodes found in
    /proc/net/tcp and tcp6 in state 01); None once it is gone. Linux only."""
    try:
        inodes = {os.readlink(f"/proc/{pid}/fd/{fd}")[8:-1]
                  for fd in os.listdir(f"/proc/{pid}/fd")
                  if os.readlink(f"/proc/{pid}/fd/{fd}").startswith("socket:[")}
    except OSError:
        return None
    n = 0
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            rows = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        n += sum(1 for r in rows if (f := r.split())[3] == "01" and f[9] in inodes)
    return n


def written_bytes(pid: int) -> int | None:
    """Bytes process `pid` has written so far (/proc/PID/io wchar), None once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/io").read_text().splitlines():
            if line.startswith("wchar:"):
                return int(line.split()[1])
    except (OSError, ValueError):
        pass
    return None


def cpu_seconds(pid: int) -> float | None:
    """CPU time (user + system) process `pid` has used so far, None once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def scale_team(robots: int, steps: int, iterations: int, topology: str = "mesh",
               robots_per_router: int = ROBOTS_PER_ROUTER) -> dict:
    """The shipped eight-robot 100 x 100 team file with `robots` robots (every other one a
    scout-and-task robot), spread along the south edge, and the given length, budget and
    Zenoh topology (routed: a router per `robots_per_router` robots)."""
    data = yaml.safe_load(Path(shipped_team("scale-eight-100")).read_text())
    spacing = 100.0 / (robots + 1)
    data["name"] = f"scale-{robots}-100"
    data["description"] = f"{robots} robots on a 100 m x 100 m grid (miucb bench --scale)"
    data["robots"] = [{"id": f"r{k + 1}", "roles": ["scout", "task"] if k % 2 == 0 else ["task"],
                       "start": [round(spacing * (k + 1), 2), 2.0], "step": 2.5}
                      for k in range(robots)]
    data["mission"] = {**data["mission"], "steps": steps}
    data["planner"] = {**data["planner"], "iterations": iterations}
    data["zenoh"] = {**data.get("zenoh", {}), "topology": topology,
                     "robots_per_router": robots_per_router}
    # every process takes a second or two of CPU to start (imports, numba's cache, Zenoh):
    # 64 of them on 2 cores took 56-59 s, past the default 60 s the world waits for robots
    data["runtime"] = {**data.get("runtime", {}), "startup_timeout": max(60.0, 3.0 * robots)}
    return data


def weak_team(robots: int, steps: int, iterations: int, topology: str = "mesh",
              robots_per_router: int = ROBOTS_PER_ROUTER) -> dict:
    """scale-eight-100's sensors and planner on an open map whose side grows as sqrt(robots)
    (the paper team's density), `robots` robots (every other one a scout-and-task robot) on a
    lattice of cols x rows over it, and the given Zenoh topology."""
    data = scale_team(robots, steps, iterations, topology, robots_per_router)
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
    for k, r in enumerate(data["robots"]):
        r["start"] = [round(gap_x * (k % cols + 0.5), 2), round(gap_y * (k // cols + 0.5), 2)]
    return data


def planning_seconds(team: dict, iterations: int, repeats: int = 3) -> float:
    """CPU seconds one robot of `team` takes to plan a step's `iterations` rollouts at its start
    from an empty tree (`speed._step_seconds`: the same work each time; median of `repeats`
    after a first that fills the caches): a lockstep step's planning floor is robots x this /
    2 cores."""
    from deploy.bench.speed import _step_seconds
    from miucb_agent.core import AgentCore
    from miucb_world.kernel.scenario import Scenario
    from miucb_world.world import World

    sc = Scenario.model_validate({k: v for k, v in team.items() if k not in ("zenoh", "runtime")})
    core = AgentCore(sc, "r1", 1)
    core.observe(World(sc, 1).start("r1"))
    core.refresh()
    times = [_step_seconds(core, iterations) for _ in range(repeats + 1)]
    return statistics.median(times[1:])


def run_team(robots: int, steps: int, iterations: int, out: Path, topology: str = "mesh",
             robots_per_router: int = ROBOTS_PER_ROUTER, weak: bool = True,
             listen_radius: float | None = None, *, tag: str = "",
             runtime: dict | None = None, env: dict[str, str] | None = None,
             cwd: str | None = None) -> dict:
    """One `miucb up` of a team of `robots` processes; its figures, parsed from its output and
    sampled from /proc while it runs. `listen_radius`: the team's zenoh.listen_radius_m;
    `runtime`: team file runtime settings to add (`{"tls": True}`: TLS links and access rules,
    `up` makes the keys); `env`, `cwd`: the launcher's environment and directory (another
    tree's `miucb`, say); `tag`: in the names of its files."""
    name = f"{robots}-{topology}{tag}"
    team = out / f"scale-{name}.yaml"
    make = weak_team if weak else scale_team
    data = make(robots, steps, iterations, topology, robots_per_router)
    if listen_radius is not None:
        data["zenoh"]["listen_radius_m"] = listen_radius
    if runtime:
        data["runtime"] = {**data.get("runtime", {}), **runtime}
    team.write_text(yaml.safe_dump(data, sort_keys=False))
    run_dir = out / f"run-{name}"
    log_out, log_err = out / f"up-{name}.out", out / f"up-{name}.err"
    links: dict[str, int] = {}  # service -> the most links it held at a sample
    wrote: dict[str, int] = {}  # pid -> bytes written by then (the last sample)
    cpu: dict[str, float] = {}  # pid -> CPU seconds used by then (the last sample)
    names: dict[str, str] = {}
    t0 = time.perf_counter()
    with open(log_out, "w") as o, open(log_err, "w") as e:
        p = subprocess.Popen([sys.executable, "-m", "deploy.cli", "up", str(team), "--port", "0",
                              "--out", str(run_dir)], stdout=o, stderr=e,
                             stdin=subprocess.DEVNULL, text=True, env=env, cwd=cwd)
        while p.poll() is None:
            time.sleep(0.5)
            running = "step 2/" in log_out.read_text(errors="replace")
            for name, pid in CHILD.findall(log_out.read_text(errors="replace")):
                names[pid] = name
                if (w := written_bytes(int(pid))) is not None:
                    wrote[pid] = w
                if (c := cpu_seconds(int(pid))) is not None:
                    cpu[pid] = c
                if running and (n := tcp_links(int(pid))) is not None:
                    links[name] = max(links.get(name, 0), n)
    wall = time.perf_counter() - t0
    text = log_out.read_text(errors="replace") + log_err.read_text(errors="replace")
    events = [json.loads(x) for x in (run_dir / "events.jsonl").read_text().splitlines()] \
        if (run_dir / "events.jsonl").exists() else []
    done = [e["time"] for e in events if e["event"] == "step"]
    per_step = list(np.diff(done)) if len(done) > 1 else []
    agents = {m[0]: m for m in MISSION.findall(text)}
    traffic = {m[0]: m for m in TRAFFIC.findall(text)}
    started = {m[0]: float(m[1]) for m in STARTED.findall(text)}
    n_steps = len(done)
    row = {"robots": robots, "topology": topology, "exit": p.returncode, "wall_s": wall,
           "steps": n_steps,
           "step_s": statistics.median(per_step) if per_step else math.nan,
           "agents_reporting": len(agents),
           "timeouts": sum(int(m[4]) for m in agents.values())}
    row["map_m"] = data["map"]["size"][0] * data["map"]["cell"]
    if n_steps and agents:
        row["msgs_per_agent"] = sum(int(m[2]) for m in agents.values()) / n_steps / len(agents)
        row["sent_per_agent"] = sum(int(m[3]) for m in agents.values()) / n_steps / len(agents)
    if n_steps and traffic:
        row["kb_in_per_agent"] = sum(int(m[1]) for m in traffic.values()) / n_steps / 1024 / len(
            traffic)
        rss = [float(m[3]) for m in traffic.values()]
        row["rss_mib_median"], row["rss_mib_max"] = statistics.median(rss), max(rss)
    kinds: dict[str, list[int]] = {}  # kind -> [messages, bytes] of every agent, running
    ran = BY_KIND.findall(text)
    for _, listed in ran:
        for kind, m, b in re.findall(r"(\w+) (\d+) msgs (\d+) B", listed):
            kinds.setdefault(kind, [0, 0])
            kinds[kind][0] += int(m)
            kinds[kind][1] += int(b)
    if n_steps and kinds:
        per = n_steps * len(ran)
        row["by_kind"] = {k: (m / per, b / per) for k, (m, b) in sorted(kinds.items())}
    planning = {m[0]: float(m[1]) for m in PLANNING.findall(text)}
    if n_steps and planning:  # the team's own planning, as the two cores would share it
        row["plan_floor_s"] = sum(planning.values()) / n_steps / 2
    if started:
        row["start_s_median"], row["start_s_max"] = (statistics.median(started.values()),
                                                     max(started.values()))
    robot_links = [n for name, n in links.items() if name != WORLD and not name.startswith(ROUTER)]
    if robot_links:
        row["links_robot_median"], row["links_robot_max"] = (statistics.median(robot_links),
                                                             max(robot_links))
    row["links_world"] = links.get(WORLD, math.nan)
    row["links_router_max"] = max((n for name, n in links.items() if name.startswith(ROUTER)),
                                  default=math.nan)
    row["routers"] = sum(1 for name in set(names.values()) if name.startswith(ROUTER))
    if n_steps:
        row["wrote_kib_per_step"] = sum(wrote.values()) / n_steps / 1024
        row["cpu_s"] = sum(cpu.values())
        row["router_cpu_s"] = sum(c for pid, c in cpu.items()
                                  if names.get(pid, "").startswith(ROUTER))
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


def run_scale(sizes: tuple[int, ...] = SIZES, steps: int = 30, iterations: int = 500,
              topologies: tuple[str, ...] = ("mesh",),
              robots_per_router: int = ROBOTS_PER_ROUTER, weak: bool = True,
              listen_radius: float | None = None) -> int:
    """Print the growth table (a row per size and topology); exit status 1 if any team's
    mission failed. `listen_radius`: every team's zenoh.listen_radius_m (None: the whole
    map)."""
    first, warm = kernel_start()
    print(f"planner start-up in a new process (core.warm_up): {first:.2f} s with an empty "
          f"numba cache (first run on a machine), {warm:.2f} s from the cache", flush=True)
    where = ("on a map growing with the team (side 40 m x sqrt(robots / 2), 2 m cells)"
             if weak else "on a 100 x 100 grid")
    print(f"lockstep teams {where}, {steps} steps, {iterations} rollouts per robot "
          f"per step, through `miucb up` (signed traffic, on loopback; topology "
          f"{' and '.join(topologies)}"
          + (f", routed: a router per {robots_per_router} robots" if "routed" in topologies
             else "")
          + (f"; listening radius {listen_radius:g} m" if listen_radius is not None
             else "; no listening radius: every robot hears the whole team") + ")\n"
          "s/step: median wall time per step; floor: robots x one robot's planning time for "
          "the budget (measured here, at its start) / 2 cores; plan: the CPU the agents spent "
          "in their planners in the mission, per step / 2 cores; msgs in, KiB in: received "
          "per agent per step;\nRSS: peak per agent process; start: an agent's start-up "
          "(process start to 'agent up': imports, numba, Zenoh session; the kernel may "
          "still be loading in its thread);\ntimeouts: lockstep waits that gave up; links: "
          "established TCP links per process (a robot's median/max, the world's, a router's "
          "max); CPU s: all the mission's processes (the routers'); wrote: bytes they all "
          "wrote", flush=True)
    head = (f"{'robots':>6}{'map m':>6}{'topology':>9}{'exit':>5}{'steps':>6}{'s/step':>8}"
            f"{'floor':>7}{'plan':>6}{'wall s':>8}{'msgs in':>9}{'KiB in':>8}"
            f"{'RSS MiB med/max':>16}"
            f"{'start s med/max':>16}{'timeouts':>9}{'links rob/world/rtr':>20}"
            f"{'wrote KiB/step':>15}{'CPU s (routers)':>16}")
    print(head, flush=True)
    rows, failed = [], False
    floors: dict[int, float] = {}
    with tempfile.TemporaryDirectory() as d:
        for n, topology in ((n, t) for n in sizes for t in topologies):
            if n not in floors:
                team = (weak_team if weak else scale_team)(n, steps, iterations)
                floors[n] = n * planning_seconds(team, iterations) / 2
            r = run_team(n, steps, iterations, Path(d), topology, robots_per_router, weak,
                         listen_radius)
            r["floor_s"] = floors[n]
            rows.append(r)
            failed |= r["exit"] != 0
            g = lambda k, r=r: r.get(k, math.nan)  # noqa: E731
            lk = (f"{g('links_robot_median'):.0f}/{g('links_robot_max'):.0f}/"
                  f"{g('links_world'):.0f}/{g('links_router_max'):.0f}")
            print(f"{n:>6}{r['map_m']:>6.0f}{topology:>9}{r['exit']:>5}{r['steps']:>6}"
                  f"{r['step_s']:>8.2f}{r['floor_s']:>7.2f}{g('plan_floor_s'):>6.2f}"
                  f"{r['wall_s']:>8.0f}"
                  f"{g('msgs_per_agent'):>9.0f}{g('kb_in_per_agent'):>8.1f}"
                  f"{g('rss_mib_median'):>9.0f}/{g('rss_mib_max'):<6.0f}"
                  f"{g('start_s_median'):>10.2f}/{g('start_s_max'):<5.2f}{r['timeouts']:>9}"
                  f"{lk:>20}{g('wrote_kib_per_step'):>15.0f}"
                  f"{g('cpu_s'):>9.0f} ({g('router_cpu_s'):.1f})", flush=True)
            if r["exit"] != 0:
                print("  mission failed; its last lines:\n    " + "\n    ".join(r["tail"]))
    print("\nwhat an agent takes in from its subscriptions, per step, by kind (messages / "
          "bytes, as msgs in: query replies not counted; from the mission's start): the "
          "clock's announcements carry every robot's pose and region, confirmations come "
          "from the whole team")
    for r in rows:
        if "by_kind" in r:
            print(f"{r['robots']:>6} {r['topology']:>7}: " + ", ".join(
                f"{k} {m:.1f} / {b:.0f}" for k, (m, b) in r["by_kind"].items()))
    for topology in topologies:
        _growth([r for r in rows if r["topology"] == topology], topology)
    return 1 if failed else 0


def _growth(rows: list[dict], topology: str) -> None:
    ok = [r for r in rows if r["exit"] == 0 and r["steps"] > 1 and "msgs_per_agent" in r]
    if len(ok) >= 3:
        ns = [r["robots"] for r in ok]
        fits = ", ".join(f"{label} k = {_fit(ns, [r[key] for r in ok]):.2f}" for label, key in (
            ("s/step", "step_s"), ("msgs in per agent", "msgs_per_agent"),
            ("KiB in per agent", "kb_in_per_agent"), ("RSS", "rss_mib_median"),
            ("robot links", "links_robot_max")) if all(r.get(key, 0) > 0 for r in ok))
        print(f"\n{topology}: growth with the team (fit y ~ robots^k over {len(ok)} sizes): "
              f"{fits}")
    for r in ok:
        if r["robots"] == 32:
            print(f"{topology}: at 32 robots a step takes {r['step_s'] / r['floor_s']:.1f}x "
                  "its planning floor, "
                  f"{r['step_s'] / r.get('plan_floor_s', math.nan):.1f}x the team's own "
                  "planning CPU / 2 cores")
