"""`miucb monitor`: watch a running mission from outside, as a Zenoh client.

The monitor opens a Zenoh session in *client* mode (it listens nowhere, so it never becomes part
of the team's mesh), connects to one endpoint of the mission (by default the world server's,
``tcp/127.0.0.1:7447``, or with ``zenoh.topology: routed`` the first router's, which listens
there), subscribes to a key expression (by default ``miucb/**``, every mission;
``--mission NAME`` narrows it to ``miucb/NAME/**``) and decodes every sample with the protocol's
own schemas (``docs/protocol.md``), choosing the model from the key's last chunks
(``deploy/watch/samples.py`` has the table).

Output: one line per message (receive time, key, a short summary); ``--json`` one JSON object
per line instead (long cell lists shortened to counts unless ``--full``); ``--table`` a live
table of the robots. A sample that does not decode prints a line saying why (never a
traceback). Step queries (``world/step/<robot>``), outbox queries and liveliness tokens are not
publications and are not seen by a subscriber.

The monitor may be started after the mission began (the world repeats its clock, every 0.2 s
while the team gathers and every 1 s while a lockstep mission runs, and every robot publishes
its state every step). It stops by itself once the world's clock says
the mission is done, saying so (``--follow``: it waits for the next mission instead);
``--duration S``, Ctrl-C or SIGTERM stop it before that (the loop, shared with `miucb record`,
is ``deploy/watch/loop.py``). If the endpoint is not up yet, the monitor keeps trying to connect
(every 0.5 s, ``deploy/watch/client.py``) until it is, or until it is stopped.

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
Apache-2.0, a ``zenoh`` command on top of eclipse-zenoh; a dev dependency here). Its own codecs
are text, base64 and JSON; this package adds a ``miucb`` decoder to it
(``deploy/watch/zenoh_cli_decoder.py``), which prints each message as the JSON object of ``--json``.
It also lists the liveliness tokens (which robots are up), which a subscriber cannot see::

    zenoh --mode client --connect tcp/127.0.0.1:7447 subscribe -k 'miucb/**' --decoder miucb
    zenoh --mode client --connect tcp/127.0.0.1:7447 liveliness get -k 'miucb/**'
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TextIO

from deploy.watch.loop import Verify, watch
from deploy.watch.samples import MODELS, KeyInfo, Sample, classify, decode_sample
from miucb_agent.fault_rules import FaultAck, FaultCommand
from miucb_agent.protocol import ConfirmationMsg, PlanMsg, ReadingMsg, StateMsg
from miucb_world.kernel.places import cell_place, metres
from miucb_world.kernel.wire import Clock, Message, Status

# Cell lists that can hold thousands of entries: shortened to counts in --json unless --full.
LONG_CELL_FIELDS = ("scout_cells", "scout_y", "task_empty")

WIDTH = 120  # columns the live table fits in (a normal terminal): nothing wraps


# ---- one line per message ------------------------------------------------------------------------

def _pose(p) -> str:
    """A pose in the table's "pose (m)" column: the numbers without the unit."""
    return f"({p[0]:.1f}, {p[1]:.1f})"


Grid = tuple[int, float]  # the map's width in cells and its cell size (m), when a team file says


def _cells(cells: list[int], grid: Grid | None) -> str:
    """Target cells where they are (`(1.0, 21.0) m [cell (0, 10)]`), or as flat indices
    without the map."""
    if grid is None:
        return f"cells {cells}"
    return ", ".join(cell_place(c, *grid) for c in cells)


def _counts(d: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(d.items()))


# the fault counters a table row shows, short, most telling first, and only when they are not
# zero ("inbound" and "outbound", the messages the injector looked at, say nothing about faults)
_FAULT_SHORT = {"dropped": "drop", "partitioned": "part", "out_of_range": "range",
                "delayed": "delay", "duplicated": "dup", "reordered": "reord",
                "commands": "cmd", "invalid_commands": "bad cmd"}


def _num(n: float) -> str:
    """A count in at most 5 characters: 912, 9120, 91k, 1.2M."""
    if n < 10_000:
        return f"{n:.0f}"
    return f"{n / 1e3:.0f}k" if n < 999_500 else f"{n / 1e6:.1f}M"


