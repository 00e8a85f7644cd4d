"""`miucb fault`: build a FaultCommand from command-line arguments and send it to a running
mission's fault injectors (`miucb_agent/faults.py`) as a Zenoh client, then print who
acknowledged it.

The command-line side of fault injection, apart from the injector: a robot process needs only
the injector and the models (FaultRule, FaultCommand, FaultAck: `miucb_agent/fault_rules.py`),
never argparse or this sender.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from typing import Any

from pydantic import ValidationError

from deploy.argtypes import (
    endpoint,
    metres,
    millis,
    probability,
    seconds,
    security_arguments,
)
from deploy.teamfile import DEFAULT_ENDPOINT
from deploy.watch.client import Unreachable, Verify, open_client
from miucb_agent.fault_rules import ACK_TOPIC, FaultAck, FaultCommand, FaultRule
from miucb_world.kernel.bus import Bus
from miucb_world.kernel.checks import decode_strict
from miucb_world.kernel.wire import Keys, ProtocolError, encode

ACK_WAIT = 3.0  # seconds `miucb fault` waits for acknowledgements


def _names(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError(f"expected robot ids separated by commas, got {text!r}")
    return names


def _partition(text: str) -> list[list[str]]:
    groups = [[n.strip() for n in g.split(",") if n.strip()] for g in text.split("/")]
    if not groups or any(not g for g in groups):
        raise argparse.ArgumentTypeError(
            f"expected groups of robot ids like red,green/blue, got {text!r}")
    return groups


def _links(text: str) -> list[tuple[str, str]]:
    out = []
    for part in text.split(","):
        s, sep, r = part.strip().partition(":")
        if not sep or not s or not r:
            raise argparse.ArgumentTypeError(
                f"expected SENDER:RECEIVER[,SENDER:RECEIVER...], got {text!r}")
        out.append((s, r))
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The `miucb fault` arguments; the security options go before or after set/clear."""
    def common(q, suppress: bool) -> None:
        security_arguments(q, suppress)
        d = {"default": argparse.SUPPRESS} if suppress else {}
        q.add_argument("--operator", metavar="NAME", help="the operator whose key in --keys DIR "
                       "signs the command (default fault: operator:fault)",
                       **(d or {"default": "fault"}))
        q.add_argument("--mission", help="mission name (default: the team file's scenario)", **d)
        q.add_argument("--connect", metavar="ENDPOINT", action="append", type=endpoint,
                       help="Zenoh endpoint to connect to, repeatable (default: the team file's "
                       f"zenoh.world_endpoint, else {DEFAULT_ENDPOINT})", **d)
        q.add_argument("--run", metavar="DIR",
                       help="the output directory of the running 'miucb up' (e.g. "
                       "runs/<scenario>-seed<S>): its endpoint, mission, robots and key", **d)
        q.add_argument("--wait", type=seconds, metavar="S",
                       help="seconds to keep trying to reach the endpoint (default 10)",
                       **({"default": argparse.SUPPRESS} if suppress else {"default": 10.0}))
        q.add_argument("--ack-wait", type=seconds, metavar="S",
                       help=f"seconds to wait for every addressed robot's answer (default "
                       f"{ACK_WAIT:g})",
                       **({"default": argparse.SUPPRESS} if suppress else {"default": ACK_WAIT}))

    p.add_argument("teamfile", nargs="?", metavar="TEAMFILE",
                   help="team file of the running mission (its name, robots, endpoint)")
    common(p, False)
    ops = p.add_subparsers(dest="op", required=True, metavar="{set,clear}")
    s = ops.add_parser("set", help="replace the faults of the addressed robots",
                       description="Replace the faults of the addressed robots (all, unless "
                       "--robots; with --link, the receivers) with one rule.")
    s.add_argument("--drop", type=probability, default=0.0, metavar="P",
                   help="probability a robot-to-robot message is lost")
    s.add_argument("--delay-ms", type=millis, default=0.0, metavar="MS", help="fixed delay")
    s.add_argument("--jitter-ms", type=millis, default=0.0, metavar="MS",
                   help="plus a uniform random delay up to this")
    s.add_argument("--duplicate", type=probability, default=0.0, metavar="P",
                   help="probability a message is delivered twice")
    s.add_argument("--reorder", type=probability, default=0.0, metavar="P",
                   help="probability a message is held until after the next one")
    s.add_argument("--partition", type=_partition, metavar="GROUPS",
                   help="robot groups that cannot hear each other, e.g. red,green/blue")
    s.add_argument("--range-m", type=metres, metavar="R",
                   help="robot-to-robot links are up only while the two robots are within R "
                   "metres (by the world's positions), so they come and go as robots move")
    s.add_argument("--direction", choices=["in", "out", "both"], default="in",
                   help="apply to what robots receive (default), publish, or both")
    s.add_argument("--include-world", action="store_true",
                   help="also fault the world's clock/status traffic")
    c = ops.add_parser("clear", help="remove the faults of the addressed robots",
                       description="Remove every fault rule of the addressed robots (all, "
                       "unless --robots).")
    for q in (s, c):
        scope = q.add_mutually_exclusive_group()
        scope.add_argument("--robots", type=_names, metavar="IDS",
                           help="only these robots' injectors, e.g. red,green")
        if q is s:
            scope.add_argument("--link", type=_links, metavar="S:R",
                               help="only these directed links, e.g. red:green (applied at "
                               "the receiver)")
            q.add_argument("--duration", type=seconds, metavar="S",
                           help="the faults clear themselves after S seconds")
        common(q, True)


