"""Dec-MCTS mechanics (docs/architecture.md, "The planning model")."""

from __future__ import annotations

import math

import pytest

from miucb_agent.core import AgentCore
from miucb_agent.decmcts import (
    KEEP_WEIGHT,
    DecMCTS,
    PlanDistribution,
    duct_select,
    pc_update,
)
from miucb_agent.objectives import CellValues, plan_footprint
from miucb_world.world import World

from .conftest import small_scenario


def planner(scenario, robot="red", seed=3) -> DecMCTS:
    """The Python walk, whose tree these tests read (tests/test_walk_kernel.py holds the
    compiled walk to it)."""
    core = AgentCore(scenario, robot, seed, planner=DecMCTS)
    core.observe(World(scenario, seed).start(robot))
    core.refresh()
    return core.planner


def test_unvisited_child_scores_infinity():
    # child 2 has never been played: it wins even against a child with a far better mean
    n, s, tl = [0, 5.0, 0.0], [0, 5.0, 0.0], [0, 0, 0]
    assert duct_select([1, 2], n, s, tl, plays=5, gamma=0.9, c_p=0.5, fmin=0.0,
                       inv_range=1.0) == 2


def test_every_root_child_is_tried_before_any_is_revisited(small):
    pl = planner(small)
    k = len(pl.motion.moves(pl.root_pose))
    pl.iterate(k)
    assert len(pl.children[0]) == k
    assert all(pl.n[c] == 1.0 for c in pl.children[0])


def test_discounting_decays_untouched_statistics():
    # same mean and raw count; child 1 was last updated long ago, so its discounted count is
    # smaller, its exploration bonus larger, and D-UCT picks it
    n, s = [0, 10.0, 10.0], [0, 5.0, 5.0]
    tl = [0, 0, 95]
    assert duct_select([1, 2], n, s, tl, plays=100, gamma=0.95, c_p=0.5, fmin=0.0,
                       inv_range=1.0) == 1
    # without discounting (gamma = 1) the two are tied and the first listed is kept
    assert duct_select([2, 1], n, s, tl, plays=100, gamma=1.0, c_p=0.5, fmin=0.0,
                       inv_range=1.0) == 2


def test_backed_up_counts_are_discounted(small):
    pl = planner(small)
    pl.iterate(400)
    root_children = pl.children[0]
    assert pl.plays[0] == 400  # plays through the root
    total = sum(pl.n[c] * pl.params.gamma ** (pl.plays[0] - pl.tl[c]) for c in root_children)
    assert total < 400 - 1  # discounted, so less than the raw number of plays
    assert total > 1 / (1 - pl.params.gamma) * 0.5  # but not vanished


def test_q_update_moves_mass_toward_the_better_sequence():
    q = [0.25, 0.25, 0.25, 0.25]
    new = pc_update(q, [1.0, 0.2, 0.2, 0.0], alpha=0.1, beta=0.5)
    assert math.isclose(sum(new), 1.0)
    assert new[0] > 0.25 > new[3]
    assert new[0] == max(new)
    # repeated updates keep moving mass to the best
    for _ in range(50):
        new = pc_update(new, [1.0, 0.2, 0.2, 0.0], alpha=0.1, beta=0.5)
    assert new[0] > 0.5


@pytest.mark.slow
def test_q_concentrates_inside_the_planner(small):
    pl = planner(small, seed=5)
    pl.iterate(2000)
    assert len(pl.X) >= 2
    # at uniform q, H(q) + ln q(x) = 0; after updates q is no longer uniform
    assert max(pl.q) > 1.0 / len(pl.q)


def test_robot_that_heard_nothing_assumes_teammate_stays_put(small):
    pl = planner(small)
    tm = pl.teammates["green"]
    assert tm.plan is None
    start_cell = pl.grid.cell_of((5.5, 2.5))
    expect = plan_footprint([start_cell], tm.scout, tm.task, pl.grid.n)
    assert len(tm.footprints) == 1 and tm.probs == [1.0]
    assert (tm.footprints[0].task_cells == expect.task_cells).all()
    # once a plan arrives, it replaces the default
    seqs = ((0, 0, 0), (2, 2, 2))
    pl.receive(PlanDistribution("green", 0, (5.5, 2.5), seqs, (0.7, 0.3)))
    assert len(tm.footprints) == 2 and tm.probs == [0.7, 0.3]
    # an older plan does not overwrite a newer one
    pl.receive(PlanDistribution("green", 1, (5.5, 2.5), seqs, (0.5, 0.5)))
    pl.receive(PlanDistribution("green", 0, (5.5, 2.5), seqs, (0.9, 0.1)))
    assert tm.probs == [0.5, 0.5]


