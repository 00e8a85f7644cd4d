"""Bad team files are refused with a one-line reason naming the file and the field, exit 2, no
traceback, and in bounded work: through the real command line (`miucb simulate`, `miucb up`),
and as a property over generated files (every file either loads, and then builds a world, or
is a ScenarioError)."""

from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from miucb_world.kernel.scenario import MAX_TEAM_FILE_BYTES, ScenarioError, load_team_file
from miucb_world.world import World, check_targets_fit

from .conftest import TEAMS

PAPER = yaml.safe_load((TEAMS / "paper-two-robots.yaml").read_text())


def paper(**change) -> str:
    """The paper team file as YAML text, with `change` applied (dotted paths)."""
    data = copy.deepcopy(PAPER)
    for path, value in change.items():
        *head, last = path.split("__")
        d = data
        for k in head:
            d = d[int(k)] if isinstance(d, list) else d[k]
        if isinstance(d, list):
            d[int(last)] = value
        else:
            d[last] = value
    return yaml.safe_dump(data)


def laughs(levels: int = 9, width: int = 9) -> str:
    """A 'billion laughs' file: each alias list repeats the one before `width` times."""
    lines = ['a0: &a0 ["lol"]']
    for k in range(1, levels + 1):
        lines.append(f"a{k}: &a{k} [" + ", ".join([f"*a{k - 1}"] * width) + "]")
    return "\n".join(lines) + "\n"


CASES = {
    # name: (file bytes, what the one-line error must say)
    "binary": (bytes(range(256)) * 4, "not UTF-8 text"),
    "nested brackets": (("[" * 20_000 + "]" * 20_000).encode(), "nested deeper than"),
    "billion laughs": (laughs().encode(), "values; a team file is much smaller"),
    "too large": (b"# " + b"x" * (MAX_TEAM_FILE_BYTES + 10) + b"\n", "a team file is at most"),
    "a million targets": (paper(targets={"count": 1_000_000}).encode(), "targets.count"),
    "start in an obstacle": (paper(robots__0__start=[14.0, 10.0]).encode(),
                             "robots.0.start"),
    "a huge step": (paper(robots__1__step=1e9).encode(), "robots.1.step"),
    "a billion rollouts": (paper(planner__iterations=10**9).encode(), "planner.iterations"),
    "5000 robots": (paper(robots=[{"id": f"r{k}", "roles": ["task"], "start": [1.0, 1.0]}
                                  for k in range(5000)]).encode(), "robots"),
}


@pytest.mark.processes
@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_team_file_is_one_line_exit_2(tmp_path, case):
    body, says = CASES[case]
    team = tmp_path / "team.yaml"
    team.write_bytes(body)
    p = subprocess.run([sys.executable, "-m", "deploy.cli", "simulate", str(team)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    assert "Traceback" not in p.stderr and p.stdout == ""
    assert str(team) in p.stderr and says in p.stderr, p.stderr[-2000:]
    assert len(p.stderr) < 2000  # a message, not a dump of the file


@pytest.mark.processes
def test_up_refuses_targets_that_do_not_fit_before_starting_anything(tmp_path):
    team = tmp_path / "team.yaml"
    team.write_text(paper(targets={"count": 1_000_000}))
    p = subprocess.run([sys.executable, "-m", "deploy.cli", "up", str(team), "--port", "0",
                        "--out", str(tmp_path / "out")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stdout + p.stderr
    assert "targets.count" in p.stderr and "Traceback" not in p.stderr
    assert "started" not in p.stdout  # no process was started


@pytest.mark.processes
def test_keys_new_on_an_existing_directory_says_force(tmp_path):
    key = tmp_path / "keys"
    cmd = [sys.executable, "-m", "deploy.cli", "keys", "new", "-o", str(key), "--robots", "a,b"]
    assert subprocess.run(cmd, capture_output=True, timeout=60).returncode == 0
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert p.returncode != 0 and "--force" in p.stderr, p.stderr


# ---- generated team files -------------------------------------------------------------------

LEAVES = (st.none() | st.booleans() | st.integers(-10**12, 10**12)
          | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8)
          | st.lists(st.integers(-50, 50), max_size=4))


def _paths(d, prefix=()):
    if isinstance(d, dict):
        for k, v in d.items():
            yield prefix + (k,)
            yield from _paths(v, prefix + (k,))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            yield prefix + (i,)
            yield from _paths(v, prefix + (i,))


PATHS = list(_paths(PAPER))


@pytest.mark.slow
@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
@given(edits=st.lists(st.tuples(st.sampled_from(PATHS), LEAVES), min_size=1, max_size=4))
def test_generated_team_files_load_or_are_refused(tmp_path_factory, edits):
    data = copy.deepcopy(PAPER)
    for path, value in edits:
        d = data
        try:
            for k in path[:-1]:
                d = d[k]
            d[path[-1]] = value
        except (KeyError, IndexError, TypeError):
            continue  # an earlier edit replaced a parent of this path
    f = Path(tmp_path_factory.mktemp("gen")) / "team.yaml"
    f.write_text(yaml.safe_dump(data))
    try:
        sc, _ = load_team_file(f)
        check_targets_fit(sc, str(f))
    except ScenarioError as e:
        assert str(f) in str(e)
        return
    World(sc, 1)  # what loads can be played
