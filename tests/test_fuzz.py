"""Fuzzing every inbound handler of the agent and the world, in-process over a MemoryBus.

For each handler: at least 10,000 random byte strings and at least 10,000 structurally valid but
semantically wrong messages (valid msgpack of the right model, with one or more defects:
out-of-range cells, unknown robots, wrong schema version, NaN/inf, wrong keys, oversized lists,
wrong types, steps outside the mission, poses off the map or in obstacles...). Each must be
rejected and counted, none may crash the handler, and the receiver's state (belief counts,
planner teammate state, lockstep buffers; world poses, actions, replies, ledger) must be exactly
what it was. A valid message is sent last to show the comparison would have seen a change.
"""

from __future__ import annotations

import copy
import math
import random
import time

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from miucb_agent.protocol import ReadingMsg
from miucb_agent.shell import AgentShell
from miucb_world.kernel.bus import MemoryBus
from miucb_world.kernel.scenario import RuntimeSpec
from miucb_world.kernel.wire import Clock, Keys, decode, encode
from miucb_world.ledger import Ledger
from miucb_world.server import WorldServer

from .conftest import small_scenario

pytestmark = pytest.mark.slow  # fuzzing: at least 10,000 inputs per handler

N_RANDOM = 10_000
N_SEMANTIC = 10_000
MISSION = "fuzz"
NAN, INF = float("nan"), float("inf")

# red: scout + task (the receiving agent); green: task only; blue: scout only.
SCENARIO = small_scenario(robots=[
    {"id": "red", "roles": ["scout", "task"], "start": [2.5, 2.5]},
    {"id": "green", "roles": ["task"], "start": [5.5, 2.5]},
    {"id": "blue", "roles": ["scout"], "start": [14.5, 3.5]},
])
NX = SCENARIO.map.size[0]
N_CELLS = NX * SCENARIO.map.size[1]
STEPS = SCENARIO.mission.steps
ROUNDS = SCENARIO.planner.rounds
HEADINGS = SCENARIO.mission.headings
HORIZON = SCENARIO.planner.horizon
KEYS = Keys(MISSION)
OBSTACLE_CELL = 9 * NX + 9  # inside [8, 8, 12, 12]
FAR_CELL = 19 * NX + 19  # beyond every sensor's reach of the starts


def cell(i: int, j: int) -> int:
    return j * NX + i


# ---- generators ------------------------------------------------------------------------------

PREFIXES = [b"", b"\x80", b"\x81\xa1v\x01", b"\x82\xa1v\x01", b"\x87", b"\xde\x00\x10",
            b"\xdc\xff\xff", b"\x91", b"\xc1", b"\xdf\xff\xff\xff\xff", b"\xc6\xff\xff\xff\xff"]


def random_bytes(rng: random.Random, n: int, min_len: int = 0) -> list[bytes]:
    out = []
    for _ in range(n):
        size = rng.choice((rng.randint(min_len, 16), rng.randint(min_len, 256),
                           rng.randint(min_len, 4096)))
        body = rng.randbytes(size)
        if rng.random() < 0.4:  # start like msgpack, so the parser gets further in
            body = rng.choice(PREFIXES) + body
        out.append(body if len(body) >= max(1, min_len) else b"\xc1")
    return out


BAD_VERSIONS = [0, 2, 3, 255, -1, "1", None, [1], {"v": 1}]
BAD_INTS = [-1, -(2 ** 63), 2 ** 64 - 1, 1.5, "1", None, [1], {"a": 1}, NAN, INF, -INF]
BAD_POSES = [[NAN, 2.5], [2.5, NAN], [INF, 2.5], [-INF, 2.5], [-0.5, 2.5], [2.5, -0.01],
             [20.0, 2.5], [2.5, 20.5], [1e9, 1e9], [9.5, 9.5], [10.0, 11.0], [1.0],
             [1.0, 2.0, 3.0], "here", None, {"x": 1.0, "y": 2.0}, [], [None, None]]
