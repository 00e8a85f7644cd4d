"""The loop `miucb monitor` and `miucb record` share: attach to a running mission as a Zenoh
client (`deploy/watch/client.py`), take its samples on the main thread, and stop by themselves once
the world says the mission is over, so that a script can run them beside `miucb up` and go on
when they exit. ``--follow`` waits for the next mission instead; ``--duration``, Ctrl-C and
SIGTERM stop them at any time.

The end of a mission: the world's `Clock` says ``done`` (it repeats it a few times before it
exits); the robots' last states still come for `AFTER_END` seconds, then the mission is over.
With the mission's keys, only a clock whose signature verifies counts, so a forged ``done`` cannot
stop a recording. The next mission (``--follow``) begins with the first clock that is not
``done`` after that. A session connected to an endpoint whose world went away reconnects by
itself when a new world listens there; but a mission found through `miucb up`'s announcement
(`deploy/running.py`) may come back on another port, or be announced only after the tool
started, so while it is not attached, and while it waits for the next mission, the loop asks
`relocate` where the mission is announced now (None: nowhere) and moves its session there.

As everywhere in this project, the Zenoh callback only enqueues the raw sample; decoding and
everything else happen on the main thread, and the session is closed by a ``with`` block (a
Zenoh session left open at exit hangs the process).
"""

from __future__ import annotations

import queue
import signal
import threading
import time
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Protocol

from deploy.watch.client import Unreachable, Verify, open_client
from deploy.watch.samples import Raw, Sample, decode_sample
from miucb_world.kernel.wire import Clock, Message, Status

if TYPE_CHECKING:
    from miucb_world.kernel.zenoh_bus import ZenohBus

AFTER_END = 1.5  # seconds of the robots' last messages still taken after the mission ended
RELOCATE_EVERY = 1.0  # seconds between two looks at where a followed mission went


