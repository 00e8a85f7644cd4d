"""`miucb up`, the command: the plan and its mission key, the run announced where the tools find
it (`deploy/running.py`), the launcher run with the terminal's signals as stop requests, the
results table and the exit status."""

from __future__ import annotations

import signal
import sys
import threading
from dataclasses import replace
from pathlib import Path
from typing import IO

from deploy.launch.plan import Plan, make_plan
from deploy.launch.supervisor import Launcher, Outcome
from deploy.running import RAN, announce, withdraw
from miucb_world.kernel.keys import KeyFileError, read_key_file, write_key_file
from miucb_world.kernel.scenario import ScenarioError, load_team_file, runtime_spec
from miucb_world.results import format_metrics


def supervise(launcher: Launcher) -> Outcome:
    """Run with SIGINT/SIGTERM/SIGHUP forwarded as a stop request (main thread only)."""
    sigs = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    if threading.current_thread() is not threading.main_thread():
        return launcher.run()
    old = {s: signal.signal(s, lambda signum, _frame: launcher.request_stop(signum))
           for s in sigs}
    try:
        return launcher.run()
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def mission_key(plan: Plan, key_file: str | Path | None, insecure: bool) -> Plan:
    """Secure by default: the plan with its mission key file, `key_file` if given (checked),
    else a new random key written 0600 to DIR/mission.key (replacing an older run's). None
    with `insecure` or the team file's `runtime.insecure`. Raises KeyFileError."""
    _, sections = load_team_file(plan.teamfile)
    if insecure or runtime_spec(sections, plan.teamfile).insecure:
        return replace(plan, key_file=None, insecure=insecure)
    if key_file is not None:
        read_key_file(key_file)  # a bad key is bad input: say so now, not in every child
        return replace(plan, key_file=Path(key_file).resolve())
    path = write_key_file(plan.out_dir / "mission.key", overwrite=True)
    return replace(plan, key_file=path.resolve())


def run_up(teamfile: str, seed: int = 1, port: int | None = None, out_dir: str | None = None,
           timeout: float | None = None, *, key_file: str | None = None, insecure: bool = False,
           out: IO[str] | None = None, err: IO[str] | None = None,
           **launcher_options) -> int:
    """`miucb up`: the whole command; returns the exit status. Options go to `Launcher`.

    Secure by default (see `mission_key`): every child gets the mission key's path in
    $MIUCB_KEY_FILE and signs and verifies all team traffic."""
    out = out if out is not None else sys.stdout
    err = err if err is not None else sys.stderr
    try:
        plan = make_plan(teamfile, seed, port, out_dir)
    except (ScenarioError, ValueError, OSError) as e:
        print(f"miucb: {e}", file=err)
        return 2
    try:  # now, not once the children run: a bad --out is bad input
        plan.out_dir.mkdir(parents=True, exist_ok=True)
        (plan.out_dir / RAN).write_text(plan.ran)  # `miucb plot DIR` needs no --team
    except OSError as e:
        print(f"miucb: output directory {plan.out_dir}: cannot create it or files in it "
              f"({e.strerror or e})", file=err)
        return 2
    try:
        plan = mission_key(plan, key_file, insecure)
    except (KeyFileError, OSError) as e:
        print(f"miucb: {e}", file=err)
        return 2
    launcher = Launcher(plan, out=out, timeout=timeout, **launcher_options)
    where = (f"routed: routers on {', '.join(plan.routers.values())}, the world and the robots "
             "their clients" if plan.routers else f"world on {plan.endpoint}")
    launcher.say(f"team {plan.scenario} seed {plan.seed}: {where}, "
                 f"output in {plan.out_dir}/, services {', '.join(plan.services)}")
    launcher.say(f"team traffic signed with the mission key {plan.key_file}" if plan.key_file
                 else "INSECURE: team traffic is neither signed nor verified")
    entries = announce(plan.scenario, plan.endpoint, plan.key_file, plan.out_dir,
                       list(plan.robots), plan.teamfile)
    try:
        outcome = supervise(launcher)
    finally:
        withdraw(entries)
    if outcome.results is not None:
        print(format_metrics(outcome.results, plan.grid_nx, plan.grid_cell), file=out, flush=True)
        print(f"results {plan.results_path}, ledger {plan.ledger_path}", file=out, flush=True)
    if outcome.code != 0:
        print(f"miucb: {outcome.reason}", file=err, flush=True)
    return outcome.code


__all__ = ["mission_key", "run_up", "supervise"]
