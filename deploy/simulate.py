"""The in-process team runner: world truth plus one AgentCore per robot, in lockstep, with plans
and readings exchanged through an in-memory bus. The engine for tests and batch experiments; the
multi-process runtime drives the same AgentCore in the same order.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable, Iterator

from miucb_agent.core import AgentCore, split_budget
from miucb_world.kernel.geometry import planning_map
from miucb_world.kernel.scenario import Scenario
from miucb_world.results import MissionResult, StepRecord, format_metrics, step_record
from miucb_world.world import World


def lockstep(scenario: Scenario, seed: int, drop: float = 0.0, planner: type | None = None
             ) -> Iterator[tuple[StepRecord | None, World, dict[str, AgentCore]]]:
    """The lockstep mission as a generator: yields once the start readings are fused (record
    None) and after every step, so a caller can stop anywhere and look at the world and every
    robot's core (the plan-quality bench builds its probe states this way). `simulate` runs it
    to the end. `planner`: one planner class for every robot (tests play two against each
    other); by default each robot's own."""
    world = World(scenario, seed)
    grid = planning_map(scenario.map)  # what the robots know of the map; shared, never written
    agents = {r.id: AgentCore(scenario, r.id, seed, grid, planner) for r in scenario.robots}
    ids = list(agents)

    def exchange_readings(readings):
        for a in agents.values():
            for r in readings:
                if r.sender != a.robot:
                    a.on_reading(r)
            a.refresh()

    exchange_readings([agents[r].observe(world.start(r)) for r in ids])
    yield None, world, agents
    budget = split_budget(scenario.planner.iterations, scenario.planner.rounds)
    lossy = random.Random(f"drop:{seed}")
    for step in range(1, scenario.mission.steps + 1):
        if world.ends_early:
            return
        for n in budget:
            for a in agents.values():
                a.think(n)
            plans = [agents[r].plan() for r in ids]
            for a in agents.values():
                for p in plans:
                    if p.robot != a.robot and (drop <= 0 or lossy.random() >= drop):
                        a.on_plan(p)
        actions = {r: agents[r].decide() for r in ids}
        terms = {r: t for r in ids if (t := agents[r].plan_terms()) is not None}
        readings = [agents[r].observe(world.step(r, step, actions[r]), actions[r]) for r in ids]
        exchange_readings(readings)
        yield step_record(world, step, actions, terms), world, agents


def simulate(scenario: Scenario, seed: int,
             progress: Callable[[StepRecord, World], None] | None = None,
             drop: float = 0.0) -> MissionResult:
    """Run one lockstep mission to the end (all steps, or every target confirmed unless
    `mission.end_when_all_confirmed` is false).

    `drop`: probability that a plan message is lost on its way to each teammate (seeded), to
    measure the planner's robustness to communication loss as Best et al. did. Readings are
    never dropped: the runtime retransmits them (outbox pulls)."""
    t0 = time.perf_counter()
    history: list[StepRecord] = []
    for rec, world, _ in lockstep(scenario, seed, drop):
        if rec is not None:
            history.append(rec)
            if progress is not None:
                progress(rec, world)
    return MissionResult.from_world(world, len(history), history, time.perf_counter() - t0)


__all__ = ["simulate", "split_budget", "MissionResult", "StepRecord", "format_metrics"]
