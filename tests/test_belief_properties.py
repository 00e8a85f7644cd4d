"""Property tests (hypothesis) for belief fusion, snapshots and per-cell information gain."""

from __future__ import annotations

import math
import warnings

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from miucb_agent.belief import Belief, Reading
from miucb_agent.objectives import CellValues, binary_entropy, cell_information_gain

EMPTY = np.zeros(0, dtype=np.int64)
SETTINGS = settings(max_examples=100, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])
# Belief.p evaluates exp(-logit) and overflows (harmlessly, to p = 0) for strong negative evidence.
pytestmark = [pytest.mark.filterwarnings("error::RuntimeWarning"),
              pytest.mark.slow]  # property tests: hundreds of examples each

open01 = st.floats(min_value=0.0, max_value=1.0, exclude_min=True, exclude_max=True)
# p_false is kept normal here: a subnormal p_false is a known bug, see
# test_subnormal_false_alarm_rate_keeps_belief_finite below.
open01_normal = st.floats(min_value=0.0, max_value=1.0, exclude_min=True, exclude_max=True,
                          allow_subnormal=False)


@st.composite
def confusion(draw):
    """(p_detect, p_false) with 0 < p_false < p_detect < 1."""
    a = draw(open01_normal)
    b = draw(open01_normal)
    assume(a != b)
    return max(a, b), min(a, b)


@st.composite
def reading(draw, n: int, key: tuple[str, int]):
    k = draw(st.integers(0, 8))
    cells = draw(st.lists(st.integers(0, n - 1), min_size=k, max_size=k))
    ys = draw(st.lists(st.booleans(), min_size=k, max_size=k))
    empty = draw(st.lists(st.integers(0, n - 1), max_size=2))
    hits = draw(st.lists(st.integers(0, n - 1), max_size=1))
    return Reading(key[0], key[1], np.array(cells, dtype=np.int64), np.array(ys, dtype=bool),
                   np.array(empty, dtype=np.int64), np.array(hits, dtype=np.int64))


@st.composite
def scenario(draw, max_readings: int = 12):
    """A belief's parameters and a list of readings with distinct (sender, seq) keys."""
    n = draw(st.integers(1, 12))
    prior = draw(open01)
    pd, pf = draw(confusion())
    blocked = np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n)), dtype=bool)
    keys = draw(st.lists(st.tuples(st.sampled_from(["a", "b", "scout-1"]),
                                   st.integers(0, 2**40)),
                         max_size=max_readings, unique=True))
    readings = [draw(reading(n, key)) for key in keys]
    return n, prior, pd, pf, blocked, readings


def fused(n, prior, pd, pf, blocked, readings) -> Belief:
    b = Belief(n, prior, pd, pf, blocked=blocked)
    for r in readings:
        b.fuse(r)
    return b


def assert_valid(b: Belief) -> None:
    for arr in (b.p, b.open_reward):
        assert arr.shape == (b.n,)
        assert np.all(np.isfinite(arr)), arr
        assert np.all((arr >= 0.0) & (arr <= 1.0)), arr


# ----------------------------------------------------------------------------- fusion

@SETTINGS
@given(data=st.data())
def test_fusion_is_order_invariant(data):
    n, prior, pd, pf, blocked, readings = data.draw(scenario())
    perm = data.draw(st.permutations(readings))
    b1 = fused(n, prior, pd, pf, blocked, readings)
    b2 = fused(n, prior, pd, pf, blocked, perm)
    assert b1.same_as(b2) and b2.same_as(b1)
    assert np.array_equal(b1.p, b2.p)
    assert np.array_equal(b1.open_reward, b2.open_reward)
    assert b1.seen == b2.seen


@SETTINGS
@given(data=st.data())
def test_fusion_is_idempotent(data):
    n, prior, pd, pf, blocked, readings = data.draw(scenario())
    b = fused(n, prior, pd, pf, blocked, readings)
    p_before, snap = b.p.copy(), b.snapshot()
    again = data.draw(st.lists(st.sampled_from(readings), max_size=20)) if readings else []
    for r in again:
        assert b.fuse(r) is False
    # a reading re-sent under a key already fused is not fused again, even with other content
    for r in readings[:3]:
        forged = Reading(r.sender, r.seq, np.arange(n), np.ones(n, dtype=bool),
                         np.arange(n), EMPTY)
        assert b.fuse(forged) is False
    assert np.array_equal(b.p, p_before)
    assert b.snapshot() == snap
    # duplicates interleaved anywhere in the stream give the belief of the unique stream
    stream = data.draw(st.permutations(readings + again))
    b2 = Belief(n, prior, pd, pf, blocked=blocked)
    results = [b2.fuse(r) for r in stream]
    assert sum(results) == len(readings)
    assert b2.same_as(b) and np.array_equal(b2.p, p_before)


def test_fuse_returns_true_once_per_key():
    b = Belief(3, 0.2, 0.8, 0.1)
    r = Reading("a", 5, np.array([0]), np.array([True]), EMPTY, EMPTY)
    assert b.fuse(r) is True
    p = b.p.copy()
    assert p[0] > 0.2
    assert b.fuse(r) is False
    assert b.fuse(Reading("a", 5, np.array([1]), np.array([True]), EMPTY, EMPTY)) is False
    assert np.array_equal(b.p, p)
    assert b.fuse(Reading("b", 5, np.array([0]), np.array([True]), EMPTY, EMPTY)) is True
    assert b.p[0] > p[0]


