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

from deploy.watch.monitor import classify, decode_sample, format_json, format_line
from miucb_agent.protocol import ConfirmationMsg, StateMsg
from miucb_world.kernel.zenoh_bus import ZenohBus, free_port, zenoh_config

from .conftest import TEAMS
from .procs import Team, cli, stop_all, wait_for, write_team

MISSION = "paper-two-robots"
ROBOTS = ["red", "green"]
# long enough that the mission is still running while the monitor, started after step 1,
# attaches, watches for 2.5 s and stops: the world paces its steps (at least 10 s for the 40,
# which all run), so this holds however fast the planner (the compiled walk ran 40 unpaced
# steps of 1,500 rollouts before the monitor was done)
MEDIUM = dict(mission={"steps": 40, "end_when_all_confirmed": False},
              planner={"iterations": 600, "rounds": 2},
              runtime={"min_step_seconds": 0.25})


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
    # each robot's state says what its process holds (deploy/bench/soak.py watches it grow)
    states = [o["msg"] for o in objs if o["kind"] == "StateMsg"]
    assert all(set(m["queues"]) == {"inbox", "outbox", "plans"} for m in states), states[:2]
    assert all(min(m["queues"].values()) >= 0 for m in states)
    assert max(m["queues"]["outbox"] for m in states) > 0  # it keeps what it published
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
        # the bus's keys; the Foxglove channels (tests/test_foxglove.py reads them) beside
        topics = {ch.topic: ch for ch in summary.channels.values()
                  if not ch.topic.startswith("/miucb/")}
        n = 0
        for schema, channel, message in reader.iter_messages(topics=list(topics)):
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
    counts = summary.statistics.channel_message_counts
    assert n == sum(counts[ch.id] for ch in topics.values()) > len(objs) / 2


def last_table(out: str) -> list[str]:
    """The last table `monitor --table` printed (it prints one a second, and one at the end)."""
    lines = out.splitlines()
    start = max(i for i, line in enumerate(lines) if line.startswith("mission "))
    return [line for line in lines[start:] if line.strip()]


@pytest.mark.processes
@pytest.mark.xdist_group("watched-mission")  # the session's fixture runs once
def test_monitor_and_record_stop_by_themselves_when_the_mission_is_over(watched_mission):
    """No --duration: both end on their own (exit 0, saying so, the recording finished) once
    the world's clock says the mission is done; the table's last word fits 120 columns, shows
    both robots done and each one's own confirmations (the world's credit, not the team's).
    The session's watched mission (tests/shared_mission.py): a recorder, a `monitor --json`
    and a `monitor --table` started before its world, a short mission in which green confirms
    two targets next to its start and red none."""
    from mcap.reader import make_reader

    m = watched_mission
    m.check()
    results = m.results
    for name in ("monitor", "record", "table"):  # each ended by itself, within 60 s of the end
        assert m.watchers[name] == 0, (m.watchers, m.err(name))
    said = (f"the mission is over: step {results['steps']}/8, {results['confirmed']}/3 "
            "targets confirmed")
    for name in ("monitor", "record", "table"):
        assert said in m.err(name), m.err(name)
    objs = [json.loads(line) for line in m.out("monitor").splitlines()]
    assert any(o["kind"] == "Clock" and o["msg"]["state"] == "done" for o in objs)
    with open(m.mcap, "rb") as f:
        assert make_reader(f).get_summary() is not None  # finished, not cut off

    out = m.out("table")
    assert max(len(line) for line in out.splitlines()) <= 120
    head, cols, *rows = last_table(out)
    assert "mission over" in head and "alive" not in head, head
    own = {r: sum(c["robot"] == r for c in results["confirmations"]) for r in ROBOTS}
    assert own == {"red": 0, "green": 2}, results["confirmations"]  # as the targets lie
    by_robot = {row.split()[0]: row.split() for row in rows}
    assert set(by_robot) == set(ROBOTS), rows
    for r in ROBOTS:
        assert by_robot[r][2] == "done", rows  # left the mission with its end, not "up"
        assert by_robot[r][-2] == str(own[r]), (r, rows)  # its own, not the team's 2


