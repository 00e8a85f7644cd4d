"""Communication-fault injection: a seeded Bus wrapper that makes an agent hear its team badly.

:class:`FaultyBus` wraps the agent's bus (``FaultyBus(inner, robot, spec, seed, keys)``) and has
the same interface (:class:`miucb_world.kernel.bus.Bus`). It applies fault *rules* to
robot-to-robot traffic:

* **inbound** (the default): in the subscribe-handler path of the receiving robot, per link
  (sender, receiver), the sender taken from the key ``.../robot/<sender>/...``. A drop means "this
  robot did not hear that message"; the other robots may still hear it.
* **outbound** (``direction: out`` or ``both``): on what the robot publishes (a drop: nobody
  hears it). The robot's own outbox is filled before the publication, so a teammate can still
  pull a dropped message.

Faults: ``drop`` probability, ``delay_ms`` + uniform ``jitter_ms``, ``duplicate`` probability,
``reorder`` probability (the message is held and released right after the next one on the same
link and topic, or after ``HOLD_MAX`` seconds), ``partition`` (groups of robots: a robot does
not hear, get query replies from, nor see the liveliness token of robots outside its group;
robots named in no group form one more group together), and ``range_m`` (a simulated radio's
range: a link is cut like a partition while the two robots are more than that many metres
apart, by the positions the world's clock carries, so links come and go as robots move; the
world's own link is never range-limited). Several active rules combine: drop,
duplicate and reorder probabilities as independent events, delays and jitters add up.

Scope of a rule: all links (default), ``robots: [red]`` (applied by those robots' injectors: to
what they receive, and with ``direction: out`` to what they publish), or ``links: [[red, green]]``
(directed sender -> receiver, applied where it is received). ``duration`` (s) makes a rule clear
by itself. The world's traffic (clock, status, step replies) is never touched unless a rule says
``include_world: true`` (then "world" is a sender, and may be named in links and partition
groups). Queries (outbox pulls, belief, world steps) are never dropped or delayed, only cut by a
partition: that is how lockstep survives drops, by pulling what is missing from the sender's
outbox after a second.

Determinism: every message draws the same fixed number of uniforms from a ``random.Random``
keyed by (seed, robot, direction, sender, topic), whatever the rules, so with the same seed the
i-th message of a link and topic meets the same fate.

Delays never block Zenoh's callback threads: one timer thread keeps a heap of due deliveries and
later calls the inner handler (which only enqueues).

Live control: the injector subscribes to ``miucb/<mission>/control/faults``; a
:class:`FaultCommand` (``op: set`` replaces the addressed robots' rules, ``op: clear`` removes
them) is applied on the timer thread; an invalid one is counted and ignored. ``miucb fault``
sends one (``deploy/faults_cli.py``).

Counters (``fault_counters()``, put in ``StateMsg.faults``): ``inbound``/``outbound`` (messages
the injector considered), ``dropped``, ``delayed`` (deliveries), ``duplicated``, ``reordered``
(messages held back), ``partitioned`` (messages and queries cut by a partition),
``out_of_range`` (those cut by a range rule), ``commands``
(applied), ``invalid_commands``.
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import logging
import math
import random
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from miucb_world.kernel.bus import Bus, BusClosedError, Declaration
from miucb_world.kernel.checks import decode_strict
from miucb_world.kernel.keys import WORLD
from miucb_world.kernel.scenario import ScenarioError
from miucb_world.kernel.wire import Clock, Keys, Message, ProtocolError, encode

__all__ = [
    "COUNTERS",
    "FaultCommand",
    "FaultRule",
    "FaultSpec",
    "FaultyBus",
]

log = logging.getLogger("miucb.faults")

HOLD_MAX = 0.5  # seconds a message held for reordering waits for a successor at most
COUNTERS = ("inbound", "outbound", "dropped", "delayed", "duplicated", "reordered",
            "partitioned", "out_of_range", "commands", "invalid_commands")
_DRAWS = 5  # uniforms drawn per message: drop, duplicate, reorder, jitter of each of 2 copies

RobotId = str


# --------------------------------------------------------------------------------------------------
# Models
# --------------------------------------------------------------------------------------------------


class FaultRule(BaseModel):
    """One fault rule (an item of the team file's `faults:` list, or of `FaultCommand.rules`)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    drop: float = Field(0.0, ge=0, le=1, description="probability a message is lost")
    delay_ms: float = Field(0.0, ge=0, le=60_000, description="fixed delay, ms")
    jitter_ms: float = Field(0.0, ge=0, le=60_000, description="plus a uniform 0..jitter, ms")
    duplicate: float = Field(0.0, ge=0, le=1, description="probability a message comes twice")
    reorder: float = Field(0.0, ge=0, le=1, description="probability a message is held back "
                           "until after the next one")
    partition: list[list[str]] | None = Field(None, description="groups of robots that cannot "
                                              "hear each other; unlisted ones form one more group")
    range_m: float | None = Field(None, gt=0, le=1e6, description="a robot-to-robot link is up "
                                  "only while the two robots are within this many metres")
    robots: list[str] | None = Field(None, description="apply only at these robots")
    links: list[tuple[str, str]] | None = Field(None, description="apply only to these directed "
                                                "(sender, receiver) links")
    direction: Literal["in", "out", "both"] = Field(
        "in", description="in: what the robot receives; out: what it publishes")
    include_world: bool = Field(False, description="also the world's clock/status/step traffic")
    duration: float | None = Field(None, gt=0, description="seconds until the rule clears itself")

    @model_validator(mode="after")
    def _check(self) -> FaultRule:
        if self.robots is not None and self.links is not None:
            raise ValueError("give 'robots' or 'links', not both")
        if not (self.drop or self.delay_ms or self.jitter_ms or self.duplicate or self.reorder
                or self.partition or self.range_m):
            raise ValueError("a rule must set at least one of drop, delay_ms, jitter_ms, "
                             "duplicate, reorder, partition, range_m")
        if self.range_m is not None and self.direction == "out":
            raise ValueError("a range applies to what is received: use direction 'in' or "
                             "'both'")
        if self.links is not None and self.direction != "in":
            raise ValueError("links are applied where they are received: use direction 'in'")
        if self.partition is not None:
            if self.direction == "out":
                raise ValueError("a partition applies to what is received: use direction "
                                 "'in' or 'both'")
            seen: set[str] = set()
            for group in self.partition:
                if not group:
                    raise ValueError("partition: empty group")
                for name in group:
                    if name in seen:
                        raise ValueError(f"partition: {name!r} is in two groups")
                    seen.add(name)
            if WORLD in seen and not self.include_world:
                raise ValueError("partition: 'world' needs include_world: true")
        for name in self.robots or ():
            if name == WORLD:
                raise ValueError("robots: the world has no injector; use include_world and "
                                 "links or partition groups")
        for s, r in self.links or ():
            if r == WORLD:
                raise ValueError("links: the world has no injector, it cannot be a receiver")
            if s == WORLD and not self.include_world:
                raise ValueError("links: a link from 'world' needs include_world: true")
        return self

    def names(self) -> set[str]:
        """Every robot id the rule mentions ('world' excluded)."""
        out = set(self.robots or ())
        for s, r in self.links or ():
            out |= {s, r}
        for group in self.partition or ():
            out |= set(group)
        out.discard(WORLD)
        return out

    def summary(self) -> str:
        parts = []
        if self.partition:
            parts.append("partition " + " / ".join(",".join(g) for g in self.partition))
        if self.range_m:
            parts.append(f"range {self.range_m:g} m")
        if self.drop:
            parts.append(f"drop {self.drop:g}")
        if self.delay_ms or self.jitter_ms:
            jitter = f" + U(0, {self.jitter_ms:g})" if self.jitter_ms else ""
            parts.append(f"delay {self.delay_ms:g}{jitter} ms")
        if self.duplicate:
            parts.append(f"duplicate {self.duplicate:g}")
        if self.reorder:
            parts.append(f"reorder {self.reorder:g}")
        if self.links is not None:
            parts.append("on " + ", ".join(f"{s}->{r}" for s, r in self.links))
        elif self.robots is not None:
            parts.append("at " + ",".join(self.robots))
        if self.direction != "in":
            parts.append(f"direction {self.direction}")
        if self.include_world:
            parts.append("world included")
        if self.duration:
            parts.append(f"for {self.duration:g} s")
        return ", ".join(parts)


def _unknown(names: Iterable[str], team: Sequence[str] | None) -> list[str]:
    if team is None:
        return []
    return sorted(set(names) - set(team))


class FaultSpec(BaseModel):
    """The fault rules an injector starts with (the team file's top-level `faults:` list)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    rules: list[FaultRule] = []

    @classmethod
    def from_section(cls, section: object, source: str = "<team file>",
                     robots: Sequence[str] | None = None) -> FaultSpec:
        """Validate a team file's `faults` section (a list of rules, or absent).

        Raises ScenarioError naming the file, the field (`faults.0.drop`) and the reason.
        """
        head = f"{source}: invalid team file (faults section)"
        if section is None:
            return cls()
        if not isinstance(section, list):
            raise ScenarioError(f"{head}\n  faults: must be a list of fault rules, got "
                                f"{type(section).__name__}")
        try:
            spec = cls.model_validate({"rules": section})
        except ValidationError as err:
            lines = [head]
            for e in err.errors():
                loc = ".".join(str(p) for p in ("faults", *e["loc"][1:]))
                lines.append(f"  {loc}: {e['msg']}")
            raise ScenarioError("\n".join(lines)) from None
        for i, rule in enumerate(spec.rules):
            bad = _unknown(rule.names(), robots)
            if bad:
                raise ScenarioError(f"{head}\n  faults.{i}: unknown robot {bad[0]!r} (the team "
                                    f"has {', '.join(robots or ())})")
        return spec


class FaultCommand(Message):
    """`control/faults`: change the faults of a running mission."""

    op: Literal["set", "clear"]
    rules: list[FaultRule] = []
    robots: list[str] | None = None  # the robots whose injectors obey; None: every robot
    duration: float | None = Field(None, gt=0)  # for rules that give none
    id: str = Field("", max_length=64)  # repeats of one command (same id) are applied once

    @model_validator(mode="after")
    def _check(self) -> FaultCommand:
        if self.op == "clear" and self.rules:
            raise ValueError("'clear' takes no rules")
        return self

    def unknown(self, team: Sequence[str] | None) -> list[str]:
        """The robots it names (in its rules or `robots`) that `team` does not have: checked
        by `miucb fault` before sending, and by every injector on receipt."""
        return _unknown([n for r in self.rules for n in r.names()] + list(self.robots or ()),
                        team)


class FaultAck(Message):
    """`robot/<id>/fault_ack`: this robot applied fault command `id` (published on its own bus,
    so signed like everything it says): how `miucb fault` learns who obeyed."""

    robot: str = Field(max_length=32)
    id: str = Field(max_length=64)
    op: Literal["set", "clear"]


ACK_TOPIC = "fault_ack"


# --------------------------------------------------------------------------------------------------
# The timer
# --------------------------------------------------------------------------------------------------


class _Scheduler:
    """A heap of (due, seq, fn). Threaded: one daemon thread runs each fn when due. Not threaded
    (tests with a fake clock): `run_due()` runs what is due now."""

    def __init__(self, clock: Callable[[], float], threaded: bool) -> None:
        self.clock = clock
        self._heap: list[tuple[float, int, Callable[[], None]]] = []
        self._seq = itertools.count()
        self._cv = threading.Condition()
        self._stop = False
        self._thread: threading.Thread | None = None
        if threaded:
            self._thread = threading.Thread(target=self._run, name="miucb-faults", daemon=True)
            self._thread.start()

    def at(self, due: float, fn: Callable[[], None]) -> None:
        with self._cv:
            if self._stop:
                return
            heapq.heappush(self._heap, (due, next(self._seq), fn))
            self._cv.notify()

    def pending(self) -> int:
        with self._cv:
            return len(self._heap)

    @staticmethod
    def _call(fn: Callable[[], None]) -> None:
        try:
            fn()
        except BusClosedError:
            pass
        except Exception:
            log.exception("delayed delivery failed")

    def run_due(self) -> int:
        """Run everything due by the clock (in due order); returns how many ran."""
        n = 0
        while True:
            with self._cv:
                if not self._heap or self._heap[0][0] > self.clock():
                    return n
                _, _, fn = heapq.heappop(self._heap)
            self._call(fn)
            n += 1

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._stop:
                    if not self._heap:
                        self._cv.wait()
                        continue
                    wait = self._heap[0][0] - self.clock()
                    if wait <= 0:
                        break
                    self._cv.wait(wait)
                if self._stop:
                    return
                _, _, fn = heapq.heappop(self._heap)
            self._call(fn)

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._heap.clear()
            self._cv.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)


# --------------------------------------------------------------------------------------------------
# The injector
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Active:
    rule: FaultRule
    expires: float | None  # clock time, None: until cleared


@dataclass
class _Effect:
    drop: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    delay: float = 0.0  # s
    jitter: float = 0.0  # s


class _Watch:
    def __init__(self, on_join: Callable[[str], None], on_leave: Callable[[str], None]) -> None:
        self.on_join, self.on_leave = on_join, on_leave
        self.present: set[str] = set()
        self.hidden: set[str] = set()


def _group(groups: list[list[str]], who: str) -> int:
    for i, g in enumerate(groups):
        if who in g:
            return i
    return -1


class FaultyBus:
    """A :class:`Bus` that injects communication faults into what robot `robot` hears (and,
    for rules with direction out/both, publishes). See the module docstring.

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
        self._sched = _Scheduler(clock, threaded)
        now = clock()
        self._rules: list[_Active] = []
        self._install([(r, r.duration) for r in (spec.rules if spec else [])], now)
        if self._rules:
            log.info("fault injection at %s: %s", robot, self.describe())
        self._control = inner.subscribe(keys.faults, self._on_control)

    # ---- rules ---------------------------------------------------------------------------------
    def _install(self, rules: list[tuple[FaultRule, float | None]], now: float) -> None:
        with self._lock:
            self._rules = [_Active(r, None if d is None else now + d) for r, d in rules]
            for a in self._rules:
                if a.expires is not None:
                    self._sched.at(a.expires, self._expired)
            self._refresh_visibility()

    def _live(self, now: float) -> list[FaultRule]:
        return [a.rule for a in self._rules if a.expires is None or now < a.expires]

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
            self._rules = [a for a in self._rules if a.expires is None or now < a.expires]
            if len(self._rules) != before:
                log.info("fault rule(s) expired at %s; in force now: %s", self.robot,
                         self.describe())
            self._refresh_visibility()

    def _matches(self, r: FaultRule, sender: str, receiver: str, direction: str) -> bool:
        if direction == "in" and r.direction == "out":
            return False
        if direction == "out" and r.direction == "in":
            return False
        if sender == WORLD and not r.include_world:
            return False
        if r.links is not None:
            return direction == "in" and (sender, receiver) in r.links
        return r.robots is None or self.robot in r.robots

    def _effect(self, sender: str, receiver: str, direction: str, now: float) -> _Effect:
        e = _Effect()
        keep_drop = keep_dup = keep_reorder = 1.0
        for r in self._live(now):
            if not self._matches(r, sender, receiver, direction):
                continue
            keep_drop *= 1 - r.drop
            keep_dup *= 1 - r.duplicate
            keep_reorder *= 1 - r.reorder
            e.delay += r.delay_ms / 1000
            e.jitter += r.jitter_ms / 1000
        e.drop, e.duplicate, e.reorder = 1 - keep_drop, 1 - keep_dup, 1 - keep_reorder
        return e

    def _world_faulted(self) -> bool:
        with self._lock:
            return any(r.include_world for r in self._live(self.clock()))

    def _cut(self, other: str, now: float) -> str | None:
        """What in force here separates this robot from `other`: "partitioned" (a partition),
        "out_of_range" (a range rule, with both positions known), or None."""
        for r in self._live(now):
            if (r.partition is None and r.range_m is None) or not self._matches(
                    r, other, self.robot, "in"):
                continue
            if r.partition is not None and (_group(r.partition, other)
                                            != _group(r.partition, self.robot)):
                return "partitioned"
            if r.range_m is not None:
                p, q = self._poses.get(self.robot), self._poses.get(other)
                if p is not None and q is not None and math.dist(p, q) > r.range_m:
                    return "out_of_range"
        return None

    def _note_poses(self, payload: bytes) -> None:
        """The world's clock carries every robot's position: while a range rule is in force,
        links follow them (tokens of robots gone out of range leave, back in range join)."""
        with self._lock:
            if not any(r.range_m for r in self._live(self.clock())):
                return
        try:
            poses = decode_strict(Clock, payload).poses
        except ProtocolError:
            return  # the shell rejects and counts it
        with self._lock:
            self._poses = {r: (float(p[0]), float(p[1])) for r, p in poses.items()}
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
            rng = random.Random(f"miucb-faults/{self.seed}/{self.robot}/{direction}/{sender}/"
                                f"{topic}")
            self._rngs[stream] = rng
        return [rng.random() for _ in range(_DRAWS)]

    # ---- the fault pipeline --------------------------------------------------------------------
    def _route(self, stream: tuple, sender: str, receiver: str, direction: str,
               deliver: Callable[[], None]) -> list[tuple[float, Callable[[], None]]]:
        """Decide the fate of one message; return its deliveries as (delay s, fn), in order
        (possibly with a message held before for reordering). Called under the lock."""
        now = self.clock()
        u = self._draws(direction, sender, topic=stream[-1])
        self._count("inbound" if direction == "in" else "outbound")
        cut = self._cut(sender, now) if direction == "in" else None
        if cut:
            self._count(cut)
            return []
        e = self._effect(sender, receiver, direction, now)
        if u[0] < e.drop:
            self._count("dropped")
            return []
        copies = 2 if u[1] < e.duplicate else 1
        if copies == 2:
            self._count("duplicated")
        out = [(e.delay + u[3 + i] * e.jitter, deliver) for i in range(copies)]
        self._count("delayed", sum(1 for d, _ in out if d > 0))
        held = self._held.pop(stream, None)
        if held is None and u[2] < e.reorder:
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
        return self.inner.query(key, payload, timeout=timeout, attachment=attachment,
                                accept=accept)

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

    def apply_command(self, payload: bytes | None) -> bool:
        """Apply a msgpack FaultCommand (as received on the control key); False if it was
        invalid (counted), a repeat, or not addressed to this robot."""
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
