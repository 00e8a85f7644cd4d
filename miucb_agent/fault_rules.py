"""The fault models and the pure decisions of the fault injector (`faults.py`, the shell).

The models: :class:`FaultRule` (an item of the team file's ``faults:`` list), :class:`FaultSpec`
(the list), :class:`FaultCommand` (``control/faults``: change them live) and :class:`FaultAck`
(``robot/<id>/fault_ack``: a robot applied one, or refused it and why).

Faults: ``drop`` probability, ``delay_ms`` + uniform ``jitter_ms``, ``duplicate`` probability,
``reorder`` probability (the message is held and released right after the next one on the same
link and topic, or after ``faults.HOLD_MAX`` seconds), ``partition`` (groups of robots: a robot
does not hear, get query replies from, nor see the liveliness token of robots outside its group;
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
groups).

The decisions (:func:`decide`, :func:`cut`, :func:`combine`) say what happens to one message,
given the rules in force, the link, the robots' positions and the message's uniform draws: cut
by a partition or a range, dropped, or delivered once or twice after some delay, perhaps held
for reordering. They keep no state and do no I/O, so they can be tested alone; the injector
holds the timers, the queues and the random streams.

Determinism: every message draws the same fixed number (:data:`DRAWS`) of uniforms from a
``random.Random`` keyed by (seed, robot, direction, sender, topic) (:func:`stream_rng`),
whatever the rules, so with the same seed the i-th message of a link and topic meets the same
fate.
"""

from __future__ import annotations

import math
import random
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from miucb_world.kernel.keys import WORLD
from miucb_world.kernel.scenario import ScenarioError
from miucb_world.kernel.wire import Message

__all__ = [
    "ACK_TOPIC",
    "DRAWS",
    "ActiveRule",
    "Effect",
    "Fate",
    "FaultAck",
    "FaultCommand",
    "FaultRule",
    "FaultSpec",
    "applies",
    "combine",
    "cut",
    "decide",
    "in_force",
    "stream_rng",
]

DRAWS = 5  # uniforms drawn per message: drop, duplicate, reorder, jitter of each of 2 copies

Direction = Literal["in", "out"]  # of one message: received, or published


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
    """`robot/<id>/fault_ack`: this robot applied fault command `id`, or (`applied` false)
    refused it and `reason` says why (an unsigned or forged command, an unknown robot id).
    Published on the robot's own bus, so signed like everything it says: how `miucb fault`
    learns who obeyed, and why the others did not."""

    robot: str = Field(max_length=32)
    id: str = Field(max_length=64)
    op: Literal["set", "clear"]
    applied: bool = True
    reason: str = Field("", max_length=200)


ACK_TOPIC = "fault_ack"



# --------------------------------------------------------------------------------------------------
# Decisions
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ActiveRule:
    """A rule installed in an injector, and when it clears itself."""

    rule: FaultRule
    expires: float | None  # clock time, None: until cleared

    def live(self, now: float) -> bool:
        return self.expires is None or now < self.expires


def in_force(active: Iterable[ActiveRule], now: float) -> list[FaultRule]:
    """The rules of `active` not yet expired at clock time `now`."""
    return [a.rule for a in active if a.live(now)]


@dataclass
class Effect:
    """What the matching rules do to one message, combined."""

    drop: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    delay: float = 0.0  # s
    jitter: float = 0.0  # s


@dataclass(frozen=True)
class Fate:
    """What happens to one message. `cut`: "partitioned" or "out_of_range" (the message is not
    delivered, nor dropped); else, unless `dropped`, it is delivered once per delay in `delays`
    (seconds; two: duplicated), and `reorder` asks to hold it until the next one."""

    cut: str | None = None
    dropped: bool = False
    delays: tuple[float, ...] = ()
    reorder: bool = False


def applies(r: FaultRule, robot: str, sender: str, receiver: str, direction: Direction) -> bool:
    """Whether rule `r`, at robot `robot`'s injector, acts on a message of that link and
    direction (`receiver` is "*" for what `robot` publishes)."""
    if direction == "in" and r.direction == "out":
        return False
    if direction == "out" and r.direction == "in":
        return False
    if sender == WORLD and not r.include_world:
        return False
    if r.links is not None:
        return direction == "in" and (sender, receiver) in r.links
    return r.robots is None or robot in r.robots


def combine(rules: Iterable[FaultRule], robot: str, sender: str, receiver: str,
            direction: Direction) -> Effect:
    """The effect of every rule that applies: probabilities as independent events, delays and
    jitters summed."""
    e = Effect()
    keep_drop = keep_dup = keep_reorder = 1.0
    for r in rules:
        if not applies(r, robot, sender, receiver, direction):
            continue
        keep_drop *= 1 - r.drop
        keep_dup *= 1 - r.duplicate
        keep_reorder *= 1 - r.reorder
        e.delay += r.delay_ms / 1000
        e.jitter += r.jitter_ms / 1000
    e.drop, e.duplicate, e.reorder = 1 - keep_drop, 1 - keep_dup, 1 - keep_reorder
    return e


def _group(groups: list[list[str]], who: str) -> int:
    for i, g in enumerate(groups):
        if who in g:
            return i
    return -1


def cut(rules: Iterable[FaultRule], robot: str, other: str,
        poses: Mapping[str, tuple[float, float]]) -> str | None:
    """What in `rules` separates `robot` from `other`: "partitioned" (a partition),
    "out_of_range" (a range rule, with both positions in `poses` known), or None."""
    for r in rules:
        if (r.partition is None and r.range_m is None) or not applies(
                r, robot, other, robot, "in"):
            continue
        if r.partition is not None and (_group(r.partition, other)
                                        != _group(r.partition, robot)):
            return "partitioned"
        if r.range_m is not None:
            p, q = poses.get(robot), poses.get(other)
            if p is not None and q is not None and math.dist(p, q) > r.range_m:
                return "out_of_range"
    return None


def decide(rules: Sequence[FaultRule], robot: str, sender: str, receiver: str,
           direction: Direction, u: Sequence[float],
           poses: Mapping[str, tuple[float, float]]) -> Fate:
    """The fate of one message at `robot`'s injector, from its DRAWS uniforms `u` (drop,
    duplicate, reorder, the jitter of each copy). Only received messages can be cut."""
    why = cut(rules, robot, sender, poses) if direction == "in" else None
    if why:
        return Fate(cut=why)
    e = combine(rules, robot, sender, receiver, direction)
    if u[0] < e.drop:
        return Fate(dropped=True)
    copies = 2 if u[1] < e.duplicate else 1
    return Fate(delays=tuple(e.delay + u[3 + i] * e.jitter for i in range(copies)),
                reorder=u[2] < e.reorder)


def stream_rng(seed: int, robot: str, direction: str, sender: str, topic: str) -> random.Random:
    """The random stream of one (robot, direction, sender, topic): each of its messages draws
    DRAWS uniforms from it, whatever the rules."""
    return random.Random(f"miucb-faults/{seed}/{robot}/{direction}/{sender}/{topic}")
