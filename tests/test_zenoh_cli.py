"""The ``miucb`` decoder of zenoh-cli (`deploy/watch/zenoh_cli_decoder.py`): every message type as
JSON, a reading's long cell lists as counts, junk as an error line; and the `zenoh` command
itself, run as a subprocess against a live signed mission (the session's watched mission,
tests/shared_mission.py), printing decoded plans and detections."""

from __future__ import annotations

import json
from importlib.metadata import EntryPoint

import msgpack
import pytest
import zenoh

from deploy.watch.samples import MODELS
from deploy.watch.zenoh_cli_decoder import decode
from miucb_agent.fault_rules import FaultAck, FaultCommand, FaultRule
from miucb_agent.protocol import ConfirmationMsg, PlanMsg, ReadingMsg, StateMsg
from miucb_world.kernel.wire import Clock, Message, Status, encode

from .shared_mission import GROUP, declared_decoders, entry_points_dir

MISSION = "paper-two-robots"
ROBOTS = ["red", "green"]
ROOT_KEY = f"miucb/{MISSION}"

# one message of every type the watching tools decode, on its key
EXAMPLES: list[tuple[str, Message]] = [
    ("world/clock", Clock(step=3, state="running", clock="lockstep", config="9b49cd9ccd844b3b",
                          poses={"red": (1.5, 2.5)}, acted=["red"])),
    ("world/status", Status(step=3, steps=40, confirmed=1, targets=3, alive=["green", "red"],
                            acted=["red"])),
    ("robot/red/plan", PlanMsg(robot="red", step=2, round=1, pose=(1.5, 2.5),
                               sequences=[[0, 1, 2], [1, 1, 0]], q=[0.75, 0.25])),
    ("robot/red/detections", ReadingMsg(robot="red", seq=3, pose=(1.5, 2.5),
                                        scout_cells=[4, 5, 6], scout_y=[True, False, False],
                                        task_empty=[7], task_hits=[8], obstacle_cells=[9])),
    ("robot/green/confirmations", ConfirmationMsg(robot="green", step=7, cells=[200])),
    ("robot/green/state", StateMsg(robot="green", roles=["task"], step=7, pose=(3.0, 20.0),
                                   distance=22.5, iterations_per_s=5400.0, plan_age_s=0.01,
                                   msgs_in=75, msgs_out=47, rejected={"auth:unsigned": 2},
                                   faults={"dropped": 3}, confirmed=1, credited=1)),
    ("robot/red/fault_ack", FaultAck(robot="red", id="3f2a", op="set", applied=False,
                                     reason="auth:unsigned: no valid signature")),
    ("control/faults", FaultCommand(op="set", rules=[FaultRule(drop=0.3)], robots=["red"],
                                    id="3f2a")),
]


def decoded(key: str, payload: bytes) -> dict:
    """What zenoh-cli prints for a sample: it calls the decoder with the sample's KeyExpr."""
    line = decode(zenoh.KeyExpr(key), payload)
    assert "\n" not in line
    return json.loads(line)


def test_every_message_type_has_an_example():
    assert {type(m) for _, m in EXAMPLES} == set(MODELS)


@pytest.mark.parametrize(("topic", "msg"), EXAMPLES, ids=[type(m).__name__ for _, m in EXAMPLES])
def test_every_message_type_decodes_to_json(topic, msg):
    key = f"{ROOT_KEY}/{topic}"
    out = decoded(key, encode(msg))
    assert out["key"] == key and out["kind"] == type(msg).__name__ and out["mission"] == MISSION
    assert "error" not in out
    assert out.get("robot") == (topic.split("/")[1] if topic.startswith("robot/") else None)
    if isinstance(msg, ReadingMsg):  # the cell lists as counts; the short ones as they are
        assert out["msg"] == {"v": 1, "robot": "red", "seq": 3, "pose": [1.5, 2.5],
                              "task_hits": [8], "obstacle_cells": [9], "n_scout_cells": 3,
                              "n_scout_hits": 1, "n_task_empty": 1}
    else:
        assert out["msg"] == msg.model_dump(mode="json")
        assert type(msg).model_validate(out["msg"]) == msg  # nothing lost


