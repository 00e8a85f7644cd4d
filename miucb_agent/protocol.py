"""Robot-to-robot messages: plan distributions, readings (detections), confirmations and state.

Each is a pydantic model on the wire (msgpack, schema version, size limit: see
`miucb_world.kernel.wire`) and converts to and from the core's plain types. `check` adds what the
schema alone cannot know: the team's robot ids and the map's size.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydantic import Field

from miucb_world.kernel.checks import check_cells, check_pose, check_step
from miucb_world.kernel.geometry import GridMap
from miucb_world.kernel.scenario import Scenario
from miucb_world.kernel.wire import Clock, Message, Pose2, ProtocolError, StepReply, Where

from .belief import Reading
from .decmcts import PlanDistribution


@dataclass(frozen=True)
class TeamContext:
    """What a receiver knows that the schema does not: the team, the map (as known at the
    start: without obstacles if the robots must discover them) and the mission; the
    `validate` methods check a message against it (every inbound message goes through one
    before it touches state)."""

    scenario: Scenario
    grid: GridMap
    robots: frozenset[str] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "robots", frozenset(r.id for r in self.scenario.robots))

    @property
    def steps(self) -> int:
        return self.scenario.mission.steps

    def start(self, robot: str) -> tuple[float, float]:
        return tuple(self.scenario.robot(robot).start)  # type: ignore[return-value]

    def reach(self, robot: str, role: str) -> float | None:
        """How far from its cell's centre the robot's sensor of `role` sees (None: no such
        sensor)."""
        spec = self.scenario.robot(robot)
        if role not in spec.roles:
            return None
        s = self.scenario.sensor_of(spec, role)
        return float(s.range if role == "scout" else s.radius)  # type: ignore[union-attr]

    def check_seen(self, kind: str, robot: str, pose, role: str, name: str,
                   cells: list[int]) -> None:
        """Cells reported by the `role` sensor of `robot` standing at `pose`: on the map, free,
        and within the sensor's reach of the cell it stood in."""
        if not cells:
            return
        reach = self.reach(robot, role)
        if reach is None:
            raise ProtocolError(kind, f"{name}: robot {robot!r} has no {role} sensor")
        g = self.grid
        check_cells(kind, name, cells, g.n)
        idx = np.asarray(cells, dtype=np.int64)
        if g.blocked_flat[idx].any():
            raise ProtocolError(kind, f"{name} has a cell inside an obstacle")
        d = np.hypot(*(g.centres[idx] - g.centres[g.cell_of(tuple(pose))]).T)
        if float(d.max()) > reach + 1e-6:
            raise ProtocolError(kind, f"{name} has a cell beyond the {role} sensor's reach")

    def check_obstacles(self, kind: str, robot: str, pose, cells: list[int],
                        free: list[int]) -> None:
        """Obstacle cells reported by `robot` standing at `pose`: only on a map whose obstacles
        are discovered; on the map, each once, none among the `free` cells the same message
        says were sensed, and within what the robot can sense or bump into from there."""
        if not cells:
            return
        if self.scenario.map.obstacles_known:
            raise ProtocolError(kind, "obstacle_cells given, but this mission's obstacles are "
                                      "known")
        g = self.grid
        check_cells(kind, "obstacle_cells", cells, g.n)
        if not set(cells).isdisjoint(free):
            raise ProtocolError(kind, "a cell is both an obstacle and sensed free")
        spec = self.scenario.robot(robot)
        reach = max([spec.step + 1.5 * g.cell]  # a refused move: within a primitive
                    + [r for role in ("scout", "task")
                       if (r := self.reach(robot, role)) is not None])
        idx = np.asarray(cells, dtype=np.int64)
        d = np.hypot(*(g.centres[idx] - g.centres[g.cell_of(tuple(pose))]).T)
        if float(d.max()) > reach + 1e-6:
            raise ProtocolError(kind, "obstacle_cells has a cell beyond the robot's reach")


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

    def validate(self, ctx: TeamContext) -> None:
        p = ctx.scenario.planner
        self.check(set(ctx.robots), ctx.scenario.mission.headings, p.horizon)
        check_step("PlanMsg", self.step, ctx.steps)
        if self.round >= p.rounds:
            raise ProtocolError("PlanMsg", f"round {self.round} is not in 0..{p.rounds - 1}")
        check_pose("PlanMsg", self.pose, ctx.grid, start=ctx.start(self.robot))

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
    obstacle_cells: list[int] = []  # a default, so readings from before it still decode

    def check(self, robots: set[str], n_cells: int) -> None:
        if self.robot not in robots:
            raise ProtocolError("ReadingMsg", f"unknown robot {self.robot!r}")
        if len(self.scout_cells) != len(self.scout_y):
            raise ProtocolError("ReadingMsg", "scout_cells and scout_y differ in length")
        for name in ("scout_cells", "task_empty", "task_hits", "obstacle_cells"):
            cells = getattr(self, name)
            if cells and (min(cells) < 0 or max(cells) >= n_cells):
                raise ProtocolError("ReadingMsg", f"{name} has a cell outside the map")

    def validate(self, ctx: TeamContext) -> None:
        k = "ReadingMsg"
        self.check(set(ctx.robots), ctx.grid.n)
        check_step(k, self.seq, ctx.steps, "seq")
        check_pose(k, self.pose, ctx.grid, start=ctx.start(self.robot))
        ctx.check_seen(k, self.robot, self.pose, "scout", "scout_cells", self.scout_cells)
        if self.task_empty and not ctx.scenario.mission.task_reports_empty:
            raise ProtocolError(k, "task_empty given, but this mission does not share them")
        ctx.check_seen(k, self.robot, self.pose, "task", "task_empty", self.task_empty)
        ctx.check_seen(k, self.robot, self.pose, "task", "task_hits", self.task_hits)
        if set(self.task_empty) & set(self.task_hits):
            raise ProtocolError(k, "a cell is both empty and a confirmed target")
        ctx.check_obstacles(k, self.robot, self.pose, self.obstacle_cells,
                            self.scout_cells + self.task_empty + self.task_hits)

    def to_core(self) -> Reading:
        i64 = np.int64
        return Reading(self.robot, self.seq, np.array(self.scout_cells, dtype=i64),
                       np.array(self.scout_y, dtype=bool), np.array(self.task_empty, dtype=i64),
                       np.array(self.task_hits, dtype=i64), tuple(self.pose),
                       np.array(self.obstacle_cells, dtype=i64))

    @classmethod
    def from_core(cls, r: Reading) -> ReadingMsg:
        return cls(robot=r.sender, seq=r.seq, pose=r.pose, scout_cells=r.scout_cells.tolist(),
                   scout_y=r.scout_y.tolist(), task_empty=r.task_empty.tolist(),
                   task_hits=r.task_hits.tolist(), obstacle_cells=r.obstacle_cells.tolist())


