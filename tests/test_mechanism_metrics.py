"""The mechanism as a metric (issue 10, item 1): delegations on scripted missions, through the
world, the world server, its ledger and a resumed world; the chosen plans' MI and delta x CGF
parts against a brute-force evaluation on a tiny grid; dithering on a hand-made trajectory; and
the cue defined on the team belief (the belief `miucb plot` rebuilds by replaying the run)."""

from __future__ import annotations

import itertools
import json
import math
import sqlite3

import numpy as np
import pytest
import yaml

from deploy.experiment import mechanism as pooled
from deploy.plot.mission import replay, run_of_record
from deploy.simulate import lockstep, simulate, split_budget
from miucb_world.kernel.bus import MemoryBus
from miucb_world.kernel.scenario import RuntimeSpec, Scenario
from miucb_world.kernel.sensing import HOLD
from miucb_world.kernel.wire import Keys, StepRequest, encode
from miucb_world.ledger import Ledger
from miucb_world.mechanism import CUE_P, dithering
from miucb_world.results import MissionResult
from miucb_world.server import WorldServer

from .conftest import small_scenario
from .test_bruteforce import enumerated_union, exact_reward_stats, lik_y, my_visibility

EAST, WEST = 0, 4  # headings of 8


# ---- delegation on scripted missions ----------------------------------------------------------

def corridor(target: tuple[int, int]) -> Scenario:
    """A 20 x 10 map: red (scout and task) at the west end, green (task only) in the middle;
    a scout that sees every cell within 6 m (P 1) and a camera of radius 1.5 m."""
    return Scenario.model_validate({
        "name": "corridor", "map": {"size": [20, 10], "cell": 1.0},
        "targets": {"cells": [list(target)]}, "prior": 0.05,
        "sensors": {
            "lr": {"kind": "scout", "range": 6.0, "visibility": [[0, 1.0], [6, 1.0]],
                   "line_of_sight": False, "p_detect": 0.95, "p_false": 0.05},
            "cam": {"kind": "task", "radius": 1.5, "line_of_sight": False}},
        "robots": [{"id": "red", "roles": ["scout", "task"], "start": [3.5, 5.5], "step": 1.0},
                   {"id": "green", "roles": ["task"], "start": [11.5, 5.5], "step": 1.0}],
        "mission": {"steps": 6},
        "planner": {"horizon": 2, "iterations": 10, "rounds": 1}})


def scripted(tmp_path, sc: Scenario, green: int, steps: int, seed: int = 1):
    """Run the world server on a script: red holds, green moves `green` every step; returns
    the server (its ledger open) after `steps` steps."""
    srv = WorldServer(sc, seed, MemoryBus(), "m", RuntimeSpec(),
                      Ledger(tmp_path / "ledger.sqlite", fresh=True))
    srv.state = "running"
    play(srv, green, range(steps + 1))
    return srv


def play(srv: WorldServer, green: int, steps) -> None:
    """The script's steps: red holds (and says its plan's terms are 0.5 t and 0.25), green
    moves `green` (and, as if it planned nothing, says none)."""
    keys = Keys("m")
    for t in steps:
        for r, a in (("red", HOLD), ("green", green if t else HOLD)):
            terms = {} if t == 0 else {"mi": 0.5 * t, "cgf": 0.25} if r == "red" else {}
            assert srv.on_step(keys.step(r), encode(StepRequest(robot=r, step=t, action=a,
                                                                **terms))) is not None
        with srv.lock:
            srv._close_step()


def result_of(srv: WorldServer) -> dict:
    history = srv.mission_history()  # from the ledger, when the server has one
    res = MissionResult.from_world(srv.world, len(history), history, 0.0)
    return json.loads(json.dumps(res.to_json()))


def ledger_confirmations(srv: WorldServer) -> list[tuple]:
    return srv.ledger.db.execute(
        "SELECT cell, robot, step, task_only, first_look, cue_step, cued_by, delegated "
        "FROM confirmations ORDER BY step, cell").fetchall()


