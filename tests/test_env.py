"""The PettingZoo environment (deploy/env, docs/env.md): the API, the spaces, the same mission as
`miucb simulate` when MI-UCB chooses, rewards, seeding and bad input."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pettingzoo")

from pettingzoo.test import parallel_api_test, parallel_seed_test  # noqa: E402

from deploy.env import MissionEnv, MiUcb  # noqa: E402
from deploy.simulate import simulate  # noqa: E402
from miucb_world.world import World  # noqa: E402

from .conftest import TEAMS, small_scenario  # noqa: E402


def run(env: MissionEnv, policy, seed: int):
    """One episode; every step's observations checked against the spaces."""
    obs, infos = env.reset(seed=seed)
    rewards = dict.fromkeys(env.possible_agents, 0.0)
    last = None
    while env.agents:
        for r in env.agents:
            assert env.observation_space(r).contains(obs[r]), r
        obs, rew, term, trunc, infos = env.step(policy(obs, infos))
        for r, x in rew.items():
            rewards[r] += x
        last = term, trunc, infos
    return rewards, last


def random_policy(env: MissionEnv):
    return lambda obs, infos: {r: int(env.action_space(r).sample(mask=infos[r]["action_mask"]))
                               for r in env.agents}


@pytest.mark.parametrize("team", ["paper-two-robots-faithful", "demo-perception"])
def test_the_parallel_api_test_passes(team, capsys):
    env = MissionEnv(team)
    parallel_api_test(env, num_cycles=200)
    assert "Passed Parallel API test" in capsys.readouterr().out


def test_the_parallel_seed_test_passes():
    """Two envs reset with one seed give the same observations, rewards and infos, and their
    seeded action spaces the same actions."""
    parallel_seed_test(lambda: MissionEnv("paper-two-robots-faithful"), num_cycles=50)


def test_a_one_robot_team_has_no_teammates(capsys):
    one = small_scenario(robots=[{"id": "red", "roles": ["scout", "task"], "start": [2.5, 2.5]}])
    env = MissionEnv(one)
    parallel_api_test(env, num_cycles=50)
    obs, _ = env.reset(seed=3)
    assert obs["red"]["teammates"].shape == (0, 2)
    assert env.observation_space("red").contains(obs["red"])


def test_the_spaces():
    env = MissionEnv(TEAMS / "paper-two-robots-faithful.yaml")  # a path works as a name does
    assert env.possible_agents == ["red", "green"]
    sp = env.observation_space("red")
    assert sp["belief"].shape == (15, 15) and sp["belief"].dtype == np.float32
    assert sp["pose"].shape == (2,) and list(sp["pose"].high) == [30.0, 30.0]
    assert sp["teammates"].shape == (1, 2) and sp["step"].n == 17
    assert env.action_space("green").n == 9 and env.hold == 8  # 8 headings, then HOLD
    obs, infos = env.reset(seed=1)
    assert list(obs["green"]["teammates"][0]) == list(obs["red"]["pose"])
    assert infos["red"]["step"] == 0 and infos["red"]["action_mask"][env.hold] == 1


def same_beliefs(env: MissionEnv, policy: MiUcb):
    """The env's observation of each robot's belief is its AgentCore's, cell for cell."""
    g = env.grid
    for r, core in policy.cores.items():
        assert np.array_equal(env.views[r].belief.p.reshape(g.ny, g.nx).astype(np.float32),
                              core.belief.p.reshape(g.ny, g.nx).astype(np.float32))
        assert env.views[r].belief.same_as(core.belief)
        assert env.views[r].poses[r] == core.pose


@pytest.mark.slow
@pytest.mark.parametrize("team", ["paper-two-robots-faithful", "demo-perception"])
def test_mi_ucb_on_the_env_is_simulate(team):
    """MI-UCB's own actions (each robot's AgentCore, fed as simulate feeds it) through the env
    give simulate's mission: the same metrics and history, plan terms included."""
    env = MissionEnv(team)
    policy = MiUcb(env)
    obs, infos = env.reset(seed=1)
    rewards = 0.0
    while env.agents:
        actions = policy(obs, infos)
        same_beliefs(env, policy)
        obs, rew, term, trunc, infos = env.step(actions)
        rewards += rew["red"]
    got = env.mission_result(terms=policy.terms)
    want = simulate(env.scenario, 1)
    assert got.metrics() == want.metrics()
    assert got.to_json() == want.to_json()  # history too: actions, poses, credits, terms
    assert got.completed and rewards == got.confirmed