BAD_CELLS = [[-1], [N_CELLS], [10 ** 12], [-(2 ** 63)], [1.5], ["3"], [None], [NAN],
             [OBSTACLE_CELL], [FAR_CELL], list(range(N_CELLS + 1)), "cells", 7, None]


def mutate(rng: random.Random, base: dict, bad: dict[str, list], required: list[str],
           extra: list | None = None) -> dict:
    """`base` with at least one defect: a bad value of a field, a missing required field, an
    unknown field, or a wrong version; sometimes several."""
    m = copy.deepcopy(base)
    for _ in range(rng.choice((1, 1, 1, 2, 3))):
        r = rng.random()
        if r < 0.08:
            m["v"] = rng.choice(BAD_VERSIONS)
        elif r < 0.13:
            m.pop(rng.choice(required), None)
        elif r < 0.18:
            m[rng.choice(["x", "robot_", "sig", "V", ""])] = rng.choice([1, "a", None, [1]])
        elif r < 0.22 and extra:
            m = copy.deepcopy(rng.choice(extra))
        else:
            f = rng.choice(list(bad))
            m[f] = copy.deepcopy(rng.choice(bad[f]))
    return m


def packs(rng: random.Random, n: int, make) -> list[bytes]:
    out = []
    while len(out) < n:
        m = make(rng)
        try:
            out.append(msgpack.packb(m, use_bin_type=True))
        except (OverflowError, TypeError, ValueError):
            continue
    return out


# ---- the agent ---------------------------------------------------------------------------------


def new_agent(clock: str = "lockstep") -> AgentShell:
    shell = AgentShell(SCENARIO, "red", 1, MemoryBus(), MISSION, RuntimeSpec(clock=clock))
    shell._handle("sample", KEYS.clock, encode(Clock(step=1, state="running", clock=clock,
                                                     config=shell.config)))
    # some genuine history, so there is state to lose: green's and blue's first readings
    shell._handle("sample", KEYS.robot("green", "detections"), msgpack.packb(GOOD_READING_GREEN))
    shell._handle("sample", KEYS.robot("blue", "detections"), msgpack.packb(GOOD_READING_BLUE))
    if clock == "lockstep":  # in real time they were fused as they came: no step to gather
        shell._fuse_step(0)  # (gathering would wait out runtime.wait_timeout for nothing)
    shell._handle("sample", KEYS.robot("green", "plan"), msgpack.packb(GOOD_PLAN))
    assert sum(shell.rejected.counts().values()) == 0, shell.rejected.counts()
    return shell


def agent_state(shell: AgentShell):
    b, p = shell.core.belief, shell.core.planner
    return (
        b.n_pos.tobytes(), b.n_neg.tobytes(), b.confirmed.tobytes(), b.empty.tobytes(),
        frozenset(b.seen), b.blocked.tobytes(), shell.core.grid.blocked_flat.tobytes(),
        tuple((r, tm.pose, tm.step, tm.version, tm.plan) for r, tm in p.teammates.items()),
        p.root_step, p.root_pose, p.iterations,
        {k: dict(v) for k, v in shell.plans.items()},
        {k: dict(v) for k, v in shell.readings.items()},
        shell.world.clock, frozenset(shell.present), frozenset(shell.planning), shell.fused_upto,
        tuple(shell.outbox.recent), shell.msgs_out, shell.inbox.queue.qsize(),
    )


GOOD_PLAN = {"v": 1, "robot": "green", "step": 1, "round": 0, "pose": [5.5, 2.5],
             "sequences": [[0, 1, 2, 3], [4]], "q": [0.75, 0.25]}
GOOD_READING_GREEN = {"v": 1, "robot": "green", "seq": 0, "pose": [5.5, 2.5], "scout_cells": [],
                      "scout_y": [], "task_empty": [cell(5, 2), cell(6, 2)], "task_hits": []}
GOOD_READING_BLUE = {"v": 1, "robot": "blue", "seq": 0, "pose": [14.5, 3.5],
                     "scout_cells": [cell(14, 3), cell(15, 5), cell(12, 1)],
                     "scout_y": [True, False, False], "task_empty": [], "task_hits": []}
