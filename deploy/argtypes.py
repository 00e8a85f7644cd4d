"""Command-line argument types: a bad value becomes an argparse error (one line, exit 2) naming
what was expected, never a traceback. Shared by `deploy.cli`, `deploy.watch.fault` and
`deploy.experiment`; and the security options every command of a mission's traffic takes."""

from __future__ import annotations

import argparse
import math
import os
import re
import tempfile
from collections.abc import Callable
from pathlib import Path


def bounded(cast: type[int] | type[float], ok: Callable[[float], bool],
            must: str) -> Callable[[str], float]:
    """An argparse type: `cast(text)`, then `ok(value)` (floats must also be finite), else
    "must be <must>, got <text>"."""
    noun = "an integer" if cast is int else "a number"

    def parse(text: str):
        try:
            value = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not {noun}: {text!r}") from None
        if not ((cast is int or math.isfinite(value)) and ok(value)):
            raise argparse.ArgumentTypeError(f"must be {must}, got {text}")
        return value

    return parse


nonnegative_int = bounded(int, lambda v: v >= 0, ">= 0")
positive_int = bounded(int, lambda v: v >= 1, ">= 1")
port = bounded(int, lambda v: 0 <= v <= 65535, "0..65535")
ros_domain = bounded(int, lambda v: 0 <= v <= 232, "a ROS 2 domain id 0..232")
seconds = bounded(float, lambda v: v > 0, "a number of seconds > 0")
probability = bounded(float, lambda v: 0 <= v <= 1, "a probability 0..1")
millis = bounded(float, lambda v: 0 <= v <= 60_000, "0..60000 ms")
metres = bounded(float, lambda v: v > 0, "a distance in metres > 0")

_ENDPOINT = re.compile(r"^(tcp|udp)/[^\s/?#]+:(?P<port>\d{1,5})([?#]\S*)?$")


def budgets(text: str) -> tuple[int, ...]:
    """Rollout counts N,N,...: sorted, without repeats, each >= 1."""
    try:
        out = tuple(sorted({int(x) for x in text.split(",")}))
    except ValueError:
        raise argparse.ArgumentTypeError(f"want rollout counts like 300,1000: {text!r}") from None
    if out[0] < 1:
        raise argparse.ArgumentTypeError(f"rollout counts must be >= 1: {text!r}")
    return out


def walls(text: str) -> tuple[float, ...]:
    """Planning times S,S,... in seconds: sorted, without repeats, each > 0."""
    try:
        out = tuple(sorted({float(x) for x in text.split(",")}))
    except ValueError:
        raise argparse.ArgumentTypeError(f"want seconds like 0.1,0.5: {text!r}") from None
    if out[0] <= 0 or not all(math.isfinite(x) for x in out):
        raise argparse.ArgumentTypeError(f"planning times must be > 0 seconds: {text!r}")
    return out


def planner_setting(text: str) -> tuple[str, float]:
    """KEY=VALUE for a planner setting, checked as the team file's `planner` section is."""
    import pydantic

    from miucb_world.kernel.scenario import PlannerParams

    key, sep, value = text.partition("=")
    if not sep or key not in PlannerParams.model_fields:
        raise argparse.ArgumentTypeError(
            f"want KEY=VALUE with KEY one of {', '.join(PlannerParams.model_fields)}: {text!r}")
    try:
        return key, getattr(PlannerParams.model_validate({key: value}), key)
    except pydantic.ValidationError as e:
        raise argparse.ArgumentTypeError(f"{key}: {e.errors()[0]['msg']}: {value!r}") from None


def endpoint(text: str) -> str:
    """A Zenoh endpoint, tcp/HOST:PORT or udp/HOST:PORT: checked here, not by Zenoh later."""
    m = _ENDPOINT.match(text)
    if not m or int(m["port"]) > 65535:
        raise argparse.ArgumentTypeError(
            f"expected a Zenoh endpoint tcp/HOST:PORT or udp/HOST:PORT, got {text!r}")
    return text


def unwritable_dir(directory: str | Path) -> str | None:
    """Why files cannot be created in `directory`, or None if they can (tried, not guessed)."""
    d = Path(directory)
    if not d.is_dir():
        return f"{d}: no such directory" if not d.exists() else f"{d}: not a directory"
    try:
        with tempfile.TemporaryFile(dir=d):
            pass
    except OSError as e:
        return f"{d}: cannot create files there ({e.strerror or e})"
    return None


def output_file(text: str) -> str:
    """A file to write at the end: checked now, so a long run's output is never lost."""
    p = Path(text)
    if p.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: is a directory")
    if p.exists() and not os.access(p, os.W_OK):
        raise argparse.ArgumentTypeError(f"{text}: not writable")
    why = unwritable_dir(p.parent)
    if why:
        raise argparse.ArgumentTypeError(why)
    return text


def security_arguments(p: argparse.ArgumentParser, suppress: bool = False) -> None:
    """--keys and --insecure (and the old --key-file, refused with a pointer to `keys new`);
    `suppress`: on a sub-command, where the parent has them."""
    d = {"default": argparse.SUPPRESS} if suppress else {}
    p.add_argument("--keys", metavar="DIR",
                   help="the mission's keys (from 'miucb keys new -o DIR'): sign with this "
                   "process's own key in DIR/ids, verify against DIR/roster.json (default: "
                   "$MIUCB_ID_KEY, $MIUCB_ROSTER and $MIUCB_AUTHORITY, as 'miucb up' sets "
                   "them). Without keys, traffic is unsigned (a warning)", **d)
    old_key_file_argument(p, d)
    p.add_argument("--insecure", action="store_true",
                   help="debugging only: neither sign nor verify, even with keys", **d)


def old_key_file_argument(p: argparse.ArgumentParser, d: dict | None = None) -> None:
    """--key-file, the single mission key of before: hidden, and refused when given."""
    p.add_argument("--key-file", metavar="FILE", help=argparse.SUPPRESS, **(d or {}))


def tls_arguments(p: argparse.ArgumentParser, suppress: bool = False) -> None:
    """--as: whose certificate in the --keys directory a watching tool presents to a
    `runtime.tls` mission."""
    d = {"default": argparse.SUPPRESS} if suppress else {}
    p.add_argument("--as", dest="identity", metavar="IDENTITY",
                   help="runtime.tls: attach over TLS with this identity's certificate in "
                   "--keys DIR (default operator:<this command's role>: operator:monitor, "
                   "operator:record or operator:fault); or set MIUCB_TLS_CA, MIUCB_TLS_CERT and "
                   "MIUCB_TLS_KEY", **d)