@pytest.mark.slow
def test_with_a_listening_radius_the_env_is_simulates_mission_too(tmp_path):
    """A team file whose robots listen within 8 m: each robot's belief holds only the
    readings due to it, MI-UCB's cores hear only their neighbours' plans, and the episode is
    `simulate`'s mission with that radius (which is not the mission without it)."""
    import yaml

    from miucb_world.kernel.scenario import parse_scenario

    from .test_listening import _team

    data = _team(steps=5, iterations=100)
    team = tmp_path / "team.yaml"
    team.write_text(yaml.safe_dump(data))
    env = MissionEnv(team)
    policy = MiUcb(env)
    obs, infos = env.reset(seed=1)
    while env.agents:
        actions = policy(obs, infos)
        same_beliefs(env, policy)
        obs, *_, infos = env.step(actions)
    got = env.mission_result(terms=policy.terms).to_json()
    scenario = parse_scenario(data)
    assert got == simulate(scenario, 1, zenoh=data["zenoh"]).to_json()
    assert got["history"] != simulate(scenario, 1).to_json()["history"]
    far = [r for r in env.possible_agents if r != "r1"]
    assert any(not env.views["r1"].belief.same_as(env.views[r].belief) for r in far)


def test_a_random_policy_runs_to_the_end_and_its_rewards_count_the_confirmations():
    env = MissionEnv("paper-two-robots-faithful")
    for seed in (1, 2, 3):
        rewards, (term, trunc, infos) = run(env, random_policy(env), seed)
        res = env.mission_result()
        at_start = sum(1 for c in res.confirmations if c["step"] == 0)
        assert at_start == 0  # random targets never lie in a start footprint
        assert rewards == dict.fromkeys(env.possible_agents, float(res.confirmed))  # team-shared
        assert res.completed and env.agents == [] and res.steps == env.step_number
        if res.confirmed == len(res.targets):
            assert all(term.values()) and not any(trunc.values())
        else:
            assert res.steps == env.steps and all(trunc.values()) and not any(term.values())
        credited = sum(len(i["credited"]) for i in infos.values())
        assert credited <= res.confirmed


def test_credit_goes_to_the_confirming_robot_and_the_episode_terminates():
    """One target next to green: green's step confirms it, every robot is rewarded 1, the
    mission ends (all confirmed): terminated, not truncated."""
    sc = small_scenario(targets={"count": None, "cells": [[7, 2]]}, mission={"steps": 30})
    env = MissionEnv(sc)
    obs, infos = env.reset(seed=1)
    east = 0  # heading 0 is +x: green moves 2.5 m from (5.5, 2.5) to (8.0, 2.5)
    obs, rew, term, trunc, infos = env.step({"red": env.hold, "green": east})
    assert infos["green"]["credited"] == [2 * 20 + 7] and infos["red"]["credited"] == []
    assert rew == {"red": 1.0, "green": 1.0}
    assert all(term.values()) and not any(trunc.values()) and env.agents == []
    assert list(obs["green"]["pose"]) == [8.0, 2.5] == list(obs["red"]["teammates"][0])


def test_an_illegal_move_is_refused_as_the_world_refuses_it():
    """Off the map: the robot stays, travels nothing, still senses; infos say why."""
    sc = small_scenario(robots=[{"id": "red", "roles": ["scout", "task"], "start": [0.5, 0.5]},
                                {"id": "green", "roles": ["task"], "start": [5.5, 2.5]}])
    env = MissionEnv(sc)
    _, infos = env.reset(seed=1)
    west = env.headings // 2  # heading K/2 is -x: off the map from x = 0.5
    assert infos["red"]["action_mask"][west] == 0
    obs, _, _, _, infos = env.step({"red": west, "green": env.hold})
    assert not infos["red"]["ok"] and "leaves the map" in infos["red"]["reason"]
    assert list(obs["red"]["pose"]) == [0.5, 0.5]
    assert env.mission_result().distance == {"red": 0.0, "green": 0.0}
    assert infos["green"]["ok"] and obs["red"]["step"] == 1