def test_task_only_robot_confirming_a_scouted_target_is_a_delegation(tmp_path):
    sc = corridor((6, 5))  # 3 m east of red: its scout sees it at once, its camera does not
    srv = scripted(tmp_path, sc, WEST, steps=4)  # at 7.5 m at step 4: 1 m from the target
    cell = 5 * 20 + 6
    res = result_of(srv)
    assert res["confirmations"] == [{"cell": cell, "robot": "green", "step": 4}]
    (c,) = res["mechanism"]["confirmations"]
    # the precondition, from the world's own looks: red's step-0 reading of the cell was a hit
    assert srv.world.mechanism.readings[cell][(0, "red")] == (1, 0)
    assert c == {"cell": cell, "robot": "green", "step": 4, "task_only": True, "first_look": 4,
                 "cue_step": 0, "cued_by": ["red"], "delegated": True}
    m = res["mechanism"]
    assert (m["delegations"], m["task_only_confirmations"], m["task_only_share"]) == (1, 1, 1.0)
    # red saw the 13 x 10 cells within 6 m of (3.5, 5.5), once at the start and as it held
    seen = sum(math.dist((i + 0.5, j + 0.5), (3.5, 5.5)) <= 6 for i in range(20)
               for j in range(10))
    assert m["scout_coverage"] == seen / 200
    assert m["terms"]["per_robot"] == {"red": {"n": 4, "mi_sum": 5.0, "cgf_sum": 1.0,
                                               "mi_mean": 1.25, "cgf_mean": 0.25}}
    # the ledger says the same, and so does a world resumed from it
    assert ledger_confirmations(srv) == [(cell, "green", 4, 1, 4, 0, '["red"]', 1)]
    rows = srv.ledger.db.execute("SELECT step, robot, mi, cgf FROM steps WHERE step > 0 "
                                 "ORDER BY step, robot").fetchall()
    assert rows[:2] == [(1, "green", None, None), (1, "red", 0.5, 0.25)]
    srv.ledger.close()
    # a world that went down after step 3 and resumed from its ledger ends with the same
    crashed = scripted(tmp_path / "crashed", sc, WEST, steps=3)
    again = WorldServer(sc, 1, MemoryBus(), "m", RuntimeSpec(), crashed.ledger, resume=True)
    again.state = "running"
    play(again, WEST, [4])
    assert result_of(again) == res
    crashed.ledger.close()


def test_a_target_no_scout_raised_is_not_a_delegation(tmp_path):
    sc = corridor((15, 5))  # 12 m from red's scout: never seen by it
    srv = scripted(tmp_path, sc, EAST, steps=3)
    res = result_of(srv)
    cell = 5 * 20 + 15
    assert res["confirmations"] == [{"cell": cell, "robot": "green", "step": 3}]
    assert cell not in srv.world.mechanism.readings
    assert res["mechanism"]["confirmations"] == [
        {"cell": cell, "robot": "green", "step": 3, "task_only": True, "first_look": 3,
         "cue_step": None, "cued_by": [], "delegated": False}]
    assert res["mechanism"]["delegations"] == 0
    assert ledger_confirmations(srv) == [(cell, "green", 3, 1, 3, None, "[]", 0)]
    srv.ledger.close()


def test_a_scout_confirming_its_own_cue_is_not_a_delegation(tmp_path):
    sc = corridor((5, 5))  # red's scout sees it; red walks there itself
    keys = Keys("m")
    srv = WorldServer(sc, 1, MemoryBus(), "m", RuntimeSpec())
    srv.state = "running"
    for t in range(3):
        for r, a in (("red", EAST if t else HOLD), ("green", HOLD)):
            srv.on_step(keys.step(r), encode(StepRequest(robot=r, step=t, action=a)))
        with srv.lock:
            srv._close_step()
    (c,) = result_of(srv)["mechanism"]["confirmations"]
    assert (c["robot"], c["task_only"], c["cue_step"], c["delegated"]) == ("red", False, 0,
                                                                            False)


def test_the_cue_is_the_first_step_the_team_belief_puts_the_cell_above_its_threshold():
    """Every target of a few simulated missions: the tracker's cue step is the first step after
    whose readings the team belief (every reading fused, as `miucb plot` rebuilds it) holds the
    cell above P 0.2 and above the prior."""
    sc = small_scenario(mission={"steps": 8}, planner={"iterations": 60, "horizon": 3})
    checked = cued = 0
    for seed in (1, 2, 3):
        runs = list(lockstep(sc, seed))
        world_now = runs[-1][1]
        history = [step for step, _, _ in runs if step is not None]
        res = MissionResult.from_world(world_now, len(history), history, 0.0)
        rec = json.loads(json.dumps(res.to_json()))
        frames, _, world = replay(sc, run_of_record(sc, seed, rec))
        for cell in world.targets.tolist():
            conf = [c for c in rec["mechanism"]["confirmations"] if c["cell"] == cell]
            before = conf[0]["first_look"] if conf else 10**6
            want = next((f.step for f in frames if f.step < before
                         and f.p[cell] > CUE_P and f.p[cell] > sc.prior), None)
            got = world_now.mechanism.cue(cell, before)
            assert (got[0] if got else None) == want, (seed, cell)
            if conf:
                assert conf[0]["cue_step"] == want
            checked += 1
            cued += want is not None
    assert checked == 9 and cued >= 1


