"""Dec-MCTS (Best, Cliff, Patten, Mettu, Fitch, IJRR 2019) for one robot.

The robot grows a tree over its own primitive sequences only. Teammates enter through their
broadcast plan distributions (X, q): each rollout samples one sequence per teammate and scores the
robot's difference reward against it. Every `rollouts_per_update` rollouts the robot's own
distribution q over its top-N sequences X moves by the probability-collectives update; every
`updates_per_resample` updates X is re-chosen from the tree.

Pure and deterministic given the seed: no clocks, threads or I/O here; `run_for` only reads a
clock to stop.

The tree is stored as parallel lists indexed by node id (root is 0): cheap to walk in Python, and
the top-N selection becomes one numpy argsort over the means.
"""

from __future__ import annotations

import bisect
import math
import random
import time
from dataclasses import dataclass, field

import numpy as np

from miucb_world.kernel.geometry import Footprints, GridMap, MotionModel, Pose
from miucb_world.kernel.scenario import PlannerParams, Scenario
from miucb_world.kernel.sensing import HOLD

from .objectives import (
    CellValues,
    PlanFootprint,
    TeamField,
    WindowFootprints,
    localize,
    plan_footprint,
)

LEGACY_TAU = 10  # the team files' updates_per_resample when this planner was current
FIELD_CACHE_BYTES = 32 << 20  # teammate fields kept per planner epoch
KEEP_WEIGHT = 0.5  # weight of a kept subtree's statistics after the robot moves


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
    footprints: list[PlanFootprint] = field(default_factory=list)
    cum: list[float] = field(default_factory=list)
    probs: list[float] = field(default_factory=list)


def duct_select(children: list[int], n: list[float], s: list[float], tl: list[int], plays: int,
                gamma: float, c_p: float, fmin: float, inv_range: float) -> int:
    """The child maximising the D-UCT score
    `U_j = Fbar_j(gamma) + 2 C_p sqrt(log t(gamma) / t_j(gamma))`, with counts discounted by
    the parent's plays since each child's last update, and means normalised to [0, 1] by the
    observed reward range. A child never played has U = inf."""
    dec = [n[j] * gamma ** (plays - tl[j]) for j in children]
    total = sum(dec)
    log_t = math.log(total) if total > 1.0 else 0.0
    best, best_u = children[0], -math.inf
    for j, nj in zip(children, dec, strict=True):
        if nj <= 0.0:
            return j
        mean = min(1.0, max(0.0, (s[j] / n[j] - fmin) * inv_range))  # stale means stay in range
        u = mean + 2.0 * c_p * math.sqrt(log_t / nj)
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


