"""`miucb experiment NAME`: its arguments and help text, and the command that checks them, then
plans, runs or resumes, summarizes and draws the experiment (exit status 0, 1, 2 or 130)."""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import sys
from pathlib import Path
from typing import IO

from deploy.argtypes import nonnegative_int, positive_int
from deploy.teamfile import find_team_file, team_label
from miucb_world.kernel.scenario import ScenarioError, load_team_file

from . import composition
from .cluster import (
    INSTALL_HINT,
    ClusterError,
    connect,
    execute_on_cluster,
    require_dask,
    worker_count,
)
from .figures import write_figures
from .plan import plan_cells
from .processes import process_runs
from .registry import (
    ALL_METHODS,
    EVAL_SEED_BASE,
    EXPERIMENTS,
    TUNING_SEEDS,
    methods,
    missing_simulate_keywords,
    registry_text,
    team_path,
)
from .report import format_table, summarize, write_summary
from .runner import Progress, execute, sigterm_interrupts
from .store import Refused, check_existing, locked, read_jsonl, write_csv

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


class _LinesFormatter(argparse.HelpFormatter):
    """Wraps each line of the description and epilog on its own, keeping its indentation."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        import textwrap

        out = []
        for line in text.splitlines():
            lead = indent + line[:len(line) - len(line.lstrip())]
            hang = "    " if line[:1].isspace() or re.match(r"^[\w .-]{1,30}:", line) else ""
            out.append(textwrap.fill(line.strip(), width, initial_indent=lead,
                                     subsequent_indent=lead + hang) if line.strip() else "")
        return "\n".join(out)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of `miucb experiment`, and the epilog listing experiments, seeds and outputs."""
    p.formatter_class = _LinesFormatter
    p.epilog = (registry_text(composition.HELP) + "\n\nseeds: evaluation uses seed-base + "
                f"0..runs-1 (default seed-base {EVAL_SEED_BASE}); seeds 1000-9999 are "
                "reserved for tuning and must not be used for reported results."
                "\noutputs in DIR: runs.jsonl (one line per run, appended as runs finish; "
                "resumable), runs.csv, summary.json, fig_*.png"
                "\nexit status: 0 done, 1 a run failed or a multi-process run disagreed, 2 bad "
                "input, a refused DIR, or a --cluster without dask or whose scheduler cannot "
                "be reached, 130 interrupted (what is done is kept)")
    p.add_argument("name", metavar="NAME", help="experiment name (listed below)")
    p.add_argument("--runs", type=positive_int, metavar="N",
                   help="seeds per configuration and method (default: the experiment's)")
    p.add_argument("--jobs", type=positive_int, metavar="J",
                   help=f"worker processes of the local pool (default: CPUs - 1, at least 1: "
                   f"{default_jobs()} here)")
    p.add_argument("--cluster", metavar="ADDRESS",
                   help="run on the dask.distributed scheduler at ADDRESS (e.g. "
                   "tcp://HOST:8786) and its workers instead of the local pool: the same runs "
                   f"and store (needs the cluster extra: {INSTALL_HINT})")
    p.add_argument("--out", metavar="DIR",
                   help="output directory (default runs/experiment-NAME; for "
                   f"{composition.NAME}, runs/{composition.NAME}-SCENARIO)")
    p.add_argument("--seed-base", type=nonnegative_int, default=EVAL_SEED_BASE, metavar="B",
                   help=f"first seed (default {EVAL_SEED_BASE}; 1000-9999 are for tuning only)")
    p.add_argument("--processes", type=nonnegative_int, default=0, metavar="K",
                   help="also run the first K seeds of the first configuration, each method, "
                   "as a team of processes (miucb up) and check they agree exactly with the "
                   "in-process runs")
    p.add_argument("--methods", metavar="M1,M2",
                   help="only these methods (comma-separated; default: the experiment's)")
    p.add_argument("--team", metavar="FILE",
                   help=f"{composition.NAME} only, and needed there: the team file (a path or "
                   "a shipped team's name) whose compositions are run; SCENARIO in the default "
                   "--out is its scenario name")


