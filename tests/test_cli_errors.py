"""`miucb` on bad input: one clear line on stderr starting `miucb`, exit status 2 (1 for a Zenoh
session that cannot open), never a traceback, and nothing run or written before the check."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from deploy import cli
from deploy.launch.plan import default_command, make_plan
from deploy.teamfile import find_team_file, load_team

from .conftest import ROOT, TEAMS
from .test_launch import Env, survivors

TEAM = str(TEAMS / "paper-two-robots.yaml")


def run(argv: list[str]) -> int:
    """cli.main's exit status, whether it returns it or exits with it."""
    try:
        return cli.main(argv)
    except SystemExit as e:
        return e.code


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert err.startswith("miucb"), err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


def run_process(args: list[str], cwd: Path = ROOT, timeout: float = 8.0):
    """`python -m deploy.cli ARGS` as a process; killed by its pid if still running."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
        return proc.returncode, out, err
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGTERM)  # `up` stops its children on SIGTERM
            try:
                proc.wait(timeout=6)
            except subprocess.TimeoutExpired:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5)


# ---------------------------------------------------------------- 1. pytest prints its summary


@pytest.mark.processes
def test_pytest_config_keeps_the_summary_line(tmp_path):
    """The project's addopts plus the README/CI `-q` must still print 'N passed'."""
    # the timeout only guards against a hang: a loaded machine takes tens of seconds
    (tmp_path / "test_one.py").write_text("def test_one():\n    pass\n")
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-c",
                           str(ROOT / "pyproject.toml"), "-p", "no:cacheprovider",
                           str(tmp_path / "test_one.py")],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "1 passed" in proc.stdout, proc.stdout


# ---------------------------------------------------------------- 2. bad arguments


@pytest.mark.parametrize("argv, expected", [
    (["simulate", TEAM, "--seed", "-1"], "--seed: must be >= 0"),
    (["world", TEAM, "--seed", "-1"], "--seed: must be >= 0"),
    (["agent", TEAM, "--robot", "red", "--seed", "-1"], "--seed: must be >= 0"),
    (["up", TEAM, "--seed", "-1"], "--seed: must be >= 0"),
    (["simulate", TEAM, "--seed", "x"], "--seed: not an integer"),
    (["up", TEAM, "--port", "99999"], "--port: must be 0..65535"),
    (["up", TEAM, "--port", "-5"], "--port: must be 0..65535"),
    (["world", TEAM, "--listen", "bogus"], "--listen: expected a Zenoh endpoint"),
    (["world", TEAM, "--connect", "tcp/h:1", "--connect", "bogus"], "--connect: expected"),
    (["agent", TEAM, "--robot", "red", "--listen", "bogus"], "--listen: expected"),
    (["agent", TEAM, "--robot", "red", "--connect", "bogus"], "--connect: expected"),
    (["agent", TEAM, "--robot", "red", "--connect", "tcp/h:70000"], "--connect: expected"),
    (["simulate", TEAM, "--json", "/nonexistent/dir/x.json"], "/nonexistent/dir: no such"),
    (["world", TEAM, "--results", "/nonexistent/dir/r.json"], "/nonexistent/dir: no such"),
    (["bench", "--seconds", "0"], "--seconds: must be a number of seconds > 0"),
    (["bench", "--seconds", "-2"], "--seconds: must be a number of seconds > 0"),
    (["bench", "--quality", "--planner", "alpha=3"], "--planner: alpha: Input should be less"),
    (["bench", "--quality", "--planner", "speed=3"], "--planner: want KEY=VALUE with KEY one of"),
    (["bench", "--quality", "--seeds", "0"], "--seeds: must be >= 1"),
    (["bench", "--quality", "--budgets", "300,x"], "--budgets: want rollout counts like"),
    (["bench", "--quality", "--budgets", "0,300"], "--budgets: rollout counts must be >= 1"),
    (["bench", "--scale", "2,x"], "--scale: want team sizes like 2,4,8"),
    (["bench", "--scale", "0,4"], "--scale: team sizes must be >= 1"),
    (["up", TEAM, "--timeout", "-1"], "--timeout: must be a number of seconds > 0"),
    (["up", TEAM, "--timeout", "0"], "--timeout: must be a number of seconds > 0"),
])
def test_bad_arguments_are_one_line_exit_2(argv, expected, capsys):
    assert run(argv) == 2
    err = one_line_error(capsys)
    assert err.startswith(f"miucb: {argv[0]}: argument "), err
    assert expected in err


def test_bad_json_path_fails_before_the_mission_runs(capsys):
    t0 = time.monotonic()
    assert run(["simulate", TEAM, "--json", "/nonexistent/dir/x.json"]) == 2
    assert time.monotonic() - t0 < 1.0
    assert capsys.readouterr().out == ""  # no step was run


@pytest.mark.processes
def test_bad_seed_in_a_real_process_is_not_a_traceback():
    code, out, err = run_process(["simulate", TEAM, "--seed", "-1"])
    assert code == 2 and out == ""
    assert err == "miucb: simulate: argument --seed: must be >= 0, got -1 " \
                  "(see 'miucb simulate --help')\n"


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc")
def test_up_out_that_cannot_be_created(capsys):
    assert run(["up", TEAM, "--out", "/proc/nope"]) == 2
    err = one_line_error(capsys)
    assert err.startswith("miucb: output directory /proc/nope: cannot create it"), err
    assert "started" not in capsys.readouterr().out


