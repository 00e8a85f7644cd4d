"""What the watching tools (`miucb monitor`, `miucb record`) receive: a sample's key tells which
protocol model to decode it with (``docs/protocol.md``), and decoding never raises, so junk on
the wire becomes a line saying why instead of a traceback.

==========================  =================
key (under ``miucb/<m>/``)  model
==========================  =================
``world/clock``             ``Clock``
``world/status``            ``Status``
``robot/<id>/plan``         ``PlanMsg``
``robot/<id>/detections``   ``ReadingMsg``
``robot/<id>/confirmations`` ``ConfirmationMsg``
``robot/<id>/state``        ``StateMsg``
``robot/<id>/fault_ack``    ``FaultAck``
``control/faults``          ``FaultCommand``
==========================  =================
"""

from __future__ import annotations

from dataclasses import dataclass

from miucb_agent.fault_rules import FaultAck, FaultCommand
from miucb_agent.protocol import ConfirmationMsg, PlanMsg, ReadingMsg, StateMsg
from miucb_world.kernel.wire import Clock, Message, ProtocolError, Status, decode

WORLD_TOPICS: dict[str, type[Message]] = {"clock": Clock, "status": Status}
ROBOT_TOPICS: dict[str, type[Message]] = {
    "plan": PlanMsg, "detections": ReadingMsg, "confirmations": ConfirmationMsg,
    "state": StateMsg, "fault_ack": FaultAck,
}
CONTROL_TOPICS: dict[str, type[Message]] = {"faults": FaultCommand}
REGION_TOPICS = ("plan", "detections")  # published under a region with a listening radius
MODELS: tuple[type[Message], ...] = (*WORLD_TOPICS.values(), *ROBOT_TOPICS.values(),
                                     *CONTROL_TOPICS.values())

Raw = tuple[float, str, bytes, "bytes | None"]
"""What a watching tool's Zenoh callback enqueues: receive time (seconds since the epoch), key,
payload, and the attachment (only kept when signatures are checked)."""


@dataclass(frozen=True)
class KeyInfo:
    """What a key says about its sample: the mission, the topic, the robot, and the model."""

    mission: str | None
    topic: str | None  # "clock", "status", "plan", ... or None for a key we have no schema for
    robot: str | None
    model: type[Message] | None


def classify(key: str) -> KeyInfo:
    """Choose the model from the key's last chunks (`.../world/<topic>`, `.../control/<topic>`,
    `.../robot/<id>/<topic>`, `.../robot/<id>/<plan|detections>/<region>`); the mission is
    what lies between `miucb/` and those."""
    parts = key.split("/")
    if len(parts) >= 4 and parts[0] == "miucb":
        for place, topics in (("world", WORLD_TOPICS), ("control", CONTROL_TOPICS)):
            if parts[-2] == place and parts[-1] in topics:
                return KeyInfo("/".join(parts[1:-2]), parts[-1], None, topics[parts[-1]])
    if len(parts) >= 5 and parts[0] == "miucb" and parts[-3] == "robot" \
            and parts[-1] in ROBOT_TOPICS:
        return KeyInfo("/".join(parts[1:-3]), parts[-1], parts[-2], ROBOT_TOPICS[parts[-1]])
    if len(parts) >= 6 and parts[0] == "miucb" and parts[-4] == "robot" \
            and parts[-2] in REGION_TOPICS:  # with a listening radius: .../<topic>/<region>
        return KeyInfo("/".join(parts[1:-4]), parts[-2], parts[-3], ROBOT_TOPICS[parts[-2]])
    mission = parts[1] if len(parts) > 2 and parts[0] == "miucb" else None
    return KeyInfo(mission, None, None, None)


@dataclass
class Sample:
    """One received sample, decoded (``msg``) or not (``error`` says why)."""

    t: float  # wall-clock receive time, seconds since the epoch
    key: str
    size: int
    info: KeyInfo
    msg: Message | None = None
    error: str | None = None
    unverified: str | None = None  # with the mission's keys: why the signature did not verify

    @property
    def kind(self) -> str | None:
        return self.info.model.__name__ if self.info.model else None


def decode_sample(t: float, key: str, payload: bytes | None) -> Sample:
    """Decode one sample with the schema its key calls for. Never raises."""
    info = classify(key)
    size = len(payload) if payload is not None else 0
    s = Sample(t, key, size, info)
    if info.model is None:
        s.error = "no schema for this key"
        return s
    try:
        s.msg = decode(info.model, payload)
        if info.robot is not None and getattr(s.msg, "robot", info.robot) != info.robot:
            s.error = (f"{info.model.__name__}: robot {s.msg.robot!r} "  # type: ignore[attr-defined]
                       f"on the key of {info.robot!r}")
            s.msg = None
    except ProtocolError as e:
        s.error = str(e)
    except Exception as e:  # noqa: BLE001 - a monitor must survive anything on the wire
        s.error = f"{info.model.__name__}: {type(e).__name__}: {e}"
    return s


__all__ = ["CONTROL_TOPICS", "MODELS", "ROBOT_TOPICS", "WORLD_TOPICS", "KeyInfo", "Raw",
           "Sample", "classify", "decode_sample"]
