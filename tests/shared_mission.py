"""One short signed mission of processes (as `miucb up` makes it), watched from before its
start by `miucb record`, `miucb monitor --json`, `miucb monitor --table` and zenoh-cli's `zenoh
subscribe --decoder miucb`, run once per test session and shared by the tests that each check
one side of it (the `watched_mission` fixture of tests/conftest.py): the processes against
`simulate` and the ledger (test_runtime.py), the monitors and the recording (test_monitor.py),
the recording's Foxglove channels (test_foxglove.py), zenoh-cli's lines (test_zenoh_cli.py).
Starting a team costs seconds (each agent loads the planner's compiled kernel); the watchers
change nothing of the mission (test_monitor.py checks that too).

A run that fails does not raise here: each test calls `check()` first, so every one of them
fails with the run's error and its processes' logs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from miucb_world.kernel.keys import new_keys, write_key_dir

from .conftest import ROOT, TEAMS
from .procs import Team, cli, stop_all, wait_for, write_team

MISSION = "paper-two-robots"
ROBOTS = ["red", "green"]
SEED = 1
# a short mission in which green confirms two targets and red none (targets next to their
# starts): each robot's own confirmations differ from the team's total
SHORT = dict(mission={"steps": 8}, planner={"iterations": 300, "rounds": 2},
             targets={"count": None, "cells": [[1, 1], [4, 2], [18, 18]]})
WATCHERS = ("record", "monitor", "table", "zenoh")
GROUP = "zenoh_cli.codecs.decoders"  # zenoh-cli's entry-point group of decoders


def spawn(args: list[str], base: Path) -> subprocess.Popen:
    with open(base.with_suffix(".out"), "wb") as o, open(base.with_suffix(".err"), "wb") as e:
        return subprocess.Popen(args, stdout=o, stderr=e, start_new_session=True)


def text(path: Path) -> str:
    return path.read_text() if path.exists() else ""


def declared_decoders() -> dict[str, str]:
    """pyproject.toml's entry points in zenoh-cli's decoder group."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return project["entry-points"][GROUP]


def entry_points_dir(tmp_path: Path) -> Path:
    """A directory that, on PYTHONPATH, makes pyproject.toml's decoder entry points visible as an
    installed distribution's: the way CI's `pip install -e .[dev]` makes them visible, without
    touching the environment's own install (whose metadata may predate the entry point)."""
    top = tmp_path / "entry_points"
    info = top / "miucb_zenoh_cli_decoder-0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: miucb-zenoh-cli-decoder\n"
                                   "Version: 0\n")
    lines = [f"{name} = {value}" for name, value in declared_decoders().items()]
    (info / "entry_points.txt").write_text("\n".join([f"[{GROUP}]", *lines, ""]))
    return top


@dataclass
class WatchedMission:
    """The run's files, its processes' exit codes (None: did not end in time) and what went
    wrong, if anything."""

    team: Path
    team_run: Team  # the world's and agents' logs, results and ledger
    mcap: Path  # `miucb record`'s file
    bases: dict[str, Path]  # each watcher's BASE.out and BASE.err
    codes: dict[str, int] | None = None  # the world's and agents'
    # each watcher's exit code: the monitors' and the recorder's when they ended by themselves
    # after the mission, zenoh-cli's after a SIGINT then; None: did not end within 60 s (20 s)
    watchers: dict[str, int | None] = field(default_factory=dict)
    error: str = ""
    seed: int = SEED

    def out(self, watcher: str) -> str:
        return text(self.bases[watcher].with_suffix(".out"))

    def err(self, watcher: str) -> str:
        return text(self.bases[watcher].with_suffix(".err"))

    def logs(self) -> dict[str, str]:
        return {n: self.team_run.log(n) for n in self.team_run.procs}

    def check(self) -> None:
        """The mission ran to its end and every process of it exited 0, else fail with why and
        every log."""
        ok = not self.error and self.codes is not None and all(
            c == 0 for c in self.codes.values())
        assert ok, (self.error, self.codes, self.logs(),
                    {w: self.err(w)[-3000:] for w in WATCHERS})

    @property
    def results(self) -> dict:
        return json.loads(self.team_run.results.read_text())


