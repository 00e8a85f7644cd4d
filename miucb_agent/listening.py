"""What one robot of a team with a listening radius takes in (docs/protocol.md, "Listening
radius"): the readings and plans of the regions it listens to, and, when a region comes
within hearing, the readings made there before that it missed.

After every step `s` the world's clock names the region each robot stood in when the step
closed. From that and its own position, `Hearing.step` says whose readings of step `s` the
robot waits for and fuses (the teammates standing in a region it listens to), which earlier
readings are due now (those made in a region it just came to listen to), and whose plans it
waits for and uses in the next step (the same teammates). A reading is *due* once its region
has been listened to at or after its step; a robot's belief holds exactly the due readings,
so over every cell within the radius it equals the team's. The same decisions in
`deploy.simulate` and the agent process keep lockstep runs equal. A robot started again
mid-mission heard none of the clocks before: `Hearing.learn` takes where everyone stood from
the world's record (`world/where`) instead.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping, Sequence

from miucb_world.kernel.regions import Regions

Key = tuple[str, int]  # (sender, step) of a reading


class Hearing:
    """One robot's listening state: regions listened to, and which readings are due."""

    def __init__(self, regions: Regions, robot: str):
        self.regions = regions
        self.robot = robot
        self.listening: frozenset[str] = frozenset()
        self.near: frozenset[str] = frozenset()  # teammates in a region listened to now
        self.due: set[Key] = set()
        self._made: dict[str, set[Key]] = defaultdict(set)  # region -> readings made there

    def step(self, step: int, pose: tuple[float, float], where: Mapping[str, str]
             ) -> tuple[frozenset[str], list[Key]]:
        """Step `step` closed with the robot at `pose` and every robot in region `where[r]`:
        the teammates whose step-`step` readings are due (and whose plans are used next), and
        the earlier readings that came due as their regions came within hearing."""
        listening = self.regions.listening(pose)
        for r, g in where.items():
            if r != self.robot:
                self._made[g].add((r, step))
        entered = listening - self.listening
        earlier = sorted(k for g in entered for k in self._made.get(g, ()) if k[1] < step)
        near = frozenset(r for r, g in where.items() if r != self.robot and g in listening)
        self.due.update(earlier)
        self.due.update((r, step) for r in near)
        self.listening, self.near = listening, near
        return near, earlier

    def learn(self, runs: Mapping[str, Sequence[tuple[int, str]]], upto: int) -> int:
        """Where every teammate stood when each step up to `upto` closed, as the world's
        runs of (first step, region; "" while it did not act) (`Where`), for a robot that did
        not hear those clocks: the readings made in a region come due when it comes within
        hearing, as they would have had it lived through them; every region it listens to
        at its next step counts as entered (one it listened to all along may have had
        readings made there in the steps it missed). Returns how many readings it learnt of."""
        self.listening = frozenset()
        n = 0
        for r, rs in runs.items():
            if r == self.robot:
                continue
            for (first, g), nxt in zip(rs, [*rs[1:], (upto + 1, "")], strict=True):
                if not g:  # it did not act: no reading
                    continue
                keys = {(r, t) for t in range(first, min(nxt[0], upto + 1))}
                n += len(keys - self._made[g])
                self._made[g] |= keys
        return n

    def covered(self, seen: set[Key]) -> Covered:
        """`seen` as reconciliation must see it: a reading not due counts as held."""
        return Covered(seen, self.due)


class Covered:
    """A read-only set view: the keys fused, and every key not due (reconciliation looks for
    the due readings only)."""

    __slots__ = ("_seen", "_due")

    def __init__(self, seen: set[Key], due: set[Key]):
        self._seen, self._due = seen, due

    def __contains__(self, key: object) -> bool:
        return key in self._seen or key not in self._due


__all__ = ["Covered", "Hearing"]
