"""Where a running `miucb up` can be found, by mission name: its world endpoint and its mission
key file. `up` announces itself here and withdraws at exit, so that `miucb fault TEAMFILE`,
`monitor --team` and `record --team` reach a mission started with `--port P` (or `--port 0`)
and sign with its key, without `--connect` or `--key-file`.

One small JSON file per mission in a private directory (mode 0700): `$MIUCB_RUN_DIR`, else
`$XDG_RUNTIME_DIR/miucb`, else `~/.cache/miucb/running`. It holds the key file's path, never the
key. An entry whose launcher pid is gone is ignored (a launcher killed with -9 cannot withdraw).
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

RUN_DIR_ENV = "MIUCB_RUN_DIR"


@dataclass(frozen=True)
class Running:
    mission: str
    endpoint: str
    key_file: str | None
    out_dir: str
    pid: int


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


def announce(mission: str, endpoint: str, key_file: str | Path | None,
             out_dir: str | Path) -> Path | None:
    """Record this process as the launcher of `mission`; None if the directory is unusable
    (then the tools simply fall back to the team file's endpoint)."""
    data = {"mission": mission, "endpoint": endpoint, "pid": os.getpid(),
            "key_file": None if key_file is None else str(Path(key_file).resolve()),
            "out_dir": str(Path(out_dir).resolve())}
    try:
        path = _entry(mission)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".run-")
        with os.fdopen(fd, "w") as f:
            json.dump(data, f)
        os.replace(tmp, path)
        return path
    except OSError:
        return None


def withdraw(path: Path | None) -> None:
    """Remove our entry (only if it is still ours: a later `up` of the mission may own it)."""
    if path is None:
        return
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


def find(mission: str) -> Running | None:
    """The running launcher of `mission`, if its process is still there."""
    try:
        d = json.loads(_entry(mission).read_text())
        r = Running(str(d["mission"]), str(d["endpoint"]), d.get("key_file"),
                    str(d.get("out_dir", "")), int(d["pid"]))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return r if r.mission == mission and pid_alive(r.pid) else None
