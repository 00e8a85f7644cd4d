"""Reconciliation's bookkeeping alone (miucb_agent/reconcile.py), with no bus nor clock: the
teammates' outboxes are real `Outbox` objects, asked directly, and "out of reach" is a robot
whose outbox does not answer. In particular the end of a mission: a teammate heard of last
steps before the end and back in reach only after the last step still has its last readings
fetched, because the world's last clock, not the teammate's own messages, says how far it
acted."""

from __future__ import annotations

import msgpack
import pytest

from miucb_agent.outbox import Outbox
from miucb_agent.protocol import ReadingMsg, TeamContext
from miucb_agent.reconcile import PULL_TRIES, QUIET, Reconciler, expected_last, keep_serving
from miucb_world.kernel.geometry import planning_map
from miucb_world.kernel.wire import Keys, encode

from .conftest import small_scenario

ROBOTS = ["r1", "r2", "r3", "r4"]
STEPS = 40  # the missions here end at step 40, but for the long gaps (up to step 400)
SC = small_scenario(robots=[{"id": r, "roles": ["task"], "start": [2.5 + 3 * i, 2.5]}
                            for i, r in enumerate(ROBOTS)], mission={"steps": 400})
CTX = TeamContext(SC, planning_map(SC.map))


def reading(robot: str, seq: int) -> tuple[ReadingMsg, bytes]:
    m = ReadingMsg(robot=robot, seq=seq, pose=CTX.start(robot))
    return m, encode(m)


class Team:
    """Every robot's outbox, and which ones answer now (the others are out of reach)."""

    def __init__(self) -> None:
        self.outboxes = {r: Outbox(SC, r) for r in ROBOTS}
        self.reachable = set(ROBOTS)
        self.asked: list[tuple[str, list]] = []

    def act(self, robot: str, steps) -> None:
        """`robot` made its readings of `steps` (kept in its own outbox)."""
        for q in steps:
            self.outboxes[robot].keep(q, reading(robot, q)[1])

    def hear(self, robot: str, sender: str, steps) -> None:
        for q in steps:
            self.outboxes[robot].keep_heard(*reading(sender, q))

    def ask(self, who: str, want: list) -> bytes | None:
        self.asked.append((who, want))
        if who not in self.reachable:
            return None
        return self.outboxes[who].answer(msgpack.packb(want))


def robot(team: Team, me: str = "r1"):
    """A Reconciler for `me` and its belief's fused keys."""
    seen: set[tuple[str, int]] = set()

    def fuse(msgs) -> int:
        fresh = {(m.robot, m.seq) for m, _ in msgs} - seen
        seen.update(fresh)
        return len(fresh)

    def reject(e):
        raise AssertionError(e)

    rec = Reconciler([r for r in ROBOTS if r != me], Keys("m"), CTX, team.ask, fuse, reject)
    return rec, seen


def test_expected_last_follows_the_worlds_last_clock():
    mates = ["r2", "r3", "r4"]
    heard = {"r2": 40, "r3": 35}  # r3 last heard of at step 35, r4 never
    # the world says r2 and r3 acted in the last step: their readings reach it, whatever we heard
    assert expected_last(mates, 40, {"r2", "r3"}, heard) == {"r2": 40, "r3": 40, "r4": -1}
    # r4 did not act in it (down at the end): only as far as it is known to have acted
    assert expected_last(mates, 40, {"r2", "r3", "r4"}, heard)["r4"] == 40
    # without the world's word: everyone to the last step, looked for rather than given up
    assert expected_last(mates, 40, None, heard) == {"r2": 40, "r3": 40, "r4": 40}


def test_missing_counts_what_is_neither_fused_nor_given_up():
    team = Team()
    rec, seen = robot(team)
    seen.update({("r2", 0), ("r2", 2)})
    assert rec.missing(seen, {"r2": 3, "r3": -1, "r4": 0}) == {"r2": [1, 3], "r4": [0]}
    rec.synced["r2"] = 1  # reconciled up to step 1
    rec.pull_tries[("r2", 3)] = PULL_TRIES  # its outbox said thrice it has no such reading
    assert rec.missing(seen, {"r2": 3}) == {}


