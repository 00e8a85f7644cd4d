"""`miucb up`'s functional core: the plan, the command lines, the chaos schedule and the verdict
are pure functions of the team file (whose `services` / `zenoh` schema and start order are
`deploy/teamfile.py`'s), the options and what the run left. `deploy/launch/supervisor.py`
carries them out.
"""

from __future__ import annotations

import json
import signal
import socket
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from deploy.teamfile import (
    ENDPOINT,
    WORLD,
    ChaosEvent,
    ServiceSpec,
    find_team_file,
    parse_deploy,
)
from miucb_world.kernel.keys import ENV_ID_KEY, ENV_LINK_KEY, KeyPaths, robot_identity
from miucb_world.kernel.scenario import ScenarioError, load_team_file, runtime_spec
from miucb_world.progress import EVENTS_FILE
from miucb_world.world import check_targets_fit


def child_keys(plan: Plan, name: str) -> dict[str, str]:
    """The environment that hands child `name` its keys: the path of its own private key (the
    world's, a robot's; a router holds none), the roster's and the authority's public key's;
    never the authority's private key nor another process's key."""
    if plan.keys_dir is None:
        return {}
    identity = "world" if name == WORLD else robot_identity(name)
    env = KeyPaths.in_dir(plan.keys_dir, identity).environment()
    if name != WORLD and name not in plan.robots:  # a router: signs nothing
        env.pop(ENV_ID_KEY)
    if not plan.link_key:
        env.pop(ENV_LINK_KEY, None)
    return env


def with_port(endpoint: str, port: int) -> str:
    """The endpoint on another port; port 0 picks a free one on that host now."""
    m = ENDPOINT.match(endpoint)
    if not m:
        raise ValueError(f"not a tcp/HOST:PORT endpoint: {endpoint!r}")
    host = m["host"]
    if port == 0:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind((host, 0))
            port = s.getsockname()[1]
    return f"tcp/{host}:{port}"


def _last_flag(args: Sequence[str], flag: str) -> str | None:
    """The value of the last `flag VALUE` or `flag=VALUE` in args (argparse: the last wins)."""
    value = None
    for i, a in enumerate(args):
        if a == flag and i + 1 < len(args):
            value = args[i + 1]
        elif a.startswith(flag + "="):
            value = a.split("=", 1)[1]
    return value


@dataclass(frozen=True)
class Plan:
    """Everything needed to start a team: the services in start order, the endpoint, the paths."""

    teamfile: str
    scenario: str
    robots: tuple[str, ...]
    grid_nx: int  # the grid's width in cells and its cell size (m): to write cells as places
    grid_cell: float
    seed: int
    endpoint: str
    out_dir: Path
    services: dict[str, ServiceSpec]
    keys_dir: Path | None = None  # the mission's keys (miucb keys new): each child gets its own
    #                               key's path, the roster's and authority.pub's (environment)
    link_key: bool = False  # runtime.zenoh_auth: the children also get DIR/link.key's path
    insecure: bool = False  # --insecure: children run with --insecure (runtime.insecure: the
    #                         children read it from the team file themselves)
    ran: str = ""  # the scenario as JSON, kept in out_dir so that the run explains itself
    routers: dict[str, str] | None = None  # routed: router -> its endpoint (router1: endpoint)
    router_of: dict[str, str] | None = None  # routed: robot -> the router it is a client of
    tls: bool = False  # runtime.tls: the keys directory also holds the certificates; each
    #                    child gets its own certificate's paths (`tls_env`)

    def identity(self, name: str) -> str:
        """The identity (certificate name) of a service: world, router:<r> or robot:<id>."""
        if name == WORLD:
            return "world"
        return f"router:{name}" if name in (self.routers or {}) else f"robot:{name}"

    def tls_env(self, name: str) -> dict[str, str]:
        """runtime.tls: the environment that hands the service its own TLS key and
        certificate and the mission CA (paths, never the keys), and the identities file of
        the access rules; empty without TLS."""
        if not self.tls or self.keys_dir is None:
            return {}
        from miucb_world.kernel.pki import ENV_ACCESS, TlsFiles

        return {**TlsFiles.of(self.keys_dir, self.identity(name)).env(),
                ENV_ACCESS: str(self.keys_dir / "access.json")}

    @property
    def topology(self) -> str:
        return "routed" if self.routers else "mesh"

    def connect_for(self, name: str) -> list[str]:
        """routed: the routers `name` (the world or a robot) connects to, its own first (the
        world's: router1), the others after it for failover (a client keeps one link: to the
        first that answers). Empty for mesh."""
        if not self.routers:
            return []
        own = (self.router_of or {}).get(name, next(iter(self.routers)))
        return [self.routers[own], *(e for r, e in self.routers.items() if r != own)]

    @property
    def results_path(self) -> Path:
        """Where the world writes results: DIR/results.json unless its `command` overrides it."""
        given = _last_flag(self.services[WORLD].command, "--results")
        return Path(given) if given else self.out_dir / "results.json"

    @property
    def ledger_path(self) -> Path:
        return self.out_dir / "ledger.sqlite"

    @property
    def events_path(self) -> Path:
        """Where the world appends its progress (miucb_world/progress), which `up` follows."""
        return self.out_dir / EVENTS_FILE


