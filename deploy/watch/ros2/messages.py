"""A mission's bus messages as ROS 2 messages, serialized (CDR) with rosbags' type store: the
one conversion the live bridge (`bridge.py`) publishes and the rosbag2 writer (`bag.py`)
stores, byte for byte. Pure: samples in, (topic, type, bytes) out; no rclpy here.

What it draws is what the Foxglove channels draw (`FoxgloveView` is fed every sample and does
the fusing, the checks against the team file and the logging; this module only re-expresses
its picture): the team's belief as the watching tools fuse it from the readings on the bus,
never the ground truth.

Frame: every message is in ``map``, the frame of the team's map. A team whose map came from a
map_server YAML keeps that map's ``origin``: team-file positions are metres from the grid's
lower-left corner, so a position (x, y) is (origin_x + x, origin_y + y) in ``map``; a plain
grid has origin (0, 0). Stamps are the bridge's receive time of the bus message (ns since the
epoch), so messages of one run order by stamp.

Topics (type; QoS: R reliable, TL transient local, V volatile, depth):

``/miucb/belief``         nav_msgs/OccupancyGrid (R, TL, 1): P(target) per cell as
                          round(99 P) in 0-99, obstacles 100; once per step, at the end, and
                          after a late reading (as the Foxglove grid)
``/miucb/<robot>/pose``   geometry_msgs/PoseStamped (R, V, 10): where the robot is, facing the
                          way it last moved; each time it moves
``/miucb/<robot>/path``   nav_msgs/Path (R, TL, 1): its trajectory so far
``/miucb/<robot>/plan``   nav_msgs/Path (R, TL, 1): its chosen sequence (highest q) from its
                          latest plan message, from the pose it planned at
``/<robot>/goal_pose``    geometry_msgs/PoseStamped (R, TL, 1): the end of the first move of
                          the plan the robot acts on (lockstep: its step's last round; real
                          time: every plan), facing along it; where it is if its plan is
                          empty (Nav2's topic)
``/miucb/markers``        visualization_msgs/MarkerArray (R, TL, 1): robots, their sensors'
                          reach, confirmed targets, obstacles; each array the whole scene (a
                          DELETEALL first)
``/rosout``               rcl_interfaces/Log: the mission's events (each step done, joins,
                          leaves, confirmations, faults, clock states, messages left out); live
                          through the node's logger, in a bag as Log messages

A robot id's '-' is '_' in topic names (ROS 2 names have no '-').
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np
from rosbags.typesys import Stores, get_typestore

from deploy.watch.foxglove_channels import BELIEF, OBSTACLES, PLANS, ROBOTS, TARGETS, FoxgloveView
from deploy.watch.samples import Sample
from miucb_agent.protocol import PlanMsg
from miucb_world.kernel.scenario import Scenario
from miucb_world.kernel.wire import Status

STORE = get_typestore(Stores.ROS2_KILTED)
_T = STORE.types
FRAME = "map"
OCCUPIED = 100  # an obstacle cell; a free cell is round(99 P(target))
BELIEF_TOPIC, MARKERS_TOPIC, ROSOUT = "/miucb/belief", "/miucb/markers", "/rosout"
GRID, POSE = "nav_msgs/msg/OccupancyGrid", "geometry_msgs/msg/PoseStamped"
PATH = "nav_msgs/msg/Path"
MARKERS, LOG_TYPE = "visualization_msgs/msg/MarkerArray", "rcl_interfaces/msg/Log"
INFO, WARN = 20, 30  # rcl_interfaces/Log levels
Z_SENSOR, Z_TARGET = 0.05, 0.3
_CIRCLE = [(math.cos(a), math.sin(a)) for a in np.linspace(0.0, 2 * math.pi, 49)]


@dataclass(frozen=True)
class Qos:
    """A topic's offered QoS (keep-last history): what the bridge's publisher offers and what
    the bag records as offered."""

    reliable: bool
    transient_local: bool
    depth: int
    lifespan_s: int = 0  # 0: none


LATEST = Qos(True, True, 1)  # the whole current picture: a late subscriber gets the last one
STREAM = Qos(True, False, 10)
ROSOUT_QOS = Qos(True, True, 1000, lifespan_s=10)  # what rcl's own /rosout publisher offers


def ros_id(robot: str) -> str:
    """A robot id as a ROS 2 name token: '-' (allowed in team files, not in ROS names) is '_'."""
    return robot.replace("-", "_")


def pose_topic(robot: str) -> str:
    return f"/miucb/{ros_id(robot)}/pose"


def path_topic(robot: str) -> str:
    return f"/miucb/{ros_id(robot)}/path"


def plan_topic(robot: str) -> str:
    return f"/miucb/{ros_id(robot)}/plan"


def goal_topic(robot: str) -> str:
    return f"/{ros_id(robot)}/goal_pose"


def topics(scenario: Scenario) -> dict[str, tuple[str, Qos]]:
    """Every topic of a mission: its type and QoS. ValueError if two robot ids make one ROS 2
    name (say `a-b` and `a_b`)."""
    names: dict[str, str] = {}
    for r in scenario.robots:
        other = names.setdefault(ros_id(r.id), r.id)
        if other != r.id:
            raise ValueError(f"robots {other!r} and {r.id!r} both make the ROS 2 name "
                             f"{ros_id(r.id)!r} ('-' becomes '_'): rename one in the team file")
    out = {BELIEF_TOPIC: (GRID, LATEST), MARKERS_TOPIC: (MARKERS, LATEST)}
    for r in scenario.robots:
        out[pose_topic(r.id)] = (POSE, STREAM)
        out[path_topic(r.id)] = (PATH, LATEST)
        out[plan_topic(r.id)] = (PATH, LATEST)
        out[goal_topic(r.id)] = (POSE, LATEST)
    out[ROSOUT] = (LOG_TYPE, ROSOUT_QOS)
    return out


def node_name(mission: str) -> str:
    """`miucb_<mission>`, in the characters a ROS 2 node name may have."""
    return "miucb_" + re.sub(r"[^A-Za-z0-9_]", "_", mission)


def occupancy(p: np.ndarray, blocked: np.ndarray) -> np.ndarray:
    """The belief as OccupancyGrid data: round(99 P) per free cell, 100 per obstacle."""
    data = np.rint(99.0 * np.asarray(p, dtype=float)).astype(np.int8)
    data[np.asarray(blocked, dtype=bool)] = OCCUPIED
    return data


@dataclass(frozen=True)
class RosOut:
    """One ROS 2 message: its topic, type, CDR bytes, and stamp (ns). A /rosout event also
    carries its level and text, for the live bridge's logger."""

    topic: str
    msgtype: str
    data: bytes
    t_ns: int
    level: int = 0
    text: str = ""


