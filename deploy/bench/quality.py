"""`miucb bench --quality`: what the planner's rollouts buy.

Plan quality per unit of compute is the figure that matters (docs/planner.md). At stored
probe states of a mission (deploy/bench/probes.py: the start; mid-mission with a likely unconfirmed
target within the robot's reach; late) a fresh planner per seed searches with the teammates'
plan distributions frozen, and after each budget the sequence it would act on (and broadcasts
as its best) is scored exactly: its difference reward averaged over every teammate's
distribution (`objectives.ExpectedDifference`). The reference per state is a much stronger
search: beam search with exact evaluation from every first move (exhaustive where the
sequences are few enough), and the best sequence any planner run found.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from deploy.bench.probes import PROBE_SEED, ProbeState, states_for
from miucb_agent.decmcts import DecMCTS
from miucb_agent.decmcts_compiled import CompiledDecMCTS
from miucb_agent.objectives import ExpectedDifference, localize
from miucb_world.kernel.geometry import Pose
from miucb_world.kernel.scenario import Scenario

BUDGETS = (100, 300, 1000, 3000, 10000)
EXHAUSTIVE_MAX = 40_000  # sequences; above this the reference is beam search
BEAM_WIDTH = 64
WALLS = (0.1, 0.5)  # seconds of planning: compiled planner against the numpy reference


def fresh_planner(scenario: Scenario, state: ProbeState, seed: int,
                  cls: type = CompiledDecMCTS) -> DecMCTS:
    """The probed robot's planner rebuilt from scratch on `state`."""
    pl = cls(scenario, state.robot, seed, state.grid)
    pl.reset(state.pose, state.step)
    pl.set_values(state.values)
    for robot, step, pose in state.moved:
        pl.teammate_moved(robot, step, pose)
    for p in state.plans:
        pl.receive(p)
    return pl


class Scorer:
    """Exact expected difference reward of a sequence from the state's root."""

    def __init__(self, pl: DecMCTS):
        self.pl = pl
        tms = [([localize(f, pl.g2l) for f in tm.footprints], tm.probs)
               for tm in pl.teammates.values()]
        self.exact = ExpectedDifference(pl.local_values, tms)
        self._cache: dict[tuple[int, ...], float] = {}

    def __call__(self, seq: tuple[int, ...]) -> float:
        v = self._cache.get(seq)
        if v is None:
            pl = self.pl
            poses = pl.motion.rollout_poses(pl.root_pose, seq)
            v = self.exact.value(pl.footprint([pl.grid.cell_of(p) for p in poses]))
            self._cache[seq] = v
        return v


def _extend(pl: DecMCTS, seqs: Iterable[tuple[tuple[int, ...], Pose]]):
    for seq, pose in seqs:
        for a, nxt, _ in pl.motion.moves(pose):
            yield seq + (a,), nxt


def reference(pl: DecMCTS, score: Scorer) -> tuple[dict[int, tuple[float, tuple]], str]:
    """Best value and sequence per first move: exhaustive when there are at most
    EXHAUSTIVE_MAX sequences, else beam search (width BEAM_WIDTH per first move) scored
    exactly. Returns ({first move: (value, sequence)}, how it was found)."""
    depth = pl.max_depth
    k = pl.scenario.mission.headings
    exhaustive = k ** depth <= EXHAUSTIVE_MAX
    best: dict[int, tuple[float, tuple]] = {}
    for first, pose, _ in pl.motion.moves(pl.root_pose):
        level = [((first,), pose)]
        top = (score((first,)), (first,))
        for _ in range(depth - 1):
            nxt = list(_extend(pl, level))
            if not nxt:
                break
            if not exhaustive and len(nxt) > BEAM_WIDTH:
                vals = [score(s) for s, _ in nxt]
                keep = np.argsort(vals, kind="stable")[::-1][:BEAM_WIDTH]
                nxt = [nxt[i] for i in keep]
            level = nxt
            for s, _ in level:
                v = score(s)
                if v > top[0]:
                    top = (v, s)
        best[first] = top
    how = "exhaustive" if exhaustive else f"beam {BEAM_WIDTH}/first move"
    return best, how


@dataclass
class Trace:
    """One planner seed's figures at each budget."""

    values: list[float]
    first: list[int]
    max_q: list[float]
    seqs: list[tuple[int, ...]]
    x_changed: int
    resamples: int


def trace(pl: DecMCTS, score: Scorer, budgets: Iterable[int]) -> Trace:
    t = Trace([], [], [], [], 0, 0)
    done = 0
    for b in budgets:
        pl.iterate(b - done)
        done = b
        seq = pl.chosen()
        t.seqs.append(seq)
        t.values.append(score(seq) if seq else 0.0)
        t.first.append(seq[0] if seq else -1)
        t.max_q.append(max(pl.q) if pl.q else 0.0)
    t.x_changed, t.resamples = pl.x_changes, pl.resamples
    return t


