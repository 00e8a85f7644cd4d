"""The paper's mechanism, measured (docs/results.md, "The mechanism metrics"): who confirmed
each target and whether that was a *delegation* (a task-only robot confirming a target that the
scouts' readings had already made likely, before it first looked there), how much of the map the
scouts observed, how often robots dithered in place, and the two MI-UCB terms of the robots'
chosen plans.

Pure: the tracker is fed every look the world returns (its `looks`), keyed by (robot, step, cell)
so that neither the order in which robots ask nor a replayed look changes anything; the rest are
functions of the mission's history.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .kernel.geometry import GridMap, Pose
from .kernel.numerics import exp
from .kernel.scenario import Scenario

CUE_P = 0.2  # a cell is a cue once the team belief puts it above this (and above the prior)
DITHER_STEPS = 4  # dithering: back within one step length of the pose held this many steps ago
DITHER_SLACK = 1e-6  # metres: poses are rounded to micrometres, a return may miss by that


@dataclass(frozen=True)
class Credit:
    """One confirmation and what led to it."""

    cell: int
    robot: str
    step: int
    task_only: bool  # the confirming robot has a task sensor and no scout sensor
    first_look: int  # the first step its task sensor saw the cell (the confirmation's, unless
    # an earlier look went unreported)
    cue_step: int | None  # the first step, before first_look, after which the team belief put
    # the cell above CUE_P and above the prior; None if there was none
    cued_by: tuple[str, ...]  # scout-capable robots with a positive reading of it by cue_step
    delegated: bool  # task_only and cue_step is not None

    def to_json(self) -> dict:
        return {"cell": self.cell, "robot": self.robot, "step": self.step,
                "task_only": self.task_only, "first_look": self.first_look,
                "cue_step": self.cue_step, "cued_by": list(self.cued_by),
                "delegated": self.delegated}


class MechanismTracker:
    """What the world's looks say about targets and coverage: each target cell's scout readings
    and task looks, and every cell a scout sensor observed."""

    def __init__(self, scenario: Scenario, grid: GridMap, truth: np.ndarray):
        self.order = {r.id: k for k, r in enumerate(scenario.robots)}
        self.task_only = {r.id: r.is_task and not r.is_scout for r in scenario.robots}
        self.targets = set(np.flatnonzero(truth).tolist())
        self.free = ~grid.blocked_flat
        self.scouted = np.zeros(grid.n, dtype=bool)
        scouts = [scenario.sensor_of(r, "scout") for r in scenario.robots if r.is_scout]
        self.prior = scenario.prior
        # the team belief's posterior, term by term as miucb_agent.belief.Belief computes it
        self._logit0 = math.log(scenario.prior) - math.log1p(-scenario.prior)
        if scouts:
            pd, pf = scouts[0].p_detect, scouts[0].p_false
            self._llr = (math.log(pd) - math.log(pf), math.log1p(-pd) - math.log1p(-pf))
        else:
            self._llr = (0.0, 0.0)
        # target cell -> (step, robot) -> (positive, negative) scout readings in that look
        self.readings: dict[int, dict[tuple[int, str], tuple[int, int]]] = {}
        self.first_task_look: dict[tuple[str, int], int] = {}  # (robot, target cell) -> step

    def look(self, robot: str, step: int, scout_cells: np.ndarray, scout_y: np.ndarray,
             task_cells: np.ndarray) -> None:
        """One look as the world returned it (`task_cells`: every cell its task sensor saw,
        reported or not)."""
        cells = np.asarray(scout_cells, dtype=np.int64)
        self.scouted[cells] = True
        y = np.asarray(scout_y, dtype=bool)
        for c in set(cells.tolist()) & self.targets:
            hit = y[cells == c]
            self.readings.setdefault(c, {})[(step, robot)] = (int(hit.sum()),
                                                              int(len(hit) - hit.sum()))
        for c in set(np.asarray(task_cells, dtype=np.int64).tolist()) & self.targets:
            key = (robot, c)
            if key not in self.first_task_look or step < self.first_task_look[key]:
                self.first_task_look[key] = step

    def posterior(self, n_pos: int, n_neg: int) -> float:
        """The team belief's P(target) of an unconfirmed cell with these scout counts."""
        logit = self._logit0 + np.array([n_pos]) * self._llr[0] + np.array([n_neg]) * self._llr[1]
        with np.errstate(over="ignore"):
            return float((1.0 / (1.0 + exp(-logit)))[0])

    def cue(self, cell: int, before: int) -> tuple[int, tuple[str, ...]] | None:
        """The first step s < `before` after whose readings the team belief (every robot's
        readings of steps 0..s fused) put `cell` above CUE_P and above the prior, and the
        robots with a positive reading of it by then; None if no step did."""
        per_step: dict[int, list[tuple[str, int, int]]] = {}
        for (s, r), (pos, neg) in self.readings.get(cell, {}).items():
            if s < before:
                per_step.setdefault(s, []).append((r, pos, neg))
        n_pos = n_neg = 0
        positive: set[str] = set()
        for s in sorted(per_step):
            for r, pos, neg in per_step[s]:
                n_pos, n_neg = n_pos + pos, n_neg + neg
                if pos:
                    positive.add(r)
            p = self.posterior(n_pos, n_neg)
            if p > CUE_P and p > self.prior:
                return s, tuple(sorted(positive, key=self.order.__getitem__))
        return None

    def credit(self, cell: int, robot: str, step: int) -> Credit:
        """The confirmation of `cell` credited to `robot` at `step`, with its cue."""
        first = min(step, self.first_task_look.get((robot, cell), step))
        cue = self.cue(cell, first)
        task_only = self.task_only[robot]
        return Credit(cell, robot, step, task_only, first, None if cue is None else cue[0],
                      () if cue is None else cue[1], task_only and cue is not None)

    def coverage(self) -> float:
        """Share of the map's free cells that some scout sensor observed (got a reading of)."""
        free = int(self.free.sum())
        return float((self.scouted & self.free).sum()) / free if free else 0.0


