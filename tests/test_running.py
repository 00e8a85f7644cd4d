"""A running `miucb up` can be found by mission name (deploy/running.py): `miucb fault TEAMFILE`
reaches a mission started with `--port P` and signs with its key, with neither `--connect` nor
`--key-file`."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from deploy import running
from miucb_world.kernel.keys import new_keys, write_key_dir
from miucb_world.kernel.zenoh_bus import free_port

from .conftest import TEAMS
from .procs import alive, write_team


def test_announce_find_withdraw(tmp_path, monkeypatch):
    monkeypatch.setenv(running.RUN_DIR_ENV, str(tmp_path / "run"))
    out = tmp_path / "out"
    out.mkdir()
    assert running.find("m") is None
    entries = running.announce("m", "tcp/127.0.0.1:9", tmp_path / "keys", out, ["r1", "r2"])
    assert (tmp_path / "run").stat().st_mode & 0o777 == 0o700
    assert entries == [tmp_path / "run" / "m.json", out / running.RUN_FILE]
    assert (out / running.RUN_FILE).stat().st_mode & 0o777 == 0o600
    for found in (running.find("m"), running.find_run(out)):  # by name, by output directory
        assert found is not None and found.endpoint == "tcp/127.0.0.1:9"
        assert found.keys_dir == str((tmp_path / "keys").resolve()) and found.pid == os.getpid()
        assert found.robots == ["r1", "r2"] and found.mission == "m"
    assert running.find("other") is None
    running.withdraw(entries)
    assert running.find("m") is None and not any(e.exists() for e in entries)
    with pytest.raises(running.NotRunning, match="no running 'miucb up' there"):
        running.find_run(out)
    with pytest.raises(running.NotRunning, match="no such directory"):
        running.find_run(tmp_path / "nowhere")


@pytest.mark.processes
def test_an_entry_whose_launcher_is_gone_is_ignored(tmp_path, monkeypatch):
    monkeypatch.setenv(running.RUN_DIR_ENV, str(tmp_path))
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    (tmp_path / "m.json").write_text(
        f'{{"mission": "m", "endpoint": "tcp/127.0.0.1:9", "pid": {p.pid}, "keys_dir": null}}')
    assert not alive(p.pid) and running.find("m") is None
    (tmp_path / running.RUN_FILE).write_text((tmp_path / "m.json").read_text())
    with pytest.raises(running.NotRunning, match=f"pid {p.pid}.*no longer running"):
        running.find_run(tmp_path)
    (tmp_path / "m.json").write_text("not json")
    assert running.find("m") is None


@pytest.mark.processes
def test_fault_reaches_a_mission_on_another_port_and_signs_with_its_key(tmp_path):
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", mission={"steps": 30},
                      planner={"iterations": 600, "rounds": 2})
    env = {**os.environ, running.RUN_DIR_ENV: str(tmp_path / "run")}
    env.pop("MIUCB_KEY", None)
    env.pop("MIUCB_KEY_FILE", None)
    port = free_port()
    out = tmp_path / "up.out"
    with open(out, "wb") as o:
        up = subprocess.Popen([sys.executable, "-m", "deploy.cli", "up", str(team), "--port",
                               str(port), "--out", str(tmp_path / "out")], stdout=o,
                              stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                              start_new_session=True)
    try:
        end = time.monotonic() + 60
        while "step 2/30 done" not in out.read_text(errors="replace"):
            assert up.poll() is None and time.monotonic() < end, out.read_text()
            time.sleep(0.1)
        p = subprocess.run([sys.executable, "-m", "deploy.cli", "fault", str(team), "set",
                            "--drop", "0.2", "--duration", "2"],
                           capture_output=True, text=True, timeout=60, env=env)
        assert p.returncode == 0, p.stderr
        assert f"127.0.0.1:{port}" in p.stdout + p.stderr  # not the team file's 7447
        assert "no keys" not in p.stderr  # signed with the mission's own operator key
        end = time.monotonic() + 30
        while not re.search(r"fault command set at (red|green)", out.read_text()):
            assert up.poll() is None and time.monotonic() < end, out.read_text()
            time.sleep(0.1)
        assert up.wait(timeout=180) == 0, out.read_text()
        assert "rejected" not in re.sub(r"0 rejected|rejected messages: none", "",
                                        out.read_text())
    finally:
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGTERM)
            up.wait(timeout=15)
    assert running.find(team.stem) is None  # withdrawn at exit


@pytest.mark.processes
def test_fault_without_the_key_is_refused_and_says_why_and_run_dir_finds_the_mission(tmp_path):
    """`miucb up --port 0 --out DIR` of a signed mission, and tools whose own $MIUCB_RUN_DIR
    knows nothing of it: `fault --run DIR --insecure` (no key) exits 1, naming the robots that
    refused and why; with another mission's key it exits 1, the answers not verifying; `fault
    --run DIR` takes DIR's endpoint and key and exits 0, applied by both. A monitor started
    before the `up` (by mission name) finds it once announced, and a recorder started before
    it with `--run DIR` waits for it; both end by themselves with the mission."""
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", mission={"steps": 40},
                      planner={"iterations": 200, "rounds": 2},
                      runtime={"min_step_seconds": 0.4})  # paced: faults go in while it runs
    clean = {k: v for k, v in os.environ.items() if k not in ("MIUCB_KEY", "MIUCB_KEY_FILE")}
    assert not any(k.startswith("MIUCB_ID") for k in clean)
    up_env = {**clean, running.RUN_DIR_ENV: str(tmp_path / "announced")}
    tool_env = {**clean, running.RUN_DIR_ENV: str(tmp_path / "elsewhere")}
    run = tmp_path / "out"
    up_out, mon_out, mon_err = tmp_path / "up.out", tmp_path / "mon.out", tmp_path / "mon.err"
    with open(mon_out, "wb") as o, open(mon_err, "wb") as e:
        mon = subprocess.Popen([sys.executable, "-m", "deploy.cli", "monitor", "--team",
                                str(team)], stdout=o, stderr=e, env=up_env,
                               start_new_session=True)
    rec_err, mcap = tmp_path / "rec.err", tmp_path / "m.mcap"
    with open(rec_err, "wb") as e:
        rec = subprocess.Popen([sys.executable, "-m", "deploy.cli", "record", "--run", str(run),
                                "-o", str(mcap)], stdout=subprocess.DEVNULL, stderr=e,
                               env=tool_env, start_new_session=True)
    up = None

    def fault(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "deploy.cli", "fault", "--run", str(run),
                               *args], capture_output=True, text=True, timeout=60, env=tool_env)

    try:
        end = time.monotonic() + 60  # "started before": the recorder waits before `up` starts
        while "waiting for a 'miucb up'" not in rec_err.read_text(errors="replace"):
            assert rec.poll() is None and time.monotonic() < end, rec_err.read_text()
            time.sleep(0.1)
        with open(up_out, "wb") as o:
            up = subprocess.Popen([sys.executable, "-m", "deploy.cli", "up", str(team),
                                   "--port", "0", "--out", str(run)], stdout=o,
                                  stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                  env=up_env, start_new_session=True)
        end = time.monotonic() + 60
        while "step 2/40 done" not in up_out.read_text(errors="replace"):
            assert up.poll() is None and time.monotonic() < end, up_out.read_text()
            time.sleep(0.1)
        endpoint = running.find_run(run).endpoint

        p = fault("--insecure", "set", "--drop", "0.2")  # no key
        assert p.returncode == 1, (p.stdout, p.stderr)
        assert re.search(r"refused by green, red: auth:unsigned: ", p.stderr), p.stderr
        assert "this mission is signed: give its keys (--keys DIR, or --run DIR" in p.stderr
        assert "applied" not in p.stdout and f"via {endpoint}" in p.stdout

        other = write_key_dir(tmp_path / "other", new_keys(["red", "green"]))
        p = fault("--keys", str(other), "set", "--drop", "0.2")
        assert p.returncode == 1, (p.stdout, p.stderr)
        assert "the answers of green, red do not verify with this key" in p.stderr, p.stderr

        p = fault("set", "--drop", "0.2", "--duration", "1")  # DIR's keys
        assert p.returncode == 0, (p.stdout, p.stderr)
        assert "applied by green, red" in p.stdout and f"via {endpoint}" in p.stdout
        assert p.stderr == ""

        assert up.wait(timeout=180) == 0, up_out.read_text()
        assert mon.wait(timeout=60) == 0, mon_err.read_text()  # by itself, at the end
        assert rec.wait(timeout=60) == 0, rec_err.read_text()
    finally:
        for proc in (up, mon, rec):
            if proc is not None and proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                proc.wait(timeout=15)
    err = mon_err.read_text()
    assert f"subscribed to miucb/{team.stem}/** as a client of {endpoint}" in err, err
    assert "the mission is over" in err
    # the monitor saw the robots refuse, then apply
    assert "refused fault command set" in mon_out.read_text()
    assert not (run / running.RUN_FILE).exists()  # withdrawn at exit
    err = rec_err.read_text()
    assert f"waiting for a 'miucb up' in {run}" in err and "the mission is over" in err, err
    from mcap.reader import make_reader

    with open(mcap, "rb") as f:
        acks = [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages()
                if ch.topic.endswith("/fault_ack")]
    assert {a["robot"] for a in acks if not a["applied"]} == {"red", "green"}, acks
    assert {a["robot"] for a in acks if a["applied"]} == {"red", "green"}, acks
