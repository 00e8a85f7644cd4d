"""A soak: a long real-time mission of eight robot processes under flapping faults, watched for
leaks and losses. A benchmark (figures to read), never a test:

    python3 -m deploy.bench.soak [--steps 2000] [--period 0.3] [--out runs/soak]

The team is scale-eight-100's eight robots (four scout-and-task, four task-only) on its 100 m
x 100 m ground at 2 m cells, without its obstacles, in real time (a step every `--period`
seconds, planning budget in wall time), with, all mission long:

- radio range 35 m (`range_m`): links come and go as the robots move;
- 10% of robot-to-robot messages dropped;
- every 500 steps, the team split into halves for 50 steps;
- a robot killed and restarted (`chaos`: kill, then start 20 steps later with --rejoin) at
  steps 400 (r2), 1000 (r5) and 1600 (r7).

The faults are set live by this script (`miucb fault set`, which replaces a robot's rules) from
step 10 until 60 steps before the end. That leaves the last steps clean, so every reading can
reach every robot, which the end's check needs (the clear is sent again until every robot
acknowledges it: one lost on a loaded machine would leave the partition or range in force).

Every 100 steps it samples each process's resident memory (VmRSS, /proc) and, from the robots'
latest state messages (`miucb monitor --json`), their queue lengths (`StateMsg.queues`: the
inbox, the outbox, pending plan rounds). At the end it checks that nothing was lost: the world
credited every confirmation, every robot's belief holds the world's count, and every robot's
belief digest is the same. It prints each process's RSS slope per 1,000 steps (a least-squares
fit over the samples after the first, as a share of its first sample) and writes soak.json and
a figure, soak.png (RSS over steps per process, queue lengths over steps per robot).

Every process it starts is ended by its PID.
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import yaml

TEAM = "scale-eight-100"
KILLS = ((400, "r2"), (1000, "r5"), (1600, "r7"))
PARTITION_EVERY, PARTITION_STEPS = 500, 50
HALVES = "r1,r2,r3,r4/r5,r6,r7,r8"
BASE = ["--drop", "0.1", "--range-m", "35"]
CLEAN_END = 60  # steps at the end without faults


def team_file(out: Path, steps: int, period: float) -> Path:
    """The soak's team file, written into `out`."""
    from deploy.teamfile import find_team_file

    data = yaml.safe_load(Path(find_team_file(TEAM)).read_text())
    data["name"] = "soak-eight"
    data["description"] = "deploy/bench/soak.py: eight robots, real time, flapping faults"
    data["map"] = {"size": [50, 50], "cell": 2.0}
    data["mission"] = {**data["mission"], "steps": steps, "end_when_all_confirmed": False}
    data["runtime"] = {"clock": "realtime", "period": period, "lease_ms": 1000}
    services = {}
    for at, robot in KILLS:
        if at < steps:
            services[robot] = {"chaos": [{"at_step": at, "action": "kill"},
                                         {"at_step": at + 20, "action": "start"}]}
    data["services"] = services
    path = out / "soak-eight.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def rss_kib(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def slope(points: list[tuple[int, int]]) -> float:
    """Least-squares slope of RSS against steps, per 1,000 steps."""
    n = len(points)
    if n < 2:
        return 0.0
    mx = sum(x for x, _ in points) / n
    my = sum(y for _, y in points) / n
    sxx = sum((x - mx) ** 2 for x, _ in points)
    return 1000.0 * sum((x - mx) * (y - my) for x, y in points) / sxx if sxx else 0.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m deploy.bench.soak",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--period", type=float, default=0.3, help="seconds per step")
    ap.add_argument("--out", default="runs/soak")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    team = team_file(out, a.steps, a.period)
    run = out / "run"
    me = [sys.executable, "-m", "deploy.cli"]
    procs: dict[str, subprocess.Popen] = {}

    def start(name: str, args: list[str]) -> subprocess.Popen:
        with open(out / f"{name}.out", "wb") as o, open(out / f"{name}.err", "wb") as e:
            procs[name] = subprocess.Popen(args, stdout=o, stderr=e, stdin=subprocess.DEVNULL,
                                           start_new_session=True)
        return procs[name]

    samples: list[dict] = []
    t0 = time.monotonic()
    try:
        up = start("up", me + ["up", str(team), "--port", "0", "--out", str(run)])
        start("monitor", me + ["monitor", "--run", str(run), "--json"])
        next_sample, step = 0, -1
        faults = None  # what is set now: None, "base", "split", "clear"

        def fault(args: list[str]) -> None:
            # the clear, if not every robot acknowledged it (exit 1: on a loaded machine the
            # command can come too late), is sent again: a clear that never arrived would
            # leave a partition in force to the end, and the beliefs apart
            for attempt in range(1, 6):
                r = subprocess.run(me + ["fault", "--run", str(run), *args],
                                   capture_output=True, text=True, timeout=60)
                print(f"step {step}: fault {' '.join(args)}: exit {r.returncode}"
                      + ("" if r.returncode == 0 else f" (try {attempt}: "
                         f"{(r.stderr or r.stdout).strip().splitlines()[-1:]})"), flush=True)
                if r.returncode == 0 or args != ["clear"] or up.poll() is not None:
                    break

        while up.poll() is None:
            text = (out / "up.out").read_text(errors="replace")
            done = re.findall(r"step (\d+)/\d+ done", text)
            step = int(done[-1]) if done else step
            want = (None if step < 10 else "clear" if step >= a.steps - CLEAN_END
                    else "split" if step >= PARTITION_EVERY
                    and step % PARTITION_EVERY < PARTITION_STEPS else "base")
            if want != faults and want is not None:
                fault(["clear"] if want == "clear" else
                      ["set", *BASE] + (["--partition", HALVES] if want == "split" else []))
                faults = want
            if step >= next_sample:
                pids = {"up": up.pid}
                started = re.findall(r"^miucb: (?:chaos: )?started (\S+) \(pid (\d+)\)", text,
                                     re.M)
                for name, pid in started:  # each process apart: a restarted robot is name#2
                    n = sum(1 for m, _ in started[:started.index((name, pid)) + 1] if m == name)
                    pids[name if n == 1 else f"{name}#{n}"] = int(pid)
                rss = {name: rss_kib(pid) for name, pid in pids.items()}
                samples.append({"step": step, "t": time.monotonic() - t0,
                                "rss_kib": {k: v for k, v in rss.items() if v is not None},
                                "queues": latest_queues(out / "monitor.out")})
                print(f"step {step}: " + ", ".join(f"{k} {v // 1024} MiB"
                                                   for k, v in samples[-1]["rss_kib"].items()),
                      flush=True)
                next_sample += 100
            time.sleep(0.5)
        time.sleep(3.0)  # the monitor takes the last states, then ends with the mission
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    p.kill()
    return report(out, run, samples, procs["up"].returncode, time.monotonic() - t0)


