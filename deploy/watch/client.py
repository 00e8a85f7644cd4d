"""The Zenoh client session of every tool that attaches to a running mission from outside
(`miucb monitor`, `miucb record`, `miucb fault`, the partition figure's watcher).

Client mode, listening nowhere, connected to the given endpoints: such a tool never joins the
team's mesh. A routed team's endpoint (in the registry, and the team file's
`zenoh.world_endpoint`) is its first router's, so the same client attaches there. Zenoh
refuses to open a client session while no endpoint answers, so the session is retried until
the mission is up. Use the bus it returns in a ``with`` block, as Zenoh's own
examples do with ``zenoh.open``: a session left open at exit hangs the process
(docs/architecture.md, "Zenoh"). `miucb up` never calls this: the launcher opens no session.
Where to attach (`attach_target`) is the same for every such tool too.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from deploy.teamfile import DEFAULT_ENDPOINT, find_team_file, load_team, world_endpoint

if TYPE_CHECKING:
    from miucb_world.kernel.zenoh_bus import ZenohBus

RETRY = 0.5  # seconds between two tries to open the session

Verify = Callable[[str, bytes, "bytes | None"], "str | None"]
"""verify(key, payload, attachment) with the mission's keys: None for a genuine signed message, else
why not (`miucb_world.kernel.security.monitor_verifier`)."""


class Unreachable(Exception):
    """No session opened before the deadline, or a stop came first; `error` is Zenoh's last
    refusal (the caller words it)."""

    def __init__(self, error: Exception):
        super().__init__(str(error))
        self.error = error


def open_client(endpoints: Sequence[str], *, deadline: float | None = None,
                stop: threading.Event | None = None, retry: float = RETRY,
                waiting: Callable[[Exception], None] | None = None) -> ZenohBus:
    """A client-mode ZenohBus connected to one of `endpoints`, tried every `retry` seconds
    until it opens, the `time.monotonic()` `deadline` passes (None: no deadline) or `stop` is
    set; then Unreachable. `waiting(error)` is called once, at the first refusal. With
    $MIUCB_TLS_CA, $MIUCB_TLS_CERT and $MIUCB_TLS_KEY (a tool's `--keys DIR --as IDENTITY`)
    the session is TLS with that certificate (a `runtime.tls` mission's endpoints are `tls/`).
    Once open, the session reconnects by itself within `zenoh_bus.RECONNECT`'s period when its
    endpoint returns."""
    import zenoh

    from miucb_world.kernel.pki import TlsFiles, apply_tls
    from miucb_world.kernel.zenoh_bus import ZenohBus, zenoh_config

    tls = TlsFiles.from_env()  # runtime.tls: an operator's certificate ($MIUCB_TLS_*)
    while True:
        config = zenoh_config(mode="client", listen=[], connect=list(endpoints))
        if tls is not None:
            apply_tls(config, tls)
        try:
            return ZenohBus(config)
        except zenoh.ZError as e:
            if waiting is not None:
                waiting(e)
                waiting = None
            remaining = None if deadline is None else deadline - time.monotonic()
            stopped = stop is not None and stop.is_set()
            if stopped or (remaining is not None and remaining <= 0):
                raise Unreachable(e) from None
            pause = retry if remaining is None else min(retry, remaining)
            if stop is not None and stop.wait(pause):
                raise Unreachable(e) from None
            if stop is None:
                time.sleep(pause)


@dataclass(frozen=True)
class Target:
    """Where a tool attaches, the mission it watches and its robots (None: not known)."""

    endpoints: list[str]
    mission: str | None
    robots: list[str] | None
    keys_dir: str | None = None  # the running `up`'s keys directory, when it was found
    grid: tuple[int, float] | None = None  # the team file's map: width in cells, cell size (m)
    team_file: str | None = None  # the team file given, else the one the running `up` runs


def attach_target(team: str | None, connect: list[str] | None, mission: str | None,
                  run: str | None = None) -> Target:
    """Where to attach: `--connect` endpoints; else the running `miucb up` whose output
    directory is `run` (`--run DIR`), or where a running `up` of the mission announced itself
    (`deploy/running.py`: its endpoint, whatever `--port` it was given, and its keys
    directory); else the team file's `zenoh.world_endpoint`, else the default. The mission
    from `--mission`, else the team's scenario name, else the run's, else none (all missions).
    A bad team file exits 2, as for every command; a `run` with no running `up` raises
    NotRunning, one of another mission than the one given OtherMission."""
    from deploy.running import OtherMission, Running, find, find_run

    robots = team_file = None
    endpoints = list(connect or [])
    team_endpoint = None
    grid = None
    if team:
        scenario, deploy, _ = load_team(team)  # a bad one exits 2
        team_file = find_team_file(team)
        mission = mission or scenario.name
        robots = [r.id for r in scenario.robots]
        team_endpoint = world_endpoint(deploy)
        grid = (scenario.map.size[0], scenario.map.cell)
    up: Running | None = None
    if run:
        up = find_run(run)
        if mission and up.mission != mission:
            raise OtherMission(f"{run}: its 'miucb up' runs mission {up.mission!r}, not "
                               f"{mission!r}")
        mission = up.mission
        robots = robots or up.robots
    elif not endpoints and mission:
        up = find(mission)
    keys_dir = None
    if up is not None:
        keys_dir = up.keys_dir
        endpoints = endpoints or [up.endpoint]
        team_file = team_file or up.team_file
    if not endpoints and team_endpoint:
        endpoints = [team_endpoint]
    return Target(endpoints or [DEFAULT_ENDPOINT], mission, robots, keys_dir, grid, team_file)


def mission_keyexpr(mission: str | None) -> str:
    """The key expression of one mission's traffic, or of every mission's."""
    return f"miucb/{mission}/**" if mission else "miucb/**"


__all__ = ["RETRY", "Target", "Unreachable", "Verify", "attach_target", "mission_keyexpr",
           "open_client"]
