"""A running `miucb up` can be found by mission name (deploy/running.py): `miucb fault TEAMFILE`
reaches a mission started with `--port P` and signs with its key, with neither `--connect` nor
`--key-file`."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import pytest

from deploy import running
from miucb_world.kernel.zenoh_bus import free_port

from .conftest import TEAMS
from .procs import alive, write_team


def test_announce_find_withdraw(tmp_path, monkeypatch):
    monkeypatch.setenv(running.RUN_DIR_ENV, str(tmp_path / "run"))
    assert running.find("m") is None
    entry = running.announce("m", "tcp/127.0.0.1:9", tmp_path / "k.key", tmp_path / "out")
    assert (tmp_path / "run").stat().st_mode & 0o777 == 0o700
    found = running.find("m")
    assert found is not None and found.endpoint == "tcp/127.0.0.1:9"
    assert found.key_file == str((tmp_path / "k.key").resolve()) and found.pid == os.getpid()
    assert running.find("other") is None
    running.withdraw(entry)
    assert running.find("m") is None and not entry.exists()


@pytest.mark.processes
def test_an_entry_whose_launcher_is_gone_is_ignored(tmp_path, monkeypatch):
    monkeypatch.setenv(running.RUN_DIR_ENV, str(tmp_path))
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    (tmp_path / "m.json").write_text(
        f'{{"mission": "m", "endpoint": "tcp/127.0.0.1:9", "pid": {p.pid}, "key_file": null}}')
    assert not alive(p.pid) and running.find("m") is None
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
        assert "no mission key" not in p.stderr  # signed with the mission's own key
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
