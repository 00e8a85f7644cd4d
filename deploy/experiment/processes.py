"""`--processes K`: the first K seeds of the first configuration run again as a team of processes
(`miucb up`), each results.json compared key by key with its in-process run."""

from __future__ import annotations

import contextlib
import json
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO

from miucb_world.kernel.scenario import Scenario

from .plan import COMPARED_KEYS, Cell
from .registry import Experiment
from .store import read_jsonl


def compare_results(process: dict, inproc: dict) -> list[str]:
    """The keys of COMPARED_KEYS on which a results.json and an in-process run differ. A key
    the in-process record does not hold (a record made before the key was added, on the same
    planner) is not compared, nor is such a key of its history's steps."""
    a = json.loads(json.dumps({k: process.get(k) for k in COMPARED_KEYS if k in inproc}))
    old = inproc.get("history")
    if isinstance(a.get("history"), list) and old and isinstance(old[0], dict):
        keys = set(old[0])
        a["history"] = [{k: v for k, v in h.items() if k in keys} for h in a["history"]]
    return [k for k in COMPARED_KEYS if k in inproc and a[k] != inproc[k]]


def write_team_yaml(path: Path, scenario: Scenario, deploy_sections: dict) -> None:
    """The overridden scenario as a team file `miucb up` can run, with the base's deploy
    sections."""
    import yaml

    data = {**scenario.model_dump(mode="json"), **deploy_sections}
    path.write_text("# written by 'miucb experiment' (the overridden scenario)\n"
                    + yaml.safe_dump(data, sort_keys=False))


def run_process(team: Path, seed: int, out_dir: Path, timeout: float | None = None) -> int:
    """`miucb up TEAM --seed S --port 0 --out DIR`, output to DIR/up.log; its exit status."""
    out_dir.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "deploy.cli", "up", str(team), "--seed", str(seed),
           "--port", "0", "--out", str(out_dir)]
    with open(out_dir / "up.log", "wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        try:
            return proc.wait(timeout=timeout)
        except BaseException:  # Ctrl-C or timeout: `up` stops its own children on SIGINT
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGINT)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            raise


def process_runs(exp: Experiment, cells: Sequence[Cell], done: dict, seeds: Sequence[int],
                 k: int, out: Path, deploy_sections: dict, err: IO[str]) -> list[dict]:
    """The first k seeds of the first configuration, each method, through `miucb up`."""
    first = exp.configurations[0].name
    pdir = out / "processes"
    pdir.mkdir(exist_ok=True)
    path = out / "processes.jsonl"
    previous = {(r["config"], r["method"], r["seed"], r["scenario_hash"]): r
                for r in read_jsonl(path, err)}
    results = []
    for cell in cells:
        if cell.config.name != first:
            continue
        team = pdir / f"{cell.config.name}-{cell.method.name}.yaml"
        write_team_yaml(team, cell.scenario, deploy_sections)
        for seed in seeds[:k]:
            key = (cell.config.name, cell.method.name, seed, cell.hash)
            if key in previous and previous[key]["exit_code"] == 0:
                results.append(previous[key])
                continue
            inproc = done.get((cell.config.name, cell.method.name, seed))
            if inproc is None:  # its in-process run failed: nothing to compare with
                continue
            run_dir = pdir / f"{cell.config.name}-{cell.method.name}-{seed}"
            print(f"miucb experiment: multi-process run {cell.config.name}/{cell.method.name}"
                  f"/seed {seed} (miucb up, log in {run_dir}/up.log)", file=err, flush=True)
            t0 = time.monotonic()
            code = run_process(team, seed, run_dir)
            rec = {"config": cell.config.name, "method": cell.method.name, "seed": seed,
                   "scenario_hash": cell.hash, "exit_code": code,
                   "wall_seconds": round(time.monotonic() - t0, 2)}
            try:
                got = json.loads((run_dir / "results.json").read_text())
            except (OSError, json.JSONDecodeError) as e:
                rec.update(agree=False, differences=[], error=f"no results.json ({e}); "
                           f"miucb up exited {code}")
            else:
                diff = compare_results(got, inproc["result"])
                rec.update(agree=code == 0 and not diff, differences=diff)
                if code != 0:
                    rec["error"] = f"miucb up exited {code}"
            with open(path, "a") as f:
                f.write(json.dumps(rec) + "\n")
            results.append(rec)
    return results
