"""Objectives over joint plans: information gain, team visibility, the CGF, MI-UCB, expectimax,
and the difference reward each robot optimises (docs/architecture.md, "The planning model").

`mi_ucb_exact` is MI-UCB with the scout term computed exactly over repeated looks: the paper's
`sum P(v) I` counts a cell seen by several looks once; the exact `I(E; y^S)` is, per cell, the
expectation over how many looks see it of the information of that many readings
(docs/planner.md, "The exact-MI objective").

Two layers. The plain functions state the formulas over dense per-cell arrays and are what the
brute-force tests check. The planner's hot path uses `PlanFootprint` and `TeamField`: a robot's
difference reward only changes on the cells its own plan may see, so it is summed over those
cells against teammates' miss probabilities cached per sampled teammate plan.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from miucb_world.kernel.geometry import Footprints
from miucb_world.kernel.numerics import dot, exp, expm1, log, log1p, logaddexp, vecmat

E_MINUS_1 = math.e - 1.0
Objective = Literal["mi_ucb", "mi_ucb_exact", "expectimax", "info"]
EXACT = "mi_ucb_exact"


def binary_entropy(p: np.ndarray) -> np.ndarray:
    """H(p) in nats, 0 at p in {0, 1}."""
    p = np.asarray(p, dtype=float)
    q = 1.0 - p
    with np.errstate(divide="ignore", invalid="ignore"):
        h = -(np.where(p > 0, p * log(p), 0.0) + np.where(q > 0, q * log(q), 0.0))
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
    return float(np.sum(log1p(np.asarray(p_confirm) * E_MINUS_1)))


def expected_reward(p_confirm: np.ndarray) -> float:
    return float(np.sum(p_confirm))


def mutual_information(p_seen_scout: np.ndarray, info: np.ndarray) -> float:
    """I(E; y^S) = sum_ij P(v_S(ij)) I_ij."""
    return dot(p_seen_scout, info)


def information_by_count(p: np.ndarray, p_detect: float, p_false: float,
                         m_max: int) -> np.ndarray:
    """I_m = I(E; m scout readings of one cell), nats, per cell and m = 0..m_max: (n, m_max + 1).

    The m readings are independent given E, so their count of positives B is sufficient and
    I_m = sum_e P(e) KL(P(B | e) || P(B)), B | e ~ Binomial(m, P(y=1 | e)). Computed once per
    distinct P(target) (a belief of counts has few)."""
    p = np.asarray(p, dtype=float)
    u, inv = np.unique(p, return_inverse=True)
    out = np.zeros((len(u), m_max + 1))
    live = (u > 0.0) & (u < 1.0)  # a certain cell carries no information
    pi = u[live][:, None]
    if len(pi) and m_max >= 1:
        log_pi, log_qi = log(pi), log1p(-pi)
        lp1, lq1 = math.log(p_detect), math.log1p(-p_detect)
        lp0, lq0 = math.log(p_false), math.log1p(-p_false)
        log_fact = np.concatenate([[0.0], np.cumsum(log(np.arange(1, m_max + 1)))])
        rows = np.zeros((len(pi), m_max + 1))
        for m in range(1, m_max + 1):
            j = np.arange(m + 1)
            log_c = log_fact[m] - log_fact[j] - log_fact[m - j]
            l1 = j * lp1 + (m - j) * lq1  # log P(one sequence with j positives | E = 1)
            l0 = j * lp0 + (m - j) * lq0
            lmix = logaddexp(log_pi + l1, log_qi + l0)  # ... marginally
            kl1 = np.sum(exp(log_c + l1) * (l1 - lmix), axis=1)
            kl0 = np.sum(exp(log_c + l0) * (l0 - lmix), axis=1)
            rows[:, m] = pi[:, 0] * kl1 + (1.0 - pi[:, 0]) * kl0
        out[live] = np.maximum(rows, 0.0)  # >= 0 exactly; rounding alone can dip below
    return out[inv]


def seen_count_pmf(p_looks: Sequence[np.ndarray]) -> np.ndarray:
    """P(M = m) per cell, m = 0..len(p_looks): M the number of independent looks that see it
    (a Poisson-binomial variable), (n, len(p_looks) + 1)."""
    n = len(np.asarray(p_looks[0])) if len(p_looks) else 0
    pmf = np.zeros((n, len(p_looks) + 1))
    pmf[:, 0] = 1.0
    for k, v in enumerate(p_looks):
        v = np.asarray(v, dtype=float)[:, None]
        hi = pmf[:, :k + 1] * v
        pmf[:, :k + 1] *= 1.0 - v
        pmf[:, 1:k + 2] += hi
    return pmf


def exact_mutual_information(pmf: np.ndarray, table: np.ndarray) -> float:
    """I(E; y^S) = sum_ij sum_m P(M_ij = m) I_m(ij): the seen-count pmf against the
    per-count information table."""
    return float(np.sum(pmf * table[:, :pmf.shape[1]]))


def joint_counts(parts: Sequence[tuple[np.ndarray, np.ndarray]], n: int) -> np.ndarray:
    """The seen-count pmf of several robots' looks together, per cell, (n, K + 1): the
    convolution of each robot's own pmf (`parts`: its cells and their pmf rows; a cell it never
    sees has pmf [1]). Robots' looks are independent. Trailing all-zero columns are dropped."""
    t = np.ones((n, 1))
    for cells, rows in parts:
        if not len(cells):
            continue
        used = np.flatnonzero(rows.any(axis=0))
        rows = rows[:, :used[-1] + 1]
        k, lo = t.shape[1], rows.shape[1]
        new = np.zeros((n, k + lo - 1))
        new[:, :k] = t
        sub = t[cells]
        out = np.zeros((len(cells), k + lo - 1))
        for a in range(lo):
            out[:, a:a + k] += sub * rows[:, a:a + 1]
        new[cells] = out
        used = np.flatnonzero(new.any(axis=0))
        t = new[:, :used[-1] + 1]
    return t


