"""Securing team traffic: mission keys, signed messages, and the validation helpers every
inbound message goes through before it touches state.

Keys. A mission has one master key, 32 random bytes (`miucb keys new -o FILE`, a 0600 file of
64 hex digits). Every identity's signing key is derived from it:

* robot ``r``: ``HMAC-SHA256(master, "robot:" + r)``
* the world server: ``HMAC-SHA256(master, "world")``
* an operator tool on ``control/...`` (fault injection): ``HMAC-SHA256(master, "control")``

Every process holds the master key, because it must verify everyone else's messages; so a
compromised robot can impersonate its teammates (and the world). What the keys keep out is
everyone *without* the key file.

Signatures. :class:`SignedBus` wraps any :class:`~miucb_world.transport.Bus`. It signs every
publication and query it sends, and every reply it serves, with its identity's key, over (kind,
key expression, sender, sequence number, payload); replies also bind the query's (sender,
sequence), so a reply cannot be replayed to another query. The signature travels in the Zenoh
attachment of publications and queries; the Bus interface has no reply attachments, so a reply
carries it in a small envelope in front of the payload (only `SignedBus` ever sees it).
Inbound, it verifies before the application's handler runs and rejects, counts and logs
(once per kind):

* ``auth:oversize``: a payload over the size limit (checked first, before any hashing);
* ``auth:unsigned``: no attachment, or not one of ours;
* ``auth:wrong-sender``: the claimed sender may not write there (``robot/<id>/...`` only from
  robot ``<id>``, ``world/...`` only from the world, ``control/...`` only from the operator;
  ``world/step/<r>`` may be queried only by robot ``<r>``; a robot's outbox and belief only by
  the team's robots), or is not a member of the team at all;
* ``auth:forged``: the HMAC does not verify with the claimed sender's derived key;
* ``auth:replayed``: a (sender, sequence number) already seen, older than the replay window
  behind the newest one seen from that sender, or more than the window away from this host's
  clock.

Sequence numbers are per sender, strictly increasing, and start from the wall clock in
microseconds (``max(last + 1, now_us)``), so a restarted process (``--rejoin``, ``--resume``)
carries on above everything it signed before. Hosts' clocks must agree to within the replay
window (:data:`REPLAY_WINDOW_S`, 60 s).

Liveliness tokens are not signed (Zenoh gives them no attachment): see README, Security.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import json
import logging
import math
import os
import secrets
import stat
import struct
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import msgpack

from .transport import Bus, Declaration, LivelinessHandler, ServeHandler, SubscribeHandler
from .wire import MAX_PAYLOAD, M, ProtocolError, decode

log = logging.getLogger("miucb.security")

MASTER_KEY_BYTES = 32
ENV_KEY_FILE = "MIUCB_KEY_FILE"
ENV_KEY = "MIUCB_KEY"
WORLD = "world"
CONTROL = "control"
REPLAY_WINDOW_S = 60.0
MAX_REPLY = 64 << 20  # a belief snapshot of a 4,000,000-cell map
MAX_SENDER = 64

_MAGIC = b"MIUCBSIG1"
_REPLY_MAGIC = b"MIUCBREP1"
_DOMAIN = b"miucb-sig/1\x00"
_MAC = 32
_PUB, _QUERY, _REPLY = b"P", b"Q", b"R"


class KeyFileError(ValueError):
    """A key file or key variable that cannot be used. The message never holds key material."""


# ---- the master key ----------------------------------------------------------------------------


def new_master_key() -> bytes:
    return secrets.token_bytes(MASTER_KEY_BYTES)


def write_key_file(path: str | Path, key: bytes | None = None, *, overwrite: bool = False) -> Path:
    """Write a master key (default: a new random one) as 64 hex digits, mode 0600.

    The file is created 0600 from the start (never world-readable, not even for a moment) and
    moved into place; an existing file is kept unless `overwrite`."""
    key = new_master_key() if key is None else key
    if len(key) != MASTER_KEY_BYTES:
        raise KeyFileError(f"a master key is {MASTER_KEY_BYTES} bytes")
    path = Path(path)
    if path.exists() and not overwrite:
        raise KeyFileError(f"{path}: exists (keep it, pick another name, or replace it with "
                           f"--force; every process of a running mission needs the same key)")
    if not path.parent.is_dir():
        raise KeyFileError(f"{path.parent}: no such directory")
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".miucb-key-")  # mkstemp: mode 0600
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, key.hex().encode() + b"\n")
        os.fsync(fd)
        os.close(fd)
        fd = -1
        os.replace(tmp, path)
    except BaseException:
        if fd >= 0:
            os.close(fd)
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _parse_hex(text: str, where: str) -> bytes:
    text = text.strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise KeyFileError(f"{where}: not a hex key ({MASTER_KEY_BYTES * 2} hex digits "
                           "expected)") from None
    if len(key) != MASTER_KEY_BYTES:
        raise KeyFileError(f"{where}: a key of {len(key)} bytes, expected {MASTER_KEY_BYTES}")
    return key


def read_key_file(path: str | Path) -> bytes:
    """The master key in `path`. Refused if the file is readable or writable by group or others
    (as ssh does with private keys), so a key never sits in a file others can read."""
    path = Path(path)
    try:
        st = os.stat(path)
    except OSError as e:
        raise KeyFileError(f"key file {path}: {e.strerror or e}") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"key file {path}: not a regular file")
    if st.st_mode & 0o077:
        raise KeyFileError(f"key file {path}: mode {stat.S_IMODE(st.st_mode):04o} lets others "
                           f"read it; run: chmod 600 {path}")
    if st.st_size > 4096:
        raise KeyFileError(f"key file {path}: too large for a key")
    try:
        text = path.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as e:
        raise KeyFileError(f"key file {path}: cannot read it ({type(e).__name__})") from None
    return _parse_hex(text, f"key file {path}")


def load_master_key(key_file: str | Path | None = None,
                    env: Mapping[str, str] | None = None) -> bytes | None:
    """The mission key from `key_file`, else the file named by $MIUCB_KEY_FILE, else the hex in
    $MIUCB_KEY; None if none is given. Raises KeyFileError for one that is given but bad."""
    env = os.environ if env is None else env
    if key_file:
        return read_key_file(key_file)
    if env.get(ENV_KEY_FILE):
        return read_key_file(env[ENV_KEY_FILE])
    if env.get(ENV_KEY):
        return _parse_hex(env[ENV_KEY], f"${ENV_KEY}")
    return None


def derive(master: bytes, label: str) -> bytes:
    return hmac.new(master, label.encode(), hashlib.sha256).digest()


def robot_identity(robot: str) -> str:
    return f"robot:{robot}"


class Keyring:
    """The derived keys of one mission's identities, and who may write where.

    Identities are ``"world"``, ``"control"`` and ``"robot:<id>"`` for each robot of the team
    (`robots=None`: any robot id, for a monitor that does not know the team); the mission's key
    space is ``miucb/<mission>/...``."""

    def __init__(self, master: bytes, mission: str, robots: Iterable[str] | None):
        if len(master) != MASTER_KEY_BYTES:
            raise KeyFileError(f"a master key is {MASTER_KEY_BYTES} bytes")
        self.root = f"miucb/{mission}/"
        self.robots = None if robots is None else tuple(robots)
        labels = [WORLD, CONTROL, *(robot_identity(r) for r in self.robots or ())]
        self._master = master
        self._keys = {label: derive(master, label) for label in labels}
        self._zenoh = {label: derive(master, "zenoh-usrpwd:" + label).hex() for label in labels}

    def _is_robot(self, rid: str) -> bool:
        if self.robots is None:
            return 0 < len(rid) <= 32 and "/" not in rid
        return rid in self.robots

    def __repr__(self) -> str:  # never the keys
        return f"<Keyring {self.root}* {len(self._keys)} identities>"

    @property
    def identities(self) -> tuple[str, ...]:
        return tuple(self._keys)

    def key(self, identity: str) -> bytes | None:
        k = self._keys.get(identity)
        if k is None and identity.startswith("robot:") and self.robots is None \
                and self._is_robot(identity[6:]) and len(self._keys) < 10_000:
            k = self._keys[identity] = derive(self._master, identity)
        return k

    def _rest(self, key: str) -> list[str] | None:
        if not key.startswith(self.root):
            return None
        return key[len(self.root):].split("/")

    def owner(self, key: str) -> str | None:
        """The only identity that may publish on (or answer queries on) `key`."""
        rest = self._rest(key)
        if not rest:
            return None
        if rest[0] == "robot" and len(rest) >= 3 and self._is_robot(rest[1]):
            return robot_identity(rest[1])
        if rest[0] == "world" and len(rest) >= 2:
            return WORLD
        if rest[0] == "control" and len(rest) >= 2:
            return CONTROL
        return None

    def may_query(self, sender: str, key: str) -> bool:
        """`world/step/<r>` only by robot r; a robot's queryables only by the team's robots;
        other keys of the mission by any identity."""
        rest = self._rest(key)
        if not rest or self.key(sender) is None:
            return False
        if rest[:2] == ["world", "step"]:
            return len(rest) == 3 and sender == robot_identity(rest[2])
        if rest[0] == "robot":
            return sender.startswith("robot:")
        return True

    # -- Zenoh user/password authentication (optional, runtime.zenoh_auth) ----------------------
    def zenoh_credentials(self, identity: str) -> tuple[str, str]:
        """User and password this identity presents to Zenoh (derived from the master key)."""
        return identity.replace(":", "-"), self._zenoh[identity]

    def zenoh_dictionary(self) -> str:
        return "".join(f"{u}:{p}\n" for u, p in (self.zenoh_credentials(i) for i in self._keys))


def zenoh_rx_limit(scenario) -> int:
    """The largest Zenoh message a mission's process needs to receive: a message (1 MiB) or a
    teammate's whole belief (at most 20 bytes a cell, plus the (sender, step) keys), with room
    for the key and attachment. Set as `transport/link/rx/max_message_size` (Zenoh's default is
    1 GiB), Zenoh drops anything larger before it is reassembled or reaches Python."""
    n = scenario.map.size[0] * scenario.map.size[1]
    seen = 16 * len(scenario.robots) * (scenario.mission.steps + 1)
    return max(MAX_PAYLOAD, 20 * n + seen) + (64 << 10)


def apply_zenoh_auth(cfg, keyring: Keyring, identity: str) -> Callable[[], None]:
    """Turn on Zenoh's user/password authentication in a `zenoh.Config`: this process presents
    its derived credentials, and accepts a link only from a peer that presents those of one of
    the mission's identities. The dictionary file is written 0600 to a private temporary
    directory; call the returned function (after the session is closed) to remove it."""
    d = tempfile.mkdtemp(prefix="miucb-zauth-")  # mode 0700
    path = Path(d) / "users.txt"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(keyring.zenoh_dictionary())
    user, password = keyring.zenoh_credentials(identity)
    cfg.insert_json5("transport/auth/usrpwd", json.dumps(
        {"user": user, "password": password, "dictionary_file": str(path)}))

    def cleanup() -> None:
        path.unlink(missing_ok=True)
        with contextlib.suppress(OSError):
            os.rmdir(d)

    return cleanup


# ---- signing and verifying -----------------------------------------------------------------------

_seq_lock = threading.Lock()
_seq_last = 0


def next_seq() -> int:
    """A process-wide strictly increasing sequence number: max(last + 1, now in microseconds)."""
    global _seq_last
    with _seq_lock:
        _seq_last = max(_seq_last + 1, time.time_ns() // 1000)
        return _seq_last


def _mac(key: bytes, kind: bytes, keyexpr: str, sender: str, seq: int, payload: bytes | None,
         bound: tuple[str, int] | None = None) -> bytes:
    h = hmac.new(key, _DOMAIN, hashlib.sha256)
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
    return h.digest()


def make_attachment(kind: bytes, sender: str, seq: int, mac: bytes) -> bytes:
    s = sender.encode()
    return _MAGIC + kind + struct.pack(">B", len(s)) + s + struct.pack(">Q", seq) + mac


def parse_attachment(att: bytes | None) -> tuple[bytes, str, int, bytes] | None:
    """(kind, sender, seq, mac) of one of our attachments, or None."""
    if att is None or len(att) > 256 or not att.startswith(_MAGIC):
        return None
    i = len(_MAGIC)
    try:
        kind = att[i:i + 1]
        n = att[i + 1]
        sender = att[i + 2:i + 2 + n].decode()
        (seq,) = struct.unpack(">Q", att[i + 2 + n:i + 10 + n])
        mac = att[i + 10 + n:]
    except (IndexError, UnicodeDecodeError, struct.error):
        return None
    if kind not in (_PUB, _QUERY, _REPLY) or len(mac) != _MAC or not 0 < n <= MAX_SENDER:
        return None
    return kind, sender, seq, mac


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
        _, sender, seq, mac = parsed
        secret = self.keyring.key(sender)
        if secret is None:
            raise ProtocolError("auth:wrong-sender", f"unknown sender {sender!r} on {key}")
        if kind == _QUERY:
            allowed = self.keyring.may_query(sender, key)
        else:
            allowed = self.keyring.owner(key) == sender
        if not allowed:
            raise ProtocolError("auth:wrong-sender", f"{sender} may not write to {key}")
        if not hmac.compare_digest(mac, _mac(secret, kind, key, sender, seq, payload, bound)):
            raise ProtocolError("auth:forged", f"bad signature of {sender} on {key}")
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


def monitor_verifier(master: bytes, mission: str | None = None,
                     robots: Iterable[str] | None = None
                     ) -> Callable[[str, bytes | None, bytes | None], str | None]:
    """`verify(key, payload, attachment)` for `miucb monitor --key-file`: None for a genuine
    signed publication, else why not (unsigned, forged, replayed, wrong sender). Without
    `mission`, each key's mission is the chunk after ``miucb/``."""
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
            v = Verifier(Keyring(master, m, robots))
            verifiers[m] = (v, v.window())
        v, w = verifiers[m]
        return v.check_sample(key, payload, att, w)

    return verify


