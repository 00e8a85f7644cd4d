"""What a robot keeps for teammates that missed it, and its answers when they ask.

A robot serves two queryables (docs/protocol.md): `robot/<id>/outbox`, its recent messages,
its own readings for longer, and the teammates' readings it heard (relayed to a robot that
cannot reach their sender); and `robot/<id>/belief`, its fused belief for a restarting
teammate. This module holds that data, decodes the requests and encodes the answers, and
decodes what a teammate answers in turn. It never touches the bus: the shell serves these
answers on Zenoh threads, so nothing here blocks or waits.
"""

from __future__ import annotations

import heapq
import threading
from collections import OrderedDict

import msgpack
import numpy as np

from miucb_world.kernel.checks import decode_strict
from miucb_world.kernel.scenario import Scenario
from miucb_world.kernel.wire import ProtocolError, encode

from .core import AgentCore
from .protocol import BeliefMsg, ReadingMsg, TeamContext

OUTBOX = 256  # messages kept for teammates that missed them
KEPT_READINGS = 4096  # own readings kept for teammates reconciling after a partition
RELAY_MAX = 64  # readings of one robot a teammate relays per request
MAX_QUERY = 64  # bytes: an outbox request is a short msgpack list; a belief request is empty


class Outbox:
    """The messages a robot keeps to answer outbox queries: its recent ones, its own readings
    (longer), and the teammates' readings as it heard them.

    Filled by the main thread and read by the queryables on Zenoh threads: every access is
    under one lock (a relay iterating a teammate's readings while the main thread adds one
    would fail, and the teammate would take the lost answer for "out of reach")."""

    def __init__(self, scenario: Scenario, robot: str):
        self.robot = robot
        self.team = {r.id for r in scenario.robots}
        self.steps = scenario.mission.steps
        self.rounds = scenario.planner.rounds
        self._lock = threading.Lock()
        self.recent: OrderedDict[tuple, bytes] = OrderedDict()
        self.kept: OrderedDict[tuple, bytes] = OrderedDict()  # own readings, longer
        # per teammate, its readings as received (seq -> payload), to relay to a robot out of
        # its reach; the last KEPT_READINGS of each
        self.heard: dict[str, OrderedDict[int, bytes]] = {}

    def put(self, key: tuple, payload: bytes) -> None:
        """A message this robot publishes, kept among the last OUTBOX."""
        with self._lock:
            self.recent[key] = payload
            while len(self.recent) > OUTBOX:
                self.recent.popitem(last=False)

    def keep(self, seq: int, raw: bytes) -> None:
        """One of this robot's own readings, kept among the last KEPT_READINGS."""
        with self._lock:
            self.kept[("reading", seq)] = raw
            while len(self.kept) > KEPT_READINGS:
                self.kept.popitem(last=False)

    def keep_heard(self, m: ReadingMsg, raw: bytes) -> None:
        """A teammate's reading as it came, to relay to robots that cannot reach its sender."""
        with self._lock:
            held = self.heard.setdefault(m.robot, OrderedDict())
            held[m.seq] = raw
            while len(held) > KEPT_READINGS:
                held.popitem(last=False)

    def size(self) -> int:
        """Messages kept, all kinds (StateMsg.queues' `outbox`)."""
        with self._lock:
            return len(self.recent) + len(self.kept) + sum(map(len, self.heard.values()))

    def answer(self, payload: bytes | None) -> bytes:
        """The reply to an outbox request; raises ProtocolError for a bad one."""
        want = self.request(payload)
        if want[0] == "relay":
            return self.relay(want[1], want[2])
        # an empty reply: not kept here (no reply at all means the robot is out of reach)
        with self._lock:
            return self.recent.get(want) or self.kept.get(want) or b""

    def relay(self, robot: str, since: int) -> bytes:
        """The first RELAY_MAX readings of `robot` from step `since` on that this robot holds
        (its own, or a teammate's as it heard them), in step order, as a msgpack list of their
        payloads: asked again from the step after the last one, the next ones come. Of its own
        readings it holds every one it made from `since` on (within KEPT_READINGS), so a step
        between two it relays has none."""
        with self._lock:
            if robot == self.robot:
                held = [(seq, raw) for (_, seq), raw in self.kept.items() if seq >= since]
            else:
                held = [(seq, raw) for seq, raw in self.heard.get(robot, {}).items()
                        if seq >= since]
        return msgpack.packb([raw for _, raw in heapq.nsmallest(RELAY_MAX, held,
                                                                key=lambda x: x[0])])

    def request(self, payload: bytes | None) -> tuple:
        """["plan", step, round], ["reading", seq] or ["confirmation", seq], in the mission;
        or ["relay", robot, since]: a teammate's readings from step `since` on."""
        k = "OutboxQuery"
        if payload is None or len(payload) > MAX_QUERY:
            raise ProtocolError(k, "empty payload" if payload is None else
                                f"payload of {len(payload)} bytes exceeds {MAX_QUERY}")
        try:
            want = msgpack.unpackb(payload, raw=False)
        except Exception as e:  # msgpack raises several unrelated types on junk
            raise ProtocolError(k, f"not msgpack ({type(e).__name__})") from None
        if isinstance(want, list) and len(want) == 3 and want[0] == "relay":
            if want[1] not in self.team or type(want[2]) is not int or not (
                    0 <= want[2] <= self.steps + 1):
                raise ProtocolError(k, "not [\"relay\", robot of the team, step]")
            return tuple(want)
        arity = {"plan": 3, "reading": 2, "confirmation": 2}
        if not (isinstance(want, list) and want and isinstance(want[0], str)
                and arity.get(want[0]) == len(want)):
            raise ProtocolError(k, "not [\"plan\", step, round], [\"reading\", seq] or "
                                   "[\"confirmation\", seq]")
        nums = want[1:]
        if not all(type(x) is int for x in nums):
            raise ProtocolError(k, "step, round and seq must be integers")
        if not 0 <= nums[0] <= self.steps:
            raise ProtocolError(k, f"step {nums[0]} is not in the mission")
        if len(nums) == 2 and not 0 <= nums[1] < self.rounds:
            raise ProtocolError(k, f"round {nums[1]} is not in 0..{self.rounds - 1}")
        return tuple(want)


