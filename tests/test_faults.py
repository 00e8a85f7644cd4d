"""Communication-fault injection (miucb_agent/faults.py over the rules of fault_rules.py): exact
statistics with the in-memory bus and a fake clock, then missions over real processes with faults
from the team file and live `miucb fault` commands (deploy/watch/fault.py)."""

from __future__ import annotations

import json
import math
import subprocess
import threading
import time
from pathlib import Path

import msgpack
import pytest
import yaml
import zenoh

from deploy.cli import build_parser
from deploy.watch.fault import command_from_args
from miucb_agent.fault_rules import FaultCommand, FaultRule, FaultSpec
from miucb_agent.faults import HOLD_MAX, FaultyBus
from miucb_agent.protocol import StateMsg
from miucb_world.kernel.bus import MemoryBus, MemoryHub
from miucb_world.kernel.keys import new_keys, write_key_dir
from miucb_world.kernel.scenario import ScenarioError
from miucb_world.kernel.wire import Clock, Keys, decode, encode
from miucb_world.kernel.zenoh_bus import ZenohBus, zenoh_config

from .procs import Team, cli, wait_for, write_team

KEYS = Keys("m")
TEAM = ["red", "green", "blue"]


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def rig(*rules: dict, seed: int = 1, robot: str = "red", clock=None, threaded=False):
    """A hub, a sender bus, and `robot`'s injector over its own bus, with a list collecting
    what `robot` hears on robot/*/plan and world/clock."""
    hub = MemoryHub()
    sender = MemoryBus(hub)
    spec = FaultSpec(rules=[FaultRule(**r) for r in rules])
    fb = FaultyBus(MemoryBus(hub), robot, spec, seed, KEYS, team=TEAM,
                   clock=clock or FakeClock(), threaded=threaded)
    got: list[tuple[str, bytes]] = []
    fb.subscribe(KEYS.robots("plan"), lambda k, p, a: got.append((k, p)))
    fb.subscribe(KEYS.clock, lambda k, p, a: got.append((k, p)))
    return hub, sender, fb, got


def sigma4(n: int, p: float) -> float:
    return 4 * math.sqrt(n * p * (1 - p))


# ---- statistics -------------------------------------------------------------------------------

@pytest.mark.slow
def test_drop_rate_is_binomial():
    n, p = 20000, 0.3
    _, sender, fb, got = rig({"drop": p})
    for i in range(n):
        sender.publish(KEYS.robot("green", "plan"), i.to_bytes(4, "big"))
    c = fb.fault_counters()
    assert c["inbound"] == n and c["dropped"] + len(got) == n
    assert abs(c["dropped"] - n * p) <= sigma4(n, p), c
    print(f"drop: configured {p}, measured {c['dropped'] / n:.4f} over {n} messages")


def test_duplicate_and_reorder_rates():
    n = 10000
    clock = FakeClock()
    _, sender, fb, got = rig({"duplicate": 0.1}, {"reorder": 0.2}, clock=clock)
    for i in range(n):
        sender.publish(KEYS.robot("green", "plan"), i.to_bytes(4, "big"))
    clock.t += HOLD_MAX + 1
    fb.run_due()  # a message still held at the end is released after HOLD_MAX
    c = fb.fault_counters()
    assert len(got) == n + c["duplicated"]
    assert abs(c["duplicated"] - 0.1 * n) <= sigma4(n, 0.1)
    # a message is held only when none is held already: P(held) = 0.2 * P(nothing held)
    p_hold = 0.2 / 1.2
    assert abs(c["reordered"] - p_hold * n) <= sigma4(n, p_hold) * 1.5, c
    seq = [int.from_bytes(p, "big") for _, p in got]
    assert sorted(set(seq)) == list(range(n))
    swaps = sum(1 for a, b in zip(seq, seq[1:], strict=False) if b < a)
    # each held message comes right after its successor (the last one may have had none)
    assert swaps in (c["reordered"], c["reordered"] - 1)


