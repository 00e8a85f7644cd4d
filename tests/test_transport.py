"""Transport tests: real Zenoh sessions on loopback (free ports), child processes, and MemoryBus."""

from __future__ import annotations

import contextlib
import json
import os
import queue
import select
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from miucb_world.kernel.bus import BusClosedError, MemoryBus, MemoryHub, keyexpr_intersects
from miucb_world.kernel.zenoh_bus import ZenohBus, free_port, zenoh_config

REPO_ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------------


def wait_until(pred: Callable[[], bool], timeout: float, step: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)
    return pred()


def warm_up(pub: ZenohBus, key: str, received: Callable[[], bool], timeout: float = 5.0) -> None:
    """Publish on ``key`` until the subscriber side reports receipt: declarations propagate
    asynchronously, and a publication without a known matching subscriber goes nowhere."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        pub.publish(key, b"warm", reliable=True)
        if wait_until(received, 0.05):
            return
    raise AssertionError(f"subscription on {key} never became reachable")


@pytest.fixture
def pair() -> Iterator[tuple[ZenohBus, ZenohBus, int]]:
    """Two sessions in this process: ``a`` listens on a free loopback port, ``b`` connects."""
    port = free_port()
    a = ZenohBus(zenoh_config(listen=[f"tcp/127.0.0.1:{port}"]))
    try:
        b = ZenohBus(zenoh_config(connect=[f"tcp/127.0.0.1:{port}"]))
        try:
            assert wait_until(lambda: bool(a.peers()) and bool(b.peers()), 5.0)
            yield a, b, port
        finally:
            b.close()
    finally:
        a.close()


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH", "")) if p)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def start_child(script: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(script)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=str(REPO_ROOT),
        env=child_env(),
    )


def read_line(proc: subprocess.Popen[str], timeout: float) -> str:
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    if not ready:
        raise AssertionError(f"child printed nothing within {timeout} s")
    return proc.stdout.readline().strip()


def kill_by_pid(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=5)
    for stream in (proc.stdout, proc.stderr):
        if stream is not None:
            stream.close()


class Watcher:
    """Liveliness events, enqueued from Zenoh's thread, with arrival times."""

    def __init__(self) -> None:
        self.events: queue.Queue[tuple[str, str, float]] = queue.Queue()

    def on_join(self, key: str) -> None:
        self.events.put_nowait(("join", key, time.monotonic()))

    def on_leave(self, key: str) -> None:
        self.events.put_nowait(("leave", key, time.monotonic()))

    def expect(self, kind: str, key: str, timeout: float) -> float:
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError(f"no {kind} of {key} within {timeout} s")
            try:
                got_kind, got_key, at = self.events.get(timeout=remaining)
            except queue.Empty:
                continue
            if (got_kind, got_key) == (kind, key):
                return at


# --------------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------------


def get(cfg: zenoh.Config, key: str) -> object:
    return json.loads(cfg.get_json(key))


def test_config_is_explicit_and_loopback_by_default() -> None:
    cfg = zenoh_config()
    assert get(cfg, "mode") == "peer"
    assert get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert get(cfg, "connect/endpoints") == []
    assert get(cfg, "scouting/multicast/enabled") is False
    assert get(cfg, "scouting/gossip/enabled") is True
    assert get(cfg, "transport/shared_memory/enabled") is False
    strategy = get(cfg, "scouting/gossip/autoconnect_strategy")
    assert strategy["peer"]["to_peer"] == "greater-zid"

    cfg = zenoh_config(listen=[], connect=["tcp/127.0.0.1:7447"], gossip=False, lease_ms=1500)
    assert get(cfg, "listen/endpoints") == []
    assert get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get(cfg, "scouting/gossip/enabled") is False
    assert get(cfg, "transport/link/tx/lease") == 1500
    retry = get(cfg, "connect/retry")  # a lost endpoint is tried again every 0.1-0.25 s
    assert retry["period_init_ms"] == 100 and retry["period_max_ms"] == 250

    with pytest.raises(ValueError):
        zenoh_config(mode="bogus")
    with pytest.raises(ValueError):
        zenoh_config(lease_ms=0)


