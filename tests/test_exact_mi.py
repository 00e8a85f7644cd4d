"""Brute-force checks of `mi_ucb_exact`'s information term (docs/planner.md, "The exact-MI
objective"): I(E; y^S) over repeated scout looks, enumerated, against the closed form per cell
(the seen-count pmf against I_m, the information of m readings), and against the paper's
`sum P(v) I` that counts a cell seen by several looks once.

The enumeration follows the sensor model of the world (`miucb_world/world.py`): each look sees
each cell independently with its P(visible), a seen cell gives a reading from the confusion
matrix, an unseen one gives none (the robot knows which cells it saw). Cells no look can see are
independent of every observation and are left out of the enumeration; every other cell's E and
every outcome (unseen, y = 0, y = 1) of every (look, cell) pair is enumerated.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from miucb_agent import objectives as ob
from miucb_world.kernel.geometry import Footprints

from .test_bruteforce import (
    exact_mi_one_look_plan,
    fake_belief,
    grid,
    lik_y,
    my_visibility,
    scout_sensor,
    task_sensor,
)


def enumerated_mi(p, looks: list[list[float]], p_detect: float, p_false: float) -> float:
    """I(E; o) for o every look's observation of every cell, by enumeration: sum over E and o of
    P(E) P(o | E) log(P(o | E) / P(o))."""
    pairs = [(k, c) for k, look in enumerate(looks) for c in range(len(p)) if look[c] > 0]
    cells = sorted({c for _, c in pairs})
    col = {c: i for i, c in enumerate(cells)}
    outcomes = np.array(list(itertools.product((0, 1, 2), repeat=len(pairs))), dtype=np.int8)
    liks, priors = [], []
    for e in itertools.product((0, 1), repeat=len(cells)):
        lik = np.ones(len(outcomes))
        for i, (k, c) in enumerate(pairs):
            v, bit = looks[k][c], e[col[c]]
            table = np.array([1.0 - v, v * lik_y(0, bit, p_detect, p_false),
                              v * lik_y(1, bit, p_detect, p_false)])
            lik *= table[outcomes[:, i]]
        liks.append(lik)
        priors.append(math.prod(p[c] if b else 1.0 - p[c] for c, b in zip(cells, e,
                                                                          strict=True)))
    p_o = sum(w * lik for w, lik in zip(priors, liks, strict=True))
    assert math.isclose(float(p_o.sum()), 1.0, rel_tol=1e-12)
    mi = 0.0
    for w, lik in zip(priors, liks, strict=True):
        keep = (lik > 0) & (w > 0)
        mi += w * float(np.sum(lik[keep] * np.log(lik[keep] / p_o[keep])))
    return mi


def information_of_readings(pi: float, m: int, p_detect: float, p_false: float) -> float:
    """I(E; y_1..y_m) of one cell, every reading sequence enumerated."""
    mi = 0.0
    for ys in itertools.product((0, 1), repeat=m):
        lk = [math.prod(lik_y(y, e, p_detect, p_false) for y in ys) for e in (0, 1)]
        po = (1 - pi) * lk[0] + pi * lk[1]
        for w, lv in ((1 - pi, lk[0]), (pi, lk[1])):
            if w > 0:
                mi += w * lv * math.log(lv / po)
    return mi


def closed_form(p, looks, p_detect, p_false) -> float:
    pmf = ob.seen_count_pmf([np.asarray(v) for v in looks])
    return ob.exact_mutual_information(
        pmf, ob.information_by_count(np.asarray(p), p_detect, p_false, len(looks)))


def paper_form(p, looks, p_detect, p_false) -> float:
    seen = ob.union_visibility([np.asarray(v) for v in looks])
    return ob.mutual_information(seen, ob.cell_information_gain(np.asarray(p), p_detect,
                                                                 p_false))


@pytest.mark.parametrize("pd,pf", [(0.9, 0.03), (0.8, 0.1), (0.6, 0.45)])
def test_information_of_m_readings_enumerated(pd, pf):
    p = np.array([0.0, 0.01, 0.23, 0.5, 0.91, 1.0])
    table = ob.information_by_count(p, pd, pf, 7)
    for k, pi in enumerate(p):
        for m in range(8):
            assert math.isclose(table[k, m], information_of_readings(pi, m, pd, pf),
                                rel_tol=1e-12, abs_tol=1e-15), (pi, m)
    np.testing.assert_allclose(table[:, 1], ob.cell_information_gain(p, pd, pf), rtol=1e-12,
                               atol=1e-16)
    assert np.all(np.diff(table[1:-1], axis=1) > 0)  # every reading more adds information


def test_seen_count_pmf_enumerated():
    rng = np.random.default_rng(4)
    looks = [rng.uniform(0, 1, 5) for _ in range(4)]
    looks[0][0], looks[1][1] = 0.0, 1.0
    want = np.zeros((5, 5))
    for bits in itertools.product((0, 1), repeat=4):
        w = np.prod([lk if b else 1 - lk for b, lk in zip(bits, looks, strict=True)], axis=0)
        want[:, sum(bits)] += w
    np.testing.assert_allclose(ob.seen_count_pmf(looks), want, rtol=1e-12, atol=1e-16)


# (shape, sensor keywords, cells the scout looks from: repeats and neighbours overlap)
CASES = [
    ((2, 2), {}, [0, 3]),
    ((2, 2), {}, [0, 0, 3]),
    ((2, 2), dict(visibility=[(0.0, 1.0), (2.0, 0.7)]), [1, 2]),
    ((3, 3), dict(range=1.0, visibility=[(0.0, 0.9), (1.0, 0.5)]), [0, 1, 0]),
    ((3, 3), dict(range=1.0, visibility=[(0.0, 0.95), (1.0, 0.8)]), [4, 4]),
    ((3, 2), dict(range=1.0, visibility=[(0.0, 0.9), (1.0, 0.6)]), [1, 4]),
]


@pytest.mark.parametrize("shape,kw,stands", CASES)
@pytest.mark.parametrize("pd,pf", [(0.9, 0.03), (0.7, 0.2)])
def test_exact_information_of_repeated_looks_enumerated(shape, kw, stands, pd, pf):
    nx, ny = shape
    n = nx * ny
    rng = np.random.default_rng(n * 7 + len(stands))
    p = rng.uniform(0.05, 0.95, n)
    sensor = scout_sensor(pd, pf, **kw)
    looks = [my_visibility(nx, ny, c, sensor) for c in stands]
    want = enumerated_mi(p, looks, pd, pf)
    assert math.isclose(closed_form(p, looks, pd, pf), want, rel_tol=1e-12)
    # through the dense objective (a scout-only plan: its CGF is 0) and the planner's fast
    # path, from the library's own footprints
    fp = Footprints(grid(nx, ny), sensor)
    values = ob.CellValues.from_belief(fake_belief(p, pd, pf), "mi_ucb_exact", 0.5)
    assert math.isclose(ob.dense_team_objective(values, [(stands, fp, None)]), want,
                        rel_tol=1e-12)
    own = ob.plan_footprint(stands, fp, None, n, counts=True)
    assert math.isclose(ob.TeamField(values, []).difference(own), want, rel_tol=1e-12)
    # the paper's form counts a cell seen by several looks once: it is lower
    approx = paper_form(p, looks, pd, pf)
    assert approx < want * (1 - 1e-3)


def test_exact_equals_the_papers_form_when_no_cell_is_looked_at_twice():
    nx, ny = 3, 2
    p = np.array([0.3, 0.5, 0.9, 0.15, 0.6, 0.05])
    sensor = scout_sensor(0.8, 0.1, range=1.0, visibility=[(0.0, 0.9), (1.0, 0.5)])
    looks = [my_visibility(nx, ny, 0, sensor)]
    want = exact_mi_one_look_plan(p, looks[0], 0.8, 0.1)
    assert math.isclose(closed_form(p, looks, 0.8, 0.1), want, rel_tol=1e-12)
    assert math.isclose(paper_form(p, looks, 0.8, 0.1), want, rel_tol=1e-12)


def test_on_an_overlapping_3x3_case_the_papers_form_is_a_third_low():
    """Two looks from the centre of a 3x3 grid, each seeing the centre and its four neighbours
    with P 0.9; P(target) 0.5, P(y=1 | target) 0.9, P(y=1 | empty) 0.1: every seen cell is
    seen twice with P 0.81, and the exact information is 33% above `sum P(v) I`."""
    sensor = scout_sensor(0.9, 0.1, range=1.0, visibility=[(0.0, 0.9), (1.0, 0.9)])
    looks = [my_visibility(3, 3, 4, sensor)] * 2
    p = np.full(9, 0.5)
    exact = enumerated_mi(p, looks, 0.9, 0.1)
    assert math.isclose(closed_form(p, looks, 0.9, 0.1), exact, rel_tol=1e-12)
    approx = paper_form(p, looks, 0.9, 0.1)
    assert 0.32 < exact / approx - 1 < 0.335


@pytest.mark.parametrize("shape", [(2, 2), (3, 3)])
def test_exact_difference_reward_against_teammates_enumerated(shape):
    """A robot's difference reward when teammates look at the same cells: the enumerated
    I(E; everyone's looks) - I(E; the teammates' looks), through TeamField and the dense
    objective; the CGF part as under mi_ucb."""
    nx, ny = shape
    n = nx * ny
    pd, pf = 0.85, 0.1
    kw = {} if n == 4 else dict(range=1.0, visibility=[(0.0, 0.9), (1.0, 0.5)])
    ss, ts = scout_sensor(pd, pf, **kw), task_sensor(radius=1.0, p_visible=0.7)
    g = grid(nx, ny)
    sfp, tfp = Footprints(g, ss), Footprints(g, ts)
    rng = np.random.default_rng(n)
    p = rng.uniform(0.05, 0.95, n)
    values = ob.CellValues.from_belief(fake_belief(p, pd, pf), "mi_ucb_exact", 0.6)
    own_cells, mate_cells = ([0], [3]) if n == 4 else ([0, 1], [1])
    own = ob.plan_footprint(own_cells, sfp, tfp, n, counts=True)
    mate = ob.plan_footprint(mate_cells, sfp, None, n, counts=True)
    look = lambda c: my_visibility(nx, ny, c, ss)  # noqa: E731
    want = (enumerated_mi(p, [look(c) for c in own_cells + mate_cells], pd, pf)
            - enumerated_mi(p, [look(c) for c in mate_cells], pd, pf))
    field = ob.TeamField(values, [mate])
    cgf = values.delta * (ob.cgf(ob.union_visibility([tfp.dense(c) for c in own_cells]) * p))
    assert math.isclose(field.difference(own), want + cgf, rel_tol=1e-12)
    dense = (ob.dense_team_objective(values, [(own_cells, sfp, tfp), (mate_cells, sfp, None)])
             - ob.dense_team_objective(values, [(mate_cells, sfp, None)]))
    assert math.isclose(dense, want + cgf, rel_tol=1e-12)
    # the teammate's looks at the same cells leave less to gain than looking alone
    assert field.difference(own) < ob.TeamField(values, []).difference(own)


def test_a_footprint_without_seen_counts_is_refused_under_exact():
    g = grid(2, 2)
    fp = Footprints(g, scout_sensor())
    values = ob.CellValues.from_belief(fake_belief(np.full(4, 0.3), 0.8, 0.1), "mi_ucb_exact",
                                       0.5)
    with pytest.raises(ValueError, match="counts=True"):
        ob.TeamField(values, [ob.plan_footprint([0], fp, None, 4)])