def _faults(d: dict[str, int], rejected: dict[str, int] | None = None) -> str:
    """A robot's trouble in a few words: the faults that happened to it, then the messages it
    rejected (`rej N`), or "-"."""
    order = list(_FAULT_SHORT)
    shown = [(_FAULT_SHORT.get(k, k), v) for k, v in
             sorted(d.items(), key=lambda kv: (order.index(kv[0]) if kv[0] in order
                                               else len(order), kv[0]))
             if v and k not in ("inbound", "outbound")]
    n_rejected = sum((rejected or {}).values())
    if n_rejected:
        shown.append(("rej", n_rejected))
    return " ".join(f"{k} {_num(v)}" for k, v in shown) or "-"


def _command(cmd: FaultCommand) -> str:
    """A fault command in a few words: what it does, to whom."""
    who = ", ".join(cmd.robots) if cmd.robots is not None else "every robot"
    if cmd.op == "clear":
        return f"clear at {who}"
    rules = "; ".join(" ".join(f"{k} {v}" for k, v in r.model_dump(exclude_defaults=True).items())
                      or "no faults" for r in cmd.rules) or "no rules"
    return f"set {rules} at {who}"


def summary(msg: Message, grid: Grid | None = None) -> str:
    """A short human summary of a decoded message (`grid`: to write cells as places)."""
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
        return (f"confirmations {msg.robot} step {msg.step}: {len(msg.cells)} target(s) at "
                f"{_cells(list(msg.cells), grid)}")
    if isinstance(msg, StateMsg):
        extra = ""
        if msg.faults:
            extra += f", faults {_counts(msg.faults)}"
        if msg.rejected:
            extra += f", rejected {_counts(msg.rejected)}"
        if msg.wait_timeouts:
            extra += f", waits given up {msg.wait_timeouts}"
        return (f"state {msg.robot} step {msg.step} at {metres(msg.pose)}: "
                f"{msg.iterations_per_s:.0f} it/s, plan age {msg.plan_age_s:.1f} s, "
                f"in {msg.msgs_in} out {msg.msgs_out}, confirmed {msg.credited} itself "
                f"({msg.confirmed} in its belief){extra}")
    if isinstance(msg, Clock):
        period = f", {msg.period:g} s per step" if msg.clock == "realtime" else ""
        return f"clock step {msg.step} {msg.state} ({msg.clock}{period})"
    if isinstance(msg, Status):
        return (f"status step {msg.step}/{msg.steps}: {msg.confirmed}/{msg.targets} confirmed, "
                f"alive [{', '.join(msg.alive)}], acted [{', '.join(msg.acted)}]")
    if isinstance(msg, FaultAck):
        if not msg.applied:
            return f"fault_ack {msg.robot}: refused fault command {msg.op} {msg.id}: {msg.reason}"
        return f"fault_ack {msg.robot}: applied fault command {msg.op} {msg.id}"
    if isinstance(msg, FaultCommand):
        return f"fault command {msg.id or '(no id)'}: {_command(msg)}"
    return type(msg).__name__


def clock_time(t: float) -> str:
    lt = time.localtime(t)
    return time.strftime("%H:%M:%S", lt) + f".{int((t % 1) * 1000):03d}"


def format_line(s: Sample, grid: Grid | None = None) -> str:
    flag = f" UNVERIFIED ({s.unverified})" if s.unverified else ""
    if s.msg is None:
        kind = f" as {s.kind}" if s.kind else ""
        return (f"{clock_time(s.t)} {s.key} UNDECODABLE{kind} ({s.size} bytes): "
                f"{s.error}{flag}")
    return f"{clock_time(s.t)} {s.key} {summary(s.msg, grid)}{flag}"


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
    credited: set[int] = field(default_factory=set)  # cells of its ConfirmationMsgs heard


COLUMNS = ("robot", "roles", "state", "pose (m)", "step", "it/s", "plan age", "in", "out", "faults",
           "confirmed", "heard")  # heard: seconds since its last state
# when the rows are too wide: the columns that give way first, down to how many characters
_SHRINK = (("faults", 12), ("robot", 10), ("roles", 5), ("pose (m)", 8))


