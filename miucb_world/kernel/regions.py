"""Regions of the map, for a team whose robots listen only around themselves (the team file's
`zenoh: {listen_radius_m: R}`; docs/protocol.md, "Listening radius").

The map is cut into square regions of `region_m` metres (default R), named ``"<ix>_<iy>"``. A
robot publishes its plans and readings under the region it stands in, and listens to every
region that comes within its *hearing distance* of its position: R plus the team's longest
sensor reach plus a cell (a reading's cells lie within its sender's sensor reach of the
sender's cell centre), so every reading that touches a cell within R of the robot comes from
a region it listens to. It subscribes one region further out (`subscribed`), so a region has
usually been subscribed for a while before it is listened to.

Pure geometry: the world uses it to tell every robot, in its clock, the region each robot
stood in when the last step closed; the agents and `deploy.simulate` decide from it whose
plans and readings a robot takes in (`miucb_agent.listening`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from .scenario import Scenario


@dataclass(frozen=True)
class Regions:
    """The region grid of one map and the distances a robot hears and subscribes at."""

    extent: tuple[float, float]  # the map's size in metres
    side: float  # a region's edge in metres
    radius: float  # the team file's listen_radius_m
    hearing: float  # radius + the longest sensor reach + a cell

    @property
    def shape(self) -> tuple[int, int]:
        return (max(1, math.ceil(self.extent[0] / self.side)),
                max(1, math.ceil(self.extent[1] / self.side)))

    def region_of(self, pose: tuple[float, float]) -> str:
        nx, ny = self.shape
        ix = min(nx - 1, max(0, int(pose[0] // self.side)))
        iy = min(ny - 1, max(0, int(pose[1] // self.side)))
        return f"{ix}_{iy}"

    def near(self, pose: tuple[float, float], distance: float) -> frozenset[str]:
        """Every region whose rectangle comes within `distance` of `pose`."""
        nx, ny = self.shape
        x, y, s = float(pose[0]), float(pose[1]), self.side
        out = []
        for ix in range(max(0, int((x - distance) // s)), min(nx, int((x + distance) // s) + 1)):
            dx = max(ix * s - x, 0.0, x - (ix + 1) * s)
            for iy in range(max(0, int((y - distance) // s)),
                            min(ny, int((y + distance) // s) + 1)):
                dy = max(iy * s - y, 0.0, y - (iy + 1) * s)
                if dx * dx + dy * dy <= distance * distance:
                    out.append(f"{ix}_{iy}")
        return frozenset(out)

    def listening(self, pose: tuple[float, float]) -> frozenset[str]:
        """The regions a robot at `pose` takes plans and readings from."""
        return self.near(pose, self.hearing)

    def subscribed(self, pose: tuple[float, float]) -> frozenset[str]:
        """The regions a robot at `pose` subscribes to: those it listens to and a ring more."""
        return self.near(pose, self.hearing + self.side)

    def valid(self, region: str) -> bool:
        ix, _, iy = region.partition("_")
        nx, ny = self.shape
        return ix.isdigit() and iy.isdigit() and int(ix) < nx and int(iy) < ny \
            and region == f"{int(ix)}_{int(iy)}"

    def of_poses(self, poses: Mapping[str, tuple[float, float]]) -> dict[str, str]:
        return {r: self.region_of(p) for r, p in poses.items()}


def sensor_reach(scenario: Scenario) -> float:
    """The longest reach of any sensor of the team, in metres."""
    reach = 0.0
    for r in scenario.robots:
        for role in r.roles:
            s = scenario.sensor_of(r, role)
            if s is not None:
                reach = max(reach, float(s.range if role == "scout" else s.radius))
    return reach


def regions_for(scenario: Scenario, deploy: Mapping | None) -> Regions | None:
    """The team file's listening regions (`zenoh.listen_radius_m`, `zenoh.region_m`), None when
    robots listen to the whole map (no radius: every shipped team)."""
    z = (deploy or {}).get("zenoh") or {}
    radius = z.get("listen_radius_m")
    if radius is None:
        return None
    radius = float(radius)
    side = float(z.get("region_m") or radius)
    if not (radius > 0 and side > 0 and math.isfinite(radius) and math.isfinite(side)):
        raise ValueError("zenoh.listen_radius_m and zenoh.region_m must be positive")
    hearing = radius + sensor_reach(scenario) + scenario.map.cell
    return Regions(scenario.map.extent, side, radius, hearing)


__all__ = ["Regions", "regions_for", "sensor_reach"]
