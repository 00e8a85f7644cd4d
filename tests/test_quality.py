"""The plan-quality bench's machinery: probe states, the exact judge, the reference search."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest

from deploy.bench import quality
from deploy.bench.probes import load_states, probe_states, save_states, scenario_digest, stored_path
from deploy.bench.quality import Scorer, fresh_planner, probe, reference

from .conftest import small_scenario

pytestmark = pytest.mark.slow  # probe missions, fresh planners per seed, reference searches


def test_probe_states_and_exhaustive_reference():
    sc = small_scenario(mission={"steps": 12}, planner={"horizon": 3, "iterations": 60})
    states = probe_states(sc)
    assert [s.label for s in states] == ["start", "mid", "late"]
    assert states[0].step == 0 and states[2].step > states[0].step
    for st in states:
        assert st.plans  # every teammate's plan for this very step is held
        assert all(p.step == st.step for p in st.plans)
    st = states[0]
    pl = fresh_planner(sc, st, 0)
    score = Scorer(pl)
    ref, how = reference(pl, score)
    assert how == "exhaustive"  # 8^3 sequences
    # brute force: every legal sequence from the root, scored the same way
    best: dict[int, float] = {}
    for seq in itertools.product(range(sc.mission.headings), repeat=pl.max_depth):
        if len(pl.motion.rollout_poses(pl.root_pose, seq)) < len(seq):
            continue
        best[seq[0]] = max(best.get(seq[0], -math.inf), score(seq))
    assert {m: v for m, (v, _) in ref.items()} == best


def test_probe_figures_are_shares_of_the_reference():
    sc = small_scenario(mission={"steps": 12}, planner={"horizon": 3, "iterations": 60})
    st = probe_states(sc)[1]
    r = probe(sc, st, seeds=3, budgets=(20, 200))
    assert r["reference"] > 0 and len(r["rows"]) == 2
    for row in r["rows"]:
        assert 0 <= row["worst_ratio"] <= row["mean_ratio"] <= 1.0 + 1e-12
        assert 1 / 3 <= row["agree"] <= 1 and 0 < row["max_q"] <= 1
    assert r["resamples"] > 0 and 0 <= r["x_changed"] <= r["resamples"]
    lines = quality.summary([{**r, "row": "small", "team_budget": 200}])
    assert lines[1].startswith("small / mid")


def test_stored_probe_states_round_trip_and_plan_alike(tmp_path):
    """A state read back from its file is the state that was stored: the same planner seed
    plans the same sequences and q on both; a state is refused for another scenario."""
    sc = small_scenario(mission={"steps": 12}, planner={"horizon": 3, "iterations": 60})
    states = probe_states(sc)
    save_states(tmp_path / "s.npz", sc, states)
    back = load_states(tmp_path / "s.npz", sc)
    assert [s.label for s in back] == [s.label for s in states]
    for a, b in zip(states, back, strict=True):
        assert (a.robot, a.step, a.pose, a.plans, a.moved) == (b.robot, b.step, b.pose, b.plans,
                                                             b.moved)
        pa, pb = fresh_planner(sc, a, 3), fresh_planner(sc, b, 3)
        pa.iterate(150)
        pb.iterate(150)
        assert (pa.X, pa.q) == (pb.X, pb.q)
    other = sc.with_overrides(mission={"steps": 13})
    with pytest.raises(ValueError, match="another scenario"):
        load_states(tmp_path / "s.npz", other)


def test_the_shipped_probe_states_load_for_their_rows():
    """`miucb bench` and `--quality` read these; a schema change that made them "another
    scenario" broke both (mission.end_when_all_confirmed, whose default is what they were made
    with)."""
    for row, sc in quality.quality_rows():
        states = load_states(stored_path(row), sc)
        assert [s.label for s in states] == ["start", "mid", "late"]


def _stored_dump(path) -> dict:
    """The scenario dump a stored-states file holds."""
    with np.load(path) as z:
        return json.loads(z["meta"].tobytes().decode())["scenario_dump"]


def _store_dump(path, dump: dict | None) -> None:
    """Rewrite the file's header as a file made on scenario `dump` would have it (None: as a
    file that names its scenario by a digest only, one no scenario has)."""
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    head = json.loads(arrays["meta"].tobytes().decode())
    if dump is None:
        head.pop("scenario_dump")
        head["scenario"] = "0" * 16
    else:
        head["scenario_dump"], head["scenario"] = dump, scenario_digest(dump)
    arrays["meta"] = np.frombuffer(json.dumps(head).encode(), dtype=np.uint8)
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays)


def test_a_field_added_since_at_its_default_is_not_another_scenario(tmp_path):
    sc = small_scenario(mission={"steps": 12}, planner={"horizon": 3, "iterations": 60})
    states = probe_states(sc)
    path = tmp_path / "s.npz"
    save_states(path, sc, states)
    older = _stored_dump(path)
    del older["mission"]["end_when_all_confirmed"]  # as made before the field existed
    _store_dump(path, older)
    back = load_states(path, sc)  # the field is at its default: the same scenario
    assert [s.pose for s in back] == [s.pose for s in states]
    fixed = sc.with_overrides(mission={"end_when_all_confirmed": False})
    with pytest.raises(ValueError, match=r"mission\.end_when_all_confirmed = False \(not in"):
        load_states(path, fixed)
    with pytest.raises(ValueError, match=r"mission\.steps: 12 then, 13 now"):
        load_states(path, sc.with_overrides(mission={"steps": 13}))
    robots = [r.model_dump(mode="json") for r in sc.robots]
    robots[0]["step"] = 2.0
    with pytest.raises(ValueError, match=r"robots\[0\]\.step"):
        load_states(path, sc.with_overrides(robots=robots))


def test_probe_states_name_what_differs_in_lists_and_removed_fields(tmp_path):
    """A field missing from one robot's stored entry counts only at its default; a field the
    stored scenario has and this one has not, and a file with a digest only, are refused."""
    sc = small_scenario(mission={"steps": 12}, planner={"horizon": 3, "iterations": 60})
    states = probe_states(sc)
    path = tmp_path / "s.npz"
    save_states(path, sc, states)
    assert "step" not in sc.robots[0].model_dump(exclude_defaults=True)  # at its default
    older = _stored_dump(path)
    del older["robots"][0]["step"]  # robot 0's entry as before `step` existed
    _store_dump(path, older)
    assert len(load_states(path, sc)) == 3  # ... at its default: the same scenario
    robots = [r.model_dump(mode="json") for r in sc.robots]
    robots[0]["step"] = 2.0
    with pytest.raises(ValueError, match=r"robots\[0\]\.step = 2\.0 \(not in the stored"):
        load_states(path, sc.with_overrides(robots=robots))
    gone = _stored_dump(path)
    gone["mission"]["retired_field"] = 1
    _store_dump(path, gone)
    with pytest.raises(ValueError, match=r"mission\.retired_field \(in the stored scenario, not"):
        load_states(path, sc)
    _store_dump(path, None)
    with pytest.raises(ValueError, match=r"scenario than this row's \(the file names its"):
        load_states(path, sc)


def test_equal_time_compares_the_two_paths_from_the_same_seeds():
    sc = small_scenario(mission={"steps": 12}, planner={"horizon": 3, "iterations": 60})
    st = probe_states(sc)[1]
    r = quality.equal_time(sc, st, seeds=2, walls=(0.02, 0.06))
    assert [x["seconds"] for x in r["rows"]] == [0.02, 0.06]
    first, second = r["rows"]
    for x in r["rows"]:
        assert x["compiled_worst"] <= x["compiled_mean"] and x["numpy_worst"] <= x["numpy_mean"]
        assert math.isclose(x["diff"], x["compiled_mean"] - x["numpy_mean"], abs_tol=1e-12)
        assert x["no_lower"] == (x["diff"] + x["diff_sem"] >= 0)
    # anytime: the time is cumulative, so each path has done at least as many rollouts later
    assert second["compiled_rollouts"] >= first["compiled_rollouts"] >= 10
    assert second["numpy_rollouts"] >= first["numpy_rollouts"] >= 10


def test_a_radius_probe_judges_what_a_robot_holds_on_what_the_team_knows():
    """`bench --quality --listen-radius`: with a radius wider than the map the robot holds
    what the team knows (its plan scores as the team view's, seed for seed); with a small one
    on a wide map it holds fewer teammates' plans, and both views are judged on the same team
    knowledge (one reference)."""
    from deploy.bench.probes import heard_states
    from miucb_world.kernel.regions import regions_for

    robots = [{"id": "red", "roles": ["scout", "task"], "start": [2.5, 2.5]},
              {"id": "green", "roles": ["task"], "start": [5.5, 2.5]},
              {"id": "blue", "roles": ["scout", "task"], "start": [37.5, 37.5]}]
    sc = small_scenario(map={"size": [40, 40], "cell": 1.0, "obstacles": []}, robots=robots,
                        mission={"steps": 8}, planner={"horizon": 3, "iterations": 60})
    wide = heard_states(sc, regions_for(sc, {"zenoh": {"listen_radius_m": 100.0}}))
    for heard, team in wide:
        assert {p.robot for p in heard.plans} == {p.robot for p in team.plans} == {
            r["id"] for r in robots} - {heard.robot}
        np.testing.assert_allclose(heard.values.info, team.values.info, atol=1e-12)
        a = probe(sc, heard, seeds=2, budgets=(30,), judge=team)
        b = probe(sc, team, seeds=2, budgets=(30,))
        assert a["rows"][0]["mean"] == pytest.approx(b["rows"][0]["mean"], abs=1e-9)
    near = heard_states(sc, regions_for(sc, {"zenoh": {"listen_radius_m": 1.0}}))
    for heard, team in near:
        # blue, 49 m away, is not heard; its plans cannot reach what a 3-move plan of the
        # probed robot sees, so what the robot holds plans as well as the team view (exact)
        assert "blue" not in {p.robot for p in heard.plans} | {heard.robot}
        assert {p.robot for p in team.plans} == {r["id"] for r in robots} - {heard.robot}
        assert (heard.robot, heard.step, heard.pose) == (team.robot, team.step, team.pose)
        a = probe(sc, heard, seeds=2, budgets=(30,), judge=team)
        b = probe(sc, team, seeds=2, budgets=(30,))
        assert a["reference"] > 0
        assert a["rows"][0]["mean"] == pytest.approx(b["rows"][0]["mean"], abs=1e-9)
