"""`miucb record`: write a mission's traffic to an MCAP file, as a Zenoh client.

Attaches like `miucb monitor` (client mode, listening nowhere, connected to the world server's
endpoint by default; it keeps trying until the endpoint is up), subscribes to
``miucb/<mission>/**`` (``miucb/**`` without a mission) and writes:

* one MCAP channel per key (topic = the Zenoh key, message encoding ``json``), whose schema
  (encoding ``jsonschema``, name ``miucb.<Model>``, one per model, shared by its channels) is
  generated from the protocol's pydantic model (``Model.model_json_schema()``);
* each message as the *decoded* model in JSON (never the raw msgpack bytes), log time and
  publish time = the time the recorder received it (nanoseconds since the epoch), sequence =
  its number on its channel;
* samples that do not decode, or whose key has no schema, on one extra channel
  ``_miucb/rejected`` (schema ``miucb.Rejected``): key, expected model, reason, size. Their
  content is never written;
* with the mission's scenario (its team file: ``--team``, or the one the running `miucb up`
  announced), the mission again in Foxglove's well-known schemas, so that Foxglove's 3D panel
  draws it with no set-up: the channels of `deploy/watch/foxglove_channels.py` (``/miucb/belief``, a
  ``foxglove.Grid``; robots, sensors, trajectories, plans, obstacles and confirmed targets as
  ``foxglove.SceneUpdate``; ``/miucb/log``, ``foxglove.Log``), message encoding ``protobuf``
  with the SDK's schemas, at the receive time of the bus message they came from.

It stops by itself once the world says the mission is over (``deploy/watch/loop.py``, the loop it
shares with `miucb monitor`), on SIGINT, SIGTERM or after ``--duration`` seconds, between two
messages, and always finishes the file (summary and index). With ``--follow`` it records
mission after mission, each in its own file: the first in FILE, the next ones in FILE with
``-2``, ``-3``, ... before its suffix, each finished when its mission is over.

With ``--keys DIR``, a sample whose signature does not verify is left out, like one that does
not decode, and noted on ``_miucb/rejected`` the same way (key, model, why, size: never its
content), so the file says what was left out and why, as the monitor's UNVERIFIED lines do.

What is never written: only fields of a protocol model are recorded, after validation
(``extra="forbid"``: nothing unknown gets through); Zenoh attachments are dropped in the
subscriber callback and never reach the writer; raw payloads are never stored. Should a model
gain a secret field (an HMAC, a key id, ...), declare it ``Field(exclude=True)`` or
``Field(json_schema_extra={"secret": True})``: such fields are left out of both the JSON and the
channel's schema (see :func:`secret_fields`).
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from pydantic import BaseModel

from deploy.watch.loop import Verify, watch
from deploy.watch.samples import MODELS, Sample
from miucb_world.kernel.wire import SCHEMA_VERSION

if TYPE_CHECKING:
    from deploy.watch.foxglove_channels import Out
    from miucb_world.kernel.scenario import Scenario

REJECTED_TOPIC = "_miucb/rejected"
PROFILE = ""  # no standard MCAP profile fits; readers go by the json/jsonschema encodings


class Rejected(BaseModel):
    """A sample that was not recorded: its key, the model its key calls for, and why."""

    key: str
    kind: str | None
    reason: str
    bytes: int


def secret_fields(model: type[BaseModel]) -> set[str]:
    """Fields never to record: ``exclude=True`` or ``json_schema_extra={"secret": True}``."""
    out = set()
    for name, f in model.model_fields.items():
        extra = f.json_schema_extra if isinstance(f.json_schema_extra, dict) else {}
        if f.exclude or extra.get("secret"):
            out.add(name)
    return out


def json_schema(model: type[BaseModel]) -> dict:
    """The JSON schema of what `record_json` writes for `model`."""
    schema = model.model_json_schema(mode="serialization")
    secret = secret_fields(model)
    if secret:
        schema["properties"] = {k: v for k, v in schema.get("properties", {}).items()
                                if k not in secret}
        if "required" in schema:
            schema["required"] = [k for k in schema["required"] if k not in secret]
    return schema


def record_json(msg: BaseModel) -> bytes:
    """A decoded message as JSON, secret fields left out."""
    return msg.model_dump_json(exclude=secret_fields(type(msg)) or None).encode()


class McapRecorder:
    """Channels, schemas and messages of one MCAP file (no Zenoh in here: testable alone)."""

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None):
        from mcap.writer import Writer

        self.path = Path(path)
        self._file = open(self.path, "wb")  # noqa: SIM115 (closed in finish)
        self.writer = Writer(self._file)
        self.writer.start(profile=PROFILE, library="miucb-record")
        if metadata:
            self.writer.add_metadata("miucb", {k: str(v) for k, v in metadata.items()})
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.sequence: dict[int, int] = {}
        self.messages = 0
        self.rejected = 0
        self.foxglove = 0  # messages on the Foxglove channels
        self._finished = False

    def _schema(self, model: type[BaseModel]) -> int:
        name = f"miucb.{model.__name__}"
        sid = self.schemas.get(name)
        if sid is None:
            data = json.dumps(json_schema(model), separators=(",", ":")).encode()
            sid = self.writer.register_schema(name=name, encoding="jsonschema", data=data)
            self.schemas[name] = sid
        return sid

    def _channel(self, topic: str, model: type[BaseModel], meta: dict[str, str]) -> int:
        cid = self.channels.get(topic)
        if cid is None:
            cid = self.writer.register_channel(topic=topic, message_encoding="json",
                                               schema_id=self._schema(model), metadata=meta)
            self.channels[topic] = cid
        return cid

    def _foxglove_channel(self, topic: str, sdk_class: type) -> int:
        """A channel of the SDK's protobuf schema for `sdk_class` (``foxglove.Grid``, ...)."""
        cid = self.channels.get(topic)
        if cid is None:
            schema = sdk_class.get_schema()
            sid = self.schemas.get(schema.name)
            if sid is None:
                sid = self.writer.register_schema(name=schema.name, encoding=schema.encoding,
                                                  data=bytes(schema.data))
                self.schemas[schema.name] = sid
            cid = self.writer.register_channel(topic=topic, message_encoding=schema.encoding,
                                               schema_id=sid)
            self.channels[topic] = cid
        return cid

    def add_foxglove(self, out: Out) -> None:
        """One message of `deploy/watch/foxglove_channels.py`, encoded by the SDK."""
        from deploy.watch.foxglove_channels import SCHEMAS

        self.foxglove += 1
        self._write(self._foxglove_channel(out.topic, SCHEMAS[out.topic]), out.t_ns,
                    out.msg.encode())  # type: ignore[attr-defined]

    def _write(self, cid: int, t_ns: int, data: bytes) -> None:
        seq = self.sequence.get(cid, 0)
        self.sequence[cid] = seq + 1
        self.writer.add_message(channel_id=cid, log_time=t_ns, publish_time=t_ns, data=data,
                                sequence=seq)

    def add(self, s: Sample) -> None:
        t_ns = int(s.t * 1e9)
        if s.msg is None:
            self.rejected += 1
            cid = self._channel(REJECTED_TOPIC, Rejected, {})
            self._write(cid, t_ns, Rejected(key=s.key, kind=s.kind, reason=s.error or "",
                                            bytes=s.size).model_dump_json().encode())
            return
        meta = {"model": type(s.msg).__name__, "mission": s.info.mission or ""}
        if s.info.robot is not None:
            meta["robot"] = s.info.robot
        self.messages += 1
        self._write(self._channel(s.key, type(s.msg), meta), t_ns, record_json(s.msg))

    def finish(self) -> None:
        if self._finished:
            return
        self._finished = True
        try:
            self.writer.finish()
        finally:
            self._file.close()