def test_free_port_is_bindable() -> None:
    import socket

    port = free_port()
    assert 0 < port < 65536
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", port))


# --------------------------------------------------------------------------------------------------
# Zenoh, in process
# --------------------------------------------------------------------------------------------------


def test_pubsub_between_two_sessions(pair: tuple[ZenohBus, ZenohBus, int]) -> None:
    a, b, _ = pair
    inbox: queue.Queue[tuple[str, bytes, bytes | None]] = queue.Queue()
    a.subscribe("t/ps/**", lambda k, p, att: inbox.put_nowait((k, p, att)))
    warm_up(b, "t/ps/warm", lambda: not inbox.empty())
    while not inbox.empty():
        inbox.get_nowait()

    b.publish("t/ps/robot/1/plan", b"hello", reliable=True)
    b.publish("t/ps/robot/2/plan", b"best-effort", reliable=False)
    got = {inbox.get(timeout=2.0) for _ in range(2)}
    assert got == {
        ("t/ps/robot/1/plan", b"hello", None),
        ("t/ps/robot/2/plan", b"best-effort", None),
    }
    assert b.counters()["msgs_out"] >= 2
    assert a.counters()["msgs_in"] >= 2


def test_big_messages_between_processes_map_no_shared_memory(
        pair: tuple[ZenohBus, ZenohBus, int]) -> None:
    """Messages over Zenoh's 3 KiB shared-memory threshold travel over the link: no pool of
    shared memory is made or mapped (with Zenoh's default, 20 KB puts mapped 34 MiB here)."""
    a, b, _ = pair

    def shared() -> set[str]:  # another test's session in this process may have mapped some
        return {m.split()[-1] for m in Path("/proc/self/maps").read_text().splitlines()
                if "/dev/shm/" in m}

    before = shared()
    inbox: queue.Queue[bytes] = queue.Queue()
    a.subscribe("t/big/**", lambda k, p, att: inbox.put_nowait(p))
    warm_up(b, "t/big/warm", lambda: not inbox.empty())
    payload = os.urandom(20_000)
    for _ in range(20):
        b.publish("t/big/x", payload, reliable=True)
    got = []
    while len(got) < 20:
        p = inbox.get(timeout=2.0)
        if p != b"warm":
            got.append(p)
    assert got == [payload] * 20
    assert shared() <= before, shared() - before


def test_block_publishing_loses_nothing(pair: tuple[ZenohBus, ZenohBus, int]) -> None:
    a, b, _ = pair
    n = 2000
    received: list[int] = []
    done = threading.Event()
    warm = threading.Event()

    def handler(key: str, payload: bytes, _att: bytes | None) -> None:
        if key.endswith("/warm"):
            warm.set()
            return
        received.append(int.from_bytes(payload[:4], "big"))
        if len(received) == n:
            done.set()

    a.subscribe("t/bulk/*", handler)
    warm_up(b, "t/bulk/warm", warm.is_set)

    filler = b"\x00" * 1020  # 1 KB messages
    t0 = time.perf_counter()
    for i in range(n):
        b.publish("t/bulk/data", i.to_bytes(4, "big") + filler, reliable=True)
    assert done.wait(10.0), f"only {len(received)} of {n} arrived"
    elapsed = time.perf_counter() - t0
    assert received == list(range(n)), "lost or reordered messages"
    print(f"\n{n} x 1 KB BLOCK messages in {elapsed * 1e3:.1f} ms ({n / elapsed:.0f} msg/s)")


