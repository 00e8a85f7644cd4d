"""Ground truth and the physics of one mission: target placement, robot poses, motion, sensing
and the confirmation ledger. Pure given (scenario, seed): the random stream of each look is keyed
by (seed, robot, step), so replies do not depend on the order robots ask in.

Perception failures (the scenario's `perception` section and `map.obstacles_known`) are applied
here too, after the usual draws and with random streams of their own, so that a scenario without
them gives bit-identical looks: a blind scout's look is sampled and then emptied; a lost
confirmation is drawn per (seed, robot, step, cell); obstacles seen are deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .kernel.geometry import Footprints, GridMap, MotionModel, Pose
from .kernel.scenario import RobotSpec, Scenario, ScenarioError, ScoutSensor, TaskSensor
from .kernel.sensing import HOLD, Observation, StepResult
from .mechanism import MechanismTracker

UNREPORTED_SALT = 0x0B5C0DE  # the lost-confirmation draws' own stream


@dataclass
class Confirmation:
    cell: int
    robot: str
    step: int


@dataclass(frozen=True)
class Unreported:
    """A target a robot's task sensor saw, deliberately not reported (not even to itself)."""

    cell: int
    robot: str
    step: int


@dataclass(frozen=True)
class Discovery:
    """The first look (earliest step, then the robot listed first) that sensed an obstacle
    cell, in a mission whose robots start without the obstacles."""

    cell: int
    robot: str
    step: int


@dataclass
class RobotState:
    spec: RobotSpec
    index: int
    pose: Pose
    distance: float = 0.0
    step: int = 0
    scout: Footprints | None = None
    task: Footprints | None = None


def free_target_cells(scenario: Scenario, grid: GridMap) -> np.ndarray:
    """Cells where a random target may go: free, and outside every robot's start task footprint
    (a target confirmed before anyone moves tells nothing about planning)."""
    ok = ~grid.blocked_flat.copy()
    for r in scenario.robots:
        c = grid.cell_of(r.start)
        radius = grid.cell * 0.5
        s = scenario.sensor_of(r, "task")
        if isinstance(s, TaskSensor):
            radius = max(radius, s.radius)
        idx, _ = grid.cells_within(c, radius)
        ok[idx] = False
        ok[c] = False
    return np.flatnonzero(ok)


def check_targets_fit(scenario: Scenario, source: str) -> None:
    """`targets.count` fits on the cells targets may be placed on (free, away from the robots'
    starts): checked when a team file is loaded, not after every process has started."""
    count = scenario.targets.count
    if count:
        n = len(free_target_cells(scenario, GridMap(scenario.map)))
        if count > n:
            raise ScenarioError(f"{source}: targets.count: {count} targets, but only {n} free "
                                f"cells lie away from the robots' starts")


def place_targets(scenario: Scenario, grid: GridMap, seed: int) -> np.ndarray:
    if scenario.targets.cells is not None:
        nx = grid.nx
        return np.array(sorted({j * nx + i for i, j in scenario.targets.cells}), dtype=np.int64)
    free = free_target_cells(scenario, grid)
    count = scenario.targets.count or 0
    if count > len(free):
        raise ValueError(f"cannot place {count} targets on {len(free)} free cells")
    rng = np.random.default_rng([seed, 0x7A56E7])
    return np.sort(rng.choice(free, size=count, replace=False)).astype(np.int64)


