"""`miucb up`: run a team compose-style, one OS process per service, and supervise it.

Functional core: the plan and the command lines are pure functions of the team file (whose
`services` / `zenoh` schema and start order are `deploy/teamfile.py`'s) and the options.
Imperative shell: `Launcher` starts every service with `subprocess.Popen` in its own session (so
a terminal's Ctrl-C reaches only the launcher, which decides what the children get), prefixes
their output, restarts failed robots, plays each service's scripted chaos (kill, start again,
pause) at the steps the world reports, and on the end of the mission, a signal or a timeout stops
every process group it started: SIGTERM (and SIGCONT for a paused one), then SIGKILL for
stragglers, then reaps them. The launcher never opens a Zenoh session, so it can never fork one:
it learns the mission's step from the world's `step N/M done` lines it already relays.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from miucb_world.kernel.scenario import ScenarioError, load_team_file, runtime_spec
from miucb_world.results import format_metrics
from miucb_world.supervisor import SUPERVISOR_ENV
from miucb_world.world import check_targets_fit

from .teamfile import (
    ENDPOINT,
    WORLD,
    ChaosEvent,
    ServiceSpec,
    find_team_file,
    parse_deploy,
)

RESTART_LIMIT = 3
EXIT_TIMEOUT = 124
# What the world server logs (miucb_world/server.py), the only way the launcher learns the step.
_STEP_DONE = re.compile(r"\bstep (\d+)/\d+ done\b")
_RESUMED = re.compile(r"\bresuming mission at step (\d+)\b")
_WORLD_UP = re.compile(r"\bworld up: mission ")  # the world's bus is open: it is listening
EXIT_BAD_INPUT = 2


# --------------------------------------------------------------------------------------------
# The plan (pure)


def with_port(endpoint: str, port: int) -> str:
    """The endpoint on another port; port 0 picks a free one on that host now."""
    m = ENDPOINT.match(endpoint)
    if not m:
        raise ValueError(f"not a tcp/HOST:PORT endpoint: {endpoint!r}")
    host = m["host"]
    if port == 0:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind((host, 0))
            port = s.getsockname()[1]
    return f"tcp/{host}:{port}"


def _last_flag(args: Sequence[str], flag: str) -> str | None:
    """The value of the last `flag VALUE` or `flag=VALUE` in args (argparse: the last wins)."""
    value = None
    for i, a in enumerate(args):
        if a == flag and i + 1 < len(args):
            value = args[i + 1]
        elif a.startswith(flag + "="):
            value = a.split("=", 1)[1]
    return value


@dataclass(frozen=True)
class Plan:
    """Everything needed to start a team: the services in start order, the endpoint, the paths."""

    teamfile: str
    scenario: str
    robots: tuple[str, ...]
    grid_nx: int
    seed: int
    endpoint: str
    out_dir: Path
    services: dict[str, ServiceSpec]
    key_file: Path | None = None  # the mission key, passed to every child in $MIUCB_KEY_FILE
    insecure: bool = False  # --insecure: children run with --insecure (runtime.insecure: the
    #                         children read it from the team file themselves)

    @property
    def results_path(self) -> Path:
        """Where the world writes results: DIR/results.json unless its `command` overrides it."""
        given = _last_flag(self.services[WORLD].command, "--results")
        return Path(given) if given else self.out_dir / "results.json"

    @property
    def ledger_path(self) -> Path:
        return self.out_dir / "ledger.sqlite"


def make_plan(teamfile: str | Path, seed: int = 1, port: int | None = None,
              out_dir: str | Path | None = None) -> Plan:
    """Load and check a team file and resolve the options; raises ScenarioError/DeployError."""
    teamfile = find_team_file(teamfile)
    try:
        scenario, sections = load_team_file(teamfile)
    except ScenarioError as e:  # every process reads the file: chaos lives inside `services`
        if "\n  chaos: " in str(e):
            raise ScenarioError(f"{e}\n  (scripted chaos goes in each service's entry: "
                                "services.<name>.chaos)") from None
        raise
    check_targets_fit(scenario, teamfile)
    robots = tuple(r.id for r in scenario.robots)
    runtime = runtime_spec(sections, teamfile)  # fail here once, not in every child
    dep = parse_deploy(sections, robots, teamfile, scenario.mission.steps, runtime.clock)
    endpoint = dep.world_endpoint if port is None else with_port(dep.world_endpoint, port)
    out = Path(out_dir) if out_dir is not None else Path("runs") / f"{scenario.name}-seed{seed}"
    return Plan(teamfile, scenario.name, robots, scenario.map.size[0], seed, endpoint, out,
                dep.services)


CommandFor = Callable[[Plan, str, bool], list[str]]


def default_command(plan: Plan, name: str, rejoin: bool) -> list[str]:
    """`miucb world` / `miucb agent` via this interpreter (no PATH lookup), plus `command`.
    A restarted world resumes from its ledger; a restarted robot rejoins."""
    base = [sys.executable, "-m", "deploy.cli"]
    extra = plan.services[name].command
    insecure = ["--insecure"] if plan.insecure else []  # the key itself never goes in argv
    if name == WORLD:
        return [*base, "world", plan.teamfile, "--seed", str(plan.seed), "--listen", plan.endpoint,
                "--results", str(plan.out_dir / "results.json"),
                "--ledger", str(plan.ledger_path), *extra, *insecure,
                *(["--resume"] if rejoin else [])]
    return [*base, "agent", plan.teamfile, "--robot", name, "--seed", str(plan.seed),
            "--connect", plan.endpoint, *extra, *insecure, *(["--rejoin"] if rejoin else [])]


def describe_status(code: int) -> str:
    """A Popen return code in words: 'status 1' or 'signal SIGKILL'."""
    if code < 0:
        try:
            return f"signal {signal.Signals(-code).name}"
        except ValueError:
            return f"signal {-code}"
    return f"status {code}"


def verdict(world_status: int | None, results: dict | None, results_path: Path,
            notes: Sequence[str] = ()) -> tuple[int, str]:
    """Exit code and one-line reason: 0 only if the world exited 0 and says it completed."""
    if world_status is None:
        why = "the world never finished"
    elif world_status != 0:
        why = f"world exited with {describe_status(world_status)}"
    elif results is None:
        why = f"the world wrote no readable results to {results_path}"
    elif results.get("completed") is not True:
        why = "mission not completed"
    else:
        return 0, ""
    return 1, "; ".join([why, *notes])


def read_results(path: Path) -> dict | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


# --------------------------------------------------------------------------------------------
# The supervisor (imperative shell)


@dataclass
class _Child:
    name: str
    popen: subprocess.Popen
    threads: list[threading.Thread] = field(default_factory=list)

    @property
    def pid(self) -> int:
        return self.popen.pid


@dataclass
class Outcome:
    """How a run ended: the exit code, a one-line reason ('' on success), the results if any."""

    code: int
    reason: str
    results: dict | None = None


@dataclass(frozen=True)
class _Cue:
    """A chaos event in the run's schedule: fires once the world has logged `step` done."""

    step: int
    service: str
    event: ChaosEvent


