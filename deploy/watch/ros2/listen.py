"""A ROS 2 subscriber of every topic `miucb ros2` publishes for a team (one rclpy node,
``miucb_listener``, with the QoS the bridge offers), run as its own process by
tests/test_ros2.py and the latency script (`latency.py`): on SIGTERM (or SIGINT) it writes what
it received as JSON to OUT and exits (OUT is also rewritten every 0.5 s, whole, for a reader that
polls it).

    python3 -m deploy.watch.ros2.listen TEAM_FILE OUT.json [DOMAIN_ID]

JSON: for each topic, the messages' count and their decoded content (grids: the last one's
data and info; poses: every one's stamp and position; paths: the last one's points; markers:
the last array's namespaces; /rosout: every line's text). Each subscription keeps up to 1,000
messages, so none is dropped before the node takes it. A `ready` file (OUT + ".ready") is
written once every subscription exists.

    python3 -m deploy.watch.ros2.listen TEAM_FILE OUT.json DOMAIN_ID --join-on FILE

With `--join-on FILE` it starts (the interpreter, rclpy and the team loaded) and joins ROS 2
(its context, node and subscriptions) only once FILE exists: a subscriber that joins a running
mission at a known moment, without its interpreter's start-up (a second or more on a loaded
machine) in between."""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path


def main(team: str, out: str, domain_id: int = 0, join_on: str | None = None) -> int:
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from deploy.teamfile import load_team
    from deploy.watch.ros2.bridge import message_class, rclpy_qos
    from deploy.watch.ros2.messages import Qos, topics

    scenario = load_team(team)[0]
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    while join_on is not None and not Path(join_on).exists():
        if stop:  # stopped before it joined: it received nothing
            Path(out).write_text("{}")
            return 0
        time.sleep(0.02)
    rclpy.init(domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("miucb_listener")
    got: dict[str, dict] = {}
    t_first: dict[str, float] = {}

    def stamp(h) -> int:
        return h.stamp.sec * 1_000_000_000 + h.stamp.nanosec

    def take(topic: str, msgtype: str, msg) -> None:
        now = time.time_ns()
        g = got.setdefault(topic, {"type": msgtype, "count": 0})
        g["count"] += 1
        t_first.setdefault(topic, now)
        if msgtype.endswith("OccupancyGrid"):
            g.update(data=list(msg.data), width=msg.info.width, height=msg.info.height,
                     resolution=msg.info.resolution, frame=msg.header.frame_id,
                     origin=[msg.info.origin.position.x, msg.info.origin.position.y],
                     stamp=stamp(msg.header))
        elif msgtype.endswith("PoseStamped"):
            g.setdefault("poses", []).append(
                [stamp(msg.header), msg.pose.position.x, msg.pose.position.y, now])
            g["frame"] = msg.header.frame_id
        elif msgtype.endswith("Path"):
            g.update(points=[[p.pose.position.x, p.pose.position.y] for p in msg.poses],
                     frame=msg.header.frame_id, stamp=stamp(msg.header))
            g.setdefault("received", []).append([stamp(msg.header), now])
        elif msgtype.endswith("MarkerArray"):
            g.update(ns=sorted({m.ns for m in msg.markers if m.ns}),
                     frames=sorted({m.header.frame_id for m in msg.markers}),
                     targets=sorted(m.id for m in msg.markers if m.ns == "targets"))
        elif msgtype.endswith("Log"):
            g.setdefault("lines", []).append([msg.name, msg.msg])

    subs = []
    for topic, (msgtype, qos) in topics(scenario).items():
        deep = Qos(qos.reliable, qos.transient_local, max(qos.depth, 1000))  # nothing dropped
        subs.append(node.create_subscription(
            message_class(msgtype), topic,
            lambda msg, t=topic, m=msgtype: take(t, m, msg), rclpy_qos(deep)))
    def dump() -> None:  # whole or not at all: a reader polling the file never sees half
        tmp = Path(out + ".tmp")
        tmp.write_text(json.dumps(got))
        tmp.replace(out)

    Path(out + ".ready").write_text("ready\n")
    next_dump = time.monotonic() + 0.5
    try:
        while not stop:
            rclpy.spin_once(node, timeout_sec=0.05)
            if time.monotonic() >= next_dump:
                dump()
                next_dump = time.monotonic() + 0.5
    finally:
        dump()
        node.destroy_node()
        rclpy.shutdown()
    return 0


if __name__ == "__main__":
    argv = sys.argv[1:]
    join_on = None
    if "--join-on" in argv:
        at = argv.index("--join-on")
        join_on = argv[at + 1]
        del argv[at:at + 2]
    sys.exit(main(argv[0], argv[1], int(argv[2]) if len(argv) > 2 else 0, join_on))
