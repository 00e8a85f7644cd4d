"""`miucb record --ros2 DIR`: the mission's ROS 2 messages (`messages.py`, the bytes the live
bridge publishes) written to a rosbag2 directory by rosbags: MCAP storage, ``metadata.yaml``
(version 9) with each topic's type, its RIHS01 type hash and message definition, and the QoS
the bridge offers, so that ``ros2 bag play`` replays the transient-local topics as transient
local. Each message is stored at its stamp (the receive time of the bus message it came
from). With ``--follow`` each mission gets its own directory: DIR, then DIR-2, DIR-3, ...
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from deploy.watch.loop import Verify, watch
from deploy.watch.ros2.messages import STORE, Qos, RosOut, RosView, topics
from deploy.watch.samples import Sample

if TYPE_CHECKING:
    from miucb_world.kernel.scenario import Scenario


def bag_qos(q: Qos):
    """A rosbags QoS profile (as ``offered_qos_profiles`` records it) of a topic's `Qos`."""
    from rosbags.rosbag2.metadata import Qos as BagQos
    from rosbags.rosbag2.metadata import (
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    never = QosTime(sec=0, nsec=0)  # 0: the default, no deadline, lifespan or lease
    return BagQos(
        history=QosHistory.KEEP_LAST, depth=q.depth,
        reliability=QosReliability.RELIABLE if q.reliable else QosReliability.BEST_EFFORT,
        durability=QosDurability.TRANSIENT_LOCAL if q.transient_local
        else QosDurability.VOLATILE,
        deadline=never, lifespan=QosTime(sec=q.lifespan_s, nsec=0),
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=never, avoid_ros_namespace_conventions=False)


def numbered_dir(path: str | Path, n: int) -> Path:
    """The directory of the `n`-th mission recorded with --follow: DIR, then DIR-2, ..."""
    p = Path(path)
    return p if n == 1 else p.with_name(f"{p.name}-{n}")


class BagWriter:
    """One rosbag2 directory: a connection per topic (made on its first message)."""

    def __init__(self, path: Path, scenario: Scenario):
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path = path
        self.topics = topics(scenario)
        self.writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
        self.writer.open()
        self.connections: dict[str, object] = {}
        self.count = 0

    def add(self, out: RosOut) -> None:
        conn = self.connections.get(out.topic)
        if conn is None:
            msgtype, qos = self.topics[out.topic]
            conn = self.connections[out.topic] = self.writer.add_connection(
                out.topic, msgtype, typestore=STORE, offered_qos_profiles=[bag_qos(qos)])
        self.writer.write(conn, out.t_ns, out.data)
        self.count += 1

    def close(self) -> None:
        self.writer.close()


class _Bag:
    """The recorder's side of the watching loop: each mission's ROS 2 messages to its bag."""

    def __init__(self, path: str, scenario: Scenario, log: Callable[[str], None],
                 follow: bool):
        self.path, self.scenario, self.log, self.follow = path, scenario, log, follow
        self.n_bags = 0
        self.bag: BagWriter | None = None
        self.view: RosView | None = None
        self.t_open = 0.0

    def open(self) -> None:
        self.n_bags += 1
        path = numbered_dir(self.path, self.n_bags)
        while path.exists():  # rosbags writes only new directories: the next free number
            self.n_bags += 1
            path = numbered_dir(self.path, self.n_bags)
        self.bag, self.view = BagWriter(path, self.scenario), RosView(self.scenario)
        self.t_open = time.monotonic()
        if self.n_bags > 1:
            self.log(f"recording the next mission to {path}")

    def close(self) -> None:
        bag, self.bag = self.bag, None
        if bag is None:
            return
        bag.close()
        self.log(f"wrote {bag.path}: {bag.count} ROS 2 messages on {len(bag.connections)} "
                 f"topics ({self.view.ignored} bus messages drew nothing) in "
                 f"{time.monotonic() - self.t_open:.1f} s")

    def subscribed(self, keyexpr: str, endpoints: list[str]) -> None:
        if self.n_bags == 0:
            self.open()
            self.log(f"recording {keyexpr} from {', '.join(endpoints)} to the rosbag2 "
                     f"directory {self.path}")

    def sample(self, s: Sample) -> None:
        if self.bag is None:
            return
        for out in self.view.add(s):
            self.bag.add(out)

    def idle(self) -> None:
        pass

    def over(self) -> None:
        if self.follow:  # else what came just before the end is still taken: closed at the end
            self.close()

    def next(self) -> None:
        self.close()
        self.open()


def run_bag(path: str, endpoints: list[str], keyexpr: str, scenario: Scenario, *,
            duration: float | None = None, err: TextIO | None = None,
            verify: Verify | None = None, follow: bool = False,
            relocate: Callable[[], list[str] | None] | None = None) -> int:
    """Record the mission's ROS 2 messages until it is over (with `follow`: each mission in its
    own directory, until `duration` or a signal); returns the exit status. Refuses (2) a
    directory that exists: rosbags writes only new ones."""
    err = err or sys.stderr

    def log(text: str) -> None:
        print(f"miucb record: {text}", file=err, flush=True)

    if Path(path).exists():
        log(f"{path} exists: a rosbag2 directory is written new (give another --ros2 DIR)")
        return 2
    writer = _Bag(path, scenario, log, follow)
    try:
        code = watch(keyexpr, endpoints, writer, duration=duration, follow=follow,
                     verify=verify, relocate=relocate, log=log)
    finally:
        writer.close()
    return code


__all__ = ["BagWriter", "bag_qos", "numbered_dir", "run_bag"]
