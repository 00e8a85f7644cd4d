"""The belief digests of a team over a partitioned mission, and a figure of them.

`python3 -m deploy.watch.digests -o FIG.png [--before DIR]` runs `miucb up demo-partition` on
loopback, splits the team into halves with `miucb fault set --partition` at step SPLIT_AT, heals it
HELD steps later, and records every robot's belief digest per step (from its StateMsg). With
`--before DIR` (a checkout of an older commit) it runs the same with that code too, and draws
both: one row per robot, one colour per distinct belief at each step, so agreement is one
colour per column. The runs' digests go beside the figure as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

from deploy.teamfile import shipped_team
from deploy.watch.client import open_client
from miucb_agent.protocol import StateMsg
from miucb_world.kernel.wire import decode
from miucb_world.kernel.zenoh_bus import free_port

TEAM = "demo-partition"
HALVES = "r1,r2/r3,r4"
SPLIT_AT = 5  # the step from which the team is split
HELD = 8  # steps the partition lasts


class BeliefDigests:
    """Every robot's belief digest and confirmed count per step, from its StateMsg, as a Zenoh
    client of the mission (waits up to 30 s for the endpoint to listen)."""

    def __init__(self, endpoint: str):
        self.digests: dict[tuple[str, int], str] = {}
        self.confirmed: dict[tuple[str, int], int] = {}
        self.lock = threading.Lock()
        # the world may not listen yet
        self.bus = open_client([endpoint], deadline=time.monotonic() + 30, retry=0.2)
        self.bus.subscribe("miucb/**/robot/*/state", self._on)

    def _on(self, key, payload, attachment):
        m = decode(StateMsg, payload)
        with self.lock:
            self.digests[(m.robot, m.step)] = m.belief_digest
            self.confirmed[(m.robot, m.step)] = m.confirmed

    def step(self) -> int:
        """The latest step any robot reported."""
        with self.lock:
            return max((s for _, s in self.digests), default=-1)

    def close(self) -> None:
        self.bus.close()


def run(code: Path | None, out: Path) -> dict[str, dict[int, str]]:
    """One partitioned mission of the demo team with the code in `code` (default: this one):
    {"digests": {robot: {step: digest}}, "split": first split step, "healed": first step
    after the heal}."""
    env = dict(os.environ)
    cwd = None
    if code is not None:  # `python -m` puts the working directory first on the path
        env["PYTHONPATH"], cwd = str(code), str(code)
    out = out.resolve()
    port = free_port()
    cli = [sys.executable, "-m", "deploy.cli"]
    out.mkdir(parents=True, exist_ok=True)
    log = open(out / "up.log", "wb")  # noqa: SIM115 (closed below)
    up = subprocess.Popen([*cli, "up", shipped_team(TEAM), "--port", str(port), "--insecure",
                           "--out", str(out)], stdout=log, stderr=subprocess.STDOUT, env=env,
                          cwd=cwd, start_new_session=True)
    states = None
    try:
        states = BeliefDigests(f"tcp/127.0.0.1:{port}")

        def fault(*argv: str) -> None:
            subprocess.run([*cli, "fault", "--mission", TEAM, *argv, "--insecure", "--connect",
                            f"tcp/127.0.0.1:{port}"], env=env, cwd=cwd, capture_output=True,
                           timeout=60, check=True)

        while states.step() < SPLIT_AT - 1:
            time.sleep(0.05)
        split = states.step() + 1  # the command takes effect at once, its acks take longer
        fault("set", "--partition", HALVES)
        print(f"  split at step {split}", flush=True)
        while states.step() < split + HELD - 1:
            time.sleep(0.05)
        healed = states.step() + 1
        fault("clear")
        print(f"  healed at step {healed}", flush=True)
        up.wait(timeout=600)
        time.sleep(0.5)
    finally:
        if up.poll() is None:
            up.terminate()
            up.wait(timeout=30)
        log.close()
        if states is not None:
            states.close()
    by_robot: dict[str, dict[int, str]] = {}
    for (robot, step), d in sorted(states.digests.items()):
        by_robot.setdefault(robot, {})[step] = d
    return {"digests": by_robot, "split": split, "healed": healed}


def draw(runs: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(len(runs), 1, figsize=(10, 1.6 + 1.4 * len(runs)), squeeze=False)
    for ax, (label, r) in zip(axes[:, 0], runs.items(), strict=True):
        robots = sorted(r["digests"])
        steps = sorted({s for d in r["digests"].values() for s in map(int, d)})
        grid = np.full((len(robots), len(steps)), np.nan)
        for j, s in enumerate(steps):
            seen: dict[str, int] = {}  # colour 0: the first robot's belief at that step
            col = [r["digests"][rb].get(str(s), r["digests"][rb].get(s)) for rb in robots]
            for d in col:
                if d and d not in seen:
                    seen[d] = len(seen)
            for i, c in enumerate(col):
                if c:
                    grid[i, j] = seen[c]
        ax.imshow(grid, aspect="auto", cmap="tab10", vmin=0, vmax=9, interpolation="nearest",
                  extent=(steps[0] - 0.5, steps[-1] + 0.5, len(robots) - 0.5, -0.5))
        ax.axvspan(r["split"] - 0.5, r["healed"] - 0.5, color="k", alpha=0.12)
        ax.set_yticks(range(len(robots)), robots)
        ax.set_title(f"{label}: partition {HALVES} from step {r['split']} to {r['healed'] - 1} "
                     "(shaded); colour: same belief as r1 (blue) or not", fontsize=9)
    axes[-1, 0].set_xlabel("mission step")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python3 -m deploy.watch.digests", description=__doc__.split(
        "\n\n")[0])
    p.add_argument("-o", "--out", required=True, type=Path, help="the figure (PNG)")
    p.add_argument("--redraw", action="store_true",
                   help="only draw the figure again from the JSON beside it")
    p.add_argument("--before", type=Path, metavar="DIR",
                   help="also run with the code checked out in DIR, drawn first")
    args = p.parse_args(argv)
    if args.redraw:
        draw(json.loads(args.out.with_suffix(".json").read_text()), args.out)
        return 0
    work = args.out.with_suffix("")
    runs = {}
    if args.before is not None:
        print(f"mission with the code in {args.before}", flush=True)
        runs["before"] = run(args.before, work / "before")
    print("mission with this code", flush=True)
    runs["this code"] = run(None, work / "now")
    args.out.with_suffix(".json").write_text(json.dumps(runs, indent=1, sort_keys=True))
    draw(runs, args.out)
    print(f"wrote {args.out} and {args.out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