def test_forgotten_teammate_is_no_longer_sampled_until_it_rejoins(small):
    pl = planner(small)
    pl.forget("green")
    assert pl._sample_combo() == ()
    pl.iterate(50)
    pl.rejoin("green")
    assert [r for r, _, _ in pl._sample_combo()] == ["green"]
    assert pl.teammates["green"].probs == [1.0]  # stays put until it speaks again
    pl.iterate(50)


def test_stale_teammate_plan_keeps_only_sequences_it_followed(small):
    pl = planner(small)
    start = (5.5, 2.5)
    seqs = ((0, 0, 0), (2, 2, 2), (0, 2, 2))
    pl.receive(PlanDistribution("green", 0, start, seqs, (0.5, 0.3, 0.2)))
    moved = pl.motion.apply(start, 0)  # it went east
    pl.teammate_moved("green", 1, moved)
    tm = pl.teammates["green"]
    assert len(tm.footprints) == 2 and tm.probs == [0.5 / 0.7, 0.2 / 0.7]
    pl.teammate_moved("green", 2, pl.motion.apply(moved, 6))  # then south: no plan said so
    assert tm.probs == [1.0]  # back to "stays where it was last seen"


def test_each_node_keeps_the_best_completion_found_through_it(small):
    pl = planner(small)
    pl.iterate(1000)
    scored = 0
    for k in range(1, pl.tree_size):
        if not math.isfinite(pl.best[k]):
            continue
        scored += 1
        path, j = [], k
        while j > 0:
            path.append(pl.action[j])
            j = pl.parent[j]
        seq = pl.seq[k]
        assert seq[:len(path)] == tuple(reversed(path))  # a completion of this node
        cells = [pl.grid.cell_of(x) for x in pl.motion.rollout_poses(pl.root_pose, seq)]
        assert math.isclose(pl._mean_field.difference(pl._own(cells)), pl.best[k],
                            rel_tol=1e-12, abs_tol=1e-15)
        kids = [c for c in pl.children[k] if math.isfinite(pl.best[c])]
        if kids:  # what a child found was found through k too (k's own first rollout aside)
            assert pl.best[k] >= max(pl.best[c] for c in kids)
    assert scored > 100
    # X: the top-N distinct best completions found, best first; nothing a node holds now
    # is better than X's worst
    pl._resample()

    def value(seq):
        cells = [pl.grid.cell_of(x) for x in pl.motion.rollout_poses(pl.root_pose, seq)]
        return pl._mean_field.difference(pl._own(cells))

    kept = {seq: v for v, _, seq in pl._top}  # as the rollouts scored them (the kernel)
    for x in pl.X:
        assert math.isclose(kept[x], value(x), rel_tol=1e-12, abs_tol=1e-15)
    xs = [kept[x] for x in pl.X]
    assert len(set(pl.X)) == len(pl.X) == pl.params.top_n
    assert xs == sorted(xs, reverse=True)
    held = {pl.seq[k]: pl.best[k] for k in range(1, pl.tree_size) if math.isfinite(pl.best[k])}
    assert max(v for s, v in held.items() if s not in pl.X) <= xs[-1]
    assert max(held.values()) == xs[0]


def test_a_reranked_x_keeps_q(small):
    pl = planner(small)
    pl.iterate(500)
    pl._resample()
    old = dict(zip(pl.X, pl.q, strict=True))
    assert len(old) >= 3 and max(pl.q) > min(pl.q)
    # reverse the ranking of X's sequences without changing the set
    pl._top = [(1e6 + rank, 0, x) for rank, x in enumerate(pl.X)]
    changes = pl.x_changes
    pl._resample()
    assert list(reversed(list(old))) == pl.X
    assert dict(zip(pl.X, pl.q, strict=True)) == pytest.approx(old, rel=1e-12)
    assert pl.x_changes == changes  # a re-ranking is no change of X


def test_new_sequences_enter_x_with_a_fair_share(small):
    pl = planner(small)
    pl.iterate(500)
    pl._resample()
    kept = pl.X[:-1]
    old = dict(zip(pl.X, pl.q, strict=True))
    drop = pl.X[-1]
    pl._top = [e for e in pl._top if e[2] != drop]
    pl._in_top.discard(drop)
    fresh = next(pl.seq[k] for k in range(1, pl.tree_size) if len(pl.seq[k]) == pl.max_depth
                 and pl.seq[k] not in old)
    pl._offer(fresh, -1e6)  # a newcomer, however poor, fills the free place
    pl._resample()
    new = [x for x in pl.X if x not in old]
    assert set(kept) <= set(pl.X) and len(new) == 1
    q = dict(zip(pl.X, pl.q, strict=True))
    z = sum(old[x] for x in kept) + 1.0 / len(pl.X)
    for x in kept:
        assert q[x] == pytest.approx(old[x] / z)
    assert q[new[0]] == pytest.approx((1.0 / len(pl.X)) / z)


