"""`miucb experiment NAME`: the paper's experiments and parameter sweeps, run in-process.

An *experiment* (the registry `EXPERIMENTS` below) is a base team file, a list of
*configurations* (scenario overrides such as the number of scouts), a list of *methods* (scenario
overrides such as the objective), a metric and a default number of runs. Every (configuration,
method, seed) is one run of `deploy.simulate.simulate` in a worker process (spawned, never
forked). Runs are appended to DIR/runs.jsonl as they finish; a run already there (same
configuration, method, seed and scenario hash) is not redone, so an interrupted experiment resumes
and a larger `--runs` extends one. At the end come DIR/runs.csv, DIR/summary.json, a table and
figures.

Seeds. Evaluation uses seeds `seed_base + 0 .. runs-1` with `seed_base` 10,000 by default. Seeds
1000-9999 are reserved for tuning (choosing delta, budgets, ...): results on them must not be
reported. The same seed gives every method the same targets, so comparisons are paired by seed.

Adding a method: one line in `ALL_METHODS`, name + scenario overrides. A method whose
`mission.objective` the core does not accept yet (not in `MissionSpec`'s `objective` Literal) is
left out silently and appears once the core accepts it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

from deploy.argtypes import nonnegative_int, positive_int
from miucb_world.kernel.scenario import Scenario, ScenarioError, load_team_file

from .plan import COMPARED_KEYS, Cell, confirmed_over_time, plan_cells, scenario_hash
from .registry import (
    ALL_METHODS,
    EVAL_SEED_BASE,
    EXPERIMENTS,
    TUNING_SEEDS,
    Configuration,
    Experiment,
    Method,
    methods,
    missing_simulate_keywords,
    objective_available,
    register,
    registry_text,
    scouts,
    team_path,
)
from .runner import Progress, execute, progress_line, run_task, sigterm_interrupts
from .store import CSV_FIELDS, Refused, check_existing, locked, read_jsonl, write_csv

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
COMPARE_SEED = 0  # seed of the bootstrap and of the random sign flips in the summary


# --------------------------------------------------------------------------------------------
# Summary (pure given the records)


def _metric(rec: dict, metric: str) -> float:
    return float(rec["metrics"][metric])


def summarize(exp: Experiment, cells: Sequence[Cell], records: dict[tuple[str, str, int], dict],
              seeds: Sequence[int]) -> dict:
    from .. import stats

    seedset = set(seeds)
    by_cell: dict[tuple[str, str], dict[int, dict]] = {c.key: {} for c in cells}
    for (cfg, m, s), r in records.items():
        if (cfg, m) in by_cell and s in seedset:
            by_cell[(cfg, m)][s] = r
    method_names = list(dict.fromkeys(c.method.name for c in cells))
    configs: dict[str, dict] = {}
    for conf in exp.configurations:
        entry: dict = {"value": conf.value, "methods": {}, "scenario_hash": {},
                       "comparisons": {}}
        for cell in cells:
            if cell.config.name != conf.name:
                continue
            runs = by_cell[cell.key]
            vals = [_metric(runs[s], exp.metric) for s in sorted(runs)]
            entry["methods"][cell.method.name] = {
                **stats.describe(vals),
                "mean_ci": list(stats.bootstrap_ci(vals, seed=COMPARE_SEED)) if vals else None,
                "wall_seconds_mean": stats.mean([runs[s]["wall_seconds"] for s in runs])
                if runs else None}
            entry["scenario_hash"][cell.method.name] = cell.hash
        a_key = (conf.name, exp.compare)
        if a_key in by_cell:
            for other in method_names:
                if other == exp.compare:
                    continue
                b_key = (conf.name, other)
                if b_key not in by_cell and exp.reference_config:
                    b_key = (exp.reference_config, other)
                if b_key not in by_cell:
                    continue
                a_runs, b_runs = by_cell[a_key], by_cell[b_key]
                paired = sorted(set(a_runs) & set(b_runs))
                cmp = stats.paired_comparison([_metric(a_runs[s], exp.metric) for s in paired],
                                              [_metric(b_runs[s], exp.metric) for s in paired],
                                              seed=COMPARE_SEED)
                cmp["baseline_config"] = b_key[0]
                entry["comparisons"][f"{exp.compare}_vs_{other}"] = cmp
        configs[conf.name] = entry
    summary: dict = {
        "experiment": exp.name, "description": exp.description, "team": exp.team,
        "metric": exp.metric, "seeds": [min(seeds), max(seeds)] if seeds else None,
        "runs_requested": len(seeds),
        "tuning_seeds_used": any(s in TUNING_SEEDS for s in seeds),
        "methods": method_names, "configs": configs,
        "notes": {
            "comparison": f"{exp.compare} minus the other method, paired by seed; CIs are "
                          f"percentile bootstrap over seeds ({stats.BOOTSTRAP_SAMPLES} resamples, "
                          f"seed {COMPARE_SEED}); median_diff is a difference of medians",
            "sign_flip": "two-sided, statistic |sum of differences|; exact when n <= "
                         f"{stats.EXACT_SIGN_FLIP_MAX_N}, else {stats.SIGN_FLIP_SAMPLES} "
                         "random flips",
            "wilcoxon": "normal approximation with tie correction, zeros dropped (Wilcoxon's "
                        "zero method), no continuity correction",
            "relative_improvement": "(a - b) / |b|; null when b is 0",
        },
    }
    if "improvement" in exp.figures or exp.x_label:
        rows = []
        for conf in exp.configurations:
            cmp = configs[conf.name]["comparisons"].get(f"{exp.compare}_vs_{exp.baseline}")
            if cmp is None or conf.value is None:
                continue
            rows.append({"config": conf.name, "value": conf.value, "n": cmp["n"],
                         "rel_improvement_median": cmp.get("rel_improvement_median"),
                         "rel_improvement_mean": cmp.get("rel_improvement_mean"),
                         "mean_diff": cmp.get("mean_diff"),
                         "mean_diff_ci": cmp.get("mean_diff_ci")})
        summary["improvement_vs_value"] = rows
    if "over_time" in exp.figures:
        import numpy as np

        over: dict = {}
        for cell in cells:
            runs = by_cell[cell.key]
            if not runs:
                continue
            frac = np.array([np.array(runs[s]["confirmed_over_time"], dtype=float)
                             / max(1, runs[s]["metrics"]["targets"]) for s in sorted(runs)])
            q25, med, q75 = np.quantile(frac, [0.25, 0.5, 0.75], axis=0)
            over.setdefault(cell.config.name, {})[cell.method.name] = {
                "median": med.tolist(), "q25": q25.tolist(), "q75": q75.tolist()}
        summary["fraction_over_time"] = over
    return summary


def _f(x: float | None, digits: int = 4) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{x:.{digits}g}"


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:+.1f}%"


def _p(x: float | None) -> str:
    return "-" if x is None else (f"{x:.4f}" if x >= 1e-3 else f"{x:.0e}")


def format_table(summary: dict) -> str:
    lines = [f"{summary['experiment']}: {summary['metric']}, seeds "
             f"{summary['seeds'][0]}..{summary['seeds'][1]}" if summary["seeds"] else
             summary["experiment"]]
    if summary.get("tuning_seeds_used"):
        lines.append("  WARNING: seeds 1000-9999 are reserved for tuning; do not report these")
    lines.append(f"{'config':<14} {'method':<12} {'n':>4} {'median':>9} {'mean':>9} "
                 f"{'IQR':>9} {'wall s':>7}")
    for cfg, entry in summary["configs"].items():
        for m, d in entry["methods"].items():
            lines.append(f"{cfg:<14} {m:<12} {d['n']:>4} {_f(d['median']):>9} "
                         f"{_f(d['mean']):>9} {_f(d['iqr']):>9} "
                         f"{_f(d['wall_seconds_mean'], 3):>7}")
    compare = next((n.split("_vs_")[0] for e in summary["configs"].values()
                    for n in e["comparisons"]), None)
    head = (f"{'config':<14} {'vs':<11} {'n':>3} {'mean diff':>9} {'95% CI':>19} "
            f"{'median diff':>11} {'95% CI':>19} {'p flip':>7} {'p Wilc.':>7} "
            f"{'rel.med':>8} {'rel.mean':>8} {'W/L/T':>8}")
    rows = []
    for cfg, entry in summary["configs"].items():
        for name, c in entry["comparisons"].items():
            other = name.split("_vs_", 1)[1]
            if not c["n"]:
                rows.append(f"{cfg:<14} {other:<11} {0:>3}  (no paired runs)")
                continue
            mci, dci = c["mean_diff_ci"], c["median_diff_ci"]
            rows.append(
                f"{cfg:<14} {other:<11} {c['n']:>3} {_f(c['mean_diff'], 3):>9} "
                f"{'[' + _f(mci[0], 3) + ', ' + _f(mci[1], 3) + ']':>19} "
                f"{_f(c['median_diff'], 3):>11} "
                f"{'[' + _f(dci[0], 3) + ', ' + _f(dci[1], 3) + ']':>19} "
                f"{_p(c['sign_flip_p']):>7} {_p(c['wilcoxon_p']):>7} "
                f"{_pct(c['rel_improvement_median']):>8} {_pct(c['rel_improvement_mean']):>8} "
                f"{str(c['wins']) + '/' + str(c['losses']) + '/' + str(c['ties']):>8}")
    if rows:
        lines += ["", f"{compare} minus each other method, paired by seed (p: two-sided "
                  "sign-flip and Wilcoxon; rel.: improvement of the median / mean; W/L/T: "
                  f"seeds where {compare} is above / below / equal):", head, *rows]
    if summary.get("processes"):
        ok = summary["processes_agree"]
        lines.append("")
        lines.append(f"multi-process runs ({len(summary['processes'])}): "
                     + ("all agree exactly with the in-process runs" if ok else "DISAGREE"))
        for p in summary["processes"]:
            if not p["agree"]:
                lines.append(f"  {p['config']}/{p['method']}/seed {p['seed']}: "
                             f"{p.get('error') or 'differ in ' + ', '.join(p['differences'])}")
    return "\n".join(lines)


def _finite(obj: Any) -> Any:
    """NaN and infinities as null: summary.json stays strict JSON."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


