"""`miucb monitor`: watch a running mission from outside, as a Zenoh client.

The monitor opens a Zenoh session in *client* mode (it listens nowhere, so it never becomes part
of the team's mesh), connects to one endpoint of the mission (by default the world server's,
``tcp/127.0.0.1:7447``), subscribes to a key expression (by default ``miucb/**``, every mission;
``--mission NAME`` narrows it to ``miucb/NAME/**``) and decodes every sample with the protocol's
own schemas (``docs/protocol.md``), choosing the model from the key's last chunks:

==========================  =================
key (under ``miucb/<m>/``)  model
==========================  =================
``world/clock``             ``Clock``
``world/status``            ``Status``
``robot/<id>/plan``         ``PlanMsg``
``robot/<id>/detections``   ``ReadingMsg``
``robot/<id>/confirmations`` ``ConfirmationMsg``
``robot/<id>/state``        ``StateMsg``
==========================  =================

Output: one line per message (receive time, key, a short summary); ``--json`` one JSON object
per line instead (long cell lists shortened to counts unless ``--full``); ``--table`` a live
table of the robots. A sample that does not decode prints a line saying why (never a
traceback). Step queries (``world/step/<robot>``), outbox queries and liveliness tokens are not
publications and are not seen by a subscriber.

The monitor may be started after the mission began (the world repeats its clock every 0.2 s and
every robot publishes its state every step). It stops by itself once the world's clock says
the mission is done (after `AFTER_END` seconds for the robots' last states); ``--duration S``,
Ctrl-C or SIGTERM stop it before that, and the session is closed by a ``with`` block (a Zenoh
session left open at exit hangs the process). As everywhere in this project, the Zenoh
callback only enqueues the raw sample; decoding and printing happen on the main thread. If the
endpoint is not up yet, the monitor keeps trying to connect (every 0.5 s, ``deploy/client.py``)
until it is, or until it is stopped.

Third-party clients
-------------------

Anything that speaks Zenoh can attach the same way: a client session connected to the world's
endpoint (or to any process of the team that listens on a reachable endpoint), subscribed to
``miucb/<mission>/**``. Payloads are msgpack maps (encoding ``application/msgpack``) with the
fields in ``docs/protocol.md``. In plain zenoh-python (``pip install eclipse-zenoh msgpack``)::

    import time, msgpack, zenoh
    cfg = zenoh.Config.from_json5('{mode: "client", connect: {endpoints: ["tcp/127.0.0.1:7447"]}}')
    show = lambda s: print(s.key_expr, msgpack.unpackb(s.payload.to_bytes()))
    with zenoh.open(cfg) as session:  # leaving the block closes the session: no hang at exit
        session.declare_subscriber("miucb/**", show)  # runs on a Zenoh thread
        time.sleep(30)

Shell tools. No ``eclipse-zenoh-tools`` package exists on the package index reachable here, and
the Eclipse project's ``z_sub`` is an example program, not an installable command: it comes as
source with zenoh-python (``examples/z_sub.py -m client -e tcp/127.0.0.1:7447 -k 'miucb/**'``;
not tried here, and it prints payloads as text, which msgpack is not) or with the Rust and C
sources. What does install is the third-party ``zenoh-cli`` (``pip install zenoh-cli``, 0.7.0,
Apache-2.0, a ``zenoh`` command on top of eclipse-zenoh). Its codecs are text, base64 and
JSON, so it shows our msgpack payloads as base64, not decoded; it also lists the liveliness
tokens (which robots are up), which a subscriber cannot see. Both checked here against a
running mission::

    zenoh --mode client --connect tcp/127.0.0.1:7447 subscribe -k 'miucb/**' \
          --decoder base64 --line '{key} {value}'
    zenoh --mode client --connect tcp/127.0.0.1:7447 liveliness get -k 'miucb/**'
"""

from __future__ import annotations

import contextlib
import json
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, TextIO

from miucb_agent.faults import FaultAck
from miucb_agent.protocol import ConfirmationMsg, PlanMsg, ReadingMsg, StateMsg
from miucb_world.kernel.wire import Clock, Message, ProtocolError, Status, decode

