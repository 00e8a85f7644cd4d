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


def mission_tls(plan: Plan, keys_dir: str | Path | None = None) -> Plan:
    """runtime.tls: the plan with its keys directory, `keys_dir` if given (`miucb keys new`'s),
    else DIR/keys (made now); the keys a team's process needs and has not (its routers', or
    all of them in a new directory) made, every certificate (re)issued by the directory's
    authority (`pki.write_certificates`), and DIR/keys/access.json, the identities the
    access rules are made from. Without runtime.tls the plan unchanged. Raises PkiError,
    OSError."""
    from miucb_world.kernel import pki

    _, sections = load_team_file(plan.teamfile)
    if not runtime_spec(sections, plan.teamfile).tls:
        return plan
    d = Path(keys_dir) if keys_dir is not None else plan.out_dir / "keys"
    given = keys_dir is not None
    if given and not (d / "authority.key").is_file():
        raise pki.PkiError(f"{d}: no authority.key (make one with 'miucb keys new -o {d}')")
    team = pki.team_identities(plan.robots, tuple(plan.routers or ()))
    present = {pki.identity_of(p.stem): () for p in (d / "ids").glob("*.key")} \
        if (d / "ids").is_dir() else {}
    ops = {i: tuple(r for r in pki.ROLES if i == f"operator:{r}") for i in present
           if i.startswith("operator:")}  # TODO(roster): an operator's roles from roster.json
    identities = {**team, **ops}
    pki.ensure_keys(d, identities)
    pki.write_certificates(d, identities)
    pki.write_access(d / "access.json", identities)
    return replace(plan, keys_dir=d.resolve())


def run_up(teamfile: str, seed: int = 1, port: int | None = None, out_dir: str | None = None,
           timeout: float | None = None, *, key_file: str | None = None, insecure: bool = False,
           keys_dir: str | None = None,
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
    from miucb_world.kernel.pki import PkiError

    try:
        plan = mission_tls(plan, keys_dir)
    except (PkiError, OSError) as e:
        print(f"miucb: {e}", file=err)
        return 2
    launcher = Launcher(plan, out=out, timeout=timeout, **launcher_options)
    where = (f"routed: routers on {', '.join(plan.routers.values())}, the world and the robots "
             "their clients" if plan.routers else f"world on {plan.endpoint}")
    launcher.say(f"team {plan.scenario} seed {plan.seed}: {where}, "
                 f"output in {plan.out_dir}/, services {', '.join(plan.services)}")
    launcher.say(f"team traffic signed with the mission key {plan.key_file}" if plan.key_file
                 else "INSECURE: team traffic is neither signed nor verified")
    if plan.keys_dir is not None:
        launcher.say(f"Zenoh links TLS with the certificates in {plan.keys_dir} (watch with "
                     f"--keys {plan.keys_dir} --as operator:monitor)")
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


__all__ = ["mission_key", "mission_tls", "run_up", "supervise"]
