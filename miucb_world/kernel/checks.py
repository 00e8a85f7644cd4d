"""Validation helpers every inbound message goes through before it touches state: strict
decoding (no type coercion), and the checks the schema alone cannot make because they need the
map or the mission (a pose on a free cell, cells on the map, a step of the mission).

Apart from the signing layer and free of zenoh, so that the message models import without it.
"""

from __future__ import annotations

import logging
import math
import threading
from typing import Any

import msgpack

from .wire import MAX_PAYLOAD, M, ProtocolError, decode

# the msgpack types a decoded value of each scalar type may have come as (a float field
# takes an int: msgpack packs 2.0 as a float, but a sender may write 2)
_SCALARS = {int: {int}, float: {int, float}, str: {str}}


def _same(raw: Any, val: Any) -> bool:
    """Whether the decoded msgpack value `raw` is `val` with no type coercion on the way."""
    if isinstance(val, bool):
        return type(raw) is bool and raw == val
    if isinstance(val, int):
        return type(raw) is int and raw == val
    if isinstance(val, float):
        return type(raw) in (int, float) and raw == val
    if isinstance(val, str):
        return type(raw) is str and raw == val
    if isinstance(val, list | tuple):
        if type(raw) is not list or len(raw) != len(val):
            return False
        kinds = set(map(type, val))  # a list of one scalar type (cells, readings): in C
        if len(kinds) == 1 and (kind := kinds.pop()) in _SCALARS:
            return set(map(type, raw)) <= _SCALARS[kind] and raw == list(val)
        return all(_same(a, b) for a, b in zip(raw, val, strict=True))
    if isinstance(val, dict):
        return (type(raw) is dict and raw.keys() == val.keys()
                and all(_same(raw[k], val[k]) for k in raw))
    return raw is None and val is None


def decode_strict(cls: type[M], payload: bytes | None, max_bytes: int = MAX_PAYLOAD) -> M:
    """`wire.decode` (size limit, msgpack, schema version, the model's types and ranges), and
    then no coercion: pydantic's lax mode would take "1" for 1, 2.0 for 2 or b"red" for "red";
    a message whose fields are not already of their declared types is refused."""
    msg = decode(cls, payload, max_bytes)
    raw = msgpack.unpackb(payload, raw=False, strict_map_key=True)  # parsed once already: safe
    dumped = msg.model_dump(mode="python")
    for k, v in raw.items():
        if k not in dumped or not _same(v, dumped[k]):
            raise ProtocolError(cls.__name__, f"{k}: wrong type (no coercion)")
    return msg


def check_pose(kind: str, pose: Any, grid, name: str = "pose",
               start: tuple[float, float] | None = None) -> None:
    """A finite position inside the map, on a free cell (or exactly at `start`, the robot's
    start pose, which the team file may place anywhere on the map)."""
    try:
        x, y = float(pose[0]), float(pose[1])
    except (TypeError, ValueError, IndexError):
        raise ProtocolError(kind, f"{name} is not a position") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ProtocolError(kind, f"{name} is not finite")
    c = grid.cell_of((x, y))
    if c < 0:
        raise ProtocolError(kind, f"{name} ({x:g}, {y:g}) is outside the map")
    if grid.blocked_flat[c] and (start is None or (x, y) != tuple(map(float, start))):
        raise ProtocolError(kind, f"{name} ({x:g}, {y:g}) is inside an obstacle")


def check_cells(kind: str, name: str, cells: list[int], n_cells: int, *,
                unique: bool = True) -> None:
    if len(cells) > n_cells:
        raise ProtocolError(kind, f"{name} lists {len(cells)} cells, the map has {n_cells}")
    if cells and (min(cells) < 0 or max(cells) >= n_cells):
        raise ProtocolError(kind, f"{name} has a cell outside the map")
    if unique and len(set(cells)) != len(cells):
        raise ProtocolError(kind, f"{name} lists a cell twice")


def check_step(kind: str, step: int, steps: int, name: str = "step") -> None:
    if not 0 <= step <= steps:
        raise ProtocolError(kind, f"{name} {step} is not in the mission (0..{steps})")


__all__ = ["check_cells", "check_pose", "check_step", "decode_strict"]


class Rejections:
    """Messages rejected, per kind, by a world or an agent: counted on the main thread and on
    Zenoh's threads, and logged the first time each kind comes up."""

    def __init__(self, bus: Any, log: logging.Logger):
        self._bus, self._log = bus, log
        self._counts: dict[str, int] = {}
        self._lock = threading.Lock()

    def add(self, e: ProtocolError) -> None:
        with self._lock:
            n = self._counts.get(e.kind, 0)
            self._counts[e.kind] = n + 1
        if n == 0:
            self._log.warning("rejected %s (further ones are only counted)", e)

    def counts(self) -> dict[str, int]:
        """Messages rejected here, and by a signing bus underneath (auth:...), per kind."""
        with self._lock:
            out = dict(self._counts)
        for kind, n in getattr(self._bus, "rejections", dict)().items():
            out[kind] = out.get(kind, 0) + n
        return out