class World:
    """The truth of one mission. Robots learn about it only through `step` and `sense`."""

    def __init__(self, scenario: Scenario, seed: int):
        self.scenario = scenario
        self.seed = seed
        self.grid = GridMap(scenario.map)
        self.targets = place_targets(scenario, self.grid, seed)
        self.truth = np.zeros(self.grid.n, dtype=bool)
        self.truth[self.targets] = True
        self.confirmed: dict[int, Confirmation] = {}
        self.perception = scenario.perception
        self.obstacles_known = scenario.map.obstacles_known
        self.unreported: dict[tuple[int, str, int], Unreported] = {}
        self.discovered: dict[int, Discovery] = {}
        self.bumps: dict[tuple[str, int], int] = {}  # (robot, step) -> obstacle it ran into
        self.robots: dict[str, RobotState] = {}
        self.mechanism = MechanismTracker(scenario, self.grid, self.truth)
        self._motion: dict[float, MotionModel] = {}
        for k, spec in enumerate(scenario.robots):
            st = RobotState(spec=spec, index=k, pose=(float(spec.start[0]), float(spec.start[1])))
            for role in ("scout", "task"):
                if role in spec.roles:
                    setattr(st, role, Footprints(self.grid, scenario.sensor_of(spec, role)))
            self.robots[spec.id] = st

    def motion(self, robot: str) -> MotionModel:
        step = self.robots[robot].spec.step
        if step not in self._motion:
            # the moves of a step's poses: each robot's (and a resumed world's replayed ones)
            self._motion[step] = MotionModel(self.grid, step, self.scenario.mission.headings,
                                             moves_max=8 * len(self.scenario.robots))
        return self._motion[step]

    def sense(self, robot: str, step: int, bumped: int = -1) -> Observation:
        """Sample robot's sensors at its current pose. Deterministic in (seed, robot, step).
        `bumped`: the obstacle cell a refused move of this step ran into (-1: none)."""
        return self._look(robot, step, bumped)[0]

    def _look(self, robot: str, step: int, bumped: int = -1) -> tuple[Observation, np.ndarray]:
        """The observation, and the target cells its task sensor saw but does not report."""
        st = self.robots[robot]
        rng = np.random.default_rng([self.seed, st.index, step, 0x5E75E])
        c = self.grid.cell_of(st.pose)
        empty = np.zeros(0, dtype=np.int64)
        scout_cells, scout_y, task_cells = empty, np.zeros(0, dtype=bool), empty
        if st.scout is not None:
            sensor: ScoutSensor = st.scout.sensor  # type: ignore[assignment]
            idx, p, _ = st.scout.get(c)
            seen = rng.random(len(idx)) < p
            scout_cells = idx[seen]
            prob1 = np.where(self.truth[scout_cells], sensor.p_detect, sensor.p_false)
            scout_y = rng.random(len(scout_cells)) < prob1
        if st.task is not None:
            idx, p, _ = st.task.get(c)
            seen = rng.random(len(idx)) < p
            task_cells = idx[seen]
        hits = task_cells[self.truth[task_cells]]
        blind = st.scout is not None and self.blind(robot, step)
        if blind:  # sampled above all the same, so the task sensor's draws do not move
            scout_cells, scout_y = empty, np.zeros(0, dtype=bool)
        lost = empty
        if len(hits) and self._unreporting:
            lost = self.unreported_cells(robot, step, hits)
            if len(lost):  # the robot itself does not know: neither a hit nor an empty look
                hits = np.setdiff1d(hits, lost)
                task_cells = np.setdiff1d(task_cells, lost)
        obstacles = empty
        if not self.obstacles_known:
            parts = [fp.obstacles(c) for fp in (None if blind else st.scout, st.task)
                     if fp is not None]
            if bumped >= 0:
                parts.append(np.array([bumped], dtype=np.int64))
            obstacles = np.unique(np.concatenate(parts)) if parts else empty
        return (Observation(robot, step, st.pose, scout_cells, scout_y, task_cells, hits,
                            obstacles), lost)

    @property
    def _unreporting(self) -> bool:
        u = self.perception.unreported
        return u.probability > 0 or bool(u.events)

    def blind(self, robot: str, step: int) -> bool:
        """Whether robot's scout sensor is blind at this step (a scripted failure)."""
        return any(b.robot == robot and b.from_step <= step <= b.to_step
                   for b in self.perception.blind)

    def unreported_cells(self, robot: str, step: int, hits: np.ndarray) -> np.ndarray:
        """Which of these task-sensor hits go unreported: a scripted event matches, or the
        probability's draw, keyed by (seed, robot, step, cell) so that it does not depend on
        which cells or robots were drawn for before."""
        u = self.perception.unreported
        st = self.robots[robot]
        nx = self.grid.nx
        drawn = u.probability > 0 and (u.robots is None or robot in u.robots)
        out = []
        for c in hits.tolist():
            cell = (c % nx, c // nx)
            lost = any((e.robot is None or e.robot == robot)
                       and (e.cell is None or tuple(e.cell) == cell)
                       and e.from_step <= step and (e.to_step is None or step <= e.to_step)
                       for e in u.events)
            if drawn:  # drawn whether or not an event already matched: streams stay put
                r = np.random.default_rng([self.seed, st.index, step, c, UNREPORTED_SALT])
                lost = (r.random() < u.probability) or lost
            if lost:
                out.append(c)
        return np.array(out, dtype=np.int64)

    def step(self, robot: str, step: int, heading: int) -> StepResult:
        """Apply one motion primitive (or HOLD) for `robot`, then sense and record confirmations."""
        st = self.robots[robot]
        ok, reason, bumped = True, "", -1
        if heading != HOLD:
            motion = self.motion(robot)
            if not 0 <= heading < motion.headings:
                ok, reason = False, f"heading {heading} is not in 0..{motion.headings - 1}"
            elif not motion.legal(st.pose, heading):
                ok, reason = False, "primitive leaves the map or crosses an obstacle"
                if not self.obstacles_known:  # say what it ran into: the robot learns it
                    bumped = self.grid.first_blocked(st.pose, motion.apply(st.pose, heading))
                    if bumped >= 0:
                        i, j = self.grid.ij(bumped)
                        reason = f"primitive runs into an obstacle at cell ({i}, {j})"
            else:
                st.pose = motion.apply(st.pose, heading)
                st.distance += motion.step
        st.step = step
        obs, lost = self._look(robot, step, bumped)
        self._record_perception(obs, lost, bumped)
        new = []
        for c in obs.task_hits.tolist():
            prev = self.confirmed.get(c)
            # credit goes to the earliest step, then to the robot listed first: the same
            # whichever robot's request happens to arrive first
            if prev is None or (step, st.index) < (prev.step, self.robots[prev.robot].index):
                self.confirmed[c] = Confirmation(c, robot, step)
                new.append(c)
        return StepResult(ok, reason, obs, tuple(new))

    def _record_perception(self, obs: Observation, lost: np.ndarray, bumped: int = -1) -> None:
        """Note lost confirmations (of targets not confirmed in an earlier step: re-seeing a
        known target loses nothing), first sightings of obstacles, and the look for the
        mechanism metrics; all are sets keyed so that the order in which robots ask does not
        matter."""
        robot, step = obs.robot, obs.step
        self.mechanism.look(robot, step, obs.scout_cells, obs.scout_y,
                            np.concatenate([obs.task_cells, lost]) if len(lost)
                            else obs.task_cells)
        if bumped >= 0:
            self.bumps[(robot, step)] = bumped
        for c in lost.tolist():
            prev = self.confirmed.get(c)
            if prev is None or prev.step >= step:
                self.unreported[(c, robot, step)] = Unreported(c, robot, step)
        idx = self.robots[robot].index
        for c in obs.obstacle_cells.tolist():
            prev = self.discovered.get(c)
            if prev is None or (step, idx) < (prev.step, self.robots[prev.robot].index):
                self.discovered[c] = Discovery(c, robot, step)

    def replay_look(self, robot: str, step: int, pose: Pose, heading: int,
                    ok: bool) -> Observation:
        """Re-derive one recorded step's look (a world resuming from its ledger): note what it
        lost and discovered, as `step` did, without touching poses or confirmations, and
        return the observation (the reply the robot may have missed)."""
        st = self.robots[robot]
        keep = st.pose
        bumped = -1
        if not ok and heading != HOLD and not self.obstacles_known:
            motion = self.motion(robot)
            if 0 <= heading < motion.headings:
                bumped = self.grid.first_blocked(pose, motion.apply(pose, heading))
        st.pose = pose
        try:
            obs, lost = self._look(robot, step, bumped)
        finally:
            st.pose = keep
        self._record_perception(obs, lost, bumped)
        return obs

    def start(self, robot: str) -> StepResult:
        """The look from the start pose, before any move (step 0)."""
        return self.step(robot, 0, HOLD)

    @property
    def all_confirmed(self) -> bool:
        return len(self.confirmed) == len(self.targets)

    @property
    def ends_early(self) -> bool:
        """Every target is confirmed and the mission ends on that (`end_when_all_confirmed`)."""
        return self.all_confirmed and self.scenario.mission.end_when_all_confirmed