@pytest.mark.processes
def test_follow_waits_for_the_next_mission_and_records_each_in_its_own_file(tmp_path):
    """--follow: at the end of a mission monitor and record say so and wait; a second mission
    on the same endpoint is watched too, and recorded to FILE-2; Ctrl-C then stops both (0)."""
    from mcap.reader import make_reader

    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", mission={"steps": 4},
                      planner={"iterations": 200, "rounds": 2})
    mon_base, rec_base, mcap = tmp_path / "monitor", tmp_path / "record", tmp_path / "m.mcap"
    procs: list[subprocess.Popen] = []

    def errs() -> tuple[str, str]:
        return text(mon_base.with_suffix(".err")), text(rec_base.with_suffix(".err"))

    try:
        with Team(team, tmp_path, 1, ROBOTS) as t:
            mon = spawn(cli("monitor", "--json", "--follow", "--mission", MISSION, "--connect",
                            t.endpoint), mon_base)
            rec = spawn(cli("record", "-o", str(mcap), "--follow", "--team", str(team),
                            "--connect", t.endpoint), rec_base)
            procs += [mon, rec]
            for n in (1, 2):  # two missions, one after the other, on the same endpoint
                t.start_world()
                for r in ROBOTS:
                    t.start_agent(r)
                codes = t.wait_all(timeout=180)  # a bound against a hang
                assert all(c == 0 for c in codes.values()), (codes, t.log("world"))
                wait_for(lambda n=n: all(e.count("waiting for the next mission") == n
                                         for e in errs()), 60, f"the end of mission {n}")
                assert mon.poll() is None and rec.poll() is None, errs()  # still following
            for p in (mon, rec):
                p.send_signal(signal.SIGINT)
            assert mon.wait(timeout=20) == 0 and rec.wait(timeout=20) == 0, errs()
    finally:
        stop_all(procs)
    mon_err, rec_err = errs()
    assert mon_err.count("the mission is over") == 2 and "the next mission begins" in mon_err
    assert f"recording the next mission to {tmp_path / 'm-2.mcap'}" in rec_err, rec_err
    states = [o["msg"]["state"] for o in map(json.loads, text(mon_base.with_suffix(".out"))
                                             .splitlines()) if o["kind"] == "Clock"]
    # done, then a new mission's clock, then done again
    first_done = states.index("done")
    again = next(i for i in range(first_done, len(states)) if states[i] != "done")
    assert "done" in states[again:], states
    for path in (mcap, tmp_path / "m-2.mcap"):
        with open(path, "rb") as f:
            reader = make_reader(f)
            assert reader.get_summary() is not None, path  # each file finished
            clocks = [json.loads(m.data)["state"] for _, ch, m in reader.iter_messages()
                      if ch.topic.endswith("/world/clock")]
        assert clocks[0] != "done" and clocks[-1] == "done", (path, clocks)  # one mission