def write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_summary(path: Path, summary: dict) -> None:
    write_atomic(path, json.dumps(_finite(summary), indent=1, allow_nan=False) + "\n")


# --------------------------------------------------------------------------------------------
# Figures


_COLOURS = {"mi_ucb": "#d62728", "expectimax": "#1f77b4", "info": "#2ca02c",
            "lawnmower": "#9467bd", "random": "#7f7f7f"}
_METRIC_LABEL = {"fraction": "fraction of targets confirmed",
                 "reward_per_distance": "reward per unit distance (targets / m)"}


def _colour(method: str, i: int) -> str:
    return _COLOURS.get(method, f"C{i % 10}")


def write_figures(out: Path, exp: Experiment, cells: Sequence[Cell], summary: dict,
                  records: dict[tuple[str, str, int], dict], seeds: Sequence[int]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    written: list[Path] = []
    seedset = set(seeds)
    ylabel = _METRIC_LABEL.get(exp.metric, exp.metric)
    method_names = summary["methods"]

    def values(cfg: str, m: str) -> list[float]:
        return [_metric(r, exp.metric) for (c, mm, s), r in sorted(records.items())
                if c == cfg and mm == m and s in seedset]

    def save(fig, name: str) -> None:
        p = out / name
        fig.tight_layout()
        fig.savefig(p, dpi=120)
        plt.close(fig)
        written.append(p)

    # box plot per configuration, methods side by side (paper fig. 3b)
    groups = [(cfg, [m for m in method_names if m in e["methods"]])
              for cfg, e in summary["configs"].items()]
    boxes = sum(len(g) for _, g in groups)
    fig, ax = plt.subplots(figsize=(min(14.0, max(4.5, 0.6 * boxes + 1.5)), 4))
    pos, ticks, labels = 0.0, [], []
    handles = {}
    for cfg, ms in groups:
        start = pos
        for m in ms:
            data = values(cfg, m)
            if data:
                bp = ax.boxplot([data], positions=[pos], widths=0.6, patch_artist=True,
                                medianprops={"color": "k"})
                for patch in bp["boxes"]:
                    patch.set_facecolor(_colour(m, method_names.index(m)))
                    patch.set_alpha(0.6)
                handles[m] = bp["boxes"][0]
            pos += 1
        if ms:
            ticks.append((start + pos - 1) / 2)
            labels.append(cfg)
        pos += 0.6
    ax.set_xticks(ticks, labels)
    ax.set_ylabel(ylabel)
    ax.set_title(f"{exp.name}: {exp.metric} per method")
    if handles:
        ax.legend(list(handles.values()), list(handles), loc="best", fontsize=8)
    save(fig, "fig_box.png")

    if "over_time" in exp.figures and summary.get("fraction_over_time"):
        over = summary["fraction_over_time"]
        fig, axes = plt.subplots(1, len(over), figsize=(5.5 * len(over), 4), squeeze=False)
        for ax, (cfg, per) in zip(axes[0], over.items(), strict=True):
            for i, m in enumerate(method_names):
                if m not in per:
                    continue
                med = per[m]["median"]
                t = range(len(med))
                ax.plot(t, med, color=_colour(m, i), label=f"{m} (median)")
                ax.fill_between(t, per[m]["q25"], per[m]["q75"], color=_colour(m, i),
                                alpha=0.2, linewidth=0)
            ax.set_xlabel("step")
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.set_ylabel("fraction of targets confirmed")
            ax.set_ylim(-0.02, 1.02)
            ax.set_title(f"{cfg}: median and IQR over seeds")
            ax.legend(loc="upper left", fontsize=8)
        save(fig, "fig_over_time.png")

    if "vs_value" in exp.figures:
        fig, ax = plt.subplots(figsize=(5.5, 4))
        valued = sorted({c.value for c in exp.configurations if c.value is not None})
        gap = min((b - a for a, b in zip(valued, valued[1:], strict=False)), default=1.0)

        def dodge(x: float, i: int) -> float:  # methods side by side, bars not on each other
            k = (i - (len(method_names) - 1) / 2) * 0.04
            return x * 10 ** (k * 0.5) if exp.x_log else x + k * gap

        for i, m in enumerate(method_names):
            xs, ys, lo, hi = [], [], [], []
            for conf in exp.configurations:
                d = summary["configs"][conf.name]["methods"].get(m)
                if d is None or not d["n"]:
                    continue
                if conf.value is None:  # a reference run once for every value
                    ax.axhline(d["mean"], color=_colour(m, i), linestyle="--",
                               label=f"{m} ({conf.name})")
                    if d["mean_ci"]:
                        ax.axhspan(*d["mean_ci"], color=_colour(m, i), alpha=0.15, linewidth=0)
                    continue
                xs.append(dodge(conf.value, i))
                ys.append(d["mean"])
                lo.append(d["mean"] - d["mean_ci"][0])
                hi.append(d["mean_ci"][1] - d["mean"])
            if xs:
                ax.errorbar(xs, ys, yerr=[lo, hi], color=_colour(m, i), marker="o", capsize=4,
                            label=m)
        if exp.x_log:
            ax.set_xscale("log")
        if valued:
            ax.set_xticks(valued, [f"{v:g}" for v in valued])
            ax.minorticks_off()
        ax.set_xlabel(exp.x_label or "value")
        ax.set_ylabel(f"mean {ylabel}")
        ax.set_title(f"{exp.name}: mean and bootstrap 95% CI")
        ax.legend(loc="best", fontsize=8)
        save(fig, "fig_vs_value.png")

    if "improvement" in exp.figures and summary.get("improvement_vs_value"):
        rows = summary["improvement_vs_value"]
        xs = [r["value"] for r in rows]
        fig, ax = plt.subplots(figsize=(5.5, 4))
        for key, label, marker in (("rel_improvement_median", "median", "o"),
                                   ("rel_improvement_mean", "mean", "s")):
            pts = [(x, 100 * r[key]) for x, r in zip(xs, rows, strict=True)
                   if r[key] is not None]
            if pts:
                ax.plot(*zip(*pts, strict=True), marker=marker, label=f"of the {label}")
        ax.axhline(0, color="k", linewidth=0.8)
        ax.set_xlabel(exp.x_label or "value")
        ax.set_ylabel(f"improvement of {exp.compare} over {exp.baseline} (%)")
        ax.set_xticks(xs)
        ax.set_title(f"{exp.name}: relative improvement")
        ax.legend(loc="best", fontsize=8)
        save(fig, "fig_improvement.png")

    # one mission per method, side by side (paper figs. 3c, 3d): the first configuration at
    # the first evaluation seed, whatever its outcome (not a chosen example)
    from ..plot import run_of_record, side_by_side

    first = cells[0].config.name
    shown = [c for c in cells if c.config.name == first
             and c.method.name in (exp.compare, exp.baseline)]
    seed = seeds[0] if seeds else None
    if len(shown) == 2 and all((first, c.method.name, seed) in records for c in shown):
        panels = [(f"{c.method.name} ({first})", c.scenario,
                   run_of_record(c.scenario, seed, records[(first, c.method.name, seed)]["result"]))
                  for c in shown]
        written.append(side_by_side(out / "fig_example.png", panels))
    return written


# --------------------------------------------------------------------------------------------
# Multi-process runs (`--processes K`)


def compare_results(process: dict, inproc: dict) -> list[str]:
    """The keys of COMPARED_KEYS on which a results.json and an in-process run differ."""
    a = json.loads(json.dumps({k: process.get(k) for k in COMPARED_KEYS}))
    return [k for k in COMPARED_KEYS if a[k] != inproc.get(k)]


def write_team_yaml(path: Path, scenario: Scenario, deploy_sections: dict) -> None:
    import yaml

    data = {**scenario.model_dump(mode="json"), **deploy_sections}
    path.write_text("# written by 'miucb experiment' (the overridden scenario)\n"
                    + yaml.safe_dump(data, sort_keys=False))


def run_process(team: Path, seed: int, out_dir: Path, timeout: float | None = None) -> int:
    """`miucb up TEAM --seed S --port 0 --out DIR`, output to DIR/up.log; its exit status."""
    out_dir.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "deploy.cli", "up", str(team), "--seed", str(seed),
           "--port", "0", "--out", str(out_dir)]
    with open(out_dir / "up.log", "wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        try:
            return proc.wait(timeout=timeout)
        except BaseException:  # Ctrl-C or timeout: `up` stops its own children on SIGINT
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGINT)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            raise


