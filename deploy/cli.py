"""The `miucb` command: one entry point, one subcommand per job."""

from __future__ import annotations

import argparse
import sys

from miucb_world.scenario import ScenarioError, load_team_file


def _team(path: str):
    try:
        return load_team_file(path)
    except ScenarioError as e:
        print(f"miucb: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def cmd_simulate(args: argparse.Namespace) -> int:
    from miucb_world.geometry import GridMap

    from .simulate import dump_json, format_metrics, simulate

    scenario, _ = _team(args.teamfile)
    overrides = {}
    if args.objective:
        overrides["mission"] = {"objective": args.objective}
    if overrides:
        scenario = scenario.with_overrides(**overrides)
    grid = GridMap(scenario.map)
    total = scenario.mission.steps

    def progress(rec, world):
        if args.quiet:
            return
        poses = "  ".join(f"{r}@({p[0]:.1f},{p[1]:.1f})" for r, p in rec.poses.items())
        new = "".join(f"  +confirmed ({grid.ij(c)[0]},{grid.ij(c)[1]}) by {r}"
                      for c, r in rec.confirmed)
        print(f"step {rec.step:3d}/{total}  confirmed {len(world.confirmed)}/"
              f"{len(world.targets)}  {poses}{new}", flush=True)

    res = simulate(scenario, args.seed, progress)
    print(format_metrics(res, grid))
    if args.json:
        dump_json(res, args.json)
        print(f"wrote {args.json}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from .bench import run_bench

    return run_bench(quick=args.quick, seconds=args.seconds)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="miucb",
        description="MI-UCB + Dec-MCTS planning for heterogeneous scout/task robot teams.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("simulate", help="run one whole mission in this process (lockstep)",
                       description="Run one lockstep mission in-process: world truth plus one "
                       "planner per robot, plans exchanged through an in-memory bus. Prints "
                       "per-step progress and the final metrics.")
    s.add_argument("teamfile", help="team file (YAML), e.g. deploy/teams/paper-two-robots.yaml")
    s.add_argument("--seed", type=int, default=1, help="mission seed (targets, sensing, planners)")
    s.add_argument("--objective", choices=["mi_ucb", "expectimax"],
                   help="override the team file's objective")
    s.add_argument("--json", metavar="FILE", help="also write the metrics and history as JSON")
    s.add_argument("--quiet", action="store_true", help="no per-step lines")
    s.set_defaults(func=cmd_simulate)

    b = sub.add_parser("bench", help="planner speed and memory, against a dense baseline",
                       description="Dec-MCTS iterations/s per agent, objective evaluations/s and "
                       "peak memory of one planner, on the paper scenarios and a scaling table; "
                       "each row also times a plain dense evaluation of the same objective in "
                       "the same run and prints the speed ratio.")
    b.add_argument("--quick", action="store_true", help="a small table (for smoke tests)")
    b.add_argument("--seconds", type=float, default=1.0,
                   help="timed planning per row (default 1.0)")
    b.set_defaults(func=cmd_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("miucb: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
