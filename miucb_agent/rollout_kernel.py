"""The planner's hot path compiled: one call scores a rollout's difference reward against two
teammate fields (a sampled plan and their mean field) from the robot's future cells.

It computes what `objectives.plan_footprint` followed by `objectives.differences` computes (the
pure path, which stays the reference the tests compare against), without building the sparse
footprint: the own looks' log-miss is accumulated per cell in the order `np.bincount` adds it
(so the per-cell sums are the same bits), then folded with the fields in one pass. The totals
may differ from the pure path's in the last bits (numpy's `dot` and `sum` add in other orders).

Compiled by numba on first use and cached on disk (`cache=True`): the first agent process on a
machine pays the compile, later ones load it (docs/planner.md, "The compiled hot path").
"""

from __future__ import annotations

import math
import threading

import numpy as np

from miucb_world.kernel.geometry import Footprints

from .objectives import CellValues, TeamField

_MODES = {"info": 0, "expectimax": 1, "mi_ucb": 2, "mi_ucb_exact": 3}
EXACT_MODE = 3
_kernel = None
_kernel_exact = None
_compiling = threading.Lock()


def _compile():
    """numba is imported here, not at module import: `miucb` commands that never plan (monitor,
    fault, the world) do not pay its import."""
    import numba

    @numba.njit(cache=True, nogil=True)
    def score(cells, table, idx, lm, g2l, fa, fb, av, acc, touched, mode, delta):
        """(f_a, f_b, -1) for the rollout through grid cells `cells`, or (0, 0, c) if cell c's
        footprints are not in `table` yet. table[c] = (scout start, scout length, task start,
        task length) into idx/lm (grid cells seen, their log-miss), start -1 if not filled;
        g2l maps a grid cell to its window index (-1 outside). fa/fb rows: w_scout, z, base of
        each field, per window cell; av: the window cells' CGF weight a. acc/touched:
        scratch of 2 x window cells, left zeroed."""
        for c in cells:
            if table[c, 0] < 0:
                return 0.0, 0.0, c
        n = av.shape[0]
        nt = 0
        ns = 0
        for s in range(2):  # 0: scout looks, 1: task looks (cell j + s*n)
            if s == 0 and mode == 1:  # expectimax values confirmations only
                continue
            if s == 1 and mode == 0 and ns > 0:  # a scout under 'info': information only
                continue
            for c in cells:
                start, length = table[c, 2 * s], table[c, 2 * s + 1]
                for k in range(start, start + length):
                    j = g2l[idx[k]]
                    if j < 0:
                        continue
                    j += s * n
                    if acc[j] == 0.0:  # first look at j (a log-miss is < 0)
                        touched[nt] = j
                        nt += 1
                    acc[j] += lm[k]
            if s == 0:
                ns = nt
        ra = 0.0
        rb = 0.0
        if mode == 1 or (mode == 0 and ns == 0):  # expectimax, or 'info' for a task-only robot
            for t in range(nt):
                j = touched[t]
                if j >= n:
                    e = math.expm1(acc[j])
                    ra -= fa[1, j - n] * e
                    rb -= fb[1, j - n] * e
        else:  # MI-UCB: information plus delta x the CGF's gain; a scout under 'info' summed
            # no task looks, so its CGF part is 0 and this is its information alone
            sa = 0.0
            sb = 0.0
            ga = 0.0
            gb = 0.0
            for t in range(nt):
                j = touched[t]
                if j < n:
                    e = math.expm1(acc[j])
                    sa -= fa[0, j] * e
                    sb -= fb[0, j] * e
                else:
                    u = j - n
                    m = math.exp(acc[j])
                    w = av[u]
                    ga += math.log1p(w - fa[1, u] * m) - fa[2, u]
                    gb += math.log1p(w - fb[1, u] * m) - fb[2, u]
            ra = sa + delta * ga
            rb = sb + delta * gb
        for t in range(nt):
            acc[touched[t]] = 0.0
        return ra, rb, -1

    @numba.njit(cache=True, nogil=True)
    def score_exact(cells, table, idx, lm, pv, g2l, fa, fb, av, acc, touched, cnt, pmf,
                    delta):
        """`score` under mi_ucb_exact: the information term from the own scout looks'
        seen-count pmf per cell (built look by look in pose order, as
        `objectives.plan_footprint(counts=True)` does) against the fields' gain rows: fa/fb
        rows 0..A-1 the gain of a = 1..A own looks that see the cell, then z and base. pv: each
        footprint entry's P(visible). cnt/pmf: scratch per window cell (looks so far, the pmf),
        left zeroed; the caller keeps len(cells) <= A."""
        for c in cells:
            if table[c, 0] < 0:
                return 0.0, 0.0, c
        zr = fa.shape[0] - 2
        ns = 0
        for c in cells:
            start, length = table[c, 0], table[c, 1]
            for k in range(start, start + length):
                j = g2l[idx[k]]
                if j < 0:
                    continue
                m = cnt[j]
                if m == 0:
                    touched[ns] = j
                    ns += 1
                    pmf[j, 0] = 1.0
                v = pv[k]
                w = 1.0 - v
                for a in range(m + 1, 0, -1):
                    pmf[j, a] = pmf[j, a] * w + pmf[j, a - 1] * v
                pmf[j, 0] = pmf[j, 0] * w
                cnt[j] = m + 1
        sa = 0.0
        sb = 0.0
        for t in range(ns):
            j = touched[t]
            for a in range(1, cnt[j] + 1):
                x = pmf[j, a]
                sa += x * fa[a - 1, j]
                sb += x * fb[a - 1, j]
                pmf[j, a] = 0.0
            pmf[j, 0] = 0.0
            cnt[j] = 0
        nt = 0
        for c in cells:  # the task looks: the CGF's gain, as under mi_ucb
            start, length = table[c, 2], table[c, 3]
            for k in range(start, start + length):
                j = g2l[idx[k]]
                if j < 0:
                    continue
                if acc[j] == 0.0:
                    touched[nt] = j
                    nt += 1
                acc[j] += lm[k]
        ga = 0.0
        gb = 0.0
        for t in range(nt):
            u = touched[t]
            m = math.exp(acc[u])
            w = av[u]
            ga += math.log1p(w - fa[zr, u] * m) - fa[zr + 1, u]
            gb += math.log1p(w - fb[zr, u] * m) - fb[zr + 1, u]
            acc[u] = 0.0
        return sa + delta * ga, sb + delta * gb, -1

    return score, score_exact