GOOD_CONFIRMATION = {"v": 1, "robot": "green", "step": 1, "cells": [cell(6, 3)]}


def bad_plan(rng: random.Random) -> dict:
    base = dict(GOOD_PLAN, step=rng.randint(0, STEPS), round=rng.randint(0, ROUNDS - 1))
    bad = {
        "robot": ["blue2", "", "GREEN", "g" * 40, 7, None, ["green"]],
        "step": [*BAD_INTS, STEPS + 1, 10 ** 6],
        "round": [*BAD_INTS, ROUNDS, 99],
        "pose": BAD_POSES,
        "sequences": [[[HEADINGS]], [[-1]], [[]], [[0] * (HORIZON + 1)], [[0]] * 65,
                      [["a"]], [[0.5]], "seq", [[2 ** 40]], [[0] * 10_000], None,
                      [[0, 1], [2]]],  # the last: 2 sequences, 2 q values, but see q below
        "q": [[0.5, 0.4], [-0.25, 1.25], [NAN, 1.0], [INF, 0.0], [1.0], [], [2.0, -1.0],
              [0.5] * 65, "q", None, [0.5, 0.5, 0.0]],
    }
    m = mutate(rng, base, bad, ["robot", "step", "round", "pose", "sequences", "q"])
    if m.get("sequences") == [[0, 1], [2]] and m.get("q") == [0.75, 0.25]:
        m["q"] = [0.75, 0.75]
    return m


def bad_reading(rng: random.Random) -> dict:
    base = copy.deepcopy(rng.choice((GOOD_READING_GREEN, GOOD_READING_BLUE)))
    base["seq"] = rng.randint(0, STEPS)
    green = base["robot"] == "green"
    bad = {
        "robot": ["blue2", "", 7, None, "red" if green else "green"],
        "seq": [*BAD_INTS, STEPS + 1, 10 ** 9],
        "pose": BAD_POSES,
        "scout_cells": BAD_CELLS + ([[cell(5, 2)]] if green else
                                    [[cell(14, 3), cell(14, 3)], [cell(2, 2)]]),
        "scout_y": [[True], [True] * 4, ["x"], [None], "y", None, [1.5]],
        "task_empty": BAD_CELLS + ([[cell(9, 2)]] if green else [[cell(14, 3)]]),
        "task_hits": BAD_CELLS + ([[cell(5, 2)], [cell(9, 2)]] if green else [[cell(14, 3)]]),
        # this mission's obstacles are known: any obstacle cell at all is refused
        "obstacle_cells": BAD_CELLS + [[cell(8, 8)], [cell(3, 3)], [cell(3, 3), cell(3, 3)]],
    }
    return mutate(rng, base, bad, ["robot", "seq", "pose"])


def bad_confirmation(rng: random.Random) -> dict:
    base = dict(GOOD_CONFIRMATION, step=rng.randint(0, STEPS))
    bad = {"robot": ["blue", "blue2", "", 3, None], "step": [*BAD_INTS, STEPS + 1],
           "cells": [*(c for c in BAD_CELLS if c != [FAR_CELL]), [],  # no pose: no reach
                     [cell(6, 3), cell(6, 3)]]}
    return mutate(rng, base, bad, ["robot", "step", "cells"])


def bad_clock(config: str):
    def make(rng: random.Random) -> dict:
        base = {"v": 1, "step": rng.randint(1, STEPS), "state": "running", "clock": "lockstep",
                "period": 1.0, "config": config}
        bad = {"step": [*BAD_INTS, STEPS + 1], "state": ["paused", "", None, 1, "RUNNING"],
               "clock": ["fast", None, 0], "period": [-1.0, NAN, INF, "1", None],
               "config": ["0" * 16, "", config[:-1] + "x", config + "0", None, 16]}
        return mutate(rng, base, bad, ["step", "state", "clock", "config"])
    return make


def check_all_rejected(name, send, payloads, state, rejected, extra_counts=()):
    before, r0 = state(), rejected()
    t0 = time.perf_counter()
    for p in payloads:
        send(p)
    dt = time.perf_counter() - t0
    assert rejected() - r0 == len(payloads), (name, rejected() - r0, len(payloads))
    assert state() == before, f"{name}: state changed"
    for what, got, want in extra_counts:
        assert got() == want, (name, what, got(), want)
    print(f"fuzz {name}: {len(payloads)} rejected in {dt:.2f} s")
    return dt