class SignedBus:
    """A Bus that signs what it sends and verifies what it receives (see the module doc).

    `identity` is ``"world"``, ``"control"`` or ``"robot:<id>"``; `on_reject(ProtocolError)` is
    called for each rejected message (on a Zenoh thread; it must be quick and thread-safe);
    without it the bus logs each kind once itself. Rejections are also counted here
    (:meth:`rejections`)."""

    def __init__(self, inner: Bus, identity: str, keyring: Keyring, *,
                 on_reject: RejectHandler | None = None, max_payload: int = MAX_PAYLOAD,
                 max_reply: int = MAX_REPLY, window_s: float = REPLAY_WINDOW_S):
        key = keyring.key(identity)
        if key is None:
            raise ValueError(f"{identity!r} is not an identity of this mission "
                             f"({', '.join(keyring.identities)})")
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
        mac = _mac(self._key, kind, key, self.identity, seq, payload, bound)
        return seq, make_attachment(kind, self.identity, seq, mac)

    # -- Bus
    def publish(self, key: str, payload: bytes, reliable: bool = True,
                attachment: bytes | None = None) -> None:
        if attachment is not None:
            raise ValueError("SignedBus owns the attachment (it carries the signature)")
        _, att = self._sign(_PUB, key, payload)
        self.inner.publish(key, payload, reliable=reliable, attachment=att)

    def subscribe(self, keyexpr: str, handler: SubscribeHandler) -> Declaration:
        window = self.verifier.window()

        def verified(key: str, payload: bytes, att: bytes | None) -> None:
            try:
                self.verifier.check(_PUB, key, payload, att, window, max_bytes=self.max_payload)
            except ProtocolError as e:
                self._reject(e)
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
        self.inner.close()

    @property
    def closed(self) -> bool:
        return self.inner.closed

    def __enter__(self) -> SignedBus:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


# ---- validation helpers (what the schema alone cannot know: the map, the mission) --------------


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
        return (type(raw) is list and len(raw) == len(val)
                and all(_same(a, b) for a, b in zip(raw, val, strict=True)))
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


__all__ = [
    "CONTROL", "ENV_KEY", "ENV_KEY_FILE", "KeyFileError", "Keyring", "MASTER_KEY_BYTES",
    "MAX_REPLY", "REPLAY_WINDOW_S", "ReplayWindow", "SignedBus", "Verifier", "WORLD",
    "apply_zenoh_auth", "check_cells", "check_pose", "check_step", "decode_strict", "derive",
    "load_master_key", "monitor_verifier", "zenoh_rx_limit",
    "make_attachment", "new_master_key", "next_seq", "parse_attachment", "read_key_file",
    "robot_identity", "unwrap_reply", "wrap_reply", "write_key_file",
]
