"""Strict decoding (`miucb_world.kernel.checks`): a value is taken only as its declared type,
with no coercion; the fast path for lists of one scalar type against the element-wise rule."""

from __future__ import annotations

import random

import msgpack
import pytest

from miucb_agent.protocol import ReadingMsg
from miucb_world.kernel.checks import _same, decode_strict
from miucb_world.kernel.wire import ProtocolError

# the rule as a table: the msgpack types a decoded value may have for each declared type
_TAKES = {bool: {bool}, int: {int}, float: {int, float}, str: {str}, type(None): {type(None)}}


def _element_wise(raw, val) -> bool:
    """The rule, one element at a time, written as a table (the reference `_same` is held to)."""
    if isinstance(val, list | tuple):
        return (isinstance(raw, list) and len(raw) == len(val)
                and all(map(_element_wise, raw, val)))
    if isinstance(val, dict):
        return (isinstance(raw, dict) and raw.keys() == val.keys()
                and all(_element_wise(raw[k], val[k]) for k in raw))
    return type(raw) in _TAKES.get(type(val), ()) and raw == val


def test_same_agrees_with_the_element_wise_rule():
    rng = random.Random(7)
    pool = [0, 1, 2, 1.0, 2.0, 2.5, -0.0, True, False, "a", "1", None, [1], (1,), {"a": 1}]
    agreed = 0
    for _ in range(50_000):
        k = rng.randint(0, 4)
        val = [rng.choice(pool) for _ in range(k)]
        val = tuple(val) if rng.random() < 0.5 else val
        raw = [rng.choice(pool) for _ in range(k)] if rng.random() < 0.7 else list(val)
        raw = [list(x) if isinstance(x, tuple) else x for x in raw]  # msgpack has no tuples
        assert _same(raw, val) == _element_wise(raw, val), (raw, val)
        agreed += _same(raw, val)
    assert 5_000 < agreed < 45_000  # both answers came up often


def _reading(**fields) -> bytes:
    msg = {"v": 1, "robot": "red", "seq": 1, "pose": [0.5, 0.5], "scout_cells": [0, 1],
           "scout_y": [True, False], **fields}
    return msgpack.packb(msg, use_bin_type=True)


@pytest.mark.parametrize("fields", [{"scout_cells": [0, "1"]}, {"scout_cells": [0, True]},
                                    {"scout_cells": [0, 1.0]}, {"scout_y": [1, 0]}])
def test_a_list_with_a_coerced_element_is_refused(fields):
    with pytest.raises(ProtocolError, match="wrong type"):
        decode_strict(ReadingMsg, _reading(**fields))


def test_a_float_list_takes_ints_and_an_int_list_ints():
    m = decode_strict(ReadingMsg, _reading(pose=[0, 1]))
    assert m.pose == (0.0, 1.0) and list(m.scout_cells) == [0, 1]