def default_jobs() -> int:
    """The local pool's size: one core left for the rest of the machine."""
    return max(1, (os.cpu_count() or 2) - 1)


def _run(tasks: list[dict], total: int, cluster: str | None, jobs: int, runs_path: Path,
         head: str, err: IO[str]) -> tuple[list[dict], int]:
    """The tasks on the local pool or the cluster (reached first, so that a cluster that is
    not there is the only line printed), `head` and where they run, and the progress; the new
    records and the failed runs."""
    with contextlib.ExitStack() as stack:
        if cluster is not None:
            client = stack.enter_context(connect(cluster))
            print(f"{head} on the cluster at {cluster} ({worker_count(client)} worker(s) "
                  "now)", file=err, flush=True)
        else:
            print(f"{head} on {min(jobs, len(tasks))} worker(s)", file=err, flush=True)
        progress = Progress(total, total - len(tasks), err)
        progress.show()
        try:
            if cluster is not None:
                return execute_on_cluster(tasks, client, runs_path, progress, err)
            return execute(tasks, min(jobs, len(tasks)), runs_path, progress, err)
        finally:
            progress.close()


def run_experiment(args: argparse.Namespace, out_stream: IO[str] | None = None,
                   err: IO[str] | None = None) -> int:
    """`miucb experiment`: check the arguments, run what runs.jsonl lacks, then write the
    summary and figures and print the table; the exit status."""
    out_stream = out_stream or sys.stdout
    err = err or sys.stderr

    def fail(msg: str, code: int = EXIT_USAGE) -> int:
        print(f"miucb experiment: {msg}", file=err, flush=True)
        return code

    team = getattr(args, "team", None)
    base = None
    if args.name == composition.NAME:
        if team is None:
            return fail(f"{composition.NAME} needs --team FILE: the team file whose "
                        "compositions it runs")
        try:
            path = find_team_file(team)
            base, deploy_sections = load_team_file(path)
            exp = composition.composition_experiment(team_label(team), base)
        except ScenarioError as e:
            return fail(str(e))
    elif team is not None:
        return fail(f"--team is for the {composition.NAME} experiment only ('{args.name}' "
                    "has its own team file)")
    else:
        exp = EXPERIMENTS.get(args.name)
        if exp is None:
            return fail(f"no experiment '{args.name}'; experiments are "
                        f"{', '.join([*EXPERIMENTS, composition.NAME])}")
    missing = missing_simulate_keywords(exp)
    if missing:
        return fail(f"'{exp.name}' is not available yet: deploy.simulate.simulate() takes no "
                    f"{', '.join(repr(k) for k in missing)} keyword (the in-process runner has "
                    "no fault injection yet)")
    names = exp.method_names()
    if args.methods:
        wanted = [m.strip() for m in args.methods.split(",") if m.strip()]
        known = {m.name for m in ALL_METHODS}
        for m in wanted:
            if m not in known:
                return fail(f"--methods: no method '{m}'; methods are {', '.join(methods())}")
            if m not in methods():
                return fail(f"--methods: '{m}' is not available yet (the core does not accept "
                            f"its objective)")
            if m not in names:
                return fail(f"--methods: '{m}' is not a method of '{exp.name}' "
                            f"({', '.join(names)})")
        names = [n for n in names if n in wanted]
    if args.cluster is not None:
        if args.jobs is not None:
            return fail("--jobs is for the local pool; on a cluster each worker's --nworkers "
                        "sets how many runs go at once")
        try:
            require_dask()
        except ClusterError as e:
            return fail(str(e))
    jobs = args.jobs or default_jobs()
    runs = args.runs or exp.runs
    if args.processes > runs:
        return fail(f"--processes {args.processes} is more than --runs {runs}")
    seeds = list(range(args.seed_base, args.seed_base + runs))
    if any(s in TUNING_SEEDS for s in seeds):
        print("miucb experiment: WARNING: seeds 1000-9999 are reserved for tuning; results on "
              "them must not be reported", file=err, flush=True)
    try:
        if base is None:
            base, deploy_sections = load_team_file(team_path(exp.team))
        cells = plan_cells(exp, base, names)
    except ScenarioError as e:
        return fail(str(e))
    if not cells:
        return fail("nothing to run: no configuration runs any of the chosen methods")
    first_cfg = exp.configurations[0]
    if args.processes and any(first_cfg.simulate.values()):
        return fail(f"--processes: the first configuration ({first_cfg.name}) uses simulate() "
                    f"options {first_cfg.simulate} that the multi-process runtime does not have")
    out = Path(args.out or (composition.default_out(base) if exp.name == composition.NAME
                            else f"runs/experiment-{exp.name}"))
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        return fail(f"--out {out}: cannot create it ({e.strerror or e})")
    runs_path = out / "runs.jsonl"
    try:
        with sigterm_interrupts(), locked(out):
            all_records = read_jsonl(runs_path, err)
            done = check_existing(all_records, exp, cells, runs_path)
            tasks = [{"experiment": exp.name, "config": c.config.name, "method": c.method.name,
                      "seed": s, "value": c.config.value, "hash": c.hash,
                      "scenario": c.scenario.model_dump(mode="json"),
                      "simulate": dict(c.config.simulate)}
                     for s in seeds for c in cells if (*c.key, s) not in done]
            total = len(seeds) * len(cells)
            head = (f"miucb experiment {exp.name}: {len(cells)} (configuration, method) x "
                    f"{len(seeds)} seeds ({seeds[0]}..{seeds[-1]}) = {total} runs; "
                    f"{total - len(tasks)} already in {runs_path}, {len(tasks)} to do")
            failed = 0
            if tasks:
                try:
                    new, failed = _run(tasks, total, args.cluster, jobs, runs_path, head, err)
                except ClusterError as e:
                    return fail(str(e))
                except KeyboardInterrupt:
                    return fail(f"interrupted; the runs done are kept in {runs_path} (run the "
                                "same command again to resume)", EXIT_INTERRUPTED)
                all_records += new
                for r in new:
                    done.setdefault((r["config"], r["method"], int(r["seed"])), r)
            else:
                print(head, file=err, flush=True)
            summary = summarize(exp, cells, done, seeds)
            summary["failed_runs"] = failed
            proc_bad = False
            if args.processes:
                try:
                    procs = process_runs(exp, cells, done, seeds, args.processes, out,
                                         deploy_sections, err)
                except KeyboardInterrupt:
                    return fail("interrupted during the multi-process runs", EXIT_INTERRUPTED)
            else:  # earlier --processes runs of these scenarios still count
                hashes = {c.key: c.hash for c in cells}
                latest = {(r["config"], r["method"], r["seed"]): r
                          for r in read_jsonl(out / "processes.jsonl", err)
                          if hashes.get((r["config"], r["method"])) == r["scenario_hash"]
                          and r["seed"] in seeds}
                procs = list(latest.values())
            if procs:
                summary["processes"] = procs
                summary["processes_agree"] = all(p["agree"] for p in procs)
                proc_bad = args.processes > 0 and not summary["processes_agree"]
            write_csv(out / "runs.csv", all_records)
            write_summary(out / "summary.json", summary)
            figs = write_figures(out, exp, cells, summary, done, seeds)
    except Refused as e:
        return fail(str(e))
    print(format_table(summary), file=out_stream)
    print(f"\nwrote {runs_path}, {out / 'runs.csv'}, {out / 'summary.json'}, "
          + ", ".join(p.name for p in figs), file=out_stream, flush=True)
    if failed:
        return fail(f"{failed} run(s) failed (see above); run again to retry them", EXIT_FAILED)
    if proc_bad:
        return fail("a multi-process run does not agree with its in-process run", EXIT_FAILED)
    return EXIT_OK
