"""Dec-MCTS with its tree walk compiled (kernels.py, numba): the planner every agent
runs. It makes the same plans as `KernelScoredDecMCTS` (the Python walk scored by the same
kernel), bit for bit (tests/test_walk_kernel.py plays the two through whole missions), from a
tree held in numpy arrays instead of Python lists.

The Python side keeps what is rare or needs Python's own floats: the teammate epoch (potential,
hotspots, mean field), the q update and X resample, and filling the kernel's tables when a call
reports one missing (a pose's legal moves, a cell's ring, a hotspot move, a task-only robot's
camera footprint, a teammate field under the exact MI, a cell's footprints). `DecMCTS`
(numpy-scored) stays the reference the algorithm's tests read; `miucb bench` times all three.
"""

from __future__ import annotations

import math
import random
from types import SimpleNamespace

import numpy as np

from miucb_world.kernel.geometry import Pose
from miucb_world.kernel.scenario import RobotSpec
from miucb_world.kernel.sensing import HOLD

from . import kernels as kern
from .decmcts import (
    EVAL_CACHE_MAX,
    FOLLOW,
    GAIN_POTENTIAL,
    GOAL_SHARE,
    GOALS,
    KEEP_WEIGHT,
    MOMENTUM,
)
from .decmcts_scored import KernelScoredDecMCTS
from .mersenne import SharedRandom
from .objectives import PlanFootprint

POOL_BYTES = 16 << 20  # teammate fields the kernel keeps per teammate epoch
# poses the tables may hold before they are made again from the kept tree's (a long mission
# visits ever new poses: unbounded, the tables grew by ~16 MiB per 100 steps in the soak).
# The bound holds many steps' worth of the poses a robot's tree and rollouts reach from its
# root (the soak's agents met about 100 new ones a step), so the tables are made again every
# 80 steps or so, at the cost of the kept nodes' moves; with doubling, the tables take up to
# 16,384 rows of about 370 bytes (6 MiB) whatever the mission's length. 65,536 (the first
# bound) was reached only after ~700 steps, and the tables grew until then
POSE_TABLE_MAX = 1 << 13
_NO_CELLS, _NO_LOGMISS = np.zeros(0, dtype=np.int64), np.zeros(0)


def _grown(a: np.ndarray, size: int, axis: int, fill) -> np.ndarray:
    """`a` with room for at least `size` entries along `axis` (doubling), new ones `fill`."""
    have = a.shape[axis]
    if size <= have:
        return a
    shape = list(a.shape)
    shape[axis] = max(size, 2 * have)
    out = np.full(shape, fill, dtype=a.dtype)
    out[tuple(slice(0, n) for n in a.shape)] = a
    return out


