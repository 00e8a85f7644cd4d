"""`miucb ros2`: a running mission published to ROS 2 by one rclpy node, ``miucb_<mission>``.

The bridge attaches to the mission as every watching tool does (`deploy/watch/loop.py`: a Zenoh
client listening nowhere, ending with the mission unless ``--follow``), turns each bus sample
into ROS 2 messages (`messages.py`) and publishes their CDR bytes on publishers of the real
message types (rclpy's raw publish: the bytes a bag stores are the bytes subscribers get),
with the QoS of `messages.topics`. Mission events go through the node's logger to
``/rosout``. The middleware is rclpy's default (FastDDS here); the DDS domain is
``--domain-id`` (else ``ROS_DOMAIN_ID``, else 0), and discovery follows the ROS 2 environment
(``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` keeps it on this machine).

Before it ends it waits (up to `FLUSH_SECONDS`) until every subscriber acknowledged the last
messages, so a mission's final belief is not lost to a bridge that exited first.
"""

from __future__ import annotations

import importlib
import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, TextIO

from deploy.watch.loop import Verify, watch
from deploy.watch.ros2.messages import WARN, Qos, RosView, node_name, topics
from deploy.watch.samples import Sample

if TYPE_CHECKING:
    from miucb_world.kernel.scenario import Scenario

FLUSH_SECONDS = 2.0


def rclpy_qos(q: Qos):
    """An rclpy QoSProfile of a topic's `Qos`."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=q.depth,
        reliability=ReliabilityPolicy.RELIABLE if q.reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if q.transient_local
                    else DurabilityPolicy.VOLATILE))


def message_class(msgtype: str):
    """The rclpy message class of a type name, e.g. ``nav_msgs/msg/Path``."""
    package, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.msg"), name)


class _Publish:
    """The bridge's side of the watching loop: each sample's ROS 2 messages, published."""

    def __init__(self, scenario: Scenario, domain_id: int | None, log: Callable[[str], None]):
        import rclpy
        from rclpy.context import Context
        from rclpy.signals import SignalHandlerOptions

        self.scenario, self.log = scenario, log
        self.context = Context()
        # the watching loop owns SIGINT and SIGTERM (it ends between two samples)
        rclpy.init(context=self.context, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(node_name(scenario.name), context=self.context)
        self.publishers = {}
        for topic, (msgtype, qos) in topics(scenario).items():
            if topic != "/rosout":  # the node's logger publishes there
                self.publishers[topic] = self.node.create_publisher(
                    message_class(msgtype), topic, rclpy_qos(qos))
        self.view = RosView(scenario)
        self.n = self.sent = 0
        log(f"ROS 2 node /{self.node.get_name()} (domain {self.context.get_domain_id()}) "
            f"publishing {len(self.publishers)} topics and /rosout")

    def subscribed(self, keyexpr: str, endpoints: list[str]) -> None:
        self.log(f"subscribed to {keyexpr} as a client of {', '.join(endpoints)}")

    def sample(self, s: Sample) -> None:
        self.n += 1
        logger = self.node.get_logger()
        for out in self.view.add(s):
            if out.topic == "/rosout":  # one call site per severity: rclpy insists
                if out.level >= WARN:
                    logger.warning(out.text)
                else:
                    logger.info(out.text)
            else:
                self.publishers[out.topic].publish(out.data)
            self.sent += 1

    def idle(self) -> None:
        pass

    def over(self) -> None:
        self.flush()

    def next(self) -> None:
        self.view = RosView(self.scenario)  # its first markers wipe the last mission's

    def flush(self) -> None:
        """Wait until subscribers acknowledged what was published (reliable topics), each
        publisher its share of FLUSH_SECONDS (one stuck subscriber does not take it all); the
        logger's /rosout publisher is rcl's own: a moment for it too."""
        from rclpy.duration import Duration

        share = Duration(nanoseconds=int(FLUSH_SECONDS / (len(self.publishers) + 1) * 1e9))
        for pub in self.publishers.values():
            pub.wait_for_all_acked(share)
        time.sleep(min(0.2, FLUSH_SECONDS / (len(self.publishers) + 1)))

    def stop(self) -> None:
        import rclpy

        try:
            self.flush()
            self.node.destroy_node()
        finally:
            rclpy.shutdown(context=self.context)


def run_bridge(keyexpr: str, endpoints: list[str], scenario: Scenario, *,
               domain_id: int | None = None, duration: float | None = None,
               err: TextIO | None = None, verify: Verify | None = None, follow: bool = False,
               relocate: Callable[[], list[str] | None] | None = None) -> int:
    """Publish the mission to ROS 2 until it is over (with `follow`: until `duration` passes or
    a signal). Returns the exit status (0; 1 if ROS 2 or the session could not start)."""
    err = err or sys.stderr

    def log(text: str) -> None:
        print(f"miucb ros2: {text}", file=err, flush=True)

    t_start = time.monotonic()
    try:
        bridge = _Publish(scenario, domain_id, log)
    except Exception as e:  # noqa: BLE001 - rclpy raises its own error types
        log(f"cannot start ROS 2: {e}")
        return 1
    try:
        code = watch(keyexpr, endpoints, bridge, duration=duration, follow=follow,
                     verify=verify, relocate=relocate, log=log)
    finally:
        bridge.stop()
    if code == 0:
        log(f"{bridge.n} messages, {bridge.sent} ROS 2 messages published "
            f"({bridge.view.ignored} drew nothing) in {time.monotonic() - t_start:.1f} s")
    return code


__all__ = ["FLUSH_SECONDS", "message_class", "rclpy_qos", "run_bridge"]
