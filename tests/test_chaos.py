"""Scripted chaos in `miucb up`: each service's `chaos` list (kill, start again, pause at a
mission step). The schema (pure), the supervisor's semantics against dummy children, and real
missions over Zenoh: a robot killed and started again, a robot paused for longer than the lease,
the world killed and resumed, and SIGTERM to the launcher while children are stopped."""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml

from deploy import cli
from deploy.launch.plan import chaos_schedule, make_plan
from deploy.launch.supervisor import Launcher
from deploy.teamfile import DeployError, parse_deploy
from miucb_world.kernel.zenoh_bus import free_port
from miucb_world.progress import EVENTS_FILE, Progress

from .conftest import TEAMS
from .procs import TOPOLOGIES, BeliefDigests, alive, wait_for, write_team

ROBOTS = ["red", "green"]
# Enough planning per step that a kill or start lands between steps, with a one-second lease.
LONG = dict(planner={"iterations": 600, "rounds": 2}, runtime={"lease_ms": 1000})
# For pauses measured in seconds: the world paces its steps (runtime.min_step_seconds), so a
# robot paused for N seconds comes back while the mission still has steps left, however fast
# the planner (on the compiled planner an unpaced team closes a step in about 0.05 s).
PACED = dict(planner=LONG["planner"], runtime={**LONG["runtime"], "min_step_seconds": 0.4})


def ran_to_the_end(results: dict, steps: int) -> bool:
    """The mission completed: all its steps, or fewer because every target was confirmed."""
    return results["completed"] and (
        results["steps"] == steps or results["confirmed"] == results["targets"])


def chaos(**per_service: list[dict]) -> dict:
    """A `services` section with these chaos lists (and any other service fields given)."""
    return {name: ({"chaos": spec} if isinstance(spec, list) else spec)
            for name, spec in per_service.items()}


# ---------------------------------------------------------------- the schema (pure)


@pytest.mark.parametrize("services, expected", [
    ({"red": {"chaos": [{"at_step": 3, "action": "explode"}]}},
     "services.red.chaos.0.action: Input should be 'kill', 'start' or 'pause'"),
    ({"red": {"chaos": [{"action": "kill"}]}}, "services.red.chaos.0.at_step: Field required"),
    ({"red": {"chaos": [{"at_step": 0, "action": "kill"}]}},
     "services.red.chaos.0.at_step: Input should be greater than or equal to 1"),
    ({"red": {"chaos": [{"at_step": "3", "action": "kill"}]}},
     "services.red.chaos.0.at_step: Input should be a valid integer"),
    ({"red": {"chaos": [{"at_step": 3, "action": "kill", "robot": "green"}]}},
     "services.red.chaos.0.robot: Extra inputs are not permitted"),
    ({"red": {"chaos": [{"at_step": 3, "action": "pause"}]}},
     "services.red.chaos.0: a pause needs 'seconds'"),
    ({"red": {"chaos": [{"at_step": 3, "action": "pause", "seconds": 0}]}},
     "services.red.chaos.0.seconds: Input should be greater than 0"),
    ({"red": {"chaos": [{"at_step": 3, "action": "kill", "seconds": 2}]}},
     "services.red.chaos.0: 'seconds' is only for a pause, not for a kill"),
    ({"red": {"chaos": {"at_step": 3, "action": "kill"}}},
     "services.red.chaos: Input should be a valid list"),
    ({"blue": {"chaos": [{"at_step": 3, "action": "kill"}]}},
     "services.blue: not a service of this team: the services are 'world' and the robots"),
    ({"red": {"chaos": [{"at_step": 10, "action": "kill"}, {"at_step": 10, "action": "start"}]}},
     "services.red.chaos.1.at_step: the start at step 10 must come after the kill at step 10"),
    ({"red": {"chaos": [{"at_step": 10, "action": "kill"}, {"at_step": 4, "action": "start"}]}},
     "services.red.chaos.1.at_step: the start at step 4 must come after the kill at step 10"),
    ({"red": {"chaos": [{"at_step": 5, "action": "start"}]}},
     "services.red.chaos.0: start at step 5, but red is not killed before it"),
    ({"red": {"chaos": [{"at_step": 5, "action": "kill"}, {"at_step": 7, "action": "kill"}]}},
     "services.red.chaos.1: kill at step 7, but red is killed at step 5 and not started again"),
    ({"red": {"chaos": [{"at_step": 5, "action": "kill"},
                        {"at_step": 7, "action": "pause", "seconds": 1}]}},
     "services.red.chaos.1: pause at step 7, but red is killed at step 5"),
    ({"red": {"chaos": [{"at_step": 8, "action": "pause", "seconds": 1},
                        {"at_step": 3, "action": "kill"}]}},
     "services.red.chaos.1.at_step: a service's events go in step order (step 3 is listed "
     "after step 8)"),
    ({"world": {"restart": "on-failure", "chaos": [{"at_step": 4, "action": "kill"},
                                                   {"at_step": 6, "action": "start"}]}},
     "services.world.chaos.1: the world cannot be started at a step"),
    ({"world": {"chaos": [{"at_step": 4, "action": "kill"},
                          {"at_step": 6, "action": "pause", "seconds": 1}]}},
     "services.world.chaos.0: the world is killed at step 4 with 'restart: no', so its later "
     "events would never fire"),
    ({"red": {"chaos": [{"at_step": 40, "action": "kill"}]}},
     "services.red.chaos.0.at_step: 40 is not before the mission's last step (mission.steps is "
     "40), so it would never fire"),
    ({"red": {"chaos": [{"at_step": 3, "action": "kill"}, {"at_step": 9, "action": "start"}]},
      "green": {"chaos": [{"at_step": 5, "action": "kill"}]}},
     "services: chaos has every robot killed after step 5"),
])
def test_chaos_schema_errors_name_the_field(services, expected):
    with pytest.raises(DeployError) as e:
        parse_deploy({"services": services}, ROBOTS, "team.yaml", steps=40)
    assert str(e.value).startswith("team.yaml: invalid team file\n")
    assert expected in str(e.value), str(e.value)


