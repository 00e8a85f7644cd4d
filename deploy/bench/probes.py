"""The probe states of `miucb bench --quality`, made once and kept in the package.

A probe state is what one robot knows at a moment of a mission: its belief's cell values, the
map, its pose and step, and its teammates' latest broadcasts. The states are made by driving a
mission on a tuning seed with the planner of the day, then stored (deploy/probe_states/*.npz)
so that every later planner is measured on the same states: otherwise a planner change moves
the states too, and two planners' figures cannot be compared. `miucb bench --quality
--remake-states` makes them again (do it when a quality row's team file changes: a stored state
names the scenario it was made on and is refused for another; a field added to the team-file
schema since, at its default, does not make it another).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from deploy.simulate import Listening, lockstep, split_budget
from miucb_agent.core import AgentCore, team_belief
from miucb_agent.decmcts import PlanDistribution
from miucb_agent.objectives import CellValues
from miucb_world.kernel.geometry import GridMap, Pose
from miucb_world.kernel.regions import Regions
from miucb_world.kernel.scenario import Scenario

PROBE_SEED = 1000  # a tuning seed: probe states never come from evaluation seeds
CUE = 0.2  # P(unconfirmed target) that makes a cell a likely target
DRIVE_BUDGET = 300  # rollouts per robot per step on the way to a probe state (a cheap bench)
ARRAYS = ("info", "open_p", "a")  # the CellValues arrays a state stores


@dataclass(frozen=True)
class ProbeState:
    """What one robot knows at a moment of a mission: enough to rebuild its planner."""

    label: str
    robot: str
    step: int
    pose: Pose
    values: CellValues
    grid: GridMap
    plans: tuple[PlanDistribution, ...]  # the teammates' latest broadcasts
    moved: tuple[tuple[str, int, Pose], ...]  # teammates' latest known (step, pose)


def _snapshot(label: str, agent: AgentCore) -> ProbeState:
    pl = agent.planner
    plans = tuple(tm.plan for tm in pl.teammates.values() if tm.plan is not None)
    moved = tuple((tm.robot, tm.step, tm.pose) for tm in pl.teammates.values())
    return ProbeState(label, agent.robot, pl.root_step, pl.root_pose, pl.values, pl.grid,
                      plans, moved)


def _reach(scenario: Scenario, robot: str) -> float:
    spec = scenario.robot(robot)
    task = scenario.sensor_of(spec, "task") if spec.is_task else None
    return scenario.planner.horizon * spec.step + (task.radius if task is not None else 0.0)


def _cue_near(agent: AgentCore, reach: float) -> bool:
    cells = np.flatnonzero(agent.belief.open_reward > CUE)
    d = np.hypot(*(agent.grid.centres[cells] - np.asarray(agent.pose)).T)
    return bool(np.any(d <= reach))


def probe_states(scenario: Scenario, seed: int = PROBE_SEED) -> list[ProbeState]:
    return [heard for heard, _ in _moments(scenario, seed, None)]


def heard_states(scenario: Scenario, regions: Regions, seed: int = PROBE_SEED
                 ) -> list[tuple[ProbeState, ProbeState]]:
    """At `probe_states`' moments of a mission whose robots listen within `regions`' radius:
    (heard, team) for the probed robot. heard: what it holds, the readings due to it and the
    plans of the teammates it hears; team: the same moment as the team knows it, every reading
    made so far and every teammate's plan and position (what a heard plan is judged on)."""
    return _moments(scenario, seed, regions)


def _team_view(scenario: Scenario, heard: ProbeState, agents: dict[str, AgentCore],
               made: dict, plans: list[PlanDistribution]) -> ProbeState:
    """`heard`'s moment as the whole team knows it."""
    m = scenario.mission
    belief = team_belief(scenario, heard.grid)
    for key in sorted(made):
        belief.fuse(made[key])
    values = CellValues.from_belief(belief, m.objective, m.delta)
    others = [r for r in agents if r != heard.robot]
    moved = tuple((r, agents[r].step, agents[r].pose) for r in others)
    return ProbeState(heard.label, heard.robot, heard.step, heard.pose, values, heard.grid,
                      tuple(p for p in plans if p.robot != heard.robot), moved)


