"""`miucb world` and `miucb agent`: the mission's own processes, as `miucb up` starts them.

Each checks the team file, logs to stderr with its name, opens its Zenoh session (peer mode,
messages larger than the mission needs dropped, links authenticated when the team file asks)
behind the signing bus when it has the mission key, runs the world server or the agent shell, and
closes the session whatever happens. The command line's other tools attach as clients instead
(`deploy/watch/client.py`).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from deploy.teamfile import load_team, world_endpoint


def _zenoh_failed(who: str, endpoint: str, err: Exception) -> int:
    """Print why a Zenoh session did not open (no Rust source locations); exit status 1."""
    reason = re.sub(r" at \S+\.rs:\d+\.?", "", str(err)).replace("\n", " ").strip()
    hint = ""
    if "address already in use" in reason.lower():
        hint = (" (is another mission running? use --port 0 with 'up', or --listen with "
                "another port)")
    print(f"miucb {who}: cannot open Zenoh session on {endpoint}: {reason}{hint}",
          file=sys.stderr)
    return 1


def _logging(name: str) -> None:
    import logging

    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s.%(msecs)03d {name} %(levelname)s %(message)s",
                        datefmt="%H:%M:%S")


def _keyring(args: argparse.Namespace, runtime, scenario, who: str):
    """(the mission's Keyring from --key-file, $MIUCB_KEY_FILE or $MIUCB_KEY, or None to run
    unsigned; why unsigned). A bad key: exit 2."""
    from miucb_world.kernel.keys import KeyFileError, Keyring, load_master_key

    if getattr(args, "insecure", False) or runtime.insecure:
        return None, "insecure: team traffic is neither signed nor verified"
    try:
        master = load_master_key(getattr(args, "key_file", None))
    except KeyFileError as e:
        print(f"miucb {who}: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    if master is None:
        if runtime.zenoh_auth:
            print(f"miucb {who}: runtime.zenoh_auth needs the mission key (--key-file, "
                  "$MIUCB_KEY_FILE or $MIUCB_KEY)", file=sys.stderr)
            raise SystemExit(2)
        return None, ("no mission key (--key-file, $MIUCB_KEY_FILE or $MIUCB_KEY): team "
                      "traffic is neither signed nor verified")
    ring = Keyring(master, args.mission or scenario.name, [r.id for r in scenario.robots])
    return ring, ""


def _secure_config(cfg, scenario, keyring, runtime, identity: str):
    """Zenoh drops messages larger than the mission needs (before reassembling them), and
    authenticates links by user/password when the team file asks for it; returns a cleanup."""
    import json

    from miucb_world.kernel.keys import apply_zenoh_auth, zenoh_rx_limit

    cfg.insert_json5("transport/link/rx/max_message_size", json.dumps(zenoh_rx_limit(scenario)))
    if keyring is None or not runtime.zenoh_auth:
        return lambda: None
    return apply_zenoh_auth(cfg, keyring, identity)


def signed(bus, keyring, identity: str, unsigned: str):
    """The bus, signing and verifying as `identity` with a keyring; else said (a warning) once
    the session is open, so a failure to open stays the first line on stderr."""
    import logging

    log = logging.getLogger("miucb.security")
    if keyring is None:
        log.warning(unsigned)
        return bus
    from miucb_world.kernel.security import SignedBus

    log.info("team traffic signed and verified as %s", identity)
    return SignedBus(bus, identity, keyring)


def cmd_world(args: argparse.Namespace) -> int:
    import zenoh

    from miucb_world.kernel.zenoh_bus import ZenohBus, exit_on_sigterm, zenoh_config
    from miucb_world.ledger import Ledger
    from miucb_world.server import WorldServer
    from miucb_world.supervisor import die_with_supervisor

    scenario, deploy, runtime = load_team(args.teamfile, args.clock)
    _logging("world")
    keyring, unsigned = _keyring(args, runtime, scenario, "world")
    exit_on_sigterm()
    die_with_supervisor()
    listen = args.listen or world_endpoint(deploy)
    cfg = zenoh_config(mode=args.mode, listen=[listen], connect=args.connect or [],
                       lease_ms=runtime.lease_ms)
    forget_auth = _secure_config(cfg, scenario, keyring, runtime, "world")
    try:
        bus = signed(ZenohBus(cfg), keyring, "world", unsigned)
    except zenoh.ZError as e:
        forget_auth()
        return _zenoh_failed("world", listen, e)
    ledger = server = None
    try:
        if args.resume and not args.ledger:
            print("miucb world: --resume needs --ledger (the mission to resume)", file=sys.stderr)
            return 2
        ledger = Ledger(args.ledger, fresh=not args.resume) if args.ledger else None
        server = WorldServer(scenario, args.seed, bus, args.mission or scenario.name, runtime,
                             ledger, resume=args.resume,
                             events=Path(args.events) if args.events else None)
        res = server.run()
    except (TimeoutError, ValueError) as e:
        print(f"miucb world: {e}", file=sys.stderr)
        return 1
    finally:
        bus.close()
        forget_auth()
        if server is not None:
            # a step request still arriving in a Zenoh callback (after Ctrl-C) is answered
            # "not open" and writes nothing, instead of finding the ledger closed
            with server.lock:
                if server.state == "running":
                    server.state = "stopping"
        if ledger is not None:
            ledger.close()
    if args.results:
        res.dump(args.results)
    print(f"mission over after {res.steps} steps: {res.confirmed}/{len(res.targets)} targets "
          f"confirmed" + (f"; results in {args.results}" if args.results else ""), flush=True)
    server.tell("over")
    return 0


def cmd_agent(args: argparse.Namespace) -> int:
    import threading

    import zenoh

    from miucb_agent.core import warm_up
    from miucb_agent.fault_rules import FaultSpec
    from miucb_agent.faults import FaultyBus
    from miucb_agent.policies import POLICIES
    from miucb_agent.shell import AgentShell, WorldGone
    from miucb_world.kernel.wire import Keys
    from miucb_world.kernel.zenoh_bus import ZenohBus, exit_on_sigterm, zenoh_config
    from miucb_world.supervisor import die_with_supervisor

    scenario, deploy, runtime = load_team(args.teamfile, args.clock)
    try:
        scenario.robot(args.robot)
    except KeyError as e:
        print(f"miucb: {e.args[0]}", file=sys.stderr)
        return 2
    if scenario.mission.objective not in POLICIES:  # a robot that plans: its compiled kernel
        # load while the process starts and waits for its world and teammates, not in step 1
        threading.Thread(target=warm_up, args=(scenario, args.robot),
                         name="kernel-warm-up", daemon=True).start()
    _logging(args.robot)
    keyring, unsigned = _keyring(args, runtime, scenario, "agent")
    identity = f"robot:{args.robot}"
    exit_on_sigterm()
    die_with_supervisor()
    connect = args.connect or [world_endpoint(deploy)]
    cfg = zenoh_config(mode=args.mode, listen=[args.listen], connect=connect,
                       lease_ms=runtime.lease_ms)
    forget_auth = _secure_config(cfg, scenario, keyring, runtime, identity)
    try:
        bus = signed(ZenohBus(cfg), keyring, identity, unsigned)  # innermost, next to Zenoh
    except zenoh.ZError as e:
        forget_auth()
        where = args.listen if args.mode == "peer" else ", ".join(connect)
        return _zenoh_failed("agent", where, e)
    try:
        team = [r.id for r in scenario.robots]  # faults on what this robot hears (outermost)
        bus = FaultyBus(bus, args.robot, FaultSpec.from_section(deploy.get("faults")), args.seed,
                        Keys(args.mission or scenario.name), team=team)
        AgentShell(scenario, args.robot, args.seed, bus, args.mission or scenario.name,
                   runtime, rejoin=args.rejoin).run()
    except WorldGone as e:
        print(f"miucb agent {args.robot}: {e}", file=sys.stderr)
        return 1
    finally:
        bus.close()
        forget_auth()
    return 0


__all__ = ["cmd_agent", "cmd_world", "signed"]
