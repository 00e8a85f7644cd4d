"""Perception and sensor failures (issue 4, item 2; the paper's demonstrations): confirmations not
reported to the team, a scout sensor that goes blind, obstacles unknown at the start and
discovered by sensing. In the world, the agent core, the protocol, `miucb simulate`, and a team
of real processes, which must agree with `miucb simulate` exactly."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys

import msgpack
import numpy as np
import pytest
import yaml

from deploy.experiment import scenario_hash
from deploy.simulate import lockstep, simulate
from miucb_agent.core import AgentCore
from miucb_agent.decmcts import PLANNER_VERSION
from miucb_agent.protocol import BeliefMsg, ReadingMsg, TeamContext, check_step_reply
from miucb_agent.shell import AgentShell
from miucb_world.kernel.bus import MemoryBus
from miucb_world.kernel.checks import decode_strict
from miucb_world.kernel.geometry import Footprints, GridMap, MotionModel, planning_map
from miucb_world.kernel.scenario import RuntimeSpec, ScenarioError, load_scenario
from miucb_world.kernel.sensing import HOLD
from miucb_world.kernel.wire import Keys, ProtocolError, StepReply, StepRequest, encode
from miucb_world.ledger import Ledger
from miucb_world.server import WorldServer
from miucb_world.world import World

from .conftest import TEAMS, small_scenario
from .procs import Team, write_team

NX = 20  # small_scenario's grid: 20 x 20 cells of 1 m, obstacle block [8, 12) x [8, 12)
EAST, NORTH_EAST, WEST = 0, 1, 4  # headings of 8


def cell(i: int, j: int) -> int:
    return j * NX + i


def scenario(**over):
    """small_scenario with a one-cell task sensor for green (it never sees an obstacle before
    running into it) and the given overrides."""
    sensors = {"lr": {"kind": "scout", "range": 6.0, "visibility": [[0, 0.9], [6, 0.4]],
                      "p_detect": 0.9, "p_false": 0.05},
               "cam": {"kind": "task", "radius": 1.5},
               "tiny": {"kind": "task", "radius": 0.5}}
    robots = [{"id": "red", "roles": ["scout", "task"], "start": [2.5, 2.5],
               "task_sensor": "cam"},
              {"id": "green", "roles": ["task"], "start": [5.5, 2.5], "task_sensor": "tiny"}]
    return small_scenario(**{"sensors": sensors, "robots": robots, **over})


def unknown(**over):
    """The same, with obstacles the robots do not know."""
    m = {"size": [20, 20], "cell": 1.0, "obstacles": [[8, 8, 12, 12]], "obstacles_known": False}
    return scenario(map=m, **over)


# ---- configuration ---------------------------------------------------------------------------


def test_new_fields_at_their_defaults_stay_out_of_the_hash():
    """`perception` and `map.obstacles_known` came after the first recorded results: at their
    defaults they do not enter the hash (the hash is the planner version and the scenario
    without them)."""
    paper = load_scenario(TEAMS / "paper-two-robots.yaml")
    data = paper.model_dump(mode="json")
    del data["perception"], data["map"]["obstacles_known"]
    text = json.dumps({"planner_version": PLANNER_VERSION, "scenario": data}, sort_keys=True,
                      separators=(",", ":"))
    assert scenario_hash(paper) == hashlib.sha256(text.encode()).hexdigest()[:16]
    # ... while a scenario that uses them hashes differently
    assert scenario_hash(paper.with_overrides(map={"obstacles_known": False})) != \
        scenario_hash(paper)
    blind = paper.with_overrides(perception={"blind": [{"robot": "red", "from_step": 1,
                                                         "to_step": 2}]})
    assert scenario_hash(blind) != scenario_hash(paper)


@pytest.mark.parametrize("perception, field, reason", [
    ({"blind": [{"robot": "blue", "from_step": 1, "to_step": 2}]}, "perception",
     "blind.0.robot: no robot 'blue'"),
    ({"blind": [{"robot": "green", "from_step": 1, "to_step": 2}]}, "perception",
     "robot 'green' has no scout role"),
    ({"blind": [{"robot": "red", "from_step": 5, "to_step": 2}]}, "perception.blind.0",
     "to_step must be >= from_step"),
    ({"unreported": {"probability": 1.5}}, "perception.unreported.probability",
     "less than or equal to 1"),
    ({"unreported": {"events": [{"cell": [20, 3]}]}}, "perception",
     "outside the 20x20 grid"),
    ({"unreported": {"robots": ["red", "bob"]}}, "perception", "no robot 'bob'"),
    ({"unreported": {"events": [{"robot": "red", "when": 3}]}},
     "perception.unreported.events.0.when", "Extra inputs"),
    ({"deaf": True}, "perception.deaf", "Extra inputs"),
])
def test_bad_perception_section_names_file_field_and_reason(tmp_path, perception, field,
                                                            reason):
    data = yaml.safe_load((TEAMS / "paper-two-robots.yaml").read_text())
    data["perception"] = perception
    path = tmp_path / "team.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ScenarioError) as e:
        load_scenario(path)
    msg = str(e.value)
    assert str(path) in msg and field in msg and reason in msg, msg


def test_obstacles_known_must_be_a_boolean(tmp_path):
    data = yaml.safe_load((TEAMS / "paper-two-robots.yaml").read_text())
    data["map"]["obstacles_known"] = "sometimes"
    path = tmp_path / "team.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ScenarioError, match=r"map\.obstacles_known"):
        load_scenario(path)


# ---- the world: lost confirmations -------------------------------------------------------------


def test_unreported_hit_is_neither_in_task_hits_nor_confirmed_and_another_robot_confirms_it():
    target = {"count": None, "cells": [[3, 2]]}  # next to red's start, out of green's reach
    plain = World(scenario(targets=target), 1)
    assert plain.start("red").new_confirmations == (cell(3, 2),)  # normally: confirmed at once
    sc = scenario(targets=target,
                  perception={"unreported": {"events": [{"robot": "red", "cell": [3, 2]}]}})
    w = World(sc, 1)
    res = w.start("red")
    obs = res.observation
    assert cell(3, 2) not in obs.task_hits and cell(3, 2) not in obs.task_cells  # red: no idea
    assert res.new_confirmations == () and not w.confirmed
    assert list(w.unreported) == [(cell(3, 2), "red", 0)]
    # the rest of red's look is exactly the plain one
    p = plain.sense("red", 0)
    assert np.array_equal(obs.scout_cells, p.scout_cells)
    assert np.array_equal(obs.scout_y, p.scout_y)
    assert np.array_equal(obs.task_cells, np.setdiff1d(p.task_cells, [cell(3, 2)]))
    # red's core does not believe it confirmed anything
    core = AgentCore(sc, "red", 1)
    core.observe(res)
    assert not core.belief.confirmed.any()
    # green walks west onto the target and confirms it
    w.start("green")
    res = w.step("green", 1, WEST)
    assert res.ok and res.new_confirmations == (cell(3, 2),)
    assert w.confirmed[cell(3, 2)].robot == "green" and w.all_confirmed
    # red's later looks are lost too (the event has no step window), but nothing is listed:
    # the target is confirmed already, so nothing is lost
    w.step("red", 2, HOLD)
    assert list(w.unreported) == [(cell(3, 2), "red", 0)]


def test_unreported_step_window_and_same_robot_later():
    sc = scenario(targets={"count": None, "cells": [[3, 2]]}, perception={
        "unreported": {"events": [{"cell": [3, 2], "from_step": 0, "to_step": 1}]}})
    w = World(sc, 1)
    assert w.start("red").new_confirmations == ()
    assert w.step("red", 1, HOLD).new_confirmations == ()
    assert w.step("red", 2, HOLD).new_confirmations == (cell(3, 2),)  # the window is over
    assert sorted(w.unreported) == [(cell(3, 2), "red", 0), (cell(3, 2), "red", 1)]


def test_unreported_probability_own_stream_and_order_free():
    cells = [[i, j] for i in range(1, 5) for j in range(1, 5) if (i, j) != (2, 2)]
    targets = {"count": None, "cells": cells}  # many targets around red's start
    plain = World(scenario(targets=targets), 3)
    base = plain.sense("red", 0)
    never = World(scenario(targets=targets, perception={"unreported": {"probability": 0.0}}),
                  3)
    o = never.sense("red", 0)
    assert np.array_equal(o.task_hits, base.task_hits)
    always = World(scenario(targets=targets, perception={"unreported": {"probability": 1.0}}),
                   3)
    o = always.sense("red", 0)
    assert len(base.task_hits) >= 4 and len(o.task_hits) == 0
    assert np.array_equal(o.scout_cells, base.scout_cells)  # the other draws do not move
    assert np.array_equal(o.scout_y, base.scout_y)
    only_green = World(scenario(targets=targets, perception={
        "unreported": {"probability": 1.0, "robots": ["green"]}}), 3)
    assert np.array_equal(only_green.sense("red", 0).task_hits, base.task_hits)
    half = scenario(targets=targets, perception={"unreported": {"probability": 0.5}})
    a, b = World(half, 3), World(half, 3)
    for r in ("red", "green"):  # opposite orders of asking: the same losses
        a.start(r)
    for r in ("green", "red"):
        b.start(r)
    assert a.unreported == b.unreported and a.confirmed.keys() == b.confirmed.keys()
    lost = {c for c, _, _ in a.unreported}
    assert 0 < len(lost) < len(base.task_hits)
    assert lost | set(a.confirmed) == set(base.task_hits.tolist())


# ---- the world: a blind scout ----------------------------------------------------------------


def test_blind_scout_sees_nothing_in_its_window_only():
    plain = World(scenario(), 2)
    w = World(scenario(perception={"blind": [{"robot": "red", "from_step": 2, "to_step": 3}]}),
              2)
    for t in range(6):
        a, b = plain.sense("red", t), w.sense("red", t)
        assert np.array_equal(a.task_cells, b.task_cells)  # the task sensor still works
        if 2 <= t <= 3:
            assert len(a.scout_cells) > 0 and len(b.scout_cells) == 0 and len(b.scout_y) == 0
        else:
            assert np.array_equal(a.scout_cells, b.scout_cells)
            assert np.array_equal(a.scout_y, b.scout_y)


# ---- the world: unknown obstacles ------------------------------------------------------------


def test_world_reports_seen_obstacles_and_what_a_refused_move_ran_into():
    robots = [{"id": "red", "roles": ["scout", "task"], "start": [5.5, 9.5],
               "task_sensor": "cam"},
              {"id": "green", "roles": ["task"], "start": [6.5, 9.5], "task_sensor": "tiny"}]
    w = World(unknown(robots=robots), 1)
    seen = set(w.start("red").observation.obstacle_cells.tolist())
    assert seen <= set(np.flatnonzero(w.grid.blocked_flat).tolist())  # true obstacles only
    assert {cell(8, 8), cell(8, 9), cell(8, 10)} <= seen  # the face turned to red
    assert cell(9, 9) not in seen and cell(11, 9) not in seen  # behind it
    assert len(w.start("green").observation.obstacle_cells) == 0  # a one-cell sensor
    res = w.step("green", 1, EAST)  # 2.5 m east from (6.5, 9.5) runs into cell (8, 9)
    assert not res.ok and res.reason == "primitive runs into an obstacle at cell (8, 9)"
    assert w.robots["green"].pose == (6.5, 9.5) and w.robots["green"].distance == 0
    assert res.observation.obstacle_cells.tolist() == [cell(8, 9)]
    assert w.bumps == {("green", 1): cell(8, 9)}
    assert w.discovered[cell(8, 9)].robot == "red"  # red saw it first, at step 0
    # obstacles known (the default): the same refusal, and nothing reported
    k = World(scenario(robots=robots), 1)
    assert len(k.start("red").observation.obstacle_cells) == 0
    res = k.step("green", 1, EAST)
    assert not res.ok and res.reason == "primitive leaves the map or crosses an obstacle"
    assert len(res.observation.obstacle_cells) == 0 and not k.bumps


def test_blind_scout_sees_no_obstacles():
    robots = [{"id": "red", "roles": ["scout", "task"], "start": [6.5, 6.5],
               "task_sensor": "cam"}]
    w = World(unknown(robots=robots, perception={"blind": [{"robot": "red", "from_step": 0,
                                                             "to_step": 0}]}), 1)
    assert len(w.start("red").observation.obstacle_cells) == 0
    assert len(w.step("red", 1, HOLD).observation.obstacle_cells) > 0


# ---- the agent core: learning the map --------------------------------------------------------


def test_agent_map_starts_free_learns_cells_and_shares_them_through_readings():
    robots = [{"id": "red", "roles": ["scout", "task"], "start": [6.5, 6.5],
               "task_sensor": "cam"},
              {"id": "green", "roles": ["task"], "start": [2.5, 2.5], "task_sensor": "tiny"}]
    sc = unknown(robots=robots)
    w = World(sc, 1)
    red, green = AgentCore(sc, "red", 1), AgentCore(sc, "green", 1)
    for core in (red, green):
        assert not core.grid.blocked_flat.any() and not core.belief.blocked.any()
    assert red.planner.motion.legal((6.5, 6.5), NORTH_EAST)  # it knows no better yet
    reading = red.observe(w.start("red"))
    red.refresh()
    seen = w.sense("red", 0).obstacle_cells
    assert len(seen) > 0 and set(red.known_obstacles.tolist()) == set(seen.tolist())
    assert red.planner.grid is red.grid and not red.planner.motion.legal((6.5, 6.5), NORTH_EAST)
    assert (red.belief.p[seen] == 0).all()
    # to green over the wire, as the shell does: encode, decode strictly, validate, fuse
    ctx = TeamContext(sc, planning_map(sc.map))
    m = decode_strict(ReadingMsg, encode(ReadingMsg.from_core(reading)))
    assert m.obstacle_cells == seen.tolist()
    m.validate(ctx)
    green.on_reading(m.to_core())
    green.refresh()
    assert np.array_equal(green.known_obstacles, red.known_obstacles)
    assert not green.planner.motion.legal((6.5, 6.5), NORTH_EAST)
    assert green.belief.same_as(red.belief)
    # a reading from before the field existed still decodes, with none
    old = {"v": 1, "robot": "red", "seq": 1, "pose": [6.5, 6.5], "scout_cells": [],
           "scout_y": [], "task_empty": [], "task_hits": []}
    assert decode_strict(ReadingMsg, msgpack.packb(old)).obstacle_cells == []


def test_refused_move_is_learnt_and_planning_goes_around():
    robots = [{"id": "green", "roles": ["task"], "start": [6.5, 9.5], "task_sensor": "tiny"}]
    sc = unknown(robots=robots, targets={"count": None, "cells": [[15, 15]]})
    w = World(sc, 1)
    core = AgentCore(sc, "green", 1)
    core.observe(w.start("green"))
    core.refresh()
    assert not core.known_obstacles.size
    res = w.step("green", 1, EAST)
    core.observe(res, EAST)
    core.refresh()
    assert core.pose == (6.5, 9.5) and core.distance == 0
    assert core.known_obstacles.tolist() == [cell(8, 9)]
    assert not core.planner.motion.legal(core.pose, EAST)
    core.think(100)
    assert core.decide() != EAST


def test_rebuilt_planner_caches_equal_fresh_ones():
    """The motion and footprint caches carried over a map change must be exactly what a fresh
    computation on the new map gives (the carry-over radius is safe)."""
    robots = [{"id": "red", "roles": ["scout", "task"], "start": [5.5, 6.5],
               "task_sensor": "cam"},
              {"id": "green", "roles": ["task"], "start": [2.5, 2.5], "task_sensor": "tiny"}]
    sc = unknown(robots=robots, planner={"horizon": 4, "iterations": 300, "rounds": 1})
    core = AgentCore(sc, "red", 1)
    core.think(400)  # fill the caches, from the empty map
    before = {id(f): len(f._cache) for f in core.planner._sensor_fps.values()}
    w = World(sc, 1)
    core.observe(w.start("red"))
    core.refresh()
    new = core.grid
    assert new.blocked_flat.sum() > 0
    kept = 0
    for f in core.planner._sensor_fps.values():
        fresh = Footprints(new, f.sensor)
        for c, (idx, p, lm) in f._cache.items():
            i2, p2, l2 = fresh.get(c)
            assert np.array_equal(idx, i2) and np.array_equal(p, p2) and np.array_equal(lm, l2)
        kept += len(f._cache)
    assert 0 < kept < sum(before.values())  # some carried over, some dropped
    for m in core.planner._motions.values():
        fresh = MotionModel(new, m.step, m.headings)
        assert m._moves and all(mv == fresh.moves(pose) for pose, mv in m._moves.items())


def test_with_obstacles_leaves_the_old_map_alone():
    g = GridMap(unknown().map, np.zeros((20, 20), dtype=bool))
    h = g.with_obstacles(np.array([cell(3, 4)]))
    assert not g.blocked_flat.any() and h.blocked_flat.nonzero()[0].tolist() == [cell(3, 4)]
    assert h.blocked[4, 3] and h.centres is g.centres


def test_belief_snapshot_carries_learnt_obstacles_to_a_restarted_robot():
    robots = [{"id": "red", "roles": ["scout", "task"], "start": [6.5, 6.5],
               "task_sensor": "cam"},
              {"id": "green", "roles": ["task"], "start": [2.5, 2.5], "task_sensor": "tiny"}]
    sc = unknown(robots=robots)
    w = World(sc, 1)
    red = AgentShell(sc, "red", 1, MemoryBus(), "m", RuntimeSpec())
    red.core.observe(w.start("red"))
    red.core.refresh()
    raw = red._on_belief(Keys("m").robot("red", "belief"), b"")
    green = AgentShell(sc, "green", 1, MemoryBus(), "m", RuntimeSpec())
    m = green._belief_reply(raw)
    assert m is not None and m.obstacles == red.core.known_obstacles.tolist() != []
    green.core.belief.adopt(m.n_pos, m.n_neg, m.confirmed, m.empty, m.seen, m.obstacles)
    green.core.refresh()
    assert np.array_equal(green.core.known_obstacles, red.core.known_obstacles)
    assert green.core.belief.same_as(red.core.belief)
    # obstacles known: a snapshot names none (they are on everyone's map from the start)
    k = AgentShell(scenario(), "red", 1, MemoryBus(), "m", RuntimeSpec())
    snap = msgpack.unpackb(k._on_belief(Keys("m").robot("red", "belief"), b""))
    assert snap["obstacles"] == []


# ---- the protocol ------------------------------------------------------------------------------


def reading(**over) -> dict:
    return {"v": 1, "robot": "red", "seq": 1, "pose": [6.5, 6.5], "scout_cells": [cell(5, 5)],
            "scout_y": [False], "task_empty": [], "task_hits": [],
            "obstacle_cells": [cell(8, 8), cell(9, 8)], **over}


@pytest.mark.parametrize("over, why", [
    ({"obstacle_cells": [cell(8, 8), cell(8, 8)]}, "twice"),
    ({"obstacle_cells": [-1]}, "outside the map"),
    ({"obstacle_cells": [NX * NX]}, "outside the map"),
    ({"obstacle_cells": [cell(19, 19)]}, "beyond the robot's reach"),
    ({"obstacle_cells": [cell(5, 5)]}, "both an obstacle and sensed free"),
    ({"obstacle_cells": [1.5]}, "obstacle_cells"),
])
def test_reading_obstacle_cells_are_validated(over, why):
    robots = [{"id": "red", "roles": ["scout", "task"], "start": [6.5, 6.5],
               "task_sensor": "cam"},
              {"id": "green", "roles": ["task"], "start": [2.5, 2.5], "task_sensor": "tiny"}]
    sc = unknown(robots=robots)
    ctx = TeamContext(sc, planning_map(sc.map))
    decode_strict(ReadingMsg, msgpack.packb(reading())).validate(ctx)  # the good one passes
    with pytest.raises(ProtocolError, match=why):
        decode_strict(ReadingMsg, msgpack.packb(reading(**over))).validate(ctx)


def test_obstacle_cells_refused_where_obstacles_are_known():
    sc = scenario()
    ctx = TeamContext(sc, GridMap(sc.map))
    r = reading(pose=[2.5, 2.5], scout_cells=[], scout_y=[], obstacle_cells=[cell(4, 4)])
    with pytest.raises(ProtocolError, match="obstacles are known"):
        decode_strict(ReadingMsg, msgpack.packb(r)).validate(ctx)
    b = {"v": 1, "robot": "green", "step": 1, "n": NX * NX, "n_pos": [0] * NX * NX,
         "n_neg": [0] * NX * NX, "confirmed": [], "empty": [], "seen": [],
         "obstacles": [cell(4, 4)]}
    with pytest.raises(ProtocolError, match="obstacles are known"):
        decode_strict(BeliefMsg, msgpack.packb(b)).validate(ctx)
    reply = StepReply(robot="red", step=1, ok=True, pose=(2.5, 2.5), distance=0.0,
                      open_step=1, obstacle_cells=[cell(4, 4)])
    with pytest.raises(ProtocolError, match="obstacles are known"):
        check_step_reply(reply, ctx, "red", 1)


# ---- the world server: resuming from the ledger ----------------------------------------------


def test_resumed_world_rederives_losses_discoveries_and_refusals(tmp_path):
    robots = [{"id": "red", "roles": ["scout", "task"], "start": [6.5, 6.5],
               "task_sensor": "cam"},
              {"id": "green", "roles": ["task"], "start": [6.5, 9.5], "task_sensor": "tiny"}]
    sc = unknown(robots=robots, targets={"count": None, "cells": [[7, 7], [15, 15]]},
                 mission={"steps": 6},
                 perception={"unreported": {"events": [{"robot": "red", "cell": [7, 7]}]},
                             "blind": [{"robot": "red", "from_step": 1, "to_step": 1}]})
    keys = Keys("m")
    ledger = Ledger(tmp_path / "ledger.sqlite", fresh=True)
    srv = WorldServer(sc, 1, MemoryBus(), "m", RuntimeSpec(), ledger)
    srv.state = "running"
    plan = {0: {"red": HOLD, "green": HOLD}, 1: {"red": HOLD, "green": EAST},
            2: {"red": NORTH_EAST, "green": WEST}}
    replies = {}
    for t, acts in plan.items():
        for r, a in acts.items():
            replies[r] = srv.on_step(keys.step(r), encode(StepRequest(robot=r, step=t,
                                                                      action=a)))
        if t < 2:
            with srv.lock:
                srv._close_step()
    w = srv.world
    assert w.unreported and w.discovered
    assert w.bumps == {("green", 1): cell(8, 9), ("red", 2): cell(8, 8)}
    again = WorldServer(sc, 1, MemoryBus(), "m", RuntimeSpec(), ledger, resume=True)
    v = again.world
    assert v.unreported == w.unreported and v.discovered == w.discovered and v.bumps == w.bumps
    assert {r: again.replies[r][1] for r in robots_ids(sc)} == replies  # the very replies
    ledger.close()


def robots_ids(sc) -> list[str]:
    return [r.id for r in sc.robots]


# ---- missions: simulate, the CLI and the demo team -----------------------------------------


@pytest.mark.slow
def test_features_off_change_nothing():
    """Perception configured so that it never triggers, and unknown obstacles on a map with
    none: the same mission as the plain scenario, action for action."""
    plain = simulate(small_scenario(), 4)
    js = plain.to_json()
    assert "unreported" not in js and "obstacles" not in js  # the results format is unchanged
    inert = small_scenario(perception={
        "unreported": {"probability": 0.0, "robots": ["red"],
                       "events": [{"robot": "red", "cell": [0, 19]}]},  # no target there
        "blind": [{"robot": "red", "from_step": 50, "to_step": 60}]})  # after the mission
    res = simulate(inert, 4)
    assert res.history == plain.history and res.confirmations == plain.confirmations
    assert res.unreported == []
    free = small_scenario(map={"size": [20, 20], "cell": 1.0, "obstacles": [],
                               "obstacles_known": False})
    free_plain = simulate(small_scenario(map={"size": [20, 20], "cell": 1.0, "obstacles": []}),
                          4)
    res = simulate(free, 4)
    assert res.history == free_plain.history and res.obstacles == {
        "cells": 0, "discovered": [], "refused": []}


@pytest.mark.slow
def test_simulate_with_every_failure_is_deterministic():
    sc = unknown(perception={"unreported": {"probability": 0.5},
                             "blind": [{"robot": "red", "from_step": 1, "to_step": 3}]},
                 mission={"steps": 10})
    a, b = simulate(sc, 5), simulate(sc, 5)
    assert a.to_json() | {"wall_seconds": 0} == b.to_json() | {"wall_seconds": 0}
    assert a.obstacles["discovered"]


def loses_a_look(sc, seed: int, within: int) -> bool:
    """A look goes unreported in the first `within` steps of the mission (the lockstep mission
    `simulate` runs, stopped there: what it does up to that step is the full mission's). A scan
    of seeds pays a few steps for a seed that would lose nothing, not its whole mission."""
    for rec, world, _ in lockstep(sc, seed):
        if world.unreported:
            return True
        if rec is not None and rec.step >= within:
            return False
    return False


@pytest.mark.processes
def test_demo_team_completes_and_reports_the_failures(tmp_path):
    sc = load_scenario(TEAMS / "demo-perception.yaml")
    assert not sc.map.obstacles_known and sc.perception.blind
    assert sc.perception.unreported.probability > 0 and sc.perception.unreported.events
    # the first seed on which a look goes unreported (which one depends on the planner's every
    # choice: found in process, not pinned); the command must then tell it as it happened
    seed = next(s for s in range(1, 20) if loses_a_look(sc, s, within=10))
    js = tmp_path / "demo.json"
    p = subprocess.run([sys.executable, "-m", "deploy.cli", "simulate", "demo-perception.yaml",
                        "--seed", str(seed), "--json", str(js)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    out, data = p.stdout, json.loads(js.read_text())  # (the command is `simulate`'s: one run)
    n = len(data["unreported"])
    assert any(u["step"] <= 10 for u in data["unreported"]), data["unreported"]  # as found
    assert f"unreported confirmations {n}" in out and "obstacles discovered" in out, out
    assert data["completed"] and data["obstacles"]["discovered"]
    # a lost look leaves the target open: if it is confirmed at all, it is later or by another
    credit = {c["cell"]: c for c in data["confirmations"]}
    assert all(credit[u["cell"]]["step"] > u["step"] or credit[u["cell"]]["robot"] != u["robot"]
               for u in data["unreported"] if u["cell"] in credit)


# ---- over real processes -----------------------------------------------------------------------

# Red is blind for steps 3-5 and its looks at the target in cell (1, 2) are never reported;
# green confirms it later. Obstacles are unknown, so the processes also exchange learnt cells.
# The target lies within red's task radius of its start, out of green's: red's first look
# (step 0) is lost on most seeds, so the scan below stops early (a target red had to come
# upon took a dozen in-process missions to find a seed).
REPORTS_LOST = dict(
    targets={"count": None, "cells": [[1, 2], [4, 11]]},
    mission={"steps": 25}, planner={"iterations": 120, "rounds": 2},
    map={"obstacles_known": False},
    perception={"unreported": {"events": [{"robot": "red", "cell": [1, 2]}]},
                "blind": [{"robot": "red", "from_step": 3, "to_step": 5}]})


@pytest.mark.processes
def test_unreported_confirmation_is_reconfirmed_by_another_robot_over_processes(tmp_path):
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", **REPORTS_LOST)
    sc = load_scenario(team)
    lost = cell(1, 2)  # the paper map is 20 x 20 cells too

    def reconfirmed(r: dict) -> bool:
        """Red's look at the target went unreported and green confirmed it later."""
        red = [u for u in r["unreported"] if u["robot"] == "red" and u["cell"] == lost]
        credit = {c["cell"]: c for c in r["confirmations"]}
        return bool(red) and lost in credit and credit[lost]["robot"] == "green" \
            and credit[lost]["step"] > red[0]["step"] and r["confirmed"] == 2 and r["completed"]

    # the first seed where that happens in process (which one depends on the planner's
    # every choice: found, not pinned); the processes must then do exactly the same
    runs = ((s, json.loads(json.dumps(simulate(sc, s).to_json()))) for s in range(1, 80))
    seed, sim = next((s, r) for s, r in runs if reconfirmed(r))
    with Team(team, tmp_path, seed, [r.id for r in sc.robots]) as t:
        t.start_world()
        for r in t.robots:
            t.start_agent(r)
        codes = t.wait_all(timeout=120)
        logs = {n: t.log(n) for n in t.procs}
    assert all(c == 0 for c in codes.values()), (codes, logs)
    res = json.loads(t.results.read_text())
    # the scripted loss happened: red saw the target and nobody was told
    red_lost = [u for u in res["unreported"] if u["robot"] == "red" and u["cell"] == lost]
    assert red_lost, res["unreported"]
    # ... and green confirmed it later; the mission ended with every target confirmed
    credit = {c["cell"]: c for c in res["confirmations"]}
    assert credit[lost]["robot"] == "green" and credit[lost]["step"] > red_lost[0]["step"]
    assert res["confirmed"] == res["targets"] == 2 and res["completed"]
    # exactly what the in-process runner does with the same seed
    for k in ("history", "confirmations", "unreported", "obstacles", "steps", "distance"):
        assert res[k] == sim[k], k
    assert res["obstacles"]["discovered"]
    assert "Traceback" not in "".join(logs.values())