def test_delay_with_a_fake_clock_is_fixed_plus_uniform_jitter():
    clock = FakeClock()
    _, sender, fb, got = rig({"delay_ms": 100, "jitter_ms": 50}, clock=clock)
    sent: dict[int, float] = {}
    seen: dict[int, float] = {}
    n, tick = 2000, 0.0005

    def advance(dt):
        clock.t += dt
        fb.run_due()
        while len(seen) < len(got):
            seen[int.from_bytes(got[len(seen)][1], "big")] = clock.t

    for i in range(n):
        sent[i] = clock.t
        sender.publish(KEYS.robot("green", "plan"), i.to_bytes(4, "big"))
        advance(0.001)
    while fb.pending():
        advance(tick)
    delays = [seen[i] - sent[i] for i in range(n)]
    assert fb.fault_counters()["delayed"] == n
    assert min(delays) >= 0.100 - 1e-9 and max(delays) <= 0.150 + 0.001 + 1e-9
    mean = sum(delays) / n
    # uniform jitter: mean 125 ms, sd 50/sqrt(12) = 14.4 ms; quantised by the 1 ms send tick
    assert abs(mean - 0.125) <= 4 * 0.0144 / math.sqrt(n) + 0.001, mean
    assert max(delays) - min(delays) > 0.045  # the jitter spans its range
    print(f"delay: configured 100 + U(0, 50) ms, measured min {min(delays) * 1e3:.1f} mean "
          f"{mean * 1e3:.1f} max {max(delays) * 1e3:.1f} ms")


def test_delay_in_real_time_on_the_timer_thread():
    hub = MemoryHub()
    sender = MemoryBus(hub)
    fb = FaultyBus(MemoryBus(hub), "red", FaultSpec(rules=[FaultRule(delay_ms=50, jitter_ms=20)]),
                   1, KEYS)
    arrived: dict[int, float] = {}
    callers: set[str] = set()

    def on(k, p, a):
        arrived[int.from_bytes(p, "big")] = time.monotonic()
        callers.add(threading.current_thread().name)

    fb.subscribe(KEYS.robots("plan"), on)
    try:
        sent = {}
        for i in range(40):
            sent[i] = time.monotonic()
            sender.publish(KEYS.robot("green", "plan"), i.to_bytes(4, "big"))
            assert i not in arrived  # the publisher (a Zenoh thread) is never held up
            time.sleep(0.002)
        deadline = time.monotonic() + 2
        while len(arrived) < 40 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        fb.close()
    delays = [arrived[i] - sent[i] for i in range(40)]
    assert min(delays) >= 0.050 and max(delays) <= 0.070 + 0.030, delays
    assert callers == {"miucb-faults"}
    print(f"real-time delay: configured 50 + U(0, 20) ms, measured {min(delays) * 1e3:.1f}.."
          f"{max(delays) * 1e3:.1f} ms")


def test_deterministic_given_the_seed():
    def heard(seed):
        _, sender, _, got = rig({"drop": 0.5, "duplicate": 0.2}, seed=seed)
        for i in range(500):
            sender.publish(KEYS.robot("green", "plan"), i.to_bytes(4, "big"))
        return [p for _, p in got]

    assert heard(7) == heard(7)
    assert heard(7) != heard(8)


# ---- what is faulted, and where ---------------------------------------------------------------

def test_world_traffic_only_with_include_world():
    _, sender, fb, got = rig({"drop": 1.0})
    sender.publish(KEYS.clock, b"tick")
    sender.publish(KEYS.robot("green", "plan"), b"p")
    assert [k for k, _ in got] == [KEYS.clock]
    _, sender, fb, got = rig({"drop": 1.0, "include_world": True})
    sender.publish(KEYS.clock, b"tick")
    assert got == [] and fb.fault_counters()["dropped"] == 1


def test_a_full_clock_asked_for_gives_the_range_rule_its_positions():
    # red's announcement was lost: the full clock it asks world/clock for carries the poses
    # a range rule needs (and no lockstep heartbeat repeats them)
    hub, sender, fb, got = rig({"range_m": 10.0})
    full = Clock(step=2, state="running", clock="lockstep",
                 poses={"red": (0.0, 0.0), "green": (30.0, 0.0), "blue": (2.0, 0.0)})
    sender.serve(KEYS.clock, lambda k, p: encode(full))
    sender.publish(KEYS.robot("green", "plan"), b"g0")  # no positions yet: the link is up
    assert decode(Clock, fb.query(KEYS.clock, b"")).poses == full.poses
    sender.publish(KEYS.robot("green", "plan"), b"g1")  # 30 m: out of range now
    sender.publish(KEYS.robot("blue", "plan"), b"b")
    assert [p for k, p in got if k != KEYS.clock] == [b"g0", b"b"]


