"""The world's progress as JSON lines in a file, for whoever started it: `miucb up` follows them
to play its scripted chaos and to start the robots once the world listens, and keeps them as
`DIR/events.jsonl`, a record of the run (docs/protocol.md, "Progress events").

Written only when `miucb world --events FILE` names a file. Each event is one line appended by a
single write(2) on an O_APPEND descriptor, so a world killed by chaos leaves whole lines and a
restarted world (`--resume`) goes on in the same file. Free of Zenoh: the launcher imports it.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

EVENTS_FILE = "events.jsonl"  # its name in a `miucb up` output directory
Event = Literal["resumed", "up", "step", "over"]


class Progress(BaseModel):
    """One event of the world's: `resumed` (a restarted world took the mission up at `step`, the
    open step), `up` (it listens; `step` is the open step), `step` (step `step` is done) and
    `over` (the mission is over after `step` steps; the results are written)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    event: Event
    step: int = Field(ge=0)
    steps: int = Field(ge=1, description="the mission's length")
    confirmed: int = Field(ge=0, description="targets confirmed so far")
    targets: int = Field(ge=0)
    pid: int = Field(default_factory=os.getpid, description="the world process that wrote it")
    time: float = Field(default_factory=lambda: round(time.time(), 3),
                        description="Unix time, seconds")

    @property
    def done(self) -> int:
        """The steps the world has finished as of this event (steps before the open one)."""
        return max(0, self.step - 1) if self.event in ("resumed", "up") else self.step


def append_event(path: Path, event: Progress) -> None:
    """Append one line with one write(2): a reader never sees half of it, even after a kill."""
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, (event.model_dump_json() + "\n").encode())
    finally:
        os.close(fd)


class ProgressTail:
    """The events appended to a file since the last read, for a reader polling it."""

    def __init__(self, path: Path):
        self.path = path
        self._offset = 0
        self._partial = b""  # a line still being written (never, with `append_event`)

    def read(self) -> list[Progress]:
        """The new complete lines as events (nothing yet if the file does not exist); a line
        that is not an event is skipped."""
        try:
            with open(self.path, "rb") as f:
                f.seek(self._offset)
                data = f.read()
        except FileNotFoundError:
            return []
        self._offset += len(data)
        *lines, self._partial = (self._partial + data).split(b"\n")
        events = []
        for line in lines:
            try:
                events.append(Progress.model_validate_json(line))
            except ValidationError:
                continue
        return events


__all__ = ["EVENTS_FILE", "Event", "Progress", "ProgressTail", "append_event"]
