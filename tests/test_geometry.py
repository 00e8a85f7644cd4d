"""Motion primitives, collision along the whole segment, line of sight and footprints."""

from __future__ import annotations

import gc
import math
import weakref

import numpy as np

from miucb_world.kernel.geometry import (
    Footprints,
    GridMap,
    MotionModel,
    round_um,
    shared_footprints,
    shared_motion,
)
from miucb_world.kernel.scenario import MapSpec, ScoutSensor, TaskSensor


def grid(obstacles=()):
    return GridMap(MapSpec(size=(10, 10), cell=1.0, obstacles=list(obstacles)))


def test_primitives_have_fixed_length_and_k_headings():
    m = MotionModel(grid(), 2.5, 8)
    moves = m.moves((5.0, 5.0))
    assert [k for k, _, _ in moves] == list(range(8))
    for _, p, _ in moves:
        assert math.isclose(math.hypot(p[0] - 5.0, p[1] - 5.0), 2.5, abs_tol=1e-5)


def test_leaving_the_map_is_not_allowed():
    m = MotionModel(grid(), 2.5, 8)
    assert {k for k, _, _ in m.moves((1.0, 1.0))} == {0, 1, 2}


def test_collision_anywhere_along_the_segment():
    # a one-cell wall at x=6 between start (5.2, 5.5) and end (7.7, 5.5): the end is free, the
    # middle of the segment is not
    g = grid([(6, 5, 7, 6)])
    m = MotionModel(g, 2.5, 8)
    assert g.free_at((7.7, 5.5))
    assert not m.legal((5.2, 5.5), 0)
    assert m.legal((5.2, 5.5), 4)


def test_round_um_is_round_to_six_places_bit_for_bit():
    rng = np.random.default_rng(3)
    near_halves = [(m + 0.5) / 1e6 for m in rng.integers(-10**9, 10**9, 20_000).tolist()]
    values = (rng.uniform(-2e3, 2e3, 50_000).tolist() + near_halves
              + [math.nextafter(v, math.inf) for v in near_halves]
              + [math.nextafter(v, -math.inf) for v in near_halves]
              + [0.0, -0.0, 5e-7, -5e-7, 4e-7, -4e-7, 1e12, -1e12, math.inf, -math.inf])
    for v in values:
        got, want = round_um(v), round(v, 6)
        assert got == want and math.copysign(1, got) == math.copysign(1, want), v
    assert math.isnan(round_um(math.nan))


def test_quick_collision_answers_are_the_samples_answers():
    """`segment_free`'s bounding-box answer and `moves`' whole-square one against checking
    every sample, near edges and obstacles, for several primitive lengths."""
    rng = np.random.default_rng(4)
    for g in (grid(), grid([(3, 3, 5, 4), (7, 0, 8, 6), (0, 8, 2, 10)])):
        for step in (0.3, 1.0, 2.5):
            m = MotionModel(g, step, 8)
            for x, y in rng.uniform(-0.5, 10.5, (3000, 2)).tolist():
                pose = (round(x, 6), round(y, 6))
                want = [(k, n, g.cell_of(n)) for k in range(8)
                        if g._samples_free(pose, n := m.apply(pose, k))]
                assert m.moves(pose) == want
                assert [k for k, _, _ in want] == [k for k in range(8)
                                                   if g.segment_free(pose, m.apply(pose, k))]


def test_quick_line_of_sight_answers_are_the_samples_answers():
    """`visible_from`'s obstacle-free-rectangle answer against sampling every ray, on maps
    with and without obstacles and cells whose multiples are not exact in binary."""
    rng = np.random.default_rng(7)
    for cell in (1.0, 0.3, 1.7):
        for obstacles in ((), ((3, 3, 5, 4), (7, 0, 8, 6), (0, 8, 2, 10))):
            g = GridMap(MapSpec(size=(10, 10), cell=cell, obstacles=list(obstacles)))
            quick = 0
            for _ in range(400):
                c = int(rng.integers(g.n))
                targets = rng.choice(g.n, size=int(rng.integers(1, 12)), replace=False)
                quick += g.cells_free(c, targets)
                assert g.visible_from(c, targets).tolist() == g._rays_clear(c, targets).tolist()
            assert quick > 0  # the quick answer was taken, also beside obstacles


def test_line_of_sight_blocked_by_obstacle():
    g = grid([(4, 0, 5, 10)])  # a wall at x=4
    c = g.cell_of((1.5, 5.5))
    targets = np.array([g.cell_of((3.5, 5.5)), g.cell_of((7.5, 5.5))])
    assert g.visible_from(c, targets).tolist() == [True, False]


def test_scout_footprint_probabilities_and_cache():
    g = grid([(4, 0, 5, 10)])
    s = ScoutSensor(kind="scout", range=3.0, visibility=[(0.0, 0.9), (3.0, 0.3)],
                    p_detect=0.9, p_false=0.1)
    fp = Footprints(g, s)
    c = g.cell_of((2.5, 5.5))
    idx, p, lm = fp.get(c)
    assert fp.get(c)[0] is idx  # cached
    d = np.hypot(*(g.centres[idx] - g.centres[c]).T)
    assert (d <= 3.0 + 1e-9).all()
    np.testing.assert_allclose(p, 0.9 - 0.2 * d, atol=1e-12)
    np.testing.assert_allclose(lm, np.log1p(-p))
    assert not (g.centres[idx][:, 0] > 4).any()  # nothing seen through or in the wall


def test_task_footprint_certain_look_stays_finite():
    g = grid()
    fp = Footprints(g, TaskSensor(kind="task", radius=1.5))
    idx, p, lm = fp.get(g.cell_of((5.5, 5.5)))
    assert len(idx) == 9 and np.isfinite(lm).all() and (p > 0.999).all()


def test_planners_on_one_map_share_its_geometry_and_it_goes_with_the_map():
    g = grid([(5, 5, 7, 7)])
    sensor, other = (ScoutSensor(kind="scout", range=3.0, visibility=[(0.0, 0.9), (3.0, 0.3)],
                                 p_detect=0.9, p_false=0.1) for _ in range(2))
    fp, motion = shared_footprints(g, sensor), shared_motion(g, 2.0, 8)
    assert shared_footprints(g, sensor) is fp and shared_motion(g, 2.0, 8) is motion
    assert shared_motion(g, 2.5, 8) is not motion
    assert shared_footprints(g, other) is not fp  # another sensor object
    learnt = g.with_obstacles([0])  # a robot's new map: its own geometry, none of the old
    assert shared_footprints(learnt, sensor) is not fp
    fp.get(30)
    alive = weakref.ref(g)
    del g, fp, motion, learnt
    gc.collect()
    assert alive() is None  # the cache does not keep a map alive
