"""`miucb experiment`: runs.jsonl, CSV, summary and figures; resuming and extending; refusing a
changed scenario; a multi-process run agreeing with the in-process one; the same runs through a
dask cluster of processes. A tiny experiment is put
in the registry for the test (12 x 12 map, 2 robots, 4 steps, 30 rollouts per step)."""

from __future__ import annotations

import csv
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from deploy import cli
from deploy import experiment as ex
from deploy.experiment import cluster, processes, registry
from miucb_world.kernel.scenario import load_scenario
from miucb_world.kernel.zenoh_bus import free_port

from .conftest import ROOT, small_scenario
from .procs import stop_all, wait_for

TINY = dict(name="tiny", map={"size": [12, 12], "obstacles": [[5, 5, 7, 7]]},
            mission={"steps": 4}, planner={"iterations": 30, "rounds": 2, "horizon": 3})


def tiny_team(path, **over):
    sc = small_scenario(**{**TINY, **over})
    path.write_text(yaml.safe_dump(sc.model_dump(mode="json")))
    return path


@pytest.fixture
def tiny(tmp_path, monkeypatch):
    team = tiny_team(tmp_path / "tiny.yaml")
    e = ex.Experiment(
        "tiny", str(team), "a tiny two-configuration experiment",
        (ex.Configuration("d-0.5"), ex.Configuration("d-0.25", {"mission": {"delta": 0.25}},
                                                     value=0.25)),
        methods=("mi_ucb", "expectimax"), metric="fraction", runs=2,
        figures=("box", "over_time", "vs_value", "improvement"), x_label="delta")
    monkeypatch.setitem(ex.EXPERIMENTS, "tiny", e)
    return team


def run(capsys, *args):
    code = cli.main(["experiment", "tiny", "--jobs", "1", *args])
    out, err = capsys.readouterr()
    return code, out, err


def lines(path):
    return [json.loads(x) for x in path.read_text().splitlines()]


