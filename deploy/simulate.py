"""The in-process team runner: world truth plus one AgentCore per robot, in lockstep, with plans
and readings exchanged through an in-memory bus. The engine for tests and batch experiments; the
multi-process runtime drives the same AgentCore in the same order.

`lockstep` is put together from the steps below, which the PettingZoo environment
(`deploy/env`) runs too: `team_cores`, `plan_step` (the planning rounds and each robot's
decision), `act` (the world executes every robot's action) and `fuse` (each robot takes its own
reply, then every teammate's reading).
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Protocol

from miucb_agent.belief import Reading
from miucb_agent.core import AgentCore, split_budget
from miucb_agent.listening import Hearing
from miucb_world.kernel.geometry import GridMap, planning_map
from miucb_world.kernel.regions import Regions, regions_for
from miucb_world.kernel.scenario import Scenario
from miucb_world.kernel.sensing import HOLD, StepResult
from miucb_world.results import MissionResult, StepRecord, Terms, format_metrics, step_record
from miucb_world.world import World


class Fuser(Protocol):
    """What `fuse` drives: an `AgentCore`, or anything that keeps a belief the same way."""

    robot: str
    pose: tuple[float, float]

    def observe(self, result: StepResult, action: int | None = None) -> Reading: ...

    def on_reading(self, reading: Reading) -> bool: ...

    def refresh(self) -> None: ...


def team_cores(scenario: Scenario, seed: int, planner: type | None = None,
               grid: GridMap | None = None) -> dict[str, AgentCore]:
    """One AgentCore per robot, in the team file's order, on one shared planning map (what the
    robots know of the map; never written)."""
    grid = grid or planning_map(scenario.map)
    return {r.id: AgentCore(scenario, r.id, seed, grid, planner) for r in scenario.robots}


def act(world: World, step: int, actions: Mapping[str, int]) -> dict[str, StepResult]:
    """The world executes each robot's action of `step` and replies what its sensors report
    (step 0 with HOLD: the start look, `World.start`)."""
    return {r: world.step(r, step, a) for r, a in actions.items()}


def fuse(agents: Mapping[str, Fuser], results: Mapping[str, StepResult],
         actions: Mapping[str, int] | None = None, listening: Listening | None = None
         ) -> list[Reading]:
    """Each robot takes the world's reply to its own action (None: the start look), then fuses
    every teammate's reading (with a listening radius, `listening`: the readings due to it),
    then refreshes: the order the agent processes keep."""
    readings = [agents[r].observe(results[r], None if actions is None else actions[r])
                for r in agents]
    if listening is not None:
        listening.fuse(agents, readings)
        return readings
    for a in agents.values():
        for r in readings:
            if r.sender != a.robot:
                a.on_reading(r)
        a.refresh()
    return readings


class Listening:
    """A team with a listening radius (docs/protocol.md, "Listening radius"): each robot's
    `Hearing`, and every reading made so far (to fuse those that come due late)."""

    def __init__(self, regions: Regions, robots: list[str]):
        self.regions = regions
        self.hearing = {r: Hearing(regions, r) for r in robots}
        self.made: dict[tuple[str, int], Reading] = {}

    def fuse(self, agents: Mapping[str, Fuser], readings: list[Reading]) -> None:
        """After the robots' own readings of a step: where each stood when the step closed (as
        the world's clock says it), then each robot fuses the readings due to it."""
        where = self.regions.of_poses({r.sender: r.pose for r in readings})
        self.made.update(((r.sender, r.seq), r) for r in readings)
        for a in agents.values():
            near, earlier = self.hearing[a.robot].step(readings[0].seq, a.pose, where)
            for k in earlier:
                if k in self.made:
                    a.on_reading(self.made[k])
            for r in readings:
                if r.sender in near:
                    a.on_reading(r)
            a.refresh()

    def hears(self, robot: str, teammate: str) -> bool:
        """Whether `robot` uses `teammate`'s plans in this step."""
        return teammate in self.hearing[robot].near