def test_scope_robots_and_links():
    # applied at green's injector only: red hears everything
    _, sender, fb, got = rig({"drop": 1.0, "robots": ["green"]})
    sender.publish(KEYS.robot("green", "plan"), b"p")
    assert len(got) == 1
    # one directed link, green -> red: blue -> red is untouched
    _, sender, fb, got = rig({"drop": 1.0, "links": [["green", "red"]]})
    sender.publish(KEYS.robot("green", "plan"), b"g")
    sender.publish(KEYS.robot("blue", "plan"), b"b")
    assert [p for _, p in got] == [b"b"]
    # own publications looped back and state are never touched
    _, sender, fb, got = rig({"drop": 1.0})
    sender.publish(KEYS.robot("red", "plan"), b"own")
    assert len(got) == 1


def test_outbound_faults_and_state_untouched():
    hub = MemoryHub()
    fb = FaultyBus(MemoryBus(hub), "red",
                   FaultSpec(rules=[FaultRule(drop=1.0, direction="out")]), 1, KEYS,
                   clock=FakeClock(), threaded=False)
    other = MemoryBus(hub)
    got = []
    other.subscribe("miucb/m/**", lambda k, p, a: got.append(k))
    fb.publish(KEYS.robot("red", "plan"), b"x")
    fb.publish(KEYS.robot("red", "state"), b"s")
    assert got == [KEYS.robot("red", "state")]
    assert fb.fault_counters()["dropped"] == 1


def test_partition_cuts_messages_queries_and_liveliness_and_heals():
    clock = FakeClock()
    hub, sender, fb, got = rig({"partition": [["red", "blue"], ["green"]], "duration": 5},
                               clock=clock)
    green = MemoryBus(hub)
    green.serve(KEYS.robot("green", "outbox"), lambda k, p: b"green-outbox")
    sender.serve(KEYS.robot("blue", "outbox"), lambda k, p: b"blue-outbox")
    sender.serve(KEYS.step("red"), lambda k, p: b"world")
    events = []
    fb.watch(KEYS.alive_all, lambda k: events.append(("join", k)),
             lambda k: events.append(("leave", k)))
    green.declare_token(KEYS.alive("green"))
    sender.declare_token(KEYS.alive("blue"))
    sender.publish(KEYS.robot("green", "plan"), b"g")
    sender.publish(KEYS.robot("blue", "plan"), b"b")
    sender.publish(KEYS.clock, b"tick")
    assert [p for _, p in got] == [b"b", b"tick"]
    assert fb.query(KEYS.robot("green", "outbox"), b"") is None
    assert fb.query(KEYS.robot("blue", "outbox"), b"") == b"blue-outbox"
    assert fb.query(KEYS.step("red"), b"") == b"world"  # the world is not in the partition
    assert events == [("leave", KEYS.alive("green")), ("join", KEYS.alive("blue"))]
    assert fb.fault_counters()["partitioned"] == 2
    clock.t += 5.1
    fb.run_due()  # the duration is over: healed
    assert events[-1] == ("join", KEYS.alive("green"))
    sender.publish(KEYS.robot("green", "plan"), b"g2")
    assert got[-1][1] == b"g2"
    assert fb.query(KEYS.robot("green", "outbox"), b"") == b"green-outbox"


