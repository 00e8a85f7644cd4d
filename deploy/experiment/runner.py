"""Running the missions: each run a `simulate()` in a spawned worker process (or a dask worker:
cluster.py), its record appended to runs.jsonl as it finishes, a progress line, and Ctrl-C or
SIGTERM ending the workers while keeping the runs done."""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import json
import multiprocessing
import signal
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

from miucb_agent.decmcts import PLANNER_VERSION
from miucb_world.kernel.scenario import Scenario

from .plan import run_record, scenario_hash

# --------------------------------------------------------------------------------------------
# The worker (a spawned process)


def _worker_init() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides what Ctrl-C stops


def run_task(task: dict) -> dict:
    """One run, in a worker (a pool process or a dask worker): simulate, and the record that
    goes into runs.jsonl. Refused where this code would key the run otherwise (a worker on
    another machine with other miucb code would record runs that are not the experiment's)."""
    from deploy.simulate import simulate

    scenario = Scenario.model_validate(task["scenario"])
    here = scenario_hash(scenario, task["simulate"])
    if here != task["hash"]:
        raise RuntimeError(f"this worker's miucb gives the run scenario hash {here}, the "
                           f"experiment's is {task['hash']} (PLANNER_VERSION "
                           f"{PLANNER_VERSION} here): install the same miucb code on every "
                           "machine")
    t0 = time.perf_counter()
    res = simulate(scenario, task["seed"], **task["simulate"])
    wall = time.perf_counter() - t0
    result = json.loads(json.dumps(res.to_json()))  # exactly what a results.json reads back as
    return run_record(task["experiment"], (task["config"], task["method"]), task["value"],
                      task["seed"], task["hash"], result, scenario.mission.steps, wall)


# --------------------------------------------------------------------------------------------
# Progress


def _duration(seconds: float) -> str:
    s = int(round(seconds))
    if s >= 3600:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


def progress_line(done: int, total: int, fresh: int, elapsed: float, width: int = 30) -> str:
    """A bar, the runs done, and the time left at the pace of the FRESH runs of this call."""
    filled = width * done // total if total else width
    bar = "#" * filled + "." * (width - filled)
    text = f"[{bar}] {done}/{total} runs"
    if fresh:
        per = elapsed / fresh
        text += f", {per:.1f} s/run, ~{_duration(per * (total - done))} left"
    return text


class Progress:
    """The progress line on stderr: redrawn in place on a terminal, a line a run elsewhere."""

    def __init__(self, total: int, done: int, stream: IO[str]):
        self.total, self.done, self.fresh = total, done, 0
        self.stream = stream
        self.tty = hasattr(stream, "isatty") and stream.isatty()
        self.t0 = time.monotonic()
        self.width = 0

    def show(self) -> None:
        line = progress_line(self.done, self.total, self.fresh, time.monotonic() - self.t0)
        if self.tty:  # redraw in place, blanking what a longer line left
            self.width = max(self.width, len(line))
            self.stream.write("\r" + line.ljust(self.width))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def tick(self) -> None:
        self.done += 1
        self.fresh += 1
        self.show()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


# --------------------------------------------------------------------------------------------
# Running


@contextlib.contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """SIGTERM stops an experiment as Ctrl-C does (keeping what is done)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _stop_workers(pool: cf.ProcessPoolExecutor) -> None:
    """Ctrl-C: drop the queued runs and end the running ones (our own children, by pid)."""
    workers = list((getattr(pool, "_processes", None) or {}).values())  # before shutdown
    pool.shutdown(wait=False, cancel_futures=True)
    for p in workers:
        with contextlib.suppress(Exception):
            if p.is_alive():
                p.terminate()
    for p in workers:
        with contextlib.suppress(Exception):
            p.join(5)


def collect(completed: Iterable[tuple[dict, Any]], runs_path: Path, progress: Progress,
            err: IO[str]) -> tuple[list[dict], int]:
    """Append each finished run's record to runs.jsonl as it comes, (task, future) pairs in
    the order they finish, whatever ran them; returns the new records and the failed runs."""
    new: list[dict] = []
    failed = 0
    with open(runs_path, "a") as out:
        for t, fut in completed:
            try:
                rec = fut.result()
            except Exception as e:  # a run that crashed: reported, not recorded
                failed += 1
                progress.close()
                print(f"miucb experiment: run {t['config']}/{t['method']}/seed {t['seed']} "
                      f"failed: {type(e).__name__}: {e}", file=err, flush=True)
                continue
            out.write(json.dumps(rec, separators=(",", ":")) + "\n")
            out.flush()
            new.append(rec)
            progress.tick()
    return new, failed


def execute(tasks: list[dict], jobs: int, runs_path: Path, progress: Progress,
            err: IO[str]) -> tuple[list[dict], int]:
    """Run the tasks in `jobs` spawned workers, appending each record as it comes; returns the
    new records and the number of failed runs. KeyboardInterrupt propagates after cleanup."""
    ctx = multiprocessing.get_context("spawn")
    pool = cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_worker_init)
    try:
        futures = {pool.submit(run_task, t): t for t in tasks}
        result = collect(((futures[f], f) for f in cf.as_completed(futures)), runs_path,
                         progress, err)
    except BaseException:
        _stop_workers(pool)
        raise
    pool.shutdown(wait=True)
    return result
