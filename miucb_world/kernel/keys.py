"""Mission keys: the master key and its files, the identities' derived keys, who may write
where, and Zenoh's optional user/password authentication derived from the same key.

Keys. A mission has one master key, 32 random bytes (`miucb keys new -o FILE`, a 0600 file of
64 hex digits). Every identity's signing key is derived from it:

* robot ``r``: ``HMAC-SHA256(master, "robot:" + r)``
* the world server: ``HMAC-SHA256(master, "world")``
* an operator tool on ``control/...`` (fault injection): ``HMAC-SHA256(master, "control")``

Every process holds the master key, because it must verify everyone else's messages; so a
compromised robot can impersonate its teammates (and the world). What the keys keep out is
everyone *without* the key file.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import json
import os
import secrets
import stat
import tempfile
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path

from .wire import MAX_PAYLOAD

MASTER_KEY_BYTES = 32
ENV_KEY_FILE = "MIUCB_KEY_FILE"
ENV_KEY = "MIUCB_KEY"
WORLD = "world"
CONTROL = "control"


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


__all__ = [
    "CONTROL", "ENV_KEY", "ENV_KEY_FILE", "KeyFileError", "Keyring", "MASTER_KEY_BYTES", "WORLD",
    "apply_zenoh_auth", "derive", "load_master_key", "new_master_key", "read_key_file",
    "robot_identity", "write_key_file", "zenoh_rx_limit",
]