def test_valid_chaos_and_the_firing_order():
    dep = parse_deploy(yaml.safe_load("""
services:
  green:
    restart: on-failure
    chaos:
      - {at_step: 10, action: kill}
      - {at_step: 20, action: start}
      - {at_step: 20, action: kill}      # killed again when it is back
      - {at_step: 30, action: start}
  red:
    chaos:
      - {at_step: 10, action: pause, seconds: 2}
      - {at_step: 12, action: pause, seconds: 0.5}
  world:
    restart: on-failure
    chaos:
      - {at_step: 10, action: kill}
      - {at_step: 25, action: pause, seconds: 1}
"""), ROBOTS, "team.yaml", steps=40)
    red = dep.services["red"].chaos
    assert [(e.at_step, e.action, e.seconds) for e in red] == [(10, "pause", 2.0),
                                                              (12, "pause", 0.5)]
    cues = [(c.step, c.service, c.event.action) for c in chaos_schedule(dep.services)]
    assert cues == [(10, "world", "kill"), (10, "red", "pause"), (10, "green", "kill"),
                    (12, "red", "pause"), (20, "green", "start"), (20, "green", "kill"),
                    (25, "world", "pause"), (30, "green", "start")]
    assert parse_deploy({"services": {"red": {"chaos": None}}}, ROBOTS).services["red"].chaos == []
    # in real time the world's clock goes on without robots, so every robot may be down at once
    both = {"services": {r: {"chaos": [{"at_step": 3, "action": "kill"}]} for r in ROBOTS}}
    with pytest.raises(DeployError, match="every robot killed after step 3"):
        parse_deploy(both, ROBOTS, steps=40)
    assert parse_deploy(both, ROBOTS, steps=40, clock="realtime").services["red"].chaos


