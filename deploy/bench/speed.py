"""`miucb bench`: planner throughput and memory, each row with its own dense baseline.

Speed is reported as figures and ratios measured in the same run, never asserted in tests: the
machines are shared and noisy.
"""

from __future__ import annotations

import gc
import random
import statistics
import time
import tracemalloc

import numpy as np

from deploy.bench.scenarios import scaling_scenario
from deploy.simulate import split_budget
from deploy.teamfile import shipped_team
from miucb_agent.core import AgentCore
from miucb_agent.decmcts import DecMCTS
from miucb_agent.decmcts_scored import KernelScoredDecMCTS
from miucb_agent.objectives import dense_team_objective
from miucb_world.kernel import numerics
from miucb_world.kernel.geometry import GridMap
from miucb_world.kernel.scenario import Scenario, load_scenario
from miucb_world.world import World

STEP_REPEATS = 3  # alternating timed steps per planner when planners are compared


def _team(scenario: Scenario, seed: int = 1, cls: type | None = None
          ) -> tuple[list[AgentCore], list]:
    """A team (planners of class `cls`, else each robot's own) that has fused everyone's
    start readings (returned too)."""
    world = World(scenario, seed)
    grid = GridMap(scenario.map)
    agents = [AgentCore(scenario, r.id, seed, grid, cls) for r in scenario.robots]
    readings = [a.observe(world.start(a.robot)) for a in agents]
    for a in agents:
        for r in readings:
            if r.sender != a.robot:
                a.on_reading(r)
        a.refresh()
    return agents, readings


def _warm(agents: list[AgentCore], iterations: int) -> None:
    for n in split_budget(iterations, 2):
        for a in agents:
            a.think(n)
        plans = [a.plan() for a in agents]
        for a in agents:
            for p in plans:
                a.on_plan(p)


def _objective_ratio(agent: AgentCore, seconds: float) -> tuple[float, float, float]:
    """Fast vs dense evaluations/s of the difference reward on the same (own plan, teammates)
    pairs, and the largest disagreement between the two."""
    pl = agent.planner
    rng = np.random.default_rng(0)
    pairs = []
    for _ in range(20):
        cells, pose = [], pl.root_pose
        for _ in range(pl.max_depth):
            mv = pl.motion.moves(pose)
            if not mv:
                break
            _, pose, c = mv[int(rng.integers(len(mv)))]
            cells.append(c)
        pairs.append((cells, pl.sample_teammates()))

    def dense(cells, combo):
        others = []
        for robot, _, i in combo:
            tm = pl.teammates[robot]
            seq = tm.plan.sequences[i] if tm.plan else ()
            skip = max(0, tm.step - tm.plan.step) if tm.plan else 0
            poses = tm.motion.rollout_poses(tm.pose, seq[skip:])
            tcells = [pl.grid.cell_of(p) for p in poses] or [pl.grid.cell_of(tm.pose)]
            others.append((tcells, tm.scout, tm.task))
        v = pl.values
        return (dense_team_objective(v, [(cells, pl.scout, pl.task)] + others)
                - dense_team_objective(v, others))

    def fast(cells, combo):  # the planner's own way: the compiled kernel, or numpy's
        return pl.plan_value(cells, combo)

    err = max(abs(fast(c, k) - dense(c, k)) for c, k in pairs)
    rates = []
    for fn in (fast, dense):
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            for c, k in pairs:
                fn(c, k)
            n += len(pairs)
        rates.append(n / (time.perf_counter() - t0))
    return rates[0], rates[1], err


def warmed(scenario: Scenario, cls: type | None = None) -> tuple[list[AgentCore], list]:
    """A warmed team whose robot 0 has planned one step's budget (its per-cell caches full)."""
    agents, readings = _team(scenario, cls=cls)
    _warm(agents, 200)
    agents[0].think(scenario.planner.iterations)
    return agents, readings


def _window(agent: AgentCore, seconds: float) -> tuple[int, int, float]:
    """Rollouts and evaluations of `agent` in about `seconds` of planning, and the time."""
    pl = agent.planner
    it0, ev0, t0 = pl.iterations, pl.evaluations, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        agent.think(100)
    return pl.iterations - it0, pl.evaluations - ev0, time.perf_counter() - t0


def rollout_rate(scenario: Scenario, seconds: float) -> tuple[float, float, list[AgentCore],
                                                                list]:
    """Steady-state rollouts/s and evaluations/s of robot 0's planner on a warmed team."""
    agents, readings = warmed(scenario)
    its, evs, dt = _window(agents[0], seconds)
    return its / dt, evs / dt, agents, readings


def _robot0(scenario: Scenario, readings: list, plans: list, cls: type | None = None,
            grid: GridMap | None = None) -> AgentCore:
    """Robot 0 built afresh (with planner class `cls`) on a team's state: every reading fused,
    every teammate's plan received. On a new map unless `grid` is given (planners on one map
    share its geometry caches)."""
    a = AgentCore(scenario, scenario.robots[0].id, 1, grid or GridMap(scenario.map), cls)
    for r in readings:
        a.on_reading(r)
    a.refresh()
    for p in plans:
        a.on_plan(p)
    return a