def test_query_round_trip_and_no_queryable(pair: tuple[ZenohBus, ZenohBus, int]) -> None:
    a, b, _ = pair
    a.serve("t/q/echo/*", lambda key, payload: key.encode() + b"|" + (payload or b""))
    a.serve("t/q/boom", lambda key, payload: 1 / 0)
    a.serve("t/q/silent", lambda key, payload: None)

    assert wait_until(lambda: b.query("t/q/echo/x", b"ping", 1.0) is not None, 5.0)
    assert b.query("t/q/echo/abc", b"ping", 1.0) == b"t/q/echo/abc|ping"
    assert b.query("t/q/echo/abc", None, 1.0) == b"t/q/echo/abc|"

    times = []
    for i in range(200):
        t = time.perf_counter()
        assert b.query("t/q/echo/n", str(i).encode(), 1.0) == b"t/q/echo/n|" + str(i).encode()
        times.append(time.perf_counter() - t)
    times.sort()
    print(f"\nget round trip p50 {times[100] * 1e3:.3f} ms, p90 {times[180] * 1e3:.3f} ms")

    t = time.perf_counter()
    assert b.query("t/q/nobody/home", b"?", 2.0) is None
    assert time.perf_counter() - t < 0.5, "a get with no queryable should return at once"
    assert b.query("t/q/boom", b"", 2.0) is None  # error reply
    assert b.query("t/q/silent", b"", 2.0) is None  # queryable chose not to reply
    assert b.counters()["query_failures"] >= 3
    assert a.counters()["handler_errors"] == 1


def test_query_timeout_returns_none(pair: tuple[ZenohBus, ZenohBus, int]) -> None:
    a, b, _ = pair
    release = threading.Event()

    def slow(key: str, payload: bytes | None) -> bytes:
        release.wait(2.0)
        return b"late"

    a.serve("t/slow", slow)
    a.serve("t/fast", lambda k, p: b"ok")
    assert wait_until(lambda: b.query("t/fast", b"", 1.0) == b"ok", 5.0)
    try:
        t = time.perf_counter()
        assert b.query("t/slow", b"", 0.3) is None
        assert time.perf_counter() - t < 1.5
    finally:
        release.set()


def test_liveliness_join_and_leave_in_process(pair: tuple[ZenohBus, ZenohBus, int]) -> None:
    a, b, _ = pair
    early = b.declare_token("t/alive/early")
    w = Watcher()
    a.watch("t/alive/*", w.on_join, w.on_leave)
    w.expect("join", "t/alive/early", 5.0)  # history: tokens present before the watch

    late = b.declare_token("t/alive/late")
    w.expect("join", "t/alive/late", 5.0)
    t = time.monotonic()
    late.undeclare()
    left = w.expect("leave", "t/alive/late", 5.0)
    print(f"\nin-process liveliness leave after undeclare: {(left - t) * 1e3:.1f} ms")
    early.undeclare()
    w.expect("leave", "t/alive/early", 5.0)


def test_attachments_arrive(pair: tuple[ZenohBus, ZenohBus, int]) -> None:
    a, b, _ = pair
    inbox: queue.Queue[tuple[str, bytes, bytes | None]] = queue.Queue()
    a.subscribe("t/att/**", lambda k, p, att: inbox.put_nowait((k, p, att)))
    warm_up(b, "t/att/warm", lambda: not inbox.empty())
    while not inbox.empty():
        inbox.get_nowait()

    b.publish("t/att/x", b"payload", reliable=True, attachment=b"\x01meta")
    assert inbox.get(timeout=2.0) == ("t/att/x", b"payload", b"\x01meta")

    a.serve("t/att/q", lambda k, p, att: b"att=" + (att or b"-"), with_attachment=True)
    assert wait_until(lambda: b.query("t/att/q", b"", 1.0) is not None, 5.0)
    assert b.query("t/att/q", b"body", 1.0, attachment=b"xyz") == b"att=xyz"
    assert b.query("t/att/q", b"body", 1.0) == b"att=-"


def test_close_is_idempotent_and_use_after_close_raises() -> None:
    bus = ZenohBus(zenoh_config(listen=[]))
    bus.subscribe("t/c/**", lambda k, p, a: None)
    bus.serve("t/c/q", lambda k, p: b"")
    bus.watch("t/c/alive/*", lambda k: None, lambda k: None)
    bus.declare_token("t/c/alive/me")
    bus.publish("t/c/x", b"1")
    bus.close()
    bus.close()
    assert bus.closed
    with pytest.raises(BusClosedError):
        bus.publish("t/c/x", b"1")
    with pytest.raises(BusClosedError):
        bus.query("t/c/q", b"", 1.0)
    with ZenohBus(zenoh_config(listen=[])) as other:
        assert not other.closed
    assert other.closed


# --------------------------------------------------------------------------------------------------
# Zenoh, child processes
# --------------------------------------------------------------------------------------------------

