"""runtime.tls: the mission's certificates, encrypted and mutually authenticated Zenoh links, and
Zenoh's access rules per certificate name (miucb_world/kernel/pki.py, docs/security.md
"Encrypted links and access control"). Real processes over Zenoh: a TCP relay between two of
them sees plaintext without TLS and none with it; a process without a certificate of the
mission CA cannot attach; an identity the rules deny cannot publish where it may not (the
subscribers see nothing); a TLS mission, mesh and routed, equals `miucb simulate`."""

from __future__ import annotations

import contextlib
import json
import os
import re
import socket
import stat
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from deploy.simulate import simulate
from miucb_agent.protocol import PlanMsg
from miucb_world.kernel import pki
from miucb_world.kernel.scenario import load_scenario
from miucb_world.kernel.wire import encode
from miucb_world.kernel.zenoh_bus import free_port

from .conftest import TEAMS
from .procs import cli, stop_all, write_team
from .test_chaos import Up

MISSION = "sec"
ROOT = f"miucb/{MISSION}"
ROBOTS = ["red", "green"]
OPERATORS = ["operator:monitor", "operator:record", "operator:fault"]


def keys_dir(path: Path, identities=("world", "robot:red", "robot:green", *OPERATORS,
                                     "router:router1")) -> Path:
    """A keys directory as `miucb keys new` writes it (the authority and one Ed25519 key per
    identity), with its certificates."""
    pki.ensure_keys(path, identities)
    pki.write_certificates(path)
    return path


# ---- certificates and rules (no processes) --------------------------------------------------


def test_certificates_name_the_identity_and_certify_its_own_ed25519_key(tmp_path):
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ed25519

    d = keys_dir(tmp_path / "keys")
    ca = x509.load_pem_x509_certificate((d / "ca.crt").read_bytes())
    ca.verify_directly_issued_by(ca)  # self-signed by the authority
    authority = serialization.load_pem_public_key((d / "authority.pub").read_bytes())
    assert ca.public_key() == authority
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for identity in ("world", "robot:red", "operator:fault", "router:router1"):
        name = pki.file_name(identity)
        cert = x509.load_pem_x509_certificate((d / "ids" / f"{name}.crt").read_bytes())
        assert pki.certificate_name(d / "ids" / f"{name}.crt") == identity
        cert.verify_directly_issued_by(ca)
        own = serialization.load_pem_public_key((d / "ids" / f"{name}.pub").read_bytes())
        assert isinstance(cert.public_key(), ed25519.Ed25519PublicKey)
        assert cert.public_key() == own  # the identity's own key: one key per process
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        assert stat.S_IMODE((d / "ids" / f"{name}.key").stat().st_mode) == 0o600
    assert stat.S_IMODE((d / "authority.key").stat().st_mode) == 0o600
    with pytest.raises(pki.PkiError, match="missing"):
        pki.TlsFiles.of(d, "robot:blue")


def _grants(acl: dict, identity: str) -> dict[str, set[str]]:
    """message kind -> key expressions `identity`'s links may send, from the generated rules."""
    sid = next(s["id"] for s in acl["subjects"] if s["cert_common_names"] == [identity])
    rules = {r["id"]: r for r in acl["rules"]}
    out: dict[str, set[str]] = {}
    for p in acl["policies"]:
        if sid in p["subjects"]:
            for rid in p["rules"]:
                r = rules[rid]
                if r["flows"] == ["ingress"]:
                    for m in r["messages"]:
                        out.setdefault(m, set()).update(r["key_exprs"])
    return out


