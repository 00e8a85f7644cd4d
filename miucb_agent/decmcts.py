"""Dec-MCTS (Best, Cliff, Patten, Mettu, Fitch, IJRR 2019) for one robot.

The robot grows a tree over its own primitive sequences only. Teammates enter through their
broadcast plan distributions (X, q): each rollout samples one sequence per teammate and scores the
robot's difference reward against it. Every `rollouts_per_update` rollouts the robot's own
distribution q over its top-N sequences X moves by the probability-collectives update; every
`updates_per_resample` updates X is re-chosen from the tree: the best completions found through
its nodes, judged against the teammates' mean field. Rollouts are greedy on a potential map of
what the belief still offers (docs/planner.md says what each of these choices bought).

Pure and deterministic given the seed: no clocks, threads or I/O here; `run_for` only reads a
clock to stop.

The tree is stored as parallel lists indexed by node id (root is 0): cheap to walk in Python.

Three classes, one algorithm:
- `CompiledDecMCTS` (decmcts_compiled.py) is the production planner, the one every agent and
  every experiment runs: the tree walk compiled (kernels.py), plans scored by the compiled
  kernel (rollout_kernel.py);
- `DecMCTS` (here) is the reference, the algorithm as it reads: the walk in Python, plans
  scored by numpy's formulas (objectives.py, checked against brute force). The algorithm's
  tests read its tree; `miucb bench` times the others against it (the `numpy/s` column);
- `KernelScoredDecMCTS` (decmcts_scored.py) is this walk scoring with the compiled kernel:
  numpy and the kernel agree only to rounding, so the compiled walk is held to this one bit
  for bit (tests/test_walk_kernel.py plays both through whole missions), and the kernel to
  numpy's formulas to 1e-12 (tests/test_rollout_kernel.py).
"""

from __future__ import annotations

import bisect
import heapq
import math
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

from miucb_world.kernel.geometry import (
    Footprints,
    GridMap,
    MotionModel,
    Pose,
    shared_footprints,
    shared_motion,
    visibility_curve,
)
from miucb_world.kernel.numerics import convolve, exp, expm1, log1p
from miucb_world.kernel.scenario import PlannerParams, Scenario
from miucb_world.kernel.sensing import HOLD

from .objectives import (
    EXACT,
    CellValues,
    PlanFootprint,
    TeamField,
    WindowFootprints,
    differences,
    joint_counts,
    localize,
    mean_counts,
    plan_footprint,
    plan_terms,
)

PLANNER_VERSION = 8  # raise on any change that changes plans: experiment results key on it
# (5: version 3 with rollouts and q updates scored by the compiled kernel, equal to rounding;
# 6: version 5 with task-only rollouts greedy on the exact look gain; 4 was a trial;
# 7: version 6 with the rollout goals ranked in a fixed order, not numpy's argpartition's;
# 8: version 7 with teammates out of reach neither sampled nor scored, `_in_reach`)
FIELD_CACHE_BYTES = 32 << 20  # teammate fields kept per planner epoch
TEAMMATE_MADE_MAX = 32  # rolled-out teammate sequences kept per teammate: two rounds of X
LOCALIZED_MAX = 1024  # window-indexed teammate footprints kept per planner epoch
EVAL_CACHE_MAX = 50_000  # (sequence, teammate plans) evaluations kept
KEEP_WEIGHT = 0.5  # weight of a kept subtree's statistics after the robot moves
GOALS = 8  # hotspots a goal-directed rollout heads for
FOLLOW = 0.2  # share of rollouts that vary the incumbent: the parent's best continuation
GOAL_SHARE = 0.5  # share of rollouts that head for a hotspot before turning greedy
MOMENTUM = 0.03  # a rollout keeps its heading if that cell's potential is within 3% of the best
# a task-only robot's greedy rollout move: the exact gain of its camera's next look (on the
# teammates' mean field, less what the path has already seen) plus this times the potential
GAIN_POTENTIAL = 0.1


@dataclass(frozen=True)
class PlanDistribution:
    """A robot's broadcast: its top sequences from `pose` at `step`, and their probabilities."""

    robot: str
    step: int
    pose: Pose
    sequences: tuple[tuple[int, ...], ...]
    q: tuple[float, ...]


@dataclass
class _Teammate:
    robot: str
    scout: Footprints | None
    task: Footprints | None
    motion: MotionModel
    pose: Pose
    step: int
    version: int = 0
    plan: PlanDistribution | None = None
    kept: list[tuple[int, ...]] = field(default_factory=list)  # its plans from `pose` on
    cum: list[float] = field(default_factory=list)
    probs: list[float] = field(default_factory=list)
    span: float = 0.0  # metres from `pose` within which every plan's footprint lies
    # (pose, actions) -> [(pose, cell)], and (pose, actions) -> (footprint, box): a plan's X mostly
    # persists from round to round, so most of a new plan's sequences were rolled out before
    rolled: dict = field(default_factory=dict)
    made: dict = field(default_factory=dict)
    make: Callable | None = None  # (teammate, actions) -> (footprint, box): the planner's
    _made_now: list | None = None

    @property
    def footprints(self) -> list[PlanFootprint]:
        """Each kept plan's footprint, made on first use (a teammate out of reach never needs
        them)."""
        return [f for f, _ in self._made_list()]

    def _made_list(self) -> list:
        if self._made_now is None:
            self._made_now = [self.make(self, a) for a in self.kept]
        return self._made_now

    def forget_made(self) -> None:
        self.rolled.clear()
        self.made.clear()


def _sensor_reach(*fps: Footprints | None) -> float:
    """How far (metres) the farthest of a robot's sensors sees: a scout's range, a camera's
    radius."""
    return max((f.sensor.range if f.sensor.kind == "scout" else f.sensor.radius)
               for f in fps if f is not None)


