"""Brute-force checks of the belief and objective formulas (docs/architecture.md, "The
planning model").

Every expected value here is computed from the definitions by enumerating all environments
E in {0,1}^cells and every sensing outcome (visibility bits, scout readings) with
itertools.product, on grids of 2x2 to 3x3 cells. Visibility probabilities are recomputed from the
sensor description with plain Python geometry, not taken from the library's footprints, except in
the fast-vs-dense difference-reward test (e), whose reference is the library's own dense path.
"""

from __future__ import annotations

import itertools
import math
from types import SimpleNamespace

import numpy as np
import pytest

from miucb_agent import objectives as ob
from miucb_agent.belief import Belief, Reading
from miucb_world.kernel.geometry import Footprints, GridMap
from miucb_world.kernel.scenario import MapSpec, ScoutSensor, TaskSensor

EMPTY = np.zeros(0, dtype=np.int64)


# ----------------------------------------------------------------------------- helpers

def scout_sensor(p_detect: float = 0.8, p_false: float = 0.1, **kw) -> ScoutSensor:
    args = dict(kind="scout", range=2.0, visibility=[(0.0, 0.9), (2.0, 0.4)],
                line_of_sight=False, p_detect=p_detect, p_false=p_false)
    args.update(kw)
    return ScoutSensor(**args)


def task_sensor(radius: float = 1.0, p_visible: float = 0.7, **kw) -> TaskSensor:
    return TaskSensor(kind="task", radius=radius, p_visible=p_visible,
                      line_of_sight=kw.get("line_of_sight", False))


def grid(nx: int, ny: int) -> GridMap:
    return GridMap(MapSpec(size=(nx, ny), cell=1.0))


def my_interp(d: float, points: list[tuple[float, float]]) -> float:
    """Piecewise-linear interpolation through (distance, probability) points, flat outside."""
    if d <= points[0][0]:
        return points[0][1]
    for (d0, p0), (d1, p1) in itertools.pairwise(points):
        if d0 <= d <= d1:
            return p0 + (p1 - p0) * (d - d0) / (d1 - d0) if d1 > d0 else p1
    return points[-1][1]


def my_visibility(nx: int, ny: int, c: int, sensor, blocked=None) -> list[float]:
    """P(visible) of every cell for a sensor standing in cell c, from the sensor's definition
    (no line of sight; blocked cells are never seen)."""
    ci, cj = c % nx, c // nx
    out = []
    for k in range(nx * ny):
        i, j = k % nx, k // nx
        d = math.hypot(i - ci, j - cj)
        if blocked is not None and blocked[k]:
            out.append(0.0)
        elif isinstance(sensor, ScoutSensor):
            out.append(my_interp(d, sensor.visibility) if d <= sensor.range + 1e-9 else 0.0)
        else:
            out.append(sensor.p_visible if d <= sensor.radius + 1e-9 else 0.0)
    return out


def env_prob(e: tuple[int, ...], p) -> float:
    """P(E = e) under independent Bernoulli(p) cells."""
    out = 1.0
    for bit, q in zip(e, p, strict=True):
        out *= q if bit else 1.0 - q
    return out


def lik_y(y: int, e: int, p_detect: float, p_false: float) -> float:
    """Confusion matrix P(y | E)."""
    p1 = p_detect if e else p_false
    return p1 if y else 1.0 - p1


def fake_belief(p, p_detect, p_false, open_p=None):
    p = np.asarray(p, dtype=float)
    return SimpleNamespace(p=p, p_detect=p_detect, p_false=p_false,
                           open_reward=p if open_p is None else np.asarray(open_p, float))


