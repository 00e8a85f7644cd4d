"""The robot's side of the world server: the mission clock as last heard, whether the world is
still there, and step requests retried until it answers.

The world may restart (`miucb world --resume`): a robot keeps trying for `world_timeout`
seconds before it gives up, and a repeated request for the same step gets the same reply, so
retrying is always safe. What the robot does while it waits (drain its inbox, plan in real
time) is the shell's, passed in.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from miucb_world.kernel.bus import Bus
from miucb_world.kernel.checks import decode_strict
from miucb_world.kernel.scenario import RuntimeSpec
from miucb_world.kernel.wire import (
    Clock,
    Keys,
    ProtocolError,
    StepReply,
    StepRequest,
    Where,
    encode,
)

from .protocol import TeamContext, check_clock, check_step_reply, check_where

log = logging.getLogger("miucb.agent")

FOREIGN_GRACE = 1.0  # seconds of only another mission's clock before a robot gives up


class MissionOver(Exception):
    pass


class WorldGone(Exception):
    """The world has not been heard from for `world_timeout` seconds, or speaks of another
    mission."""


class Revoked(Exception):
    """This robot's key is revoked in the mission's newest roster: it leaves the mission."""


class Behind(Exception):
    """The world has moved past the step this robot tried to act in."""

    def __init__(self, open_step: int):
        super().__init__(open_step)
        self.open_step = open_step


def _order(clock: Clock) -> tuple[int, int]:
    """Clocks in the order the world publishes them."""
    return clock.step, ("waiting", "running", "done").index(clock.state)


class WorldLink:
    """What the robot knows of the world server, and its step requests to it."""

    def __init__(self, bus: Bus, keys: Keys, robot: str, ctx: TeamContext,
                 runtime: RuntimeSpec, config: str, reject: Callable[[ProtocolError], None]):
        self.bus, self.keys, self.robot, self.ctx = bus, keys, robot, ctx
        self.runtime = runtime
        self.config = config  # our fingerprint of (scenario, seed, clock)
        self._reject = reject
        self.clock: Clock | None = None
        # the clock that announced the current step and state in full (a lockstep heartbeat
        # in between carries only the step and state)
        self.full: Clock | None = None
        self.seen = time.monotonic()  # when the world was last heard from
        self.foreign_since: float | None = None  # first clock of another mission, before ours

    def on_clock(self, payload: bytes | None) -> None:
        """The world's clock, decoded and checked; raises ProtocolError if bad."""
        clock = decode_strict(Clock, payload)
        if clock.config != self.config and self.foreign_since is None:
            self.foreign_since = time.monotonic()
        check_clock(clock, self.ctx, self.config)
        self._take(clock)

    def _take(self, clock: Clock) -> None:
        if clock.poses or self.full is None or (clock.step, clock.state) != (
                self.full.step, self.full.state):
            self.full = clock  # the last clock that came in full (poses, acted, regions)
        self.clock, self.seen = clock, time.monotonic()

    def fetch_full(self) -> None:
        """Ask the world for its full clock: the announcement of the step now open did not
        come (a fault cut it), only a heartbeat did. What comes
        is taken as a clock that came in; an answer older than the clock held is not."""
        clock = self._ask(self.keys.clock, Clock, check_clock)
        if clock is not None and (self.clock is None or _order(clock) >= _order(self.clock)):
            self._take(clock)
            log.info("asked the world for its full clock: step %d, %s", clock.step, clock.state)

    def fetch_where(self) -> Where | None:
        """Ask the world where the team stood as each closed step closed (a robot started
        again under a listening radius); None if it did not answer, or answered wrong."""
        where = self._ask(self.keys.where, Where, check_where)
        if where is not None:
            self.seen = time.monotonic()
        return where

    def _ask(self, key: str, kind: type, check: Callable) -> Any:
        """The world's answer to an empty query on `key`, decoded as `kind` and checked;
        None without an answer or with a bad one (rejected)."""
        raw = self.bus.query(key, b"", timeout=2.0)
        if raw is None:
            return None
        try:
            msg = decode_strict(kind, raw)
            check(msg, self.ctx, self.config)
        except ProtocolError as e:
            self._reject(e)
            return None
        return msg

    def on_token(self, kind: str) -> None:
        """The world's liveliness token appeared ("join") or vanished."""
        if kind == "join":
            self.seen = time.monotonic()
        elif self.clock is None or self.clock.state != "done":
            log.warning("the world is gone; waiting up to %g s for it to come back",
                        self.runtime.world_timeout)

    def check_there(self) -> None:
        """Raise WorldGone if the world has been silent too long, or speaks only of another
        mission."""
        if time.monotonic() - self.seen > self.runtime.world_timeout:
            raise WorldGone(f"no word from the world for {self.runtime.world_timeout:g} s")
        if (self.clock is None and self.foreign_since is not None
                and time.monotonic() - self.foreign_since > FOREIGN_GRACE):
            raise WorldGone("the world runs another mission (its scenario, seed or clock "
                            "differ from ours)")

    def check_over(self) -> None:
        """Raise MissionOver once the world's clock says the mission is done."""
        if self.clock is not None and self.clock.state == "done":
            raise MissionOver

    def act(self, step: int, action: int, idle: Callable[[], None],
            terms: tuple[float, float] | None = None) -> StepReply:
        """Ask the world to execute our step (`terms`: the MI-UCB terms of the plan the action
        comes from, for the world's record); retry with backoff, calling `idle` meanwhile (it
        drains the inbox and, in real time, plans). Raises Behind if the world has moved past
        `step`."""
        mi, cgf = terms if terms is not None else (None, None)
        req = encode(StepRequest(robot=self.robot, step=step, action=action, mi=mi, cgf=cgf))
        backoff = 0.05
        while True:
            raw = self.bus.query(self.keys.step(self.robot), req, timeout=2.0)
            reply = None if raw is None else self.step_reply(raw, step)
            if reply is not None:
                self.seen = time.monotonic()
                if reply.executed:
                    return reply
                if reply.mission_over:
                    raise MissionOver
                if reply.open_step > step:
                    raise Behind(reply.open_step)
            else:
                log.warning("world did not answer step %d; retrying in %.2f s", step, backoff)
            end = time.monotonic() + backoff
            while time.monotonic() < end:
                idle()
            backoff = min(2.0, backoff * 2)

    def step_reply(self, raw: bytes, step: int) -> StepReply | None:
        """The world's reply to our request for `step`, decoded and checked; None if bad."""
        try:
            reply = decode_strict(StepReply, raw)
            check_step_reply(reply, self.ctx, self.robot, step)
        except ProtocolError as e:
            self._reject(e)
            return None
        return reply
