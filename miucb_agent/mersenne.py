"""Python's random number stream (CPython's Mersenne Twister) in a numpy array, so that a
compiled planner draws the very numbers `random.Random` would, in the same order.

The state is `random.Random.getstate()`'s 624 words and index, held in a uint64 array that the
compiled tree walk (kernels.py) and the Python side of the planner both draw from. `random`
and `shuffle` follow CPython 3.11's `random.random`, `getrandbits` (k <= 32),
`_randbelow_with_getrandbits` and `shuffle` (the code is in kernels.py);
tests/test_walk_kernel.py checks them draw for draw.
"""

from __future__ import annotations

import random

import numpy as np


def _kernels():
    """The compiled module (kernels.py: `rand`, `shuffle` and the state size `N`), imported,
    and numba with it, on first use."""
    from . import kernels

    return kernels


def state_of(rng: random.Random) -> np.ndarray:
    """A Random's state as the array the compiled functions draw from."""
    version, words, _ = rng.getstate()
    if version != 3 or len(words) != _kernels().N + 1:
        raise ValueError(f"not a Mersenne Twister state (version {version}, {len(words)} words)")
    return np.array(words, dtype=np.uint64)


class SharedRandom:
    """`random.Random`'s `random` and `shuffle` on a state array the compiled walk also draws
    from: one stream, whichever side draws."""

    def __init__(self, rng: random.Random):
        self.state = state_of(rng)
        k = _kernels()
        self._rand, self._shuffle = k.rand, k.shuffle

    def random(self) -> float:
        return self._rand(self.state)

    def shuffle(self, x: list) -> None:
        a = np.array(x, dtype=np.int64)
        self._shuffle(self.state, a, len(a))
        x[:] = a.tolist()

    def getstate(self) -> tuple:
        return (3, tuple(int(v) for v in self.state), None)

    def as_random(self) -> random.Random:
        """A `random.Random` at this stream's position."""
        r = random.Random()
        r.setstate(self.getstate())
        return r