def process_runs(exp: Experiment, cells: Sequence[Cell], done: dict, seeds: Sequence[int],
                 k: int, out: Path, deploy_sections: dict, err: IO[str]) -> list[dict]:
    """The first k seeds of the first configuration, each method, through `miucb up`."""
    first = exp.configurations[0].name
    pdir = out / "processes"
    pdir.mkdir(exist_ok=True)
    path = out / "processes.jsonl"
    previous = {(r["config"], r["method"], r["seed"], r["scenario_hash"]): r
                for r in read_jsonl(path, err)}
    results = []
    for cell in cells:
        if cell.config.name != first:
            continue
        team = pdir / f"{cell.config.name}-{cell.method.name}.yaml"
        write_team_yaml(team, cell.scenario, deploy_sections)
        for seed in seeds[:k]:
            key = (cell.config.name, cell.method.name, seed, cell.hash)
            if key in previous and previous[key]["exit_code"] == 0:
                results.append(previous[key])
                continue
            inproc = done.get((cell.config.name, cell.method.name, seed))
            if inproc is None:  # its in-process run failed: nothing to compare with
                continue
            run_dir = pdir / f"{cell.config.name}-{cell.method.name}-{seed}"
            print(f"miucb experiment: multi-process run {cell.config.name}/{cell.method.name}"
                  f"/seed {seed} (miucb up, log in {run_dir}/up.log)", file=err, flush=True)
            t0 = time.monotonic()
            code = run_process(team, seed, run_dir)
            rec = {"config": cell.config.name, "method": cell.method.name, "seed": seed,
                   "scenario_hash": cell.hash, "exit_code": code,
                   "wall_seconds": round(time.monotonic() - t0, 2)}
            try:
                got = json.loads((run_dir / "results.json").read_text())
            except (OSError, json.JSONDecodeError) as e:
                rec.update(agree=False, differences=[], error=f"no results.json ({e}); "
                           f"miucb up exited {code}")
            else:
                diff = compare_results(got, inproc["result"])
                rec.update(agree=code == 0 and not diff, differences=diff)
                if code != 0:
                    rec["error"] = f"miucb up exited {code}"
            with open(path, "a") as f:
                f.write(json.dumps(rec) + "\n")
            results.append(rec)
    return results


