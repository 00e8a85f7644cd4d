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
`deploy.simulate` and the agent process keep lockstep runs equal.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping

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
        self._made: dict[str, list[Key]] = defaultdict(list)  # region -> readings made there

    def step(self, step: int, pose: tuple[float, float], where: Mapping[str, str]
             ) -> tuple[frozenset[str], list[Key]]:
        """Step `step` closed with the robot at `pose` and every robot in region `where[r]`:
        the teammates whose step-`step` readings are due (and whose plans are used next), and
        the earlier readings that came due as their regions came within hearing."""
        listening = self.regions.listening(pose)
        for r, g in where.items():
            if r != self.robot:
                self._made[g].append((r, step))
        entered = listening - self.listening
        earlier = sorted(k for g in entered for k in self._made.get(g, ()) if k[1] < step)
        near = frozenset(r for r, g in where.items() if r != self.robot and g in listening)
        self.due.update(earlier)
        self.due.update((r, step) for r in near)
        self.listening, self.near = listening, near
        return near, earlier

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