def _kernels() -> None:
    """Compile the kernels once per process, whichever thread asks first."""
    global _kernel, _kernel_exact
    with _compiling:
        if _kernel is None:
            _kernel, _kernel_exact = _compile()


def warm_up(objective: str) -> None:
    """Import numba and load the kernel `objective` scores rollouts with (from numba's cache,
    or by compiling it) by scoring an empty rollout with the argument types the planner
    passes. An agent process runs this in a thread once its team file is read, so its start and the
    wait for the world and its teammates pay the load instead of the first step. Loads code
    only: no planner state, no result changes."""
    _kernels()
    i1, f1 = np.zeros(1, np.int64), np.zeros(1)
    table, fields = np.full((1, 4), -1, np.int64), np.zeros((3, 1))
    none = np.zeros(0, np.int64)
    if _MODES[objective] == EXACT_MODE:
        _kernel_exact(none, table, i1, f1, f1, i1, fields, fields, f1, f1, i1, i1,
                      np.zeros((1, 1)), 1.0)
    else:
        _kernel(none, table, i1, f1, i1, fields, fields, f1, f1, i1, _MODES[objective], 1.0)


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
        _kernels()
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
        self.mode = _MODES[values.kind]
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
        if self.mode == EXACT_MODE:
            return self._differences_exact(cells, fa, fb)
        while True:
            ra, rb, missing = _kernel(cells, self.table, self.idx, self.lm, self.g2l, fa, fb,
                                      self.av, self.acc, self.touched, self.mode, self.delta)
            if missing < 0:
                return ra, rb
            self._fill(int(missing))

    def _differences_exact(self, cells: np.ndarray, fa: np.ndarray, fb: np.ndarray
                           ) -> tuple[float, float]:
        looks = fa.shape[0] - 2
        if len(cells) > looks or fb.shape[0] != fa.shape[0]:
            raise ValueError(f"a plan of {len(cells)} poses against fields packed for "
                             f"{looks} and {fb.shape[0] - 2} looks")
        if self.pmf.shape[1] < looks + 1:
            self.pmf = np.zeros((len(self.cnt), looks + 1))
        while True:
            ra, rb, missing = _kernel_exact(cells, self.table, self.idx, self.lm, self.pv,
                                            self.g2l, fa, fb, self.av, self.acc, self.touched,
                                            self.cnt, self.pmf, self.delta)
            if missing < 0:
                return ra, rb
            self._fill(int(missing))