from .client import Unreachable, open_client

if TYPE_CHECKING:
    from miucb_world.kernel.zenoh_bus import ZenohBus

WORLD_TOPICS: dict[str, type[Message]] = {"clock": Clock, "status": Status}
ROBOT_TOPICS: dict[str, type[Message]] = {
    "plan": PlanMsg, "detections": ReadingMsg, "confirmations": ConfirmationMsg,
    "state": StateMsg, "fault_ack": FaultAck,
}
MODELS: tuple[type[Message], ...] = (*WORLD_TOPICS.values(), *ROBOT_TOPICS.values())

# Cell lists that can hold thousands of entries: shortened to counts in --json unless --full.
LONG_CELL_FIELDS = ("scout_cells", "scout_y", "task_empty")


# ---- keys and decoding ---------------------------------------------------------------------------

@dataclass(frozen=True)
class KeyInfo:
    """What a key says about its sample: the mission, the topic, the robot, and the model."""

    mission: str | None
    topic: str | None  # "clock", "status", "plan", ... or None for a key we have no schema for
    robot: str | None
    model: type[Message] | None


def classify(key: str) -> KeyInfo:
    """Choose the model from the key's last chunks (`.../world/<topic>`,
    `.../robot/<id>/<topic>`); the mission is what lies between `miucb/` and those."""
    parts = key.split("/")
    if len(parts) >= 4 and parts[0] == "miucb" and parts[-2] == "world" \
            and parts[-1] in WORLD_TOPICS:
        return KeyInfo("/".join(parts[1:-2]), parts[-1], None, WORLD_TOPICS[parts[-1]])
    if len(parts) >= 5 and parts[0] == "miucb" and parts[-3] == "robot" \
            and parts[-1] in ROBOT_TOPICS:
        return KeyInfo("/".join(parts[1:-3]), parts[-1], parts[-2], ROBOT_TOPICS[parts[-1]])
    mission = parts[1] if len(parts) > 2 and parts[0] == "miucb" else None
    return KeyInfo(mission, None, None, None)


@dataclass
class Sample:
    """One received sample, decoded (``msg``) or not (``error`` says why)."""

    t: float  # wall-clock receive time, seconds since the epoch
    key: str
    size: int
    info: KeyInfo
    msg: Message | None = None
    error: str | None = None
    unverified: str | None = None  # with a mission key: why the signature did not verify

    @property
    def kind(self) -> str | None:
        return self.info.model.__name__ if self.info.model else None


def decode_sample(t: float, key: str, payload: bytes | None) -> Sample:
    """Decode one sample with the schema its key calls for. Never raises."""
    info = classify(key)
    size = len(payload) if payload is not None else 0
    s = Sample(t, key, size, info)
    if info.model is None:
        s.error = "no schema for this key"
        return s
    try:
        s.msg = decode(info.model, payload)
        if info.robot is not None and getattr(s.msg, "robot", info.robot) != info.robot:
            s.error = (f"{info.model.__name__}: robot {s.msg.robot!r} "  # type: ignore[attr-defined]
                       f"on the key of {info.robot!r}")
            s.msg = None
    except ProtocolError as e:
        s.error = str(e)
    except Exception as e:  # noqa: BLE001 - a monitor must survive anything on the wire
        s.error = f"{info.model.__name__}: {type(e).__name__}: {e}"
    return s


# ---- one line per message ------------------------------------------------------------------------

def _pose(p) -> str:
    return f"({p[0]:.1f}, {p[1]:.1f})"


def _counts(d: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(d.items()))


# the fault counters a table row shows, short, and only when they are not zero ("inbound" and
# "outbound", the messages the injector looked at, say nothing about faults)
_FAULT_SHORT = {"dropped": "drop", "delayed": "delay", "duplicated": "dup", "reordered": "reord",
                "partitioned": "part", "commands": "cmd", "invalid_commands": "bad cmd"}


def _faults(d: dict[str, int]) -> str:
    shown = [(_FAULT_SHORT.get(k, k), v) for k, v in sorted(d.items())
             if v and k not in ("inbound", "outbound")]
    return " ".join(f"{k} {v}" for k, v in shown) or "-"


