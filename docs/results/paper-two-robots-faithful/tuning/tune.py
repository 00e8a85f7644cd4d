"""The faithful configurations' tuning runs (tuning seeds only) and the curves they were read
from. Run from the repository's root:

    python3 docs/results/paper-two-robots-faithful/tuning/tune.py run OUT.jsonl FIRST LAST \
        METHODS '{"prior": 0.05, "mission": {"steps": 40}}' [--team FILE] [--jobs N]
    python3 docs/results/paper-two-robots-faithful/tuning/tune.py curve OUT.jsonl [LAST_STEP]

`run` appends one line per (seed, method) for seeds FIRST..LAST-1 (N worker processes, 2 by
default) on the team FILE (by default paper-two-robots-faithful.yaml; the faithful composition's
runs are in docs/results/paper-composition-faithful/tuning/); `curve` prints each method's median
and mean fraction confirmed by each step, from the confirmations' steps. The runs were made on
the team file as it stood at each stage (docs/results.md, "The faithful configuration" and "The
faithful composition", say which prior and steps each used).
"""

from __future__ import annotations

import json
import statistics
import sys
from multiprocessing import Pool

from deploy.simulate import simulate
from miucb_world.kernel.scenario import load_scenario

TEAM = "deploy/teams/paper-two-robots-faithful.yaml"


def one(job: tuple[int, str, dict, str]) -> dict:
    seed, method, over, team = job
    over = {k: dict(v) if isinstance(v, dict) else v for k, v in over.items()}
    over.setdefault("mission", {})["objective"] = method
    j = simulate(load_scenario(team).with_overrides(**over), seed).to_json()
    mech = j["mechanism"]
    return {"seed": seed, "method": method, "over": over, "targets": j["targets"],
            "fraction": j["fraction"], "steps": j["steps"], "dist": j["total_distance"],
            "conf_steps": sorted(c["step"] for c in j["confirmations"]),
            "conf_by": [c["robot"] for c in j["confirmations"]],
            "mech": {k: mech.get(k) for k in ("delegations", "task_only_share",
                                              "scout_coverage", "dithering")}}


def run(out: str, first: int, last: int, methods: str, over: str = "{}", *, team: str = TEAM,
        jobs: int = 2) -> None:
    todo = [(s, m, json.loads(over), team) for s in range(first, last)
            for m in methods.split(",")]
    with Pool(jobs) as pool, open(out, "a") as f:
        for row in pool.imap_unordered(one, todo):
            f.write(json.dumps(row) + "\n")
            f.flush()
            print(row["method"], row["seed"], round(row["fraction"], 3), row["conf_steps"])


def curve(path: str, last: int = 40) -> None:
    by: dict[str, list[dict]] = {}
    with open(path) as f:
        for line in f:
            r = json.loads(line)
            by.setdefault(r["method"], []).append(r)
    for method, rows in by.items():
        print(method, "seeds", len(rows))
        for t in range(1, last + 1):
            fr = [sum(s <= t for s in r["conf_steps"]) / r["targets"] for r in rows]
            print(f"  step {t:2d}  median {statistics.median(fr):.3f}  "
                  f"mean {statistics.mean(fr):.3f}")


def _option(args: list[str], name: str, default: str) -> str:
    """The value after NAME in ARGS (both removed from it), else DEFAULT."""
    if name not in args:
        return default
    i = args.index(name)
    value = args[i + 1]
    del args[i:i + 2]
    return value


if __name__ == "__main__":
    args = sys.argv[1:]
    team, jobs = _option(args, "--team", TEAM), int(_option(args, "--jobs", "2"))
    if args[0] == "run":
        run(args[1], int(args[2]), int(args[3]), *args[4:], team=team, jobs=jobs)
    else:
        curve(args[1], *(int(a) for a in args[2:]))
