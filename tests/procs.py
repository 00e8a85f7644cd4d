"""Start a mission's processes for a test: the world server and one agent per robot, over Zenoh
on a free loopback port. Every process is ended by its PID when the block exits, pass or fail."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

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


class Team:
    def __init__(self, team: Path, out: Path, seed: int, robots: list[str], extra=(),
                 env: dict[str, str] | None = None):
        self.team, self.out, self.seed, self.robots = team, out, seed, robots
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.results = out / "results.json"
        self.ledger = out / "ledger.sqlite"
        self.extra = list(extra)
        self.env = env  # extra environment for every process (e.g. MIUCB_KEY_FILE)
        self.procs: dict[str, subprocess.Popen] = {}

    def start_world(self) -> subprocess.Popen:
        return self._spawn("world", cli("world", str(self.team), "--seed", str(self.seed),
                                        "--listen", self.endpoint, "--results", str(self.results),
                                        "--ledger", str(self.ledger), *self.extra))

    def start_agent(self, robot: str, *more: str) -> subprocess.Popen:
        return self._spawn(robot, cli("agent", str(self.team), "--robot", robot, "--seed",
                                      str(self.seed), "--connect", self.endpoint,
                                      *self.extra, *more))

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
        end = time.monotonic() + timeout
        return {n: p.wait(timeout=max(0.1, end - time.monotonic()))
                for n, p in self.procs.items()}

    def stop(self) -> None:
        stop_all(self.procs.values())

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
