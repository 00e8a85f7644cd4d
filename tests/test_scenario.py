"""Team files: the shipped ones load; bad ones fail with the file, the field and the reason."""

from __future__ import annotations

import subprocess
import sys

import pytest
import yaml

from miucb_world.kernel.geometry import GridMap
from miucb_world.kernel.scenario import (
    ScenarioError,
    load_scenario,
    load_team_file,
    parse_scenario,
)

from .conftest import TEAMS


@pytest.mark.parametrize("path", sorted(TEAMS.glob("*.yaml")), ids=lambda p: p.name)
def test_shipped_team_files_load(path):
    sc = load_scenario(path)
    assert sc.robots and sc.mission.steps > 0


def test_paper_two_robot_file_is_the_papers_team(paper_two):
    roles = {r.id: set(r.roles) for r in paper_two.robots}
    assert roles == {"red": {"scout", "task"}, "green": {"task"}}
    assert paper_two.targets.count == 3
    assert all(r.step == 2.5 for r in paper_two.robots)


def write(tmp_path, data) -> str:
    p = tmp_path / "team.yaml"
    p.write_text(yaml.safe_dump(data) if not isinstance(data, str) else data)
    return str(p)


def base(paper_path=TEAMS / "paper-two-robots.yaml") -> dict:
    return yaml.safe_load(paper_path.read_text())


@pytest.mark.parametrize("mutate, field, reason", [
    (lambda d: d["mission"].update(delta=2.0), "mission.delta", "less than or equal to 1"),
    (lambda d: d["robots"][0].update(start=[99, 1]), "(top level)", "outside the map"),
    (lambda d: d["map"].update(obstacles=[[5, 5, 50, 6]]), "map", "obstacle"),
    (lambda d: d["sensors"]["longrange"].update(p_detect=0.01), "sensors.longrange",
     "p_detect must exceed p_false"),
    (lambda d: d["robots"][1].update(roles=["scout"], scout_sensor="camera"), "(top level)",
     "needs a scout sensor"),
    (lambda d: d.update(colour="red"), "colour", "Extra inputs"),
    (lambda d: d["targets"].update(cells=[[1, 1]]), "targets", "exactly one"),
    (lambda d: d["robots"].append(dict(d["robots"][0])), "(top level)", "unique"),
    (lambda d: d["targets"].update(count=None, cells=[[6, 5]]), "(top level)",
     "target cell [6, 5] is inside an obstacle"),  # the first building is [6, 4, 8, 10]
])
def test_bad_team_file_names_file_field_and_reason(tmp_path, mutate, field, reason):
    data = base()
    mutate(data)
    path = write(tmp_path, data)
    with pytest.raises(ScenarioError) as e:
        load_scenario(path)
    msg = str(e.value)
    assert path in msg and field in msg and reason in msg, msg


def test_unreadable_and_malformed_files(tmp_path):
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "missing.yaml")
    with pytest.raises(ScenarioError, match="not valid YAML"):
        load_scenario(write(tmp_path, "map: [unclosed\n"))
    with pytest.raises(ScenarioError, match="mapping"):
        load_scenario(write(tmp_path, "- a list\n"))


@pytest.mark.processes
def test_cli_reports_bad_file_without_traceback(tmp_path):
    data = base()
    data["mission"]["steps"] = -3
    path = write(tmp_path, data)
    out = subprocess.run([sys.executable, "-m", "deploy.cli", "simulate", path],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "mission.steps" in out.stderr and "Traceback" not in out.stderr


def test_deploy_sections_are_kept_apart(tmp_path):
    data = base()
    data["services"] = {"world": {}}
    sc, deploy = load_team_file(write(tmp_path, data))
    assert deploy == {"services": {"world": {}}} and sc.name == "paper-two-robots"


def test_ascii_map(tmp_path):
    data = base()
    data["map"] = {"size": [4, 3], "cell": 1.0, "ascii": "#...\n....\n...#\n"}
    data["robots"][0]["start"] = [1.5, 1.5]
    data["robots"][1]["start"] = [2.5, 1.5]
    data["targets"] = {"cells": [[2, 2]]}
    from miucb_world.kernel.geometry import GridMap
    g = GridMap(load_scenario(write(tmp_path, data)).map)
    assert g.blocked[2, 0] and g.blocked[0, 3] and g.blocked.sum() == 2


@pytest.mark.parametrize("robots", [2, 32])
def test_scale_bench_teams_are_valid_team_files(robots):
    # `miucb bench --scale` runs these through `miucb up`: every robot starts on a free cell
    from deploy.bench.scale import scale_team

    sc = parse_scenario(scale_team(robots, steps=30, iterations=500), "<scale team>")
    assert len(sc.robots) == robots and sc.mission.steps == 30 and sc.planner.iterations == 500
    grid = GridMap(sc.map)
    assert all(not grid.blocked_flat[grid.cell_of(tuple(r.start))] for r in sc.robots)
    assert sum("scout" in r.roles for r in sc.robots) == robots // 2
