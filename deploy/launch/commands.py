"""`miucb world` and `miucb agent`: the mission's own processes, as `miucb up` starts them.

Each checks the team file, logs to stderr with its name, opens its Zenoh session (peer mode, or
with `zenoh.topology: routed` client of its routers; messages larger than the mission needs
dropped, links authenticated when the team file asks) behind the signing bus when it has the
mission's keys, runs the world server or the agent shell, and closes the session whatever happens.
`miucb router` is a routed team's third kind of process: a router-mode session and nothing else.
The command line's other tools attach as clients instead (`deploy/watch/client.py`).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from deploy.teamfile import load_team, topology, world_endpoint
from miucb_world.kernel.regions import regions_for

ROUTER_WAIT = 30.0  # s a routed world waits for its router to answer (it starts just before)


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


def _keyring(args: argparse.Namespace, runtime, scenario, who: str, identity: str,
             need_private: bool = True):
    """(the mission's Keyring holding this process's own key, from --keys DIR or $MIUCB_ID_KEY,
    $MIUCB_ROSTER and $MIUCB_AUTHORITY, or None to run unsigned; why unsigned). Bad keys, or
    the old single mission key: exit 2."""
    from miucb_world.kernel.keys import KeyFileError, key_paths, load_keyring, old_key_error

    if getattr(args, "insecure", False) or runtime.insecure:
        return None, "insecure: team traffic is neither signed nor verified"
    try:
        why = old_key_error({}, getattr(args, "key_file", None))
        if why:
            raise KeyFileError(why)
        paths = key_paths(identity, getattr(args, "keys", None), need_private=need_private)
        if paths is None:
            if runtime.zenoh_auth:
                raise KeyFileError("runtime.zenoh_auth needs the mission's keys (--keys DIR, "
                                   "or $MIUCB_ID_KEY, $MIUCB_ROSTER and $MIUCB_AUTHORITY)")
            return None, ("no keys (--keys DIR, or $MIUCB_ID_KEY, $MIUCB_ROSTER and "
                          "$MIUCB_AUTHORITY): team traffic is neither signed nor verified")
        ring = load_keyring(paths, identity, args.mission or scenario.name,
                            [r.id for r in scenario.robots], need_private=need_private)
        if runtime.zenoh_auth:
            ring.zenoh_credentials(identity)  # the link key is there: say so now if not
    except KeyFileError as e:
        print(f"miucb {who}: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    return ring, ""


def _tls(cfg, who: str, identity: str, mission: str, scenario, deploy) -> None:
    """`runtime.tls`: TLS links with this process's certificate ($MIUCB_TLS_CA, _CERT, _KEY,
    which must name `identity`) and the mission's access rules, from $MIUCB_TLS_ACCESS's
    identities (what `miucb up` made from the keys directory) or else the team's. A missing
    or wrong certificate: exit 2."""
    import logging
    import os

    from deploy.teamfile import parse_deploy
    from miucb_world.kernel import pki

    try:
        files = pki.TlsFiles.from_env()
        if files is None:
            raise pki.PkiError(f"runtime.tls needs this process's certificate: ${pki.ENV_CA}, "
                               f"${pki.ENV_CERT} and ${pki.ENV_KEY} ('miucb up' sets them)")
        named = pki.certificate_name(files.cert)
        if named != identity:
            raise pki.PkiError(f"{files.cert}: a certificate of {named!r}, not of {identity!r}")
        if os.environ.get(pki.ENV_ACCESS):
            identities = pki.read_access(os.environ[pki.ENV_ACCESS])
        else:
            robots = [r.id for r in scenario.robots]
            routers = parse_deploy(deploy, tuple(robots)).routers
            identities = pki.team_identities(robots, routers)
        pki.apply_tls(cfg, files, pki.access_control(mission, identities, topology(deploy)))
    except (pki.PkiError, ValueError) as e:
        print(f"miucb {who}: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    logging.getLogger("miucb.security").info(
        "Zenoh links TLS as %s (mission CA), access rules for %d identities", identity,
        len(identities))


def _secure_config(cfg, scenario, keyring, runtime, identity: str, *, who: str = "",
                   mission: str = "", deploy: dict | None = None):
    """Zenoh drops messages larger than the mission needs (before reassembling them),
    authenticates links by user/password when the team file asks for it, and makes every link
    TLS with access rules per identity with `runtime.tls` (`_tls`); returns a cleanup."""
    import json

    from miucb_world.kernel.keys import apply_zenoh_auth, zenoh_rx_limit

    cfg.insert_json5("transport/link/rx/max_message_size", json.dumps(zenoh_rx_limit(scenario)))
    if runtime.tls:
        _tls(cfg, who or identity, identity, mission or scenario.name, scenario, deploy or {})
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


def _mode(args: argparse.Namespace, deploy: dict) -> str:
    """--mode, else the team file's: peer (zenoh.topology mesh) or client (routed)."""
    return args.mode or ("client" if topology(deploy) == "routed" else "peer")


def _waiting(who: str, where: list[str]):
    import logging

    def say(_err: Exception) -> None:
        logging.getLogger("miucb").info("%s: waiting for a router on %s", who, ", ".join(where))
    return say


