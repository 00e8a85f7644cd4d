"""Signed team traffic: keys, SignedBus (unit tests over a MemoryBus), the launcher's mission key,
a real mission with an outsider process that has no key, and oversized payloads."""

from __future__ import annotations

import hashlib
import hmac
import io
import json
import os
import re
import stat
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from deploy.launch.plan import make_plan
from deploy.launch.supervisor import Launcher
from deploy.launch.up import mission_key
from deploy.simulate import simulate
from miucb_world.kernel.bus import MemoryBus, MemoryHub
from miucb_world.kernel.keys import (
    KeyFileError,
    Keyring,
    derive,
    load_master_key,
    new_master_key,
    read_key_file,
    write_key_file,
)
from miucb_world.kernel.scenario import load_scenario
from miucb_world.kernel.security import (
    ReplayWindow,
    SignedBus,
    _mac,
    make_attachment,
    monitor_verifier,
    next_seq,
    unwrap_reply,
    wrap_reply,
)
from miucb_world.kernel.wire import Keys
from miucb_world.kernel.zenoh_bus import ZenohBus, free_port, zenoh_config

from .conftest import TEAMS
from .procs import Team, cli, wait_for, write_team

MISSION = "sec"
KEYS = Keys(MISSION)
ROBOTS = ["red", "green"]
SHORT = dict(mission={"steps": 8}, planner={"iterations": 300, "rounds": 2})


# ---- keys ---------------------------------------------------------------------------------------


def test_key_file_is_0600_and_loaded_from_option_or_environment(tmp_path):
    path = write_key_file(tmp_path / "m.key")
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    key = read_key_file(path)
    assert len(key) == 32
    assert load_master_key(path, env={}) == key
    assert load_master_key(None, env={"MIUCB_KEY_FILE": str(path)}) == key
    assert load_master_key(None, env={"MIUCB_KEY": key.hex()}) == key
    assert load_master_key(None, env={}) is None
    with pytest.raises(KeyFileError, match="exists"):
        write_key_file(path)
    os.chmod(path, 0o644)
    with pytest.raises(KeyFileError, match="chmod 600") as e:
        read_key_file(path)
    assert key.hex() not in str(e.value)
    bad = tmp_path / "bad.key"
    bad.write_text("zz" * 32)
    bad.chmod(0o600)
    with pytest.raises(KeyFileError, match="not a hex key"):
        read_key_file(bad)
    with pytest.raises(KeyFileError, match="16 bytes") as e:
        load_master_key(None, env={"MIUCB_KEY": "ab" * 16})
    assert "ab" * 16 not in str(e.value)


