"""`python3 -m deploy.experiment.redraw DIR`: an experiment's figures drawn again from what DIR
holds (summary.json and runs.jsonl), running nothing. For a figure's look to change without its
runs, which may have been made on an earlier planner (so that `miucb experiment` would refuse
DIR: its scenario hashes name the planner version). summary.json is read, never written."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .figures import write_figures


def redraw(out: Path) -> list[Path]:
    """The figures of the experiment in OUT drawn again from its summary.json and runs.jsonl
    (the runs of its summary's seeds; the example missions replayed on today's team file,
    which must still reproduce them)."""
    from deploy.teamfile import find_team_file
    from miucb_world.kernel.scenario import load_team_file

    from . import composition
    from .plan import plan_cells
    from .registry import EXPERIMENTS, team_path

    summary = json.loads((out / "summary.json").read_text())
    lo, hi = summary["seeds"]
    seeds = list(range(lo, hi + 1))
    if summary["experiment"] == composition.NAME:  # made from its team file, named in summary
        base, _ = load_team_file(find_team_file(summary["team"]))
        exp = composition.composition_experiment(summary["team"], base)
    else:
        exp = EXPERIMENTS[summary["experiment"]]
        base, _ = load_team_file(team_path(exp.team))
    cells = plan_cells(exp, base, summary["methods"])
    records: dict[tuple[str, str, int], dict] = {}
    for line in (out / "runs.jsonl").read_text().splitlines():
        if line.strip():
            r = json.loads(line)
            records.setdefault((r["config"], r["method"], int(r["seed"])), r)
    return write_figures(out, exp, cells, summary, records, seeds)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python3 -m deploy.experiment.redraw",
                                description="Draw an experiment's figures again from DIR's "
                                "summary.json and runs.jsonl, running nothing.")
    p.add_argument("dir", metavar="DIR", help="an experiment's output directory")
    args = p.parse_args(argv)
    out = Path(args.dir)
    for need in ("summary.json", "runs.jsonl"):
        if not (out / need).is_file():
            print(f"deploy.experiment.redraw: {out / need}: no such file", file=sys.stderr)
            return 2
    from deploy.plot.mission import PlotError

    try:
        written = redraw(out)
    except (PlotError, KeyError, ValueError) as e:  # ScenarioError is a ValueError
        print(f"deploy.experiment.redraw: {out}: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    for path in written:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
