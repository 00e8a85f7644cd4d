"""`miucb monitor --foxglove`: a running mission served live to Foxglove, over the Foxglove SDK's
WebSocket server (``foxglove-sdk``; the Foxglove WebSocket protocol), on the channels of
`deploy/watch/foxglove_channels.py`, the same conversion `miucb record` writes into its MCAP file.

The monitor attaches to the mission as every watching tool does (`deploy/watch/loop.py`: a Zenoh
client, listening nowhere, ending with the mission unless ``--follow``) and serves on
``--host`` (default 127.0.0.1: only this machine; the server has no authentication) and
``--port`` (default 8765, 0 for any free one). In Foxglove: *Open connection*, *Foxglove
WebSocket*, ``ws://127.0.0.1:8765``.

A client may connect at any time, mid-mission too: whenever a client subscribes to a channel,
the latest message of that channel (the belief grid, each scene) is logged again, so it draws
the whole current picture at once instead of waiting for each part to change. The log channel
is a history and is not repeated. Following (``--follow``), each new mission starts a new
picture and a new server session (clients reset their state).

The SDK calls the listener on its own thread: it only enqueues the topic; everything else runs
on the watching loop's main thread.
"""

from __future__ import annotations

import queue
import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, TextIO

import foxglove
import foxglove.channels
from foxglove.websocket import ServerListener

from deploy.watch.foxglove_channels import SCHEMAS, FoxgloveView
from deploy.watch.loop import Verify, watch
from deploy.watch.samples import Sample

if TYPE_CHECKING:
    from miucb_world.kernel.scenario import Scenario

DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"


class _Subscriptions(ServerListener):
    """The SDK's server listener (the SDK's defaults for every other event): which channels
    clients subscribed to, put in `topics` on the SDK's thread."""

    def __init__(self) -> None:
        self.topics: queue.SimpleQueue[str] = queue.SimpleQueue()

    def on_subscribe(self, client, channel) -> None:
        self.topics.put(channel.topic)


class _Serve:
    """The live server's side of the watching loop: each sample's Foxglove messages, logged on
    the SDK's channels."""

    def __init__(self, scenario: Scenario, host: str, port: int, log: Callable[[str], None]):
        self.scenario, self.log = scenario, log
        self.context = foxglove.Context()
        self.subs = _Subscriptions()
        self.server = foxglove.start_server(name=f"miucb {scenario.name}", host=host, port=port,
                                            context=self.context, server_listener=self.subs)
        self.channels = {topic: getattr(foxglove.channels, f"{cls.__name__}Channel")(
                             topic, context=self.context) for topic, cls in SCHEMAS.items()}
        self.view = FoxgloveView(scenario)
        self.n = self.sent = 0
        log(f"serving the Foxglove WebSocket protocol at ws://{host}:{self.server.port} "
            f"({len(self.channels)} channels: {', '.join(self.channels)})")

    def subscribed(self, keyexpr: str, endpoints: list[str]) -> None:
        self.log(f"subscribed to {keyexpr} as a client of {', '.join(endpoints)}")

    def sample(self, s: Sample) -> None:
        self.n += 1
        for out in self.view.add(s):
            self.channels[out.topic].log(out.msg, log_time=out.t_ns)
            self.sent += 1

    def idle(self) -> None:
        topics = set()
        while not self.subs.topics.empty():
            topics.add(self.subs.topics.get_nowait())
        now = time.time_ns()
        for out in self.view.snapshot():
            if out.topic in topics:  # a client subscribed: the current picture, now
                self.channels[out.topic].log(out.msg, log_time=now)

    def over(self) -> None:
        pass

    def next(self) -> None:
        self.view = FoxgloveView(self.scenario)
        self.server.clear_session()

    def stop(self) -> None:
        self.server.stop()


def run_foxglove(keyexpr: str, endpoints: list[str], scenario: Scenario, *,
                 host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 duration: float | None = None, err: TextIO | None = None,
                 verify: Verify | None = None, follow: bool = False,
                 relocate: Callable[[], list[str] | None] | None = None) -> int:
    """Serve the mission to Foxglove clients until it is over (with `follow`: until `duration`
    passes or a signal). `verify` as for `run_monitor`: with the mission's keys, a message whose
    signature does not verify draws nothing (the log channel says so). Returns the exit
    status (0; 1 if the server could not start or the session never opened)."""
    err = err or sys.stderr

    def log(text: str) -> None:
        print(f"miucb monitor: {text}", file=err, flush=True)

    t_start = time.monotonic()
    try:
        serve = _Serve(scenario, host, port, log)
    except Exception as e:  # noqa: BLE001 - the SDK raises its own error types
        log(f"cannot serve on {host}:{port}: {e}")
        return 1
    try:
        code = watch(keyexpr, endpoints, serve, duration=duration, follow=follow,
                     verify=verify, relocate=relocate, log=log)
    finally:
        serve.stop()
    if code == 0:
        log(f"{serve.n} messages, {serve.sent} Foxglove messages logged "
            f"({serve.view.ignored} drew nothing) in {time.monotonic() - t_start:.1f} s")
    return code


__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "run_foxglove"]
