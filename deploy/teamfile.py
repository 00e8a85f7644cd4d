"""The team file, as the deploy layer reads it: find it by path or shipped name, load and check
every section, and the schemas of the sections that belong to deploy (`services`, with each
service's scripted `chaos`, and `zenoh`).

One module so that every command checks a team file the same way and no command module imports
another for it. The scenario's own sections are `miucb_world/kernel/scenario.py`'s (every process
reads them; the kernel must not import deploy), the `faults` section is the agent's
(`miucb_agent/fault_rules.py`, the rules every robot applies); this module only calls their checks.
"""

from __future__ import annotations

import re
import shlex
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictFloat,
    StrictInt,
    ValidationError,
    field_validator,
    model_validator,
)

from miucb_world.kernel.keys import WORLD
from miucb_world.kernel.scenario import (
    RuntimeSpec,
    Scenario,
    ScenarioError,
    load_team_file,
    runtime_spec,
)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"  # where the world listens unless the team file says
ROBOTS_PER_ROUTER = 16  # zenoh.robots_per_router's default (docs/architecture.md, "Topology")
ROUTER = "router"  # routed: the routers' service names are router1, router2, ...
ENDPOINT = re.compile(r"^tcp/(?P<host>[^\s/]+):(?P<port>\d{1,5})$")  # zenoh.world_endpoint


class DeployError(ScenarioError):
    """A `services` or `zenoh` section that cannot be used; names the file and the field."""


# --------------------------------------------------------------------------------------------
# The schema (pure)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _text(v: object) -> object:
    """YAML scalars as the strings a command line or an environment needs; others unchanged."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return str(v)
    return v


class ChaosEvent(_Strict):
    """One scripted process fault of a service, played by `miucb up` once the world reports
    step `at_step` done: `kill` (SIGKILL to its process group), `start` (start a killed robot
    again, with --rejoin), `pause` (SIGSTOP, then SIGCONT `seconds` later)."""

    at_step: StrictInt = Field(ge=1, description="fires once the world has reported this step done")
    action: Literal["kill", "start", "pause"]
    seconds: StrictFloat | None = Field(None, gt=0, description="pause only: how long (s)")

    @model_validator(mode="after")
    def _seconds(self) -> ChaosEvent:
        if self.action == "pause" and self.seconds is None:
            raise ValueError("a pause needs 'seconds': how long the process stays stopped")
        if self.action != "pause" and self.seconds is not None:
            raise ValueError(f"'seconds' is only for a pause, not for a {self.action}")
        return self


class ServiceSpec(_Strict):
    """One service of a team, shaped like a compose service."""

    command: list[str] = Field(
        default_factory=list,
        description="arguments appended to the service's command line (a later flag overrides)")
    environment: dict[str, str] = Field(default_factory=dict, description="extra env variables")
    restart: Literal["no", "on-failure"] = Field(
        "no", description="on-failure: restart a crashed service (at most 3 times)")
    depends_on: list[str] | None = Field(
        None, description="services started before this one (default: [world] for a robot)")
    chaos: list[ChaosEvent] = Field(
        default_factory=list, description="scripted faults, in step order (see ChaosEvent)")

    @field_validator("restart", mode="before")
    @classmethod
    def _yaml_no(cls, v: object) -> object:
        return "no" if v is False else v  # YAML 1.1 reads an unquoted `no` as false

    @field_validator("chaos", mode="before")
    @classmethod
    def _no_chaos(cls, v: object) -> object:
        return [] if v is None else v

    @field_validator("command", mode="before")
    @classmethod
    def _command(cls, v: object) -> object:
        if isinstance(v, str):
            return shlex.split(v)
        return [_text(x) for x in v] if isinstance(v, list) else v

    @field_validator("environment", mode="before")
    @classmethod
    def _environment(cls, v: object) -> object:
        if isinstance(v, list):  # compose's list form: ["KEY=value", ...]
            if not all(isinstance(x, str) and "=" in x for x in v):
                raise ValueError("a list environment must hold 'KEY=value' strings")
            return dict(x.split("=", 1) for x in v)
        if isinstance(v, dict):
            return {k: "" if x is None else _text(x) for k, x in v.items()}
        return v


class ZenohSpec(_Strict):
    """How the mission's processes link. `mesh` (the default): every process is a Zenoh peer,
    the world listens on `world_endpoint`, the robots connect there and gossip into a full mesh
    (n (n + 1) / 2 links). `routed`: `miucb up` starts one Zenoh router per `robots_per_router`
    robots (router1 on `world_endpoint`, the others on free ports, every router linked to
    every other), and the world and the robots are clients of them (one link each)."""

    world_endpoint: str = Field(DEFAULT_ENDPOINT, description="tcp/HOST:PORT")
    topology: Literal["mesh", "routed"] = Field(
        "mesh", description="mesh: peers in a full mesh; routed: clients of routers")
    robots_per_router: StrictInt = Field(
        ROBOTS_PER_ROUTER, ge=1, description="routed: robots per router (a router per N robots)")
    listen_radius_m: float | None = Field(
        None, gt=0, allow_inf_nan=False, description="a robot takes in the plans and readings "
        "of the map within this many metres of it (plus its team's sensor reach), not the "
        "whole team's (docs/protocol.md, 'Listening radius'); unset: the whole map")
    region_m: float | None = Field(
        None, gt=0, allow_inf_nan=False, description="with listen_radius_m: the edge of the "
        "square regions plans and readings are published under (default listen_radius_m)")

    @field_validator("world_endpoint")
    @classmethod
    def _endpoint(cls, v: str) -> str:
        m = ENDPOINT.match(v)
        if not m or int(m["port"]) > 65535:
            raise ValueError(f"expected tcp/HOST:PORT with PORT 0..65535, got {v!r}")
        return v


class _Sections(_Strict):
    services: dict[str, ServiceSpec] = Field(default_factory=dict)
    zenoh: ZenohSpec = ZenohSpec()

    @field_validator("services", "zenoh", mode="before")
    @classmethod
    def _empty(cls, v: object) -> object:
        if v is None:  # a section written with no body
            return {}
        return v


@dataclass(frozen=True)
class Deployment:
    """The resolved deployment: every service (in start order), the world's endpoint (routed:
    router1's), the topology and, routed, the routers' names and each robot's router."""

    services: dict[str, ServiceSpec]
    world_endpoint: str
    topology: str = "mesh"
    routers: tuple[str, ...] = ()  # routed: router1, router2, ... (in start order)
    router_of: dict[str, str] | None = None  # routed: robot -> the router it is a client of


