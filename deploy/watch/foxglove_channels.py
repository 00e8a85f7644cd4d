"""A mission's bus messages as Foxglove's well-known schemas, so that Foxglove's 3D panel draws
the mission with no set-up: the one conversion `miucb record` (into its MCAP file) and `miucb
monitor --foxglove` (over the SDK's WebSocket server) share. Pure: messages in, Foxglove
messages out (the `foxglove-sdk` classes, encoded by the SDK with its protobuf schemas); no
I/O, no clock but the samples' receive times.

What it needs besides the messages is the team file's scenario: the grid (cells of
``map.cell`` metres, the origin at the map's corner, x east and y north, the frame ``map``),
each robot's roles and sensors, the prior and the scouts' confusion matrix. Everything is
placed in metres, as the messages' poses are.

What it draws is what the team knows, as the monitor reads it off the bus, never the ground
truth: the belief is fused from the readings the robots published (`miucb_agent.belief`, the
same fusion the robots do, so the same P(target) once every reading is in), targets appear
only once confirmed (a reading's ``task_hits`` or a ``ConfirmationMsg``), and on a map whose
obstacles the robots must discover, only the obstacles they sensed. A message that does not
check against the team file (`validate`, the checks every agent applies), that did not decode
or, with the mission's keys, whose signature did not verify draws nothing and is noted on the log
channel. Nothing here is ever published on the bus: an agent cannot see it.

Channels (topic: schema: what one message holds). Every scene message holds every entity of
its topic, so a reader that seeks, or a client that subscribes late, has the whole scene from
one message:

``/miucb/belief``       ``foxglove.Grid``: P(target) per cell (float32 field ``p``), once per
                        step of the world's clock (when it opens the next step: the readings
                        heard until then; one of the step just closed may come a moment later,
                        and is in the next grid), at the end, and again for each reading that
                        arrives after the end
``/miucb/robots``       ``foxglove.SceneUpdate``: each robot, a cylinder in its colour with its
                        id above it, whenever a pose changes
``/miucb/sensors``      ``foxglove.SceneUpdate``: each robot's sensor footprints: a circle of
                        its scout sensor's range, one of its task sensor's radius
``/miucb/trajectories`` ``foxglove.SceneUpdate``: each robot's path so far, a line strip
``/miucb/plans``        ``foxglove.SceneUpdate``: each robot's best planned sequence (its most
                        probable one, the highest q) from its latest plan, as a line strip
``/miucb/obstacles``    ``foxglove.SceneUpdate``: the obstacles, cubes over runs of cells
``/miucb/targets``      ``foxglove.SceneUpdate``: each confirmed target: a yellow sphere and
                        who confirmed it, at which step
``/miucb/log``          ``foxglove.Log``: the mission's events read on the bus (clock states,
                        robots joining and leaving, confirmations, fault commands and answers,
                        messages left out and why). The robots' own log lines are not on the
                        bus (they go to `miucb up`'s output), so they are not here.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from foxglove.messages import (
    Color,
    CubePrimitive,
    CylinderPrimitive,
    Grid,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    PackedElementField,
    PackedElementFieldNumericType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector2,
    Vector3,
)

from deploy.plot.style import robot_colors
from deploy.watch.monitor import summary
from deploy.watch.samples import Sample
from miucb_agent.belief import Belief
from miucb_agent.core import team_belief
from miucb_agent.fault_rules import FaultAck, FaultCommand
from miucb_agent.protocol import ConfirmationMsg, PlanMsg, ReadingMsg, StateMsg, TeamContext
from miucb_world.kernel.checks import check_pose
from miucb_world.kernel.geometry import MotionModel, planning_map
from miucb_world.kernel.scenario import Scenario
from miucb_world.kernel.wire import Clock, Message, ProtocolError, Status

FRAME = "map"
BELIEF, ROBOTS, SENSORS, TRAJECTORIES, PLANS, OBSTACLES, TARGETS, LOG = (
    "/miucb/belief", "/miucb/robots", "/miucb/sensors", "/miucb/trajectories", "/miucb/plans",
    "/miucb/obstacles", "/miucb/targets", "/miucb/log")
SCHEMAS: dict[str, type] = {BELIEF: Grid, ROBOTS: SceneUpdate, SENSORS: SceneUpdate,
                            TRAJECTORIES: SceneUpdate, PLANS: SceneUpdate,
                            OBSTACLES: SceneUpdate, TARGETS: SceneUpdate, LOG: Log}
"""Every topic this module writes and the SDK class (hence schema) of its messages."""
STATE_TOPICS = tuple(t for t in SCHEMAS if t != LOG)
"""The topics whose latest message is the whole current picture (the log is a history)."""

CIRCLE_POINTS = 48
YELLOW = "#ffd21f"
# heights above the belief grid (z = 0), so that nothing is hidden under it
Z_SENSORS, Z_TRAJECTORY, Z_PLAN, Z_TARGET = 0.04, 0.06, 0.08, 0.3


@dataclass(frozen=True)
class Out:
    """One Foxglove message for `topic`, logged at `t_ns` (nanoseconds since the epoch)."""

    topic: str
    msg: object
    t_ns: int


def _color(hexcode: str, a: float = 1.0) -> Color:
    h = hexcode.lstrip("#")
    r, g, b = (int(h[i:i + 2], 16) / 255 for i in (0, 2, 4))
    return Color(r=r, g=g, b=b, a=a)


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(x=0, y=0, z=0, w=1))


def _circle(x: float, y: float, r: float, z: float, color: Color, thickness: float
            ) -> LinePrimitive:
    pts = [Point3(x=x + r * math.cos(a), y=y + r * math.sin(a), z=z)
           for a in np.linspace(0, 2 * math.pi, CIRCLE_POINTS, endpoint=False)]
    return LinePrimitive(type=LinePrimitiveLineType.LineLoop, pose=_pose(), thickness=thickness,
                         points=pts, color=color)


def _strip(points: Iterable[tuple[float, float]], z: float, color: Color, thickness: float
           ) -> LinePrimitive:
    return LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=_pose(),
                         thickness=thickness, points=[Point3(x=x, y=y, z=z) for x, y in points],
                         color=color)


def _runs(blocked: np.ndarray) -> list[tuple[int, int, int]]:
    """The blocked cells as horizontal runs (row j, first column i0, last column + 1 i1): a
    cube per run, not per cell, keeps a big map's obstacle message small."""
    out = []
    for j, row in enumerate(blocked):
        padded = np.concatenate([[False], row, [False]]).astype(np.int8)
        edges = np.flatnonzero(np.diff(padded))
        out += [(j, int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]
    return out


@dataclass
class _Robot:
    color: str
    pose: tuple[float, float] | None = None  # None: not heard of yet
    trail: list[tuple[float, float]] = field(default_factory=list)
    plan: list[tuple[float, float]] = field(default_factory=list)
    plan_step: int = -1
    plan_round: int = -1


class FoxgloveView:
    """The team's picture of one mission, fed its bus messages in arrival order (`add`), each
    answered with the Foxglove messages it changes; `snapshot` gives the latest of every state
    topic (for a client that subscribes late)."""

    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        self.grid = planning_map(scenario.map)  # as the robots know it at the start
        self.ctx = TeamContext(scenario, self.grid)
        self.belief: Belief = team_belief(scenario, self.grid)
        self.cell = float(scenario.map.cell)
        colors = robot_colors(scenario)
        self.robots = {r.id: _Robot(colors[r.id]) for r in scenario.robots}
        self.motion = {r.id: MotionModel(self.grid, r.step, scenario.mission.headings)
                       for r in scenario.robots}
        self.targets: dict[int, tuple[str, int]] = {}  # cell -> (robot, step) of its confirmation
        self.clock_step: int | None = None
        self.clock_state: str | None = None
        self.clock_kind: str | None = None  # lockstep or realtime, from the world's clock
        self.alive: set[str] | None = None
        self.latest: dict[str, Out] = {}
        self.ignored = 0  # messages that drew nothing: undecodable, unverified or not checking
        self.logged: list[tuple[LogLevel, str, str]] = []  # the last `add`'s log lines

    # ---- input ---------------------------------------------------------------------------

    def add(self, s: Sample) -> list[Out]:
        """The Foxglove messages one received sample changes (possibly none)."""
        t_ns = int(s.t * 1e9)
        out: list[Out] = []
        self.logged = []
        if not self.latest:  # the first sample: the map as the robots know it, the prior
            out += [self._obstacles(t_ns), self._belief(t_ns)]
        if s.msg is None or s.unverified is not None:
            self.ignored += 1
            why = s.error if s.msg is None else f"unverified: {s.unverified}"
            return out + [self._log(t_ns, LogLevel.Warning, "miucb",
                                    f"left out {s.key} ({s.kind or 'no model'}): {why}")]
        try:
            out += self._take(s.msg, t_ns)
        except ProtocolError as e:
            self.ignored += 1
            out.append(self._log(t_ns, LogLevel.Warning, getattr(s.msg, "robot", "world"),
                                 f"left out {s.key}: {e} (does it fit the team file?)"))
        return out

    def _take(self, m: Message, t_ns: int) -> list[Out]:
        if isinstance(m, Clock):
            return self._clock(m, t_ns)
        if isinstance(m, ReadingMsg):
            m.validate(self.ctx)
            learnt, before = self.belief.obstacles_learnt, len(self.targets)
            self.belief.fuse(m.to_core())
            for c in m.task_hits:
                self.targets.setdefault(int(c), (m.robot, m.seq))
            out = self._moved({m.robot: m.pose}, t_ns)
            if self.belief.obstacles_learnt != learnt:
                out.append(self._obstacles(t_ns))
            if len(self.targets) != before:
                out.append(self._targets(t_ns))
            if self.clock_state == "done":  # a last reading, after the end: the final belief
                out.append(self._belief(t_ns))
            return out
        if isinstance(m, ConfirmationMsg):
            m.validate(self.ctx)
            for c in m.cells:
                self.targets[int(c)] = (m.robot, m.step)  # the credit, as the world gives it
            where = "; ".join(self._cell_text(c) for c in m.cells)
            return [self._targets(t_ns),
                    self._log(t_ns, LogLevel.Info, m.robot,
                              f"{m.robot} confirmed {len(m.cells)} target(s) at step {m.step}: "
                              f"{where}")]
        if isinstance(m, PlanMsg):
            m.validate(self.ctx)
            return self._plan(m, t_ns)
        if isinstance(m, StateMsg):
            self._check_pose("StateMsg", m.robot, m.pose)
            return self._moved({m.robot: m.pose}, t_ns)
        if isinstance(m, Status):
            return self._status(m, t_ns)
        if isinstance(m, FaultCommand | FaultAck):
            refused = isinstance(m, FaultAck) and not m.applied
            return [self._log(t_ns, LogLevel.Warning if refused else LogLevel.Info,
                              getattr(m, "robot", "operator"), summary(m))]
        return []

    def _check_pose(self, kind: str, robot: str, pose) -> None:
        if robot not in self.robots:
            raise ProtocolError(kind, f"unknown robot {robot!r}")
        check_pose(kind, pose, self.grid, start=self.ctx.start(robot))

    def _clock(self, m: Clock, t_ns: int) -> list[Out]:
        self.clock_kind = m.clock
        for robot, pose in m.poses.items():
            self._check_pose("Clock", robot, pose)
        out = self._moved(m.poses, t_ns)
        if m.state != self.clock_state:
            self.clock_state = m.state
            out.append(self._log(t_ns, LogLevel.Info, "world",
                                 f"clock {m.state} at step {m.step} ({m.clock})"))
            if m.state == "done":
                out.append(self._belief(t_ns))
        if m.step != self.clock_step:
            if self.clock_step is not None and m.state != "done":
                out.append(self._belief(t_ns))  # what was heard until the step opened
            self.clock_step = m.step
        return out

    def _status(self, m: Status, t_ns: int) -> list[Out]:
        alive = set(m.alive)
        out = []
        if self.alive is not None:
            for r in sorted(alive - self.alive):
                out.append(self._log(t_ns, LogLevel.Info, r, f"{r} joined at step {m.step}"))
            for r in sorted(self.alive - alive):
                out.append(self._log(t_ns, LogLevel.Warning, r, f"{r} left at step {m.step}"))
        self.alive = alive
        return out

    def _moved(self, poses: dict[str, tuple[float, float]], t_ns: int) -> list[Out]:
        changed = False
        for robot, pose in poses.items():
            r = self.robots[robot]
            p = (float(pose[0]), float(pose[1]))
            if p != r.pose:
                r.pose = p
                changed = True
            if not r.trail or p != r.trail[-1]:
                r.trail.append(p)
                changed = True
        if not changed and ROBOTS in self.latest:
            return []
        return [self._robots(t_ns), self._sensors(t_ns), self._trajectories(t_ns)]

    def _plan(self, m: PlanMsg, t_ns: int) -> list[Out]:
        r = self.robots[m.robot]
        if m.step < r.plan_step or not m.q:
            return []
        best = m.sequences[max(range(len(m.q)), key=m.q.__getitem__)]
        pose = (float(m.pose[0]), float(m.pose[1]))
        path = [pose]
        for a in best:
            path.append(self.motion[m.robot].apply(path[-1], a))
        r.plan, r.plan_step, r.plan_round = path, m.step, m.round
        return [self._plans(t_ns)]

    # ---- output ----------------------------------------------------------------------------

    def snapshot(self) -> list[Out]:
        """The latest message of every state topic drawn so far."""
        return [self.latest[t] for t in STATE_TOPICS if t in self.latest]

    def _keep(self, topic: str, msg: object, t_ns: int) -> Out:
        o = Out(topic, msg, t_ns)
        if topic != LOG:
            self.latest[topic] = o
        return o

    def _log(self, t_ns: int, level: LogLevel, name: str, text: str) -> Out:
        self.logged.append((level, name, text))
        return self._keep(LOG, Log(timestamp=_stamp(t_ns), level=level, message=text, name=name),
                          t_ns)

    def _belief(self, t_ns: int) -> Out:
        nx, _ = self.scenario.map.size
        p = np.ascontiguousarray(self.belief.p, dtype="<f4")  # row j = y, as the cells number
        g = Grid(timestamp=_stamp(t_ns), frame_id=FRAME, pose=_pose(), column_count=nx,
                 cell_size=Vector2(x=self.cell, y=self.cell), row_stride=4 * nx, cell_stride=4,
                 fields=[PackedElementField(name="p", offset=0,
                                            type=PackedElementFieldNumericType.Float32)],
                 data=p.tobytes())
        return self._keep(BELIEF, g, t_ns)

    def _scene(self, topic: str, t_ns: int, entities: list[SceneEntity]) -> Out:
        return self._keep(topic, SceneUpdate(entities=entities), t_ns)

    def _entity(self, t_ns: int, eid: str, **prims) -> SceneEntity:
        return SceneEntity(timestamp=_stamp(t_ns), frame_id=FRAME, id=eid, **prims)

    def _heard(self) -> list[tuple[str, _Robot]]:
        """The robots whose pose came on the bus (a client attached mid-mission draws each
        from the moment it heard of it)."""
        return [(rid, r) for rid, r in self.robots.items() if r.pose is not None]

    def _robots(self, t_ns: int) -> Out:
        d = 0.8 * self.cell
        ents = []
        for rid, r in self._heard():
            x, y = r.pose
            ents.append(self._entity(
                t_ns, f"robot/{rid}",
                cylinders=[CylinderPrimitive(pose=_pose(x, y, d / 2), size=Vector3(x=d, y=d, z=d),
                                             bottom_scale=1, top_scale=1, color=_color(r.color))],
                texts=[TextPrimitive(pose=_pose(x, y, 1.5 * d), billboard=True, font_size=14,
                                     scale_invariant=True, color=_color(r.color), text=rid)]))
        return self._scene(ROBOTS, t_ns, ents)

    def _sensors(self, t_ns: int) -> Out:
        ents = []
        for rid, r in self._heard():
            lines = []
            for role, alpha, width in (("scout", 0.5, 0.05 * self.cell),
                                       ("task", 0.9, 0.1 * self.cell)):
                reach = self.ctx.reach(rid, role)
                if reach is not None:
                    lines.append(_circle(*r.pose, reach, Z_SENSORS, _color(r.color, alpha), width))
            ents.append(self._entity(t_ns, f"sensors/{rid}", lines=lines))
        return self._scene(SENSORS, t_ns, ents)

    def _trajectories(self, t_ns: int) -> Out:
        ents = [self._entity(t_ns, f"trajectory/{rid}",
                             lines=[_strip(r.trail, Z_TRAJECTORY, _color(r.color),
                                           0.12 * self.cell)])
                for rid, r in self._heard()]
        return self._scene(TRAJECTORIES, t_ns, ents)

    def _plans(self, t_ns: int) -> Out:
        ents = [self._entity(t_ns, f"plan/{rid}",
                             lines=[_strip(r.plan, Z_PLAN, _color(r.color, 0.6), 0.08 * self.cell)])
                for rid, r in self.robots.items() if r.plan]
        return self._scene(PLANS, t_ns, ents)

    def _obstacles(self, t_ns: int) -> Out:
        blocked = self.belief.blocked.reshape(self.scenario.map.size[1], -1)
        c, h = self.cell, self.cell / 2
        cubes = [CubePrimitive(pose=_pose((i0 + i1) * c / 2, (j + 0.5) * c, h / 2),
                               size=Vector3(x=(i1 - i0) * c, y=c, z=h),
                               color=_color("#202020"))
                 for j, i0, i1 in _runs(blocked)]
        ents = [self._entity(t_ns, "obstacles", cubes=cubes)] if cubes else []
        return self._scene(OBSTACLES, t_ns, ents)

    def _targets(self, t_ns: int) -> Out:
        d = 0.9 * self.cell
        ents = []
        for cell, (robot, step) in sorted(self.targets.items()):
            x, y = (float(v) for v in self.grid.centres[cell])
            ents.append(self._entity(
                t_ns, f"target/{cell}",
                spheres=[SpherePrimitive(pose=_pose(x, y, Z_TARGET), size=Vector3(x=d, y=d, z=d),
                                         color=_color(YELLOW))],
                texts=[TextPrimitive(pose=_pose(x, y, Z_TARGET + d), billboard=True,
                                     font_size=12, scale_invariant=True, color=_color(YELLOW),
                                     text=f"target {self._cell_text(cell)}: {robot}, "
                                          f"step {step}")]))
        return self._scene(TARGETS, t_ns, ents)

    def _cell_text(self, cell: int) -> str:
        i, j = self.grid.ij(int(cell))
        x, y = self.grid.centres[int(cell)]
        return f"({x:.1f}, {y:.1f}) m [cell ({i}, {j})]"


def _stamp(t_ns: int) -> Timestamp:
    return Timestamp(t_ns // 1_000_000_000, t_ns % 1_000_000_000)


__all__ = ["BELIEF", "FRAME", "LOG", "OBSTACLES", "PLANS", "ROBOTS", "SCHEMAS", "SENSORS",
           "STATE_TOPICS", "TARGETS", "TRAJECTORIES", "FoxgloveView", "Out"]