@pytest.mark.processes
def test_outputs_resume_extend_refuse_and_processes(tiny, tmp_path, capsys):
    out = tmp_path / "out"
    code, stdout, err = run(capsys, "--out", str(out))
    assert code == 0, err
    recs = lines(out / "runs.jsonl")
    assert len(recs) == 2 * 2 * 2  # configurations x methods x seeds
    assert {(r["config"], r["method"], r["seed"]) for r in recs} == {
        (c, m, s) for c in ("d-0.5", "d-0.25") for m in ("mi_ucb", "expectimax")
        for s in (10_000, 10_001)}
    r = recs[0]
    assert len(r["confirmed_over_time"]) == 4 + 1
    assert r["confirmed_over_time"][-1] == r["metrics"]["confirmed"]
    assert r["wall_seconds"] > 0 and set(ex.COMPARED_KEYS) <= set(r["result"])
    rows = list(csv.DictReader((out / "runs.csv").open()))
    assert len(rows) == 8 and set(ex.CSV_FIELDS) == set(rows[0])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["seeds"] == [10_000, 10_001]
    cmp = summary["configs"]["d-0.5"]["comparisons"]["mi_ucb_vs_expectimax"]
    assert cmp["n"] == 2 and {"mean_diff_ci", "median_diff_ci", "sign_flip_p", "wilcoxon_p",
                              "rel_improvement_median", "rel_improvement_mean", "wins"} <= set(cmp)
    assert summary["configs"]["d-0.25"]["methods"]["mi_ucb"]["n"] == 2
    assert len(summary["fraction_over_time"]["d-0.5"]["mi_ucb"]["median"]) == 5
    mech = summary["configs"]["d-0.5"]["methods"]["mi_ucb"]["mechanism"]
    assert mech["runs"] == 2 and mech["term_steps"] == 2 * 2 * 4  # runs x robots x steps
    assert mech["confirmations"] == sum(
        x["metrics"]["confirmed"] for x in recs if (x["config"], x["method"]) == ("d-0.5",
                                                                                "mi_ucb"))
    assert "mechanism per method" in stdout
    for fig in ("fig_box.png", "fig_over_time.png", "fig_vs_value.png", "fig_improvement.png",
                "fig_example.png", "fig_terms.png"):  # the example is replayed and checked
        assert (out / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", fig
    assert "mi_ucb minus each other method" in stdout and "8/8 runs" in err

    # again: nothing redone, the same outputs
    before = (out / "runs.jsonl").read_bytes()
    code, stdout, err = run(capsys, "--out", str(out))
    assert code == 0, err
    assert "8 already in" in err and "0 to do" in err
    assert (out / "runs.jsonl").read_bytes() == before
    assert json.loads((out / "summary.json").read_text())["configs"] == summary["configs"]

    # a torn last line (killed mid-write) is cut off; --runs 3 adds only the third seed
    with open(out / "runs.jsonl", "a") as f:
        f.write('{"experiment": "tiny", "conf')
    code, stdout, err = run(capsys, "--out", str(out), "--runs", "3")
    assert code == 0, err
    assert "incomplete last line" in err and "8 already in" in err and "4 to do" in err
    recs3 = lines(out / "runs.jsonl")
    assert recs3[:8] == recs and {r["seed"] for r in recs3[8:]} == {10_002}
    assert json.loads((out / "summary.json").read_text())["configs"]["d-0.5"]["comparisons"][
        "mi_ucb_vs_expectimax"]["n"] == 3

    # one real multi-process run (miucb up) of the first configuration agrees exactly
    code, stdout, err = run(capsys, "--out", str(out), "--runs", "3", "--methods", "mi_ucb",
                            "--processes", "1")
    assert code == 0, (stdout, err)
    procs = lines(out / "processes.jsonl")
    assert [(p["config"], p["method"], p["seed"], p["agree"]) for p in procs] == [
        ("d-0.5", "mi_ucb", 10_000, True)]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["processes_agree"] is True
    assert "all agree exactly" in stdout
    # the team file it wrote loads back as the very scenario of the in-process runs
    team = out / "processes" / "d-0.5-mi_ucb.yaml"
    assert ex.scenario_hash(load_scenario(team)) == recs[0]["scenario_hash"]
    results = json.loads((out / "processes" / "d-0.5-mi_ucb-10000" / "results.json").read_text())
    assert ex.compare_results(results, recs[0]["result"]) == []

    # the team file changed under the same DIR: refused, nothing written
    tiny_team(tiny, prior=0.04)
    before = (out / "runs.jsonl").read_bytes()
    code, stdout, err = run(capsys, "--out", str(out))
    assert code == 2
    assert "different scenario" in err and "another" in err
    assert (out / "runs.jsonl").read_bytes() == before


def test_compare_results_names_the_differing_keys():
    base = {"confirmations": [{"cell": 3, "robot": "r", "step": 2}], "distance": {"r": 2.5},
            "fraction": 0.5, "reward_per_distance": 0.4, "steps": 4,
            "history": [{"step": 1, "poses": {"r": [1.0, 2.0]}}]}
    proc = json.loads(json.dumps(base))
    assert ex.compare_results({**proc, "completed": True}, base) == []
    proc["history"][0]["poses"]["r"] = [1.0, 2.5]
    proc["steps"] = 5
    assert ex.compare_results(proc, base) == ["steps", "history"]


def test_confirmed_over_time_is_cumulative_and_padded():
    res = {"confirmations": [{"step": 2}, {"step": 2}, {"step": 3}]}
    assert ex.confirmed_over_time(res, 5) == [0, 0, 2, 3, 3, 3]


def test_registry(monkeypatch, capsys):
    names = set(ex.EXPERIMENTS)
    assert {"paper-two-robots", "paper-composition", "sweep-delta", "sweep-budget",
            "sweep-drops"} <= names
    # a method the core does not accept yet is left out, and appears once it does
    ghost = ex.Method("ghost", {"mission": {"objective": "ghost"}})
    assert not ghost.available and "ghost" not in ex.methods()
    monkeypatch.setattr(registry, "ALL_METHODS", (*ex.ALL_METHODS, ghost))  # where it lives
    assert "ghost" not in ex.methods() and "not accepted by the core yet: ghost" in (
        ex.registry_text())
    assert {"mi_ucb", "expectimax"} <= set(ex.methods())
    # composition: the first k robots scout
    e = ex.EXPERIMENTS["paper-composition"]
    base = load_scenario(ex.team_path(e.team))
    cells = ex.plan_cells(e, base, ["mi_ucb"])
    assert [sum(r.is_scout for r in c.scenario.robots) for c in cells] == [1, 2, 3, 4]
    assert all(all(r.is_task for r in c.scenario.robots) for c in cells)
    assert cells[1].scenario.mission.objective == "mi_ucb"
    # sweep-delta runs expectimax once, as the reference
    e = ex.EXPERIMENTS["sweep-delta"]
    cells = ex.plan_cells(e, load_scenario(ex.team_path(e.team)), e.method_names())
    assert [c.key for c in cells if c.method.name == "expectimax"] == [
        ("reference", "expectimax")]
    assert sorted(c.scenario.mission.delta for c in cells if c.method.name == "mi_ucb") == [
        0.1, 0.25, 0.5, 1.0]


def test_an_experiment_needing_a_missing_simulate_keyword_is_not_available(monkeypatch,
                                                                           capsys, tmp_path):
    e = ex.Experiment("needs", "paper-two-robots.yaml", "", (ex.Configuration("c"),),
                      requires=("no_such_keyword",))
    monkeypatch.setitem(ex.EXPERIMENTS, "needs", e)
    assert cli.main(["experiment", "needs", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "not available yet" in err and "no_such_keyword" in err
    assert not (tmp_path / "o").exists()


def test_bad_arguments(tiny, tmp_path, capsys):
    out = str(tmp_path / "o")
    assert cli.main(["experiment", "nope", "--out", out]) == 2
    assert "no experiment 'nope'" in capsys.readouterr().err
    assert cli.main(["experiment", "tiny", "--out", out, "--methods", "mi_ucb,bogus"]) == 2
    assert "no method 'bogus'" in capsys.readouterr().err
    assert cli.main(["experiment", "tiny", "--out", out, "--runs", "1", "--processes", "2"]) == 2
    assert "more than --runs" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        cli.main(["experiment", "tiny", "--runs", "0"])
    assert e.value.code == 2


def test_another_experiment_in_the_same_dir_is_refused(tiny, tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "runs.jsonl").write_text(json.dumps({"experiment": "other", "config": "c",
                                                "method": "mi_ucb", "seed": 1,
                                                "scenario_hash": "x"}) + "\n")
    assert cli.main(["experiment", "tiny", "--out", str(out)]) == 2
    assert "experiment 'other'" in capsys.readouterr().err


def test_progress_line():
    assert ex.progress_line(0, 200, 0, 0.0, width=10) == "[..........] 0/200 runs"
    assert ex.progress_line(106, 200, 50, 105.0, width=10) == (
        "[#####.....] 106/200 runs, 2.1 s/run, ~3m17s left")


@pytest.mark.processes
def test_a_disagreeing_process_run_exits_1(tiny, tmp_path, capsys, monkeypatch):
    def fake_up(team, seed, run_dir, timeout=None):  # a "multi-process run" that went wrong
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "results.json").write_text(json.dumps({"steps": 999}))
        return 0

    monkeypatch.setattr(processes, "run_process", fake_up)
    out = tmp_path / "o"
    code, stdout, err = run(capsys, "--out", str(out), "--runs", "1", "--methods", "mi_ucb",
                            "--processes", "1")
    assert code == 1
    assert "DISAGREE" in stdout and "does not agree" in err
    assert json.loads((out / "summary.json").read_text())["processes_agree"] is False


# -- --cluster: the same runs on a dask.distributed cluster


def _without_wall_time(path) -> list[bytes]:
    """runs.jsonl's lines, byte for byte but for the wall_seconds value, in a fixed order (runs
    finish in any order, on the pool as on a cluster)."""
    return sorted(re.sub(rb'"wall_seconds":[-+.0-9eE]+', b'"wall_seconds":_', line)
                  for line in path.read_bytes().splitlines())


def _start(cmd: list[str], log: Path, env: dict[str, str]) -> subprocess.Popen:
    with open(log, "wb") as f:  # the child keeps its own copy of the descriptor
        return subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT, env=env,
                                start_new_session=True)


@pytest.mark.processes
def test_a_cluster_gives_the_local_pools_runs(tiny, tmp_path, capsys):
    """A dask scheduler and two workers, started here as processes on loopback: the tiny
    experiment (2 seeds, one method, both configurations) run through them gives the very
    runs.jsonl of the local pool (but for wall times), resumes like it, and the processes are
    ended by PID whatever happens."""
    from distributed import Client

    # started as docs/cluster.md starts them, from a clean shell: no numpy or OpenBLAS setting
    # inherited from this process (dask loads numpy before miucb)
    env = {**{k: v for k, v in os.environ.items() if not k.startswith(("NPY_", "OPENBLAS_"))},
           "PYTHONPATH": os.pathsep.join([str(ROOT), *filter(None, [os.environ.get(
               "PYTHONPATH")])])}
    sched_file = tmp_path / "scheduler.json"
    dask = [sys.executable, "-m", "dask"]
    procs: list[subprocess.Popen] = []
    logs = [tmp_path / "scheduler.log", tmp_path / "worker-1.log", tmp_path / "worker-2.log"]

    def logs_text() -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}" for p in logs if p.exists())

    try:
        procs.append(_start([*dask, "scheduler", "--host", "127.0.0.1", "--port", "0",
                             "--no-dashboard", "--scheduler-file", str(sched_file),
                             "--idle-timeout", "300"], logs[0], env))
        wait_for(lambda: sched_file.exists() and sched_file.stat().st_size > 0, 60,
                 "the scheduler's file")
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:"), address
        for i, log in enumerate(logs[1:], 1):
            procs.append(_start([*dask, "worker", address, "--name", f"w{i}", "--nthreads", "1",
                                 "--no-nanny", "--no-dashboard", "--host", "127.0.0.1",
                                 "--local-directory", str(tmp_path / f"w{i}"),
                                 "--death-timeout", "60"], log, env))
        with Client(address, timeout=30, set_as_default=False) as client:
            client.wait_for_workers(2, timeout=60)
            told = client.run(lambda: sorted(k for k in os.environ
                                             if k.startswith(("NPY_", "OPENBLAS_"))))
            assert all(v == [] for v in told.values()), told

        common = ["--runs", "2", "--methods", "mi_ucb"]
        on_cluster, local = tmp_path / "cluster", tmp_path / "local"
        code = cli.main(["experiment", "tiny", *common, "--cluster", address,
                         "--out", str(on_cluster)])
        out, err = capsys.readouterr()
        assert code == 0, (err, logs_text())
        assert f"4 to do on the cluster at {address} (2 worker(s) now)" in err
        assert "4/4 runs" in err
        code, out_l, err_l = run(capsys, *common, "--out", str(local))
        assert code == 0, err_l
        assert len(_without_wall_time(on_cluster / "runs.jsonl")) == 4
        assert _without_wall_time(on_cluster / "runs.jsonl") == _without_wall_time(
            local / "runs.jsonl")
        assert (on_cluster / "summary.json").exists() and "mi_ucb" in out

        # the same resumable store: nothing redone, through the cluster or the pool
        before = (on_cluster / "runs.jsonl").read_bytes()
        assert cli.main(["experiment", "tiny", *common, "--cluster", address,
                         "--out", str(on_cluster)]) == 0
        assert "4 already in" in capsys.readouterr().err
        assert (on_cluster / "runs.jsonl").read_bytes() == before

        # a shipped experiment as issue 25 found it (its MI-UCB runs took other actions on
        # workers that had loaded numpy first): the local pool's runs, byte for byte
        shipped = ["experiment", "paper-two-robots-faithful", "--runs", "2",
                   "--methods", "mi_ucb,expectimax"]
        assert cli.main([*shipped, "--cluster", address, "--out", str(tmp_path / "c2")]) == 0
        assert cli.main([*shipped, "--jobs", "2", "--out", str(tmp_path / "l2")]) == 0
        capsys.readouterr()
        assert len(_without_wall_time(tmp_path / "c2" / "runs.jsonl")) == 4
        assert _without_wall_time(tmp_path / "c2" / "runs.jsonl") == _without_wall_time(
            tmp_path / "l2" / "runs.jsonl")
    finally:
        stop_all(procs)
    assert all(p.poll() is not None for p in procs)


