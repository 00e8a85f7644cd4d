"""Signed team traffic: every message a mission's process sends carries a signature by its
identity's key (see :mod:`miucb_world.kernel.keys`), and every one it receives is verified before
it touches state.

Signatures. :class:`SignedBus` wraps any :class:`~miucb_world.kernel.bus.Bus`. It signs every
publication and query it sends, and every reply it serves, with its identity's own Ed25519
private key, over a SHA-256 digest of (kind, key expression, sender, sequence number, payload);
replies also bind the query's (sender, sequence), so a reply cannot be replayed to another
query. Receivers verify with the sender's public key from the mission's signed roster. The
signature travels in the Zenoh attachment of publications and queries; the Bus interface has no
reply attachments, so a reply carries it in a small envelope in front of the payload (only
`SignedBus` ever sees it).
Inbound, it verifies before the application's handler runs and rejects, counts and logs
(once per kind):

* ``auth:oversize``: a payload over the size limit (checked first, before any hashing);
* ``auth:unsigned``: no attachment, or not one of ours;
* ``auth:wrong-sender``: the claimed sender may not write there (``robot/<id>/...`` only from
  robot ``<id>``, ``world/...`` only from the world, ``control/...`` only from an
  operator with the fault role;
  ``world/step/<r>`` may be queried only by robot ``<r>``; a robot's outbox and belief only by
  the team's robots), or is not in the roster at all;
* ``auth:revoked``: the claimed sender is revoked in the newest roster this process holds;
* ``auth:forged``: the signature does not verify with the claimed sender's public key (say, a
  message signed with red's key that claims to be green or the world);
* ``auth:replayed``: a (sender, sequence number) already seen, older than the replay window
  behind the newest one seen from that sender, or more than the window away from this host's
  clock.

Sequence numbers are per sender, strictly increasing, and start from the wall clock in
microseconds (``max(last + 1, now_us)``), so a restarted process (``--rejoin``, ``--resume``)
carries on above everything it signed before. Hosts' clocks must agree to within the replay
window (:data:`REPLAY_WINDOW_S`, 60 s).

Revocation. Every SignedBus also listens on ``control/roster`` for a newer roster (serial
higher than its own) signed by the mission's authority (``miucb keys revoke``), takes it, and
from then on refuses the revoked identities' messages; one that does not verify is counted as
``auth:roster``; an older or equal one is ignored.

Liveliness tokens are not signed (Zenoh gives them no attachment), so a token alone never
makes a robot present (docs/security.md).
"""

from __future__ import annotations

import hashlib
import logging
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from .bus import Bus, Declaration, LivelinessHandler, ServeHandler, SubscribeHandler
from .keys import MAX_ROSTER, KeyFileError, Keyring, Roster
from .wire import MAX_PAYLOAD, ProtocolError

log = logging.getLogger("miucb.security")

REPLAY_WINDOW_S = 60.0
MAX_REPLY = 64 << 20  # a belief snapshot of a 4,000,000-cell map
MAX_SENDER = 64

_MAGIC = b"MIUCBSIG2"
_REPLY_MAGIC = b"MIUCBREP2"
_DOMAIN = b"miucb-sig/2\x00"
_SIG = 64
ROSTER_TOPIC = "control/roster"
_PUB, _QUERY, _REPLY = b"P", b"Q", b"R"


# ---- signing and verifying -----------------------------------------------------------------------

_seq_lock = threading.Lock()
_seq_last = 0