@pytest.mark.processes
def test_keys_new_command_writes_a_private_key_and_never_prints_it(tmp_path):
    out = tmp_path / "mission.key"
    p = subprocess.run(cli("keys", "new", "-o", str(out)), capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0, p.stderr
    key = read_key_file(out)
    assert stat.S_IMODE(out.stat().st_mode) == 0o600
    assert key.hex() not in p.stdout + p.stderr
    again = subprocess.run(cli("keys", "new", "-o", str(out)), capture_output=True, text=True,
                           timeout=60)
    assert again.returncode == 1 and "exists" in again.stderr and read_key_file(out) == key


def test_derived_keys_and_ownership():
    master = new_master_key()
    ring = Keyring(master, MISSION, ROBOTS)
    assert ring.key("robot:red") == hmac.new(master, b"robot:red", hashlib.sha256).digest()
    assert ring.key("world") == derive(master, "world")
    assert ring.key("robot:blue") is None and master.hex() not in repr(ring)
    assert ring.owner(KEYS.robot("red", "plan")) == "robot:red"
    assert ring.owner(KEYS.clock) == "world"
    assert ring.owner(KEYS.faults) == "control"
    assert ring.owner(KEYS.robot("blue", "plan")) is None
    assert ring.owner("miucb/other/world/clock") is None
    assert ring.may_query("robot:red", KEYS.step("red"))
    assert not ring.may_query("robot:green", KEYS.step("red"))
    assert not ring.may_query("world", KEYS.step("red"))
    assert ring.may_query("robot:green", KEYS.robot("red", "outbox"))
    assert not ring.may_query("world", KEYS.robot("red", "belief"))


# ---- SignedBus over a MemoryBus -----------------------------------------------------------------


class Net:
    """Three signed buses (red, green, world) and a raw one (the outsider) on one hub."""

    def __init__(self):
        self.master = new_master_key()
        self.hub = MemoryHub()
        self.ring = Keyring(self.master, MISSION, ROBOTS)
        self.bus = {who: SignedBus(MemoryBus(self.hub), who, self.ring)
                    for who in ("robot:red", "robot:green", "world")}
        self.raw = MemoryBus(self.hub)
        self.got: dict[str, list] = {who: [] for who in self.bus}
        for who, b in self.bus.items():
            b.subscribe(KEYS.root + "/**",
                        lambda k, p, a, who=who: self.got[who].append((k, p, a)))
        self.captured: list = []
        self.raw.subscribe(KEYS.root + "/**", lambda k, p, a: self.captured.append((k, p, a)))

    def rejected(self, who: str) -> dict[str, int]:
        return self.bus[who].rejections()


def test_signed_publications_arrive_and_forgeries_do_not():
    net = Net()
    key = KEYS.robot("red", "detections")
    net.bus["robot:red"].publish(key, b"genuine")
    assert net.got["robot:green"] == [(key, b"genuine", None)]  # the attachment is consumed
    assert net.got["world"] == [(key, b"genuine", None)]
    genuine = net.captured[-1]
    assert genuine[2] is not None and genuine[2].startswith(b"MIUCBSIG1")
    outsider_ring = Keyring(new_master_key(), MISSION, ROBOTS)  # the wrong master key

    def signed_with(secret, sender, k, payload, seq=None):
        seq = next_seq() if seq is None else seq
        return make_attachment(b"P", sender, seq, _mac(secret, b"P", k, sender, seq, payload))

    cases = [
        ("auth:unsigned", key, b"no attachment", None),
        ("auth:unsigned", key, b"junk attachment", os.urandom(60)),
        ("auth:forged", key, b"random mac", make_attachment(b"P", "robot:red", next_seq(),
                                                            os.urandom(32))),
        ("auth:forged", key, b"wrong key", signed_with(outsider_ring.key("robot:red"),
                                                       "robot:red", key, b"wrong key")),
        ("auth:forged", key, b"tampered", genuine[2]),  # a genuine signature, other payload
        ("auth:forged", KEYS.robot("red", "plan"), b"genuine", genuine[2]),  # other key
        ("auth:replayed", key, b"genuine", genuine[2]),  # verbatim replay
        ("auth:replayed", key, b"old", signed_with(net.ring.key("robot:red"), "robot:red",
                                                   key, b"old",
                                                   time.time_ns() // 1000 - 61_000_000)),
        ("auth:wrong-sender", key, b"green for red", signed_with(
            net.ring.key("robot:green"), "robot:green", key, b"green for red")),
        ("auth:wrong-sender", KEYS.clock, b"red as the world", signed_with(
            net.ring.key("robot:red"), "robot:red", KEYS.clock, b"red as the world")),
        ("auth:wrong-sender", key, b"unknown sender", signed_with(
            net.ring.key("world"), "robot:blue", key, b"unknown sender")),
        ("auth:oversize", key, b"\0" * (1 << 20 | 1), None),
    ]
    for _kind, k, payload, att in cases:
        net.raw.publish(k, payload, attachment=att)
    want: dict[str, int] = {}
    for kind, *_ in cases:
        want[kind] = want.get(kind, 0) + 1
    for who in ("robot:green", "world"):
        assert len(net.got[who]) == 1, net.got[who]  # only the genuine one
        assert net.rejected(who) == want
    assert net.bus["world"].counters()["auth_rejected"] == len(cases)


def test_replay_window_orders_and_limits():
    w = ReplayWindow(window_s=60)
    now = 1_000_000_000_000
    assert w.accept("robot:red", now, now) is None
    assert w.accept("robot:red", now - 5_000_000, now) is None  # reordered, within the window
    assert "already seen" in w.accept("robot:red", now, now)
    assert "older" in w.accept("robot:red", now - 61_000_000, now)  # older than the window
    assert "future" in w.accept("robot:red", now + 61_000_000, now)
    assert w.accept("robot:green", now, now) is None  # per sender
    later = now + 120_000_000  # the newest seen moves the window along
    assert w.accept("robot:red", later, later) is None
    assert "older" in w.accept("robot:red", now + 1, later)
    small = ReplayWindow(window_s=60, max_tracked=3)
    for i in range(10):
        assert small.accept("robot:red", now + i, now) is None
    assert small.accept("robot:red", now + 2, now) is not None  # evicted: refused, not re-fused
    # per key: an older message never seen here (sent before this receiver subscribed, say) is
    # a replay on the key it came on, and still fine on another key (other topics interleave)
    k = ReplayWindow(window_s=60)
    assert k.accept("world", now, now, key="w/clock") is None
    assert "not newer" in k.accept("world", now - 1_000_000, now, key="w/clock")
    assert k.accept("world", now - 2_000_000, now, key="w/status") is None
    assert k.accept("world", now + 1, now, key="w/clock") is None


def test_signed_queries_and_replies():
    net = Net()
    served = []

    def step(key, payload):
        served.append(payload)
        return b"reply to " + payload

    grabbed = []  # a spy queryable, declared first: it sees green's query, answers nothing
    spy = MemoryBus(net.hub)
    spy.serve(KEYS.step("green"), lambda k, p, a: grabbed.append((k, p, a)), with_attachment=True)
    net.bus["world"].serve(KEYS.root + "/world/step/*", step)
    red, green = net.bus["robot:red"], net.bus["robot:green"]
    assert red.query(KEYS.step("red"), b"red acts") == b"reply to red acts"
    # green may not act for red: the world refuses, green gets nothing
    assert green.query(KEYS.step("red"), b"green acts for red") is None
    # an outsider's unsigned query, and a replayed genuine one (captured by a fake queryable)
    assert net.raw.query(KEYS.step("red"), b"outsider") is None
    assert green.query(KEYS.step("green"), b"green acts") == b"reply to green acts"
    (k, p, a), = grabbed  # the spy saw the query (and answered nothing)
    assert net.raw.query(k, p, attachment=a) is None  # replayed: refused
    assert served == [b"red acts", b"green acts"]
    assert net.rejected("world") == {"auth:wrong-sender": 1, "auth:unsigned": 1,
                                     "auth:replayed": 1}


def test_forged_and_replayed_replies_are_refused():
    net = Net()
    red, green, world = net.bus["robot:red"], net.bus["robot:green"], net.bus["world"]
    # a fake world answering red's step query, unsigned
    fake = MemoryBus(net.hub)
    fake.serve(KEYS.step("red"), lambda k, p: b"unsigned answer")
    assert red.query(KEYS.step("red"), b"q1") is None
    # a genuine signed reply of the world to one query of green's (captured on the wire) ...
    decl = world.serve(KEYS.step("green"), lambda k, p: b"genuine " + p)
    seq = next_seq()
    att = make_attachment(b"Q", "robot:green", seq, _mac(
        net.ring.key("robot:green"), b"Q", KEYS.step("green"), "robot:green", seq, b"q2"))
    raw_reply = MemoryBus(net.hub).query(KEYS.step("green"), b"q2", attachment=att)
    ratt, body = unwrap_reply(raw_reply)
    assert body == b"genuine q2" and ratt is not None
    # ... replayed by a fake world to green's next query: bound to the first query, refused;
    # and the same reply with its body changed
    decl.undeclare()
    answers = [raw_reply, wrap_reply(ratt, b"genuine q4")]
    MemoryBus(net.hub).serve(KEYS.step("green"), lambda k, p: answers.pop(0))
    assert green.query(KEYS.step("green"), b"q3") is None
    assert green.query(KEYS.step("green"), b"genuine q4"[8:]) is None
    assert red.rejections() == {"auth:unsigned": 1}
    assert green.rejections() == {"auth:forged": 2}


def test_a_forged_reply_early_or_late_does_not_hide_the_genuine_one():
    """Every reply is looked at, so an outsider's queryable on the same key cannot make the
    query fail by answering first (memory bus: declared first) or last (Zenoh: by default a
    get keeps only the last reply; the querier asks for every reply, unconsolidated)."""
    net = Net()
    MemoryBus(net.hub).serve(KEYS.step("red"), lambda k, p: b"forged, and first")
    net.bus["world"].serve(KEYS.step("red"), lambda k, p: b"genuine " + p)
    assert net.bus["robot:red"].query(KEYS.step("red"), b"q") == b"genuine q"
    assert net.bus["robot:red"].rejections() == {"auth:unsigned": 1}

    port = free_port()
    world = SignedBus(ZenohBus(zenoh_config(listen=[f"tcp/127.0.0.1:{port}"])), "world",
                      net.ring)
    forger = ZenohBus(zenoh_config(connect=[f"tcp/127.0.0.1:{port}"]))
    red = SignedBus(ZenohBus(zenoh_config(connect=[f"tcp/127.0.0.1:{port}"])), "robot:red",
                    net.ring)
    try:
        delay = {"forger": 0.0, "world": 0.0}

        def late(who, answer):
            def handler(k, p):
                time.sleep(delay[who])
                return answer(p)
            return handler

        world.serve(KEYS.step("red"), late("world", lambda p: b"genuine " + p))
        forger.serve(KEYS.step("red"), late("forger", lambda p: b"junk"))
        time.sleep(0.5)  # declarations propagate
        for order in ({"forger": 0.1, "world": 0.0}, {"forger": 0.0, "world": 0.3}):
            delay.update(order)
            for i in range(5):
                assert red.query(KEYS.step("red"), b"%d" % i, timeout=2.0) == b"genuine %d" % i
        assert red.rejections().get("auth:unsigned", 0) >= 5  # at least the early forgeries
    finally:
        for b in (red, forger, world):
            b.close()


def test_reply_envelope_round_trip():
    assert unwrap_reply(wrap_reply(b"att", b"body")) == (b"att", b"body")
    assert unwrap_reply(b"plain") == (None, b"plain")
    assert unwrap_reply(b"MIUCBREP1\xff\xff") == (None, b"MIUCBREP1\xff\xff")


def test_monitor_verifier_flags_what_does_not_verify():
    net = Net()
    verify = monitor_verifier(net.master)  # mission taken from each key
    net.bus["robot:red"].publish(KEYS.robot("red", "plan"), b"x")
    k, p, a = net.captured[-1]
    assert verify(k, p, a) is None
    assert "replayed" in verify(k, p, a)
    assert "unsigned" in verify(k, p, None)
    assert "forged" in verify(k, b"y", a)
    assert verify("other/key", p, a) == "not a mission key"


def test_signed_bus_refuses_foreign_attachments_and_identities():
    ring = Keyring(new_master_key(), MISSION, ROBOTS)
    with pytest.raises(ValueError, match="not an identity"):
        SignedBus(MemoryBus(), "robot:blue", ring)
    b = SignedBus(MemoryBus(), "robot:red", ring)
    with pytest.raises(ValueError, match="owns the attachment"):
        b.publish(KEYS.robot("red", "plan"), b"x", attachment=b"mine")


# ---- the launcher: secure by default ------------------------------------------------------------

# what a child got of miucb's environment, less the suite's private registry directory
SHOW_ENV = ("import os, sys, json; print(json.dumps({'argv': sys.argv[1:], 'env': "
            "{k: v for k, v in os.environ.items() if k.startswith('MIUCB') "
            "and k != 'MIUCB_RUN_DIR'}}))")


def _launch(tmp_path, teamfile, key_file=None, insecure=False):
    plan = make_plan(teamfile, 1, 0, tmp_path / "out")
    plan.out_dir.mkdir(parents=True, exist_ok=True)
    plan = mission_key(plan, key_file, insecure)
    out = io.StringIO()

    def command(plan_, name, rejoin):
        from deploy.launch.plan import default_command

        argv = default_command(plan_, name, rejoin)
        return [sys.executable, "-c", SHOW_ENV, *argv[3:]]

    Launcher(plan, command_for=command, out=out, linger=0.5, grace=1.0, start_gap=0.01,
             poll=0.02, timeout=20).run()
    lines = [json.loads(line.split("| ", 1)[1]) for line in out.getvalue().splitlines()
             if "| {" in line]
    return plan, lines


@pytest.mark.processes
def test_up_makes_a_private_mission_key_and_passes_it_in_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("MIUCB_KEY", "ab" * 32)  # a stray key in the launcher's environment
    team = TEAMS / "paper-two-robots.yaml"
    plan, seen = _launch(tmp_path, team)
    assert plan.key_file == (tmp_path / "out" / "mission.key").resolve()
    assert stat.S_IMODE(plan.key_file.stat().st_mode) == 0o600
    key = read_key_file(plan.key_file).hex()
    assert len(seen) == 3
    for child in seen:
        # the key file's path, not the stray key; and the launcher's pid (children die with it)
        assert child["env"] == {"MIUCB_KEY_FILE": str(plan.key_file),
                                "MIUCB_SUPERVISOR": str(os.getpid())}
        assert key not in " ".join(child["argv"]) and "--insecure" not in child["argv"]
    # a given key file is used as it is; --insecure, or the team file, turns signing off
    given = write_key_file(tmp_path / "given.key")
    plan2, seen2 = _launch(tmp_path / "b", team, key_file=str(given))
    assert plan2.key_file == given.resolve() and all(
        c["env"]["MIUCB_KEY_FILE"] == str(given.resolve()) for c in seen2)
    plan3, seen3 = _launch(tmp_path / "c", team, insecure=True)
    assert plan3.key_file is None and all("--insecure" in c["argv"] for c in seen3)
    insecure_team = write_team(tmp_path, team, runtime={"insecure": True})
    plan4, _ = _launch(tmp_path / "d", insecure_team)
    assert plan4.key_file is None and not (tmp_path / "d" / "out" / "mission.key").exists()
    loose = tmp_path / "loose.key"
    write_key_file(loose).chmod(0o644)
    with pytest.raises(KeyFileError, match="chmod 600"):
        mission_key(plan, str(loose), False)


# ---- a real mission, and an outsider without the key ---------------------------------------------

OUTSIDER = textwrap.dedent(r'''
    import json, os, queue, sys, time
    import msgpack
    from miucb_world.kernel.keys import Keyring, new_master_key
    from miucb_world.kernel.security import _mac, make_attachment, next_seq
    from miucb_world.kernel.zenoh_bus import ZenohBus, zenoh_config
    from miucb_world.kernel.wire import Keys, StepRequest, encode

    endpoint, mission, out, stop_at = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
    starts = json.loads(sys.argv[5])
    keys = Keys(mission)
    mine = Keyring(new_master_key(), mission, list(starts))  # NOT the mission's key
    clock = {"step": -1, "state": None}
    captured = queue.Queue()
    REPLAY = ("/plan", "/detections", "/confirmations", "/world/clock")

    ours = set()  # attachments this process sent (its forgeries and its replays)

    def on_sample(key, payload, att):
        if key == keys.clock:
            c = msgpack.unpackb(payload)
            clock["step"], clock["state"] = c["step"], c["state"]
        if att is not None and att not in ours and key.endswith(REPLAY):
            ours.add(att)  # each genuine message is replayed once
            captured.put((key, payload, att))

    counts = {"unsigned": 0, "forged": 0, "wrong-sender": 0, "replayed": 0,
              "queries": 0, "published": 0}
    n = 0

    def attachment(kind, key, payload):
        """unsigned / junk / random MAC / signed with the wrong key / a sender that may not."""
        global n
        n += 1
        v = n % 5
        seq = next_seq()
        if v == 0:
            return None, "unsigned"
        if v == 1:
            return os.urandom(48), "unsigned"
        owner = "robot:" + key.split("/")[-2] if "/robot/" in key else (
            "robot:" + key.rsplit("/", 1)[-1])
        if v == 2:
            return make_attachment(kind, owner, seq, os.urandom(32)), "forged"
        if v == 3:
            return make_attachment(kind, owner, seq,
                                   _mac(mine.key(owner), kind, key, owner, seq, payload)), "forged"
        return make_attachment(kind, "world", seq,
                               _mac(mine.key("world"), kind, key, "world", seq, payload)), \
            "wrong-sender"

    bus = ZenohBus(zenoh_config(mode="peer", listen=["tcp/127.0.0.1:0"], connect=[endpoint]))
    try:
        bus.subscribe(keys.root + "/**", on_sample)
        deadline = time.monotonic() + 60
        while not (clock["state"] == "running" and clock["step"] >= 1):
            assert time.monotonic() < deadline, "the mission never started"
            time.sleep(0.01)
        while clock["step"] < stop_at and clock["state"] == "running":
            t = clock["step"]
            for robot, (x, y) in starts.items():
                cells = [int(y) * 20 + int(x)]
                forged = {
                    "detections": {"v": 1, "robot": robot, "seq": t, "pose": [x, y],
                                   "scout_cells": [], "scout_y": [], "task_empty": [],
                                   "task_hits": cells},
                    "confirmations": {"v": 1, "robot": robot, "step": t, "cells": cells},
                    "plan": {"v": 1, "robot": robot, "step": t - 1, "round": 0, "pose": [x, y],
                             "sequences": [[0]], "q": [1.0]},
                }
                for topic, msg in forged.items():
                    key = keys.robot(robot, topic)
                    payload = msgpack.packb(msg)
                    att, kind = attachment(b"P", key, payload)
                    ours.add(att)
                    bus.publish(key, payload, attachment=att)
                    counts[kind] += 1
                    counts["published"] += 1
            while True:  # replay everything genuine captured so far, verbatim
                try:
                    key, payload, att = captured.get_nowait()
                except queue.Empty:
                    break
                bus.publish(key, payload, attachment=att)
                counts["replayed"] += 1
            for robot in starts:  # act for a robot it does not own
                req = encode(StepRequest(robot=robot, step=t, action=0))
                att, _ = attachment(b"Q", keys.step(robot), req)
                assert bus.query(keys.step(robot), req, timeout=0.5, attachment=att) is None
                counts["queries"] += 1
            time.sleep(0.01)
    finally:
        bus.close()
        with open(out, "w") as f:
            json.dump(counts, f)
''')

REJECTED = re.compile(r"mission over at step \d+: .* (\d+) rejected(?: \(([^)]*)\))?")


def _kinds(text: str) -> dict[str, int]:
    return {k: int(v) for k, v in (p.rsplit(" ", 1) for p in text.split(", ") if p)}


@pytest.mark.processes
def test_outsider_without_the_key_changes_nothing(tmp_path):
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", mission={"steps": 10},
                      planner={"iterations": 600, "rounds": 2})
    sc = load_scenario(team)
    key_file = write_key_file(tmp_path / "mission.key")
    # poses in metres for the messages, cells from them for the grid index
    starts_m = {r.id: list(r.start) for r in sc.robots}
    seed = 3
    with Team(team, tmp_path, seed, [r.id for r in sc.robots],
              env={"MIUCB_KEY_FILE": str(key_file)}) as t:
        t.start_world()
        for r in t.robots:
            t.start_agent(r)
        script = OUTSIDER.replace("int(y) * 20 + int(x)",
                                  f"int(y / {sc.map.cell}) * {sc.map.size[0]} + "
                                  f"int(x / {sc.map.cell})")
        counts_file = tmp_path / "outsider.json"
        env = {k: v for k, v in os.environ.items() if not k.startswith("MIUCB")}
        outsider = subprocess.Popen(
            [sys.executable, "-c", script, t.endpoint, sc.name, str(counts_file),
             str(sc.mission.steps - 2), json.dumps(starts_m)],
            stdout=open(tmp_path / "outsider.log", "wb"), stderr=subprocess.STDOUT,  # noqa: SIM115
            env=env, start_new_session=True)
        t.procs["outsider"] = outsider
        codes = t.wait_all(timeout=150)
        logs = {n: (tmp_path / f"{n}.log").read_text() for n in t.procs}
    assert all(c == 0 for c in codes.values()), (codes, logs)
    results = json.loads(t.results.read_text())
    sim = json.loads(json.dumps(simulate(sc, seed).to_json()))
    assert results["history"] == sim["history"]
    assert results["confirmations"] == sim["confirmations"]
    for k in ("steps", "confirmed", "fraction", "distance", "reward_per_distance", "targets"):
        assert results[k] == sim[k], k
    sent = json.loads(counts_file.read_text())
    # floors that show the attack ran: how many genuine messages it captured to replay depends
    # on when its session joined (14 in a suite beside an experiment on both cores); every one
    # of them is accounted for exactly below
    assert sent["published"] >= 60 and sent["replayed"] >= 8 and sent["queries"] >= 20, sent
    for robot in ("red", "green"):
        m = REJECTED.search(logs[robot])
        assert m, logs[robot]
        got = _kinds(m.group(2) or "")
        # every forged publication reached both agents (each subscribes to every robot's
        # plans, detections and confirmations) and was counted there, by kind
        for kind in ("unsigned", "forged", "wrong-sender", "replayed"):
            assert got.get(f"auth:{kind}", 0) == sent[kind], (robot, kind, got, sent)
        assert int(m.group(1)) == sum(got.values()) == sum(
            sent[k] for k in ("unsigned", "forged", "wrong-sender", "replayed"))
        assert not any(not k.startswith("auth:") for k in got), got  # nothing got further
    world = re.search(r"rejected messages: (\d+) \(([^)]*)\)", logs["world"])
    assert world, logs["world"]
    assert int(world.group(1)) == sent["queries"], (world.group(0), sent)
    key_hex = read_key_file(key_file).hex()
    for text in [*logs.values(), t.results.read_text()]:
        assert key_hex not in text
    print("outsider sent", sent, "| red", REJECTED.search(logs["red"]).group(0)[-160:],
          "| world", world.group(0))


@pytest.mark.processes
def test_zenoh_auth_keeps_outsiders_off_the_links(tmp_path):
    """runtime.zenoh_auth: Zenoh user/password on every link, derived from the mission key; a
    session without them cannot connect at all, one with them can."""
    import zenoh

    from miucb_world.kernel.keys import apply_zenoh_auth
    from miucb_world.kernel.zenoh_bus import ZenohBus, zenoh_config

    # long enough that the mission still runs when the two clients try to connect
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", mission={"steps": 30},
                      planner={"iterations": 300, "rounds": 2}, runtime={"zenoh_auth": True})
    sc = load_scenario(team)
    key_file = write_key_file(tmp_path / "mission.key")
    with Team(team, tmp_path, 3, ROBOTS, env={"MIUCB_KEY_FILE": str(key_file)}) as t:
        t.start_world()
        for r in t.robots:
            t.start_agent(r)
        # the world is up and the team meshed (a fixed sleep was too short on a loaded machine)
        wait_for(lambda: "step 1/30 done" in t.log("world"), 60, "the mission's first step")
        with pytest.raises(zenoh.ZError):
            ZenohBus(zenoh_config(mode="client", listen=[], connect=[t.endpoint])).close()
        cfg = zenoh_config(mode="client", listen=[], connect=[t.endpoint])
        cleanup = apply_zenoh_auth(cfg, Keyring(read_key_file(key_file), sc.name, ROBOTS),
                                   "control")
        try:
            ZenohBus(cfg).close()  # the right credentials: connects
        finally:
            cleanup()
        codes = t.wait_all(timeout=90)
        logs = {n: t.log(n) for n in t.procs}
    assert all(c == 0 for c in codes.values()), (codes, logs)
    results = json.loads(t.results.read_text())
    assert results["history"] == json.loads(json.dumps(simulate(sc, 3).to_json()))["history"]


# ---- oversized payloads -------------------------------------------------------------------------

BIG = textwrap.dedent(r'''
    import sys, time
    from miucb_world.kernel.zenoh_bus import ZenohBus, zenoh_config
    endpoint, plan_key, step_key, rounds = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
    big, over = b"\x00" * (50 << 20), b"\x00" * ((1 << 20) + 1000)
    with ZenohBus(zenoh_config(mode="peer", listen=["tcp/127.0.0.1:0"],
                               connect=[endpoint])) as bus:
        time.sleep(1.0)
        for _ in range(rounds):
            bus.publish(plan_key, big)
            print("big query reply:", bus.query(step_key, big, timeout=2.0), flush=True)
            time.sleep(0.5)
        # just over the application's limit, under Zenoh's: refused by the SignedBus
        bus.publish(plan_key, over)
        print("over query reply:", bus.query(step_key, over, timeout=2.0), flush=True)
        time.sleep(1.0)
''')


def rss_kib(pid: int) -> tuple[int, int]:
    text = Path(f"/proc/{pid}/status").read_text()
    get = lambda k: int(re.search(rf"^{k}:\s+(\d+) kB", text, re.M).group(1))  # noqa: E731
    return get("VmRSS"), get("VmHWM")


@pytest.mark.processes
def test_oversized_payloads_are_rejected_without_growing(tmp_path):
    """50 MB publications and step queries: Zenoh itself drops them (our processes set
    `transport/link/rx/max_message_size` to what the mission needs), before reassembly; a
    payload just over the 1 MiB message limit gets through Zenoh and is refused by the
    SignedBus (auth:oversize). Neither process grows by more than a few MiB."""
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", runtime={
        "startup_timeout": 120})
    key_file = write_key_file(tmp_path / "mission.key")
    keys = Keys("paper-two-robots")
    with Team(team, tmp_path, 1, ["red"], env={"MIUCB_KEY_FILE": str(key_file)}) as t:
        world = t.start_world()
        agent = t.start_agent("red")  # green never comes: both wait, idle
        deadline = time.monotonic() + 30
        while "agent red up" not in t.log("red") or "robot red joined" not in t.log("world"):
            assert time.monotonic() < deadline, (t.log("world"), t.log("red"))
            time.sleep(0.1)
        time.sleep(1.0)
        procs = (("world", world), ("red", agent))
        before = {n: rss_kib(p.pid) for n, p in procs}
        p = subprocess.run([sys.executable, "-c", BIG, t.endpoint, keys.robot("green", "plan"),
                            keys.step("red"), "3"], capture_output=True, text=True, timeout=60)
        assert p.returncode == 0, p.stdout + p.stderr
        assert p.stdout.count("query reply: None") == 4, p.stdout
        time.sleep(1.0)
        after = {n: rss_kib(q.pid) for n, q in procs}
        assert world.poll() is None and agent.poll() is None
        logs = {n: t.log(n) for n, _ in procs}
    print("RSS (VmRSS, VmHWM) KiB before:", before, "after 3 x 50 MB + 1 MiB:", after)
    for n, _ in procs:
        assert after[n][0] - before[n][0] < 32 << 10, (n, before, after)  # RSS: < 32 MiB more
        assert after[n][1] - before[n][1] < 40 << 10, (n, before, after)  # peak: no 50 MB copy
    assert "rejected auth:oversize: 1049576 bytes on miucb/paper-two-robots/robot/green/plan" \
        in logs["red"]
    assert "rejected auth:oversize: 1049576 bytes on miucb/paper-two-robots/world/step/red" \
        in logs["world"]
    assert "Traceback" not in "".join(logs.values())