def test_access_rules_follow_the_key_space_and_zenoh_takes_them():
    import zenoh

    ids = pki.team_identities(ROBOTS, ["router1"])
    for topology in ("mesh", "routed"):
        acl = pki.access_control(MISSION, ids, topology)
        cfg = zenoh.Config()
        cfg.insert_json5("access_control", json.dumps(acl))  # unknown keys would raise
        assert acl["default_permission"] == "deny"
        red = _grants(acl, "robot:red")
        assert red["put"] == {f"{ROOT}/robot/red/**"}
        assert red["reply"] == red["declare_queryable"] == {f"{ROOT}/robot/red/**"}
        assert red["query"] == {f"{ROOT}/world/step/red", f"{ROOT}/world/clock",
                                f"{ROOT}/world/where", f"{ROOT}/robot/*/outbox",
                                f"{ROOT}/robot/*/belief"}
        assert red["liveliness_token"] == {f"{ROOT}/alive/red"}
        monitor = _grants(acl, "operator:monitor")
        assert set(monitor) == {"declare_subscriber", "declare_liveliness_subscriber",
                                "liveliness_query"}
        assert set(_grants(acl, "operator:record")) == set(monitor) | {"query"}
        assert _grants(acl, "operator:fault")["put"] == {f"{ROOT}/control/faults"}
        world = _grants(acl, "world")
        assert f"{ROOT}/world/**" in world["put"]
        # a mesh's world forwards its client operators' traffic; a routed world forwards none
        assert (f"{ROOT}/control/faults" in world["put"]) == (topology == "mesh")
        assert world["liveliness_token"] == {f"{ROOT}/alive/world"}
        assert _grants(acl, "router:router1")["put"] == {"**"}