class ConfirmationMsg(Message):
    """`robot/<id>/confirmations`: targets the sender's task sensor confirmed at `step`."""

    robot: str = Field(max_length=32)
    step: int = Field(ge=0)
    cells: list[int]

    def validate(self, ctx: TeamContext) -> None:
        k = "ConfirmationMsg"
        if self.robot not in ctx.robots:
            raise ProtocolError(k, f"unknown robot {self.robot!r}")
        check_step(k, self.step, ctx.steps)
        if ctx.reach(self.robot, "task") is None:
            raise ProtocolError(k, f"robot {self.robot!r} has no task sensor")
        check_cells(k, "cells", self.cells, ctx.grid.n)
        if not self.cells:
            raise ProtocolError(k, "no cells")
        if ctx.grid.blocked_flat[np.asarray(self.cells, dtype=np.int64)].any():
            raise ProtocolError(k, "a cell inside an obstacle")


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
    confirmed: int = 0  # targets its belief holds as confirmed (by anyone)
    wait_timeouts: int = 0
    belief_digest: str = ""
    # what the robot's process holds in its queues now (a leak shows as growth): the inbox's
    # unread items, the outbox's kept messages, the plan rounds waiting to be gathered
    queues: dict[str, int] = {}
    credited: int = 0  # targets the world credited to this robot since its process started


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
    obstacles: list[int] = []  # obstacle cells learnt (not known at the start)

    def check(self, n_cells: int) -> None:
        if self.n != n_cells or len(self.n_pos) != n_cells or len(self.n_neg) != n_cells:
            raise ProtocolError("BeliefMsg", "belief of another map size")
        if min(self.n_pos + self.n_neg, default=0) < 0:
            raise ProtocolError("BeliefMsg", "negative reading counts")
        for cells in (self.confirmed, self.empty, self.obstacles):
            if cells and (min(cells) < 0 or max(cells) >= n_cells):
                raise ProtocolError("BeliefMsg", "a cell outside the map")

    def validate(self, ctx: TeamContext) -> None:
        self.check(ctx.grid.n)
        k = "BeliefMsg"
        if self.robot not in ctx.robots:
            raise ProtocolError(k, f"unknown robot {self.robot!r}")
        check_step(k, self.step, ctx.steps)
        check_cells(k, "confirmed", self.confirmed, ctx.grid.n)
        check_cells(k, "empty", self.empty, ctx.grid.n)
        check_cells(k, "obstacles", self.obstacles, ctx.grid.n)
        if self.obstacles and ctx.scenario.map.obstacles_known:
            raise ProtocolError(k, "obstacles given, but this mission's obstacles are known")
        if set(self.obstacles) & (set(self.confirmed) | set(self.empty)):
            raise ProtocolError(k, "a cell is both an obstacle and a sensed cell")
        for who, seq in self.seen:
            if who not in ctx.robots or not 0 <= seq <= ctx.steps:
                raise ProtocolError(k, "seen holds an unknown robot or a step outside the "
                                       "mission")