def test_up_rejects_bad_chaos_with_the_file_and_field(tmp_path, capsys):
    base = (TEAMS / "paper-two-robots.yaml").read_text()
    team = tmp_path / "team.yaml"
    team.write_text(base + "services:\n  green:\n    chaos:\n"
                    "      - {at_step: 12, action: kill}\n      - {at_step: 8, action: start}\n")
    assert cli.main(["up", str(team), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert f"miucb: {team}: invalid team file\n" in err
    assert "services.green.chaos.1.at_step: the start at step 8 must come after the kill at " \
           "step 12" in err
    # every process reads the team file, so chaos is not a top-level section: say where it goes
    team.write_text(base + "chaos:\n  - {at_step: 3, kill: green}\n")
    assert cli.main(["up", str(team), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "chaos: Extra inputs are not permitted" in err
    assert "scripted chaos goes in each service's entry: services.<name>.chaos" in err


# ---------------------------------------------------------------- the supervisor, dummy children

# A world that logs its steps and writes its progress events as the real one does (and resumes
# where it stopped), and robots that wait for the results; every pid goes to a file so the test
# can check and clean up.
DUMMY = r'''
import json, os, sys, time
cfg = json.loads(sys.argv[1])
with open(cfg["pids"], "a") as f:
    f.write(f"{os.getpid()}\n")

def tell(event, step):
    line = {"event": event, "step": step, "steps": cfg["steps"], "confirmed": 0, "targets": 3}
    with open(cfg["events"], "a") as f:
        f.write(json.dumps(line) + "\n")

if cfg["name"] == "world":
    done = int(open(cfg["progress"]).read()) if os.path.exists(cfg["progress"]) else 0
    if cfg["rejoin"]:
        print(f"resuming mission at step {done + 1}", file=sys.stderr, flush=True)
        tell("resumed", done + 1)
    for t in range(done + 1, cfg["last"] + 1):
        time.sleep(0.1)
        open(cfg["progress"], "w").write(str(t))
        print(f"12:00:00.000 world INFO step {t}/{cfg['steps']} done: 0/3 targets confirmed",
              file=sys.stderr, flush=True)
        tell("step", t)
    json.dump({"completed": True, "steps": cfg["last"], "targets": 3, "confirmed": 0,
               "confirmations": [], "distance": {}, "reward_per_distance": 0.0,
               "scenario": "paper-two-robots", "seed": 1, "fraction": 0.0},
              open(cfg["results"], "w"))
else:
    end = time.monotonic() + 30
    while not os.path.exists(cfg["results"]) and time.monotonic() < end:
        time.sleep(0.02)
'''

FAST = {"backoff": 0.05, "linger": 1.0, "grace": 1.0, "start_gap": 0.05, "poll": 0.02,
        "timeout": 20.0}


class Dummies:
    def __init__(self, tmp: Path):
        self.tmp, self.out = tmp, tmp / "out"
        self.script = tmp / "dummy.py"
        self.script.write_text(DUMMY)
        self.pids_file = tmp / "pids"

    def launcher(self, services: dict, last: int = 12) -> tuple[Launcher, io.StringIO]:
        team = write_team(self.tmp, TEAMS / "paper-two-robots.yaml", services=services)
        plan = make_plan(team, 1, None, self.out)
        cfg = {"pids": str(self.pids_file), "progress": str(self.tmp / "progress"),
               "results": str(plan.results_path), "events": str(plan.events_path),
               "steps": 40, "last": last}

        def command_for(plan, name, rejoin):
            return [sys.executable, str(self.script),
                    json.dumps({**cfg, "name": name, "rejoin": rejoin})]
        out = io.StringIO()
        return Launcher(plan, command_for=command_for, out=out, **FAST), out

    def pids(self) -> list[int]:
        return [int(x) for x in self.pids_file.read_text().split()] if \
            self.pids_file.exists() else []

    def kill_leftovers(self) -> None:
        for pid in self.pids():
            with contextlib.suppress(OSError):
                if str(self.tmp).encode() in Path(f"/proc/{pid}/cmdline").read_bytes():
                    os.kill(pid, signal.SIGCONT)
                    os.kill(pid, signal.SIGKILL)


@pytest.fixture
def dummies(tmp_path: Path):
    d = Dummies(tmp_path)
    try:
        yield d
    finally:
        d.kill_leftovers()


@pytest.mark.processes
def test_chaos_kill_is_no_failure_and_on_failure_does_not_restart_it(dummies):
    launcher, out = dummies.launcher(chaos(red={"restart": "on-failure",
                                                "chaos": [{"at_step": 3, "action": "kill"}]}))
    outcome = launcher.run()
    text = out.getvalue()
    assert outcome.code == 0, (outcome.reason, text)
    assert re.search(r"miucb: chaos: killed red \(pid \d+\) at step 3", text), text
    assert [n for n, _, _ in launcher.started] == ["world", "red", "green"]  # never restarted
    assert "restarting red" not in text and "giving up" not in text
    assert "miucb: chaos: red stayed down from step 3 on (no start)" in text
    assert not [p for p in dummies.pids() if alive(p)]


@pytest.mark.processes
def test_world_killed_with_restart_no_fails_the_mission(dummies):
    launcher, out = dummies.launcher(chaos(world=[{"at_step": 4, "action": "kill"}]))
    outcome = launcher.run()
    assert outcome.code == 1, out.getvalue()
    assert outcome.reason == ("world exited with signal SIGKILL; world killed by chaos at step 4 "
                              "(restart: no)")
    assert "chaos: the world stays down (restart: no); stopping the robots" in out.getvalue()
    assert not [p for p in dummies.pids() if alive(p)]


@pytest.mark.processes
def test_world_killed_with_on_failure_resumes_and_the_script_goes_on(dummies):
    launcher, out = dummies.launcher(chaos(
        world={"restart": "on-failure", "chaos": [{"at_step": 4, "action": "kill"}]},
        green=[{"at_step": 7, "action": "kill"}, {"at_step": 9, "action": "start"}]))
    outcome = launcher.run()
    text = out.getvalue()
    assert outcome.code == 0, (outcome.reason, text)
    worlds = [argv for n, _, argv in launcher.started if n == "world"]
    assert [json.loads(a[-1])["rejoin"] for a in worlds] == [False, True]  # --resume
    assert "chaos: restarting the world in 0.05 s with --resume (restart: on-failure)" in text
    assert "world  | resuming mission at step" in text
    # the steps the resumed world logs drive the rest of the script
    assert re.search(r"chaos: killed green \(pid \d+\) at step 7", text), text
    assert re.search(r"chaos: started green \(pid \d+\) at step 9, rejoining", text), text
    assert [json.loads(a[-1])["rejoin"] for n, _, a in launcher.started if n == "green"] == [
        False, True]


@pytest.mark.processes
def test_pauses_end_on_time_and_a_paused_robot_can_be_killed(dummies):
    launcher, out = dummies.launcher(chaos(
        red=[{"at_step": 2, "action": "pause", "seconds": 0.3}],
        green=[{"at_step": 2, "action": "pause", "seconds": 30},
               {"at_step": 5, "action": "kill"}]))
    outcome = launcher.run()
    text = out.getvalue()
    assert outcome.code == 0, (outcome.reason, text)
    assert re.search(r"chaos: paused red \(pid \d+\) for 0.3 s at step 2\n", text), text
    assert re.search(r"chaos: resumed red \(pid \d+\) \(pause over\)\n", text), text
    assert re.search(r"chaos: killed green \(pid \d+\) at step 5\n", text), text  # stopped
    assert "resumed green" not in text
    assert not [p for p in dummies.pids() if alive(p)]


@pytest.mark.processes
def test_events_the_mission_never_reaches_are_reported(dummies):
    launcher, out = dummies.launcher(chaos(red=[{"at_step": 30, "action": "kill"}]), last=5)
    assert launcher.run().code == 0, out.getvalue()
    assert "chaos: 1 scripted event(s) never fired (the world got to step 5)" in out.getvalue()


# ---------------------------------------------------------------- real missions over Zenoh


class Up:
    """`miucb up` as its own process (a new session), output in files; on exit, pass or fail,
    the launcher is stopped, and any child it reported that is still there is killed by pid."""

    def __init__(self, tmp: Path, team: Path):
        self.tmp, self.team = tmp, team
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.out_dir = tmp / "out"
        self.stdout, self.stderr = tmp / "up.out", tmp / "up.err"
        self.proc: subprocess.Popen | None = None

    def start(self) -> Up:
        with open(self.stdout, "wb") as o, open(self.stderr, "wb") as e:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "deploy.cli", "up", str(self.team), "--port",
                 str(self.port), "--out", str(self.out_dir)],
                stdout=o, stderr=e, stdin=subprocess.DEVNULL, start_new_session=True)
        return self

    def text(self) -> str:
        return self.stdout.read_text(errors="replace")

    def wait_for(self, pattern: str, timeout: float) -> re.Match:
        end = time.monotonic() + timeout
        while True:
            if m := re.search(pattern, self.text()):
                return m
            assert self.proc.poll() is None or re.search(pattern, self.text()), (
                f"`miucb up` ended before {pattern!r}:\n{self.text()}{self.stderr.read_text()}")
            assert time.monotonic() < end, f"no {pattern!r} after {timeout} s:\n{self.text()}"
            time.sleep(0.05)

    def wait(self, timeout: float) -> int:
        return self.proc.wait(timeout=timeout)

    def child_pids(self) -> list[int]:
        return [int(p) for p in re.findall(r"^miucb: (?:chaos: )?started \S+ \(pid (\d+)\)",
                                           self.text(), re.M)]

    def __enter__(self) -> Up:
        return self.start()

    def __exit__(self, *exc) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        for pid in self.child_pids():  # only what is still ours (checked by its command line)
            with contextlib.suppress(OSError):
                if str(self.team).encode() in Path(f"/proc/{pid}/cmdline").read_bytes():
                    os.killpg(pid, signal.SIGCONT)
                    os.killpg(pid, signal.SIGKILL)


def service_lines(text: str, name: str) -> list[str]:
    return [ln for ln in text.splitlines() if re.match(rf"{re.escape(name)} +\| ", ln)]


@pytest.mark.processes
@pytest.mark.parametrize("topology", TOPOLOGIES)
def test_robot_killed_at_step_n_and_started_at_m_rejoins_with_the_team_belief(tmp_path,
                                                                              topology):
    """On a mesh and routed (a router per robot: green's router forwards to red's and the
    world's; green's token vanishes through both when it is killed)."""
    # paced: the world goes on without green while it is down, and unpaced the compiled walk's
    # team could end the mission before the started green had rejoined
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", mission={"steps": 30}, **PACED,
                      zenoh={"topology": topology, "robots_per_router": 1},
                      services=chaos(green={"restart": "on-failure", "chaos": [
                          {"at_step": 4, "action": "kill"}, {"at_step": 8, "action": "start"}]}))
    with Up(tmp_path, team) as up:
        up.wait_for(r"world INFO world up", 60)
        states = BeliefDigests(up.endpoint)
        try:
            code = up.wait(timeout=120)
        finally:
            states.close()
        text, err = up.text(), up.stderr.read_text()
    assert code == 0, text + err
    first = re.search(r"^miucb: started green \(pid (\d+)\)$", text, re.M)
    killed = re.search(r"^miucb: chaos: killed green \(pid (\d+)\) at step 4", text, re.M)
    started = re.search(r"^miucb: chaos: started green \(pid (\d+)\) at step 8(?: \(the world "
                        r"is past step \d+\))?, rejoining$", text, re.M)
    assert first and killed and started, text
    assert killed[1] == first[1] and started[1] != first[1]
    assert text.index(killed[0]) < text.index(started[0])
    # the kill is not a failure: restart: on-failure did not restart green before its start
    assert "restarting green" not in text
    assert len(re.findall(r"^miucb: (?:chaos: )?started green ", text, re.M)) == 2
    assert any("teammate green is gone" in ln for ln in service_lines(text, "red"))
    assert any("recovered the team's belief from red" in ln for ln in service_lines(text, "green"))
    results = json.loads((up.out_dir / "results.json").read_text())
    assert ran_to_the_end(results, 30)
    # the restarted green reports the distance the world recorded, not its own since restart
    said = re.findall(r"mission over at step \d+: ([\d.]+) m travelled",
                      "\n".join(service_lines(text, "green")))
    assert said and float(said[-1]) == round(results["distance"]["green"], 1), (said, results)
    # after its first step back (when it may still be catching up), green holds exactly red's
    # belief at every step, to the last
    back = min(s for (r, s) in states.digests if r == "green" and s > 8)
    common = sorted(s for (r, s) in states.digests if r == "green" and s > back
                    and ("red", s) in states.digests)
    assert common and common[-1] == results["steps"], states.digests
    for s in common:
        assert states.digests[("green", s)] == states.digests[("red", s)], s


@pytest.mark.processes
def test_readings_a_killed_robot_made_reach_a_teammate_that_missed_them_after_it_rejoins(
        tmp_path):
    # r3 is cut off from the others (the team file's partition) while r1 is killed, at step 4,
    # and started again, at step 5: r2 and r4 heard r1's readings of steps 0..3, r3 none, and
    # the started r1 (the team's belief in hand) no longer has them in its outbox. The test
    # heals the partition once r1 is back; r3 then asks r1 for them, and r1, which gathered
    # its own earlier readings from its teammates when it rejoined, has them: every belief
    # ends equal. (Before, r1 answered that it had none, r3 gave them up after three tries,
    # and its belief ended apart.)
    # 60 steps of at least 0.3 s: r1's start-up (3 s, more on a loaded machine) ends well
    # before the mission
    team = write_team(tmp_path, TEAMS / "demo-partition.yaml", planner={"iterations": 300},
                      mission={"steps": 60},
                      runtime={"clock": "lockstep", "min_step_seconds": 0.3},
                      faults=[{"partition": [["r1", "r2", "r4"], ["r3"]]}],
                      services=chaos(r1=[{"at_step": 4, "action": "kill"},
                                         {"at_step": 5, "action": "start"}]))
    with Up(tmp_path, team) as up:
        up.wait_for(r"r1 \s*\| .*gathered \d+ of its own readings", 120)
        r = subprocess.run([sys.executable, "-m", "deploy.cli", "fault", "--run",
                            str(up.out_dir), "clear"], capture_output=True, text=True,
                           timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
        code = up.wait(timeout=120)
        text, err = up.text(), up.stderr.read_text()
    assert code == 0, text + err
    results = json.loads((up.out_dir / "results.json").read_text())
    assert ran_to_the_end(results, 60), results
    # the partition was in force until r1 was back: r3 heard it come back
    assert any("teammate r1 is back" in ln for ln in service_lines(text, "r3")), text
    final = {}
    for name in ("r1", "r2", "r3", "r4"):
        said = re.findall(r"mission over at step \d+: .*; belief (\w+), (\d+) confirmed$",
                          "\n".join(service_lines(text, name)), re.M)
        assert said, text
        final[name] = said[-1]
    assert len({d for d, _ in final.values()}) == 1, (final, text)
    assert {int(n) for _, n in final.values()} == {results["confirmed"]}, (final, results)
    # r1 had them back from r2 and r4: its readings of steps 0..3 at least
    assert int(re.search(r"gathered (\d+) of its own readings", text)[1]) >= 4, text


@pytest.mark.processes
def test_robot_paused_longer_than_the_lease_leaves_and_comes_back(tmp_path):
    # 16 steps after the pause last at least 6.4 s: red is back (half a second after the 3 s
    # pause) with steps to go
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", mission={"steps": 20}, **PACED,
                      services=chaos(red=[{"at_step": 4, "action": "pause", "seconds": 3}]))
    assert yaml.safe_load(team.read_text())["runtime"]["lease_ms"] == 1000  # < 3 s
    with Up(tmp_path, team) as up:
        code = up.wait(timeout=120)
        text, err = up.text(), up.stderr.read_text()
    assert code == 0, text + err
    paused = re.search(r"^miucb: chaos: paused red \(pid (\d+)\) for 3 s at step 4", text, re.M)
    resumed = re.search(r"^miucb: chaos: resumed red \(pid (\d+)\) \(pause over\)$", text, re.M)
    assert paused and resumed and paused[1] == resumed[1], text
    lines = text.splitlines()
    at = {what: next(i for i, ln in enumerate(lines) if what in ln) for what in
          [paused[0], "world WARNING robot red left", "teammate red is gone", resumed[0],
           "teammate red is back"]}
    order = sorted(at, key=at.get)
    assert order[0] == paused[0] and order[-1] == "teammate red is back", order
    assert at[resumed[0]] > max(at["world WARNING robot red left"], at["teammate red is gone"])
    results = json.loads((up.out_dir / "results.json").read_text())
    assert ran_to_the_end(results, 20)


@pytest.mark.processes
def test_robot_rejoining_while_a_teammate_is_paused_does_not_wait_for_skipped_steps(tmp_path):
    """Green starts again while red is stopped, so it never sees red's token come or go and
    counts red as present; the world closes a step without red, which comes back behind and
    holds in a later step without planning. Green must not wait for red's reading of the step
    red missed, nor for the plans red never made (before the fix it waited `wait_timeout` for
    each of them)."""
    # red's pause (4 s) outlasts its lease (1 s) by 3 s, so the world closes steps without it
    # even on a loaded machine (2.5 s did not, once); the 16 steps after it last >= 6.4 s, so
    # red comes back while the mission runs
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", mission={"steps": 24},
                      planner=PACED["planner"],
                      runtime={**PACED["runtime"], "wait_timeout": 10},
                      services=chaos(
                          green={"restart": "on-failure", "chaos": [
                              {"at_step": 3, "action": "kill"}, {"at_step": 8, "action": "start"}]},
                          # fires before green's start at the same step: red is stopped first
                          red=[{"at_step": 8, "action": "pause", "seconds": 4.0}]))
    with Up(tmp_path, team) as up:
        code = up.wait(timeout=150)
        text, err = up.text(), up.stderr.read_text()
    assert code == 0, text + err
    assert text.index("miucb: chaos: paused red") < text.index("miucb: chaos: started green")
    # the scenario happened: red was left behind by the world, and came back
    assert any("WARNING behind: step" in ln for ln in service_lines(text, "red")), text
    waits = {}
    for name in ROBOTS:
        over = [ln for ln in service_lines(text, name) if "mission over at step" in ln]
        assert len(over) == 1, text
        waits[name] = int(re.search(r"(\d+) waits timed out", over[0])[1])
    assert waits == {"red": 0, "green": 0}, text
    results = json.loads((up.out_dir / "results.json").read_text())
    assert ran_to_the_end(results, 24)


