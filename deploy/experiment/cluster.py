"""`--cluster ADDRESS`: the same runs on a dask.distributed cluster (a `dask scheduler` and
`dask worker` processes on any machines) instead of the local process pool, each record
appended to runs.jsonl as it comes back, exactly as the pool's are.

dask is imported here only, and only for --cluster: the local pool (the default) needs nothing
of it. Every worker runs `run_task`, the pool's own function, so a run's record is the same
bytes wherever it ran (its wall time aside) as long as every machine has the same miucb code; a
worker whose code gives another scenario hash refuses the run (runner.run_task)."""

from __future__ import annotations

import asyncio
import contextlib
import threading
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from .runner import Progress, collect, run_task

CONNECT_TIMEOUT = 10.0  # seconds to reach the scheduler before giving up
INSTALL_HINT = "python3 -m pip install -e '.[cluster]' in miucb's checkout"


class ClusterError(Exception):
    """dask is not installed or the scheduler cannot be reached (a usage error: exit 2)."""


def require_dask() -> None:
    """ClusterError unless dask.distributed imports (checked before anything is run)."""
    try:
        import distributed  # noqa: F401
    except ImportError as e:
        raise ClusterError(f"--cluster needs dask.distributed, which is not installed "
                           f"({e}): {INSTALL_HINT}") from None


# One run at a time in a worker process, whatever its --nthreads: simulate() is written for a
# process of its own (the local pool's workers run one task each), so a worker with several
# threads runs its tasks in turn rather than risk sharing state between two missions.
_ONE_RUN_AT_A_TIME = threading.Lock()


def run_task_on_worker(task: dict) -> dict:
    """run_task, in a dask worker (one at a time per worker process)."""
    with _ONE_RUN_AT_A_TIME:
        return run_task(task)


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


@contextlib.contextmanager
def connect(address: str, timeout: float | None = None) -> Iterator[Any]:
    """A dask Client of the scheduler at `address` for the block; ClusterError if it cannot
    be reached within `timeout` seconds (probed first: a Client that fails to connect prints
    a traceback when it is collected)."""
    require_dask()
    from distributed import Client
    from distributed.comm import connect as comm_connect

    timeout = CONNECT_TIMEOUT if timeout is None else timeout

    async def probe() -> None:
        comm = await comm_connect(address, timeout=timeout)
        await comm.close()

    try:
        asyncio.run(probe())
    except (OSError, ValueError, TypeError) as e:
        raise ClusterError(f"--cluster {address}: cannot reach the scheduler "
                           f"({_one_line(e)})") from None
    try:
        client = Client(address, timeout=timeout, set_as_default=False)
    except (OSError, ValueError, TimeoutError) as e:
        raise ClusterError(f"--cluster {address}: cannot connect to the scheduler "
                           f"({_one_line(e)})") from None
    try:
        yield client
    finally:
        with contextlib.suppress(Exception):
            client.close()


def worker_count(client: Any) -> int:
    """The workers the scheduler knows now."""
    return len(client.scheduler_info(n_workers=-1).get("workers", {}))


def execute_on_cluster(tasks: list[dict], client: Any, runs_path: Path, progress: Progress,
                       err: IO[str]) -> tuple[list[dict], int]:
    """Submit every task to the cluster and collect the records as they finish (as `execute`
    does the pool's); KeyboardInterrupt cancels what has not run and propagates."""
    from distributed import as_completed

    token = uuid.uuid4().hex[:8]  # two clients running the same experiment never share keys
    keys = [f"miucb-{t['experiment']}-{t['config']}-{t['method']}-{t['seed']}-{token}"
            for t in tasks]
    futures = client.map(run_task_on_worker, tasks, key=keys, pure=False)
    by_key = {f.key: t for f, t in zip(futures, tasks, strict=True)}
    try:
        done = as_completed(futures, loop=client.loop)  # this client's, not a default one
        return collect(((by_key[f.key], f) for f in done), runs_path, progress, err)
    except BaseException:
        with contextlib.suppress(Exception):
            client.cancel(futures)
        raise
