"""`MissionEnv`: one miucb mission as a PettingZoo `ParallelEnv` (docs/env.md).

The world is `miucb_world.world.World`, stepped by `deploy.simulate.act`; each robot's belief is
fused by `deploy.simulate.fuse` with the agent's own functions (`team_belief`, `reading_from`,
`Belief.fuse`), exactly as `miucb simulate` fuses each robot's AgentCore. What the env adds is
the translation to arrays and spaces, the reward and the episode's end.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from deploy.simulate import Listening, act, fuse
from deploy.teamfile import check_team
from miucb_agent.belief import Reading
from miucb_agent.core import reading_from, team_belief
from miucb_world.kernel.geometry import GridMap, MotionModel, Pose, planning_map
from miucb_world.kernel.regions import Regions, regions_for
from miucb_world.kernel.scenario import Scenario, ScenarioError
from miucb_world.kernel.sensing import HOLD, StepResult
from miucb_world.results import MissionResult, StepRecord, Terms, step_record
from miucb_world.world import World


class RobotView:
    """What one robot knows, kept as its AgentCore keeps it, without a planner: the team belief
    fused from its own replies and every teammate's readings (the core's `team_belief`,
    `reading_from` and `Belief.fuse`), its pose from its replies, its teammates' poses from
    their readings, and its planning map with the obstacles it learnt (for the action mask)."""

    def __init__(self, scenario: Scenario, robot: str, grid: GridMap):
        self.robot = robot
        self.belief = team_belief(scenario, grid)
        self.share_empty = scenario.mission.task_reports_empty
        self.poses: dict[str, Pose] = {r.id: (float(r.start[0]), float(r.start[1]))
                                       for r in scenario.robots}
        self.grid = grid
        self.learnt = self.belief.obstacles_learnt
        self.motion = MotionModel(grid, scenario.robot(robot).step, scenario.mission.headings)

    @property
    def pose(self) -> Pose:
        return self.poses[self.robot]

    def observe(self, result: StepResult, action: int | None = None) -> Reading:
        obs = result.observation
        self.poses[self.robot] = (float(obs.pose[0]), float(obs.pose[1]))
        reading = reading_from(obs, self.share_empty)
        self.belief.fuse(reading)
        return reading

    def on_reading(self, reading: Reading) -> bool:
        fresh = self.belief.fuse(reading)
        if reading.pose is not None and reading.sender != self.robot:
            self.poses[reading.sender] = reading.pose
        return fresh

    def refresh(self) -> None:
        """The planning map grows by the obstacles the belief learnt (unknown-obstacle maps)."""
        if self.belief.obstacles_learnt == self.learnt:
            return
        self.learnt = self.belief.obstacles_learnt
        new = np.flatnonzero(self.belief.blocked & ~self.grid.blocked_flat)
        if len(new):
            self.grid = self.grid.with_obstacles(new)
            self.motion = MotionModel(self.grid, self.motion.step, self.motion.headings)

    def legal(self) -> list[int]:
        """The headings legal from its pose on the map it knows."""
        return [k for k, _, _ in self.motion.moves(self.poses[self.robot])]


def _scenario(team: str | Path | Scenario, objective: str | None,
              zenoh: Mapping | None) -> tuple[Scenario, Regions | None]:
    """The team's scenario and its listening regions (its file's `zenoh` section, or `zenoh`
    for a Scenario given as it is)."""
    if isinstance(team, Scenario):
        scenario = team
    else:
        scenario, deploy, _ = check_team(str(team))
        zenoh = deploy.get("zenoh") if zenoh is None else zenoh
    if objective is not None:
        scenario = scenario.with_overrides(mission={"objective": objective})
    try:
        return scenario, regions_for(scenario, {"zenoh": zenoh})
    except ValueError as e:
        raise ScenarioError(str(e)) from None


class MissionEnv(ParallelEnv):
    """One mission of a team file (a path or a shipped team's name, as `miucb simulate` takes
    it, or a Scenario) as a parallel multi-agent environment: the agents are the robots, every
    robot acts every step, the world executes the actions together (lockstep).

    - action: Discrete(K + 1), K = `mission.headings`: k < K is the motion primitive of heading
      k (2 pi k / K from +x, `step` metres), K is HOLD. A primitive the world refuses (off the
      map or through an obstacle) leaves the robot where it is, travelling nothing, and it still
      senses: the step is spent (`infos[r]["ok"]` False, `["reason"]` why), as `World.step` does.
    - observation: {"belief": (ny, nx) float32 P(target) per cell, row j column i;
      "pose": (2,) float32 metres; "teammates": (N - 1, 2) float32 metres, in the team file's
      order without the robot; "step": the step the mission is at}.
    - reward: team-shared: each robot gets the number of targets the team confirmed in the step.
    - an episode ends with the mission: terminated when every target is confirmed (and
      `mission.end_when_all_confirmed`), else truncated after `mission.steps` steps.

    `reset(seed=S)` gives the world of `miucb simulate --seed S`. docs/env.md has it all.
    """

    metadata = {"name": "miucb_mission_v0", "render_modes": []}

    def __init__(self, team: str | Path | Scenario, seed: int = 1, objective: str | None = None,
                 zenoh: Mapping | None = None):
        try:
            self.scenario, self.regions = _scenario(team, objective, zenoh)
        except ScenarioError as e:
            raise ValueError(str(e)) from None
        self.listening: Listening | None = None
        sc = self.scenario
        self.grid = planning_map(sc.map)  # what the robots know of the map at the start
        self.headings = sc.mission.headings
        self.hold = self.headings  # the action that is HOLD
        self.steps = sc.mission.steps
        self.possible_agents = [r.id for r in sc.robots]
        self.agents: list[str] = []
        self.render_mode = None
        self.mission_seed = seed
        self._reset_before = False
        nx, ny, cell = self.grid.nx, self.grid.ny, self.grid.cell
        extent = np.array([nx * cell, ny * cell], dtype=np.float32)
        n = len(self.possible_agents)
        self.observation_spaces = {r: spaces.Dict({
            "belief": spaces.Box(0.0, 1.0, (ny, nx), np.float32),
            "pose": spaces.Box(np.zeros(2, np.float32), extent, dtype=np.float32),
            "teammates": spaces.Box(np.zeros((n - 1, 2), np.float32),
                                    np.tile(extent, (n - 1, 1)), dtype=np.float32),
            "step": spaces.Discrete(self.steps + 1),
        }) for r in self.possible_agents}
        self.action_spaces = {r: spaces.Discrete(self.headings + 1)
                              for r in self.possible_agents}
        self.world: World | None = None
        self.views: dict[str, RobotView] = {}
        self.history: list[StepRecord] = []
        self.step_number = 0
        self.started = 0.0
        # the world's reply to each robot at the last reset or step: what an agent process
        # receives from the world server (its own sensing); MiUcb feeds these to its cores
        self.replies: dict[str, StepResult] = {}

    # ---- the spaces

    def _known(self, agent: str) -> str:
        if agent not in self.action_spaces:
            raise ValueError(f"unknown robot {agent!r}: this team's robots are "
                             f"{self.possible_agents}")
        return agent

    def observation_space(self, agent: str) -> spaces.Dict:
        return self.observation_spaces[self._known(agent)]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self.action_spaces[self._known(agent)]

    def to_world(self, action: int) -> int:
        """An env action as the world's heading (HOLD is -1 there)."""
        return HOLD if action == self.hold else int(action)

    def from_world(self, heading: int) -> int:
        """A world heading (HOLD -1) as an env action."""
        return self.hold if heading == HOLD else int(heading)

    # ---- the episode

    def reset(self, seed: int | None = None, options: dict | None = None):
        """Start the mission of seed `seed` (the world of `miucb simulate --seed S`); without
        one, the constructor's seed the first time, then the last seed + 1. Each robot's action
        space is seeded from it too, so a policy sampling them is repeatable. `options` are
        accepted and ignored."""
        if seed is None:
            seed = self.mission_seed + 1 if self._reset_before else self.mission_seed
        self.mission_seed, self._reset_before = int(seed), True
        for k, r in enumerate(self.possible_agents):
            self.action_spaces[r].seed(int(np.random.SeedSequence([self.mission_seed, k])
                                           .generate_state(1)[0]))
        self.world = World(self.scenario, self.mission_seed)
        self.views = {r: RobotView(self.scenario, r, self.grid) for r in self.possible_agents}
        self.agents = list(self.possible_agents)
        self.history, self.step_number = [], 0
        self.started = time.perf_counter()
        self.listening = None if self.regions is None else Listening(self.regions, self.agents)
        start = dict.fromkeys(self.agents, HOLD)
        results = self.replies = act(self.world, 0, start)
        fuse(self.views, results, None, self.listening)
        first = step_record(self.world, 0, start).confirmed  # a given target in a start look
        return ({r: self._observation(r) for r in self.agents},
                {r: self._info(r, results[r], [c for c, who in first if who == r])
                 for r in self.agents})

    def step(self, actions: Mapping[str, int]):
        if self.world is None:
            raise RuntimeError("call reset() before step()")
        if not self.agents:
            raise RuntimeError(f"the mission is over (step {self.step_number}): call reset()")
        headings = self._check(actions)
        self.step_number += 1
        t = self.step_number
        results = self.replies = act(self.world, t, headings)
        fuse(self.views, results, headings, self.listening)
        rec = step_record(self.world, t, headings)
        self.history.append(rec)
        reward = float(len(rec.confirmed))
        terminated = self.world.ends_early
        truncated = t >= self.steps and not terminated
        live = self.agents
        obs = {r: self._observation(r) for r in live}
        infos = {r: self._info(r, results[r], [c for c, who in rec.confirmed if who == r])
                 for r in live}
        rewards = dict.fromkeys(live, reward)
        terms = dict.fromkeys(live, terminated)
        truncs = dict.fromkeys(live, truncated)
        if terminated or truncated:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def _check(self, actions: Mapping[str, int]) -> dict[str, int]:
        """Every live robot's action, checked, as the world's headings in the team's order."""
        if not isinstance(actions, Mapping):
            raise TypeError(f"actions: a dict robot -> action, got {type(actions).__name__}")
        unknown = [r for r in actions if r not in self.action_spaces]
        if unknown:
            raise ValueError(f"unknown robot(s) {unknown}: this team's robots are "
                             f"{self.possible_agents}")
        missing = [r for r in self.agents if r not in actions]
        if missing:
            raise ValueError(f"no action for {missing}: every robot acts every step "
                             f"(HOLD is action {self.hold})")
        out = {}
        for r in self.agents:
            a = actions[r]
            if isinstance(a, np.ndarray) and a.shape == ():
                a = a.item()
            if isinstance(a, bool) or not isinstance(a, int | np.integer) \
                    or not 0 <= a <= self.hold:
                raise ValueError(f"action {a!r} for {r} is not in Discrete({self.hold + 1}): "
                                 f"0..{self.hold - 1} are the headings, {self.hold} is HOLD")
            out[r] = self.to_world(int(a))
        return out

    def _observation(self, agent: str) -> dict:
        view = self.views[agent]
        g = self.grid
        return {
            "belief": view.belief.p.reshape(g.ny, g.nx).astype(np.float32),
            "pose": np.array(view.poses[agent], dtype=np.float32),
            "teammates": np.array([view.poses[r] for r in self.possible_agents if r != agent],
                                  dtype=np.float32).reshape(-1, 2),
            "step": self.step_number,
        }

    def _info(self, agent: str, result: StepResult, credited: list[int]) -> dict:
        mask = np.zeros(self.hold + 1, dtype=np.int8)
        mask[self.views[agent].legal()] = 1
        mask[self.hold] = 1
        return {"step": self.step_number, "ok": result.ok, "reason": result.reason,
                "credited": credited, "team_confirmed": len(self.world.confirmed),
                "action_mask": mask}

    # ---- the results

    def mission_result(self, terms: list[dict[str, Terms]] | None = None) -> MissionResult:
        """The mission so far as `miucb simulate` reports it (`metrics()`, `to_json()`,
        `format_metrics`); `completed` once the episode is over. `terms`: per step, the MI and
        delta x CGF parts of the plans the robots acted on (`MiUcb.terms`), for the mechanism
        metrics' plan terms (the env alone knows no plans)."""
        if self.world is None:
            raise RuntimeError("call reset() first")
        history = self.history
        if terms is not None:
            if len(terms) < len(history):
                raise ValueError(f"terms for {len(terms)} steps, the mission has "
                                 f"{len(history)}")
            history = [replace(h, terms={r: (float(t[r][0]), float(t[r][1]))
                                         for r in self.possible_agents if r in t})
                       for h, t in zip(history, terms, strict=False)]
        return MissionResult.from_world(self.world, len(history), history,
                                        time.perf_counter() - self.started,
                                        completed=not self.agents)

    def close(self) -> None:
        pass