def exact_mi_one_look_plan(p, v, p_detect, p_false) -> float:
    """I(E; o) for o the per-cell observation of a plan with at most one look per cell:
    o_k = 'unseen' with prob 1 - v_k, else the scout reading y_k. Enumerates every environment
    and every observation vector (3^n of them)."""
    n = len(p)
    envs = list(itertools.product((0, 1), repeat=n))
    pe = [env_prob(e, p) for e in envs]

    def lik(o, e):  # o_k in {0: unseen, 1: seen y=0, 2: seen y=1}
        out = 1.0
        for k in range(n):
            if o[k] == 0:
                out *= 1.0 - v[k]
            else:
                out *= v[k] * lik_y(o[k] - 1, e[k], p_detect, p_false)
        return out

    mi = 0.0
    for o in itertools.product((0, 1, 2), repeat=n):
        ls = [lik(o, e) for e in envs]
        po = sum(pe_ * l_ for pe_, l_ in zip(pe, ls, strict=True))
        for pe_, l_ in zip(pe, ls, strict=True):
            if pe_ * l_ > 0:
                mi += pe_ * l_ * math.log(l_ / po)
    return mi


def exact_reward_stats(p_env, reward_mask, looks) -> tuple[float, float]:
    """(log E exp R, E R) for R = sum_k mask_k E_k [cell k seen by any look], enumerating every
    environment and every visibility outcome of every look (independent Bernoulli per look and
    cell). Only (look, cell) pairs with nonzero visibility get a bit: the others are 0 surely."""
    n = len(p_env)
    bits = [(li, k, look[k]) for li, look in enumerate(looks) for k in range(n) if look[k] > 0]
    q = np.array(list(p_env) + [b[2] for b in bits])
    outcomes = np.array(list(itertools.product((0, 1), repeat=len(q))), dtype=np.int8)
    prob = np.prod(np.where(outcomes == 1, q, 1.0 - q), axis=1)
    env = outcomes[:, :n]
    seen = np.zeros_like(env)
    for col, (_, k, _) in enumerate(bits):
        seen[:, k] |= outcomes[:, n + col]
    r = (env * seen * np.asarray(reward_mask, dtype=np.int8)).sum(axis=1)
    assert math.isclose(prob.sum(), 1.0, rel_tol=1e-12)
    return math.log(float(np.dot(prob, np.exp(r)))), float(np.dot(prob, r))


def exact_posterior(prior, readings, p_detect, p_false) -> np.ndarray:
    """Per-cell P(E=1 | all readings) by enumerating environments and multiplying likelihoods.
    Scout readings use the confusion matrix; a task 'empty' look has likelihood [E=0], a task
    hit [E=1]."""
    n = len(prior)
    post = np.zeros(n)
    z = 0.0
    for e in itertools.product((0, 1), repeat=n):
        w = env_prob(e, prior)
        for r in readings:
            for c, y in zip(r.scout_cells, r.scout_y, strict=True):
                w *= lik_y(int(y), e[c], p_detect, p_false)
            for c in r.task_empty:
                w *= 1.0 - e[c]
            for c in r.task_hits:
                w *= e[c]
        z += w
        post += w * np.array(e)
    return post / z


def scout_reading(sender, seq, cells, ys):
    return Reading(sender, seq, np.array(cells, dtype=np.int64), np.array(ys, dtype=bool),
                   EMPTY, EMPTY)


# ----------------------------------------------------------------------------- footprints

@pytest.mark.parametrize("shape", [(2, 2), (3, 2), (3, 3)])
def test_footprints_match_sensor_definition(shape):
    nx, ny = shape
    g = grid(nx, ny)
    for sensor in (scout_sensor(), task_sensor(), task_sensor(radius=1.5, p_visible=0.6)):
        fp = Footprints(g, sensor)
        for c in range(g.n):
            want = my_visibility(nx, ny, c, sensor)
            cells, pv, logmiss = fp.get(c)
            assert sorted(cells.tolist()) == [k for k in range(g.n) if want[k] > 0]
            np.testing.assert_allclose(pv, [want[k] for k in cells], rtol=1e-12)
            np.testing.assert_allclose(logmiss, [math.log(1 - want[k]) for k in cells],
                                       rtol=1e-12)
            np.testing.assert_allclose(fp.dense(c), want, rtol=1e-12)