@pytest.fixture(scope="module")
def world_restarted(tmp_path_factory) -> SimpleNamespace:
    """One `miucb up` whose world chaos kills at step 6 and the launcher restarts resuming from
    its ledger (green paused at step 14), for the two tests that check one side of it each:
    the launcher's and the world's output, and the events file it followed. Run once (a
    mission of processes costs seconds); a run that failed fails both, with its output."""
    tmp = tmp_path_factory.mktemp("world-restarted")
    team = write_team(tmp, TEAMS / "paper-two-robots.yaml", mission={"steps": 25}, **LONG,
                      services=chaos(world={"restart": "on-failure", "chaos": [
                          {"at_step": 6, "action": "kill"}]},
                          green=[{"at_step": 14, "action": "pause", "seconds": 0.3}]))
    with Up(tmp, team) as up:
        try:
            code = up.wait(timeout=120)
        except subprocess.TimeoutExpired:
            code = None  # each test says so, with the output
        text, err = up.text(), up.stderr.read_text()
    return SimpleNamespace(code=code, text=text, err=err, out_dir=up.out_dir)


@pytest.mark.processes
@pytest.mark.xdist_group("world-restarted")  # one worker runs the module fixture once
def test_world_killed_by_chaos_resumes_from_its_ledger(world_restarted):
    code, text, err = world_restarted.code, world_restarted.text, world_restarted.err
    assert code == 0, text + err
    assert re.search(r"^miucb: chaos: killed world \(pid \d+\) at step 6", text, re.M), text
    assert "miucb: chaos: restarting the world in 0.5 s with --resume (restart: on-failure)" in text
    assert re.search(r"^miucb: started world \(pid \d+\) resuming from its ledger$", text,
                     re.M), text
    assert any("resuming mission at step" in ln for ln in service_lines(text, "world"))
    # the resumed world's steps drive the rest of the script
    assert re.search(r"^miucb: chaos: paused green \(pid \d+\) for 0.3 s at step 14", text, re.M)
    results = json.loads((world_restarted.out_dir / "results.json").read_text())
    assert results["completed"] and len(results["history"]) == results["steps"]
    cells = [c["cell"] for c in results["confirmations"]]
    assert len(cells) == len(set(cells))