def summary(msg: Message) -> str:
    """A short human summary of a decoded message."""
    if isinstance(msg, PlanMsg):
        if not msg.q:
            return f"plan {msg.robot} step {msg.step} round {msg.round}: no sequences"
        best = max(range(len(msg.q)), key=msg.q.__getitem__)
        return (f"plan {msg.robot} step {msg.step} round {msg.round}: {len(msg.sequences)} "
                f"sequences, best q {msg.q[best]:.2f} -> {list(msg.sequences[best])}")
    if isinstance(msg, ReadingMsg):
        cells = len(msg.scout_cells) + len(msg.task_empty) + len(msg.task_hits)
        return (f"detections {msg.robot} seq {msg.seq}: {cells} cells, {sum(msg.scout_y)} hits, "
                f"{len(msg.task_hits)} confirmed")
    if isinstance(msg, ConfirmationMsg):
        return (f"confirmations {msg.robot} step {msg.step}: {len(msg.cells)} target(s) at cells "
                f"{msg.cells}")
    if isinstance(msg, StateMsg):
        extra = ""
        if msg.faults:
            extra += f", faults {_counts(msg.faults)}"
        if msg.rejected:
            extra += f", rejected {_counts(msg.rejected)}"
        if getattr(msg, "wait_timeouts", 0):
            extra += f", waits given up {msg.wait_timeouts}"
        return (f"state {msg.robot} step {msg.step} at {_pose(msg.pose)}: "
                f"{msg.iterations_per_s:.0f} it/s, plan age {msg.plan_age_s:.1f} s, "
                f"in {msg.msgs_in} out {msg.msgs_out}, confirmed {msg.confirmed}{extra}")
    if isinstance(msg, Clock):
        period = f", {msg.period:g} s per step" if msg.clock == "realtime" else ""
        return f"clock step {msg.step} {msg.state} ({msg.clock}{period})"
    if isinstance(msg, Status):
        return (f"status step {msg.step}/{msg.steps}: {msg.confirmed}/{msg.targets} confirmed, "
                f"alive [{', '.join(msg.alive)}], acted [{', '.join(msg.acted)}]")
    if isinstance(msg, FaultAck):
        return f"fault_ack {msg.robot}: applied fault command {msg.op} {msg.id}"
    return type(msg).__name__


def clock_time(t: float) -> str:
    lt = time.localtime(t)
    return time.strftime("%H:%M:%S", lt) + f".{int((t % 1) * 1000):03d}"


def format_line(s: Sample) -> str:
    flag = f" UNVERIFIED ({s.unverified})" if s.unverified else ""
    if s.msg is None:
        kind = f" as {s.kind}" if s.kind else ""
        return (f"{clock_time(s.t)} {s.key} UNDECODABLE{kind} ({s.size} bytes): "
                f"{s.error}{flag}")
    return f"{clock_time(s.t)} {s.key} {summary(s.msg)}{flag}"


def json_fields(msg: Message, full: bool = False) -> dict:
    """The decoded fields; without `full`, the long cell lists become counts
    (`n_scout_cells`, `n_scout_hits`, `n_task_empty`)."""
    d = msg.model_dump(mode="json")
    if not full and isinstance(msg, ReadingMsg):
        d.pop("scout_cells"), d.pop("task_empty")
        y = d.pop("scout_y")
        d["n_scout_cells"] = len(msg.scout_cells)
        d["n_scout_hits"] = sum(y)
        d["n_task_empty"] = len(msg.task_empty)
    return d


def format_json(s: Sample, full: bool = False) -> str:
    out: dict = {"time": round(s.t, 6), "key": s.key, "kind": s.kind, "mission": s.info.mission}
    if s.info.robot is not None:
        out["robot"] = s.info.robot
    if s.msg is None:
        out["error"] = s.error
        out["bytes"] = s.size
    else:
        out["msg"] = json_fields(s.msg, full)
    if s.unverified:
        out["unverified"] = s.unverified
    return json.dumps(out, separators=(",", ":"))


# ---- the live table ------------------------------------------------------------------------------