class Stop:
    """SIGINT/SIGTERM set a flag the main loop polls (a second signal exits at once), so the
    loop ends between two messages and the `with` block that closes the session always exits."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self._old: dict[int, object] = {}

    def __enter__(self) -> Stop:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, _frame: object) -> None:
        if self.event.is_set():
            raise SystemExit(128 + signum)
        self.event.set()

    def __exit__(self, *_exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)  # type: ignore[arg-type]

    def __bool__(self) -> bool:
        return self.event.is_set()


def attach(endpoints: list[str], stop: Stop, deadline: float | None,
           log: Callable[[str], None], quiet: bool = False) -> ZenohBus | None:
    """The watching tools' client session (`deploy/watch/client.py`), saying once that it waits for
    the mission (unless `quiet`); None if the deadline passed or a signal came first."""
    def waiting(e: Exception) -> None:
        reason = str(e).split(" at /")[0].strip()
        log(f"waiting for the mission at {', '.join(endpoints)} ({reason})")

    try:
        return open_client(endpoints, deadline=deadline, stop=stop.event,
                           waiting=None if quiet else waiting)
    except Unreachable:
        return None


class MissionEnd:
    """Where the watched mission is: running, over (the world's clock said ``done`` at `at`),
    finished (`AFTER_END` seconds later: the tool stops or, following, waits for the next)."""

    def __init__(self) -> None:
        self.at: float | None = None
        self.finished = False
        self.status: Status | None = None  # the world's last word on progress

    def see(self, msg: Message | None) -> str | None:
        """"over" the first time the world's clock says done; "next" for the first clock of
        another mission once this one finished; else None."""
        if isinstance(msg, Status):
            self.status = msg
        if not isinstance(msg, Clock):
            return None
        if msg.state == "done":
            if self.at is None:
                self.at = time.monotonic()
                return "over"
            return None
        if self.finished:
            self.at, self.finished, self.status = None, False, None
            return "next"
        return None

    def passed(self) -> bool:
        """True once, when `AFTER_END` seconds have passed since the end."""
        if self.at is None or self.finished or time.monotonic() - self.at < AFTER_END:
            return False
        self.finished = True
        return True

    def said(self) -> str:
        """What the tools print at the end: the mission is over, and how it ended."""
        st = self.status
        if st is None:
            return "the mission is over"
        return (f"the mission is over: step {st.step}/{st.steps}, {st.confirmed}/{st.targets} "
                "targets confirmed")


class Watcher(Protocol):
    """What a watching tool does with what the loop takes (on the main thread)."""

    def subscribed(self, keyexpr: str, endpoints: list[str]) -> None:
        """The session is open and subscribed (again, after a move): say so."""

    def sample(self, s: Sample) -> None:
        """One sample, decoded (and, with a key, its signature checked: `s.unverified`)."""

    def idle(self) -> None:
        """0.1 s without a sample (or after each sample): a moment to redraw."""

    def over(self) -> None:
        """The mission is over (`AFTER_END` seconds after the world said so)."""

    def next(self) -> None:
        """Following: the next mission begins (its first clock comes next)."""


def _past(deadline: float | None) -> bool:
    return deadline is not None and time.monotonic() >= deadline


def _receive(inbox: queue.Queue[Raw], stop: Stop, deadline: float | None
             ) -> Iterator[Raw | None]:
    """What the callback put in `inbox`, until the deadline or a signal; None after 0.1 s of
    nothing."""
    while not stop:
        now = time.monotonic()
        if deadline is not None and now >= deadline:
            return
        wait = 0.1 if deadline is None else max(0.0, min(0.1, deadline - now))
        try:
            yield inbox.get(timeout=wait)
        except queue.Empty:
            yield None


def _connect(endpoints: list[str], stop: Stop, deadline: float | None,
             log: Callable[[str], None], relocate: Callable[[], list[str] | None] | None,
             quiet: bool) -> tuple[ZenohBus | None, list[str]]:
    """A session at `endpoints` (and where it is), or None at the deadline or a signal. With
    `relocate`, while it does not open, look every `RELOCATE_EVERY` seconds where the mission
    is announced (a `miucb up --port 0` started after this tool, or whose launcher failed
    first) and try there; no `endpoints` at all: nothing is announced yet (the caller said so)."""
    if relocate is None:
        return attach(endpoints, stop, deadline, log, quiet=quiet), endpoints
    bus = None
    while bus is None and not stop and not _past(deadline):
        short = time.monotonic() + RELOCATE_EVERY
        if deadline is not None:
            short = min(short, deadline)
        if endpoints:
            bus = attach(endpoints, stop, short, log, quiet=quiet)
        else:
            stop.event.wait(max(0.0, short - time.monotonic()))
        quiet = True  # "waiting for the mission at ..." is said once
        there = relocate() if bus is None else None
        if there and there != endpoints:
            log(f"the mission is announced at {', '.join(there)}: attaching there")
            endpoints = there
    return bus, endpoints


def _decoded(got: Raw, verify: Verify | None) -> Sample:
    """A raw sample decoded, and its signature checked with a key."""
    s = decode_sample(*got[:3])
    if verify is not None:
        s.unverified = verify(got[1], got[2], got[3])
    return s


def watch(keyexpr: str, endpoints: list[str], watcher: Watcher, *,
          duration: float | None = None, follow: bool = False, verify: Verify | None = None,
          relocate: Callable[[], list[str] | None] | None = None,
          log: Callable[[str], None]) -> int:
    """Subscribe to `keyexpr` at `endpoints` and hand every sample to `watcher` until the
    mission is over (unless `follow`), `duration` passes or a signal; returns the exit status
    (0; 1 if no session opened within `duration`). No `endpoints` (only with `relocate`): wait
    until `relocate` finds where the mission is announced."""
    deadline = None if duration is None else time.monotonic() + duration
    inbox: queue.Queue[Raw] = queue.Queue()
    end = MissionEnd()
    moved = False
    with Stop() as stop:
        while True:
            bus, endpoints = _connect(endpoints, stop, deadline, log, relocate, quiet=moved)
            if bus is None:
                if stop or moved:
                    return 0
                log(f"could not connect to {', '.join(endpoints) or 'the mission'} within "
                    f"{duration:g} s")
                return 1
            moved, next_look = False, time.monotonic() + RELOCATE_EVERY
            with bus:
                # the callback only enqueues (Zenoh thread); the attachment only goes to verify
                bus.subscribe(keyexpr, lambda k, p, att: inbox.put_nowait(
                    (time.time(), k, p, att if verify is not None else None)))
                watcher.subscribed(keyexpr, endpoints)
                for got in _receive(inbox, stop, deadline):
                    if got is not None:
                        s = _decoded(got, verify)
                        if end.see(s.msg if s.unverified is None else None) == "next":
                            log("the next mission begins")
                            watcher.next()
                        watcher.sample(s)
                    watcher.idle()
                    if end.passed():
                        log(end.said())
                        watcher.over()
                        if not follow:
                            break
                        log("waiting for the next mission (--follow; Ctrl-C stops)")
                    if (follow and end.finished and relocate is not None
                            and time.monotonic() >= next_look):
                        next_look = time.monotonic() + RELOCATE_EVERY
                        there = relocate()
                        if there and there != endpoints:
                            log(f"the mission is announced at {', '.join(there)}: moving there")
                            endpoints, moved = there, True
                            break
            if not moved:
                break
            while not inbox.empty():  # the old session's leftovers: from the finished mission
                inbox.get_nowait()
    while not inbox.empty():  # what was received before the session closed is taken too
        watcher.sample(_decoded(inbox.get_nowait(), verify))
    return 0


__all__ = ["AFTER_END", "MissionEnd", "Stop", "Verify", "Watcher", "attach", "watch"]
