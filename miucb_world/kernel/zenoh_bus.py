"""Message transport for robot processes: a thin layer over Eclipse Zenoh.

:class:`ZenohBus` wraps one Zenoh session (peer mode on loopback by default) behind the
:class:`~miucb_world.kernel.bus.Bus` interface, which :class:`~miucb_world.kernel.bus.MemoryBus`
shares inside one process. This is the only kernel module that imports zenoh.

Rules that come from measurements of zenoh 1.10.2 on this machine (docs/architecture.md, "Zenoh"):

* Handlers given to :meth:`ZenohBus.subscribe`, :meth:`ZenohBus.serve` and :meth:`ZenohBus.watch`
  run on Zenoh's threads. A subscriber or watch handler must only hand the data over (for instance
  ``queue.put_nowait``) and return; it must never block or compute. A ``serve`` handler computes the
  reply on that thread, so keeping it quick is the caller's job. Exceptions raised by a handler are
  logged and counted, never propagated.
* Callback subscribers, queryables and liveliness subscribers that are still declared when the
  interpreter exits hang the process for ever, and ``atexit`` is too late. Always close the bus in a
  ``finally`` block or a ``with`` statement, and turn SIGTERM into ``SystemExit`` (see
  :func:`exit_on_sigterm`) so that the ``finally`` runs.
* Never fork a process that has opened a session; start robots with ``subprocess`` or the ``spawn``
  start method.
* ``reliable=True`` publishes with congestion control BLOCK (nothing is dropped under load);
  ``reliable=False`` uses DROP, which suits data where only the newest value matters.
"""

from __future__ import annotations

import contextlib
import json
import logging
import signal
import socket
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import zenoh

from .bus import (
    BusClosedError,
    Declaration,
    LivelinessHandler,
    ReplyFilter,
    ServeHandler,
    SubscribeHandler,
    _as_bytes,
    _Counters,
)

__all__ = [
    "ZenohBus",
    "exit_on_sigterm",
    "free_port",
    "open_bus",
    "zenoh_config",
]

log = logging.getLogger(__name__)

MSGPACK_ENCODING = "application/msgpack"


# --------------------------------------------------------------------------------------------------
# Configuration helpers
# --------------------------------------------------------------------------------------------------