def _moments(scenario: Scenario, seed: int, regions: Regions | None
             ) -> list[tuple[ProbeState, ProbeState | None]]:
    """Three states of one mission on `seed`: start, mid (the first step from 3 on where a
    task robot has a likely unconfirmed target within its planning reach; that robot is
    probed, a task-only one first), late (horizon + 2 steps before the end, or the last step
    the mission reached). The mission gets there planning DRIVE_BUDGET rollouts per step; at
    the state, one round of the team file's own budget has been exchanged, so every robot holds
    its teammates' plans for this very step."""
    ids = [r.id for r in scenario.robots]
    order = sorted((r for r in scenario.robots if r.is_task), key=lambda r: r.is_scout)
    late_step = max(1, scenario.mission.steps - scenario.planner.horizon - 2)
    budget = split_budget(scenario.planner.iterations, scenario.planner.rounds)[0]
    drive = scenario.with_overrides(
        planner={"iterations": min(DRIVE_BUDGET, scenario.planner.iterations)})

    def at(label: str, pick: Callable[[int, dict[str, AgentCore]], str | None]
           ) -> tuple[ProbeState, ProbeState | None]:
        last = None
        listening = None if regions is None else Listening(regions, ids)
        for rec, _, agents in lockstep(drive, seed, listening=listening):
            step = 0 if rec is None else rec.step
            robot = pick(step, agents)
            last = (step, agents)
            if robot is not None:
                break
        else:
            robot = ids[0]
        step, agents = last
        for a in agents.values():  # one round of this step: plans about this very step
            a.think(budget)
        plans = [agents[r].plan() for r in ids]
        for a in agents.values():
            for p in plans:
                if listening is None or listening.hears(a.robot, p.robot):
                    a.on_plan(p)
        heard = _snapshot(label, agents[robot])
        if listening is None:
            return heard, None
        return heard, _team_view(scenario, heard, agents, listening.made, plans)

    def mid(step: int, agents: dict[str, AgentCore]) -> str | None:
        if step < 3:
            return None
        return next((r.id for r in order if _cue_near(agents[r.id], _reach(scenario, r.id))),
                    None)

    return [at("start", lambda step, agents: ids[0]), at("mid", mid),
            at("late", lambda step, agents: ids[0] if step >= late_step else None)]