def run_watched_mission(tmp: Path) -> WatchedMission:
    """Start the monitors and the recorder, then the world, then zenoh-cli once the world
    listens; the agents once the recorder has subscribed and zenoh-cli has printed the world's
    waiting clock (both see the whole mission); wait for all of them to end by themselves, and
    stop zenoh-cli with a Ctrl-C (SIGINT)."""
    team = write_team(tmp, TEAMS / "paper-two-robots.yaml", **SHORT)
    keys = write_key_dir(tmp / "keys", new_keys(ROBOTS))
    t = Team(team, tmp, SEED, ROBOTS, keys=keys)
    run = WatchedMission(team, t, tmp / "m.mcap", {w: tmp / w for w in WATCHERS})
    zenoh_env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(entry_points_dir(tmp)), str(ROOT), os.environ.get("PYTHONPATH", "")])}
    procs: dict[str, subprocess.Popen] = {}
    try:
        with t:
            procs["record"] = spawn(cli("record", "-o", str(run.mcap), "--team", str(team),
                                        "--connect", t.endpoint), run.bases["record"])
            procs["monitor"] = spawn(cli("monitor", "--json", "--mission", MISSION, "--connect",
                                         t.endpoint), run.bases["monitor"])
            procs["table"] = spawn(cli("monitor", "--table", "--team", str(team), "--connect",
                                       t.endpoint), run.bases["table"])
            t.start_world()  # it waits for the robots
            wait_for(lambda: "world up" in t.log("world"), 30, "the world to listen")
            # the `zenoh` command's own main (zenoh_cli.main), on this interpreter
            with open(run.bases["zenoh"].with_suffix(".out"), "wb") as o, \
                    open(run.bases["zenoh"].with_suffix(".err"), "wb") as e:
                procs["zenoh"] = subprocess.Popen(
                    [sys.executable, "-m", "zenoh_cli", "--mode", "client", "--connect",
                     t.endpoint, "subscribe", "-k", "miucb/**", "--decoder", "miucb"],
                    stdout=o, stderr=e, env=zenoh_env, start_new_session=True)
            wait_for(lambda: "recording" in run.err("record"), 30, "the recorder")
            # the world repeats its waiting clock: once one is printed, zenoh-cli is subscribed
            wait_for(lambda: '"kind":"Clock"' in run.out("zenoh"), 30,
                     "zenoh-cli to print the clock")
            for r in ROBOTS:
                t.start_agent(r)
            run.codes = t.wait_all(timeout=180)  # a bound against a hang, not a speed test
            # a bound against a hang: they stop a moment after the end, not at 60 s
            for name in ("record", "monitor", "table"):
                try:
                    run.watchers[name] = procs[name].wait(timeout=60)
                except subprocess.TimeoutExpired:
                    run.watchers[name] = None
            # Ctrl-C once the mission is over. zenoh-cli then usually exits 0, but in two
            # fresh-clone CI runs it did not exit within 20 s (once with samples still
            # arriving, once after the mission): it hangs in closing its session, which is
            # zenoh-cli's own shutdown, not the decoder's, so the tests do not assert it; a
            # hang is recorded as None and ended by stop_all.
            procs["zenoh"].send_signal(signal.SIGINT)
            try:
                run.watchers["zenoh"] = procs["zenoh"].wait(timeout=20)
            except subprocess.TimeoutExpired:
                run.watchers["zenoh"] = None
    except Exception as e:  # noqa: BLE001 (said by every test that uses the run)
        run.error = f"{type(e).__name__}: {e}"
    finally:
        stop_all(procs.values())
    return run