def test_a_teammate_back_only_after_the_last_step_has_its_last_readings_fetched():
    team = Team()
    for r in ROBOTS:
        team.act(r, range(STEPS + 1))
    rec, seen = robot(team)
    # r1 fused every reading as the mission went, except r3's last five: r3 was out of reach
    # from step 36 on and is back (present) only once the mission is over
    seen.update((r, q) for r in ("r2", "r3", "r4") for q in range(STEPS + 1)
                if not (r == "r3" and q > 35))
    heard = {"r2": 40, "r3": 35, "r4": 40}  # from each teammate's own messages
    present = {"r2", "r3", "r4"}
    # the shell's last steps as its own messages showed them: nothing is ever asked of r3
    rec.reconcile(STEPS, seen, present, set(), heard)
    assert ("r3", 36) not in seen and not team.asked
    assert rec.missing(seen, heard) == {}  # ... and by that measure nothing is missing
    # the world's last clock says r3 acted in step 40: its readings 36..40 are missing
    last = expected_last(["r2", "r3", "r4"], STEPS, {"r2", "r3", "r4"}, heard)
    assert rec.missing(seen, last) == {"r3": [36, 37, 38, 39, 40]}
    rec.reconcile(STEPS, seen, present, set(), last)
    assert rec.missing(seen, last) == {} and {("r3", q) for q in range(36, 41)} <= seen
    # in one request: r3's relay of its own readings from step 36 on
    assert team.asked == [("r3", ["relay", "r3", 36])] and rec.reconciled == 5


def test_a_last_reading_the_world_vouches_for_is_never_given_up():
    team = Team()
    team.act("r2", range(STEPS))  # r2 acted in step 40 but has not stored that reading yet
    rec, seen = robot(team)
    seen.update(("r2", q) for q in range(STEPS))
    seen.update((r, q) for r in ("r3", "r4") for q in range(STEPS + 1))
    last = {"r2": STEPS, "r3": STEPS, "r4": STEPS}
    for _ in range(PULL_TRIES + 2):  # empty answers, more than PULL_TRIES of them
        rec.reconcile(STEPS, seen, {"r2", "r3", "r4"}, set(), last, exists={("r2", STEPS)})
    assert rec.missing(seen, last) == {"r2": [STEPS]}
    team.act("r2", [STEPS])
    rec.reconcile(STEPS, seen, {"r2", "r3", "r4"}, set(), last, exists={("r2", STEPS)})
    assert ("r2", STEPS) in seen and rec.missing(seen, last) == {}
    # without the world's word, PULL_TRIES empty answers give the reading up
    team2 = Team()
    team2.act("r2", range(STEPS))
    rec2, seen2 = robot(team2)
    seen2.update(seen - {("r2", STEPS)})
    for _ in range(PULL_TRIES):
        rec2.reconcile(STEPS, seen2, {"r2", "r3", "r4"}, set(), last)
    assert rec2.missing(seen2, last) == {}
    assert ("r2", STEPS) not in seen2


@pytest.mark.parametrize("holder", ["r2", "r4"])
def test_readings_of_a_teammate_out_of_reach_come_through_one_in_reach(holder):
    team = Team()
    for r in ROBOTS:
        team.act(r, range(STEPS + 1))
    team.reachable = {"r2", "r4"}  # r3 is out of r1's reach; `holder` heard all r3 said
    team.hear(holder, "r3", range(STEPS + 1))
    rec, seen = robot(team)
    seen.update((r, q) for r in ("r2", "r4") for q in range(STEPS + 1))
    last = {"r2": STEPS, "r3": STEPS, "r4": STEPS}
    rec.reconcile(STEPS, seen, {"r2", "r4"}, set(), last)
    assert rec.missing(seen, last) == {}
    assert {("r3", q) for q in range(STEPS + 1)} <= seen
    # once nothing is missing, a pass asks nothing of anyone
    team.asked.clear()
    rec.reconcile(STEPS, seen, {"r2", "r4"}, set(), last)
    assert team.asked == []


def test_steps_a_teammate_did_not_act_in_are_given_up_at_its_first_answer():
    # in real time a robot on a busy machine misses steps: r2 acted only in the even ones,
    # and r1 missed all its readings from step 10 on; r2's relay of its own (in step order)
    # shows which steps it has none for
    team = Team()
    team.act("r2", range(0, STEPS + 1, 2))
    rec, seen = robot(team)
    seen.update(("r2", q) for q in range(0, 10, 2))
    seen.update((r, q) for r in ("r3", "r4") for q in range(STEPS + 1))
    last = {"r2": STEPS, "r3": STEPS, "r4": STEPS}
    rec.reconcile(STEPS, seen, {"r2", "r3", "r4"}, set(), last)
    assert rec.missing(seen, last) == {}
    assert {("r2", q) for q in range(0, STEPS + 1, 2)} <= seen
    assert not {("r2", q) for q in range(1, STEPS + 1, 2)} & seen
    assert team.asked == [("r2", ["relay", "r2", 1])]  # one request, not three per odd step


def test_a_long_gap_comes_in_full_relays_page_by_page():
    # 150 readings missing: a relay holds at most RELAY_MAX; the next pass asks from the
    # step after the last one relayed
    team = Team()
    steps = 150
    team.act("r2", range(steps + 1))
    rec, seen = robot(team)
    last = {"r2": steps, "r3": -1, "r4": -1}
    passes = 0
    while rec.missing(seen, last):
        rec.reconcile(steps, seen, {"r2", "r3", "r4"}, set(), last)
        passes += 1
    assert {("r2", q) for q in range(steps + 1)} <= seen
    assert [w[2] for _, w in team.asked] == [0, 64, 128] and passes == 3