def agreement(moves: list[int]) -> float:
    """Share of seeds whose first move is the most common one."""
    return max(moves.count(m) for m in set(moves)) / len(moves)


def probe(scenario: Scenario, state: ProbeState, seeds: int, budgets: tuple[int, ...],
          cls: type = CompiledDecMCTS, judge: ProbeState | None = None) -> dict:
    """Planners on `state`, their plans scored exactly on `judge` (the same robot at the same
    pose and step; by default `state` itself), against the reference search on `judge`."""
    judge = judge or state
    score = Scorer(fresh_planner(scenario, judge, 0, cls))
    traces = []
    t0 = time.perf_counter()
    for s in range(seeds):
        traces.append(trace(fresh_planner(scenario, state, s, cls), score, budgets))
    plan_s = time.perf_counter() - t0
    ref_by_move, how = reference(fresh_planner(scenario, judge, 0), score)
    for t in traces:  # the best of every run counts towards the reference too
        for seq, v in zip(t.seqs, t.values, strict=True):
            if seq and v > ref_by_move.get(seq[0], (-math.inf,))[0]:
                ref_by_move[seq[0]] = (v, seq)
    ranked = sorted(ref_by_move.items(), key=lambda kv: -kv[1][0])
    ref, ref_move = ranked[0][1][0], ranked[0][0]
    runner_up = ranked[1][1][0] if len(ranked) > 1 else -math.inf
    decisive = ref > 0 and runner_up < 0.95 * ref  # best first move >= 5% better
    rows = []
    for i, b in enumerate(budgets):
        vals = [t.values[i] for t in traces]
        firsts = [t.first[i] for t in traces]
        rows.append({
            "budget": b, "mean": statistics.fmean(vals), "worst": min(vals),
            "sem": statistics.stdev(vals) / math.sqrt(len(vals)) if len(vals) > 1 else 0.0,
            "mean_ratio": statistics.fmean(vals) / ref if ref > 0 else 1.0,
            "worst_ratio": min(vals) / ref if ref > 0 else 1.0,
            "agree": agreement(firsts), "ref_move_share": firsts.count(ref_move) / len(firsts),
            "max_q": statistics.fmean(t.max_q[i] for t in traces),
        })
    return {"state": state.label, "robot": state.robot, "step": state.step, "reference": ref,
            "reference_how": how, "reference_move": ref_move, "runner_up": runner_up,
            "decisive": decisive, "rows": rows, "plan_seconds": plan_s,
            "x_changed": sum(t.x_changed for t in traces),
            "resamples": sum(t.resamples for t in traces)}


def quality_rows() -> list[tuple[str, Scenario]]:
    from deploy.bench.scenarios import scaling_scenario
    from deploy.teamfile import shipped_team
    from miucb_world.kernel.scenario import load_scenario

    return [("paper-two-robots", load_scenario(shipped_team("paper-two-robots"))),
            ("paper-composition", load_scenario(shipped_team("paper-composition"))),
            ("scale-40-4-8", scaling_scenario(40, 4, 8)),
            # eight robots on 100 m x 100 m: the probed robot has 2-5 teammates out of reach
            ("scale-eight-100", load_scenario(shipped_team("scale-eight-100")))]


def format_probe(row: str, r: dict, team_budget: int) -> list[str]:
    out = [f"{row} {r['state']} (robot {r['robot']}, step {r['step']}): reference "
           f"{r['reference']:.3f} ({r['reference_how']}), best first move {r['reference_move']}"
           f"{' (decisive: others <95%)' if r['decisive'] else ''}; X changed at "
           f"{r['x_changed']} of {r['resamples']} resamples; {r['plan_seconds']:.1f} s planning"]
    for x in r["rows"]:
        mark = " <- team budget" if x["budget"] == team_budget else ""
        out.append(f"  {x['budget']:>6}  mean {x['mean']:7.3f} ({x['mean_ratio']:6.1%})  worst "
                   f"{x['worst']:7.3f} ({x['worst_ratio']:6.1%})  sem {x['sem']:.3f}  agree "
                   f"{x['agree']:4.0%}  ref move {x['ref_move_share']:4.0%}  max q "
                   f"{x['max_q']:.2f}{mark}")
    return out


