"""The in-process team runner: world truth plus one AgentCore per robot, in lockstep, with plans
and readings exchanged through an in-memory bus. The engine for tests and batch experiments; the
multi-process runtime drives the same AgentCore in the same order.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

from miucb_agent.core import AgentCore
from miucb_world.geometry import GridMap
from miucb_world.scenario import Scenario
from miucb_world.world import HOLD, World


@dataclass
class StepRecord:
    step: int
    actions: dict[str, int]
    poses: dict[str, tuple[float, float]]
    confirmed: list[tuple[int, str]]  # (cell, robot) newly confirmed this step


@dataclass
class MissionResult:
    scenario: str
    seed: int
    objective: str
    steps: int
    targets: list[int]
    confirmations: list[dict]  # cell, robot, step
    distance: dict[str, float]
    history: list[StepRecord] = field(default_factory=list)
    wall_seconds: float = 0.0

    @property
    def confirmed(self) -> int:
        return len(self.confirmations)

    @property
    def fraction(self) -> float:
        return self.confirmed / len(self.targets) if self.targets else 1.0

    @property
    def reward_per_distance(self) -> float:
        d = sum(self.distance.values())
        return self.confirmed / d if d > 0 else 0.0

    def metrics(self) -> dict:
        return {
            "scenario": self.scenario, "seed": self.seed, "objective": self.objective,
            "steps": self.steps, "targets": len(self.targets), "confirmed": self.confirmed,
            "fraction": self.fraction, "distance": self.distance,
            "total_distance": sum(self.distance.values()),
            "reward_per_distance": self.reward_per_distance,
            "confirmations": self.confirmations,
        }

    def to_json(self) -> dict:
        d = self.metrics()
        d["target_cells"] = self.targets
        d["history"] = [asdict(h) for h in self.history]
        return d


def split_budget(total: int, rounds: int) -> list[int]:
    """Iterations per communication round; the remainder goes to the first rounds."""
    base, extra = divmod(total, rounds)
    return [base + (1 if k < extra else 0) for k in range(rounds)]


def simulate(scenario: Scenario, seed: int,
             progress: Callable[[StepRecord, World], None] | None = None) -> MissionResult:
    """Run one lockstep mission to the end (all steps, or every target confirmed)."""
    t0 = time.perf_counter()
    world = World(scenario, seed)
    grid = GridMap(scenario.map)
    agents = {r.id: AgentCore(scenario, r.id, seed, grid) for r in scenario.robots}
    ids = list(agents)

    def exchange_readings(readings):
        for a in agents.values():
            for r in readings:
                if r.sender != a.robot:
                    a.on_reading(r)
            a.refresh()

    exchange_readings([agents[r].observe(world.start(r)) for r in ids])
    history: list[StepRecord] = []
    budget = split_budget(scenario.planner.iterations, scenario.planner.rounds)
    step = 0
    for step in range(1, scenario.mission.steps + 1):
        if world.all_confirmed:
            step -= 1
            break
        for n in budget:
            for a in agents.values():
                a.think(n)
            plans = [agents[r].plan() for r in ids]
            for a in agents.values():
                for p in plans:
                    a.on_plan(p)
        actions = {r: agents[r].decide() for r in ids}
        readings, new = [], []
        for r in ids:
            res = world.step(r, step, actions[r])
            readings.append(agents[r].observe(res, actions[r]))
            new.extend((c, r) for c in res.new_confirmations)
        exchange_readings(readings)
        rec = StepRecord(step, actions, {r: world.robots[r].pose for r in ids}, new)
        history.append(rec)
        if progress is not None:
            progress(rec, world)
    confirmations = sorted(
        ({"cell": c.cell, "robot": c.robot, "step": c.step} for c in world.confirmed.values()),
        key=lambda d: (d["step"], d["cell"]))
    return MissionResult(
        scenario=scenario.name, seed=seed, objective=scenario.mission.objective, steps=step,
        targets=world.targets.tolist(), confirmations=confirmations,
        distance={r: world.robots[r].distance for r in ids}, history=history,
        wall_seconds=time.perf_counter() - t0)


def format_metrics(res: MissionResult, grid: GridMap) -> str:
    lines = [f"mission {res.scenario} seed {res.seed} objective {res.objective}: "
             f"{res.steps} steps",
             f"  targets confirmed  {res.confirmed}/{len(res.targets)} "
             f"(fraction {res.fraction:.3f})"]
    for c in res.confirmations:
        i, j = grid.ij(c["cell"])
        lines.append(f"    cell ({i},{j}) by {c['robot']} at step {c['step']}")
    for r, d in res.distance.items():
        lines.append(f"  distance {r:<10} {d:8.1f} m")
    lines.append(f"  reward per distance {res.reward_per_distance:.5f} targets/m")
    return "\n".join(lines)


def dump_json(res: MissionResult, path: str) -> None:
    with open(path, "w") as f:
        json.dump(res.to_json(), f, indent=1)


__all__ = ["simulate", "MissionResult", "StepRecord", "format_metrics", "dump_json", "HOLD"]
