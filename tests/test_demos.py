"""The demonstration environments (`demo-station`, `demo-airbase`): map_server maps drawn by a
committed script, shipped with the team files and loaded by name from anywhere; a short
lockstep mission of each as processes (`miucb up`) is the one `miucb simulate` plays."""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import tomllib

import pytest

from deploy.simulate import simulate
from deploy.teamfile import find_team_file, load_team, shipped_team
from miucb_world.kernel.geometry import GridMap
from miucb_world.kernel.map_image import image_to_grid, read_map_yaml
from miucb_world.kernel.scenario import load_scenario

from .conftest import ROOT, TEAMS
from .procs import cli, write_team

DEMOS = ["demo-station", "demo-airbase"]
MAPS = TEAMS / "maps"
# a few steps on a small budget: the processes and the simulation must still agree on all of it
SHORT = dict(mission={"steps": 3}, planner={"iterations": 60, "rounds": 2})


def make_maps():
    spec = importlib.util.spec_from_file_location("make_maps", MAPS / "make_maps.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_committed_maps_are_what_the_script_draws():
    drawn = make_maps().files()
    assert sorted(drawn) == sorted(p.name for p in MAPS.iterdir() if p.suffix != ".py")
    for name, data in drawn.items():
        assert (MAPS / name).read_bytes() == data, f"{name}: run deploy/teams/maps/make_maps.py"


def test_the_maps_ship_in_the_package():
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())
    globs = data["tool"]["setuptools"]["package-data"]["deploy"]
    shipped = {p.relative_to(ROOT / "deploy") for g in globs for p in (ROOT / "deploy").glob(g)}
    for demo in DEMOS:
        meta = read_map_yaml(MAPS / f"{demo}.yaml")
        assert {f"teams/{demo}.yaml", f"teams/maps/{demo}.yaml",
                f"teams/maps/{meta.image}"} <= {str(p) for p in shipped}


@pytest.mark.parametrize("demo", DEMOS)
def test_a_demo_loads_by_name_from_any_directory(demo, tmp_path, monkeypatch):
    """By name, the shipped file, whose relative map.image is found beside it, not in the
    working directory; the grid is the image's, 2 m cells of 4 x 4 pixels."""
    monkeypatch.chdir(tmp_path)
    assert find_team_file(demo) == shipped_team(demo)
    scenario, _, runtime = load_team(demo)
    assert scenario.map.size == (30, 30) and scenario.map.cell == 2.0
    assert runtime.clock == "lockstep"
    robots = {r.id: (r.is_scout, r.is_task) for r in scenario.robots}
    assert robots == {"red": (True, True), "orange": (True, True), "green": (False, True),
                      "cyan": (False, True)}
    meta = read_map_yaml(MAPS / f"{demo}.yaml")
    pixels = getattr(make_maps(), demo.removeprefix("demo-"))()
    assert (GridMap(scenario.map).blocked == image_to_grid(pixels, meta, 2.0)).all()


def test_the_station_has_its_parking_lot_clutter_and_open_rails():
    blocked = GridMap(load_scenario(TEAMS / "demo-station.yaml").map).blocked
    lot = blocked[19:29, 6:18]  # the parking lot's cells (x 12-36 m, y 38-58 m)
    assert 0.2 < lot.mean() < 0.6  # cars, and room between them
    assert not blocked[1:5].any()  # the rails are free ground (light grey in the image)
    assert blocked[5, 2:12].all()  # a platform canopy


def test_the_airbase_hides_its_alleys_and_loses_two_confirmations_by_two_drones():
    sc = load_scenario(TEAMS / "demo-airbase.yaml")
    blocked = GridMap(sc.map).blocked
    assert all(s.line_of_sight for s in sc.sensors.values())
    for i, j in sc.targets.cells:  # every target free, two of them between hangars
        assert not blocked[j, i]
    assert blocked[7, 5] and blocked[7, 8]  # (6, 7): the first alley of the first row
    events = sc.perception.unreported.events
    assert len(events) == 2 and sc.perception.unreported.probability == 0
    assert {tuple(e.cell) for e in events} == {(6, 7), (28, 7)}
    assert events[0].robot == "red" and events[1].robot is None  # red works the west


def write_demo(tmp_path, demo: str, **sections):
    """A copy of the demo with its maps beside it, as a user copies one to change it."""
    shutil.copytree(MAPS, tmp_path / "maps", ignore=shutil.ignore_patterns("*.py"))
    return write_team(tmp_path, TEAMS / f"{demo}.yaml", **sections)


# The airbase's short run gets a fifth target at red's start, its look at step 0 lost (an
# event of the demo's own kind): the processes must lose and report it as the simulation does.
SHORT_LOSS = dict(
    targets={"cells": [[6, 7], [28, 7], [9, 15], [12, 22], [2, 3]]},
    perception={"unreported": {"events": [{"robot": "red", "cell": [6, 7], "to_step": 12},
                                          {"cell": [28, 7], "to_step": 18},
                                          {"robot": "red", "cell": [2, 3], "to_step": 1}]}})


@pytest.mark.processes
@pytest.mark.parametrize("demo", DEMOS)
def test_a_short_lockstep_run_as_processes_equals_simulate(demo, tmp_path):
    more = SHORT_LOSS if demo == "demo-airbase" else {}
    team = write_demo(tmp_path, demo, **SHORT, **more)
    sim = json.loads(json.dumps(simulate(load_scenario(team), 1).to_json()))
    out = tmp_path / "out"
    p = subprocess.run(cli("up", str(team), "--port", "0", "--out", str(out)),
                       capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert p.returncode == 0, p.stdout + p.stderr
    res = json.loads((out / "results.json").read_text())
    drop = {"wall_seconds"}
    assert {k: v for k, v in res.items() if k not in drop} == {
        k: v for k, v in sim.items() if k not in drop}
    assert res["steps"] == 3 and len(res["history"]) == 3
    if demo == "demo-airbase":
        assert res["unreported"] and res["unreported"][0]["robot"] == "red"
