"""Signed team traffic: a key per process and the signed roster, SignedBus (unit tests over a
MemoryBus), revocation, the launcher's keys, real missions with an outsider process that has no
key and an insider that holds red's, and oversized payloads."""

from __future__ import annotations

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
from deploy.launch.up import mission_keys
from deploy.simulate import simulate
from miucb_world.kernel.bus import MemoryBus, MemoryHub
from miucb_world.kernel.keys import (
    KeyFileError,
    KeyPaths,
    Roster,
    key_paths,
    load_keyring,
    new_keys,
    read_private_key,
    read_roster,
    write_key_dir,
    write_roster,
)
from miucb_world.kernel.scenario import load_scenario
from miucb_world.kernel.security import (
    ReplayWindow,
    SignedBus,
    make_attachment,
    monitor_verifier,
    next_seq,
    sign,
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


def _pem_secrets(d: Path) -> list[str]:
    """The base64 bodies of every private key file under d (what must never be printed)."""
    return ["".join(p.read_text().splitlines()[1:-1]) for p in d.rglob("*.key")
            if p.name != "link.key"] + [p.read_text().strip() for p in d.rglob("link.key")]


def test_key_dir_layout_modes_and_roster(tmp_path):
    keys = new_keys(ROBOTS)
    d = write_key_dir(tmp_path / "k", keys)
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    assert stat.S_IMODE((d / "authority.key").stat().st_mode) == 0o600
    assert (d / "authority.key").read_text().startswith("-----BEGIN PRIVATE KEY-----")
    assert (d / "authority.pub").read_text().startswith("-----BEGIN PUBLIC KEY-----")
    want = {"world", "robot-red", "robot-green", "operator-monitor", "operator-record",
            "operator-fault"}
    assert {p.stem for p in (d / "ids").glob("*.key")} == want
    assert {p.stem for p in (d / "ids").glob("*.pub")} == want
    for p in (d / "ids").glob("*.key"):
        assert stat.S_IMODE(p.stat().st_mode) == 0o600
    roster = read_roster(d / "roster.json", d / "authority.pub")
    assert roster == keys.roster and roster.serial == 1 and roster.robots == ("green", "red")
    body = json.loads((d / "roster.json").read_text())
    assert set(body) == {"version", "authority", "serial", "identities", "signature"}
    ids = {m["id"]: m for m in body["identities"]}
    assert ids["operator:fault"]["roles"] == ["fault"] and ids["world"]["roles"] == ["world"]
    assert ids["robot:red"]["roles"] == ["robot"] and len(ids["robot:red"]["public_key"]) == 64
    # each process's own key matches its roster entry; only the world's is world's
    ring = load_keyring(KeyPaths.in_dir(d, "robot:red"), "robot:red", MISSION, ROBOTS)
    assert ring.private_key("robot:red") is not None and ring.private_key("world") is None
    with pytest.raises(KeyFileError, match="not the key of robot:green"):
        load_keyring(KeyPaths(d / "ids" / "robot-red.key", d / "roster.json",
                              d / "authority.pub"), "robot:green", MISSION, ROBOTS)
    with pytest.raises(KeyFileError, match="no key for robot blue"):
        load_keyring(KeyPaths.in_dir(d, "world"), "world", MISSION, [*ROBOTS, "blue"])
    with pytest.raises(KeyFileError, match="exists"):
        write_key_dir(d, new_keys(ROBOTS))
    (d / "ids" / "world.key").chmod(0o644)
    with pytest.raises(KeyFileError, match="chmod 600") as e:
        read_private_key(d / "ids" / "world.key")
    assert not any(sec in str(e.value) for sec in _pem_secrets(d))
    assert "PRIVATE" not in repr(keys) + repr(ring)


def test_roster_tampered_other_authority_or_older_is_refused(tmp_path):
    keys = new_keys(ROBOTS)
    d = write_key_dir(tmp_path / "k", keys)
    text = (d / "roster.json").read_text()
    auth = keys.authority_public
    assert Roster.parse(text, auth) == keys.roster
    # tampered: green's public key replaced by red's (so red's key would pass as green's)
    body = json.loads(text)
    ids = {m["id"]: m for m in body["identities"]}
    ids["robot:green"]["public_key"] = ids["robot:red"]["public_key"]
    with pytest.raises(KeyFileError, match="does not verify"):
        Roster.parse(json.dumps(body), auth)
    body = json.loads(text)
    body["serial"] = 7  # a higher serial, not re-signed
    with pytest.raises(KeyFileError, match="does not verify"):
        Roster.parse(json.dumps(body), auth)
    # a roster signed by another authority (claiming to be ours, or saying whose it is)
    other = new_keys(ROBOTS)
    theirs = other.roster.to_json()
    with pytest.raises(KeyFileError, match="another authority"):
        Roster.parse(theirs, auth)
    body = json.loads(theirs)
    body["authority"] = auth.hex()
    with pytest.raises(KeyFileError, match="does not verify"):
        Roster.parse(json.dumps(body), auth)
    with pytest.raises(KeyFileError, match="not a roster"):
        Roster.parse("{}", auth)
    # revocation: serial + 1; the keyring takes a newer one only, of its own authority
    ring = keys.keyring(MISSION, ROBOTS)
    revoked = keys.roster.revoke(keys.authority, "robot:green")
    assert revoked.serial == 2 and revoked.revoked == {"robot:green"}
    assert Roster.parse(revoked.to_json(), auth) == revoked
    with pytest.raises(KeyFileError, match="not this roster's authority"):
        keys.roster.revoke(other.authority, "robot:green")
    with pytest.raises(KeyFileError, match="another authority"):
        ring.update(other.roster.revoke(other.authority, "robot:red").revoke(
            other.authority, "robot:green"))
    assert ring.update(revoked) == {"robot:green"} and ring.revoked("robot:green")
    with pytest.raises(KeyFileError, match="not newer"):
        ring.update(keys.roster)  # the older roster: refused, green stays revoked
    with pytest.raises(KeyFileError, match="not newer"):
        ring.update(revoked)
    assert ring.revoked("robot:green")
    write_roster(d, revoked)
    assert read_roster(d / "roster.json", d / "authority.pub").serial == 2


def test_key_paths_from_dir_or_environment_and_the_old_single_key_refused(tmp_path):
    d = write_key_dir(tmp_path / "k", new_keys(ROBOTS))
    p = key_paths("robot:red", d, env={})
    assert p.id_key == d / "ids" / "robot-red.key" and p.roster == d / "roster.json"
    env = p.environment()
    assert key_paths("robot:red", None, env=env) == p
    assert key_paths("robot:red", None, env={}) is None
    with pytest.raises(KeyFileError, match="not set"):
        key_paths("robot:red", None, env={"MIUCB_ID_KEY": str(p.id_key)})
    with pytest.raises(KeyFileError, match="MIUCB_ID_KEY not set"):
        key_paths("world", None, env={k: v for k, v in env.items() if k != "MIUCB_ID_KEY"})
    router = key_paths("world", None, env={k: v for k, v in env.items() if k != "MIUCB_ID_KEY"},
                       need_private=False)  # a router holds no private key
    assert router.roster == p.roster and router.authority == p.authority
    for old in ({"MIUCB_KEY_FILE": "/x"}, {"MIUCB_KEY": "ab" * 32}):
        with pytest.raises(KeyFileError, match="keys new") as e:
            key_paths("robot:red", None, env=old)
        assert "ab" * 32 not in str(e.value)


@pytest.mark.processes
def test_keys_new_and_revoke_commands_never_print_a_key(tmp_path):
    team = TEAMS / "paper-two-robots.yaml"
    out = tmp_path / "keys"
    p = subprocess.run(cli("keys", "new", "-o", str(out), "--team", str(team), "--operator",
                           "ops:monitor+fault"), capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    roster = read_roster(out / "roster.json", out / "authority.pub")
    assert roster.has_role("operator:ops", "fault") and roster.has_role("operator:ops", "monitor")
    assert "operator:fault" not in roster.members and "robot:red" in roster.members
    secrets = _pem_secrets(out)
    # the authority's, world's, red's, green's, ops's private keys, and the link key
    assert len(secrets) == 6 and not any(sec in p.stdout + p.stderr for sec in secrets)
    again = subprocess.run(cli("keys", "new", "-o", str(out), "--robots", "a,b"),
                           capture_output=True, text=True, timeout=60)
    assert again.returncode == 1 and "exists" in again.stderr
    assert _pem_secrets(out) == secrets
    r = subprocess.run(cli("keys", "revoke", str(out), "robot:green"), capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    new = read_roster(out / "roster.json", out / "authority.pub")
    assert new.serial == 2 and new.revoked == {"robot:green"}
    assert not any(sec in r.stdout + r.stderr for sec in secrets)
    bad = subprocess.run(cli("world", str(team), "--key-file", str(out / "authority.key")),
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "keys new" in bad.stderr


def test_ownership_per_identity():
    ring = new_keys(ROBOTS).keyring(MISSION, ROBOTS)
    assert ring.may_write("robot:red", KEYS.robot("red", "plan"))
    assert not ring.may_write("robot:green", KEYS.robot("red", "plan"))
    assert not ring.may_write("world", KEYS.robot("red", "plan"))
    assert ring.may_write("world", KEYS.clock) and not ring.may_write("robot:red", KEYS.clock)
    assert ring.may_write("operator:fault", KEYS.faults)
    assert not ring.may_write("operator:monitor", KEYS.faults)
    assert not ring.may_write("robot:red", KEYS.faults) and not ring.may_write("world", KEYS.faults)
    assert ring.owner(KEYS.faults) == "operator:fault"
    assert not ring.may_write("robot:blue", KEYS.robot("blue", "plan"))
    assert not ring.may_write("world", "miucb/other/world/clock")
    assert ring.public_key("robot:blue") is None
    assert ring.may_query("robot:red", KEYS.step("red"))
    assert not ring.may_query("robot:green", KEYS.step("red"))
    assert not ring.may_query("world", KEYS.step("red"))
    assert ring.may_query("robot:green", KEYS.robot("red", "outbox"))
    assert not ring.may_query("world", KEYS.robot("red", "belief"))


# ---- SignedBus over a MemoryBus -----------------------------------------------------------------


class Net:
    """Three signed buses (red, green, world) and a raw one (the outsider) on one hub."""

    def __init__(self):
        self.keys = new_keys(ROBOTS)
        self.hub = MemoryHub()
        # each bus holds its own key only, and its own view of the roster
        self.bus = {who: SignedBus(MemoryBus(self.hub), who,
                                   self.keys.keyring(MISSION, ROBOTS, holds=[who]))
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
    assert genuine[2] is not None and genuine[2].startswith(b"MIUCBSIG2")
    assert len(genuine[2]) == len(b"MIUCBSIG2P") + 1 + len("robot:red") + 8 + 64
    outsider = new_keys(ROBOTS)  # another mission's keys
    own = net.keys.private

    def signed_with(secret, sender, k, payload, seq=None):
        seq = next_seq() if seq is None else seq
        return make_attachment(b"P", sender, seq, sign(secret, b"P", k, sender, seq, payload))

    cases = [
        ("auth:unsigned", key, b"no attachment", None),
        ("auth:unsigned", key, b"junk attachment", os.urandom(60)),
        ("auth:forged", key, b"random mac", make_attachment(b"P", "robot:red", next_seq(),
                                                            os.urandom(64))),
        ("auth:forged", key, b"wrong key", signed_with(outsider.private["robot:red"],
                                                       "robot:red", key, b"wrong key")),
        # an insider: red's own key, claiming to be green (on green's key) or the world
        ("auth:forged", KEYS.robot("green", "plan"), b"red as green", signed_with(
            own["robot:red"], "robot:green", KEYS.robot("green", "plan"), b"red as green")),
        ("auth:forged", KEYS.clock, b"red as world", signed_with(
            own["robot:red"], "world", KEYS.clock, b"red as world")),
        ("auth:forged", key, b"tampered", genuine[2]),  # a genuine signature, other payload
        ("auth:forged", KEYS.robot("red", "plan"), b"genuine", genuine[2]),  # other key
        ("auth:replayed", key, b"genuine", genuine[2]),  # verbatim replay
        ("auth:replayed", key, b"old", signed_with(own["robot:red"], "robot:red",
                                                   key, b"old",
                                                   time.time_ns() // 1000 - 61_000_000)),
        ("auth:wrong-sender", key, b"green for red", signed_with(
            own["robot:green"], "robot:green", key, b"green for red")),
        ("auth:wrong-sender", KEYS.clock, b"red on the world's key", signed_with(
            own["robot:red"], "robot:red", KEYS.clock, b"red on the world's key")),
        ("auth:wrong-sender", KEYS.faults, b"red's fault command", signed_with(
            own["robot:red"], "robot:red", KEYS.faults, b"red's fault command")),
        ("auth:wrong-sender", KEYS.faults, b"a monitor's fault command", signed_with(
            own["operator:monitor"], "operator:monitor", KEYS.faults, b"a monitor's")),
        ("auth:wrong-sender", key, b"unknown sender", signed_with(
            own["world"], "robot:blue", key, b"unknown sender")),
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
    att = make_attachment(b"Q", "robot:green", seq, sign(
        net.keys.private["robot:green"], b"Q", KEYS.step("green"), "robot:green", seq, b"q2"))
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
                      net.keys.keyring(MISSION, ROBOTS, holds=["world"]))
    forger = ZenohBus(zenoh_config(connect=[f"tcp/127.0.0.1:{port}"]))
    red = SignedBus(ZenohBus(zenoh_config(connect=[f"tcp/127.0.0.1:{port}"])), "robot:red",
                    net.keys.keyring(MISSION, ROBOTS, holds=["robot:red"]))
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
    assert unwrap_reply(b"MIUCBREP2\xff\xff") == (None, b"MIUCBREP2\xff\xff")


def test_monitor_verifier_flags_what_does_not_verify():
    net = Net()
    verify = monitor_verifier(net.keys.roster)  # mission taken from each key
    net.bus["robot:red"].publish(KEYS.robot("red", "plan"), b"x")
    k, p, a = net.captured[-1]
    assert verify(k, p, a) is None
    assert "replayed" in verify(k, p, a)
    assert "unsigned" in verify(k, p, None)
    assert "forged" in verify(k, b"y", a)
    assert verify("other/key", p, a) == "not a mission key"


def test_signed_bus_refuses_foreign_attachments_and_identities():
    keys = new_keys(ROBOTS)
    ring = keys.keyring(MISSION, ROBOTS)
    with pytest.raises(ValueError, match="not an identity"):
        SignedBus(MemoryBus(), "robot:blue", ring)
    with pytest.raises(ValueError, match="holds"):  # green's key is not held here
        SignedBus(MemoryBus(), "robot:green", keys.keyring(MISSION, ROBOTS, holds=["robot:red"]))
    b = SignedBus(MemoryBus(), "robot:red", ring)
    with pytest.raises(ValueError, match="owns the attachment"):
        b.publish(KEYS.robot("red", "plan"), b"x", attachment=b"mine")


def test_a_newer_roster_on_control_roster_revokes_from_the_next_message_on():
    net = Net()
    red, green, world = net.bus["robot:red"], net.bus["robot:green"], net.bus["world"]
    told = []
    world.on_revoked(told.append)
    key = KEYS.robot("red", "plan")
    red.publish(key, b"before")
    roster_key = KEYS.root + "/control/roster"
    old = net.keys.roster
    new = old.revoke(net.keys.authority, "robot:red")
    forged = new_keys(ROBOTS)  # another authority's roster, revoking green
    net.raw.publish(roster_key, forged.roster.revoke(forged.authority, "robot:green")
                    .to_json().encode())
    body = json.loads(new.to_json())
    body["identities"] = [m | {"revoked": True} for m in body["identities"]]  # tampered
    net.raw.publish(roster_key, json.dumps(body).encode())
    net.raw.publish(roster_key, old.to_json().encode())  # the same serial: nothing to do
    assert not told and not green.keyring.revoked("robot:red")
    net.raw.publish(roster_key, new.to_json().encode())  # the authority's: taken
    net.raw.publish(roster_key, new.to_json().encode())  # re-published: nothing new
    assert told == [{"robot:red"}]
    assert green.keyring.roster.serial == 2 and green.keyring.revoked("robot:red")
    red.publish(key, b"after")
    green.publish(KEYS.robot("green", "plan"), b"green goes on")
    assert [p for k, p, _ in net.got["world"] if k.endswith("/plan")] == [b"before",
                                                                          b"green goes on"]
    for who in ("robot:green", "world"):
        assert net.rejected(who) == {"auth:roster": 2, "auth:revoked": 1}, who
    # and a revoked robot's step query: refused at the world
    world.serve(KEYS.root + "/world/step/*", lambda k, p: b"ok")
    assert red.query(KEYS.step("red"), b"step") is None
    assert green.query(KEYS.step("green"), b"step") == b"ok"
    assert net.rejected("world")["auth:revoked"] == 2


def test_fuzzed_attachments_and_rosters_are_all_refused():
    """10,000 random attachments (random bytes, ours with random fields, a genuine one with
    bytes flipped or cut) on a publication, a query and a reply, and 2,000 random or mangled
    rosters: every one refused and counted, nothing delivered, no exception."""
    import random

    rnd = random.Random(29)
    net = Net()
    key = KEYS.robot("red", "plan")
    net.bus["robot:red"].publish(key, b"genuine")
    genuine = net.captured[-1][2]

    def fuzzed() -> bytes | None:
        v = rnd.randrange(5)
        if v == 0:
            return rnd.randbytes(rnd.randrange(0, 300))
        if v == 1:
            return b"MIUCBSIG2" + rnd.randbytes(rnd.randrange(0, 120))
        if v == 2:
            b = bytearray(genuine)
            for _ in range(rnd.randrange(1, 4)):
                b[rnd.randrange(len(b))] ^= 1 << rnd.randrange(8)
            return bytes(b)
        if v == 3:
            return genuine[:rnd.randrange(len(genuine))]
        sender = rnd.choice(["robot:red", "robot:green", "world", "operator:fault", "x" * 70])
        return make_attachment(b"P", sender, next_seq(), rnd.randbytes(64))

    n = 10_000
    for _ in range(n):
        net.raw.publish(key, b"genuine", attachment=fuzzed())
    for who in ("robot:green", "world"):
        assert len([p for k, p, _ in net.got[who] if k == key]) == 1
        assert sum(net.rejected(who).values()) == n, net.rejected(who)
    net.bus["world"].serve(KEYS.step("red"), lambda k, p: b"ok")
    for _ in range(500):
        assert net.raw.query(KEYS.step("red"), b"q", attachment=fuzzed()) is None
    assert sum(net.rejected("world").values()) == n + 500
    text = net.keys.roster.to_json()
    for _ in range(2000):
        b = bytearray(text.encode())
        for _ in range(rnd.randrange(1, 4)):
            b[rnd.randrange(len(b))] = rnd.randrange(32, 127)
        net.raw.publish(KEYS.root + "/control/roster", bytes(b))
    assert net.bus["world"].keyring.roster.serial == 1 and not net.bus["world"].keyring.revoked(
        "robot:red")


# ---- the launcher: secure by default ------------------------------------------------------------

# what a child got of miucb's environment, less the suite's private registry directory
SHOW_ENV = ("import os, sys, json; print(json.dumps({'argv': sys.argv[1:], 'env': "
            "{k: v for k, v in os.environ.items() if k.startswith('MIUCB') "
            "and k != 'MIUCB_RUN_DIR'}}))")


def _launch(tmp_path, teamfile, keys=None, insecure=False):
    plan = make_plan(teamfile, 1, 0, tmp_path / "out")
    plan.out_dir.mkdir(parents=True, exist_ok=True)
    plan = mission_keys(plan, keys, insecure)
    out = io.StringIO()

    def command(plan_, name, rejoin):
        from deploy.launch.plan import default_command

        argv = default_command(plan_, name, rejoin)
        return [sys.executable, "-c", SHOW_ENV, *argv[3:]]

    Launcher(plan, command_for=command, out=out, linger=0.5, grace=1.0, start_gap=0.01,
             poll=0.02, timeout=20).run()
    lines = [json.loads(line.split("| ", 1)[1]) | {"name": line.split()[0]}
             for line in out.getvalue().splitlines() if "| {" in line]
    return plan, lines, out.getvalue()


@pytest.mark.processes
def test_up_makes_the_keys_and_hands_each_child_only_its_own(tmp_path, monkeypatch):
    monkeypatch.setenv("MIUCB_KEY", "ab" * 32)  # a stray old key in the launcher's environment
    monkeypatch.setenv("MIUCB_ID_KEY", "/stray")  # and a stray key of our caller's
    team = TEAMS / "paper-two-robots.yaml"
    plan, seen, text = _launch(tmp_path, team)
    d = (tmp_path / "out" / "keys").resolve()
    assert plan.keys_dir == d
    assert stat.S_IMODE((d / "authority.key").stat().st_mode) == 0o600
    secrets = _pem_secrets(d)
    assert len(seen) == 3 and {c["name"] for c in seen} == {"world", "red", "green"}
    for child in seen:
        identity = "world" if child["name"] == "world" else f"robot-{child['name']}"
        # its own key's path, the roster's and authority.pub's, and the launcher's pid
        assert child["env"] == {"MIUCB_ID_KEY": str(d / "ids" / f"{identity}.key"),
                                "MIUCB_ROSTER": str(d / "roster.json"),
                                "MIUCB_AUTHORITY": str(d / "authority.pub"),
                                "MIUCB_SUPERVISOR": str(os.getpid())}
        assert "--insecure" not in child["argv"]
    assert not any(sec in text for sec in secrets)
    # given keys are used as they are; --insecure, or the team file, turns signing off
    given = write_key_dir(tmp_path / "given", new_keys(ROBOTS))
    plan2, seen2, _ = _launch(tmp_path / "b", team, keys=str(given))
    assert plan2.keys_dir == given.resolve() and all(
        c["env"]["MIUCB_ROSTER"] == str(given.resolve() / "roster.json") for c in seen2)
    assert not (tmp_path / "b" / "out" / "keys").exists()
    plan3, seen3, _ = _launch(tmp_path / "c", team, insecure=True)
    assert plan3.keys_dir is None and all("--insecure" in c["argv"] for c in seen3)
    insecure_team = write_team(tmp_path, team, runtime={"insecure": True})
    plan4, _, _ = _launch(tmp_path / "d", insecure_team)
    assert plan4.keys_dir is None and not (tmp_path / "d" / "out" / "keys").exists()
    (given / "ids" / "world.key").chmod(0o644)
    with pytest.raises(KeyFileError, match="chmod 600"):
        mission_keys(plan, str(given), False)
    small = write_key_dir(tmp_path / "small", new_keys(["red"]))  # no key for green
    with pytest.raises(KeyFileError, match="no key for robot green"):
        mission_keys(plan, str(small), False)


# ---- a real mission, and an outsider without the key ---------------------------------------------

OUTSIDER = textwrap.dedent(r'''
    import json, os, queue, sys, time
    import msgpack
    from miucb_world.kernel.keys import new_keys, read_private_key
    from miucb_world.kernel.security import make_attachment, next_seq, sign
    from miucb_world.kernel.zenoh_bus import ZenohBus, zenoh_config
    from miucb_world.kernel.wire import Keys, StepRequest, encode

    endpoint, mission, out, stop_at = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
    starts = json.loads(sys.argv[5])
    keys = Keys(mission)
    mine = new_keys(list(starts)).private  # NOT the mission's keys
    # an insider holds red's own key (argv[6]): it forges for green and the world only
    red_key = read_private_key(sys.argv[6]) if len(sys.argv) > 6 else None
    if red_key is not None:
        starts.pop("red")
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
            return make_attachment(kind, owner, seq, os.urandom(64)), "forged"
        if v == 3:  # signed as the owner, with another key (red's own, for the insider)
            k = red_key or mine[owner]
            return make_attachment(kind, owner, seq,
                                   sign(k, kind, key, owner, seq, payload)), "forged"
        who, k = ("robot:red", red_key) if red_key else ("world", mine["world"])
        return make_attachment(kind, who, seq, sign(k, kind, key, who, seq, payload)), \
            "wrong-sender"

    def as_world(payload):  # the world's clock, signed with a key that is not the world's
        seq = next_seq()
        k = red_key or mine["world"]
        return make_attachment(b"P", "world", seq, sign(k, b"P", keys.clock, "world", seq,
                                                        payload))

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
            clock_msg = msgpack.packb({"v": 1, "step": t + 1, "state": "running"})
            att = as_world(clock_msg)
            ours.add(att)
            bus.publish(keys.clock, clock_msg, attachment=att)
            counts["forged"] += 1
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
@pytest.mark.parametrize("who", ["outsider", "insider"])
def test_outsider_or_insider_changes_nothing(tmp_path, who):
    """An outsider with no key of the mission's, or an insider holding red's own key: every
    message forged for green or the world (and, the outsider, red), every replay and every step
    query is refused and counted, by kind, at each receiver; the mission equals simulate's."""
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", mission={"steps": 10},
                      planner={"iterations": 600, "rounds": 2})
    sc = load_scenario(team)
    keys_dir = write_key_dir(tmp_path / "keys", new_keys([r.id for r in sc.robots]))
    # poses in metres for the messages, cells from them for the grid index
    starts_m = {r.id: list(r.start) for r in sc.robots}
    seed = 3
    insider = [str(keys_dir / "ids" / "robot-red.key")] if who == "insider" else []
    with Team(team, tmp_path, seed, [r.id for r in sc.robots], keys=keys_dir) as t:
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
             str(sc.mission.steps - 2), json.dumps(starts_m), *insider],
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
    floor = 1 if who == "outsider" else 2  # the insider forges for green only
    assert sent["published"] * floor >= 30 and sent["replayed"] >= 4 and \
        sent["queries"] * floor >= 8, sent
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
    secrets = _pem_secrets(keys_dir)
    for text in [*logs.values(), t.results.read_text()]:
        assert not any(sec in text for sec in secrets)
    print(who, "sent", sent, "| red", REJECTED.search(logs["red"]).group(0)[-160:],
          "| world", world.group(0))


def _as_red(endpoint: str, mission: str, red_key: Path, plans: int, queries: int) -> None:
    """What a process still holding red's key does once red is revoked: publishes plans and
    asks for red's steps, correctly signed with red's key."""
    key = read_private_key(red_key)
    keys = Keys(mission)
    with ZenohBus(zenoh_config(mode="client", listen=[], connect=[endpoint])) as bus:
        time.sleep(0.5)  # its subscriptions and queryables are known
        for k, kind, n in ((keys.robot("red", "plan"), b"P", plans),
                           (keys.step("red"), b"Q", queries)):
            for _ in range(n):
                seq = next_seq()
                att = make_attachment(kind, "robot:red", seq,
                                      sign(key, kind, k, "robot:red", seq, b"x"))
                if kind == b"P":
                    bus.publish(k, b"x", attachment=att)
                else:
                    assert bus.query(k, b"x", timeout=0.5, attachment=att) is None
        time.sleep(0.5)


@pytest.mark.processes
def test_a_robot_revoked_mid_mission_is_refused_and_the_world_goes_on_without_it(tmp_path):
    """`miucb keys revoke DIR robot:red` published to a running lockstep mission: the world
    takes the new roster and closes its steps without red from then on (as for a departed
    robot), red leaves saying why, and everything still signed with red's key is refused
    (auth:revoked) by green and by the world."""
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", mission={"steps": 40},
                      planner={"iterations": 200, "rounds": 2},
                      runtime={"min_step_seconds": 0.3})  # paced: it runs while revoked
    sc = load_scenario(team)
    keys_dir = write_key_dir(tmp_path / "keys", new_keys(ROBOTS))
    with Team(team, tmp_path, 1, ROBOTS, keys=keys_dir) as t:
        t.start_world()
        for r in t.robots:
            t.start_agent(r)
        wait_for(lambda: "step 3/40 done" in t.log("world"), 90, "step 3")
        p = subprocess.run(cli("keys", "revoke", str(keys_dir), "robot:red", "--connect",
                               t.endpoint, "--mission", sc.name), capture_output=True,
                           text=True, timeout=60)
        assert p.returncode == 0, p.stdout + p.stderr
        assert "published roster serial 2" in p.stdout
        wait_for(lambda: "robot red revoked" in t.log("world"), 30, "the world to revoke red")
        assert t.procs["red"].wait(timeout=60) == 1, t.log("red")  # it left, saying why
        _as_red(t.endpoint, sc.name, keys_dir / "ids" / "robot-red.key", plans=5, queries=3)
        assert "mission over" not in t.log("world"), "the mission ended too early for the test"
        assert t.wait_world(timeout=120) == 0, t.log("world")
        assert t.procs["green"].wait(timeout=60) == 0, t.log("green")
        logs = {n: t.log(n) for n in ("world", "green", "red")}
    assert "robot red's key is revoked in the mission's roster: leaving" in logs["red"]
    assert "teammate red is revoked" in logs["green"]
    world = logs["world"]
    assert "roster serial 2 taken: revoked robot:red" in world
    assert "mission over after 40 steps" in world, world
    m = re.search(r"rejected messages: \d+ \(([^)]*)\)", world)
    assert m and _kinds(m.group(1)).get("auth:revoked", 0) >= 3, world
    green = REJECTED.search(logs["green"])
    assert green and _kinds(green.group(2) or "").get("auth:revoked", 0) >= 5, logs["green"]
    assert "Traceback" not in world + logs["green"] + logs["red"]
    history = json.loads(t.results.read_text())["history"]
    revoked_at = int(re.findall(r"step (\d+)/40 done", world.split("robot red revoked")[0])[-1])
    acted = [("red" in h["actions"], "green" in h["actions"]) for h in history]
    assert all(g for _, g in acted), acted  # green acted in every step
    assert all(r for r, _ in acted[:3]), acted  # red too, until it was revoked
    assert not any(r for r, _ in acted[revoked_at + 1:]), (revoked_at, acted)  # never after
    assert read_roster(keys_dir / "roster.json", keys_dir / "authority.pub").revoked == {
        "robot:red"}


@pytest.mark.processes
def test_zenoh_auth_keeps_outsiders_off_the_links(tmp_path):
    """runtime.zenoh_auth: Zenoh user/password on every link, derived from the mission's link
    key (DIR/link.key, a shared secret that only guards the links); a
    session without them cannot connect at all, one with them can."""
    import zenoh

    from miucb_world.kernel.keys import apply_zenoh_auth
    from miucb_world.kernel.zenoh_bus import ZenohBus, zenoh_config

    # long enough that the mission still runs when the two clients try to connect
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", mission={"steps": 30},
                      planner={"iterations": 300, "rounds": 2}, runtime={"zenoh_auth": True})
    sc = load_scenario(team)
    keys_dir = write_key_dir(tmp_path / "keys", new_keys(ROBOTS))
    with Team(team, tmp_path, 3, ROBOTS, keys=keys_dir) as t:
        t.link = True
        t.start_world()
        for r in t.robots:
            t.start_agent(r)
        # the world is up and the team meshed (a fixed sleep was too short on a loaded machine)
        wait_for(lambda: "step 1/30 done" in t.log("world"), 60, "the mission's first step")
        with pytest.raises(zenoh.ZError):
            ZenohBus(zenoh_config(mode="client", listen=[], connect=[t.endpoint])).close()
        cfg = zenoh_config(mode="client", listen=[], connect=[t.endpoint])
        ring = load_keyring(KeyPaths.in_dir(keys_dir, "operator:monitor"), "operator:monitor",
                            sc.name, ROBOTS, need_private=False)
        cleanup = apply_zenoh_auth(cfg, ring, "operator:monitor")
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
    keys_dir = write_key_dir(tmp_path / "keys", new_keys(ROBOTS))
    keys = Keys("paper-two-robots")
    with Team(team, tmp_path, 1, ["red"], keys=keys_dir) as t:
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
