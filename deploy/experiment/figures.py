"""The figures (matplotlib, off-screen): a box plot per configuration, the fraction confirmed over
time, the metric against the swept value, the improvement over the baseline, and one mission per
method side by side. Kept apart so that only drawing needs matplotlib."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from .plan import Cell, run_metric
from .registry import Experiment

_COLOURS = {"mi_ucb": "#d62728", "mi_ucb_exact": "#ff7f0e", "expectimax": "#1f77b4",
            "info": "#2ca02c", "lawnmower": "#9467bd", "random": "#7f7f7f"}
_METRIC_LABEL = {"fraction": "fraction of targets confirmed",
                 "reward_per_distance": "reward per unit distance (targets / m)"}


def _colour(method: str, i: int) -> str:
    return _COLOURS.get(method, f"C{i % 10}")


def write_figures(out: Path, exp: Experiment, cells: Sequence[Cell], summary: dict,
                  records: dict[tuple[str, str, int], dict], seeds: Sequence[int]) -> list[Path]:
    """The fig_*.png files the experiment asks for, in OUT; the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    written: list[Path] = []
    seedset = set(seeds)
    ylabel = _METRIC_LABEL.get(exp.metric, exp.metric)
    method_names = summary["methods"]

    def values(cfg: str, m: str) -> list[float]:
        return [run_metric(r, exp.metric) for (c, mm, s), r in sorted(records.items())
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