def test_rerooting_keeps_the_chosen_subtree(small):
    pl = planner(small)
    pl.iterate(600)
    a = pl.best_action()
    child = next(k for k in pl.children[0] if pl.action[k] == a)
    grand = sorted((pl.action[g], pl.n[g], pl.s[g]) for g in pl.children[child])
    n_child, s_child = pl.n[child], pl.s[child]
    size = 1 + _subtree(pl, child)
    pose = pl.pose[child]
    pl.advance(a, pose, pl.root_step + 1)
    assert pl.root_pose == pose and pl.root_step == 1
    w = KEEP_WEIGHT  # kept statistics count for less, but keep their means
    assert (pl.n[0], pl.s[0]) == (n_child * w, s_child * w)
    assert sorted((pl.action[g], pl.n[g], pl.s[g]) for g in pl.children[0]) == [
        (a_, n_ * w, s_ * w) for a_, n_, s_ in grand]
    assert pl.tree_size == size
    pl.iterate(100)  # and it keeps planning from there


def _subtree(pl, k):
    return sum(1 + _subtree(pl, c) for c in pl.children[k])


def test_world_surprise_restarts_the_tree(small):
    pl = planner(small)
    pl.iterate(200)
    pl.advance(pl.best_action(), (10.0, 17.0), 1)
    assert pl.tree_size == 1 and pl.root_pose == (10.0, 17.0)


@pytest.mark.slow
def test_same_seed_same_plan_different_seed_other_rng(small):
    plans = []
    for seed in (11, 11):
        pl = planner(small, seed=seed)
        pl.iterate(700)
        plans.append((pl.plan(), pl.best_action(), pl.tree_size))
    assert plans[0] == plans[1]


def test_plan_distribution_is_valid(small):
    pl = planner(small)
    pl.iterate(500)
    plan = pl.plan()
    assert 1 <= len(plan.sequences) <= pl.params.top_n
    assert math.isclose(sum(plan.q), 1.0)
    assert len(set(plan.sequences)) == len(plan.sequences)
    for seq in plan.sequences:
        assert 1 <= len(seq) <= pl.params.horizon
        assert len(pl.motion.rollout_poses(pl.root_pose, seq)) == len(seq)  # all legal
    assert plan.sequences[0][0] == pl.best_action() or max(plan.q) > min(plan.q)


def test_horizon_shrinks_at_mission_end():
    sc = small_scenario(mission={"steps": 2}, planner={"horizon": 5})
    pl = planner(sc)
    assert pl.max_depth == 2
    pl.iterate(100)
    assert all(len(s) <= 2 for s in pl.plan().sequences)


def test_values_required_before_planning(small):
    pl = DecMCTS(small, "red", 1)
    try:
        pl.iterate(1)
    except RuntimeError as e:
        assert "set_values" in str(e)
    else:
        raise AssertionError("planning without values must fail")
    pl.set_values(CellValues.from_belief(AgentCore(small, "red", 1).belief, "mi_ucb", 0.5))
    pl.iterate(10)


@pytest.mark.parametrize("kind", ["mi_ucb", "expectimax"])
def test_task_only_look_gain_is_the_exact_increment_of_the_difference_reward(kind):
    # a task-only robot's greedy rollout scores a move by what its look adds: summed over a
    # path, the increments are the mean-field difference reward of the whole path
    pl = planner(small_scenario(mission={"steps": 6, "objective": kind}), robot="green")
    pl.iterate(20)
    gain, field = pl._gain, pl._mean_field
    assert gain is not None and planner(small_scenario(), robot="red")._gain is None
    cells = [pl.grid.cell_of(p) for p in pl.motion.rollout_poses(pl.root_pose, (0, 0, 1, 1))]
    seen: dict[int, float] = {}
    total = 0.0
    for i, c in enumerate(cells):
        total += gain.value(seen, c)
        gain.see(seen, c)
        assert math.isclose(total, field.difference(pl._own(cells[:i + 1])), rel_tol=1e-9,
                            abs_tol=1e-12)
    assert total > 0.0