@dataclass
class RobotRow:
    roles: list[str] = field(default_factory=list)
    state: StateMsg | None = None
    heard: float = 0.0  # monotonic time of the last state


class Table:
    """The robots' latest state and the world's latest status, as a text table."""

    def __init__(self, robots: list[str] | None = None):
        self.robots: dict[str, RobotRow] = {r: RobotRow() for r in robots or []}
        self.missions: set[str] = set()
        self.status: Status | None = None
        self.clock: Clock | None = None
        self.msgs = 0
        self.undecodable = 0

    def add(self, s: Sample) -> None:
        self.msgs += 1
        if s.info.mission:
            self.missions.add(s.info.mission)
        if s.msg is None:
            self.undecodable += 1
            return
        m = s.msg
        if isinstance(m, StateMsg):
            row = self.robots.setdefault(m.robot, RobotRow())
            row.state, row.roles, row.heard = m, list(m.roles), time.monotonic()
        elif isinstance(m, Status):
            self.status = m
            for r in m.alive:
                self.robots.setdefault(r, RobotRow())
        elif isinstance(m, Clock):
            self.clock = m
        elif s.info.robot:
            self.robots.setdefault(s.info.robot, RobotRow())

    def render(self) -> str:
        now = time.monotonic()
        st, ck = self.status, self.clock
        head = f"mission {', '.join(sorted(self.missions)) or '?'}"
        if ck is not None:
            head += f"  clock {ck.state} ({ck.clock})"
        over = ck is not None and ck.state == "done"
        if st is not None:
            head += (f"  step {st.step}/{st.steps}  targets confirmed {st.confirmed}/"
                     f"{st.targets}  " + ("mission over" if over else f"alive {len(st.alive)}"))
        head += f"  msgs {self.msgs} ({self.undecodable} undecodable)"
        # "team conf": the confirmed targets in that robot's belief (the team's, as it knows it)
        cols = ("robot", "roles", "pose", "step", "it/s", "plan age", "in", "out", "faults",
                "team conf", "heard")
        rows = []
        alive = set(st.alive) if st is not None and not over else None
        for rid, row in self.robots.items():
            m = row.state
            name = rid if alive is None or rid in alive else f"{rid} (gone)"
            if m is None:
                rows.append((name, "", "", "", "", "", "", "", "", "", "never"))
                continue
            rows.append((name, "+".join(row.roles), _pose(m.pose), str(m.step),
                         f"{m.iterations_per_s:.0f}", f"{m.plan_age_s:.1f}s", str(m.msgs_in),
                         str(m.msgs_out), _faults(m.faults), str(m.confirmed),
                         f"{now - row.heard:.1f}s ago"))
        widths = [max(len(c), *(len(r[i]) for r in rows)) if rows else len(c)
                  for i, c in enumerate(cols)]
        lines = [head, "  ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True)).rstrip()]
        lines += ["  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip()
                  for r in rows]
        if not rows:
            lines.append("(no robot heard from yet)")
        return "\n".join(lines)


# ---- command-line helpers (used by deploy/cli.py; where to attach: deploy/client.py) ------------

def keyexpr_arg(text: str) -> str:
    """argparse type: a Zenoh key expression, checked by Zenoh itself."""
    import argparse
    import re

    import zenoh

    try:
        return str(zenoh.KeyExpr(text))
    except zenoh.ZError as e:
        reason = re.sub(r" at \S+\.rs:\d+\.?", "", str(e)).strip()
        raise argparse.ArgumentTypeError(reason) from None


# ---- running ---------------------------------------------------------------------------------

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
           log: Callable[[str], None]) -> ZenohBus | None:
    """The watching tools' client session (`deploy/client.py`), saying once that it waits for
    the mission; None if the deadline passed or a signal came first."""
    def waiting(e: Exception) -> None:
        reason = str(e).split(" at /")[0].strip()
        log(f"waiting for the mission at {', '.join(endpoints)} ({reason})")

    try:
        return open_client(endpoints, deadline=deadline, stop=stop.event, waiting=waiting)
    except Unreachable:
        return None


