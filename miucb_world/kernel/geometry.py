"""Map geometry: the occupancy grid, motion primitives with collision checks, line of sight, and
per-cell sensor footprints.

Cells are indexed flat, `c = j * nx + i` for column i (x) and row j (y). Poses are (x, y) in metres,
rounded to micrometres after each move so that a pose is a stable dictionary key. Sensing happens
from the cell a robot stands in, so a footprint is a property of a cell and is computed once.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from .numerics import log1p
from .scenario import MapSpec, ScoutSensor, TaskSensor

Pose = tuple[float, float]
# metres: far above the rounding of a sample's coordinate (about 1e-13 m on maps of km), far
# below a cell; a bound only for `GridMap.segment_free`'s quick answer
SAMPLE_SLACK = 1e-9


def round_um(v: float, floor=math.floor) -> float:
    """`round(v, 6)`, bit for bit, in a quarter of its time (a planner rounds two coordinates
    per primitive it tries). With t = v * 1e6 (off from the exact product by under 2e-5 while
    |t| < 1e11), floor(t + 0.5) is the correctly rounded integer unless t is near a half
    (there, and for zero's sign and huge or odd values, `round` itself decides), and m / 1e6 is
    the double nearest to m micrometres, which is what `round` returns."""
    t = v * 1e6
    if not -1e11 < t < 1e11:
        return round(v, 6)
    d = t - floor(t)
    if 0.4999 < d < 0.5001:
        return round(v, 6)
    m = floor(t + 0.5)
    return m / 1e6 if m else round(v, 6)


class GridMap:
    """Obstacles on a regular grid: the true ones (the world's), or those a robot knows."""

    def __init__(self, spec: MapSpec, blocked: np.ndarray | None = None):
        self.spec = spec
        self.nx, self.ny = spec.size
        self.cell = spec.cell
        self.n = self.nx * self.ny
        if blocked is None:
            blocked = spec.blocked_mask()
        self.blocked = blocked
        self.blocked_flat = blocked.ravel()
        self._index_obstacles()
        i, j = np.meshgrid(np.arange(self.nx), np.arange(self.ny))
        self.centres = np.stack([(i.ravel() + 0.5) * self.cell, (j.ravel() + 0.5) * self.cell], 1)

    def with_obstacles(self, cells: np.ndarray) -> GridMap:
        """A new map with `cells` blocked as well (a robot learnt them); this one is unchanged,
        so whoever still holds it (a cache, a teammate's planner) is unaffected."""
        blocked = self.blocked.copy()
        blocked.ravel()[np.asarray(cells, dtype=np.int64)] = True
        g = GridMap.__new__(GridMap)
        g.__dict__.update(self.__dict__)  # spec, sizes, centres: shared, never written
        g.__dict__.pop("_shared", None)  # the geometry cached on this map is not the new one's
        g.blocked, g.blocked_flat = blocked, blocked.ravel()
        g._index_obstacles()
        return g

    def _index_obstacles(self) -> None:
        """Obstacle counts over every rectangle of cells in O(1) (a summed-area table; None
        when the map has no obstacle), for `segment_free`'s quick answer."""
        if not self.blocked.any():
            self._sat = None
            return
        sat = np.zeros((self.ny + 1, self.nx + 1), dtype=np.int64)
        sat[1:, 1:] = self.blocked.astype(np.int64).cumsum(0).cumsum(1)
        self._sat = sat

    def cell_of(self, pose: Pose) -> int:
        """Flat index of the cell holding `pose`, or -1 outside the map."""
        i = math.floor(pose[0] / self.cell)
        j = math.floor(pose[1] / self.cell)
        if 0 <= i < self.nx and 0 <= j < self.ny:
            return j * self.nx + i
        return -1

    def ij(self, c: int) -> tuple[int, int]:
        return c % self.nx, c // self.nx

    def free_at(self, pose: Pose) -> bool:
        c = self.cell_of(pose)
        return c >= 0 and not self.blocked_flat[c]

    def segment_free(self, a: Pose, b: Pose) -> bool:
        """True if the straight segment a-b stays on the map and off obstacles. Sampled every
        quarter cell, which cannot jump over a whole cell. Plain Python: a primitive spans a
        few cells, where numpy's call overhead would dominate.

        First the quick answer, the same as the samples' (`box_free`: every sample lies between
        a and b, to within rounding far below SAMPLE_SLACK); the samples decide the rest."""
        x0, x1 = (a[0], b[0]) if a[0] <= b[0] else (b[0], a[0])
        y0, y1 = (a[1], b[1]) if a[1] <= b[1] else (b[1], a[1])
        if self.box_free(x0 - SAMPLE_SLACK, x1 + SAMPLE_SLACK, y0 - SAMPLE_SLACK,
                         y1 + SAMPLE_SLACK):
            return True
        return self._samples_free(a, b)

    def box_free(self, x0: float, x1: float, y0: float, y1: float) -> bool:
        """True if every cell meeting the box [x0, x1] x [y0, y1] (metres) is on the map and
        free: then so is every point of the box, as `segment_free`'s samples find it
        (`floor(x / cell)` grows with x). An O(1) look-up in the summed-area table."""
        inv = 1.0 / self.cell
        i0, i1 = math.floor(x0 * inv), math.floor(x1 * inv)
        j0, j1 = math.floor(y0 * inv), math.floor(y1 * inv)
        if not (i0 >= 0 and i1 < self.nx and j0 >= 0 and j1 < self.ny):
            return False
        return self._obstacles_in(i0, i1, j0, j1) == 0

    def _obstacles_in(self, i0: int, i1: int, j0: int, j1: int) -> int:
        """Obstacle cells in the rectangle [i0, i1] x [j0, j1] of cells on the map, by the
        summed-area table."""
        sat = self._sat
        if sat is None:
            return 0
        return (sat.item(j1 + 1, i1 + 1) - sat.item(j0, i1 + 1) - sat.item(j1 + 1, i0)
                + sat.item(j0, i0))

    def _samples_free(self, a: Pose, b: Pose) -> bool:
        """`segment_free` by its samples."""
        length = math.hypot(b[0] - a[0], b[1] - a[1])
        k = max(2, int(math.ceil(length / (self.cell * 0.25))) + 1)
        dx, dy = (b[0] - a[0]) / (k - 1), (b[1] - a[1]) / (k - 1)
        inv, nx, ny, blocked = 1.0 / self.cell, self.nx, self.ny, self.blocked_flat
        for s in range(k):
            i = math.floor((a[0] + dx * s) * inv)
            j = math.floor((a[1] + dy * s) * inv)
            if not (0 <= i < nx and 0 <= j < ny) or blocked[j * nx + i]:
                return False
        return True

    def first_blocked(self, a: Pose, b: Pose) -> int:
        """The first obstacle cell the segment a-b enters (sampled as in `segment_free`), or -1
        if it enters none before leaving the map or ending: what a refused move ran into."""
        length = math.hypot(b[0] - a[0], b[1] - a[1])
        k = max(2, int(math.ceil(length / (self.cell * 0.25))) + 1)
        dx, dy = (b[0] - a[0]) / (k - 1), (b[1] - a[1]) / (k - 1)
        for s in range(k):
            i = math.floor((a[0] + dx * s) / self.cell)
            j = math.floor((a[1] + dy * s) / self.cell)
            if not (0 <= i < self.nx and 0 <= j < self.ny):
                return -1
            if self.blocked_flat[j * self.nx + i]:
                return j * self.nx + i
        return -1

    def visible_from(self, c: int, targets: np.ndarray) -> np.ndarray:
        """Line of sight from the centre of cell c to the centres of `targets`: no obstacle cell
        strictly between them (sampled every quarter cell along each ray)."""
        if len(targets) == 0:
            return np.zeros(0, dtype=bool)
        if self.cells_free(c, targets):  # no obstacle where any ray's samples can land
            return np.ones(len(targets), dtype=bool)
        return self._rays_clear(c, targets)

    def _rays_clear(self, c: int, targets: np.ndarray) -> np.ndarray:
        """`visible_from` by its samples."""
        src = self.centres[c]
        dst = self.centres[targets]
        dist = np.hypot(*(dst - src).T)
        k = max(2, int(math.ceil(dist.max() / (self.cell * 0.25))) + 1)
        t = np.linspace(0.0, 1.0, k)[1:-1]
        xs = src[0] + (dst[:, 0:1] - src[0]) * t
        ys = src[1] + (dst[:, 1:2] - src[1]) * t
        i = np.clip(np.floor(xs / self.cell).astype(np.int64), 0, self.nx - 1)
        j = np.clip(np.floor(ys / self.cell).astype(np.int64), 0, self.ny - 1)
        hit = self.blocked[j, i]
        # a sample that lands in the source or the target cell itself does not block
        own = (j * self.nx + i == c) | (j * self.nx + i == targets[:, None])
        return ~(hit & ~own).any(axis=1)

    def cells_free(self, c: int, targets: np.ndarray) -> bool:
        """True if the rectangle of cells spanning cell c and every cell of `targets` holds no
        obstacle: then no ray from c's centre to a target's is blocked, as `visible_from`'s
        samples find it (a sample between two centres lies in a cell between theirs: the
        centres are half a cell from any cell edge, far beyond rounding). O(1) in the
        summed-area table after a pass over `targets`."""
        if self._sat is None:
            return True
        nx = self.nx
        i, j = targets % nx, targets // nx
        ci, cj = c % nx, c // nx
        return self._obstacles_in(min(ci, int(i.min())), max(ci, int(i.max())),
                                  min(cj, int(j.min())), max(cj, int(j.max()))) == 0

    def cells_within(self, c: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Free cells whose centres lie within `radius` metres of cell c's centre, and distances."""
        idx, d = self._within(c, radius)
        keep = (d <= radius + 1e-9) & ~self.blocked_flat[idx]
        return idx[keep], d[keep]

    def blocked_within(self, c: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Obstacle cells whose centres lie within `radius` metres of cell c's centre."""
        idx, d = self._within(c, radius)
        keep = (d <= radius + 1e-9) & self.blocked_flat[idx]
        return idx[keep], d[keep]

    def _within(self, c: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Every cell of the bounding square of the disc, with its centre's distance."""
        ci, cj = self.ij(c)
        r = int(math.ceil(radius / self.cell))
        i0, i1 = max(0, ci - r), min(self.nx, ci + r + 1)
        j0, j1 = max(0, cj - r), min(self.ny, cj + r + 1)
        # row by row, as np.meshgrid's (j, i) grid ravels, without its overhead
        idx = (np.arange(j0, j1)[:, None] * self.nx + np.arange(i0, i1)).ravel()
        return idx, np.hypot(*(self.centres[idx] - self.centres[c]).T)

    def near(self, points: np.ndarray, cells: np.ndarray, reach: float) -> np.ndarray:
        """For each point (x, y), whether some cell of `cells` has its centre within `reach`
        metres: which cached geometry a newly learnt obstacle can change."""
        if len(points) == 0 or len(cells) == 0:
            return np.zeros(len(points), dtype=bool)
        out = np.zeros(len(points), dtype=bool)
        cc = self.centres[np.asarray(cells, dtype=np.int64)]
        for k in range(0, len(points), 4096):  # bounded memory for many points x many cells
            p = points[k:k + 4096]
            d2 = ((p[:, None, :] - cc[None, :, :]) ** 2).sum(axis=2)
            out[k:k + 4096] = (d2 <= reach * reach).any(axis=1)
        return out


class MotionModel:
    """K headings, each a straight primitive of fixed length; illegal ones (off the map, or
    through an obstacle anywhere along the segment) are not offered.

    The legal moves are cached per pose, at most `moves_max` poses. Poses are points of the
    plane, not cells: with K headings a long mission visits ever new ones (the soak's planner
    met about 60 new poses a step, without end, and the world one per robot and step), so an
    unbounded cache grows with the mission's length. Past the bound the older half of the
    entries (in the order they were made) is dropped; a pose asked for again is computed again,
    with the same moves, so nothing but time depends on the bound. What is asked for is near
    where the robots are now: the world asks for each robot's pose of the step, the planner
    for the poses of its tree and rollouts, from its root up to `horizon` primitives on (the
    compiled walk keeps its own tables of them, `CompiledDecMCTS.pose_table_max`). 8,192
    poses hold a step's worth (the soak's planner asked for a few hundred new ones a step at
    most), whatever the map, in about 14 MiB (a pose's moves, K tuples, take about 1.7 KiB)."""

    moves_max = 1 << 13

    def __init__(self, grid: GridMap, step: float, headings: int, moves_max: int | None = None):
        if moves_max is not None:  # the world asks only for the robots' poses of the step
            self.moves_max = moves_max
        self.grid = grid
        self.step = step
        self.headings = headings
        self._d = [(step * math.cos(2 * math.pi * k / headings),
                    step * math.sin(2 * math.pi * k / headings)) for k in range(headings)]
        self._moves: dict[Pose, list[tuple[int, Pose, int]]] = {}
        # every primitive from a pose stays within this of it (`apply` rounds to 5e-7 m): if the
        # square of that half-side is on the map and free, so is every primitive's segment
        self._reach = step + 2 * SAMPLE_SLACK + 1e-6

    def apply(self, pose: Pose, heading: int) -> Pose:
        dx, dy = self._d[heading]
        return (round_um(pose[0] + dx), round_um(pose[1] + dy))

    def moves(self, pose: Pose) -> list[tuple[int, Pose, int]]:
        """Legal (heading, next pose, next cell) from `pose`, cached per pose."""
        m = self._moves.get(pose)
        if m is None:
            g, x, y, r = self.grid, pose[0], pose[1], self._reach
            every = g.box_free(x - r, x + r, y - r, y + r)  # most poses: no segment to check
            m = []
            for k in range(self.headings):
                nxt = self.apply(pose, k)
                if every or g.segment_free(pose, nxt):
                    m.append((k, nxt, g.cell_of(nxt)))
            if len(self._moves) >= self.moves_max:  # the older half goes (see the class)
                for old in list(itertools.islice(self._moves, len(self._moves) // 2)):
                    del self._moves[old]
            self._moves[pose] = m
        return m

    def rebased(self, grid: GridMap, new_obstacles: np.ndarray) -> MotionModel:
        """The same primitives on `grid` (this map plus `new_obstacles`), keeping the cached
        moves of every pose no new obstacle can reach within one primitive."""
        m = MotionModel(grid, self.step, self.headings, self.moves_max)
        poses = list(self._moves)
        if poses:
            # a sample of the segment lies within `step` of the pose; its cell's centre within
            # half a cell diagonal more
            hit = grid.near(np.asarray(poses), new_obstacles, self.step + 1.5 * grid.cell)
            m._moves = {p: self._moves[p] for p, h in zip(poses, hit.tolist(), strict=True)
                        if not h}
        return m

    def legal(self, pose: Pose, heading: int) -> bool:
        return any(k == heading for k, _, _ in self.moves(pose))

    def rollout_poses(self, pose: Pose, actions: list[int] | tuple[int, ...]) -> list[Pose]:
        """Poses after each action; stops at the first illegal action (a stale plan)."""
        return [p for p, _ in self.rollout(pose, actions)]

    def rollout(self, pose: Pose, actions: list[int] | tuple[int, ...]) -> list[tuple[Pose, int]]:
        """(pose, cell) after each action; stops at the first illegal action (a stale plan)."""
        out = []
        for a in actions:  # the next pose from `moves`: the numbers `apply` would compute
            nxt = next((m for m in self.moves(pose) if m[0] == a), None)
            if nxt is None:
                break
            pose = nxt[1]
            out.append((pose, nxt[2]))
        return out


def planning_map(spec: MapSpec) -> GridMap:
    """The map a robot plans on at the start: every obstacle if they are known, else none
    (it learns them by sensing)."""
    if spec.obstacles_known:
        return GridMap(spec)
    return GridMap(spec, np.zeros((spec.size[1], spec.size[0]), dtype=bool))


def visibility_curve(sensor: ScoutSensor, d: np.ndarray) -> np.ndarray:
    """The scout sensor's P(visible) at distances d: piecewise linear, zero beyond range."""
    ds = np.array([p[0] for p in sensor.visibility])
    ps = np.array([p[1] for p in sensor.visibility])
    p = np.interp(d, ds, ps)
    return np.where(d <= sensor.range, p, 0.0)


class Footprints:
    """Per-cell sensor footprint: the cells a sensor may see from a cell, with P(visible).

    Stored as index and log-miss arrays, `log(1 - P(visible))`, because team visibility is a
    product of misses and the planner adds logs. Computed lazily and cached for the mission.
    """

    P_MAX = 1.0 - 1e-12  # keeps log-miss finite for a certain look

    def __init__(self, grid: GridMap, sensor: ScoutSensor | TaskSensor):
        self.grid = grid
        self.sensor = sensor
        self._cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._obstacles: dict[int, np.ndarray] = {}

    @property
    def reach(self) -> float:
        s = self.sensor
        return s.range if isinstance(s, ScoutSensor) else s.radius

    def rebased(self, grid: GridMap, new_obstacles: np.ndarray) -> Footprints:
        """The same sensor on `grid` (this map plus `new_obstacles`), keeping the cached
        footprints no new obstacle can change: those of cells farther than the reach (plus a
        cell, for line-of-sight rays) from every new obstacle."""
        f = Footprints(grid, self.sensor)
        cells = list(self._cache)
        if cells:
            hit = grid.near(grid.centres[cells], new_obstacles, self.reach + 1.5 * grid.cell)
            f._cache = {c: self._cache[c] for c, h in zip(cells, hit.tolist(), strict=True)
                        if not h}
        return f

    def obstacles(self, c: int) -> np.ndarray:
        """Obstacle cells this sensor sees from cell c: within its reach (where the scout's
        visibility curve is above 0) and, with line of sight, not hidden behind another
        obstacle. Seeing an obstacle is certain, so no random number is drawn for it."""
        v = self._obstacles.get(c)
        if v is None:
            s = self.sensor
            idx, d = self.grid.blocked_within(c, self.reach)
            if isinstance(s, ScoutSensor):
                idx = idx[visibility_curve(s, d) > 0]
            if s.line_of_sight and len(idx):
                idx = idx[self.grid.visible_from(c, idx)]
            v = idx.astype(np.int64)
            self._obstacles[c] = v
        return v

    def get(self, c: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(cells int64, P(visible) float64, log-miss float64) for a robot standing in cell c."""
        fp = self._cache.get(c)
        if fp is None:
            fp = self._compute(c)
            self._cache[c] = fp
        return fp

    def _compute(self, c: int):
        s = self.sensor
        if isinstance(s, ScoutSensor):
            idx, d = self.grid.cells_within(c, s.range)
            p = visibility_curve(s, d)
        else:
            idx, d = self.grid.cells_within(c, s.radius)
            p = np.full(len(idx), s.p_visible)
        if s.line_of_sight and len(idx):
            p = np.where(self.grid.visible_from(c, idx), p, 0.0)
        keep = p > 0
        idx, p = idx[keep], np.minimum(p[keep], self.P_MAX)
        return idx, p, log1p(-p)

    def dense(self, c: int) -> np.ndarray:
        """P(visible) over the whole grid (reference and baseline only)."""
        out = np.zeros(self.grid.n)
        idx, p, _ = self.get(c)
        out[idx] = p
        return out


def _shared(grid: GridMap, key: tuple, make):
    """One object per map and key, held by the map itself (so it goes with the map: a cache
    keyed by the map elsewhere would keep it alive, since what it holds refers to the map)."""
    per_grid = grid.__dict__.setdefault("_shared", {})
    v = per_grid.get(key)
    if v is None:
        v = per_grid[key] = make()
    return v[-1]


def shared_footprints(grid: GridMap, sensor: ScoutSensor | TaskSensor) -> Footprints:
    """The process's one `Footprints` of `sensor` on `grid` (the same object): the planners of
    a team run in one process (`miucb simulate`, experiments, the bench) compute each cell's
    footprint once, not once per robot. Held while the grid lives (with the sensor, so that
    its id, the key, is not reused)."""
    return _shared(grid, ("fp", id(sensor)), lambda: (sensor, Footprints(grid, sensor)))


def shared_motion(grid: GridMap, step: float, headings: int) -> MotionModel:
    """The process's one `MotionModel` of (step, headings) on `grid`, as `shared_footprints`."""
    return _shared(grid, ("motion", step, headings),
                   lambda: (MotionModel(grid, step, headings),))