def _cut(text: str, width: int, middle: bool = False) -> str:
    """`text` in `width` characters, "…" for what is left out: its end, or (`middle`, for
    robot ids like scout-and-task-07) its middle, so that ids stay apart."""
    if len(text) <= width:
        return text
    if middle and width >= 5:
        tail = (width - 1) // 2
        return text[:width - 1 - tail] + "…" + text[len(text) - tail:]
    return text[:max(0, width - 1)] + "…"


def fit(cols: tuple[str, ...], rows: list[tuple[str, ...]], width: int) -> list[str]:
    """Header and rows as aligned lines of at most `width` characters: the columns of `_SHRINK`
    give way first (their cells cut with "…"), then every line is cut."""
    widths = [max(len(c), *(len(r[i]) for r in rows)) if rows else len(c)
              for i, c in enumerate(cols)]
    for name, least in _SHRINK:
        excess = sum(widths) + 2 * (len(cols) - 1) - width
        if excess <= 0:
            break
        i = cols.index(name)
        widths[i] = min(widths[i], max(least, widths[i] - excess))
    out = []
    for r in (cols, *rows):
        line = "  ".join(_cut(v, w, middle=c == "robot").ljust(w)
                         for v, w, c in zip(r, widths, cols, strict=True)).rstrip()
        out.append(_cut(line, width))
    return out


class Table:
    """The robots' latest state and the world's latest status, as a text table that fits
    `width` columns: one row per robot with its own confirmations (not the team's) and whether
    it is up, left, or done with the mission."""

    def __init__(self, robots: list[str] | None = None, width: int = WIDTH):
        self.robots: dict[str, RobotRow] = {r: RobotRow() for r in robots or []}
        self.width = width
        self.missions: set[str] = set()
        self.status: Status | None = None
        self.clock: Clock | None = None
        self.seen: set[str] = set()  # robots heard from or listed alive by the world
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
            self.seen.add(m.robot)
        elif isinstance(m, ConfirmationMsg):
            self.robots.setdefault(m.robot, RobotRow()).credited.update(m.cells)
        elif isinstance(m, Status):
            self.status = m
            for r in m.alive:
                self.robots.setdefault(r, RobotRow())
            self.seen.update(m.alive)
        elif isinstance(m, Clock):
            self.clock = m
        elif s.info.robot:
            self.robots.setdefault(s.info.robot, RobotRow())

    @property
    def over(self) -> bool:
        return self.clock is not None and self.clock.state == "done"

    def state_of(self, rid: str) -> str:
        """"up" (the world lists it alive), "left" (it was there and is not any more), "done"
        (alive when the mission ended), "-" (never seen)."""
        alive = set(self.status.alive) if self.status is not None else None
        if alive is None:
            return "up" if rid in self.seen else "-"
        if rid in alive:
            return "done" if self.over else "up"
        return "left" if rid in self.seen else "-"

    def head(self) -> str:
        """The mission's line: its progress first; the clock and message counts only if they
        fit; the mission name cut if even that does not."""
        st, ck = self.status, self.clock
        parts = []
        if st is not None:
            up = sum(self.state_of(r) == "up" for r in self.robots)
            left = sum(self.state_of(r) == "left" for r in self.robots)
            parts += [f"step {st.step}/{st.steps}", f"targets confirmed {st.confirmed}/"
                      f"{st.targets}", "mission over" if self.over else f"alive {up}"]
            if left:
                parts.append(f"left {left}")
        extra = [f"msgs {self.msgs} ({self.undecodable} undecodable)"]
        if ck is not None and not self.over:
            extra.insert(0, f"clock {ck.state} ({ck.clock})")
        tail = "  ".join(parts)
        name = f"mission {', '.join(sorted(self.missions)) or '?'}"
        for more in extra:
            if len(name) + len(tail) + len(more) + 4 <= self.width:
                tail = f"{tail}  {more}" if tail else more
        room = self.width - len(tail) - 2
        return f"{_cut(name, max(room, 12))}  {tail}" if tail else _cut(name, self.width)

    def render(self) -> str:
        now = time.monotonic()
        rows = []
        for rid, row in self.robots.items():
            m = row.state
            if m is None:
                rows.append((rid, "", self.state_of(rid), "", "", "", "", "", "", "",
                             str(len(row.credited)) if row.credited else "", "never"))
                continue
            rows.append((rid, "+".join(row.roles), self.state_of(rid), _pose(m.pose),
                         str(m.step), _num(m.iterations_per_s), f"{m.plan_age_s:.1f}s",
                         _num(m.msgs_in), _num(m.msgs_out), _faults(m.faults, m.rejected),
                         str(max(m.credited, len(row.credited))), f"{now - row.heard:.1f}s"))
        lines = [_cut(self.head(), self.width), *fit(COLUMNS, rows, self.width)]
        if not rows:
            lines.append("(no robot heard from yet)")
        return "\n".join(lines)