def dithering(poses: Sequence[tuple[int, dict[str, Pose]]], starts: dict[str, Pose],
              step_length: dict[str, float], confirmations: Sequence[dict]) -> dict:
    """Robot-steps spent dithering: robot r at step t >= DITHER_STEPS is within one step length
    of the pose it held DITHER_STEPS steps earlier (a robot that did not act in a step held its
    pose) and r was credited with no confirmation in steps t-3..t. `poses`: (step, poses after
    it) per step, in order."""
    held = dict(starts)
    track: dict[str, dict[int, Pose]] = {r: {0: p} for r, p in starts.items()}
    last = 0
    for step, now in poses:
        held.update(now)
        for r in starts:
            track[r][step] = held[r]
        last = max(last, step)
    credited: dict[str, set[int]] = {r: set() for r in starts}
    for c in confirmations:
        credited[c["robot"]].add(int(c["step"]))
    per_robot, considered = {}, 0
    for r in starts:
        at = track[r]
        k = 0
        for t in range(DITHER_STEPS, last + 1):
            if t not in at or t - DITHER_STEPS not in at:
                continue
            considered += 1
            near = math.dist(at[t], at[t - DITHER_STEPS]) <= step_length[r] + DITHER_SLACK
            if near and not any(s in credited[r] for s in range(t - DITHER_STEPS + 1, t + 1)):
                k += 1
        per_robot[r] = k
    total = sum(per_robot.values())
    return {"robot_steps": considered, "dithering": total,
            "share": total / considered if considered else 0.0, "per_robot": per_robot}


def terms_summary(terms: Sequence[dict[str, Sequence[float]]],
                  scouts: set[str]) -> dict:
    """Means of the chosen plans' MI part and delta x CGF part over robot-steps: every robot,
    the scout-capable ones, and each robot, with the sums and counts that pool across runs."""
    def block(pairs: list[tuple[float, float]]) -> dict:
        n = len(pairs)
        mi, cgf = sum(p[0] for p in pairs), sum(p[1] for p in pairs)
        return {"n": n, "mi_sum": mi, "cgf_sum": cgf, "mi_mean": mi / n if n else None,
                "cgf_mean": cgf / n if n else None}

    every: list[tuple[float, float]] = []
    by_robot: dict[str, list[tuple[float, float]]] = {}
    for step_terms in terms:
        for r, (mi, cgf) in step_terms.items():
            every.append((float(mi), float(cgf)))
            by_robot.setdefault(r, []).append((float(mi), float(cgf)))
    return {"all": block(every),
            "scouts": block([p for r, ps in by_robot.items() if r in scouts for p in ps]),
            "per_robot": {r: block(ps) for r, ps in by_robot.items()}}
