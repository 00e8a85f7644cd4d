"""The mission in Foxglove's well-known schemas (`deploy/watch/foxglove_channels.py`): written by
`miucb record` into its MCAP file from a real mission, and served live by `miucb monitor
--foxglove` over the SDK's WebSocket server; every message read back is decoded against the
protobuf schema that came with it (the SDK's), with mcap-protobuf-support's decoder. Every
process started here is ended by its PID."""

from __future__ import annotations

import base64
import json
import re
import struct
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from foxglove import messages as fm
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory

from deploy.teamfile import load_team
from deploy.watch.foxglove_channels import (
    BELIEF,
    LOG,
    OBSTACLES,
    PLANS,
    ROBOTS,
    SCHEMAS,
    SENSORS,
    TARGETS,
    TRAJECTORIES,
    FoxgloveView,
)
from deploy.watch.samples import decode_sample
from miucb_agent.core import reading_from, team_belief
from miucb_agent.protocol import ConfirmationMsg, ReadingMsg, StateMsg
from miucb_world.kernel.wire import Clock, encode

from .conftest import ROOT, TEAMS
from .procs import Team, cli, stop_all, wait_for, write_team

MISSION = "paper-two-robots"
ROBOT_IDS = ["red", "green"]


def decoder(name: str, encoding: str, data: bytes):
    """A decoder built from the schema a reader was given (name, encoding, FileDescriptorSet)."""
    dec = DecoderFactory().decoder_for(encoding, Schema(id=1, data=data, encoding=encoding,
                                                        name=name))
    assert dec is not None, (name, encoding)
    return dec


def sdk_decode(msg):
    """An SDK message encoded by the SDK and decoded with the SDK's schema for its class."""
    s = type(msg).get_schema()
    return decoder(s.name, s.encoding, bytes(s.data))(msg.encode())


def grid_values(g) -> np.ndarray:
    assert [f.name for f in g.fields] == ["p"] and g.cell_stride == 4
    return np.frombuffer(g.data, dtype="<f4")


def spawn(args: list[str], base: Path) -> subprocess.Popen:
    with open(base.with_suffix(".out"), "wb") as o, open(base.with_suffix(".err"), "wb") as e:
        return subprocess.Popen(args, stdout=o, stderr=e, start_new_session=True)


def text(path: Path) -> str:
    return path.read_text() if path.exists() else ""


# ---- the conversion alone ---------------------------------------------------------------------

def _sample(key: str, msg, t: float = 1000.0, unverified: str | None = None):
    s = decode_sample(t, f"miucb/{MISSION}/{key}", encode(msg))
    s.unverified = unverified
    return s


def test_the_view_draws_what_the_team_knows_and_only_that():
    """Readings fused as the robots fuse them; a target only once confirmed; what does not fit
    the team file, or does not verify, draws nothing and is logged; every message decodes
    against the SDK's schema."""
    from miucb_world.world import World

    scenario, _, _ = load_team(MISSION)
    view = FoxgloveView(scenario)
    world = World(scenario, 1)
    belief = team_belief(scenario, view.grid)
    outs = []
    red = scenario.robot("red")
    start = (float(red.start[0]), float(red.start[1]))
    outs += view.add(_sample("world/clock", Clock(step=0, state="running", clock="lockstep",
                                                  poses={"red": start})))
    reading = ReadingMsg.from_core(reading_from(world.sense("red", 0),
                                                 scenario.mission.task_reports_empty))
    assert reading.scout_cells and not reading.task_hits  # a look, no confirmation
    outs += view.add(_sample("robot/red/detections", reading))
    belief.fuse(reading.to_core())
    outs += view.add(_sample("world/clock", Clock(step=1, state="running", clock="lockstep")))
    grids = [sdk_decode(o.msg) for o in outs if o.topic == BELIEF]
    assert len(grids) == 2  # the prior at the start, then once the clock opened step 1
    assert grids[-1].column_count == scenario.map.size[0]
    assert grids[-1].cell_size.x == grids[-1].cell_size.y == scenario.map.cell
    np.testing.assert_allclose(grid_values(grids[-1]), belief.p.astype("<f4"))
    assert not [o for o in outs if o.topic == TARGETS]  # a scout's hits are not targets

    cell = int(np.flatnonzero(~view.grid.blocked_flat)[0])
    outs = view.add(_sample("robot/green/confirmations",
                            ConfirmationMsg(robot="green", step=1, cells=[cell])))
    (targets,) = [sdk_decode(o.msg) for o in outs if o.topic == TARGETS]
    assert [e.id for e in targets.entities] == [f"target/{cell}"]
    x, y = view.grid.centres[cell]
    pos = targets.entities[0].spheres[0].pose.position
    assert (pos.x, pos.y) == pytest.approx((x, y))
    assert "green, step 1" in targets.entities[0].texts[0].text

    bad = [_sample("robot/blue/state", StateMsg(  # not of this team
               robot="blue", roles=["task"], step=1, pose=(1.0, 1.0), distance=0.0,
               iterations_per_s=0.0, plan_age_s=0.0, msgs_in=0, msgs_out=0)),
           _sample("robot/red/confirmations",  # genuine-looking, but its signature failed
                   ConfirmationMsg(robot="red", step=1, cells=[cell + 1]),
                   unverified="auth:unsigned")]
    for s in bad:
        outs = view.add(s)
        assert [o.topic for o in outs] == [LOG], s.key
        log = sdk_decode(outs[0].msg)
        assert log.level == fm.LogLevel.Warning.value and "left out" in log.message
    assert view.ignored == 2 and list(view.targets) == [cell]


