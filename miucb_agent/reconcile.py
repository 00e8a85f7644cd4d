"""Reconciliation: the teammates' readings a partition, a lapsed lease or lost messages kept
from this robot, fetched afterwards from their outboxes, directly or through a teammate that
heard them (docs/faults-and-chaos.md).

Fusion is order-free and idempotent, so robots that fused the same readings hold the same
belief, whatever the order. The bookkeeping here (how far each teammate is reconciled, the
tries per missing reading, when to give up) never touches the bus: the shell passes in how to
ask a teammate's outbox and how to fuse what comes back.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Collection, Container, Mapping

from miucb_world.kernel.checks import decode_strict
from miucb_world.kernel.wire import Keys, ProtocolError

from .gather import END_GRACE
from .outbox import RELAY_MAX, read_relay
from .protocol import ReadingMsg, TeamContext

log = logging.getLogger("miucb.agent")

PULL_TRIES = 3  # outbox requests for one missed reading before it counts as never sent
MAX_PULLS = 64  # outbox requests per reconciliation pass (one pass per step)
SETTLE = 5.0  # seconds at most of reconciliation after the last step (ends once nothing is missing)
# seconds a settled robot that saw faults stays for its teammates after it has everything, and
# after their last request to its outbox: as long as a teammate may still be in its last
# lockstep wait before it asks
QUIET = END_GRACE

# a teammate's outbox answer to a request (None: no answer, out of reach for now)
Ask = Callable[[str, list], bytes | None]
# fuse checked readings with their payloads; how many were new
Fuse = Callable[[list[tuple[ReadingMsg, bytes]]], int]


class Reconciler:
    """How far this robot has reconciled each teammate's readings, and the passes that fetch
    the rest."""

    def __init__(self, teammates: list[str], keys: Keys, ctx: TeamContext, ask: Ask,
                 fuse: Fuse, reject: Callable[[ProtocolError], None]):
        self.teammates = teammates
        self.keys = keys
        self.ctx = ctx
        self._ask, self._fuse, self._reject = ask, fuse, reject
        # per teammate, every reading up to this seq is fused or given up on; and the outbox
        # requests made so far for each reading still missing
        self.synced: dict[str, int] = {}
        self.pull_tries: dict[tuple[str, int], int] = {}
        # per teammate out of reach: the step its next relay request starts from, after a
        # full answer (`_relayed`)
        self.relay_next: dict[str, int] = {}
        self.reconciled = 0  # readings fused late by reconciliation

    def reconcile(self, upto: int, seen: set[tuple[str, int]], present: set[str],
                  joining: set[str], acted_upto: Mapping[str, int],
                  exists: Collection[tuple[str, int]] = ()) -> None:
        """One pass: each present teammate's readings up to step `upto` (and up to the last
        step it is known to have acted in, `acted_upto`) not in `seen` (the belief's fused
        keys), from its outbox; task hits in those readings carry the confirmations the world
        credited. A reading the sender's outbox says it does not have (an empty answer) after
        PULL_TRIES requests (it did not act then, or kept it no longer) is given up on, unless
        it is in `exists` (the world says it was made: the sender has not stored it yet); no
        answer at all (out of reach for now) is no try. A teammate out of reach whose
        readings up to `upto` are not all here is asked for through those in reach. `present`
        and `joining` are the shell's own sets: a teammate that answers moves from one to the
        other during the pass. Without anything missing (every fault-free step) this sends
        nothing."""
        pulls, before = 0, self.reconciled
        for r in self.teammates:
            if r not in present and r not in joining:
                continue  # out of reach now: reconciled once it is back (or via others)
            last = min(upto, acted_upto.get(r, -1))
            mark = self.synced.get(r, -1)
            gaps = [q for q in range(mark + 1, last + 1) if (r, q) not in seen
                    and self.pull_tries.get((r, q), 0) < PULL_TRIES]
            pull_from = mark + 1
            if gaps and pulls < MAX_PULLS:  # first in bulk, from the sender's own relay
                pulls += 1
                told = self._from_sender(r, gaps[0], seen, exists)
                if told is None:
                    continue  # no answer: out of reach for now, next pass
                pull_from = told + 1  # then one by one: those it may not have stored yet
            for seq in range(mark + 1, last + 1):
                key = (r, seq)
                if seq >= pull_from and key not in seen and pulls < MAX_PULLS:
                    tries = self.pull_tries.get(key, 0)
                    if tries < PULL_TRIES:
                        pulls += 1
                        got = self._pull_reading(r, seq)
                        if got is None:  # no answer: out of reach for now, try next pass
                            break
                        if got:
                            self.reconciled += 1
                        elif key not in exists:
                            self.pull_tries[key] = tries + 1
                resolved = key in seen or self.pull_tries.get(key, 0) >= PULL_TRIES
                if resolved and mark == seq - 1:
                    mark = seq
                    self.pull_tries.pop(key, None)
            self.synced[r] = mark
        for r in self.teammates:  # out of reach: what reachable teammates heard of it
            if r not in present and self.synced.get(r, -1) < upto:
                for via in self.teammates:
                    if (via in present or via in joining) and \
                            self._relayed(r, via, seen, upto):
                        break
        if self.reconciled > before:
            log.info("reconciled: fused %d readings missed earlier (%d in all)",
                     self.reconciled - before, self.reconciled)

    def reopen(self, keys: Collection[tuple[str, int]]) -> None:
        """Readings that have just come due (a listening radius: their region came within
        hearing) are looked for again, even below a teammate's watermark, which passed them
        while they were not due."""
        for r, q in keys:
            if self.synced.get(r, -1) >= q:
                self.synced[r] = q - 1
            self.pull_tries.pop((r, q), None)

    def _from_sender(self, robot: str, since: int, seen: set[tuple[str, int]],
                     exists: Collection[tuple[str, int]]) -> int | None:
        """Fuse the readings teammate `robot` itself relays of its own from step `since` on (one
        request, up to RELAY_MAX of them, in step order) and give up on the steps between them
        it has none for: it keeps every reading it made (its outbox's `relay`), so a step
        before the last one it relayed, without one, is a step it did not act in (or acted in
        before a restart, heard by nobody in its reach: a restarted robot gathers its earlier
        readings from its teammates first, `AgentShell._recover_own`). The world's word
        (`exists`) is never given up on. Returns the last step its answer tells of: the last
        it relayed, after which the pulls one by one ask (for readings it may have stored only
        since), or, after a full answer, one past the mission (the rest waits for the next
        pass's request); None without an answer."""
        raw = self._ask(robot, ["relay", robot, since])
        if raw is None:
            return None
        try:
            msgs = read_relay(raw, robot, robot, since, self.ctx)
        except ProtocolError as e:
            self._reject(e)
            return since - 1
        self.reconciled += self._fuse(msgs)
        held = {m.seq for m, _ in msgs}
        told = max(held, default=since - 1)
        for q in range(since, told):
            if q not in held and (robot, q) not in seen and (robot, q) not in exists:
                self.pull_tries[(robot, q)] = PULL_TRIES  # the sender has none
        return 1 << 62 if len(msgs) == RELAY_MAX else told

    def _relayed(self, robot: str, via: str, seen: Container[tuple[str, int]], upto: int
                 ) -> bool:
        """Fuse what teammate `via` relays of `robot`'s readings from our watermark on (or, if
        the last answer was a full RELAY_MAX, from the step after it: readings the watermark
        cannot pass, as `robot` made none in a step, must not hide the later ones); whether it
        relayed any we lacked. The watermark stops at `upto`, the last step there is: with a
        listening radius `seen` holds every reading not due, of steps to come too."""
        since = max(self.synced.get(robot, -1) + 1, self.relay_next.get(robot, 0))
        raw = self._ask(via, ["relay", robot, since])
        if raw is None:
            return False
        try:
            msgs = read_relay(raw, via, robot, since, self.ctx)
        except ProtocolError as e:
            self._reject(e)
            return False
        fresh = self._fuse(msgs)
        self.reconciled += fresh
        if len(msgs) == RELAY_MAX:
            self.relay_next[robot] = max(m.seq for m, _ in msgs) + 1
        else:
            self.relay_next.pop(robot, None)  # next time from the watermark again
        mark = self.synced.get(robot, -1)
        while mark < upto and (robot, mark + 1) in seen:
            mark += 1
        self.synced[robot] = mark
        return fresh > 0

    def _pull_reading(self, robot: str, seq: int) -> bool | None:
        """One missed reading from its sender's outbox, checked and fused: True if it was,
        False if the sender has no such reading (or sent a bad one), None without an answer."""
        key = self.keys.robot(robot, "detections")
        raw = self._ask(robot, ["reading", seq])
        if raw is None:
            return None
        if not raw:
            return False
        try:
            m = decode_strict(ReadingMsg, raw)
            m.validate(self.ctx)
            if m.robot != robot or m.seq != seq:
                raise ProtocolError("ReadingMsg", f"{m.robot!r} seq {m.seq} on {key}")
        except ProtocolError as e:
            self._reject(e)
            return False
        self._fuse([(m, raw)])  # new: the pass asks only for readings not in `seen`
        return True

    def missing(self, seen: set[tuple[str, int]], last: Mapping[str, int]
                ) -> dict[str, list[int]]:
        """Per teammate, the steps up to `last[r]` whose reading is neither fused here
        (`seen`) nor given up on (only teammates with some)."""
        out = {}
        for r in self.teammates:
            gaps = [q for q in range(self.synced.get(r, -1) + 1, last.get(r, -1) + 1)
                    if (r, q) not in seen and self.pull_tries.get((r, q), 0) < PULL_TRIES]
            if gaps:
                out[r] = gaps
        return out

    def never_fused(self, seen: set[tuple[str, int]], acted_upto: Mapping[str, int]) -> str:
        """The teammates' readings, up to the last step each is known to have acted in, that
        were never fused here, for the log ("" if none)."""
        gaps = {r: [q for q in range(acted_upto.get(r, -1) + 1) if (r, q) not in seen]
                for r in self.teammates}
        return "; ".join(
            f"{r} steps {','.join(map(str, g[:8]))}{' ...' if len(g) > 8 else ''}"
            for r, g in gaps.items() if g)


def expected_last(teammates: list[str], final: int, acted: Collection[str] | None,
                  acted_upto: Mapping[str, int]) -> dict[str, int]:
    """The last step of each teammate's readings a robot should hold once the mission is over
    at step `final`. The world's last clock names the robots that acted in that step
    (`acted`): their readings reach `final`; one that did not act in it (down at the end)
    reached only as far as its own messages or relayed readings showed (`acted_upto`).
    Without the world's word (`acted` None) every teammate is expected to `final`: looked for
    until the settle deadline rather than given up on too soon."""
    return {r: final if acted is None or r in acted else min(final, acted_upto.get(r, -1))
            for r in teammates}


def keep_serving(now: float, deadline: float, settled_at: float, last_asked: float,
                 saw_faults: bool) -> bool:
    """Whether a robot that has every reading it can learn of (since `settled_at`) stays for
    its teammates: until QUIET seconds pass without a request to its outbox (`last_asked`), and
    for QUIET seconds at least if it saw faults (a teammate that only now came back in reach
    may not have asked yet); never past the settle `deadline`."""
    since = max(last_asked, settled_at if saw_faults else float("-inf"))
    return now < deadline and now - since < QUIET