def free_port() -> int:
    """Return a TCP port on 127.0.0.1 that was free at the time of the call.

    The port is released before returning, so another process may take it in the meantime; good
    enough for tests and for picking a world-server port on a single machine.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


# A session whose connect endpoint goes away (a world exits or is restarted, one mission ends and
# the next starts) is reconnected by Zenoh itself, by default after 1, 2, then 4 s (measured: a
# peer or client is back 3.8 s after its endpoint returns). On loopback a try costs nothing, so
# every session that connects somewhere tries every 0.1-0.25 s.
RECONNECT = {"period_init_ms": 100, "period_max_ms": 250, "period_increase_factor": 1.5}


def zenoh_config(
    mode: str = "peer",
    listen: Sequence[str] | None = ("tcp/127.0.0.1:0",),
    connect: Sequence[str] = (),
    gossip: bool = True,
    multicast: bool = False,
    lease_ms: int | None = None,
) -> zenoh.Config:
    """Build a Zenoh configuration from explicit JSON5 insertions.

    Args:
        mode: ``"peer"``, ``"client"`` or ``"router"``.
        listen: endpoints to listen on. The default listens on loopback only with an OS-chosen port
            (Zenoh's own defaults listen on every interface, hence the explicit value). An empty
            sequence listens nowhere. ``None`` is taken as the default, not as Zenoh's default.
        connect: endpoints to connect to (for instance the world server's ``tcp/127.0.0.1:PORT``).
            A peer whose endpoint is not up yet keeps retrying in the background, and one whose
            endpoint went away reconnects within `RECONNECT`'s period once it returns.
        gossip: gossip scouting, so that peers learn of each other through the peers they are
            connected to and mesh directly (``to_peer: "greater-zid"`` avoids duplicate links).
        multicast: multicast scouting (finds nothing on this machine's loopback; off by default).
        lease_ms: transport lease (Zenoh's default is 10 000 ms). A hung peer and its liveliness
            tokens are noticed after this time; a killed process is noticed at once anyway. The
            lease that counts is the one the *hung* process advertised (measured: watched process
            at 1000 ms and watcher at the default -> 1.0 s; the reverse -> 10 s), so give the same
            value to every process.

    Raises:
        ValueError: for a mode Zenoh does not know, or a non-positive lease.
        zenoh.ZError: if Zenoh rejects a value.
    """
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"unknown zenoh mode {mode!r}")
    if lease_ms is not None and int(lease_ms) <= 0:
        raise ValueError("lease_ms must be positive")
    listen_eps = ["tcp/127.0.0.1:0"] if listen is None else [str(e) for e in listen]
    connect_eps = [str(e) for e in connect]

    cfg = zenoh.Config()

    def put(key: str, value: Any) -> None:
        cfg.insert_json5(key, json.dumps(value))

    put("mode", mode)
    put("listen/endpoints", listen_eps)
    put("connect/endpoints", connect_eps)
    if connect_eps:
        put("connect/retry", RECONNECT)
    put("scouting/multicast/enabled", bool(multicast))
    put("scouting/multicast/listen", bool(multicast))
    put("scouting/gossip/enabled", bool(gossip))
    if gossip:
        put("scouting/gossip/autoconnect", {"router": [], "peer": ["router", "peer"]})
        put(
            "scouting/gossip/autoconnect_strategy",
            {"peer": {"to_router": "always", "to_peer": "greater-zid"}},
        )
    if lease_ms is not None:
        put("transport/link/tx/lease", int(lease_ms))
    # No shared memory: Zenoh's default puts every message of 3 KiB or more between processes
    # of one machine into a 16 MiB shared pool per sender, which each receiver maps, so every
    # process's RSS grew by up to 16 MiB per peer it heard from, and again for a restarted
    # peer's new pool (docs/results.md, "Soak"). Robots on their own computers never share
    # memory: on loopback the bytes now travel as between hosts.
    put("transport/shared_memory/enabled", False)
    return cfg


def exit_on_sigterm() -> None:
    """Make SIGTERM raise ``SystemExit`` in the main thread so that ``finally``/``with`` blocks run
    and the bus gets closed. Call it from the main thread."""

    def _raise(signum: int, _frame: object) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, _raise)


# --------------------------------------------------------------------------------------------------
# Zenoh
# --------------------------------------------------------------------------------------------------


class ZenohBus:
    """One Zenoh session with cached publishers and counted traffic.

    Use it as a context manager, or call :meth:`close` in ``finally``: a bus left open at
    interpreter exit hangs the process. ``close`` is idempotent and safe to reach from a SIGTERM
    handler that raises ``SystemExit``.

    Args:
        config: a :class:`zenoh.Config`, by default ``zenoh_config()`` (loopback peer).
        encoding: encoding attached to publications, queries and replies.
        reliable_priority: Zenoh priority for ``reliable=True`` publications.
        best_effort_priority: Zenoh priority for ``reliable=False`` publications.
            Ordering only holds within one priority, so the two kinds may overtake each other.
    """

    def __init__(
        self,
        config: zenoh.Config | None = None,
        *,
        encoding: str | None = MSGPACK_ENCODING,
        reliable_priority: zenoh.Priority = zenoh.Priority.DATA_HIGH,
        best_effort_priority: zenoh.Priority = zenoh.Priority.DATA,
    ) -> None:
        self._encoding = zenoh.Encoding(encoding) if encoding else None
        self._reliable_priority = reliable_priority
        self._best_effort_priority = best_effort_priority
        self._lock = threading.RLock()
        self._closed = False
        self._counters = _Counters()
        self._publishers: dict[tuple[str, bool], zenoh.Publisher] = {}
        self._declarations: list[Declaration] = []
        self._session = zenoh.open(config if config is not None else zenoh_config())

    # -- introspection -------------------------------------------------------------------------

    @property
    def session(self) -> zenoh.Session:
        """The underlying session (for what this class does not wrap)."""
        return self._session

    @property
    def zid(self) -> str:
        return str(self._session.zid())

    @property
    def closed(self) -> bool:
        return self._closed

    def peers(self) -> list[str]:
        """Zenoh ids of the peers this session has a transport to."""
        self._check_open()
        return [str(z) for z in self._session.info.peers_zid()]

    def counters(self) -> dict[str, int]:
        """A snapshot of the traffic counters (see ``_COUNTER_NAMES`` for their meaning)."""
        return self._counters.snapshot()

    def _check_open(self) -> None:
        if self._closed:
            raise BusClosedError("bus is closed")

    def _register(self, decl: Declaration) -> Declaration:
        with self._lock:
            if self._closed:
                decl.undeclare()
                raise BusClosedError("bus is closed")
            self._declarations = [d for d in self._declarations if d.active]
            self._declarations.append(decl)
        return decl

    # -- publish / subscribe -------------------------------------------------------------------

    def _publisher(self, key: str, reliable: bool) -> zenoh.Publisher:
        cache_key = (key, reliable)
        pub = self._publishers.get(cache_key)
        if pub is not None:
            return pub
        with self._lock:
            self._check_open()
            pub = self._publishers.get(cache_key)
            if pub is None:
                pub = self._session.declare_publisher(
                    key,
                    encoding=self._encoding,
                    congestion_control=(
                        zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP
                    ),
                    priority=self._reliable_priority if reliable else self._best_effort_priority,
                )
                self._publishers[cache_key] = pub
        return pub

    def publish(
        self,
        key: str,
        payload: bytes,
        reliable: bool = True,
        attachment: bytes | None = None,
    ) -> None:
        """Publish ``payload`` on the concrete key ``key``.

        ``reliable=True``: congestion control BLOCK and a higher priority (may block the caller
        while the link is congested; nothing is dropped). ``reliable=False``: DROP under congestion.
        One publisher is declared per (key, reliable) and reused.
        """
        self._check_open()
        data = _as_bytes(payload)
        pub = self._publisher(key, reliable)
        if attachment is None:
            pub.put(data)
        else:
            pub.put(data, attachment=_as_bytes(attachment))
        self._counters.add("msgs_out")
        self._counters.add("bytes_out", len(data))

    def subscribe(self, keyexpr: str, handler: SubscribeHandler) -> Declaration:
        """Call ``handler(key, payload, attachment)`` for every publication matching ``keyexpr``.

        The handler runs on a Zenoh thread (serialised per subscription): it must only enqueue.
        """
        self._check_open()
        counters = self._counters

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            try:
                payload = sample.payload.to_bytes()
                att = sample.attachment
                counters.add("msgs_in")
                counters.add("bytes_in", len(payload))
                handler(str(sample.key_expr), payload, None if att is None else att.to_bytes())
            except Exception:
                counters.add("handler_errors")
                log.exception("subscribe handler for %s failed", keyexpr)

        sub = self._session.declare_subscriber(keyexpr, on_sample)
        return self._register(Declaration("subscriber", keyexpr, sub.undeclare))

    # -- query / serve ------------------------------------------------------------------------

    def serve(
        self, keyexpr: str, handler: ServeHandler, *, with_attachment: bool = False
    ) -> Declaration:
        """Declare a queryable: ``handler(key, payload)`` returns the reply bytes, or ``None``
        for no reply (the querier then gets ``None``). With ``with_attachment=True`` the handler
        is called as ``handler(key, payload, attachment)``. An exception becomes an error reply.

        The handler runs on a Zenoh thread; keeping it quick is the caller's job.
        """
        self._check_open()
        counters = self._counters
        encoding = self._encoding

        def on_query(query: zenoh.Query) -> None:
            try:
                counters.add("queries_in")
                key = str(query.key_expr)
                qp = query.payload
                payload = None if qp is None else qp.to_bytes()
                try:
                    if with_attachment:
                        qa = query.attachment
                        result = handler(key, payload, None if qa is None else qa.to_bytes())
                    else:
                        result = handler(key, payload)
                except Exception as exc:
                    counters.add("handler_errors")
                    log.exception("serve handler for %s failed", keyexpr)
                    query.reply_err(f"{type(exc).__name__}: {exc}".encode())
                    return
                if result is not None:
                    query.reply(query.key_expr, _as_bytes(result), encoding=encoding)
                    counters.add("replies_out")
            except Exception:
                log.exception("answering a query on %s failed", keyexpr)
            finally:
                # Finalise now rather than whenever Python collects the object, so that the
                # querier is not left waiting for its timeout.
                with contextlib.suppress(Exception):
                    query.drop()

        qbl = self._session.declare_queryable(keyexpr, on_query)
        return self._register(Declaration("queryable", keyexpr, qbl.undeclare))

    def query(
        self,
        key: str,
        payload: bytes | None = None,
        timeout: float = 1.0,
        attachment: bytes | None = None,
        accept: ReplyFilter | None = None,
    ) -> bytes | None:
        """Send a query and return the first successful reply's payload (with `accept`, the
        first reply it accepts, transformed: every reply is delivered, unconsolidated, so a
        forgery answering first or last cannot hide the genuine one).

        Returns ``None`` if no queryable matches (at once), on timeout, or on an error reply.
        Blocks the calling thread for at most about ``timeout`` seconds.
        """
        self._check_open()
        if timeout <= 0:
            raise ValueError("timeout must be positive")
        kwargs: dict[str, Any] = {"timeout": float(timeout)}
        if payload is not None:
            kwargs["payload"] = _as_bytes(payload)
            if self._encoding is not None:
                kwargs["encoding"] = self._encoding
        if attachment is not None:
            kwargs["attachment"] = _as_bytes(attachment)
        if accept is not None:
            kwargs["consolidation"] = zenoh.ConsolidationMode.NONE
        self._counters.add("queries_out")
        try:
            replies = self._session.get(key, **kwargs)
            for reply in replies:
                sample = reply.ok
                if sample is not None:
                    self._counters.add("replies_in")
                    data = sample.payload.to_bytes()
                    if accept is None:
                        return data
                    taken = accept(data)
                    if taken is not None:
                        return taken
                err = reply.err
                if err is not None:
                    log.debug("query %s: error reply %r", key, err.payload.to_bytes()[:200])
        except zenoh.ZError:
            if self._closed:
                raise BusClosedError("bus closed during query") from None
            log.warning("query %s failed", key, exc_info=True)
        self._counters.add("query_failures")
        return None

    # -- liveliness ---------------------------------------------------------------------------

    def declare_token(self, key: str) -> Declaration:
        """Declare a liveliness token on ``key``; it vanishes when undeclared, when the bus closes,
        or (seen by others) when the process dies."""
        self._check_open()
        token = self._session.liveliness().declare_token(key)
        return self._register(Declaration("token", key, token.undeclare))

    def watch(
        self, keyexpr: str, on_join: LivelinessHandler, on_leave: LivelinessHandler
    ) -> Declaration:
        """Report liveliness tokens matching ``keyexpr``: ``on_join(key)`` for each token already
        present (shortly after the call, asynchronously) and each new one, ``on_leave(key)`` when
        one disappears. Handlers run on a Zenoh thread: they must only enqueue."""
        self._check_open()
        counters = self._counters

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                counters.add("liveliness_events")
                key = str(sample.key_expr)
                if sample.kind == zenoh.SampleKind.PUT:
                    on_join(key)
                else:
                    on_leave(key)
            except Exception:
                counters.add("handler_errors")
                log.exception("watch handler for %s failed", keyexpr)

        sub = self._session.liveliness().declare_subscriber(keyexpr, on_sample, history=True)
        return self._register(Declaration("watch", keyexpr, sub.undeclare))

    # -- lifetime -----------------------------------------------------------------------------

    def close(self) -> None:
        """Undeclare everything and close the session. Idempotent; never raises.

        Call it from the owning thread (``finally``/``with``), not from inside a bus handler.
        """
        # RLock: a SIGTERM handler raising SystemExit may re-enter from the same thread.
        with self._lock:
            if self._closed:
                return
            self._closed = True
            decls, self._declarations = self._declarations, []
            pubs, self._publishers = list(self._publishers.values()), {}
        for decl in reversed(decls):
            decl.undeclare()
        for pub in pubs:
            with contextlib.suppress(Exception):
                pub.undeclare()
        try:
            self._session.close()
        except Exception:  # noqa: BLE001
            log.warning("closing the zenoh session failed", exc_info=True)

    def __enter__(self) -> ZenohBus:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"<ZenohBus {state} zid={self._session.zid()}>"


def open_bus(
    config: zenoh.Config,
    *,
    timeout: float = 0.0,
    retry: float = 0.2,
    waiting: Callable[[Exception], None] | None = None,
) -> ZenohBus:
    """``ZenohBus(config)``, tried again every `retry` seconds for up to `timeout` seconds while
    Zenoh refuses to open it: a client session does not open while none of its routers answers
    (a peer does, and connects in the background). `waiting(error)` is called at the first
    refusal; the last refusal is raised (``zenoh.ZError``) once `timeout` has passed."""
    end = time.monotonic() + max(0.0, timeout)
    while True:
        try:
            return ZenohBus(config)
        except zenoh.ZError as e:
            if time.monotonic() + retry > end:
                raise
            if waiting is not None:
                waiting(e)
                waiting = None
            time.sleep(retry)
