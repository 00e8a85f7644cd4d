"""Baselines that do not plan: a lawnmower sweep and a random walk. Each robot picks its next
primitive from its pose alone (deterministic given the seed), so they run on the same engine,
seeds and metrics as the planners."""

from __future__ import annotations

import math
import random

from miucb_world.kernel.geometry import MotionModel, Pose
from miucb_world.kernel.scenario import Scenario
from miucb_world.kernel.sensing import HOLD


class RandomWalk:
    """A uniformly random legal primitive each step."""

    def __init__(self, scenario: Scenario, robot: str, seed: int, motion: MotionModel):
        self.motion = motion
        self.rng = random.Random(f"random-walk:{seed}:{robot}")

    def action(self, pose: Pose, step: int) -> int:
        moves = self.motion.moves(pose)
        return moves[self.rng.randrange(len(moves))][0] if moves else HOLD


class Lawnmower:
    """Boustrophedon sweep of the robot's own vertical strip of the map (the width split evenly
    between the robots in team order), lanes one footprint apart (the task sensor's for a robot
    that confirms, the scout sensor's for a scout-only robot); at each step the legal primitive
    that brings the robot closest to its next waypoint. A waypoint it cannot get closer to (an
    obstacle in the way) is skipped."""

    def __init__(self, scenario: Scenario, robot: str, seed: int, motion: MotionModel):
        self.motion = motion
        ids = [r.id for r in scenario.robots]
        k, n = ids.index(robot), len(ids)
        spec = scenario.robot(robot)
        sensor = scenario.sensor_of(spec, "task" if spec.is_task else "scout")
        reach = sensor.range if sensor.kind == "scout" else sensor.radius
        w, h = scenario.map.extent
        x0, x1 = w * k / n, w * (k + 1) / n
        lane = max(2 * reach * 0.8, motion.step)
        margin = min(reach, h / 4)
        self.waypoints: list[Pose] = []
        x, up = x0 + min(reach, (x1 - x0) / 2), True
        while x < x1:
            ys = (margin, h - margin) if up else (h - margin, margin)
            self.waypoints += [(x, ys[0]), (x, ys[1])]
            x, up = x + lane, not up
        self.next = 0

    def action(self, pose: Pose, step: int) -> int:
        while self.next < len(self.waypoints):
            goal = self.waypoints[self.next]
            here = math.dist(pose, goal)
            if here <= self.motion.step / 2:
                self.next += 1
                continue
            best = min(self.motion.moves(pose), key=lambda m: math.dist(m[1], goal),
                       default=None)
            if best is not None and math.dist(best[1], goal) < here:
                return best[0]
            self.next += 1  # cannot get closer: skip it
        self.next = 0  # swept it all: start again
        moves = self.motion.moves(pose)
        return moves[0][0] if moves else HOLD


POLICIES = {"lawnmower": Lawnmower, "random": RandomWalk}