def numbered(path: str | Path, n: int) -> Path:
    """The file of the `n`-th mission recorded with --follow: FILE, then FILE-2, FILE-3, ...
    (the number before the suffix: run.mcap, run-2.mcap)."""
    p = Path(path)
    return p if n == 1 else p.with_name(f"{p.stem}-{n}{p.suffix}")


class _Write:
    """The recorder's side of the watching loop: each mission's samples to its MCAP file."""

    def __init__(self, path: str, meta: dict[str, str], verifying: bool,
                 log: Callable[[str], None], scenario: Scenario | None = None):
        self.path, self.meta, self.verifying, self.log = path, meta, verifying, log
        self.scenario = scenario
        self.n_files = 0
        self.rec: McapRecorder | None = None
        self.view = None  # the mission's Foxglove picture (with a scenario)
        self.t_open = 0.0
        self.unverified = 0
        self.between = 0  # samples after one mission ended and before the next began

    def open(self) -> None:
        self.n_files += 1
        path = numbered(self.path, self.n_files)
        self.rec = McapRecorder(path, {**self.meta,
                                       "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
        self.t_open, self.unverified = time.monotonic(), 0
        if self.scenario is not None:
            from deploy.watch.foxglove_channels import FoxgloveView

            self.view = FoxgloveView(self.scenario)
        if self.n_files > 1:
            self.log(f"recording the next mission to {path}")

    def close(self) -> None:
        rec, self.rec = self.rec, None
        if rec is None:
            return
        rec.finish()
        left_out = f", {self.unverified} unverified left out" if self.verifying else ""
        fox = f", {rec.foxglove} of them on Foxglove channels" if self.view is not None else ""
        self.log(f"wrote {rec.path}: {rec.messages + rec.foxglove} messages on "
                 f"{len(rec.channels)} channels ({rec.rejected} rejected{left_out}{fox}) in "
                 f"{time.monotonic() - self.t_open:.1f} s")

    def subscribed(self, keyexpr: str, endpoints: list[str]) -> None:
        if self.n_files == 0:  # the first file, once there is something to record
            self.open()
            self.log(f"recording {keyexpr} from {', '.join(endpoints)} to {self.path}")
            if self.scenario is None:
                self.log("no team file (--team FILE, or a running 'miucb up' found by --run "
                         "or the mission's name): the Foxglove channels are left out")

    def sample(self, s: Sample) -> None:
        if self.rec is None:
            self.between += 1
            return
        if s.unverified is not None:
            self.unverified += 1
            s = Sample(s.t, s.key, s.size, s.info, error=f"unverified: {s.unverified}")
        self.rec.add(s)
        if self.view is not None:
            for out in self.view.add(s):
                self.rec.add_foxglove(out)

    def idle(self) -> None:
        pass

    def over(self) -> None:
        self.close()

    def next(self) -> None:
        self.open()


def run_record(path: str, endpoints: list[str], keyexpr: str, *, mission: str | None = None,
               duration: float | None = None, err: TextIO | None = None,
               verify: Verify | None = None, follow: bool = False,
               relocate: Callable[[], list[str] | None] | None = None,
               scenario: Scenario | None = None) -> int:
    """Record until the mission is over (with `follow`: each mission in its own file until
    `duration` passes or a signal), `duration` passes, or a signal; returns the exit status.
    `verify(key, payload, attachment)` (with the mission's keys): None for a genuine signed
    message; any other is left out of the recording, counted, and noted on _miucb/rejected.
    With the mission's `scenario`, the Foxglove channels are written too."""
    err = err or sys.stderr

    def log(text: str) -> None:
        print(f"miucb record: {text}", file=err, flush=True)

    meta = {"keyexpr": keyexpr, "mission": mission or "", "endpoints": ",".join(endpoints),
            "schema_version": SCHEMA_VERSION, "models": ",".join(m.__name__ for m in MODELS)}
    writer = _Write(path, meta, verify is not None, log, scenario)
    try:
        code = watch(keyexpr, endpoints, writer, duration=duration, follow=follow,
                     verify=verify, relocate=relocate, log=log)
    finally:
        writer.close()  # the file is finished whatever happens
    return code


__all__ = ["McapRecorder", "Rejected", "json_schema", "numbered", "record_json", "run_record",
           "secret_fields"]
