"""Planning the runs (pure): every (configuration, method) of an experiment as a Cell holding its
scenario and the hash that keys its runs in runs.jsonl, and the record one run leaves there."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from miucb_agent.decmcts import PLANNER_VERSION
from miucb_world.kernel.scenario import PerceptionSpec, Scenario

from .registry import Configuration, Experiment, Method, methods


def scenario_hash(scenario: Scenario, simulate_kwargs: dict | None = None) -> str:
    """sha256 of the scenario's model_dump JSON (and of the simulate keywords, if any), and of
    the planner's version."""
    data: Any = scenario.model_dump(mode="json")
    # fields added after docs/results/ was recorded: left out at their defaults, so old hashes hold
    if data.get("perception") == PerceptionSpec().model_dump(mode="json"):
        del data["perception"]
    if data["map"].get("obstacles_known") is True:
        del data["map"]["obstacles_known"]
    if simulate_kwargs:
        data = {"scenario": data, "simulate": simulate_kwargs}
    # a run is only reused on the planner code that made it (version 1 was never stated)
    data = {"planner_version": PLANNER_VERSION, "scenario": data}
    text = json.dumps(data, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Cell:
    """One (configuration, method): the scenario its runs use."""

    config: Configuration
    method: Method
    scenario: Scenario
    hash: str

    @property
    def key(self) -> tuple[str, str]:
        return self.config.name, self.method.name


def plan_cells(exp: Experiment, base: Scenario, method_names: Sequence[str]) -> list[Cell]:
    """Every (configuration, method) that runs: the base scenario with the configuration's and
    then the method's overrides."""
    avail = methods()
    cells = []
    for c in exp.configurations:
        scenario_c = base.with_overrides(**c.overrides_for(base))
        for name in method_names:
            if c.methods is not None and name not in c.methods:
                continue
            m = avail[name]
            sc = scenario_c.with_overrides(**m.overrides)
            cells.append(Cell(c, m, sc, scenario_hash(sc, c.simulate)))
    return cells


def confirmed_over_time(result: dict, steps: int) -> list[int]:
    """Targets confirmed by the end of step t, t = 0..steps (flat after an early end)."""
    per_step = [0] * (steps + 1)
    for c in result["confirmations"]:
        per_step[min(int(c["step"]), steps)] += 1
    out, total = [], 0
    for n in per_step:
        total += n
        out.append(total)
    return out


COMPARED_KEYS = ("confirmations", "distance", "fraction", "reward_per_distance", "steps",
                 "history", "mechanism")
METRIC_KEYS = ("fraction", "confirmed", "targets", "reward_per_distance", "total_distance",
               "steps", "completed")


def run_record(experiment: str, cell_key: tuple[str, str], value: float | None, seed: int,
               digest: str, result: dict, mission_steps: int, wall: float) -> dict:
    """A line of runs.jsonl: the metrics, the compared result (to check a multi-process run
    against) and what keys it (configuration, method, seed, scenario hash)."""
    return {
        "experiment": experiment, "config": cell_key[0], "method": cell_key[1], "seed": seed,
        "scenario_hash": digest, "value": value,
        "metrics": {k: result[k] for k in METRIC_KEYS},
        "confirmed_over_time": confirmed_over_time(result, mission_steps),
        "wall_seconds": round(wall, 3),
        "result": {k: result[k] for k in COMPARED_KEYS},  # mechanism: the summary reads it
    }


def run_metric(rec: dict, metric: str) -> float:
    """A run record's value of the experiment's metric (the summary and the figures read it)."""
    return float(rec["metrics"][metric])