def mean_counts(plans: Sequence[tuple[np.ndarray, np.ndarray]], w: Sequence[float],
                n: int) -> tuple[np.ndarray, np.ndarray]:
    """One robot's seen-count pmf averaged over its plan distribution (plan k: its cells and
    pmf rows, probability w[k]), as (cells, rows) for `joint_counts`: exact as the team's
    information is linear in the pmf and robots choose independently."""
    width = max((rows.shape[1] for _, rows in plans), default=1)
    mix = np.zeros((n, width))
    touched = np.zeros(n, dtype=bool)
    for (cells, rows), wk in zip(plans, w, strict=True):
        full = np.zeros((n, width))
        full[:, 0] = 1.0
        full[cells, :rows.shape[1]] = rows
        mix += wk * full
        touched[cells] = True
    cells = np.flatnonzero(touched)
    return cells, mix[cells]


def seen_gains(seen: np.ndarray, table: np.ndarray, looks: int) -> np.ndarray:
    """(looks, n): row a - 1 is E[I_{M + a} - I_M] per cell, M ~ `seen` (the teammates' seen
    count): what a more looks that see the cell add. A robot's difference reward in the exact
    information term is sum_cells sum_a P(own looks see it a times) row_a."""
    k = seen.shape[1]
    base = table[:, :k]
    return np.stack([np.sum(seen * (table[:, a:a + k] - base), axis=1)
                     for a in range(1, looks + 1)]) if looks else np.zeros((0, len(seen)))