def test_cluster_errors_are_one_line_and_exit_2(tiny, tmp_path, capsys, monkeypatch):
    out = str(tmp_path / "o")
    # dask not installed (an import that fails, as it does without the cluster extra)
    monkeypatch.setitem(sys.modules, "distributed", None)
    assert cli.main(["experiment", "tiny", "--out", out, "--cluster", "tcp://127.0.0.1:1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "needs dask.distributed" in err and "[cluster]" in err
    assert not (tmp_path / "o").exists()  # refused before anything was made
    monkeypatch.delitem(sys.modules, "distributed")
    # no scheduler there: a free loopback port nobody listens on
    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT", 1.0)
    address = f"tcp://127.0.0.1:{free_port()}"
    assert cli.main(["experiment", "tiny", "--out", out, "--cluster", address]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"--cluster {address}: cannot reach the scheduler" in err
    assert not (tmp_path / "o" / "runs.jsonl").exists()  # nothing run
    # --jobs belongs to the local pool
    assert cli.main(["experiment", "tiny", "--out", out, "--cluster", address,
                     "--jobs", "2"]) == 2
    assert "--jobs is for the local pool" in capsys.readouterr().err


def test_a_worker_with_other_code_refuses_the_run(tiny):
    """run_task rechecks the scenario hash: a worker whose miucb keys the run otherwise (other
    code on another machine) fails it rather than record a run of another experiment."""
    e = ex.EXPERIMENTS["tiny"]
    cell = ex.plan_cells(e, load_scenario(tiny), ["mi_ucb"])[0]
    task = {"experiment": "tiny", "config": cell.config.name, "method": "mi_ucb",
            "seed": 10_000, "value": None, "hash": "0123456789abcdef",
            "scenario": cell.scenario.model_dump(mode="json"), "simulate": {}}
    with pytest.raises(RuntimeError, match="same miucb code on every machine"):
        ex.run_task(task)