@pytest.mark.processes
@pytest.mark.xdist_group("world-restarted")  # one worker runs the module fixture once
def test_the_events_file_follows_the_mission_across_a_world_restart(world_restarted):
    """DIR/events.jsonl, what the launcher follows: the first world's `up` and steps, the
    second's `resumed` and `up` at the step it took up, its steps, `over` with the results."""
    code, text, err = world_restarted.code, world_restarted.text, world_restarted.err
    assert code == 0, text + err
    out_dir = world_restarted.out_dir
    events = [Progress.model_validate_json(ln)
              for ln in (out_dir / EVENTS_FILE).read_text().splitlines()]
    first, second = (int(p) for p in re.findall(r"started world \(pid (\d+)\)", text))
    assert {(e.steps, e.targets) for e in events} == {(25, 3)}
    kinds = [(e.event, e.pid) for e in events]
    at = kinds.index(("resumed", second))
    before, after = events[:at], events[at + 2:]
    assert kinds[0] == ("up", first) and events[0].step == 0
    assert [e.step for e in before[1:]] == list(range(1, len(before)))
    assert {(e.event, e.pid) for e in before[1:]} == {("step", first)} and len(before) > 3
    resumed = events[at].step  # the step open in the ledger: the last one done, or the next
    assert resumed in (len(before) - 1, len(before)) and kinds[at + 1] == ("up", second)
    assert events[at + 1].step == resumed
    results = json.loads((out_dir / "results.json").read_text())
    assert [e.step for e in after] == [*range(resumed, results["steps"] + 1), results["steps"]]
    assert [(e.event, e.pid) for e in after] == [("step", second)] * (len(after) - 1) + [
        ("over", second)]
    confirmed = [e.confirmed for e in events]
    assert confirmed == sorted(confirmed) and confirmed[-1] == results["confirmed"]


