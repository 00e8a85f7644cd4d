"""`miucb up`, the command: the plan and its mission's keys, the run announced where the tools find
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
from miucb_world.kernel.keys import (
    KeyFileError,
    KeyPaths,
    load_keyring,
    new_keys,
    robot_identity,
    write_key_dir,
)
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


def mission_keys(plan: Plan, keys_dir: str | Path | None, insecure: bool) -> Plan:
    """Secure by default: the plan with its mission's keys directory, `keys_dir` if given
    (checked: its roster verifies and holds a key for the world and every robot), else new keys
    written to DIR/keys (replacing an older run's). None with `insecure` or the team file's
    `runtime.insecure`. Raises KeyFileError."""
    _, sections = load_team_file(plan.teamfile)
    runtime = runtime_spec(sections, plan.teamfile)
    if insecure or runtime.insecure:
        return replace(plan, keys_dir=None, insecure=insecure)
    if keys_dir is not None:
        d = Path(keys_dir).resolve()
        for identity in ("world", *(robot_identity(r) for r in plan.robots)):
            # bad keys are bad input: say so now, not in every child
            load_keyring(KeyPaths.in_dir(d, identity), identity, plan.scenario, plan.robots)
    else:
        d = write_key_dir(plan.out_dir / "keys", new_keys(plan.robots), overwrite=True).resolve()
    if runtime.zenoh_auth and not (d / "link.key").exists():
        raise KeyFileError(f"{d}: no link.key, which runtime.zenoh_auth needs")
    return replace(plan, keys_dir=d, link_key=runtime.zenoh_auth)


def mission_tls(plan: Plan, keys_dir: str | Path | None) -> Plan:
    """runtime.tls: in the mission's keys directory (`mission_keys`'), the keys a team's
    process needs for TLS and has not (its routers') made, every certificate (re)issued by the
    directory's authority (`pki.write_certificates`), and DIR/keys/access.json, the identities
    (with their roles in the roster) the access rules are made from. Without runtime.tls the
    plan unchanged. Raises PkiError, OSError."""
    from miucb_world.kernel import pki
    from miucb_world.kernel.keys import read_roster

    _, sections = load_team_file(plan.teamfile)
    if not runtime_spec(sections, plan.teamfile).tls:
        return plan
    if keys_dir is None:
        raise pki.PkiError("runtime.tls needs the mission's keys: not with --insecure or "
                           "runtime.insecure")
    d = Path(keys_dir)
    if not (d / "authority.key").is_file():
        raise pki.PkiError(f"{d}: no authority.key (make one with 'miucb keys new -o {d}')")
    team = pki.team_identities(plan.robots, tuple(plan.routers or ()))
    roster = read_roster(d / "roster.json", d / "authority.pub")
    ops = {i: m.roles for i, m in roster.members.items()
           if i.startswith("operator:") and not m.revoked}
    identities = {**team, **ops}
    pki.ensure_keys(d, identities)
    pki.write_certificates(d, identities)
    pki.write_access(d / "access.json", identities)
    return replace(plan, keys_dir=d.resolve(), tls=True)


def run_up(teamfile: str, seed: int = 1, port: int | None = None, out_dir: str | None = None,
           timeout: float | None = None, *, keys: str | None = None, insecure: bool = False,
           out: IO[str] | None = None, err: IO[str] | None = None,
           **launcher_options) -> int:
    """`miucb up`: the whole command; returns the exit status. Options go to `Launcher`.

    Secure by default (see `mission_keys`): every child gets the path of its own private key
    ($MIUCB_ID_KEY), of the roster and of the authority's public key, signs with its key and
    verifies all team traffic against the roster."""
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
        plan = mission_keys(plan, keys, insecure)
    except (KeyFileError, OSError) as e:
        print(f"miucb: {e}", file=err)
        return 2
    from miucb_world.kernel.pki import PkiError

    try:
        plan = mission_tls(plan, plan.keys_dir)
    except (PkiError, OSError) as e:
        print(f"miucb: {e}", file=err)
        return 2
    launcher = Launcher(plan, out=out, timeout=timeout, **launcher_options)
    where = (f"routed: routers on {', '.join(plan.routers.values())}, the world and the robots "
             "their clients" if plan.routers else f"world on {plan.endpoint}")
    launcher.say(f"team {plan.scenario} seed {plan.seed}: {where}, "
                 f"output in {plan.out_dir}/, services {', '.join(plan.services)}")
    launcher.say(f"team traffic signed, a key per process, keys in {plan.keys_dir}"
                 if plan.keys_dir
                 else "INSECURE: team traffic is neither signed nor verified")
    if plan.tls:
        launcher.say(f"Zenoh links TLS with the certificates in {plan.keys_dir} (watch with "
                     f"--keys {plan.keys_dir})")
    entries = announce(plan.scenario, plan.endpoint, plan.keys_dir, plan.out_dir,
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


__all__ = ["mission_keys", "mission_tls", "run_up", "supervise"]
