"""The mission's x509 certificates, Zenoh's TLS links and Zenoh's access rules per identity
(`runtime.tls`, docs/security.md "Encrypted links and access control").

Certificates. `miucb keys new -o DIR` makes the mission authority's Ed25519 key
(``DIR/authority.key``) and one Ed25519 key per identity (``DIR/ids/<name>.key``, where
``<name>`` is the identity with ``:`` replaced by ``-``). :func:`write_certificates` adds
``DIR/ca.crt``, the authority's self-signed CA certificate, and ``DIR/ids/<name>.crt`` per
identity: subject CN = the identity exactly (``world``, ``robot:red``, ``operator:monitor``,
``router:router1``), issued by the CA, for the identity's own Ed25519 key (measured: Zenoh 1.10's
rustls takes Ed25519 certificates for mutual TLS, so a process has one key, not two).

Links. :func:`apply_tls` turns a `zenoh.Config` into TLS with mutual authentication: the
process presents its own certificate on the links it opens and on those it accepts, and accepts
only a peer whose certificate the mission CA issued. Host names are not checked
(``verify_name_on_connect: false``): a certificate names an identity, not a host, and the same
certificate serves on loopback, in a network namespace or on another machine. :func:`tls_endpoint`
turns ``tcp/HOST:PORT`` into ``tls/HOST:PORT``.

Access rules. :func:`access_control` makes Zenoh's ``access_control`` section from the
identities and their roles: measured on Zenoh 1.10, a rule is enforced by the process that
*receives* a message, on the link it came in on, keyed on that link's certificate common name
(ingress); what a process sends itself is allowed (egress). On a mesh every peer enforces the
rules for what it receives (a peer does not forward for others); on a routed team the routers do
(a client's only link is to its router), and a router lets another router's traffic through.
The same section goes into every process.

The functions here only write files and build configuration; none imports zenoh (the config
object is passed in), so the module loads where zenoh is blocked.
"""

from __future__ import annotations

import datetime
import json
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

ENV_CA = "MIUCB_TLS_CA"
ENV_CERT = "MIUCB_TLS_CERT"
ENV_KEY = "MIUCB_TLS_KEY"
ENV_ACCESS = "MIUCB_TLS_ACCESS"  # a JSON file of identity -> roles (public), else the team's
ROLES = ("monitor", "record", "fault")
DEFAULT_OPERATORS = {f"operator:{r}": (r,) for r in ROLES}
VALID_DAYS = 365
CA_NAME = "miucb mission authority"


class PkiError(ValueError):
    """A keys directory, certificate or TLS setting that cannot be used (never key material)."""


def file_name(identity: str) -> str:
    """The file name of an identity's key and certificate: ``robot:red`` -> ``robot-red``."""
    return identity.replace(":", "-")


@dataclass(frozen=True)
class TlsFiles:
    """One process's TLS material: the mission CA and its own certificate and key (paths)."""

    ca: Path
    cert: Path
    key: Path

    def env(self) -> dict[str, str]:
        return {ENV_CA: str(self.ca), ENV_CERT: str(self.cert), ENV_KEY: str(self.key)}

    @classmethod
    def of(cls, keys_dir: str | Path, identity: str) -> TlsFiles:
        """The files of `identity` in a keys directory (they must exist)."""
        d = Path(keys_dir)
        files = cls(d / "ca.crt", d / "ids" / f"{file_name(identity)}.crt",
                    d / "ids" / f"{file_name(identity)}.key")
        for p in (files.ca, files.cert, files.key):
            if not p.is_file():
                raise PkiError(f"{p}: missing (make the mission's keys and certificates with "
                               "'miucb keys new -o DIR')")
        return files

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> TlsFiles | None:
        """The files named by $MIUCB_TLS_CA, $MIUCB_TLS_CERT and $MIUCB_TLS_KEY; None if none
        is set; PkiError if only some are, or one is missing."""
        env = os.environ if env is None else env
        given = [env.get(k) for k in (ENV_CA, ENV_CERT, ENV_KEY)]
        if not any(given):
            return None
        if not all(given):
            raise PkiError(f"TLS needs all of ${ENV_CA}, ${ENV_CERT} and ${ENV_KEY}")
        files = cls(*(Path(g) for g in given))  # type: ignore[arg-type]
        for p in (files.ca, files.cert, files.key):
            if not p.is_file():
                raise PkiError(f"{p}: no such file (from the TLS environment)")
        return files