@pytest.mark.parametrize("who", ["watching tool", "agent"])
def test_a_session_is_back_soon_when_its_endpoint_returns(who):
    """The endpoint goes away (the world exits, or is restarted by `on_failure`), and returns
    3.2 s later. Zenoh's default back-off would try again only about 7 s after the loss (measured:
    3.8 s after the return), missing a short mission under --follow and stalling a resumed one;
    a watching tool's client (`open_client`) and an agent's peer session (configured as the
    agent process configures it) hear the new session's first samples within 1.5 s (measured:
    0.06 s; a retry every 0.1-0.25 s, with room for a loaded machine)."""
    from deploy.watch.client import open_client

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"

    def world() -> ZenohBus:
        return ZenohBus(zenoh_config(listen=[endpoint]))

    def session() -> ZenohBus:
        if who == "agent":
            return ZenohBus(zenoh_config(mode="peer", listen=["tcp/127.0.0.1:0"],
                                         connect=[endpoint]))
        return open_client([endpoint], deadline=time.monotonic() + 10)

    got: list[float] = []
    first = world()
    try:
        with session() as watcher:
            watcher.subscribe("t/follow/**", lambda k, p, a: got.append(time.monotonic()))
            first.close()
            time.sleep(3.2)  # the default back-off's tries: 1, 3, 7 s after the loss
            with world() as second:
                listening = time.monotonic()
                while not got and time.monotonic() - listening < 5.0:
                    second.publish("t/follow/clock", b"1")
                    time.sleep(0.02)
            assert got, "the session never came back"
            assert got[0] - listening < 1.5, f"back after {got[0] - listening:.2f} s"
    finally:
        first.close()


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

    from miucb_world.kernel.keys import new_keys, write_key_dir
    from miucb_world.kernel.security import SignedBus

    keys = new_keys(ROBOTS)
    keys_dir = write_key_dir(tmp_path / "keys", keys)
    ep = f"tcp/127.0.0.1:{free_port()}"
    raw = ZenohBus(zenoh_config(mode="peer", listen=[ep]))  # stands in for the robots
    signed = SignedBus(raw, "robot:red", keys.keyring(MISSION, ROBOTS, holds=["robot:red"]))
    key = f"miucb/{MISSION}/robot/red/state"

    def state(step: int) -> bytes:
        m = StateMsg(robot="red", roles=["scout", "task"], step=step, pose=(1.0, 2.0),
                     distance=0.0, iterations_per_s=1.0, plan_age_s=0.0, msgs_in=0, msgs_out=0)
        return msgpack.packb(m.model_dump(mode="python"))

    base, mcap = tmp_path / "record", tmp_path / "r.mcap"
    rec = spawn(cli("record", "-o", str(mcap), "--mission", MISSION, "--connect", ep,
                    "--keys", str(keys_dir), "--duration", "4"), base)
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
        got = [(ch.topic, json.loads(m.data)) for _, ch, m in make_reader(f).iter_messages()]
    steps = [d["step"] for topic, d in got if topic == key]
    assert steps and set(steps) == {1}, steps
    # what was left out is noted, as the monitor flags it: key and why, never the content
    notes = [d for topic, d in got if topic == "_miucb/rejected"]
    assert len(notes) == int(left[1]), (len(notes), err)
    assert all(n["key"] == key and n["kind"] == "StateMsg" and
               n["reason"].startswith("unverified: auth:unsigned") for n in notes), notes[:2]


def test_decoding_in_process():
    key = f"miucb/{MISSION}/robot/red/state"
    m = StateMsg(robot="red", roles=["scout", "task"], step=3, pose=(1.0, 2.0), distance=5.0,
                 iterations_per_s=900.0, plan_age_s=0.1, msgs_in=4, msgs_out=5,
                 faults={"drop": 2}, confirmed=1)
    s = decode_sample(0.0, key, msgpack.packb(m.model_dump(mode="python")))
    assert s.msg == m and s.info.robot == "red" and s.info.mission == MISSION
    line = format_line(s)
    assert "state red step 3 at (1.0, 2.0) m:" in line and "faults drop 2" in line
    # a confirmation's cells as places in metres with the team file's map (nx 20, 2 m cells),
    # else as the flat indices it carries
    c = _sample(f"miucb/{MISSION}/robot/red/confirmations",
                ConfirmationMsg(robot="red", step=7, cells=[200, 47]))
    assert format_line(c, (20, 2.0)).endswith(
        "confirmations red step 7: 2 target(s) at (1.0, 21.0) m [cell (0, 10)], "
        "(15.0, 5.0) m [cell (7, 2)]")
    assert format_line(c).endswith("2 target(s) at cells [200, 47]")
    # a message claiming another robot than its key's is refused
    other = decode_sample(0.0, f"miucb/{MISSION}/robot/green/state",
                          msgpack.packb(m.model_dump(mode="python")))
    assert other.msg is None and "on the key of 'green'" in other.error
    assert json.loads(format_json(other))["error"] == other.error
    assert decode_sample(0.0, key, None).error == "StateMsg: empty payload"


