"""The two MI-UCB terms of each robot's chosen plan over a mission (`miucb plot --terms`, and an
experiment's fig_terms.png): the MI part (solid) and the delta x CGF part (dashed) per robot and
step, one panel per mission, so that their scales can be read off rather than assumed
(docs/results.md, "The mechanism metrics")."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from miucb_world.kernel.scenario import Scenario

Terms = Sequence[tuple[int, dict[str, Sequence[float]]]]  # (step, robot -> (MI, dCGF))


def history_terms(history: Sequence[dict]) -> list[tuple[int, dict[str, tuple[float, float]]]]:
    """(step, robot -> terms) from a results JSON's history (empty before the terms were
    recorded)."""
    return [(int(h["step"]), {r: (float(t[0]), float(t[1]))
                              for r, t in (h.get("terms") or {}).items()}) for h in history]


def draw_terms(path: str | Path, panels: Sequence[tuple[str, Scenario, Terms]]) -> Path:
    """One panel per (title, scenario, terms), side by side, sharing the y axis, as a PNG."""
    import matplotlib.pyplot as plt

    fig = terms_figure(panels)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def terms_figure(panels: Sequence[tuple[str, Scenario, Terms]]):
    """The matplotlib figure of `draw_terms`: per panel and robot, a solid line of its MI part
    and a dashed one of its delta x CGF part, in the robot's colour of `miucb plot`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    from deploy.plot.style import robot_colors

    fig, axes = plt.subplots(1, len(panels), figsize=(6.0 * len(panels), 4.0), sharey=True,
                             squeeze=False)
    for ax, (title, scenario, terms) in zip(axes[0], panels, strict=True):
        colors = robot_colors(scenario)
        for r in scenario.robots:
            pts = [(s, t[r.id]) for s, t in terms if r.id in t]
            if not pts:
                continue
            steps = [s for s, _ in pts]
            roles = "+".join(r.roles)
            ax.plot(steps, [v[0] for _, v in pts], "-", color=colors[r.id], lw=1.6,
                    label=f"{r.id} ({roles}): MI part")
            ax.plot(steps, [v[1] for _, v in pts], "--", color=colors[r.id], lw=1.6,
                    label=f"{r.id}: delta x CGF part")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("step")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=7)
    axes[0][0].set_ylabel("chosen plan's term of the difference reward (nats)")
    fig.tight_layout()
    return fig
