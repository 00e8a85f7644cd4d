"""The scenario schema: map, targets, prior, sensors, robots, mission and planner parameters.

A team file is YAML validated by these pydantic models. Everything the paper leaves open (grid,
sensor ranges, confusion matrix, delta, planner budget) is a field here, so a result can always be
traced to the file that produced it.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Literal

import numpy as np
import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_serializer,
    model_validator,
)

from .map_image import MapImageError, ascii_rows, read_map, read_map_yaml


class ScenarioError(ValueError):
    """A team file that cannot be used; the message names the file, the field and the reason."""


# Bounds on a team file; generous for real teams, and what keeps a bad file from hanging or
# exhausting a process (raise them here if a real team needs more).
MAX_TEAM_FILE_BYTES = 1 << 20
MAX_DEPTH = 32  # nesting of YAML mappings and lists
MAX_VALUES = 200_000  # scalars, lists and mappings, aliases counted each time they are used
MAX_ROBOTS = 256
MAX_MAP_CELLS = 4_000_000  # a map's cells, however given (size, ascii, image)
MAX_ITERATIONS = 1_000_000  # rollouts per robot per step
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml's when there: 5x faster


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class MapSpec(_Strict):
    """A grid of `size[0] x size[1]` cells of `cell` metres. The world always enforces the
    obstacles; `obstacles_known` says whether the robots also know them from the start. A team
    file's `image` (a map_server map) is read by `load_team_file` and arrives here as the
    `size` and `ascii` grid it makes, so whatever holds or hashes a scenario holds the map's
    content, not a path."""

    size: tuple[int, int] = Field(description="cells along x and y")
    cell: float = Field(1.0, gt=0, description="cell edge in metres")
    obstacles: list[tuple[int, int, int, int]] = Field(
        default_factory=list, description="rectangles [x0, y0, x1, y1] in cells, half-open"
    )
    ascii: str | None = Field(
        None, description="occupancy rows, top row = highest y; '#' obstacle, anything else free"
    )
    obstacles_known: bool = Field(
        True, description="robots know the obstacles from the start; false: their planning map "
        "starts free and obstacles are discovered by sensing (cells a sensor sees within its "
        "reach, the cell a refused move ran into) and shared in the readings")
    origin: tuple[float, float] = Field(
        (0.0, 0.0), description="where the grid's lower-left corner is in the map frame (m): a "
        "map_server map's `origin`; every position in the team file is from that corner, so a "
        "position (x, y) is (origin[0] + x, origin[1] + y) in the map frame (what ROS 2 sees)")

    @field_validator("origin")
    @classmethod
    def _origin(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not all(math.isfinite(x) for x in v):
            raise ValueError("two finite numbers [x, y] expected")
        return v

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        # left out at its default, so a scenario without a map frame hashes as it did before
        data = handler(self)
        if tuple(self.origin) == (0.0, 0.0):
            data.pop("origin", None)
        return data

    @field_validator("size")
    @classmethod
    def _size(cls, v: tuple[int, int]) -> tuple[int, int]:
        if v[0] < 1 or v[1] < 1 or v[0] * v[1] > MAX_MAP_CELLS:
            raise ValueError(f"each side must be >= 1 and the grid at most {MAX_MAP_CELLS:,} "
                             "cells")
        return v

    @model_validator(mode="after")
    def _check(self) -> MapSpec:
        nx, ny = self.size
        for r in self.obstacles:
            x0, y0, x1, y1 = r
            if not (0 <= x0 < x1 <= nx and 0 <= y0 < y1 <= ny):
                raise ValueError(f"obstacle {list(r)} must satisfy 0 <= x0 < x1 <= {nx}, "
                                 f"0 <= y0 < y1 <= {ny}")
        if self.ascii is not None:
            rows = [row for row in self.ascii.splitlines() if row.strip()]
            if len(rows) != ny or any(len(row) != nx for row in rows):
                raise ValueError(f"ascii map must have {ny} rows of {nx} characters")
        return self

    @property
    def extent(self) -> tuple[float, float]:
        return self.size[0] * self.cell, self.size[1] * self.cell

    def blocked_mask(self) -> np.ndarray:
        """(ny, nx) bool: the rectangles and the ASCII map's '#' cells (top row = highest y)."""
        nx, ny = self.size
        blocked = np.zeros((ny, nx), dtype=bool)
        for x0, y0, x1, y1 in self.obstacles:
            blocked[y0:y1, x0:x1] = True
        if self.ascii is not None:
            rows = [row for row in self.ascii.splitlines() if row.strip()]
            chars = np.frombuffer("".join(rows).encode("utf-32-le"), dtype=np.uint32)
            blocked |= (chars == ord("#")).reshape(ny, nx)[::-1]
        return blocked