CHILD_SCRIPT = """
import signal, sys, time
from miucb_world.kernel.zenoh_bus import ZenohBus, zenoh_config

def on_term(signum, frame):
    raise SystemExit(0)

signal.signal(signal.SIGTERM, on_term)
bus = ZenohBus(zenoh_config(connect=["tcp/127.0.0.1:{port}"]))
try:
    bus.subscribe("t/child/**", lambda key, payload, att: None)
    bus.declare_token("t/proc/{name}")
    print("READY", flush=True)
    while True:
        time.sleep(0.05)
finally:
    bus.close()
    print("CLOSED", flush=True)
"""


@pytest.mark.processes
def test_killed_process_leaves_within_one_second() -> None:
    port = free_port()
    with ZenohBus(zenoh_config(listen=[f"tcp/127.0.0.1:{port}"])) as bus:
        w = Watcher()
        bus.watch("t/proc/*", w.on_join, w.on_leave)
        proc = start_child(CHILD_SCRIPT.format(port=port, name="killed"))
        try:
            assert read_line(proc, 10.0) == "READY"
            w.expect("join", "t/proc/killed", 5.0)
            t = time.monotonic()
            os.kill(proc.pid, signal.SIGKILL)
            left = w.expect("leave", "t/proc/killed", 1.0)
            print(f"\nliveliness leave after SIGKILL: {(left - t) * 1e3:.1f} ms")
            assert left - t < 1.0
        finally:
            kill_by_pid(proc)


@pytest.mark.processes
def test_sigterm_closes_session_and_exits() -> None:
    port = free_port()
    with ZenohBus(zenoh_config(listen=[f"tcp/127.0.0.1:{port}"])) as bus:
        w = Watcher()
        bus.watch("t/proc/*", w.on_join, w.on_leave)
        proc = start_child(CHILD_SCRIPT.format(port=port, name="termed"))
        try:
            assert read_line(proc, 10.0) == "READY"
            w.expect("join", "t/proc/termed", 5.0)
            t = time.monotonic()
            os.kill(proc.pid, signal.SIGTERM)
            rc = proc.wait(timeout=5.0)
            elapsed = time.monotonic() - t
            assert proc.stdout is not None
            rest = proc.stdout.read()
            assert rc == 0
            assert "CLOSED" in rest
            w.expect("leave", "t/proc/termed", 2.0)
            print(f"\nchild exit after SIGTERM: {elapsed * 1e3:.0f} ms")
        finally:
            kill_by_pid(proc)


# --------------------------------------------------------------------------------------------------
# MemoryBus
# --------------------------------------------------------------------------------------------------

MATCH_CASES = [
    ("a/b/c", "a/b/c", True),
    ("a/b/c", "a/b/d", False),
    ("a/*/c", "a/b/c", True),
    ("a/*/c", "a/b/x/c", False),
    ("a/*", "a", False),
    ("a/*", "a/b", True),
    ("a/*", "a/b/c", False),
    ("a/**", "a", True),
    ("a/**", "a/b/c/d", True),
    ("a/**", "b/a", False),
    ("**", "x/y/z", True),
    ("a/**/z", "a/z", True),
    ("a/**/z", "a/b/c/z", True),
    ("a/**/z", "a/b/c/y", False),
    ("**/z", "a/b/z", True),
    ("*/b/**", "x/b", True),
    ("*/b/**", "x/c/b", False),
    ("a/*/c", "a/**", True),
    ("a/*/c", "*/b/*", True),
    ("a/*/c", "*/b/d", False),
    ("a/**/c", "**/b", False),
    ("a/**/c", "**/b/**", True),
    ("miucb/m1/robot/*/detections", "miucb/m1/robot/r3/detections", True),
    ("miucb/*/robot/*/plan", "miucb/m1/robot/r3/detections", False),
]


@pytest.mark.parametrize(("a", "b", "expected"), MATCH_CASES)
def test_keyexpr_intersection_agrees_with_zenoh(a: str, b: str, expected: bool) -> None:
    assert keyexpr_intersects(a, b) is expected
    assert keyexpr_intersects(b, a) is expected
    assert zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b)) is expected