class CompiledDecMCTS(KernelScoredDecMCTS):
    """`KernelScoredDecMCTS` with `_grow` run by the compiled walk, a batch of rollouts per call."""

    pose_table_max = POSE_TABLE_MAX  # the tables are caches: made again, the plans are the same

    def __init__(self, *args, **kwargs):
        self._grow_batch, self._store_field, self._slot_of = kern.grow, kern.store_field, \
            kern.slot_of
        self._raw_for, self._raw, self._evals_gen = None, {}, 0
        self._score_lazy, self._score_many = kern.score_lazy, kern.score_lazy_many
        self._draw_combos = kern.draw_combos
        self._meta = np.zeros(kern.META, dtype=np.int64)
        self._fm = np.zeros(2)
        self._tables_for = None  # the motion model the pose and ring tables were made with
        super().__init__(*args, **kwargs)
        h, k = self.params.horizon, self.motion.headings
        self._path = np.zeros(h + 1, dtype=np.int64)
        self._cells = np.zeros(h, dtype=np.int64)
        self._acts = np.zeros(h, dtype=np.int64)
        self._unt = np.zeros(k, dtype=np.int64)
        self._combo = np.zeros(max(1, len(self.scenario.robots)), dtype=np.int64)
        self._rng_snap = np.zeros_like(self._rng.state)
        self._prm = np.array([self.params.gamma, self.params.c_p, self.params.rollout_random,
                              self.motion.step, FOLLOW, GOAL_SHARE, MOMENTUM, GAIN_POTENTIAL,
                              1.0])
        self._vals, self._ok = np.zeros(k), np.zeros(k, dtype=np.int64)

    # ---- the shared random stream ---------------------------------------------------------
    @property
    def rng(self) -> SharedRandom:
        return self._rng

    @rng.setter
    def rng(self, r: random.Random | SharedRandom) -> None:
        self._rng = r if isinstance(r, SharedRandom) else SharedRandom(r)

    # ---- tables of poses and rings (kept for the map) -------------------------------------
    def _new_tables(self) -> None:
        k, n = self.motion.headings, self.grid.n
        self._tables_for = self.motion
        self.tables_made = getattr(self, "tables_made", 0) + 1
        self._pose_id: dict[Pose, int] = {}
        self._poses: list[Pose] = []
        self._pm_n = np.full(256, -1, dtype=np.int64)
        self._pm_a = np.zeros((256, k), dtype=np.int64)
        self._pm_p = np.zeros((256, k), dtype=np.int64)
        self._pm_c = np.zeros((256, k), dtype=np.int64)
        self._pose_xy = np.zeros((256, 2))
        self._rk_epoch = np.full(256, -1, dtype=np.int64)
        self._rk = np.zeros((256, k), dtype=np.int64)
        self._gm_epoch = np.full(256, -1, dtype=np.int64)
        self._gm = np.zeros((256, GOALS), dtype=np.int64)
        self._ring_start = np.full(n, -1, dtype=np.int64)
        self._ring_len = np.zeros(n, dtype=np.int64)
        self._ring_cells = np.zeros(1024, dtype=np.int64)
        self._ring_used = 0
        self._near = np.zeros(n, dtype=np.int64)

    def _pid(self, pose: Pose) -> int:
        i = self._pose_id.get(pose)
        if i is None:
            i = self._pose_id[pose] = len(self._poses)
            self._poses.append(pose)
            if i >= len(self._pm_n):
                size = i + 1
                self._pm_n = _grown(self._pm_n, size, 0, -1)
                self._pm_a, self._pm_p, self._pm_c, self._rk = (
                    _grown(a, size, 0, 0) for a in (self._pm_a, self._pm_p, self._pm_c, self._rk))
                self._pose_xy = _grown(self._pose_xy, size, 0, 0.0)
                self._rk_epoch = _grown(self._rk_epoch, size, 0, -1)
                self._gm_epoch = _grown(self._gm_epoch, size, 0, -1)
                self._gm = _grown(self._gm, size, 0, 0)
            self._pose_xy[i] = pose
        return i

    def _fill_moves(self, p: int) -> None:
        moves = self.motion.moves(self._poses[p])
        k = len(moves)
        if k:  # a row each, at once (numpy's item assignments cost more than the moves)
            ids = [self._pid(nxt) for _, nxt, _ in moves]
            self._pm_a[p, :k] = [a for a, _, _ in moves]
            self._pm_p[p, :k] = ids
            self._pm_c[p, :k] = [c for _, _, c in moves]
        self._pm_n[p] = k

    def _fill_ring(self, c: int) -> None:
        ring = self._ring(c)
        end = self._ring_used + len(ring)
        self._ring_cells = _grown(self._ring_cells, end, 0, 0)
        self._ring_cells[self._ring_used:end] = ring
        self._ring_start[c], self._ring_len[c] = self._ring_used, len(ring)
        self._ring_used = end

    def _fill_goal(self, p: int, goal: int) -> None:
        pose = self._poses[p]
        mv = (self._ranked.get(pose) or self._ranked_moves(pose))[0]
        m = self._toward(pose, goal, mv)
        self._gm[p, goal] = -1 if m is None else next(
            j for j in range(self._pm_n[p]) if self._pm_a[p, j] == m[0])

    # ---- the tree -------------------------------------------------------------------------
    def reset(self, pose: Pose, step: int) -> None:
        """Forget the tree; start from `pose` at mission step `step`."""
        if self._tables_for is not self.motion:
            self._new_tables()
        self.root_pose, self.root_step = pose, step
        cap, h, k = 1024, self.params.horizon, self.motion.headings
        ti = np.full((kern.TREE_ROWS, cap), -1, dtype=np.int64)
        ti[kern.ACTION, 0] = HOLD
        ti[kern.POSE, 0] = self._pid(pose)
        ti[kern.CELL, 0] = self.grid.cell_of(pose)
        ti[[kern.DEPTH, kern.TL, kern.PLAYS, kern.SEQLEN], 0] = 0
        self._ti, self._tf = ti, np.zeros((3, cap))
        self._untried = np.zeros((cap, k), dtype=np.int64)
        self._seq = np.zeros((cap, h), dtype=np.int64)
        self._meta[kern.M_SIZE] = 1
        self._new_epoch()

    def _capacity(self, size: int) -> None:
        if size > self._ti.shape[1]:
            self._ti = _grown(self._ti, size, 1, -1)
            self._tf = _grown(self._tf, size, 1, 0.0)
            self._untried = _grown(self._untried, size, 0, 0)
            self._seq = _grown(self._seq, size, 0, 0)

    @property
    def tree_size(self) -> int:
        return int(self._meta[kern.M_SIZE])

    def _children(self, node: int) -> list[int]:
        out, j = [], int(self._ti[kern.FIRST, node])
        while j >= 0:
            out.append(j)
            j = int(self._ti[kern.NEXT, j])
        return out

    def _forget_bests(self) -> None:
        self._tf[kern.BEST, :self.tree_size] = -math.inf
        self._meta[kern.M_TOP] = 0
        self._top_val = np.zeros(self.params.top_n)
        self._top_ev = np.zeros(self.params.top_n, dtype=np.int64)
        self._top_seq = np.zeros((self.params.top_n, self.params.horizon), dtype=np.int64)
        self._top_len = np.zeros(self.params.top_n, dtype=np.int64)

    def _top_sequences(self) -> list[tuple[int, ...]]:
        entries = [(float(self._top_val[t]), -int(self._top_ev[t]),
                    tuple(self._top_seq[t, :self._top_len[t]].tolist()))
                   for t in range(int(self._meta[kern.M_TOP]))]
        return [seq for _, _, seq in sorted(entries, reverse=True)]

    def best_action(self) -> int:
        seq = self.chosen()
        if seq:
            return seq[0]
        kids = self._children(0)
        if kids:
            return int(self._ti[kern.ACTION, max(kids, key=lambda k: self._tf[kern.NV, k])])
        moves = self.motion.moves(self.root_pose)
        return moves[0][0] if moves else HOLD

    def advance(self, action: int, pose: Pose, step: int) -> None:
        """`DecMCTS.advance` on the arrays: the chosen child's subtree becomes the tree."""
        ti = self._ti
        child = next((k for k in self._children(0) if ti[kern.ACTION, k] == action), None)
        if child is None or self._poses[ti[kern.POSE, child]] != pose:
            self.reset(pose, step)
            return
        keep = [child]
        for k in keep:  # breadth-first, children in creation order
            keep.extend(self._children(k))
        keep = np.array(keep, dtype=np.int64)
        new_id = np.full(self.tree_size, -1, dtype=np.int64)
        new_id[keep] = np.arange(len(keep))
        t = ti[:, keep]
        for row in (kern.PARENT, kern.FIRST, kern.LAST, kern.NEXT):
            t[row] = np.where(t[row] >= 0, new_id[t[row]], -1)
        t[kern.DEPTH] -= t[kern.DEPTH, 0]
        f = self._tf[:, keep]
        f[kern.NV] *= KEEP_WEIGHT
        f[kern.S] *= KEEP_WEIGHT
        self._meta[kern.M_SIZE] = len(keep)
        cap = max(1024, 2 * len(keep))
        self._ti = _grown(t, cap, 1, -1)
        self._tf = _grown(f, cap, 1, 0.0)
        self._untried = _grown(self._untried[keep], cap, 0, 0)
        self._seq = _grown(self._seq[keep], cap, 0, 0)
        if len(self._poses) > self.pose_table_max:  # made again, holding the kept nodes' poses
            old = self._poses
            self._new_tables()
            kept = [self._pid(old[q]) for q in self._ti[kern.POSE, :len(keep)].tolist()]
            self._ti[kern.POSE, :len(keep)] = kept
            for q in dict.fromkeys(kept):  # the walk expects an expanded node's moves known
                self._fill_moves(q)
        self.root_pose, self.root_step = pose, step
        self._new_epoch()

    # ---- a task-only robot's look gain (per root: its footprints in window cells) ---------
    def _new_epoch(self) -> None:
        super()._new_epoch()
        n, w = self.grid.n, len(self.window)
        self._task_only = self.task is not None and self.scout is None
        if self._task_only:
            self._lk = np.full((n, 2), -1, dtype=np.int64)
            self._lj = np.zeros(1024, dtype=np.int64)
            self._lp = np.zeros(1024)
            self._lused = 0
            self._lepoch = np.full(n, -1, dtype=np.int64)
            self._lunseen = np.zeros(n)
            self._seen_at = np.zeros(w, dtype=np.int64)
            self._seen = np.zeros(w)
        else:
            self._lk = np.full((1, 2), -1, dtype=np.int64)
            self._lj, self._lp = np.zeros(1, dtype=np.int64), np.zeros(1)
            self._lepoch, self._lunseen = np.zeros(1, dtype=np.int64), np.zeros(1)
            self._seen_at, self._seen = np.zeros(1, dtype=np.int64), np.zeros(1)
        self._lt, self._lhas = np.zeros(len(self._lj)), np.zeros(len(self._lj), dtype=np.int64)
        self._az = self._zz = np.zeros(1)

    def _fill_look(self, c: int) -> None:
        idx, p, _ = self._task_w.get(c)
        end = self._lused + len(idx)
        if end > len(self._lj):
            self._lj = _grown(self._lj, end, 0, 0)
            self._lp = _grown(self._lp, end, 0, 0.0)
            self._lt = _grown(self._lt, end, 0, 0.0)
            self._lhas = _grown(self._lhas, end, 0, 0)
        self._lj[self._lused:end], self._lp[self._lused:end] = idx, p
        self._lk[c] = self._lused, len(idx)
        self._lused = end

    # ---- the teammates' epoch -------------------------------------------------------------
    def _teammate_epoch(self) -> None:
        super()._teammate_epoch()
        if self._task_only:  # `_LookGain`'s values: the mean field's z and the objective's
            field = self._mean_field
            self._cgf = field.base is not None
            self._prm[kern.P_GAIN_DELTA] = field.values.delta if self._cgf else 1.0
            self._az, self._zz = field.values.a, field.z
        else:
            self._cgf = False
        self._meta[kern.M_EPOCH] += 1
        self._hcell = np.ascontiguousarray(self._h[self.g2l])
        pts, cum = self._goals
        self._goal_xy = np.array(pts, dtype=float).reshape(-1, 2)
        self._goal_cum = np.array(cum, dtype=float)
        tms = self._in_reach()
        self._tm_np = np.array([len(tm.cum) for tm in tms], dtype=np.int64)
        self._tm_cum = np.zeros((len(tms), max([len(tm.cum) for tm in tms], default=1)))
        for t, tm in enumerate(tms):
            self._tm_cum[t, :len(tm.cum)] = tm.cum
        self._tm_ids = [(tm.robot, tm.version) for tm in tms]
        self._tm_key = tuple(self._tm_ids)  # `_combos`' key for these teammates
        v, (rows, w) = self._local_values, self._mean_packed.shape
        if v.exact:  # fields built by Python (`_packed_exact`), kept in a pool
            slots = int(max(8, min(4096, POOL_BYTES // (rows * w * 8))))
            self._pool = np.empty((slots, rows, w))
            self._pool_key = np.zeros((slots, len(self._combo)), dtype=np.int64)
            self._ht = np.full(1 << (2 * slots - 1).bit_length(), -1, dtype=np.int64)
            self._pool_used = 0
            sc = self._scorer
            if sc.pmf.shape[1] < rows - 1:
                sc.pmf = np.zeros((len(sc.cnt), rows - 1))
            self._ds = self._dt = np.zeros((0, 1, 1))
            self._info = self._zw = np.zeros(1)
        else:  # fields made by the kernel where a rollout looks, from the dense plan rows
            self._pool = np.zeros((1, 1, 1))
            self._pool_key = np.zeros((1, 1), dtype=np.int64)
            self._ht = np.full(2, -1, dtype=np.int64)
            self._dense_stack(tms, w)
            self._info = v.info
            self._zw = v.open_p if v.kind in ("expectimax", "info") else v.a

    def _dense_stack(self, tms: list, w: int) -> None:
        """Every teammate plan's dense window log-miss (`KernelScoredDecMCTS._dense_plans`)
        stacked as (teammate, plan, cell) arrays; a teammate whose version is unchanged keeps
        its rows."""
        plans = max([len(tm.footprints) for tm in tms], default=1)
        shape = (len(tms), plans, w)
        robots = [tm.robot for tm in tms]
        if getattr(self, "_ds_for", None) is None or self._ds.shape != shape or \
                self._ds_for[0] != robots or self._ds_for[2] is not self.window:
            self._ds, self._dt = np.zeros(shape), np.zeros(shape)
            self._ds_for = (robots, [None] * len(tms), self.window)
        versions = self._ds_for[1]
        for t, tm in enumerate(tms):
            if versions[t] == tm.version:
                continue
            rows = self._dense_rows.get((tm.robot, tm.version)) or self._dense_plans(tm)
            k = len(rows[0])
            self._ds[t, :k], self._dt[t, :k] = rows
            self._ds[t, k:], self._dt[t, k:] = 0.0, 0.0
            versions[t] = tm.version

    def _forget_evaluations(self) -> None:
        """Also the per-x lists of them (`_update_distribution`), which only stand for what the
        cache holds."""
        super()._forget_evaluations()
        self._raw = {}
        self._evals_gen += 1

    def _evaluate_all(self, seq: tuple[int, ...], combos: list[tuple]) -> list[float]:
        """`[self._evaluate(seq, c) for c in combos]`, the ones the cache misses scored in one
        kernel call (the own plan's looks accumulated once, f_a alone folded per combo); the
        cache and the count of evaluations then go as the calls one by one would have."""
        if self._local_values.exact or self._pc_key != self._tm_key:  # not this epoch's
            return [self._evaluate(seq, c) for c in combos]
        cache = self._eval_cache
        keys = [(seq, c) for c in combos]
        got = [cache.get(k) for k in keys]  # each key hashed once where the cache has it
        need = list(dict.fromkeys(c for c, v in zip(combos, got, strict=True) if v is None))
        if not need:
            return got
        fresh = dict(zip(need, self._values_against(self._own_cells(seq), need), strict=True))
        out, gen = [], self._evals_gen
        for key, v in zip(keys, got, strict=True):
            if v is None or gen != self._evals_gen:  # a miss, a repeat of one, or emptied since
                v = cache.get(key)
                if v is None:
                    v = fresh.get(key[1])
                    if v is None:  # the cache was emptied since (it holds at most 50,000)
                        v = self._plan_value(self._own_cells(seq), key[1])
                    self.evaluations += 1
                    if len(cache) > EVAL_CACHE_MAX:
                        self._forget_evaluations()
                    cache[key] = v
            out.append(v)
        return out

    def _own_cells(self, seq: tuple[int, ...]) -> list[int]:
        own = self._own_cache.get(seq)
        if own is None:
            own = self._own_cache[seq] = [c for _, c in self.motion.rollout(self.root_pose, seq)]
        return own

    def _values_against(self, own: list[int], combos: list[tuple]) -> list[float]:
        """f_a of the own plan through cells `own` against each teammate combo."""
        sc = self._scorer
        cells = np.array(own, dtype=np.int64)
        idx = np.array([[i for _, _, i in c] for c in combos], dtype=np.int64).reshape(
            len(combos), len(self._tm_ids))
        out = np.empty(len(combos))
        sc.until_filled(lambda: self._score_many(
            cells, sc.table, sc.idx, sc.lm, self.g2l, self._ds, self._dt, idx, self._info,
            self._zw, self._mean_packed, sc.av, sc.acc, sc.touched, sc.mode, sc.delta, out))
        return out.tolist()

    def _plan_value(self, own: list[int], combo: tuple) -> float:
        """`KernelScoredDecMCTS._plan_value` by the lazy-field kernel (the exact MI keeps the
        pool)."""
        if self._local_values.exact or [(r, v) for r, v, _ in combo] != self._tm_ids:
            return super()._plan_value(own, combo)
        sc = self._scorer
        cells = np.array(own, dtype=np.int64)
        idx = np.array([i for _, _, i in combo], dtype=np.int64)
        return sc.until_filled(lambda: self._score_lazy(
            cells, sc.table, sc.idx, sc.lm, self.g2l, self._ds, self._dt, idx, self._info,
            self._zw, self._mean_packed, sc.av, sc.acc, sc.touched, sc.mode, sc.delta))[0]

    def _teammate_footprint(self, cells: list[int], tm) -> PlanFootprint:
        """`DecMCTS._teammate_footprint` with each union summed by the kernel (`kernels.union`:
        the same sums, in the same order, without a pass over the whole grid)."""
        if self._counts:
            return super()._teammate_footprint(cells, tm)
        if getattr(self, "_union_acc", None) is None or len(self._union_acc) != self.grid.n:
            n = self.grid.n
            self._union_acc, self._union_seen = np.zeros(n), np.zeros(n, dtype=np.int8)
        parts = []
        for fp in (tm.scout, tm.task):
            if fp is None or not cells:
                parts += [_NO_CELLS, _NO_LOGMISS]
                continue
            looks = [fp.get(c) for c in cells]
            if len(looks) == 1:
                parts += [looks[0][0], looks[0][2]]
                continue
            idx = np.concatenate([x[0] for x in looks])
            w = np.concatenate([x[2] for x in looks])
            out_i, out_w = np.empty(len(idx), dtype=np.int64), np.empty(len(idx))
            k = kern.union(idx, w, self._union_acc, self._union_seen,
                              np.empty(len(idx), dtype=np.int64), out_i, out_w)
            parts += [out_i[:k], out_w[:k]]
        return PlanFootprint(*parts, None)

    def _sample_combos(self, k: int) -> list[tuple]:
        """`DecMCTS._sample_combos` drawn by the kernel (the same numbers, in the same order)."""
        if self._ranked is None or tuple(
                (tm.robot, tm.version) for tm in self._in_reach()) != self._tm_key:
            return super()._sample_combos(k)
        out = np.zeros((k, len(self._tm_ids)), dtype=np.int64)
        self._draw_combos(self._rng.state, self._tm_cum, self._tm_np, out)
        return [tuple((r, v, i) for (r, v), i in zip(self._tm_ids, row, strict=True))
                for row in out.tolist()]

    def _fill_field(self, combo: np.ndarray) -> np.ndarray:
        """Build the field of teammate plans `combo` into the pool; returns it."""
        if self._pool_used == len(self._pool):  # full: start again
            self._ht[:] = -1
            self._pool_used = 0
        key = tuple((r, v, int(i)) for (r, v), i in zip(self._tm_ids, combo, strict=True))
        slot = self._pool_used
        self._pool[slot] = self._packed_field(key).packed
        self._store_field(combo, slot, self._pool_key, self._ht)
        self._pool_used += 1
        return self._pool[slot]

    def _field(self, combo: tuple) -> SimpleNamespace:
        """The teammates' field for one combo, from the pool the walk draws on under the
        exact MI (the q update and the rollouts share it): `KernelScoredDecMCTS._field`'s values."""
        if not self._local_values.exact or [(r, v) for r, v, _ in combo] != self._tm_ids:
            return super()._field(combo)
        idx = np.array([i for _, _, i in combo], dtype=np.int64)
        slot = self._slot_of(idx, len(idx), self._pool_key, self._ht)
        return SimpleNamespace(packed=self._pool[slot] if slot >= 0 else self._fill_field(idx))

    def _conditional(self, x: tuple[int, ...], combos: list[tuple[tuple, float]], lo: float,
                     inv: float) -> float:
        """`DecMCTS._conditional`, with x's evaluations against the current teammate samples
        kept as a list, so a new reward range re-sums them (the same sum, in the same order)
        without looking each up again; kept only while every pair is in the cache."""
        if self._raw_for is not combos:
            self._raw, self._raw_for = {}, combos
        r = self._raw.get(x)
        if r is None:
            gen = self._evals_gen
            r = self._evaluate_all(x, [c for c, _ in combos])
            if gen == self._evals_gen:
                self._raw[x] = r
        return sum([w * (f - lo) * inv for f, (_, w) in zip(r, combos, strict=True)])

    # ---- search ---------------------------------------------------------------------------
    def _walk(self, count: int) -> None:
        """`count` rollouts (`DecMCTS._grow` each) by the compiled walk."""
        meta, fm = self._meta, self._fm
        self._capacity(self.tree_size + count)
        meta[kern.M_EVALS] = self.evaluations
        fm[0], fm[1] = self.fmin, self.fmax
        sc = self._scorer
        dmax = self.max_depth
        resume = False
        while True:
            status = self._grow_batch(
                count, resume, self._rng.state, self._rng_snap, self._ti, self._tf,
                self._untried, self._seq, meta, fm, self._top_val, self._top_ev,
                self._top_seq, self._top_len, self.params.top_n, self._pm_n, self._pm_a,
                self._pm_p, self._pm_c, self._pose_xy, self._rk_epoch, self._rk,
                self._gm_epoch, self._gm, self._hcell, self._goal_xy, self._goal_cum,
                self._ring_start, self._ring_len, self._ring_cells, self._near, self._tm_cum,
                self._tm_np, self._ds, self._dt, self._info, self._zw, self._pool,
                self._pool_key, self._ht, sc.table, sc.idx, sc.lm,
                sc.pv, self.g2l, self._mean_packed, sc.av, sc.acc, sc.touched, sc.cnt, sc.pmf,
                sc.mode, sc.delta, self._prm, dmax, self._path, self._cells, self._acts,
                self._unt, self._combo, self._task_only, self._lk, self._lj, self._lp,
                self._lt, self._lhas, self._lepoch, self._lunseen, self._az, self._zz,
                self._cgf, self._seen_at, self._seen, self._vals, self._ok)
            count -= int(meta[kern.M_DONE])
            if status == kern.DONE:
                break
            arg0 = int(meta[kern.M_ARG0])
            resume = status in (kern.NEED_FIELD, kern.NEED_FOOTPRINT)
            if status == kern.NEED_MOVES:
                self._fill_moves(arg0)
            elif status == kern.NEED_RING:
                self._fill_ring(arg0)
            elif status == kern.NEED_GOAL:
                self._fill_goal(arg0, int(meta[kern.M_ARG1]))
            elif status == kern.NEED_LOOK:
                self._fill_look(arg0)
            elif status == kern.NEED_FIELD:
                self._fill_field(self._combo[:len(self._tm_ids)].copy())
            else:
                sc._fill(arg0)
                sc = self._scorer
        self.evaluations = int(meta[kern.M_EVALS])
        self.fmin, self.fmax = float(fm[0]), float(fm[1])

    def _grow_many(self, count: int) -> None:
        if self._ranked is None:
            self._teammate_epoch()
        self._walk(count)


def load_kernels() -> None:
    """Load (or compile) the kernels a few rollouts may not reach (teammate plan unions, the
    q update's batch of teammate draws), with the argument types the planner passes."""
    i, f = np.zeros(2, dtype=np.int64), np.zeros(2)
    kern.union(i, f, np.zeros(2), np.zeros(2, dtype=np.int8), np.zeros(2, dtype=np.int64),
               np.zeros(2, dtype=np.int64), np.zeros(2))
    kern.draw_combos(SharedRandom(random.Random(0)).state, np.ones((1, 1)), np.ones(1, np.int64),
                     np.zeros((1, 1), dtype=np.int64))


def planner_class(spec: RobotSpec) -> type[CompiledDecMCTS]:
    """The planner a robot runs: the compiled walk, whatever its roles."""
    return CompiledDecMCTS
