"""The synthetic teams the benches plan on beside the shipped ones: square maps with a few
buildings, of any size, team and horizon (the speed table's scale rows and a quality row)."""

from __future__ import annotations

import numpy as np

from deploy.teamfile import shipped_team
from miucb_world.kernel.scenario import Scenario, load_scenario


def scaling_scenario(size: int, robots: int, horizon: int) -> Scenario:
    """A synthetic square map with a few buildings; half the robots scout-and-task."""
    base = load_scenario(shipped_team("paper-two-robots"))
    rng = np.random.default_rng(size * 100 + robots)
    obstacles = []
    for _ in range(size * size // 400):
        x, y = rng.integers(0, size - 6, 2)
        w, h = rng.integers(2, 6, 2)
        obstacles.append([int(x), int(y), int(x + w), int(y + h)])
    spacing = size / (robots + 1)
    team = []
    for k in range(robots):
        x = spacing * (k + 1)
        team.append({"id": f"r{k}", "roles": ["scout", "task"] if k % 2 == 0 else ["task"],
                     "start": [x, 1.5], "step": 2.5})
    data = base.model_dump()
    data.update(name=f"scale-{size}-{robots}-{horizon}",
                map={"size": [size, size], "cell": 1.0, "obstacles": []},
                robots=team, targets={"count": max(3, size // 10)})
    data["planner"] = {**data["planner"], "horizon": horizon}
    sc = Scenario.model_validate(data)
    # keep obstacles off the start row so every start is free
    obstacles = [o for o in obstacles if o[1] > 3]
    data["map"]["obstacles"] = obstacles
    return Scenario.model_validate(data) if obstacles else sc