def test_obstacles_the_robots_must_discover_appear_once_sensed():
    scenario, _, _ = load_team("demo-perception")
    assert not scenario.map.obstacles_known
    view = FoxgloveView(scenario)
    red = scenario.robot("red")
    pose = (float(red.start[0]), float(red.start[1]))
    here = view.grid.cell_of(pose)
    near = [here + 1, here + scenario.map.size[0]]  # the cells east and north of it
    first = view.add(_sample("robot/red/detections", ReadingMsg(
        robot="red", seq=0, pose=pose, obstacle_cells=near)))
    drawn = [sdk_decode(o.msg) for o in first if o.topic == OBSTACLES]
    assert len(drawn) == 2 and drawn[0].entities == []  # none known at the start, then these
    cubes = drawn[1].entities[0].cubes
    assert sum(c.size.x * c.size.y for c in cubes) == pytest.approx(2 * scenario.map.cell ** 2)
    again = view.add(_sample("robot/red/detections", ReadingMsg(  # nothing new: not redrawn
        robot="red", seq=1, pose=pose, obstacle_cells=near[:1])))
    assert OBSTACLES not in {o.topic for o in again}
    assert view.belief.p[near].tolist() == [0.0, 0.0]


def test_the_layout_file_is_the_sdks_layout_of_these_channels():
    from deploy.watch.foxglove_layout import layout_json

    committed = (ROOT / "docs" / "foxglove-layout.json").read_text()
    assert committed == layout_json(), "regenerate: python3 -m deploy.watch.foxglove_layout"
    panels = json.loads(committed)["content"]["items"]
    three_d, log = (p["content"] for p in panels)
    assert three_d["panelType"] == "ThreeDee" and log["panelType"] == "Log"
    assert set(three_d["config"]["topics"]) == set(SCHEMAS) - {LOG}
    assert log["config"]["topicToRender"] == LOG


@pytest.mark.parametrize("argv, expected", [
    (["monitor", "--port", "9000"], "--port and --host go with --foxglove"),
    (["monitor", "--foxglove", "--mission", "nowhere"], "--foxglove draws the mission with its "
                                                        "team file: give --team FILE"),
])
def test_monitor_foxglove_arguments_are_one_line_exit_2(argv, expected, capsys):
    from deploy.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("miucb monitor: ") and err.count("\n") == 1 and expected in err, err


# ---- record: an MCAP file of a real mission ---------------------------------------------------