@pytest.mark.processes
def test_world_resumed_after_a_robot_was_killed_for_good_goes_on_without_it(tmp_path):
    """A resumed world waits only for the robots still in the mission when it went down."""
    # paced at 1 s a step, so that the world's kill at step 6 comes well after green's. Green's
    # kill is fired within the launcher's 0.05 s poll of the world's "step 3 done", which is
    # also when step 4 opens: a fast green acts in step 4 before it lands (a loaded fresh clone:
    # the kill 64 ms after step 3 closed, green had moved 4 times), so green moves 3 or 4 times,
    # and had it come back after the world's resumption (steps 7-12) it would have moved 6 more
    paced = {**PACED, "runtime": {**PACED["runtime"], "min_step_seconds": 1.0}}
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", mission={"steps": 12}, **paced,
                      services=chaos(world={"restart": "on-failure", "chaos": [
                          {"at_step": 6, "action": "kill"}]},
                          green=[{"at_step": 3, "action": "kill"}]))
    with Up(tmp_path, team) as up:
        code = up.wait(timeout=120)
        text, err = up.text(), up.stderr.read_text()
    assert code == 0, text + err
    assert "resumed without green" in text and "robots never joined" not in text, text
    results = json.loads((up.out_dir / "results.json").read_text())
    assert ran_to_the_end(results, 12)
    assert results["distance"]["green"] <= 4 * 2.5  # it never came back