def _step_seconds(agent: AgentCore, budget: int) -> float:
    """CPU time of one step's planning from an empty tree, the same work every call (the tree
    is forgotten and the random stream restarted; global footprint caches stay warm). CPU
    time, not wall: other processes on a shared machine then cost it far less."""
    pl = agent.planner
    pl.reset(pl.root_pose, pl.root_step)
    pl.rng = random.Random(0)
    t0 = time.process_time()
    agent.think(budget)
    return time.process_time() - t0


def step_rates(scenario: Scenario, readings: list, plans: list, baselines: list[type],
               grid: GridMap | None = None) -> tuple[list[float], bool]:
    """Rollouts/s over one step's budget of the robot's own planner and of each of
    `baselines`, all as robot 0 on the same team state, timed in turn (median of STEP_REPEATS
    each) so that a shared machine's slow spells fall on all alike; and whether the first
    baseline (the same planner with its tree walk in Python) made the very same plan. All on
    one map (`grid`, else a new one), so they share its geometry caches."""
    budget = scenario.planner.iterations
    grid = grid or GridMap(scenario.map)
    team = [_robot0(scenario, readings, plans, None, grid)] + [
        _robot0(scenario, readings, plans, cls, grid) for cls in baselines]
    for a in team:  # fill the per-cell caches every planner shares the cost of
        _step_seconds(a, budget)
    times: list[list[float]] = [[] for _ in team]
    for _ in range(STEP_REPEATS):
        for a, t in zip(team, times, strict=True):
            t.append(_step_seconds(a, budget))
    own, walk = team[0].planner, team[1].planner
    same = (own.X, own.q, own.tree_size, own.evaluations) == (
        walk.X, walk.q, walk.tree_size, walk.evaluations)
    return [budget / statistics.median(t) for t in times], same


def bench_row(label: str, scenario: Scenario, seconds: float) -> dict:
    its, evs, agents, readings = rollout_rate(scenario, seconds)
    a = agents[0]
    fast, dense, err = _objective_ratio(a, seconds / 4)
    plans = [b.plan() for b in agents[1:]]  # what robot 0's teammates said
    rates, same = step_rates(scenario, readings, plans, [KernelScoredDecMCTS, DecMCTS], a.grid)
    # peak memory of one planner: a fresh agent for robot 0, given what its teammates said,
    # built and run for one step's budget under tracemalloc
    del agents, a
    gc.collect()
    tracemalloc.start()
    _robot0(scenario, readings, plans).think(scenario.planner.iterations)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return {"row": label, "grid": "x".join(map(str, scenario.map.size)),
            "robots": len(scenario.robots), "horizon": scenario.planner.horizon,
            "iter_per_s": its, "eval_per_s": evs, "fast_eval_per_s": fast,
            "dense_eval_per_s": dense, "ratio": fast / dense, "max_abs_err": err,
            "peak_mib": peak / 2**20, "step_iter_per_s": rates[0],
            "walk_iter_per_s": rates[1], "same_plan": same, "numpy_iter_per_s": rates[2]}


HEADER = (f"{'row':<22}{'grid':>9}{'robots':>7}{'H':>4}{'iter/s':>9}{'eval/s':>9}"
          f"{'fast/s':>9}{'dense/s':>9}{'ratio':>8}{'|err|':>9}{'peak MiB':>9}"
          f"{'step/s':>9}{'walk/s':>9}{'same':>5}{'numpy/s':>9}{'x numpy':>8}")


def format_row(r: dict) -> str:
    line = (f"{r['row']:<22}{r['grid']:>9}{r['robots']:>7}{r['horizon']:>4}"
            f"{r['iter_per_s']:>9.0f}{r['eval_per_s']:>9.0f}{r['fast_eval_per_s']:>9.0f}"
            f"{r['dense_eval_per_s']:>9.0f}{r['ratio']:>7.1f}x{r['max_abs_err']:>9.1e}"
            f"{r['peak_mib']:>9.2f}{r['step_iter_per_s']:>9.0f}{r['walk_iter_per_s']:>9.0f}"
            f"{'yes' if r['same_plan'] else 'NO':>5}{r['numpy_iter_per_s']:>9.0f}"
            f"{r['step_iter_per_s'] / r['numpy_iter_per_s']:>7.2f}x")
    return line


def mission_rate(scenario: Scenario, seed: int = 1) -> tuple[float, int, float]:
    """Rollouts per second per agent over a whole in-process mission, wall time including the
    world, fusion and every cold cache: a lower bound on the planner's rate."""
    from deploy.simulate import simulate

    res = simulate(scenario, seed)
    # the agents share one core in turn, so all their rollouts count against the one wall clock
    rollouts = res.steps * scenario.planner.iterations * len(scenario.robots)
    return rollouts / res.wall_seconds, res.steps, res.wall_seconds


def _per_call(f, repeats: int) -> float:
    """Median seconds per call of f over `repeats` timed batches."""
    f()  # compiled or loaded before timing
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(20):
            f()
        times.append((time.perf_counter() - t) / 20)
    return statistics.median(times)


