"""`miucb up`'s imperative shell: `Launcher` carries out a plan (`deploy/launch/plan.py`).

It starts every service with `subprocess.Popen` in its own session (so a terminal's Ctrl-C
reaches only the launcher, which decides what the children get), prefixes their output, restarts
failed robots, plays each service's scripted chaos (kill, start again, pause) at the steps the
world reports, and on the end of the mission, a signal or a timeout stops every process group it
started: SIGTERM (and SIGCONT for a paused one), then SIGKILL for stragglers, then reaps them.
With `zenoh.topology: routed` the routers are services too, started first and restarted on
failure; they serve until the launcher stops them. The launcher never opens a Zenoh session, so
it can never fork one: it follows the mission in
the events file the world appends to (`--events DIR/events.jsonl`, miucb_world/progress.py),
read on each turn of its loop.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import IO

from deploy.launch.plan import (
    CommandFor,
    Plan,
    chaos_schedule,
    child_keys,
    default_command,
    describe_status,
    read_results,
    verdict,
)
from deploy.teamfile import WORLD
from miucb_agent.reconcile import SETTLE
from miucb_world.kernel.keys import (
    ENV_AUTHORITY,
    ENV_ID_KEY,
    ENV_LINK_KEY,
    ENV_ROSTER,
    OLD_ENV,
)
from miucb_world.progress import ProgressTail
from miucb_world.supervisor import SUPERVISOR_ENV

RESTART_LIMIT = 3
EXIT_TIMEOUT = 124
EXIT_BAD_INPUT = 2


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


class Launcher:
    """Starts a plan's services, supervises them, and always stops every process it started.

    `command_for(plan, service, rejoin)` builds each command line; tests inject dummy children.

    The world's progress comes from its events file (`plan.events_path`, miucb_world/progress),
    read on each turn of the loop. Chaos (each service's `chaos` list) is played at the steps it
    reports. A service killed by chaos is not a failure: it does not count towards the exit
    status nor `restart_limit`, and `restart: on-failure` does not restart it; a robot comes back
    only by its scripted `start` (with --rejoin), the world (which has no `start`: no step ends
    without it) by `restart: on-failure` after `backoff`, with --resume. A paused service is
    resumed when its time is up, when the world ends, and when the launcher stops.
    """

    def __init__(self, plan: Plan, *, command_for: CommandFor = default_command,
                 out: IO[str] | None = None, restart_limit: int = RESTART_LIMIT,
                 backoff: float = 0.5, linger: float = SETTLE + 1.0, grace: float = 3.0,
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
        self.started: list[tuple[str, int, list[str]]] = []  # (service, pid, argv), every start
        self._live: dict[str, _Child] = {}
        self._threads: list[threading.Thread] = []
        self._lock = threading.Lock()  # the output: the log pumps write from their threads
        self._width = max(len(n) for n in plan.services)
        self._stop_signal: int | None = None
        self._signals = 0
        self._progress = ProgressTail(plan.events_path)
        self._world_up = False  # the world said it listens
        self.world_step = 0  # the last step the world reported done
        self._cues = chaos_schedule(plan.services)  # still to fire, in order
        self._down: dict[str, int] = {}  # robot -> the step chaos killed it at, until started
        self._paused: dict[str, float] = {}  # service -> when to resume it (monotonic)
        self._pending: dict[str, float] = {}  # service -> when to restart it
        self._failures: dict[str, int] = {}
        self._notes: list[str] = []  # robots given up on, the world killed for good
        self._t0 = 0.0
        self._ended_at: float | None = None  # when the world exited for good
        self._world_status: int | None = None
        self._idle_since: float | None = None  # when the last robot was lost, before the end
        self._end: tuple[int, str] | None = None  # (code, reason) of a run cut short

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
                self._emit(prefix + raw.decode(errors="replace").rstrip("\r\n") + "\n")
        with contextlib.suppress(OSError):
            stream.close()


    # -- processes

    def _start(self, name: str, rejoin: bool, why: str = "") -> None:
        argv = self.command_for(self.plan, name, rejoin)
        env = {**os.environ, "PYTHONUNBUFFERED": "1", SUPERVISOR_ENV: str(os.getpid())}
        for k in (*OLD_ENV, ENV_ID_KEY, ENV_ROSTER, ENV_AUTHORITY, ENV_LINK_KEY):
            env.pop(k, None)  # never the old single key, nor keys inherited from our caller
        for k in [k for k in env if k.startswith("MIUCB_TLS_")]:
            del env[k]  # only its own certificate, below (not the launcher's)
        if self.plan.keys_dir is not None:  # its own key's path, in the environment, never argv
            env.update(child_keys(self.plan, name))
        env.update(self.plan.tls_env(name))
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

    def _on_cues_due(self, now: float) -> None:
        """Resume the pauses that are over, fire every cue the world's step has reached (until
        a kill ends the mission)."""
        for name, until in list(self._paused.items()):
            if now >= until:
                self._resume(name, "(pause over)")
        step = self.world_step
        while self._cues and self._cues[0].step <= step and self._ended_at is None:
            cue = self._cues.pop(0)
            at = f"at step {cue.step}" + (f" (the world is past step {step})"
                                          if step > cue.step else "")
            if cue.event.action == "kill":
                self._chaos_kill(cue.service, cue.step, at, now)
            elif cue.event.action == "start":
                self._chaos_start(cue.service, at)
            else:
                self._chaos_pause(cue.service, float(cue.event.seconds or 0.0), at, now)

    def _chaos_kill(self, name: str, step: int, at: str, now: float) -> None:
        """SIGKILL (a stopped process dies too); the world comes back only by `restart:
        on-failure`, else the mission is over."""
        self._paused.pop(name, None)
        child = self._live.pop(name, None)
        if child is None:
            gone = self._pending.pop(name, None) is not None
            self.say(f"chaos: kill {name} {at}: it is not running"
                     + ("; its restart is cancelled" if gone else ""))
        else:
            status = self._reap(child)
            self.say(f"chaos: killed {name} (pid {child.pid}) {at}"
                     + ("" if status == -signal.SIGKILL else
                        f" (it had exited with {describe_status(status)})"))
        if name != WORLD:
            self._down[name] = step
        elif self.plan.services[WORLD].restart == "on-failure":
            self._pending[WORLD] = now + self.backoff
            self.say(f"chaos: restarting the world in {self.backoff:.2g} s with --resume "
                     "(restart: on-failure)")
        else:
            self._notes.append(f"world killed by chaos at step {step} (restart: no)")
            self.say("chaos: the world stays down (restart: no); stopping the robots")
            self._world_status, self._ended_at = -signal.SIGKILL, now

    def _chaos_start(self, name: str, at: str) -> None:
        self._down.pop(name, None)
        if name in self._live or name in self._pending:
            self.say(f"chaos: start {name} {at}: it is already "
                     + ("running" if name in self._live else "being restarted"))
        else:
            self._start(name, rejoin=True, why=at)

    def _chaos_pause(self, name: str, seconds: float, at: str, now: float) -> None:
        child = self._live.get(name)
        if child is None:
            self.say(f"chaos: pause {name} {at}: it is not running")
            return
        again = name in self._paused
        self._paused[name] = max(self._paused.get(name, 0.0), now + seconds)
        self._signal_group(child, signal.SIGSTOP)
        self.say(f"chaos: paused {name} (pid {child.pid}) for {seconds:g} s {at}"
                 + (" (it was paused already)" if again else ""))

    # -- the run

    def run(self) -> Outcome:
        """Start everything, supervise until the mission ends, then stop whatever is left."""
        self._t0 = time.monotonic()
        self.plan.out_dir.mkdir(parents=True, exist_ok=True)
        for stale in (self.plan.results_path, self.plan.events_path):  # not this run's
            stale.unlink(missing_ok=True)
        try:
            if not self._start_services():
                while not self._turn(time.monotonic()):
                    self._nap(self.poll)
        except OSError as e:  # a command that cannot start at all
            self._end = (1, f"cannot start a service: {e}")
        finally:
            self._stop_all()
        return self._outcome()

    def _turn(self, now: float) -> bool:
        """One turn of the loop: every handler, in this order; True once the run is over."""
        self._on_events()
        if self._on_stop_requested(now):
            return True
        for name, child in list(self._live.items()):
            if self._exited(child):
                self._on_exit(name, child, now)
        if self._ended_at is None:
            self._on_cues_due(now)
        if self._ended_at is not None and self._on_mission_over(now):
            return True
        self._on_restarts_due(now)
        return self._on_orphaned(now)

    def _start_services(self) -> bool:
        """Start every service in order, the robots once the world listens; True if it never
        did (bad input: its port is taken, say)."""
        dependents = {d for s in self.plan.services.values() for d in s.depends_on or []}
        for name in self.plan.services:
            if self._stop_signal is not None:
                break
            self._start(name, rejoin=False)
            if name == WORLD and self.world_wait is not None:
                if not self._await_world():
                    self._end = (EXIT_BAD_INPUT, f"the world did not start listening on "
                                 f"{self.plan.endpoint} (its output says why); no robot was "
                                 "started")
                    return True
            elif name in dependents:
                self._nap(self.start_gap)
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
        while True:
            self._on_events()
            if self._world_up or self._stop_signal is not None:
                return True
            if self._exited(child) or time.monotonic() >= end:
                return False
            time.sleep(self.poll)

    def _on_events(self) -> None:
        """Take in what the world's events file says since the last look: it listens (`up`),
        how many steps are done (which only ever grows)."""
        for event in self._progress.read():
            self._world_up = self._world_up or event.event == "up"
            self.world_step = max(self.world_step, event.done)

    def _on_stop_requested(self, now: float) -> bool:
        """A signal or the timeout ends the run: True then."""
        if self._stop_signal is not None:
            sig = signal.Signals(self._stop_signal)
            self._end = (128 + sig.value, f"stopped by {sig.name}")
        elif self.timeout is not None and now - self._t0 >= self.timeout:
            self._end = (EXIT_TIMEOUT, f"timed out after {self.timeout:g} s")
        return self._end is not None

    def _on_exit(self, name: str, child: _Child, now: float) -> None:
        """A child exited: the world's end, any exit after it or with status 0 is no failure."""
        del self._live[name]
        self._paused.pop(name, None)
        status = self._reap(child)
        self.say(f"{name} (pid {child.pid}) exited with {describe_status(status)}")
        if self._ended_at is not None:
            return
        if status != 0:
            self._on_failure(name, status, now)
        elif name == WORLD:
            self._world_status, self._ended_at = status, now

    def _on_failure(self, name: str, status: int, now: float) -> None:
        """Restart a failed service (`restart: on-failure`, with backoff) or give up on it; no
        world, no mission: the robots then have nothing to do."""
        self._failures[name] = n = self._failures.get(name, 0) + 1
        on_failure = self.plan.services[name].restart == "on-failure"
        if on_failure and n <= self.restart_limit:
            delay = self.backoff * 2 ** (n - 1)
            self._pending[name] = now + delay
            self.say(f"restarting {name} in {delay:.2g} s (restart {n} of {self.restart_limit})")
            return
        label = name if name == WORLD or name in (self.plan.routers or {}) else f"robot {name}"
        note = (f"{label} failed {n} times" if on_failure else
                f"{label} exited with {describe_status(status)} (restart: no)")
        if name != WORLD:
            self.say(f"giving up on {note}")
            self._notes.append(note)
            return
        self._world_status, self._ended_at = status, now
        failed = note if n > 1 else f"world exited with {describe_status(status)}"
        self.say(f"{failed} before the mission ended"
                 + ("; stopping the robots" if self._live else ""))

    def _on_mission_over(self, now: float) -> bool:
        """The world has ended: no more restarts or pauses; the run is over once everyone left
        (at once if the world failed), or after `linger` seconds."""
        self._pending.clear()
        for name in list(self._paused):  # nothing left to wait for
            self._resume(name, "early: the mission is over")
        routers = self.plan.routers or {}  # they serve until stopped: never wait for them
        if not [n for n in self._live if n not in routers] or self._world_status != 0:
            return True
        if now - self._ended_at >= self.linger:
            self.say(f"mission over; {', '.join(self._live)} still running after "
                     f"{self.linger:g} s")
            return True
        return False

    def _on_restarts_due(self, now: float) -> None:
        for name, due in list(self._pending.items()):
            if now >= due:
                del self._pending[name]
                self._start(name, rejoin=True)

    def _on_orphaned(self, now: float) -> bool:
        """Robots lost for good, none left: give the world `orphan_wait` seconds to end the
        mission, then end the run (True)."""
        if self._ended_at is not None or not self._notes:
            return False
        if any(r in self._live or r in self._pending for r in self.plan.robots):
            self._idle_since = None
        elif self._idle_since is None:
            self._idle_since = now
            self.say(f"no robot is running; waiting {self.orphan_wait:g} s for the world to end")
        elif now - self._idle_since >= self.orphan_wait:
            self._end = (1, "; ".join(["every robot stopped before the mission ended",
                                       *self._notes]))
            return True
        return False

    def _outcome(self) -> Outcome:
        """Say what chaos did not happen; the verdict, unless the run was cut short."""
        self._on_events()  # the last lines a world wrote before it exited
        for name, step in self._down.items():
            self.say(f"chaos: {name} stayed down from step {step} on (no start)")
        if self._cues:
            self.say(f"chaos: {len(self._cues)} scripted event(s) never fired (the world got to "
                     f"step {self.world_step})")
        ended = self._ended_at is not None
        results = read_results(self.plan.results_path) if ended else None
        code, reason = self._end or (1, "")
        if ended and not reason:
            code, reason = verdict(self._world_status, results, self.plan.results_path,
                                   self._notes)
        return Outcome(code, reason, results)


__all__ = ["RESTART_LIMIT", "Launcher", "Outcome"]