def team_objective(kind: Objective, delta: float, p_seen_scout: np.ndarray,
                   p_seen_task: np.ndarray, info: np.ndarray, open_p: np.ndarray) -> float:
    """g(u): MI-UCB `I + delta * CGF`, or expectimax `E R`, from team visibility arrays."""
    p_confirm = p_seen_task * open_p
    if kind == "expectimax":
        return expected_reward(p_confirm)
    if kind == EXACT:
        raise ValueError("'mi_ucb_exact' needs the seen-count pmf, not the union visibility: "
                         "use dense_team_objective")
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
    p: np.ndarray | None = None  # P(target), for the exact information of repeated looks
    p_detect: float = 0.5
    p_false: float = 0.5
    _tables: dict = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def from_belief(cls, belief, kind: Objective, delta: float) -> CellValues:
        info = cell_information_gain(belief.p, belief.p_detect, belief.p_false)
        open_p = belief.open_reward
        return cls(kind, delta, info, open_p, open_p * E_MINUS_1, np.asarray(belief.p, float),
                   belief.p_detect, belief.p_false)

    @property
    def n(self) -> int:
        return len(self.info)

    @property
    def exact(self) -> bool:
        return self.kind == EXACT

    def information_table(self, m_max: int) -> np.ndarray:
        """I_m per cell for m = 0..at least m_max (`information_by_count`), cached."""
        t = self._tables.get("info")
        if t is None or t.shape[1] <= m_max:
            if self.p is None:
                raise ValueError("these cell values hold no P(target): make them with "
                                 "CellValues.from_belief")
            t = information_by_count(self.p, self.p_detect, self.p_false, max(m_max, 16))
            self._tables["info"] = t
        return t

    def restrict(self, window: np.ndarray) -> CellValues:
        """The same values on a subset of cells (a planner's window), indexed 0..len-1."""
        return CellValues(self.kind, self.delta, self.info[window], self.open_p[window],
                          self.a[window], None if self.p is None else self.p[window],
                          self.p_detect, self.p_false)


_EMPTY_I = np.zeros(0, dtype=np.int64)
_EMPTY_F = np.zeros(0)


@dataclass(frozen=True)
class PlanFootprint:
    """The cells one robot's plan may see, with summed log-miss: sparse, each cell once."""

    scout_cells: np.ndarray
    scout_logmiss: np.ndarray
    task_cells: np.ndarray
    task_logmiss: np.ndarray
    # per scout cell, P(the plan's looks see it a times), a = 0..poses (`counts=True` only)
    scout_seen: np.ndarray | None = None


def localize(fp: PlanFootprint, g2l: np.ndarray) -> PlanFootprint:
    """Re-index a footprint into a window (`g2l[c]` = local index, -1 outside); cells outside
    the window are dropped."""
    out = []
    for cells, lm in ((fp.scout_cells, fp.scout_logmiss), (fp.task_cells, fp.task_logmiss)):
        loc = g2l[cells]
        keep = loc >= 0
        out += [loc[keep], lm[keep]]
    seen = None if fp.scout_seen is None else fp.scout_seen[g2l[fp.scout_cells] >= 0]
    return PlanFootprint(*out, seen)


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


def _seen_counts(cells: Sequence[int], fp: Footprints | WindowFootprints, u: np.ndarray,
                 n: int) -> np.ndarray:
    """Per cell of `u` (the plan's scout cells): P(the looks from `cells` see it a times),
    a = 0..len(cells), added look by look in pose order (as the compiled kernel does)."""
    pos = np.full(n, -1, dtype=np.int64)
    pos[u] = np.arange(len(u))
    pmf = np.zeros((len(u), len(cells) + 1))
    pmf[:, 0] = 1.0
    for k, c in enumerate(cells):
        idx, p, _ = fp.get(c)
        r = pos[idx]
        v = p[:, None]
        hi = pmf[r, :k + 1] * v
        pmf[r, :k + 1] *= 1.0 - v
        pmf[r, 1:k + 2] += hi
    return pmf


def plan_footprint(cells: Sequence[int], scout: Footprints | WindowFootprints | None,
                   task: Footprints | WindowFootprints | None, n: int,
                   counts: bool = False) -> PlanFootprint:
    """Footprint of a robot standing in `cells` in turn (its future poses); with `counts`, also
    the scout looks' seen-count pmf per cell (what `mi_ucb_exact` needs)."""
    su, sl = _union(cells, scout, n)
    tu, tl = _union(cells, task, n)
    seen = _seen_counts(cells, scout, su, n) if counts and scout is not None and len(cells) \
        else (np.ones((0, 1)) if counts else None)
    return PlanFootprint(su, sl, tu, tl, seen)


def _counts_of(f: PlanFootprint) -> np.ndarray:
    if f.scout_seen is None:
        raise ValueError("mi_ucb_exact needs each plan's seen-count pmf: make its footprint "
                         "with plan_footprint(..., counts=True)")
    return f.scout_seen