def _time(t_ns: int):
    return _T["builtin_interfaces/msg/Time"](sec=t_ns // 1_000_000_000,
                                             nanosec=t_ns % 1_000_000_000)


def _header(t_ns: int):
    return _T["std_msgs/msg/Header"](stamp=_time(t_ns), frame_id=FRAME)


def _point(x: float, y: float, z: float = 0.0):
    return _T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=float(z))


def _pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0):
    q = _T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2),
                                           w=math.cos(yaw / 2))
    return _T["geometry_msgs/msg/Pose"](position=_point(x, y, z), orientation=q)


def _color(hexcode: str, a: float = 1.0):
    h = hexcode.lstrip("#")
    r, g, b = (int(h[i:i + 2], 16) / 255 for i in (0, 2, 4))
    return _T["std_msgs/msg/ColorRGBA"](r=r, g=g, b=b, a=a)


def _vec(x: float, y: float, z: float):
    return _T["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))


def _heading(points: list[tuple[float, float]]) -> float:
    """The yaw of the last move among `points` (0 if it never moved)."""
    for k in range(len(points) - 1, 0, -1):
        (x0, y0), (x1, y1) = points[k - 1], points[k]
        if (x0, y0) != (x1, y1):
            return math.atan2(y1 - y0, x1 - x0)
    return 0.0


# a marker's unused texture and mesh: the same empty ones for every marker (built once)
_NO_TEXTURE = _T["sensor_msgs/msg/CompressedImage"](header=_header(0), format="",
                                                    data=np.zeros(0, dtype=np.uint8))
_NO_MESH = _T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, dtype=np.uint8))


