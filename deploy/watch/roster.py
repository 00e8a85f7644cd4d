"""`miucb keys revoke ... --run DIR`: hand a running mission its new roster.

The roster is signed by the mission authority, so it needs no other signature: it is published
as it is (its JSON) on the mission's ``control/roster`` key, a few times over a second so that a
fresh session's first publication is not lost, and every process's signing bus takes it if it
verifies and its serial is higher than the one it holds (`miucb_world.kernel.security`)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

from deploy.watch.client import Unreachable, open_client
from miucb_world.kernel.keys import Roster
from miucb_world.kernel.security import ROSTER_TOPIC


def publish_roster(roster: Roster, endpoints: Sequence[str], mission: str, *,
                   wait: float = 10.0, repeats: int = 4, spread: float = 1.0,
                   out: Callable[[str], None] = print,
                   err: Callable[[str], None] = print) -> int:
    """Publish `roster` to `mission` over a Zenoh client session; an exit status."""
    key = f"miucb/{mission}/{ROSTER_TOPIC}"
    try:
        client = open_client(endpoints, deadline=time.monotonic() + wait, retry=0.2)
    except Unreachable as e:
        err(f"miucb keys: cannot reach {', '.join(endpoints)} after {wait:g} s: "
            f"{str(e.error).split(' at ')[0]}")
        return 1
    payload = roster.to_json().encode()
    with client:
        for i in range(repeats):
            client.publish(key, payload, reliable=True)
            if i < repeats - 1:
                time.sleep(spread / max(1, repeats - 1))
    out(f"published roster serial {roster.serial} to {key} via {', '.join(endpoints)}")
    return 0


__all__ = ["publish_roster"]