class TeamField:
    """Teammates' joint plan seen from one robot: dense miss probabilities, folded with the cell
    values so that a difference reward needs only gathers on the robot's own cells."""

    def __init__(self, values: CellValues, others: Sequence[PlanFootprint],
                 miss: tuple[np.ndarray, np.ndarray] | None = None,
                 seen: np.ndarray | None = None):
        """`others`: one plan per teammate; or give the teammates' joint (scout, task) miss
        probabilities per cell as `miss` instead (e.g. their means over plan distributions),
        and under `mi_ucb_exact` their joint seen-count pmf as `seen` (`joint_counts`)."""
        if miss is None:
            n = values.n
            ls = np.zeros(n)
            lt = np.zeros(n)
            for f in others:
                ls[f.scout_cells] += f.scout_logmiss
                lt[f.task_cells] += f.task_logmiss
            miss = (exp(ls), exp(lt))
        miss_s, miss_t = miss
        self.values = values
        self.seen = None
        self._gains = np.zeros((0, values.n))
        if values.exact:
            if seen is None:
                seen = joint_counts([(f.scout_cells, _counts_of(f)) for f in others], values.n)
            self.seen = seen  # P(teammates' looks see the cell m times), (n, K + 1)
            self.w_scout = self.gains(1)[0]  # what one more look that sees a cell adds
        else:
            self.w_scout = miss_s * values.info  # MI still to gain per cell, if seen
        if values.kind in ("expectimax", "info"):
            self.z = miss_t * values.open_p
            self.base = None
        else:
            self.z = miss_t * values.a
            self.base = log1p(values.a - self.z)
        self.miss_scout = miss_s
        self.miss_task = miss_t
        self.nbytes = sum(x.nbytes for x in (self.w_scout, self.z, miss_s, miss_t)) + (
            0 if self.base is None else self.base.nbytes) + (
            0 if self.seen is None else self.seen.nbytes + self._gains.nbytes)

    def gains(self, looks: int) -> np.ndarray:
        """`mi_ucb_exact`: (looks, n), row a - 1 what a own looks that see a cell add to the
        team's information there (`seen_gains`), cached."""
        if self._gains.shape[0] < looks:
            k = self.seen.shape[1] - 1
            table = self.values.information_table(k + looks)
            self._gains = seen_gains(self.seen, table, looks)
        return self._gains[:looks]

    def _exact_scout(self, own: PlanFootprint) -> float:
        """The exact information term of a difference: sum_cells sum_a P(own sees a) gain_a."""
        rows = _counts_of(own)
        looks = rows.shape[1] - 1
        return float(np.sum(rows[:, 1:] * self.gains(looks)[:, own.scout_cells].T))

    def difference(self, own: PlanFootprint) -> float:
        """f_r = g(own, others) - g(nothing, others), summed over the cells own may see."""
        kind = self.values.kind
        if kind == "info" and len(own.scout_cells):  # a scout: information only
            return -dot(self.w_scout[own.scout_cells], expm1(own.scout_logmiss))
        if self.base is None:  # expectimax: sum_u Mo_T p (1 - m_T)
            return -dot(self.z[own.task_cells], expm1(own.task_logmiss))
        f = 0.0
        if len(own.scout_cells):
            f = self._exact_scout(own) if self.seen is not None else -dot(
                self.w_scout[own.scout_cells], expm1(own.scout_logmiss))
        if len(own.task_cells):
            u = own.task_cells
            a = self.values.a[u]
            gain = log1p(a - self.z[u] * exp(own.task_logmiss)) - self.base[u]
            f += self.values.delta * float(gain.sum())
        return f


