"""Objectives over joint plans: information gain, team visibility, the CGF, MI-UCB, expectimax,
and the difference reward each robot optimises (docs/architecture.md, "The planning model").

Two layers. The plain functions state the formulas over dense per-cell arrays and are what the
brute-force tests check. The planner's hot path uses `PlanFootprint` and `TeamField`: a robot's
difference reward only changes on the cells its own plan may see, so it is summed over those
cells against teammates' miss probabilities cached per sampled teammate plan.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from miucb_world.kernel.geometry import Footprints

E_MINUS_1 = math.e - 1.0
Objective = Literal["mi_ucb", "expectimax", "info"]


def binary_entropy(p: np.ndarray) -> np.ndarray:
    """H(p) in nats, 0 at p in {0, 1}."""
    p = np.asarray(p, dtype=float)
    q = 1.0 - p
    with np.errstate(divide="ignore", invalid="ignore"):
        h = -(np.where(p > 0, p * np.log(p), 0.0) + np.where(q > 0, q * np.log(q), 0.0))
    return h


def cell_information_gain(p: np.ndarray, p_detect: float, p_false: float) -> np.ndarray:
    """I(E_ij; y_ij) of one look: H(P(y)) - E_E H(P(y | E)), nats."""
    p = np.asarray(p, dtype=float)
    py = p * p_detect + (1.0 - p) * p_false
    i = binary_entropy(py) - (p * binary_entropy(p_detect) + (1 - p) * binary_entropy(p_false))
    return np.maximum(i, 0.0)  # >= 0 exactly; rounding alone can dip below


def union_visibility(p_looks: Sequence[np.ndarray]) -> np.ndarray:
    """P(seen at least once) per cell, over independent looks: 1 - prod (1 - p)."""
    miss = np.ones_like(np.asarray(p_looks[0], dtype=float))
    for p in p_looks:
        miss = miss * (1.0 - np.asarray(p, dtype=float))
    return 1.0 - miss


def cgf(p_confirm: np.ndarray) -> float:
    """log E exp R for R a sum of independent Bernoulli(p_confirm): sum log(1 + p (e - 1))."""
    return float(np.sum(np.log1p(np.asarray(p_confirm) * E_MINUS_1)))


def expected_reward(p_confirm: np.ndarray) -> float:
    return float(np.sum(p_confirm))


def mutual_information(p_seen_scout: np.ndarray, info: np.ndarray) -> float:
    """I(E; y^S) = sum_ij P(v_S(ij)) I_ij."""
    return float(np.dot(p_seen_scout, info))


def team_objective(kind: Objective, delta: float, p_seen_scout: np.ndarray,
                   p_seen_task: np.ndarray, info: np.ndarray, open_p: np.ndarray) -> float:
    """g(u): MI-UCB `I + delta * CGF`, or expectimax `E R`, from team visibility arrays."""
    p_confirm = p_seen_task * open_p
    if kind == "expectimax":
        return expected_reward(p_confirm)
    if kind == "info":
        raise ValueError("'info' is per robot (a scout values MI, a task-only robot E R), "
                         "not one team objective")
    return mutual_information(p_seen_scout, info) + delta * cgf(p_confirm)


@dataclass(frozen=True)
class CellValues:
    """What the belief makes each cell worth, recomputed once per belief change."""

    kind: Objective
    delta: float
    info: np.ndarray  # I_ij of one scout look
    open_p: np.ndarray  # P(unconfirmed target)
    a: np.ndarray  # open_p * (e - 1), the CGF's per-cell weight

    @classmethod
    def from_belief(cls, belief, kind: Objective, delta: float) -> CellValues:
        info = cell_information_gain(belief.p, belief.p_detect, belief.p_false)
        open_p = belief.open_reward
        return cls(kind, delta, info, open_p, open_p * E_MINUS_1)

    @property
    def n(self) -> int:
        return len(self.info)

    def restrict(self, window: np.ndarray) -> CellValues:
        """The same values on a subset of cells (a planner's window), indexed 0..len-1."""
        return CellValues(self.kind, self.delta, self.info[window], self.open_p[window],
                          self.a[window])


_EMPTY_I = np.zeros(0, dtype=np.int64)
_EMPTY_F = np.zeros(0)


@dataclass(frozen=True)
class PlanFootprint:
    """The cells one robot's plan may see, with summed log-miss: sparse, each cell once."""

    scout_cells: np.ndarray
    scout_logmiss: np.ndarray
    task_cells: np.ndarray
    task_logmiss: np.ndarray


def localize(fp: PlanFootprint, g2l: np.ndarray) -> PlanFootprint:
    """Re-index a footprint into a window (`g2l[c]` = local index, -1 outside); cells outside
    the window are dropped."""
    out = []
    for cells, lm in ((fp.scout_cells, fp.scout_logmiss), (fp.task_cells, fp.task_logmiss)):
        loc = g2l[cells]
        keep = loc >= 0
        out += [loc[keep], lm[keep]]
    return PlanFootprint(*out)


class WindowFootprints:
    """A sensor's per-cell footprints re-indexed into a window, cached per cell."""

    def __init__(self, fp: Footprints, g2l: np.ndarray):
        self.fp, self.g2l = fp, g2l
        self._cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def get(self, c: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        v = self._cache.get(c)
        if v is None:
            idx, p, lm = self.fp.get(c)
            loc = self.g2l[idx]
            keep = loc >= 0
            v = (loc[keep], p[keep], lm[keep])
            self._cache[c] = v
        return v


def _union(cells: Sequence[int], fp: Footprints | WindowFootprints | None,
           n: int) -> tuple[np.ndarray, np.ndarray]:
    if fp is None or len(cells) == 0:
        return _EMPTY_I, _EMPTY_F
    parts = [fp.get(c) for c in cells]
    if len(parts) == 1:
        return parts[0][0], parts[0][2]
    idx = np.concatenate([p[0] for p in parts])
    w = np.concatenate([p[2] for p in parts])
    total = np.bincount(idx, w, minlength=n)
    u = np.flatnonzero(total)
    return u, total[u]


def plan_footprint(cells: Sequence[int], scout: Footprints | WindowFootprints | None,
                   task: Footprints | WindowFootprints | None, n: int) -> PlanFootprint:
    """Footprint of a robot standing in `cells` in turn (its future poses)."""
    su, sl = _union(cells, scout, n)
    tu, tl = _union(cells, task, n)
    return PlanFootprint(su, sl, tu, tl)


class TeamField:
    """Teammates' joint plan seen from one robot: dense miss probabilities, folded with the cell
    values so that a difference reward needs only gathers on the robot's own cells."""

    def __init__(self, values: CellValues, others: Sequence[PlanFootprint],
                 miss: tuple[np.ndarray, np.ndarray] | None = None):
        """`others`: one plan per teammate; or give the teammates' joint (scout, task) miss
        probabilities per cell as `miss` instead (e.g. their means over plan distributions)."""
        if miss is None:
            n = values.n
            ls = np.zeros(n)
            lt = np.zeros(n)
            for f in others:
                ls[f.scout_cells] += f.scout_logmiss
                lt[f.task_cells] += f.task_logmiss
            miss = (np.exp(ls), np.exp(lt))
        miss_s, miss_t = miss
        self.values = values
        self.w_scout = miss_s * values.info  # MI still to gain per cell, if this robot sees it
        if values.kind in ("expectimax", "info"):
            self.z = miss_t * values.open_p
            self.base = None
        else:
            self.z = miss_t * values.a
            self.base = np.log1p(values.a - self.z)
        self.miss_scout = miss_s
        self.miss_task = miss_t
        self.nbytes = sum(x.nbytes for x in (self.w_scout, self.z, miss_s, miss_t)) + (
            0 if self.base is None else self.base.nbytes)

    def difference(self, own: PlanFootprint) -> float:
        """f_r = g(own, others) - g(nothing, others), summed over the cells own may see."""
        kind = self.values.kind
        if kind == "info" and len(own.scout_cells):  # a scout: information only
            return float(-np.dot(self.w_scout[own.scout_cells], np.expm1(own.scout_logmiss)))
        if self.base is None:  # expectimax: sum_u Mo_T p (1 - m_T)
            return float(-np.dot(self.z[own.task_cells], np.expm1(own.task_logmiss)))
        f = 0.0
        if len(own.scout_cells):
            f = float(-np.dot(self.w_scout[own.scout_cells], np.expm1(own.scout_logmiss)))
        if len(own.task_cells):
            u = own.task_cells
            a = self.values.a[u]
            gain = np.log1p(a - self.z[u] * np.exp(own.task_logmiss)) - self.base[u]
            f += self.values.delta * float(gain.sum())
        return f


def differences(a: TeamField, b: TeamField, own: PlanFootprint) -> tuple[float, float]:
    """`(a.difference(own), b.difference(own))` for two fields on the same cell values, with
    the own plan's share (its miss probabilities, its cells' weights) computed once: the
    planner scores every rollout against a sampled teammate plan and their mean field."""
    v = a.values
    sc, tc = own.scout_cells, own.task_cells
    if v.kind == "info" and len(sc):
        e = np.expm1(own.scout_logmiss)
        return float(-np.dot(a.w_scout[sc], e)), float(-np.dot(b.w_scout[sc], e))
    if a.base is None:  # expectimax (or info for a task-only robot)
        e = np.expm1(own.task_logmiss)
        return float(-np.dot(a.z[tc], e)), float(-np.dot(b.z[tc], e))
    fa = fb = 0.0
    if len(sc):
        e = np.expm1(own.scout_logmiss)
        fa, fb = float(-np.dot(a.w_scout[sc], e)), float(-np.dot(b.w_scout[sc], e))
    if len(tc):
        m = np.exp(own.task_logmiss)
        w = v.a[tc]
        fa += v.delta * float((np.log1p(w - a.z[tc] * m) - a.base[tc]).sum())
        fb += v.delta * float((np.log1p(w - b.z[tc] * m) - b.base[tc]).sum())
    return fa, fb


def plan_terms(values: CellValues, miss_scout: np.ndarray, miss_task: np.ndarray,
               own: PlanFootprint) -> tuple[float, float]:
    """MI-UCB's two terms of a robot's difference reward for its plan `own`, given its
    teammates' joint (scout, task) miss probabilities per cell: the information part
    `I(own, others) - I(others)` and `delta (CGF(own, others) - CGF(others))`, whatever
    objective chose the plan (so that methods can be compared on how they trade the two).
    Under mi_ucb their sum is `TeamField(values, (), (miss_scout, miss_task)).difference(own)`,
    the same operations in the same order."""
    sc, tc = own.scout_cells, own.task_cells
    mi = 0.0
    if len(sc):
        mi = float(-np.dot(miss_scout[sc] * values.info[sc], np.expm1(own.scout_logmiss)))
    cgf_part = 0.0
    if len(tc):
        a = values.a[tc]
        z = miss_task[tc] * a
        cgf_part = values.delta * float(
            (np.log1p(a - z * np.exp(own.task_logmiss)) - np.log1p(a - z)).sum())
    return mi, cgf_part


def dense_team_objective(values: CellValues, plans: Sequence[tuple[Sequence[int],
                         Footprints | None, Footprints | None]]) -> float:
    """g over a joint plan, the plain way: a dense visibility map per pose. The reference the
    fast path is tested against, and the baseline `miucb bench` times it against."""
    n = values.n
    looks_s = [np.zeros(n)]
    looks_t = [np.zeros(n)]
    for cells, scout, task in plans:
        for c in cells:
            if scout is not None:
                looks_s.append(scout.dense(c))
            if task is not None:
                looks_t.append(task.dense(c))
    return team_objective(values.kind, values.delta, union_visibility(looks_s),
                          union_visibility(looks_t), values.info, values.open_p)


class ExpectedDifference:
    """E_q[f_r]: the difference reward averaged exactly over every teammate's plan distribution
    (teammates' choices are independent). What a plan is worth to the team given what the
    others intend: the plan-quality bench scores the planner's chosen sequence with it.

    The information and expected-reward terms are linear in the teammates' joint miss
    probability, so its mean (a product of per-teammate means) is exact for them. The CGF term
    is not: it is summed over the joint support of the teammates' choices, on the own plan's
    task cells only (prod of distribution sizes rows: meant for a handful of teammates)."""

    def __init__(self, values: CellValues,
                 teammates: Sequence[tuple[Sequence[PlanFootprint], Sequence[float]]]):
        n = values.n
        self.values = values
        mean_s, mean_t = np.ones(n), np.ones(n)
        self._task: list[tuple[np.ndarray, np.ndarray]] = []  # (miss per plan x cell, probs)
        for fps, probs in teammates:
            w = np.asarray(probs, dtype=float) / float(np.sum(probs))
            ms, mt = np.ones((len(fps), n)), np.ones((len(fps), n))
            for k, f in enumerate(fps):
                ms[k, f.scout_cells] = np.exp(f.scout_logmiss)
                mt[k, f.task_cells] = np.exp(f.task_logmiss)
            mean_s *= w @ ms
            mean_t *= w @ mt
            self._task.append((mt, w))
        self.w_scout = mean_s * values.info
        self.z = mean_t * values.open_p

    def value(self, own: PlanFootprint) -> float:
        kind = self.values.kind
        scout = float(-np.dot(self.w_scout[own.scout_cells], np.expm1(own.scout_logmiss)))
        if kind == "info" and len(own.scout_cells):
            return scout
        if kind in ("expectimax", "info"):
            return float(-np.dot(self.z[own.task_cells], np.expm1(own.task_logmiss)))
        u = own.task_cells
        if not len(u):
            return scout
        miss, weight = np.ones((1, len(u))), np.ones(1)
        for mt, w in self._task:
            part = mt[:, u]
            if np.all(part == 1.0):  # this teammate never sees these cells
                continue
            miss = (miss[:, None, :] * part[None, :, :]).reshape(-1, len(u))
            weight = (weight[:, None] * w[None, :]).ravel()
        a = self.values.a[u]
        gain = np.log1p(a - a * miss * np.exp(own.task_logmiss)) - np.log1p(a - a * miss)
        return scout + self.values.delta * float(weight @ gain.sum(axis=1))
