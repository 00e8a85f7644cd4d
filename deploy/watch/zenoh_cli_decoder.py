"""The ``miucb`` decoder of the third-party `zenoh` command (zenoh-cli), so that

    zenoh --mode client --connect tcp/127.0.0.1:7447 subscribe -k 'miucb/**' --decoder miucb

prints each message of a mission as one JSON object, the same object as `miucb monitor --json`
prints (`deploy/watch/monitor.py`: the key, the model, the decoded fields with a reading's long cell
lists as counts; a sample that does not decode gives ``error`` instead of ``msg``).

zenoh-cli 0.7.0 finds decoders in the entry point group ``zenoh_cli.codecs.decoders``
(pyproject.toml names this function there), loads every one at start-up, and calls the chosen
one as ``decoder(key_expr, payload_bytes)`` on a Zenoh thread for each sample, printing the
string it returns (``--line`` may wrap it; default ``{value}``). An exception would make it log
a traceback and skip the sample; decoding here never raises.

Signatures (docs/security.md): a publication's signature travels in the Zenoh attachment, and
zenoh-cli hands a decoder the payload only, so these lines cannot say whether a message was
signed, let alone verify it (`miucb monitor --keys DIR` does). A signed mission's queryables
answer only signed queries, so `zenoh get` gets no reply from one, and no signed reply
envelope ever reaches this decoder.
"""

from __future__ import annotations

import time

from deploy.watch.monitor import format_json
from deploy.watch.samples import decode_sample


def decode(key: object, payload: bytes) -> str:
    """One sample as a JSON line: `key` is zenoh-cli's key expression (a `zenoh.KeyExpr`),
    `payload` the sample's bytes; the time is when it is decoded (zenoh-cli decodes on
    arrival)."""
    return format_json(decode_sample(time.time(), str(key), bytes(payload)))


__all__ = ["decode"]