def test_keyexpr_validation() -> None:
    for bad in ("", "/a", "a/", "a//b", "a/b*", "a/$*x", "a/#"):
        with pytest.raises(ValueError):
            keyexpr_intersects(bad, "a")


def test_memory_pubsub_wildcards() -> None:
    hub = MemoryHub()
    with MemoryBus(hub) as a, MemoryBus(hub) as b:
        got: dict[str, list[tuple[str, bytes, bytes | None]]] = {"one": [], "any": [], "mid": []}
        a.subscribe("m/robot/*/plan", lambda k, p, att: got["one"].append((k, p, att)))
        sub_any = a.subscribe("m/**", lambda k, p, att: got["any"].append((k, p, att)))
        b.subscribe("m/**/state", lambda k, p, att: got["mid"].append((k, p, att)))

        b.publish("m/robot/r1/plan", b"p1", reliable=False)
        b.publish("m/robot/r1/x/plan", b"p2")
        a.publish("m/robot/r2/state", b"s", attachment=b"att")
        a.publish("m/state", b"s0")
        b.publish("other/robot/r1/plan", b"nope")

        # synchronous: everything is delivered before publish returns
        assert got["one"] == [("m/robot/r1/plan", b"p1", None)]
        assert [k for k, _, _ in got["any"]] == [
            "m/robot/r1/plan",
            "m/robot/r1/x/plan",
            "m/robot/r2/state",
            "m/state",
        ]
        assert got["mid"] == [("m/robot/r2/state", b"s", b"att"), ("m/state", b"s0", None)]

        sub_any.undeclare()
        sub_any.undeclare()
        b.publish("m/robot/r9/plan", b"p9")
        assert len(got["any"]) == 4
        assert got["one"][-1][0] == "m/robot/r9/plan"
        assert a.counters()["msgs_in"] == 6
        assert b.counters()["msgs_out"] == 4


def test_memory_handler_errors_are_isolated() -> None:
    with MemoryBus() as bus:
        seen: list[str] = []

        def bad(key: str, payload: bytes, att: bytes | None) -> None:
            raise RuntimeError("boom")

        bus.subscribe("e/*", bad)
        bus.subscribe("e/*", lambda k, p, att: seen.append(k))
        bus.publish("e/x", b"")
        assert seen == ["e/x"]
        assert bus.counters()["handler_errors"] == 1


def test_memory_query_and_serve() -> None:
    hub = MemoryHub()
    with MemoryBus(hub) as server, MemoryBus(hub) as client:
        server.serve("w/step/*", lambda key, payload: key.encode() + b":" + (payload or b""))
        server.serve("w/silent/**", lambda key, payload: None)
        server.serve("w/att", lambda k, p, att: att, with_attachment=True)
        assert client.query("w/step/r1", b"act", 1.0) == b"w/step/r1:act"
        assert client.query("w/step/r1/extra", b"act", 1.0) is None
        assert client.query("w/silent/a/b", b"", 1.0) is None
        assert client.query("w/att", b"", 1.0, attachment=b"meta") == b"meta"
        assert client.query("nothing", b"", 1.0) is None
        server.close()
        assert client.query("w/step/r1", b"act", 1.0) is None


def test_memory_liveliness_history_and_leave_on_close() -> None:
    hub = MemoryHub()
    watcher_bus = MemoryBus(hub)
    robot = MemoryBus(hub)
    events: list[tuple[str, str]] = []
    try:
        robot.declare_token("alive/r1")
        robot.declare_token("elsewhere/r1")
        watcher_bus.watch(
            "alive/*",
            lambda k: events.append(("join", k)),
            lambda k: events.append(("leave", k)),
        )
        assert events == [("join", "alive/r1")]  # history
        token = robot.declare_token("alive/r2")
        token.undeclare()
        robot.close()
        robot.close()
        assert events == [
            ("join", "alive/r1"),
            ("join", "alive/r2"),
            ("leave", "alive/r2"),
            ("leave", "alive/r1"),
        ]
        with pytest.raises(BusClosedError):
            robot.publish("alive/r1", b"")
    finally:
        robot.close()
        watcher_bus.close()
