"""One robot's deterministic core: belief fusion plus its Dec-MCTS planner.

Both the in-process team runner and the Zenoh process shell drive this object through the same
calls, in the same order, so a lockstep mission gives the same actions whichever runs it. It never
touches the network or a clock.

On a map whose obstacles the robots do not know (`map.obstacles_known: false`) the core plans on
what it has learnt: obstacle cells in its own and its teammates' readings go into the belief (an
order-free union) and, at the next `refresh`, into a new planning map for the planner.
"""

from __future__ import annotations

import numpy as np

from miucb_world.kernel.geometry import GridMap, planning_map
from miucb_world.kernel.scenario import Scenario
from miucb_world.kernel.sensing import HOLD, Observation, StepResult

from .belief import Belief, Reading
from .decmcts import PlanDistribution
from .objectives import CellValues
from .policies import POLICIES


def team_belief(scenario: Scenario, grid: GridMap) -> Belief:
    """An empty belief with the scenario's prior and its (single) scout confusion matrix."""
    scouts = [scenario.sensor_of(r, "scout") for r in scenario.robots if r.is_scout]
    p_detect, p_false = (scouts[0].p_detect, scouts[0].p_false) if scouts else (0.9, 0.1)
    return Belief(grid.n, scenario.prior, p_detect, p_false, grid.blocked_flat)


class AgentCore:
    def __init__(self, scenario: Scenario, robot: str, seed: int, grid: GridMap | None = None,
                 planner: type | None = None):
        """`planner`: the planner class (benchmarks compare them); by default the robot's
        (`decmcts_compiled.planner_class`)."""
        self.scenario = scenario
        self.robot = robot
        self.spec = scenario.robot(robot)
        self.grid = grid or planning_map(scenario.map)
        self.belief = team_belief(scenario, self.grid)
        self._learnt = self.belief.obstacles_learnt  # obstacles the planning map holds
        if planner is None:  # numba is imported with it: only a core that plans pays that
            from .decmcts_compiled import planner_class

            planner = planner_class(self.spec)
        self.planner = planner(scenario, robot, seed, self.grid)
        kind = scenario.mission.objective
        self.policy = (POLICIES[kind](scenario, robot, seed, self.planner.motion)
                       if kind in POLICIES else None)
        self._chosen: tuple[int, int] | None = None  # (step, action) of a policy
        self.pose = (float(self.spec.start[0]), float(self.spec.start[1]))
        self.step = 0
        self.distance = 0.0
        self.refresh()

    def refresh(self) -> None:
        """Recompute the cell values the planner scores against, after the belief changed
        (and the planning map, if the team learnt obstacles)."""
        if self.belief.obstacles_learnt != self._learnt:
            self._learn_map()
        m = self.scenario.mission
        if self.policy is None:
            self.planner.set_values(CellValues.from_belief(self.belief, m.objective, m.delta))

    def _learn_map(self) -> None:
        """Rebuild the planning geometry with the obstacles the belief now holds."""
        new = np.flatnonzero(self.belief.blocked & ~self.grid.blocked_flat)
        self._learnt = self.belief.obstacles_learnt
        if not len(new):
            return
        self.grid = self.grid.with_obstacles(new)
        self.planner.set_grid(self.grid, new)
        if self.policy is not None:
            self.policy.motion = self.planner.motion

    @property
    def known_obstacles(self) -> np.ndarray:
        """Obstacle cells on this robot's planning map."""
        return np.flatnonzero(self.grid.blocked_flat)

    def think(self, iterations: int) -> None:
        if self.policy is None:
            self.planner.iterate(iterations)

    def plan(self) -> PlanDistribution:
        if self.policy is None:
            return self.planner.plan()
        a = self.decide()
        seqs = ((a,),) if a >= 0 else ()
        return PlanDistribution(self.robot, self.step, self.pose, seqs, (1.0,) if seqs else ())

    def on_plan(self, plan: PlanDistribution) -> None:
        if plan.robot != self.robot:
            self.planner.receive(plan)

    def decide(self) -> int:
        if self.policy is None:
            return self.planner.best_action()
        if self._chosen is None or self._chosen[0] != self.step:
            self._chosen = (self.step, self.policy.action(self.pose, self.step))
        return self._chosen[1]

    def plan_terms(self) -> tuple[float, float] | None:
        """The MI part and delta x CGF part of the plan `decide` acts on (call it right after
        `decide`, before `observe`); None for a robot that does not plan (a policy)."""
        return None if self.policy is not None else self.planner.chosen_terms()

    def observe(self, result: StepResult, action: int | None = None) -> Reading:
        """Take the world's reply to our step (or start look): move, fuse our own reading, and
        return it for the team. Call `refresh` once teammates' readings are fused too."""
        obs = result.observation
        if action is not None and action != HOLD and result.ok:
            self.distance += self.spec.step
        moved_to = (float(obs.pose[0]), float(obs.pose[1]))
        if action is not None:
            self.planner.advance(action if result.ok else -1, moved_to, obs.step)
        self.pose, self.step = moved_to, obs.step
        reading = reading_from(obs, self.scenario.mission.task_reports_empty)
        self.belief.fuse(reading)
        return reading

    def on_reading(self, reading: Reading) -> bool:
        """Fuse a teammate's reading (once); note where it stood."""
        fresh = self.belief.fuse(reading)
        if reading.pose is not None and reading.sender != self.robot:
            self.planner.teammate_moved(reading.sender, reading.seq, reading.pose)
        return fresh


def split_budget(total: int, rounds: int) -> list[int]:
    """Rollouts per communication round; the remainder goes to the first rounds."""
    base, extra = divmod(total, rounds)
    return [base + (1 if k < extra else 0) for k in range(rounds)]


def reading_from(obs: Observation, share_empty: bool) -> Reading:
    empty = np.setdiff1d(obs.task_cells, obs.task_hits) if share_empty else obs.task_cells[:0]
    return Reading(obs.robot, obs.step, obs.scout_cells, obs.scout_y, empty, obs.task_hits,
                   (float(obs.pose[0]), float(obs.pose[1])), obs.obstacle_cells)


def warm_up(scenario: Scenario, robot: str) -> None:
    """Load the compiled kernels `robot`'s planner runs (from numba's cache, or by compiling
    them) by planning a few rollouts and q updates on a throwaway core. An agent process runs
    this in a thread once its team file is read, so that its start and its wait for the world
    and its teammates pay the load instead of step 1. Loads code only: no state is shared
    with the robot's own core, no result changes."""
    from .decmcts_compiled import load_kernels

    AgentCore(scenario, robot, 0).think(3 * scenario.planner.rollouts_per_update)
    load_kernels()
