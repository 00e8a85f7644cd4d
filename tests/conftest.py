"""Shared fixtures: small scenarios built in code, and the shipped team files."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from deploy.running import RUN_DIR_ENV
from miucb_world.kernel.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parent.parent
TEAMS = ROOT / "deploy" / "teams"


# the compiled kernels a mission's processes load: the planner's for a scout-and-task and a
# task-only robot, and the world's numerics
WARM = ("from miucb_world.kernel import numerics; numerics.warm_up(); "
        "from miucb_agent.core import warm_up; "
        "from miucb_world.kernel.scenario import load_scenario; "
        "sc = load_scenario('deploy/teams/paper-composition-faithful.yaml'); "
        "[warm_up(sc, r) for r in ('r1', 'r3')]")


def pytest_configure(config):
    """Fill numba's cache once, before the workers start: else, on a fresh clone, the workers
    and the first processes the tests start all compile the same kernels at once (about 25 s
    of a core each). On a filled cache this takes a few seconds."""
    if hasattr(config, "workerinput"):  # an xdist worker: the controller has done it
        return
    done = subprocess.run([sys.executable, "-c", WARM], cwd=ROOT, capture_output=True,
                          text=True, timeout=900)
    if done.returncode != 0:  # the tests will say what is wrong; this only saves time
        print(f"conftest: filling numba's cache failed:\n{done.stderr[-2000:]}",
              file=sys.stderr)


@pytest.fixture(autouse=True, scope="session")
def _private_run_dir(tmp_path_factory):
    """Every `miucb up` the tests start announces itself in the session's own directory, not
    in the user's (deploy/running.py); the processes they start inherit it."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(RUN_DIR_ENV, str(tmp_path_factory.mktemp("run")))
        yield


@pytest.fixture(scope="session")
def watched_mission(tmp_path_factory):
    """One short mission of processes with its watchers, for the tests that check one side of
    it each (tests/shared_mission.py): run at the first of them, once (the four are in the
    xdist_group "watched-mission", so one worker runs them all; a session fixture runs once per
    worker that needs it)."""
    from .shared_mission import run_watched_mission

    return run_watched_mission(tmp_path_factory.mktemp("watched-mission"))


def small_scenario(**over) -> Scenario:
    """A 20x20 map, a scout-and-task robot and a task-only robot, a short mission."""
    data = {
        "name": "small",
        "map": {"size": [20, 20], "cell": 1.0, "obstacles": [[8, 8, 12, 12]]},
        "targets": {"count": 3},
        "prior": 0.05,
        "sensors": {
            "lr": {"kind": "scout", "range": 6.0, "visibility": [[0, 0.9], [6, 0.4]],
                   "p_detect": 0.9, "p_false": 0.05},
            "cam": {"kind": "task", "radius": 1.5},
        },
        "robots": [
            {"id": "red", "roles": ["scout", "task"], "start": [2.5, 2.5]},
            {"id": "green", "roles": ["task"], "start": [5.5, 2.5]},
        ],
        "mission": {"steps": 6},
        "planner": {"horizon": 4, "iterations": 200, "rounds": 2},
    }
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(data.get(k), dict):
            data[k] = {**data[k], **v}
        else:
            data[k] = v
    return Scenario.model_validate(data)


@pytest.fixture
def small() -> Scenario:
    return small_scenario()


@pytest.fixture
def paper_two() -> Scenario:
    return load_scenario(TEAMS / "paper-two-robots.yaml")