def router_names(robots: int, per_router: int) -> tuple[str, ...]:
    """routed: one router per `per_router` robots (at least one), named router1, router2, ..."""
    return tuple(f"{ROUTER}{k + 1}" for k in range(max(1, -(-robots // per_router))))


def router_of(robots: Sequence[str], per_router: int) -> dict[str, str]:
    """routed: each robot's router, by its place in the team: the first `per_router` robots are
    router1's clients, the next router2's, ..."""
    return {r: f"{ROUTER}{i // per_router + 1}" for i, r in enumerate(robots)}


def resolve_services(given: Mapping[str, ServiceSpec], robots: Sequence[str],
                     steps: int | None = None, clock: str = "lockstep",
                     routers: Sequence[str] = ()) -> dict[str, ServiceSpec]:
    """One service per robot plus the world, defaults filled in, chaos scripts checked (see
    `chaos_problems`; `steps` and `clock` are the mission's); ValueError lines name the field.

    A robot's default `depends_on` is [world], so the world starts first unless told otherwise.
    With `routers` (zenoh.topology routed) they come first, restarted on failure: the world
    depends on them. They are `miucb up`'s and take no settings in `services`.
    """
    problems = [f"services.{name}: the routers are started by 'miucb up' (zenoh.topology "
                "routed) and take no settings" if name in routers else
                f"services.{name}: not a service of this team: the services are '{WORLD}' "
                f"and the robots {list(robots)}"
                for name in given if name != WORLD and name not in robots]
    problems += [f"robots: '{r}' is the name of one of the team's routers (zenoh.topology "
                 "routed): rename the robot" for r in robots if r in routers]
    services: dict[str, ServiceSpec] = {
        r: ServiceSpec(restart="on-failure", depends_on=[]) for r in routers}
    for name in (WORLD, *robots):
        spec = given.get(name, ServiceSpec())
        deps = spec.depends_on
        if deps is None:
            deps = list(routers) if name == WORLD else [WORLD]
        services[name] = spec.model_copy(update={"depends_on": list(deps)})
    for name, spec in services.items():
        for d in spec.depends_on or []:
            if d == name:
                problems.append(f"services.{name}.depends_on: a service cannot depend on itself")
            elif d not in services:
                problems.append(f"services.{name}.depends_on: unknown service '{d}'")
    if not problems:
        problems += chaos_problems(services, robots, steps, clock)
    if problems:
        raise ValueError("\n".join(problems))
    order = start_order({n: s.depends_on or [] for n, s in services.items()})
    return {n: services[n] for n in order}


def chaos_problems(services: Mapping[str, ServiceSpec], robots: Sequence[str],
                   steps: int | None = None, clock: str = "lockstep") -> list[str]:
    """What is wrong with the services' chaos scripts, one line each naming the field ([] if
    nothing). Per service the events go in step order; a `start` follows a `kill` of the same
    robot at a later step (M > N); the world is never `start`ed (no step ends without it: it
    comes back through `restart: on-failure`, with --resume); no event at or after the last
    step (`steps`, if given); and, in lockstep, never every robot killed at once (no step
    could end, so no later event would fire)."""
    problems: list[str] = []
    spans: dict[str, list[tuple[int, float]]] = {}  # robot -> [(killed at, started at)]
    for name, spec in services.items():
        down: int | None = None  # the step of the kill it is down from
        last = 0
        for i, ev in enumerate(spec.chaos):
            where, n = f"services.{name}.chaos.{i}", ev.at_step
            if steps is not None and n >= steps:
                problems.append(f"{where}.at_step: {n} is not before the mission's last step "
                                f"(mission.steps is {steps}), so it would never fire")
            if ev.action == "start" and name == WORLD:
                problems.append(f"{where}: the world cannot be started at a step (no step ends "
                                "while it is down); give services.world 'restart: on-failure' "
                                "to have a killed world restarted with --resume")
                continue
            if ev.action == "start" and down is not None:
                if n <= down:
                    problems.append(f"{where}.at_step: the start at step {n} must come after "
                                    f"the kill at step {down}")
                else:
                    spans[name][-1] = (down, n)
                down, last = None, max(last, n)
                continue
            if n < last:
                problems.append(f"{where}.at_step: a service's events go in step order "
                                f"(step {n} is listed after step {last})")
            last = max(last, n)
            if ev.action == "start":
                problems.append(f"{where}: start at step {n}, but {name} is not killed before "
                                "it (a start follows a kill of the same robot)")
            elif down is not None:
                problems.append(f"{where}: {ev.action} at step {n}, but {name} is killed at "
                                f"step {down} and not started again before it")
            elif ev.action == "kill" and name == WORLD:
                if spec.restart != "on-failure" and i + 1 < len(spec.chaos):
                    problems.append(f"{where}: the world is killed at step {n} with "
                                    "'restart: no', so its later events would never fire")
            elif ev.action == "kill":
                down = n
                spans.setdefault(name, []).append((n, float("inf")))
    for n in sorted({k for s in spans.values() for k, _ in s} if clock == "lockstep" else ()):
        if set(robots) and all(any(k <= n < m for k, m in spans.get(r, ())) for r in robots):
            problems.append(f"services: chaos has every robot killed after step {n}: no "
                            "lockstep step ends with no robot, so the mission would stop there")
            break
    return problems


def start_order(deps: Mapping[str, Sequence[str]]) -> list[str]:
    """Services ordered so each comes after what it depends on; ties keep the mapping's order.

    Raises ValueError naming the cycle, if any.
    """
    order: list[str] = []
    done: set[str] = set()

    def visit(name: str, path: list[str]) -> None:
        if name in done:
            return
        if name in path:
            cycle = " -> ".join([*path[path.index(name):], name])
            raise ValueError(f"services: depends_on cycle: {cycle}")
        for d in deps.get(name, ()):
            visit(d, [*path, name])
        done.add(name)
        order.append(name)

    for name in deps:
        visit(name, [])
    return order


def parse_deploy(sections: Mapping[str, object], robots: Sequence[str],
                 source: str = "<team file>", steps: int | None = None,
                 clock: str = "lockstep") -> Deployment:
    """Validate a team file's `services` and `zenoh` sections (other sections are not ours).
    With `steps` (the mission's), chaos events at or after the last step are refused too;
    `clock` is the mission's (runtime.clock)."""
    body = {k: sections[k] for k in ("services", "zenoh") if k in sections}
    try:
        parsed = _Sections.model_validate(body)
        z = parsed.zenoh
        routers = router_names(len(robots), z.robots_per_router) if z.topology == "routed" \
            else ()
        services = resolve_services(parsed.services, robots, steps, clock, routers)
    except ValidationError as err:
        lines = [f"  {'.'.join(str(p) for p in e['loc'])}: "
                 f"{e['msg'].removeprefix('Value error, ')}" for e in err.errors()]
        raise DeployError("\n".join([f"{source}: invalid team file", *lines])) from None
    except ValueError as err:
        lines = [f"  {line}" for line in str(err).splitlines()]
        raise DeployError("\n".join([f"{source}: invalid team file", *lines])) from None
    return Deployment(services, z.world_endpoint, z.topology, routers,
                      router_of(robots, z.robots_per_router) if routers else None)

# --------------------------------------------------------------------------------------------
# Finding and loading


def find_team_file(teamfile: str | Path) -> str:
    """The team file to load: `teamfile` itself if it exists, else a team shipped in the
    `deploy` package by that name (`paper-two-robots` or `paper-two-robots.yaml`), so a bare
    name works from any directory. Raises ScenarioError if it is neither."""
    given = str(teamfile)
    if Path(given).exists() or "/" in given:
        return given  # a path: load_team_file reports what is wrong with it
    shipped = shipped_team(given.removesuffix(".yaml"))
    if Path(shipped).is_file():
        return shipped
    names = sorted(t.name.removesuffix(".yaml") for t in Path(shipped).parent.iterdir()
                   if t.name.endswith(".yaml"))
    raise ScenarioError(f"{given}: no such file, nor a shipped team ({', '.join(names)})")


def team_label(teamfile: str | Path) -> str:
    """How a record names the team `teamfile` (as given to `find_team_file`): a shipped team
    found by its name keeps the name, which `find_team_file` resolves on any machine, not the
    path of this installation's copy; any other team file keeps the path given."""
    given = str(teamfile)
    return given if find_team_file(given) == given else given.removesuffix(".yaml")


def shipped_team(name: str) -> str:
    """The path of the team shipped in the `deploy` package as `name` (without .yaml)."""
    return str(resources.files("deploy") / "teams" / f"{name}.yaml")


def check_team(path: str) -> tuple[Scenario, dict, RuntimeSpec]:
    """Load and check a team file, every section; ScenarioError (naming the file and the
    field) if it is bad. `load_team` is this for a command; a library caller (the PettingZoo
    environment, `deploy/env`) gets the exception instead of an exit."""
    from miucb_agent.fault_rules import FaultSpec
    from miucb_world.world import check_targets_fit

    path = find_team_file(path)
    scenario, deploy = load_team_file(path)
    parse_deploy(deploy, [r.id for r in scenario.robots], path)  # services, zenoh
    runtime = runtime_spec(deploy, path)
    if (deploy.get("zenoh") or {}).get("listen_radius_m") is not None \
            and runtime.clock != "lockstep":
        raise ScenarioError(f"{path}: zenoh.listen_radius_m needs runtime.clock lockstep (a "
                            "real-time team listens to the whole map)")
    FaultSpec.from_section(deploy.get("faults"), path, [r.id for r in scenario.robots])
    check_targets_fit(scenario, path)
    return scenario, deploy, runtime


def load_team(path: str, clock: str | None = None) -> tuple[Scenario, dict, RuntimeSpec]:
    """Load and check a team file, every section, as every command must; exit 2 if it is bad.

    Returns (scenario, deploy sections, runtime); `path` may be a shipped team's name.
    """
    try:
        scenario, deploy, runtime = check_team(path)
    except ScenarioError as e:
        print(f"miucb: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    if clock:
        runtime = runtime.model_copy(update={"clock": clock})
    return scenario, deploy, runtime


def world_endpoint(deploy: dict) -> str:
    """The team file's `zenoh.world_endpoint`, else the default (routed: router1's endpoint,
    where the world, the robots and every watching tool connect unless told otherwise)."""
    return (deploy.get("zenoh") or {}).get("world_endpoint", DEFAULT_ENDPOINT)


def topology(deploy: dict) -> str:
    """The team file's `zenoh.topology` (checked by `check_team`), else mesh."""
    return (deploy.get("zenoh") or {}).get("topology", "mesh")


__all__ = [
    "DEFAULT_ENDPOINT", "ENDPOINT", "ROBOTS_PER_ROUTER", "ROUTER", "WORLD", "ChaosEvent",
    "DeployError", "Deployment", "ServiceSpec", "ZenohSpec", "chaos_problems", "check_team",
    "find_team_file", "load_team", "parse_deploy", "resolve_services", "router_names",
    "router_of", "shipped_team", "start_order", "topology", "world_endpoint",
]
