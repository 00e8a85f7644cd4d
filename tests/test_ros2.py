"""ROS 2 sees and follows the mission (deploy/watch/ros2): `miucb ros2` and `miucb record --ros2`
against a real mission of processes, read by real rclpy subscriber nodes in their own processes
(`deploy.watch.ros2.listen`) and by rosbags; the map frame of a map_server map; the one-line
refusals. DDS discovery is kept on this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) in a
domain of this test run's own. Every process started here is ended by its PID."""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from deploy.teamfile import load_team
from deploy.watch.ros2.messages import (
    BELIEF_TOPIC,
    MARKERS_TOPIC,
    ROSOUT,
    STORE,
    RosView,
    goal_topic,
    node_name,
    occupancy,
    path_topic,
    plan_topic,
    pose_topic,
    topics,
)
from deploy.watch.samples import decode_sample
from miucb_world.kernel.wire import Clock, encode

from .conftest import ROOT, TEAMS
from .procs import cli, stop_all, wait_for, write_team
from .test_chaos import Up

pytest.importorskip("rclpy")  # the ros2 extra; `.[dev]` installs it
# on one worker, so that the module's paced mission (`bridged`) runs once, not per worker
pytestmark = pytest.mark.xdist_group("ros2-mission")

ROBOTS = ["red", "green"]
DOMAIN = random.Random(os.getpid()).randrange(30, 200)
ROS_ENV = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
           "ROS_DOMAIN_ID": str(DOMAIN), "PYTHONPATH": str(ROOT)}


def spawn(args: list[str], base: Path) -> subprocess.Popen:
    with open(f"{base}.out", "wb") as o, open(f"{base}.err", "wb") as e:
        return subprocess.Popen(args, stdout=o, stderr=e, stdin=subprocess.DEVNULL, env=ROS_ENV,
                                cwd=ROOT, start_new_session=True)


def listener(team: Path, out: Path, join_on: Path | None = None) -> subprocess.Popen:
    """A listener process; with `join_on`, started now but joining ROS 2 only once that file
    exists (`joined` waits for it)."""
    p = spawn([sys.executable, "-m", "deploy.watch.ros2.listen", str(team), str(out), str(DOMAIN),
               *(["--join-on", str(join_on)] if join_on else [])], out.with_suffix(""))
    return p if join_on else joined(p, out)


def joined(p: subprocess.Popen, out: Path) -> subprocess.Popen:
    wait_for(lambda: Path(f"{out}.ready").exists() or p.poll() is not None, 60,
             "the listener's subscriptions")
    assert p.poll() is None, Path(f"{out.with_suffix('')}.err").read_text()
    return p


def heard(p: subprocess.Popen, out: Path) -> dict:
    """Stop a listener; what it received."""
    p.send_signal(signal.SIGTERM)
    p.wait(timeout=30)
    return json.loads(out.read_text())


@pytest.fixture(scope="module")
def bridged(tmp_path_factory) -> SimpleNamespace:
    """One paced mission of paper-two-robots-faithful through `miucb up`, with `miucb ros2
    --follow` and `miucb record --ros2` attached before it starts, a listener that joins at
    step 2 and one that joins after the mission is over (the bridge still up). The mid listener's
    process starts with the bridge and joins ROS 2 (context, node, subscriptions) when step 2 is
    done (listen --join-on), so no interpreter start-up comes between (a loaded CI machine once
    took over 4 s of steps for it, leaving 7 goals to check, not 8, at 1 s a step from step 4).
    Paced at 0.75 s a step: the join took 1.1 s on a loaded machine (load 17), and at least ten
    of the 14 steps left remain after it if it takes up to 3 s. The late listener's process, too,
    starts with the bridge and joins once the bridge has seen the end."""
    tmp = tmp_path_factory.mktemp("ros2")
    team = write_team(tmp, TEAMS / "paper-two-robots-faithful.yaml",
                      runtime={"min_step_seconds": 0.75})  # 12 s: the mid listener joins early
    up = Up(tmp, team)
    run = str(up.out_dir)
    procs: list[subprocess.Popen] = []
    try:
        bridge = spawn(cli("ros2", "--run", run, "--team", str(team), "--follow",
                           "--domain-id", str(DOMAIN)), tmp / "bridge")
        bag = tmp / "bag"
        recorder = spawn(cli("record", "--ros2", str(bag), "--run", run, "--team", str(team)),
                         tmp / "record")
        mid = listener(team, tmp / "mid.json", join_on=tmp / "mid.go")
        late = listener(team, tmp / "late.json", join_on=tmp / "late.go")
        procs += [bridge, recorder, mid, late]
        with up:
            up.wait_for(r"step 2/16 done", 120)
            (tmp / "mid.go").write_text("go\n")
            joined(mid, tmp / "mid.json")
            code = up.wait(timeout=180)
            text = up.text() + up.stderr.read_text()
        assert code == 0, text
        assert recorder.wait(timeout=60) == 0, (tmp / "record.err").read_text()
        wait_for(lambda: "the mission is over" in (tmp / "bridge.err").read_text(), 30,
                 "the bridge seeing the end")
        (tmp / "late.go").write_text("go\n")
        joined(late, tmp / "late.json")
        latched = {BELIEF_TOPIC, MARKERS_TOPIC, *(path_topic(r) for r in ROBOTS),
                   *(plan_topic(r) for r in ROBOTS), *(goal_topic(r) for r in ROBOTS)}
        wait_for(lambda: (tmp / "late.json").exists() and latched <= set(
            json.loads((tmp / "late.json").read_text())), 60, "the latched messages")
        time.sleep(1.0)  # and nothing more comes: checked below (one of each)
        got = SimpleNamespace(mid=heard(mid, tmp / "mid.json"),
                              late=heard(late, tmp / "late.json"))
        bridge.send_signal(signal.SIGTERM)
        got.bridge_code = bridge.wait(timeout=30)
        got.bridge_err = (tmp / "bridge.err").read_text()
        got.record_err = (tmp / "record.err").read_text()
    finally:
        stop_all(procs)
    scenario = load_team(str(team))[0]
    from deploy.plot.mission import load_run, replay

    _, final, _ = replay(scenario, load_run(up.out_dir))
    got.final = occupancy(final.p, final.blocked).tolist()
    got.results = json.loads((up.out_dir / "results.json").read_text())
    got.scenario, got.bag = scenario, bag
    return got


