"""The report, pure given the records: summary.json (each method's statistics and mechanism
metrics, the paired comparisons by seed, the fraction confirmed over time, and for an experiment
with `choose` metrics each method's best configuration by each, with how sure that choice is)
and the table of statistics the command prints."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from . import mechanism
from .plan import Cell, run_metric
from .registry import TUNING_SEEDS, Experiment

COMPARE_SEED = 0  # seed of the bootstrap, the random sign flips and the 10-run draws
PAPER_GAIN = 0.5  # the paper's "+50%": the share of 10-run draws with at least this gain


def summarize(exp: Experiment, cells: Sequence[Cell], records: dict[tuple[str, str, int], dict],
              seeds: Sequence[int]) -> dict:
    """summary.json: each method's statistics per configuration, `compare` against every other
    method paired by seed, and what the figures draw; only the requested seeds count."""
    from . import stats

    by_cell = _by_cell(cells, records, seeds)
    method_names = list(dict.fromkeys(c.method.name for c in cells))
    configs: dict[str, dict] = {}
    paper: dict[str, dict] = {}
    for conf in exp.configurations:
        entry: dict = {"value": conf.value, "methods": {}, "scenario_hash": {},
                       "comparisons": {}}
        for cell in cells:
            if cell.config.name != conf.name:
                continue
            runs = by_cell[cell.key]
            entry["methods"][cell.method.name] = {
                **_describe(runs, exp.metric),
                "wall_seconds_mean": stats.mean([runs[s]["wall_seconds"] for s in runs])
                if runs else None,
                "mechanism": mechanism.pool([runs[s]["result"].get("mechanism")
                                             for s in sorted(runs)])}
            entry["scenario_hash"][cell.method.name] = cell.hash
        entry["comparisons"] = _comparisons(exp, conf.name, by_cell, method_names, exp.metric)
        pair = _paired(exp, conf.name, by_cell, exp.baseline, exp.metric)
        if pair is not None:
            paper[conf.name] = paper_median(*pair)
        configs[conf.name] = entry
    summary: dict = {
        "experiment": exp.name, "description": exp.description, "team": exp.team,
        "metric": exp.metric, "seeds": [min(seeds), max(seeds)] if seeds else None,
        "runs_requested": len(seeds),
        "tuning_seeds_used": any(s in TUNING_SEEDS for s in seeds),
        "methods": method_names, "configs": configs,
        "paper_median": {"a": exp.compare, "b": exp.baseline, "runs": stats.PAPER_RUNS,
                         "draws": stats.SUBSAMPLE_DRAWS, "seed": COMPARE_SEED,
                         "level": 0.95, "gain": PAPER_GAIN, "configs": paper},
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
            "mechanism": "per method, pooled over its runs: delegations, task-only share of "
                         "confirmations, scouts' coverage, dithering, the chosen plans' mean MI "
                         "and delta x CGF parts; defined in docs/results.md, 'The mechanism "
                         "metrics'",
            "implementation": stats.IMPLEMENTATION,
            "paper_median": f"the paper's statistic, {exp.compare} against {exp.baseline} "
                            f"paired by seed: each method's median and their difference over "
                            f"the n runs, and over {stats.SUBSAMPLE_DRAWS} draws of "
                            f"{stats.PAPER_RUNS} of the n seeds without replacement (seed "
                            f"{COMPARE_SEED}) the 2.5-97.5 percentile range of each "
                            f"{stats.PAPER_RUNS}-run median and of their difference, and the "
                            f"share of draws whose relative improvement of the median is >= "
                            f"+{100 * PAPER_GAIN:.0f}%; ranges null unless n > "
                            f"{stats.PAPER_RUNS}; defined in docs/results.md",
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
    if exp.choose:
        summary["choice"] = {m: _choice(exp, cells, by_cell, method_names, m)
                             for m in exp.choose}
        summary["notes"]["choice"] = (
            "per metric: each configuration's statistics and comparisons as above; per method "
            "the configuration with the highest mean (a tie to the earlier one), the runner-up, "
            "share_best: the share of bootstrap resamples of the seeds (the seeds every "
            f"configuration ran, {stats.BOOTSTRAP_SAMPLES} resamples, seed {COMPARE_SEED}) in "
            "which each configuration has the highest mean (t tied count 1/t each), and best "
            "minus runner-up paired by seed")
    return summary


def _by_cell(cells: Sequence[Cell], records: dict[tuple[str, str, int], dict],
             seeds: Sequence[int]) -> dict[tuple[str, str], dict[int, dict]]:
    """The records of each (configuration, method), by seed; only the requested seeds."""
    seedset = set(seeds)
    by_cell: dict[tuple[str, str], dict[int, dict]] = {c.key: {} for c in cells}
    for (cfg, m, s), r in records.items():
        if (cfg, m) in by_cell and s in seedset:
            by_cell[(cfg, m)][s] = r
    return by_cell


def _describe(runs: dict[int, dict], metric: str) -> dict:
    """A cell's runs' statistics of METRIC, with the bootstrap CI of the mean."""
    from . import stats

    vals = [run_metric(runs[s], metric) for s in sorted(runs)]
    return {**stats.describe(vals),
            "mean_ci": list(stats.bootstrap_ci(vals, seed=COMPARE_SEED)) if vals else None}


def _paired(exp: Experiment, config: str, by_cell: dict, other: str, metric: str
            ) -> tuple[list[float], list[float], str] | None:
    """`exp.compare`'s and OTHER's values of METRIC in CONFIG (OTHER's from the reference
    configuration if it did not run in CONFIG), paired by seed, and OTHER's configuration;
    None if either did not run."""
    a_key, b_key = (config, exp.compare), (config, other)
    if b_key not in by_cell and exp.reference_config:
        b_key = (exp.reference_config, other)
    if a_key not in by_cell or b_key not in by_cell:
        return None
    a_runs, b_runs = by_cell[a_key], by_cell[b_key]
    paired = sorted(set(a_runs) & set(b_runs))
    return ([run_metric(a_runs[s], metric) for s in paired],
            [run_metric(b_runs[s], metric) for s in paired], b_key[0])


def _comparisons(exp: Experiment, config: str, by_cell: dict, method_names: Sequence[str],
                 metric: str) -> dict:
    """`exp.compare` minus every other method in CONFIG (or the reference configuration),
    paired by seed, by METRIC."""
    from . import stats

    out: dict = {}
    for other in method_names:
        pair = None if other == exp.compare else _paired(exp, config, by_cell, other, metric)
        if pair is None:
            continue
        cmp = stats.paired_comparison(pair[0], pair[1], seed=COMPARE_SEED)
        cmp["baseline_config"] = pair[2]
        out[f"{exp.compare}_vs_{other}"] = cmp
    return out


def best_configuration(exp: Experiment, by_cell: dict, method: str, metric: str) -> dict | None:
    """METHOD's configuration with the highest mean METRIC over the seeds every configuration
    ran, how often a bootstrap over those seeds picks each, and best minus runner-up paired by
    seed; None with fewer than two configurations or no seed in common."""
    from . import stats

    names = [c.name for c in exp.configurations if (c.name, method) in by_cell]
    if len(names) < 2:
        return None
    seeds = sorted(set.intersection(*(set(by_cell[(c, method)]) for c in names)))
    if not seeds:
        return None
    v = [[run_metric(by_cell[(c, method)][s], metric) for s in seeds] for c in names]
    r = stats.best_share(v, seed=COMPARE_SEED)
    b, u = r["best"], r["runner_up"]
    return {"n": len(seeds), "best": names[b], "runner_up": names[u],
            "mean": dict(zip(names, r["means"], strict=True)),
            "share_best": dict(zip(names, r["shares"], strict=True)),
            "best_minus_runner_up": stats.paired_comparison(v[b], v[u], seed=COMPARE_SEED)}


def _choice(exp: Experiment, cells: Sequence[Cell], by_cell: dict,
            method_names: Sequence[str], metric: str) -> dict:
    """summary.json's `choice` of one metric: each configuration's statistics and paired
    comparisons by that metric, and each method's best configuration."""
    configs = {}
    for conf in exp.configurations:
        configs[conf.name] = {
            "value": conf.value,
            "methods": {c.method.name: _describe(by_cell[c.key], metric) for c in cells
                        if c.config.name == conf.name},
            "comparisons": _comparisons(exp, conf.name, by_cell, method_names, metric)}
    best = {m: best_configuration(exp, by_cell, m, metric) for m in method_names}
    return {"configs": configs, "best": {m: b for m, b in best.items() if b is not None}}


