"""Where a running `miucb up` can be found, by mission name or by its output directory: its
world endpoint, its mission key file, its robots and its team file. `up` announces itself and
withdraws at exit, so that `miucb fault TEAMFILE`, `monitor --team` and `record --team` reach
a mission started with `--port P` (or `--port 0`) and sign with its key, without `--connect`
or `--keys`; and `--run DIR` reaches the `up` whose output directory is DIR, from any shell.

One small JSON file per mission in a private directory (mode 0700): `$MIUCB_RUN_DIR`, else
`$XDG_RUNTIME_DIR/miucb`, else `~/.cache/miucb/running`; the same entry as `DIR/running.json` in
the run's output directory (mode 0600, beside `mission.key`). It holds the key file's path,
never the key, and the team file's path (what `record` and `monitor --foxglove` draw the
mission with). An entry whose launcher pid is gone is ignored (a launcher killed with -9 cannot
withdraw).
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

RUN_DIR_ENV = "MIUCB_RUN_DIR"
RUN_FILE = "running.json"  # the entry in the run's output directory

RAN = "scenario.json"  # the scenario a run ran, kept in its output directory by `miucb up`


@dataclass(frozen=True)
class Running:
    mission: str
    endpoint: str
    keys_dir: str | None  # the mission's keys directory (miucb keys new), if signed
    out_dir: str
    pid: int
    robots: list[str] | None = None  # None: an entry written before robots were recorded
    team_file: str | None = None  # the team file it runs (None: an entry written before)


class NotRunning(Exception):
    """`--run DIR` names no running `miucb up`: the message says what was found instead."""


class OtherMission(NotRunning):
    """`--run DIR` names a running `miucb up` of another mission than the one given."""


def run_dir() -> Path:
    base = os.environ.get(RUN_DIR_ENV)
    if base:
        d = Path(base)
    elif os.environ.get("XDG_RUNTIME_DIR"):
        d = Path(os.environ["XDG_RUNTIME_DIR"]) / "miucb"
    else:
        d = Path.home() / ".cache" / "miucb" / "running"
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    return d


def _entry(mission: str) -> Path:
    return run_dir() / f"{mission}.json"


def _write(path: Path, data: dict) -> Path | None:
    """`data` as JSON at `path`, replaced atomically (mkstemp: mode 0600); None on failure."""
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".run-")
        with os.fdopen(fd, "w") as f:
            json.dump(data, f)
        os.replace(tmp, path)
        return path
    except OSError:
        return None


def announce(mission: str, endpoint: str, keys_dir: str | Path | None,
             out_dir: str | Path, robots: list[str] | None = None,
             team_file: str | Path | None = None) -> list[Path]:
    """Record this process as the launcher of `mission`, by name and in `out_dir`; the entries
    written (none if both places are unusable: then the tools fall back to the team file's
    endpoint)."""
    data = {"mission": mission, "endpoint": endpoint, "pid": os.getpid(),
            "keys_dir": None if keys_dir is None else str(Path(keys_dir).resolve()),
            "out_dir": str(Path(out_dir).resolve()), "robots": robots,
            "team_file": None if team_file is None else str(Path(team_file).resolve())}
    try:
        by_name = _write(_entry(mission), data)
    except OSError:  # the private directory cannot be made
        by_name = None
    in_run = _write(Path(out_dir) / RUN_FILE, data)
    return [p for p in (by_name, in_run) if p is not None]


def withdraw(paths: list[Path]) -> None:
    """Remove our entries (only those still ours: a later `up` of the mission may own them)."""
    for path in paths:
        with contextlib.suppress(OSError, ValueError):
            if json.loads(path.read_text()).get("pid") == os.getpid():
                path.unlink()


def pid_alive(pid: int) -> bool:
    """The process is running (a zombie counts as gone: it has exited, only its entry is
    left until its parent reaps it)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True  # no /proc (not Linux): the signal said it exists


def _read(path: Path) -> Running | None:
    try:
        d = json.loads(path.read_text())
        robots, team = d.get("robots"), d.get("team_file")
        return Running(str(d["mission"]), str(d["endpoint"]), d.get("keys_dir"),
                       str(d.get("out_dir", "")), int(d["pid"]),
                       [str(r) for r in robots] if isinstance(robots, list) else None,
                       team if isinstance(team, str) else None)
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None


def find(mission: str) -> Running | None:
    """The running launcher of `mission`, if its process is still there."""
    r = _read(_entry(mission))
    return r if r is not None and r.mission == mission and pid_alive(r.pid) else None


def find_run(out_dir: str | Path) -> Running:
    """The running `miucb up` whose output directory is `out_dir`; NotRunning says why not."""
    d = Path(out_dir)
    path = d / RUN_FILE
    if not d.is_dir():
        raise NotRunning(f"{d}: no such directory (give the output directory of a running "
                         "'miucb up', e.g. runs/<scenario>-seed<S>)")
    r = _read(path)
    if r is None:
        raise NotRunning(f"{d}: no running 'miucb up' there (no readable {RUN_FILE}: it is "
                         "written while the mission runs)")
    if not pid_alive(r.pid):
        raise NotRunning(f"{d}: its 'miucb up' (pid {r.pid}) is no longer running")
    return r