@pytest.mark.processes
def test_world_port_in_use_is_a_clear_error():
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        endpoint = f"tcp/127.0.0.1:{busy.getsockname()[1]}"
        code, _, err = run_process(["world", TEAM, "--listen", endpoint])
    assert code == 1, err
    assert err.startswith(f"miucb world: cannot open Zenoh session on {endpoint}: "), err
    assert "Address already in use" in err and ".rs:" not in err
    assert err.rstrip().endswith("(is another mission running? use --port 0 with 'up', or "
                                 "--listen with another port)"), err


@pytest.mark.processes
def test_world_address_not_ours_is_a_clear_error():
    endpoint = "tcp/192.0.2.1:7447"  # TEST-NET-1: never an address of this machine
    code, _, err = run_process(["world", TEAM, "--listen", endpoint])
    assert code == 1, err
    assert err.startswith(f"miucb world: cannot open Zenoh session on {endpoint}: "), err
    assert "another mission" not in err and "Traceback" not in err


# ---------------------------------------------------------------- 3. deploy sections, every command


COMMANDS = [["simulate"], ["world"], ["agent", "--robot", "red"], ["up"]]


@pytest.mark.parametrize("section, field", [
    ("zenoh: {world_endpiont: 'tcp/127.0.0.1:7447'}", "zenoh.world_endpiont: Extra inputs"),
    ("services: {blue: {}}", "services.blue: not a service of this team"),
    ("runtime: {clokc: lockstep}", "clokc: Extra inputs"),
])
@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: c[0])
def test_every_command_checks_the_deploy_sections(tmp_path, capsys, command, section, field):
    team = tmp_path / "team.yaml"
    team.write_text(Path(TEAM).read_text() + "\n" + section + "\n")
    assert run([command[0], str(team), *command[1:]]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"miucb: {team}: invalid team file"), err
    assert field in err


def test_faults_section_is_validated(tmp_path, capsys):
    team = tmp_path / "team.yaml"
    team.write_text(Path(TEAM).read_text() + "\nfaults: [{dorp: 0.1}]\n")
    with pytest.raises(SystemExit) as e:
        load_team(str(team))
    assert e.value.code == 2
    assert "faults.0.dorp: Extra inputs are not permitted" in capsys.readouterr().err


# ---------------------------------------------------------------- 4. the launcher, world fails


@pytest.mark.processes
def test_launcher_says_the_world_failed_and_stops_the_robots_at_once(tmp_path):
    env = Env(tmp_path)
    try:
        launcher, out = env.launcher(world={"exit": 1, "sleep": 0,
                                            "results": str(tmp_path / "elsewhere.json")})
        launcher.linger = 5.0  # the robots must not be given the post-mission linger
        t0 = time.monotonic()
        outcome = launcher.run()
        assert time.monotonic() - t0 < 4.0
        text = out.getvalue()
        assert (outcome.code, outcome.reason) == (1, "world exited with status 1"), text
        assert ("miucb: world exited with status 1 before the mission ended; "
                "stopping the robots\n") in text
        assert "mission over" not in text and "still running" not in text
        assert not survivors(env.pids())
    finally:
        env.kill_leftovers()


@pytest.mark.processes
def test_up_whose_world_cannot_listen(tmp_path):
    """The real processes: `up` on a port in use names the world's failure, exit 2, and
    starts no robot (robots start only once the world says it listens)."""
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = str(busy.getsockname()[1])
        code, out, err = run_process(["up", TEAM, "--port", port, "--out", str(tmp_path)],
                                     timeout=60)  # a bound against a hang, not a speed test
    assert code == 2, out + err
    assert "Address already in use" in out and "is another mission running?" in out
    assert "started world" in out and "started red" not in out and "started green" not in out
    assert "still running" not in out
    assert err == (f"miucb: the world did not start listening on tcp/127.0.0.1:{port} (its "
                   "output says why); no robot was started\n")


# ---------------------------------------------------------------- 5. help and team names


@pytest.mark.parametrize("command", ["simulate", "world", "agent", "up"])
def test_help_shows_the_seed_default_and_the_team_file(command, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "1000")  # argparse wraps to the terminal, even at hyphens
    assert run([command, "--help"]) == 0
    text = capsys.readouterr().out
    assert "team file (YAML), e.g. deploy/teams/paper-two-robots.yaml" in text
    assert re.search(r"^ +--seed S +.*\(default 1\)$", text, re.M), text


def test_bare_team_name_resolves_to_the_shipped_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    shipped = find_team_file("paper-two-robots")
    assert Path(shipped) == TEAMS / "paper-two-robots.yaml"
    assert find_team_file("paper-two-robots.yaml") == shipped
    assert load_team("paper-two-robots")[0].name == "paper-two-robots"
    plan = make_plan("paper-two-robots", out_dir=tmp_path / "out")
    assert plan.teamfile == shipped  # the children get the path, not the name
    assert default_command(plan, "world", False)[4] == shipped
    (tmp_path / "paper-two-robots").mkdir()  # a path that exists wins over the name
    assert find_team_file("paper-two-robots") == "paper-two-robots"


@pytest.mark.processes
def test_bare_team_name_from_another_directory(tmp_path):
    code, _, err = run_process(["agent", "paper-two-robots", "--robot", "blue"], cwd=tmp_path)
    assert code == 2
    assert err == ("miucb: no robot 'blue' in scenario paper-two-robots; robots are "
                   "['red', 'green']\n")  # the team was found and loaded


def test_unknown_team_name(capsys):
    assert run(["simulate", "no-such-team"]) == 2
    err = one_line_error(capsys)
    assert err.startswith("miucb: no-such-team: no such file, nor a shipped team (")
    assert "paper-two-robots" in err
