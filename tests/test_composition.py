"""`miucb experiment composition --team FILE`: the compositions built from a team file, the
choice of the best composition (against brute force), the command end to end on a tiny team,
and bad input."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
import yaml

from deploy import cli
from deploy import experiment as ex
from deploy.experiment import composition, report, stats
from miucb_world.kernel.scenario import load_team_file

from .conftest import TEAMS

TRIO = {
    "name": "trio",
    "map": {"size": [12, 12], "cell": 1.0, "obstacles": [[5, 5, 7, 7]]},
    "targets": {"count": 3},
    "prior": 0.05,
    "sensors": {"lr": {"kind": "scout", "range": 6.0, "visibility": [[0, 0.9], [6, 0.4]],
                       "p_detect": 0.9, "p_false": 0.05},
                "cam": {"kind": "task", "radius": 1.5}},
    "robots": [{"id": "red", "roles": ["scout", "task"], "start": [2.5, 2.5],
                "scout_sensor": "lr"},
               {"id": "green", "roles": ["scout", "task"], "start": [9.5, 2.5],
                "scout_sensor": "lr"},
               {"id": "blue", "roles": ["task"], "start": [2.5, 9.5]}],
    "mission": {"steps": 3},
    "planner": {"horizon": 3, "iterations": 20, "rounds": 2},
}


def team_file(path, **over):
    path.write_text(yaml.safe_dump({**TRIO, **over}))
    return path


def built(path):
    base, _ = load_team_file(path)
    return composition.composition_experiment(str(path), base), base


def roles(cell):
    return [r.roles for r in cell.scenario.robots]


def test_the_compositions_of_a_three_robot_team(tmp_path):
    exp, base = built(team_file(tmp_path / "trio.yaml"))
    assert exp.name == "composition" and exp.team == str(tmp_path / "trio.yaml")
    assert [(c.name, c.value) for c in exp.configurations] == [
        ("1-scout", 1), ("2-scouts", 2), ("3-scouts", 3)]
    assert exp.method_names() == ["mi_ucb", "expectimax"]
    cells = ex.plan_cells(exp, base, exp.method_names())
    assert [c.key for c in cells] == [(f"{k}-scout{'s' * (k > 1)}", m) for k in (1, 2, 3)
                                      for m in ("mi_ucb", "expectimax")]
    st, t = ["scout", "task"], ["task"]
    assert [roles(c) for c in cells[::2]] == [[st, t, t], [st, st, t], [st, st, st]]
    for c in cells:
        assert c.scenario.mission.end_when_all_confirmed is False  # a fixed length
        assert c.scenario.mission.objective == c.method.name
        assert c.scenario.mission.steps == 3 and c.scenario.planner == base.planner
        for r in c.scenario.robots:  # a task-only robot keeps no scout sensor
            assert (r.scout_sensor is not None) == (r.id in ("red", "green") and r.is_scout)
    assert base.mission.end_when_all_confirmed is True  # the file's own value, overridden
    assert len({c.hash for c in cells}) == len(cells)


def test_scout_only_robots_stay_so_and_blindness_follows_the_scouts(tmp_path):
    """A [scout] robot of the file is scout-only in every composition and k counts the task
    robots; a scripted blindness of a robot that is task-only in a composition is left out."""
    robots = [*TRIO["robots"][:2], {"id": "eye", "roles": ["scout"], "start": [9.5, 9.5]}]
    perception = {"blind": [{"robot": "green", "from_step": 1, "to_step": 2},
                            {"robot": "eye", "from_step": 0, "to_step": 1}]}
    exp, base = built(team_file(tmp_path / "eye.yaml", robots=robots, perception=perception))
    assert [c.name for c in exp.configurations] == ["1-scout", "2-scouts"]
    assert "1 scout-only robot(s)" in exp.description
    one, two = ex.plan_cells(exp, base, ["mi_ucb"])
    assert roles(one) == [["scout", "task"], ["task"], ["scout"]]
    assert roles(two) == [["scout", "task"], ["scout", "task"], ["scout"]]
    assert [b.robot for b in one.scenario.perception.blind] == ["eye"]
    assert [b.robot for b in two.scenario.perception.blind] == ["green", "eye"]


def test_paper_composition_is_unchanged():
    """The registered experiment keeps its file, its four configurations and its early end,
    and reports the fraction confirmed beside reward per distance (which the end makes partly
    a measure of speed)."""
    e = ex.EXPERIMENTS["paper-composition"]
    assert e.team == "paper-composition.yaml"
    assert e.choose == ("reward_per_distance", "fraction")
    cells = ex.plan_cells(e, load_team_file(ex.team_path(e.team))[0], ["mi_ucb"])
    assert [c.config.name for c in cells] == ["1-scout", "2-scouts", "3-scouts", "4-scouts"]
    assert all(c.scenario.mission.end_when_all_confirmed for c in cells)


@pytest.mark.parametrize("name", ["paper-two-robots-faithful", "paper-composition-faithful"])
def test_faithful_experiments_are_set_up_as_the_paper_describes(name):
    """Issue 10's setup in every cell: a fixed length, task looks as evidence, the paper's
    2.5 m per step, a uniform prior, and a task robot's reach (horizon x step + camera radius)
    at least the map's side, so it can reach any cue a scout raises."""
    e = ex.EXPERIMENTS[name]
    cells = ex.plan_cells(e, load_team_file(ex.team_path(e.team))[0], e.method_names())
    assert cells
    for c in cells:
        sc = c.scenario
        assert not sc.mission.end_when_all_confirmed and sc.mission.task_reports_empty
        assert isinstance(sc.prior, float)
        side = max(sc.map.size) * sc.map.cell
        for r in sc.robots:
            assert r.step == 2.5
            if r.is_task:
                radius = max(s.radius for s in sc.sensors.values() if s.kind == "task")
                assert sc.planner.horizon * r.step + radius >= side, (c.config.name, r.id)
    if name == "paper-composition-faithful":
        scouts = {c.config.name: sum(r.is_scout for r in c.scenario.robots) for c in cells}
        assert scouts == {"1-scout": 1, "2-scouts": 2, "3-scouts": 3, "4-scouts": 4}
        assert all(all(r.is_task for r in c.scenario.robots) for c in cells)