def paper_median(a: Sequence[float], b: Sequence[float], baseline_config: str) -> dict:
    """The paper's statistic for one configuration: both medians and their difference, and
    what a median of PAPER_RUNS of these runs can move by (null unless there are more runs)."""
    from . import stats

    n = len(a)
    out: dict = {"n": n, "baseline_config": baseline_config,
                 "median_a": stats.median(a) if n else None,
                 "median_b": stats.median(b) if n else None,
                 "median_diff": stats.median(a) - stats.median(b) if n else None}
    if n > stats.PAPER_RUNS:
        return {**out, **stats.k_run_medians(a, b, seed=COMPARE_SEED, gain=PAPER_GAIN)}
    return {**out, "median_a_range": None, "median_b_range": None, "median_diff_range": None,
            "gain_share": None, "baseline_zero_share": None}


def _f(x: float | None, digits: int = 4) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{x:.{digits}g}"


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:+.1f}%"


def _p(x: float | None) -> str:
    return "-" if x is None else (f"{x:.4f}" if x >= 1e-3 else f"{x:.0e}")


def format_table(summary: dict) -> str:
    """The summary as the text the command prints: a line per (configuration, method), then the
    paired comparisons, the mechanism metrics and the multi-process verdict."""
    lines = [f"{summary['experiment']}: {summary['metric']}, seeds "
             f"{summary['seeds'][0]}..{summary['seeds'][1]}" if summary["seeds"] else
             summary["experiment"]]
    if summary.get("tuning_seeds_used"):
        lines.append("  WARNING: seeds 1000-9999 are reserved for tuning; do not report these")
    sweep = "improvement_vs_value" in summary  # configurations along a value: the ratio too
    lines.append(f"{'config':<14} {'method':<12} {'n':>4} {'median':>9} {'mean':>9} "
                 f"{'IQR':>9} {'wall s':>7}" + (f" {'MI/dCGF':>8}" if sweep else ""))
    for cfg, entry in summary["configs"].items():
        for m, d in entry["methods"].items():
            ratio = (d.get("mechanism") or {}).get("scout_mi_cgf_ratio")
            lines.append(f"{cfg:<14} {m:<12} {d['n']:>4} {_f(d['median']):>9} "
                         f"{_f(d['mean']):>9} {_f(d['iqr']):>9} "
                         f"{_f(d['wall_seconds_mean'], 3):>7}"
                         + (f" {_f(ratio, 3):>8}" if sweep else ""))
    if sweep:
        lines.append("  (MI/dCGF: the scouts' chosen plans, sum of MI parts / sum of delta x CGF "
                     "parts over every scout robot-step of the runs; - without terms)")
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
    lines += choice_table(summary)
    lines += paper_table(summary)
    lines += mechanism.table(summary)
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


