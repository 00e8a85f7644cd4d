"""Mission keys: a mission authority, one Ed25519 key pair per identity, the signed roster of
who is who, who may write where, and the files they live in.

Identities. ``world`` (the world server), ``robot:<id>`` (one per robot of the team) and
``operator:<name>`` (a tool of the command line; each has roles from :data:`OPERATOR_ROLES`:
``monitor``, ``record``, ``fault``). Each holds its own Ed25519 private key, and nobody else's.

The roster (``roster.json``) lists every identity with its roles and raw public key (hex),
whether it is revoked, and a serial that increases with every change, signed by the mission
authority (Ed25519) over a canonical encoding (:meth:`Roster.canonical`). Every process gets
the authority's public key and the roster; loading a roster verifies its signature against that
public key, so a roster nobody but the authority wrote is the only one a process believes.

The files of ``miucb keys new -o DIR`` (:func:`write_key_dir`)::

    DIR/authority.key          the authority's private key, PKCS8 PEM, 0600 (never handed out)
    DIR/authority.pub          its public key, PEM (every process gets it)
    DIR/roster.json            the signed roster
    DIR/ids/<identity>.key     each identity's private key, PKCS8 PEM, unencrypted, 0600
    DIR/ids/<identity>.pub     its public key, PEM
                               (<identity> with ':' replaced by '-': robot-red, operator-fault)

A process started by ``miucb up`` finds its own key, the roster and the authority's public key
by the paths in :data:`ENV_ID_KEY`, :data:`ENV_ROSTER` and :data:`ENV_AUTHORITY`; one started by
hand takes ``--keys DIR`` (and reads only its own file in ``DIR/ids``).
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import json
import os
import re
import secrets
import shutil
import stat
import tempfile
import threading
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from .wire import MAX_PAYLOAD

WORLD = "world"
ROBOT = "robot"
OPERATOR_ROLES = ("monitor", "record", "fault")
DEFAULT_OPERATORS: dict[str, tuple[str, ...]] = {r: (r,) for r in OPERATOR_ROLES}
ROSTER_VERSION = 1
MAX_ROSTER = 1 << 20  # bytes of a roster file or publication
ENV_ID_KEY = "MIUCB_ID_KEY"
ENV_ROSTER = "MIUCB_ROSTER"
ENV_AUTHORITY = "MIUCB_AUTHORITY"
ENV_LINK_KEY = "MIUCB_LINK_KEY"
# the single mission key of before (miucb keys new -o FILE): refused with a pointer to `keys new`
OLD_ENV = ("MIUCB_KEY_FILE", "MIUCB_KEY")
_ROSTER_DOMAIN = b"miucb-roster/1\x00"
_NAME = re.compile(r"[A-Za-z0-9_.\-]{1,32}\Z")


class KeyFileError(ValueError):
    """A key, key file or roster that cannot be used. The message never holds key material."""


def robot_identity(robot: str) -> str:
    return f"{ROBOT}:{robot}"


def operator_identity(name: str) -> str:
    return f"operator:{name}"


def file_stem(identity: str) -> str:
    """The name of an identity's files in DIR/ids: ':' replaced by '-'."""
    return identity.replace(":", "-")


def _check_identity(identity: str) -> None:
    if identity == WORLD:
        return
    kind, _, name = identity.partition(":")
    if kind not in (ROBOT, "operator") or not _NAME.match(name):
        raise KeyFileError(f"{identity!r}: not an identity (world, robot:<id>, operator:<name>;"
                           " names of letters, digits, '_', '.', '-', at most 32)")


# ---- the roster ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Member:
    identity: str
    roles: tuple[str, ...]
    public: bytes  # raw Ed25519 public key, 32 bytes
    revoked: bool = False

    def as_json(self) -> dict:
        return {"id": self.identity, "roles": list(self.roles), "public_key": self.public.hex(),
                "revoked": self.revoked}


def _raw_public(key: Ed25519PublicKey) -> bytes:
    return key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def _roles_of(identity: str, operators: Mapping[str, Iterable[str]]) -> tuple[str, ...]:
    if identity == WORLD:
        return (WORLD,)
    if identity.startswith("robot:"):
        return (ROBOT,)
    return tuple(sorted(operators[identity[len("operator:"):]]))