@pytest.mark.processes
@pytest.mark.xdist_group("watched-mission")  # the session's fixture runs once
def test_record_writes_every_foxglove_channel_of_a_real_mission(watched_mission):
    """The session's watched mission (tests/shared_mission.py): its recorder subscribed before
    the robots started, so it saw the whole mission; green confirms two targets, red none."""
    from mcap.reader import make_reader

    from deploy.plot.mission import load_run, replay

    m = watched_mission
    m.check()
    assert m.watchers["record"] == 0, m.err("record")  # it ended by itself, with the mission
    scenario, _, _ = load_team(str(m.team))
    results, mcap = m.results, m.mcap
    err = m.err("record")
    assert re.search(r"\d+ of them on Foxglove channels", err), err

    with open(mcap, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        fox = {ch.topic: ch for ch in summary.channels.values() if ch.topic in SCHEMAS}
        assert set(fox) == set(SCHEMAS), set(SCHEMAS) - set(fox)
        for topic, ch in fox.items():  # each channel carries the SDK's own schema
            want, got = SCHEMAS[topic].get_schema(), summary.schemas[ch.schema_id]
            assert (got.name, got.encoding, got.data) == (want.name, want.encoding,
                                                          bytes(want.data)), topic
            assert ch.message_encoding == "protobuf"
        by_topic: dict[str, list] = {t: [] for t in SCHEMAS}
        for _, channel, _, decoded in reader.iter_decoded_messages(topics=list(SCHEMAS)):
            by_topic[channel.topic].append(decoded)  # every message decodes with it
    counts = summary.statistics.channel_message_counts
    for topic, ch in fox.items():
        assert len(by_topic[topic]) == counts[ch.id] > 0, topic

    # the belief: one grid per step at least, the last one the team's final belief, as
    # rebuilt by replaying the run against the world (deploy/plot/mission.py)
    grids = by_topic[BELIEF]
    assert len(grids) >= results["steps"]
    nx, ny = scenario.map.size
    last = grids[-1]
    assert last.column_count == nx and len(last.data) == 4 * nx * ny
    _, final, _ = replay(scenario, load_run(m.team_run.results))
    np.testing.assert_allclose(grid_values(last), final.p.astype("<f4"), atol=1e-7)

    # robots, where the mission left them; each its sensors, trajectory and a plan
    final_poses = results["history"][-1]["poses"]
    robots = by_topic[ROBOTS][-1]
    assert sorted(e.id for e in robots.entities) == ["robot/green", "robot/red"]
    for e in robots.entities:
        p = e.cylinders[0].pose.position
        assert (p.x, p.y) == pytest.approx(final_poses[e.id.split("/")[1]], abs=1e-6)
        assert e.texts[0].text == e.id.split("/")[1] and e.frame_id == "map"
    sensors = {e.id: len(e.lines) for e in by_topic[SENSORS][-1].entities}
    assert sensors == {"sensors/red": 2, "sensors/green": 1}  # scout + task, task only
    trails = {e.id: e.lines[0].points for e in by_topic[TRAJECTORIES][-1].entities}
    for rid, (x, y) in final_poses.items():
        assert (trails[f"trajectory/{rid}"][-1].x,
                trails[f"trajectory/{rid}"][-1].y) == pytest.approx((x, y), abs=1e-6)
        assert len(trails[f"trajectory/{rid}"]) > 1
    assert {e.id for e in by_topic[PLANS][-1].entities} == {"plan/red", "plan/green"}
    blocked = int(np.asarray(scenario.map.blocked_mask()).sum())
    cubes = by_topic[OBSTACLES][-1].entities[0].cubes
    assert sum(c.size.x * c.size.y for c in cubes) == pytest.approx(
        blocked * scenario.map.cell ** 2)

    # the confirmed targets, and only those: as many as the world credited, where it did
    confirmed = {c["cell"]: c for c in results["confirmations"]}
    assert len(confirmed) == results["confirmed"] == 2  # the targets place two by green
    targets = by_topic[TARGETS][-1].entities
    assert sorted(e.id for e in targets) == sorted(f"target/{c}" for c in confirmed)
    for e in targets:
        c = confirmed[int(e.id.split("/")[1])]
        assert f"{c['robot']}, step {c['step']}" in e.texts[0].text
    untouched = set(results["target_cells"]) - set(confirmed)
    assert untouched and not {f"target/{c}" for c in untouched} & {e.id for e in targets}
    logs = [m.message for m in by_topic[LOG]]
    assert any("green confirmed" in m for m in logs) and any("clock done" in m for m in logs)


# ---- monitor --foxglove: a WebSocket client during a mission ----------------------------------

# paced (the world holds each lockstep step 0.5 s), so that the mission is still running while
# the client connects, subscribes and reads
PACED = dict(mission={"steps": 10}, planner={"iterations": 200, "rounds": 2},
             runtime={"min_step_seconds": 0.5})


class FoxgloveClient:
    """A Foxglove WebSocket protocol client (`websockets`): the server's advertisements,
    subscriptions, and message data decoded with each channel's advertised schema."""

    def __init__(self, url: str):
        from websockets.sync.client import connect

        self._connection = connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=10)
        self.channels: dict[int, dict] = {}
        self.subs: dict[int, dict] = {}
        self.info: dict | None = None

    def __enter__(self) -> FoxgloveClient:
        self.ws = self._connection.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self._connection.__exit__(*exc)

    def read(self, timeout: float):
        """The next message: a JSON op (dict), or a decoded (topic, message) for data."""
        m = self.ws.recv(timeout=timeout)
        if isinstance(m, str):
            op = json.loads(m)
            if op["op"] == "serverInfo":
                self.info = op
            elif op["op"] == "advertise":
                for ch in op["channels"]:
                    self.channels[ch["id"]] = ch
            return op
        assert m[0] == 0x01, m[:1]  # message data: opcode, subscription id, log time, payload
        sub, _t = struct.unpack_from("<IQ", m, 1)
        ch = self.subs[sub]
        return ch["topic"], ch["decode"](m[13:])

    def subscribe_all(self) -> None:
        subs = []
        for n, (cid, ch) in enumerate(sorted(self.channels.items()), start=1):
            data = base64.b64decode(ch["schema"])
            self.subs[n] = {**ch, "decode": decoder(ch["schemaName"], ch["schemaEncoding"],
                                                    data)}
            subs.append({"id": n, "channelId": cid})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))