def _ci(ci: Sequence[float] | None) -> str:
    return "-" if not ci else f"[{_f(ci[0], 3)}, {_f(ci[1], 3)}]"


def choice_table(summary: dict) -> list[str]:
    """The lines of the choice of configuration, per metric: each configuration's mean, CI and
    share of resamples it is best in, per method; the paired comparison; and the best."""
    out: list[str] = []
    for metric, ch in (summary.get("choice") or {}).items():
        ms = [m for m in summary["methods"] if any(m in e["methods"]
                                                   for e in ch["configs"].values())]
        cmps = list(dict.fromkeys(n for e in ch["configs"].values() for n in e["comparisons"]))
        out += ["", f"{metric} per configuration: mean, its 95% CI and the share of bootstrap "
                "resamples of the seeds in which it is the method's best; then each paired "
                "comparison's mean difference, 95% CI and sign-flip p:",
                f"{'config':<14}" + "".join(f" {m[:11] + ' mean':>16} {'95% CI':>19} {'best':>5}"
                                            for m in ms)
                + "".join(f" {n.replace('_vs_', ' - ')[:24]:>24} {'95% CI':>19} {'p flip':>7}"
                          for n in cmps)]
        for cfg, e in ch["configs"].items():
            row = f"{cfg:<14}"
            for m in ms:
                d, b = e["methods"].get(m), ch["best"].get(m)
                share = b["share_best"].get(cfg) if b else None
                row += (f" {_f(d['mean'] if d else None):>16} "
                        f"{_ci(d['mean_ci'] if d else None):>19} "
                        f"{'-' if share is None else f'{100 * share:.0f}%':>5}")
            for n in cmps:
                c = e["comparisons"].get(n)
                ok = c is not None and c["n"]
                row += (f" {_f(c['mean_diff'], 3) if ok else '-':>24} "
                        f"{_ci(c['mean_diff_ci']) if ok else '-':>19} "
                        f"{_p(c['sign_flip_p']) if ok else '-':>7}")
            out.append(row)
        for m, b in ch["best"].items():
            c = b["best_minus_runner_up"]
            out.append(f"best by {metric}, {m}: {b['best']} (mean {_f(b['mean'][b['best']])}, "
                       f"best in {100 * b['share_best'][b['best']]:.0f}% of resamples); "
                       f"minus the runner-up {b['runner_up']}: {_f(c['mean_diff'], 3)} "
                       f"{_ci(c['mean_diff_ci'])}, p flip {_p(c['sign_flip_p'])}, n {b['n']}")
    return out