# ---- the chosen plan's terms against brute force ----------------------------------------------

def tiny() -> Scenario:
    """4 x 4 cells of 1 m; two scout-and-task robots and a task-only one, steps of 1 m, no line
    of sight (so the brute force's plain geometry applies)."""
    return Scenario.model_validate({
        "name": "tiny", "map": {"size": [4, 4], "cell": 1.0},
        "targets": {"cells": [[3, 3]]}, "prior": 0.3,
        "sensors": {
            "lr": {"kind": "scout", "range": 2.0, "visibility": [[0, 0.9], [2, 0.4]],
                   "line_of_sight": False, "p_detect": 0.8, "p_false": 0.1},
            "cam": {"kind": "task", "radius": 1.0, "p_visible": 0.7, "line_of_sight": False}},
        "robots": [{"id": "red", "roles": ["scout", "task"], "start": [0.5, 0.5], "step": 1.0},
                   {"id": "blue", "roles": ["scout", "task"], "start": [3.5, 0.5], "step": 1.0},
                   {"id": "green", "roles": ["task"], "start": [0.5, 3.5], "step": 1.0}],
        "mission": {"steps": 3, "delta": 0.5},
        "planner": {"horizon": 2, "iterations": 40, "rounds": 2}})


def look_cells(motion, pose, seq) -> list[int]:
    """The cells a plan looks from: one per pose after each move (plain floor of metres)."""
    return [int(y) * 4 + int(x) for x, y in motion.rollout_poses(pose, seq)]


def brute_terms(core, sc: Scenario) -> tuple[float, float]:
    """The MI part and delta x CGF part of `core`'s chosen plan, from the definitions: the MI
    part is E over every joint choice of the teammates' plans (weighted by their q) of
    sum_ij I_ij [P(seen | own and theirs) - P(seen | theirs)], each P(seen) enumerated over the
    looks' visibility outcomes; the CGF part is delta (log E exp R with the own looks and a look
    per cell seen with the teammates' mean P(seen) - log E exp R without the own looks), each
    log E exp R enumerated (per cell: the cells' rewards are independent)."""
    nx, ny, n = 4, 4, 16
    scout = sc.sensors["lr"]
    task = sc.sensors["cam"]
    p = core.belief.p
    open_p = core.belief.open_reward
    pd, pf = scout.p_detect, scout.p_false
    info = np.zeros(n)  # I(E_ij; y_ij) of one look, enumerated over E and y
    for c in range(n):
        py = [sum((p[c] if e else 1 - p[c]) * lik_y(y, e, pd, pf) for e in (0, 1))
              for y in (0, 1)]
        info[c] = sum((p[c] if e else 1 - p[c]) * lik_y(y, e, pd, pf)
                      * math.log(lik_y(y, e, pd, pf) / py[y]) for e in (0, 1) for y in (0, 1))
    planner = core.planner
    seq = planner.chosen()
    own = look_cells(planner.motion, planner.root_pose, seq)
    spec = {r.id: r for r in sc.robots}
    own_s = [my_visibility(nx, ny, c, scout) for c in own] if spec[core.robot].is_scout else []
    own_t = [my_visibility(nx, ny, c, task) for c in own]
    choices = []  # per teammate: [(q, scout looks, task looks)]
    for r, tm in planner.teammates.items():
        opts = []
        for s, q in zip(tm.plan.sequences, tm.plan.q, strict=True):
            cells = look_cells(tm.motion, tm.pose, s)
            opts.append((q / sum(tm.plan.q),
                         [my_visibility(nx, ny, c, scout) for c in cells] if spec[r].is_scout
                         else [], [my_visibility(nx, ny, c, task) for c in cells]))
        choices.append(opts)
    mi = 0.0
    seen_t = np.zeros(n)  # the teammates' mean P(seen by a task sensor)
    for joint in itertools.product(*choices):
        w = math.prod(o[0] for o in joint)
        theirs_s = [lk for o in joint for lk in o[1]]
        theirs_t = [lk for o in joint for lk in o[2]]
        zeros = [[0.0] * n]
        with_own = enumerated_union(zeros + own_s + theirs_s)
        without = enumerated_union(zeros + theirs_s)
        mi += w * float(np.dot(info, with_own - without))
        seen_t += w * enumerated_union(zeros + theirs_t)
    cgf = 0.0
    for c in range(n):
        mean_look = [float(seen_t[c])]
        mine = [[lk[c]] for lk in own_t]
        with_own = exact_reward_stats([open_p[c]], [1], [mean_look, *mine])[0]
        without = exact_reward_stats([open_p[c]], [1], [mean_look])[0]
        cgf += with_own - without
    return mi, sc.mission.delta * cgf