def test_recorder_writes_decoded_models_and_never_a_secret(tmp_path):
    from mcap.reader import make_reader
    from pydantic import Field

    from deploy.watch.record import McapRecorder, json_schema, record_json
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


def _sample(key: str, msg) -> object:
    return decode_sample(0.0, key, msgpack.packb(msg.model_dump(mode="python")))


def test_table_rows_from_state_and_status():
    from deploy.watch.monitor import Table
    from miucb_agent.protocol import ConfirmationMsg
    from miucb_world.kernel.wire import Clock, Status

    root = f"miucb/{MISSION}"
    m = StateMsg(robot="red", roles=["scout", "task"], step=3, pose=(1.0, 2.0), distance=5.0,
                 iterations_per_s=912.0, plan_age_s=0.3, msgs_in=40, msgs_out=12,
                 faults={"drop": 2, "dup": 1}, confirmed=2, credited=1)
    st = Status(step=3, steps=6, confirmed=2, targets=3, alive=["green", "red"], acted=["red"])
    table = Table(["red", "green"])
    for key, msg in ((f"{root}/robot/red/state", m), (f"{root}/world/status", st)):
        table.add(_sample(key, msg))
    table.add(decode_sample(0.0, f"{root}/robot/red/plan", b"junk"))
    head, cols, red, green = table.render().splitlines()
    assert "step 3/6" in head and "targets confirmed 2/3" in head and "1 undecodable" in head
    assert cols.split() == ["robot", "roles", "state", "pose", "(m)", "step", "it/s", "plan", "age",
                            "in", "out", "faults", "confirmed", "heard"]
    for cell in ("red", "scout+task", "up", "(1.0, 2.0)", "912", "0.3s", "40", "12",
                 "drop 2 dup 1", "0.0s"):
        assert cell in red, (cell, red)
    # its own confirmations (1), not its belief's count of the team's (2)
    assert red.split()[-2] == "1", red
    assert green.split() == ["green", "up", "never"]
    assert "alive 2" in head
    # the injector's full counters: only the faults that happened, short; rejections counted
    full = dict.fromkeys(["inbound", "outbound", "dropped", "delayed", "duplicated", "reordered",
                          "partitioned", "commands", "invalid_commands"], 0)
    m2 = m.model_copy(update={"robot": "green", "roles": ["task"], "credited": 0,
                              "faults": full | {"inbound": 900, "outbound": 80, "dropped": 7},
                              "rejected": {"auth:unsigned": 4}})
    table.add(_sample(f"{root}/robot/green/state", m2))
    rows = table.render().splitlines()
    assert "drop 7 rej 4" in rows[3] and "inbound" not in rows[3] and "900" not in rows[3]
    # a confirmation heard from green counts for green, even if its state says less
    table.add(_sample(f"{root}/robot/green/confirmations",
                      ConfirmationMsg(robot="green", step=3, cells=[44])))
    assert table.render().splitlines()[3].split()[-2] == "1"
    # red leaves: the world no longer lists it
    table.add(_sample(f"{root}/world/status", st.model_copy(update={"alive": ["green"]})))
    head, _, red, green = table.render().splitlines()
    assert red.split()[2] == "left" and green.split()[2] == "up"
    assert "alive 1" in head and "left 1" in head
    # after the mission, nobody is shown alive: who was there at the end is done
    done = Clock(step=6, state="done", clock="lockstep")
    table.add(_sample(f"{root}/world/clock", done))
    head, _, red, green = table.render().splitlines()
    assert "mission over" in head and "alive" not in head
    assert red.split()[2] == "left" and green.split()[2] == "done"