def _region(name: str) -> bool:
    """A region's name, `<ix>_<iy>` (miucb_world/kernel/regions.py)."""
    return len(name) <= 16 and name.replace("_", "", 1).isdigit()


def check_clock(clock: Clock, ctx: TeamContext, config: str) -> None:
    """The world's clock: our mission (its config fingerprint), a step within the mission."""
    if clock.config != config:
        raise ProtocolError("Clock", "another mission's clock (its scenario, seed or clock "
                                     "differ from ours)")
    check_step("Clock", clock.step, ctx.steps)
    if clock.period < 0:
        raise ProtocolError("Clock", "negative period")
    for robot, pose in clock.poses.items():
        if robot not in ctx.robots:
            raise ProtocolError("Clock", f"a pose for {robot!r}, not in the team")
        check_pose("Clock", pose, ctx.grid, f"{robot}'s pose", start=ctx.start(robot))
    if len(set(clock.acted)) != len(clock.acted) or not set(clock.acted) <= set(ctx.robots):
        raise ProtocolError("Clock", "acted must name robots of the team, each once")
    if not set(clock.regions) <= set(ctx.robots) or not all(map(_region, clock.regions.values())):
        raise ProtocolError("Clock", "regions must map robots of the team to region names")


def check_where(where: Where, ctx: TeamContext, config: str) -> None:
    """The world's record of where the team stood: our mission's, robots of the team, region
    names, each robot's runs in step order within the closed steps."""
    if where.config != config:
        raise ProtocolError("Where", "another mission's record (its scenario, seed or clock "
                                     "differ from ours)")
    if where.upto != -1:
        check_step("Where", where.upto, ctx.steps)
    for robot, runs in where.runs.items():
        if robot not in ctx.robots:
            raise ProtocolError("Where", f"runs for {robot!r}, not in the team")
        firsts = [t for t, _ in runs]
        if firsts != sorted(set(firsts)) or (firsts and (firsts[0] < 0 or firsts[-1] > where.upto)):
            raise ProtocolError("Where", f"{robot}'s runs must start at increasing closed steps")
        if not all(_region(g) for _, g in runs if g):
            raise ProtocolError("Where", f"{robot}'s runs must name regions (or \"\")")


def check_step_reply(reply: StepReply, ctx: TeamContext, robot: str, step: int) -> None:
    """The world's answer to our step request: for us, for that step, and physically sound."""
    k = "StepReply"
    if reply.robot != robot or reply.step != step:
        raise ProtocolError(k, f"a reply for {reply.robot!r} step {reply.step}, we asked for "
                               f"{robot!r} step {step}")
    check_pose(k, reply.pose, ctx.grid, start=ctx.start(robot))
    if not reply.distance >= 0:
        raise ProtocolError(k, "negative distance")
    check_step(k, reply.open_step, ctx.steps, "open_step")
    if len(reply.scout_cells) != len(reply.scout_y):
        raise ProtocolError(k, "scout_cells and scout_y differ in length")
    ctx.check_seen(k, robot, reply.pose, "scout", "scout_cells", reply.scout_cells)
    ctx.check_seen(k, robot, reply.pose, "task", "task_cells", reply.task_cells)
    if not set(reply.task_hits) <= set(reply.task_cells):
        raise ProtocolError(k, "task_hits not among task_cells")
    if not set(reply.new_confirmations) <= set(reply.task_hits):
        raise ProtocolError(k, "new_confirmations not among task_hits")
    ctx.check_obstacles(k, robot, reply.pose, list(getattr(reply, "obstacle_cells", [])),
                        reply.scout_cells + reply.task_cells)