class ScoutSensor(_Strict):
    """Long range, low resolution: sees a cell with a probability that falls with distance, then
    reports a noisy occupancy bit through a confusion matrix."""

    kind: Literal["scout"]
    range: float = Field(gt=0, description="metres; nothing is seen beyond it")
    visibility: list[tuple[float, float]] = Field(
        description="(distance m, probability) points, interpolated linearly, 0 beyond range"
    )
    line_of_sight: bool = True
    p_detect: float = Field(gt=0, lt=1, description="P(y=1 | target)")
    p_false: float = Field(gt=0, lt=1, description="P(y=1 | no target)")

    @model_validator(mode="after")
    def _check(self) -> ScoutSensor:
        ds = [d for d, _ in self.visibility]
        if not self.visibility or ds != sorted(ds) or ds[0] < 0:
            raise ValueError("visibility needs distances in increasing order from >= 0")
        if any(not 0 <= p <= 1 for _, p in self.visibility):
            raise ValueError("visibility probabilities must lie in [0, 1]")
        if self.p_detect <= self.p_false:
            raise ValueError("p_detect must exceed p_false, or a detection carries no evidence")
        return self


class TaskSensor(_Strict):
    """Short range: confirms a target in any visible cell within `radius`."""

    kind: Literal["task"]
    radius: float = Field(gt=0, description="metres")
    p_visible: float = Field(1.0, gt=0, le=1, description="P(a cell in radius is seen)")
    line_of_sight: bool = True


Sensor = ScoutSensor | TaskSensor


class RobotSpec(_Strict):
    id: str = Field(pattern=r"^[A-Za-z][A-Za-z0-9_-]{0,31}$")
    roles: list[Literal["scout", "task"]] = Field(min_length=1)
    start: tuple[float, float] = Field(description="metres")
    step: float = Field(2.5, gt=0, description="length of one motion primitive, metres")
    scout_sensor: str | None = None
    task_sensor: str | None = None

    @property
    def is_scout(self) -> bool:
        return "scout" in self.roles

    @property
    def is_task(self) -> bool:
        return "task" in self.roles


class TargetSpec(_Strict):
    count: int | None = Field(None, ge=0, description="placed by seed on free cells")
    cells: list[tuple[int, int]] | None = Field(None, description="explicit target cells")

    @model_validator(mode="after")
    def _one(self) -> TargetSpec:
        if (self.count is None) == (self.cells is None):
            raise ValueError("give exactly one of 'count' or 'cells'")
        return self


class PlannerParams(_Strict):
    """Dec-MCTS parameters (Best et al. 2019, Algorithms 1-3)."""

    horizon: int = Field(8, ge=1, le=64, description="primitives per planned sequence")
    iterations: int = Field(1000, ge=1, le=MAX_ITERATIONS,
                            description="rollouts per mission step, per robot")
    rounds: int = Field(4, ge=1, le=1000, description="plan exchanges per step (lockstep)")
    rollouts_per_update: int = Field(10, ge=1, description="GrowTree samples per q update")
    updates_per_resample: int = Field(2, ge=1, description="tau: q updates between X resamples")
    top_n: int = Field(10, ge=1, le=64, description="|X_r|, sequences in the plan distribution")
    gamma: float = Field(0.95, gt=0.5, lt=1, description="D-UCT discount")
    c_p: float = Field(0.36, gt=1 / math.sqrt(8), description="D-UCT exploration constant")
    alpha: float = Field(0.3, gt=0, le=1, description="q update step")
    beta0: float = Field(0.1, gt=0, description="initial temperature of the q update")
    beta_cooling: float = Field(0.9, gt=0, le=1, description="beta multiplier per q update")
    beta_min: float = Field(0.005, gt=0, description="beta stops cooling here")
    rollout_random: float = Field(
        0.1, ge=0, le=1, description="share of rollout moves drawn at random; the rest are "
        "greedy on the planner's potential map")
    pc_samples: int = Field(
        16, ge=1, le=10_000,
        description="teammate joint plans per q-update expectation (exact if fewer)")


