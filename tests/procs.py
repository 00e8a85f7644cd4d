"""Start a mission's processes for a test: the world server and one agent per robot, over Zenoh
on a free loopback port. Every process is ended by its PID when the block exits, pass or fail.

`topology="routed"`: `routers` Zenoh routers (`miucb router`, each linked to the ones before it)
start with the world, before it; the world and the agents are their clients (agent i of router
i mod `routers`, the world of the first) and `endpoint` is the first router's, where the tests'
watchers and `miucb fault` attach, as they attach to the world of a mesh."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from deploy.running import pid_alive
from deploy.watch.digests import BeliefDigests  # noqa: F401 (the tests' watcher of states)
from miucb_world.kernel.zenoh_bus import free_port


def write_team(tmp_path: Path, base: Path, **sections) -> Path:
    """A copy of team file `base` with some sections' fields replaced."""
    data = yaml.safe_load(base.read_text())
    for k, v in sections.items():
        data[k] = {**data.get(k, {}), **v} if isinstance(v, dict) else v
    p = tmp_path / f"{data['name']}.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "deploy.cli", *args]


# the tests parametrized on the team's Zenoh topology (the routed runs marked `routed`)
TOPOLOGIES = ("mesh", pytest.param("routed", marks=pytest.mark.routed))


class Team:
    def __init__(self, team: Path, out: Path, seed: int, robots: list[str], extra=(),
                 env: dict[str, str] | None = None, topology: str = "mesh", routers: int = 1,
                 keys: Path | None = None):
        self.team, self.out, self.seed, self.robots = team, out, seed, robots
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.topology = topology
        self.routers = ([self.endpoint, *(f"tcp/127.0.0.1:{free_port()}"
                                          for _ in range(routers - 1))]
                        if topology == "routed" else [])
        self.results = out / "results.json"
        self.ledger = out / "ledger.sqlite"
        self.extra = list(extra)
        self.env = env  # extra environment for every process
        self.keys = keys  # a `miucb keys new` directory: each process gets its own key, as `up`
        self.procs: dict[str, subprocess.Popen] = {}
        self.link = False  # runtime.zenoh_auth: also hand out the mission's link key

    def _client_of(self, k: int) -> list[str]:
        """A routed client's arguments: router k first, the others for failover."""
        eps = [self.routers[k], *(e for i, e in enumerate(self.routers) if i != k)]
        return ["--mode", "client", *(a for e in eps for a in ("--connect", e))]

    def start_world(self) -> subprocess.Popen:
        where = ["--listen", self.endpoint]
        if self.routers:
            for k, ep in enumerate(self.routers):  # the routers first (the world waits for one)
                self._spawn(f"router{k + 1}", cli(
                    "router", str(self.team), "--name", f"router{k + 1}", "--listen", ep,
                    *(a for e in self.routers[:k] for a in ("--connect", e))),
                    env=self.key_env(None))
            where = self._client_of(0)
        return self._spawn("world", cli("world", str(self.team), "--seed", str(self.seed),
                                        *where, "--results", str(self.results),
                                        "--ledger", str(self.ledger), *self.extra),
                           env=self.key_env("world"))

    def start_agent(self, robot: str, *more: str) -> subprocess.Popen:
        where = (self._client_of(self.robots.index(robot) % len(self.routers)) if self.routers
                 else ["--connect", self.endpoint])
        return self._spawn(robot, cli("agent", str(self.team), "--robot", robot, "--seed",
                                      str(self.seed), *where, *self.extra, *more),
                           env=self.key_env(f"robot:{robot}"))

    def key_env(self, identity: str | None) -> dict[str, str]:
        """The environment that hands `identity` (None: a router, no private key) its keys."""
        if self.keys is None:
            return {}
        from miucb_world.kernel.keys import ENV_ID_KEY, ENV_LINK_KEY, KeyPaths

        env = KeyPaths.in_dir(self.keys, identity or "world").environment()
        env.pop(ENV_LINK_KEY, None)  # only for runtime.zenoh_auth (`link=True`)
        if identity is None:
            env.pop(ENV_ID_KEY)
        if self.link:
            env[ENV_LINK_KEY] = str(Path(self.keys) / "link.key")
        return env

    def _spawn(self, name: str, cmd: list[str],
               env: dict[str, str] | None = None) -> subprocess.Popen:
        log = open(self.out / f"{name}.log", "ab")  # noqa: SIM115 (closed with the process)
        more = {**(self.env or {}), **(env or {})}
        p = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                             env={**os.environ, **more} if more else None)
        log.close()
        self.procs[name] = p
        return p

    def log(self, name: str) -> str:
        return (self.out / f"{name}.log").read_text()

    def wait_world(self, timeout: float) -> int:
        return self.procs["world"].wait(timeout=timeout)

    def wait_all(self, timeout: float) -> dict[str, int]:
        """Every process's exit status but the routers' (they serve until stopped)."""
        end = time.monotonic() + timeout
        return {n: p.wait(timeout=max(0.1, end - time.monotonic()))
                for n, p in self.procs.items() if not n.startswith("router")}

    def stop(self) -> None:
        """Everything still running, the routers last (so the others close their sessions
        while a router still answers)."""
        procs = list(self.procs.values())
        stop_all([p for n, p in self.procs.items() if not n.startswith("router")])
        stop_all(procs)

    def __enter__(self) -> Team:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def stop_all(procs) -> None:
    """SIGTERM every process group still running, then SIGKILL what is left after 5 s."""
    procs = list(procs)
    for p in procs:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
    end = time.monotonic() + 5
    for p in procs:
        try:
            p.wait(timeout=max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=5)


alive = pid_alive  # running; a zombie counts as gone


def wait_for(pred, timeout: float, what: str) -> None:
    """Poll `pred` until it holds; fail the test naming `what` after `timeout` seconds."""
    end = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.05)
