"""Command-line number types: a bad value becomes an argparse error (one line, exit 2) naming
what was expected, never a traceback. Shared by `deploy.cli` and `deploy.experiment`; the
`miucb fault` arguments in `miucb_agent.faults` are handed them by `deploy.cli` (the robot package
does not import deploy)."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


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
seconds = bounded(float, lambda v: v > 0, "a number of seconds > 0")
probability = bounded(float, lambda v: 0 <= v <= 1, "a probability 0..1")
millis = bounded(float, lambda v: 0 <= v <= 60_000, "0..60000 ms")
metres = bounded(float, lambda v: v > 0, "a distance in metres > 0")