@pytest.mark.parametrize("objective", ["mi_ucb", "expectimax"])
def test_chosen_plan_terms_agree_with_brute_force_and_are_what_simulate_records(objective):
    sc = tiny().with_overrides(mission={"objective": objective})
    seed = 5
    gen = lockstep(sc, seed)
    _, world, agents = next(gen)  # the start looks fused: now plan step 1 as lockstep does
    for k in split_budget(sc.planner.iterations, sc.planner.rounds):
        for a in agents.values():
            a.think(k)
        plans = [a.plan() for a in agents.values()]
        for a in agents.values():
            for pl in plans:
                a.on_plan(pl)
    got = {}
    for r, a in agents.items():
        a.decide()
        got[r] = a.plan_terms()
        mi, cgf = brute_terms(a, sc)
        assert math.isclose(got[r][0], mi, rel_tol=1e-9, abs_tol=1e-12), (r, got[r], mi)
        assert math.isclose(got[r][1], cgf, rel_tol=1e-9, abs_tol=1e-12), (r, got[r], cgf)
    assert got["green"][0] == 0.0 and got["red"][0] > 0 and got["red"][1] > 0
    # simulate records exactly these values for step 1, with the rest of the mission
    res = simulate(sc, seed)
    assert res.history[0].terms == got
    assert all(set(h.terms) == {"red", "blue", "green"} for h in res.history)


def test_terms_sum_to_the_planners_mean_field_score_under_mi_ucb():
    from miucb_agent.objectives import TeamField

    sc = tiny()
    _, _, agents = next(lockstep(sc, 2))
    for a in agents.values():
        a.think(40)
    for a in agents.values():
        for b in agents.values():
            a.on_plan(b.plan())
    for a in agents.values():
        pl = a.planner
        seq = pl.chosen()
        cells = [pl.grid.cell_of(x) for x in pl.motion.rollout_poses(pl.root_pose, seq)]
        field = TeamField(pl._local_values, (), pl._mean_miss())
        mi, cgf = a.plan_terms()
        assert mi + cgf == pytest.approx(field.difference(pl._own(cells)), rel=1e-12, abs=1e-15)


# ---- dithering --------------------------------------------------------------------------------

def test_dithering_on_a_hand_made_trajectory():
    """a: back and forth, then away; b: straight on; c: holds still but confirms at step 6;
    d: acts only in some steps (in between it held its pose)."""
    starts = {"a": (0.0, 0.0), "b": (0.0, 5.0), "c": (9.0, 9.0), "d": (20.0, 0.0)}
    a = [(2.5, 0.0), (0.0, 0.0), (2.5, 0.0), (0.0, 0.0), (2.5, 0.0), (5.0, 0.0), (7.5, 0.0),
         (2.5000005, 0.0)]  # t = 1..8; t=8 is one step length from t=4's (to within 1e-6 m)
    poses = []
    for t in range(1, 9):
        now = {"a": a[t - 1], "b": (2.5 * t, 5.0), "c": (9.0, 9.0)}
        if t in (1, 2):
            now["d"] = (20.0 + 2.5 * t, 0.0)
        poses.append((t, now))
    got = dithering(poses, starts, {r: 2.5 for r in starts},
                    [{"cell": 1, "robot": "c", "step": 6}])
    # a: t=4 (at the start again), t=5 (where it was at 1), t=8 (2.5 m from t=4's pose);
    # t=6, 7 are 5 m away.  b: never.  c: t=4, 5 (t=6..8 have its confirmation in the window).
    # d: held at (25, 0) from step 2: t=5 (2.5 m from t=1's pose), 6, 7, 8; t=4 is 5 m away.
    assert got["per_robot"] == {"a": 3, "b": 0, "c": 2, "d": 4}
    assert (got["robot_steps"], got["dithering"]) == (4 * 5, 9)
    assert got["share"] == 9 / 20


