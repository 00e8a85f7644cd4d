"""The world's lockstep clock: announcements in full, heartbeats small, the full clock asked
for by a robot that missed its announcement (in process, on the memory bus)."""

from __future__ import annotations

import msgpack

from miucb_agent.protocol import TeamContext
from miucb_agent.world_link import WorldLink
from miucb_world.kernel.bus import MemoryBus, MemoryHub
from miucb_world.kernel.checks import decode_strict
from miucb_world.kernel.regions import regions_for
from miucb_world.kernel.scenario import RuntimeSpec
from miucb_world.kernel.wire import Clock, Keys, encode
from miucb_world.server import WorldServer

from .conftest import small_scenario

MISSION = "clock"


def _world(hub: MemoryHub) -> tuple[WorldServer, list[Clock]]:
    """A lockstep world with a listening radius, both robots joined and step 0 done; and the
    clocks it publishes from then on."""
    sc = small_scenario()
    srv = WorldServer(sc, 1, MemoryBus(hub), MISSION, RuntimeSpec(),
                      regions=regions_for(sc, {"zenoh": {"listen_radius_m": 4.0}}))
    srv.bus.serve(srv.keys.clock, srv.on_clock_query)
    heard: list[Clock] = []
    MemoryBus(hub).subscribe(srv.keys.clock, lambda k, p, a: heard.append(decode_strict(Clock, p)))
    robots = [r.id for r in sc.robots]
    with srv.lock:
        for r in robots:
            srv._presence("join", r)
        srv.state, srv.heard = "running", set(robots)
    for r in robots:
        assert srv.on_step(srv.keys.step(r), msgpack.packb(
            {"v": 1, "robot": r, "step": 0, "action": -1})) is not None
    with srv.lock:
        srv._close_step()
    return srv, heard


def test_heartbeats_of_a_running_lockstep_step_are_small_and_the_full_clock_is_asked_for():
    hub = MemoryHub()
    srv, heard = _world(hub)
    for _ in range(12):  # the announcement of step 1, then heartbeats
        srv.publish_clock()
    announcement, beats = heard[0], heard[1:]
    assert announcement.step == 1 and announcement.state == "running"
    assert set(announcement.poses) == set(announcement.regions) == {"red", "green"}
    assert beats and all(not b.poses and not b.regions and not b.acted and b.step == 1
                         for b in beats)  # no heartbeat repeats the team's poses
    asked = decode_strict(Clock, MemoryBus(hub).query(Keys(MISSION).clock, b""))
    assert asked.model_dump() == announcement.model_dump()
    assert MemoryBus(hub).query(Keys(MISSION).clock, b"x") is None  # a clock request is empty


def test_a_robot_that_missed_the_announcement_fetches_the_full_clock():
    hub = MemoryHub()
    srv, heard = _world(hub)
    srv.publish_clock()  # step 1's announcement: this robot's inbox lost it
    srv.publish_clock()  # a heartbeat, which it hears
    sc, rejected = srv.scenario, []
    link = WorldLink(MemoryBus(hub), srv.keys, "red", TeamContext(sc, srv.world.grid),
                     RuntimeSpec(), srv.config, rejected.append)
    link.on_clock(encode(heard[1]))
    assert link.full is not None and not link.full.regions  # only the heartbeat came
    link.fetch_full()
    assert link.full.regions == heard[0].regions and link.full.step == 1
    assert link.clock.model_dump() == heard[0].model_dump() and not rejected
    # an answer older than the clock held does not take its place
    with srv.lock:
        srv.step, srv.state = 1, "done"
    srv.publish_clock()
    link.on_clock(encode(heard[-1]))
    with srv.lock:
        srv.state = "running"
    link.fetch_full()
    assert link.clock.state == "done"


def test_the_world_serves_where_the_team_stood_and_rebuilds_it_from_its_ledger(tmp_path):
    """`world/where` answers the regions every clock announced, as runs (region "" for a step
    a robot did not act in: green sits out step 3); a world resumed from its ledger answers
    the same."""
    from miucb_world.kernel.wire import Where
    from miucb_world.ledger import Ledger

    hub = MemoryHub()
    sc = small_scenario()
    regions = regions_for(sc, {"zenoh": {"listen_radius_m": 4.0}})
    ledger = Ledger(tmp_path / "ledger.db")
    srv = WorldServer(sc, 1, MemoryBus(hub), MISSION, RuntimeSpec(), ledger=ledger,
                      regions=regions)
    srv.bus.serve(srv.keys.where, srv.on_where_query)
    robots = [r.id for r in sc.robots]
    with srv.lock:
        for r in robots:
            srv._presence("join", r)
        srv.state, srv.heard = "running", set(robots)
    announced = []
    for t in range(5):
        for r in robots:  # step 0 is the start look; then every robot heads east
            if (t, r) == (3, "green"):
                continue
            assert srv.on_step(srv.keys.step(r), msgpack.packb(
                {"v": 1, "robot": r, "step": t, "action": -1 if t == 0 else 0})) is not None
        with srv.lock:
            srv._close_step()
            announced.append(srv._clock().regions)
    got = decode_strict(Where, MemoryBus(hub).query(Keys(MISSION).where, b""))
    assert got.upto == 4 and got.config == srv.config
    for r in robots:
        runs = got.runs[r]
        at = [next(g for first, g in reversed(runs) if first <= t) for t in range(5)]
        assert at == [a.get(r, "") for a in announced], (r, runs)
    assert "green" not in announced[3] and ("green", 3, "") in [
        (r, first, g) for r, rs in got.runs.items() for first, g in rs]
    assert any(len(rs) > 1 for rs in got.runs.values())  # someone changed region
    assert MemoryBus(hub).query(Keys(MISSION).where, b"x") is None  # a request is empty
    assert srv.on_step(srv.keys.step("red"), msgpack.packb(  # red acts in the open step 5,
        {"v": 1, "robot": "red", "step": 5, "action": 2})) is not None  # north: a new region
    resumed = WorldServer(sc, 1, MemoryBus(MemoryHub()), MISSION, RuntimeSpec(),
                          ledger=Ledger(tmp_path / "ledger.db", fresh=False), resume=True,
                          regions=regions)
    assert resumed.where_upto == 4 and resumed.where == got.runs
    # its clock names where they stood as step 4 closed (not red's pose after step 5)
    assert resumed._clock().regions == announced[-1]
    assert resumed.regions.region_of(resumed.world.robots["red"].pose) != announced[-1]["red"]
    ledger.close()