# ---- certificates -------------------------------------------------------------------------------


def _load_key(path: Path):
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ed25519

    try:
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as e:
        raise PkiError(f"{path}: not a PEM private key ({type(e).__name__})") from None
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise PkiError(f"{path}: not an Ed25519 key")
    return key


def _write_private(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        os.fchmod(f.fileno(), 0o600)
        f.write(data)


def new_identity_key(keys_dir: str | Path, identity: str) -> Path:
    """An Ed25519 key for an identity that has none (a router of a routed team: `keys new`
    makes the roster's), PKCS8 PEM, mode 0600, ``DIR/ids/<name>.key``; kept if it exists."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ed25519

    ids = Path(keys_dir) / "ids"
    ids.mkdir(mode=0o700, exist_ok=True)
    path = ids / f"{file_name(identity)}.key"
    if not path.exists():
        key = ed25519.Ed25519PrivateKey.generate()
        _write_private(path, key.private_bytes(serialization.Encoding.PEM,
                                               serialization.PrivateFormat.PKCS8,
                                               serialization.NoEncryption()))
        pub = key.public_key().public_bytes(serialization.Encoding.PEM,
                                            serialization.PublicFormat.SubjectPublicKeyInfo)
        (ids / f"{file_name(identity)}.pub").write_bytes(pub)
    return path


def ensure_keys(keys_dir: str | Path, identities: Iterable[str]) -> Path:
    """A keys directory with the authority's key and one key per identity, each made only if
    missing (`miucb keys new` makes them with the roster; this fills in what TLS needs, such
    as a routed team's routers, or a whole directory for a team run without one)."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ed25519

    d = Path(keys_dir)
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    if not (d / "authority.key").exists():
        key = ed25519.Ed25519PrivateKey.generate()
        _write_private(d / "authority.key", key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption()))
        (d / "authority.pub").write_bytes(key.public_key().public_bytes(
            serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
    for identity in identities:
        new_identity_key(d, identity)
    return d


def identity_of(name: str) -> str:
    """The identity a key file's stem names: ``robot-red`` -> ``robot:red``, ``world``."""
    kind, sep, rest = name.partition("-")
    return f"{kind}:{rest}" if sep and kind in ("robot", "operator", "router") else name


def write_certificates(keys_dir: str | Path, identities: Iterable[str] | None = None,
                       days: int = VALID_DAYS) -> list[str]:
    """Write ``DIR/ca.crt`` (self-signed by ``DIR/authority.key``) and ``DIR/ids/<name>.crt``
    for each identity (default: every ``DIR/ids/*.key``), each for the identity's own Ed25519
    key, CN = the identity. Rewrites them all (the CA certificate with them); returns the
    identities certified."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    d = Path(keys_dir)
    authority = _load_key(d / "authority.key")
    ids = d / "ids"
    if identities is None:
        identities = sorted(identity_of(p.stem) for p in ids.glob("*.key")
                            if not p.name.endswith(".tls.key"))
    identities = list(identities)
    now = datetime.datetime.now(datetime.UTC)
    start, end = now - datetime.timedelta(hours=1), now + datetime.timedelta(days=days)
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, CA_NAME)])
    ski = x509.SubjectKeyIdentifier.from_public_key(authority.public_key())
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
          .public_key(authority.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(start).not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True,
                                       crl_sign=True, content_commitment=False,
                                       key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False,
                                       decipher_only=False), critical=True)
          .add_extension(ski, critical=False)
          .sign(authority, None))
    (d / "ca.crt").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    aki = x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ski)
    for identity in identities:
        key = _load_key(ids / f"{file_name(identity)}.key")
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, identity)]))
                .issuer_name(ca_name).public_key(key.public_key())
                .serial_number(x509.random_serial_number())
                .not_valid_before(start).not_valid_after(end)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False,
                                             crl_sign=False, content_commitment=False,
                                             key_encipherment=False, data_encipherment=False,
                                             key_agreement=False, encipher_only=False,
                                             decipher_only=False), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]),
                               critical=False)
                .add_extension(aki, critical=False)
                .sign(authority, None))
        (ids / f"{file_name(identity)}.crt").write_bytes(
            cert.public_bytes(serialization.Encoding.PEM))
    return identities


def certificate_name(path: str | Path) -> str:
    """The CN of a PEM certificate (the identity it was issued to)."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    cert = x509.load_pem_x509_certificate(Path(path).read_bytes())
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if not names:
        raise PkiError(f"{path}: a certificate without a common name")
    return str(names[0].value)


# ---- Zenoh: TLS links ---------------------------------------------------------------------------

_TCP = re.compile(r"^tcp/(?P<rest>.+)$")


def tls_endpoint(endpoint: str) -> str:
    """``tcp/HOST:PORT`` -> ``tls/HOST:PORT`` (a ``tls/`` one unchanged)."""
    if endpoint.startswith("tls/"):
        return endpoint
    m = _TCP.match(endpoint)
    if not m:
        raise PkiError(f"not a tcp/HOST:PORT or tls/HOST:PORT endpoint: {endpoint!r}")
    return f"tls/{m['rest']}"


def tls_section(files: TlsFiles) -> dict:
    """``transport/link/tls``: own certificate on both sides of a link, the mission CA as the
    only root, the other side's certificate required (mTLS), host names not checked."""
    cert, key, ca = str(files.cert), str(files.key), str(files.ca)
    return {"root_ca_certificate": ca, "listen_certificate": cert, "listen_private_key": key,
            "connect_certificate": cert, "connect_private_key": key, "enable_mtls": True,
            "verify_name_on_connect": False}


def apply_tls(cfg, files: TlsFiles, access: dict | None = None) -> None:
    """Make a `zenoh.Config` (from `zenoh_bus.zenoh_config`, tcp endpoints) TLS-only: every
    listen and connect endpoint becomes ``tls/``, only the ``tls`` protocol is enabled, mutual
    authentication with the mission CA; and, if given, `access` as ``access_control``."""
    for where in ("listen/endpoints", "connect/endpoints"):
        eps = json.loads(cfg.get_json(where))
        if isinstance(eps, list):
            cfg.insert_json5(where, json.dumps([tls_endpoint(e) for e in eps]))
    cfg.insert_json5("transport/link/protocols", json.dumps(["tls"]))
    cfg.insert_json5("transport/link/tls", json.dumps(tls_section(files)))
    if access is not None:
        cfg.insert_json5("access_control", json.dumps(access))


# ---- Zenoh: access rules ------------------------------------------------------------------------

MESSAGES = ("put", "delete", "query", "reply", "declare_subscriber", "declare_queryable",
            "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")
_WATCH = ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query")


def team_identities(robots: Sequence[str], routers: Sequence[str] = (),
                    operators: Mapping[str, Sequence[str]] | None = None
                    ) -> dict[str, tuple[str, ...]]:
    """identity -> roles of a team: the world, its robots, its routers (routed) and the
    operators (default ``operator:monitor``, ``operator:record``, ``operator:fault``, each
    with its own role)."""
    ops = DEFAULT_OPERATORS if operators is None else operators
    out: dict[str, tuple[str, ...]] = {"world": ()}
    out.update({f"robot:{r}": () for r in robots})
    out.update({f"router:{r}": () for r in routers})
    for name, roles in ops.items():
        bad = set(roles) - set(ROLES)
        if bad or not name.startswith("operator:"):
            raise PkiError(f"operator {name!r}: roles are among {', '.join(ROLES)}")
        out[name] = tuple(roles)
    return out


def _grants(identity: str, roles: Sequence[str], root: str,
            operators: Mapping[str, Sequence[str]]) -> dict[str, list[str]]:
    """message kind -> the key expressions `identity` may send it on (what a receiver accepts
    from it). `operators`: the operators whose traffic it forwards (the world of a mesh, the
    peer that watching tools attach to as clients)."""
    g: dict[str, set[str]] = {m: set() for m in MESSAGES}

    def allow(kinds: Iterable[str], *keys: str) -> None:
        for k in kinds:
            g[k].update(keys)

    if identity.startswith("router:"):  # forwards the others' traffic, each checked where it
        allow(MESSAGES, "**")           # entered (by the router its client is attached to)
    elif identity == "world":
        allow(("put", "delete", "declare_queryable", "reply"), f"{root}/world/**")
        allow(_WATCH, f"{root}/**")
        allow(("liveliness_token",), f"{root}/alive/world")
        for op, op_roles in operators.items():
            for kind, keys in _grants(op, op_roles, root, {}).items():
                allow((kind,), *keys)
    elif identity.startswith("robot:"):
        r = identity[len("robot:"):]
        own = f"{root}/robot/{r}/**"
        allow(("put", "delete", "declare_queryable", "reply"), own)
        allow(("query",), f"{root}/world/step/{r}", f"{root}/world/clock", f"{root}/world/where",
              f"{root}/robot/*/outbox", f"{root}/robot/*/belief")
        allow(_WATCH, f"{root}/**")
        allow(("liveliness_token",), f"{root}/alive/{r}")
    elif identity.startswith("operator:"):
        if set(roles) & set(ROLES):  # every role watches
            allow(_WATCH, f"{root}/**", "miucb/**")
        if "record" in roles:
            allow(("query",), f"{root}/robot/*/outbox", f"{root}/robot/*/belief")
        if "fault" in roles:
            allow(("put",), f"{root}/control/faults")
    return {m: sorted(keys) for m, keys in g.items() if keys}


def access_control(mission: str, identities: Mapping[str, Sequence[str]],
                   topology: str = "mesh") -> dict:
    """Zenoh's ``access_control`` section for a mission (docs/security.md): deny by default;
    what each identity (certificate common name) may send, checked by whoever receives it;
    everything a process sends itself allowed. Generated, never written by hand.

    On a mesh the watching tools are clients of the world's peer, which forwards their
    traffic: the robots accept from the world what the operators may send (measured: without
    it `miucb fault`'s commands and a recorder's queries never reach the robots)."""
    if topology not in ("mesh", "routed"):
        raise PkiError(f"unknown topology {topology!r}")
    root = f"miucb/{mission}"
    operators = {i: r for i, r in identities.items() if i.startswith("operator:")} \
        if topology == "mesh" else {}
    rules: list[dict] = [{"id": "out", "messages": list(MESSAGES), "flows": ["egress"],
                          "permission": "allow", "key_exprs": ["**"]}]
    subjects: list[dict] = []
    policies: list[dict] = []
    for n, (identity, roles) in enumerate(identities.items()):
        sid = f"s{n}"
        subjects.append({"id": sid, "cert_common_names": [identity]})
        mine = []
        for k, (kind, keys) in enumerate(_grants(identity, roles, root, operators).items()):
            rid = f"s{n}m{k}"
            rules.append({"id": rid, "messages": [kind], "flows": ["ingress"],
                          "permission": "allow", "key_exprs": keys})
            mine.append(rid)
        policies.append({"id": f"p{n}", "subjects": [sid], "rules": ["out", *mine]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def read_access(path: str | Path) -> dict[str, tuple[str, ...]]:
    """identity -> roles from a JSON file ``{"identities": {"robot:red": [], ...}}``."""
    try:
        data = json.loads(Path(path).read_text())
        ids = data["identities"]
        return {str(k): tuple(str(r) for r in v) for k, v in ids.items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise PkiError(f"{path}: not an identities file ({type(e).__name__})") from None


def write_access(path: str | Path, identities: Mapping[str, Sequence[str]]) -> Path:
    path = Path(path)
    path.write_text(json.dumps({"identities": {k: list(v) for k, v in identities.items()}},
                               indent=1) + "\n")
    return path


__all__ = [
    "CA_NAME", "DEFAULT_OPERATORS", "ENV_ACCESS", "ENV_CA", "ENV_CERT", "ENV_KEY", "MESSAGES",
    "PkiError", "ROLES", "TlsFiles", "access_control", "apply_tls", "certificate_name",
    "ensure_keys", "file_name", "identity_of", "new_identity_key", "read_access", "team_identities",
    "tls_endpoint", "tls_section", "write_access", "write_certificates",
]