def test_range_cuts_links_by_the_clocks_positions_and_they_come_back():
    # red hears green only while they are within 10 m, by the positions the world's clock
    # carries; the world's own traffic and blue (2 m away) are never cut
    hub, sender, fb, got = rig({"range_m": 10.0})
    green = MemoryBus(hub)
    green.serve(KEYS.robot("green", "outbox"), lambda k, p: b"green-outbox")
    events = []
    fb.watch(KEYS.alive_all, lambda k: events.append(("join", k)),
             lambda k: events.append(("leave", k)))
    green.declare_token(KEYS.alive("green"))

    def tick(green_at):
        clock = Clock(step=1, state="running", clock="lockstep",
                      poses={"red": (0.0, 0.0), "green": green_at, "blue": (2.0, 0.0)})
        sender.publish(KEYS.clock, encode(clock))

    sender.publish(KEYS.robot("green", "plan"), b"g0")  # no positions yet: the link is up
    tick((6.0, 8.0))  # exactly 10 m: still in range
    sender.publish(KEYS.robot("green", "plan"), b"g1")
    tick((6.0, 8.1))  # just out of range
    sender.publish(KEYS.robot("green", "plan"), b"g2")
    sender.publish(KEYS.robot("blue", "plan"), b"b")
    assert fb.query(KEYS.robot("green", "outbox"), b"") is None
    plans = [p for k, p in got if k != KEYS.clock]
    assert plans == [b"g0", b"g1", b"b"]
    assert sum(k == KEYS.clock for k, _ in got) == 2  # the clock itself always comes through
    assert events == [("join", KEYS.alive("green")), ("leave", KEYS.alive("green"))]
    assert fb.fault_counters()["out_of_range"] == 2 and fb.fault_counters()["partitioned"] == 0
    tick((3.0, 4.0))  # back in range: the token joins again, messages and queries flow
    assert events[-1] == ("join", KEYS.alive("green"))
    sender.publish(KEYS.robot("green", "plan"), b"g3")
    assert got[-1][1] == b"g3"
    assert fb.query(KEYS.robot("green", "outbox"), b"") == b"green-outbox"


def test_range_rule_schema_and_command_line():
    assert FaultRule(range_m=12).summary() == "range 12 m"
    with pytest.raises(ValueError, match="range applies to what is received"):
        FaultRule(range_m=12, direction="out")
    with pytest.raises(ValueError):
        FaultRule(range_m=0)
    args = build_parser().parse_args(["fault", "set", "--range-m", "15"])
    assert command_from_args(args).rules[0].range_m == 15


# ---- live control -----------------------------------------------------------------------------

def test_fault_commands_set_clear_address_dedupe_and_invalid():
    hub, sender, fb, got = rig()
    ctl = MemoryBus(hub)

    def send(cmd):
        ctl.publish(KEYS.faults, encode(cmd) if isinstance(cmd, FaultCommand) else cmd)
        fb.run_due()

    send(FaultCommand(op="set", rules=[FaultRule(drop=1.0)], id="a"))
    sender.publish(KEYS.robot("green", "plan"), b"1")
    assert got == [] and fb.fault_counters()["dropped"] == 1
    send(FaultCommand(op="clear", robots=["green"], id="b"))  # not for red
    sender.publish(KEYS.robot("green", "plan"), b"2")
    assert got == []
    send(FaultCommand(op="clear", id="c"))
    send(FaultCommand(op="set", rules=[FaultRule(drop=1.0)], id="a"))  # a repeat: ignored
    sender.publish(KEYS.robot("green", "plan"), b"3")
    assert [p for _, p in got] == [b"3"]
    for junk in (b"\xc1", msgpack.packb({"v": 1, "op": "sett"}),
                 msgpack.packb({"v": 1, "op": "set", "rules": [{"drop": 0.1, "dlay": 3}]}),
                 msgpack.packb({"v": 1, "op": "set", "rules": [{"drop": 0.1, "robots": ["x"]}]}),
                 msgpack.packb({"v": 2, "op": "clear"})):
        send(junk)
    c = fb.fault_counters()
    assert c["commands"] == 2 and c["invalid_commands"] == 5
    # a command's duration applies to rules that have none
    send(FaultCommand(op="set", rules=[FaultRule(drop=1.0)], duration=2.0, id="d"))
    assert fb.rules()
    fb.clock.t += 2.5
    assert not fb.rules()


