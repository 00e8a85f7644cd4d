"""The research users' environment (docs/env.md): `MissionEnv`, a PettingZoo `ParallelEnv` over
any team file, stepping the same World and fusing with the same belief code as `miucb simulate`
(mission.py), and `MiUcb`, the team's own planner as a policy on it, fed as `simulate` feeds each
robot's AgentCore (miucb.py). Needs the `rl` extra (pettingzoo)."""

try:
    import pettingzoo  # noqa: F401
except ImportError as e:  # pragma: no cover - only without the extra
    raise ImportError("deploy.env needs pettingzoo: pip install 'miucb[rl]' (the 'rl' extra)"
                      ) from e

from .mission import MissionEnv, RobotView
from .miucb import MiUcb

__all__ = ["MiUcb", "MissionEnv", "RobotView"]