# -- the best composition


def exact_shares(v: np.ndarray) -> np.ndarray:
    """The share of all n^n resamples of the columns (each as likely) in which each row has
    the highest mean, t rows tied counting 1/t each: what the bootstrap estimates."""
    k, n = v.shape
    wins = np.zeros(k)
    for idx in itertools.product(range(n), repeat=n):
        m = v[:, list(idx)].sum(axis=1)  # sums of integers: exact, ties exact
        top = np.flatnonzero(m == m.max())
        wins[top] += 1 / top.size
    return wins / n ** n


def test_best_share_against_all_resamples_and_its_definition():
    v = np.array([[3, 1, 4, 1, 5], [2, 2, 3, 3, 2], [1, 4, 1, 5, 0]], dtype=float)
    r = stats.best_share(v, resamples=20_000, seed=7)
    means = v.mean(axis=1)
    assert r["means"] == pytest.approx(means.tolist())
    assert (r["best"], r["runner_up"]) == (0, 1)  # 2.8, 2.4, 2.2
    exact = exact_shares(v)
    assert exact.sum() == pytest.approx(1.0)
    assert np.allclose(r["shares"], exact, atol=0.015), (r["shares"], exact)  # >= 4 sd
    # the definition: the rows default_rng(seed).integers(0, n, (R, n)) draws, the same for
    # every configuration (paired), ties split
    rows = np.random.default_rng(7).integers(0, 5, size=(20_000, 5))
    wins = np.zeros(3)
    for row in rows:
        m = v[:, row].sum(axis=1)
        top = np.flatnonzero(m == m.max())
        wins[top] += 1 / top.size
    assert np.allclose(r["shares"], wins / 20_000, atol=1e-12)


def test_best_share_certain_tied_and_bad_shapes():
    dominated = np.array([[1.0, 2, 3], [2, 3, 4], [0, 1, 2]])
    r = stats.best_share(dominated, resamples=500)
    assert (r["best"], r["runner_up"], r["shares"]) == (1, 0, [0.0, 1.0, 0.0])
    same = np.array([[0.1, 0.2, 0.7], [0.7, 0.1, 0.2]])  # equal means, other order of sums
    r = stats.best_share(same, resamples=2000)
    assert r["best"] == 0 and r["shares"][0] == pytest.approx(exact_shares(same * 10)[0],
                                                              abs=0.05)
    for bad in ([[1.0, 2.0]], [[], []], [1.0, 2.0]):
        with pytest.raises(ValueError):
            stats.best_share(bad)