class RosView:
    """The mission as ROS 2 messages, fed its bus samples in arrival order (`add`)."""

    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        self.picture = FoxgloveView(scenario)
        self._status_step = 0  # the open step the world's status last said
        self.origin = (float(scenario.map.origin[0]), float(scenario.map.origin[1]))
        self.cell = float(scenario.map.cell)
        self.node = node_name(scenario.name)
        self._sent_pose: dict[str, tuple[float, float]] = {}
        self._sent_plan: dict[str, list[tuple[float, float]]] = {}
        self._obstacles: tuple[int, list] | None = None  # (obstacles learnt, cube-list points)

    @property
    def ignored(self) -> int:
        return self.picture.ignored

    def add(self, s: Sample) -> list[RosOut]:
        """The ROS 2 messages one received sample changes (possibly none)."""
        t_ns = int(s.t * 1e9)
        ignored = self.picture.ignored
        changed = {o.topic for o in self.picture.add(s)}
        out: list[RosOut] = []
        if BELIEF in changed:
            out.append(self._grid(t_ns))
        if ROBOTS in changed:
            out += self._moved(t_ns)
        if PLANS in changed:
            out += self._plans(t_ns)
        if changed & {ROBOTS, OBSTACLES, TARGETS}:
            out.append(self._markers(t_ns))
        out += [self._log(t_ns, WARN if int(level) >= 3 else INFO, name, text)  # 3: Warning
                for level, name, text in self.picture.logged]
        if self.picture.ignored == ignored:  # the picture took it: it decoded, verified, fits
            out += self._extra(s.msg, t_ns)
        return out

    def _extra(self, m, t_ns: int) -> list[RosOut]:
        """What ROS 2 gets beyond the Foxglove picture: a 'step done' line per step, and a
        robot's hold as its goal when its plan is empty (so no old goal stays latched)."""
        if isinstance(m, Status) and m.step > self._status_step:
            done, self._status_step = m.step - 1, m.step
            if done >= 1:
                return [self._log(t_ns, INFO, "world", f"step {done}/{m.steps} done: "
                                  f"{m.confirmed}/{m.targets} targets confirmed")]
        if isinstance(m, PlanMsg) and not m.q and m.robot in self.picture.robots:
            r = self.picture.robots[m.robot]
            if r.pose is not None and m.step >= r.plan_step:
                return [self._ser(goal_topic(m.robot), POSE,
                                  self._stamped(t_ns, r.pose, _heading(r.trail)), t_ns)]
        return []

    # ---- the messages ---------------------------------------------------------------------

    def _xy(self, p: tuple[float, float]) -> tuple[float, float]:
        return self.origin[0] + p[0], self.origin[1] + p[1]

    def _ser(self, topic: str, msgtype: str, msg, t_ns: int, **log) -> RosOut:
        return RosOut(topic, msgtype, bytes(STORE.serialize_cdr(msg, msgtype)), t_ns, **log)

    def _grid(self, t_ns: int) -> RosOut:
        b = self.picture.belief
        nx, ny = self.scenario.map.size
        info = _T["nav_msgs/msg/MapMetaData"](
            map_load_time=_time(0), resolution=self.cell, width=nx, height=ny,
            origin=_pose(*self.origin))
        grid = _T[GRID](header=_header(t_ns), info=info, data=occupancy(b.p, b.blocked))
        return self._ser(BELIEF_TOPIC, GRID, grid, t_ns)

    def _stamped(self, t_ns: int, p: tuple[float, float], yaw: float):
        return _T[POSE](header=_header(t_ns), pose=_pose(*self._xy(p), yaw=yaw))

    def _path(self, t_ns: int, points: list[tuple[float, float]]):
        """Each point facing the way the path last moved to reach it (the first: east)."""
        poses, yaw, prev = [], 0.0, None
        for p in points:
            if prev is not None and p != prev:
                yaw = math.atan2(p[1] - prev[1], p[0] - prev[0])
            poses.append(self._stamped(t_ns, p, yaw))
            prev = p
        return _T[PATH](header=_header(t_ns), poses=poses)

    def _moved(self, t_ns: int) -> list[RosOut]:
        out = []
        for rid, r in self.picture.robots.items():
            if r.pose is None or self._sent_pose.get(rid) == r.pose:
                continue
            self._sent_pose[rid] = r.pose
            out.append(self._ser(pose_topic(rid), POSE,
                                 self._stamped(t_ns, r.pose, _heading(r.trail)), t_ns))
            out.append(self._ser(path_topic(rid), PATH, self._path(t_ns, r.trail), t_ns))
        return out

    def _plans(self, t_ns: int) -> list[RosOut]:
        """Each new plan's path; and its goal once the robot acts on it: in lockstep the plan
        of a step's last round (earlier rounds' plans are still changing), in real time every
        plan (the robot acts on its latest when the step comes)."""
        out = []
        last_round = self.scenario.planner.rounds - 1
        for rid, r in self.picture.robots.items():
            if not r.plan or self._sent_plan.get(rid) is r.plan:
                continue
            self._sent_plan[rid] = r.plan
            out.append(self._ser(plan_topic(rid), PATH, self._path(t_ns, r.plan), t_ns))
            if self.picture.clock_kind == "realtime" or r.plan_round >= last_round:
                goal = r.plan[1] if len(r.plan) > 1 else r.plan[0]
                yaw = _heading(r.plan[:2]) if goal != r.plan[0] else _heading(r.trail)
                out.append(self._ser(goal_topic(rid), POSE, self._stamped(t_ns, goal, yaw),
                                     t_ns))
        return out

    def _marker(self, t_ns: int, ns: str, mid: int, kind: int, **fields):
        return _T["visualization_msgs/msg/Marker"](
            header=_header(t_ns), ns=ns, id=mid, type=kind, action=0,
            pose=fields.pop("pose", _pose(0.0, 0.0)),
            scale=fields.pop("scale", _vec(1.0, 1.0, 1.0)),
            color=fields.pop("color"),
            lifetime=_T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0),
            frame_locked=False, points=fields.pop("points", []), colors=[],
            texture_resource="", texture=_NO_TEXTURE, uv_coordinates=[],
            text=fields.pop("text", ""), mesh_resource="", mesh_file=_NO_MESH,
            mesh_use_embedded_materials=False)

    def _markers(self, t_ns: int) -> RosOut:
        M = _T["visualization_msgs/msg/Marker"]
        pic, c = self.picture, self.cell
        wipe = self._marker(t_ns, "", 0, M.CUBE, color=_color("#000000", 0.0))
        wipe.action = M.DELETEALL
        ms = [wipe]
        d = 0.8 * c
        for k, (rid, r) in enumerate(pic.robots.items()):
            if r.pose is None:
                continue
            x, y = self._xy(r.pose)
            ms.append(self._marker(t_ns, "robots", k, M.CYLINDER, pose=_pose(x, y, d / 2),
                                   scale=_vec(d, d, d), color=_color(r.color)))
            ms.append(self._marker(t_ns, "labels", k, M.TEXT_VIEW_FACING,
                                   pose=_pose(x, y, 1.6 * d), scale=_vec(0, 0, 0.8 * c),
                                   color=_color(r.color), text=rid))
            for j, (role, alpha) in enumerate((("scout", 0.5), ("task", 0.9))):
                reach = pic.ctx.reach(rid, role)
                if reach is None:
                    continue
                ring = [_point(x + reach * cx, y + reach * cy, Z_SENSOR) for cx, cy in _CIRCLE]
                ms.append(self._marker(t_ns, f"sensors/{role}", k, M.LINE_STRIP, points=ring,
                                       scale=_vec(0.08 * c * (1 + j), 0, 0),
                                       color=_color(r.color, alpha)))
        for cell, (robot, step) in sorted(pic.targets.items()):
            x, y = self._xy(tuple(float(v) for v in pic.grid.centres[cell]))
            ms.append(self._marker(t_ns, "targets", int(cell), M.SPHERE,
                                   pose=_pose(x, y, Z_TARGET), scale=_vec(0.9 * c, 0.9 * c,
                                                                          0.9 * c),
                                   color=_color("#ffd21f"),
                                   text=f"confirmed by {robot} at step {step}"))
        if self._obstacles is None or self._obstacles[0] != pic.belief.obstacles_learnt:
            blocked = np.flatnonzero(pic.belief.blocked)  # made again only when it grew
            pts = [_point(*self._xy(tuple(float(v) for v in pic.grid.centres[i])), c / 4)
                   for i in blocked.tolist()]
            self._obstacles = (pic.belief.obstacles_learnt, pts)
        if self._obstacles[1]:
            ms.append(self._marker(t_ns, "obstacles", 0, M.CUBE_LIST, points=self._obstacles[1],
                                   scale=_vec(c, c, c / 2), color=_color("#202020")))
        return self._ser(MARKERS_TOPIC, MARKERS, _T[MARKERS](markers=ms), t_ns)

    def _log(self, t_ns: int, level: int, name: str, text: str) -> RosOut:
        text = f"{name}: {text}"
        msg = _T[LOG_TYPE](stamp=_time(t_ns), level=level, name=self.node, msg=text, file="",
                           function="", line=0)
        return self._ser(ROSOUT, LOG_TYPE, msg, t_ns, level=level, text=text)


__all__ = ["BELIEF_TOPIC", "FRAME", "LATEST", "MARKERS_TOPIC", "OCCUPIED", "ROSOUT", "STORE",
           "STREAM", "Qos", "RosOut", "RosView", "goal_topic", "node_name", "occupancy",
           "path_topic", "plan_topic", "pose_topic", "topics"]