@pytest.mark.processes
def test_a_subscriber_joining_mid_mission_gets_every_topic_and_the_team_belief(bridged):
    b = bridged
    assert b.bridge_code == 0, b.bridge_err
    got = b.mid
    assert set(got) == set(topics(b.scenario)), set(topics(b.scenario)) ^ set(got)
    grid = got[BELIEF_TOPIC]
    nx, ny = b.scenario.map.size
    assert (grid["width"], grid["height"], grid["resolution"], grid["frame"]) == (
        nx, ny, b.scenario.map.cell, "map")
    assert grid["origin"] == [0.0, 0.0]  # a plain grid: the map frame's origin
    assert grid["data"] == b.final  # the replayed team belief, cell for cell
    assert sum(v == 100 for v in grid["data"]) == int(b.scenario.map.blocked_mask().sum())
    last = b.results["history"][-1]["poses"]
    for r in ROBOTS:
        x, y = got[pose_topic(r)]["poses"][-1][1:3]
        assert (x, y) == pytest.approx(last[r], abs=1e-9)
        assert got[path_topic(r)]["points"][-1] == pytest.approx(last[r], abs=1e-9)
        assert got[pose_topic(r)]["frame"] == got[goal_topic(r)]["frame"] == "map"
        assert len(got[plan_topic(r)]["points"]) >= 2
    lines = [text for name, text in got[ROSOUT]["lines"] if name == node_name(b.scenario.name)]
    assert any("confirmed" in t for t in lines) and any("clock done" in t for t in lines)
    confirmed = sorted(c["cell"] for c in b.results["confirmations"])
    assert got[MARKERS_TOPIC]["targets"] == confirmed and got[MARKERS_TOPIC]["frames"] == ["map"]
    assert {"robots", "sensors/scout", "sensors/task", "targets"} <= set(
        got[MARKERS_TOPIC]["ns"])


@pytest.mark.processes
def test_goal_pose_is_the_end_of_the_move_the_robot_makes_next(bridged):
    """One goal per step (a step's last planning round), and each is where the robot goes:
    messages order by stamp (the bridge's receive time), and every goal equals the next pose
    the robot is at after it; the ledger's moves after the listener joined are those goals."""
    got, history = bridged.mid, bridged.results["history"]
    for r in ROBOTS:
        goals = got[goal_topic(r)]["poses"]
        poses = got[pose_topic(r)]["poses"]
        checked = 0
        for stamp, gx, gy, _ in goals:
            after = [p for p in poses if p[0] > stamp]
            if stamp < poses[0][0] or not after:  # latched from before it joined; the last
                continue  # step's plan, which no move follows
            assert after[0][1:3] == pytest.approx([gx, gy], abs=1e-9), (r, stamp)
            checked += 1
        assert checked >= 8, (r, checked)
        assert len(goals) <= len(poses) + 2, (r, len(goals), len(poses))  # not one per round
        ends = [(round(g[1], 6), round(g[2], 6)) for g in goals]
        moved = [tuple(round(v, 6) for v in h["poses"][r]) for h in history[-8:]]
        assert moved == ends[-9:-1] or moved == ends[-8:], (r, moved, ends[-9:])


