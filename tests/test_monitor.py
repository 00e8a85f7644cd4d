"""`miucb monitor` and `miucb record` attached to a real mission of processes, and the monitor's
answer to junk on a mission key. Every process started here is ended by its PID."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import msgpack
import pytest

from deploy.monitor import classify, decode_sample, format_json, format_line
from miucb_agent.protocol import StateMsg
from miucb_world.kernel.zenoh_bus import ZenohBus, free_port, zenoh_config

from .conftest import TEAMS
from .procs import Team, cli, stop_all, wait_for, write_team

MISSION = "paper-two-robots"
ROBOTS = ["red", "green"]
# long enough (about 30 s on a 2-core machine; 40 steps of 600 iterations on the 20x20 map
# ended before the monitor did under load) that the mission is still running while the
# monitor, started after step 1, attaches, watches for 2.5 s and stops
MEDIUM = dict(mission={"steps": 40}, planner={"iterations": 1500, "rounds": 2})


def spawn(args: list[str], out: Path) -> subprocess.Popen:
    with open(out.with_suffix(".out"), "wb") as o, open(out.with_suffix(".err"), "wb") as e:
        return subprocess.Popen(args, stdout=o, stderr=e, start_new_session=True)



def text(path: Path) -> str:
    return path.read_text() if path.exists() else ""


@pytest.mark.processes
def test_monitor_and_record_a_running_mission(tmp_path):
    from mcap.reader import make_reader

    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", **MEDIUM)
    mon_base, rec_base, mcap = tmp_path / "monitor", tmp_path / "record", tmp_path / "m.mcap"
    procs: list[subprocess.Popen] = []
    try:
        with Team(team, tmp_path, 1, ROBOTS) as t:
            world = t.start_world()
            for r in ROBOTS:
                t.start_agent(r)
            wait_for(lambda: f"step 1/{MEDIUM['mission']['steps']} done" in t.log("world"), 20,
                     "the mission's first step")
            # the mission is under way: attach a recorder, then a monitor
            rec = spawn(cli("record", "-o", str(mcap), "--team", str(team), "--connect",
                            t.endpoint), rec_base)
            procs.append(rec)
            wait_for(lambda: "recording" in text(rec_base.with_suffix(".err")), 10,
                     "the recorder to subscribe")
            mon = spawn(cli("monitor", "--json", "--mission", MISSION, "--connect", t.endpoint,
                            "--duration", "2.5"), mon_base)
            procs.append(mon)
            assert mon.wait(timeout=15) == 0, text(mon_base.with_suffix(".err"))
            mission_still_running = world.poll() is None
            os.kill(rec.pid, signal.SIGTERM)  # the recorder stops on SIGTERM, file finished
            assert rec.wait(timeout=10) == 0, text(rec_base.with_suffix(".err"))
            codes = t.wait_all(timeout=180)  # a bound against a hang, not a speed test
            assert all(c == 0 for c in codes.values()), (codes, t.log("world"))
            results = json.loads(t.results.read_text())
    finally:
        stop_all(procs)
    assert results["completed"] is True  # watching changed nothing
    assert mission_still_running, "the monitor should have stopped before the mission ended"

    lines = text(mon_base.with_suffix(".out")).splitlines()
    objs = [json.loads(line) for line in lines]  # every line is one JSON object
    assert objs, text(mon_base.with_suffix(".err"))
    assert not [o for o in objs if "error" in o], [o for o in objs if "error" in o][:3]
    seen = {(o.get("robot"), o["kind"]) for o in objs}
    for r in ROBOTS:
        for kind in ("PlanMsg", "ReadingMsg", "StateMsg"):
            assert (r, kind) in seen, (r, kind, sorted(seen, key=str))
    assert (None, "Clock") in seen and (None, "Status") in seen
    assert all(o["key"].startswith(f"miucb/{MISSION}/") for o in objs)
    reading = next(o for o in objs if o["kind"] == "ReadingMsg")
    assert "scout_cells" not in reading["msg"] and "n_scout_cells" in reading["msg"]
    stopped = "messages (0 undecodable)" in text(mon_base.with_suffix(".err"))
    assert stopped, text(mon_base.with_suffix(".err"))

    monitor_keys = {o["key"] for o in objs}
    with open(mcap, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None  # the file was finished (summary section written)
        topics = {ch.topic: ch for ch in summary.channels.values()}
        n = 0
        for schema, channel, message in reader.iter_messages():
            assert channel.message_encoding == "json"
            assert schema is not None and schema.encoding == "jsonschema"
            data = json.loads(message.data)
            assert data["v"] == 1
            n += 1
    # the recorder attached before the monitor and stopped after it
    assert monitor_keys <= set(topics), monitor_keys - set(topics)
    for key, ch in topics.items():
        assert ch.schema_id in summary.schemas, key
        sch = summary.schemas[ch.schema_id]
        model = classify(key).model
        assert model is not None and sch.name == f"miucb.{model.__name__}", (key, sch.name)
        props = json.loads(sch.data)["properties"]
        assert set(props) == set(model.model_fields), key
    assert "_miucb/rejected" not in topics
    assert n == sum(summary.statistics.channel_message_counts.values()) > len(objs) / 2


@pytest.mark.processes
def test_monitor_and_record_stop_by_themselves_when_the_mission_is_over(tmp_path):
    """No --duration: both end on their own (exit 0, the recording finished) once the world's
    clock says the mission is done."""
    from mcap.reader import make_reader

    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", mission={"steps": 8},
                      planner={"iterations": 300, "rounds": 2})
    mon_base, rec_base, mcap = tmp_path / "monitor", tmp_path / "record", tmp_path / "m.mcap"
    procs: list[subprocess.Popen] = []
    try:
        with Team(team, tmp_path, 1, ROBOTS) as t:
            rec = spawn(cli("record", "-o", str(mcap), "--team", str(team), "--connect",
                            t.endpoint), rec_base)
            mon = spawn(cli("monitor", "--json", "--mission", MISSION, "--connect",
                            t.endpoint), mon_base)
            procs += [rec, mon]
            t.start_world()
            for r in ROBOTS:
                t.start_agent(r)
            codes = t.wait_all(timeout=180)  # a bound against a hang, not a speed test
            assert all(c == 0 for c in codes.values()), (codes, t.log("world"))
            # a bound against a hang: they stop a moment after the end, not at 60 s
            assert mon.wait(timeout=60) == 0, text(mon_base.with_suffix(".err"))
            assert rec.wait(timeout=60) == 0, text(rec_base.with_suffix(".err"))
    finally:
        stop_all(procs)
    for base in (mon_base, rec_base):
        assert "the mission is over" in text(base.with_suffix(".err"))
    objs = [json.loads(line) for line in text(mon_base.with_suffix(".out")).splitlines()]
    assert any(o["kind"] == "Clock" and o["msg"]["state"] == "done" for o in objs)
    with open(mcap, "rb") as f:
        assert make_reader(f).get_summary() is not None  # finished, not cut off


@pytest.mark.processes
def test_monitor_reports_garbage_and_stops_on_sigint_and_sigterm(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    junk = {
        f"miucb/{MISSION}/robot/red/plan": b"\xc1 not msgpack",
        f"miucb/{MISSION}/world/status": msgpack.packb({"v": 1, "step": "seven"}),
        f"miucb/{MISSION}/robot/green/state": msgpack.packb({"v": 9}),
        f"miucb/{MISSION}/something/else": b"hello",
    }
    lines_b, json_b = tmp_path / "lines", tmp_path / "json"
    bus = ZenohBus(zenoh_config(mode="peer", listen=[ep]))  # stands in for the world
    procs: list[subprocess.Popen] = []
    try:
        procs.append(spawn(cli("monitor", "--connect", ep), lines_b))
        procs.append(spawn(cli("monitor", "--json", "--connect", ep), json_b))
        wait_for(lambda: all("subscribed" in text(b.with_suffix(".err"))
                             for b in (lines_b, json_b)), 15, "the monitors to subscribe")

        def all_shown() -> bool:
            return all(text(b.with_suffix(".out")).count("\n") >= len(junk)
                       for b in (lines_b, json_b))

        deadline = time.monotonic() + 6
        while not all_shown() and time.monotonic() < deadline:
            for key, payload in junk.items():  # repeated: subscriptions take a moment to spread
                bus.publish(key, payload)
            time.sleep(0.2)
        procs[0].send_signal(signal.SIGINT)  # Ctrl-C: a clean stop, session closed
        procs[1].send_signal(signal.SIGTERM)  # likewise
        assert procs[0].wait(timeout=10) == 0
        assert procs[1].wait(timeout=10) == 0
    finally:
        bus.close()
        stop_all(procs)
    out = text(lines_b.with_suffix(".out"))
    err = text(lines_b.with_suffix(".err")) + text(json_b.with_suffix(".err"))
    assert "Traceback" not in err, err
    ends = re.findall(r"(\d+) messages \((\d+) undecodable\)", err)  # both ended cleanly
    assert len(ends) == 2 and all(a == b and int(a) >= len(junk) for a, b in ends), err
    assert f"miucb/{MISSION}/robot/red/plan UNDECODABLE as PlanMsg" in out, out
    assert "PlanMsg: not msgpack" in out
    assert "UNDECODABLE as Status" in out and "step: Input should be a valid integer" in out
    assert "StateMsg: schema version 9" in out
    assert "something/else UNDECODABLE" in out and "no schema for this key" in out
    objs = [json.loads(line) for line in text(json_b.with_suffix(".out")).splitlines()]
    errors = {o["key"]: o for o in objs}
    assert set(errors) == set(junk)
    assert all("error" in o and "msg" not in o for o in objs)
    assert errors[f"miucb/{MISSION}/robot/red/plan"]["kind"] == "PlanMsg"
    assert errors[f"miucb/{MISSION}/something/else"]["kind"] is None


@pytest.mark.processes
def test_record_with_the_key_keeps_only_what_verifies(tmp_path):
    from mcap.reader import make_reader

    from miucb_world.kernel.keys import Keyring, new_master_key, write_key_file
    from miucb_world.kernel.security import SignedBus

    master = new_master_key()
    key_file = write_key_file(tmp_path / "m.key", master)
    ep = f"tcp/127.0.0.1:{free_port()}"
    raw = ZenohBus(zenoh_config(mode="peer", listen=[ep]))  # stands in for the robots
    signed = SignedBus(raw, "robot:red", Keyring(master, MISSION, ROBOTS))
    key = f"miucb/{MISSION}/robot/red/state"

    def state(step: int) -> bytes:
        m = StateMsg(robot="red", roles=["scout", "task"], step=step, pose=(1.0, 2.0),
                     distance=0.0, iterations_per_s=1.0, plan_age_s=0.0, msgs_in=0, msgs_out=0)
        return msgpack.packb(m.model_dump(mode="python"))

    base, mcap = tmp_path / "record", tmp_path / "r.mcap"
    rec = spawn(cli("record", "-o", str(mcap), "--mission", MISSION, "--connect", ep,
                    "--key-file", str(key_file), "--duration", "4"), base)
    try:
        wait_for(lambda: "recording" in text(base.with_suffix(".err")), 15, "the recorder")
        deadline = time.monotonic() + 2.5
        while time.monotonic() < deadline:
            signed.publish(key, state(1))  # signed by red: recorded
            raw.publish(key, state(99))  # unsigned, by anyone: left out
            time.sleep(0.1)
        assert rec.wait(timeout=20) == 0, text(base.with_suffix(".err"))
    finally:
        raw.close()
        stop_all([rec])
    err = text(base.with_suffix(".err"))
    left = re.search(r"(\d+) unverified left out", err)
    assert left and int(left[1]) >= 5, err
    with open(mcap, "rb") as f:
        steps = [json.loads(m.data)["step"] for _, ch, m in make_reader(f).iter_messages()
                 if ch.topic == key]
    assert steps and set(steps) == {1}, steps


def test_decoding_in_process():
    key = f"miucb/{MISSION}/robot/red/state"
    m = StateMsg(robot="red", roles=["scout", "task"], step=3, pose=(1.0, 2.0), distance=5.0,
                 iterations_per_s=900.0, plan_age_s=0.1, msgs_in=4, msgs_out=5,
                 faults={"drop": 2}, confirmed=1)
    s = decode_sample(0.0, key, msgpack.packb(m.model_dump(mode="python")))
    assert s.msg == m and s.info.robot == "red" and s.info.mission == MISSION
    assert "state red step 3 at (1.0, 2.0)" in format_line(s) and "faults drop 2" in format_line(s)
    # a message claiming another robot than its key's is refused
    other = decode_sample(0.0, f"miucb/{MISSION}/robot/green/state",
                          msgpack.packb(m.model_dump(mode="python")))
    assert other.msg is None and "on the key of 'green'" in other.error
    assert json.loads(format_json(other))["error"] == other.error
    assert decode_sample(0.0, key, None).error == "StateMsg: empty payload"


def test_recorder_writes_decoded_models_and_never_a_secret(tmp_path):
    from mcap.reader import make_reader
    from pydantic import Field

    from deploy.record import McapRecorder, json_schema, record_json
    from miucb_world.kernel.wire import Message

    class Signed(Message):  # what a future authenticated message might look like
        robot: str
        step: int
        hmac: str = Field(default="", exclude=True)
        key_id: str = Field(default="", json_schema_extra={"secret": True})

    m = Signed(robot="red", step=2, hmac="s3cret-mac", key_id="k-77")
    assert json.loads(record_json(m)) == {"v": 1, "robot": "red", "step": 2}
    assert set(json_schema(Signed)["properties"]) == {"v", "robot", "step"}

    path = tmp_path / "unit.mcap"
    rec = McapRecorder(path, {"mission": MISSION})
    state = StateMsg(robot="red", roles=["task"], step=1, pose=(0.5, 0.5), distance=0.0,
                     iterations_per_s=1.0, plan_age_s=0.0, msgs_in=0, msgs_out=0)
    key = f"miucb/{MISSION}/robot/red/state"
    rec.add(decode_sample(1.5, key, msgpack.packb(state.model_dump(mode="python"))))
    rec.add(decode_sample(2.0, key, b"\xc1junk that must not be stored"))
    rec.finish()
    with open(path, "rb") as f:
        got = [(ch.topic, sch.name, m.log_time, json.loads(m.data))
               for sch, ch, m in make_reader(f).iter_messages()]
    assert got[0] == (key, "miucb.StateMsg", 1_500_000_000, state.model_dump(mode="json"))
    assert got[1][:3] == ("_miucb/rejected", "miucb.Rejected", 2_000_000_000)
    assert got[1][3]["key"] == key and got[1][3]["kind"] == "StateMsg"
    assert len(got) == 2 and "junk" not in json.dumps(got)  # rejected: key and reason only


def test_table_rows_from_state_and_status():
    from deploy.monitor import Table
    from miucb_world.kernel.wire import Clock, Status

    root = f"miucb/{MISSION}"
    m = StateMsg(robot="red", roles=["scout", "task"], step=3, pose=(1.0, 2.0), distance=5.0,
                 iterations_per_s=912.0, plan_age_s=0.3, msgs_in=40, msgs_out=12,
                 faults={"drop": 2, "dup": 1}, confirmed=1)
    st = Status(step=3, steps=6, confirmed=1, targets=3, alive=["green", "red"], acted=["red"])
    table = Table(["red", "green"])
    for key, msg in ((f"{root}/robot/red/state", m), (f"{root}/world/status", st)):
        table.add(decode_sample(0.0, key, msgpack.packb(msg.model_dump(mode="python"))))
    table.add(decode_sample(0.0, f"{root}/robot/red/plan", b"junk"))
    text_ = table.render()
    head, cols, red, green = text_.splitlines()
    assert "step 3/6" in head and "targets confirmed 1/3" in head and "1 undecodable" in head
    assert cols.split() == ["robot", "roles", "pose", "step", "it/s", "plan", "age", "in", "out",
                            "faults", "team", "conf", "heard"]
    for cell in ("red", "scout+task", "(1.0, 2.0)", "912", "0.3s", "40", "12", "drop 2 dup 1",
                 "ago"):
        assert cell in red, (cell, red)
    assert green.split() == ["green", "never"]
    assert "alive 2" in head
    # the injector's full counters: only the faults that happened, short
    full = dict.fromkeys(["inbound", "outbound", "dropped", "delayed", "duplicated", "reordered",
                          "partitioned", "commands", "invalid_commands"], 0)
    m2 = m.model_copy(update={"robot": "green", "roles": ["task"],
                              "faults": full | {"inbound": 900, "outbound": 80, "dropped": 7}})
    table.add(decode_sample(0.0, f"{root}/robot/green/state",
                            msgpack.packb(m2.model_dump(mode="python"))))
    rows = table.render().splitlines()
    assert "drop 7" in rows[3] and "inbound" not in rows[3] and "900" not in rows[3]
    assert max(len(r) for r in rows) <= 120, rows  # no wrapping in a normal terminal
    # after the mission, nobody is shown alive
    done = Clock(step=6, state="done", clock="lockstep")
    table.add(decode_sample(0.0, f"{root}/world/clock", msgpack.packb(done.model_dump())))
    head = table.render().splitlines()[0]
    assert "mission over" in head and "alive" not in head