def synthetic(exp, cells, table: dict[tuple[str, str], list[tuple[float, float]]]) -> dict:
    """Run records with given (reward per distance, fraction) per seed, nothing else run."""
    records = {}
    for (cfg, m), vals in table.items():
        for i, (rpd, frac) in enumerate(vals):
            records[(cfg, m, 10_000 + i)] = {
                "metrics": {"reward_per_distance": rpd, "fraction": frac},
                "wall_seconds": 0.5, "result": {}, "confirmed_over_time": []}
    return records


def test_the_summary_chooses_the_best_composition(tmp_path):
    exp, base = built(team_file(tmp_path / "trio.yaml"))
    cells = ex.plan_cells(exp, base, exp.method_names())
    rpd = {"1-scout": [0.1, 0.2, 0.1, 0.3], "2-scouts": [0.3, 0.2, 0.2, 0.4],
           "3-scouts": [0.2, 0.3, 0.1, 0.3]}
    frac = {"1-scout": [1 / 3, 2 / 3, 1 / 3, 1 / 3], "2-scouts": [2 / 3, 2 / 3, 1 / 3, 2 / 3],
            "3-scouts": [1.0, 1.0, 1.0, 1.0]}
    table = {(c, "mi_ucb"): list(zip(rpd[c], frac[c], strict=True)) for c in rpd}
    # expectimax: 3-scouts best by reward; one seed (10003) missing in 2-scouts
    table |= {("1-scout", "expectimax"): [(0.1, 0.0)] * 4,
              ("2-scouts", "expectimax"): [(0.2, 0.0)] * 3,
              ("3-scouts", "expectimax"): [(0.4, 1.0), (0.1, 1.0), (0.4, 1.0), (9.0, 1.0)]}
    seeds = [10_000, 10_001, 10_002, 10_003]
    summary = report.summarize(exp, cells, synthetic(exp, cells, table), seeds)
    ch = summary["choice"]
    assert set(ch) == {"reward_per_distance", "fraction"}

    b = ch["reward_per_distance"]["best"]["mi_ucb"]
    assert (b["best"], b["runner_up"], b["n"]) == ("2-scouts", "3-scouts", 4)
    assert b["mean"] == pytest.approx({c: np.mean(v) for c, v in rpd.items()})
    v = np.array([rpd[c] for c in ("1-scout", "2-scouts", "3-scouts")]) * 10  # integers
    want = dict(zip(rpd, exact_shares(np.round(v)), strict=True))
    assert b["share_best"] == pytest.approx(want, abs=0.015)
    d = b["best_minus_runner_up"]
    assert d["mean_diff"] == pytest.approx(np.mean(rpd["2-scouts"]) - np.mean(rpd["3-scouts"]))
    assert (d["wins"], d["losses"], d["ties"]) == (3, 1, 0) and len(d["mean_diff_ci"]) == 2

    f = ch["fraction"]["best"]["mi_ucb"]  # 3-scouts confirms all on every seed: certain
    assert (f["best"], f["share_best"]["3-scouts"]) == ("3-scouts", 1.0)

    e = ch["reward_per_distance"]["best"]["expectimax"]  # only the seeds every one ran
    assert (e["best"], e["runner_up"], e["n"]) == ("3-scouts", "2-scouts", 3)
    assert e["mean"]["3-scouts"] == pytest.approx(0.3)

    # per composition: both metrics, with MI-UCB minus expectimax paired by seed
    c2 = ch["fraction"]["configs"]["2-scouts"]
    assert c2["methods"]["mi_ucb"]["mean"] == pytest.approx(np.mean(frac["2-scouts"]))
    cmp = c2["comparisons"]["mi_ucb_vs_expectimax"]
    assert cmp["n"] == 3 and cmp["mean_diff"] == pytest.approx(np.mean(frac["2-scouts"][:3]))
    assert ch["reward_per_distance"]["configs"]["1-scout"]["comparisons"] == \
        summary["configs"]["1-scout"]["comparisons"]  # the main metric: the same figures
    text = report.format_table(summary)
    assert "best by reward_per_distance, mi_ucb: 2-scouts" in text
    assert "best by fraction, mi_ucb: 3-scouts (mean 1, best in 100% of resamples)" in text


# -- the command


def run(capsys, *args):
    code = cli.main(["experiment", "composition", "--jobs", "1", *args])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.processes  # a spawned worker process runs the missions
