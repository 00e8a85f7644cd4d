"""What a robot's sensors return, as every process sees it: the world produces these, the
robots' cores consume them, and a `StepReply` on the wire converts back into them. Kept apart
from the ground truth (`miucb_world.world`) so that a robot can know the types without the truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .geometry import Pose
from .wire import StepReply

HOLD = -1  # the "stay where you are" action, used when no primitive is legal

NO_CELLS = np.zeros(0, dtype=np.int64)


@dataclass(frozen=True)
class Observation:
    """What one robot's sensors returned at one step."""

    robot: str
    step: int
    pose: Pose
    scout_cells: np.ndarray  # int64 cells the scout sensor saw
    scout_y: np.ndarray  # bool measurement per seen cell
    task_cells: np.ndarray  # int64 cells the task sensor saw
    task_hits: np.ndarray  # int64 subset of task_cells holding a target (confirmed)
    # obstacle cells sensed (only when the robots do not know the map's obstacles): those the
    # sensors see from here, and the one a refused move ran into
    obstacle_cells: np.ndarray = field(default_factory=lambda: NO_CELLS)


@dataclass(frozen=True)
class StepResult:
    ok: bool
    reason: str
    observation: Observation
    new_confirmations: tuple[int, ...]  # targets this robot confirmed first, this step


def reply_to_result(reply: StepReply) -> StepResult:
    """The agent side: a StepReply back into the core's StepResult."""
    i64 = np.int64
    obs = Observation(reply.robot, reply.step, tuple(reply.pose),
                      np.array(reply.scout_cells, dtype=i64), np.array(reply.scout_y, dtype=bool),
                      np.array(reply.task_cells, dtype=i64), np.array(reply.task_hits, dtype=i64),
                      np.array(reply.obstacle_cells, dtype=i64))
    return StepResult(reply.ok, reply.reason, obs, tuple(reply.new_confirmations))