def test_a_long_reading_becomes_counts():
    """A 200x200 map's scout look: tens of kilobytes on the wire, a short line on screen."""
    n = 20_000
    msg = ReadingMsg(robot="red", seq=12, pose=(100.5, 100.5), scout_cells=list(range(n)),
                     scout_y=[i % 100 == 0 for i in range(n)], task_empty=list(range(n, n + 50)),
                     task_hits=[n + 60])
    payload = encode(msg)
    line = decode(zenoh.KeyExpr(f"{ROOT_KEY}/robot/red/detections"), payload)
    assert len(payload) > 40_000 and len(line) < 400, (len(payload), line)
    m = json.loads(line)["msg"]
    assert (m["n_scout_cells"], m["n_scout_hits"], m["n_task_empty"]) == (n, n // 100, 50)
    assert not {"scout_cells", "scout_y", "task_empty"} & set(m)
    assert m["task_hits"] == [n + 60]  # a confirmation is kept in full


def test_junk_becomes_an_error_line_never_an_exception():
    junk = b"\xc1 not msgpack"
    plan = decoded(f"{ROOT_KEY}/robot/red/plan", junk)
    assert plan["kind"] == "PlanMsg" and plan["error"] == "PlanMsg: not msgpack (FormatError)"
    assert plan["bytes"] == len(junk) and "msg" not in plan
    old = decoded(f"{ROOT_KEY}/world/status", msgpack.packb({"v": 9}))
    assert old["error"] == "Status: schema version 9, this build speaks 1"
    other = decoded(f"{ROOT_KEY}/something/else", b"hello")
    assert other["kind"] is None and other["error"] == "no schema for this key"
    # a robot's message on another robot's key
    state = next(m for t, m in EXAMPLES if t == "robot/green/state")
    wrong = decoded(f"{ROOT_KEY}/robot/red/state", encode(state))
    assert wrong["error"] == "StateMsg: robot 'green' on the key of 'red'"


def test_pyproject_declares_the_decoder():
    assert declared_decoders() == {"miucb": "deploy.watch.zenoh_cli_decoder:decode"}
    assert EntryPoint("miucb", declared_decoders()["miucb"], GROUP).load() is decode


def test_zenoh_cli_finds_the_decoder(tmp_path, monkeypatch):
    """zenoh-cli's own plugin gathering, as its `main` runs it, loads our function."""
    import zenoh_cli

    monkeypatch.syspath_prepend(str(entry_points_dir(tmp_path)))
    _, decoders = zenoh_cli.gather_plugins()
    assert decoders["miucb"].load() is decode


@pytest.mark.processes
@pytest.mark.xdist_group("watched-mission")  # the session's fixture runs once
def test_zenoh_cli_prints_a_live_missions_plans_and_detections(watched_mission):
    """`zenoh --mode client --connect ENDPOINT subscribe -k 'miucb/**' --decoder miucb` against
    a signed mission of processes (as `miucb up` makes): one JSON object per line, plans and
    detections of both robots among them, decoded with the protocol's models. The session's
    watched mission (tests/shared_mission.py): zenoh-cli subscribed before the robots started,
    and was stopped with a Ctrl-C once the mission was over (its exit is not asserted: see
    shared_mission.py)."""
    m = watched_mission
    m.check()
    out, err = m.out("zenoh"), m.err("zenoh")
    assert m.watchers["zenoh"] in (0, None), err  # exit 0, or hung in zenoh-cli's close
    # every whole line (one ended by a kill mid-write would be the last, without its newline)
    objs = [json.loads(line) for line in out.split("\n")[:-1]]
    seen = {(o.get("robot"), o["kind"]) for o in objs}
    wanted = {(r, k) for r in ROBOTS for k in ("PlanMsg", "ReadingMsg")}
    assert wanted <= seen, (sorted(seen, key=str), err)
    assert "Traceback" not in err and "failed" not in err.lower(), err
    assert not [o for o in objs if "error" in o], [o for o in objs if "error" in o][:3]
    assert all(o["key"].startswith(f"{ROOT_KEY}/") and o["mission"] == MISSION for o in objs)
    by_kind = {o["kind"]: o for o in objs}
    plan = PlanMsg.model_validate(by_kind["PlanMsg"]["msg"])  # the fields, as sent
    assert plan.sequences and abs(sum(plan.q) - 1) < 1e-6
    readings = [o for o in objs if o["kind"] == "ReadingMsg"]
    assert all(o["msg"]["robot"] == o["robot"] and "scout_cells" not in o["msg"]
               for o in readings)
    # red, the scout, reports its looks as counts; green has no scout sensor
    assert any(o["msg"]["n_scout_cells"] > 0 for o in readings if o["robot"] == "red")
    assert all(o["msg"]["n_scout_cells"] == 0 for o in readings if o["robot"] == "green")