def receive(inbox: queue.Queue[tuple[float, str, bytes, bytes | None]], stop: Stop,
            deadline: float | None, end: MissionEnd, log: Callable[[str], None],
            ) -> Iterator[tuple[float, str, bytes, bytes | None] | None]:
    """What the watching tools' Zenoh callback put in `inbox`, taken on the main thread until
    the deadline, the end of the mission (said) or a signal; None after 0.1 s of nothing (a
    moment to redraw)."""
    while not stop:
        now = time.monotonic()
        if deadline is not None and now >= deadline:
            return
        if end.passed():
            log("the mission is over")
            return
        wait = 0.1 if deadline is None else max(0.0, min(0.1, deadline - now))
        try:
            yield inbox.get(timeout=wait)
        except queue.Empty:
            yield None


AFTER_END = 1.5  # seconds of the robots' last messages still taken after the mission ended


class MissionEnd:
    """Watching tools stop on their own once the world's clock says the mission is done (and
    `AFTER_END` seconds have passed for the robots' last states), not only on --duration or a
    signal."""

    def __init__(self) -> None:
        self.at: float | None = None

    def see(self, msg: object) -> None:
        if self.at is None and isinstance(msg, Clock) and msg.state == "done":
            self.at = time.monotonic()

    def passed(self) -> bool:
        return self.at is not None and time.monotonic() - self.at >= AFTER_END


def run_monitor(keyexpr: str, endpoints: list[str], *, mode: str = "lines", full: bool = False,
                duration: float | None = None, robots: list[str] | None = None,
                out: TextIO | None = None, err: TextIO | None = None,
                verify: Callable[[str, bytes, bytes | None], str | None] | None = None) -> int:
    """Subscribe to `keyexpr` and print what arrives until `duration` passes or a signal.

    `mode`: "lines" (one line per message), "json" (one JSON object per line) or "table".
    `verify(key, payload, attachment)`: with a mission key, None for a genuine signed message,
    else why not; such samples are still decoded and shown, flagged UNVERIFIED.
    Returns the exit status (0; 1 if the session never opened).
    """
    out = out or sys.stdout
    err = err or sys.stderr

    def log(text: str) -> None:
        print(f"miucb monitor: {text}", file=err, flush=True)

    t_start = time.monotonic()
    deadline = None if duration is None else t_start + duration
    inbox: queue.Queue[tuple[float, str, bytes, bytes | None]] = queue.Queue()
    table = Table(robots)
    tty = out.isatty() if hasattr(out, "isatty") else False
    interval = 0.25 if tty else 1.0
    next_draw = 0.0
    n = bad = unverified = 0
    end = MissionEnd()
    with Stop() as stop:
        bus = attach(endpoints, stop, deadline, log)
        if bus is None:
            if stop:
                return 0
            log(f"could not connect to {', '.join(endpoints)} within {duration:g} s")
            return 1
        with bus:
            # the callback only enqueues (Zenoh thread); the attachment only goes to `verify`
            bus.subscribe(keyexpr, lambda k, p, att: inbox.put_nowait(
                (time.time(), k, p, att if verify is not None else None)))
            log(f"subscribed to {keyexpr} as a client of {', '.join(endpoints)}")
            for got in receive(inbox, stop, deadline, end, log):
                if got is not None:
                    t, key, payload, att = got
                    s = decode_sample(t, key, payload)
                    end.see(s.msg)
                    if verify is not None:
                        s.unverified = verify(key, payload, att)
                        unverified += s.unverified is not None
                    n += 1
                    bad += s.msg is None
                    if mode == "table":
                        table.add(s)
                    elif mode == "json":
                        print(format_json(s, full), file=out, flush=True)
                    else:
                        print(format_line(s), file=out, flush=True)
                if mode == "table" and time.monotonic() >= next_draw:
                    text = table.render()
                    print(("\x1b[H\x1b[2J" + text) if tty else text + "\n", file=out,
                          flush=True)
                    next_draw = time.monotonic() + interval
    if mode == "table":
        with contextlib.suppress(Exception):
            print(table.render(), file=out, flush=True)
    checked = f", {unverified} unverified" if verify is not None else ""
    log(f"{n} messages ({bad} undecodable{checked}) in {time.monotonic() - t_start:.1f} s")
    return 0