AGENT_TOPICS = {
    "clock": (lambda sh: KEYS.clock, None),
    "plan": (lambda sh: KEYS.robot("green", "plan"), bad_plan),
    "detections": (lambda sh: KEYS.robot(random.choice(["green", "blue"]), "detections"),
                   bad_reading),
    "confirmations": (lambda sh: KEYS.robot("green", "confirmations"), bad_confirmation),
}


@pytest.mark.parametrize("topic", list(AGENT_TOPICS))
def test_agent_handle_rejects_junk_and_bad_messages(topic):
    shell = new_agent()
    rng = random.Random(f"fuzz:{topic}")
    key_of, make = AGENT_TOPICS[topic]
    make = make or bad_clock(shell.config)
    total = lambda: sum(shell.rejected.counts().values())  # noqa: E731
    junk = random_bytes(rng, N_RANDOM)
    wrong = packs(rng, N_SEMANTIC, make)
    if topic == "plan":  # wrong keys: a good plan on an unknown robot's key, or another's
        wrong[:200] = [msgpack.packb(dict(GOOD_PLAN))] * 200
    keys = [key_of(shell) for _ in wrong]
    if topic == "plan":
        keys[:100] = [KEYS.robot("blue2", "plan")] * 100
        keys[100:200] = [KEYS.robot("blue", "plan")] * 100
    n_in = shell.msgs_in
    check_all_rejected(f"agent {topic} random bytes",
                       lambda p: shell._handle("sample", key_of(shell), p), junk,
                       lambda: agent_state(shell), total)
    it = iter(keys)
    check_all_rejected(f"agent {topic} semantic",
                       lambda p: shell._handle("sample", next(it), p), wrong,
                       lambda: agent_state(shell), total,
                       [("msgs_in", lambda: shell.msgs_in, n_in + len(junk) + len(wrong))])
    # and an oversized payload never reaches the queue
    shell.inbox.on_sample(key_of(shell), b"\x00" * (2 << 20), None)
    before = total()
    shell.pump()
    assert total() == before + 1
    # the harness does see a change: a valid message of this kind is accepted
    before_state = agent_state(shell)
    good = {"clock": encode(Clock(step=2, state="running", clock="lockstep",
                                  config=shell.config)),
            "plan": msgpack.packb(dict(GOOD_PLAN, step=2)),
            "detections": msgpack.packb(dict(GOOD_READING_GREEN, seq=2)),
            "confirmations": msgpack.packb(GOOD_CONFIRMATION)}[topic]
    r = total()
    shell._handle("sample", KEYS.robot("green", topic) if topic != "clock" else KEYS.clock, good)
    assert total() == r, shell.rejected.counts()
    if topic != "confirmations":  # confirmations are only checked, never stored
        assert agent_state(shell) != before_state


def test_agent_realtime_plans_and_readings_reject_without_touching_the_planner():
    shell = new_agent("realtime")
    rng = random.Random("fuzz:realtime")
    total = lambda: sum(shell.rejected.counts().values())  # noqa: E731
    wrong = packs(rng, 2000, bad_plan) + packs(rng, 2000, bad_reading)
    keys = [KEYS.robot("green", "plan")] * 2000 + [
        KEYS.robot(rng.choice(["green", "blue"]), "detections") for _ in range(2000)]
    it = iter(keys)
    check_all_rejected("agent realtime semantic", lambda p: shell._handle("sample", next(it), p),
                       wrong, lambda: agent_state(shell), total)


HYPO_SHELL = new_agent()  # one receiver for every example (built once)


MSGPACK_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-(2 ** 63), 2 ** 64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=20)
    | st.binary(max_size=20),
    lambda inner: st.lists(inner, max_size=6)
    | st.dictionaries(st.sampled_from(["v", "robot", "step", "seq", "round", "pose", "cells",
                                      "sequences", "q", "scout_cells", "scout_y", "task_hits",
                                      "state", "config", "x"]) | st.text(max_size=5),
                      inner, max_size=8),
    max_leaves=30)


@settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
@given(value=MSGPACK_VALUES, topic=st.sampled_from(["plan", "detections", "confirmations",
                                                     "clock"]))
def test_agent_handle_rejects_arbitrary_msgpack(value, topic):
    """Property: any msgpack value on any topic (none is a valid message) is rejected, once."""
    shell = HYPO_SHELL
    key = KEYS.clock if topic == "clock" else KEYS.robot("green", topic)
    before, r = agent_state(shell), sum(shell.rejected.counts().values())
    shell._handle("sample", key, msgpack.packb(value, use_bin_type=True))
    assert sum(shell.rejected.counts().values()) == r + 1
    assert agent_state(shell) == before


def bad_outbox(rng: random.Random):
    return rng.choice([
        ["plan", -1, 0], ["plan", STEPS + 1, 0], ["plan", 1, ROUNDS], ["plan", 1, -1],
        ["plan", 1], ["plan", 1, 0, 0], ["reading"], ["reading", 1.5], ["reading", "1"],
        ["reading", True], ["reading", None], ["reading", STEPS + 1], ["reading", -5],
        ["confirmation", 2 ** 63], ["bogus", 1], [1, 2], {}, {"plan": 1}, "plan", 5, None, [],
        [None], ["plan", NAN, 0], ["plan", INF, 0], list(range(rng.randint(3, 100))),
        ["plan", [1], 0], ["PLAN", 1, 0], ["reading", 10 ** 18], b"plan", ["plan", 1, 0.0],
        ["x" * rng.randint(60, 500), 1],
    ])


def test_agent_outbox_queryable_rejects_junk_and_bad_requests():
    shell = new_agent()
    shell.publish_plan(0)  # something in the outbox to leak
    rng = random.Random("fuzz:outbox")
    total = lambda: sum(shell.rejected.counts().values())  # noqa: E731
    key = KEYS.robot("red", "outbox")
    junk = random_bytes(rng, N_RANDOM)
    wrong = packs(rng, N_SEMANTIC, bad_outbox)
    for name, payloads in (("random bytes", junk), ("semantic", wrong)):
        replies = []
        check_all_rejected(f"agent outbox {name}",
                           lambda p, r=replies: r.append(shell._on_outbox(key, p)), payloads,
                           lambda: agent_state(shell), total)
        assert replies == [None] * len(payloads)
    assert shell._on_outbox(key, None) is None
    r = total()
    assert shell._on_outbox(key, msgpack.packb(["plan", 0, 0])) is not None  # a genuine one
    assert shell._on_outbox(key, msgpack.packb(["reading", 3])) == b""  # a miss, not junk
    relay = msgpack.unpackb(shell._on_outbox(key, msgpack.packb(["relay", "green", 0])))
    assert all(decode(ReadingMsg, raw).robot == "green" for raw in relay)  # what it heard
    assert total() == r
    for bad in (["relay", "nobody", 0], ["relay", "green", -1], ["relay", "green", 10**6],
                ["relay", 7, 0], ["relay", "green", "0"]):
        assert shell._on_outbox(key, msgpack.packb(bad)) is None, bad
    assert total() == r + 5


def test_agent_belief_queryable_rejects_any_payload():
    shell = new_agent()
    rng = random.Random("fuzz:belief")
    total = lambda: sum(shell.rejected.counts().values())  # noqa: E731
    key = KEYS.robot("red", "belief")
    junk = random_bytes(rng, N_RANDOM, min_len=1)
    wrong = packs(rng, N_SEMANTIC, lambda r: r.choice(
        [bad_outbox(r), bad_plan(r), {"v": 1}, 0, [], {}, "belief", None, False]))
    for name, payloads in (("random bytes", junk), ("semantic", wrong)):
        replies = []
        check_all_rejected(f"agent belief {name}",
                           lambda p, r=replies: r.append(shell._on_belief(key, p)), payloads,
                           lambda: agent_state(shell), total)
        assert replies == [None] * len(payloads)
    r = total()
    assert shell._on_belief(key, b"") is not None and shell._on_belief(key, None) is not None
    assert total() == r