class MissionSpec(_Strict):
    steps: int = Field(ge=1, le=100_000)
    objective: Literal["mi_ucb", "mi_ucb_exact", "expectimax", "info", "lawnmower",
                       "random"] = Field(
        "mi_ucb", description="mi_ucb or expectimax (the paper); mi_ucb_exact: MI-UCB with "
        "the scouts' information computed exactly over repeated looks at a cell; baselines: "
        "info (scouts maximise information only, task-only robots expected reward), "
        "lawnmower, random")
    delta: float = Field(0.5, gt=0, le=1, description="MI-UCB weight on the CGF")
    headings: int = Field(8, ge=3, le=64, description="motion primitives per step")
    task_reports_empty: bool = Field(
        True, description="a task sensor's look at an empty cell is shared as 'empty'"
    )
    end_when_all_confirmed: bool = Field(
        True, description="the mission ends once every target is confirmed; false: it runs "
        "all its steps (a fixed length, so confirmations and distance are counted over the same "
        "steps for every method)")


class UnreportedEvent(_Strict):
    """A scripted lost confirmation: a task-sensor hit matching every given field is not
    reported (the robot itself does not know it saw the target)."""

    robot: str | None = Field(None, description="whose hit; default: any robot's")
    cell: tuple[int, int] | None = Field(None, description="which target cell; default: any")
    from_step: int = Field(0, ge=0, description="first mission step it applies to")
    to_step: int | None = Field(None, ge=0, description="last step it applies to (inclusive); "
                                "default: the end of the mission")

    @model_validator(mode="after")
    def _order(self) -> UnreportedEvent:
        if self.to_step is not None and self.to_step < self.from_step:
            raise ValueError("to_step must be >= from_step")
        return self


class UnreportedSpec(_Strict):
    """Confirmations not reported to the team: by probability, and scripted."""

    probability: float = Field(
        0.0, ge=0, le=1, description="each task-sensor hit of a target not yet confirmed is "
        "lost with this probability (drawn per seed, robot, step and cell)")
    robots: list[str] | None = Field(
        None, description="robots the probability applies to; default: every task robot")
    events: list[UnreportedEvent] = Field(
        default_factory=list, description="scripted lost confirmations")


class BlindSpell(_Strict):
    """A scout sensor that returns nothing for a while (steps `from_step..to_step`)."""

    robot: str = Field(description="a robot with the scout role")
    from_step: int = Field(ge=0, description="first blind step")
    to_step: int = Field(ge=0, description="last blind step (inclusive)")

    @model_validator(mode="after")
    def _order(self) -> BlindSpell:
        if self.to_step < self.from_step:
            raise ValueError("to_step must be >= from_step")
        return self


class PerceptionSpec(_Strict):
    """Perception and sensor failures (the paper's demonstrations). Off by default; when off,
    no random number is drawn for them, so every other result is unchanged."""

    unreported: UnreportedSpec = Field(
        default_factory=UnreportedSpec, description="confirmations not reported to the team")
    blind: list[BlindSpell] = Field(
        default_factory=list, description="periods in which a scout sensor sees nothing")

    @property
    def active(self) -> bool:
        u = self.unreported
        return bool(u.probability > 0 or u.events or self.blind)


