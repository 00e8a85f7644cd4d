"""`miucb bench --security`: what signing costs.

Per message: sign and verify, in microseconds, with HMAC-SHA256 (the single mission key of
before, computed here over the same fields even though the mode is gone) and with Ed25519
(`cryptography`, a key per process: what every message carries now), at a typical plan
message's size (a PlanMsg of the default planner: 10 sequences of 8 primitives) and at 1 KiB.

Per step: the median wall time per step of lockstep teams of 8 and 32 robot processes (the
weak-scaling teams of `bench --scale`, a short mission) through `miucb up`, once per signature
mode in :data:`MODES`, in the same run. A mode is a name, the team file's extra `runtime`
settings and, for the HMAC mode, another tree: the HMAC code was deleted, so its teams run
from a `git worktree` of the last commit that had it (:data:`HMAC_COMMIT`), made for the run
and removed after it; without git (or that commit) its column says "not measured". A new mode
(Ed25519 + TLS: ``Mode("ed25519+tls", {"tls": True})``) is one more entry of the list.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import os
import secrets
import struct
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from deploy.bench.scale import run_team

HMAC_COMMIT = "7cfe37b"  # main before the key per process: the HMAC mode's last commit
SIZES = (8, 32)
ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Mode:
    """One signature mode of the per-step table."""

    name: str
    runtime: dict = field(default_factory=dict)  # team file runtime settings to add
    commit: str | None = None  # run from a worktree of this commit (None: this tree)


MODES = [
    Mode("hmac", commit=HMAC_COMMIT),
    Mode("ed25519"),
    Mode("ed25519+tls", {"tls": True}),
]


def plan_payload() -> bytes:
    """A typical plan message: the default planner's 10 sequences of 8 primitives."""
    from miucb_agent.protocol import PlanMsg
    from miucb_world.kernel.wire import encode

    msg = PlanMsg(robot="r12", step=17, round=2, pose=(31.0, 47.0),
                  sequences=[[(i + k) % 8 for k in range(8)] for i in range(10)],
                  q=[0.1] * 10)
    return encode(msg)


def _hmac_sign(key: bytes, kind: bytes, keyexpr: str, sender: str, seq: int,
               payload: bytes) -> bytes:
    """The HMAC of before (`miucb_world/kernel/security.py` at 7cfe37b: `_mac`)."""
    h = hmac.new(key, b"miucb-sig/1\x00", hashlib.sha256)
    k, s = keyexpr.encode(), sender.encode()
    h.update(kind + struct.pack(">I", len(k)) + k + struct.pack(">B", len(s)) + s
             + struct.pack(">Q", seq))
    h.update(struct.pack(">Q", len(payload)))
    h.update(payload)
    return h.digest()


def _hmac_costs(key: str, sender: str, seq: int, payload: bytes) -> tuple[float, float]:
    secret = secrets.token_bytes(32)
    mac = _hmac_sign(secret, b"P", key, sender, seq, payload)

    def mac_sign():
        return _hmac_sign(secret, b"P", key, sender, seq, payload)

    def mac_verify():
        return hmac.compare_digest(mac, _hmac_sign(secret, b"P", key, sender, seq, payload))

    return _per_call_us(mac_sign), _per_call_us(mac_verify)


def _per_call_us(fn: Callable[[], object], seconds: float = 0.3) -> float:
    """The best of 7 runs of the mean time of one call, in microseconds (the least disturbed
    by whatever else runs on the machine, as `timeit` advises)."""
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < 0.05:  # warm up, and size the runs
        fn()
        n += 1
    reps = max(50, int(n * seconds / 0.05 / 5))
    runs = []
    for _ in range(7):
        t = time.perf_counter()
        for _ in range(reps):
            fn()
        runs.append((time.perf_counter() - t) / reps * 1e6)
    return min(runs)