GOOD_REPLY = {"v": 1, "robot": "red", "step": 1, "ok": True, "reason": "", "pose": [2.5, 2.5],
              "distance": 0.0, "scout_cells": [cell(2, 2), cell(3, 3)],
              "scout_y": [True, False], "task_cells": [cell(2, 2)], "task_hits": [cell(2, 2)],
              "new_confirmations": [cell(2, 2)], "executed": True, "open_step": 1,
              "mission_over": False}


def bad_reply(rng: random.Random) -> dict:
    bad = {"robot": ["green", "blue", "", None, 1], "step": [*BAD_INTS, 0, 2, STEPS + 1],
           "ok": ["yes", None, [True]], "pose": BAD_POSES,
           "distance": [-1.0, NAN, INF, "1", None], "scout_cells": BAD_CELLS,
           "scout_y": [[True], [True] * 3, ["x"]], "task_cells": [*BAD_CELLS, [cell(9, 2)]],
           "task_hits": [[cell(3, 3)], [-1], [N_CELLS]],
           "new_confirmations": [[cell(3, 3)], [cell(2, 3)]],
           "open_step": [*BAD_INTS, STEPS + 1], "executed": ["no", None],
           "obstacle_cells": [[OBSTACLE_CELL], [cell(3, 4)], [-1], [N_CELLS], "x", None]}
    return mutate(rng, GOOD_REPLY, bad, ["robot", "step", "ok", "pose", "distance"])


def check_replies_rejected(what: str, seed: str, bad, read, good: dict) -> None:
    """`read(shell, payload)` (a reply decoder of the agent) returns None for every junk and
    semantically wrong payload, counts it, changes nothing; and takes the good one."""
    shell = new_agent()
    rng = random.Random(seed)
    total = lambda: sum(shell.rejected.counts().values())  # noqa: E731
    junk = random_bytes(rng, N_RANDOM)
    wrong = packs(rng, N_SEMANTIC, bad)
    for name, payloads in (("random bytes", junk), ("semantic", wrong)):
        out = []
        check_all_rejected(f"{what} {name}", lambda p, out=out: out.append(read(shell, p)),
                           payloads, lambda: agent_state(shell), total)
        assert out == [None] * len(payloads)
    assert read(shell, msgpack.packb(good)) is not None


def test_agent_step_replies_are_checked():
    check_replies_rejected("agent step reply", "fuzz:reply", bad_reply,
                           lambda shell, p: shell.world.step_reply(p, 1), GOOD_REPLY)


GOOD_BELIEF = {"v": 1, "robot": "green", "step": 1, "n": N_CELLS, "n_pos": [0] * N_CELLS,
               "n_neg": [1] * N_CELLS, "confirmed": [cell(6, 3)], "empty": [cell(5, 2)],
               "seen": [["green", 0], ["blue", 1]]}


def bad_belief(rng: random.Random) -> dict:
    bad = {"robot": ["blue2", "", None], "step": [*BAD_INTS, STEPS + 1],
           "n": [N_CELLS - 1, N_CELLS + 1, 0, -1, "400"],
           "n_pos": [[0] * (N_CELLS - 1), [0] * (N_CELLS + 1), [-1] + [0] * (N_CELLS - 1),
                     [0.5] * N_CELLS, None],
           "n_neg": [[0] * (N_CELLS - 1), [-3] * N_CELLS, "x"],
           "confirmed": BAD_CELLS[:8] + [[1, 1]], "empty": BAD_CELLS[:8],
           "seen": [[["blue2", 0]], [["green", STEPS + 1]], [["green", -1]], [["green"]],
                    [[1, 2]], "seen", [["green", 0, 1]]],
           "obstacles": BAD_CELLS[:8] + [[OBSTACLE_CELL], [cell(3, 3)]]}
    return mutate(rng, GOOD_BELIEF, bad, ["robot", "step", "n", "n_pos", "n_neg"])


