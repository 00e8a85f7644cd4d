"""Wire format shared by every process: msgpack maps validated by pydantic, with a schema
version, a size limit, and the mission's key space.

Decoding never raises anything but `ProtocolError`, whose message says why the bytes were
refused; the receiving process counts and logs it and keeps going.
"""

from __future__ import annotations

from typing import Literal, TypeVar

import msgpack
from pydantic import BaseModel, ConfigDict, Field, ValidationError

SCHEMA_VERSION = 1
MAX_PAYLOAD = 1 << 20  # 1 MiB: a 200x200 scout reading is ~100 KB; anything far larger is junk
ENCODING = "application/msgpack"

M = TypeVar("M", bound="Message")


class ProtocolError(ValueError):
    """Bytes that are not a valid message of the expected kind."""

    def __init__(self, kind: str, reason: str):
        super().__init__(f"{kind}: {reason}")
        self.kind = kind
        self.reason = reason


class Message(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
    v: Literal[1] = SCHEMA_VERSION


def encode(msg: Message) -> bytes:
    return msgpack.packb(msg.model_dump(mode="python"), use_bin_type=True)


def decode(cls: type[M], payload: bytes | None, max_bytes: int = MAX_PAYLOAD) -> M:
    kind = cls.__name__
    if payload is None:
        raise ProtocolError(kind, "empty payload")
    if len(payload) > max_bytes:
        raise ProtocolError(kind, f"payload of {len(payload)} bytes exceeds {max_bytes}")
    try:
        data = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_bin_len=max_bytes,
                               max_str_len=max_bytes, max_array_len=max_bytes,
                               max_map_len=4096)
    except Exception as e:  # msgpack raises several unrelated types on junk
        raise ProtocolError(kind, f"not msgpack ({type(e).__name__})") from None
    if not isinstance(data, dict):
        raise ProtocolError(kind, "not a map")
    if data.get("v") != SCHEMA_VERSION:
        raise ProtocolError(kind, f"schema version {data.get('v')!r}, this build speaks "
                                  f"{SCHEMA_VERSION}")
    try:
        return cls.model_validate(data)
    except ValidationError as e:
        first = e.errors()[0]
        loc = ".".join(str(p) for p in first["loc"]) or "(message)"
        raise ProtocolError(kind, f"{loc}: {first['msg']}") from None


Cell = int
Pose2 = tuple[float, float]


class StepRequest(Message):
    """Robot -> world (`world/step/<robot>`): execute one primitive at `step`, or HOLD (-1).
    Step 0 is the look from the start pose."""

    robot: str = Field(max_length=32)
    step: int = Field(ge=0, le=1_000_000)
    action: int = Field(ge=-1, le=63)
    # the MI-UCB terms of the plan the action comes from, for the world's record (None: the
    # robot does not plan, or this is the start look)
    mi: float | None = None
    cgf: float | None = None


class StepReply(Message):
    """World -> robot: whether the primitive was applied, where the robot is, and what its
    sensors reported there."""

    robot: str
    step: int
    ok: bool
    reason: str = ""
    pose: Pose2
    distance: float
    scout_cells: list[Cell] = []
    scout_y: list[bool] = []
    task_cells: list[Cell] = []
    task_hits: list[Cell] = []
    new_confirmations: list[Cell] = []
    executed: bool = True  # False: nothing was done (step not open, or mission over)
    open_step: int = 0  # the step the world has open now
    mission_over: bool = False
    obstacle_cells: list[Cell] = []  # obstacles sensed, on a map the robots do not know


class Clock(Message):
    """World -> all (`world/clock`, repeated as a heartbeat): the step now open for actions."""

    step: int
    state: Literal["waiting", "running", "done"]
    clock: Literal["lockstep", "realtime"]
    period: float = 0.0
    config: str = ""  # fingerprint of (scenario, seed, clock): every process must agree
    # every robot's position now: only a simulated radio's range reads it (fault injection,
    # `range_m`); planners know teammates only from what those say
    poses: dict[str, Pose2] = {}
    # the robots that have acted in the open step so far; at `done`, those that acted in the
    # last step (a robot reconciling at the end knows which teammates' last readings exist)
    acted: list[str] = []
    # with a listening radius (zenoh.listen_radius_m): the region each robot that acted in the
    # last step stood in when it closed (at `done`, the last step), which decides whose plans
    # and readings each robot takes in (docs/protocol.md, "Listening radius"); empty without one
    regions: dict[str, str] = {}


class Where(Message):
    """World -> a rejoining robot (`world/where`, queried, with a listening radius): the region
    each robot stood in when each closed step closed, as runs. A robot that lived through the
    mission learnt it from the clocks; one started again needs it to know which readings made
    before its restart come due when their region comes within hearing."""

    config: str = ""
    upto: int  # the last closed step (-1: none yet)
    # robot -> [(first step, region)], a run each time it changed region, in step order; region
    # "" from a step it did not act in (no reading) to the next it did
    runs: dict[str, list[tuple[int, str]]] = {}


class Status(Message):
    """World -> all (`world/status`): progress without revealing any target position."""

    step: int
    steps: int
    confirmed: int
    targets: int
    alive: list[str]
    acted: list[str]


def fingerprint(scenario, seed: int, clock: str, regions=None) -> str:
    """What every process of one mission must share: the same scenario, seed and clock (and
    listening regions, when the team has a radius)."""
    import hashlib
    import json

    parts = [scenario.model_dump(mode="json"), seed, clock]
    if regions is not None:
        parts.append([regions.radius, regions.side])
    blob = json.dumps(parts, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


class Keys:
    """The mission's key space, `miucb/<mission>/...` (docs/protocol.md, "Key space")."""

    def __init__(self, mission: str):
        self.root = f"miucb/{mission}"

    def step(self, robot: str) -> str:
        return f"{self.root}/world/step/{robot}"

    @property
    def clock(self) -> str:
        return f"{self.root}/world/clock"

    @property
    def where(self) -> str:
        return f"{self.root}/world/where"

    @property
    def status(self) -> str:
        return f"{self.root}/world/status"

    def robot(self, robot: str, topic: str) -> str:
        return f"{self.root}/robot/{robot}/{topic}"

    def robots(self, topic: str) -> str:
        return f"{self.root}/robot/*/{topic}"

    def alive(self, who: str) -> str:
        return f"{self.root}/alive/{who}"

    @property
    def alive_all(self) -> str:
        return f"{self.root}/alive/*"

    @property
    def faults(self) -> str:
        return f"{self.root}/control/faults"

    def topic(self, key: str) -> str:
        """The topic in `.../robot/<id>/<topic>[/<region>]` ("" for other keys)."""
        rest = key[len(self.root) + 1:].split("/")
        return rest[2] if len(rest) > 2 and rest[0] == "robot" else ""

    def who(self, key: str) -> str:
        """The robot id in `.../robot/<id>/...` or `.../alive/<id>`."""
        rest = key[len(self.root) + 1:].split("/")
        return rest[1] if len(rest) > 1 else ""