def test_footprints_skip_blocked_cells():
    g = GridMap(MapSpec(size=(3, 3), cell=1.0, obstacles=[(1, 1, 2, 2)]))  # centre cell blocked
    fp = Footprints(g, scout_sensor())
    for c in (0, 1, 2, 3, 5, 6, 7, 8):
        want = my_visibility(3, 3, c, scout_sensor(), g.blocked_flat)
        assert 4 not in fp.get(c)[0].tolist()
        np.testing.assert_allclose(fp.dense(c), want, rtol=1e-12)


# ----------------------------------------------------------------------------- (a) information

@pytest.mark.parametrize("shape", [(2, 2), (3, 2), (3, 3)])
@pytest.mark.parametrize("pd,pf", [(0.8, 0.1), (0.6, 0.45), (0.99, 0.02)])
def test_cell_information_gain_is_mi_of_one_look(shape, pd, pf):
    n = shape[0] * shape[1]
    rng = np.random.default_rng(n * 1000 + int(pd * 100))
    p = rng.uniform(0.02, 0.98, n)
    p[0] = 0.0  # certain cells carry no information
    p[-1] = 1.0
    envs = list(itertools.product((0, 1), repeat=n))
    pe = [env_prob(e, p) for e in envs]
    want = np.zeros(n)
    for k in range(n):
        py = [sum(w * lik_y(y, e[k], pd, pf) for w, e in zip(pe, envs, strict=True))
              for y in (0, 1)]
        for w, e in zip(pe, envs, strict=True):
            for y in (0, 1):
                ly = lik_y(y, e[k], pd, pf)
                if w * ly > 0:
                    want[k] += w * ly * math.log(ly / py[y])
    got = ob.cell_information_gain(p, pd, pf)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-14)
    assert got[0] == 0.0 and got[-1] == 0.0
    assert np.all(got[1:-1] > 0)


@pytest.mark.parametrize("shape,stand", [((2, 2), 0), ((3, 2), 1), ((3, 2), 4)])
def test_plan_mi_is_exact_mi_of_observation(shape, stand):
    """One scout look (each cell looked at by at most one look): sum v I equals I(E; (v, y))."""
    nx, ny = shape
    n = nx * ny
    pd, pf = 0.8, 0.1
    rng = np.random.default_rng(7 + stand)
    p = rng.uniform(0.05, 0.95, n)
    sensor = scout_sensor(pd, pf)
    v = my_visibility(nx, ny, stand, sensor)
    want = exact_mi_one_look_plan(p, v, pd, pf)
    assert want > 0.01

    info = ob.cell_information_gain(p, pd, pf)
    assert math.isclose(ob.mutual_information(np.array(v), info), want, rel_tol=1e-10)
    fp = Footprints(grid(nx, ny), sensor)
    seen = ob.union_visibility([fp.dense(stand)])
    assert math.isclose(ob.mutual_information(seen, info), want, rel_tol=1e-10)
    # through the objective: a scout-only plan has CGF 0, so g is the MI alone
    values = ob.CellValues.from_belief(fake_belief(p, pd, pf), "mi_ucb", 0.5)
    g = ob.dense_team_objective(values, [([stand], fp, None)])
    assert math.isclose(g, want, rel_tol=1e-10)
    assert ob.dense_team_objective(values, []) == 0.0


def test_plan_mi_with_certain_and_impossible_looks():
    """Hand-made visibility with v in {0, 1} and in between, 2x2."""
    p = [0.3, 0.5, 0.9, 0.15]
    v = [1.0, 0.0, 0.35, 0.8]
    pd, pf = 0.7, 0.2
    want = exact_mi_one_look_plan(p, v, pd, pf)
    got = ob.mutual_information(np.array(v), ob.cell_information_gain(np.array(p), pd, pf))
    assert math.isclose(got, want, rel_tol=1e-10)