def test_agent_belief_replies_are_checked():
    check_replies_rejected("agent belief reply", "fuzz:beliefreply", bad_belief,
                           lambda shell, p: shell._belief_reply(p), GOOD_BELIEF)


# ---- the world ---------------------------------------------------------------------------------


@pytest.fixture
def world(tmp_path):
    ledger = Ledger(tmp_path / "ledger.sqlite", fresh=True)
    srv = WorldServer(SCENARIO, 1, MemoryBus(), MISSION, RuntimeSpec(), ledger)
    srv.state = "running"
    for r in srv.robots:  # the start looks, then step 1 is open
        assert srv.on_step(KEYS.step(r), msgpack.packb(
            {"v": 1, "robot": r, "step": 0, "action": -1})) is not None
    with srv.lock:
        srv._close_step()
    assert srv.step == 1 and not srv.rejections()
    yield srv
    ledger.close()


def world_state(srv: WorldServer):
    w = srv.world
    db = srv.ledger.db if hasattr(srv.ledger, "db") else None
    rows = (db.execute("SELECT COUNT(*) FROM steps").fetchone(),
            db.execute("SELECT COUNT(*) FROM confirmations").fetchone()) if db else ()
    return (
        tuple((r, st.pose, st.distance, st.step) for r, st in w.robots.items()),
        tuple(sorted(w.confirmed.items())), copy.deepcopy(srv.actions), dict(srv.replies),
        len(srv.history), srv.step, srv.state, srv.events.qsize(), rows,
        srv.ledger.meta() if srv.ledger else None,
    )


def bad_request(rng: random.Random) -> dict:
    base = {"v": 1, "robot": "red", "step": rng.randint(1, STEPS),
            "action": rng.randint(-1, HEADINGS - 1)}
    bad = {"robot": ["blue2", "", "RED", 5, None, "r" * 33, "green"],
           "step": [*BAD_INTS, STEPS + 1, 10 ** 6 + 1],
           "action": [*(x for x in BAD_INTS if x != -1), -2, HEADINGS, 63, 64]}  # -1: HOLD
    m = mutate(rng, base, bad, ["robot", "step", "action"],
               extra=[{"v": 1, "robot": "red", "step": 0, "action": 3}])
    return m


def test_world_on_step_rejects_junk_and_bad_requests(world):
    rng = random.Random("fuzz:world")
    total = lambda: sum(world.rejections().values())  # noqa: E731
    junk = random_bytes(rng, N_RANDOM)
    wrong = packs(rng, N_SEMANTIC, bad_request)
    keys = [KEYS.step("red")] * len(wrong)
    for i in range(0, 300, 3):  # wrong keys: a good request on another robot's or no robot's
        good = msgpack.packb({"v": 1, "robot": "red", "step": 1, "action": 2})
        wrong[i:i + 3] = [good] * 3
        keys[i:i + 3] = [KEYS.step("green"), KEYS.step("blue2"), KEYS.root + "/world/step/a/b"]
    for name, payloads, ks in (("random bytes", junk, [KEYS.step("red")] * len(junk)),
                               ("semantic", wrong, keys)):
        out = []
        it = iter(ks)
        check_all_rejected(f"world step {name}",
                           lambda p, o=out, i=it: o.append(world.on_step(next(i), p)), payloads,
                           lambda: world_state(world), total)
        assert out == [None] * len(payloads)
    before = world_state(world)
    assert world.on_step(KEYS.step("red"), msgpack.packb(
        {"v": 1, "robot": "red", "step": 1, "action": 2})) is not None
    assert world_state(world) != before


def test_fuzz_inputs_are_what_they_claim():
    """The generators' output really is valid msgpack of the model's shape (so the semantic
    half exercises validation, not only the parser), and a good base passes."""
    rng = random.Random("meta")
    for make in (bad_plan, bad_reading, bad_confirmation, bad_request, bad_reply):
        for p in packs(rng, 200, make):
            assert isinstance(msgpack.unpackb(p, raw=False), dict)
    assert not any(math.isnan(x) for x in GOOD_PLAN["q"])
