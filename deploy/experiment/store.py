"""The run store in DIR: runs.jsonl read back (a torn last line cut off) and checked against the
experiment as it is defined now, the lock that keeps a second `miucb experiment` out of DIR, and
runs.csv. A run already in runs.jsonl is not redone: that is how an experiment resumes."""

from __future__ import annotations

import contextlib
import csv
import json
import os
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import IO

from .plan import METRIC_KEYS, Cell
from .registry import Experiment


class Refused(Exception):
    """DIR holds runs that do not belong to this experiment as defined now."""


def read_jsonl(path: Path, err: IO[str]) -> list[dict]:
    """Records of a JSONL file; a torn last line (killed mid-write) is cut off with a note."""
    if not path.exists():
        return []
    raw = path.read_bytes()
    if raw and not raw.endswith(b"\n"):
        cut = raw.rfind(b"\n") + 1
        print(f"miucb experiment: {path}: dropping an incomplete last line", file=err)
        with open(path, "r+b") as f:
            f.truncate(cut)
        raw = raw[:cut]
    records = []
    for i, line in enumerate(raw.decode().splitlines(), 1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as e:
            raise Refused(f"{path}:{i}: not a JSON line ({e.msg})") from None
    return records


def check_existing(records: Iterable[dict], exp: Experiment, cells: Sequence[Cell],
                   path: Path) -> dict[tuple[str, str, int], dict]:
    """Done runs by (config, method, seed); Refused if DIR holds another experiment's runs or
    runs of a (config, method) whose scenario has changed since."""
    hashes = {c.key: c.hash for c in cells}
    done: dict[tuple[str, str, int], dict] = {}
    for r in records:
        if r.get("experiment") != exp.name:
            raise Refused(f"{path} holds runs of experiment '{r.get('experiment')}', not "
                          f"'{exp.name}': use another --out")
        key = (r["config"], r["method"])
        if key in hashes and r["scenario_hash"] != hashes[key]:
            raise Refused(
                f"{path} holds runs of configuration '{key[0]}', method '{key[1]}' made with a "
                f"different scenario (hash {r['scenario_hash']}, now {hashes[key]}): the team "
                f"file, the experiment's overrides or the scenario schema changed. Use another "
                f"--out, or remove {path} to start again")
        done.setdefault((r["config"], r["method"], int(r["seed"])), r)
    return done


@contextlib.contextmanager
def locked(directory: Path) -> Iterator[None]:
    """DIR/.lock held for the block: Refused if another experiment holds it."""
    import fcntl

    with open(directory / ".lock", "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise Refused(f"{directory}: another 'miucb experiment' is using it") from None
        yield


CSV_FIELDS = ("experiment", "config", "value", "method", "seed", "scenario_hash", *METRIC_KEYS,
              "wall_seconds", "confirmed_over_time")


def write_csv(path: Path, records: Iterable[dict]) -> None:
    """runs.csv, a row a run (CSV_FIELDS), written beside and renamed into place."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_FIELDS)
        for r in records:
            w.writerow([r["experiment"], r["config"], r["value"], r["method"], r["seed"],
                        r["scenario_hash"], *(r["metrics"][k] for k in METRIC_KEYS),
                        r["wall_seconds"], ";".join(map(str, r["confirmed_over_time"]))])
    os.replace(tmp, path)