def test_signed_commands_pass_the_signing_layer_unsigned_ones_do_not():
    from miucb_world.kernel.keys import new_keys
    from miucb_world.kernel.security import SignedBus

    keys = new_keys(["red", "green"])
    ring = keys.keyring("m")
    hub = MemoryHub()
    fb = FaultyBus(SignedBus(MemoryBus(hub), "robot:red", ring), "red", FaultSpec(), 1, KEYS,
                   team=["red", "green"], clock=FakeClock(), threaded=False)
    got = []
    fb.subscribe(KEYS.robots("plan"), lambda k, p, a: got.append(p))
    green = SignedBus(MemoryBus(hub), "robot:green", ring)
    MemoryBus(hub).publish(KEYS.faults, encode(FaultCommand(op="set", id="u",
                                                            rules=[FaultRule(drop=1.0)])))
    fb.run_due()
    green.publish(KEYS.robot("green", "plan"), b"1")
    assert got == [b"1"]  # the unsigned command never reached the injector
    # a robot, or an operator without the fault role, may not send one
    for who in ("robot:green", "operator:monitor"):
        SignedBus(MemoryBus(hub), who, ring).publish(
            KEYS.faults, encode(FaultCommand(op="set", id=who, rules=[FaultRule(drop=1.0)])))
    fb.run_due()
    assert fb.fault_counters()["commands"] == 0
    SignedBus(MemoryBus(hub), "operator:fault", ring).publish(
        KEYS.faults, encode(FaultCommand(op="set", id="s", rules=[FaultRule(drop=1.0)])))
    fb.run_due()
    green.publish(KEYS.robot("green", "plan"), b"2")
    assert got == [b"1"] and fb.fault_counters()["commands"] == 1


def test_a_refused_command_is_answered_signed_with_the_reason_and_not_too_often():
    """A robot tells the sender of a command it will not obey why, on its own signed key: an
    unsigned one ("auth:unsigned"), one naming a robot the team does not have; never for a
    command addressed to others, and a few answers per id at most."""
    from miucb_agent.fault_rules import ACK_TOPIC, FaultAck
    from miucb_agent.faults import REFUSALS_PER_ID
    from miucb_world.kernel.keys import new_keys
    from miucb_world.kernel.security import SignedBus, monitor_verifier

    keys = new_keys(["red", "green"])
    ring = keys.keyring("m")
    hub = MemoryHub()
    fb = FaultyBus(SignedBus(MemoryBus(hub), "robot:red", ring), "red", FaultSpec(), 1, KEYS,
                   team=["red", "green"], clock=FakeClock(), threaded=False)
    answers: list[tuple[FaultAck, str | None]] = []
    verify = monitor_verifier(keys.roster, "m", ["red", "green"])
    MemoryBus(hub).subscribe(KEYS.robots(ACK_TOPIC), lambda k, p, a: answers.append(
        (decode(FaultAck, p), verify(k, p, a))))
    unsigned, control = MemoryBus(hub), SignedBus(MemoryBus(hub), "operator:fault", ring)
    cmd = FaultCommand(op="set", id="u1", rules=[FaultRule(drop=1.0)])
    for _ in range(REFUSALS_PER_ID + 2):  # `miucb fault` repeats a command
        unsigned.publish(KEYS.faults, encode(cmd))
        fb.run_due()
    assert len(answers) == REFUSALS_PER_ID and not fb.rules()
    ack, why = answers[0]
    assert (ack.robot, ack.id, ack.op, ack.applied) == ("red", "u1", "set", False)
    assert ack.reason.startswith("auth:unsigned: ") and why is None  # signed by red itself
    answers.clear()
    unsigned.publish(KEYS.faults, encode(cmd.model_copy(update={"id": "u2",
                                                               "robots": ["green"]})))
    unsigned.publish(KEYS.faults, b"\xc1 junk")
    fb.run_due()
    assert answers == []  # not addressed to red; not a command at all
    control.publish(KEYS.faults, encode(FaultCommand(op="clear", id="s1",
                                                     robots=["red", "blue"])))
    fb.run_due()
    assert [(a.id, a.applied, a.reason) for a, _ in answers] == [
        ("s1", False, "FaultCommand: unknown robot 'blue'")]
    answers.clear()
    control.publish(KEYS.faults, encode(FaultCommand(op="clear", id="s2")))
    fb.run_due()
    assert [(a.id, a.applied, a.reason) for a, _ in answers] == [("s2", True, "")]


