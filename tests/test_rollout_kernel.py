"""The compiled rollout scorer against numpy's formulas (objectives.py, what the reference
planner `DecMCTS` scores with) in the planner's hot path (and, where a team objective exists,
against the dense brute force): the same difference rewards for random own plans, teammates,
beliefs, windows and objectives."""

from __future__ import annotations

import math

import numpy as np
import pytest

from miucb_agent import objectives as ob
from miucb_agent.decmcts import DecMCTS
from miucb_agent.decmcts_scored import KernelScoredDecMCTS
from miucb_agent.rollout_kernel import RolloutScorer, packed
from miucb_world.kernel.geometry import Footprints, GridMap
from miucb_world.kernel.scenario import ScoutSensor, TaskSensor, load_scenario

from .conftest import TEAMS
from .test_bruteforce import random_belief, random_obstacle_grid


def _window(g: GridMap, rng) -> tuple[np.ndarray, np.ndarray]:
    """A random rectangle of cells (or the whole grid) and its grid -> window index map."""
    if rng.random() < 0.3:
        window = np.arange(g.n)
    else:
        i0, j0 = rng.integers(0, g.nx // 2, 2)
        ii, jj = np.meshgrid(np.arange(i0, g.nx), np.arange(j0, g.ny))
        window = (jj * g.nx + ii).ravel()
    g2l = np.full(g.n, -1, dtype=np.int64)
    g2l[window] = np.arange(len(window))
    return window, g2l


@pytest.mark.parametrize("kind", ["mi_ucb", "expectimax", "info", "mi_ucb_exact"])
def test_compiled_scorer_equals_the_pure_path_and_the_dense_objective(kind):
    rng = np.random.default_rng({"mi_ucb": 1, "expectimax": 2, "info": 3,
                                 "mi_ucb_exact": 4}[kind])
    counts = kind == "mi_ucb_exact"  # footprints with the scout looks' seen-count pmf
    looks = 10  # the longest own plan below: fields are packed for it
    g = random_obstacle_grid(rng, size=14)
    ss = ScoutSensor(kind="scout", range=4.0, visibility=[(0, 0.95), (2, 0.6), (4, 0.2)],
                     line_of_sight=True, p_detect=0.8, p_false=0.1)
    ts = TaskSensor(kind="task", radius=1.5, p_visible=1.0, line_of_sight=True)
    sfp, tfp = Footprints(g, ss), Footprints(g, ts)
    kinds = [(sfp, None), (None, tfp), (sfp, tfp)]
    free = np.flatnonzero(~g.blocked_flat)
    checked = nonzero = 0
    for trial in range(40):
        b = random_belief(g, rng)
        window, g2l = _window(g, rng)
        values = ob.CellValues.from_belief(b, kind, float(rng.uniform(0.05, 1.0))).restrict(
            window)
        others = [ob.plan_footprint(rng.choice(free, int(rng.integers(1, 9))).tolist(),
                                    *kinds[int(rng.integers(3))], g.n, counts)
                  for _ in range(int(rng.integers(0, 4)))]
        local = [ob.localize(f, g2l) for f in others]
        a = ob.TeamField(values, local)
        mean = ob.TeamField(values, local[:1])  # another field, as the planner's mean field
        for s, t in kinds:  # own robot: scout only, task only, both
            scorer = RolloutScorer(g.n, s, t)  # empty: every cell is filled on first use
            scorer.set_window(window, g2l)
            scorer.set_values(values)
            cells = rng.choice(free, int(rng.integers(1, 9))).tolist()
            if trial % 4 == 0:
                cells += cells[:2]  # poses visited twice
            sw = None if s is None else ob.WindowFootprints(s, g2l)
            tw = None if t is None else ob.WindowFootprints(t, g2l)
            own = ob.plan_footprint(cells, sw, tw, len(window), counts)
            pure = ob.differences(a, mean, own)
            fa, fm = packed(a, looks), packed(mean, looks)
            fast = scorer.differences(cells, fa, fm)
            again = scorer.differences(cells, fa, fm)  # footprints now held
            assert fast == again
            for x, y in zip(fast, pure, strict=True):
                assert math.isclose(x, y, rel_tol=1e-12, abs_tol=1e-15), (trial, s, t, fast,
                                                                            pure)
            if kind != "info" and len(window) == g.n:  # the brute force, on the whole grid
                plans = [(cells, s, t)]
                dense = (ob.dense_team_objective(values, plans)
                         - ob.dense_team_objective(values, []))
                alone = scorer.differences(cells, packed(ob.TeamField(values, []), looks),
                                           fm)[0]
                assert math.isclose(alone, dense, rel_tol=1e-9, abs_tol=1e-12)
            checked += 1
            nonzero += abs(pure[0]) > 1e-6
    assert checked == 120 and nonzero > 60  # the comparison is not between zeros


@pytest.mark.parametrize("kind", ["mi_ucb", "mi_ucb_exact"])
def test_compiled_planner_is_deterministic_and_its_values_are_the_pure_ones(kind):
    sc = load_scenario(TEAMS / "paper-two-robots.yaml").with_overrides(
        mission={"objective": kind})
    plans = []
    for _ in range(2):
        p = KernelScoredDecMCTS(sc, sc.robots[0].id, seed=3)
        b = random_belief(p.grid, np.random.default_rng(0), p_detect=0.9, p_false=0.03)
        p.set_values(ob.CellValues.from_belief(b, kind, 1.0))
        p.iterate(300)
        a = p.best_action()
        p.advance(a, p.motion.apply(p.root_pose, a), 1)
        p.iterate(300)
        plans.append(p.plan())
        # every best completion the kernel scored (after a move: a new window) is worth what
        # the pure path gives it against the teammates' mean field
        assert len(p._top) == p.params.top_n
        for value, _, seq in p._top:
            poses = p.motion.rollout_poses(p.root_pose, seq)
            own = p._own([p.grid.cell_of(x) for x in poses])
            assert math.isclose(p._mean_field.difference(own), value, rel_tol=1e-12,
                                abs_tol=1e-15)
        # and each of X against sampled teammate plans: what the reference (numpy) planner
        # gives the same plan against the same draw
        for x in p.X:
            cells = [p.grid.cell_of(c) for c in p.motion.rollout_poses(p.root_pose, x)]
            for _ in range(5):
                combo = p.sample_teammates()
                pure = DecMCTS._build_field(p, combo).difference(p.footprint(cells))
                assert math.isclose(p.plan_value(cells, combo), pure, rel_tol=1e-12,
                                    abs_tol=1e-15)
    assert plans[0] == plans[1]  # same seed, same plan


def test_compiled_planners_teammate_fields_are_the_pure_ones_bit_for_bit():
    # the compiled path builds a sampled teammate field from dense per-plan rows; the pure path
    # builds a TeamField from sparse footprints: the same additions in the same order
    from deploy.bench.scenarios import scaling_scenario
    from deploy.bench.speed import warmed

    sc = scaling_scenario(40, 4, 8)
    agents, _ = warmed(sc)
    pl = agents[0].planner
    assert isinstance(pl, KernelScoredDecMCTS)
    checked = 0
    for _ in range(20):
        combo = pl._sample_combo()
        fast = pl._packed_field(combo).packed
        pure = packed(DecMCTS._build_field(pl, combo))  # the reference's TeamField
        assert np.array_equal(fast, pure)
        checked += int(np.any(fast[0] != pl._local_values.info))  # a teammate changes it
    assert checked >= 10


WARMED = """
from miucb_agent import core, kernels
from miucb_world.kernel.scenario import load_scenario

sc = load_scenario({team!r}).with_overrides(mission={{"objective": {kind!r}}})
core.warm_up(sc, {robot!r})
q_update = kernels.score_exact if {kind!r} == "mi_ucb_exact" else kernels.score_lazy_many
kernels = (kernels.grow, q_update, kernels.union, kernels.draw_combos, kernels.score_lazy,
           kernels.score_exact, kernels.score)
warmed = [list(k.signatures) for k in kernels]
a = core.AgentCore(sc, {robot!r}, 1)
b = core.AgentCore(sc, "green" if {robot!r} == "red" else "red", 1)
b.think(100)
a.on_plan(b.plan())  # a teammate's plan of several poses: its footprint unions
a.think(300)
print(len(warmed[0]), len(warmed[1]), len(warmed[2]), len(warmed[3]), len(warmed[-1]),
      all(k.signatures == w for k, w in zip(kernels, warmed)))
"""


@pytest.mark.parametrize("kind, robot", [("mi_ucb", "red"), ("mi_ucb", "green"),
                                         ("expectimax", "red"), ("mi_ucb_exact", "red")])
def test_the_warm_up_loads_the_kernels_the_planner_then_calls(kind, robot):
    """An agent process loads its planner's kernels in a thread at its start (core.warm_up):
    only worth it if their arguments have the types the planner's calls have, so that the
    first step finds them loaded, not others to compile. In a fresh process (this one's
    kernels hold whatever other tests loaded): the walk and the scorer the q update calls are
    loaded once (the dense one, which only the Python walk calls, not at all), and planning a
    step after loads nothing more."""
    import subprocess
    import sys

    code = WARMED.format(kind=kind, robot=robot, team=str(TEAMS / "paper-two-robots.yaml"))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, cwd=TEAMS.parents[1])
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["1", "1", "1", "1", "0", "True"], out.stdout
