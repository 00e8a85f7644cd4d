"""`MiUcb`: the team's own planner as a policy on `MissionEnv`, to score a learnt policy against
on the same seeds. One AgentCore per robot (`deploy.simulate.team_cores`), fed the world's
replies from the env (`env.replies`) and planning with `deploy.simulate.plan_step`: the calls
`miucb simulate` makes, in its order, so the env stepped with these actions is `simulate`'s
mission (a test checks the results are equal)."""

from __future__ import annotations

from collections.abc import Mapping

from deploy.simulate import Listening, fuse, lossy_stream, plan_step, split_budget, team_cores
from miucb_world.results import Terms

from .mission import MissionEnv


class MiUcb:
    """Call it with each step's (observations, infos), the reset's first: it returns every
    robot's action (it reads the world's replies from `env.replies`). At a reset (step 0) it
    builds fresh cores for the env's seed (`env.mission_seed`) and objective
    (`mission.objective`: MI-UCB in the paper teams; the baselines `lawnmower` and `random`
    are policies of the core too). `terms` holds, per step, the chosen plans' MI and delta x
    CGF parts: `env.mission_result(terms=policy.terms)`. `drop`: the probability that a plan
    message is lost on its way to each teammate, as `simulate(drop=...)`; `planner`: one
    planner class for every robot."""

    def __init__(self, env: MissionEnv, drop: float = 0.0, planner: type | None = None):
        self.env = env
        self.drop = drop
        self.planner = planner
        self.cores: dict = {}
        self.terms: list[dict[str, Terms]] = []
        self.last: dict[str, int] | None = None
        self.listening: Listening | None = None  # the cores' own, with a listening radius

    def __call__(self, observations: Mapping, infos: Mapping[str, dict]) -> dict[str, int]:
        env = self.env
        replies = env.replies  # the world's replies of this reset or step
        if env.step_number == 0:
            sc = env.scenario
            self.cores = team_cores(sc, env.mission_seed, self.planner)
            self.budget = split_budget(sc.planner.iterations, sc.planner.rounds)
            self.lossy = lossy_stream(env.mission_seed)
            self.terms = []
            self.listening = None if env.regions is None else Listening(env.regions,
                                                                        list(self.cores))
            fuse(self.cores, replies, None, self.listening)
        else:
            fuse(self.cores, replies, self.last, self.listening)
        actions, terms = plan_step(self.cores, self.budget, self.drop, self.lossy,
                                   self.listening)
        self.last = actions
        self.terms.append(terms)
        return {r: env.from_world(a) for r, a in actions.items()}