def test_fault_reports_who_applied_refused_or_did_not_answer():
    """`miucb fault`'s verdict from the answers: exit 0 only if every addressed robot applied
    the command; a refusal says why and what to do; an answer that does not verify with the
    key, and silence, are said too."""
    from deploy.watch.fault import Answers
    from miucb_agent.fault_rules import FaultAck

    def ack(robot, applied=True, reason="", cmd_id="c"):
        return encode(FaultAck(robot=robot, id=cmd_id, op="set", applied=applied,
                               reason=reason))

    key = KEYS.robot
    a = Answers("c")
    a.take(key("red", "fault_ack"), ack("red"), None)
    a.take(key("green", "fault_ack"), ack("green"), None)
    a.take(key("blue", "fault_ack"), ack("blue", cmd_id="other"), None)  # another command
    assert a.complete({"red", "green"}) and not a.complete(set())
    assert a.report({"red", "green"}, 3.0) == (["applied by green, red"], [], 0)
    assert a.report({"red", "green", "blue"}, 3.0)[2] == 1  # blue never answered

    why = "auth:unsigned: no valid signature on miucb/m/control/faults"
    a = Answers("c")
    for r in ("red", "green"):
        a.take(key(r, "fault_ack"), ack(r, applied=False, reason=why), None)
    out, err, code = a.report({"red", "green"}, 3.0)
    assert code == 1 and out == []
    assert err[0] == f"miucb fault: refused by green, red: {why}"
    assert "unsigned and this mission is signed" in err[1] and "--keys DIR" in err[1]

    a = Answers("c", verify=lambda k, p, att: "auth:forged: bad signature")
    a.take(key("red", "fault_ack"), ack("red"), None)
    out, err, code = a.report({"red"}, 3.0)
    assert code == 1 and out == [] and "do not verify with this key" in err[0]

    out, err, code = Answers("c").report({"red"}, 2.0)
    assert code == 1 and err == ["miucb fault: no answer from red within 2 s (not running, or "
                                 "not reachable from this endpoint)"]
    assert "no robot answered" in Answers("c").report(set(), 2.0)[1][0]


def test_cli_builds_the_command():
    def cmd(*argv):
        return command_from_args(build_parser().parse_args(["fault", *argv]))

    c = cmd("--mission", "m", "set", "--drop", "0.3", "--delay-ms", "200", "--jitter-ms", "50",
            "--duplicate", "0.1", "--reorder", "0.1", "--partition", "red,green/blue",
            "--robots", "red,green", "--duration", "4")
    assert c.op == "set" and c.robots == ["red", "green"] and c.duration == 4
    r = c.rules[0]
    assert (r.drop, r.delay_ms, r.jitter_ms, r.duplicate, r.reorder) == (0.3, 200, 50, 0.1, 0.1)
    assert r.partition == [["red", "green"], ["blue"]]
    c = cmd("team.yaml", "set", "--drop", "0.5", "--link", "red:green")
    assert c.rules[0].links == [("red", "green")] and c.robots == ["green"]
    c = cmd("--mission", "m", "clear", "--robots", "blue")
    assert c.op == "clear" and c.robots == ["blue"] and not c.rules
    with pytest.raises(ValueError, match="at least one"):
        cmd("--mission", "m", "set")


# ---- validation -------------------------------------------------------------------------------

