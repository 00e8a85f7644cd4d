"""The registry of experiments: each one's team file, configurations, methods, metric and
default number of runs, the rules for seeds, and the listing `miucb experiment -h` prints. Data and
small pure helpers only, so that adding an experiment or a method is an edit here and nowhere
else."""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import get_args

from miucb_world.kernel.scenario import MissionSpec, Scenario

EVAL_SEED_BASE = 10_000
TUNING_SEEDS = range(1000, 10_000)  # reserved for tuning: never report results on these


def objective_available(objective: str) -> bool:
    """Whether the core accepts this `mission.objective` (the MissionSpec Literal)."""
    return objective in get_args(MissionSpec.model_fields["objective"].annotation)


@dataclass(frozen=True)
class Method:
    """A way of choosing moves: scenario overrides applied to every configuration."""

    name: str
    overrides: dict
    description: str = ""

    @property
    def available(self) -> bool:
        objective = (self.overrides.get("mission") or {}).get("objective")
        return objective is None or objective_available(objective)


def _objective(name: str, description: str) -> Method:
    return Method(name, {"mission": {"objective": name}}, description)


# One line per method. Those the core does not accept yet are skipped (see `methods()`).
ALL_METHODS: tuple[Method, ...] = (
    _objective("mi_ucb", "MI-UCB: information gain + delta * CGF of confirmations"),
    _objective("mi_ucb_exact", "MI-UCB with the information of repeated looks computed exactly"),
    _objective("expectimax", "expected number of confirmations"),
    _objective("info", "greedy information gain"),
    _objective("lawnmower", "boustrophedon sweep, no planning"),
    _objective("random", "random walk, no planning"),
)


def methods() -> dict[str, Method]:
    """The methods the core accepts now, by name."""
    return {m.name: m for m in ALL_METHODS if m.available}


Overrides = dict | Callable[[Scenario], dict]


@dataclass(frozen=True)
class Configuration:
    """One point of an experiment (e.g. a number of scouts): overrides of the base scenario."""

    name: str
    overrides: Overrides = field(default_factory=dict)  # or a function of the base scenario
    value: float | None = None  # the swept value / number of scouts, for the figures
    methods: tuple[str, ...] | None = None  # None: every method of the experiment
    simulate: dict = field(default_factory=dict)  # keyword arguments of simulate(), e.g. drop

    def overrides_for(self, base: Scenario) -> dict:
        return self.overrides(base) if callable(self.overrides) else self.overrides


@dataclass(frozen=True)
class Experiment:
    """A base team, its configurations and methods, the metric compared and how to draw it."""

    name: str
    team: str  # a team file shipped in deploy/teams/, or a path
    description: str
    configurations: tuple[Configuration, ...]
    methods: tuple[str, ...] | None = None  # None: every available method
    metric: str = "fraction"  # a key of a run's metrics
    runs: int = 10
    figures: tuple[str, ...] = ("box",)  # box, over_time, vs_value, improvement
    x_label: str | None = None
    x_log: bool = False
    reference_config: str | None = None  # where a method not run in a configuration is taken
    requires: tuple[str, ...] = ()  # keywords simulate() must accept
    compare: str = "mi_ucb"  # compared, paired by seed, with every other method
    baseline: str = "expectimax"  # the comparison the figures and the table lead with
    choose: tuple[str, ...] = ()  # metrics by which the best configuration per method is chosen

    def method_names(self) -> list[str]:
        avail = methods()
        names = list(avail) if self.methods is None else list(self.methods)
        seen = dict.fromkeys(n for n in names if n in avail)
        for c in self.configurations:  # methods named only by a configuration
            for n in c.methods or ():
                if n in avail:
                    seen.setdefault(n, None)
        return list(seen)


def scouts(k: int) -> Callable[[Scenario], dict]:
    """The first k robots are [scout, task], the rest [task] (paper fig. 4)."""
    def overrides(base: Scenario) -> dict:
        robots = [r.model_dump(mode="json") for r in base.robots]
        for i, r in enumerate(robots):
            r["roles"] = ["scout", "task"] if i < k else ["task"]
        return {"robots": robots}
    return overrides


TWO = "paper-two-robots.yaml"
EXPERIMENTS: dict[str, Experiment] = {}


def register(exp: Experiment) -> Experiment:
    """Put EXP in the registry, by name (so `miucb experiment NAME` finds it)."""
    EXPERIMENTS[exp.name] = exp
    return exp


register(Experiment(
    "paper-two-robots", TWO,
    "paper fig. 3: one scout-and-task and one task-only robot, three targets; fraction of "
    "targets confirmed at the end and over time",
    (Configuration("two-robots"),), metric="fraction", runs=20,
    figures=("box", "over_time")))
register(Experiment(
    "paper-two-robots-faithful", "paper-two-robots-faithful.yaml",
    "paper fig. 3 set up as the paper describes it: a fixed mission length, task looks as "
    "evidence, a task robot's reach covering the map; fraction confirmed at the end and over time",
    (Configuration("two-robots"),), metric="fraction", runs=20,
    figures=("box", "over_time")))
