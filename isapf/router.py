"""The embedded Zenoh router (`isapf router`, `python -m isapf.nodes_cli router`).

With an ACL in its config (`isapf secrets`), the router logs the messages its ACL denies
("Msg intercepted!"), rate-limited: at most `BURST` lines every `WINDOW_S` seconds, the rest
counted in a total line (`acl_denied=N`); `count_denials` adds both up. `acl_log="detail"`
logs every ACL decision with the subject and the key instead (for debugging a policy: it
costs). Zenoh's own log lines pass through the same filter, which blanks the config's
secrets (passwords, private keys) out of them (RUST_LOG=debug prints the whole config).
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import logging
import os
import re
import select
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


#: Denial lines written per window; the rest are counted in the window's total line.
BURST = 20
WINDOW_S = 10.0
#: The line that carries the running total of denials (`count_denials`).
TOTAL = "isapf router: acl_denied="
_TOTAL_RE = re.compile(re.escape(TOTAL) + r"(\d+)")


class LogFilter:
    """This process's stderr (where Zenoh logs) through a pipe and a thread: ACL denial lines
    rate-limited and counted, secrets blanked out, everything else passed on."""

    def __init__(self, secrets: set[str]) -> None:
        self.secrets = sorted((x for x in secrets if len(x) >= 8), key=len, reverse=True)
        self.denied = 0
        self._written_total = 0
        self._window = (0.0, 0)  # (start, lines written in it)
        self._out = os.dup(2)
        r, w = os.pipe()
        os.dup2(w, 2)
        os.close(w)
        self._r = r
        self._thread = threading.Thread(target=self._pump, daemon=True, name="log-filter")
        self._thread.start()

    def _emit(self, data: bytes) -> None:
        with contextlib.suppress(OSError):
            os.write(self._out, data)

    def _total(self) -> None:
        if self.denied != self._written_total:
            self._written_total = self.denied
            self._emit(f"{TOTAL}{self.denied} (ACL denials so far, not all logged)\n".encode())

    def line(self, raw: bytes) -> None:
        """One line of the log: counted if a denial, written if within the burst."""
        text = raw.decode(errors="replace")
        for x in self.secrets:
            if x in text:
                text = text.replace(x, "<redacted>")
        if DENIED in text:
            self.denied += 1
            now = time.monotonic()
            start, n = self._window
            if now - start > WINDOW_S:
                self._total()
                start, n = now, 0
            self._window = (start, n + 1)
            if n >= BURST:
                return
            self._written_total = self.denied  # this line counts itself
            self._emit(f"{text.rstrip()} [{TOTAL.split(': ')[1]}{self.denied}]\n".encode())
            return
        self._emit(text.encode())

    def _pump(self) -> None:
        buf = b""
        while True:
            ready, _, _ = select.select([self._r], [], [], 1.0)
            if not ready:
                self._total()  # quiet for a second: bring the total up to date
                continue
            chunk = os.read(self._r, 65536)
            if not chunk:
                break
            buf += chunk
            *lines, buf = buf.split(b"\n")
            for ln in lines:
                self.line(ln + b"\n")
        if buf:
            self.line(buf)
        self._total()
        os.close(self._r)

    def close(self) -> None:
        """Restore stderr, let the thread write what is left (the total) and end."""
        os.dup2(self._out, 2)  # the pipe's last writer closes: the thread sees its end
        self._thread.join(5)


def _secrets_of(cfg: zenoh.Config) -> set[str]:
    """The strings of a router config that must not reach a log: passwords (its own, the
    dictionary's) and TLS private keys."""
    out: set[str] = set()

    def walk(v: Any, key: str = "") -> None:
        if isinstance(v, dict):
            for k, x in v.items():
                walk(x, k)
        elif isinstance(v, str) and ("password" in key or "private_key" in key):
            out.add(v)

    for part in ("transport",):
        with contextlib.suppress(Exception):
            walk(json.loads(cfg.get_json(part)))
    with contextlib.suppress(Exception):
        dic = json.loads(cfg.get_json("transport/auth/usrpwd/dictionary_file"))
        if dic:
            for ln in Path(dic).read_text().splitlines():
                out.add(ln.partition(":")[2])
    return out


def loopback_only(listen: list[str]) -> bool:
    """Whether every endpoint listens on a loopback address only."""
    for ep in listen:
        addr = ep.split("/", 1)[-1].split("#")[0]
        host = addr.rpartition(":")[0].strip("[]") if ":" in addr else addr
        if host == "localhost":
            continue
        try:
            if not ipaddress.ip_address(host).is_loopback:
                return False
        except ValueError:
            return False  # a host name, or an interface: assume it is reachable
    return True


def acl_enabled(cfg: zenoh.Config) -> bool:
    """Whether a router config enables the access control."""
    try:
        return bool(json.loads(cfg.get_json("access_control/enabled")))
    except Exception:
        return False


def count_denials(log_path: str | Path) -> int | None:
    """Messages the router's ACL denied, read off its log (None without a log): the last
    total line's count, and the denial lines after it."""
    total = 0
    try:
        with open(log_path, errors="replace") as f:
            for line in f:
                m = _TOTAL_RE.search(line)
                if m and DENIED not in line:
                    total = int(m.group(1))
                elif DENIED in line:
                    total += 1
    except OSError:
        return None
    return total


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
    if not secured and not loopback_only(listen):
        print(
            f"isapf router: WARNING: listening on {', '.join(listen)}, beyond loopback, "
            "without an ACL: anyone who reaches it reads the ground truth and can put "
            "anything (SECURITY.md; isapf secrets)",
            file=sys.stderr,
            flush=True,
        )
    secrets = _secrets_of(cfg)
    filt = LogFilter(secrets) if secured or secrets else None
    try:
        if secured:
            zenoh.init_log_from_env_or(ACL_LOG[acl_log])
        return _serve(cfg, listen, connect, stop, secured)
    finally:
        if filt is not None:
            filt.close()


def _serve(
    cfg: zenoh.Config,
    listen: list[str],
    connect: list[str] | None,
    stop: threading.Event,
    secured: bool,
) -> int:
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
