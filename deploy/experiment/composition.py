"""`miucb experiment composition --team FILE`: the composition study of any team file, an
Experiment built from the file when the command runs (the registered experiments are fixed to
their files). Of the file's robots with the task role, the first k (in file order) are also
scouts, the rest task-only, k = 1..N; robots the file makes scout-only ([scout]) stay so in
every composition (that is how a study with scout-only robots is asked for: no flag). Every
mission runs all its steps (`mission.end_when_all_confirmed: false`), so that confirmations and
distance are counted over the same steps in every composition and for every method."""

from __future__ import annotations

from collections.abc import Callable

from pydantic import ValidationError

from miucb_world.kernel.scenario import Scenario, ScenarioError

from .registry import Configuration, Experiment

NAME = "composition"
METRICS = ("reward_per_distance", "fraction")  # reported, and the best composition chosen, by each
FIXED_LENGTH = {"end_when_all_confirmed": False}


def composition(k: int) -> Callable[[Scenario], dict]:
    """The overrides of the composition with k scout-and-task robots: the first k robots with
    the task role get [scout, task], the other task robots [task] (their scout sensor and any
    scripted blindness of it dropped: they have none), scout-only robots unchanged; a fixed
    mission length."""
    def overrides(base: Scenario) -> dict:
        robots, scouts, seen = [], set(), 0
        for r in base.robots:
            d = r.model_dump(mode="json")
            if r.is_task:
                seen += 1
                if seen <= k:
                    d["roles"] = ["scout", "task"]
                else:
                    d["roles"], d["scout_sensor"] = ["task"], None
            if "scout" in d["roles"]:
                scouts.add(r.id)
            robots.append(d)
        blind = [b.model_dump(mode="json") for b in base.perception.blind if b.robot in scouts]
        return {"robots": robots, "mission": FIXED_LENGTH, "perception": {"blind": blind}}
    return overrides


def _label(k: int) -> str:
    return f"{k}-scout" + ("s" if k > 1 else "")


def composition_experiment(team: str, base: Scenario) -> Experiment:
    """The composition study of BASE, loaded from TEAM; ScenarioError (naming TEAM) if it has
    fewer than two robots with the task role or a composition is not a valid team (e.g. a
    robot made a scout with no scout sensor to use)."""
    n = sum(r.is_task for r in base.robots)
    if n < 2:
        raise ScenarioError(f"{team}: a composition study needs at least 2 robots with the task "
                            f"role (this team has {n})")
    configs = tuple(Configuration(_label(k), composition(k), value=k) for k in range(1, n + 1))
    for c in configs:  # every composition a valid team, said now in one line
        try:
            base.with_overrides(**c.overrides_for(base))
        except ValidationError as e:
            err = e.errors()[0]
            where = ".".join(str(x) for x in err["loc"])
            raise ScenarioError(f"{team}: composition {c.name}: "
                                f"{where + ': ' if where else ''}{err['msg']}") from None
    scout_only = sum(not r.is_task for r in base.robots)
    fixed = f"; {scout_only} scout-only robot(s) in every composition" if scout_only else ""
    return Experiment(
        NAME, team,
        f"{base.name}: of its {n} task robots the first k also scouts (k = 1..{n}){fixed}; "
        f"every mission runs all {base.mission.steps} steps; reward per unit distance and "
        "fraction confirmed per composition, and which composition is best",
        configs, methods=("mi_ucb", "expectimax"), metric="reward_per_distance", runs=10,
        figures=("box", "vs_value"), x_label="robots that also scout", choose=METRICS)


def default_out(base: Scenario) -> str:
    """The output directory when --out is not given."""
    return f"runs/{NAME}-{base.name}"


HELP = (f"  {NAME}: any team file (--team FILE), metrics {', '.join(METRICS)}, default --runs 10"
        "\n      configurations: 1..N of the file's N task robots also scouts (scout-only "
        "robots stay so), every mission its full length; the best composition per method, "
        "with how often a bootstrap over seeds picks each"
        "\n      methods: mi_ucb, expectimax")