def duct_select(children: list[int], n: list[float], s: list[float], tl: list[int], plays: int,
                gamma: float, c_p: float, fmin: float, inv_range: float) -> int:
    """The child maximising the D-UCT score
    `U_j = Fbar_j(gamma) + 2 C_p sqrt(log t(gamma) / t_j(gamma))`, with counts discounted by
    the parent's plays since each child's last update, and means normalised to [0, 1] by the
    observed reward range. A child never played has U = inf."""
    dec = []
    total = 0.0
    for j in children:
        d = n[j] * gamma ** (plays - tl[j])
        if d <= 0.0:
            return j
        dec.append(d)
        total += d
    log_t = math.log(total) if total > 1.0 else 0.0
    c2 = 2.0 * c_p
    sqrt = math.sqrt
    best, best_u = children[0], -math.inf
    for j, nj in zip(children, dec, strict=True):
        mean = (s[j] / n[j] - fmin) * inv_range
        if mean > 1.0:  # stale means stay in range
            mean = 1.0
        elif mean < 0.0:
            mean = 0.0
        u = mean + c2 * sqrt(log_t / nj)
        if u > best_u:
            best, best_u = j, u
    return best


def pc_update(q: list[float], cond: list[float], alpha: float, beta: float) -> list[float]:
    """One probability-collectives step (Best et al., Algorithm 3):
    `q(x) <- q(x) - alpha q(x) [(E_q f - E_q[f | x]) / beta + H(q) + ln q(x)]`, normalised.
    `cond[i]` is E_q[f | x_i] (already normalised to the observed range)."""
    ef = sum(qi * fi for qi, fi in zip(q, cond, strict=True))
    h = -sum(qi * math.log(qi) for qi in q if qi > 0)
    new = []
    for qi, fi in zip(q, cond, strict=True):
        v = qi - alpha * qi * ((ef - fi) / beta + h + math.log(qi))
        new.append(max(v, 1e-9))
    z = sum(new)
    return [v / z for v in new]


def _kernel(cell: float, radius: float, weight) -> np.ndarray:
    """A square kernel of `weight(distance m)` over offsets up to `radius` metres."""
    r = int(math.ceil(radius / cell))
    d = np.hypot(*np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1))) * cell
    return np.where(d <= radius, weight(d), 0.0)


class _LookGain:
    """A task-only robot's rollout heuristic: what the camera's look from a cell adds to its
    difference reward on the teammates' mean field, given its own miss probability so far per
    cell (the path's earlier looks). Exact for the objective's task term (the CGF of MI-UCB, or
    the expected reward), cell by cell; a task-only robot's footprint is a few cells, so this
    costs a few multiplications per candidate move. Built per teammate epoch (with the
    potential `h`), so a cell's first-look terms and its potential are cached for the epoch:
    the same arithmetic in the same order as computing them afresh, so the same bits."""

    def __init__(self, field: TeamField, fps: WindowFootprints, h: np.ndarray,
                 g2l: np.ndarray):
        self.cgf = field.base is not None
        self.delta = field.values.delta if self.cgf else 1.0
        self.a = field.values.a.tolist()
        self.z = field.z.tolist()  # teammates' miss x the cell's weight
        self.fps = fps
        self.h, self.g2l = h, g2l
        # per cell: its footprint's cells; per footprint cell (j, 1 - p, p, a_j, z_j, its gain
        # when the path has not seen it, None where there is nothing to gain); the look's
        # whole gain on unseen ground; GAIN_POTENTIAL x the potential
        self._cells: dict[int, tuple[list[int], list[tuple], float, float]] = {}

    def _cell(self, c: int) -> tuple[list[int], list[tuple], float, float]:
        v = self._cells.get(c)
        if v is None:
            idx, p, _ = self.fps.get(c)
            idx, p = idx.tolist(), p.tolist()
            log1p = math.log1p
            rows, g = [], 0.0
            for j, pj in zip(idx, p, strict=True):
                aj, zj, q = self.a[j], self.z[j], 1.0 - pj
                t = None
                if zj > 0.0:
                    t = (log1p(aj - zj * q) - log1p(aj - zj)) if self.cgf else zj * pj
                    g += t
                rows.append((j, q, pj, aj, zj, t))
            v = self._cells[c] = (idx, rows, self.delta * g,
                                  GAIN_POTENTIAL * float(self.h[self.g2l[c]]))
        return v

    def see(self, seen: dict[int, float], c: int) -> None:
        """The path looks from cell c: its own miss probabilities there fall."""
        get = seen.get
        for row in self._cell(c)[1]:
            j = row[0]
            seen[j] = get(j, 1.0) * row[1]

    def value(self, seen: dict[int, float], c: int) -> float:
        idx, rows, unseen, _ = self._cell(c)
        if seen.keys().isdisjoint(idx):
            return unseen
        return self._seen_value(seen, rows)

    def _seen_value(self, seen: dict[int, float], rows: list[tuple]) -> float:
        """The look's gain where the path has seen some of its cells (the same arithmetic,
        in the same order, as on unseen ground, with the path's miss s in z_j s)."""
        get, log1p, g = seen.get, math.log1p, 0.0
        if self.cgf:
            for j, q, _, aj, z0, t in rows:
                s = get(j)
                if s is None:
                    if t is not None:
                        g += t
                    continue
                zj = z0 * s
                if zj > 0.0:
                    g += log1p(aj - zj * q) - log1p(aj - zj)
        else:
            for j, _, pj, _, z0, t in rows:
                s = get(j)
                if s is None:
                    if t is not None:
                        g += t
                    continue
                zj = z0 * s
                if zj > 0.0:
                    g += zj * pj
        return self.delta * g

    def pick(self, mv: list, by_heading: dict, prev: int, near: set[int],
             seen: dict[int, float]) -> tuple:
        """The greedy move: the best look gain plus GAIN_POTENTIAL x the potential (which
        still pulls across ground with nothing to see), away from where the path has been;
        straight on when that is nearly as good."""
        best, best_v, vals = None, -math.inf, {}
        cached, keys = self._cells, seen.keys()
        for m in mv:
            c = m[2]
            if c in near:
                continue
            idx, rows, v, pot = cached.get(c) or self._cell(c)
            if not keys.isdisjoint(idx):
                v = self._seen_value(seen, rows)
            v += pot
            vals[m[0]] = v
            if v > best_v:
                best, best_v = m, v
        if best is None:  # every move goes back near the path: the best potential
            return mv[0]
        if best[0] != prev and vals.get(prev, -math.inf) >= best_v - MOMENTUM * abs(best_v):
            best = by_heading[prev]
        return best