@dataclass(frozen=True)
class Roster:
    """A mission's signed roster (see the module doc). Build one with :meth:`sign`; load one
    with :meth:`parse`, which verifies it."""

    authority: bytes  # raw public key of the mission authority
    serial: int
    members: Mapping[str, Member]
    signature: bytes = b""
    version: int = ROSTER_VERSION
    _pub: dict = field(default_factory=dict, compare=False, repr=False)

    def body(self) -> dict:
        return {"version": self.version, "authority": self.authority.hex(), "serial": self.serial,
                "identities": [self.members[i].as_json() for i in sorted(self.members)]}

    def canonical(self) -> bytes:
        """What the authority signs: the body as JSON with sorted keys, no spaces, ASCII."""
        return _ROSTER_DOMAIN + json.dumps(self.body(), sort_keys=True, separators=(",", ":"),
                                           ensure_ascii=True).encode()

    def to_json(self) -> str:
        return json.dumps({**self.body(), "signature": self.signature.hex()}, indent=1) + "\n"

    @classmethod
    def sign(cls, authority: Ed25519PrivateKey, members: Iterable[Member],
             serial: int = 1) -> Roster:
        r = cls(_raw_public(authority.public_key()), serial, {m.identity: m for m in members})
        return replace(r, signature=authority.sign(r.canonical()))

    def revoke(self, authority: Ed25519PrivateKey, identity: str) -> Roster:
        """A new roster, serial + 1, with `identity` marked revoked, signed by `authority`."""
        if identity not in self.members:
            raise KeyFileError(f"{identity}: not in the roster ({', '.join(sorted(self.members))})")
        if _raw_public(authority.public_key()) != self.authority:
            raise KeyFileError("the authority key is not this roster's authority")
        members = dict(self.members)
        members[identity] = replace(members[identity], revoked=True)
        return Roster.sign(authority, members.values(), self.serial + 1)

    @classmethod
    def parse(cls, data: bytes | str, authority: bytes, where: str = "roster") -> Roster:
        """The roster in `data`, verified: well formed, of the authority whose raw public key
        is `authority`, and signed by it. Raises KeyFileError."""
        if len(data) > MAX_ROSTER:
            raise KeyFileError(f"{where}: too large for a roster")
        try:
            d = json.loads(data)
            if not isinstance(d, dict) or set(d) != {"version", "authority", "serial",
                                                     "identities", "signature"}:
                raise ValueError("fields")
            if d["version"] != ROSTER_VERSION:
                raise KeyFileError(f"{where}: roster version {d['version']!r}, this is "
                                   f"{ROSTER_VERSION}")
            serial = d["serial"]
            if type(serial) is not int or serial < 1:
                raise ValueError("serial")
            auth = bytes.fromhex(d["authority"])
            sig = bytes.fromhex(d["signature"])
            members: dict[str, Member] = {}
            for m in d["identities"]:
                if set(m) != {"id", "roles", "public_key", "revoked"}:
                    raise ValueError("identity fields")
                ident, roles, pub, rev = m["id"], m["roles"], bytes.fromhex(m["public_key"]), \
                    m["revoked"]
                _check_identity(ident)
                if (not isinstance(roles, list) or not all(isinstance(x, str) for x in roles)
                        or len(pub) != 32 or type(rev) is not bool or ident in members):
                    raise ValueError("identity")
                members[ident] = Member(ident, tuple(roles), pub, rev)
        except KeyFileError:
            raise
        except (ValueError, TypeError, KeyError, AttributeError):
            raise KeyFileError(f"{where}: not a roster") from None
        if auth != authority:
            raise KeyFileError(f"{where}: signed by another authority than this mission's")
        r = cls(auth, serial, members, sig)
        try:
            Ed25519PublicKey.from_public_bytes(authority).verify(sig, r.canonical())
        except (InvalidSignature, ValueError):
            raise KeyFileError(f"{where}: the authority's signature does not verify (a "
                               "tampered roster?)") from None
        return r

    def public_key(self, identity: str) -> Ed25519PublicKey | None:
        """The identity's public key (revoked or not); None for one not in the roster."""
        k = self._pub.get(identity)
        if k is None:
            m = self.members.get(identity)
            if m is None:
                return None
            k = self._pub[identity] = Ed25519PublicKey.from_public_bytes(m.public)
        return k

    def has_role(self, identity: str, role: str) -> bool:
        m = self.members.get(identity)
        return m is not None and role in m.roles

    @property
    def robots(self) -> tuple[str, ...]:
        return tuple(i[6:] for i in sorted(self.members) if i.startswith("robot:"))

    @property
    def revoked(self) -> frozenset[str]:
        return frozenset(i for i, m in self.members.items() if m.revoked)