@SETTINGS
@given(data=st.data())
def test_probabilities_stay_valid(data):
    n, prior, pd, pf, blocked, readings = data.draw(scenario())
    b = Belief(n, prior, pd, pf, blocked=blocked)
    assert_valid(b)
    for r in readings:
        b.fuse(r)
        assert_valid(b)
    values = CellValues.from_belief(b, "mi_ucb", 0.5)
    assert np.all(np.isfinite(values.info)) and np.all(values.info >= 0.0)
    assert np.all(b.p[blocked & ~b.confirmed] == 0.0)


@SETTINGS
@given(prior=open01, conf=confusion(), pos=st.integers(0, 1000), neg=st.integers(0, 1000),
       split=st.booleans())
def test_extreme_reading_counts_stay_valid(prior, conf, pos, neg, split):
    """Up to 1000 positives and 1000 negatives on one cell, in one reading or one per reading."""
    pd, pf = conf
    b = Belief(2, prior, pd, pf)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # exp overflow is harmless here
        if split:
            for i in range(pos + neg):
                b.fuse(Reading("s", i, np.array([0]), np.array([i < pos]), EMPTY, EMPTY))
        else:
            ys = np.array([True] * pos + [False] * neg)
            b.fuse(Reading("s", 0, np.zeros(pos + neg, dtype=np.int64), ys, EMPTY, EMPTY))
        assert_valid(b)
        assert b.p[1] == pytest.approx(prior, rel=1e-12)
        info = cell_information_gain(b.p, pd, pf)
    assert np.all(np.isfinite(info))


@pytest.mark.parametrize("prior", [1e-300, 0.5, 1 - 1e-16])
@pytest.mark.parametrize("pd,pf", [(0.8, 0.1), (1 - 1e-16, 1e-300), (0.5000001, 0.5)])
@pytest.mark.parametrize("pos,neg", [(1000, 0), (0, 1000), (1000, 1000), (1000, 999)])
def test_extreme_cases_explicit(prior, pd, pf, pos, neg):
    b = Belief(1, prior, pd, pf)
    ys = np.array([True] * pos + [False] * neg)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        b.fuse(Reading("s", 0, np.zeros(pos + neg, dtype=np.int64), ys, EMPTY, EMPTY))
        assert_valid(b)
    if prior == 0.5 and pd == 0.8 and pos == 1000 and neg == 0:
        assert b.p[0] == 1.0
    if prior == 0.5 and pd == 0.8 and neg == 1000 and pos == 0:
        assert b.p[0] == 0.0


def test_subnormal_false_alarm_rate_keeps_belief_finite():
    b = Belief(4, 0.3, 0.9, 5e-324)  # 0 < p_false < p_detect < 1, as ScoutSensor accepts
    assert_valid(b)
    np.testing.assert_allclose(b.p, 0.3)
    b.fuse(Reading("s", 0, np.array([0, 1]), np.array([True, False]), EMPTY, EMPTY))
    assert_valid(b)


# ----------------------------------------------------------------------------- snapshots

@SETTINGS
@given(data=st.data())
def test_snapshot_restore_round_trips(data):
    n, prior, pd, pf, blocked, readings = data.draw(scenario())
    k = data.draw(st.integers(0, len(readings)))
    b = fused(n, prior, pd, pf, blocked, readings[:k])
    snap = b.snapshot()
    wire = msgpack.unpackb(msgpack.packb(snap), raw=False)
    for s in (snap, wire):
        r = Belief.restore(s)
        assert r.same_as(b) and b.same_as(r)
        assert np.array_equal(r.p, b.p) and np.array_equal(r.open_reward, b.open_reward)
        assert np.array_equal(r.blocked, b.blocked)
        assert (r.n, r.prior, r.p_detect, r.p_false) == (b.n, b.prior, b.p_detect, b.p_false)
        assert r.seen == b.seen
        assert r.snapshot() == snap
        # the restored belief keeps deduplicating and fuses the rest exactly like the original
        for rd in readings[:k]:
            assert r.fuse(rd) is False
        for rd in readings[k:]:
            assert r.fuse(rd) is True
    full = fused(n, prior, pd, pf, blocked, readings)
    for rd in readings[k:]:
        b.fuse(rd)
    assert b.same_as(full) and np.array_equal(b.p, full.p)
    r = Belief.restore(wire)
    for rd in readings[k:]:
        r.fuse(rd)
    assert r.same_as(full) and np.array_equal(r.p, full.p)


# ----------------------------------------------------------------------------- information

@SETTINGS
@given(p=st.floats(min_value=0.0, max_value=1.0), conf=confusion())
def test_cell_information_gain_bounds(p, conf):
    pd, pf = conf
    info = float(cell_information_gain(np.array([p]), pd, pf)[0])
    h = float(binary_entropy(np.array([p]))[0])
    assert math.isfinite(info)
    # 0 <= I <= H(E), up to a few ulps: I is a difference of O(1) entropies
    assert info >= 0.0
    assert info <= h + 1e-15
    assert info <= float(binary_entropy(np.array([pd * p + pf * (1 - p)]))[0]) + 1e-15


@SETTINGS
@given(conf=confusion())
def test_cell_information_gain_zero_when_certain(conf):
    pd, pf = conf
    info = cell_information_gain(np.array([0.0, 1.0]), pd, pf)
    assert info[0] == 0.0 and info[1] == 0.0


def test_cell_information_gain_positive_when_uncertain():
    p = np.array([0.01, 0.3, 0.5, 0.9])
    info = cell_information_gain(p, 0.8, 0.1)
    assert np.all(info > 1e-4)
    assert np.all(info < binary_entropy(p))
    # a perfect sensor would reveal everything; a useless one nothing
    np.testing.assert_allclose(cell_information_gain(p, 1 - 1e-15, 1e-15), binary_entropy(p),
                               rtol=1e-9)
    np.testing.assert_allclose(cell_information_gain(p, 0.3 + 1e-12, 0.3), 0.0, atol=1e-15)