def make_plan(teamfile: str | Path, seed: int = 1, port: int | None = None,
              out_dir: str | Path | None = None) -> Plan:
    """Load and check a team file and resolve the options; raises ScenarioError/DeployError."""
    teamfile = find_team_file(teamfile)
    try:
        scenario, sections = load_team_file(teamfile)
    except ScenarioError as e:  # every process reads the file: chaos lives inside `services`
        if "\n  chaos: " in str(e):
            raise ScenarioError(f"{e}\n  (scripted chaos goes in each service's entry: "
                                "services.<name>.chaos)") from None
        raise
    check_targets_fit(scenario, teamfile)
    robots = tuple(r.id for r in scenario.robots)
    runtime = runtime_spec(sections, teamfile)  # fail here once, not in every child
    dep = parse_deploy(sections, robots, teamfile, scenario.mission.steps, runtime.clock)
    endpoint = dep.world_endpoint if port is None else with_port(dep.world_endpoint, port)
    out = Path(out_dir) if out_dir is not None else Path("runs") / f"{scenario.name}-seed{seed}"
    routers = None
    if dep.routers:  # router1 where the world would listen; the others on free ports
        routers = {r: endpoint if k == 0 else with_port(endpoint, 0)
                   for k, r in enumerate(dep.routers)}
    return Plan(teamfile, scenario.name, robots, scenario.map.size[0], scenario.map.cell, seed,
                endpoint, out, dep.services, ran=scenario.model_dump_json(indent=1),
                routers=routers, router_of=dep.router_of)


CommandFor = Callable[[Plan, str, bool], list[str]]


def default_command(plan: Plan, name: str, rejoin: bool) -> list[str]:
    """`miucb world` / `miucb agent` via this interpreter (no PATH lookup), plus `command`.
    A restarted world resumes from its ledger; a restarted robot rejoins. The world's
    `--events` comes after `command`, so it is always the file the launcher follows.
    Routed: `miucb router` for each router (linked to the routers before it, so every router
    to every other), and the world and the robots are clients of their routers."""
    base = [sys.executable, "-m", "deploy.cli"]
    extra = plan.services[name].command
    insecure = ["--insecure"] if plan.insecure else []  # the key itself never goes in argv
    routers = plan.routers or {}
    if name in routers:
        before = list(routers)[:list(routers).index(name)]
        return [*base, "router", plan.teamfile, "--name", name, "--listen", routers[name],
                *(a for r in before for a in ("--connect", routers[r])), *insecure]
    if routers:
        where = ["--mode", "client", *(a for e in plan.connect_for(name) for a in ("--connect", e))]
    else:
        where = (["--listen", plan.endpoint] if name == WORLD else ["--connect", plan.endpoint])
    if name == WORLD:
        return [*base, "world", plan.teamfile, "--seed", str(plan.seed), *where,
                "--results", str(plan.out_dir / "results.json"),
                "--ledger", str(plan.ledger_path), *extra, "--events", str(plan.events_path),
                *insecure, *(["--resume"] if rejoin else [])]
    return [*base, "agent", plan.teamfile, "--robot", name, "--seed", str(plan.seed),
            *where, *extra, *insecure, *(["--rejoin"] if rejoin else [])]


def describe_status(code: int) -> str:
    """A Popen return code in words: 'status 1' or 'signal SIGKILL'."""
    if code < 0:
        try:
            return f"signal {signal.Signals(-code).name}"
        except ValueError:
            return f"signal {-code}"
    return f"status {code}"


def verdict(world_status: int | None, results: dict | None, results_path: Path,
            notes: Sequence[str] = ()) -> tuple[int, str]:
    """Exit code and one-line reason: 0 only if the world exited 0 and says it completed."""
    if world_status is None:
        why = "the world never finished"
    elif world_status != 0:
        why = f"world exited with {describe_status(world_status)}"
    elif results is None:
        why = f"the world wrote no readable results to {results_path}"
    elif results.get("completed") is not True:
        why = "mission not completed"
    else:
        return 0, ""
    return 1, "; ".join([why, *notes])


def read_results(path: Path) -> dict | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


@dataclass(frozen=True)
class Cue:
    """A chaos event in the run's schedule: fires once the world has reported `step` done."""

    step: int
    service: str
    event: ChaosEvent


def chaos_schedule(services: Mapping[str, ServiceSpec]) -> list[Cue]:
    """Every service's chaos in firing order: by step, then the services' start order, then
    as listed."""
    cues = [(ev.at_step, k, i, Cue(ev.at_step, name, ev))
            for k, (name, spec) in enumerate(services.items())
            for i, ev in enumerate(spec.chaos)]
    return [c for *_, c in sorted(cues, key=lambda x: x[:3])]


__all__ = [
    "Cue", "chaos_schedule", "with_port", "Plan", "make_plan", "CommandFor", "default_command",
    "describe_status", "verdict", "read_results",
]