def plan_step(agents: Mapping[str, AgentCore], budget: list[int], drop: float = 0.0,
              lossy: random.Random | None = None, listening: Listening | None = None
              ) -> tuple[dict[str, int], dict[str, Terms]]:
    """One step's planning: the rounds of rollouts with a plan exchange after each (a plan lost
    to each teammate with probability `drop`, drawn from `lossy`), then every robot's action
    and the terms of the plan it acts on. With `listening`, a robot uses only the plans of the
    teammates it hears."""
    ids = list(agents)
    for n in budget:
        for a in agents.values():
            a.think(n)
        plans = [agents[r].plan() for r in ids]
        for a in agents.values():
            for p in plans:
                if p.robot != a.robot and (drop <= 0 or lossy.random() >= drop) \
                        and (listening is None or listening.hears(a.robot, p.robot)):
                    a.on_plan(p)
    actions = {r: agents[r].decide() for r in ids}
    terms = {r: t for r in ids if (t := agents[r].plan_terms()) is not None}
    return actions, terms


def lossy_stream(seed: int) -> random.Random:
    """The random stream that decides which plan messages `drop` loses."""
    return random.Random(f"drop:{seed}")


def lockstep(scenario: Scenario, seed: int, drop: float = 0.0, planner: type | None = None,
             regions: Regions | None = None, listening: Listening | None = None
             ) -> Iterator[tuple[StepRecord | None, World, dict[str, AgentCore]]]:
    """The lockstep mission as a generator: yields once the start readings are fused (record
    None) and after every step, so a caller can stop anywhere and look at the world and every
    robot's core (the plan-quality bench builds its probe states this way). `simulate` runs it
    to the end. `planner`: one planner class for every robot (tests play two against each
    other); by default each robot's own. `regions`: the team file's listening radius
    (`miucb_world.kernel.regions.regions_for`), None to hear the whole team; or `listening`,
    a caller's `Listening` of those regions (its `made` then shows every reading so far)."""
    world = World(scenario, seed)
    agents = team_cores(scenario, seed, planner)
    if listening is None and regions is not None:
        listening = Listening(regions, list(agents))
    fuse(agents, act(world, 0, dict.fromkeys(agents, HOLD)), None, listening)
    yield None, world, agents
    budget = split_budget(scenario.planner.iterations, scenario.planner.rounds)
    lossy = lossy_stream(seed)
    for step in range(1, scenario.mission.steps + 1):
        if world.ends_early:
            return
        actions, terms = plan_step(agents, budget, drop, lossy, listening)
        fuse(agents, act(world, step, actions), actions, listening)
        yield step_record(world, step, actions, terms), world, agents


def simulate(scenario: Scenario, seed: int,
             progress: Callable[[StepRecord, World], None] | None = None,
             drop: float = 0.0, zenoh: Mapping | None = None) -> MissionResult:
    """Run one lockstep mission to the end (all steps, or every target confirmed unless
    `mission.end_when_all_confirmed` is false).

    `drop`: probability that a plan message is lost on its way to each teammate (seeded), to
    measure the planner's robustness to communication loss as Best et al. did. Readings are
    never dropped: the runtime retransmits them (outbox pulls). `zenoh`: the team file's
    `zenoh` section; its `listen_radius_m` (and `region_m`) make the team listen as the
    processes would (docs/protocol.md, "Listening radius"); the rest of it changes nothing."""
    regions = regions_for(scenario, {"zenoh": zenoh})
    t0 = time.perf_counter()
    history: list[StepRecord] = []
    for rec, world, _ in lockstep(scenario, seed, drop, regions=regions):
        if rec is not None:
            history.append(rec)
            if progress is not None:
                progress(rec, world)
    return MissionResult.from_world(world, len(history), history, time.perf_counter() - t0)


__all__ = ["simulate", "split_budget", "MissionResult", "StepRecord", "format_metrics", "Fuser",
           "Listening", "act", "fuse", "lockstep", "lossy_stream", "plan_step", "team_cores"]