def scenario_digest(scenario: Scenario | dict) -> str:
    """What a stored state was made on (the planner's version left out on purpose)."""
    data = scenario if isinstance(scenario, dict) else scenario.model_dump(mode="json")
    text = json.dumps(data, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def scenario_differences(stored: dict, scenario: Scenario) -> list[str]:
    """Where `scenario` means something else than the `stored` dump of the one a state was made
    on: every field whose value differs, or that the stored dump has and the scenario has not.
    A field missing from the stored dump is no difference when the scenario holds it at its
    default: the schema grew since, and a new field's default keeps what the old schema meant
    (`mission.end_when_all_confirmed`, added after the states were made, is one). A field
    added with a default that does not mean what the old schema did would pass unseen: give
    such a field no default, or remake the states."""
    out: list[str] = []

    def short(value) -> str:  # a changed map or robot list would print whole otherwise
        text = repr(value)
        return text if len(text) <= 60 else text[:57] + "..."

    def walk(old, new, changed, path: str) -> None:
        if isinstance(old, dict) and isinstance(new, dict):
            changed = changed if isinstance(changed, dict) else {}
            for k in old.keys() | new.keys():
                where = f"{path}.{k}" if path else k
                if k not in new:
                    out.append(f"{where} (in the stored scenario, not in this one)")
                elif k not in old:
                    if k in changed:
                        out.append(f"{where} = {short(new[k])} (not in the stored scenario, "
                                   "and not at its default)")
                else:
                    walk(old[k], new[k], changed.get(k), where)
        elif (isinstance(old, list) and isinstance(new, list) and len(old) == len(new)
              and any(isinstance(x, dict) for x in old)):
            changed = changed if isinstance(changed, list) else [None] * len(new)
            for i, (a, b, c) in enumerate(zip(old, new, changed, strict=True)):
                walk(a, b, c, f"{path}[{i}]")
        elif old != new:
            out.append(f"{path}: {short(old)} then, {short(new)} now")

    walk(stored, scenario.model_dump(mode="json"),
         scenario.model_dump(mode="json", exclude_defaults=True), "")
    return sorted(out)


def stored_path(row: str) -> Path:
    return Path(str(resources.files("deploy") / "probe_states" / f"{row}.npz"))


def save_states(path: Path, scenario: Scenario, states: list[ProbeState]) -> None:
    """The states as one .npz: the cell values and blocked cells as arrays, the rest as JSON."""
    arrays, meta = {}, []
    for st in states:
        for name in ARRAYS:
            arrays[f"{st.label}.{name}"] = getattr(st.values, name)
        arrays[f"{st.label}.blocked"] = st.grid.blocked
        meta.append({
            "label": st.label, "robot": st.robot, "step": st.step, "pose": list(st.pose),
            "kind": st.values.kind, "delta": st.values.delta,
            "plans": [{"robot": p.robot, "step": p.step, "pose": list(p.pose),
                       "sequences": [list(x) for x in p.sequences], "q": list(p.q)}
                      for p in st.plans],
            "moved": [[r, k, list(pose)] for r, k, pose in st.moved]})
    dump = scenario.model_dump(mode="json")
    head = {"scenario": scenario_digest(dump), "scenario_dump": dump, "seed": PROBE_SEED,
            "states": meta}
    arrays["meta"] = np.frombuffer(json.dumps(head).encode(), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays)


def load_states(path: Path, scenario: Scenario) -> list[ProbeState]:
    """The states stored at `path`; ValueError, saying where, if they were made on another
    scenario (`scenario_differences`)."""
    with np.load(path) as z:
        head = json.loads(z["meta"].tobytes().decode())
        if head["scenario"] != scenario_digest(scenario):
            stored = head.get("scenario_dump")
            diff = (["the file names its scenario by digest only"] if stored is None
                    else scenario_differences(stored, scenario))
            if diff:
                raise ValueError(
                    f"{path} was made on another scenario than this row's ("
                    + "; ".join(diff[:3]) + (f"; {len(diff) - 3} more" if len(diff) > 3 else "")
                    + "); remake the probe states (`miucb bench --quality --remake-states`)")
        out = []
        for m in head["states"]:
            lab = m["label"]
            values = CellValues(m["kind"], m["delta"], *(z[f"{lab}.{n}"] for n in ARRAYS))
            plans = tuple(PlanDistribution(p["robot"], p["step"], tuple(p["pose"]),
                                           tuple(tuple(x) for x in p["sequences"]),
                                           tuple(p["q"])) for p in m["plans"])
            moved = tuple((r, k, tuple(pose)) for r, k, pose in m["moved"])
            grid = GridMap(scenario.map, z[f"{lab}.blocked"])
            out.append(ProbeState(lab, m["robot"], m["step"], tuple(m["pose"]), values, grid,
                                  plans, moved))
    return out


def states_for(row: str, scenario: Scenario, remake: bool = False) -> list[ProbeState]:
    """The stored probe states of a quality row, made (and stored) if missing or `remake`."""
    path = stored_path(row)
    if path.exists() and not remake:
        return load_states(path, scenario)
    states = probe_states(scenario)
    save_states(path, scenario, states)
    print(f"probe states of {row} made on seed {PROBE_SEED} and stored in {path}", flush=True)
    return states
