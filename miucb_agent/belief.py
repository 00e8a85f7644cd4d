"""The team's belief over target occupancy: independent Bernoulli cells.

Scout looks are kept as integer counts of positive and negative readings per cell, and the
posterior is computed from the counts. Bayes' rule with a fixed confusion matrix depends only on
those counts, so fusion is exactly (not merely approximately) independent of arrival order, and a
reading keyed by (sender, sequence) is fused once however often it arrives.

Obstacle cells a robot sensed (when the team starts without the map's obstacles) are fused the
same way: a set union, so order-free too. They are excluded cells (P(target) = 0), and
`obstacles_learnt` counts them so that the agent rebuilds its planning map only when it grew.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from miucb_world.kernel.numerics import exp


@dataclass(frozen=True)
class Reading:
    """One robot's sensing at one step, as shared with the team."""

    sender: str
    seq: int
    scout_cells: np.ndarray  # int cells seen by the scout sensor
    scout_y: np.ndarray  # bool readings for those cells
    task_empty: np.ndarray  # int cells the task sensor saw without a target
    task_hits: np.ndarray  # int cells the task sensor confirmed a target in
    pose: tuple[float, float] | None = None  # where the sender stood
    obstacle_cells: np.ndarray = field(  # int obstacle cells sensed (unknown-obstacle maps)
        default_factory=lambda: np.zeros(0, dtype=np.int64))


class Belief:
    def __init__(self, n: int, prior: float, p_detect: float, p_false: float,
                 blocked: np.ndarray | None = None):
        self.n = n
        self.prior = prior
        self.p_detect = p_detect
        self.p_false = p_false
        self.blocked = np.zeros(n, dtype=bool) if blocked is None else blocked.astype(bool).copy()
        self.n_pos = np.zeros(n, dtype=np.int64)
        self.n_neg = np.zeros(n, dtype=np.int64)
        self.confirmed = np.zeros(n, dtype=bool)
        self.empty = np.zeros(n, dtype=bool)
        self.seen: set[tuple[str, int]] = set()
        self.obstacles_learnt = 0  # cells blocked by readings since construction
        # differences of logs, not logs of ratios: a tiny p_false must not overflow to inf
        self._llr_pos = math.log(p_detect) - math.log(p_false)
        self._llr_neg = math.log1p(-p_detect) - math.log1p(-p_false)
        self._logit0 = math.log(prior) - math.log1p(-prior)
        self._p: np.ndarray | None = None

    def fuse(self, r: Reading) -> bool:
        """Fuse a reading once; False (and nothing changes) if (sender, seq) was fused before."""
        key = (r.sender, int(r.seq))
        if key in self.seen:
            return False
        self.seen.add(key)
        cells = np.asarray(r.scout_cells, dtype=np.int64)
        y = np.asarray(r.scout_y, dtype=bool)
        np.add.at(self.n_pos, cells[y], 1)
        np.add.at(self.n_neg, cells[~y], 1)
        self.empty[np.asarray(r.task_empty, dtype=np.int64)] = True
        self.confirmed[np.asarray(r.task_hits, dtype=np.int64)] = True
        if len(r.obstacle_cells):
            self.learn_obstacles(r.obstacle_cells)
        self._p = None
        return True

    def learn_obstacles(self, cells) -> int:
        """Block these cells (obstacles sensed); returns how many were new."""
        cells = np.asarray(cells, dtype=np.int64)
        new = np.unique(cells[~self.blocked[cells]])
        if len(new):
            self.blocked[new] = True
            self.obstacles_learnt += len(new)
            self._p = None
        return len(new)

    @property
    def p(self) -> np.ndarray:
        """P(target) per cell. Confirmed cells are 1, known-empty and obstacle cells 0."""
        if self._p is None:
            logit = self._logit0 + self.n_pos * self._llr_pos + self.n_neg * self._llr_neg
            with np.errstate(over="ignore"):  # exp overflow is p = 0 exactly, as wanted
                p = 1.0 / (1.0 + exp(-logit))
            p[self.empty | self.blocked] = 0.0
            p[self.confirmed] = 1.0
            self._p = p
        return self._p

    @property
    def open_reward(self) -> np.ndarray:
        """P(an unconfirmed target) per cell: what a confirmation there is still worth."""
        return np.where(self.confirmed, 0.0, self.p)

    def snapshot(self) -> dict:
        """Everything needed to rebuild this belief exactly (for a robot that restarts)."""
        return {
            "n": self.n, "prior": self.prior, "p_detect": self.p_detect, "p_false": self.p_false,
            "blocked": np.flatnonzero(self.blocked).tolist(),
            "n_pos": self.n_pos.tolist(), "n_neg": self.n_neg.tolist(),
            "confirmed": np.flatnonzero(self.confirmed).tolist(),
            "empty": np.flatnonzero(self.empty).tolist(),
            "seen": sorted([s, q] for s, q in self.seen),
        }

    @classmethod
    def restore(cls, snap: dict) -> Belief:
        n = int(snap["n"])
        blocked = np.zeros(n, dtype=bool)
        blocked[np.asarray(snap["blocked"], dtype=np.int64)] = True
        b = cls(n, snap["prior"], snap["p_detect"], snap["p_false"], blocked)
        b.n_pos[:] = snap["n_pos"]
        b.n_neg[:] = snap["n_neg"]
        b.confirmed[np.asarray(snap["confirmed"], dtype=np.int64)] = True
        b.empty[np.asarray(snap["empty"], dtype=np.int64)] = True
        b.seen = {(str(s), int(q)) for s, q in snap["seen"]}
        return b

    def digest(self) -> str:
        """A short fingerprint of the evidence: equal digests, equal beliefs."""
        import hashlib

        h = hashlib.sha256()
        for a in (self.n_pos, self.n_neg, self.confirmed, self.empty):
            h.update(a.tobytes())
        return h.hexdigest()[:12]

    def adopt(self, n_pos, n_neg, confirmed, empty, seen, obstacles=()) -> None:
        """Take over a teammate's evidence wholesale (a robot that restarted), with the
        obstacle cells it learnt."""
        self.n_pos[:] = n_pos
        self.n_neg[:] = n_neg
        self.confirmed[:] = False
        self.confirmed[np.asarray(confirmed, dtype=np.int64)] = True
        self.empty[:] = False
        self.empty[np.asarray(empty, dtype=np.int64)] = True
        self.seen = {(str(s), int(q)) for s, q in seen}
        if len(obstacles):
            self.learn_obstacles(obstacles)
        self._p = None

    def same_as(self, other: Belief) -> bool:
        """Same model and same evidence, hence the same posterior (bookkeeping of which
        readings were seen is not compared)."""
        model = (self.n, self.prior, self.p_detect, self.p_false)
        if model != (other.n, other.prior, other.p_detect, other.p_false):
            return False
        return (np.array_equal(self.blocked, other.blocked)
                and np.array_equal(self.n_pos, other.n_pos)
                and np.array_equal(self.n_neg, other.n_neg)
                and np.array_equal(self.confirmed, other.confirmed)
                and np.array_equal(self.empty, other.empty))