# ----------------------------------------------------------------------------- (b) CGF, E R

CGF_CASES = [
    # (shape, task sensor, [plan of each robot: the cells it stands in])
    ((2, 2), dict(radius=1.5, p_visible=0.6), [[0, 3, 0]]),  # a pose repeated: two looks
    ((2, 2), dict(radius=1.0, p_visible=0.7), [[0, 3], [1, 0]]),
    ((3, 3), dict(radius=1.0, p_visible=0.7), [[0], [4]]),
    ((3, 2), dict(radius=1.0, p_visible=0.45), [[0, 2], [4]]),
]


@pytest.mark.parametrize("shape,ts,plans", CGF_CASES)
def test_cgf_and_expected_reward_enumerated(shape, ts, plans):
    nx, ny = shape
    n = nx * ny
    rng = np.random.default_rng(n + len(plans))
    p = rng.uniform(0.05, 0.95, n)
    sensor = task_sensor(**ts)
    looks = [my_visibility(nx, ny, c, sensor) for plan in plans for c in plan]
    want_cgf, want_er = exact_reward_stats(p, [1] * n, looks)

    fp = Footprints(grid(nx, ny), sensor)
    seen = ob.union_visibility([fp.dense(c) for plan in plans for c in plan])
    assert math.isclose(ob.cgf(seen * p), want_cgf, rel_tol=1e-10)
    assert math.isclose(ob.expected_reward(seen * p), want_er, rel_tol=1e-10)
    zeros, info = np.zeros(n), ob.cell_information_gain(p, 0.8, 0.1)
    for delta in (1.0, 0.3):
        assert math.isclose(ob.team_objective("mi_ucb", delta, zeros, seen, info, p),
                            delta * want_cgf, rel_tol=1e-10)
    assert math.isclose(ob.team_objective("expectimax", 0.5, zeros, seen, info, p), want_er,
                        rel_tol=1e-10)
    # and through the dense joint-plan objective, task-only robots
    joint = [(plan, None, fp) for plan in plans]
    for kind, want in (("mi_ucb", 0.4 * want_cgf), ("expectimax", want_er)):
        values = ob.CellValues.from_belief(fake_belief(p, 0.8, 0.1), kind, 0.4)
        assert math.isclose(ob.dense_team_objective(values, joint), want, rel_tol=1e-10)


def test_mi_ucb_objective_enumerated_scout_plus_task():
    """g = I(E; y^S) + delta log E exp R, each by enumeration, for a scout-and-task robot and a
    task-only robot on a 2x2 grid (one scout look, several task looks)."""
    nx, ny, n = 2, 2, 4
    pd, pf, delta = 0.75, 0.15, 0.6
    p = np.array([0.2, 0.55, 0.7, 0.35])
    ss, ts = scout_sensor(pd, pf), task_sensor(radius=1.0, p_visible=0.8)
    want_mi = exact_mi_one_look_plan(p, my_visibility(nx, ny, 1, ss), pd, pf)
    looks = [my_visibility(nx, ny, c, ts) for c in (1, 3, 2)]
    want_cgf, want_er = exact_reward_stats(p, [1] * n, looks)
    g = grid(nx, ny)
    sfp, tfp = Footprints(g, ss), Footprints(g, ts)
    joint = [([1], sfp, tfp), ([3, 2], None, tfp)]
    values = ob.CellValues.from_belief(fake_belief(p, pd, pf), "mi_ucb", delta)
    assert math.isclose(ob.dense_team_objective(values, joint), want_mi + delta * want_cgf,
                        rel_tol=1e-10)
    values = ob.CellValues.from_belief(fake_belief(p, pd, pf), "expectimax", delta)
    assert math.isclose(ob.dense_team_objective(values, joint), want_er, rel_tol=1e-10)