class DecMCTS:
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
        self._sensor_fps: dict[int, Footprints] = {}
        self.motion = self._motion(spec.step)
        self.scout, self.task = self._footprints(spec)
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
            self._motions[step] = MotionModel(self.grid, step, self.scenario.mission.headings)
        return self._motions[step]

    def _footprints(self, spec) -> tuple[Footprints | None, Footprints | None]:
        def fp(role: str) -> Footprints | None:
            if role not in spec.roles:
                return None
            sensor = self.scenario.sensor_of(spec, role)
            if id(sensor) not in self._sensor_fps:  # one cache per sensor, shared by robots
                self._sensor_fps[id(sensor)] = Footprints(self.grid, sensor)
            return self._sensor_fps[id(sensor)]

        return fp("scout"), fp("task")

    def set_grid(self, grid: GridMap, new_obstacles: np.ndarray) -> None:
        """The robot learnt obstacles: plan on `grid` (the old map plus `new_obstacles`) from
        now on. Motion and footprint caches are carried over where no new obstacle can change
        them; every teammate's plan is re-rolled on the new map; the tree is forgotten (its
        edges may cross the new obstacles), from the same root. Draws no random number."""
        self.grid = grid
        self._motions = {k: m.rebased(grid, new_obstacles) for k, m in self._motions.items()}
        old = self._sensor_fps
        self._sensor_fps = {k: f.rebased(grid, new_obstacles) for k, f in old.items()}
        swap = {id(f): self._sensor_fps[k] for k, f in old.items()}
        self.motion = self._motions[self.motion.step]
        self.scout = None if self.scout is None else swap[id(self.scout)]
        self.task = None if self.task is None else swap[id(self.task)]
        for tm in self._absent.values():  # every teammate, present or not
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
        self.seq: list[tuple[int, ...]] = [()]
        self.seq_step: list[int] = [step]
        self._new_epoch()

    def _new_epoch(self) -> None:
        """State that is only valid for one root and one belief. The window is every cell the
        robot's own plan could see from this root within the horizon; the difference reward
        cannot change anywhere else, so teammates' plans are folded in only there."""
        g = self.grid
        reach = self.max_depth * self.motion.step + max(
            (f.sensor.range if f.sensor.kind == "scout" else f.sensor.radius)
            for f in (self.scout, self.task) if f is not None)
        r = int(math.ceil(reach / g.cell)) + 1
        ci, cj = g.ij(g.cell_of(self.root_pose))
        ii, jj = np.meshgrid(np.arange(max(0, ci - r), min(g.nx, ci + r + 1)),
                             np.arange(max(0, cj - r), min(g.ny, cj + r + 1)))
        self.window = (jj * g.nx + ii).ravel()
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
        self._own_cache: dict[tuple[int, ...], PlanFootprint] = {}
        self._field_cache: dict[tuple, TeamField] = {}
        self._eval_cache: dict[tuple, float] = {}
        self._pc_key: tuple = ()
        self._pc_combos: list[tuple[tuple, float]] = []

    @property
    def max_depth(self) -> int:
        return max(0, min(self.params.horizon, self.steps - self.root_step))

    def set_values(self, values: CellValues) -> None:
        """New belief: new cell values. Tree statistics stay and fade by discounting."""
        self.values = values
        self._local_values = values.restrict(self.window)
        self._field_cache.clear()
        self._field_bytes = 0
        self._eval_cache.clear()
        self.fmin, self.fmax = math.inf, -math.inf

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
            self._field_cache.clear()
            self._eval_cache.clear()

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
        n = self.grid.n
        here = self.grid.cell_of(tm.pose)
        fps, probs = [], []
        if tm.plan is not None:
            skip = max(0, tm.step - tm.plan.step)
            for seq, qx in zip(tm.plan.sequences, tm.plan.q, strict=True):
                if skip:  # a plan from before its last moves: keep it only if it made them
                    done = tm.motion.rollout_poses(tm.plan.pose, seq[:skip])
                    if len(done) < skip or done[-1] != tm.pose:
                        continue
                poses = tm.motion.rollout_poses(tm.pose, seq[skip:])
                cells = [self.grid.cell_of(p) for p in poses] or [here]
                fps.append(plan_footprint(cells, tm.scout, tm.task, n))
                probs.append(qx)
        if not fps:  # not heard from: assume it stays where it was last seen
            fps, probs = [plan_footprint([here], tm.scout, tm.task, n)], [1.0]
        z = sum(probs)
        tm.footprints = fps
        tm.probs = [p / z for p in probs]
        tm.cum = list(np.cumsum(tm.probs))
        tm.cum[-1] = 1.0

    def _sample_combo(self) -> tuple:
        rnd = self.rng.random
        return tuple((tm.robot, tm.version, bisect.bisect_right(tm.cum, rnd()))
                     for tm in self.teammates.values())

    def _field(self, combo: tuple) -> TeamField:
        f = self._field_cache.get(combo)
        if f is None:
            if self._field_bytes > FIELD_CACHE_BYTES:
                self._field_cache.clear()
                self._field_bytes = 0
            fps = [localize(self.teammates[r].footprints[i], self.g2l) for r, _, i in combo]
            f = TeamField(self._local_values, fps)
            self._field_cache[combo] = f
            self._field_bytes += f.nbytes
        return f

    # ---- search -------------------------------------------------------------------------------
    def _own(self, cells: list[int]) -> PlanFootprint:
        """The own plan's footprint, in window indices."""
        return plan_footprint(cells, self._scout_w, self._task_w, len(self.window))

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
        self.seq_step.append(self.root_step)
        self.children[node].append(k)
        return k

    def _grow(self) -> None:
        """One GrowTree sample: select, expand, sample teammates, roll out, evaluate, back up."""
        p = self.params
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
        moves = self.motion.moves
        for _ in range(dmax - self.depth[node]):
            mv = moves(pose)
            if not mv:
                break
            a, pose, c = mv[int(rnd() * len(mv))]
            acts.append(a)
            cells.append(c)
        f = self._field(self._sample_combo()).difference(self._own(cells)) if cells else 0.0
        self.evaluations += 1
        if f < self.fmin:
            self.fmin = f
        if f > self.fmax:
            self.fmax = f
        g = p.gamma
        n, s, tl, plays = self.n, self.s, self.tl, self.plays
        n[0] += 1.0
        s[0] += f
        for i in range(1, len(path)):
            par, k = path[i - 1], path[i]
            c = plays[par] + 1
            plays[par] = c
            d = g ** (c - tl[k])
            n[k] = n[k] * d + 1.0
            s[k] = s[k] * d + f
            tl[k] = c
        leaf = path[-1]
        if not self.seq[leaf]:
            self.seq[leaf] = tuple(acts)

    # ---- the plan distribution ----------------------------------------------------------------
    def _resample(self) -> None:
        """X = the full sequences of the top-N nodes by discounted mean; reset q if X changed."""
        m = len(self.n)
        if m <= 1:
            return
        nn = np.asarray(self.n[1:])
        means = np.asarray(self.s[1:]) / np.maximum(nn, 1e-300)
        # a node seen once is one lucky rollout, not a plan: rank the well-visited ones
        means[nn < getattr(self.params, "min_visits", 3.0)] = -np.inf
        order = np.argsort(-means, kind="stable") + 1
        order = order[np.isfinite(means[order - 1])]
        off = self.root_step
        out: list[tuple[int, ...]] = []
        seen = set()
        for k in order.tolist():
            seq = self.seq[k][off - self.seq_step[k]:]
            if seq and seq not in seen:
                seen.add(seq)
                out.append(seq)
                if len(out) == self.params.top_n:
                    break
        self._pc_combos = []  # fresh teammate samples for each new X
        self.resamples += 1
        if out != self.X:
            self.x_changes += 1
            self.X = out
            self.q = [1.0 / len(out)] * len(out)
            self.beta = self.params.beta0

    def _combos(self) -> list[tuple[tuple, float]]:
        """Teammate plans to average over in the q update: all joint choices when there are at
        most `pc_samples`, else `pc_samples` random ones. Drawn once per X and teammate state
        (common random numbers), so repeated updates reuse cached evaluations."""
        key = tuple((tm.robot, tm.version) for tm in self.teammates.values())
        if self._pc_key == key and self._pc_combos:
            return self._pc_combos
        tms = list(self.teammates.values())
        total = math.prod(len(tm.footprints) for tm in tms)
        k = self.params.pc_samples
        if total <= k:
            combos = [((), 1.0)]
            for tm in tms:
                combos = [(c + ((tm.robot, tm.version, i),), w * pi)
                          for c, w in combos for i, pi in enumerate(tm.probs)]
        else:
            combos = [(self._sample_combo(), 1.0 / k) for _ in range(k)]
        self._pc_key, self._pc_combos = key, combos
        return combos

    def _evaluate(self, seq: tuple[int, ...], combo: tuple) -> float:
        key = (seq, combo)
        v = self._eval_cache.get(key)
        if v is None:
            own = self._own_cache.get(seq)
            if own is None:
                poses = self.motion.rollout_poses(self.root_pose, seq)
                own = self._own([self.grid.cell_of(x) for x in poses])
                self._own_cache[seq] = own
            v = self._field(combo).difference(own)
            self.evaluations += 1
            if len(self._eval_cache) > 50_000:
                self._eval_cache.clear()
            self._eval_cache[key] = v
        return v

    def _update_distribution(self) -> None:
        if len(self.X) < 2:
            return
        combos = self._combos()
        lo = self.fmin if self.fmin < self.fmax else 0.0
        inv = 1.0 / (self.fmax - self.fmin) if self.fmin < self.fmax else 1.0
        cond = [sum(w * (self._evaluate(x, c) - lo) * inv for c, w in combos) for x in self.X]
        p = self.params
        self.q = pc_update(self.q, cond, p.alpha, self.beta)
        self.beta = max(p.beta_min, self.beta * p.beta_cooling)

    # ---- anytime API --------------------------------------------------------------------------
    def iterate(self, count: int) -> None:
        """Run `count` rollouts, with q updates and X resamples on their schedule."""
        if self.values is None:
            raise RuntimeError("set_values(belief values) before planning")
        if self.max_depth == 0:
            return
        p = self.params
        for _ in range(count):
            self._grow()
            self.iterations += 1
            self._rollouts += 1
            if self._rollouts % p.rollouts_per_update == 0:
                if not self.X or self._updates % LEGACY_TAU == 0:
                    self._resample()
                self._update_distribution()
                self._updates += 1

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
        self.plays, self.seq, self.seq_step = take(self.plays), take(self.seq), take(self.seq_step)
        # what the kept subtree learnt was scored from the old root and belief: keep it as a
        # prior worth half its weight, so fresh rollouts soon outweigh it
        self.n = [x * KEEP_WEIGHT for x in self.n]
        self.s = [x * KEEP_WEIGHT for x in self.s]
        self.root_pose, self.root_step = pose, step
        self._new_epoch()

    @property
    def tree_size(self) -> int:
        return len(self.n)
