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
  content is never written.

It stops on SIGINT, SIGTERM or after ``--duration`` seconds, between two messages, and always
finishes the file (summary and index) before closing the session.

What is never written: only fields of a protocol model are recorded, after validation
(``extra="forbid"``: nothing unknown gets through); Zenoh attachments are dropped in the
subscriber callback and never reach the writer; raw payloads are never stored. Should a model
gain a secret field (an HMAC, a key id, ...), declare it ``Field(exclude=True)`` or
``Field(json_schema_extra={"secret": True})``: such fields are left out of both the JSON and the
channel's schema (see :func:`secret_fields`).
"""

from __future__ import annotations

import json
import queue
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TextIO

from pydantic import BaseModel

from miucb_world.kernel.wire import SCHEMA_VERSION

from .monitor import MODELS, MissionEnd, Sample, Stop, attach, decode_sample, receive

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


def run_record(path: str, endpoints: list[str], keyexpr: str, *, mission: str | None = None,
               duration: float | None = None, err: TextIO | None = None,
               verify: Callable[[str, bytes, bytes | None], str | None] | None = None) -> int:
    """Record until `duration` passes, the mission is over, or a signal; returns the exit
    status. `verify(key, payload, attachment)` (with a mission key): None for a genuine signed
    message; any other is left out of the recording and counted."""
    err = err or sys.stderr

    def log(text: str) -> None:
        print(f"miucb record: {text}", file=err, flush=True)

    t_start = time.monotonic()
    deadline = None if duration is None else t_start + duration
    inbox: queue.Queue[tuple[float, str, bytes, bytes | None]] = queue.Queue()
    unverified = 0

    def kept(key: str, payload: bytes, att: bytes | None) -> bool:
        nonlocal unverified
        if verify is not None and verify(key, payload, att) is not None:
            unverified += 1
            return False
        return True

    with Stop() as stop:
        bus = attach(endpoints, stop, deadline, log)
        if bus is None:
            if stop:
                return 0
            log(f"could not connect to {', '.join(endpoints)} within {duration:g} s")
            return 1
        rec = None
        try:
            with bus:  # closed before the drain below: nothing arrives any more
                rec = McapRecorder(path, {
                    "keyexpr": keyexpr, "mission": mission or "",
                    "endpoints": ",".join(endpoints), "schema_version": SCHEMA_VERSION,
                    "models": ",".join(m.__name__ for m in MODELS),
                    "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
                # the callback only enqueues (Zenoh thread); the attachment only goes to `verify`
                # and is never recorded
                bus.subscribe(keyexpr, lambda k, p, att: inbox.put_nowait(
                    (time.time(), k, p, att if verify is not None else None)))
                log(f"recording {keyexpr} from {', '.join(endpoints)} to {path}")
                end = MissionEnd()
                for got in receive(inbox, stop, deadline, end, log):
                    if got is None:
                        continue
                    t, key, payload, att = got
                    if not kept(key, payload, att):
                        continue
                    sample = decode_sample(t, key, payload)
                    end.see(sample.msg)
                    rec.add(sample)
        finally:
            if rec is not None:
                try:
                    while True:  # what was already received is written too
                        try:
                            t, key, payload, att = inbox.get_nowait()
                        except queue.Empty:
                            break
                        if kept(key, payload, att):
                            rec.add(decode_sample(t, key, payload))
                finally:
                    rec.finish()
    left_out = f", {unverified} unverified left out" if verify is not None else ""
    log(f"wrote {path}: {rec.messages} messages on {len(rec.channels)} channels "
        f"({rec.rejected} rejected{left_out}) in {time.monotonic() - t_start:.1f} s")
    return 0


__all__ = ["McapRecorder", "Rejected", "json_schema", "record_json", "run_record",
           "secret_fields"]