def test_dithering_counts_a_pose_just_beyond_a_step_as_moving_on():
    starts = {"a": (0.0, 0.0)}
    poses = [(t, {"a": (0.0, 0.0)}) for t in range(1, 4)] + [(4, {"a": (2.500002, 0.0)})]
    assert dithering(poses, starts, {"a": 2.5}, [])["dithering"] == 0
    poses[-1] = (4, {"a": (2.5, 0.0)})
    assert dithering(poses, starts, {"a": 2.5}, [])["dithering"] == 1


# ---- per method, pooled ------------------------------------------------------------------------

def test_pooling_sums_counts_and_shares_over_runs():
    def run(deleg, conf, task_only, cov, steps, dith, terms):
        return {"confirmations": [{}] * conf, "delegations": deleg,
                "task_only_confirmations": task_only, "scout_coverage": cov,
                "dithering": {"robot_steps": steps, "dithering": dith},
                "terms": {"all": {"n": terms[0], "mi_sum": terms[1], "cgf_sum": terms[2]},
                          "scouts": {"n": 0, "mi_sum": 0.0, "cgf_sum": 0.0}}}

    got = pooled.pool([run(1, 2, 1, 0.5, 10, 2, (4, 8.0, 1.0)), None,
                       run(0, 0, 0, 0.25, 30, 3, (6, 2.0, 2.0))])
    assert got["runs"] == 2 and got["delegations"] == 1 and got["delegations_per_run"] == 0.5
    assert got["task_only_share"] == 0.5 and got["scout_coverage"] == 0.375
    assert got["dithering_share"] == 5 / 40
    assert (got["mi_mean"], got["cgf_mean"]) == (1.0, 0.3) and got["scout_mi_mean"] is None
    assert got["scout_mi_cgf_ratio"] is None  # no scout robot-steps: nothing to divide
    assert pooled.pool([None]) is None
    summary = {"configs": {"two": {"methods": {"mi_ucb": {"mechanism": got},
                                               "lawnmower": {"mechanism": None}}}}}
    rows = pooled.table(summary)
    assert rows[-1].split() == ["two", "mi_ucb", "2", "1", "0.500", "0.375", "0.125", "1.000",
                                "0.300", "-", "-"]
    assert len(rows) == 4  # a blank line, the legend, the header, one method
    none = {"configs": {"two": {"methods": {"mi_ucb": {"mechanism": None}}}}}
    assert pooled.table(none) == ["", "no mechanism metrics: these runs were made before they "
                                      "were recorded"]


def test_ledger_of_a_simulated_style_record_reads_back_in_plot(tmp_path):
    """The terms the world stores in its ledger come back from it as the plot reads them."""
    from deploy.plot.mission import load_run

    srv = scripted(tmp_path, corridor((6, 5)), WEST, steps=3)
    srv.ledger.close()
    run = load_run(tmp_path / "ledger.sqlite")
    assert run.terms == [(1, {"red": (0.5, 0.25)}), (2, {"red": (1.0, 0.25)}),
                         (3, {"red": (1.5, 0.25)})]
    db = sqlite3.connect(tmp_path / "ledger.sqlite")
    assert db.execute("SELECT COUNT(*) FROM confirmations").fetchone() == (0,)


# ---- the figure ------------------------------------------------------------------------------

def test_terms_figure_draws_each_robots_two_terms_over_the_steps(tmp_path):
    import matplotlib.pyplot as plt

    from deploy.plot.mission import plot
    from deploy.plot.terms import history_terms, terms_figure

    sc = small_scenario(mission={"steps": 4}, planner={"iterations": 40, "horizon": 3})
    res = json.loads(json.dumps(simulate(sc, 1).to_json()))
    terms = history_terms(res["history"])
    fig = terms_figure([("seed 1", sc, terms)])
    lines = {ln.get_label(): ln for ln in fig.axes[0].lines}
    for r in ("red", "green"):
        roles = "+".join(sc.robot(r).roles)
        mi, cgf = lines[f"{r} ({roles}): MI part"], lines[f"{r}: delta x CGF part"]
        assert list(mi.get_xdata()) == [1, 2, 3, 4]
        assert list(mi.get_ydata()) == [h["terms"][r][0] for h in res["history"]]
        assert list(cgf.get_ydata()) == [h["terms"][r][1] for h in res["history"]]
    plt.close(fig)
    path = tmp_path / "results.json"
    path.write_text(json.dumps(res))
    team = tmp_path / "small.yaml"
    team.write_text(yaml.safe_dump(sc.model_dump(mode="json")))
    out = plot(str(path), team=str(team), terms=str(tmp_path / "terms.png"))
    assert (tmp_path / "terms.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert out["png"] is None