def test_apply_tls_makes_every_endpoint_tls_and_zenoh_takes_it(tmp_path):
    from miucb_world.kernel.zenoh_bus import zenoh_config

    d = keys_dir(tmp_path / "keys")
    cfg = zenoh_config(listen=["tcp/127.0.0.1:0"], connect=["tcp/10.0.0.2:7447"])
    pki.apply_tls(cfg, pki.TlsFiles.of(d, "robot:red"),
                  pki.access_control(MISSION, pki.team_identities(ROBOTS)))
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tls/127.0.0.1:0"]
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tls/10.0.0.2:7447"]
    assert json.loads(cfg.get_json("transport/link/protocols")) == ["tls"]
    tls = json.loads(cfg.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["connect_private_key"].endswith("robot-red.key")
    with pytest.raises(pki.PkiError, match="all of"):
        pki.TlsFiles.from_env({pki.ENV_CA: "x"})
    assert pki.TlsFiles.from_env({}) is None


# ---- processes: a Zenoh node of its own for each identity ---------------------------------------

# A Zenoh session in its own process: TLS with the certificate in $MIUCB_TLS_* (if set), the
# mission's access rules (if "acl"), subscribers printing what they receive, puts repeated
# every 0.2 s, liveliness tokens. Prints "open" once the session is open, "refused: ..." if
# Zenoh refuses to open it.
NODE = textwrap.dedent(r'''
    import json, sys, threading, time
    import zenoh
    from miucb_world.kernel import pki
    from miucb_world.kernel.zenoh_bus import zenoh_config
    a = json.loads(sys.argv[1])
    cfg = zenoh_config(mode=a["mode"], listen=a.get("listen", []), connect=a.get("connect", []),
                       gossip=a.get("gossip", True))
    tls = pki.TlsFiles.from_env()
    if tls is not None:
        acl = (pki.access_control(a["mission"], pki.team_identities(*a["acl"]), a["topology"])
               if a.get("acl") else None)
        pki.apply_tls(cfg, tls, acl)
    try:
        s = zenoh.open(cfg)
    except zenoh.ZError as e:
        print("refused:", str(e).splitlines()[0], flush=True)
        sys.exit(3)
    lock = threading.Lock()
    def say(*words):  # one line at a time (callbacks run on Zenoh's threads)
        with lock:
            sys.stdout.write(" ".join(str(w) for w in words) + "\n")
            sys.stdout.flush()
    try:
        say("open")
        def got(x):
            say("got", x.key_expr, x.payload.to_bytes().decode(errors="replace"))
        subs = [s.declare_subscriber(k, got) for k in a.get("sub", [])]
        if a.get("alive"):
            subs.append(s.liveliness().declare_subscriber(
                a["alive"], lambda x: say("alive", x.key_expr, x.kind),
                history=True))
        toks = [s.liveliness().declare_token(k) for k in a.get("tokens", [])]
        payload = bytes.fromhex(a.get("payload", "")) or None
        end = time.monotonic() + a.get("duration", 5.0)
        while time.monotonic() < end:
            for k in a.get("puts", []):
                s.put(k, payload or f"from {a.get('who', '?')}".encode())
            time.sleep(0.2)
        say("peers", len(list(s.info.peers_zid())), len(list(s.info.routers_zid())))
        for t in toks:
            t.undeclare()
        for x in subs:
            x.undeclare()
    finally:
        s.close()
''')


class Nodes:
    """NODE processes, each with its own identity's certificate; all ended by PID at exit."""

    def __init__(self, tmp: Path, keys: Path | None):
        self.tmp, self.keys = tmp, keys
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, identity: str | None, keys: Path | None = None, **a):
        env = {k: v for k, v in os.environ.items() if not k.startswith("MIUCB_TLS_")}
        env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1])  # this tree's code
        if identity is not None:
            env.update(pki.TlsFiles.of(keys or self.keys, identity).env())
        out = open(self.tmp / f"{name}.out", "wb")  # noqa: SIM115 (closed with the process)
        self.procs[name] = subprocess.Popen(
            [sys.executable, "-c", NODE, json.dumps({"mission": MISSION, "who": identity, **a})],
            stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        out.close()
        return self.procs[name]

    def text(self, name: str) -> str:
        return (self.tmp / f"{name}.out").read_text(errors="replace")

    def wait_open(self, *names: str, timeout: float = 20.0) -> None:
        end = time.monotonic() + timeout
        for n in names:
            while "open" not in self.text(n).split():
                assert self.procs[n].poll() is None, self.text(n)
                assert time.monotonic() < end, f"{n} never opened: {self.text(n)}"
                time.sleep(0.05)

    def __enter__(self) -> Nodes:
        return self

    def __exit__(self, *exc) -> None:
        stop_all(list(self.procs.values()))


class Relay:
    """A TCP relay: accepts on a loopback port and forwards each connection to `port`, keeping
    every byte that goes through it (both ways)."""

    def __init__(self, port: int):
        self.target = port
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.captured = bytearray()
        self.lock = threading.Lock()
        self.stopping = False
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self.stopping:
            try:
                a, _ = self.sock.accept()
            except OSError:
                return
            b = socket.create_connection(("127.0.0.1", self.target))
            for src, dst in ((a, b), (b, a)):
                threading.Thread(target=self._pump, args=(src, dst), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                with self.lock:
                    self.captured += data
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)

    def bytes(self) -> bytes:
        with self.lock:
            return bytes(self.captured)

    def close(self) -> None:
        self.stopping = True
        self.sock.close()


@pytest.mark.processes
@pytest.mark.parametrize("tls", [False, True], ids=["tcp", "tls"])
def test_a_relay_on_the_link_reads_plans_without_tls_and_nothing_with_it(tmp_path, tls):
    """Two processes, robot red publishing a real PlanMsg and the world subscribed, their only
    link through a TCP relay that keeps every byte. Over TCP the relay reads the plan's field
    names, the robot id and the key; over TLS none of them (the certificates too travel
    encrypted in TLS 1.3), while the world receives the same plans."""
    keys = keys_dir(tmp_path / "keys") if tls else None
    plan = PlanMsg(robot="red", step=3, round=1, pose=(12.5, 7.5),
                   sequences=[[1, 2, 3], [4, 5, 6]], q=[0.75, 0.25])
    port = free_port()
    relay = Relay(port)
    try:
        with Nodes(tmp_path, keys) as n:
            n.start("world", "world" if tls else None, mode="peer", gossip=False,
                    listen=[f"tcp/127.0.0.1:{port}"], sub=[f"{ROOT}/**"], duration=8)
            n.wait_open("world")
            n.start("red", "robot:red" if tls else None, mode="peer", gossip=False, listen=[],
                    connect=[f"tcp/127.0.0.1:{relay.port}"], puts=[f"{ROOT}/robot/red/plan"],
                    payload=encode(plan).hex(), duration=1.5)
            assert n.procs["red"].wait(timeout=30) == 0, n.text("red")
            heard = n.text("world")
    finally:
        relay.close()
    assert f"got {ROOT}/robot/red/plan" in heard, heard  # it went through the relay
    wire = relay.bytes()
    assert len(wire) > 1000
    secrets = [b"sequences", b"robot", b"red", b"miucb/", b"plan", b"pose"]
    seen = [s for s in secrets if s in wire]
    if tls:
        assert seen == [], seen
        assert wire[0] == 0x16  # a TLS handshake record starts the stream
    else:
        assert seen == secrets


@pytest.mark.processes
def test_without_a_certificate_of_the_mission_ca_nothing_attaches(tmp_path):
    """A TLS world peer: a plain TCP client, a TLS client without a certificate and one with a
    certificate for the same name from another CA are all refused; a peer with the foreign
    certificate never gets a link; the mission's own certificate attaches."""
    keys = keys_dir(tmp_path / "keys")
    other = keys_dir(tmp_path / "other")  # another authority, the same identities
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    with Nodes(tmp_path, keys) as n:
        n.start("world", "world", mode="peer", listen=[ep], duration=15)
        n.wait_open("world")
        n.start("plain", None, mode="client", connect=[ep], duration=0.1)
        n.start("foreign", "robot:red", keys=other, mode="client", connect=[ep], duration=0.1)
        n.start("foreign-peer", "robot:red", keys=other, mode="peer", listen=[],
                connect=[ep], duration=2.0)
        n.start("own", "operator:monitor", mode="client", connect=[ep], duration=0.1)
        # TLS, trusting the mission CA, but presenting no certificate of its own
        import zenoh

        from miucb_world.kernel.zenoh_bus import zenoh_config
        cfg = zenoh_config(mode="client", listen=[], connect=[f"tls/127.0.0.1:{port}"])
        cfg.insert_json5("transport/link/tls", json.dumps(
            {"root_ca_certificate": str(keys / "ca.crt"), "verify_name_on_connect": False}))
        with pytest.raises(zenoh.ZError):
            zenoh.open(cfg).close()
        codes = {k: n.procs[k].wait(timeout=30) for k in ("plain", "foreign", "foreign-peer",
                                                          "own")}
        texts = {k: n.text(k) for k in codes}
    assert codes == {"plain": 3, "foreign": 3, "foreign-peer": 0, "own": 0}, texts
    assert "refused" in texts["plain"] and "refused" in texts["foreign"]
    assert "peers 0 0" in texts["foreign-peer"], texts["foreign-peer"]
    assert "open" in texts["own"].split()


@pytest.mark.processes
@pytest.mark.parametrize("topology", ["mesh", pytest.param("routed", marks=pytest.mark.routed)])
def test_the_access_rules_refuse_what_an_identity_may_not_send(tmp_path, topology):
    """The world and green (each enforcing the rules, as `miucb agent` does; routed: the router
    enforces them, the world and green are its clients) subscribe to everything. A process
    holding red's certificate puts on its own plan key (delivered) and on green's plan, the
    world's clock and control/faults, and declares liveliness tokens for itself and for green:
    only its own key and its own token get through. The monitor identity puts on every key:
    nothing gets through. The fault operator's command reaches green (on a mesh forwarded by
    the world, its clients' peer)."""
    keys = keys_dir(tmp_path / "keys")
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    acl = [ROBOTS, ["router1"] if topology == "routed" else []]
    everywhere = [f"{ROOT}/robot/green/plan", f"{ROOT}/world/clock", f"{ROOT}/control/faults",
                  f"{ROOT}/robot/red/plan"]
    rules = dict(acl=acl, topology=topology)
    with Nodes(tmp_path, keys) as n:
        if topology == "routed":
            n.start("router1", "router:router1", mode="router", listen=[ep], gossip=False,
                    duration=14, **rules)
            n.wait_open("router1")
            where = dict(mode="client", connect=[ep])
            world_where = where
        else:
            where = dict(mode="peer", listen=["tcp/127.0.0.1:0"], connect=[ep])
            world_where = dict(mode="peer", listen=[ep])
        n.start("world", "world", sub=[f"{ROOT}/**"], alive=f"{ROOT}/alive/*", duration=12,
                **world_where, **rules)
        n.wait_open("world")
        n.start("green", "robot:green", sub=[f"{ROOT}/**"], duration=11, **where, **rules)
        n.wait_open("green")
        time.sleep(0.5)
        # no rules of their own: what they send is refused by those who receive it
        n.start("red", "robot:red", puts=everywhere, tokens=[f"{ROOT}/alive/red",
                                                             f"{ROOT}/alive/green"],
                duration=4, **where)
        n.start("monitor", "operator:monitor", mode="client", connect=[ep], puts=everywhere,
                duration=4)
        n.start("fault", "operator:fault", mode="client", connect=[ep],
                puts=[f"{ROOT}/control/faults"], duration=4)
        for k in ("red", "monitor", "fault"):
            assert n.procs[k].wait(timeout=30) == 0, n.text(k)
        for k in ("world", "green"):
            n.procs[k].wait(timeout=30)
        heard = {k: set(re.findall(r"^got (\S+) (.*)$", n.text(k), re.M))
                 for k in ("world", "green")}
        alive = set(re.findall(r"^alive (\S+) SampleKind.PUT", n.text("world"), re.M))
    for k in ("world", "green"):
        from_others = {(key, who) for key, who in heard[k] if who != f"from {_self(k)}"}
        assert from_others == {(f"{ROOT}/robot/red/plan", "from robot:red"),
                               (f"{ROOT}/control/faults", "from operator:fault")}, (k, heard)
    assert alive == {f"{ROOT}/alive/red"}, alive


def _self(node: str) -> str:
    return {"world": "world", "green": "robot:green"}[node]


# ---- whole missions -----------------------------------------------------------------------------


def _child_env(pid: int) -> dict[str, str]:
    raw = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    return dict(e.decode(errors="replace").split("=", 1) for e in raw if b"=" in e)


@pytest.mark.processes
@pytest.mark.parametrize("topology", ["mesh", pytest.param("routed", marks=pytest.mark.routed)])
def test_a_tls_mission_equals_simulate_and_operators_attach_with_their_certificate(
        tmp_path, topology):
    """`miucb up` of a runtime.tls team (signed traffic, TLS links, access rules): the same
    mission as `miucb simulate`, bit for bit. Each child holds only its own certificate's and
    key's paths, in the environment (never in argv). `miucb monitor --keys DIR` (the monitor
    operator) sees both robots' states; `miucb fault --keys DIR` (the fault operator) is
    answered by both robots; a monitor without a certificate cannot attach."""
    team = write_team(tmp_path, TEAMS / "paper-two-robots.yaml", mission={"steps": 20},
                      planner={"iterations": 300, "rounds": 2},
                      runtime={"tls": True, "min_step_seconds": 0.3},
                      **({"zenoh": {"topology": "routed", "robots_per_router": 1}}
                         if topology == "routed" else {}))
    tools: list[subprocess.Popen] = []
    try:
        with Up(tmp_path, team) as up:
            up.wait_for(r"world INFO world up", 60)
            keys = up.out_dir / "keys"
            mon = subprocess.Popen(cli("monitor", "--json", "--team", str(team), "--keys",
                                       str(keys)), stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True, start_new_session=True)
            tools.append(mon)
            bare = subprocess.Popen(cli("monitor", "--json", "--team", str(team), "--duration",
                                        "3"), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                    text=True, start_new_session=True)
            tools.append(bare)
            up.wait_for(r"step 1/20 done", 60)
            pids = {n: int(p) for n, p in re.findall(r"^miucb: started (\S+) \(pid (\d+)\)",
                                                     up.text(), re.M)}
            envs = {n: _child_env(p) for n, p in pids.items()}
            argvs = {n: Path(f"/proc/{p}/cmdline").read_bytes() for n, p in pids.items()}
            fault = subprocess.Popen(cli("fault", str(team), "clear", "--keys", str(keys)),
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     start_new_session=True)
            tools.append(fault)
            said = fault.communicate(timeout=60)
            code = up.wait(timeout=120)
            text = up.text() + up.stderr.read_text()
            seen_mon = mon.communicate(timeout=60)
            seen_bare = bare.communicate(timeout=30)
    finally:
        stop_all(tools)
    assert code == 0, text
    results = json.loads((up.out_dir / "results.json").read_text())
    sim = json.loads(json.dumps(simulate(load_scenario(team), 1).to_json()))
    for k in ("history", "confirmations", "steps", "confirmed", "distance", "mechanism"):
        assert results[k] == sim[k], k
    assert "Zenoh links TLS as robot:red" in text and "Traceback" not in text
    assert set(envs) >= {"world", *ROBOTS}, envs.keys()
    for name, env in envs.items():
        identity = {"world": "world"}.get(name, f"router:{name}" if name.startswith("router")
                                          else f"robot:{name}")
        assert env[pki.ENV_KEY] == str(keys / "ids" / f"{pki.file_name(identity)}.key"), env
        assert env[pki.ENV_CERT].endswith(f"{pki.file_name(identity)}.crt")
        assert b".key" not in argvs[name] and b"ids/" not in argvs[name]
    assert fault.returncode == 0 and "applied by green, red" in said[0], said
    objs = [json.loads(line) for line in seen_mon[0].splitlines()]
    seen = {(o.get("robot"), o["kind"]) for o in objs}
    for r in ROBOTS:
        assert (r, "StateMsg") in seen and (r, "PlanMsg") in seen, sorted(seen, key=str)
    assert bare.returncode == 1 and "could not connect" in seen_bare[1], seen_bare
    assert "PlanMsg" not in seen_bare[0]


@pytest.mark.processes
@pytest.mark.routed
def test_a_tls_routed_team_over_two_hosts_equals_simulate(tmp_path):
    """The routed two-host team of tests/test_netns.py over TLS: network namespaces A (router1,
    the world, red) and B (router2, linked to router1 over the veth, and green), every process
    started by hand with only its own certificate in the environment, endpoints on the veth's
    addresses. The mission plays `miucb simulate`'s, bit for bit."""
    from .test_netns import netns_team, our_namespaces, two_hosts

    team = netns_team(tmp_path, mission={"steps": 15}, planner={"iterations": 300, "rounds": 2},
                      runtime={"lease_ms": 1000, "tls": True},
                      zenoh={"topology": "routed", "robots_per_router": 1})
    keys = keys_dir(tmp_path / "keys", ("world", "robot:red", "robot:green", "router:router1",
                                         "router:router2"))
    host = {"router1": "A", "world": "A", "red": "A", "router2": "B", "green": "B"}
    identity = {"router1": "router:router1", "router2": "router:router2", "world": "world",
                "red": "robot:red", "green": "robot:green"}
    procs: dict[str, subprocess.Popen] = {}
    results = tmp_path / "results.json"
    with two_hosts("T", f"10.202.{os.getpid() % 250 + 1}") as hosts:
        try:
            ns = hosts.ns
            router = {h: f"tcp/{hosts.addr[h]}:7447" for h in ns}

            def start(name: str, *args: str) -> None:
                env = {k: v for k, v in os.environ.items() if not k.startswith("MIUCB_TLS_")}
                env.update(pki.TlsFiles.of(keys, identity[name]).env())
                log = open(tmp_path / f"{name}.log", "ab")  # noqa: SIM115 (closed below)
                procs[name] = subprocess.Popen(
                    ["ip", "netns", "exec", ns[host[name]], sys.executable, "-m", "deploy.cli",
                     *args], stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                    cwd=Path(__file__).resolve().parent.parent, env=env)
                log.close()

            def log(name: str) -> str:
                return (tmp_path / f"{name}.log").read_text()

            start("router1", "router", str(team), "--name", "router1", "--listen", router["A"])
            start("router2", "router", str(team), "--name", "router2", "--listen", router["B"],
                  "--connect", router["A"])
            start("world", "world", str(team), "--seed", "1", "--connect", router["A"],
                  "--results", str(results))
            for robot in ("red", "green"):
                start(robot, "agent", str(team), "--robot", robot, "--seed", "1", "--connect",
                      router[host[robot]])
            codes = {n: procs[n].wait(timeout=120) for n in ("world", "red", "green")}
            logs = {n: log(n) for n in procs}
        finally:
            stop_all(procs.values())
    assert [n for n in our_namespaces() if n in hosts.ns.values()] == [], "namespaces left"
    assert all(c == 0 for c in codes.values()), logs
    assert "Zenoh links TLS as router:router2" in logs["router2"], logs["router2"]
    sim = json.loads(json.dumps(simulate(load_scenario(team), 1).to_json()))
    res = json.loads(results.read_text())
    assert res["history"] == sim["history"] and res["confirmations"] == sim["confirmations"]