def test_reset_seeds_the_world_of_simulate():
    env = MissionEnv("paper-two-robots")
    env.reset(seed=7)
    assert np.array_equal(env.world.targets, World(env.scenario, 7).targets)
    env.reset()
    assert env.mission_seed == 8  # unseeded: the next seed
    assert np.array_equal(env.world.targets, World(env.scenario, 8).targets)
    first = MissionEnv("paper-two-robots", seed=5)
    first.reset()
    assert first.mission_seed == 5
    # the action spaces are seeded with the world: a random policy is repeatable
    runs = []
    for _ in range(2):
        run(env, random_policy(env), 4)
        runs.append(env.mission_result().to_json())
    assert runs[0] == runs[1]
    moves = {a for h in runs[0]["history"] for a in h["actions"].values()}
    assert len(moves) > 3  # and it is random: many headings


def test_bad_input_gives_a_clear_error():
    env = MissionEnv("paper-two-robots-faithful")
    with pytest.raises(RuntimeError, match="reset"):
        env.step({"red": 0, "green": 0})
    env.reset(seed=1)
    with pytest.raises(ValueError, match=r"unknown robot\(s\) \['blue'\].*\['red', 'green'\]"):
        env.step({"red": 0, "green": 0, "blue": 0})
    with pytest.raises(ValueError, match=r"action 9 for red is not in Discrete\(9\): 0..7 are "
                                         r"the headings, 8 is HOLD"):
        env.step({"red": 9, "green": 0})
    for bad in (-1, 1.5, True, "0"):
        with pytest.raises(ValueError, match="for green is not in Discrete"):
            env.step({"red": 0, "green": bad})
    with pytest.raises(ValueError, match=r"no action for \['green'\]"):
        env.step({"red": 0})
    with pytest.raises(TypeError, match="a dict robot -> action"):
        env.step([0, 0])
    with pytest.raises(ValueError, match="unknown robot 'blue'"):
        env.observation_space("blue")
    with pytest.raises(ValueError, match="unknown robot 'blue'"):
        env.action_space("blue")
    assert env.step_number == 0  # nothing above moved the mission
    env.step({"red": np.int64(8), "green": np.array(8)})  # numpy integers are actions too
    with pytest.raises(ValueError, match="no-such-team: no such file, nor a shipped team"):
        MissionEnv("no-such-team")
    while env.agents:
        env.step(dict.fromkeys(env.agents, env.hold))
    with pytest.raises(RuntimeError, match="the mission is over"):
        env.step({"red": 0, "green": 0})


def _blocks(text: str) -> list[tuple[str, str]]:
    """The fenced blocks of a page, as (language, text)."""
    out, lang, lines = [], None, []
    for line in text.splitlines(keepends=True):
        if line.startswith("```"):
            if lang is None:
                lang, lines = line[3:].strip(), []
            else:
                out.append((lang, "".join(lines)))
                lang = None
        elif lang is not None:
            lines.append(line)
    return out


@pytest.mark.slow
def test_the_docs_example_prints_what_the_docs_say(capsys):
    """docs/env.md's example (at most 15 lines) runs and prints the output pasted beside it."""
    from .conftest import ROOT

    text = (ROOT / "docs" / "env.md").read_text()
    example = next(b for lang, b in _blocks(text) if lang == "python")
    pasted = next(b for lang, b in _blocks(text) if lang == "" and b.startswith("random "))
    assert len(example.strip().splitlines()) <= 15
    exec(compile(example, "docs/env.md", "exec"), {})
    assert capsys.readouterr().out == pasted


_BLOCK_PETTINGZOO = """
import sys

class NoPettingZoo:
    def find_spec(self, name, path=None, target=None):
        if name == "pettingzoo" or name.startswith("pettingzoo."):
            raise ImportError("pettingzoo is blocked in this test")
        return None

sys.meta_path.insert(0, NoPettingZoo())
import deploy.simulate  # the rest of miucb does not need it
try:
    import deploy.env
except ImportError as e:
    print(e)
"""


@pytest.mark.processes
def test_without_the_extra_the_import_error_names_it():
    import subprocess
    import sys

    from .conftest import ROOT

    r = subprocess.run([sys.executable, "-c", _BLOCK_PETTINGZOO], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == ("deploy.env needs pettingzoo: pip install 'miucb[rl]' "
                                "(the 'rl' extra)")


def test_a_target_in_a_start_look_is_credited_at_reset_and_rewarded_at_no_step():
    sc = small_scenario(targets={"count": None, "cells": [[2, 3], [15, 15]]})
    env = MissionEnv(sc)
    _, infos = env.reset(seed=1)
    assert infos["red"]["credited"] == [3 * 20 + 2] and infos["red"]["team_confirmed"] == 1
    rewards, _ = run(env, random_policy(env), 1)
    res = env.mission_result()
    assert rewards["red"] == res.confirmed - 1
