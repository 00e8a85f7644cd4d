"""`miucb up`: the services schema and start order (pure), and the supervisor run against dummy
children (small Python scripts that act like the world server and the agents)."""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from deploy import cli
from deploy.launch.plan import default_command, make_plan, verdict
from deploy.launch.supervisor import Launcher
from deploy.launch.up import run_up
from deploy.teamfile import WORLD, DeployError, parse_deploy, start_order
from miucb_world.progress import Progress, ProgressTail, append_event
from miucb_world.results import format_metrics

from .conftest import TEAMS
from .procs import alive

ROBOTS = ["red", "green"]

# A child that behaves as told by its JSON argument: note its pid, print, maybe crash, wait,
# write the results, exit with a given status.
DUMMY = r'''
import json, os, signal, subprocess, sys, time
cfg = json.loads(sys.argv[1])
with open(cfg["pids"], "a") as f:
    f.write(f"{os.getpid()}\n")
if cfg.get("ignore_term"):
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
if cfg.get("grandchild"):  # same process group, ignores SIGTERM, keeps our stdout open
    code = ("import os, signal, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
            "open(sys.argv[1], 'a').write(f'{os.getpid()}\\n'); time.sleep(60)")
    subprocess.Popen([sys.executable, "-c", code, cfg["pids"]])
print(f"hello from {cfg['name']}" + (" (rejoin)" if cfg["rejoin"] else ""), flush=True)
print(f"{cfg['name']} warns", file=sys.stderr, flush=True)
if "fail_times" in cfg:
    n = int(open(cfg["counter"]).read()) if os.path.exists(cfg["counter"]) else 0
    open(cfg["counter"], "w").write(str(n + 1))
    if n < cfg["fail_times"]:
        sys.exit(3)
if "wait_for" in cfg:
    end = time.monotonic() + cfg.get("max_wait", 20)
    while not os.path.exists(cfg["wait_for"]) and time.monotonic() < end:
        time.sleep(0.02)
time.sleep(cfg.get("sleep", 0))
if "results" in cfg:
    with open(cfg["results"] + ".tmp", "w") as f:
        json.dump(cfg["body"], f)
    os.replace(cfg["results"] + ".tmp", cfg["results"])
sys.exit(cfg.get("exit", 0))
'''

# `miucb up` as its own process, with the dummy children and the real default timings.
DRIVER = r'''
import json, sys
from deploy.launch.up import run_up
team, dummy, out, behave = sys.argv[1], sys.argv[2], sys.argv[3], json.loads(sys.argv[4])
def command_for(plan, name, rejoin):
    return [sys.executable, dummy, json.dumps({**behave[name], "name": name, "rejoin": rejoin})]
sys.exit(run_up(team, out_dir=out, command_for=command_for))
'''

RESULTS = {"scenario": "paper-two-robots", "seed": 1, "steps": 40, "targets": 3,
           "confirmed": 1, "fraction": 1 / 3, "distance": {"red": 97.5, "green": 100.0},
           "reward_per_distance": 1 / 197.5, "completed": True,
           "confirmations": [{"cell": 85, "robot": "red", "step": 4}]}

FAST = {"backoff": 0.05, "linger": 1.0, "grace": 1.0, "start_gap": 0.05, "poll": 0.02,
        "timeout": 8.0}


def survivors(pids: list[int], within: float = 1.0) -> list[int]:
    """The pids still running after `within` s (a SIGKILLed orphan takes a moment to go)."""
    end = time.monotonic() + within
    while (left := [p for p in pids if alive(p)]) and time.monotonic() < end:
        time.sleep(0.02)
    return left


