"""The agent shell's belief snapshot (served on a Zenoh thread) against fusion on the main
thread: every snapshot must be one the belief really had, the counts of exactly the readings it
lists as seen; a torn one would make a rejoining robot lose a reading, or fuse it twice."""

from __future__ import annotations

import threading

import numpy as np

from miucb_agent.core import reading_from
from miucb_agent.protocol import BeliefMsg, ReadingMsg
from miucb_agent.shell import AgentShell
from miucb_world.kernel.bus import MemoryBus
from miucb_world.kernel.scenario import RuntimeSpec
from miucb_world.kernel.wire import Keys, decode
from miucb_world.world import World

from .conftest import small_scenario

STEPS = 300


def test_belief_snapshots_are_never_torn_by_fusion():
    sc = small_scenario(robots=[
        {"id": "red", "roles": ["scout", "task"], "start": [2.5, 2.5]},
        {"id": "green", "roles": ["scout", "task"], "start": [5.5, 2.5]},
    ], mission={"steps": STEPS})
    shell = AgentShell(sc, "red", 1, MemoryBus(), "m", RuntimeSpec(clock="realtime"))
    world = World(sc, 1)
    msgs = [ReadingMsg.from_core(reading_from(world.sense("green", t), False))
            for t in range(1, STEPS + 1)]
    looks = {m.seq: len(m.scout_cells) for m in msgs}
    assert sum(looks.values()) > 1000
    key = Keys("m").robot("green", "detections")
    stop, torn, snapshots = threading.Event(), [], [0]

    def snapshot_reader():
        while not stop.is_set():
            b = decode(BeliefMsg, shell._on_belief(Keys("m").robot("red", "belief"), b""),
                       max_bytes=64 << 20)
            counted = int(np.sum(b.n_pos) + np.sum(b.n_neg))
            listed = sum(looks[q] for s, q in b.seen if s == "green")
            if counted != listed:
                torn.append((counted, listed))
            snapshots[0] += 1

    reader = threading.Thread(target=snapshot_reader)
    reader.start()
    try:
        for m in msgs:  # the main thread's path for a reading in real time: fused at once
            shell._accept_reading(m, key)
    finally:
        stop.set()
        reader.join()
    assert snapshots[0] > 10 and not torn, (snapshots[0], torn[:3])
    assert len(shell.core.belief.seen) == STEPS
