"""Dec-MCTS with every rollout and q-update evaluation scored by the compiled kernel
(rollout_kernel.py), the tree still walked in Python.

It is the Python half of the pair the tests hold bit for bit (tests/test_walk_kernel.py plays
it and `CompiledDecMCTS` through whole missions): the compiled walk scores with the same kernel,
so the two must agree to the last bit, which numpy's formulas (the reference `DecMCTS`) only
do to rounding. The kernel takes the plan's cells instead of its footprint and the teammates'
fields as packed rows (`packed`), built here from dense per-plan rows in the order `TeamField`
adds them, so the same values.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from miucb_world.kernel.geometry import GridMap
from miucb_world.kernel.numerics import exp, log1p

from .decmcts import DecMCTS, _Teammate
from .objectives import PlanFootprint, TeamField
from .rollout_kernel import RolloutScorer, packed


class KernelScoredDecMCTS(DecMCTS):
    """`DecMCTS` scoring plans with the compiled kernel: the same values to rounding."""

    _scorer: RolloutScorer | None = None  # made for the map's footprints (`_new_epoch`)

    def set_grid(self, grid: GridMap, new_obstacles: np.ndarray) -> None:
        self._scorer = None  # the footprints change with the map: a scorer for the new ones
        super().set_grid(grid, new_obstacles)

    def _new_epoch(self) -> None:
        if self._scorer is None:
            self._scorer = RolloutScorer(self.grid.n, self.scout, self.task)
        super()._new_epoch()
        self._scorer.set_window(self.window, self.g2l)
        self._dense_rows: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}
        self._local_plans: dict[tuple[str, int], list[PlanFootprint]] = {}  # mi_ucb_exact

    def _teammate_epoch(self) -> None:
        super()._teammate_epoch()
        self._mean_packed = packed(self._mean_field, self.params.horizon)
        self._scorer.set_values(self._local_values)

    def _score_rollout(self, cells: list[int]) -> tuple[list[int], float, float]:
        sampled = self._field(self._sample_combo())
        f, fm = self._scorer.differences(cells, sampled.packed, self._mean_packed)
        return cells, f, fm

    def _own_plan(self, cells: list[int]) -> list[int]:
        return cells

    def _plan_value(self, own: list[int], combo: tuple) -> float:
        field = self._field(combo)
        return self._scorer.differences(own, field.packed, field.packed)[0]

    def _build_field(self, combo: tuple) -> SimpleNamespace:
        return self._packed_field(combo)

    def _packed_field(self, combo: tuple) -> SimpleNamespace:
        """The compiled path's TeamField: only its packed rows (w_scout, z, base), built from
        each teammate plan's dense window log-miss (kept per epoch), in the same order of
        additions as TeamField, so the same values. With many teammates most sampled combos are
        new, and building them sparsely was half a step's time."""
        v = self._local_values
        if v.exact:
            return self._packed_exact(combo)
        ls, lt = np.zeros(len(self.window)), np.zeros(len(self.window))
        for r, version, i in combo:
            rows = self._dense_rows.get((r, version))
            if rows is None:
                rows = self._dense_rows[(r, version)] = self._dense_plans(self.teammates[r])
            ls += rows[0][i]
            lt += rows[1][i]
        out = np.empty((3, len(self.window)))
        miss_s, miss_t = exp(ls), exp(lt)
        np.multiply(miss_s, v.info, out=out[0])
        if v.kind in ("expectimax", "info"):
            np.multiply(miss_t, v.open_p, out=out[1])
            out[2] = 0.0
        else:
            np.multiply(miss_t, v.a, out=out[1])
            log1p(v.a - out[1], out=out[2])
        return SimpleNamespace(packed=out, nbytes=out.nbytes)

    def _packed_exact(self, combo: tuple) -> SimpleNamespace:
        """`_packed_field` under mi_ucb_exact: a TeamField of the combo's window footprints
        (kept per teammate version), packed for a plan of up to `horizon` poses. Built as the
        pure path builds it, so the same values."""
        fps = []
        for r, version, i in combo:
            local = self._local_plans.get((r, version))
            if local is None:
                local = self._local_plans[(r, version)] = [
                    self._local(f) for f in self.teammates[r].footprints]
            fps.append(local[i])
        out = packed(TeamField(self._local_values, fps), self.params.horizon)
        return SimpleNamespace(packed=out, nbytes=out.nbytes)

    def _dense_plans(self, tm: _Teammate) -> tuple[np.ndarray, np.ndarray]:
        """Each of a teammate's plans as dense (scout, task) log-miss over the window."""
        n = len(self.window)
        ds, dt = np.zeros((len(tm.footprints), n)), np.zeros((len(tm.footprints), n))
        for k, f in enumerate(tm.footprints):
            lf = self._local(f)
            ds[k, lf.scout_cells] = lf.scout_logmiss
            dt[k, lf.task_cells] = lf.task_logmiss
        return ds, dt
