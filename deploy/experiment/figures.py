"""The figures (matplotlib, off-screen): a box plot per configuration, the fraction confirmed over
time, the metric against the swept value, the improvement over the baseline, one mission per
method side by side, and the same missions' chosen-plan terms (MI part, delta x CGF part) over
the steps; for each metric an experiment also chooses its best configuration by (`choose`, other
than its own metric), the box and vs-value figures of that metric too (fig_box_METRIC.png,
fig_vs_value_METRIC.png). Kept apart so that only drawing needs matplotlib.

Every key (legend) sits outside the axes, to their right, so that it never hides a box, a point
or a band; the fraction over time is one small panel per method instead of a key.
Drawing them again from a finished experiment's directory: redraw.py.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

from .plan import Cell, run_metric
from .registry import Experiment

_COLOURS = {"mi_ucb": "#d62728", "mi_ucb_exact": "#ff7f0e", "expectimax": "#1f77b4",
            "info": "#2ca02c", "lawnmower": "#9467bd", "random": "#8c564b"}  # no grey: see _OTHERS
_METRIC_LABEL = {"fraction": "fraction of targets confirmed",
                 "reward_per_distance": "reward per unit distance (targets / m)"}
_OTHERS = "#bdbdbd"  # the other methods' medians in a method's panel over time
DPI = 120


def _colour(method: str, i: int) -> str:
    return _COLOURS.get(method, f"C{i % 10}")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _key_outside(fig, ax, handles=None, labels=None) -> None:
    """The axes' key to the right of every axes of the figure (constrained layout makes room)."""
    if handles is None:
        handles, labels = ax.get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside right upper", fontsize=8)


def box_figure(exp: Experiment, summary: dict, values: Callable[[str, str], list[float]]):
    """One box per (configuration, method), methods side by side (paper fig. 3b)."""
    plt = _pyplot()
    method_names = summary["methods"]
    groups = [(cfg, [m for m in method_names if m in e["methods"]])
              for cfg, e in summary["configs"].items()]
    boxes = sum(len(g) for _, g in groups)
    fig, ax = plt.subplots(figsize=(min(15.0, max(5.5, 0.6 * boxes + 2.8)), 4),
                           layout="constrained")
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
    ax.set_ylabel(_METRIC_LABEL.get(exp.metric, exp.metric))
    ax.set_title(f"{exp.name}: {exp.metric} per method")
    _key_outside(fig, ax, list(handles.values()), list(handles))
    return fig


def over_time_figure(exp: Experiment, over: dict, method_names: Sequence[str], n_seeds: int):
    """The fraction confirmed by each step, a panel per (configuration, method): the method's
    median and IQR over seeds in its colour, the other methods' medians in grey beneath, so
    that no band lies on another and no key is needed."""
    from matplotlib.ticker import MaxNLocator

    plt = _pyplot()
    rows = list(over.items())
    cols = [m for m in method_names if any(m in per for _, per in rows)]
    fig, axes = plt.subplots(len(rows), len(cols), figsize=(0.6 + 2.6 * len(cols),
                                                            0.8 + 2.5 * len(rows)),
                             sharex=True, sharey=True, squeeze=False, layout="constrained")
    for r, (cfg, per) in enumerate(rows):
        for c, m in enumerate(cols):
            ax = axes[r][c]
            for other in cols:
                if other != m and other in per:
                    med = per[other]["median"]
                    ax.plot(range(len(med)), med, color=_OTHERS, lw=1, drawstyle="steps-post",
                            zorder=1)
            if m in per:
                col = _colour(m, method_names.index(m))
                med = per[m]["median"]
                t = range(len(med))
                ax.fill_between(t, per[m]["q25"], per[m]["q75"], color=col, alpha=0.25,
                                linewidth=0, step="post", zorder=2)
                ax.plot(t, med, color=col, lw=2, drawstyle="steps-post", zorder=3)
            ax.set_title(m if len(rows) == 1 else f"{cfg}: {m}", fontsize=10,
                         color=_colour(m, method_names.index(m)))
            ax.set_ylim(-0.02, 1.02)
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.grid(alpha=0.3)
            if r == len(rows) - 1:
                ax.set_xlabel("step")
            if c == 0:
                ax.set_ylabel("fraction confirmed" if len(rows) == 1
                              else f"{cfg}\nfraction confirmed")
    fig.suptitle(f"{exp.name}: fraction of targets confirmed by each step\nline: median, band: "
                 f"IQR over {n_seeds} seeds; grey: the other methods' medians", fontsize=10)
    return fig


