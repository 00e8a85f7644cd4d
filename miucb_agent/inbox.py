"""The agent's receiving side: the queue Zenoh threads put samples on, the checks a teammate's
message must pass before it touches state, and the count of what was rejected.

Subscriber and watch handlers run on Zenoh's threads and must only hand the data over
(docs/architecture.md, "Zenoh"): the callbacks here only enqueue, and the shell's main thread
takes the items out, decodes and checks them.
"""

from __future__ import annotations

import logging
import queue
from collections.abc import Iterator

from miucb_world.kernel.wire import MAX_PAYLOAD, Keys, ProtocolError

from .protocol import ConfirmationMsg, PlanMsg, ReadingMsg, TeamContext

log = logging.getLogger("miucb.agent")

Item = tuple[str, str, bytes | None]  # kind ("sample", "oversize", "join", "leave"), key, payload


class Inbox:
    """Samples and liveliness changes, queued by Zenoh threads for the main thread."""

    def __init__(self) -> None:
        self.queue: queue.Queue[Item] = queue.Queue()

    # ---- Zenoh threads: enqueue only --------------------------------------------------------
    def on_sample(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        if payload is not None and len(payload) > MAX_PAYLOAD:  # never queue junk that big
            self.queue.put(("oversize", key, None))
            return
        self.queue.put(("sample", key, payload))

    def on_join(self, key: str) -> None:
        self.queue.put(("join", key, None))

    def on_leave(self, key: str) -> None:
        self.queue.put(("leave", key, None))

    # ---- the main thread ------------------------------------------------------------------------
    def take(self, timeout: float = 0.0) -> Iterator[Item]:
        """Everything queued, in order; waits up to `timeout` for the first item."""
        try:
            item = self.queue.get(timeout=timeout) if timeout > 0 else self.queue.get_nowait()
        except queue.Empty:
            return
        while True:
            yield item
            try:
                item = self.queue.get_nowait()
            except queue.Empty:
                return


def check_from(m: PlanMsg | ReadingMsg | ConfirmationMsg, key: str, keys: Keys,
               ctx: TeamContext) -> None:
    """A teammate's message, checked against the team and the map, and on its sender's key
    (a robot may speak only for itself); raises ProtocolError."""
    m.validate(ctx)
    if keys.who(key) != m.robot:
        raise ProtocolError(type(m).__name__, f"robot {m.robot!r} on key {key}")


def kind_of(key: str) -> str:
    """The message kind a key carries (for rejections that happen before decoding)."""
    kinds = {"clock": "Clock", "plan": "PlanMsg", "detections": "ReadingMsg",
             "confirmations": "ConfirmationMsg"}
    *_, topic, last = ["", *key.split("/")]
    return kinds.get(last) or kinds.get(topic, last)  # .../<topic>[/<region>]