# --------------------------------------------------------------------------------------------
# The command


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
    p.formatter_class = _LinesFormatter
    p.epilog = (registry_text() + f"\n\nseeds: evaluation uses seed-base + 0..runs-1 (default "
                f"seed-base {EVAL_SEED_BASE}); seeds 1000-9999 are reserved for tuning and must "
                "not be used for reported results.\noutputs in DIR: runs.jsonl (one line per "
                "run, appended as runs finish; resumable), runs.csv, summary.json, fig_*.png"
                "\nexit status: 0 done, 1 a run failed or a multi-process run disagreed, 2 bad "
                "input or a refused DIR, 130 interrupted (what is done is kept)")
    p.add_argument("name", metavar="NAME", help="experiment name (listed below)")
    p.add_argument("--runs", type=positive_int, metavar="N",
                   help="seeds per configuration and method (default: the experiment's)")
    p.add_argument("--jobs", type=positive_int, metavar="J",
                   default=max(1, (os.cpu_count() or 2) - 1),
                   help="worker processes (default: CPUs - 1, at least 1)")
    p.add_argument("--out", metavar="DIR",
                   help="output directory (default runs/experiment-NAME)")
    p.add_argument("--seed-base", type=nonnegative_int, default=EVAL_SEED_BASE, metavar="B",
                   help=f"first seed (default {EVAL_SEED_BASE}; 1000-9999 are for tuning only)")
    p.add_argument("--processes", type=nonnegative_int, default=0, metavar="K",
                   help="also run the first K seeds of the first configuration, each method, "
                   "as a team of processes (miucb up) and check they agree exactly with the "
                   "in-process runs")
    p.add_argument("--methods", metavar="M1,M2",
                   help="only these methods (comma-separated; default: the experiment's)")