def chaos_schedule(services: Mapping[str, ServiceSpec]) -> list[_Cue]:
    """Every service's chaos in firing order: by step, then the services' start order, then
    as listed."""
    cues = [(ev.at_step, k, i, _Cue(ev.at_step, name, ev))
            for k, (name, spec) in enumerate(services.items())
            for i, ev in enumerate(spec.chaos)]
    return [c for *_, c in sorted(cues, key=lambda x: x[:3])]


class Launcher:
    """Starts a plan's services, supervises them, and always stops every process it started.

    `command_for(plan, service, rejoin)` builds each command line; tests inject dummy children.

    Chaos (each service's `chaos` list) is played at the steps the world's output reports. A
    service killed by chaos is not a failure: it does not count towards the exit status nor
    `restart_limit`, and `restart: on-failure` does not restart it; a robot comes back only by
    its scripted `start` (with --rejoin), the world (which has no `start`: no step ends without
    it) by `restart: on-failure` after `backoff`, with --resume. A paused service is resumed
    when its time is up, when the world ends, and when the launcher stops.
    """

    def __init__(self, plan: Plan, *, command_for: CommandFor = default_command,
                 out: IO[str] | None = None, restart_limit: int = RESTART_LIMIT,
                 backoff: float = 0.5, linger: float = 3.0, grace: float = 3.0,
                 timeout: float | None = None, start_gap: float = 0.3,
                 orphan_wait: float = 10.0, poll: float = 0.05, world_wait: float = 30.0):
        self.plan = plan
        self.command_for = command_for
        self.out = out if out is not None else sys.stdout
        self.restart_limit, self.backoff, self.linger, self.grace = (
            restart_limit, backoff, linger, grace)
        self.timeout, self.start_gap, self.poll = timeout, start_gap, poll
        self.orphan_wait = orphan_wait
        # robots start once the world says it listens (`miucb world` does; another command
        # for the world is given `start_gap` instead)
        self.world_wait = world_wait if command_for is default_command else None
        self._world_up = threading.Event()
        self.started: list[tuple[str, int, list[str]]] = []  # (service, pid, argv), every start
        self._live: dict[str, _Child] = {}
        self._threads: list[threading.Thread] = []
        self._lock = threading.Lock()
        self._width = max(len(n) for n in plan.services)
        self._stop_signal: int | None = None
        self._signals = 0
        self._cues = chaos_schedule(plan.services)  # still to fire, in order
        self.world_step = 0  # the last step the world logged done (its output is read by _pump)
        self._down: dict[str, int] = {}  # robot -> the step chaos killed it at, until started
        self._paused: dict[str, float] = {}  # service -> when to resume it (monotonic)

    # -- control

    def request_stop(self, signum: int) -> None:
        """Ask `run` to stop everything. Only sets fields, so a signal handler may call it; a
        second request skips the SIGTERM grace period."""
        self._signals += 1
        if self._stop_signal is None:
            self._stop_signal = signum

    # -- output

    def _emit(self, text: str) -> None:
        with self._lock:
            try:
                self.out.write(text)
                self.out.flush()
            except (OSError, ValueError):
                pass  # our stdout is gone; keep draining the children so they never block

    def say(self, msg: str) -> None:
        self._emit(f"miucb: {msg}\n")

    def _pump(self, name: str, stream: IO[bytes]) -> None:
        prefix = f"{name.ljust(self._width)}  | "
        with contextlib.suppress(OSError, ValueError):
            for raw in iter(stream.readline, b""):
                line = raw.decode(errors="replace").rstrip("\r\n")
                if name == WORLD:
                    self._note_step(line)
                self._emit(prefix + line + "\n")
        with contextlib.suppress(OSError):
            stream.close()

    def _note_step(self, line: str) -> None:
        """The mission's progress from a world line: `step N/M done`, or `resuming mission at
        step K` (steps before K are done). Only ever grows."""
        if _WORLD_UP.search(line):
            self._world_up.set()
            return
        if m := _STEP_DONE.search(line):
            done = int(m[1])
        elif m := _RESUMED.search(line):
            done = int(m[1]) - 1
        else:
            return
        with self._lock:
            self.world_step = max(self.world_step, done)

    # -- processes

    def _start(self, name: str, rejoin: bool, why: str = "") -> None:
        argv = self.command_for(self.plan, name, rejoin)
        env = {**os.environ, "PYTHONUNBUFFERED": "1", SUPERVISOR_ENV: str(os.getpid())}
        env.pop("MIUCB_KEY", None)  # never the key itself in a child's environment
        if self.plan.key_file is not None:  # the key's path, in the environment, never argv
            env["MIUCB_KEY_FILE"] = str(self.plan.key_file)
        env.update(self.plan.services[name].environment)
        popen = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, env=env, start_new_session=True)
        child = _Child(name, popen)
        for stream in (popen.stdout, popen.stderr):
            t = threading.Thread(target=self._pump, args=(name, stream), daemon=True,
                                 name=f"log-{name}")
            t.start()
            child.threads.append(t)
        self._threads += child.threads
        self._live[name] = child
        self.started.append((name, popen.pid, argv))
        if why:
            self.say(f"chaos: started {name} (pid {popen.pid}) {why}, rejoining")
        else:
            again = " resuming from its ledger" if name == WORLD else " rejoining"
            self.say(f"started {name} (pid {popen.pid}){again if rejoin else ''}")

    @staticmethod
    def _exited(child: _Child) -> bool:
        """Has it exited? Leaves it unreaped (a zombie), so its pid and group id stay ours."""
        if child.popen.returncode is not None:
            return True
        try:
            return os.waitid(os.P_PID, child.pid,
                             os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None
        except ChildProcessError:
            return True

    @staticmethod
    def _signal_group(child: _Child, sig: int) -> None:
        """Signal the child's process group, only while its leader is unreaped (never reused)."""
        if child.popen.returncode is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(child.pid, sig)

    def _reap(self, child: _Child) -> int:
        """Kill whatever the child left in its group, then reap it; its exit code."""
        self._signal_group(child, signal.SIGKILL)
        try:
            return child.popen.wait(timeout=2.0)
        except subprocess.TimeoutExpired:  # unkillable (D state): do not hang on it
            self.say(f"{child.name} (pid {child.pid}) does not die; leaving it")
            return -signal.SIGKILL

    def _stop_all(self) -> None:
        """SIGTERM every group still running, wait up to `grace`, SIGKILL the rest, reap all."""
        children = list(self._live.values())
        self._live.clear()
        if children:
            self.say("stopping " + ", ".join(c.name for c in children))
        for c in children:
            self._signal_group(c, signal.SIGTERM)
        for c in children:  # a stopped process sees its SIGTERM only once continued
            if self._paused.pop(c.name, None) is not None:
                self._signal_group(c, signal.SIGCONT)
                self.say(f"chaos: resumed {c.name} (pid {c.pid}) so that it can stop")
        self._paused.clear()
        deadline = time.monotonic() + self.grace
        while time.monotonic() < deadline and self._signals < 2:
            if all(self._exited(c) for c in children):
                break
            time.sleep(self.poll)
        for c in children:
            if not self._exited(c):
                self.say(f"{c.name} (pid {c.pid}) ignored SIGTERM; killing it")
            self._reap(c)
        end = time.monotonic() + 1.0
        for t in self._threads:
            t.join(timeout=max(0.0, end - time.monotonic()))

    # -- chaos

    def _resume(self, name: str, why: str) -> None:
        self._paused.pop(name, None)
        child = self._live.get(name)
        if child is not None:
            self._signal_group(child, signal.SIGCONT)
            self.say(f"chaos: resumed {name} (pid {child.pid}) {why}")

    def _play_chaos(self, now: float, pending: dict[str, float], notes: list[str]) -> bool:
        """Fire every cue the world's step has reached, resume pauses that are over. Returns
        True if the world was killed for good (no `restart: on-failure`)."""
        for name, until in list(self._paused.items()):
            if now >= until:
                self._resume(name, "(pause over)")
        with self._lock:
            step = self.world_step
        while self._cues and self._cues[0].step <= step:
            cue = self._cues.pop(0)
            name, ev = cue.service, cue.event
            at = f"at step {cue.step}" + (f" (the world is past step {step})"
                                          if step > cue.step else "")
            child = self._live.get(name)
            if ev.action == "kill":
                self._paused.pop(name, None)
                if child is None:
                    gone = pending.pop(name, None) is not None
                    self.say(f"chaos: kill {name} {at}: it is not running"
                             + ("; its restart is cancelled" if gone else ""))
                else:
                    del self._live[name]
                    status = self._reap(child)  # SIGKILL: a stopped process dies too
                    self.say(f"chaos: killed {name} (pid {child.pid}) {at}"
                             + ("" if status == -signal.SIGKILL else
                                f" (it had exited with {describe_status(status)})"))
                if name != WORLD:
                    self._down[name] = cue.step
                elif self.plan.services[WORLD].restart == "on-failure":
                    pending[WORLD] = now + self.backoff
                    self.say(f"chaos: restarting the world in {self.backoff:.2g} s with "
                             "--resume (restart: on-failure)")
                else:
                    notes.append(f"world killed by chaos at step {cue.step} (restart: no)")
                    self.say("chaos: the world stays down (restart: no); stopping the robots")
                    return True
            elif ev.action == "start":
                self._down.pop(name, None)
                if child is not None or name in pending:
                    self.say(f"chaos: start {name} {at}: it is already "
                             + ("running" if child is not None else "being restarted"))
                else:
                    self._start(name, rejoin=True, why=at)
            else:  # pause
                if child is None:
                    self.say(f"chaos: pause {name} {at}: it is not running")
                    continue
                seconds = float(ev.seconds or 0.0)
                again = name in self._paused
                self._paused[name] = max(self._paused.get(name, 0.0), now + seconds)
                self._signal_group(child, signal.SIGSTOP)
                self.say(f"chaos: paused {name} (pid {child.pid}) for {seconds:g} s {at}"
                         + (" (it was paused already)" if again else ""))
        return False

    def _nap(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while self._stop_signal is None and (left := end - time.monotonic()) > 0:
            time.sleep(min(self.poll, left))

    def _await_world(self) -> bool:
        """Wait until the world says it listens; False if it exited (say, its port is taken)
        or stayed silent for `world_wait` seconds. A stop request ends the wait (True: the
        main loop then stops everything)."""
        end = time.monotonic() + self.world_wait
        child = self._live[WORLD]
        while not self._world_up.is_set():
            if self._stop_signal is not None:
                return True
            if self._exited(child) or time.monotonic() >= end:
                return False
            time.sleep(self.poll)
        return True

    # -- the run

    def run(self) -> Outcome:
        """Start everything, supervise until the mission ends, then stop whatever is left."""
        t0 = time.monotonic()
        plan = self.plan
        plan.out_dir.mkdir(parents=True, exist_ok=True)
        plan.results_path.unlink(missing_ok=True)  # a stale file must not pass for this run's
        dependents = {d for s in plan.services.values() for d in s.depends_on or []}
        failures: dict[str, int] = {}
        notes: list[str] = []  # robots given up on
        pending: dict[str, float] = {}  # service -> when to restart it
        world_status: int | None = None
        ended_at: float | None = None  # when the world exited for good
        idle_since: float | None = None  # when the last robot was lost, before the end
        code, reason = 1, ""
        try:
            for name in plan.services:
                if self._stop_signal is not None:
                    break
                self._start(name, rejoin=False)
                if name == WORLD and self.world_wait is not None:
                    if not self._await_world():
                        code = EXIT_BAD_INPUT
                        reason = (f"the world did not start listening on {plan.endpoint} "
                                  "(its output says why); no robot was started")
                        break
                elif name in dependents:
                    self._nap(self.start_gap)
            while code != EXIT_BAD_INPUT:
                now = time.monotonic()
                if self._stop_signal is not None:
                    sig = signal.Signals(self._stop_signal)
                    code, reason = 128 + sig.value, f"stopped by {sig.name}"
                    break
                if self.timeout is not None and now - t0 >= self.timeout:
                    code, reason = EXIT_TIMEOUT, f"timed out after {self.timeout:g} s"
                    break
                for name, child in list(self._live.items()):
                    if not self._exited(child):
                        continue
                    del self._live[name]
                    self._paused.pop(name, None)
                    status = self._reap(child)
                    self.say(f"{name} (pid {child.pid}) exited with {describe_status(status)}")
                    if ended_at is not None or status == 0:
                        if name == WORLD and ended_at is None:
                            world_status, ended_at = status, now
                        continue
                    failures[name] = n = failures.get(name, 0) + 1
                    if plan.services[name].restart == "on-failure" and n <= self.restart_limit:
                        pending[name] = now + self.backoff * 2 ** (n - 1)
                        self.say(f"restarting {name} in {self.backoff * 2 ** (n - 1):.2g} s "
                                 f"(restart {n} of {self.restart_limit})")
                        continue
                    label = WORLD if name == WORLD else f"robot {name}"
                    if plan.services[name].restart == "on-failure":
                        note = f"{label} failed {n} times"
                    else:
                        note = f"{label} exited with {describe_status(status)} (restart: no)"
                    if name == WORLD:  # no world, no mission: the robots have nothing to do
                        world_status, ended_at = status, now
                        failed = (note if n > 1 else
                                  f"world exited with {describe_status(status)}")
                        self.say(f"{failed} before the mission ended"
                                 + ("; stopping the robots" if self._live else ""))
                    else:
                        self.say(f"giving up on {note}")
                        notes.append(note)
                if ended_at is None and self._play_chaos(now, pending, notes):
                    world_status, ended_at = -signal.SIGKILL, now
                if ended_at is not None:
                    if pending:
                        pending.clear()
                    for name in list(self._paused):  # nothing left to wait for
                        self._resume(name, "early: the mission is over")
                    if not self._live or world_status != 0:
                        break
                    if now - ended_at >= self.linger:
                        self.say(f"mission over; {', '.join(self._live)} still running after "
                                 f"{self.linger:g} s")
                        break
                for name, due in list(pending.items()):
                    if now >= due:
                        del pending[name]
                        self._start(name, rejoin=True)
                if ended_at is None and notes:  # robots lost for good: will the world end?
                    if any(r in self._live or r in pending for r in plan.robots):
                        idle_since = None
                    elif idle_since is None:
                        idle_since = now
                        self.say(f"no robot is running; waiting {self.orphan_wait:g} s for "
                                 "the world to end")
                    elif now - idle_since >= self.orphan_wait:
                        code, reason = 1, "; ".join(
                            ["every robot stopped before the mission ended", *notes])
                        break
                self._nap(self.poll)
        except OSError as e:  # a command that cannot start at all
            code, reason = 1, f"cannot start a service: {e}"
        finally:
            self._stop_all()
        for name, step in self._down.items():
            self.say(f"chaos: {name} stayed down from step {step} on (no start)")
        if self._cues:
            self.say(f"chaos: {len(self._cues)} scripted event(s) never fired (the world got to "
                     f"step {self.world_step})")
        results = read_results(plan.results_path) if ended_at is not None else None
        if ended_at is not None and not reason:
            code, reason = verdict(world_status, results, plan.results_path, notes)
        return Outcome(code, reason, results)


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
    from dataclasses import replace

    from miucb_world.kernel.keys import read_key_file, write_key_file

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
        with tempfile.TemporaryFile(dir=plan.out_dir):
            pass
    except OSError as e:
        print(f"miucb: output directory {plan.out_dir}: cannot create it or files in it "
              f"({e.strerror or e})", file=err)
        return 2
    from miucb_world.kernel.keys import KeyFileError

    try:
        plan = mission_key(plan, key_file, insecure)
    except (KeyFileError, OSError) as e:
        print(f"miucb: {e}", file=err)
        return 2
    launcher = Launcher(plan, out=out, timeout=timeout, **launcher_options)
    launcher.say(f"team {plan.scenario} seed {plan.seed}: world on {plan.endpoint}, "
                 f"output in {plan.out_dir}/, services {', '.join(plan.services)}")
    launcher.say(f"team traffic signed with the mission key {plan.key_file}" if plan.key_file
                 else "INSECURE: team traffic is neither signed nor verified")
    from .running import announce, withdraw

    entry = announce(plan.scenario, plan.endpoint, plan.key_file, plan.out_dir)
    try:
        outcome = supervise(launcher)
    finally:
        withdraw(entry)
    if outcome.results is not None:
        print(format_metrics(outcome.results, plan.grid_nx), file=out, flush=True)
        print(f"results {plan.results_path}, ledger {plan.ledger_path}", file=out, flush=True)
    if outcome.code != 0:
        print(f"miucb: {outcome.reason}", file=err, flush=True)
    return outcome.code


__all__ = [
    "RESTART_LIMIT", "chaos_schedule", "with_port", "Plan", "make_plan", "CommandFor",
    "default_command", "describe_status", "verdict", "read_results", "Outcome", "Launcher",
    "supervise", "run_up", "mission_key",
]
