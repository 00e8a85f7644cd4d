"""`miucb plot`: a mission drawn as in the paper's figure 3, from its world ledger (SQLite) or
its results JSON.

What is drawn, at one step: the map (obstacles black); the team's belief over target occupancy
(P(target) per cell, colormap); the targets (yellow circles; confirmed ones as yellow stars,
with the step and robot of their confirmation); each robot's trajectory so far and, at its
current pose, a marker (its role's shape) and its task sensor's radius. Every robot has a
colour of its own; the first scout-and-task robot is red, the first task-only one green and
the first scout-only one white, as in the paper. The key is a panel below the map, never over
it.

The belief is not stored anywhere: it is rebuilt exactly by replaying the mission against the
world's model. `World(scenario, seed)` places the same targets, and `World.sense(robot, step)`
is seeded per (seed, robot, step), so setting each robot's pose to the one the run recorded and
sensing again regenerates the very readings the robots shared; fused into a fresh
`team_belief`, they give the belief every robot held after that step (in lockstep, where every
robot fuses every teammate's reading; the counts belief makes the order irrelevant). The replay
is checked against the run: the targets (results JSON) or their number (ledger), and the cells
confirmed, must match, else the team file or seed is not the run's and nothing is drawn.

The team file rebuilds the scenario: `--team FILE`, else the shipped team of the run's
scenario name (`deploy/teams/<name>.yaml`).
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from deploy.plot.style import ROLE_MARKERS, belief_colors, robot_colors, role_class
from deploy.plot.terms import draw_terms, history_terms
from deploy.running import RAN
from miucb_agent.belief import Belief
from miucb_agent.core import reading_from, team_belief
from miucb_world.kernel.scenario import Scenario, TaskSensor
from miucb_world.world import World

WIDTH = 7.0  # inches; the height grows with the rows of the key (`figure_inches`)
DPI = 100  # so the PNG and every GIF frame are 700 pixels wide
GIF_FPS = 4
KEY_COLUMNS = 4  # a key of up to 5 entries (a team of two) goes in one row

class PlotError(Exception):
    """The input cannot be plotted (bad file, or a team file/seed that is not the run's)."""


@dataclass
class Run:
    """What a ledger or a results JSON says about a mission."""

    source: str  # "ledger" or "results"
    scenario: str
    seed: int
    steps: list[tuple[int, dict[str, tuple[float, float]]]]  # (step, poses), step 0 first
    confirmations: list[dict]  # cell, robot, step
    targets: list[int] | None  # the results JSON has them; the ledger only their number
    n_targets: int | None = None
    robots: list[str] | None = None
    # (step, robot -> (MI part, delta x CGF part)) of the chosen plans, where recorded
    terms: list[tuple[int, dict[str, tuple[float, float]]]] = field(default_factory=list)
    ran: Path | None = None  # the scenario the run was made with (`miucb up` keeps it), if any


@dataclass
class Frame:
    step: int
    poses: dict[str, tuple[float, float]]
    p: np.ndarray  # P(target) per cell after the step's readings were fused
    confirmed: dict[int, tuple[str, int]]  # cell -> (robot, step), credited so far


# ---- reading the run ---------------------------------------------------------------------------

def load_run(path: str | Path) -> Run:
    """A run from its ledger or results JSON, or from the output directory of `miucb up` that
    holds them (its ledger, else its results), with the scenario kept beside them."""
    p = Path(path)
    if p.is_dir():
        found = [p / n for n in ("ledger.sqlite", "results.json") if (p / n).is_file()]
        if not found:
            raise PlotError(f"{p}: a directory without ledger.sqlite or results.json")
        p = found[0]
    if not p.is_file():
        raise PlotError(f"{p}: no such file")
    run = _load(p)
    if (p.parent / RAN).is_file():
        run.ran = p.parent / RAN
    return run


def _load(p: Path) -> Run:
    with open(p, "rb") as f:
        head = f.read(16)
    if head.startswith(b"SQLite format 3"):
        return _load_ledger(p)
    try:
        data = json.loads(p.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise PlotError(f"{p}: neither an SQLite ledger nor a results JSON ({e})") from None
    return _load_results(p, data)


def _load_results(p: Path, d: object) -> Run:
    if not isinstance(d, dict) or not all(k in d for k in ("scenario", "seed", "history")):
        raise PlotError(f"{p}: not a results JSON (needs scenario, seed and history)")
    try:
        steps = [(0, {})]  # the start look: poses are the scenario's starts
        for h in d["history"]:
            steps.append((int(h["step"]), {r: (float(x), float(y))
                                           for r, (x, y) in h["poses"].items()}))
        return Run("results", str(d["scenario"]), int(d["seed"]), steps,
                   list(d.get("confirmations", [])),
                   [int(c) for c in d["target_cells"]] if "target_cells" in d else None,
                   len(d["target_cells"]) if "target_cells" in d else None,
                   terms=history_terms(d["history"]))
    except (KeyError, TypeError, ValueError) as e:
        raise PlotError(f"{p}: malformed history ({type(e).__name__}: {e})") from None


def _load_ledger(p: Path) -> Run:
    try:
        db = sqlite3.connect(f"file:{p}?mode=ro", uri=True)
        try:
            meta = {k: json.loads(v) for k, v in db.execute("SELECT key, value FROM meta")}
            cols = {r[1] for r in db.execute("PRAGMA table_info(steps)")}
            terms = ", mi, cgf" if {"mi", "cgf"} <= cols else ", NULL, NULL"  # older ledgers
            rows = db.execute(f"SELECT step, robot, x, y{terms} FROM steps "
                              "ORDER BY step").fetchall()
            conf = db.execute("SELECT cell, robot, step FROM confirmations "
                              "ORDER BY step, cell").fetchall()
        finally:
            db.close()
    except sqlite3.Error as e:
        raise PlotError(f"{p}: not a mission ledger ({e})") from None
    if "scenario" not in meta or "seed" not in meta:
        raise PlotError(f"{p}: the ledger's meta table has no scenario name or seed")
    by_step: dict[int, dict[str, tuple[float, float]]] = {}
    chosen: dict[int, dict[str, tuple[float, float]]] = {}
    for step, robot, x, y, mi, cgf in rows:
        by_step.setdefault(int(step), {})[str(robot)] = (float(x), float(y))
        if int(step) > 0:
            t = chosen.setdefault(int(step), {})
            if mi is not None and cgf is not None:
                t[str(robot)] = (float(mi), float(cgf))
    if not by_step:
        raise PlotError(f"{p}: the ledger holds no step yet")
    return Run("ledger", str(meta["scenario"]), int(meta["seed"]), sorted(by_step.items()),
               [{"cell": c, "robot": r, "step": s} for c, r, s in conf], None,
               meta.get("targets"), meta.get("robots"), terms=sorted(chosen.items()))


def find_scenario(run: Run, team: str | None) -> Scenario:
    """The scenario from `team`, else the one the run kept (`miucb up`'s scenario.json), else
    the shipped team of the run's scenario name."""
    from deploy.teamfile import find_team_file
    from miucb_world.kernel.scenario import ScenarioError, load_team_file

    if team is None and run.ran is not None:
        try:
            return Scenario.model_validate_json(run.ran.read_text())
        except (OSError, ValueError) as e:
            raise PlotError(f"{run.ran}: not the scenario of a run ({e}); pass --team FILE"
                            ) from None
    try:
        path = find_team_file(team or run.scenario)
        scenario, _ = load_team_file(path)
    except ScenarioError as e:
        if team:
            raise PlotError(str(e)) from None
        raise PlotError(f"no shipped team file for scenario {run.scenario!r}: pass --team FILE "
                        f"({e})") from None
    return scenario


# ---- replaying the belief ----------------------------------------------------------------------

def replay(scenario: Scenario, run: Run) -> tuple[list[Frame], Belief, World]:
    """Regenerate every reading of the run and fuse them; one frame per step, and the final
    belief. Raises PlotError if the replay does not reproduce the run."""
    world = World(scenario, run.seed)
    ids = [r.id for r in scenario.robots]
    if run.robots is not None and list(run.robots) != ids:
        raise PlotError(f"the run's robots {run.robots} are not the team file's {ids}")
    if run.targets is not None and sorted(run.targets) != world.targets.tolist():
        raise PlotError("the team file and seed place other targets than the run's: wrong team "
                        "file?")
    if run.n_targets is not None and run.n_targets != len(world.targets):
        raise PlotError(f"the run had {run.n_targets} targets, the team file places "
                        f"{len(world.targets)}")
    unknown = {r for _, poses in run.steps for r in poses} - set(ids)
    if unknown:
        raise PlotError(f"the run has robots the team file does not: {sorted(unknown)}")
    belief = team_belief(scenario, world.grid)
    share_empty = scenario.mission.task_reports_empty
    credited = sorted(run.confirmations, key=lambda c: (c["step"], c["cell"]))
    frames: list[Frame] = []
    poses_now = {r.id: (float(r.start[0]), float(r.start[1])) for r in scenario.robots}
    for step, poses in run.steps:
        if step == 0 and not poses:
            poses = dict(poses_now)
        for r in ids:  # the team's order; the belief does not depend on it anyway
            if r not in poses:
                continue  # did not act in this step (late, or gone)
            world.robots[r].pose = poses[r]
            belief.fuse(reading_from(world.sense(r, step), share_empty))
            poses_now[r] = poses[r]
        confirmed = {int(c["cell"]): (str(c["robot"]), int(c["step"]))
                     for c in credited if c["step"] <= step}
        frames.append(Frame(step, dict(poses_now), belief.p.copy(), confirmed))
    replayed = set(np.flatnonzero(belief.confirmed).tolist())
    recorded = {int(c["cell"]) for c in run.confirmations}
    if replayed != recorded:
        raise PlotError(f"the replay confirms cells {sorted(replayed)}, the run {sorted(recorded)}:"
                        f" the team file or seed is not the run's")
    return frames, belief, world


# ---- drawing -----------------------------------------------------------------------------------

def key_columns(scenario: Scenario) -> int:
    """Columns of the key: its entries are target, confirmed, a robot each, and the task
    radius if any robot has a task sensor."""
    entries = 2 + len(scenario.robots) + any(r.is_task for r in scenario.robots)
    return entries if entries <= KEY_COLUMNS + 1 else KEY_COLUMNS


def key_rows(scenario: Scenario) -> int:
    entries = 2 + len(scenario.robots) + any(r.is_task for r in scenario.robots)
    return -(-entries // key_columns(scenario))


def figure_inches(scenario: Scenario) -> tuple[float, float]:
    """(width, height): the map, its colour bar, and the key's rows below."""
    return WIDTH, _MAP_TOP + _MAP_H + _MAP_BELOW + _KEY_ROW * key_rows(scenario) + _KEY_PAD


# the layout in inches, from the top: title, the map (square, 5 in), its x axis, the key
_MAP_TOP, _MAP_H, _MAP_BELOW, _KEY_ROW, _KEY_PAD = 0.45, 5.05, 0.5, 0.22, 0.12


class Figure:
    """One matplotlib figure whose artists are updated per frame (for the GIF)."""

    def __init__(self, scenario: Scenario, world: World, run: Run, frames: list[Frame]):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.colors import ListedColormap
        from matplotlib.patches import Circle

        self.scenario, self.world, self.run, self.frames = scenario, world, run, frames
        grid = world.grid
        self.grid = grid
        from matplotlib import patheffects
        from matplotlib.lines import Line2D

        w, h = figure_inches(scenario)
        self.fig = fig = plt.figure(figsize=(w, h), dpi=DPI)
        bottom = (h - _MAP_TOP - _MAP_H) / h
        self.ax = ax = fig.add_axes((0.09, bottom, 0.71, _MAP_H / h))
        cax = fig.add_axes((0.86, bottom, 0.03, _MAP_H / h))
        ext = (0, grid.nx * grid.cell, 0, grid.ny * grid.cell)
        cmap, self.norm = belief_colors()
        self.image = ax.imshow(self._grid_of(frames[0].p), origin="lower", extent=ext,
                               cmap=cmap, norm=self.norm, interpolation="nearest")
        blocked = np.ma.masked_where(~grid.blocked, np.ones(grid.blocked.shape))
        ax.imshow(blocked, origin="lower", extent=ext, cmap=ListedColormap(["black"]),
                  interpolation="nearest", vmin=0, vmax=1)
        cb = fig.colorbar(self.image, cax=cax)
        cb.set_label("P(target)")
        cb.set_ticks([0, 0.01, 0.05, 0.2, 0.5, 1])
        cb.set_ticklabels(["0", ".01", ".05", ".2", ".5", "1"])
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        # targets
        cells = world.targets.tolist()
        xy = grid.centres[cells] if cells else np.zeros((0, 2))
        self.targets = ax.scatter(xy[:, 0], xy[:, 1], s=60, c="yellow", edgecolors="black",
                                  linewidths=0.8, zorder=9, label="target")
        self.stars = ax.scatter([], [], s=220, marker="*", c="yellow", edgecolors="black",
                                linewidths=0.9, zorder=10, label="confirmed")
        self.target_cells = cells
        self.labels = []
        self.outline = [patheffects.withStroke(linewidth=2, foreground="black")]  # on any cell
        # robots
        self.colors = robot_colors(scenario)
        self.tracks, self.heads, self.circles = {}, {}, {}
        key = [self.targets, self.stars]
        for r in scenario.robots:
            col, marker = self.colors[r.id], ROLE_MARKERS[role_class(r)]
            (self.tracks[r.id],) = ax.plot([], [], "-", color=col, lw=1.8, zorder=7)
            (self.heads[r.id],) = ax.plot([], [], marker, color=col, ms=7, mec="black",
                                          mew=0.8, zorder=8)
            key.append(Line2D([], [], color=col, lw=1.8, marker=marker, ms=7, mec="black",
                              mew=0.8, label=f"{r.id} ({'+'.join(r.roles)})"))
            s = scenario.sensor_of(r, "task")
            if r.is_task and isinstance(s, TaskSensor):
                circ = Circle((0, 0), s.radius, fill=False, ec=col, lw=1.5, ls="--", zorder=7)
                ax.add_patch(circ)
                self.circles[r.id] = circ
        if any(r.is_task for r in scenario.robots):
            key.append(Line2D([], [], color="#555555", lw=1.5, ls="--",
                              label="task sensor radius"))
        # the key in a panel below the map and its x axis, never over the data
        self.legend = fig.legend(handles=key, loc="lower center",
                                 bbox_to_anchor=(0.5, _KEY_PAD / 2 / h), ncol=key_columns(scenario),
                                 fontsize=8, frameon=False, borderaxespad=0)
        self.title = ax.set_title("")

    def _grid_of(self, p: np.ndarray) -> np.ndarray:
        return np.asarray(p).reshape(self.grid.ny, self.grid.nx)

    def show(self, k: int) -> None:
        f = self.frames[k]
        self.image.set_data(self._grid_of(f.p))
        for rid, track in self.tracks.items():
            pts = [fr.poses[rid] for fr in self.frames[:k + 1] if rid in fr.poses]
            if pts:
                xs, ys = zip(*pts, strict=True)
                track.set_data(xs, ys)
                self.heads[rid].set_data([xs[-1]], [ys[-1]])
                if rid in self.circles:
                    self.circles[rid].set_center((xs[-1], ys[-1]))
        conf = [c for c in self.target_cells if c in f.confirmed]
        xy = self.grid.centres[conf] if conf else np.zeros((0, 2))
        self.stars.set_offsets(xy)
        for t in self.labels:
            t.remove()
        self.labels = [self._label(c, f.confirmed[c]) for c in conf]
        last = self.frames[-1].step
        self.title.set_text(f"{self.scenario.name}, seed {self.run.seed}: step {f.step}/{last}, "
                            f"{len(f.confirmed)}/{len(self.target_cells)} targets confirmed")

    def _label(self, c: int, who: tuple):
        """"robot@step" beside a confirmed target: to its left near the map's right edge and
        below it near the top (where it would be drawn off the map)."""
        g = self.grid
        (x, y), w, h = g.centres[c], g.nx * g.cell, g.ny * g.cell
        left, low = x > 0.85 * w, y > 0.95 * h
        return self.ax.annotate(f"{who[0]}@{who[1]}", (x, y),
                                xytext=(-6 if left else 6, -6 if low else 6),
                                textcoords="offset points", fontsize=7, color="yellow",
                                ha="right" if left else "left", va="top" if low else "bottom",
                                zorder=11, path_effects=self.outline)

    def save_png(self, path: str, k: int) -> None:
        self.show(k)
        self.fig.savefig(path, dpi=DPI)

    def save_gif(self, path: str) -> None:
        from matplotlib.animation import PillowWriter

        writer = PillowWriter(fps=GIF_FPS)
        with writer.saving(self.fig, path, dpi=DPI):
            for k in range(len(self.frames)):
                self.show(k)
                writer.grab_frame()

    def close(self) -> None:
        import matplotlib.pyplot as plt

        plt.close(self.fig)


def frame_index(frames: list[Frame], step: int | None) -> int:
    if step is None:
        return len(frames) - 1
    for k, f in enumerate(frames):
        if f.step == step:
            return k
    raise PlotError(f"step {step} is not in the run (steps {frames[0].step}..{frames[-1].step})")


def plot(path: str, team: str | None = None, png: str | None = None, gif: str | None = None,
         step: int | None = None, terms: str | None = None) -> dict:
    """Read, replay, draw (`terms`: also the chosen plans' two MI-UCB terms over the mission,
    deploy/plot/terms.py). Returns what was written and the final belief (for callers/tests)."""
    run = load_run(path)
    scenario = find_scenario(run, team)
    frames, belief, world = replay(scenario, run)
    k = frame_index(frames, step)
    if terms:
        if not any(t for _, t in run.terms):
            raise PlotError(f"{path}: the run recorded no plan terms (a run of robots that do "
                            "not plan, or made before the terms were recorded)")
        draw_terms(terms, [(f"{scenario.name}, seed {run.seed}: the chosen plans' terms",
                            scenario, run.terms)])
    fig = Figure(scenario, world, run, frames)
    try:
        if png:
            fig.save_png(png, k)
        if gif:
            fig.save_gif(gif)
    finally:
        fig.close()
    return {"run": run, "frames": frames, "belief": belief, "step": frames[k].step,
            "png": png, "gif": gif, "terms": terms}


def run_of_record(scenario: Scenario, seed: int, result: dict) -> Run:
    """A Run from an experiment record's in-process result (history and confirmations)."""
    steps = [(0, {})] + [(int(h["step"]), {r: (float(x), float(y))
                                           for r, (x, y) in h["poses"].items()})
                         for h in result["history"]]
    return Run("results", scenario.name, seed, steps, list(result["confirmations"]), None,
               terms=history_terms(result["history"]))


def side_by_side(path: str | Path, panels: list[tuple[str, Scenario, Run]]) -> Path:
    """Missions drawn next to each other at their last step (the paper's figures 3c and 3d:
    the same seed under each method), each panel titled with its label."""
    import tempfile

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    images = []
    with tempfile.TemporaryDirectory(prefix="miucb-plot-") as tmp:
        for k, (label, scenario, run) in enumerate(panels):
            frames, _, world = replay(scenario, run)
            fig = Figure(scenario, world, run, frames)
            try:
                fig.show(len(frames) - 1)
                fig.title.set_text(f"{label}: {fig.title.get_text()}")
                fig.title.set_fontsize(8)
                png = Path(tmp) / f"{k}.png"
                fig.fig.savefig(png, dpi=DPI)
            finally:
                fig.close()
            images.append(plt.imread(png))
    h = max(img.shape[0] for img in images) / DPI  # panels of one team: one height
    fig, axes = plt.subplots(1, len(images), figsize=(sum(img.shape[1] for img in images) / DPI,
                                                      h))
    for ax, img in zip(np.atleast_1d(axes), images, strict=True):
        ax.imshow(img)
        ax.axis("off")
    fig.subplots_adjust(left=0, right=1, bottom=0, top=1, wspace=0)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return Path(path)
