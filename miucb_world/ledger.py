"""The mission ledger: an SQLite file with every step, action, reply summary and confirmation,
written as the mission goes, so a mission can be audited (and, later, resumed) from it. With them
the mechanism metrics (docs/results.md): each step's plan terms, each confirmation's cue and
delegation, and at the end the mission's summary in `meta` (key `mechanism`)."""

from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path

from .mechanism import Credit

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS steps (
    step INTEGER NOT NULL, robot TEXT NOT NULL, action INTEGER NOT NULL, ok INTEGER NOT NULL,
    reason TEXT NOT NULL, x REAL NOT NULL, y REAL NOT NULL, distance REAL NOT NULL,
    scout_seen INTEGER NOT NULL, scout_hits INTEGER NOT NULL, task_seen INTEGER NOT NULL,
    new_confirmations TEXT NOT NULL, time REAL NOT NULL, mi REAL, cgf REAL,
    PRIMARY KEY (step, robot));
CREATE TABLE IF NOT EXISTS confirmations (
    cell INTEGER PRIMARY KEY, robot TEXT NOT NULL, step INTEGER NOT NULL, time REAL NOT NULL,
    task_only INTEGER NOT NULL, first_look INTEGER NOT NULL, cue_step INTEGER,
    cued_by TEXT NOT NULL, delegated INTEGER NOT NULL);
"""


class Ledger:
    def __init__(self, path: str | Path, fresh: bool = True):
        """Open (and with `fresh`, empty) the ledger at `path`."""
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        # written from the world's query handler thread, under the world's lock
        self.db = sqlite3.connect(str(path), check_same_thread=False, isolation_level=None)
        self.db.execute("PRAGMA journal_mode=WAL")
        if fresh:
            self.db.executescript("DROP TABLE IF EXISTS meta; DROP TABLE IF EXISTS steps; "
                                  "DROP TABLE IF EXISTS confirmations;")
        self.db.executescript(SCHEMA)

    def set_meta(self, **kv: object) -> None:
        self.db.executemany("INSERT OR REPLACE INTO meta VALUES (?, ?)",
                            [(k, json.dumps(v)) for k, v in kv.items()])

    def meta(self) -> dict:
        return {k: json.loads(v) for k, v in self.db.execute("SELECT key, value FROM meta")}

    def record_step(self, step: int, robot: str, action: int, ok: bool, reason: str,
                    pose: tuple[float, float], distance: float, scout_seen: int,
                    scout_hits: int, task_seen: int, new: list[int],
                    terms: tuple[float, float] | None = None) -> None:
        """One robot's step; `terms`: the MI part and delta x CGF part of the plan it acted
        on (NULL for a robot that does not plan, and for the start look)."""
        mi, cgf = terms if terms is not None else (None, None)
        self.db.execute("INSERT OR REPLACE INTO steps VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
                        (step, robot, action, int(ok), reason, pose[0], pose[1], distance,
                         scout_seen, scout_hits, task_seen, json.dumps(new), time.time(), mi,
                         cgf))

    def record_confirmation(self, credit: Credit) -> None:
        """Insert, or move the credit to an earlier (step, robot-order) confirmer; with what
        led to it (the mechanism metrics' cue and delegation)."""
        c = credit
        self.db.execute("INSERT OR REPLACE INTO confirmations VALUES (?,?,?,?,?,?,?,?,?)",
                        (c.cell, c.robot, c.step, time.time(), int(c.task_only), c.first_look,
                         c.cue_step, json.dumps(list(c.cued_by)), int(c.delegated)))

    def confirmations(self) -> list[dict]:
        rows = self.db.execute("SELECT cell, robot, step FROM confirmations ORDER BY step, cell")
        return [{"cell": c, "robot": r, "step": s} for c, r, s in rows]

    def steps(self) -> list[dict]:
        cur = self.db.execute("SELECT step, robot, action, ok, reason, x, y, distance, mi, cgf "
                              "FROM steps ORDER BY step, robot")
        keys = ("step", "robot", "action", "ok", "reason", "x", "y", "distance", "mi", "cgf")
        return [dict(zip(keys, r, strict=True)) for r in cur]

    def close(self) -> None:
        self.db.close()