# ---- command-line helpers (used by deploy/cli.py; where to attach: deploy/watch/client.py) ---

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

class _Show:
    """The monitor's side of the watching loop (`deploy/watch/loop.py`): print, or draw the
    table."""

    def __init__(self, mode: str, full: bool, robots: list[str] | None, out: TextIO,
                 log: Callable[[str], None], grid: Grid | None = None):
        self.mode, self.full, self.robots, self.out, self.log = mode, full, robots, out, log
        self.grid = grid
        self.table = Table(robots)
        tty = out.isatty() if hasattr(out, "isatty") else False
        self.tty = tty
        self.interval = 0.25 if tty else 1.0
        self.next_draw = 0.0
        self.n = self.bad = self.unverified = 0

    def subscribed(self, keyexpr: str, endpoints: list[str]) -> None:
        self.log(f"subscribed to {keyexpr} as a client of {', '.join(endpoints)}")

    def sample(self, s: Sample) -> None:
        self.n += 1
        self.bad += s.msg is None
        self.unverified += s.unverified is not None
        if self.mode == "table":
            self.table.add(s)
        elif self.mode == "json":
            print(format_json(s, self.full), file=self.out, flush=True)
        else:
            print(format_line(s, self.grid), file=self.out, flush=True)

    def idle(self) -> None:
        if self.mode == "table" and time.monotonic() >= self.next_draw:
            self.draw()
            self.next_draw = time.monotonic() + self.interval

    def draw(self) -> None:
        text = self.table.render()
        print(("\x1b[H\x1b[2J" + text) if self.tty else text + "\n", file=self.out, flush=True)

    def over(self) -> None:
        if self.mode == "table":
            self.draw()

    def next(self) -> None:
        self.table = Table(self.robots)


def run_monitor(keyexpr: str, endpoints: list[str], *, mode: str = "lines", full: bool = False,
                duration: float | None = None, robots: list[str] | None = None,
                out: TextIO | None = None, err: TextIO | None = None,
                verify: Verify | None = None, follow: bool = False,
                relocate: Callable[[], list[str] | None] | None = None,
                grid: Grid | None = None) -> int:
    """Subscribe to `keyexpr` and print what arrives until the mission is over (with `follow`:
    until `duration` passes or a signal).

    `mode`: "lines" (one line per message), "json" (one JSON object per line) or "table".
    `verify(key, payload, attachment)`: with the mission's keys, None for a genuine signed message,
    else why not; such samples are still decoded and shown, flagged UNVERIFIED.
    `grid` (the team file's map: width in cells, cell size): lines write target cells as places.
    Returns the exit status (0; 1 if the session never opened).
    """
    out = out or sys.stdout
    err = err or sys.stderr

    def log(text: str) -> None:
        print(f"miucb monitor: {text}", file=err, flush=True)

    t_start = time.monotonic()
    show = _Show(mode, full, robots, out, log, grid)
    code = watch(keyexpr, endpoints, show, duration=duration, follow=follow,
                 verify=verify, relocate=relocate, log=log)
    if code != 0:
        return code
    if mode == "table":
        show.draw()
    checked = f", {show.unverified} unverified" if verify is not None else ""
    log(f"{show.n} messages ({show.bad} undecodable{checked}) in "
        f"{time.monotonic() - t_start:.1f} s")
    return 0


__all__ = ["LONG_CELL_FIELDS", "MODELS", "WIDTH", "KeyInfo", "Sample", "Table", "classify",
           "decode_sample", "fit", "format_json", "format_line", "json_fields", "keyexpr_arg",
           "run_monitor", "summary"]