def command_from_args(args) -> FaultCommand:
    """The FaultCommand `miucb fault ... set|clear ...` describes; ValueError if it is not
    one (for instance `set` with nothing to do)."""
    cmd_id = uuid.uuid4().hex
    if args.op == "clear":
        return FaultCommand(op="clear", robots=args.robots, id=cmd_id)
    rule: dict[str, Any] = {k: getattr(args, k) for k in
                            ("drop", "delay_ms", "jitter_ms", "duplicate", "reorder") if
                            getattr(args, k)}
    if args.partition:
        rule["partition"] = args.partition
    if args.range_m:
        rule["range_m"] = args.range_m
    if args.direction != "in":
        rule["direction"] = args.direction
    if args.include_world:
        rule["include_world"] = True
    robots = args.robots
    if args.link:
        rule["links"] = [list(x) for x in args.link]
        robots = sorted({r for _, r in args.link})
    try:
        return FaultCommand(op="set", rules=[FaultRule(**rule)], robots=robots,
                            duration=args.duration, id=cmd_id)
    except ValidationError as err:
        e = err.errors()[0]
        raise ValueError(e["msg"].removeprefix("Value error, ")) from None


def check_command(cmd: FaultCommand, team: Sequence[str] | None) -> None:
    """ValueError if the command names a robot the team does not have."""
    bad = cmd.unknown(team)
    if bad:
        raise ValueError(f"unknown robot {bad[0]!r} (the team has {', '.join(team or ())})")


def command_json(cmd: FaultCommand) -> str:
    """The command as sent, in JSON without defaults: what `miucb fault` prints."""
    data = cmd.model_dump(mode="json", exclude_defaults=True)
    data = {"v": cmd.v, **data}
    if cmd.rules:
        data["rules"] = [r.model_dump(mode="json", exclude_defaults=True) for r in cmd.rules]
    return json.dumps(data)


# what to do about a refusal, by the kind of error the robots gave (ProtocolError.kind)
_HINTS = {
    "auth:unsigned": "the command went out unsigned and this mission is signed: give its keys "
                     "(--keys DIR, or --run DIR, the output directory of its 'miucb up')",
    "auth:forged": "the keys are not this mission's: give the running mission's keys (--keys "
                   "DIR, or --run DIR)",
    "auth:wrong-sender": "the mission does not take commands from this identity (an operator "
                         "with the fault role signs them)",
    "auth:revoked": "this operator's key is revoked in the mission's roster",
    "auth:replayed": "the robots' clocks and this machine's differ by more than the replay "
                     "window (60 s)",
}


def _robot_of(key: str) -> str:
    """The `<id>` of `.../robot/<id>/fault_ack`."""
    parts = key.split("/")
    return parts[-2] if len(parts) >= 3 else key