def test_table_fits_120_columns_for_a_big_team_with_every_fault():
    """Eight robots with long ids, every fault counter and rejections, a long mission name:
    no line over 120 characters (the faults column gives way first, cut with "…")."""
    from deploy.watch.monitor import WIDTH, Table
    from miucb_world.kernel.wire import Clock, Status

    name = "a-rather-long-mission-name-for-a-scale-test"
    robots = [f"scout-and-task-{i:02d}" for i in range(8)]
    table = Table(robots)
    faults = {"inbound": 123456, "outbound": 65432, "dropped": 12345, "delayed": 2345,
              "duplicated": 345, "reordered": 45, "partitioned": 6789, "out_of_range": 321,
              "commands": 3, "invalid_commands": 1}
    for r in robots:
        table.add(_sample(f"miucb/{name}/robot/{r}/state", StateMsg(
            robot=r, roles=["scout", "task"], step=123, pose=(100.25, 100.75), distance=5.0,
            iterations_per_s=123456.0, plan_age_s=12.3, msgs_in=1234567, msgs_out=123456,
            faults=faults, rejected={"auth:forged": 99}, confirmed=12, credited=3)))
    table.add(_sample(f"miucb/{name}/world/status", Status(
        step=123, steps=1000, confirmed=24, targets=40, alive=robots[:6], acted=[])))
    table.add(_sample(f"miucb/{name}/world/clock", Clock(step=123, state="running",
                                                         clock="lockstep")))
    lines = table.render().splitlines()
    assert len(lines) == 2 + len(robots)
    assert max(len(line) for line in lines) <= WIDTH, "\n".join(lines)
    assert "…" in lines[2]  # the faults summary was cut to fit, not wrapped
    assert [line.split()[2] for line in lines[2:]] == ["up"] * 6 + ["left"] * 2
    assert f"mission {name}" in lines[0] and "step 123/1000" in lines[0]


def test_mission_end_then_the_next_mission():
    """The watching tools' end of a mission: "over" at the world's first done clock, finished
    AFTER_END seconds later (once), and with --follow the next mission at its first clock that
    is not done; a repeated done changes nothing."""
    from deploy.watch import loop as watch
    from miucb_world.kernel.wire import Clock, Status

    end = watch.MissionEnd()
    running = Clock(step=3, state="running", clock="lockstep")
    done = Clock(step=8, state="done", clock="lockstep")
    assert end.see(running) is None and not end.passed()
    end.see(Status(step=8, steps=8, confirmed=2, targets=3, alive=["red"], acted=[]))
    assert end.see(done) == "over" and end.see(done) is None
    end.at -= watch.AFTER_END  # as if that long had passed
    assert end.passed() and not end.passed() and end.finished
    assert end.said() == "the mission is over: step 8/8, 2/3 targets confirmed"
    assert end.see(done) is None  # the old world's last repeats
    assert end.see(Clock(step=0, state="waiting", clock="lockstep")) == "next"
    assert not end.finished and end.at is None and end.said() == "the mission is over"


def test_fault_commands_and_answers_decode_and_read():
    from deploy.watch.monitor import summary
    from miucb_agent.fault_rules import FaultAck, FaultCommand, FaultRule

    cmd = FaultCommand(op="set", rules=[FaultRule(drop=0.3)], robots=["red"], id="c1")
    s = _sample(f"miucb/{MISSION}/control/faults", cmd)
    assert s.msg == cmd and s.info.mission == MISSION and s.info.topic == "faults"
    assert summary(cmd) == "fault command c1: set drop 0.3 at red"
    no = FaultAck(robot="red", id="c1", op="set", applied=False, reason="auth:unsigned: x")
    assert summary(no) == "fault_ack red: refused fault command set c1: auth:unsigned: x"
