"""The embedded Zenoh router (`isapf router`, `python -m isapf.nodes_cli router`).

With an ACL in its config (`isapf secrets`), the router logs one line per message its ACL
denies ("Msg intercepted!", counted by `count_denials`); `acl_log="detail"` logs every ACL
decision with the subject and the key instead (for debugging a policy: it costs).
"""

from __future__ import annotations

import json
import logging
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from isapf.zsession import DEFAULT_LEASE_MS, die_with_parent, router_config

log = logging.getLogger("isapf.router")

#: What the ACL's interceptor logs for each message it denies (eclipse-zenoh 1.10).
DENIED = "Msg intercepted!"
_ACL = "zenoh::net::routing::interceptor"
ACL_LOG = {
    "count": f"warn,{_ACL}=trace,{_ACL}::access_control=info",
    "detail": f"warn,{_ACL}=trace",
    "off": "error",
}


def acl_enabled(cfg: zenoh.Config) -> bool:
    """Whether a router config enables the access control."""
    try:
        return bool(json.loads(cfg.get_json("access_control/enabled")))
    except Exception:
        return False


def count_denials(log_path: str | Path) -> int | None:
    """Messages the router's ACL denied, read off its log and the log's rotated files
    (isapf.zsession.LOG_MAX_BYTES; None without a log)."""
    p = Path(log_path)
    n = None
    for f in [p, *(p.with_name(f"{p.name}.{k}") for k in range(1, 10))]:
        try:
            with open(f, errors="replace") as fh:
                n = (n or 0) + sum(DENIED in line for line in fh)
        except OSError:
            if f is p:
                return None
    return n


def run_router(
    listen: list[str],
    *,
    lease_ms: int = DEFAULT_LEASE_MS,
    config_file: str | None = None,
    connect: list[str] | None = None,
    acl_log: str = "count",
) -> int:
    """Run a router until SIGINT/SIGTERM; always closes the session."""
    die_with_parent()
    stop = threading.Event()

    def handler(_sig: int, _frm: Any) -> None:
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    cfg = router_config(listen, lease_ms=lease_ms, config_file=config_file, connect=connect)
    secured = acl_enabled(cfg)
    if secured:
        zenoh.init_log_from_env_or(ACL_LOG[acl_log])
    session = None
    waited = 0.0
    while session is None:
        try:
            session = zenoh.open(cfg)
        except zenoh.ZError as e:
            if not connect:
                raise
            if time.monotonic() - waited > 10:
                print(f"isapf router: waiting for {', '.join(connect)} ({e})", file=sys.stderr)
                waited = time.monotonic()
            if stop.wait(0.5):
                return 0
    try:
        log.info("router %s listening on %s", session.zid(), ", ".join(listen))
        links = f", linked to {', '.join(connect)}" if connect else ""
        acl = ", ACL on (denials logged)" if secured else ""
        print(
            f"isapf router listening on {', '.join(listen)}{links}{acl}",
            file=sys.stderr,
            flush=True,
        )
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    return 0
