"""The `miucb` command: one entry point, one subcommand per job."""

from __future__ import annotations

import argparse
import logging
import os
import sys

from deploy.argtypes import budgets as _budgets
from deploy.argtypes import endpoint as _endpoint
from deploy.argtypes import metres as _metres
from deploy.argtypes import nonnegative_int as _seed
from deploy.argtypes import old_key_file_argument as _old_key_file_argument
from deploy.argtypes import output_file as _output_file
from deploy.argtypes import planner_setting as _planner_setting
from deploy.argtypes import port as _port
from deploy.argtypes import positive_int as _positive_int
from deploy.argtypes import ros_domain as _ros_domain
from deploy.argtypes import seconds as _seconds
from deploy.argtypes import security_arguments as _security_arguments
from deploy.argtypes import tls_arguments
from deploy.argtypes import walls as _walls
from deploy.handlers import (
    cmd_bench,
    cmd_experiment,
    cmd_fault,
    cmd_keys,
    cmd_monitor,
    cmd_plot,
    cmd_record,
    cmd_ros2,
    cmd_simulate,
    cmd_up,
)
from deploy.launch.commands import cmd_agent, cmd_router, cmd_world
from deploy.teamfile import DEFAULT_ENDPOINT, ROBOTS_PER_ROUTER
from miucb_world.kernel.scenario import MissionSpec

TEAMFILE_HELP = ("team file (YAML), e.g. deploy/teams/paper-two-robots.yaml, or the name of a "
                 "shipped team, e.g. paper-two-robots")


