"""The mechanism metrics of a method, pooled over its runs (docs/results.md, "The mechanism
metrics"): delegations, the task-only robots' share of confirmations, the scouts' coverage,
dithering and the chosen plans' two MI-UCB terms; and the table the command prints of them."""

from __future__ import annotations

from collections.abc import Sequence


def pool(runs: Sequence[dict]) -> dict | None:
    """A method's runs (their `mechanism` sections) pooled: counts summed, shares over the
    pooled confirmations and robot-steps, coverage averaged over runs, the terms averaged over
    every robot-step that planned, and the scouts' MI / delta x CGF ratio as the ratio of the
    sums over every scout robot-step (None without a delta x CGF part). None if no run has the
    section (made before it existed)."""
    ms = [m for m in runs if m is not None]
    if not ms:
        return None
    conf = sum(len(m["confirmations"]) for m in ms)
    task_only = sum(m["task_only_confirmations"] for m in ms)
    steps = sum(m["dithering"]["robot_steps"] for m in ms)
    dither = sum(m["dithering"]["dithering"] for m in ms)

    def mean(part: str, key: str) -> float | None:
        n = sum(m["terms"][part]["n"] for m in ms)
        return sum(m["terms"][part][key] for m in ms) / n if n else None

    scout_mi = sum(m["terms"]["scouts"]["mi_sum"] for m in ms)
    scout_cgf = sum(m["terms"]["scouts"]["cgf_sum"] for m in ms)

    return {
        "runs": len(ms), "delegations": sum(m["delegations"] for m in ms),
        "delegations_per_run": sum(m["delegations"] for m in ms) / len(ms),
        "confirmations": conf, "task_only_confirmations": task_only,
        "task_only_share": task_only / conf if conf else None,
        "scout_coverage": sum(m["scout_coverage"] for m in ms) / len(ms),
        "dithering_robot_steps": steps, "dithering": dither,
        "dithering_share": dither / steps if steps else None,
        "term_steps": sum(m["terms"]["all"]["n"] for m in ms),
        "mi_mean": mean("all", "mi_sum"), "cgf_mean": mean("all", "cgf_sum"),
        "scout_mi_mean": mean("scouts", "mi_sum"), "scout_cgf_mean": mean("scouts", "cgf_sum"),
        # pooled, not a median of per-run ratios: a run with few scout steps weighs little
        "scout_mi_cgf_ratio": scout_mi / scout_cgf if scout_cgf > 0 else None,
    }


def _num(x: float | None, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def table(summary: dict) -> list[str]:
    """The lines of the mechanism table: one per (configuration, method) with the metrics."""
    rows = [(cfg, m, d["mechanism"]) for cfg, e in summary["configs"].items()
            for m, d in e["methods"].items() if d.get("mechanism")]
    if not rows:
        return ["", "no mechanism metrics: these runs were made before they were recorded"]
    out = ["", "mechanism per method (docs/results.md, \"The mechanism metrics\"): delegations "
           "(task-only robot confirms a target the team belief put above P 0.2 before it "
           "looked), task-only share of confirmations, scouts' coverage, dithering share; mean "
           "MI part and delta x CGF part of the chosen plans, every robot / scout-capable ones:",
           f"{'config':<14} {'method':<12} {'runs':>4} {'deleg.':>6} {'task-only':>9} "
           f"{'coverage':>8} {'dither':>6} {'MI':>7} {'dCGF':>7} {'scout MI':>8} "
           f"{'scout dCGF':>10}"]
    for cfg, m, x in rows:
        out.append(f"{cfg:<14} {m:<12} {x['runs']:>4} {x['delegations']:>6} "
                   f"{_num(x['task_only_share'], '.3f'):>9} {x['scout_coverage']:>8.3f} "
                   f"{_num(x['dithering_share'], '.3f'):>6} {_num(x['mi_mean'], '.3f'):>7} "
                   f"{_num(x['cgf_mean'], '.3f'):>7} {_num(x['scout_mi_mean'], '.3f'):>8} "
                   f"{_num(x['scout_cgf_mean'], '.3f'):>10}")
    return out