@pytest.mark.processes
def test_launcher_killed_leaves_no_process_of_the_mission(tmp_path):
    """kill -9 of `miucb up`: its children notice their launcher is gone and stop within
    seconds (a 0.25 s watchdog, then their clean shutdown, which a loaded machine stretches
    past 2 s), instead of running on unsupervised with their output going nowhere: paced, the
    mission would have 15 s left."""
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", mission={"steps": 40}, **PACED)
    with Up(tmp_path, team) as up:
        up.wait_for(r"step 2/40 done", 60)
        pids = up.child_pids()
        assert len(pids) == 3, up.text()
        os.kill(up.proc.pid, signal.SIGKILL)
        up.wait(timeout=5)
        t0 = time.monotonic()
        while (left := [p for p in pids if alive(p)]) and time.monotonic() - t0 < 8.0:
            time.sleep(0.02)
        took = time.monotonic() - t0
    assert not left, (left, up.text())
    assert took < 8.0


@pytest.mark.processes
def test_sigterm_while_children_are_paused_leaves_no_process(tmp_path):
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", **LONG, services=chaos(
        world=[{"at_step": 2, "action": "pause", "seconds": 60}],
        red=[{"at_step": 2, "action": "pause", "seconds": 60}]))
    with Up(tmp_path, team) as up:
        world = int(up.wait_for(r"chaos: paused world \(pid (\d+)\)", 60)[1])
        red = int(up.wait_for(r"chaos: paused red \(pid (\d+)\)", 10)[1])

        def state(pid: int) -> str:
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]

        # stopped (T), by us: a SIGSTOP takes effect a moment after it is sent (the launcher
        # says "paused" once it has sent it; a process running on the other core still shows R)
        wait_for(lambda: state(world) == state(red) == "T", 5, "world and red stopped")
        pids = up.child_pids()
        assert len(pids) == 3
        t0 = time.monotonic()
        up.proc.send_signal(signal.SIGTERM)
        code = up.wait(timeout=5)
        took = time.monotonic() - t0
        end = time.monotonic() + max(0.0, 5.0 - took)
        while (left := [p for p in pids if alive(p)]) and time.monotonic() < end:
            time.sleep(0.02)
        text, err = up.text(), up.stderr.read_text()
    assert code == 143 and "stopped by SIGTERM" in err, text + err
    assert took < 5.0 and not left, (took, left, text)
    for name, pid in (("world", world), ("red", red)):
        assert f"miucb: chaos: resumed {name} (pid {pid}) so that it can stop" in text