register(Experiment(
    "paper-composition", "paper-composition.yaml",
    "paper fig. 4: four task robots, the first k of them also scouts (k = 1..4), five targets; "
    "reward per unit distance travelled and MI-UCB's improvement over expectimax per k",
    tuple(Configuration(f"{k}-scout" + ("s" if k > 1 else ""), scouts(k), value=k)
          for k in range(1, 5)),
    metric="reward_per_distance", runs=10,
    figures=("box", "vs_value", "improvement", "over_time"),  # flat after a mission's end
    x_label="number of scouts",
    # reward per distance counts speed too (a mission ends once every target is confirmed):
    # the fraction confirmed, compared and chosen by as well, tells the two apart
    choose=("reward_per_distance", "fraction")))
register(Experiment(
    "paper-composition-faithful", "paper-composition-faithful.yaml",
    "paper fig. 4 set up as the paper describes it: a fixed mission length, task looks as "
    "evidence, a task robot's reach covering the map; reward per unit distance and the "
    "fraction confirmed per k",
    tuple(Configuration(f"{k}-scout" + ("s" if k > 1 else ""), scouts(k), value=k)
          for k in range(1, 5)),
    metric="reward_per_distance", runs=10,
    figures=("box", "vs_value", "improvement", "over_time"),  # fixed length: a curve per k
    x_label="number of scouts", choose=("reward_per_distance", "fraction")))
register(Experiment(
    "sweep-delta", TWO,
    "MI-UCB's delta (weight of the CGF) on the two-robot team; expectimax (which ignores "
    "delta) once, as the reference",
    (*(Configuration(f"delta-{d}", {"mission": {"delta": d}}, value=d, methods=("mi_ucb",))
       for d in (0.1, 0.25, 0.5, 1.0)),
     Configuration("reference", methods=("expectimax",))),
    methods=("mi_ucb", "expectimax"), metric="fraction", runs=10,
    figures=("box", "vs_value"), x_label="delta", reference_config="reference"))
register(Experiment(
    "sweep-budget", TWO,
    "planning budget (Dec-MCTS rollouts per robot per step) on the two-robot team",
    tuple(Configuration(f"iter-{n}", {"planner": {"iterations": n}}, value=n)
          for n in (50, 100, 300, 1000)),
    methods=("mi_ucb", "expectimax"), metric="fraction", runs=10,
    figures=("box", "vs_value"), x_label="rollouts per robot per step", x_log=True))
register(Experiment(
    "sweep-drops", TWO,
    "plan-message drop rate (each plan lost on its way to each teammate with this probability) "
    "on the two-robot team",
    tuple(Configuration(f"drop-{p}", value=p, simulate={"drop": p})
          for p in (0.0, 0.3, 0.6, 0.9)),
    methods=("mi_ucb", "expectimax"), metric="fraction", runs=10,
    figures=("box", "vs_value"), x_label="plan message drop rate", requires=("drop",)))

register(Experiment(
    "sweep-radius", "scale-eight-100.yaml",
    "listening radius (zenoh.listen_radius_m: a robot takes in only the plans and readings "
    "of the map within R of it, plus its sensors' reach) on the eight-robot 100 m team; "
    "'whole' hears the whole team, as every shipped team does",
    (Configuration("whole", value=None),
     *(Configuration(f"radius-{r}", value=r, simulate={"zenoh": {"listen_radius_m": r}})
       for r in (5, 10, 20, 40))),
    methods=("mi_ucb",), metric="fraction", runs=10, figures=("box",),
    x_label="listening radius (m)", requires=("zenoh",)))

def missing_simulate_keywords(exp: Experiment) -> list[str]:
    """The keywords EXP needs that simulate() does not take yet (then it cannot run)."""
    from deploy.simulate import simulate

    params = inspect.signature(simulate).parameters
    return [k for k in exp.requires if k not in params]


def team_path(team: str) -> Path:
    """A path as given, else the team file of that name shipped in deploy/teams/."""
    p = Path(team)
    if p.is_absolute() or p.exists():
        return p
    shipped = resources.files("deploy") / "teams" / team
    return Path(str(shipped))


def registry_text(built: str = "") -> str:
    """Every experiment and method, for the epilog of `miucb experiment -h`; BUILT: the lines
    of the experiments made from a file at run time."""
    avail = methods()
    lines = ["experiments:"]
    for e in EXPERIMENTS.values():
        ms = "every method" if e.methods is None else ", ".join(e.method_names())
        lines += [f"  {e.name}: {e.team}, metric {e.metric}, default --runs {e.runs}",
                  f"      configurations: {', '.join(c.name for c in e.configurations)}",
                  f"      methods: {ms}"]
    if built:
        lines.append(built)
    lines.append("methods: " + ", ".join(avail) + (
        "" if len(avail) == len(ALL_METHODS) else "  (not accepted by the core yet: "
        + ", ".join(m.name for m in ALL_METHODS if m.name not in avail) + ")"))
    return "\n".join(lines)