# ---- key material in memory ---------------------------------------------------------------------


@dataclass
class KeySet:
    """A whole mission's keys in memory: the authority, the roster and every private key (what
    `miucb keys new` writes; tests use it directly)."""

    authority: Ed25519PrivateKey
    roster: Roster
    private: dict[str, Ed25519PrivateKey]

    def __repr__(self) -> str:  # never the keys
        return f"<KeySet {len(self.private)} identities, serial {self.roster.serial}>"

    @property
    def authority_public(self) -> bytes:
        return self.roster.authority

    def keyring(self, mission: str, robots: Iterable[str] | None = None,
                holds: Iterable[str] | None = None) -> Keyring:
        """A keyring of this mission holding the private keys of `holds` (default: all)."""
        held = self.private if holds is None else {i: self.private[i] for i in holds}
        return Keyring(self.roster, mission, robots, held)


def new_keys(robots: Iterable[str], operators: Mapping[str, Iterable[str]] | None = None
             ) -> KeySet:
    """A fresh authority and a key pair for the world, each robot and each operator."""
    operators = DEFAULT_OPERATORS if operators is None else operators
    for name, roles in operators.items():
        bad = sorted(set(roles) - set(OPERATOR_ROLES))
        if bad:
            raise KeyFileError(f"operator {name}: unknown role {bad[0]} (roles: "
                               f"{', '.join(OPERATOR_ROLES)})")
    idents = [WORLD, *(robot_identity(r) for r in robots),
              *(operator_identity(n) for n in operators)]
    if len(set(idents)) != len(idents):
        raise KeyFileError("an identity is named twice")
    for i in idents:
        _check_identity(i)
    authority = Ed25519PrivateKey.generate()
    private = {i: Ed25519PrivateKey.generate() for i in idents}
    members = [Member(i, _roles_of(i, operators), _raw_public(k.public_key()))
               for i, k in private.items()]
    return KeySet(authority, Roster.sign(authority, members), private)


# ---- files --------------------------------------------------------------------------------------


