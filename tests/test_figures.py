"""The pictures can be read: no key (legend) over the data in `miucb plot`'s map or in an
experiment's figures, robots told apart by colour, and the fraction over time as one panel per
method. Checked on the drawn artists' extents, not on pixels."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from matplotlib.colors import to_rgb

from deploy.experiment.figures import (
    box_figure,
    improvement_figure,
    over_time_figure,
    vs_value_figure,
)
from deploy.experiment.registry import Configuration, Experiment
from deploy.plot.mission import Figure, Run, figure_inches, replay
from deploy.plot.style import PALETTE, robot_colors
from miucb_world.kernel.scenario import load_scenario

from .conftest import TEAMS, small_scenario

SHIPPED = sorted(p.stem for p in TEAMS.glob("*.yaml"))
LEAST_HUE = 30.0  # degrees between two colours' hues (CIELAB), both of them chromatic
LEAST_DELTA_E = 30.0  # CIE76 distance when one is grey or white (about 2.3 is just noticeable)


def lab(colour: str) -> np.ndarray:
    """sRGB (D65) to CIELAB."""
    c = np.array(to_rgb(colour))
    c = np.where(c > 0.04045, ((c + 0.055) / 1.055) ** 2.4, c / 12.92)
    xyz = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722],
                    [0.0193, 0.1192, 0.9505]]) @ c / np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > 0.008856, np.cbrt(xyz), 7.787 * xyz + 16 / 116)
    return np.array([116 * f[1] - 16, 500 * (f[0] - f[1]), 200 * (f[1] - f[2])])


def apart(ca: str, cb: str) -> bool:
    """Told apart at a glance: hues far enough from each other, or (grey, white) lightness.
    Shades of one hue (the greens #3cdc4a and #00b37a, 20 degrees apart) are not."""
    la, lb = lab(ca), lab(cb)
    if min(np.hypot(la[1], la[2]), np.hypot(lb[1], lb[2])) >= 20:  # both chromatic
        ha, hb = (np.degrees(np.arctan2(c[2], c[1])) for c in (la, lb))
        return abs((ha - hb + 180) % 360 - 180) >= LEAST_HUE
    return float(np.linalg.norm(la - lb)) >= LEAST_DELTA_E


def assert_apart(colours: dict[str, str]) -> None:
    for (a, ca), (b, cb) in itertools.combinations(colours.items(), 2):
        assert apart(ca, cb), f"{a} {ca} and {b} {cb} cannot be told apart"


def team(roles: list[list[str]]):
    return small_scenario(robots=[{"id": f"r{k + 1}", "roles": rs, "start": [0.5 + k, 0.5]}
                                  for k, rs in enumerate(roles)])


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_teams_robots_have_colours_far_apart(name):
    sc = load_scenario(TEAMS / f"{name}.yaml")
    colours = robot_colors(sc)
    assert len(set(colours.values())) == len(sc.robots)
    assert_apart(colours)


def test_same_role_robots_differ_and_the_paper_colours_come_first():
    both, task, scout = ["scout", "task"], ["task"], ["scout"]
    for roles in ([both] * 4, [task] * 4, [scout] * 3, [both, task] * 4, [scout, both, task] * 3):
        colours = robot_colors(team(roles))
        assert len(set(colours.values())) == len(roles), roles
        assert_apart(colours)
    c = robot_colors(team([task, both, scout, both]))
    assert (c["r1"], c["r2"], c["r3"]) == ("#3cdc4a", "#e8372c", "#ffffff")  # green, red, white
    assert c["r4"] not in (c["r1"], c["r2"], c["r3"])
    # the palette is apart from itself, and a larger team than it repeats its colours
    assert_apart({c: c for c in PALETTE})
    assert not apart("#3cdc4a", "#00b37a") and not apart("#e8372c", "#ff8c1a")  # the old shades
    assert len(set(robot_colors(team([task] * (len(PALETTE) + 2))).values())) == len(PALETTE)


def test_a_robot_named_after_a_colour_has_it_whatever_its_role():
    """demo-station's drones are red, orange, green and cyan; the composition study makes
    orange task-only, whose role class would give it green."""
    base = load_scenario(TEAMS / "demo-station.yaml")
    robots = [r.model_dump(mode="json") for r in base.robots]
    robots[1]["roles"], robots[1]["scout_sensor"] = ["task"], None  # orange task-only
    sc = base.with_overrides(robots=robots)
    assert [r.id for r in sc.robots if not r.is_scout] == ["orange", "green", "cyan"]
    assert robot_colors(sc) == {"red": "#e8372c", "orange": "#ff9f1c", "green": "#3cdc4a",
                                "cyan": "#22d3ee"}
    # a robot not named after one takes its role's first colour the named ones left free:
    # task-only's first, green, is the robot green's, so cyan
    robots[3]["id"] = "r4"
    assert robot_colors(base.with_overrides(robots=robots))["r4"] == "#22d3ee"


def _extent(artist, renderer):
    return artist.get_window_extent(renderer)


def assert_keys_outside(fig) -> int:
    """Every legend of `fig` lies inside the figure and off every axes (the data areas and
    the colour bar); the number of legends."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    legends = list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend()]
    page = fig.bbox
    for leg in legends:
        box = _extent(leg, r)
        assert page.x0 <= box.x0 and box.x1 <= page.x1 and page.y0 <= box.y0 and \
            box.y1 <= page.y1, (box, page)
        for ax in fig.axes:
            assert not box.overlaps(_extent(ax, r)), (box, _extent(ax, r))
    return len(legends)


@pytest.mark.parametrize("name", SHIPPED)
def test_the_map_key_is_below_the_map(name):
    import matplotlib.pyplot as plt

    run = Run("results", name, 1, [(0, {})], [], None)
    sc = load_scenario(TEAMS / f"{name}.yaml")
    frames, _, world = replay(sc, run)
    fig = Figure(sc, world, run, frames)
    try:
        fig.show(0)
        assert assert_keys_outside(fig.fig) == 1
        labels = [t.get_text() for t in fig.legend.get_texts()]
        assert labels[:2] == ["target", "confirmed"]
        assert [f"{r.id} ({'+'.join(r.roles)})" for r in sc.robots] == labels[2:2 + len(sc.robots)]
        r = fig.fig.canvas.get_renderer()
        assert _extent(fig.legend, r).y1 < _extent(fig.ax, r).y0  # below it, not beside
        assert tuple(fig.fig.get_size_inches()) == pytest.approx(figure_inches(sc))
    finally:
        fig.close()
        plt.close("all")


EXP = Experiment("t", "paper-two-robots", "two sizes", (Configuration("one", value=1.0),
                                                        Configuration("two", value=2.0)),
                 methods=("mi_ucb", "expectimax"), figures=("box", "vs_value", "improvement"),
                 x_label="size")


def _summary(methods: list[str]) -> dict:
    per = {m: {"n": 3, "mean": 0.5 + 0.1 * k, "mean_ci": [0.3 + 0.1 * k, 0.7 + 0.1 * k]}
           for k, m in enumerate(methods)}
    return {"methods": methods, "configs": {c.name: {"methods": per} for c in EXP.configurations}}


def test_experiment_figures_keep_their_keys_off_the_data():
    import matplotlib.pyplot as plt

    summary = _summary(["mi_ucb", "expectimax"])
    # data reaching every corner of the axes, where a key inside would have to cover some
    figs = [box_figure(EXP, summary, lambda cfg, m: [0.0, 0.0, 0.5, 1.0, 1.0]),
            vs_value_figure(EXP, summary),
            improvement_figure(EXP, [{"value": 1.0, "rel_improvement_median": 0.5,
                                      "rel_improvement_mean": -0.5},
                                     {"value": 2.0, "rel_improvement_median": -0.5,
                                      "rel_improvement_mean": 0.5}])]
    try:
        for fig in figs:
            assert assert_keys_outside(fig) == 1
            assert len(fig.legends[0].get_texts()) == 2
    finally:
        for fig in figs:
            plt.close(fig)


def test_fraction_over_time_is_a_panel_per_method_with_one_band_each():
    import matplotlib.pyplot as plt

    methods = ["mi_ucb", "expectimax", "info", "lawnmower", "random"]
    steps = 6
    over = {"two-robots": {m: {"median": list(np.linspace(0, 1 - 0.1 * k, steps)),
                               "q25": [0.0] * steps, "q75": [1.0] * steps}
                           for k, m in enumerate(methods)}}
    fig = over_time_figure(EXP, over, methods, 100)
    try:
        assert assert_keys_outside(fig) == 0  # no key: each panel is titled with its method
        assert [ax.get_title() for ax in fig.axes] == methods
        for ax, m in zip(fig.axes, methods, strict=True):
            assert len(ax.collections) == 1  # its own IQR band only: none lies on another
            assert len(ax.lines) == len(methods)  # its median and, in grey, the others'
            own = [ln for ln in ax.lines if ln.get_linewidth() == 2]
            assert len(own) == 1 and list(own[0].get_ydata()) == over["two-robots"][m]["median"]
    finally:
        plt.close(fig)


def test_redraw_draws_a_stored_experiment_again_running_nothing(tmp_path, capsys):
    import shutil

    from deploy.experiment.redraw import main

    from .conftest import ROOT

    out = tmp_path / "sweep-delta"
    shutil.copytree(ROOT / "docs" / "results" / "sweep-delta", out)
    for f in out.glob("fig_*.png"):
        f.unlink()
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert main([str(out)]) == 0
    assert sorted(p.name for p in out.glob("fig_*.png")) == ["fig_box.png", "fig_vs_value.png"]
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.suffix != ".png"} == before
    assert capsys.readouterr().out.count("wrote ") == 2
    (out / "runs.jsonl").unlink()
    assert main([str(out)]) == 2
    assert capsys.readouterr().err.strip().endswith("runs.jsonl: no such file")