class Env:
    """A tmp dir with the dummy script, a team file, and the pids every dummy wrote."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.dummy = tmp / "dummy.py"
        self.dummy.write_text(DUMMY)
        self.pids_file = tmp / "pids"
        self.out = tmp / "out"
        self.results = self.out / "results.json"

    def team(self, extra: str = "") -> Path:
        p = self.tmp / "team.yaml"
        p.write_text((TEAMS / "paper-two-robots.yaml").read_text() + "\n" + extra)
        return p

    def behave(self, **over: dict) -> dict[str, dict]:
        """World: sleep, write results, exit 0; agents: exit 0 once the results exist."""
        b = {WORLD: {"sleep": 0.4, "results": str(self.results), "body": RESULTS},
             **{r: {"wait_for": str(self.results)} for r in ROBOTS}}
        for name, cfg in over.items():
            b[name] = {**b[name], **cfg}
        for name, cfg in b.items():
            cfg.update(pids=str(self.pids_file), counter=str(self.tmp / f"count-{name}"))
        return b

    def command_for(self, behave: dict[str, dict]):
        def build(plan, name: str, rejoin: bool) -> list[str]:
            return [sys.executable, str(self.dummy),
                    json.dumps({**behave[name], "name": name, "rejoin": rejoin})]
        return build

    def launcher(self, extra: str = "", **over: dict) -> tuple[Launcher, io.StringIO]:
        out = io.StringIO()
        plan = make_plan(self.team(extra), 1, None, self.out)
        return Launcher(plan, command_for=self.command_for(self.behave(**over)), out=out,
                        **FAST), out

    def pids(self) -> list[int]:
        if not self.pids_file.exists():
            return []
        return [int(x) for x in self.pids_file.read_text().split()]

    def kill_leftovers(self) -> None:
        """SIGKILL, by pid, whatever dummy of this test is still running (checked by cmdline)."""
        for pid in self.pids():
            try:
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
            except OSError:
                continue
            if str(self.tmp).encode() in cmdline:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)


@pytest.fixture
def env(tmp_path: Path):
    e = Env(tmp_path)
    try:
        yield e
    finally:
        e.kill_leftovers()


# ---------------------------------------------------------------- the schema and order (pure)


@pytest.mark.parametrize("text, expected", [
    ("services: {blue: {}}", "services.blue: not a service of this team"),
    ("services: {red: {restart: always}}", "services.red.restart: Input should be 'no' or"),
    ("services: {red: {image: foo}}", "services.red.image: Extra inputs are not permitted"),
    ("services: {red: {depends_on: [blue]}}", "services.red.depends_on: unknown service 'blue'"),
    ("services: {red: {depends_on: [red]}}", "services.red.depends_on: a service cannot"),
    ("services: {red: {depends_on: [green]}, green: {depends_on: [red]}}",
     "depends_on cycle: red -> green -> red"),
    ("services: {world: {depends_on: [red]}}", "depends_on cycle: world -> red -> world"),
    ("services: {red: {environment: {A: [1]}}}", "services.red.environment.A"),
    ("services: {red: {command: {a: 1}}}", "services.red.command"),
    ("zenoh: {world_endpoint: 'udp/127.0.0.1:1'}", "zenoh.world_endpoint"),
    ("zenoh: {world_endpoint: 'tcp/127.0.0.1:70000'}", "zenoh.world_endpoint"),
    ("zenoh: {router: x}", "zenoh.router: Extra inputs"),
])
def test_services_schema_errors_name_the_field(text, expected):
    with pytest.raises(DeployError) as e:
        parse_deploy(yaml.safe_load(text), ROBOTS, "team.yaml")
    assert str(e.value).startswith("team.yaml: invalid team file\n")
    assert expected in str(e.value)


def test_defaults_and_yaml_forms():
    dep = parse_deploy({}, ROBOTS)
    assert list(dep.services) == ["world", "red", "green"]
    assert dep.world_endpoint == "tcp/127.0.0.1:7447"
    assert dep.services["red"].depends_on == ["world"] and dep.services["world"].depends_on == []
    assert all(s.restart == "no" and s.command == [] for s in dep.services.values())
    dep = parse_deploy(yaml.safe_load(
        "services:\n  world:\n    restart: no\n    command: --ledger x.sqlite --verbose\n"
        "    environment: {N: 3, FLAG: yes}\n  green:\n    restart: on-failure\n"
        "    environment: [A=b=c]\n    command: [--step, 2.5]\nzenoh:\n"), ROBOTS)
    w, g = dep.services["world"], dep.services["green"]
    assert w.restart == "no" and w.command == ["--ledger", "x.sqlite", "--verbose"]
    assert w.environment == {"N": "3", "FLAG": "true"}
    assert g.restart == "on-failure" and g.environment == {"A": "b=c"}
    assert g.command == ["--step", "2.5"] and dep.services["red"].restart == "no"


def test_start_order_from_depends_on():
    assert start_order({"world": [], "red": ["world"], "green": ["world"]}) == [
        "world", "red", "green"]
    assert start_order({"world": ["green"], "red": ["world"], "green": []}) == [
        "green", "world", "red"]
    assert start_order({"world": [], "red": ["green"], "green": ["world"]}) == [
        "world", "green", "red"]
    dep = parse_deploy({"services": {"red": {"depends_on": ["world", "green"]}}}, ROBOTS)
    assert list(dep.services) == ["world", "green", "red"]


def test_plan_ports_paths_and_commands(env, monkeypatch):
    monkeypatch.chdir(env.tmp)
    team = env.team("services:\n  world: {command: [--results, elsewhere.json]}\n"
                    "  red: {command: [--listen, tcp/127.0.0.1:0]}\n")
    plan = make_plan(team, seed=3)
    assert plan.endpoint == "tcp/127.0.0.1:7447"
    assert plan.out_dir == Path("runs/paper-two-robots-seed3")
    assert plan.results_path == Path("elsewhere.json")  # the world's override wins
    port = int(make_plan(team, 3, port=0).endpoint.rsplit(":", 1)[1])
    assert 0 < port < 65536
    assert make_plan(team, 3, port=9000).endpoint == "tcp/127.0.0.1:9000"
    w = default_command(plan, "world", False)
    assert w[:4] == [sys.executable, "-m", "deploy.cli", "world"]
    assert w[4:] == [str(team), "--seed", "3", "--listen", "tcp/127.0.0.1:7447",
                     "--results", "runs/paper-two-robots-seed3/results.json",
                     "--ledger", "runs/paper-two-robots-seed3/ledger.sqlite",
                     "--results", "elsewhere.json",  # the user's `command`, then
                     "--events", "runs/paper-two-robots-seed3/events.jsonl"]  # what up follows
    assert default_command(plan, "red", False)[3:] == [
        "agent", str(team), "--robot", "red", "--seed", "3", "--connect", "tcp/127.0.0.1:7447",
        "--listen", "tcp/127.0.0.1:0"]
    assert default_command(plan, "red", True)[-1] == "--rejoin"
    assert "--rejoin" not in default_command(plan, "green", False)


def test_cli_rejects_a_bad_services_section(env, capsys):
    team = env.team("services:\n  blue: {restart: on-failure}\n")
    assert cli.main(["up", str(team)]) == 2
    err = capsys.readouterr().err
    assert f"{team}: invalid team file" in err and "services.blue" in err
    team = env.team("runtime: {clock: sometimes}\n")
    assert cli.main(["up", str(team)]) == 2 and "runtime" in capsys.readouterr().err


def test_progress_tail_reads_whole_events_only_across_writers(tmp_path):
    path = tmp_path / "events.jsonl"
    tail = ProgressTail(path)
    assert tail.read() == []  # no world has written yet
    append_event(path, Progress(event="up", step=0, steps=40, confirmed=0, targets=3, pid=1))
    append_event(path, Progress(event="step", step=1, steps=40, confirmed=0, targets=3, pid=1))
    with open(path, "a") as f:
        f.write("not an event\n" + '{"event": "step", "step": 2, "steps": 40, "conf')
    assert [(e.event, e.step, e.done) for e in tail.read()] == [("up", 0, 0), ("step", 1, 1)]
    with open(path, "a") as f:  # the rest of the line, then a restarted world's events
        f.write('irmed": 0, "targets": 3}\n')
    append_event(path, Progress(event="resumed", step=3, steps=40, confirmed=1, targets=3))
    assert [(e.event, e.step, e.done) for e in tail.read()] == [("step", 2, 2), ("resumed", 3, 2)]
    assert tail.read() == []


def test_verdict_and_results_table():
    ok = {"completed": True}
    assert verdict(0, ok, Path("r.json")) == (0, "")
    assert verdict(1, ok, Path("r.json")) == (1, "world exited with status 1")
    assert verdict(-9, ok, Path("r.json")) == (1, "world exited with signal SIGKILL")
    assert verdict(0, None, Path("r.json"))[1] == "the world wrote no readable results to r.json"
    assert verdict(0, {"completed": False}, Path("r.json"), ["robot red failed 4 times"]) == (
        1, "mission not completed; robot red failed 4 times")
    table = format_metrics(RESULTS, nx=40, cell=1.0)
    assert "targets confirmed  1/3 (fraction 0.333)" in table
    assert "(5.5, 2.5) m [cell (5, 2)] by red at step 4" in table  # cell 85, 40 cells wide
    assert "distance green         100.0 m" in table and "reward per distance 0.00506" in table


# ---------------------------------------------------------------- the supervisor, dummy children


@pytest.mark.processes
def test_success_prefixes_every_line_and_prints_results(env):
    out, err = io.StringIO(), io.StringIO()
    code = run_up(str(env.team()), 1, None, str(env.out), out=out, err=err,
                  command_for=env.command_for(env.behave()), **FAST)
    text = out.getvalue()
    assert code == 0, (text, err.getvalue())
    for line in ["world  | hello from world", "world  | world warns", "red    | hello from red",
                 "red    | red warns", "green  | hello from green", "green  | green warns"]:
        assert line + "\n" in text
    assert "targets confirmed  1/3" in text and "by red at step 4" in text
    assert "distance red" in text and "reward per distance" in text
    assert err.getvalue() == ""
    assert not survivors(env.pids())


@pytest.mark.processes
def test_start_order_follows_depends_on(env):
    launcher, _ = env.launcher("services:\n  world: {depends_on: [green]}\n"
                               "  green: {depends_on: []}\n")
    assert launcher.run().code == 0
    assert [name for name, _, _ in launcher.started] == ["green", "world", "red"]


@pytest.mark.parametrize("world, reason", [
    ({"exit": 1}, "world exited with status 1"),
    ({"body": {**RESULTS, "completed": False}}, "mission not completed"),
    ({"results": "elsewhere.json"}, "the world wrote no readable results to"),
])
@pytest.mark.processes
def test_exit_code_semantics(env, world, reason):
    if "results" in world:  # written where the launcher does not look
        world = {"results": str(env.tmp / world["results"])}
    done = world.get("results", str(env.results))
    launcher, out = env.launcher(world=world, red={"wait_for": done}, green={"wait_for": done})
    outcome = launcher.run()
    assert outcome.code == 1 and reason in outcome.reason, out.getvalue()
    assert not survivors(env.pids())


@pytest.mark.processes
def test_restart_on_failure_rejoins_until_it_works(env):
    launcher, out = env.launcher("services:\n  red: {restart: on-failure}\n",
                                 world={"sleep": 1.5}, red={"fail_times": 2})
    outcome = launcher.run()
    assert outcome.code == 0, out.getvalue()
    reds = [json.loads(argv[-1])["rejoin"] for name, _, argv in launcher.started if name == "red"]
    assert reds == [False, True, True]
    assert "red    | hello from red (rejoin)" in out.getvalue()
    assert "restarting red in" in out.getvalue()


@pytest.mark.processes
def test_restart_gives_up_after_three(env):
    # the world outlives red's four failing starts even on a loaded machine (each start is a
    # Python start-up)
    launcher, out = env.launcher("services:\n  red: {restart: on-failure}\n",
                                 world={"sleep": 5.0, "body": {**RESULTS, "completed": False}},
                                 red={"fail_times": 99})
    outcome = launcher.run()
    assert sum(name == "red" for name, _, _ in launcher.started) == 4  # 1 start + 3 restarts
    assert outcome.code == 1
    assert outcome.reason == "mission not completed; robot red failed 4 times"


@pytest.mark.processes
def test_restart_no_leaves_it_dead_and_the_mission_goes_on(env):
    launcher, out = env.launcher("services:\n  red: {restart: no}\n",
                                 world={"sleep": 0.8}, red={"fail_times": 1})
    outcome = launcher.run()
    assert outcome.code == 0, out.getvalue()
    assert [n for n, _, _ in launcher.started] == ["world", "red", "green"]
    assert "giving up on robot red exited with status 3 (restart: no)" in out.getvalue()


@pytest.mark.processes
def test_agent_that_ignores_sigterm_is_killed_after_the_mission(env):
    launcher, out = env.launcher(green={"ignore_term": True, "wait_for": "/nonexistent",
                                        "max_wait": 60})
    t0 = time.monotonic()
    outcome = launcher.run()
    assert time.monotonic() - t0 < 5.0
    assert outcome.code == 0, out.getvalue()
    assert "green (pid" in out.getvalue() and "ignored SIGTERM; killing it" in out.getvalue()
    assert not survivors(env.pids())


@pytest.mark.processes
def test_timeout_stops_everything(env):
    launcher, out = env.launcher(world={"sleep": 60, "ignore_term": True, "grandchild": True})
    launcher.timeout = 1.0
    t0 = time.monotonic()
    outcome = launcher.run()
    assert time.monotonic() - t0 < 4.0
    assert (outcome.code, outcome.reason) == (124, "timed out after 1 s")
    assert len(env.pids()) == 4 and not survivors(env.pids())


@pytest.mark.processes
@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signal_stops_every_process_within_5s(env, sig, code):
    """The real thing: `miucb up` as a process, signalled mid-run, default timings."""
    behave = env.behave(world={"sleep": 60, "ignore_term": True, "grandchild": True},
                        red={"max_wait": 60}, green={"ignore_term": True, "max_wait": 60})
    driver = env.tmp / "driver.py"
    driver.write_text(DRIVER)
    proc = subprocess.Popen([sys.executable, str(driver), str(env.team()), str(env.dummy),
                             str(env.out), json.dumps(behave)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 5.0
        while len(env.pids()) < 4 and time.monotonic() < deadline:  # 3 children + grandchild
            time.sleep(0.05)
        assert len(env.pids()) == 4
        t0 = time.monotonic()
        os.kill(proc.pid, sig)
        out, err = proc.communicate(timeout=5.0)
        assert time.monotonic() - t0 < 5.0
        assert proc.returncode == code, (out, err)
        assert f"stopped by {sig.name}" in err
        assert not survivors(env.pids(), within=max(0.0, t0 + 5.0 - time.monotonic()))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