def _write_atomic(path: Path, data: bytes, mode: int) -> None:
    """`data` into `path`, created with `mode` from the start (mkstemp: 0600) and moved into
    place, so the file is never seen half written nor, for a key, readable by others."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".miucb-")
    try:
        os.fchmod(fd, mode)
        os.write(fd, data)
        os.fsync(fd)
        os.close(fd)
        fd = -1
        os.replace(tmp, path)
    except BaseException:
        if fd >= 0:
            os.close(fd)
        Path(tmp).unlink(missing_ok=True)
        raise


def _pem_private(key: Ed25519PrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _pem_public(key: Ed25519PublicKey) -> bytes:
    return key.public_bytes(serialization.Encoding.PEM,
                            serialization.PublicFormat.SubjectPublicKeyInfo)


def write_roster(directory: str | Path, roster: Roster) -> Path:
    path = Path(directory) / "roster.json"
    _write_atomic(path, roster.to_json().encode(), 0o644)
    return path


def write_key_dir(directory: str | Path, keys: KeySet, *, overwrite: bool = False) -> Path:
    """Write a mission's keys to `directory` (the layout of the module doc). An existing
    directory is refused unless `overwrite` (then its ids/ is replaced)."""
    d = Path(directory)
    if d.exists() and not overwrite:
        raise KeyFileError(f"{d}: exists (keep it, pick another name, or replace it with "
                           "--force; every process of a running mission needs the same keys)")
    if not d.parent.is_dir():
        raise KeyFileError(f"{d.parent}: no such directory")
    d.mkdir(mode=0o700, exist_ok=True)
    ids = d / "ids"
    if ids.exists():
        shutil.rmtree(ids)
    ids.mkdir(mode=0o700)
    _write_atomic(d / "authority.key", _pem_private(keys.authority), 0o600)
    _write_atomic(d / "authority.pub", _pem_public(keys.authority.public_key()), 0o644)
    for ident, k in keys.private.items():
        _write_atomic(ids / f"{file_stem(ident)}.key", _pem_private(k), 0o600)
        _write_atomic(ids / f"{file_stem(ident)}.pub", _pem_public(k.public_key()), 0o644)
    _write_atomic(d / "link.key", secrets.token_bytes(32).hex().encode() + b"\n", 0o600)
    write_roster(d, keys.roster)
    return d


def _read_small(path: Path, what: str, private: bool) -> bytes:
    try:
        st = os.stat(path)
    except OSError as e:
        raise KeyFileError(f"{what} {path}: {e.strerror or e}") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"{what} {path}: not a regular file")
    if private and st.st_mode & 0o077:
        raise KeyFileError(f"{what} {path}: mode {stat.S_IMODE(st.st_mode):04o} lets others "
                           f"read it; run: chmod 600 {path}")
    if st.st_size > MAX_ROSTER:
        raise KeyFileError(f"{what} {path}: too large")
    try:
        return path.read_bytes()
    except OSError as e:
        raise KeyFileError(f"{what} {path}: cannot read it ({e.strerror or e})") from None


def read_private_key(path: str | Path) -> Ed25519PrivateKey:
    """An Ed25519 private key (PKCS8 PEM, unencrypted). Refused if group or others may read it
    (as ssh does)."""
    data = _read_small(Path(path), "key file", private=True)
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError):
        raise KeyFileError(f"key file {path}: not an unencrypted PKCS8 PEM private key") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise KeyFileError(f"key file {path}: not an Ed25519 key")
    return key


def read_public_key(path: str | Path) -> bytes:
    """The raw bytes of an Ed25519 public key in a PEM file."""
    data = _read_small(Path(path), "public key", private=False)
    try:
        key = serialization.load_pem_public_key(data)
    except (ValueError, TypeError):
        raise KeyFileError(f"public key {path}: not a PEM public key") from None
    if not isinstance(key, Ed25519PublicKey):
        raise KeyFileError(f"public key {path}: not an Ed25519 key")
    return _raw_public(key)


def read_roster(path: str | Path, authority_pub: str | Path) -> Roster:
    """The roster in `path`, verified against the authority's public key in `authority_pub`."""
    auth = read_public_key(authority_pub)
    return Roster.parse(_read_small(Path(path), "roster", private=False), auth, f"roster {path}")


def read_link_key(path: str | Path) -> bytes:
    text = _read_small(Path(path), "link key", private=True).decode(errors="replace").strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != 32:
        raise KeyFileError(f"link key {path}: not 64 hex digits")
    return key


@dataclass(frozen=True)
class KeyPaths:
    """Where one process finds its own key, the roster and the authority's public key (and,
    for runtime.zenoh_auth, the mission's link key)."""

    id_key: Path
    roster: Path
    authority: Path
    link: Path | None = None

    @classmethod
    def in_dir(cls, directory: str | Path, identity: str) -> KeyPaths:
        d = Path(directory)
        link = d / "link.key"
        return cls(d / "ids" / f"{file_stem(identity)}.key", d / "roster.json",
                   d / "authority.pub", link if link.exists() else None)

    def environment(self) -> dict[str, str]:
        env = {ENV_ID_KEY: str(self.id_key), ENV_ROSTER: str(self.roster),
               ENV_AUTHORITY: str(self.authority)}
        if self.link is not None:
            env[ENV_LINK_KEY] = str(self.link)
        return env


def old_key_error(env: Mapping[str, str], key_file: str | None = None) -> str | None:
    """Why the single mission key of before (`--key-file`, $MIUCB_KEY_FILE, $MIUCB_KEY) is
    refused, if one is given; else None."""
    given = "--key-file" if key_file else next((f"${v}" for v in OLD_ENV if env.get(v)), None)
    if given is None:
        return None
    return (f"{given}: the single mission key is gone (every process held it, so any could "
            "impersonate the others); make a key per process with 'miucb keys new -o DIR "
            "--team TEAM' and give --keys DIR ('miucb up' makes one itself)")


