"""The embedded Zenoh router (`isapf router`, `python -m isapf.router`)."""

from __future__ import annotations

import logging
import signal
import sys
import threading
from typing import Any

import zenoh

from isapf.zsession import DEFAULT_LEASE_MS, die_with_parent, router_config

log = logging.getLogger("isapf.router")


def run_router(
    listen: list[str], *, lease_ms: int = DEFAULT_LEASE_MS, config_file: str | None = None
) -> int:
    """Run a router until SIGINT/SIGTERM; always closes the session."""
    die_with_parent()
    stop = threading.Event()

    def handler(_sig: int, _frm: Any) -> None:
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    session = zenoh.open(router_config(listen, lease_ms=lease_ms, config_file=config_file))
    try:
        log.info("router %s listening on %s", session.zid(), ", ".join(listen))
        print(f"isapf router listening on {', '.join(listen)}", file=sys.stderr, flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    from isapf.nodes_cli import role_main

    sys.exit(role_main("router"))