class DecMCTS:
    """The reference Dec-MCTS: the tree walk in Python, every rollout and q-update evaluation
    scored by numpy's formulas (objectives.py). Subclasses change how plans are scored
    (`_score_rollout`, `_own_plan`, `_plan_value`, `_build_field`) or walked (`_grow`), never
    what they are worth."""

    def __init__(self, scenario: Scenario, robot: str, seed: int, grid: GridMap | None = None,
                 params: PlannerParams | None = None):
        self.scenario = scenario
        self.robot = robot
        self.params = params or scenario.planner
        self.grid = grid or GridMap(scenario.map)
        self.steps = scenario.mission.steps
        spec = scenario.robot(robot)
        self.rng = random.Random(f"decmcts:{seed}:{robot}")
        self._motions: dict[float, MotionModel] = {}
        self._rings: dict[int, tuple[int, ...]] = {}
        self._sensor_fps: dict[int, Footprints] = {}
        self.motion = self._motion(spec.step)
        self.scout, self.task = self._footprints(spec)
        # mi_ucb_exact: footprints carry the scout looks' seen-count pmf (set_values keeps it
        # in step with the objective planned for)
        self._counts = scenario.mission.objective == EXACT
        self.teammates: dict[str, _Teammate] = {}
        for r in scenario.robots:
            if r.id != robot:
                sc, tk = self._footprints(r)
                start = (float(r.start[0]), float(r.start[1]))
                self.teammates[r.id] = _Teammate(r.id, sc, tk, self._motion(r.step), start, 0)
        for tm in self.teammates.values():
            self._refresh_teammate(tm)
        self._absent = dict(self.teammates)  # every teammate, for one that rejoins
        self.values: CellValues | None = None
        self.iterations = 0  # rollouts since construction
        self.evaluations = 0  # objective evaluations since construction
        self.resamples = 0  # X re-chosen from the tree, since construction
        self.x_changes = 0  # ... and how often that changed X
        self.reset((float(spec.start[0]), float(spec.start[1])), 0)

    # ---- set-up -------------------------------------------------------------------------------
    def _motion(self, step: float) -> MotionModel:
        if step not in self._motions:
            self._motions[step] = shared_motion(self.grid, step, self.scenario.mission.headings)
        return self._motions[step]

    def _footprints(self, spec) -> tuple[Footprints | None, Footprints | None]:
        def fp(role: str) -> Footprints | None:
            if role not in spec.roles:
                return None
            sensor = self.scenario.sensor_of(spec, role)
            if id(sensor) not in self._sensor_fps:  # one cache per sensor and map, shared by
                # every robot with that sensor, and every planner on that map in this process
                self._sensor_fps[id(sensor)] = shared_footprints(self.grid, sensor)
            return self._sensor_fps[id(sensor)]

        return fp("scout"), fp("task")

    def set_grid(self, grid: GridMap, new_obstacles: np.ndarray) -> None:
        """The robot learnt obstacles: plan on `grid` (the old map plus `new_obstacles`) from
        now on. Motion and footprint caches are carried over where no new obstacle can change
        them; every teammate's plan is re-rolled on the new map; the tree is forgotten (its
        edges may cross the new obstacles), from the same root. Draws no random number."""
        self.grid = grid
        self._rings = {}
        self._motions = {k: m.rebased(grid, new_obstacles) for k, m in self._motions.items()}
        old = self._sensor_fps
        self._sensor_fps = {k: f.rebased(grid, new_obstacles) for k, f in old.items()}
        swap = {id(f): self._sensor_fps[k] for k, f in old.items()}
        self.motion = self._motions[self.motion.step]
        self.scout = None if self.scout is None else swap[id(self.scout)]
        self.task = None if self.task is None else swap[id(self.task)]
        for tm in self._absent.values():  # every teammate, present or not
            tm.forget_made()  # rolled out on the old map
            tm.motion = self._motions[tm.motion.step]
            tm.scout = None if tm.scout is None else swap[id(tm.scout)]
            tm.task = None if tm.task is None else swap[id(tm.task)]
        for tm in self.teammates.values():
            self._refresh_teammate(tm)
        self.reset(self.root_pose, self.root_step)

    def reset(self, pose: Pose, step: int) -> None:
        """Forget the tree; start from `pose` at mission step `step`."""
        self.root_pose, self.root_step = pose, step
        self.parent: list[int] = [-1]
        self.action: list[int] = [HOLD]
        self.pose: list[Pose] = [pose]
        self.cell: list[int] = [self.grid.cell_of(pose)]
        self.depth: list[int] = [0]
        self.children: list[list[int]] = [[]]
        self.untried: list[list[int] | None] = [None]
        self.n: list[float] = [0.0]
        self.s: list[float] = [0.0]
        self.tl: list[int] = [0]
        self.plays: list[int] = [0]
        self.seq: list[tuple[int, ...]] = [()]  # best completion through each node
        self._new_epoch()

    def _new_epoch(self) -> None:
        """State that is only valid for one root and one belief. The window is every cell the
        robot's own plan could see from this root within the horizon; the difference reward
        cannot change anywhere else, so teammates' plans are folded in only there."""
        g = self.grid
        reach = self.max_depth * self.motion.step + _sensor_reach(self.scout, self.task)
        r = int(math.ceil(reach / g.cell)) + 1
        ci, cj = g.ij(g.cell_of(self.root_pose))
        ii, jj = np.meshgrid(np.arange(max(0, ci - r), min(g.nx, ci + r + 1)),
                             np.arange(max(0, cj - r), min(g.ny, cj + r + 1)))
        self.window = (jj * g.nx + ii).ravel()
        self._window_box = (max(0, ci - r), min(g.nx - 1, ci + r), max(0, cj - r),
                            min(g.ny - 1, cj + r))
        self._localized: dict[int, tuple[PlanFootprint, PlanFootprint]] = {}
        self._window_shape = ii.shape
        self.g2l = np.full(g.n, -1, dtype=np.int64)
        self.g2l[self.window] = np.arange(len(self.window))
        self._scout_w = WindowFootprints(self.scout, self.g2l) if self.scout else None
        self._task_w = WindowFootprints(self.task, self.g2l) if self.task else None
        self._local_values = None if self.values is None else self.values.restrict(self.window)
        self._field_bytes = 0
        self.fmin, self.fmax = math.inf, -math.inf
        self.X: list[tuple[int, ...]] = []
        self.q: list[float] = []
        self.beta = self.params.beta0
        self._rollouts = 0
        self._updates = 0
        # what the q update needs to score a sequence again (`_own_plan`)
        self._own_cache: dict[tuple[int, ...], list[int] | PlanFootprint] = {}
        self._field_cache: dict[tuple, TeamField | SimpleNamespace] = {}
        self._eval_cache: dict[tuple, float] = {}
        self._cond: dict[tuple[int, ...], float] = {}  # E_q[f | x] per x, see _update_distribution
        self._cond_for: tuple | None = None  # (teammate samples, reward range) it holds for
        self._pc_key: tuple = ()
        self._pc_combos: list[tuple[tuple, float]] = []
        self._forget_bests()
        self._ranked: dict[Pose, tuple[list, dict]] | None = None  # see _ranked_moves
        self._reachable: list[_Teammate] | None = None  # see _in_reach
        self._gain: _LookGain | None = None  # see _teammate_epoch

    @property
    def max_depth(self) -> int:
        return max(0, min(self.params.horizon, self.steps - self.root_step))

    def set_values(self, values: CellValues) -> None:
        """New belief: new cell values. Tree statistics stay and fade by discounting."""
        if values.exact != self._counts:  # another objective than the scenario's
            self._counts = values.exact
            for tm in self._absent.values():
                tm.forget_made()  # footprints with(out) their seen counts
            for tm in self.teammates.values():
                self._refresh_teammate(tm)
        self.values = values
        self._local_values = values.restrict(self.window)
        self._field_cache.clear()
        self._field_bytes = 0
        self._forget_evaluations()
        self._cond_for = None
        self.fmin, self.fmax = math.inf, -math.inf
        self._forget_bests()  # scored on the old belief
        self._ranked = None

    def _forget_bests(self) -> None:
        """No node has a best completion yet, and the top-N of them is empty."""
        self.best = [-math.inf] * len(self.n)  # best rollout value through each node
        # the top-N of those bests (distinct sequences, by value): a min-heap and its members
        self._top: list[tuple[float, int, tuple[int, ...]]] = []
        self._in_top: set[tuple[int, ...]] = set()

    def _top_sequences(self) -> list[tuple[int, ...]]:
        """The top-N's sequences, best first (earlier finds first among equal values)."""
        return [seq for _, _, seq in sorted(self._top, reverse=True)]

    # ---- teammates ----------------------------------------------------------------------------
    def receive(self, plan: PlanDistribution) -> None:
        """A teammate's latest (X, q) replaces the stored copy; older plans are ignored."""
        tm = self.teammates.get(plan.robot)
        if tm is None:
            return
        if tm.plan is not None and plan.step < tm.plan.step:
            return
        tm.plan = plan
        if plan.step >= tm.step:
            tm.pose, tm.step = plan.pose, plan.step
        self._refresh_teammate(tm)

    def teammate_moved(self, robot: str, step: int, pose: Pose) -> None:
        tm = self.teammates.get(robot)
        if tm is not None and step > tm.step:
            tm.pose, tm.step = pose, step
            self._refresh_teammate(tm)

    def forget(self, robot: str) -> None:
        """A teammate that is gone (its liveliness token vanished) no longer shares the work."""
        if self.teammates.pop(robot, None) is not None:
            self._ranked = self._reachable = None
            self._field_cache.clear()
            self._forget_evaluations()
            self._cond_for = None

    def rejoin(self, robot: str) -> None:
        """A teammate that came back: assumed to stay put until its next plan arrives."""
        if robot in self.teammates or robot == self.robot:
            return
        self.teammates[robot] = self._absent[robot]
        self.teammates[robot].plan = None
        self._refresh_teammate(self.teammates[robot])
        order = [r.id for r in self.scenario.robots]  # sampling order is the scenario's
        self.teammates = dict(sorted(self.teammates.items(), key=lambda kv: order.index(kv[0])))

    def _refresh_teammate(self, tm: _Teammate) -> None:
        tm.version += 1
        self._ranked = self._reachable = None
        kept, probs = [], []
        if tm.plan is not None:
            skip = max(0, tm.step - tm.plan.step)
            for seq, qx in zip(tm.plan.sequences, tm.plan.q, strict=True):
                if skip:  # a plan from before its last moves: keep it only if it made them
                    done = self._rolled(tm, tm.plan.pose, seq[:skip])
                    if len(done) < skip or done[-1][0] != tm.pose:
                        continue
                kept.append(seq[skip:])
                probs.append(qx)
        if not kept:  # not heard from: assume it stays where it was last seen
            kept, probs = [()], [1.0]
        z = sum(probs)
        tm.kept, tm.make, tm._made_now = kept, self._made, None
        tm.span = max(len(a) for a in kept) * tm.motion.step + _sensor_reach(tm.scout, tm.task)
        tm.probs = [p / z for p in probs]
        tm.cum = list(np.cumsum(tm.probs))
        tm.cum[-1] = 1.0

    def _rolled(self, tm: _Teammate, pose: Pose, actions: tuple[int, ...]
                ) -> list[tuple[Pose, int]]:
        """(pose, cell) after each of `actions` from `pose` (`MotionModel.rollout`), cached."""
        key = (pose, actions)
        got = tm.rolled.get(key)
        if got is None:
            if len(tm.rolled) >= TEAMMATE_MADE_MAX:
                tm.rolled.clear()
            got = tm.rolled[key] = tm.motion.rollout(pose, actions)
        return got

    def _made(self, tm: _Teammate, actions: tuple[int, ...]) -> tuple:
        """The footprint of teammate `tm` following `actions` from its pose (standing still if
        none is legal), and the bounding box (i0, i1, j0, j1) of its cells (None: no cells)."""
        key = (tm.pose, actions)
        got = tm.made.get(key)
        if got is None:
            g = self.grid
            cells = [c for _, c in self._rolled(tm, tm.pose, actions)] or [g.cell_of(tm.pose)]
            f = self._teammate_footprint(cells, tm)
            every = np.concatenate([f.scout_cells, f.task_cells])
            box = None
            if len(every):
                i, j = every % g.nx, every // g.nx
                box = (int(i.min()), int(i.max()), int(j.min()), int(j.max()))
            if len(tm.made) >= TEAMMATE_MADE_MAX:
                tm.made.clear()
            got = tm.made[key] = (f, box)
        return got

    def _teammate_footprint(self, cells: list[int], tm: _Teammate) -> PlanFootprint:
        """The footprint of teammate `tm` standing in grid cells `cells` in turn."""
        return plan_footprint(cells, tm.scout, tm.task, self.grid.n, self._counts)

    def _in_reach(self) -> list[_Teammate]:
        """The teammates some plan of which can see a window cell, in sampling order. The
        difference reward and the rollout policy read teammates' plans only over the window
        (a teammate's footprint elsewhere adds exact zeros to every sum), so the others are
        neither sampled nor scored: exact pruning. Kept until a teammate or the root changes."""
        if self._reachable is None:
            g2l, (i0, i1, j0, j1), cell = self.g2l, self._window_box, self.grid.cell
            near = []
            for tm in self.teammates.values():
                (x, y), d = tm.pose, tm.span  # first the bound: no plan of it sees farther
                if (math.floor((x + d) / cell) + 2 < i0 or math.floor((x - d) / cell) - 2 > i1
                        or math.floor((y + d) / cell) + 2 < j0
                        or math.floor((y - d) / cell) - 2 > j1):
                    continue
                if any(b is not None and b[0] <= i1 and b[1] >= i0 and b[2] <= j1
                       and b[3] >= j0 and ((g2l[f.scout_cells] >= 0).any()
                                           or (g2l[f.task_cells] >= 0).any())
                       for f, b in tm._made_list()):
                    near.append(tm)
            self._reachable = near
        return self._reachable

    def _local(self, f: PlanFootprint) -> PlanFootprint:
        """`localize(f, self.g2l)`, kept for this root (a footprint object stands for one
        teammate plan for as long as the teammate's cache keeps it)."""
        got = self._localized.get(id(f))
        if got is None:
            if len(self._localized) >= LOCALIZED_MAX:
                self._localized.clear()
            got = self._localized[id(f)] = (f, localize(f, self.g2l))  # f: keeps its id
        return got[1]

    def _sample_combo(self) -> tuple:
        rnd = self.rng.random
        return tuple((tm.robot, tm.version, bisect.bisect_right(tm.cum, rnd()))
                     for tm in self._in_reach())

    def _sample_combos(self, k: int) -> list[tuple]:
        return [self._sample_combo() for _ in range(k)]

    def _field(self, combo: tuple) -> TeamField | SimpleNamespace:
        """The teammates' field for one sampled combo (`_build_field`), cached per epoch."""
        f = self._field_cache.get(combo)
        if f is None:
            if self._field_bytes > FIELD_CACHE_BYTES:
                self._field_cache.clear()
                self._field_bytes = 0
            f = self._field_cache[combo] = self._build_field(combo)
            self._field_bytes += f.nbytes
        return f

    def _build_field(self, combo: tuple) -> TeamField | SimpleNamespace:
        """The team of the teammate plans `combo` over the window, as `_plan_value` reads it."""
        fps = [self._local(self.teammates[r].footprints[i]) for r, _, i in combo]
        return TeamField(self._local_values, fps)

    # ---- rollout policy -------------------------------------------------------------------------
    def _potential(self, scout_worth: np.ndarray, miss_t: np.ndarray) -> np.ndarray:
        """The rollout heuristic over the window: what a look from near each cell is worth to
        this robot. The cell values, scaled by the teammates' mean miss probabilities (a
        scout look's worth is the mean field's `w_scout`; under mi_ucb_exact what one more look
        that sees the cell adds to theirs), spread by each own sensor's visibility kernel,
        then blurred over a few primitives so that value some steps away still pulls. It
        ignores the overlap of the robot's own looks (a rollout keeps away from where it has
        been instead) and only orders moves: every plan is still scored exactly. Cost: two
        or three convolutions of the window per belief or teammate change (numerics.convolve)."""
        v, g = self._local_values, self.grid
        task_worth = (v.delta * log1p(v.a) if v.kind in ("mi_ucb", EXACT) else v.open_p
                      ) * miss_t
        terms = []
        if self.scout is not None and v.kind != "expectimax":
            s = self.scout.sensor
            terms.append((scout_worth, _kernel(g.cell, s.range, lambda d: visibility_curve(s, d))))
        if self.task is not None and not (v.kind == "info" and self.scout is not None):
            t = self.task.sensor
            flat = _kernel(g.cell, t.radius, lambda d: np.full_like(d, t.p_visible))
            terms.append((task_worth, flat))
        step = self.motion.step
        blur = _kernel(g.cell, 3 * step, lambda d: exp(-d / step))
        shape = self._window_shape
        h = np.zeros(shape)
        for worth, k in terms:
            h += convolve(worth.reshape(shape), k)
        self._goals = self._hotspots(h.ravel())
        h = convolve(h, blur).ravel()
        jitter = np.random.default_rng(int(self.rng.random() * 2**32)).random(len(h))
        return h + 1e-9 * (1.0 + np.abs(h).max()) * jitter  # ties broken, the same per seed

    def _hotspots(self, worth: np.ndarray) -> tuple[list[tuple[float, float]], list[float]]:
        """Goal points for goal-directed rollouts: the window cells with the most worth of a
        look from there (top GOALS), with cumulative weights proportional to that worth."""
        k = min(GOALS, len(worth))
        # the k largest, largest first, ties in cell order: one answer on every CPU (numpy's
        # argpartition orders its output by whichever SIMD kernel the CPU has)
        kth = np.partition(worth, len(worth) - k)[len(worth) - k]
        cand = np.flatnonzero(worth >= kth)
        top = cand[np.argsort(-worth[cand], kind="stable")[:k]]
        top = top[worth[top] > 0]
        if not len(top):
            return [], []
        w = worth[top]
        pts = [tuple(self.grid.centres[self.window[i]].tolist()) for i in top.tolist()]
        cum = np.cumsum(w / w.sum()).tolist()
        cum[-1] = 1.0
        return pts, cum

    def _mean_miss(self) -> tuple[np.ndarray, np.ndarray]:
        """The teammates' joint (scout, task) miss probability per window cell, averaged over
        their plan distributions: exact, since their choices are independent."""
        ms, mt = np.ones(len(self.window)), np.ones(len(self.window))
        for tm in self._in_reach():
            es, et = np.zeros(len(self.window)), np.zeros(len(self.window))
            for f, p in zip(tm.footprints, tm.probs, strict=True):
                lf = self._local(f)
                es[lf.scout_cells] += p * -expm1(lf.scout_logmiss)
                et[lf.task_cells] += p * -expm1(lf.task_logmiss)
            ms *= 1.0 - es
            mt *= 1.0 - et
        return ms, mt

    def _mean_seen(self) -> np.ndarray | None:
        """mi_ucb_exact: the teammates' joint seen-count pmf per window cell over their plan
        distributions (each teammate's mean pmf, convolved: exact, as their choices are
        independent and the information is linear in the pmf); None for other objectives."""
        if not self._local_values.exact:
            return None
        n = len(self.window)
        parts = []
        for tm in self._in_reach():
            local = [self._local(f) for f in tm.footprints]
            parts.append(mean_counts([(f.scout_cells, f.scout_seen) for f in local],
                                     tm.probs, n))
        return joint_counts(parts, n)

    def _teammate_epoch(self) -> None:
        """What depends on the teammates' distributions as a whole, rebuilt on first use
        after any of them changed: the potential and the mean-field team."""
        miss = self._mean_miss()
        self._ranked = {}
        self._goal_moves: dict[tuple[Pose, int], tuple | None] = {}
        self._mean_field = TeamField(self._local_values, (), miss, self._mean_seen())
        self._h = self._potential(self._mean_field.w_scout, miss[1])
        self._gain = (_LookGain(self._mean_field, self._task_w, self._h, self.g2l)
                      if self.task is not None and self.scout is None else None)

    def _ring(self, c: int) -> tuple[int, ...]:
        """Cells within one primitive's length (less a little) of cell c's centre."""
        r = self._rings.get(c)
        if r is None:
            r = tuple(self.grid.cells_within(c, 0.9 * self.motion.step)[0].tolist())
            self._rings[c] = r
        return r

    def _ranked_moves(self, pose: Pose) -> tuple[list[tuple[int, Pose, int, float]],
                                                  dict[int, tuple[int, Pose, int, float]]]:
        """Legal moves from `pose` with their cell's potential, best first, and the same moves
        by heading (cached until the potential changes)."""
        h, g2l = self._h, self.g2l
        mv = sorted(((a, p, c, float(h[g2l[c]])) for a, p, c in self.motion.moves(pose)),
                    key=lambda m: -m[3])
        entry = (mv, {m[0]: m for m in mv})
        self._ranked[pose] = entry
        return entry

    def _toward(self, pose: Pose, goal: int, mv: list) -> tuple | None:
        """The move from `pose` that gets closest to hotspot `goal`; None once within one
        primitive of it (cached with the ranked moves)."""
        key = (pose, goal)
        m = self._goal_moves.get(key, 0)
        if m == 0:
            target = self._goals[0][goal]
            if math.dist(pose, target) <= self.motion.step:
                m = None
            else:
                m = min(mv, key=lambda m: math.dist(m[1], target))
            self._goal_moves[key] = m
        return m

    # ---- search -------------------------------------------------------------------------------
    def _own(self, cells: list[int]) -> PlanFootprint:
        """The own plan's footprint, in window indices."""
        return plan_footprint(cells, self._scout_w, self._task_w, len(self.window),
                              self._counts)

    def _expand(self, node: int) -> int:
        """Create one untried child of `node` (an unvisited child's D-UCT score is infinite, so
        every child is tried once before any is revisited)."""
        unt = self.untried[node]
        a = unt.pop()
        nxt = self.motion.apply(self.pose[node], a)
        k = len(self.parent)
        self.parent.append(node)
        self.action.append(a)
        self.pose.append(nxt)
        self.cell.append(self.grid.cell_of(nxt))
        self.depth.append(self.depth[node] + 1)
        self.children.append([])
        self.untried.append(None)
        self.n.append(0.0)
        self.s.append(0.0)
        self.tl.append(self.plays[node])
        self.plays.append(0)
        self.seq.append(())
        self.best.append(-math.inf)
        self.children[node].append(k)
        return k

    def _grow(self) -> None:
        """One GrowTree sample: select, expand, sample teammates, roll out, evaluate, back up."""
        p = self.params
        if self._ranked is None:
            self._teammate_epoch()
        dmax = self.max_depth
        node, path = 0, [0]
        fmin = self.fmin if self.fmin < self.fmax else 0.0
        inv = 1.0 / (self.fmax - self.fmin) if self.fmin < self.fmax else 1.0
        while self.depth[node] < dmax:
            unt = self.untried[node]
            if unt is None:
                unt = [a for a, _, _ in self.motion.moves(self.pose[node])]
                self.rng.shuffle(unt)
                self.untried[node] = unt
            if unt:
                node = self._expand(node)
                path.append(node)
                break
            ch = self.children[node]
            if not ch:
                break
            node = duct_select(ch, self.n, self.s, self.tl, self.plays[node], p.gamma, p.c_p,
                               fmin, inv)
            path.append(node)
        cells = [self.cell[k] for k in path[1:]]
        acts = [self.action[k] for k in path[1:]]
        pose = self.pose[node]
        rnd = self.rng.random
        table, ranked = self._ranked, self._ranked_moves
        eps = p.rollout_random
        # a rollout keeps away from where it has been: no cell within one primitive of a
        # pose before the current one (backtracking re-covers what the robot just saw)
        rings, ring = self._rings, self._ring
        here = self.cell[0]
        near: set[int] = set()
        for c in cells:
            near.update(rings.get(here) or ring(here))
            here = c
        prev = acts[-1] if acts else -1
        # a task-only robot tracks what its camera has seen on the path (its own miss per
        # cell), so that its greedy moves are scored on what a look would still add
        # (lazily: the cells since the last greedy pick are looked from only before the next
        # one, in path order, so the same products; the path's last looks never are)
        gain = self._gain
        seen: dict[int, float] | None = None
        unseen_from = 0  # cells[:unseen_from] have been looked from, into `seen`
        if gain is not None:
            seen = {}
        # Three kinds of rollout: the best continuation known after the parent, tried after
        # this node's move instead (a local variation of the incumbent); heading for one of
        # the potential's hotspots, then greedy; greedy from the start
        follow: tuple[int, ...] = ()
        goal = -1
        if len(path) > 1 and rnd() < FOLLOW:
            follow = self.seq[path[-2]][self.depth[node]:]
        if not follow and self._goals[0] and rnd() < GOAL_SHARE:
            goal = bisect.bisect_right(self._goals[1], rnd())
        fi = 0
        for _ in range(dmax - self.depth[node]):
            entry = table.get(pose) or ranked(pose)
            mv = entry[0]
            if not mv:
                break
            if fi < len(follow):
                m = entry[1].get(follow[fi])
                fi += 1
                if m is None:  # the variation ran into an obstacle: greedy from here
                    follow, m = (), mv[0]
            elif goal >= 0:
                m = self._toward(pose, goal, mv)
                if m is None:  # arrived: greedy from here
                    goal = -1
            else:
                m = None
            if m is None:
                if rnd() < eps:
                    m = mv[int(rnd() * len(mv))]
                elif seen is not None:
                    for c in cells[unseen_from:]:
                        gain.see(seen, c)
                    unseen_from = len(cells)
                    m = gain.pick(mv, entry[1], prev, near, seen)
                else:  # greedy on the potential; straight on when that is nearly as good
                    m = mv[0]
                    if m[2] in near:
                        m = next((m for m in mv if m[2] not in near), m)
                    if m[0] != prev:
                        m2 = entry[1].get(prev)
                        if (m2 is not None and m2[3] >= m[3] - MOMENTUM * abs(m[3])
                                and m2[2] not in near):
                            m = m2
            a, pose, c = m[0], m[1], m[2]
            prev = a
            near.update(rings.get(here) or ring(here))
            here = c
            acts.append(a)
            cells.append(c)
        if cells:
            # the best completion is judged on the teammates' mean field: one sampled plan
            # each is too noisy a judge (a rare plan of theirs that leaves a target open makes
            # a lucky score that no other draw repeats)
            own, f, fm = self._score_rollout(cells)
        else:
            own, f, fm = None, 0.0, 0.0
        self.evaluations += 1
        if f < self.fmin:
            self.fmin = f
        if f > self.fmax:
            self.fmax = f
        g = p.gamma
        n, s, tl, plays, best = self.n, self.s, self.tl, self.plays, self.best
        n[0] += 1.0
        s[0] += f
        seq = None
        for i in range(1, len(path)):
            par, k = path[i - 1], path[i]
            c = plays[par] + 1
            plays[par] = c
            d = g ** (c - tl[k])
            n[k] = n[k] * d + 1.0
            s[k] = s[k] * d + f
            tl[k] = c
            if fm > best[k]:  # each node lends X the best completion found through it
                best[k] = fm
                if seq is None:
                    seq = tuple(acts)
                self.seq[k] = seq
        if seq is not None and cells and self._offer(seq, fm):
            # X may take it: the q update scores it again
            self._own_cache[seq] = own

    def _score_rollout(self, cells: list[int]) -> tuple[list[int] | PlanFootprint, float, float]:
        """A rollout standing in `cells` in turn: what `_plan_value` takes of it (`_own_plan`),
        its difference reward against one sampled plan per teammate, and against the
        teammates' mean field."""
        sampled = self._field(self._sample_combo())
        own = self._own_plan(cells)
        f, fm = differences(sampled, self._mean_field, own)
        return own, f, fm

    def _offer(self, seq: tuple[int, ...], value: float) -> bool:
        """A node's new best completion: into the top-N if it ranks there (True if it went
        in). The footprint of a sequence that drops out is forgotten unless X holds it."""
        top = self._top
        if seq in self._in_top:
            return False
        if len(top) < self.params.top_n:
            heapq.heappush(top, (value, -self.evaluations, seq))
        elif value > top[0][0]:
            _, _, out = heapq.heappushpop(top, (value, -self.evaluations, seq))
            self._in_top.discard(out)
            if out not in self.X:
                self._own_cache.pop(out, None)
        else:
            return False
        self._in_top.add(seq)
        return True

    # ---- the plan distribution ----------------------------------------------------------------
    def _resample(self) -> None:
        """X = the top-N distinct best completions found through the tree's nodes, ranked by
        their value against the teammates' mean field (earlier finds first among equals; kept
        up to date as they are found, see `_offer`). Compared with the old X as a set: a
        sequence that stays keeps its q, so q can concentrate."""
        if self.tree_size <= 1:
            return
        out = self._top_sequences()
        self.resamples += 1
        if set(out) != set(self.X):
            self.x_changes += 1
            self._pc_combos = []  # fresh teammate samples for each new X
        # sequences that stay keep their q, new ones enter with a fair share; renormalised
        if not out:
            self.X, self.q = [], []
            return
        old = dict(zip(self.X, self.q, strict=True))
        fair = 1.0 / len(out)
        q = [old.get(x, fair) for x in out]
        z = sum(q)
        self.X, self.q = out, [v / z for v in q]

    def _combos(self) -> list[tuple[tuple, float]]:
        """Teammate plans to average over in the q update: all joint choices when there are at
        most `pc_samples`, else `pc_samples` random ones. Drawn once per X and teammate state
        (common random numbers), so repeated updates reuse cached evaluations."""
        tms = self._in_reach()
        key = tuple((tm.robot, tm.version) for tm in tms)
        if self._pc_key == key and self._pc_combos:
            return self._pc_combos
        total = math.prod(len(tm.footprints) for tm in tms)
        k = self.params.pc_samples
        if total <= k:
            combos = [((), 1.0)]
            for tm in tms:
                combos = [(c + ((tm.robot, tm.version, i),), w * pi)
                          for c, w in combos for i, pi in enumerate(tm.probs)]
        else:
            combos = [(c, 1.0 / k) for c in self._sample_combos(k)]
        self._pc_key, self._pc_combos = key, combos
        return combos

    def _evaluate(self, seq: tuple[int, ...], combo: tuple) -> float:
        key = (seq, combo)
        v = self._eval_cache.get(key)
        if v is None:
            own = self._own_cache.get(seq)
            if own is None:
                own = self._own_plan([c for _, c in self.motion.rollout(self.root_pose, seq)])
                self._own_cache[seq] = own
            v = self._plan_value(own, combo)
            self.evaluations += 1
            if len(self._eval_cache) > EVAL_CACHE_MAX:
                self._forget_evaluations()
            self._eval_cache[key] = v
        return v

    def _forget_evaluations(self) -> None:
        """Empty the cache of (sequence, teammate plans) evaluations."""
        self._eval_cache.clear()

    def _own_plan(self, cells: list[int]) -> list[int] | PlanFootprint:
        """The own plan standing in `cells` in turn, as `_plan_value` takes it: its footprint."""
        return self._own(cells)

    def _plan_value(self, own: list[int] | PlanFootprint, combo: tuple) -> float:
        """The own plan's difference reward against teammate plans `combo`."""
        return self._field(combo).difference(own)

    # ---- what the benches measure (deploy/bench), without the planner's private names ------
    @property
    def local_values(self) -> CellValues | None:
        """The cell values over the planning window (indices 0..len(window) - 1)."""
        return self._local_values

    def footprint(self, cells: list[int]) -> PlanFootprint:
        """The footprint of this robot standing in grid cells `cells` in turn, in window
        indices."""
        return self._own(cells)

    def sample_teammates(self) -> tuple:
        """One draw of the teammates' plans from their distributions (the planner's own
        stream), as `plan_value` takes it."""
        return self._sample_combo()

    def plan_value(self, cells: list[int], combo: tuple) -> float:
        """The difference reward of this robot standing in `cells` in turn against the
        teammate plans `combo`, scored as the planner scores its rollouts."""
        return self._plan_value(self._own_plan(cells), combo)

    def _update_distribution(self) -> None:
        if len(self.X) < 2:
            return
        combos = self._combos()
        lo = self.fmin if self.fmin < self.fmax else 0.0
        inv = 1.0 / (self.fmax - self.fmin) if self.fmin < self.fmax else 1.0
        # E_q[f | x] is kept per x while the teammate samples and the reward range stay (most
        # updates between two resamples change neither): the same sums, not re-done
        held = self._cond_for
        if held is None or held[0] is not combos or held[1] != (lo, inv):
            self._cond, self._cond_for = {}, (combos, (lo, inv))
        known = self._cond
        cond = []
        for x in self.X:
            v = known.get(x)
            if v is None:
                v = known[x] = self._conditional(x, combos, lo, inv)
            cond.append(v)
        p = self.params
        self.q = pc_update(self.q, cond, p.alpha, self.beta)
        self.beta = max(p.beta_min, self.beta * p.beta_cooling)

    def _conditional(self, x: tuple[int, ...], combos: list[tuple[tuple, float]], lo: float,
                     inv: float) -> float:
        """E_q[f | x] over the teammate samples, f normalised to the observed range."""
        return sum(w * (self._evaluate(x, c) - lo) * inv for c, w in combos)

    # ---- anytime API --------------------------------------------------------------------------
    def iterate(self, count: int) -> None:
        """Run `count` rollouts, with q updates and X resamples on their schedule."""
        if self.values is None:
            raise RuntimeError("set_values(belief values) before planning")
        if self.max_depth == 0:
            return
        p = self.params
        while count > 0:  # the rollouts up to the next q update, then that update
            k = min(count, p.rollouts_per_update - self._rollouts % p.rollouts_per_update)
            self._grow_many(k)
            self.iterations += k
            self._rollouts += k
            count -= k
            if self._rollouts % p.rollouts_per_update == 0:
                if not self.X or self._updates % p.updates_per_resample == 0:
                    self._resample()
                self._update_distribution()
                self._updates += 1

    def _grow_many(self, count: int) -> None:
        for _ in range(count):
            self._grow()

    def run_for(self, seconds: float, chunk: int = 50) -> int:
        """Plan for about `seconds` of wall time; returns the rollouts done."""
        start, done = time.perf_counter(), 0
        while time.perf_counter() - start < seconds:
            self.iterate(chunk)
            done += chunk
        return done

    def plan(self) -> PlanDistribution:
        if not self.X:
            self._resample()
        return PlanDistribution(self.robot, self.root_step, self.root_pose, tuple(self.X),
                                tuple(self.q))

    def chosen(self) -> tuple[int, ...]:
        """The sequence the robot acts on: argmax q over X (the earliest of ties); () if X is
        empty."""
        if not self.X:
            self._resample()
        if not self.X:
            return ()
        return self.X[max(range(len(self.X)), key=lambda i: (self.q[i], -i))]

    def chosen_terms(self) -> tuple[float, float] | None:
        """The MI-UCB terms (MI part, delta x CGF part) of the chosen sequence's difference
        reward against the teammates' mean field as it stands now (what X is ranked by, with
        the teammates' latest plans); None if there is no chosen sequence. Reads the planner's
        state only: no random number is drawn, nothing the search uses changes."""
        if not self.X or self._local_values is None:
            return None
        seq = self.X[max(range(len(self.X)), key=lambda i: (self.q[i], -i))]
        cells = [c for _, c in self.motion.rollout(self.root_pose, seq)]
        if not cells:
            return None
        return plan_terms(self._local_values, *self._mean_miss(), self._own(cells))

    def best_action(self) -> int:
        """First primitive of the chosen sequence; HOLD if no primitive is legal or nothing
        was planned."""
        seq = self.chosen()
        if seq:
            return seq[0]
        if self.children[0]:
            return self.action[max(self.children[0], key=lambda k: self.n[k])]
        moves = self.motion.moves(self.root_pose)
        return moves[0][0] if moves else HOLD

    def advance(self, action: int, pose: Pose, step: int) -> None:
        """The robot executed `action` and is now at `pose` at `step`: keep the chosen child's
        subtree as the new tree (or start afresh if the world put the robot elsewhere)."""
        child = next((k for k in self.children[0] if self.action[k] == action), None)
        if child is None or self.pose[child] != pose:
            self.reset(pose, step)
            return
        keep = [child]
        for k in keep:  # breadth-first; the list grows while we walk it
            keep.extend(self.children[k])
        new_id = {old: i for i, old in enumerate(keep)}
        take = lambda xs: [xs[k] for k in keep]  # noqa: E731
        self.parent = [-1] + [new_id[self.parent[k]] for k in keep[1:]]
        self.action, self.pose, self.cell = take(self.action), take(self.pose), take(self.cell)
        base = self.depth[child]
        self.depth = [self.depth[k] - base for k in keep]
        self.children = [[new_id[c] for c in self.children[k]] for k in keep]
        self.untried = [None if self.untried[k] is None else list(self.untried[k]) for k in keep]
        self.n, self.s, self.tl = take(self.n), take(self.s), take(self.tl)
        self.plays, self.seq = take(self.plays), take(self.seq)
        # what the kept subtree learnt was scored from the old root and belief: keep it as a
        # prior worth half its weight, so fresh rollouts soon outweigh it
        self.n = [x * KEEP_WEIGHT for x in self.n]
        self.s = [x * KEEP_WEIGHT for x in self.s]
        self.root_pose, self.root_step = pose, step
        self._new_epoch()

    @property
    def tree_size(self) -> int:
        return len(self.n)