def message_costs() -> list[tuple[str, int, float, float]]:
    """(mode, payload bytes, sign us, verify us) per mode and size."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from miucb_world.kernel.security import digest, sign

    key = "miucb/weak-32/robot/r12/plan"
    sender, seq = "robot:r12", time.time_ns() // 1000
    rows = []
    for payload in (plan_payload(), secrets.token_bytes(1024)):
        rows.append(("hmac-sha256", len(payload), *_hmac_costs(key, sender, seq, payload)))
        priv = Ed25519PrivateKey.generate()
        pub = priv.public_key()
        sig = sign(priv, b"P", key, sender, seq, payload)

        def ed_sign(p=payload, k=priv):
            return sign(k, b"P", key, sender, seq, p)

        def ed_verify(p=payload, k=pub, s=sig):
            return k.verify(s, digest(b"P", key, sender, seq, p))

        rows.append(("ed25519", len(payload), _per_call_us(ed_sign), _per_call_us(ed_verify)))
    return rows


def _worktree(commit: str, where: Path) -> Path | None:
    """A detached git worktree of `commit` at `where`, or None (no git, no such commit)."""
    try:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(where),
                        commit], check=True, capture_output=True, timeout=120)
    except (OSError, subprocess.SubprocessError):
        return None
    return where


def _remove_worktree(where: Path) -> None:
    subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(where)],
                   capture_output=True, timeout=120, check=False)


def run_security(sizes: tuple[int, ...] = SIZES, steps: int = 10, iterations: int = 200,
                 modes: list[Mode] | None = None) -> int:
    """Print both tables; exit status 1 if a team's mission failed."""
    import cryptography

    modes = MODES if modes is None else modes
    print(f"sign and verify per message (cryptography {cryptography.__version__}, this "
          "process, one core; the best of 7 runs):", flush=True)
    print(f"{'mode':>12}{'bytes':>7}{'sign us':>9}{'verify us':>11}")
    for mode, n, s, v in message_costs():
        print(f"{mode:>12}{n:>7}{s:>9.1f}{v:>11.1f}", flush=True)
    print(f"\nlockstep teams of {', '.join(map(str, sizes))} robot processes (bench --scale's "
          f"weak-scaling teams), {steps} steps, {iterations} rollouts per robot per step, "
          "through `miucb up` on loopback, once per mode; s/step: median wall time per step "
          "(CPU s: all the mission's processes, the whole run)", flush=True)
    width = max([26, *(len(m.name) + 17 for m in modes)])
    print(f"{'robots':>6}" + "".join(f"{m.name + ' s/step (CPU s)':>{width}}" for m in modes),
          flush=True)
    failed = False
    with tempfile.TemporaryDirectory() as d:
        trees: dict[str, Path | None] = {}
        try:
            for m in modes:
                if m.commit is not None and m.commit not in trees:
                    trees[m.commit] = _worktree(m.commit, Path(d) / f"tree-{m.commit}")
            for n in sizes:
                cells = []
                for m in modes:
                    env, cwd = None, None
                    if m.commit is not None:
                        tree = trees[m.commit]
                        if tree is None:
                            cells.append("not measured")
                            continue
                        env = {**os.environ, "PYTHONPATH": str(tree)}
                        cwd = str(tree)
                    r = run_team(n, steps, iterations, Path(d), tag=f"-{m.name}",
                                 runtime=m.runtime, env=env, cwd=cwd)
                    failed |= r["exit"] != 0
                    step_s = r["step_s"]
                    cpu = r.get("cpu_s", math.nan)
                    cells.append("failed" if r["exit"] != 0 else
                                 f"{step_s:.3f} ({cpu:.0f})" if not math.isnan(step_s)
                                 else "n/a")
                    if r["exit"] != 0:
                        print("  " + m.name + " mission failed:\n    " +
                              "\n    ".join(r.get("tail", [])), flush=True)
                print(f"{n:>6}" + "".join(f"{c:>{width}}" for c in cells), flush=True)
        finally:
            for tree in trees.values():
                if tree is not None:
                    _remove_worktree(tree)
    return 1 if failed else 0


__all__ = ["HMAC_COMMIT", "MODES", "Mode", "message_costs", "plan_payload", "run_security"]
