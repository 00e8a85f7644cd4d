"""The fault injector's pure decisions (miucb_agent/fault_rules.py), without a bus or a clock:
what a rule set does to one message, given its draws and the robots' positions."""

from __future__ import annotations

import itertools
import math

from miucb_agent.fault_rules import (
    DRAWS,
    ActiveRule,
    FaultRule,
    applies,
    combine,
    cut,
    decide,
    in_force,
    stream_rng,
)
from miucb_world.kernel.keys import WORLD

TEAM = ["red", "green", "blue", "grey"]
KEEP = [0.99] * DRAWS  # draws that trigger no probability: the message is delivered once


def fates(rule: FaultRule, n: int, seed: int = 1) -> list:
    rng = stream_rng(seed, "red", "in", "green", "plan")
    return [decide([rule], "red", "green", "red", "in", [rng.random() for _ in range(DRAWS)], {})
            for _ in range(n)]


def test_a_partition_cuts_exactly_the_cross_group_links():
    # grey is in no group: it forms one more group on its own
    rule = FaultRule(partition=[["red", "blue"], ["green"]])
    group = {"red": 0, "blue": 0, "green": 1, "grey": 2}
    for me, other in itertools.permutations(TEAM, 2):
        expected = "partitioned" if group[me] != group[other] else None
        assert cut([rule], me, other, {}) == expected, (me, other)
        fate = decide([rule], me, other, me, "in", KEEP, {})
        assert (fate.cut, fate.delays) == ((expected, ()) if expected else (None, (0.0,)))
    # the world is outside every partition unless the rule includes it
    assert cut([rule], "red", WORLD, {}) is None
    world = FaultRule(partition=[["red", WORLD], ["green"]], include_world=True)
    assert cut([world], "green", WORLD, {}) == "partitioned"
    assert cut([world], "red", WORLD, {}) is None


def test_a_range_limit_cuts_beyond_r_and_not_within():
    rule = FaultRule(range_m=10.0)
    for d, expected in [(0.0, None), (9.99, None), (10.0, None), (10.01, "out_of_range"),
                        (250.0, "out_of_range")]:
        poses = {"red": (1.0, 2.0), "green": (1.0 + d * 0.6, 2.0 + d * 0.8)}
        assert math.isclose(math.dist(poses["red"], poses["green"]), d, abs_tol=1e-9)
        assert cut([rule], "red", "green", poses) == expected, d
        assert cut([rule], "green", "red", poses) == expected, d
    # a robot whose position is not known yet keeps its link
    assert cut([rule], "red", "green", {"red": (0.0, 0.0)}) is None
    # and what a robot publishes is never cut (ranges apply where a message is received)
    far = {"red": (0.0, 0.0), "green": (100.0, 0.0)}
    assert decide([rule], "red", "red", "*", "out", KEEP, far).cut is None


def test_drop_rate_over_seeded_draws_is_near_the_configured_probability():
    n = 10_000
    for p in (0.1, 0.3, 0.8):
        dropped = sum(f.dropped for f in fates(FaultRule(drop=p), n))
        # 6 sigma (at most 0.03 of n): seeded, so it cannot flake, and a wrong rate fails
        assert abs(dropped - p * n) <= 6 * math.sqrt(n * p * (1 - p)), (p, dropped / n)
    # two rules combine as independent events: 1 - (1 - 0.5)(1 - 0.5)
    assert math.isclose(combine([FaultRule(drop=0.5), FaultRule(drop=0.5)], "red", "green", "red",
                                "in").drop, 0.75)


def test_delays_duplicates_and_reorders():
    rule = FaultRule(delay_ms=100, jitter_ms=50, duplicate=0.2, reorder=0.1)
    out = fates(rule, 5000)
    assert not any(f.dropped or f.cut for f in out)
    delays = [d for f in out for d in f.delays]
    assert min(delays) >= 0.100 and max(delays) <= 0.150
    assert max(delays) - min(delays) > 0.045  # the jitter spans its range
    twice = sum(len(f.delays) == 2 for f in out)
    assert abs(twice - 0.2 * 5000) <= 6 * math.sqrt(5000 * 0.2 * 0.8)
    held = sum(f.reorder for f in out)
    assert abs(held - 0.1 * 5000) <= 6 * math.sqrt(5000 * 0.1 * 0.9)
    # each copy draws its own jitter: u[3] for the first, u[4] for the second
    fate = decide([rule], "red", "green", "red", "in", [0.5, 0.0, 0.5, 0.2, 0.8], {})
    assert fate.delays == (0.100 + 0.2 * 0.050, 0.100 + 0.8 * 0.050)


def test_scope_direction_and_world():
    at_green = FaultRule(drop=1.0, robots=["green"])
    assert applies(at_green, "green", "red", "green", "in")
    assert not applies(at_green, "red", "green", "red", "in")
    link = FaultRule(drop=1.0, links=[("green", "red")])
    assert applies(link, "red", "green", "red", "in")
    assert not applies(link, "red", "blue", "red", "in")
    assert not applies(link, "green", "red", "green", "in")  # directed
    out = FaultRule(drop=1.0, direction="out")
    assert applies(out, "red", "red", "*", "out") and not applies(out, "red", "green", "red", "in")
    both = FaultRule(drop=1.0, direction="both")
    assert applies(both, "red", "red", "*", "out") and applies(both, "red", "green", "red", "in")
    assert not applies(FaultRule(drop=1.0), "red", WORLD, "red", "in")
    assert applies(FaultRule(drop=1.0, include_world=True), "red", WORLD, "red", "in")
    # a rule that does not apply changes nothing
    assert decide([at_green], "red", "green", "red", "in", [0.0] * DRAWS, {}).delays == (0.0,)


def test_rules_expire_and_streams_are_keyed():
    a, b = FaultRule(drop=0.1), FaultRule(drop=0.2)
    active = [ActiveRule(a, None), ActiveRule(b, 10.0)]
    assert in_force(active, 9.9) == [a, b] and in_force(active, 10.0) == [a]

    def head(*key):
        rng = stream_rng(*key)
        return [rng.random() for _ in range(10)]

    assert head(1, "red", "in", "green", "plan") == head(1, "red", "in", "green", "plan")
    for other in [(2, "red", "in", "green", "plan"), (1, "blue", "in", "green", "plan"),
                  (1, "red", "out", "green", "plan"), (1, "red", "in", "blue", "plan"),
                  (1, "red", "in", "green", "detections")]:
        assert head(*other) != head(1, "red", "in", "green", "plan"), other