class Scenario(_Strict):
    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
    description: str = ""
    map: MapSpec
    targets: TargetSpec
    prior: float = Field(gt=0, lt=1, description="uniform prior P(target) per free cell")
    sensors: dict[str, ScoutSensor | TaskSensor]
    robots: list[RobotSpec] = Field(min_length=1, max_length=MAX_ROBOTS)
    mission: MissionSpec
    planner: PlannerParams = PlannerParams()
    perception: PerceptionSpec = Field(
        default_factory=PerceptionSpec, description="perception and sensor failures")

    @field_validator("perception")
    @classmethod
    def _perception(cls, v: PerceptionSpec, info: ValidationInfo) -> PerceptionSpec:
        """Every robot named exists and has the sensor the failure is about; cells on the map.
        (Fields are validated in order: `map` and `robots` are known here, if they were valid.)"""
        robots, spec = info.data.get("robots"), info.data.get("map")
        if robots is None or spec is None:
            return v
        by_id = {r.id: r for r in robots}
        nx, ny = spec.size

        def robot(where: str, rid: str, role: str) -> None:
            r = by_id.get(rid)
            if r is None:
                raise ValueError(f"{where}: no robot {rid!r} (robots are {list(by_id)})")
            if role not in r.roles:
                raise ValueError(f"{where}: robot {rid!r} has no {role} role")

        u = v.unreported
        for rid in u.robots or ():
            robot("unreported.robots", rid, "task")
        for k, ev in enumerate(u.events):
            if ev.robot is not None:
                robot(f"unreported.events.{k}.robot", ev.robot, "task")
            if ev.cell is not None and not (0 <= ev.cell[0] < nx and 0 <= ev.cell[1] < ny):
                raise ValueError(f"unreported.events.{k}.cell {list(ev.cell)} is outside the "
                                 f"{nx}x{ny} grid")
        for k, b in enumerate(v.blind):
            robot(f"blind.{k}.robot", b.robot, "scout")
        return v

    @model_validator(mode="after")
    def _check(self) -> Scenario:
        ids = [r.id for r in self.robots]
        if len(set(ids)) != len(ids):
            raise ValueError(f"robot ids must be unique, got {ids}")
        w, h = self.map.extent
        diagonal = math.hypot(w, h)
        blocked = self.map.blocked_mask()
        scout_models = set()
        for k, r in enumerate(self.robots):
            x, y = r.start
            if not (0 <= x < w and 0 <= y < h):
                raise ValueError(f"robot {r.id}: start {list(r.start)} is outside the map "
                                 f"[0,{w}) x [0,{h})")
            if blocked[int(y // self.map.cell), int(x // self.map.cell)]:
                raise ValueError(f"robots.{k}.start: robot {r.id} starts at {list(r.start)}, "
                                 f"inside an obstacle")
            if r.step > diagonal:
                raise ValueError(f"robots.{k}.step: {r.step:g} m is longer than the map's "
                                 f"diagonal ({diagonal:.4g} m): the robot could never move")
            for role, name in (("scout", r.scout_sensor), ("task", r.task_sensor)):
                if role in r.roles:
                    s = self.sensor_of(r, role)
                    if s is None:
                        raise ValueError(f"robot {r.id}: role {role} needs a {role} sensor "
                                         f"('{role}_sensor' or exactly one {role} sensor)")
                    if role == "scout":
                        scout_models.add((s.p_detect, s.p_false))
                elif name is not None:
                    raise ValueError(f"robot {r.id}: {role}_sensor given but no {role} role")
        if len(scout_models) > 1:
            raise ValueError("all scout sensors must share one confusion matrix (p_detect, "
                             "p_false): the team's information term is one per cell")
        if self.targets.cells is not None:
            nx, ny = self.map.size
            for c in self.targets.cells:
                if not (0 <= c[0] < nx and 0 <= c[1] < ny):
                    raise ValueError(f"target cell {list(c)} is outside the {nx}x{ny} grid")
                if blocked[c[1], c[0]]:
                    raise ValueError(f"target cell {list(c)} is inside an obstacle")
        return self

    def sensor_of(self, robot: RobotSpec, role: str) -> ScoutSensor | TaskSensor | None:
        """The robot's sensor for a role: named explicitly, or the only one of that kind."""
        name = robot.scout_sensor if role == "scout" else robot.task_sensor
        if name is not None:
            s = self.sensors.get(name)
            if s is None or s.kind != role:
                return None
            return s
        of_kind = [s for s in self.sensors.values() if s.kind == role]
        return of_kind[0] if len(of_kind) == 1 else None

    def robot(self, robot_id: str) -> RobotSpec:
        for r in self.robots:
            if r.id == robot_id:
                return r
        raise KeyError(f"no robot '{robot_id}' in scenario {self.name}; "
                       f"robots are {[r.id for r in self.robots]}")

    def with_overrides(self, **sections: dict) -> Scenario:
        """A copy with some sections' fields replaced, validated again (used by experiments)."""
        data = self.model_dump()
        for key, value in sections.items():
            if isinstance(value, dict) and isinstance(data.get(key), dict):
                data[key] = {**data[key], **value}
            else:
                data[key] = value
        return Scenario.model_validate(data)


class RuntimeSpec(_Strict):
    """How a multi-process mission runs (the team file's `runtime` section)."""

    clock: Literal["lockstep", "realtime"] = Field(
        "lockstep", description="lockstep: reproducible, budget in iterations; realtime: a step "
        "every `period` seconds, budget in wall time")
    period: float = Field(1.0, gt=0, description="realtime: seconds per step")
    min_step_seconds: float = Field(
        0.0, ge=0, description="lockstep: a step lasts at least this long (0: it ends as soon "
        "as every robot acted); paces a mission to watch it or act on it live, results "
        "unchanged")
    plan_rate: float = Field(4.0, gt=0, le=100, description="realtime: plan broadcasts per s")
    wait_timeout: float = Field(
        20.0, gt=0, description="lockstep: seconds to wait for a teammate's message before "
        "planning on without it")
    startup_timeout: float = Field(
        60.0, gt=0, description="seconds the world waits for robots, and robots for the world")
    world_timeout: float = Field(
        120.0, gt=0, description="seconds a robot keeps going without the world (it may be "
        "restarting) before it gives up")
    lease_ms: int = Field(2000, ge=100, description="Zenoh lease: how soon a hung peer is gone")
    insecure: bool = Field(
        False, description="debugging only: do not sign nor verify team traffic (no keys); by "
        "default every message is signed with its sender's own key (docs/security.md)")
    zenoh_auth: bool = Field(
        False, description="also require Zenoh user/password authentication on every link, "
        "with credentials derived from the keys directory's link.key: a process without it "
        "cannot even connect (nor can monitor, record and fault: they present none)")
    tls: bool = Field(
        False, description="every Zenoh link is TLS, both ends presenting a certificate of the "
        "mission authority (`miucb up` hands each process its own), and each identity may "
        "publish only on its own keys (Zenoh access control); watching tools attach with an "
        "operator certificate (docs/security.md)")


def runtime_spec(deploy: dict, source: str = "<team file>") -> RuntimeSpec:
    try:
        return RuntimeSpec.model_validate(deploy.get("runtime") or {})
    except ValidationError as err:
        raise ScenarioError(_format_errors(source, err).replace(
            "invalid team file", "invalid team file (runtime section)")) from None


def _format_errors(path: str, err: ValidationError) -> str:
    lines = [f"{path}: invalid team file"]
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
        lines.append(f"  {loc}: {e['msg']}")
    return "\n".join(lines)


def parse_scenario(data: object, source: str = "<data>") -> Scenario:
    """Validate already-parsed YAML; errors name `source`, the field and the reason."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: the team file must be a mapping at the top level")
    body = {k: v for k, v in data.items() if k not in _DEPLOY_SECTIONS}
    try:
        return Scenario.model_validate(body)
    except ValidationError as err:
        raise ScenarioError(_format_errors(source, err)) from None


# Sections of a team file that describe how to run it, not the problem; `deploy` reads them.
_DEPLOY_SECTIONS = ("services", "zenoh", "faults", "runtime")


def _flow_depth(text: str) -> int:
    """The deepest nesting of YAML flow collections (`[...]`, `{...}`) outside quotes and
    comments, found before parsing: the parser recurses on it, slowly, until Python's
    recursion limit (a little over counting plain scalars with brackets in them is harmless)."""
    t = re.sub(r"'[^'\n]*'|\"(?:[^\"\\\n]|\\.)*\"|#[^\n]*", "", text)
    a = np.frombuffer(t.encode(), dtype=np.uint8)
    step = ((a == ord("[")).astype(np.int32) + (a == ord("{")) - (a == ord("]"))
            - (a == ord("}")))
    return int(np.cumsum(step).max(initial=0))


def _check_shape(data: object, source: str) -> None:
    """Bound what validation will walk: nesting depth and the number of values, counted over
    the parsed YAML (aliases count every time they are used, so a 'billion laughs' file is
    refused here instead of exploding in validation)."""
    stack, count = [(data, 1)], 0
    while stack:
        v, depth = stack.pop()
        count += 1
        if count > MAX_VALUES:
            raise ScenarioError(f"{source}: more than {MAX_VALUES:,} values; a team file is "
                                f"much smaller")
        if depth > MAX_DEPTH:
            raise ScenarioError(f"{source}: nested deeper than {MAX_DEPTH} levels")
        if isinstance(v, dict):
            stack.extend((x, depth + 1) for kv in v.items() for x in kv)
        elif isinstance(v, list):
            stack.extend((x, depth + 1) for x in v)


def load_team_file(path: str | Path) -> tuple[Scenario, dict]:
    """Read a team file: the scenario, and the raw deployment sections for the launcher. Every
    way a file can be unusable (unreadable, too large, not UTF-8, not YAML, too deep, invalid)
    is a ScenarioError naming the file, found in bounded time and memory."""
    p = Path(path)
    try:
        size = p.stat().st_size
        if size > MAX_TEAM_FILE_BYTES:
            raise ScenarioError(f"{p}: {size:,} bytes; a team file is at most "
                                f"{MAX_TEAM_FILE_BYTES:,}")
        raw = p.read_bytes()[:MAX_TEAM_FILE_BYTES + 1]
    except OSError as e:
        raise ScenarioError(f"{p}: cannot read: {e.strerror}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ScenarioError(f"{p}: not UTF-8 text (byte {e.start}); a team file is YAML") from None
    if _flow_depth(text) > MAX_DEPTH:
        raise ScenarioError(f"{p}: nested deeper than {MAX_DEPTH} levels")
    try:
        data = yaml.load(text, Loader=_YAML_LOADER)
    except yaml.YAMLError as e:
        raise ScenarioError(f"{p}: not valid YAML: {e}") from None
    except RecursionError:
        raise ScenarioError(f"{p}: nested deeper than {MAX_DEPTH} levels") from None
    _check_shape(data, str(p))
    if isinstance(data, dict) and isinstance(data.get("map"), dict) and "image" in data["map"]:
        data = {**data, "map": _map_from_image(data["map"], p)}
    scenario = parse_scenario(data, str(p))
    deploy = {k: data[k] for k in _DEPLOY_SECTIONS if k in data}
    return scenario, deploy


def _map_from_image(section: dict, team: Path) -> dict:
    """The `map` section with its `image` read (a map_server YAML, relative to the team file)
    and turned into the `size` and `ascii` grid it makes at `map.cell`
    (`miucb_world/kernel/map_image.py` says how); `obstacles` still add to it. An explicit
    `size` must be the image's. Every problem is one line naming the team file and the map's."""
    given = section["image"]
    if not isinstance(given, str) or not given:
        raise ScenarioError(f"{team}: map.image: {given!r}: expected the path of a map_server "
                            "YAML file, relative to the team file")
    if "ascii" in section:
        raise ScenarioError(f"{team}: map: give either 'image' or 'ascii', not both")
    cell = section.get("cell", MapSpec.model_fields["cell"].default)
    if isinstance(cell, bool) or not isinstance(cell, int | float) or not (
            math.isfinite(cell) and cell > 0):
        raise ScenarioError(f"{team}: map.cell: {cell!r}: a map from an image needs a cell "
                            "size in metres > 0")
    try:
        grid = read_map(team.parent / given, float(cell), MAX_MAP_CELLS)
    except MapImageError as e:
        raise ScenarioError(f"{team}: map.image: {e}") from None
    ny, nx = grid.shape
    size = section.get("size")
    if size is not None and size != [nx, ny]:
        raise ScenarioError(f"{team}: map.size: {size!r}, but the image {given} makes "
                            f"[{nx}, {ny}] cells of {float(cell):g} m (leave size out, or give "
                            "that)")
    rest = {k: v for k, v in section.items() if k != "image"}
    if "origin" in rest:
        raise ScenarioError(f"{team}: map.origin: a map from an image takes the origin of its "
                            f"map YAML ({given})")
    origin = read_map_yaml(team.parent / given).origin
    return {**rest, "size": [nx, ny], "ascii": ascii_rows(grid),
            "origin": [origin[0], origin[1]]}


def load_scenario(path: str | Path) -> Scenario:
    return load_team_file(path)[0]