def vs_value_figure(exp: Experiment, summary: dict):
    """The mean and its bootstrap CI against the swept value, a line per method; a method run
    once for every value (the reference) as a dashed line and band."""
    plt = _pyplot()
    method_names = summary["methods"]
    fig, ax = plt.subplots(figsize=(7.0, 4), layout="constrained")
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
    ax.set_ylabel(f"mean {_METRIC_LABEL.get(exp.metric, exp.metric)}")
    ax.set_title(f"{exp.name}: mean and bootstrap 95% CI")
    _key_outside(fig, ax)
    return fig


def improvement_figure(exp: Experiment, rows: list[dict]):
    """The relative improvement of `exp.compare` over `exp.baseline`, of the median and of the
    mean, against the swept value."""
    plt = _pyplot()
    xs = [r["value"] for r in rows]
    fig, ax = plt.subplots(figsize=(7.0, 4), layout="constrained")
    for key, label, marker in (("rel_improvement_median", "median", "o"),
                               ("rel_improvement_mean", "mean", "s")):
        pts = [(x, 100 * r[key]) for x, r in zip(xs, rows, strict=True) if r[key] is not None]
        if pts:
            ax.plot(*zip(*pts, strict=True), marker=marker, label=f"of the {label}")
    ax.axhline(0, color="k", linewidth=0.8)
    ax.set_xlabel(exp.x_label or "value")
    ax.set_ylabel(f"improvement of {exp.compare} over {exp.baseline} (%)")
    ax.set_xticks(xs)
    ax.set_title(f"{exp.name}: relative improvement")
    _key_outside(fig, ax)
    return fig


def write_figures(out: Path, exp: Experiment, cells: Sequence[Cell], summary: dict,
                  records: dict[tuple[str, str, int], dict], seeds: Sequence[int]) -> list[Path]:
    """The fig_*.png files the experiment asks for, in OUT; the paths written."""
    plt = _pyplot()
    written: list[Path] = []
    seedset = set(seeds)

    def values(cfg: str, m: str) -> list[float]:
        return [run_metric(r, exp.metric) for (c, mm, s), r in sorted(records.items())
                if c == cfg and mm == m and s in seedset]

    def save(fig, name: str) -> None:
        p = out / name
        fig.savefig(p, dpi=DPI)
        plt.close(fig)
        written.append(p)

    save(box_figure(exp, summary, values), "fig_box.png")
    if "over_time" in exp.figures and summary.get("fraction_over_time"):
        save(over_time_figure(exp, summary["fraction_over_time"], summary["methods"],
                              len(seeds)), "fig_over_time.png")
    if "vs_value" in exp.figures:
        save(vs_value_figure(exp, summary), "fig_vs_value.png")
    if "improvement" in exp.figures and summary.get("improvement_vs_value"):
        save(improvement_figure(exp, summary["improvement_vs_value"]), "fig_improvement.png")
    for metric, ch in (summary.get("choice") or {}).items():  # the other metrics, the same way
        if metric == exp.metric:
            continue
        other = replace(exp, metric=metric)
        part = {**summary, "configs": ch["configs"]}

        def by_metric(cfg: str, m: str, metric: str = metric) -> list[float]:
            return [run_metric(r, metric) for (c, mm, s), r in sorted(records.items())
                    if c == cfg and mm == m and s in seedset]

        save(box_figure(other, part, by_metric), f"fig_box_{metric}.png")
        if "vs_value" in exp.figures:
            save(vs_value_figure(other, part), f"fig_vs_value_{metric}.png")

    # one mission per method, side by side (paper figs. 3c, 3d): the first configuration at
    # the first evaluation seed, whatever its outcome (not a chosen example)
    from deploy.plot.mission import run_of_record, side_by_side

    first = cells[0].config.name
    shown = [c for c in cells if c.config.name == first
             and c.method.name in (exp.compare, exp.baseline)]
    seed = seeds[0] if seeds else None
    if len(shown) == 2 and all((first, c.method.name, seed) in records for c in shown):
        panels = [(f"{c.method.name} ({first})", c.scenario,
                   run_of_record(c.scenario, seed, records[(first, c.method.name, seed)]["result"]))
                  for c in shown]
        written.append(side_by_side(out / "fig_example.png", panels))
        # the same missions' chosen-plan terms, per robot over the steps
        from deploy.plot.terms import draw_terms

        terms = [(f"{c.method.name} ({first}), seed {seed}", c.scenario, run.terms)
                 for c, (_, _, run) in zip(shown, panels, strict=True)]
        if any(t for _, _, ts in terms for _, t in ts):
            written.append(draw_terms(out / "fig_terms.png", terms))
    return written