@pytest.mark.processes
def test_a_subscriber_after_the_last_change_still_gets_the_belief(bridged):
    late = bridged.late
    assert late[BELIEF_TOPIC]["count"] == 1 and late[BELIEF_TOPIC]["data"] == bridged.final
    for topic in (MARKERS_TOPIC, *(path_topic(r) for r in ROBOTS),
                  *(goal_topic(r) for r in ROBOTS)):
        assert late[topic]["count"] == 1, topic  # transient local: the last one
    assert pose_topic("red") not in late  # volatile: nothing after the end


@pytest.mark.processes
def test_the_rosbag2_directory_reads_back_with_rosbags(bridged):
    from rosbags.rosbag2 import Reader

    b = bridged
    assert "wrote" in b.record_err and "ROS 2 messages" in b.record_err, b.record_err
    meta = yaml.safe_load((b.bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap" and meta["version"] == 9
    want = topics(b.scenario)
    with Reader(b.bag) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert set(conns) == set(want)
        counts: dict[str, int] = {}
        grids, last = [], {}
        for conn, _, raw in reader.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            last[conn.topic] = bytes(raw)
            msg = STORE.deserialize_cdr(raw, conn.msgtype)  # every message decodes
            if conn.topic == BELIEF_TOPIC:
                grids.append(msg)
    for topic, (msgtype, qos) in want.items():
        c = conns[topic]
        assert c.msgtype == msgtype and c.digest == STORE.hash_rihs01(msgtype), topic
        offered = c.ext.offered_qos_profiles[0]
        assert offered.depth == qos.depth
        assert (offered.durability.name == "TRANSIENT_LOCAL") == qos.transient_local, topic
        assert counts[topic] == c.msgcount > 0, topic
    assert counts[BELIEF_TOPIC] >= b.results["steps"]
    assert grids[-1].data.tolist() == b.final
    assert counts[pose_topic("red")] >= b.results["steps"] // 2
    # the last message of each latched topic is what the late subscriber got from the bridge
    for r in ROBOTS:
        for topic in (path_topic(r), plan_topic(r)):
            msg = STORE.deserialize_cdr(last[topic], want[topic][0])
            pts = [[p.pose.position.x, p.pose.position.y] for p in msg.poses]
            assert pts == b.late[topic]["points"], topic
        goal = STORE.deserialize_cdr(last[goal_topic(r)], want[goal_topic(r)][0]).pose.position
        assert [goal.x, goal.y] == b.late[goal_topic(r)]["poses"][-1][1:3]


# ---- without processes ------------------------------------------------------------------------

def _sample(scenario, key: str, msg, t: float):
    return decode_sample(t, f"miucb/{scenario.name}/{key}", encode(msg))


def test_a_map_server_maps_messages_carry_its_origin(tmp_path):
    from rclpy.serialization import deserialize_message

    from deploy.watch.ros2.bridge import message_class

    maps = TEAMS / "maps"
    for f in ("demo-station.pgm",):
        shutil.copy(maps / f, tmp_path / f)
    meta = yaml.safe_load((maps / "demo-station.yaml").read_text())
    meta["origin"] = [-12.5, 4.0, 0.0]
    (tmp_path / "shifted-map.yaml").write_text(yaml.safe_dump(meta))
    team = write_team(tmp_path, TEAMS / "demo-station.yaml",
                      map={"image": "shifted-map.yaml", "cell": 2.0})
    scenario = load_team(str(team))[0]
    assert scenario.map.origin == (-12.5, 4.0)
    view = RosView(scenario)
    red = scenario.robot("red")
    start = (float(red.start[0]), float(red.start[1]))
    outs = {o.topic: o for o in view.add(_sample(scenario, "world/clock", Clock(
        step=0, state="running", clock="lockstep", poses={"red": start}), 1000.0))}
    grid = deserialize_message(outs[BELIEF_TOPIC].data, message_class(topics(scenario)[
        BELIEF_TOPIC][0]))
    assert (grid.info.origin.position.x, grid.info.origin.position.y) == (-12.5, 4.0)
    pose = deserialize_message(outs[pose_topic("red")].data, message_class(
        "geometry_msgs/msg/PoseStamped"))
    assert (pose.pose.position.x, pose.pose.position.y) == pytest.approx(
        (start[0] - 12.5, start[1] + 4.0))
    # obstacles in the grid at their cells, 100; the rest the prior
    blocked = np.asarray(scenario.map.blocked_mask()).ravel()
    data = np.asarray(grid.data)
    assert (data[blocked] == 100).all() and set(data[~blocked].tolist()) == {1}  # 99 x 0.01
    # the origin is the map YAML's, never the team file's, and only a non-zero one is dumped
    assert scenario.model_dump(mode="json")["map"]["origin"] == [-12.5, 4.0]
    assert "origin" not in load_team("demo-station")[0].model_dump(mode="json")["map"]
    bad = write_team(tmp_path, team, name="bad-origin", map={"origin": [1.0, 2.0]})
    r = subprocess.run(cli("simulate", str(bad)), capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "map.origin" in r.stderr, r.stderr


def test_the_bridge_logs_warnings_and_infos_to_rosout():
    """A robot leaving (a warning), joining (info) and the steps done go through the node's
    logger to /rosout, one after the other, as often as they come (rclpy refuses one call
    site with two severities): a subscriber of /rosout gets them with their levels."""
    import rclpy
    from rcl_interfaces.msg import Log
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from deploy.watch.ros2.bridge import _Publish, rclpy_qos
    from deploy.watch.ros2.messages import ROSOUT_QOS
    from miucb_world.kernel.wire import Status

    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    scenario = load_team("paper-two-robots")[0]
    said: list[str] = []
    ctx = Context()
    rclpy.init(context=ctx, domain_id=DOMAIN, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("rosout_reader", context=ctx)
    lines: list[tuple[int, str]] = []
    node.create_subscription(Log, "/rosout", lambda m: lines.append((m.level, m.msg))
                             if m.name == node_name(scenario.name) else None,
                             rclpy_qos(ROSOUT_QOS))
    bridge = _Publish(scenario, DOMAIN, said.append)
    try:
        for k, alive in enumerate([["red", "green"], ["red"], ["red", "green"], ["green"]]):
            bridge.sample(_sample(scenario, "world/status", Status(
                step=k + 1, steps=40, confirmed=0, targets=3, alive=alive, acted=[]),
                1000.0 + k))
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        end = time.monotonic() + 20
        while len(lines) < 6 and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.1)
    finally:
        bridge.stop()
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    assert "publishing 10 topics" in said[0]
    for line in [(30, "green: green left at step 2"), (20, "green: green joined at step 3"),
                 (30, "red: red left at step 4"),
                 (20, "world: step 1/40 done: 0/3 targets confirmed"),
                 (20, "world: step 3/40 done: 0/3 targets confirmed")]:
        assert line in lines, (line, lines)


def test_the_rviz_config_is_generated_and_shows_every_topic():
    from deploy.watch.ros2.rviz import DEFAULT_TEAM, rviz_text

    scenario = load_team(DEFAULT_TEAM)[0]
    committed = (ROOT / "docs" / "miucb.rviz").read_text()
    assert committed == rviz_text(scenario), (
        "regenerate: python3 -m deploy.watch.ros2.rviz -o docs/miucb.rviz")
    vm = yaml.safe_load(committed)["Visualization Manager"]
    assert vm["Global Options"]["Fixed Frame"] == "map"
    shown = {d["Topic"]["Value"]: d for d in vm["Displays"] if "Topic" in d}
    want = topics(scenario)
    assert set(shown) == set(want) - {ROSOUT} - {pose_topic(r.id) for r in scenario.robots}
    for topic, d in shown.items():
        durable = d["Topic"]["Durability Policy"] == "Transient Local"
        assert durable == want[topic][1].transient_local, topic
    assert shown[BELIEF_TOPIC]["Class"] == "rviz_default_plugins/Map"
    assert shown[MARKERS_TOPIC]["Class"] == "rviz_default_plugins/MarkerArray"


BLOCK_ROS = """
import sys
for name in ("rclpy", "rosbags"):
    sys.modules[name] = None  # as if the ros2 extra were not installed
from deploy.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.parametrize("argv", [["ros2", "--team", "paper-two-robots"],
                                  ["record", "--ros2", "bag", "--team", "paper-two-robots"]])
def test_without_the_extra_ros2_commands_exit_2_with_one_line(argv, tmp_path):
    r = subprocess.run([sys.executable, "-c", BLOCK_ROS, *argv], capture_output=True, text=True,
                       cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=60)
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and "ros2 extra" in r.stderr and "[ros2]" in r.stderr
    assert not (tmp_path / "bag").exists()


def test_a_mission_not_found_gets_the_monitors_error():
    from miucb_world.kernel.zenoh_bus import free_port

    where = f"tcp/127.0.0.1:{free_port()}"
    said = {}
    for cmd in ("monitor", "ros2"):
        r = subprocess.run(cli(cmd, "--team", "paper-two-robots", "--connect", where,
                               "--duration", "1"), capture_output=True, text=True, cwd=ROOT,
                           env=ROS_ENV, timeout=60)
        assert r.returncode == 1, r.stderr
        said[cmd] = r.stderr.strip().splitlines()[-1].split(": ", 1)[1]
    assert said["ros2"] == said["monitor"] == f"could not connect to {where} within 1 s"