def test_the_command_on_a_tiny_team(tmp_path, capsys, monkeypatch):
    team = team_file(tmp_path / "duo.yaml", name="duo", robots=TRIO["robots"][1:])
    monkeypatch.chdir(tmp_path)  # the default --out is relative
    code, out, err = run(capsys, "--team", str(team), "--runs", "2")
    assert code == 0, err
    d = tmp_path / "runs" / "composition-duo"
    recs = [json.loads(x) for x in (d / "runs.jsonl").read_text().splitlines()]
    assert len(recs) == 2 * 2 * 2  # compositions x methods x seeds
    assert {(r["config"], r["method"]) for r in recs} == {
        (c, m) for c in ("1-scout", "2-scouts") for m in ("mi_ucb", "expectimax")}
    assert all(r["metrics"]["steps"] == 3 for r in recs)  # every mission its full length
    summary = json.loads((d / "summary.json").read_text())
    assert summary["experiment"] == "composition" and summary["team"] == str(team)
    for metric in ("reward_per_distance", "fraction"):
        best = summary["choice"][metric]["best"]
        assert set(best) == {"mi_ucb", "expectimax"}
        for b in best.values():
            assert b["best"] in ("1-scout", "2-scouts") and b["n"] == 2
            assert sum(b["share_best"].values()) == pytest.approx(1.0)
        assert summary["choice"][metric]["configs"]["1-scout"]["comparisons"][
            "mi_ucb_vs_expectimax"]["n"] == 2
    assert "best by reward_per_distance, mi_ucb:" in out and "8/8 runs" in err
    for fig in ("fig_box.png", "fig_vs_value.png", "fig_box_fraction.png",
                "fig_vs_value_fraction.png"):
        assert (d / fig).read_bytes()[:4] == b"\x89PNG", fig
    # resumable: the experiment built again from the file keys its runs the same way
    exp, base = built(team)
    hashes = {c.key: c.hash for c in ex.plan_cells(exp, base, exp.method_names())}
    assert all(r["scenario_hash"] == hashes[(r["config"], r["method"])] for r in recs)


def test_bad_input_exits_2_naming_the_file(tmp_path, capsys):
    out = tmp_path / "o"

    def refused(*args: str) -> str:
        assert cli.main(["experiment", "composition", "--out", str(out), *args]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1, err
        return err

    missing = tmp_path / "nope.yaml"
    assert f"{missing}: cannot read" in refused("--team", str(missing))
    assert "needs --team FILE" in refused()
    solo = team_file(tmp_path / "solo.yaml", robots=TRIO["robots"][:1])
    assert f"{solo}: a composition study needs at least 2 robots with the task role (this " \
           "team has 1)" in refused("--team", str(solo))
    scouting = [TRIO["robots"][0], {"id": "eye", "roles": ["scout"], "start": [9.5, 9.5]}]
    one_task = team_file(tmp_path / "one-task.yaml", robots=scouting)
    assert f"{one_task}: a composition study" in refused("--team", str(one_task))
    no_scout_sensor = team_file(  # no robot could scout: the file has no scout sensor
        tmp_path / "blind.yaml", sensors={"cam": TRIO["sensors"]["cam"]},
        robots=[{**r, "roles": ["task"], "scout_sensor": None} for r in TRIO["robots"]])
    err = refused("--team", str(no_scout_sensor))
    assert f"{no_scout_sensor}: composition 1-scout:" in err and "scout sensor" in err
    assert not out.exists()  # refused before anything was made
    assert cli.main(["experiment", "paper-composition", "--team", str(solo),
                     "--out", str(out)]) == 2
    assert "--team is for the composition experiment only" in capsys.readouterr().err


def test_a_shipped_team_is_recorded_by_its_name_and_any_other_by_its_path(tmp_path,
                                                                        monkeypatch):
    """summary.json's `team`: a shipped team given by name is named so (redraw finds it from
    any directory), not by this machine's path to it; a team file given as a path keeps it."""
    from deploy.teamfile import find_team_file, shipped_team, team_label

    monkeypatch.chdir(tmp_path)
    for given in ("demo-station", "demo-station.yaml"):
        assert team_label(given) == "demo-station"
    assert find_team_file(team_label("demo-station")) == shipped_team("demo-station")
    mine = tmp_path / "demo-station.yaml"  # a file of that name here is the user's own
    mine.write_text((TEAMS / "demo-station.yaml").read_text())
    assert team_label("demo-station.yaml") == "demo-station.yaml"
    assert team_label(str(mine)) == str(mine)