def latest_queues(monitor_out: Path) -> dict[str, dict]:
    """Each robot's queue lengths in its latest state message so far."""
    latest: dict[str, dict] = {}
    for line in monitor_out.read_text(errors="replace").splitlines():
        if '"kind":"StateMsg"' not in line:
            continue
        try:
            m = json.loads(line)["msg"]
        except (ValueError, KeyError, TypeError):
            continue
        latest[m["robot"]] = {**m.get("queues", {}), "belief_digest": m.get("belief_digest"),
                              "confirmed": m.get("confirmed")}
    return latest


def report(out: Path, run: Path, samples: list[dict], code: int | None, wall: float) -> int:
    results = json.loads((run / "results.json").read_text()) if (
        run / "results.json").exists() else {}
    # each robot's last word (after the end's reconciliation): "mission over at step S: ...;
    # belief DIGEST, N confirmed"
    final = {r: (d, int(n)) for r, d, n in re.findall(
        r"^(\S+)\s+\|.* mission over at step \d+: .*; belief (\w+), (\d+) confirmed",
        (out / "up.out").read_text(errors="replace"), re.M)}
    digests = {r: d for r, (d, _) in final.items()}
    counts = {r: n for r, (_, n) in final.items()}
    world = results.get("confirmed")
    credited = len(results.get("confirmations", []))
    names = sorted({k for s in samples for k in s["rss_kib"]})
    slopes = {}
    for name in names:  # from its second sample on (the first is its start-up)
        pts = [(s["step"], s["rss_kib"][name]) for s in samples if name in s["rss_kib"]][1:]
        if len(pts) >= 2:
            slopes[name] = slope(pts) / pts[0][1]
    lost = not (world is not None and credited == world and set(counts.values()) == {world}
                and len(set(digests.values())) == 1 and len(final) == 8)
    summary = {"exit": code, "wall_s": wall, "steps": results.get("steps"),
               "confirmed": world, "credited": credited, "robots_confirmed": counts,
               "digests": digests, "digests_equal": len(set(digests.values())) == 1,
               "lost": lost,
               "rss_slope_per_1000_steps": slopes, "samples": samples}
    (out / "soak.json").write_text(json.dumps(summary, indent=1))
    print(f"exit {code}, {results.get('steps')} steps in {wall:.0f} s; confirmed {world}, "
          f"credited {credited}, every robot's belief {sorted(set(counts.values()))}, "
          f"{len(set(digests.values()))} distinct belief digests among {len(digests)} robots: "
          f"{'nothing lost' if not lost else 'SOMETHING LOST'}")
    for name, s in sorted(slopes.items()):
        print(f"  {name:8s} RSS slope {s:+.2%} of its first sample per 1,000 steps")
    figure(out / "soak.png", samples, names)
    print(f"wrote {out / 'soak.json'} and {out / 'soak.png'}")
    return 0 if code == 0 and not lost else 1


def figure(path: Path, samples: list[dict], names: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for name in names:
        pts = [(s["step"], s["rss_kib"][name] / 1024) for s in samples if name in s["rss_kib"]]
        top.plot([p[0] for p in pts], [p[1] for p in pts], marker=".", label=name)
    top.set_ylabel("RSS (MiB)")
    top.legend(ncol=5, fontsize=8)
    robots = sorted({r for s in samples for r in s["queues"]})
    for r in robots:
        pts = [(s["step"], s["queues"][r].get("inbox", 0) + s["queues"][r].get("outbox", 0)
                + s["queues"][r].get("plans", 0)) for s in samples if r in s["queues"]]
        bottom.plot([p[0] for p in pts], [p[1] for p in pts], marker=".", label=r)
    bottom.set_ylabel("inbox + outbox (kept readings,\n4,096 a teammate at most) + plan rounds")
    bottom.set_xlabel("mission step")
    bottom.legend(ncol=8, fontsize=8)
    for at, _ in KILLS:
        for ax in (top, bottom):
            ax.axvline(at, color="grey", lw=0.5, ls=":")
    fig.suptitle("soak: eight robots in real time, flapping links, drops, partitions, restarts")
    fig.tight_layout()
    fig.savefig(path, dpi=90)


if __name__ == "__main__":
    sys.exit(main())