def cmd_router(args: argparse.Namespace) -> int:
    """One router of a routed team: listens, links to the other routers, forwards; until
    SIGTERM (or its launcher is gone)."""
    import time

    import zenoh

    from miucb_world.kernel.zenoh_bus import ZenohBus, exit_on_sigterm, zenoh_config
    from miucb_world.supervisor import die_with_supervisor

    scenario, deploy, runtime = load_team(args.teamfile)
    _logging(args.name)
    # a router signs nothing (it holds no private key); with runtime.zenoh_auth it presents
    # the world's link credentials: it is the mission's infrastructure
    keyring, _ = _keyring(args, runtime, scenario, "router", "world", need_private=False)
    exit_on_sigterm()
    die_with_supervisor()
    listen = args.listen or world_endpoint(deploy)
    links = list(args.connect or [])
    # no gossip: the routers link where they are told; clients never gossip anyway
    cfg = zenoh_config(mode="router", listen=[listen], connect=links, gossip=False,
                       lease_ms=runtime.lease_ms)
    # with runtime.tls its own certificate (router:<name>)
    if runtime.tls:
        _tls(cfg, "router", f"router:{args.name}", args.mission or scenario.name, scenario,
             deploy)
    forget_auth = _secure_config(cfg, scenario, keyring, runtime.model_copy(
        update={"tls": False}), "world")
    try:
        bus = ZenohBus(cfg)
    except zenoh.ZError as e:
        forget_auth()
        return _zenoh_failed(args.name, listen, e)
    import logging

    log = logging.getLogger("miucb.router")
    try:
        log.info("router up on %s%s", listen,
                 f", linked to {', '.join(links)}" if links else "")
        while True:
            time.sleep(1.0)
    finally:
        bus.close()
        forget_auth()


def cmd_world(args: argparse.Namespace) -> int:
    import zenoh

    from miucb_world.kernel.zenoh_bus import exit_on_sigterm, open_bus, zenoh_config
    from miucb_world.ledger import Ledger
    from miucb_world.server import WorldServer
    from miucb_world.supervisor import die_with_supervisor

    scenario, deploy, runtime = load_team(args.teamfile, args.clock)
    _logging("world")
    keyring, unsigned = _keyring(args, runtime, scenario, "world", "world")
    exit_on_sigterm()
    die_with_supervisor()
    mode = _mode(args, deploy)
    if mode == "client":  # a client listens nowhere: it connects to its routers
        connect = args.connect or [world_endpoint(deploy)]
        listen, listens, where = None, [], ", ".join(connect)
    else:
        connect = args.connect or []
        listen = where = args.listen or world_endpoint(deploy)
        listens = [listen]
    cfg = zenoh_config(mode=mode, listen=listens, connect=connect, lease_ms=runtime.lease_ms,
                       gossip=mode != "client")
    forget_auth = _secure_config(cfg, scenario, keyring, runtime, "world", who="world",
                                 mission=args.mission or scenario.name, deploy=deploy)
    try:
        bus = signed(open_bus(cfg, timeout=ROUTER_WAIT if mode == "client" else 0.0,
                              waiting=_waiting("world", connect)), keyring, "world", unsigned)
    except zenoh.ZError as e:
        forget_auth()
        return _zenoh_failed("world", where, e)
    except BaseException:  # SIGTERM while it waits for a router
        forget_auth()
        raise
    ledger = server = None
    try:
        if args.resume and not args.ledger:
            print("miucb world: --resume needs --ledger (the mission to resume)", file=sys.stderr)
            return 2
        ledger = Ledger(args.ledger, fresh=not args.resume) if args.ledger else None
        server = WorldServer(scenario, args.seed, bus, args.mission or scenario.name, runtime,
                             ledger, resume=args.resume,
                             events=Path(args.events) if args.events else None,
                             regions=regions_for(scenario, deploy))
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
    from miucb_agent.world_link import Revoked
    from miucb_world.kernel.wire import Keys
    from miucb_world.kernel.zenoh_bus import exit_on_sigterm, open_bus, zenoh_config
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
    identity = f"robot:{args.robot}"
    keyring, unsigned = _keyring(args, runtime, scenario, "agent", identity)
    exit_on_sigterm()
    die_with_supervisor()
    connect = args.connect or [world_endpoint(deploy)]
    mode = _mode(args, deploy)
    cfg = zenoh_config(mode=mode, listen=[args.listen] if mode == "peer" else [],
                       connect=connect, lease_ms=runtime.lease_ms, gossip=mode == "peer")
    forget_auth = _secure_config(cfg, scenario, keyring, runtime, identity, who="agent",
                                 mission=args.mission or scenario.name, deploy=deploy)
    try:  # a client waits for its router as long as a peer would for the world
        bus = signed(open_bus(cfg, timeout=runtime.startup_timeout if mode == "client" else 0.0,
                              waiting=_waiting(args.robot, connect)),
                     keyring, identity, unsigned)  # innermost, next to Zenoh
    except zenoh.ZError as e:
        forget_auth()
        where = args.listen if mode == "peer" else ", ".join(connect)
        return _zenoh_failed("agent", where, e)
    except BaseException:  # SIGTERM while it waits for a router
        forget_auth()
        raise
    signing = bus if hasattr(bus, "on_revoked") else None
    try:
        team = [r.id for r in scenario.robots]  # faults on what this robot hears (outermost)
        bus = FaultyBus(bus, args.robot, FaultSpec.from_section(deploy.get("faults")), args.seed,
                        Keys(args.mission or scenario.name), team=team)
        shell = AgentShell(scenario, args.robot, args.seed, bus, args.mission or scenario.name,
                           runtime, rejoin=args.rejoin, regions=regions_for(scenario, deploy))
        if signing is not None:  # a newer roster: a revoked teammate is gone, or we are
            signing.on_revoked(shell.on_revoked)
        shell.run()
    except (WorldGone, Revoked) as e:
        print(f"miucb agent {args.robot}: {e}", file=sys.stderr)
        return 1
    finally:
        bus.close()
        forget_auth()
    return 0


__all__ = ["cmd_agent", "cmd_router", "cmd_world", "signed"]