def _range(r: Sequence[float] | None) -> str:
    return "-" if r is None else f"[{_f(r[0], 3)}, {_f(r[1], 3)}]"


def paper_table(summary: dict) -> list[str]:
    """The paper's statistic, a line per configuration: both medians, their difference, and
    the 95% ranges of 10-run medians drawn from the runs, with the share at >= +50%."""
    pm = summary.get("paper_median")
    if not pm or not pm["configs"]:
        return []
    a, b, k = pm["a"], pm["b"], pm["runs"]
    gain = f">=+{100 * pm['gain']:.0f}%"
    out = ["", f"the paper's statistic, the median of {k} runs: each method's median over the n "
           f"runs and their difference; then, over {pm['draws']} draws of {k} of the n seeds "
           f"(without replacement), the {100 * pm['level']:.0f}% range of each {k}-run median "
           f"and of their difference, and the share of draws where {a}'s {k}-run median is "
           f">= {1 + pm['gain']:g} x {b}'s:",
           f"{'config':<14} {'n':>4} {'median ' + a:>16} {'median ' + b:>18} {'diff':>8} "
           f"{f'{k}-run ' + a:>19} {f'{k}-run ' + b:>19} {f'{k}-run diff':>20} {gain:>7}"]
    for cfg, x in pm["configs"].items():
        share = "-" if x["gain_share"] is None else f"{100 * x['gain_share']:.1f}%"
        out.append(f"{cfg:<14} {x['n']:>4} {_f(x['median_a'], 3):>16} "
                   f"{_f(x['median_b'], 3):>18} {_f(x['median_diff'], 3):>8} "
                   f"{_range(x['median_a_range']):>19} {_range(x['median_b_range']):>19} "
                   f"{_range(x['median_diff_range']):>20} {share:>7}")
    return out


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
    """Write beside, then rename: an interrupted write never leaves half a file."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_summary(path: Path, summary: dict) -> None:
    """summary.json, strict JSON (NaN as null), written atomically."""
    write_atomic(path, json.dumps(_finite(summary), indent=1, allow_nan=False) + "\n")