def test_confirmed_targets_earn_nothing():
    """With a real Belief: a confirmed cell (p = 1) is worth no reward, a known-empty cell none."""
    nx, ny, n = 2, 2, 4
    b = Belief(n, 0.3, 0.8, 0.1)
    b.fuse(scout_reading("s", 0, [1, 1, 2, 3], [True, True, False, True]))
    b.fuse(Reading("t", 0, EMPTY, np.zeros(0, bool), np.array([3]), np.array([0])))
    assert b.p[0] == 1.0 and b.open_reward[0] == 0.0 and b.p[3] == 0.0
    ts = task_sensor(radius=1.5, p_visible=0.65)
    looks = [my_visibility(nx, ny, c, ts) for c in (0, 3)]
    want_cgf, want_er = exact_reward_stats(b.p, [0, 1, 1, 1], looks)
    tfp = Footprints(grid(nx, ny), ts)
    for kind, want in (("mi_ucb", 0.5 * want_cgf), ("expectimax", want_er)):
        values = ob.CellValues.from_belief(b, kind, 0.5)
        got = ob.dense_team_objective(values, [([0], None, tfp), ([3], None, tfp)])
        assert math.isclose(got, want, rel_tol=1e-10)


# ----------------------------------------------------------------------------- (c) fusion

@pytest.mark.parametrize("prior,pd,pf", [(0.3, 0.8, 0.1), (0.05, 0.6, 0.3), (0.5, 0.95, 0.01)])
def test_fusion_is_exact_posterior(prior, pd, pf):
    n = 9
    rng = np.random.default_rng(int(prior * 100))
    readings = []
    for seq in range(12):
        k = int(rng.integers(1, 7))
        cells = rng.integers(0, n, k).tolist()  # may repeat a cell within one reading
        ys = (rng.random(k) < 0.4).tolist()
        readings.append(scout_reading(f"r{seq % 3}", seq, cells, ys))
    readings.append(scout_reading("x", 0, [4, 4, 4, 4], [True, True, True, True]))
    readings.append(scout_reading("x", 1, [5, 5, 5], [False, False, False]))
    b = Belief(n, prior, pd, pf)
    for r in readings:
        assert b.fuse(r)
    want = exact_posterior([prior] * n, readings, pd, pf)
    np.testing.assert_allclose(b.p, want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.open_reward, want, rtol=0, atol=1e-12)
    assert b.p[4] > prior > b.p[5]


def test_fusion_after_each_reading_is_exact_posterior():
    n, prior, pd, pf = 6, 0.25, 0.7, 0.2
    b = Belief(n, prior, pd, pf)
    readings = [scout_reading("a", 0, [0, 1, 2], [True, False, True]),
                scout_reading("b", 0, [0, 0, 3], [True, False, False]),
                scout_reading("a", 1, [5, 4, 0], [True, True, True]),
                scout_reading("c", 7, [1, 2, 3, 4, 5], [False] * 5)]
    np.testing.assert_allclose(b.p, np.full(n, prior), atol=1e-15)
    for i, r in enumerate(readings):
        b.fuse(r)
        np.testing.assert_allclose(b.p, exact_posterior([prior] * n, readings[:i + 1], pd, pf),
                                   rtol=0, atol=1e-12)


