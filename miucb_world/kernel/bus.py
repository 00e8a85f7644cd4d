"""The Bus: the one interface every process speaks (publish, subscribe, serve, query,
liveliness), its shared pieces, and :class:`MemoryBus`, its in-process twin for tests and
`miucb simulate`.

Kept free of zenoh, so that the message models, the signing layer and the in-process runs load
without it; the Zenoh implementation is :mod:`miucb_world.kernel.zenoh_bus`. Handlers follow
that module's rules (they run on the bus's threads and must only hand the data over).
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable
from functools import cache, lru_cache
from typing import Protocol

__all__ = [
    "Bus",
    "BusClosedError",
    "Declaration",
    "MemoryBus",
    "MemoryHub",
    "keyexpr_intersects",
]

log = logging.getLogger(__name__)

# Handler types.
SubscribeHandler = Callable[[str, bytes, "bytes | None"], None]
"""handler(key, payload, attachment): runs on a Zenoh thread; must only enqueue."""
ServeHandler = Callable[..., "bytes | None"]
"""handler(key, payload) -> reply or None (and attachment as a third argument if asked for)."""
LivelinessHandler = Callable[[str], None]
"""on_join(key) / on_leave(key): runs on a Zenoh thread; must only enqueue."""
# a query's reply filter: the payload to return for a reply it accepts, None to wait for another
ReplyFilter = Callable[[bytes], "bytes | None"]

_COUNTER_NAMES = (
    "msgs_out",  # publications sent
    "bytes_out",  # payload bytes of publications sent
    "msgs_in",  # samples delivered to subscribe handlers
    "bytes_in",  # payload bytes of samples delivered
    "queries_out",  # queries sent
    "replies_in",  # successful replies received by query()
    "query_failures",  # query() calls that returned None (no reply, timeout or error reply)
    "queries_in",  # queries handled by serve handlers
    "replies_out",  # replies sent by serve handlers
    "liveliness_events",  # join/leave events delivered to watch handlers
    "handler_errors",  # exceptions raised by user handlers (logged, swallowed)
)


class BusClosedError(RuntimeError):
    """Raised when a closed bus is used."""


# --------------------------------------------------------------------------------------------------
# Shared pieces
# --------------------------------------------------------------------------------------------------


class Declaration:
    """Handle on something declared on a bus (subscriber, queryable, token, watch).

    ``undeclare()`` is idempotent; the bus undeclares whatever is left when it is closed.
    """

    __slots__ = ("kind", "keyexpr", "_undeclare", "_done", "_lock")

    def __init__(self, kind: str, keyexpr: str, undeclare: Callable[[], None]) -> None:
        self.kind = kind
        self.keyexpr = keyexpr
        self._undeclare = undeclare
        self._done = False
        self._lock = threading.RLock()

    @property
    def active(self) -> bool:
        return not self._done

    def undeclare(self) -> None:
        with self._lock:
            if self._done:
                return
            self._done = True
        try:
            self._undeclare()
        except Exception:  # noqa: BLE001 - undeclaring on a closed session is harmless
            log.debug("undeclare of %s %s failed", self.kind, self.keyexpr, exc_info=True)

    def __repr__(self) -> str:
        state = "active" if self.active else "undeclared"
        return f"<Declaration {self.kind} {self.keyexpr!r} {state}>"


class _Counters:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._values = dict.fromkeys(_COUNTER_NAMES, 0)

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._values[name] += n

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._values)


class Bus(Protocol):
    """The interface shared by :class:`ZenohBus` and :class:`MemoryBus`."""

    def publish(
        self, key: str, payload: bytes, reliable: bool = True, attachment: bytes | None = None
    ) -> None: ...

    def subscribe(self, keyexpr: str, handler: SubscribeHandler) -> Declaration: ...

    def serve(
        self, keyexpr: str, handler: ServeHandler, *, with_attachment: bool = False
    ) -> Declaration: ...

    def query(
        self,
        key: str,
        payload: bytes | None = None,
        timeout: float = 1.0,
        attachment: bytes | None = None,
        accept: ReplyFilter | None = None,
    ) -> bytes | None: ...

    def declare_token(self, key: str) -> Declaration: ...

    def watch(
        self, keyexpr: str, on_join: LivelinessHandler, on_leave: LivelinessHandler
    ) -> Declaration: ...

    def counters(self) -> dict[str, int]: ...

    def close(self) -> None: ...

    @property
    def closed(self) -> bool: ...


def _as_bytes(data: bytes | bytearray | memoryview | None) -> bytes | None:
    if data is None:
        return None
    return data if isinstance(data, bytes) else bytes(data)


# --------------------------------------------------------------------------------------------------
# In-memory
# --------------------------------------------------------------------------------------------------


@lru_cache(maxsize=4096)
def _chunks(keyexpr: str) -> tuple[str, ...]:
    if not keyexpr or keyexpr.startswith("/") or keyexpr.endswith("/"):
        raise ValueError(f"invalid key expression {keyexpr!r}")
    parts = tuple(keyexpr.split("/"))
    for part in parts:
        if not part:
            raise ValueError(f"invalid key expression {keyexpr!r}: empty chunk")
        if any(c in part for c in "#?"):
            raise ValueError(f"invalid key expression {keyexpr!r}: '#' and '?' are forbidden")
        if "*" in part and part not in ("*", "**"):
            raise ValueError(
                f"key expression {keyexpr!r}: only whole-chunk '*' and '**' wildcards are "
                "supported by MemoryBus"
            )
    return parts


@lru_cache(maxsize=4096)
def keyexpr_intersects(a: str, b: str) -> bool:
    """Whether two key expressions share at least one key, with Zenoh's chunk wildcards:
    ``*`` matches exactly one chunk, ``**`` matches any number of chunks (zero included).
    Sub-chunk wildcards (``$*``) are rejected with ``ValueError``."""
    ca, cb = _chunks(a), _chunks(b)

    @cache
    def go(i: int, j: int) -> bool:
        if i == len(ca) and j == len(cb):
            return True
        if i < len(ca) and ca[i] == "**" and (go(i + 1, j) or (j < len(cb) and go(i, j + 1))):
            return True
        if j < len(cb) and cb[j] == "**" and (go(i, j + 1) or (i < len(ca) and go(i + 1, j))):
            return True
        if i == len(ca) or j == len(cb):
            return False
        x, y = ca[i], cb[j]
        if x == "**" or y == "**":
            return False  # handled above
        return (x == y or x == "*" or y == "*") and go(i + 1, j + 1)

    return go(0, 0)


class MemoryHub:
    """The shared 'network' of :class:`MemoryBus` instances in one process."""

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.subscribers: list[tuple[str, SubscribeHandler, MemoryBus]] = []
        self.queryables: list[tuple[str, ServeHandler, bool, MemoryBus]] = []
        self.tokens: list[tuple[str, object]] = []
        self.watchers: list[tuple[str, LivelinessHandler, LivelinessHandler, MemoryBus]] = []


class MemoryBus:
    """In-process bus with the :class:`ZenohBus` interface. Delivery is synchronous: handlers run
    in the publishing (or querying, declaring, closing) thread before the call returns.

    Buses built on the same :class:`MemoryHub` see each other; ``MemoryBus()`` makes a private hub.
    ``reliable`` and ``timeout`` are accepted and ignored (nothing is ever lost or late).
    """

    def __init__(self, hub: MemoryHub | None = None) -> None:
        self.hub = hub if hub is not None else MemoryHub()
        self._closed = False
        self._lock = threading.RLock()
        self._counters = _Counters()
        self._declarations: list[Declaration] = []

    @property
    def closed(self) -> bool:
        return self._closed

    def counters(self) -> dict[str, int]:
        return self._counters.snapshot()

    def _check_open(self) -> None:
        if self._closed:
            raise BusClosedError("bus is closed")

    def _register(self, decl: Declaration) -> Declaration:
        with self._lock:
            self._declarations = [d for d in self._declarations if d.active]
            self._declarations.append(decl)
        return decl

    def _remove(self, items: list, entry: object) -> None:
        with self.hub.lock, contextlib.suppress(ValueError):
            items.remove(entry)

    # -- publish / subscribe -------------------------------------------------------------------

    def publish(
        self,
        key: str,
        payload: bytes,
        reliable: bool = True,
        attachment: bytes | None = None,
    ) -> None:
        self._check_open()
        _chunks(key)
        data = _as_bytes(payload)
        att = _as_bytes(attachment)
        with self.hub.lock:
            targets = [
                (k, h, b) for (k, h, b) in self.hub.subscribers if keyexpr_intersects(k, key)
            ]
        self._counters.add("msgs_out")
        self._counters.add("bytes_out", len(data))
        for keyexpr, handler, bus in targets:
            bus._counters.add("msgs_in")
            bus._counters.add("bytes_in", len(data))
            try:
                handler(key, data, att)
            except Exception:
                bus._counters.add("handler_errors")
                log.exception("subscribe handler for %s failed", keyexpr)

    def subscribe(self, keyexpr: str, handler: SubscribeHandler) -> Declaration:
        self._check_open()
        _chunks(keyexpr)
        entry = (keyexpr, handler, self)
        with self.hub.lock:
            self.hub.subscribers.append(entry)
        return self._register(
            Declaration("subscriber", keyexpr, lambda: self._remove(self.hub.subscribers, entry))
        )

    # -- query / serve ------------------------------------------------------------------------

    def serve(
        self, keyexpr: str, handler: ServeHandler, *, with_attachment: bool = False
    ) -> Declaration:
        self._check_open()
        _chunks(keyexpr)
        entry = (keyexpr, handler, with_attachment, self)
        with self.hub.lock:
            self.hub.queryables.append(entry)
        return self._register(
            Declaration("queryable", keyexpr, lambda: self._remove(self.hub.queryables, entry))
        )

    def query(
        self,
        key: str,
        payload: bytes | None = None,
        timeout: float = 1.0,
        attachment: bytes | None = None,
        accept: ReplyFilter | None = None,
    ) -> bytes | None:
        """First non-``None`` reply of the matching queryables (that `accept` takes, if given),
        in declaration order; ``None`` if none matches or answers. A handler that raises counts
        as an error reply."""
        self._check_open()
        if timeout <= 0:
            raise ValueError("timeout must be positive")
        data, att = _as_bytes(payload), _as_bytes(attachment)
        with self.hub.lock:
            targets = [q for q in self.hub.queryables if keyexpr_intersects(q[0], key)]
        self._counters.add("queries_out")
        for keyexpr, handler, with_att, bus in targets:
            bus._counters.add("queries_in")
            try:
                result = handler(key, data, att) if with_att else handler(key, data)
            except Exception:
                bus._counters.add("handler_errors")
                log.exception("serve handler for %s failed", keyexpr)
                continue
            if result is not None:
                bus._counters.add("replies_out")
                self._counters.add("replies_in")
                if accept is None:
                    return _as_bytes(result)
                taken = accept(_as_bytes(result))
                if taken is not None:
                    return taken
        self._counters.add("query_failures")
        return None

    # -- liveliness ---------------------------------------------------------------------------

    def _notify(self, key: str, joined: bool) -> None:
        with self.hub.lock:
            targets = [w for w in self.hub.watchers if keyexpr_intersects(w[0], key)]
        for keyexpr, on_join, on_leave, bus in targets:
            bus._counters.add("liveliness_events")
            try:
                (on_join if joined else on_leave)(key)
            except Exception:
                bus._counters.add("handler_errors")
                log.exception("watch handler for %s failed", keyexpr)

    def declare_token(self, key: str) -> Declaration:
        self._check_open()
        _chunks(key)
        entry = (key, object())
        with self.hub.lock:
            self.hub.tokens.append(entry)
        self._notify(key, True)

        def undeclare() -> None:
            with self.hub.lock:
                present = entry in self.hub.tokens
                if present:
                    self.hub.tokens.remove(entry)
            if present:
                self._notify(key, False)

        return self._register(Declaration("token", key, undeclare))

    def watch(
        self, keyexpr: str, on_join: LivelinessHandler, on_leave: LivelinessHandler
    ) -> Declaration:
        self._check_open()
        _chunks(keyexpr)
        entry = (keyexpr, on_join, on_leave, self)
        with self.hub.lock:
            self.hub.watchers.append(entry)
            existing = [k for (k, _) in self.hub.tokens if keyexpr_intersects(keyexpr, k)]
        for key in existing:
            self._counters.add("liveliness_events")
            try:
                on_join(key)
            except Exception:
                self._counters.add("handler_errors")
                log.exception("watch handler for %s failed", keyexpr)
        return self._register(
            Declaration("watch", keyexpr, lambda: self._remove(self.hub.watchers, entry))
        )

    # -- lifetime -----------------------------------------------------------------------------

    def close(self) -> None:
        """Undeclare everything (other buses' watchers see this bus's tokens leave). Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            decls, self._declarations = self._declarations, []
        for decl in reversed(decls):
            decl.undeclare()

    def __enter__(self) -> MemoryBus:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<MemoryBus {'closed' if self._closed else 'open'}>"

