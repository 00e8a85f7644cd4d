"""The planner's hot path compiled: one call scores a rollout's difference reward against two
teammate fields (a sampled plan and their mean field) from the robot's future cells.

It computes what `objectives.plan_footprint` followed by `objectives.differences` computes (the
pure path, which stays the reference the tests compare against), without building the sparse
footprint: the own looks' log-miss is accumulated per cell in the order `np.bincount` adds it
(so the per-cell sums are the same bits), then folded with the fields in one pass. The totals
may differ from the pure path's in the last bits (numpy's `dot` and `sum` add in other orders).

The kernels themselves are in kernels.py (`score`, `score_exact`, and `score_lazy`, which the
compiled walk calls: f_a made only where the rollout looks), compiled by numba on first use and
cached on disk: the first agent process on a machine pays the compile, later ones load it
(docs/planner.md, "The compiled hot path").
"""

from __future__ import annotations

import numpy as np

from miucb_world.kernel.geometry import Footprints

from .objectives import CellValues, TeamField

_kernels = None  # the compiled module, once imported


def _load():
    """Import the compiled scorers (and numba with them) on first use."""
    global _kernels
    if _kernels is None:
        from . import kernels

        _kernels = kernels
    return _kernels


def packed(field: TeamField, looks: int = 1) -> np.ndarray:
    """A field's per-cell arrays as the kernel reads them: rows w_scout, z, base (0 if none);
    under mi_ucb_exact rows gain_1..gain_looks (`TeamField.gains`), z, base, where `looks`
    bounds the own plan's poses."""
    base = np.zeros_like(field.z) if field.base is None else field.base
    if field.seen is not None:
        return np.ascontiguousarray(np.vstack([field.gains(looks), field.z, base]))
    return np.ascontiguousarray(np.stack([field.w_scout, field.z, base]))


class RolloutScorer:
    """The kernel's state for one planner and map: the own sensors' footprints of every cell a
    rollout has stood in, copied once into flat arrays (kept across steps: they depend on the
    map only), and per window (one root) the scratch the kernel sums in."""

    def __init__(self, n: int, scout: Footprints | None, task: Footprints | None):
        self._k = _load()
        self.scout, self.task = scout, task
        self.table = np.full((n, 4), -1, dtype=np.int64)
        self.idx = np.zeros(4096, dtype=np.int64)
        self.lm = np.zeros(4096)
        self.pv = np.zeros(4096)
        self.used = 0
        self.set_window(np.zeros(0, dtype=np.int64), np.full(n, -1, dtype=np.int64))

    def set_window(self, window: np.ndarray, g2l: np.ndarray) -> None:
        """A new root: rollouts are summed over `window` (g2l: grid cell -> window index)."""
        n = len(window)
        self.g2l = g2l
        self.acc = np.zeros(2 * n)
        self.touched = np.zeros(2 * n, dtype=np.int64)
        self.cnt = np.zeros(n, dtype=np.int64)  # mi_ucb_exact's scratch
        self.pmf = np.zeros((n, 1))

    def set_values(self, values: CellValues) -> None:
        """The window's cell values (a new belief or a new window)."""
        self.mode = self._k.MODES[values.kind]
        self.delta = float(values.delta)
        self.av = np.ascontiguousarray(values.a, dtype=float)

    def _fill(self, cell: int) -> None:
        """Copy grid cell `cell`'s footprints into the flat arrays."""
        parts = [fp.get(cell) if fp is not None else None for fp in (self.scout, self.task)]
        need = sum(len(p[0]) for p in parts if p is not None)
        if self.used + need > len(self.idx):
            size = max(2 * len(self.idx), self.used + need)
            self.idx = np.concatenate([self.idx, np.zeros(size - len(self.idx), np.int64)])
            self.lm = np.concatenate([self.lm, np.zeros(size - len(self.lm))])
            self.pv = np.concatenate([self.pv, np.zeros(size - len(self.pv))])
        for s, p in enumerate(parts):
            k = len(p[0]) if p is not None else 0
            self.table[cell, 2 * s], self.table[cell, 2 * s + 1] = self.used, k
            if k:
                self.idx[self.used:self.used + k] = p[0]
                self.pv[self.used:self.used + k] = p[1]
                self.lm[self.used:self.used + k] = p[2]
                self.used += k

    def differences(self, cells: list[int], fa: np.ndarray, fb: np.ndarray
                    ) -> tuple[float, float]:
        """(f_a, f_b) of the own plan through grid cells `cells`, for the packed fields fa and
        fb: `objectives.differences(a, b, plan_footprint(cells, ...))` in window indices."""
        cells = np.array(cells, dtype=np.int64)
        if self.mode == self._k.EXACT:
            return self._differences_exact(cells, fa, fb)
        ra, rb, _ = self.until_filled(lambda: self._k.score(
            cells, self.table, self.idx, self.lm, self.g2l, fa, fb, self.av, self.acc,
            self.touched, self.mode, self.delta))
        return ra, rb

    def _differences_exact(self, cells: np.ndarray, fa: np.ndarray, fb: np.ndarray
                           ) -> tuple[float, float]:
        looks = fa.shape[0] - 2
        if len(cells) > looks or fb.shape[0] != fa.shape[0]:
            raise ValueError(f"a plan of {len(cells)} poses against fields packed for "
                             f"{looks} and {fb.shape[0] - 2} looks")
        if self.pmf.shape[1] < looks + 1:
            self.pmf = np.zeros((len(self.cnt), looks + 1))
        ra, rb, _ = self.until_filled(lambda: self._k.score_exact(
            cells, self.table, self.idx, self.lm, self.pv, self.g2l, fa, fb, self.av, self.acc,
            self.touched, self.cnt, self.pmf, self.delta))
        return ra, rb

    def until_filled(self, call):
        """`call()`'s result once no footprint it needs is missing: a kernel call returns the
        cell whose footprints are not in the table yet (last, or alone), -1 if none; the cell
        is filled and the call made again (it reads the arrays afresh)."""
        while True:
            out = call()
            missing = out[-1] if isinstance(out, tuple) else out
            if missing < 0:
                return out
            self._fill(int(missing))
