"""The fault injector's timer: delayed deliveries, rule expiries and live commands run here,
never on Zenoh's callback threads (which must only hand data over and return).

One daemon thread keeps a heap of due calls; without the thread (tests with a fake clock) the
caller runs what is due with `run_due()`.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
from collections.abc import Callable

from miucb_world.kernel.bus import BusClosedError

__all__ = ["Scheduler"]

log = logging.getLogger("miucb.faults")


class Scheduler:
    """A heap of (due, seq, fn). Threaded: one daemon thread runs each fn when due. Not threaded
    (tests with a fake clock): `run_due()` runs what is due now."""

    def __init__(self, clock: Callable[[], float], threaded: bool) -> None:
        self.clock = clock
        self._heap: list[tuple[float, int, Callable[[], None]]] = []
        self._seq = itertools.count()
        self._cv = threading.Condition()
        self._stop = False
        self._thread: threading.Thread | None = None
        if threaded:
            self._thread = threading.Thread(target=self._run, name="miucb-faults", daemon=True)
            self._thread.start()

    def at(self, due: float, fn: Callable[[], None]) -> None:
        with self._cv:
            if self._stop:
                return
            heapq.heappush(self._heap, (due, next(self._seq), fn))
            self._cv.notify()

    def pending(self) -> int:
        with self._cv:
            return len(self._heap)

    @staticmethod
    def _call(fn: Callable[[], None]) -> None:
        try:
            fn()
        except BusClosedError:
            pass
        except Exception:
            log.exception("delayed delivery failed")

    def run_due(self) -> int:
        """Run everything due by the clock (in due order); returns how many ran."""
        n = 0
        while True:
            with self._cv:
                if not self._heap or self._heap[0][0] > self.clock():
                    return n
                _, _, fn = heapq.heappop(self._heap)
            self._call(fn)
            n += 1

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._stop:
                    if not self._heap:
                        self._cv.wait()
                        continue
                    wait = self._heap[0][0] - self.clock()
                    if wait <= 0:
                        break
                    self._cv.wait(wait)
                if self._stop:
                    return
                _, _, fn = heapq.heappop(self._heap)
            self._call(fn)

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._heap.clear()
            self._cv.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