def read_relay(raw: bytes, via: str, robot: str, since: int,
               ctx: TeamContext) -> list[tuple[ReadingMsg, bytes]]:
    """What teammate `via` relayed of `robot`'s readings from step `since` on (the answer to
    `Outbox.relay`), each checked, with its payload; raises ProtocolError for a bad relay."""
    try:
        items = msgpack.unpackb(raw, raw=True)
    except Exception as e:  # msgpack raises several unrelated types on junk
        raise ProtocolError("ReadingMsg", f"a relay from {via} that is not msgpack "
                            f"({type(e).__name__})") from None
    if not isinstance(items, list) or len(items) > RELAY_MAX:
        raise ProtocolError("ReadingMsg", f"a relay from {via} that is not a list of "
                            f"at most {RELAY_MAX} readings")
    msgs = []
    for item in items:
        m = decode_strict(ReadingMsg, item if isinstance(item, bytes) else b"")
        m.validate(ctx)
        if m.robot != robot or m.seq < since:
            raise ProtocolError("ReadingMsg", f"{via} relayed {m.robot!r} seq {m.seq} "
                                f"for {robot!r} from {since}")
        msgs.append((m, item))
    return msgs


def belief_snapshot(robot: str, core: AgentCore, lock: threading.Lock,
                    ctx: TeamContext) -> bytes:
    """The answer to a belief request: the core's fused belief, copied under `lock` (the main
    thread fuses only under it, so no reading's counts come without its key), then encoded."""
    b = core.belief
    with lock:
        n_pos, n_neg = b.n_pos.copy(), b.n_neg.copy()
        conf, empty, seen = b.confirmed.copy(), b.empty.copy(), list(b.seen)
        learnt = b.blocked & ~ctx.grid.blocked_flat  # obstacles found, not at start
        step = core.step
    return encode(BeliefMsg(robot=robot, step=step, n=b.n,
                            n_pos=n_pos.tolist(), n_neg=n_neg.tolist(),
                            confirmed=np.flatnonzero(conf).tolist(),
                            empty=np.flatnonzero(empty).tolist(), seen=sorted(seen),
                            obstacles=np.flatnonzero(learnt).tolist()))


def read_belief(raw: bytes, ctx: TeamContext) -> BeliefMsg:
    """A teammate's belief snapshot, decoded and checked; raises ProtocolError if bad."""
    m = decode_strict(BeliefMsg, raw, max_bytes=64 << 20)
    m.validate(ctx)
    return m