@pytest.mark.processes
def test_faults_section_errors_name_the_field(tmp_path, capsys):
    with pytest.raises(ScenarioError, match=r"faults\.0\.drp: Extra inputs"):
        FaultSpec.from_section([{"drp": 0.3}], "t.yaml")
    with pytest.raises(ScenarioError, match=r"faults\.1\.drop: Input should be less"):
        FaultSpec.from_section([{"drop": 0.1}, {"drop": 3}], "t.yaml")
    with pytest.raises(ScenarioError, match="faults: must be a list"):
        FaultSpec.from_section({"drop": 0.1}, "t.yaml")
    with pytest.raises(ScenarioError, match="unknown robot 'blu'"):
        FaultSpec.from_section([{"drop": 0.1, "robots": ["blu"]}], "t.yaml", ["red", "green"])
    with pytest.raises(ScenarioError, match="robots' or 'links', not both"):
        FaultSpec.from_section([{"drop": 0.1, "robots": ["red"], "links": [["red", "green"]]}])
    assert FaultSpec.from_section(None).rules == []
    team = team_file(tmp_path, faults=[{"dorp": 0.2}])
    r = subprocess.run(cli("simulate", str(team), "--quiet"), capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 2 and "faults.0.dorp: Extra inputs are not permitted" in r.stderr, \
        r.stderr


# ---- over real processes ----------------------------------------------------------------------

class States:
    """The newest StateMsg of every robot, as a Zenoh client of the mission."""

    def __init__(self, endpoint: str):
        self.last: dict[str, StateMsg] = {}
        self.lock = threading.Lock()
        end = time.monotonic() + 20
        while True:  # the world may not listen yet
            try:
                self.bus = ZenohBus(zenoh_config(mode="client", listen=[], connect=[endpoint]))
                break
            except zenoh.ZError:
                assert time.monotonic() < end, f"cannot reach {endpoint}"
                time.sleep(0.1)
        self.bus.subscribe("miucb/**/robot/*/state", self._on)

    def _on(self, key, payload, attachment):
        m = decode(StateMsg, payload)
        with self.lock:
            old = self.last.get(m.robot)
            if old is None or (m.step, m.msgs_in) >= (old.step, old.msgs_in):
                self.last[m.robot] = m

    def faults(self, robot: str) -> dict[str, int]:
        with self.lock:
            m = self.last.get(robot)
            return dict(m.faults) if m else {}

    def rejected(self, robot: str) -> dict[str, int]:
        with self.lock:
            m = self.last.get(robot)
            return dict(m.rejected) if m else {}

    def close(self):
        self.bus.close()


BASE = {
    "name": "faults-two",
    # the far target, cell (20, 20), is walled in: never confirmed, the mission runs its steps
    "map": {"size": [24, 24], "cell": 1.0,
            "obstacles": [[12, 8, 14, 16], [18, 18, 23, 20], [18, 21, 23, 23], [18, 20, 20, 21],
                          [21, 20, 23, 21]]},
    "targets": {"cells": [[8, 5], [4, 7], [20, 20]]},
    "prior": 0.02,
    "sensors": {
        "longrange": {"kind": "scout", "range": 8.0, "visibility": [[0, 0.9], [8, 0.3]],
                      "line_of_sight": True, "p_detect": 0.9, "p_false": 0.03},
        "camera": {"kind": "task", "radius": 2.0, "p_visible": 1.0, "line_of_sight": True},
    },
    "robots": [
        {"id": "red", "roles": ["scout", "task"], "start": [4.0, 4.0], "step": 2.0},
        {"id": "green", "roles": ["task"], "start": [6.5, 4.0], "step": 2.0},
    ],
    "mission": {"steps": 12, "headings": 8},
    "planner": {"horizon": 6, "iterations": 200, "rounds": 2},
}


def team_file(tmp_path, **sections):
    base = tmp_path / "base.yaml"
    base.write_text(yaml.safe_dump(BASE))
    return write_team(tmp_path, base, **sections)


@pytest.mark.processes
def test_mission_with_drops_and_delays_completes_and_confirms(tmp_path):
    # 8 steps: green confirms a target at step 3; a step whose plans or readings were dropped
    # waits a second for the pull from the sender's outbox
    team = team_file(tmp_path, faults=[{"drop": 0.3, "delay_ms": 200}], planner={"rounds": 1},
                     mission={"steps": 8})
    with Team(team, tmp_path, 1, ["red", "green"]) as t:
        t.start_world()
        t.start_agent("red")
        t.start_agent("green")
        states = States(t.endpoint)
        try:
            codes = t.wait_all(timeout=90)
            time.sleep(0.3)
        finally:
            states.close()
        logs = {n: t.log(n) for n in t.procs}
    assert all(c == 0 for c in codes.values()), (codes, logs)
    res = json.loads(t.results.read_text())
    assert res["completed"] is True and res["confirmed"] >= 1, res
    n = dropped = delayed = 0
    for robot in ("red", "green"):
        f = states.faults(robot)
        assert f, f"no state from {robot}"
        n += f["inbound"] - f["partitioned"]
        dropped += f["dropped"]
        delayed += f["delayed"]
    assert abs(dropped - 0.3 * n) <= sigma4(n, 0.3), (dropped, n)
    assert delayed == n - dropped  # every message heard came 200 ms late
    assert "fault injection at red: drop 0.3, delay 200 ms" in logs["red"]
    print(f"mission: {res['steps']} steps, {res['confirmed']}/{res['targets']} confirmed, "
          f"measured drop {dropped / n:.3f} of {n} messages, {delayed} delayed")


def fault(t: Team, *argv: str, key: Path | None = None, code: int = 0
          ) -> subprocess.CompletedProcess:
    signed = ["--keys", str(key)] if key else []
    # addressed to all: by the team file, which names the robots (`fault` ends once both have
    # answered); to --robots: by --mission alone (no robot list, the name is enough)
    where = ["--mission", "faults-two"] if "--robots" in argv else [str(t.team)]
    r = subprocess.run(cli("fault", *where, *argv, *signed, "--connect", t.endpoint),
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == code, r.stdout + r.stderr
    return r


@pytest.mark.processes
def test_live_partition_then_clear_then_drop(tmp_path):
    # long enough to outlast the checks (the team is stopped after them)
    team = team_file(tmp_path, mission={"steps": 400}, planner={"iterations": 1000})
    key = write_key_dir(tmp_path / "keys", new_keys(["red", "green"]))  # signed, as `up` makes
    with Team(team, tmp_path, 1, ["red", "green"], keys=key) as t:
        t.start_world()
        t.start_agent("red")
        t.start_agent("green")
        states = States(t.endpoint)
        try:
            # a generous bound: the first states can be slow on a loaded machine
            wait_for(lambda: states.faults("red") and states.faults("green"), 60, "states")
            for robot in ("red", "green"):
                f = states.faults(robot)
                assert f["dropped"] == f["partitioned"] == 0 and f["inbound"] > 0, f
            out = fault(t, "set", "--partition", "red/green", key=key).stdout
            assert '"partition": [["red"], ["green"]]' in out
            assert "applied by green, red" in out  # both acknowledged (signed, verified)
            wait_for(lambda: "teammate green is gone" in t.log("red")
                     and "teammate red is gone" in t.log("green"), 10, "the partition")
            wait_for(lambda: states.faults("red").get("partitioned", 0) > 0
                     and states.faults("green").get("partitioned", 0) > 0, 10, "cut messages")
            fault(t, "clear", key=key)
            wait_for(lambda: "teammate green is back" in t.log("red")
                     and "teammate red is back" in t.log("green"), 10, "the heal")
            time.sleep(0.5)
            cut = {r: states.faults(r)["partitioned"] for r in ("red", "green")}
            heard = {r: states.faults(r)["inbound"] for r in ("red", "green")}
            wait_for(lambda: all(states.faults(r)["inbound"] > heard[r] + 3
                                 for r in ("red", "green")), 15, "traffic after the heal")
            assert {r: states.faults(r)["partitioned"] for r in ("red", "green")} == cut
            # no key: green refuses it, says why, and `fault` says so (exit 1)
            unsigned = fault(t, "set", "--drop", "0.9", "--robots", "green", code=1)
            assert "goes out unsigned" in unsigned.stderr
            assert "refused by green: auth:unsigned: " in unsigned.stderr
            assert "applied by" not in unsigned.stdout
            assert "applied by red" in fault(t, "set", "--drop", "0.5", "--robots", "red",
                                             key=key).stdout
            wait_for(lambda: states.faults("red").get("dropped", 0) > 0, 15, "drops at red")
            assert states.faults("green")["dropped"] == 0  # the unsigned command changed nothing
            wait_for(lambda: states.rejected("green").get("auth:unsigned", 0) >= 1, 15,
                     "green to count the unsigned command")
            alive = {n: p.poll() is None for n, p in t.procs.items()}
        finally:
            states.close()
        logs = {n: t.log(n) for n in t.procs}
    assert all(alive.values()), (alive, logs)  # the mission went on through all of it
    assert "Traceback" not in "".join(logs.values())
