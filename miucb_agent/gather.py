"""The lockstep waits: at each exchange point (a round's plans, a step's readings) a robot
waits for the message of every teammate still there before it goes on.

The wait is bounded, and the inbox keeps being drained meanwhile. A teammate's message that
has not arrived after a second is pulled from that teammate's outbox (a queryable with its
recent messages), again every second; one still missing after `wait_timeout` is given up on
and counted (the run is then no longer reproducible). A teammate known to have acted past the
step a message belongs to, whose outbox does not have it, did not take part in that step (it
was down or behind) and is not waited for. How to pull and how to drain the inbox are the
shell's, passed in.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Container

from miucb_world.kernel.scenario import RuntimeSpec

from .world_link import WorldLink

log = logging.getLogger("miucb.agent")

PULL_AFTER = 1.0  # seconds between pulls from a teammate's outbox for a missing message
END_GRACE = 2.0  # seconds to still gather the last readings once the mission is over


class Among:
    """The robots in every one of some live sets: a wait's `who` that follows a teammate's
    leaving (the shell's `present` and `planning` change while it waits) under a listening
    radius, where only the teammates heard are waited for."""

    __slots__ = ("_sets",)

    def __init__(self, *sets: Container[str]):
        self._sets = sets

    def __contains__(self, robot: object) -> bool:
        return all(robot in s for s in self._sets)


class Gatherer:
    """Waits for teammates' messages at the lockstep points, and counts the waits that gave
    up."""

    def __init__(self, teammates: list[str], acted_upto: dict[str, int], world: WorldLink,
                 runtime: RuntimeSpec, pull: Callable[[str, str, list], None],
                 pump: Callable[[float], None]):
        self.teammates = teammates
        # the shell's own record of the latest step each teammate acted in, kept up to date
        # by the messages the inbox takes in
        self.acted_upto = acted_upto
        self.world = world
        self.runtime = runtime
        self._pull, self._pump = pull, pump
        self.timeouts = 0  # waits that gave up on a teammate

    def gather(self, have: dict, who: Container[str], topic: str, want: list, what: str,
               sent_by: int, finish: bool = False) -> dict:
        """Wait until every robot of `who` still there has its message in `have` (filled by
        the inbox). A teammate sends the message before it acts in step `sent_by` (a reading of
        step s before acting in s + 1, a plan for step t before acting in t), and keeps it in
        its outbox: one known to have acted in `sent_by` or later whose outbox has nothing for
        us did not send it (it was down or behind, and the world went on without it), so it is
        not waited for. With `finish`, the end of the mission does not stop the wait (for at
        most END_GRACE more seconds): the last readings are still fused."""
        start = last_pull = time.monotonic()
        skipped: set[str] = set()
        while True:
            missing = [r for r in self.teammates if r in who and r not in have
                       and r not in skipped]
            if not missing:
                return have
            past = [r for r in missing if self.acted_upto.get(r, -1) >= sent_by]
            if past:
                for r in past:
                    self._pull(r, topic, want)
                    if r not in have:
                        skipped.add(r)
                        log.info("no %s from %s: it acted in step %d without one; going on",
                                 what, r, self.acted_upto[r])
                continue
            now = time.monotonic()
            if not finish:
                self.world.check_over()
            elif self.world.clock.state == "done" and now - start > END_GRACE:
                return have
            if now - start > self.runtime.wait_timeout:
                self.timeouts += 1
                log.warning("no %s from %s after %.0f s: going on without", what,
                            ", ".join(missing), now - start)
                return have
            if now - last_pull > PULL_AFTER:
                for r in missing:
                    self._pull(r, topic, want)
                last_pull = time.monotonic()
                continue
            self._pump(0.05)
