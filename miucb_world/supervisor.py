"""Children of `miucb up` die with it: the launcher names itself in each child's environment,
and the child watches for its parent to change. Kept free of Zenoh so the launcher can import
it."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time

SUPERVISOR_ENV = "MIUCB_SUPERVISOR"  # `miucb up` puts its own pid here for each child
SUPERVISOR_POLL_S = 0.25


def die_with_supervisor() -> None:
    """A child of `miucb up` ends (SIGTERM to itself, so its clean shutdown runs) as soon as its
    launcher is gone, however the launcher died: a kill -9 cannot leave robots running
    unsupervised with their output going nowhere. Watches the parent pid from a daemon thread;
    does nothing outside `miucb up` (no MIUCB_SUPERVISOR in the environment)."""
    want = os.environ.get(SUPERVISOR_ENV, "")
    if not want.isdigit():
        return

    def watch() -> None:
        while os.getppid() == int(want):
            time.sleep(SUPERVISOR_POLL_S)
        with contextlib.suppress(OSError):  # the launcher read our stderr: likely a dead pipe
            print(f"miucb: the launcher (pid {want}) is gone; stopping", file=sys.stderr,
                  flush=True)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name="supervisor-watch", daemon=True).start()
