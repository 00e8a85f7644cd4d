"""What each `miucb` subcommand does with its parsed arguments (cli.py builds the parser and
dispatches here): each handler imports the room that does the work when it runs, so
`miucb --help` loads no planner, no Zenoh and no plotting."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from deploy.launch.commands import signed
from deploy.teamfile import load_team


def cmd_simulate(args: argparse.Namespace) -> int:
    from deploy.simulate import format_metrics, simulate
    from miucb_world.kernel.geometry import GridMap
    from miucb_world.kernel.places import cell_place, metres

    scenario, deploy, _ = load_team(args.teamfile)
    overrides = {}
    if args.objective:
        overrides["mission"] = {"objective": args.objective}
    if overrides:
        scenario = scenario.with_overrides(**overrides)
    grid = GridMap(scenario.map)
    total = scenario.mission.steps

    def progress(rec, world):
        if args.quiet:
            return
        poses = "  ".join(f"{r} {metres(p)}" for r, p in rec.poses.items())
        new = "".join(f"  +confirmed {cell_place(c, grid.nx, grid.cell)} by {r}"
                      for c, r in rec.confirmed)
        print(f"step {rec.step:3d}/{total}  confirmed {len(world.confirmed)}/"
              f"{len(world.targets)}  {poses}{new}", flush=True)

    res = simulate(scenario, args.seed, progress, zenoh=deploy.get("zenoh"))
    print(format_metrics(res, grid.nx, grid.cell))
    if args.json:
        res.dump(args.json)
        print(f"wrote {args.json}")
    return 0


def _team_robots(args: argparse.Namespace) -> list[str]:
    if args.team:
        scenario, _, _ = load_team(args.team)  # a bad one exits 2
        return [r.id for r in scenario.robots]
    return [r.strip() for r in args.robots.split(",") if r.strip()]


def cmd_keys(args: argparse.Namespace) -> int:
    from miucb_world.kernel.keys import KeyFileError

    try:
        if args.keys_command == "new":
            return _keys_new(args)
        return _keys_revoke(args)
    except (KeyFileError, OSError) as e:
        print(f"miucb keys: {e}", file=sys.stderr)
        return 1


def _keys_new(args: argparse.Namespace) -> int:
    from miucb_world.kernel import pki
    from miucb_world.kernel.keys import new_keys, write_key_dir

    robots = _team_robots(args)
    operators = dict(args.operator) if args.operator else None
    keys = new_keys(robots, operators)
    d = write_key_dir(args.output, keys, overwrite=args.force)
    pki.write_certificates(d)  # for runtime.tls (`up` issues them again at each start)
    print(f"wrote the mission's keys to {d}/: the authority (authority.key, mode 0600: keep it "
          f"off the mission's machines), {len(keys.private)} identities' key pairs in ids/ "
          f"({', '.join(sorted(keys.private))}), their TLS certificates (ca.crt, ids/*.crt) "
          f"and roster.json (serial {keys.roster.serial}); start processes with --keys {d}, "
          f"or 'miucb up --keys {d}'")
    return 0


def _keys_revoke(args: argparse.Namespace) -> int:
    from miucb_world.kernel.keys import read_private_key, read_roster, write_roster

    d = Path(args.dir)
    roster = read_roster(d / "roster.json", d / "authority.pub")
    new = roster.revoke(read_private_key(d / "authority.key"), args.identity)
    write_roster(d, new)
    print(f"revoked {args.identity}: {d}/roster.json is now serial {new.serial}, signed by the "
          "authority", flush=True)
    if not (args.run or args.mission or args.team or args.connect):
        print("not published (no --run, --mission, --team or --connect): processes started "
              "from now on read it; a running mission takes it once published", flush=True)
        return 0
    target, code = _mission_target(args, "keys revoke")
    if target is None:
        return code
    from deploy.watch.roster import publish_roster

    return publish_roster(new, target.endpoints, target.mission,
                          out=lambda line: print(line, flush=True),
                          err=lambda line: print(line, file=sys.stderr, flush=True))


def cmd_up(args: argparse.Namespace) -> int:
    from deploy.launch.up import run_up

    if _old_key_file(args, "up"):
        return 2
    return run_up(args.teamfile, args.seed, args.port, args.out, args.timeout,
                  keys=args.keys, insecure=args.insecure)


def cmd_bench(args: argparse.Namespace) -> int:
    if args.fixed_map and args.scale is None:
        print("miucb bench: --fixed-map goes with --scale", file=sys.stderr)
        return 2
    if args.security:
        from deploy.bench.security import run_security

        return run_security(steps=args.steps or 10)
    if args.scale is not None:
        from deploy.bench.scale import FIXED_SIZES, SIZES, run_scale

        sizes = args.scale or (FIXED_SIZES if args.fixed_map else SIZES)
        return run_scale(sizes=sizes, steps=args.steps or 30, topologies=args.topology,
                         robots_per_router=args.robots_per_router, weak=not args.fixed_map,
                         listen_radius=args.listen_radius)
    if args.wall and not args.quality:
        print("miucb bench: --wall goes with --quality", file=sys.stderr)
        return 2
    if args.quality and args.wall:
        from deploy.bench.quality import run_equal_time

        run_equal_time(seeds=args.seeds, walls=args.wall)
        return 0
    if args.quality:
        from deploy.bench.quality import run_quality

        if args.planner:
            print(f"planner settings changed on every row: {dict(args.planner)}")
        run_quality(seeds=args.seeds, budgets=args.budgets,
                    planner=dict(args.planner), remake=args.remake_states,
                    listen_radius=args.listen_radius)
        return 0
    from deploy.bench.speed import run_bench

    return run_bench(quick=args.quick, seconds=args.seconds)


def _old_key_file(args: argparse.Namespace, who: str) -> bool:
    """The old --key-file (or $MIUCB_KEY_FILE, $MIUCB_KEY) given: said why it is refused."""
    import os

    from miucb_world.kernel.keys import old_key_error

    why = old_key_error(os.environ, getattr(args, "key_file", None))
    if why:
        print(f"miucb {who}: {why}", file=sys.stderr)
    return why is not None


def _verifier(keys_dir: str | None, target, who: str):
    """The signature check for `monitor`/`record --keys DIR` (None without the option: keys in
    the environment do not turn checks on); False after printing why the keys are bad."""
    if not keys_dir:
        return None
    from miucb_world.kernel.keys import KeyFileError, read_roster
    from miucb_world.kernel.security import monitor_verifier

    try:
        d = Path(keys_dir)
        return monitor_verifier(read_roster(d / "roster.json", d / "authority.pub"),
                                target.mission, target.robots)
    except KeyFileError as e:
        print(f"miucb {who}: {e}", file=sys.stderr)
        return False


def _tls_mission(team_file: str | None) -> bool:
    """Whether the team file runs its links over TLS (`runtime.tls`)."""
    if not team_file:
        return False
    from miucb_world.kernel.scenario import ScenarioError, load_team_file

    try:
        return bool((load_team_file(team_file)[1].get("runtime") or {}).get("tls"))
    except (ScenarioError, OSError):
        return False


def _operator_tls(args: argparse.Namespace, who: str, team_file: str | None) -> bool:
    """--keys DIR on a `runtime.tls` mission (or with --as IDENTITY): the tool attaches over
    TLS with that certificate (its paths put in this process's environment, where
    `open_client` finds them); False after saying why the certificate cannot be used."""
    keys = getattr(args, "keys", None)
    if not keys or not (getattr(args, "identity", None) or _tls_mission(team_file)):
        return True
    import os

    from miucb_world.kernel.pki import PkiError, TlsFiles

    role = {"record": "record", "fault": "fault"}.get(who, "monitor")
    operator = getattr(args, "operator", None) if who == "fault" else None
    identity = getattr(args, "identity", None) or f"operator:{operator or role}"
    try:
        os.environ.update(TlsFiles.of(keys, identity).env())
    except PkiError as e:
        print(f"miucb {who}: {e}", file=sys.stderr)
        return False
    return True


def _target(args: argparse.Namespace, who: str, wait: bool = False):
    """Where `monitor`, `record` or `fault` attaches (deploy/watch/client.py); None after saying why
    there is nothing running where --run points. `wait` (monitor, record): a --run DIR whose
    `up` has not started yet is waited for (no endpoint yet: the watching loop looks for it),
    so they may be started first."""
    from deploy.running import NotRunning, OtherMission
    from deploy.watch.client import Target, attach_target

    team = getattr(args, "team", None) or getattr(args, "teamfile", None)
    try:
        target = attach_target(team, args.connect, args.mission, args.run)
        return target if _operator_tls(args, who, target.team_file) else None
    except NotRunning as e:
        if not (wait and args.run and not args.connect) or isinstance(e, OtherMission):
            print(f"miucb {who}: {e}", file=sys.stderr)
            return None
        print(f"miucb {who}: waiting for a 'miucb up' in {args.run} (none is running there "
              "yet)", file=sys.stderr, flush=True)
        there = attach_target(team, None, args.mission)
        if not _operator_tls(args, who, there.team_file):
            return None
        return Target([], there.mission, there.robots, team_file=there.team_file)


def _mission_target(args: argparse.Namespace, who: str):
    """`_target` for a command that must name one mission: (target, 0), else (None, its exit
    status) after saying why."""
    target = _target(args, who)
    if target is None:
        return None, 1
    if not target.mission:
        print(f"miucb {who}: give the mission's team file, --run DIR or --mission",
              file=sys.stderr)
        return None, 2
    return target, 0


def _relocate(args: argparse.Namespace, mission: str | None):
    """Without --connect: where the mission is announced now (by its `up`, in --run DIR or by
    name; deploy/running.py), so that an `up` started after the tool, or the next `up` of the
    mission with --follow, is found on whatever port it has."""
    if args.connect or not (mission or args.run):
        return None
    from deploy.running import NotRunning, find, find_run

    def where() -> list[str] | None:
        try:
            up = find_run(args.run) if args.run else find(mission)
        except NotRunning:
            return None
        if up is None or (mission and up.mission != mission):
            return None
        return [up.endpoint]

    return where


def _scenario(target, who: str):
    """The mission's scenario for the Foxglove channels: the team file given (checked when the
    target was found), else the one the running `miucb up` announced; None if neither (or the
    announced one no longer loads: said why)."""
    if target.team_file is None:
        return None
    from miucb_world.kernel.scenario import ScenarioError, load_team_file

    try:
        return load_team_file(target.team_file)[0]
    except ScenarioError as e:
        print(f"miucb {who}: the running mission's team file: {e}", file=sys.stderr)
        return None


def _watching(args: argparse.Namespace, who: str):
    """(target, verify) of a watching tool (`_target`, `_verifier`), or its exit status after
    saying why it cannot attach."""
    if _old_key_file(args, who):
        return 2
    target = _target(args, who, wait=True)
    if target is None:
        return 1
    verify = _verifier(args.keys, target, who)
    if verify is False:
        return 2
    return target, verify


def _drawn_scenario(target, who: str, what: str):
    """The scenario a tool that draws the mission needs (`_scenario`); None after saying so."""
    scenario = _scenario(target, who)
    if scenario is None:
        print(f"miucb {who}: {what} draws the mission with its team file: give --team FILE (or "
              "--run DIR, or the mission's name, of a running 'miucb up')", file=sys.stderr)
    return scenario


def cmd_monitor(args: argparse.Namespace) -> int:
    from deploy.watch.client import mission_keyexpr
    from deploy.watch.monitor import run_monitor

    if not args.foxglove and (args.port is not None or args.host is not None):
        print("miucb monitor: --port and --host go with --foxglove", file=sys.stderr)
        return 2
    attached = _watching(args, "monitor")
    if isinstance(attached, int):
        return attached
    target, verify = attached
    mode = "json" if args.json else "table" if args.table else "lines"
    if args.foxglove:
        from deploy.watch.foxglove_live import DEFAULT_HOST, DEFAULT_PORT, run_foxglove

        scenario = _drawn_scenario(target, "monitor", "--foxglove")
        if scenario is None:
            return 2
        return run_foxglove(args.keyexpr or mission_keyexpr(target.mission), target.endpoints,
                            scenario, host=args.host or DEFAULT_HOST,
                            port=DEFAULT_PORT if args.port is None else args.port,
                            duration=args.duration, verify=verify, follow=args.follow,
                            relocate=_relocate(args, target.mission))
    return run_monitor(args.keyexpr or mission_keyexpr(target.mission), target.endpoints,
                       mode=mode, full=args.full, duration=args.duration, robots=target.robots,
                       verify=verify, follow=args.follow,
                       relocate=_relocate(args, target.mission), grid=target.grid)


def cmd_record(args: argparse.Namespace) -> int:
    from deploy.watch.client import mission_keyexpr
    from deploy.watch.record import run_record

    if args.ros2 is not None and not _ros2_ready("record"):
        return 2
    attached = _watching(args, "record")
    if isinstance(attached, int):
        return attached
    target, verify = attached
    if args.ros2 is not None:
        from deploy.watch.ros2.bag import run_bag

        scenario = _drawn_scenario(target, "record", "--ros2")
        if scenario is None:
            return 2
        return run_bag(args.ros2, target.endpoints, mission_keyexpr(target.mission), scenario,
                       duration=args.duration, verify=verify, follow=args.follow,
                       relocate=_relocate(args, target.mission))
    return run_record(args.output, target.endpoints, mission_keyexpr(target.mission),
                      mission=target.mission, duration=args.duration, verify=verify,
                      follow=args.follow, relocate=_relocate(args, target.mission),
                      scenario=_scenario(target, "record"))


def _ros2_ready(who: str) -> bool:
    """Whether the ros2 extra is installed; if not, said in one line."""
    from deploy.watch.ros2 import missing_extra

    why = missing_extra()
    if why is not None:
        print(f"miucb {who}: {why}", file=sys.stderr)
    return why is None


def cmd_ros2(args: argparse.Namespace) -> int:
    if not _ros2_ready("ros2"):
        return 2
    from deploy.watch.client import mission_keyexpr
    from deploy.watch.ros2.bridge import run_bridge

    attached = _watching(args, "ros2")
    if isinstance(attached, int):
        return attached
    target, verify = attached
    scenario = _drawn_scenario(target, "ros2", "the bridge")
    if scenario is None:
        return 2
    return run_bridge(mission_keyexpr(target.mission), target.endpoints, scenario,
                      domain_id=args.domain_id, duration=args.duration, verify=verify,
                      follow=args.follow, relocate=_relocate(args, target.mission))


def cmd_plot(args: argparse.Namespace) -> int:
    from deploy.plot.mission import PlotError, plot

    png = args.output
    if png is None and args.gif is None and args.terms is None:
        png = str(Path(args.run).with_suffix(".png"))
    if args.team:
        load_team(args.team)  # a bad team file: one clear error, exit 2, as everywhere
    try:
        out = plot(args.run, team=args.team, png=png, gif=args.gif, step=args.step,
                   terms=args.terms)
    except PlotError as e:
        print(f"miucb plot: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # the default output next to the input may not be writable
        print(f"miucb plot: cannot write {e.filename or png}: {e.strerror or e}", file=sys.stderr)
        return 1
    last = out["frames"][-1].step
    for what, path in ((f"step {out['step']} of {last}", png), ("all steps", args.gif),
                       ("the chosen plans' MI and delta x CGF parts", args.terms)):
        if path:
            print(f"wrote {path} ({what})")
    return 0

def cmd_experiment(args: argparse.Namespace) -> int:
    from .experiment import run_experiment

    return run_experiment(args)


def cmd_fault(args: argparse.Namespace) -> int:
    from deploy.watch.fault import check_command, command_from_args, send_command

    target, code = _mission_target(args, "fault")
    if target is None:
        return code
    try:
        cmd = command_from_args(args)
        check_command(cmd, target.robots)
    except ValueError as e:
        print(f"miucb fault: {e}", file=sys.stderr)
        return 2
    wrap = verify = None
    if not args.insecure:  # signed as the mission's fault-role operator when it has keys
        from miucb_world.kernel.keys import KeyFileError, KeyPaths, load_keyring, operator_identity
        from miucb_world.kernel.security import monitor_verifier

        if _old_key_file(args, "fault"):
            return 2
        keys_dir = args.keys or target.keys_dir  # --keys, else the running `up`'s own
        if keys_dir:
            identity = operator_identity(args.operator)
            try:
                ring = load_keyring(KeyPaths.in_dir(keys_dir, identity), identity,
                                    target.mission, target.robots)
            except KeyFileError as e:
                print(f"miucb fault: {e}", file=sys.stderr)
                return 2
            if not ring.roster.has_role(identity, "fault"):
                print(f"miucb fault: {identity} has no fault role in the roster",
                      file=sys.stderr)
                return 2
            wrap = lambda bus: signed(bus, ring, identity, "")  # noqa: E731
            verify = monitor_verifier(ring.roster, target.mission, target.robots)
        else:
            print("miucb fault: no keys (--keys DIR, or --run DIR of a running 'miucb up'): "
                  "the command goes out unsigned, and a signed mission (the default of "
                  "'miucb up', keys in DIR/keys) refuses it", file=sys.stderr)
    return send_command(cmd, target.endpoints, target.mission, wait=args.wait, wrap=wrap,
                        verify=verify, out=lambda line: print(line, flush=True),
                        err=lambda line: print(line, file=sys.stderr, flush=True),
                        expect=target.robots, ack_wait=args.ack_wait)