def numerics_cost(repeats: int = 7) -> list[str]:
    """What the CPU-independent numerics (miucb_world/kernel/numerics.py) cost against numpy's
    own kernels on this CPU, on the sizes the planner uses: a footprint (60 cells), a 40 x 40
    window and a 100 x 100 one; the rollout potential's convolution against the FFT it
    replaced."""
    rng = np.random.default_rng(0)
    lines = []
    for n in (60, 1600, 10000):
        x, y = -rng.random(n), rng.random(n)
        parts = []
        for name in ("exp", "log1p", "expm1", "dot"):
            mine, theirs = getattr(numerics, name), getattr(np, name)
            args = (x, y) if name == "dot" else (x,)
            a = _per_call(lambda f=mine, args=args: f(*args), repeats)
            b = _per_call(lambda f=theirs, args=args: f(*args), repeats)
            parts.append(f"{name} {a * 1e6:.1f}/{b * 1e6:.1f} us ({a / b:.1f}x)")
        lines.append(f"  n = {n:>5}: " + ", ".join(parts))
    for side, r in ((40, 10), (100, 15)):
        a = rng.random((side, side))
        a[a < 0.5] = 0.0
        k = rng.random((2 * r + 1, 2 * r + 1))
        shape = (side + 2 * r, side + 2 * r)
        mine = _per_call(lambda a=a, k=k: numerics.convolve(a, k), repeats)
        fft = _per_call(lambda a=a, k=k, shape=shape: np.fft.irfft2(
            np.fft.rfft2(a, shape) * np.fft.rfft2(k, shape), shape), repeats)
        lines.append(f"  convolve {side} x {side}, kernel {2 * r + 1} x {2 * r + 1}, half the "
                     f"cells nonzero: {mine * 1e3:.2f} ms, numpy's FFT {fft * 1e3:.2f} ms "
                     f"({mine / fft:.1f}x)")
    return lines


def run_bench(quick: bool = False, seconds: float = 0.5, quality: bool = True) -> int:
    rows: list[tuple[str, Scenario]] = []
    two = load_scenario(shipped_team("paper-two-robots"))
    rows.append(("paper-two-robots", two))
    for obj, short in (("expectimax", "expect"), ("mi_ucb_exact", "exact")):
        rows.append((f"paper-two-robots/{short}", two.with_overrides(mission={"objective": obj})))
    rows.append(("paper-composition", load_scenario(shipped_team("paper-composition"))))
    sizes, teams, horizons = ([40, 100], [2, 4], [4, 8]) if quick else (
        [40, 100, 200], [2, 4, 8], [4, 8, 12])
    for size in sizes:
        for robots in teams:
            for h in horizons:
                rows.append((f"scale-{size}-{robots}-{h}", scaling_scenario(size, robots, h)))
    print("Dec-MCTS on one core. iter/s: rollouts per second per agent (select, expand, sample "
          "teammates,\nroll out, evaluate, back up; q updates included). eval/s: objective "
          "evaluations per second\ninside planning. fast/s, dense/s: the same difference-reward "
          "evaluations done the fast way\nand the plain dense way; ratio = fast/dense; |err|: "
          "largest disagreement. peak MiB: one\nplanner over one step's budget.\n"
          "step/s, walk/s, numpy/s: rollouts per second over one step's budget from an empty "
          "tree, of the\nrobot's planner (tree walk and scoring compiled), of the same planner "
          "with its tree walk in\nPython (scoring compiled), and of the reference (DecMCTS: "
          "Python walk, numpy scoring),\nall as robot 0 on the same team state, timed in turn "
          f"(CPU time, median of {STEP_REPEATS} steps each); same: the first two made the same "
          "plan\n(X, q, tree and evaluations); x numpy: step/s over numpy/s.", flush=True)
    print(HEADER, flush=True)
    t0 = time.perf_counter()
    for label, sc in rows:
        print(format_row(bench_row(label, sc, 0.3 if quick else seconds)), flush=True)
    rate, steps, wall = mission_rate(two.with_overrides(mission={"steps": 10 if quick else 40}))
    print(f"\nwhole mission, paper-two-robots seed 1 ({steps} steps, {len(two.robots)} agents "
          f"in one process, {wall:.1f} s wall):\n  {rate:.0f} rollouts/s per agent, counting "
          f"all wall time (world, fusion, cold caches)")
    print("\nFixed numerics (numerics.py, the same bits on every CPU) against numpy's kernels "
          "on this CPU,\nper call, median: fixed/numpy (ratio):", flush=True)
    print("\n".join(numerics_cost(3 if quick else 7)), flush=True)
    if quality:
        from deploy.bench.quality import run_quality

        print("\nPlan quality (the section `miucb bench --quality` prints in full, to 10k "
              "rollouts and on 8 seeds):", flush=True)
        run_quality(seeds=4, budgets=(100, 300) if quick else (100, 300, 1000), rows=None)
    print(f"bench took {time.perf_counter() - t0:.0f} s")
    return 0
