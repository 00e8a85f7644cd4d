"""Ground truth and the physics of one mission: target placement, robot poses, motion, sensing
and the confirmation ledger. Pure given (scenario, seed): the random stream of each look is keyed
by (seed, robot, step), so replies do not depend on the order robots ask in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import Footprints, GridMap, MotionModel, Pose
from .scenario import RobotSpec, Scenario, ScoutSensor, TaskSensor

HOLD = -1  # the "stay where you are" action, used when no primitive is legal


@dataclass(frozen=True)
class Observation:
    """What one robot's sensors returned at one step."""

    robot: str
    step: int
    pose: Pose
    scout_cells: np.ndarray  # int64 cells the scout sensor saw
    scout_y: np.ndarray  # bool measurement per seen cell
    task_cells: np.ndarray  # int64 cells the task sensor saw
    task_hits: np.ndarray  # int64 subset of task_cells holding a target (confirmed)


@dataclass(frozen=True)
class StepResult:
    ok: bool
    reason: str
    observation: Observation
    new_confirmations: tuple[int, ...]  # targets this robot confirmed first, this step


@dataclass
class Confirmation:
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
        self.robots: dict[str, RobotState] = {}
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
            self._motion[step] = MotionModel(self.grid, step, self.scenario.mission.headings)
        return self._motion[step]

    def sense(self, robot: str, step: int) -> Observation:
        """Sample robot's sensors at its current pose. Deterministic in (seed, robot, step)."""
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
        return Observation(robot, step, st.pose, scout_cells, scout_y, task_cells, hits)

    def step(self, robot: str, step: int, heading: int) -> StepResult:
        """Apply one motion primitive (or HOLD) for `robot`, then sense and record confirmations."""
        st = self.robots[robot]
        ok, reason = True, ""
        if heading != HOLD:
            motion = self.motion(robot)
            if not 0 <= heading < motion.headings:
                ok, reason = False, f"heading {heading} is not in 0..{motion.headings - 1}"
            elif not motion.legal(st.pose, heading):
                ok, reason = False, "primitive leaves the map or crosses an obstacle"
            else:
                st.pose = motion.apply(st.pose, heading)
                st.distance += motion.step
        st.step = step
        obs = self.sense(robot, step)
        new = []
        for c in obs.task_hits.tolist():
            prev = self.confirmed.get(c)
            # credit goes to the earliest step, then to the robot listed first: the same
            # whichever robot's request happens to arrive first
            if prev is None or (step, st.index) < (prev.step, self.robots[prev.robot].index):
                self.confirmed[c] = Confirmation(c, robot, step)
                new.append(c)
        return StepResult(ok, reason, obs, tuple(new))

    def start(self, robot: str) -> StepResult:
        """The look from the start pose, before any move (step 0)."""
        return self.step(robot, 0, HOLD)

    @property
    def all_confirmed(self) -> bool:
        return len(self.confirmed) == len(self.targets)
