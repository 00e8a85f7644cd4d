"""Communication-fault injection: a seeded Bus wrapper that makes an agent hear its team badly.

:class:`FaultyBus` wraps the agent's bus (``FaultyBus(inner, robot, spec, seed, keys)``) and has
the same interface (:class:`miucb_world.kernel.bus.Bus`). It applies fault *rules* (the models
and what they do to a message: ``fault_rules.py``) to robot-to-robot traffic:

* **inbound** (the default): in the subscribe-handler path of the receiving robot, per link
  (sender, receiver), the sender taken from the key ``.../robot/<sender>/...``. A drop means "this
  robot did not hear that message"; the other robots may still hear it.
* **outbound** (``direction: out`` or ``both``): on what the robot publishes (a drop: nobody
  hears it). The robot's own outbox is filled before the publication, so a teammate can still
  pull a dropped message.

This module is the imperative shell around the pure decisions of ``fault_rules.py``: it keeps the
rules in force and their expiry, each link's random stream, the robots' last positions, the
messages held for reordering (released after the next one, or after ``HOLD_MAX`` seconds) and
the liveliness watches, and carries out each message's fate.

Queries (outbox pulls, belief, world steps) are never dropped or delayed, only cut by a
partition: that is how lockstep survives drops, by pulling what is missing from the sender's
outbox after a second.

Delays never block Zenoh's callback threads: one timer thread (``fault_timer.py``) keeps a heap
of due deliveries and later calls the inner handler (which only enqueues).

Live control: the injector subscribes to ``miucb/<mission>/control/faults``; a
:class:`FaultCommand` (``op: set`` replaces the addressed robots' rules, ``op: clear`` removes
them) is applied on the timer thread and acknowledged (a :class:`FaultAck`); an invalid one is
counted and ignored. A command the robot will not obey (its signature does not verify, or it
names a robot the team does not have) is answered with a FaultAck ``applied: false`` and the
reason, so the sender learns why (``miucb fault``, ``deploy/watch/fault.py``).

Counters (``fault_counters()``, put in ``StateMsg.faults``): ``inbound``/``outbound`` (messages
the injector considered), ``dropped``, ``delayed`` (deliveries), ``duplicated``, ``reordered``
(messages held back), ``partitioned`` (messages and queries cut by a partition),
``out_of_range`` (those cut by a range rule), ``commands``
(applied), ``invalid_commands``.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import random
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

from miucb_world.kernel.bus import Bus, BusClosedError, Declaration
from miucb_world.kernel.checks import decode_strict
from miucb_world.kernel.keys import WORLD
from miucb_world.kernel.security import SignedBus
from miucb_world.kernel.wire import Clock, Keys, ProtocolError, encode

from .fault_rules import (
    ACK_TOPIC,
    DRAWS,
    ActiveRule,
    FaultAck,
    FaultCommand,
    FaultRule,
    FaultSpec,
    cut,
    decide,
    in_force,
    stream_rng,
)
from .fault_timer import Scheduler

__all__ = ["COUNTERS", "HOLD_MAX", "REFUSALS_PER_ID", "REFUSALS_PER_S", "FaultyBus"]

log = logging.getLogger("miucb.faults")

HOLD_MAX = 0.5  # seconds a message held for reordering waits for a successor at most
REFUSALS_PER_ID = 4  # answers to one refused command id (`miucb fault` repeats it 4 times)
REFUSALS_PER_S = 16  # refusal answers a second at most, whatever arrives on the control key
COUNTERS = ("inbound", "outbound", "dropped", "delayed", "duplicated", "reordered",
            "partitioned", "out_of_range", "commands", "invalid_commands")


class _Watch:
    def __init__(self, on_join: Callable[[str], None], on_leave: Callable[[str], None]) -> None:
        self.on_join, self.on_leave = on_join, on_leave
        self.present: set[str] = set()
        self.hidden: set[str] = set()


class FaultyBus:
    """A :class:`Bus` that injects communication faults into what robot `robot` hears (and,
    for rules with direction out/both, publishes). See the module docstring; the rules are
    fault_rules.py's.

    Args:
        inner: the bus to wrap (a ZenohBus, a MemoryBus, or another wrapper).
        robot: this agent's robot id.
        spec: the rules in force from the start (the team file's `faults` section).
        seed: the mission seed; decisions are drawn from random.Random keyed by (seed, robot,
            direction, sender, topic).
        keys: the mission's key space (`Keys(mission)`); its control key is subscribed to.
        team: robot ids of the team; a command naming another robot is invalid.
        clock: time source (seconds); a fake one only with `threaded=False`.
        threaded: run delayed deliveries on a timer thread (else call `run_due()`).
    """

    def __init__(self, inner: Bus, robot: str, spec: FaultSpec | None, seed: int, keys: Keys, *,
                 team: Sequence[str] | None = None, clock: Callable[[], float] = time.monotonic,
                 threaded: bool = True) -> None:
        self.inner = inner
        self.robot = robot
        self.seed = int(seed)
        self.keys = keys
        self.team = list(team) if team is not None else None
        self.clock = clock
        self._root = keys.root + "/"
        self._lock = threading.RLock()
        self._counts = dict.fromkeys(COUNTERS, 0)
        self._rngs: dict[tuple[str, str, str], random.Random] = {}
        self._held: dict[tuple, tuple[object, list[tuple[float, Callable[[], None]]]]] = {}
        self._watches: list[_Watch] = []
        self._poses: dict[str, tuple[float, float]] = {}  # from the world's clock (range_m)
        self._sub_ids = itertools.count()
        self._seen_ids: deque[str] = deque(maxlen=256)
        self._applied_ids: deque[str] = deque(maxlen=256)
        self._warned_invalid = False
        self._sched = Scheduler(clock, threaded)
        now = clock()
        self._rules: list[ActiveRule] = []
        self._install([(r, r.duration) for r in (spec.rules if spec else [])], now)
        if self._rules:
            log.info("fault injection at %s: %s", robot, self.describe())
        self._refusals: deque[str] = deque(maxlen=256)  # command ids answered "refused"
        self._refused_at: deque[float] = deque()  # times of the last refusals (rate limit)
        if isinstance(inner, SignedBus):  # a command that fails its signature gets an answer
            self._control = inner.subscribe(keys.faults, self._on_control,
                                            refused=self._on_refused)
        else:
            self._control = inner.subscribe(keys.faults, self._on_control)

    # ---- rules ---------------------------------------------------------------------------------
    def _install(self, rules: list[tuple[FaultRule, float | None]], now: float) -> None:
        with self._lock:
            self._rules = [ActiveRule(r, None if d is None else now + d) for r, d in rules]
            for a in self._rules:
                if a.expires is not None:
                    self._sched.at(a.expires, self._expired)
            self._refresh_visibility()

    def _live(self, now: float) -> list[FaultRule]:
        return in_force(self._rules, now)

    def rules(self) -> list[FaultRule]:
        """The rules in force now."""
        with self._lock:
            return self._live(self.clock())

    def describe(self) -> str:
        rules = self.rules()
        return "; ".join(r.summary() for r in rules) if rules else "none"

    def _expired(self) -> None:
        with self._lock:
            now = self.clock()
            before = len(self._rules)
            self._rules = [a for a in self._rules if a.live(now)]
            if len(self._rules) != before:
                log.info("fault rule(s) expired at %s; in force now: %s", self.robot,
                         self.describe())
            self._refresh_visibility()

    def _world_faulted(self) -> bool:
        with self._lock:
            return any(r.include_world for r in self._live(self.clock()))

    def _cut(self, other: str, now: float) -> str | None:
        """What in force here separates this robot from `other` (see `fault_rules.cut`)."""
        return cut(self._live(now), self.robot, other, self._poses)

    def _note_poses(self, payload: bytes) -> None:
        """The world's full clocks carry every robot's position (kept, so that a range rule
        that comes into force mid-step has them at once); while a range rule is in force,
        links follow them (tokens of robots gone out of range leave, back in range join)."""
        try:
            poses = decode_strict(Clock, payload).poses
        except ProtocolError:
            return  # the shell rejects and counts it
        if not poses:
            return  # a lockstep heartbeat: the poses came with the step's full clock
        with self._lock:
            self._poses = {r: (float(p[0]), float(p[1])) for r, p in poses.items()}
            if any(r.range_m for r in self._live(self.clock())):
                self._refresh_visibility()

    def partitioned_from(self, other: str) -> bool:
        with self._lock:
            return self._cut(other, self.clock()) is not None

    # ---- counters ------------------------------------------------------------------------------
    def fault_counters(self) -> dict[str, int]:
        """What the injector did so far (for StateMsg.faults)."""
        with self._lock:
            return dict(self._counts)

    def _count(self, name: str, n: int = 1) -> None:
        self._counts[name] += n

    # ---- classification ------------------------------------------------------------------------
    def _sender(self, key: str) -> tuple[str, str] | None:
        """(sender, topic) of a faultable key, None for keys the injector never touches (own
        publications, state, control, liveliness, other missions)."""
        if not key.startswith(self._root):
            return None
        parts = key[len(self._root):].split("/")
        if parts[0] == "robot" and len(parts) >= 3:
            sender, topic = parts[1], parts[2]
            if sender == self.robot or topic == "state":
                return None
            return sender, topic
        if parts[0] == "world" and len(parts) >= 2:
            return WORLD, parts[1]
        return None

    def _draws(self, direction: str, sender: str, topic: str) -> list[float]:
        stream = (direction, sender, topic)
        rng = self._rngs.get(stream)
        if rng is None:
            rng = stream_rng(self.seed, self.robot, direction, sender, topic)
            self._rngs[stream] = rng
        return [rng.random() for _ in range(DRAWS)]

    # ---- the fault pipeline --------------------------------------------------------------------
    def _route(self, stream: tuple, sender: str, receiver: str, direction: str,
               deliver: Callable[[], None]) -> list[tuple[float, Callable[[], None]]]:
        """Decide the fate of one message; return its deliveries as (delay s, fn), in order
        (possibly with a message held before for reordering). Called under the lock."""
        now = self.clock()
        u = self._draws(direction, sender, topic=stream[-1])
        self._count("inbound" if direction == "in" else "outbound")
        fate = decide(self._live(now), self.robot, sender, receiver, direction, u, self._poses)
        if fate.cut:
            self._count(fate.cut)
            return []
        if fate.dropped:
            self._count("dropped")
            return []
        if len(fate.delays) == 2:
            self._count("duplicated")
        out = [(d, deliver) for d in fate.delays]
        self._count("delayed", sum(1 for d, _ in out if d > 0))
        held = self._held.pop(stream, None)
        if held is None and fate.reorder:
            token = object()
            self._held[stream] = (token, out)
            self._count("reordered")
            self._sched.at(now + HOLD_MAX, lambda: self._release(stream, token))
            return []
        if held is not None:
            last = max(d for d, _ in out)
            out = out + [(last, fn) for _, fn in held[1]]
        return out

    def _release(self, stream: tuple, token: object) -> None:
        with self._lock:
            held = self._held.get(stream)
            if held is None or held[0] is not token:
                return
            del self._held[stream]
        for _, fn in held[1]:
            fn()

    def _dispatch(self, deliveries: list[tuple[float, Callable[[], None]]]) -> None:
        """Run the undelayed deliveries now, in order, and schedule the others. A delivery with
        delay 0 that follows a delayed one (a released held message) waits for it."""
        now = self.clock()
        later = False
        for d, fn in deliveries:
            if d <= 0 and not later:
                fn()
            else:
                later = True
                self._sched.at(now + d, fn)

    # ---- Bus interface: publish / subscribe ----------------------------------------------------
    def publish(self, key: str, payload: bytes, reliable: bool = True,
                attachment: bytes | None = None) -> None:
        own = self._own_topic(key)
        if own is None:
            self.inner.publish(key, payload, reliable=reliable, attachment=attachment)
            return
        if self.inner.closed:
            raise BusClosedError("bus is closed")

        def send() -> None:
            if not self.inner.closed:
                self.inner.publish(key, payload, reliable=reliable, attachment=attachment)

        with self._lock:
            deliveries = self._route(("out", own), self.robot, "*", "out", send)
        self._dispatch(deliveries)

    def _own_topic(self, key: str) -> str | None:
        prefix = f"{self._root}robot/{self.robot}/"
        if not key.startswith(prefix):
            return None
        topic = key[len(prefix):].split("/")[0]
        return None if topic == "state" else topic

    def subscribe(self, keyexpr: str, handler: Callable[[str, bytes, bytes | None], None]
                  ) -> Declaration:
        sub = next(self._sub_ids)

        def on_sample(key: str, payload: bytes, attachment: bytes | None) -> None:
            who = self._sender(key)
            if who is None:
                handler(key, payload, attachment)
                return
            sender, topic = who
            if sender == WORLD and topic == "clock":
                self._note_poses(payload)
            if sender == WORLD and not self._world_faulted():
                handler(key, payload, attachment)  # the world's traffic: untouched, uncounted
                return

            def deliver() -> None:
                handler(key, payload, attachment)

            with self._lock:
                deliveries = self._route(("in", sub, sender, topic), sender, self.robot, "in",
                                         deliver)
            self._dispatch(deliveries)

        return self.inner.subscribe(keyexpr, on_sample)

    # ---- query / serve -------------------------------------------------------------------------
    def serve(self, keyexpr: str, handler: Callable[..., bytes | None], *,
              with_attachment: bool = False) -> Declaration:
        return self.inner.serve(keyexpr, handler, with_attachment=with_attachment)

    def query(self, key: str, payload: bytes | None = None, timeout: float = 1.0,
              attachment: bytes | None = None, accept=None) -> bytes | None:
        """Queries are never dropped nor delayed; across a partition there is no reply (at once,
        as Zenoh answers a get that no queryable is routed to)."""
        who = self._sender(key)
        if who is not None:
            with self._lock:
                cut = self._cut(who[0], self.clock())
                if cut:
                    self._count(cut)
                    return None
        reply = self.inner.query(key, payload, timeout=timeout, attachment=attachment,
                                 accept=accept)
        if reply is not None and who == (WORLD, "clock"):
            self._note_poses(reply)  # the full clock a robot asked for (its announcement lost)
        return reply

    # ---- liveliness ----------------------------------------------------------------------------
    def declare_token(self, key: str) -> Declaration:
        return self.inner.declare_token(key)

    def _hidden(self, key: str) -> bool:
        if not key.startswith(self._root + "alive/"):
            return False
        who = self.keys.who(key)
        if who == self.robot or not who:
            return False
        return self._cut(who, self.clock()) is not None

    def watch(self, keyexpr: str, on_join: Callable[[str], None],
              on_leave: Callable[[str], None]) -> Declaration:
        """Liveliness through a partition: a token of a robot outside this robot's group is not
        seen (it leaves when the partition starts, and comes back when it heals)."""
        w = _Watch(on_join, on_leave)

        def joined(key: str) -> None:
            with self._lock:
                w.present.add(key)
                if self._hidden(key):
                    w.hidden.add(key)
                    w.on_leave(key)  # "not there": the shell may assume it is until told
                    return
                w.on_join(key)

        def left(key: str) -> None:
            with self._lock:
                w.present.discard(key)
                if key in w.hidden:
                    w.hidden.discard(key)
                    return
                w.on_leave(key)

        with self._lock:
            self._watches.append(w)
        inner = self.inner.watch(keyexpr, joined, left)

        def undeclare() -> None:
            with self._lock, contextlib.suppress(ValueError):
                self._watches.remove(w)
            inner.undeclare()

        return Declaration("watch", keyexpr, undeclare)

    def _refresh_visibility(self) -> None:
        """After the rules changed: tokens newly cut off leave, tokens reachable again join.
        Under the lock; the watch handlers only enqueue."""
        with self._lock:
            for w in self._watches:
                for key in sorted(w.present):
                    hide = self._hidden(key)
                    if hide and key not in w.hidden:
                        w.hidden.add(key)
                        w.on_leave(key)
                    elif not hide and key in w.hidden:
                        w.hidden.discard(key)
                        w.on_join(key)

    # ---- live control --------------------------------------------------------------------------
    def _on_control(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        # a Zenoh thread: hand over to the timer thread
        self._sched.at(self.clock(), lambda: self.apply_command(payload))

    def _on_refused(self, key: str, payload: bytes, error: ProtocolError) -> None:
        # a Zenoh thread: the signing bus refused a command (already counted there)
        self._sched.at(self.clock(), lambda: self.refuse(payload, error))

    def refuse(self, payload: bytes | None, error: ProtocolError) -> bool:
        """Tell the sender of a command this robot will not obey why (a FaultAck with
        `applied` false, signed like all it says), so `miucb fault` can say it instead of
        guessing. Only for a command that decodes, has an id and addresses this robot; at most
        `REFUSALS_PER_ID` answers per id and `REFUSALS_PER_S` a second, so junk on the control
        key cannot make robots talk much. True if it answered."""
        try:
            cmd = decode_strict(FaultCommand, payload)
        except ProtocolError:
            return False
        if not cmd.id or (cmd.robots is not None and self.robot not in cmd.robots):
            return False
        now = self.clock()
        with self._lock:
            while self._refused_at and now - self._refused_at[0] >= 1.0:
                self._refused_at.popleft()
            if (self._refusals.count(cmd.id) >= REFUSALS_PER_ID
                    or len(self._refused_at) >= REFUSALS_PER_S):
                return False
            self._refusals.append(cmd.id)
            self._refused_at.append(now)
        reason = f"{error.kind}: {error.reason}"[:200]
        with contextlib.suppress(Exception):
            self.inner.publish(self.keys.robot(self.robot, ACK_TOPIC),
                               encode(FaultAck(robot=self.robot, id=cmd.id, op=cmd.op,
                                               applied=False, reason=reason)))
        return True

    def apply_command(self, payload: bytes | None) -> bool:
        """Apply a msgpack FaultCommand (as received on the control key); False if it was
        invalid (counted; one naming a robot the team does not have is answered as refused),
        a repeat, or not addressed to this robot."""
        try:
            cmd = decode_strict(FaultCommand, payload)  # no coercion, like every inbound message
            bad = cmd.unknown(self.team)
            if bad:
                raise ProtocolError("FaultCommand", f"unknown robot {bad[0]!r}")
        except ProtocolError as e:
            with self._lock:
                self._count("invalid_commands")
            if not self._warned_invalid:
                self._warned_invalid = True
                log.warning("ignored an invalid fault command (%s); further ones are only "
                            "counted", e)
            self.refuse(payload, e)
            return False
        with self._lock:
            if cmd.id:
                if cmd.id in self._seen_ids:
                    if cmd.id in self._applied_ids:  # a repeat: the sender may have missed
                        self._ack(cmd)  # the first acknowledgement
                    return False
                self._seen_ids.append(cmd.id)
            if cmd.robots is not None and self.robot not in cmd.robots:
                return False
            if cmd.id:
                self._applied_ids.append(cmd.id)
            now = self.clock()
            if cmd.op == "clear":
                self._install([], now)
            else:
                self._install([(r, r.duration or cmd.duration) for r in cmd.rules], now)
            self._count("commands")
            log.info("fault command %s at %s; in force now: %s", cmd.op, self.robot,
                     self.describe())
        self._ack(cmd)
        return True

    def _ack(self, cmd: FaultCommand) -> None:
        """Say on our own (signed) bus that we applied `cmd`; never raises."""
        if cmd.id:
            with contextlib.suppress(Exception):
                self.inner.publish(self.keys.robot(self.robot, ACK_TOPIC),
                                   encode(FaultAck(robot=self.robot, id=cmd.id, op=cmd.op)))

    # ---- the rest of the interface -------------------------------------------------------------
    def run_due(self) -> int:
        """Without the timer thread (threaded=False): deliver what is due by the clock."""
        return self._sched.run_due()

    def pending(self) -> int:
        """Deliveries and events waiting on the timer."""
        return self._sched.pending()

    def counters(self) -> dict[str, int]:
        return self.inner.counters()

    @property
    def closed(self) -> bool:
        return self.inner.closed

    def close(self) -> None:
        """Stop the timer (pending deliveries are dropped), then close the inner bus."""
        self._sched.close()
        with contextlib.suppress(Exception):
            self._control.undeclare()
        self.inner.close()

    def __enter__(self) -> FaultyBus:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def __getattr__(self, name: str) -> Any:  # session, zid, peers... of the inner bus
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)

    def __repr__(self) -> str:
        return f"<FaultyBus {self.robot} rules={len(self._rules)} over {self.inner!r}>"