class Answers:
    """What the robots answered to one fault command (their FaultAcks, taken on a Zenoh thread):
    who applied it, who refused it and why, and whose answer did not verify with our key; and
    what `miucb fault` makes of it."""

    def __init__(self, cmd_id: str, verify: Verify | None = None):
        self.cmd_id, self.verify = cmd_id, verify
        self.applied: set[str] = set()
        self.refused: dict[str, str] = {}  # robot -> the reason it gave
        self.unverified: dict[str, str] = {}  # robot -> why its answer did not verify
        self._lock = threading.Lock()

    def take(self, key: str, payload: bytes, att: bytes | None) -> None:
        """One sample on `robot/*/fault_ack` (a Zenoh thread: only quick work, under a lock)."""
        robot = _robot_of(key)
        why = self.verify(key, payload, att) if self.verify is not None else None
        try:
            ack = decode_strict(FaultAck, payload)
        except ProtocolError:
            return
        if ack.id != self.cmd_id or ack.robot != robot:
            return
        with self._lock:
            if why is not None:
                self.unverified.setdefault(robot, why)
            elif ack.applied:
                self.applied.add(robot)
                self.refused.pop(robot, None)
            elif robot not in self.applied:
                self.refused[robot] = ack.reason or "no reason given"

    def complete(self, want: set[str]) -> bool:
        """Every robot in `want` has answered (an empty `want`: never, wait it out)."""
        with self._lock:
            return bool(want) and want <= self.applied | set(self.refused)

    def report(self, want: set[str], ack_wait: float) -> tuple[list[str], list[str], int]:
        """(lines for stdout, lines for stderr, exit status): 0 only if every addressed robot
        (`want`; empty: any that answered) applied the command and none refused it."""
        with self._lock:
            applied, refused = sorted(self.applied), dict(self.refused)
            unverified = {r: w for r, w in self.unverified.items()
                          if r not in self.applied and r not in refused}
        out, err = [], []
        if applied:
            out.append(f"applied by {', '.join(applied)}")
        by_reason: dict[str, list[str]] = {}
        for robot, reason in sorted(refused.items()):
            by_reason.setdefault(reason, []).append(robot)
        for reason, robots in by_reason.items():
            err.append(f"miucb fault: refused by {', '.join(robots)}: {reason}")
            hint = _HINTS.get(reason.split(": ", 1)[0])  # the kind: "auth:unsigned", ...
            if hint:
                err.append(f"miucb fault: {hint}")
        if unverified:
            first = next(iter(unverified.values()))
            err.append(f"miucb fault: the answers of {', '.join(sorted(unverified))} do not "
                       f"verify with this key ({first}): is it this mission's key?")
        missing = sorted(want - set(applied) - set(refused) - set(unverified))
        if missing:
            err.append(f"miucb fault: no answer from {', '.join(missing)} within {ack_wait:g} s "
                       "(not running, or not reachable from this endpoint)")
        elif not (applied or refused or unverified):
            err.append(f"miucb fault: no robot answered within {ack_wait:g} s (is the mission "
                       "running, and is this its endpoint?)")
        ok = bool(applied) and not refused and not unverified and not missing
        return out, err, 0 if ok else 1


def send_command(cmd: FaultCommand, endpoints: Sequence[str], mission: str, *,
                 wait: float = 10.0, repeats: int = 4, spread: float = 1.0,
                 wrap: Callable[[Bus], Bus] | None = None, verify: Verify | None = None,
                 out: Callable[[str], None] = print,
                 err: Callable[[str], None] = lambda line: print(line, file=sys.stderr),
                 expect: Sequence[str] | None = None, ack_wait: float = ACK_WAIT) -> int:
    """Publish `cmd` on the mission's control key over a Zenoh client session: keep trying to
    open it for `wait` seconds, publish `repeats` times (BLOCK) over `spread` seconds so that a
    fresh session's first publication is not lost (injectors apply one id once), then wait up
    to `ack_wait` seconds for every addressed robot's answer (`Answers`), close.
    `wrap` wraps the session's bus for publishing (to sign as the mission's fault-role
    operator, say); `verify(key, payload, attachment)` checks the answers' signatures (they are
    taken from the plain session, so an answer that does not verify is seen and said).
    Returns an exit status (0 applied by every addressed robot, 1 otherwise: unreachable,
    refused, unverified or unanswered)."""
    key = Keys(mission).faults
    try:
        client = open_client(endpoints, deadline=time.monotonic() + wait, retry=0.2)
    except Unreachable as e:
        reason = str(e.error).split(" at ")[0]
        err(f"miucb fault: cannot reach {', '.join(endpoints)} after {wait:g} s: {reason}")
        return 1
    answers = Answers(cmd.id, verify)
    want = set(cmd.robots if cmd.robots is not None else (expect or ()))
    with client:
        client.subscribe(Keys(mission).robots(ACK_TOPIC), answers.take)
        bus = wrap(client) if wrap is not None else client
        payload = encode(cmd)
        for i in range(repeats):
            bus.publish(key, payload, reliable=True)
            if i == 0:
                out(f"sent to {key} via {', '.join(endpoints)}: {command_json(cmd)}")
            if i < repeats - 1:
                time.sleep(spread / max(1, repeats - 1))
        end = time.monotonic() + ack_wait
        while time.monotonic() < end and not answers.complete(want):
            time.sleep(0.05)
    lines, problems, code = answers.report(want, ack_wait)
    for line in lines:
        out(line)
    for line in problems:
        err(line)
    return code


__all__ = ["ACK_WAIT", "Answers", "add_arguments", "check_command", "command_from_args",
           "command_json", "send_command"]