def test_fusion_with_blocked_cells_and_task_readings():
    n, prior, pd, pf = 9, 0.35, 0.8, 0.1
    blocked = np.zeros(n, dtype=bool)
    blocked[4] = True
    readings = [scout_reading("a", 0, [0, 1, 2, 3, 5], [True, True, False, False, True]),
                Reading("b", 0, np.array([6, 7]), np.array([True, False]),
                        np.array([1, 8]), np.array([2])),  # task: 1, 8 empty, 2 confirmed
                scout_reading("a", 1, [1, 2, 6, 6], [True, False, True, True]),
                Reading("c", 3, EMPTY, np.zeros(0, bool), np.array([3]), np.array([5, 6]))]
    b = Belief(n, prior, pd, pf, blocked=blocked)
    for r in readings:
        b.fuse(r)
    cell_prior = [0.0 if blocked[k] else prior for k in range(n)]
    want = exact_posterior(cell_prior, readings, pd, pf)
    np.testing.assert_allclose(b.p, want, rtol=0, atol=1e-12)
    for c in (1, 3, 4, 8):
        assert b.p[c] == 0.0 and b.open_reward[c] == 0.0
    for c in (2, 5, 6):
        assert b.p[c] == 1.0 and b.open_reward[c] == 0.0
    for c in (0, 7):
        assert 0 < b.p[c] < 1 and b.open_reward[c] == b.p[c]


# ----------------------------------------------------------------------------- (d) team union

def enumerated_union(looks: list[list[float]]) -> np.ndarray:
    """P(seen at least once) per cell: sum over every joint outcome of the looks."""
    n = len(looks[0])
    out = np.zeros(n)
    for k in range(n):
        for bits in itertools.product((0, 1), repeat=len(looks)):
            if any(bits):
                w = 1.0
                for bit, look in zip(bits, looks, strict=True):
                    w *= look[k] if bit else 1.0 - look[k]
                out[k] += w
    return out