def key_paths(identity: str, keys_dir: str | Path | None = None,
              env: Mapping[str, str] | None = None, *, need_private: bool = True
              ) -> KeyPaths | None:
    """The key files of `identity`: in `keys_dir` if given, else those named by $MIUCB_ID_KEY,
    $MIUCB_ROSTER and $MIUCB_AUTHORITY ($MIUCB_ID_KEY only if `need_private`: a router signs
    nothing); None if neither is given. Raises KeyFileError for half a set of variables or the
    old single-key variables."""
    env = os.environ if env is None else env
    if keys_dir:
        if not Path(keys_dir).is_dir():
            raise KeyFileError(f"--keys {keys_dir}: not a directory (make one with 'miucb keys "
                               "new -o DIR --team TEAM')")
        return KeyPaths.in_dir(keys_dir, identity)
    names = (ENV_ID_KEY, ENV_ROSTER, ENV_AUTHORITY) if need_private else (ENV_ROSTER,
                                                                         ENV_AUTHORITY)
    have = [n for n in names if env.get(n)]
    if not have:
        why = old_key_error(env)
        if why:
            raise KeyFileError(why)
        return None
    if len(have) != len(names):
        missing = ", ".join(f"${n}" for n in names if n not in have)
        raise KeyFileError(f"{missing} not set (a process needs its own key, the roster and "
                           "the authority's public key)")
    link = env.get(ENV_LINK_KEY)
    return KeyPaths(Path(env.get(ENV_ID_KEY, "")), Path(env[ENV_ROSTER]),
                    Path(env[ENV_AUTHORITY]), Path(link) if link else None)


# ---- one process's view: the keyring ------------------------------------------------------------


class Keyring:
    """The roster of one mission, the private keys this process holds (normally its own only),
    and who may write where. The mission's key space is ``miucb/<mission>/...``; `robots` are
    the team's robot ids (None: the roster's).

    The roster can be replaced by a newer one of the same authority (:meth:`update`, a
    revocation); a revoked identity's messages are refused from then on."""

    def __init__(self, roster: Roster, mission: str, robots: Iterable[str] | None = None,
                 private: Mapping[str, Ed25519PrivateKey] | None = None,
                 link_key: bytes | None = None):
        self.root = f"miucb/{mission}/"
        self._roster = roster
        self.robots = tuple(roster.robots if robots is None else robots)
        self._private = dict(private or {})
        self._link = link_key
        self._lock = threading.Lock()

    def __repr__(self) -> str:  # never the keys
        return (f"<Keyring {self.root}* {len(self._roster.members)} identities, serial "
                f"{self._roster.serial}, holding {', '.join(sorted(self._private)) or 'none'}>")

    @property
    def roster(self) -> Roster:
        return self._roster

    @property
    def identities(self) -> tuple[str, ...]:
        return tuple(sorted(self._roster.members))

    def private_key(self, identity: str) -> Ed25519PrivateKey | None:
        return self._private.get(identity)

    def public_key(self, identity: str) -> Ed25519PublicKey | None:
        """The identity's public key; None if it is not in the roster, or not a robot of this
        team."""
        if identity.startswith("robot:") and identity[6:] not in self.robots:
            return None
        return self._roster.public_key(identity)

    def revoked(self, identity: str) -> bool:
        m = self._roster.members.get(identity)
        return m is not None and m.revoked

    def update(self, new: Roster) -> frozenset[str]:
        """Take a newer roster of the same authority (its signature was verified when it was
        parsed); returns the identities it newly revokes. Raises KeyFileError for one of another
        authority or one not newer than ours."""
        with self._lock:
            old = self._roster
            if new.authority != old.authority:
                raise KeyFileError("a roster of another authority")
            if new.serial <= old.serial:
                raise KeyFileError(f"roster serial {new.serial} is not newer than {old.serial}")
            self._roster = new
            return new.revoked - old.revoked

    def _rest(self, key: str) -> list[str] | None:
        if not key.startswith(self.root):
            return None
        return key[len(self.root):].split("/")

    def may_write(self, sender: str, key: str) -> bool:
        """Whether `sender` may publish on (or answer queries on) `key`: ``robot/<id>/...``
        only robot id, ``world/...`` only the world, ``control/...`` only an operator with the
        fault role."""
        rest = self._rest(key)
        if not rest:
            return False
        if rest[0] == "robot" and len(rest) >= 3 and rest[1] in self.robots:
            return sender == robot_identity(rest[1])
        if rest[0] == "world" and len(rest) >= 2:
            return sender == WORLD
        if rest[0] == "control" and len(rest) >= 2:
            return self._roster.has_role(sender, "fault")
        return False

    def owner(self, key: str) -> str | None:
        """The identity that owns `key` (a robot's or the world's); for ``control/...`` the
        first fault-role operator; None for a key nobody may write."""
        rest = self._rest(key)
        if not rest:
            return None
        if rest[0] == "robot" and len(rest) >= 3 and rest[1] in self.robots:
            return robot_identity(rest[1])
        if rest[0] == "world" and len(rest) >= 2:
            return WORLD
        if rest[0] == "control" and len(rest) >= 2:
            return next((i for i in self.identities if self._roster.has_role(i, "fault")), None)
        return None

    def may_query(self, sender: str, key: str) -> bool:
        """`world/step/<r>` only by robot r; a robot's queryables only by the team's robots;
        other keys of the mission by any identity of the roster."""
        rest = self._rest(key)
        if not rest or self.public_key(sender) is None:
            return False
        if rest[:2] == ["world", "step"]:
            return len(rest) == 3 and sender == robot_identity(rest[2])
        if rest[0] == "robot":
            return sender.startswith("robot:")
        return True

    # -- Zenoh user/password authentication (optional, runtime.zenoh_auth) ----------------------
    def _link_key(self) -> bytes:
        if self._link is None:
            raise KeyFileError("runtime.zenoh_auth needs the mission's link key (DIR/link.key "
                               f"of 'miucb keys new', ${ENV_LINK_KEY})")
        return self._link

    def zenoh_credentials(self, identity: str) -> tuple[str, str]:
        """User and password this identity presents to Zenoh (derived from the link key)."""
        pw = hmac.new(self._link_key(), b"zenoh-usrpwd:" + identity.encode(),
                      hashlib.sha256).hexdigest()
        return file_stem(identity), pw

    def zenoh_dictionary(self) -> str:
        return "".join(f"{u}:{p}\n" for u, p in (self.zenoh_credentials(i)
                                                 for i in self.identities))