def summary(results: list[dict]) -> list[str]:
    """One line per probe state at the team file's own budget: value against the reference
    (mean, worst seed), first-move agreement (and whether the state is decisive), max q, and
    whether the anytime curve rises from 300 to 1k to 10k rollouts (within one standard error)."""
    w = max([28] + [len(r["row"] + r["state"]) + 5 for r in results])
    out = [f"{'row / state':<{w}}{'budget':>7}{'mean':>8}{'worst':>8}{'agree':>7}{'max q':>7}"
           f"  rises 300->1k->10k"]
    for r in results:
        rows = {x["budget"]: x for x in r["rows"]}
        t = rows[r["team_budget"]]
        rises = "-"
        if {300, 1000, 10000} <= rows.keys():
            a, b, c = rows[300], rows[1000], rows[10000]
            rises = "yes" if (b["mean"] + b["sem"] >= a["mean"] - a["sem"]
                              and c["mean"] + c["sem"] >= b["mean"] - b["sem"]) else "no"
        agree = f"{t['agree']:.0%}" + ("*" if r["decisive"] else "")
        out.append(f"{r['row'] + ' / ' + r['state']:<{w}}{t['budget']:>7}{t['mean_ratio']:>8.1%}"
                   f"{t['worst_ratio']:>8.1%}{agree:>7}{t['max_q']:>7.2f}  {rises}")
    out.append("(* a decisive state: the reference's best first move beats every other by >= 5%)")
    return out


def run_quality(seeds: int = 8, budgets: tuple[int, ...] = BUDGETS,
                rows: list[tuple[str, Scenario]] | None = None,
                planner: dict | None = None, remake: bool = False,
                listen_radius: float | None = None) -> list[dict]:
    """The plan-quality section, on the stored probe states (deploy/bench/probes.py; `remake`
    makes them again with today's planner). `planner` (setting overrides) changes the
    planner that is probed, never the states, so variants compare on the same states.
    `listen_radius`: instead, what a listening radius costs (`run_radius`)."""
    if listen_radius is not None:
        return run_radius(listen_radius, seeds, budgets)
    print(f"Stored probe states from seed {PROBE_SEED} (a tuning seed); {seeds} planner seeds "
          f"each; "
          f"values are exact expected\ndifference rewards of the sequence each planner would "
          f"act on, as % of the reference.", flush=True)
    results = []
    t0 = time.perf_counter()
    for row, sc in rows or quality_rows():
        bs = tuple(sorted(set(budgets) | {sc.planner.iterations}))
        probed = sc.with_overrides(planner=planner) if planner else sc
        for state in states_for(row, sc, remake):
            r = probe(probed, state, seeds, bs)
            r["row"], r["team_budget"] = row, sc.planner.iterations
            results.append(r)
            print("\n".join(format_probe(row, r, sc.planner.iterations)), flush=True)
    print("\n" + "\n".join(summary(results)))
    print(f"plan quality took {time.perf_counter() - t0:.0f} s", flush=True)
    return results


def run_radius(radius: float, seeds: int = 8, budgets: tuple[int, ...] = BUDGETS,
               row: str = "scale-eight-100") -> list[dict]:
    """`miucb bench --quality --listen-radius R`: what a radius costs a plan. A mission of the
    eight-robot 100 m team whose robots listen within R (seed PROBE_SEED) is driven to the
    probe moments; there the probed robot plans once on what it holds (the readings due to it,
    the plans of the teammates it hears) and once on what the whole team knows, and both plans
    are scored exactly on the team's knowledge, against the reference search on it. Made on
    the fly, not stored: the two views of one moment are compared in one run."""
    from deploy.bench.probes import heard_states
    from miucb_world.kernel.regions import regions_for

    sc = dict(quality_rows())[row]
    regions = regions_for(sc, {"zenoh": {"listen_radius_m": radius}})
    print(f"What a {radius:g} m listening radius costs a plan: {row}, seed {PROBE_SEED} (a "
          f"tuning seed), {seeds} planner seeds per view; values are exact expected\n"
          "difference rewards on the team's knowledge of the moment, as % of the reference "
          "search on it.", flush=True)
    t0 = time.perf_counter()
    bs = tuple(sorted(set(budgets) | {sc.planner.iterations}))
    results = []
    for heard, team in heard_states(sc, regions):
        for view, state in (("team", team), (f"within {radius:g} m", heard)):
            r = probe(sc, state, seeds, bs, judge=team)
            r["row"], r["team_budget"] = f"{row} {view}", sc.planner.iterations
            results.append(r)
            print("\n".join(format_probe(r["row"], r, sc.planner.iterations)), flush=True)
        print(f"  (the robot hears {len(heard.plans)} of its {len(team.plans)} teammates' "
              "plans)", flush=True)
    print("\n" + "\n".join(summary(results)))
    print(f"plan quality took {time.perf_counter() - t0:.0f} s", flush=True)
    return results