@pytest.mark.processes
def test_monitor_serves_a_running_mission_to_a_foxglove_websocket_client(tmp_path):
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", **PACED)
    scenario = load_team(str(team))[0]
    prior = team_belief(scenario, FoxgloveView(scenario).grid).p.astype("<f4")
    base = tmp_path / "monitor"
    procs: list[subprocess.Popen] = []
    got: dict[str, list] = {}
    try:
        with Team(team, tmp_path, 1, ROBOT_IDS) as t:
            world = t.start_world()
            for r in ROBOT_IDS:
                t.start_agent(r)
            wait_for(lambda: "step 2/10 done" in t.log("world"), 60, "the mission's step 2")
            mon = spawn(cli("monitor", "--foxglove", "--port", "0", "--team", str(team),
                            "--connect", t.endpoint), base)  # attached mid-mission
            procs.append(mon)
            port: list[str] = []
            wait_for(lambda: port.extend(re.findall(r"ws://127\.0\.0\.1:(\d+)",
                                                    text(base.with_suffix(".err")))) or port,
                     30, "the monitor's WebSocket server")
            with FoxgloveClient(f"ws://127.0.0.1:{port[0]}") as client:
                while len(client.channels) < len(SCHEMAS):
                    client.read(timeout=10)
                assert {ch["topic"] for ch in client.channels.values()} == set(SCHEMAS)
                for ch in client.channels.values():  # advertised with the SDK's schemas
                    want = SCHEMAS[ch["topic"]].get_schema()
                    assert (ch["schemaName"], ch["encoding"]) == (want.name, "protobuf")
                    assert base64.b64decode(ch["schema"]) == bytes(want.data)
                client.subscribe_all()
                # the current picture at once (the monitor repeats it on subscribing; the
                # SDK reports each channel's subscription on its own, so some may come one
                # idle tick later), then the belief of the next steps, the readings since it
                # attached fused
                end = time.monotonic() + 30  # a bound against a hang
                drawn = (ROBOTS, OBSTACLES, SENSORS, TRAJECTORIES)
                while not all(t in got for t in drawn) or not any(
                        (grid_values(g) != prior).any() for g in got.get(BELIEF, [])):
                    assert time.monotonic() < end, {k: len(v) for k, v in got.items()}
                    m = client.read(timeout=10)
                    if isinstance(m, tuple):
                        got.setdefault(m[0], []).append(m[1])
                during = world.poll() is None
            codes = t.wait_all(timeout=180)
            assert all(c == 0 for c in codes.values()), (codes, t.log("world"))
            assert mon.wait(timeout=60) == 0, text(base.with_suffix(".err"))  # by itself
    finally:
        stop_all(procs)
    assert during, "the mission should still have been running while the client read"
    nx, ny = scenario.map.size
    for g in got[BELIEF]:
        p = grid_values(g)
        assert g.column_count == nx and len(p) == nx * ny
        assert p.min() >= 0 and p.max() <= 1
    robots = got[ROBOTS][-1]
    assert sorted(e.id for e in robots.entities) == ["robot/green", "robot/red"]
    for topic in (OBSTACLES, SENSORS, TRAJECTORIES):  # drawn at once, not only when changed
        assert topic in got, sorted(got)
    assert "the mission is over" in text(base.with_suffix(".err"))