def test_union_visibility_arrays_enumerated():
    rng = np.random.default_rng(3)
    for m in (1, 2, 3, 5):
        looks = [rng.uniform(0, 1, 6) for _ in range(m)]
        looks[0][0], looks[-1][1] = 0.0, 1.0
        want = enumerated_union([lk.tolist() for lk in looks])
        np.testing.assert_allclose(ob.union_visibility(looks), want, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("shape", [(2, 2), (3, 3)])
def test_plan_footprint_logmiss_is_team_union(shape):
    nx, ny = shape
    n = nx * ny
    g = grid(nx, ny)
    ss, ts = scout_sensor(), task_sensor(radius=1.5, p_visible=0.55)
    sfp, tfp = Footprints(g, ss), Footprints(g, ts)
    rng = np.random.default_rng(n)
    for _ in range(10):
        robots = [rng.integers(0, n, int(rng.integers(1, 4))).tolist() for _ in range(3)]
        roles = [(True, True), (True, False), (False, True)]
        fps = []
        for cells, (s, t) in zip(robots, roles, strict=True):
            fp = ob.plan_footprint(cells, sfp if s else None, tfp if t else None, n)
            fps.append(fp)
            # per robot: the summed log-miss of its own poses is its own union
            for lib_cells, lib_lm, sensor, on in ((fp.scout_cells, fp.scout_logmiss, ss, s),
                                                  (fp.task_cells, fp.task_logmiss, ts, t)):
                if not on:
                    assert len(lib_cells) == 0 and len(lib_lm) == 0
                    continue
                want = enumerated_union([my_visibility(nx, ny, c, sensor) for c in cells])
                assert sorted(lib_cells.tolist()) == np.flatnonzero(want).tolist()
                assert len(set(lib_cells.tolist())) == len(lib_cells)  # each cell once
                np.testing.assert_allclose(-np.expm1(lib_lm), want[lib_cells], rtol=1e-12)
        # the team: TeamField folds the teammates' misses
        scout_looks = [my_visibility(nx, ny, c, ss)
                       for cells, (s, _) in zip(robots, roles, strict=True) if s for c in cells]
        task_looks = [my_visibility(nx, ny, c, ts)
                      for cells, (_, t) in zip(robots, roles, strict=True) if t for c in cells]
        values = ob.CellValues.from_belief(fake_belief(np.full(n, 0.3), 0.8, 0.1), "mi_ucb", 1)
        field = ob.TeamField(values, fps)
        np.testing.assert_allclose(1 - field.miss_scout, enumerated_union(scout_looks),
                                   rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(1 - field.miss_task, enumerated_union(task_looks),
                                   rtol=1e-12, atol=1e-15)
        dense_s = ob.union_visibility(
            [sfp.dense(c) for cells, (s, _) in zip(robots, roles, strict=True) if s
             for c in cells])
        np.testing.assert_allclose(dense_s, enumerated_union(scout_looks), rtol=1e-12)


# ----------------------------------------------------------------------------- (e) difference

def random_belief(g: GridMap, rng, p_detect=0.8, p_false=0.1) -> Belief:
    free = np.flatnonzero(~g.blocked_flat)
    b = Belief(g.n, float(rng.uniform(0.05, 0.5)), p_detect, p_false, blocked=g.blocked_flat)
    for seq in range(int(rng.integers(3, 15))):
        cells = rng.choice(free, int(rng.integers(1, len(free) + 1)))
        b.fuse(Reading("s", seq, cells, rng.random(len(cells)) < 0.3,
                       rng.choice(free, int(rng.integers(0, 2))),
                       rng.choice(free, int(rng.integers(0, 2)))))
    return b


def random_obstacle_grid(rng, size=12, frac=0.15) -> GridMap:
    blocked = rng.random((size, size)) < frac
    blocked[0, 0] = False
    return GridMap(MapSpec(size=(size, size), cell=1.0), blocked=blocked)


@pytest.mark.parametrize("which", ["3x3", "12x12"])
@pytest.mark.parametrize("kind", ["mi_ucb", "expectimax", "mi_ucb_exact"])
def test_fast_difference_reward_equals_dense(which, kind):
    rng = np.random.default_rng(11 if which == "3x3" else 12)
    if which == "3x3":
        g = grid(3, 3)
        ss, ts = scout_sensor(), task_sensor(radius=1.0, p_visible=0.7)
        ts2 = task_sensor(radius=1.5, p_visible=1.0)
        max_len = 4
    else:
        g = random_obstacle_grid(rng)
        ss = ScoutSensor(kind="scout", range=4.0, visibility=[(0, 0.95), (2, 0.6), (4, 0.2)],
                         line_of_sight=True, p_detect=0.8, p_false=0.1)
        ts = TaskSensor(kind="task", radius=1.5, p_visible=0.8, line_of_sight=True)
        ts2 = TaskSensor(kind="task", radius=2.0, p_visible=1.0, line_of_sight=True)
        max_len = 8
    sfp, tfp, tfp2 = Footprints(g, ss), Footprints(g, ts), Footprints(g, ts2)
    kinds = [(sfp, None), (None, tfp), (sfp, tfp), (None, tfp2), (sfp, tfp2)]
    free = np.flatnonzero(~g.blocked_flat)
    n = g.n
    nonzero = 0
    for trial in range(30):
        b = random_belief(g, rng)
        values = ob.CellValues.from_belief(b, kind, float(rng.uniform(0.05, 1.0)))
        others = []
        for _ in range(int(rng.integers(0, 4))):
            s, t = kinds[int(rng.integers(len(kinds)))]
            others.append((rng.choice(free, int(rng.integers(1, max_len + 1))).tolist(), s, t))
        counts = kind == "mi_ucb_exact"  # footprints with their seen-count pmf
        field = ob.TeamField(values, [ob.plan_footprint(c, s, t, n, counts)
                                      for c, s, t in others])
        for s, t in kinds[:3]:  # own robot: scout only, task only, both
            cells = rng.choice(free, int(rng.integers(1, max_len + 1))).tolist()
            if trial % 5 == 0:
                cells = cells + cells[:1]  # a repeated pose
            own = ob.plan_footprint(cells, s, t, n, counts)
            fast = field.difference(own)
            dense = (ob.dense_team_objective(values, [(cells, s, t)] + others)
                     - ob.dense_team_objective(values, others))
            assert math.isclose(fast, dense, rel_tol=1e-9, abs_tol=1e-12), (trial, s, t)
            # the planner's fused pair: against these teammates and against none, the same
            # floats as two separate evaluations
            alone = ob.TeamField(values, [])
            assert ob.differences(field, alone, own) == (fast, alone.difference(own))
            if kind == "expectimax" and t is None:
                assert fast == 0.0  # a scout-only robot earns nothing under expectimax
            nonzero += abs(dense) > 1e-6
    assert nonzero > 25  # the comparison is not between zeros (of 90)


def test_fast_difference_with_no_teammates_is_own_objective():
    g = grid(3, 3)
    sfp, tfp = Footprints(g, scout_sensor()), Footprints(g, task_sensor())
    b = random_belief(g, np.random.default_rng(5))
    for kind in ("mi_ucb", "expectimax"):
        values = ob.CellValues.from_belief(b, kind, 0.7)
        own = ([0, 4, 8], sfp, tfp)
        fast = ob.TeamField(values, []).difference(ob.plan_footprint(*own, g.n))
        assert math.isclose(fast, ob.dense_team_objective(values, [own]), rel_tol=1e-9)
        assert fast > 0
        empty = ob.plan_footprint([], sfp, tfp, g.n)
        assert ob.TeamField(values, []).difference(empty) == 0.0


@pytest.mark.parametrize("kind", ["mi_ucb", "expectimax", "info", "mi_ucb_exact"])
def test_expected_difference_enumerates_teammates_distributions(kind):
    """E_q[f_r] over independent teammates' plan distributions equals the weighted sum of the
    dense difference reward over every joint choice (the plan-quality bench's judge)."""
    rng = np.random.default_rng(21)
    g = random_obstacle_grid(rng, size=10)
    ss = ScoutSensor(kind="scout", range=3.0, visibility=[(0, 0.9), (3, 0.3)],
                     line_of_sight=True, p_detect=0.8, p_false=0.1)
    ts = TaskSensor(kind="task", radius=1.5, p_visible=0.9, line_of_sight=True)
    sfp, tfp = Footprints(g, ss), Footprints(g, ts)
    free = np.flatnonzero(~g.blocked_flat)
    n = g.n
    counts = kind == "mi_ucb_exact"  # footprints with their seen-count pmf
    for trial in range(8):
        values = ob.CellValues.from_belief(random_belief(g, rng), kind, 0.6)
        teammates = []  # (plans as (cells, scout, task), probabilities)
        for _ in range(int(rng.integers(1, 4))):
            s, t = [(sfp, tfp), (None, tfp), (sfp, None)][int(rng.integers(3))]
            plans = [(rng.choice(free, int(rng.integers(1, 5))).tolist(), s, t)
                     for _ in range(int(rng.integers(1, 4)))]
            teammates.append((plans, rng.dirichlet(np.ones(len(plans)))))
        exact = ob.ExpectedDifference(values, [
            ([ob.plan_footprint(*p, n, counts) for p in plans], w) for plans, w in teammates])
        for s, t in [(sfp, tfp), (None, tfp), (sfp, None)]:
            cells = rng.choice(free, int(rng.integers(1, 6))).tolist()
            own = (cells, s, t)
            want = 0.0
            for combo in itertools.product(*[range(len(p)) for p, _ in teammates]):
                others = [teammates[i][0][c] for i, c in enumerate(combo)]
                w = math.prod(teammates[i][1][c] for i, c in enumerate(combo))
                if kind == "info":  # per robot: a scout values MI, a task-only robot E R
                    field = ob.TeamField(values, [ob.plan_footprint(*o, n) for o in others])
                    want += w * field.difference(ob.plan_footprint(*own, n))
                    continue
                want += w * (ob.dense_team_objective(values, [own] + others)
                             - ob.dense_team_objective(values, others))
            got = exact.value(ob.plan_footprint(*own, n, counts))
            assert math.isclose(got, want, rel_tol=1e-9, abs_tol=1e-12), (trial, kind)
