"""What a mission produced: per-step history and final metrics, the same whether the mission ran
in one process (`miucb simulate`) or as a team of processes (`miucb up`)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

from .kernel.places import cell_place
from .mechanism import CUE_P, DITHER_STEPS, dithering, terms_summary
from .world import World

Terms = tuple[float, float]  # (MI part, delta x CGF part) of a robot's chosen plan


@dataclass
class StepRecord:
    step: int
    actions: dict[str, int]
    poses: dict[str, tuple[float, float]]
    confirmed: list[tuple[int, str]]  # (cell, robot) credited with a confirmation this step
    # robot -> the MI-UCB terms of the plan it acted on (robots that plan; docs/results.md,
    # "The mechanism metrics")
    terms: dict[str, Terms] = field(default_factory=dict)


def step_record(world: World, step: int, actions: dict[str, int],
                terms: dict[str, Terms] | None = None) -> StepRecord:
    order = {r: st.index for r, st in world.robots.items()}
    new = sorted(((c.cell, c.robot) for c in world.confirmed.values() if c.step == step),
                 key=lambda cr: (order[cr[1]], cr[0]))
    chosen = {r: (float(t[0]), float(t[1])) for r, t in sorted(
        (terms or {}).items(), key=lambda kv: order[kv[0]]) if r in actions}
    return StepRecord(step, dict(sorted(actions.items(), key=lambda kv: order[kv[0]])),
                      {r: world.robots[r].pose for r in sorted(actions, key=order.get)}, new,
                      chosen)


def mechanism_metrics(world: World, history: list[StepRecord],
                      confirmations: list[dict]) -> dict:
    """The mechanism metrics of a mission (docs/results.md, "The mechanism metrics")."""
    mech = world.mechanism
    credits = [mech.credit(c["cell"], c["robot"], c["step"]).to_json() for c in confirmations]
    task_only = sum(c["task_only"] for c in credits)
    specs = world.scenario.robots
    starts = {r.id: (float(r.start[0]), float(r.start[1])) for r in specs}
    return {
        "cue_p": CUE_P, "confirmations": credits,
        "delegations": sum(c["delegated"] for c in credits),
        "task_only_confirmations": task_only,
        "task_only_share": task_only / len(credits) if credits else None,
        "scout_coverage": mech.coverage(),
        "dithering": {"window": DITHER_STEPS, **dithering(
            [(h.step, h.poses) for h in history], starts, {r.id: r.step for r in specs},
            confirmations)},
        "terms": terms_summary([h.terms for h in history], {r.id for r in specs if r.is_scout}),
    }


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
    completed: bool = True
    # perception failures; None when the scenario has none, so that older results (and their
    # JSON) stay exactly as they were
    unreported: list[dict] | None = None  # cell, robot, step: confirmations lost on the way
    # cells (true obstacle cells), discovered [cell, robot, step] (first sighting), refused
    # [robot, step, cell] (moves the world refused, and the obstacle each ran into)
    obstacles: dict | None = None
    mechanism: dict | None = None  # delegations, coverage, dithering, plan terms

    @classmethod
    def from_world(cls, world: World, steps: int, history: list[StepRecord],
                   wall_seconds: float, completed: bool = True) -> MissionResult:
        confirmations = sorted(
            ({"cell": c.cell, "robot": c.robot, "step": c.step} for c in world.confirmed.values()),
            key=lambda d: (d["step"], d["cell"]))
        order = {r: st.index for r, st in world.robots.items()}
        unreported = None
        if world.perception.active:
            unreported = [{"cell": u.cell, "robot": u.robot, "step": u.step} for u in sorted(
                world.unreported.values(), key=lambda u: (u.step, order[u.robot], u.cell))]
        obstacles = None
        if not world.obstacles_known:
            found = sorted(world.discovered.values(), key=lambda d: (d.step, d.cell))
            bumps = sorted(world.bumps.items(), key=lambda kv: (kv[0][1], order[kv[0][0]]))
            obstacles = {"cells": int(world.grid.blocked_flat.sum()),
                         "discovered": [{"cell": d.cell, "robot": d.robot, "step": d.step}
                                        for d in found],
                         "refused": [{"robot": r, "step": t, "cell": c}
                                     for (r, t), c in bumps]}
        return cls(scenario=world.scenario.name, seed=world.seed,
                   objective=world.scenario.mission.objective, steps=steps,
                   targets=world.targets.tolist(), confirmations=confirmations,
                   distance={r: st.distance for r, st in world.robots.items()},
                   history=history, wall_seconds=wall_seconds, completed=completed,
                   unreported=unreported, obstacles=obstacles,
                   mechanism=mechanism_metrics(world, history, confirmations))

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
        m = {
            "scenario": self.scenario, "seed": self.seed, "objective": self.objective,
            "steps": self.steps, "targets": len(self.targets), "confirmed": self.confirmed,
            "fraction": self.fraction, "distance": self.distance,
            "total_distance": sum(self.distance.values()),
            "reward_per_distance": self.reward_per_distance,
            "confirmations": self.confirmations, "completed": self.completed,
        }
        if self.unreported is not None:
            m["unreported"] = self.unreported
        if self.obstacles is not None:
            m["obstacles"] = self.obstacles
        if self.mechanism is not None:
            m["mechanism"] = self.mechanism
        return m

    def to_json(self) -> dict:
        d = self.metrics()
        d["target_cells"] = self.targets
        d["history"] = [asdict(h) for h in self.history]
        return d

    def dump(self, path: str) -> None:
        with open(path, "w") as f:
            json.dump(self.to_json(), f, indent=1)


def format_metrics(res: MissionResult | dict, nx: int, cell: float) -> str:
    """The results table every runner prints (`nx`, `cell`: the grid's width in cells and its
    cell size in metres, to show cells where they are: `(1.0, 21.0) m [cell (0, 10)]`)."""
    m = res.metrics() if isinstance(res, MissionResult) else res
    done = "" if m.get("completed", True) else ", NOT completed"
    lines = [f"mission {m['scenario']} seed {m['seed']} objective {m.get('objective', '?')}: "
             f"{m['steps']} steps{done}",
             f"  targets confirmed  {m['confirmed']}/{m['targets']} "
             f"(fraction {m['fraction']:.3f})"]
    mech = m.get("mechanism")
    cues = {c["cell"]: c for c in mech["confirmations"]} if mech else {}
    for c in m["confirmations"]:
        cue = cues.get(c["cell"])
        why = ""
        if cue is not None and cue["cue_step"] is not None:
            why = (f", {'delegated: ' if cue['delegated'] else ''}cued by "
                   f"{', '.join(cue['cued_by'])} at step {cue['cue_step']}")
        lines.append(f"    {cell_place(c['cell'], nx, cell)} by {c['robot']} at step "
                     f"{c['step']}{why}")
    if m.get("unreported") is not None:
        lost = m["unreported"]
        lines.append(f"  unreported confirmations {len(lost)} (seen by a task sensor, not "
                     "reported to the team)")
        credit = {c["cell"]: c for c in m["confirmations"]}
        for u in lost:
            c = credit.get(u["cell"])
            later = (f"; confirmed by {c['robot']} at step {c['step']}" if c is not None
                     else "; never confirmed")
            lines.append(f"    {cell_place(u['cell'], nx, cell)} by {u['robot']} at step "
                         f"{u['step']}{later}")
    if m.get("obstacles") is not None:
        o = m["obstacles"]
        lines.append(f"  obstacles discovered {len(o['discovered'])}/{o['cells']} cells "
                     f"(unknown at the start); moves refused by one: {len(o['refused'])}")
    if mech:
        d, t = mech["dithering"], mech["terms"]["all"]
        lines.append(f"  delegations {mech['delegations']}, task-only confirmations "
                     f"{mech['task_only_confirmations']}/{len(mech['confirmations'])}, "
                     f"scout coverage {mech['scout_coverage']:.3f}, dithering "
                     f"{d['share']:.3f} ({d['dithering']}/{d['robot_steps']} robot-steps)")
        if t["n"]:
            per = ", ".join(f"{r} {b['mi_mean']:.3f}/{b['cgf_mean']:.3f}"
                            for r, b in mech["terms"]["per_robot"].items())
            lines.append(f"  chosen plans, mean MI part / delta x CGF part: {per}")
    for r, d in m["distance"].items():
        lines.append(f"  distance {r:<10} {d:8.1f} m")
    lines.append(f"  reward per distance {m['reward_per_distance']:.5f} targets/m")
    return "\n".join(lines)
