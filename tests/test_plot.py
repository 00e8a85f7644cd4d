"""`miucb plot`: figures from a results JSON and from a world ledger, and the replayed belief
equal to the one every planner held in an in-process run of the same mission."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
from PIL import Image

import deploy.simulate as sim_mod
from deploy.cli import main as cli_main
from deploy.plot.mission import DPI, figure_inches, load_run, replay
from miucb_agent.core import AgentCore
from miucb_world.kernel.scenario import load_scenario

from .conftest import TEAMS
from .procs import Team, cli, write_team

pytestmark = pytest.mark.processes  # every test here starts processes

TINY = dict(mission={"steps": 6}, planner={"iterations": 200, "rounds": 2})


def size_of(team) -> tuple[int, int]:
    """The PNG's and every GIF frame's pixels: the figure's inches (its key's rows) at DPI."""
    w, h = figure_inches(load_scenario(team))
    return round(w * DPI), round(h * DPI)


def run_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(cli(*args), capture_output=True, text=True, timeout=timeout)


def refused(capsys, *args: str) -> str:
    """`miucb plot ARGS` in this process, which must refuse with exit status 2 (a subprocess
    would pay the command's start-up to say one line); what it said on stderr."""
    code = cli_main(["plot", *args])
    err = capsys.readouterr().err
    assert code == 2, err
    return err


def simulate_capturing(scenario, seed):
    """`simulate`, keeping its AgentCores and every robot's belief after each step."""
    agents: list[AgentCore] = []

    class Capturing(AgentCore):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            agents.append(self)

    per_step: list[dict[str, np.ndarray]] = []
    orig = sim_mod.AgentCore
    sim_mod.AgentCore = Capturing  # the runner builds its planners through this name
    try:
        res = sim_mod.simulate(scenario, seed, lambda rec, world: per_step.append(
            {a.robot: a.belief.p.copy() for a in agents}))
    finally:
        sim_mod.AgentCore = orig
    return res, agents, per_step


def check_png(path, size):
    with Image.open(path) as im:
        assert im.format == "PNG" and im.size == size


def check_gif(path, frames, size):
    with Image.open(path) as im:
        assert im.format == "GIF" and im.size == size
        assert im.n_frames == frames
        assert im.is_animated


def test_plot_results_json_and_replay_equals_the_planners_belief(tmp_path, capsys):
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", **TINY)
    results, png, gif = tmp_path / "r.json", tmp_path / "r.png", tmp_path / "r.gif"
    p = run_cli("simulate", str(team), "--seed", "2", "--quiet", "--json", str(results))
    assert p.returncode == 0, p.stderr
    p = run_cli("plot", str(results), "--team", str(team), "-o", str(png), "--gif", str(gif))
    assert p.returncode == 0, p.stderr
    run = load_run(results)
    steps = len(run.steps)  # the start look and every step of the history
    assert steps == 1 + len(json.loads(results.read_text())["history"])
    check_png(png, size_of(team))
    check_gif(gif, steps, size_of(team))
    assert f"wrote {png} (step {steps - 1} of {steps - 1})" in p.stdout

    # the belief rebuilt from the world equals every planner's, after every step and at the end
    scenario = load_scenario(team)
    frames, belief, _ = replay(scenario, run)
    res, agents, per_step = simulate_capturing(scenario, 2)
    assert len(agents) == 2 and len(per_step) == len(frames) - 1
    for a in agents:
        assert np.array_equal(a.belief.n_pos, belief.n_pos)
        assert np.array_equal(a.belief.n_neg, belief.n_neg)
        assert np.array_equal(a.belief.confirmed, belief.confirmed)
        assert np.array_equal(a.belief.empty, belief.empty)
        assert a.belief.same_as(belief)
    assert belief.n_pos.sum() + belief.n_neg.sum() > 0
    for f, beliefs in zip(frames[1:], per_step, strict=True):
        for p_agent in beliefs.values():
            assert np.array_equal(f.p, p_agent), f.step
    assert {c["cell"] for c in res.confirmations} == set(np.flatnonzero(belief.confirmed))

    # --step N draws that step; a step the run does not have is a clear error
    p = run_cli("plot", str(results), "--team", str(team), "-o", str(tmp_path / "s2.png"),
                "--step", "2")
    assert p.returncode == 0 and "(step 2 of" in p.stdout, p.stderr
    check_png(tmp_path / "s2.png", size_of(team))
    assert "step 99 is not in the run" in refused(capsys, str(results), "--team", str(team),
                                                   "--step", "99")


def test_plot_ledger_of_a_world_run(tmp_path, capsys):
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", **TINY)
    with Team(team, tmp_path, 3, ["red", "green"]) as t:
        t.start_world()
        for r in t.robots:
            t.start_agent(r)
        codes = t.wait_all(timeout=25)
    assert all(c == 0 for c in codes.values()), (codes, t.log("world"))
    png, gif = tmp_path / "l.png", tmp_path / "l.gif"
    p = run_cli("plot", str(t.ledger), "--team", str(team), "-o", str(png), "--gif", str(gif))
    assert p.returncode == 0, p.stderr
    scenario = load_scenario(team)
    ledger_run, results_run = load_run(t.ledger), load_run(t.results)
    assert ledger_run.source == "ledger" and ledger_run.seed == 3
    check_png(png, size_of(team))
    check_gif(gif, len(ledger_run.steps), size_of(team))
    # ledger and results JSON of the same run replay to the same belief, equal to simulate's
    _, from_ledger, _ = replay(scenario, ledger_run)
    _, from_results, _ = replay(scenario, results_run)
    _, agents, _ = simulate_capturing(scenario, 3)
    assert from_ledger.same_as(from_results)
    for a in agents:
        assert np.array_equal(a.belief.n_pos, from_ledger.n_pos)
        assert np.array_equal(a.belief.n_neg, from_ledger.n_neg)
    # the shipped team of the same name has the same map and sensors: found without --team
    p = run_cli("plot", str(t.ledger), "-o", str(tmp_path / "shipped.png"))
    assert p.returncode == 0, p.stderr
    # a team file that is not the run's is refused, with the reason
    (tmp_path / "other").mkdir()
    other = write_team(tmp_path / "other", TEAMS / "paper-two-robots.yaml", targets={"count": 4})
    err = refused(capsys, str(t.ledger), "--team", str(other), "-o", str(tmp_path / "x.png"))
    assert "the run had 3 targets" in err, err
    assert not (tmp_path / "x.png").exists()
    # a YAML file is neither a ledger nor a results JSON
    assert "neither an SQLite ledger nor a results JSON" in refused(capsys, str(team))


def test_partition_digest_figure_draws_agreement(tmp_path):
    # the deploy.watch.digests figure from a made-up run: r1/r2 and r3/r4 split at step 2,
    # agree at 4
    from deploy.watch.digests import draw

    d = {"r1": {1: "a", 2: "b", 3: "b", 4: "z"}, "r2": {1: "a", 2: "b", 3: "b", 4: "z"},
         "r3": {1: "a", 2: "c", 3: "c", 4: "z"}, "r4": {1: "a", 2: "c", 3: "c", 4: "z"}}
    out = tmp_path / "fig.png"
    draw({"a run": {"digests": d, "split": 2, "healed": 4}}, out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 5000


@pytest.mark.processes
def test_plot_draws_a_run_directory_of_an_unshipped_team_alone(tmp_path):
    """`miucb up` keeps the scenario it ran in its output directory, so `miucb plot DIR` needs
    no --team even for a team file that is not shipped (and is gone); without it, plot says to
    pass --team."""
    team = write_team(tmp_path, TEAMS / "paper-two-robots-faithful.yaml", name="my-own-team",
                      mission={"steps": 3})
    out = tmp_path / "run"
    r = subprocess.run(cli("up", str(team), "--port", "0", "--out", str(out), "--insecure"),
                       capture_output=True, text=True, timeout=180, cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    team.unlink()
    png = tmp_path / "run.png"
    assert cli_main(["plot", str(out), "-o", str(png)]) == 0
    assert Image.open(png).size[0] == 7 * DPI
    (out / "scenario.json").unlink()
    r = subprocess.run(cli("plot", str(out), "-o", str(png)), capture_output=True, text=True,
                       timeout=120)
    assert r.returncode != 0 and "pass --team" in r.stderr and "my-own-team" in r.stderr