class _Parser(argparse.ArgumentParser):
    """Bad arguments as one line on stderr, `miucb: ...`, exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        command = self.prog.removeprefix("miucb").strip()
        where = f"{command}: " if command else ""
        self.exit(2, f"miucb: {where}{message} (see '{self.prog} --help')\n")


_Commands = argparse._SubParsersAction  # what `add_subparsers` returns

_ATTACH = ("Attaches as a Zenoh client (listening nowhere) to --connect, else the running "
           "'miucb up' of --run DIR or of the mission's name, else the team file's "
           "zenoh.world_endpoint, else " + DEFAULT_ENDPOINT + "; keeps trying until the "
           "endpoint is up. May start after the mission began; stops by itself once the world "
           "says the mission is over (exit 0), or before on --duration, Ctrl-C or SIGTERM.")
_RUN_HELP = ("the output directory of a running 'miucb up' (e.g. runs/<scenario>-seed<S>): "
             "attach to its endpoint and mission")
_FOLLOW_HELP = ("at the end of a mission, wait for the next one instead of stopping (until "
                "--duration, Ctrl-C or SIGTERM)")


def _attach_arguments(p: argparse.ArgumentParser, team_help: str,
                      mission_help: str = "mission name (default: the team's scenario, else "
                      "all)") -> None:
    """Where a watching tool attaches: --connect, --team, --mission, --run."""
    p.add_argument("--connect", metavar="ENDPOINT", action="append", type=_endpoint,
                   help="Zenoh endpoint to connect to, repeatable")
    p.add_argument("--team", metavar="FILE", help=team_help)
    p.add_argument("--mission", help=mission_help)
    p.add_argument("--run", metavar="DIR", help=_RUN_HELP)
    tls_arguments(p)


def _add_simulate(sub: _Commands) -> None:
    """`miucb simulate`: one lockstep mission in this process."""
    s = sub.add_parser("simulate", help="run one whole mission in this process (lockstep)",
                       description="Run one lockstep mission in-process: world truth plus one "
                       "planner per robot, plans exchanged through an in-memory bus. Prints "
                       "per-step progress and the final metrics.")
    s.add_argument("teamfile", help=TEAMFILE_HELP)
    s.add_argument("--seed", type=_seed, default=1, metavar="S",
                   help="mission seed: targets, sensing, planners (default 1)")
    s.add_argument("--objective",
                   choices=list(MissionSpec.model_fields["objective"].annotation.__args__),
                   help="override the team file's objective")
    s.add_argument("--json", metavar="FILE", type=_output_file,
                   help="also write the metrics and history as JSON")
    s.add_argument("--quiet", action="store_true", help="no per-step lines")
    s.set_defaults(func=cmd_simulate)


def _add_world(sub: _Commands) -> None:
    """`miucb world`: the world-server process."""
    w = sub.add_parser("world", help="run the world server (one process)",
                       description="The world-server process: places the targets, keeps every "
                       "robot's pose, answers each robot's step query with what its sensors "
                       "report, runs the mission clock, writes the ledger and results.")
    w.add_argument("teamfile", help=TEAMFILE_HELP)
    w.add_argument("--seed", type=_seed, default=1, metavar="S", help="mission seed (default 1)")
    w.add_argument("--listen", metavar="ENDPOINT", type=_endpoint,
                   help=f"Zenoh endpoint to listen on (default: the team file's "
                   f"zenoh.world_endpoint, else {DEFAULT_ENDPOINT})")
    w.add_argument("--connect", metavar="ENDPOINT", action="append", type=_endpoint,
                   help="also connect to this Zenoh endpoint (a router, say); repeatable")
    w.add_argument("--mode", choices=["peer", "router", "client"],
                   help="Zenoh mode (default: peer, or client of the team file's router with "
                   "zenoh.topology routed; router forwards between other machines)")
    w.add_argument("--ledger", metavar="FILE", type=_output_file,
                   help="SQLite mission ledger to write")
    w.add_argument("--resume", action="store_true",
                   help="restarted mid-mission: continue the mission recorded in --ledger")
    w.add_argument("--results", metavar="FILE", type=_output_file,
                   help="results JSON to write at the end")
    w.add_argument("--events", metavar="FILE", type=_output_file,
                   help="append the mission's progress to FILE as JSON lines (`miucb up` does)")
    w.add_argument("--mission", help="mission name in the key space (default: scenario name)")
    w.add_argument("--clock", choices=["lockstep", "realtime"],
                   help="override the team file's runtime.clock")
    _security_arguments(w)
    w.set_defaults(func=cmd_world)


def _add_router(sub: _Commands) -> None:
    """`miucb router`: one Zenoh router of a routed team."""
    r = sub.add_parser("router", help="run one Zenoh router of a routed team (one process)",
                       description="A Zenoh session in router mode, nothing else: with "
                       "zenoh.topology routed the world and the robots are its clients (and "
                       "other routers' ), and it forwards their traffic. `miucb up` starts one "
                       "per zenoh.robots_per_router robots; run it by hand to spread a team "
                       "over machines (one router per host, linked with --connect).")
    r.add_argument("teamfile", help=TEAMFILE_HELP)
    r.add_argument("--listen", metavar="ENDPOINT", type=_endpoint,
                   help=f"Zenoh endpoint to listen on (default: the team file's "
                   f"zenoh.world_endpoint, else {DEFAULT_ENDPOINT})")
    r.add_argument("--connect", metavar="ENDPOINT", action="append", type=_endpoint,
                   help="another router to link to; repeatable")
    r.add_argument("--name", default="router", help="its name in the log (default router)")
    r.add_argument("--mission", help="mission name, for runtime.zenoh_auth's credentials "
                   "(default: scenario name)")
    _security_arguments(r)
    r.set_defaults(func=cmd_router)


def _add_agent(sub: _Commands) -> None:
    """`miucb agent`: one robot's process."""
    a = sub.add_parser("agent", help="run one robot's agent (one process)",
                       description="One robot: fuses every teammate's readings, plans with "
                       "Dec-MCTS, and asks the world server to execute its steps.")
    a.add_argument("teamfile", help=TEAMFILE_HELP)
    a.add_argument("--robot", required=True, help="robot id from the team file")
    a.add_argument("--seed", type=_seed, default=1, metavar="S",
                   help="mission seed, must match the world's (default 1)")
    a.add_argument("--connect", metavar="ENDPOINT", action="append", type=_endpoint,
                   help="Zenoh endpoint to connect to, repeatable (default: the world's, as "
                   "for 'world --listen')")
    a.add_argument("--mode", choices=["peer", "client"],
                   help="Zenoh mode (default: peer, or client with zenoh.topology routed)")
    a.add_argument("--listen", metavar="ENDPOINT", default="tcp/127.0.0.1:0", type=_endpoint,
                   help="own Zenoh endpoint (default tcp/127.0.0.1:0, a free loopback port)")
    a.add_argument("--mission", help="mission name in the key space (default: scenario name)")
    a.add_argument("--clock", choices=["lockstep", "realtime"],
                   help="override the team file's runtime.clock")
    a.add_argument("--rejoin", action="store_true",
                   help="restarted mid-mission: start from the world's open step and pose")
    _security_arguments(a)
    a.set_defaults(func=cmd_agent)