def differences(a: TeamField, b: TeamField, own: PlanFootprint) -> tuple[float, float]:
    """`(a.difference(own), b.difference(own))` for two fields on the same cell values, with
    the own plan's share (its miss probabilities, its cells' weights) computed once: the
    planner scores every rollout against a sampled teammate plan and their mean field."""
    v = a.values
    sc, tc = own.scout_cells, own.task_cells
    if v.kind == "info" and len(sc):
        e = expm1(own.scout_logmiss)
        return -dot(a.w_scout[sc], e), -dot(b.w_scout[sc], e)
    if a.base is None:  # expectimax (or info for a task-only robot)
        e = expm1(own.task_logmiss)
        return -dot(a.z[tc], e), -dot(b.z[tc], e)
    fa = fb = 0.0
    if len(sc) and v.exact:
        fa, fb = a._exact_scout(own), b._exact_scout(own)
    elif len(sc):
        e = expm1(own.scout_logmiss)
        fa, fb = -dot(a.w_scout[sc], e), -dot(b.w_scout[sc], e)
    if len(tc):
        m = exp(own.task_logmiss)
        w = v.a[tc]
        fa += v.delta * float((log1p(w - a.z[tc] * m) - a.base[tc]).sum())
        fb += v.delta * float((log1p(w - b.z[tc] * m) - b.base[tc]).sum())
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
        mi = -dot(miss_scout[sc] * values.info[sc], expm1(own.scout_logmiss))
    cgf_part = 0.0
    if len(tc):
        a = values.a[tc]
        z = miss_task[tc] * a
        cgf_part = values.delta * float(
            (log1p(a - z * exp(own.task_logmiss)) - log1p(a - z)).sum())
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
    if values.exact:  # the seen-count pmf over every scout look, not their union
        pmf = seen_count_pmf(looks_s[1:]) if len(looks_s) > 1 else np.ones((n, 1))
        mi = exact_mutual_information(pmf, values.information_table(pmf.shape[1] - 1))
        return mi + values.delta * cgf(union_visibility(looks_t) * values.open_p)
    return team_objective(values.kind, values.delta, union_visibility(looks_s),
                          union_visibility(looks_t), values.info, values.open_p)


class ExpectedDifference:
    """E_q[f_r]: the difference reward averaged exactly over every teammate's plan distribution
    (teammates' choices are independent). What a plan is worth to the team given what the
    others intend: the plan-quality bench scores the planner's chosen sequence with it.

    The information and expected-reward terms are linear in the teammates' joint miss
    probability, so its mean (a product of per-teammate means) is exact for them; the exact
    information term (`mi_ucb_exact`) is linear in their joint seen-count pmf, so the
    convolution of each teammate's mean pmf is exact for it. The CGF term
    is not: it is summed over the joint support of the teammates' choices, on the own plan's
    task cells only (prod of distribution sizes rows: meant for a handful of teammates)."""

    def __init__(self, values: CellValues,
                 teammates: Sequence[tuple[Sequence[PlanFootprint], Sequence[float]]]):
        n = values.n
        self.values = values
        mean_s, mean_t = np.ones(n), np.ones(n)
        self._task: list[tuple[np.ndarray, np.ndarray]] = []  # (miss per plan x cell, probs)
        parts = []  # exact MI: each teammate's mean seen-count pmf
        for fps, probs in teammates:
            w = np.asarray(probs, dtype=float) / float(np.sum(probs))
            ms, mt = np.ones((len(fps), n)), np.ones((len(fps), n))
            for k, f in enumerate(fps):
                ms[k, f.scout_cells] = exp(f.scout_logmiss)
                mt[k, f.task_cells] = exp(f.task_logmiss)
            mean_s *= vecmat(w, ms)
            mean_t *= vecmat(w, mt)
            self._task.append((mt, w))
            if values.exact:
                parts.append(mean_counts([(f.scout_cells, _counts_of(f)) for f in fps], w, n))
        self.w_scout = mean_s * values.info
        self.z = mean_t * values.open_p
        self._exact = TeamField(values, (), (mean_s, mean_t), joint_counts(parts, n)) \
            if values.exact else None

    def value(self, own: PlanFootprint) -> float:
        kind = self.values.kind
        if self._exact is not None:
            scout = self._exact._exact_scout(own) if len(own.scout_cells) else 0.0
        else:
            scout = -dot(self.w_scout[own.scout_cells], expm1(own.scout_logmiss))
        if kind == "info" and len(own.scout_cells):
            return scout
        if kind in ("expectimax", "info"):
            return -dot(self.z[own.task_cells], expm1(own.task_logmiss))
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
        gain = log1p(a - a * miss * exp(own.task_logmiss)) - log1p(a - a * miss)
        return scout + self.values.delta * dot(weight, gain.sum(axis=1))