def test_relays_of_a_teammate_out_of_reach_go_past_steps_it_did_not_act_in():
    # r3 is out of reach; it made readings only in steps 0, 2, 4, ...; r2 heard them all. The
    # watermark stops at step 1 (r3 has none), so the relays page on from the last one
    # relayed, and every one of them comes, not only the first RELAY_MAX
    team = Team()
    steps = 300
    team.reachable = {"r2", "r4"}
    team.hear("r2", "r3", range(0, steps + 1, 2))
    rec, seen = robot(team)
    seen.update((r, q) for r in ("r2", "r4") for q in range(steps + 1))
    last = {"r2": steps, "r3": steps, "r4": steps}
    for _ in range(6):
        rec.reconcile(steps, seen, {"r2", "r4"}, set(), last)
    assert {("r3", q) for q in range(0, steps + 1, 2)} <= seen


def test_nothing_missing_asks_nothing():
    team = Team()
    rec, seen = robot(team)
    seen.update((r, q) for r in ("r2", "r3", "r4") for q in range(11))
    rec.reconcile(10, seen, {"r2", "r3", "r4"}, set(), {"r2": 10, "r3": 10, "r4": 10})
    assert team.asked == [] and rec.reconciled == 0


def test_a_settled_robot_stays_while_asked_and_a_while_after_faults():
    never = float("-inf")
    # fault-free and never asked: it ends at once
    assert not keep_serving(0.0, 5.0, 0.0, never, saw_faults=False)
    # it saw faults: it stays QUIET s after it settled, for a teammate that has not asked yet
    assert keep_serving(0.0, 5.0, 0.0, never, saw_faults=True)
    assert keep_serving(QUIET - 0.01, 5.0, 0.0, never, saw_faults=True)
    assert not keep_serving(QUIET, 5.0, 0.0, never, saw_faults=True)
    # a teammate asked: QUIET s more after its last request, faults or not
    assert keep_serving(QUIET + 1.0, 5.0, 0.0, 1.5, saw_faults=False)
    assert not keep_serving(1.5 + QUIET, 5.0, 0.0, 1.5, saw_faults=True)
    # never past the deadline, however recent the request
    assert not keep_serving(5.0, 5.0, 0.0, 4.99, saw_faults=True)


def test_under_a_radius_a_pass_through_a_teammate_in_reach_ends():
    """With a listening radius reconciliation sees `Covered`: every reading not due counts as
    held, steps to come included. A pass asking r2 for the readings of r3 (out of reach) stops
    its watermark at the last step; it ran on for ever before."""
    import threading

    from miucb_agent.listening import Covered

    team = Team()
    for r in ROBOTS:
        team.act(r, range(STEPS + 1))
    team.reachable = {"r2", "r4"}
    team.hear("r2", "r3", range(STEPS + 1))
    rec, seen = robot(team)
    due = {("r3", q) for q in range(10, 20)}  # r3 stood within hearing in steps 10-19 only
    view = Covered(seen, due)
    last = {"r2": STEPS, "r3": STEPS, "r4": STEPS}
    run = threading.Thread(target=rec.reconcile, args=(STEPS, view, {"r2", "r4"}, set(), last),
                           daemon=True)
    run.start()
    run.join(timeout=20)
    assert not run.is_alive(), "the relay watermark ran past the last step"
    assert due <= seen and rec.synced["r3"] == STEPS


def test_a_wait_for_the_teammates_heard_ends_when_one_of_them_leaves():
    """Under a radius a lockstep wait is for the teammates present *and* heard
    (`gather.Among`, live views of both): r3 leaving while the wait runs ends it at once,
    not after the lockstep wait's 20 s (a set intersected before the wait did not follow)."""
    from types import SimpleNamespace

    from miucb_agent.gather import Among, Gatherer
    from miucb_world.kernel.scenario import RuntimeSpec

    present, near = {"r2", "r3"}, frozenset({"r2", "r3"})
    have = {"r2": "plan of r2"}

    def pump(_timeout: float) -> None:
        present.discard("r3")  # its liveliness token vanished while we waited

    world = SimpleNamespace(check_over=lambda: None)
    g = Gatherer(["r2", "r3", "r4"], {}, world, RuntimeSpec(), lambda *a: None, pump)
    got = g.gather(have, Among(present, near), "plan", ["plan", 3, 0], "round-0 plans", 3)
    assert got == {"r2": "plan of r2"} and g.timeouts == 0  # not given up on: it left
    assert "r2" in Among(present, near) and "r4" not in Among(present, near)