def _add_bench(sub: _Commands) -> None:
    """`miucb bench`: planner speed, memory and plan quality."""
    b = sub.add_parser("bench", help="planner speed, memory and plan quality",
                       description="Dec-MCTS iterations/s per agent, objective evaluations/s and "
                       "peak memory of one planner, on the paper scenarios and a scaling table; "
                       "each row also times a plain dense evaluation of the same objective, the "
                       "same planner with its tree walk in Python (and checks it made the same "
                       "plan) and the reference planner (Python walk, numpy scoring), in the "
                       "same run, and prints the ratios. Then plan quality: at fixed "
                       "states of the paper teams, the 40x40 four-robot row and the eight-robot "
                       "100 m team (scale-eight-100), the exact value "
                       "of the sequence the planner would act on after 100 to 1,000 rollouts "
                       "(4 seeds; --quality: 8, to 10,000), against a much stronger reference "
                       "search.")
    b.add_argument("--quick", action="store_true", help="a small table (for smoke tests)")
    b.add_argument("--seconds", type=_seconds, default=0.5, metavar="T",
                   help="timed planning per row for iter/s, > 0 (default 0.5)")
    b.add_argument("--quality", action="store_true",
                   help="only the plan-quality section, in full: anytime curves to 10,000 "
                   "rollouts (several minutes)")
    b.add_argument("--seeds", type=_positive_int, default=8, metavar="N",
                   help="planner seeds per probe state for --quality (default 8)")
    b.add_argument("--budgets", type=_budgets, default=(100, 300, 1000, 3000, 10000),
                   metavar="N,N,...", help="with --quality: rollout counts at which plans are "
                   "scored (default 100,300,1000,3000,10000; the team file's budget is added)")
    b.add_argument("--wall", type=_walls, metavar="S,S,...",
                   help="with --quality: instead of the anytime curves, plan for these "
                   "seconds of CPU time (e.g. 0.1,0.5) with the compiled planner and with the "
                   "numpy reference planner from the same seeds, and compare the chosen plans' "
                   "values")
    b.add_argument("--planner", type=_planner_setting, action="append", default=[],
                   metavar="KEY=VALUE", help="with --quality: change a planner setting of "
                   "every row (repeatable), e.g. rollout_random=1 for uniform random rollouts")
    b.add_argument("--remake-states", action="store_true",
                   help="with --quality: make the stored probe states again, by a mission on "
                   "today's planner, before measuring (they are otherwise fixed, so that "
                   "planner versions compare on the same states)")
    b.add_argument("--scale", type=_sizes, nargs="?", const=(), metavar="N,N,...",
                   help="only the growth table: lockstep teams of 4, 8, 16, 32 and 64 robot "
                   "processes (or the sizes given) on a map growing with the team at the paper "
                   "team's density, 500 rollouts per robot per step, run through `miucb up`: "
                   "wall time per step against its planning floor, messages and KiB in per "
                   "agent per step, RSS, CPU and start-up per process, and power-law fits "
                   "(tens of minutes; exit 1 if a mission failed)")
    b.add_argument("--security", action="store_true",
                   help="only what signing costs: sign and verify per message (us), HMAC and "
                   "Ed25519, at a plan message's size and 1 KiB; and wall time per step of "
                   "lockstep teams of 8 and 32 robot processes in each signature mode, same "
                   "run (--steps: default 10 here; a few minutes)")
    b.add_argument("--fixed-map", action="store_true",
                   help="with --scale: the older table, 2 to 32 robots on one 100 x 100 grid")
    b.add_argument("--steps", type=_positive_int, metavar="N",
                   help="with --scale or --security: mission length (default 30, --security "
                   "10)")
    b.add_argument("--topology", type=_topologies, default=("mesh",), metavar="T[,T]",
                   help="with --scale: zenoh.topology of every team, mesh (default), routed, "
                   "or mesh,routed for a row of each per size")
    b.add_argument("--robots-per-router", type=_positive_int, default=ROBOTS_PER_ROUTER,
                   metavar="N", help=f"with --scale and routed: robots per router (default "
                   f"{ROBOTS_PER_ROUTER})")
    b.add_argument("--listen-radius", type=_metres, metavar="R",
                   help="with --scale: every team's zenoh.listen_radius_m (default: none, "
                   "every robot hears the whole team); with --quality: instead of the stored "
                   "states, what listening within R costs a plan of the eight-robot 100 m team "
                   "(a robot's plan on what it holds and on what the team knows, both scored "
                   "on the latter)")
    b.set_defaults(func=cmd_bench)