def next_seq() -> int:
    """A process-wide strictly increasing sequence number: max(last + 1, now in microseconds)."""
    global _seq_last
    with _seq_lock:
        _seq_last = max(_seq_last + 1, time.time_ns() // 1000)
        return _seq_last


def digest(kind: bytes, keyexpr: str, sender: str, seq: int, payload: bytes | None,
           bound: tuple[str, int] | None = None) -> bytes:
    """What is signed: the domain and a SHA-256 digest of the message's fields (so a large
    payload is hashed once, never copied to be signed)."""
    h = hashlib.sha256(_DOMAIN)
    k = keyexpr.encode()
    s = sender.encode()
    body = payload or b""
    h.update(kind + struct.pack(">I", len(k)) + k + struct.pack(">B", len(s)) + s
             + struct.pack(">Q", seq))
    if bound is not None:
        b = bound[0].encode()
        h.update(struct.pack(">B", len(b)) + b + struct.pack(">Q", bound[1]))
    h.update(struct.pack(">Q", len(body)))
    h.update(body)
    return _DOMAIN + h.digest()


def sign(key: Ed25519PrivateKey, kind: bytes, keyexpr: str, sender: str, seq: int,
         payload: bytes | None, bound: tuple[str, int] | None = None) -> bytes:
    """The 64-byte Ed25519 signature of one message."""
    return key.sign(digest(kind, keyexpr, sender, seq, payload, bound))


def make_attachment(kind: bytes, sender: str, seq: int, sig: bytes) -> bytes:
    s = sender.encode()
    return _MAGIC + kind + struct.pack(">B", len(s)) + s + struct.pack(">Q", seq) + sig


def parse_attachment(att: bytes | None) -> tuple[bytes, str, int, bytes] | None:
    """(kind, sender, seq, signature) of one of our attachments, or None."""
    if att is None or len(att) > 256 or not att.startswith(_MAGIC):
        return None
    i = len(_MAGIC)
    try:
        kind = att[i:i + 1]
        n = att[i + 1]
        sender = att[i + 2:i + 2 + n].decode()
        (seq,) = struct.unpack(">Q", att[i + 2 + n:i + 10 + n])
        sig = att[i + 10 + n:]
    except (IndexError, UnicodeDecodeError, struct.error):
        return None
    if kind not in (_PUB, _QUERY, _REPLY) or len(sig) != _SIG or not 0 < n <= MAX_SENDER:
        return None
    return kind, sender, seq, sig


def wrap_reply(att: bytes, payload: bytes) -> bytes:
    return _REPLY_MAGIC + struct.pack(">H", len(att)) + att + payload


def unwrap_reply(data: bytes) -> tuple[bytes | None, bytes]:
    """(attachment, payload) of a reply envelope; (None, data) if it is not one."""
    m = len(_REPLY_MAGIC)
    if not data.startswith(_REPLY_MAGIC) or len(data) < m + 2:
        return None, data
    (n,) = struct.unpack(">H", data[m:m + 2])
    if len(data) < m + 2 + n:
        return None, data
    return data[m + 2:m + 2 + n], data[m + 2 + n:]


class ReplayWindow:
    """Per-sender replay protection: a (sender, seq) is accepted once, and only if it is within
    `window_us` of both the newest sequence number seen from that sender and this host's clock
    (sequence numbers are microseconds of the sender's clock), and, given the key expression,
    newer than the last one accepted from that sender on that key: each process sends on a key
    from one thread, and Zenoh keeps one publisher's order, so an older one on the same key is
    a replay of a message this receiver missed (say, from before it subscribed)."""

    def __init__(self, window_s: float = REPLAY_WINDOW_S, max_tracked: int = 200_000):
        self.window = int(window_s * 1e6)
        self.max_tracked = max_tracked
        self._lock = threading.Lock()
        self._hi: dict[str, int] = {}
        self._floor: dict[str, int] = {}
        self._seen: dict[str, set[int]] = {}
        self._order: dict[str, deque[int]] = {}
        self._last_on: dict[tuple[str, str], int] = {}

    def accept(self, sender: str, seq: int, now_us: int | None = None,
               key: str | None = None) -> str | None:
        """None if fresh (and now recorded as seen), else why it is refused."""
        now = time.time_ns() // 1000 if now_us is None else now_us
        with self._lock:
            if seq > now + self.window:
                return f"sequence number {seq} is from the future (clock skew beyond the window)"
            if key is not None and seq <= self._last_on.get((sender, key), 0):
                return f"sequence number {seq} of {sender} is not newer than its last on {key}"
            hi = self._hi.get(sender, 0)
            floor = max(hi - self.window, now - self.window, self._floor.get(sender, 0))
            if seq <= floor:
                return f"sequence number {seq} of {sender} is older than the replay window"
            seen = self._seen.setdefault(sender, set())
            if seq in seen:
                return f"sequence number {seq} of {sender} was already seen"
            seen.add(seq)
            order = self._order.setdefault(sender, deque())
            order.append(seq)
            if seq > hi:
                self._hi[sender] = seq
            if key is not None:
                self._last_on[(sender, key)] = seq
            lo = max(self._hi[sender] - self.window, now - self.window)
            while order and (order[0] <= lo or len(order) > self.max_tracked):
                old = order.popleft()
                seen.discard(old)
                if old > lo:  # evicted while still inside the window: nothing older is accepted
                    self._floor[sender] = max(self._floor.get(sender, 0), old)
            return None


RejectHandler = Callable[[ProtocolError], None]
RefusedHandler = Callable[[str, bytes, ProtocolError], None]


class Verifier:
    """Checks signed messages of one mission (used by SignedBus, and by monitors)."""

    def __init__(self, keyring: Keyring, window_s: float = REPLAY_WINDOW_S):
        self.keyring = keyring
        self.window_s = window_s

    def window(self) -> ReplayWindow:
        return ReplayWindow(self.window_s)

    def check(self, kind: bytes, key: str, payload: bytes | None, att: bytes | None,
              window: ReplayWindow | None, bound: tuple[str, int] | None = None,
              max_bytes: int = MAX_PAYLOAD) -> tuple[str, int]:
        """(sender, seq) of a genuine message; raises ProtocolError("auth:...") otherwise."""
        size = 0 if payload is None else len(payload)
        if size > max_bytes:
            raise ProtocolError("auth:oversize", f"{size} bytes on {key} exceed {max_bytes}")
        parsed = parse_attachment(att)
        if parsed is None or parsed[0] != kind:
            raise ProtocolError("auth:unsigned", f"no valid signature on {key}")
        _, sender, seq, sig = parsed
        public = self.keyring.public_key(sender)
        if public is None:
            raise ProtocolError("auth:wrong-sender", f"unknown sender {sender!r} on {key}")
        if kind == _QUERY:
            allowed = self.keyring.may_query(sender, key)
        else:
            allowed = self.keyring.may_write(sender, key)
        if not allowed:
            raise ProtocolError("auth:wrong-sender", f"{sender} may not write to {key}")
        if self.keyring.revoked(sender):  # before the signature: a revoked key costs no verify
            raise ProtocolError("auth:revoked", f"{sender} is revoked (on {key})")
        try:
            public.verify(sig, digest(kind, key, sender, seq, payload, bound))
        except InvalidSignature:
            raise ProtocolError("auth:forged", f"bad signature of {sender} on {key}") from None
        if window is not None:
            why = window.accept(sender, seq, key=key)
            if why is not None:
                raise ProtocolError("auth:replayed", f"{why} (on {key})")
        return sender, seq

    def check_sample(self, key: str, payload: bytes | None, att: bytes | None,
                     window: ReplayWindow | None = None) -> str | None:
        """For monitors: None if the publication verifies, else why not."""
        try:
            self.check(_PUB, key, payload, att, window, max_bytes=MAX_REPLY)
        except ProtocolError as e:
            return f"{e.kind}: {e.reason}"
        return None


def monitor_verifier(roster: Roster, mission: str | None = None,
                     robots: Iterable[str] | None = None
                     ) -> Callable[[str, bytes | None, bytes | None], str | None]:
    """`verify(key, payload, attachment)` for `miucb monitor --keys DIR`: None for a genuine
    signed publication, else why not (unsigned, forged, replayed, wrong sender, revoked).
    Without `mission`, each key's mission is the chunk after ``miucb/``; it checks against
    `roster` (the one it started with)."""
    verifiers: dict[str, tuple[Verifier, ReplayWindow]] = {}

    def verify(key: str, payload: bytes | None, att: bytes | None) -> str | None:
        m = mission
        if m is None:
            parts = key.split("/")
            if len(parts) < 3 or parts[0] != "miucb":
                return "not a mission key"
            m = parts[1]
        if m not in verifiers:
            if len(verifiers) > 1000:
                return "too many missions"
            v = Verifier(Keyring(roster, m, robots))
            verifiers[m] = (v, v.window())
        v, w = verifiers[m]
        return v.check_sample(key, payload, att, w)

    return verify


class SignedBus:
    """A Bus that signs what it sends and verifies what it receives (see the module doc).

    `identity` is ``"world"``, ``"robot:<id>"`` or ``"operator:<name>"``, whose private key
    `keyring` must hold; `on_reject(ProtocolError)` is
    called for each rejected message (on a Zenoh thread; it must be quick and thread-safe);
    without it the bus logs each kind once itself. Rejections are also counted here
    (:meth:`rejections`)."""

    def __init__(self, inner: Bus, identity: str, keyring: Keyring, *,
                 on_reject: RejectHandler | None = None, max_payload: int = MAX_PAYLOAD,
                 max_reply: int = MAX_REPLY, window_s: float = REPLAY_WINDOW_S):
        key = keyring.private_key(identity)
        if key is None or keyring.public_key(identity) is None:
            raise ValueError(f"{identity!r} is not an identity of this mission whose key this "
                             f"process holds ({', '.join(keyring.identities)})")
        self.inner = inner
        self.identity = identity
        self.keyring = keyring
        self.verifier = Verifier(keyring, window_s)
        self.on_reject = on_reject
        self.max_payload = max_payload
        self.max_reply = max_reply
        self._key = key
        self._lock = threading.Lock()
        self._rejected: dict[str, int] = {}
        self._on_revoked: list[Callable[[frozenset[str]], None]] = []
        self._roster_decl = inner.subscribe(keyring.root + ROSTER_TOPIC, self._on_roster)

    def __repr__(self) -> str:
        return f"<SignedBus {self.identity} over {self.inner!r}>"

    # -- bookkeeping
    def _reject(self, e: ProtocolError) -> None:
        with self._lock:
            n = self._rejected.get(e.kind, 0)
            self._rejected[e.kind] = n + 1
        if self.on_reject is not None:
            try:
                self.on_reject(e)
            except Exception:  # noqa: BLE001 - a counter must never break delivery
                log.exception("rejection handler failed")
        elif n == 0:
            log.warning("rejected %s (further ones are only counted)", e)

    def rejections(self) -> dict[str, int]:
        with self._lock:
            return dict(self._rejected)

    def _sign(self, kind: bytes, key: str, payload: bytes | None,
              bound: tuple[str, int] | None = None) -> tuple[int, bytes]:
        seq = next_seq()
        sig = sign(self._key, kind, key, self.identity, seq, payload, bound)
        return seq, make_attachment(kind, self.identity, seq, sig)

    # -- revocation
    def on_revoked(self, handler: Callable[[frozenset[str]], None]) -> None:
        """`handler(identities)` is called (on the bus's thread; it must only hand over) with
        the identities each newer roster revokes."""
        self._on_revoked.append(handler)

    def _on_roster(self, key: str, payload: bytes, _att: bytes | None) -> None:
        if len(payload) > MAX_ROSTER:
            self._reject(ProtocolError("auth:oversize", f"a roster of {len(payload)} bytes"))
            return
        ring = self.keyring
        try:
            new = Roster.parse(payload, ring.roster.authority, "the roster on " + key)
        except KeyFileError as e:
            self._reject(ProtocolError("auth:roster", str(e)))
            return
        if new.serial <= ring.roster.serial:
            return  # one we hold already (re-published), or older: nothing to do
        try:
            revoked = ring.update(new)
        except KeyFileError:
            return  # a concurrent update took a newer one
        log.warning("roster serial %d taken%s", new.serial,
                    f": revoked {', '.join(sorted(revoked))}" if revoked else "")
        if revoked:
            for h in self._on_revoked:
                try:
                    h(revoked)
                except Exception:  # noqa: BLE001 - a listener must never break delivery
                    log.exception("revocation handler failed")

    # -- Bus
    def publish(self, key: str, payload: bytes, reliable: bool = True,
                attachment: bytes | None = None) -> None:
        if attachment is not None:
            raise ValueError("SignedBus owns the attachment (it carries the signature)")
        _, att = self._sign(_PUB, key, payload)
        self.inner.publish(key, payload, reliable=reliable, attachment=att)

    def subscribe(self, keyexpr: str, handler: SubscribeHandler, *,
                  refused: RefusedHandler | None = None) -> Declaration:
        """`refused(key, payload, error)`, if given, also sees each sample rejected here (after
        it is counted), so a receiver can answer a sender it must not obey (a robot telling
        `miucb fault` why it ignored an unsigned command); it runs on the bus's thread and
        must only hand over."""
        window = self.verifier.window()
        roster_key = self.keyring.root + ROSTER_TOPIC

        def verified(key: str, payload: bytes, att: bytes | None) -> None:
            if key == roster_key:  # signed by the authority, and taken by `_on_roster`
                return
            try:
                self.verifier.check(_PUB, key, payload, att, window, max_bytes=self.max_payload)
            except ProtocolError as e:
                self._reject(e)
                if refused is not None:
                    refused(key, payload, e)
                return
            handler(key, payload, None)

        return self.inner.subscribe(keyexpr, verified)

    def serve(self, keyexpr: str, handler: ServeHandler, *,
              with_attachment: bool = False) -> Declaration:
        window = self.verifier.window()

        def verified(key: str, payload: bytes | None, att: bytes | None = None) -> bytes | None:
            try:
                sender, seq = self.verifier.check(_QUERY, key, payload, att, window,
                                                  max_bytes=self.max_payload)
            except ProtocolError as e:
                self._reject(e)
                return None
            result = handler(key, payload, None) if with_attachment else handler(key, payload)
            if result is None:
                return None
            result = bytes(result)
            _, ratt = self._sign(_REPLY, key, result, bound=(sender, seq))
            return wrap_reply(ratt, result)

        return self.inner.serve(keyexpr, verified, with_attachment=True)

    def query(self, key: str, payload: bytes | None = None, timeout: float = 1.0,
              attachment: bytes | None = None, accept=None) -> bytes | None:
        """The first reply that verifies (and that `accept` takes, if given): every reply is
        looked at, so a forged one, early or late, cannot hide the genuine one."""
        if attachment is not None:
            raise ValueError("SignedBus owns the attachment (it carries the signature)")
        seq, att = self._sign(_QUERY, key, payload)

        def verified(raw: bytes) -> bytes | None:
            if len(raw) > self.max_reply + 512:
                self._reject(ProtocolError("auth:oversize", f"a reply of {len(raw)} bytes on "
                                           f"{key} exceeds {self.max_reply}"))
                return None
            ratt, body = unwrap_reply(raw)
            try:
                self.verifier.check(_REPLY, key, body, ratt, None, bound=(self.identity, seq),
                                    max_bytes=self.max_reply)
            except ProtocolError as e:
                self._reject(e)
                return None
            return body if accept is None else accept(body)

        return self.inner.query(key, payload, timeout=timeout, attachment=att, accept=verified)

    def declare_token(self, key: str) -> Declaration:
        return self.inner.declare_token(key)

    def watch(self, keyexpr: str, on_join: LivelinessHandler,
              on_leave: LivelinessHandler) -> Declaration:
        return self.inner.watch(keyexpr, on_join, on_leave)

    def counters(self) -> dict[str, int]:
        c = dict(self.inner.counters())
        c["auth_rejected"] = sum(self.rejections().values())
        return c

    def close(self) -> None:
        self.inner.close()  # (the roster subscription goes with the session)

    @property
    def closed(self) -> bool:
        return self.inner.closed

    def __enter__(self) -> SignedBus:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


__all__ = [
    "MAX_REPLY", "REPLAY_WINDOW_S", "ROSTER_TOPIC", "ReplayWindow", "SignedBus", "Verifier",
    "digest", "make_attachment", "monitor_verifier", "next_seq", "parse_attachment", "sign",
    "unwrap_reply", "wrap_reply",
]