def run_experiment(args: argparse.Namespace, out_stream: IO[str] | None = None,
                   err: IO[str] | None = None) -> int:
    out_stream = out_stream or sys.stdout
    err = err or sys.stderr

    def fail(msg: str, code: int = EXIT_USAGE) -> int:
        print(f"miucb experiment: {msg}", file=err, flush=True)
        return code

    exp = EXPERIMENTS.get(args.name)
    if exp is None:
        return fail(f"no experiment '{args.name}'; experiments are {', '.join(EXPERIMENTS)}")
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
    runs = args.runs or exp.runs
    if args.processes > runs:
        return fail(f"--processes {args.processes} is more than --runs {runs}")
    seeds = list(range(args.seed_base, args.seed_base + runs))
    if any(s in TUNING_SEEDS for s in seeds):
        print("miucb experiment: WARNING: seeds 1000-9999 are reserved for tuning; results on "
              "them must not be reported", file=err, flush=True)
    try:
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
    out = Path(args.out) if args.out else Path("runs") / f"experiment-{exp.name}"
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
            print(f"miucb experiment {exp.name}: {len(cells)} (configuration, method) x "
                  f"{len(seeds)} seeds ({seeds[0]}..{seeds[-1]}) = {total} runs; "
                  f"{total - len(tasks)} already in {runs_path}, {len(tasks)} to do"
                  + (f" on {min(args.jobs, len(tasks))} worker(s)" if tasks else ""),
                  file=err, flush=True)
            failed = 0
            if tasks:
                progress = Progress(total, total - len(tasks), err)
                progress.show()
                try:
                    new, failed = execute(tasks, min(args.jobs, len(tasks)), runs_path,
                                          progress, err)
                except KeyboardInterrupt:
                    progress.close()
                    return fail(f"interrupted; the runs done are kept in {runs_path} (run the "
                                "same command again to resume)", EXIT_INTERRUPTED)
                progress.close()
                all_records += new
                for r in new:
                    done.setdefault((r["config"], r["method"], int(r["seed"])), r)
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


__all__ = [
    "EVAL_SEED_BASE",
    "TUNING_SEEDS",
    "Method",
    "ALL_METHODS",
    "methods",
    "objective_available",
    "Configuration",
    "Experiment",
    "EXPERIMENTS",
    "register",
    "scouts",
    "scenario_hash",
    "plan_cells",
    "run_task",
    "summarize",
    "format_table",
    "compare_results",
    "add_arguments",
    "run_experiment",
    "COMPARED_KEYS",
    "CSV_FIELDS",
    "confirmed_over_time",
    "progress_line",
    "registry_text",
    "team_path",
]