def _topologies(text: str) -> tuple[str, ...]:
    names = tuple(text.split(","))
    if not names or any(n not in ("mesh", "routed") for n in names):
        raise argparse.ArgumentTypeError("want mesh, routed or mesh,routed")
    return names


def _sizes(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError("want team sizes like 2,4,8") from None
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError("team sizes must be >= 1")
    return sizes


def _add_up(sub: _Commands) -> None:
    """`miucb up`: the whole team as supervised processes."""
    u = sub.add_parser("up", help="run the team as processes: the world server and one agent "
                       "per robot, supervised",
                       description="Compose-style launcher: starts the world server and one "
                       "agent process per robot (the team file's 'services' section: "
                       "depends_on, restart, command, environment), prefixes their output, "
                       "restarts robots with 'restart: on-failure' (at most 3 times, with "
                       "--rejoin), plays each service's scripted chaos ('chaos': kill, start "
                       "again, pause for some seconds, at a mission step; a chaos kill is no "
                       "failure), waits for the world to end the mission and prints the "
                       "results. Ctrl-C or SIGTERM stops every process it started within 5 s. "
                       "Exit status 0 only if the world exited 0 and the mission completed.")
    u.add_argument("teamfile", help=TEAMFILE_HELP)
    u.add_argument("--seed", type=_seed, default=1, metavar="S", help="mission seed (default 1)")
    u.add_argument("--port", type=_port, metavar="P",
                   help="world server port on the endpoint's host instead of the team file's "
                   "zenoh.world_endpoint; 0 picks a free port")
    u.add_argument("--out", metavar="DIR",
                   help="where results.json and ledger.sqlite go "
                   "(default runs/<scenario>-seed<S>/)")
    u.add_argument("--timeout", type=_seconds, metavar="SECONDS",
                   help="stop everything after this long (exit 124; default: no limit)")
    u.add_argument("--keys", metavar="DIR",
                   help="the mission's keys to use (from 'miucb keys new'; default: new ones "
                   "in OUT/keys); each process gets only its own key, the roster and the "
                   "authority's public key (and, with runtime.tls, its own certificate and the "
                   "CA's), by path in its environment")
    _old_key_file_argument(u)
    u.add_argument("--insecure", action="store_true",
                   help="debugging only: no keys, traffic neither signed nor verified "
                   "(also team file runtime: {insecure: true})")
    u.set_defaults(func=cmd_up)


def _add_monitor(sub: _Commands) -> None:
    """`miucb monitor`: watch a running mission."""
    from deploy.watch.monitor import keyexpr_arg

    mo = sub.add_parser("monitor", help="watch a running mission: one line per message, JSON, "
                        "or a live table",
                        description="Subscribe to a mission's key space and decode every message "
                        "with the protocol's schemas (docs/protocol.md). " + _ATTACH)
    mo.add_argument("keyexpr", nargs="?", type=keyexpr_arg, metavar="KEYEXPR",
                    help="Zenoh key expression (default miucb/<mission>/** with --mission or "
                    "--team, else miucb/**)")
    _attach_arguments(mo, "team file: its zenoh.world_endpoint, scenario name and robots "
                      "(and, with --foxglove, the mission's map and sensors)")
    how = mo.add_mutually_exclusive_group()
    how.add_argument("--json", action="store_true",
                     help="one JSON object per line: t, key, kind, mission, robot, msg (or error)")
    how.add_argument("--table", action="store_true",
                     help="a live table of the robots (redrawn at most 4 times/s on a terminal, "
                     "printed once per second otherwise)")
    how.add_argument("--foxglove", action="store_true",
                     help="serve the mission live to Foxglove (the Foxglove WebSocket protocol, "
                     "the foxglove-sdk server): the belief grid, robots, sensors, "
                     "trajectories, plans, obstacles and confirmed targets, as 'record' writes "
                     "them; needs the team file (--team, or a running 'miucb up')")
    mo.add_argument("--full", action="store_true",
                    help="with --json: keep the long cell lists (default: counts)")
    mo.add_argument("--port", type=_port, metavar="P",
                    help="with --foxglove: the WebSocket port (default 8765; 0: any free port)")
    mo.add_argument("--host", metavar="ADDR",
                    help="with --foxglove: the address to serve on (default 127.0.0.1, this "
                    "machine only; the server has no authentication)")
    mo.add_argument("--duration", type=_seconds, metavar="S",
                    help="stop after S seconds (else: once the mission is over, or Ctrl-C)")
    mo.add_argument("--follow", action="store_true", help=_FOLLOW_HELP)
    mo.add_argument("--keys", metavar="DIR",
                    help="the mission's keys (its roster and authority.pub are read): also "
                    "verify each message's signature and flag the ones that do not verify "
                    "UNVERIFIED (they are still decoded and shown); on a runtime.tls mission, "
                    "attach with its operator:monitor certificate (or --as's)")
    _old_key_file_argument(mo)
    mo.set_defaults(func=cmd_monitor)


def _add_ros2(sub: _Commands) -> None:
    """`miucb ros2`: the mission published to ROS 2."""
    ro = sub.add_parser("ros2", help="publish a running mission to ROS 2 (rclpy): belief, "
                        "poses, paths, plans, goal poses, markers",
                        description="One rclpy node, miucb_<mission>, publishing in the map "
                        "frame: /miucb/belief (nav_msgs/OccupancyGrid), /miucb/<robot>/pose, "
                        "/miucb/<robot>/path and /miucb/<robot>/plan, /<robot>/goal_pose "
                        "(Nav2's topic: the end of the move the robot executes next), "
                        "/miucb/markers (visualization_msgs/MarkerArray), and the mission's "
                        "events on /rosout; QoS and rates in docs/ros2.md. Needs the team file "
                        "and the ros2 extra. " + _ATTACH)
    _attach_arguments(ro, "team file: its zenoh.world_endpoint, scenario name, map and robots",
                      "mission name (default: the team's scenario)")
    ro.add_argument("--domain-id", type=_ros_domain, metavar="N",
                    help="ROS 2 domain id, 0-232 (default: ROS_DOMAIN_ID, else 0)")
    ro.add_argument("--duration", type=_seconds, metavar="S",
                    help="stop after S seconds (else: once the mission is over, or Ctrl-C)")
    ro.add_argument("--follow", action="store_true", help=_FOLLOW_HELP)
    ro.add_argument("--keys", metavar="DIR",
                    help="the mission's keys (roster and authority.pub): publish only what the "
                    "messages whose signature verifies draw (the others are logged on /rosout); "
                    "on a runtime.tls mission, attach with its operator:monitor certificate")
    _old_key_file_argument(ro)
    ro.set_defaults(func=cmd_ros2)


def _operator(text: str) -> tuple[str, tuple[str, ...]]:
    """NAME:ROLE[+ROLE...] of `keys new --operator`."""
    from miucb_world.kernel.keys import OPERATOR_ROLES

    name, sep, roles = text.partition(":")
    parts = tuple(r for r in roles.split("+") if r)
    if not sep or not name or not parts or not set(parts) <= set(OPERATOR_ROLES):
        raise argparse.ArgumentTypeError(f"expected NAME:ROLE[+ROLE...] with roles from "
                                         f"{', '.join(OPERATOR_ROLES)}, got {text!r}")
    return name, parts


def _add_keys(sub: _Commands) -> None:
    """`miucb keys new` and `keys revoke`: a mission's keys and its roster."""
    ke = sub.add_parser("keys", help="mission keys: 'keys new -o DIR' makes them, 'keys "
                        "revoke' revokes one",
                        description="Mission keys (docs/security.md): a mission authority "
                        "(Ed25519), a key pair per process (the world, each robot, operators) "
                        "and the roster of their public keys, signed by the authority. No key "
                        "is ever printed.")
    ksub = ke.add_subparsers(dest="keys_command", required=True, metavar="ACTION")
    kn = ksub.add_parser("new", help="make a mission's keys in a new directory",
                         description="Write DIR/authority.key (0600; keep it off the mission's "
                         "machines) and .pub, DIR/ids/<identity>.key (0600) and .pub for "
                         "world, robot-<id> of each robot and operator-<name> of each operator, "
                         "and DIR/roster.json, signed by the authority.")
    kn.add_argument("-o", "--output", required=True, metavar="DIR", help="directory to make")
    who = kn.add_mutually_exclusive_group(required=True)
    who.add_argument("--team", metavar="FILE", help="the team file: a key for each of its robots")
    who.add_argument("--robots", metavar="ID,ID,...", help="the robots' ids")
    kn.add_argument("--operator", metavar="NAME:ROLE[+ROLE]", type=_operator, action="append",
                    help="an operator identity and its roles (monitor, record, fault); "
                    "repeatable (default: operator:monitor, operator:record, operator:fault, "
                    "each with the role of its name)")
    kn.add_argument("--force", action="store_true", help="replace DIR's keys if it exists")
    kn.set_defaults(func=cmd_keys)
    kr = ksub.add_parser("revoke", help="revoke an identity: a new roster, and publish it to "
                         "a running mission",
                         description="Write DIR/roster.json anew, serial + 1, with IDENTITY "
                         "marked revoked, signed by DIR/authority.key. With --run, --mission, "
                         "--team or --connect, also publish it to that running mission: every "
                         "process refuses the revoked key's messages from then on, and the "
                         "world stops waiting for a revoked robot.")
    kr.add_argument("dir", metavar="DIR", help="the mission's keys ('miucb keys new')")
    kr.add_argument("identity", metavar="IDENTITY", help="robot:<id>, world or operator:<name>")
    _attach_arguments(kr, "team file: its zenoh.world_endpoint and scenario name")
    kr.set_defaults(func=cmd_keys)


def _add_record(sub: _Commands) -> None:
    """`miucb record`: a running mission's messages to MCAP."""
    rc = sub.add_parser("record", help="record a running mission's messages to an MCAP file "
                        "(or its ROS 2 topics to a rosbag2)",
                        description="Write every message of the mission to MCAP: one channel "
                        "per key, JSON messages (the decoded model) with a JSON schema per "
                        "channel from the protocol's models, log time = receive time. "
                        "Undecodable samples are logged, without content, on _miucb/rejected. "
                        "With the team file (--team, or the one a running 'miucb up' runs), "
                        "also the mission in Foxglove's schemas (/miucb/...: the belief grid, "
                        "robots, sensors, trajectories, plans, obstacles, confirmed targets, a "
                        "log), drawn by Foxglove's 3D panel with no set-up. Or, with --ros2 "
                        "DIR, the ROS 2 topics 'miucb ros2' publishes, to a rosbag2 directory "
                        "(MCAP storage; docs/ros2.md). " + _ATTACH)
    to = rc.add_mutually_exclusive_group(required=True)
    to.add_argument("-o", "--output", metavar="FILE.mcap", type=_output_file,
                    help="MCAP file to write")
    to.add_argument("--ros2", metavar="DIR",
                    help="instead, a rosbag2 directory (MCAP storage) of the mission's ROS 2 "
                    "messages, the topics 'miucb ros2' publishes (docs/ros2.md); needs the "
                    "team file and the ros2 extra")
    _attach_arguments(rc, "team file: its zenoh.world_endpoint and scenario name, and the "
                      "mission's map and robots for the Foxglove channels (and --ros2)")
    rc.add_argument("--duration", type=_seconds, metavar="S",
                    help="stop after S seconds (else: once the mission is over, or Ctrl-C)")
    rc.add_argument("--follow", action="store_true",
                    help=_FOLLOW_HELP + "; each mission in its own file: FILE, then FILE-2, "
                    "FILE-3, ... (the number before the suffix; DIR-2, ... with --ros2)")
    _old_key_file_argument(rc)
    rc.add_argument("--keys", metavar="DIR",
                    help="the mission's keys (roster and authority.pub): record only messages "
                    "whose signature verifies "
                    "(the others are counted, left out, and noted without their content on "
                    "_miucb/rejected); on a runtime.tls mission, attach with its "
                    "operator:record certificate")
    rc.set_defaults(func=cmd_record)


def _add_plot(sub: _Commands) -> None:
    """`miucb plot`: a mission drawn as in the paper's fig. 3."""
    pl = sub.add_parser("plot", help="draw a mission as in the paper's fig. 3 (PNG, GIF)",
                        description="From a world ledger (SQLite), a results JSON or the "
                        "output directory of `miucb up` that holds them: the map, "
                        "the team's belief (rebuilt by replaying every reading against the "
                        "world model), the targets, each robot's trajectory and task-sensor "
                        "radius. A PNG of one step and/or an animated GIF of every step.")
    pl.add_argument("run", metavar="RUN_DIR_OR_LEDGER",
                    help="a mission's ledger.sqlite or results.json, or the `miucb up` output "
                    "directory that holds them")
    pl.add_argument("--team", metavar="FILE",
                    help="the run's team file (default: the scenario.json `miucb up` kept "
                    "beside the run, else the shipped team of its scenario name)")
    pl.add_argument("-o", "--output", metavar="OUT.png", type=_output_file,
                    help="PNG to write (default: the input's name with .png, unless --gif or "
                    "--terms)")
    pl.add_argument("--gif", metavar="OUT.gif", type=_output_file,
                    help="also write an animated GIF of every step")
    pl.add_argument("--step", type=_seed, metavar="N",
                    help="the step to draw in the PNG (default: the last)")
    pl.add_argument("--terms", metavar="OUT.png", type=_output_file,
                    help="also write a PNG of the MI part and the delta x CGF part of each "
                    "robot's chosen plan, over the steps")
    pl.set_defaults(func=cmd_plot)


def _add_experiment(sub: _Commands) -> None:
    """`miucb experiment`: a registered experiment's runs, summary and figures."""
    from .experiment import add_arguments as experiment_arguments

    ex = sub.add_parser("experiment", help="run a paper experiment, a sweep or the "
                        "composition study of a team file: many seeds, in-process, resumable; "
                        "summary, statistics and figures",
                        description="Run every (configuration, method, seed) of a registered "
                        "experiment, or of the composition study of a team file (composition "
                        "--team FILE: which mix of scout-and-task and task-only robots is best), "
                        "with the in-process engine in worker processes (or on a "
                        "dask cluster, --cluster), append each run to DIR/runs.jsonl (runs "
                        "already there are not redone), then write runs.csv, summary.json "
                        "(medians, means, IQRs; scipy.stats' paired bootstrap CIs, sign-flip and "
                        "Wilcoxon tests) and figures, and print the table.")
    experiment_arguments(ex)
    ex.set_defaults(func=cmd_experiment)


def _add_fault(sub: _Commands) -> None:
    """`miucb fault`: faults injected into a running mission."""
    from deploy.watch.fault import add_arguments as fault_arguments

    fa = sub.add_parser("fault", help="inject communication faults into a running mission",
                        description="Send a FaultCommand to a running mission's agents "
                        "(control/faults): 'set' replaces the addressed robots' faults with one "
                        "rule (drop, delay, duplicate, reorder, partition, range), 'clear' removes "
                        "them. Sent once as a Zenoh client (listening nowhere) to --connect, "
                        "else the team file's zenoh.world_endpoint, else " + DEFAULT_ENDPOINT
                        + "; keeps trying for --wait seconds until the endpoint is up.")
    fault_arguments(fa)
    fa.set_defaults(func=cmd_fault)


def build_parser() -> argparse.ArgumentParser:
    """The `miucb` parser: one `_add_<command>` per subcommand, in the order --help lists them."""
    p = _Parser(
        prog="miucb",
        description="MI-UCB + Dec-MCTS planning for heterogeneous scout/task robot teams.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (_add_simulate, _add_world, _add_agent, _add_router, _add_bench, _add_up,
                _add_monitor, _add_ros2, _add_keys, _add_record, _add_plot, _add_experiment,
                _add_fault):
        add(sub)
    return p


# Commands that plan load numba, whose teardown at interpreter exit takes about half a second
# and frees nothing the OS would not: run as the process's own command (no argv given), they
# end by os._exit once their output is flushed. Everything they opened is closed by then.
QUICK_EXIT = ("agent", "simulate")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        code = args.func(args)
    except KeyboardInterrupt:
        print("miucb: interrupted", file=sys.stderr)
        code = 130
    except BrokenPipeError:  # output piped into e.g. `head`, which has gone
        sys.stderr.close()
        return 0
    if argv is None and args.command in QUICK_EXIT:
        logging.shutdown()
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        except (BrokenPipeError, ValueError):
            pass
        os._exit(code)
    return code


if __name__ == "__main__":
    sys.exit(main())