def timed_trace(pl: DecMCTS, score: Scorer, walls: Iterable[float],
                chunk: int = 10) -> tuple[list[float], list[int]]:
    """The chosen sequence's exact value after each (cumulative) planning time, and the
    rollouts done by then. Time is this process's CPU time (what an idle core gives as wall
    time), so other work on a shared machine does not shorten a path's budget; scoring the
    chosen sequence is not counted."""
    values, counts, spent, done = [], [], 0.0, 0
    for w in walls:
        t0 = time.process_time()
        while spent + (time.process_time() - t0) < w:
            pl.iterate(chunk)
            done += chunk
        spent += time.process_time() - t0
        seq = pl.chosen()
        values.append(score(seq) if seq else 0.0)
        counts.append(done)
    return values, counts


def equal_time(scenario: Scenario, state: ProbeState, seeds: int,
               walls: tuple[float, ...] = WALLS) -> dict:
    """The compiled planner against the numpy reference (DecMCTS) at equal planning time, seed
    by seed (the same seed on both; the order alternates so drift in the machine's speed is
    shared)."""
    paths = {"compiled": CompiledDecMCTS, "numpy": DecMCTS}
    score = Scorer(fresh_planner(scenario, state, 0))
    for cls in paths.values():  # compile the kernel and fill the caches before any timing
        fresh_planner(scenario, state, 0, cls).iterate(20)
    got: dict[str, list[tuple[list[float], list[int]]]] = {name: [] for name in paths}
    for s in range(seeds):
        order = list(paths.items()) if s % 2 == 0 else list(paths.items())[::-1]
        for name, cls in order:
            got[name].append(timed_trace(fresh_planner(scenario, state, s, cls), score, walls))
    rows = []
    for i, w in enumerate(walls):
        c = [v[i] for v, _ in got["compiled"]]
        p = [v[i] for v, _ in got["numpy"]]
        diff = [a - b for a, b in zip(c, p, strict=True)]
        sem = statistics.stdev(diff) / math.sqrt(len(diff)) if len(diff) > 1 else 0.0
        rows.append({
            "seconds": w, "compiled_mean": statistics.fmean(c), "compiled_worst": min(c),
            "numpy_mean": statistics.fmean(p), "numpy_worst": min(p),
            "compiled_rollouts": statistics.fmean(n[i] for _, n in got["compiled"]),
            "numpy_rollouts": statistics.fmean(n[i] for _, n in got["numpy"]),
            "diff": statistics.fmean(diff), "diff_sem": sem,
            "no_lower": statistics.fmean(diff) + sem >= 0.0})
    return {"state": state.label, "robot": state.robot, "step": state.step, "rows": rows}


def run_equal_time(seeds: int = 8, walls: tuple[float, ...] = WALLS,
                   rows: list[tuple[str, Scenario]] | None = None) -> list[dict]:
    """`miucb bench --quality --wall`: chosen-plan value of the compiled planner and the numpy
    reference at equal planning time, on the stored probe states."""
    print(f"Stored probe states from seed {PROBE_SEED}; {seeds} planner seeds each; the "
          f"compiled planner and the numpy reference (DecMCTS)\nplan for the same CPU time from "
          f"the same seed; values are exact expected difference rewards\nof the sequence each "
          f"would act on; diff = compiled - numpy (mean over seeds, +- its standard error).",
          flush=True)
    t0 = time.perf_counter()
    header = (f"{'row / state':<28}{'s':>5}{'compiled':>10}{'worst':>8}{'numpy':>8}{'worst':>8}"
              f"{'rollouts c/n':>15}{'diff':>16}  no lower")
    out, results = [header], []
    print(header, flush=True)
    for row, sc in rows or quality_rows():
        for state in states_for(row, sc):
            r = equal_time(sc, state, seeds, walls)
            r["row"] = row
            results.append(r)
            for x in r["rows"]:
                line = (f"{row + ' / ' + r['state']:<28}{x['seconds']:>5.1f}"
                        f"{x['compiled_mean']:>10.3f}{x['compiled_worst']:>8.3f}"
                        f"{x['numpy_mean']:>8.3f}{x['numpy_worst']:>8.3f}"
                        f"{x['compiled_rollouts']:>8.0f}/{x['numpy_rollouts']:<6.0f}"
                        f"{x['diff']:>+9.3f} +-{x['diff_sem']:.3f}  "
                        f"{'yes' if x['no_lower'] else 'NO'}")
                out.append(line)
                print(line, flush=True)
    held = sum(x["no_lower"] for r in results for x in r["rows"])
    total = sum(len(r["rows"]) for r in results)
    print(f"compiled no lower than numpy (within one standard error): {held} of {total}; "
          f"took {time.perf_counter() - t0:.0f} s", flush=True)
    return results
