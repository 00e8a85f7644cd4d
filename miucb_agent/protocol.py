"""Robot-to-robot messages: plan distributions, readings (detections), confirmations and state.

Each is a pydantic model on the wire (msgpack, schema version, size limit: see
`miucb_world.wire`) and converts to and from the core's plain types. `check` adds what the
schema alone cannot know: the team's robot ids and the map's size.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from miucb_world.wire import Message, Pose2, ProtocolError

from .belief import Reading
from .decmcts import PlanDistribution


class PlanMsg(Message):
    """`robot/<id>/plan`: the sender's top sequences X and their probabilities q, made at
    `step`, communication round `round`, from `pose`."""

    robot: str = Field(max_length=32)
    step: int = Field(ge=0)
    round: int = Field(ge=0)
    pose: Pose2
    sequences: list[list[int]] = Field(max_length=64)
    q: list[float] = Field(max_length=64)

    def check(self, robots: set[str], headings: int, horizon: int) -> None:
        if self.robot not in robots:
            raise ProtocolError("PlanMsg", f"unknown robot {self.robot!r}")
        if len(self.sequences) != len(self.q):
            raise ProtocolError("PlanMsg", "sequences and q differ in length")
        if any(not 0 <= x <= 1 for x in self.q) or (self.q and abs(sum(self.q) - 1) > 1e-6):
            raise ProtocolError("PlanMsg", "q is not a probability distribution")
        for s in self.sequences:
            if not 1 <= len(s) <= horizon or any(not 0 <= a < headings for a in s):
                raise ProtocolError("PlanMsg", "a sequence has a bad length or heading")

    def to_core(self) -> PlanDistribution:
        return PlanDistribution(self.robot, self.step, tuple(self.pose),
                                tuple(tuple(s) for s in self.sequences), tuple(self.q))

    @classmethod
    def from_core(cls, p: PlanDistribution, round: int) -> PlanMsg:
        return cls(robot=p.robot, step=p.step, round=round, pose=p.pose,
                   sequences=[list(s) for s in p.sequences], q=list(p.q))


class ReadingMsg(Message):
    """`robot/<id>/detections`: everything the sender's sensors reported at step `seq`, so
    every teammate can fuse it once."""

    robot: str = Field(max_length=32)
    seq: int = Field(ge=0)
    pose: Pose2
    scout_cells: list[int] = []
    scout_y: list[bool] = []
    task_empty: list[int] = []
    task_hits: list[int] = []

    def check(self, robots: set[str], n_cells: int) -> None:
        if self.robot not in robots:
            raise ProtocolError("ReadingMsg", f"unknown robot {self.robot!r}")
        if len(self.scout_cells) != len(self.scout_y):
            raise ProtocolError("ReadingMsg", "scout_cells and scout_y differ in length")
        for name in ("scout_cells", "task_empty", "task_hits"):
            cells = getattr(self, name)
            if cells and (min(cells) < 0 or max(cells) >= n_cells):
                raise ProtocolError("ReadingMsg", f"{name} has a cell outside the map")

    def to_core(self) -> Reading:
        i64 = np.int64
        return Reading(self.robot, self.seq, np.array(self.scout_cells, dtype=i64),
                       np.array(self.scout_y, dtype=bool), np.array(self.task_empty, dtype=i64),
                       np.array(self.task_hits, dtype=i64), tuple(self.pose))

    @classmethod
    def from_core(cls, r: Reading) -> ReadingMsg:
        return cls(robot=r.sender, seq=r.seq, pose=r.pose, scout_cells=r.scout_cells.tolist(),
                   scout_y=r.scout_y.tolist(), task_empty=r.task_empty.tolist(),
                   task_hits=r.task_hits.tolist())


class ConfirmationMsg(Message):
    """`robot/<id>/confirmations`: targets the sender's task sensor confirmed at `step`."""

    robot: str = Field(max_length=32)
    step: int = Field(ge=0)
    cells: list[int]


class StateMsg(Message):
    """`robot/<id>/state`: for monitors, published every step and at the plan rate."""

    robot: str = Field(max_length=32)
    roles: list[str]
    step: int
    pose: Pose2
    distance: float
    iterations_per_s: float
    plan_age_s: float
    msgs_in: int
    msgs_out: int
    rejected: dict[str, int] = {}
    faults: dict[str, int] = {}
    confirmed: int = 0
    wait_timeouts: int = 0
    belief_digest: str = ""


class BeliefMsg(Message):
    """Reply of `robot/<id>/belief`: the sender's whole fused belief, for a robot that restarts."""

    robot: str = Field(max_length=32)
    step: int = Field(ge=0)
    n: int = Field(ge=1)
    n_pos: list[int]
    n_neg: list[int]
    confirmed: list[int]
    empty: list[int]
    seen: list[tuple[str, int]]

    def check(self, n_cells: int) -> None:
        if self.n != n_cells or len(self.n_pos) != n_cells or len(self.n_neg) != n_cells:
            raise ProtocolError("BeliefMsg", "belief of another map size")
        if min(self.n_pos + self.n_neg, default=0) < 0:
            raise ProtocolError("BeliefMsg", "negative reading counts")
        for cells in (self.confirmed, self.empty):
            if cells and (min(cells) < 0 or max(cells) >= n_cells):
                raise ProtocolError("BeliefMsg", "a cell outside the map")