def load_keyring(paths: KeyPaths, identity: str, mission: str,
                 robots: Iterable[str] | None = None, *, need_private: bool = True) -> Keyring:
    """The keyring of one process from its files: the roster verified against the authority's
    public key, the process's own private key (checked against the roster's entry)."""
    roster = read_roster(paths.roster, paths.authority)
    private = {}
    if need_private:
        key = read_private_key(paths.id_key)
        m = roster.members.get(identity)
        if m is None:
            raise KeyFileError(f"{identity}: not in the roster {paths.roster}")
        if m.revoked:
            raise KeyFileError(f"{identity}: revoked in the roster {paths.roster}")
        if _raw_public(key.public_key()) != m.public:
            raise KeyFileError(f"key file {paths.id_key}: not the key of {identity} in the "
                               f"roster {paths.roster}")
        private[identity] = key
    link = read_link_key(paths.link) if paths.link is not None else None
    ring = Keyring(roster, mission, robots, private, link)
    missing = [r for r in ring.robots if robot_identity(r) not in roster.members]
    if missing:
        raise KeyFileError(f"roster {paths.roster}: no key for robot {', '.join(missing)} of "
                           "this team (make the keys with 'miucb keys new --team TEAM')")
    return ring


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
    its credentials (derived from the mission's link key), and accepts a link only from a peer
    that presents those of one of the roster's identities. The dictionary file is written 0600
    to a private temporary directory; call the returned function (after the session is closed)
    to remove it."""
    user, password = keyring.zenoh_credentials(identity)
    d = tempfile.mkdtemp(prefix="miucb-zauth-")  # mode 0700
    path = Path(d) / "users.txt"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(keyring.zenoh_dictionary())
    cfg.insert_json5("transport/auth/usrpwd", json.dumps(
        {"user": user, "password": password, "dictionary_file": str(path)}))

    def cleanup() -> None:
        path.unlink(missing_ok=True)
        with contextlib.suppress(OSError):
            os.rmdir(d)

    return cleanup


__all__ = [
    "DEFAULT_OPERATORS", "ENV_AUTHORITY", "ENV_ID_KEY", "ENV_LINK_KEY", "ENV_ROSTER",
    "KeyFileError", "KeyPaths", "KeySet", "Keyring", "Member", "OPERATOR_ROLES", "Roster",
    "WORLD", "apply_zenoh_auth", "file_stem", "key_paths", "load_keyring", "new_keys",
    "old_key_error", "operator_identity", "read_link_key", "read_private_key",
    "read_public_key", "read_roster", "robot_identity", "write_key_dir", "write_roster",
    "zenoh_rx_limit",
]
