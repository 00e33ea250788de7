"""`isapf replay`: re-publish a recording on Zenoh at a chosen speed."""

from __future__ import annotations

import fnmatch
import logging
import time
from pathlib import Path
from typing import Any

import zenoh

from isapf.protocol import encode
from isapf.zsession import DEFAULT_LEASE_MS, client_config, connect_session

log = logging.getLogger("isapf.replay")


def replay(
    path: Path,
    connect: list[str],
    *,
    swarm: str | None = None,
    speed: float = 1.0,
    lease_ms: int = DEFAULT_LEASE_MS,
    topics: list[str] | None = None,
    session_kw: dict[str, Any] | None = None,
) -> int:
    """Publish every recorded protocol message in log-time order; returns how many.

    With `swarm`, topics `isapf/<old>/...` are re-published as `isapf/<swarm>/...`, so a replay
    never collides with a live swarm of the same name. `speed` 0 = as fast as possible.
    """
    from isapf.record import MCAP_NAME, iter_messages

    mcap = path / MCAP_NAME if path.is_dir() else path
    if not mcap.exists():
        raise FileNotFoundError(f"{mcap}: no recording")
    n = 0
    kw = {"lease_ms": lease_ms, **(session_kw or {})}  # credentials: --zenoh-config, --user
    with connect_session(client_config(connect, **kw), connect, timeout_s=30.0) as s:
        t_first: int | None = None
        wall0 = time.monotonic()
        for topic, msg, t_ns in iter_messages(mcap):
            if not topic.startswith("isapf/"):
                continue  # derived visualisation topics are not protocol messages
            if topics and not any(fnmatch.fnmatch(topic, pat) for pat in topics):
                continue
            if swarm:
                parts = topic.split("/", 2)
                topic = f"isapf/{swarm}/{parts[2]}" if len(parts) == 3 else topic
            if t_first is None:
                t_first = t_ns
            if speed > 0:
                due = wall0 + (t_ns - t_first) / 1e9 / speed
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            m = dict(msg)
            m.pop("v", None)
            s.put(topic, encode(m), congestion_control=zenoh.CongestionControl.BLOCK)
            n += 1
    return n
