"""The embedded Zenoh router (`isapf router`, `python -m isapf.nodes_cli router`).

With an ACL in its config (`isapf secrets`), the router logs the messages its ACL denies
("Msg intercepted!") and those above its message size limit (dropped), rate-limited: at
most `BURST` lines of each every `WINDOW_S` seconds, the rest counted in a totals line;
`log_counts` adds both up. `acl_log="detail"`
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
#: What the transport logs (at trace) for a message above rx/max_message_size, which it drops.
OVERSIZED = "Defragmentation buffer full"
_ACL = "zenoh::net::routing::interceptor"
_RX = "zenoh_transport::unicast::universal::rx"
ACL_LOG = {
    # (the transport's rx trace logs every frame: the filter keeps only its oversized drops)
    "count": f"warn,{_ACL}=trace,{_ACL}::access_control=info,{_RX}=trace",
    "detail": f"warn,{_ACL}=trace,{_RX}=trace",
    "off": "error",
}
#: Lines written per kind and window; the rest are counted in the window's totals line.
BURST = 20
WINDOW_S = 10.0
#: How often the totals line is brought up to date (when it changed).
TOTALS_S = 1.0
#: What the router counts off Zenoh's log: name -> the marker of its lines.
COUNTED = {"acl_denied": DENIED, "oversized": OVERSIZED}
#: The line that carries the running totals (`log_counts`).
TOTALS = "isapf router: totals"
_TOTAL_RE = re.compile(r"(acl_denied|oversized)=(\d+)")


class LogFilter:
    """Zenoh's log (it writes to stdout, isapf to stderr: both, through a pipe and a thread,
    to this process's stderr): ACL denials and oversized messages counted, at most `BURST`
    lines of each per `WINDOW_S` written, the rest in a totals line; the transport's other
    rx trace lines dropped; the config's secrets blanked out; everything else passed on."""

    def __init__(self, secrets: set[str]) -> None:
        self.secrets = sorted((x for x in secrets if len(x) >= 8), key=len, reverse=True)
        self.counts = dict.fromkeys(COUNTED, 0)
        self._written = dict(self.counts)
        self._window = {k: (0.0, 0) for k in COUNTED}
        self._out = os.dup(2)
        self._saved = (os.dup(1), os.dup(2))
        r, w = os.pipe()
        os.dup2(w, 1)
        os.dup2(w, 2)
        os.close(w)
        self._r = r
        self._thread = threading.Thread(target=self._pump, daemon=True, name="log-filter")
        self._thread.start()

    def _emit(self, data: bytes) -> None:
        with contextlib.suppress(OSError):
            os.write(self._out, data)

    def _totals(self) -> None:
        if self.counts != self._written:
            self._written = dict(self.counts)
            kv = " ".join(f"{k}={n}" for k, n in self.counts.items())
            self._emit(f"{TOTALS} {kv} (so far; not every line is logged)\n".encode())

    def line(self, raw: bytes) -> None:
        """One line of the log: counted, written if within its burst, or passed on."""
        kind = None
        if b"universal::rx" in raw:
            if OVERSIZED.encode() not in raw:
                return  # the rx trace of a frame: only its oversized drops are wanted
            kind = "oversized"
        elif DENIED.encode() in raw:
            kind = "acl_denied"
        text = raw.decode(errors="replace")
        for x in self.secrets:
            if x in text:
                text = text.replace(x, "<redacted>")
        if kind is None:
            self._emit(text.encode())
            return
        now = time.monotonic()
        start, n = self._window[kind]
        if now - start > WINDOW_S:
            self._totals()
            start, n = now, 0
        self.counts[kind] += 1
        self._window[kind] = (start, n + 1)
        if n >= BURST or self.counts[kind] - 1 != self._written[kind]:
            return  # (a line counts itself only when the totals so far are written)
        self._written[kind] = self.counts[kind]
        self._emit(text.encode())

    def _pump(self) -> None:
        buf = b""
        last = time.monotonic()
        while True:
            ready, _, _ = select.select([self._r], [], [], TOTALS_S)
            if time.monotonic() - last >= TOTALS_S:
                self._totals()  # at least every TOTALS_S: the totals kept up to date
                last = time.monotonic()
            if not ready:
                continue
            chunk = os.read(self._r, 1 << 16)
            if not chunk:
                break
            buf += chunk
            *lines, buf = buf.split(b"\n")
            for ln in lines:
                self.line(ln + b"\n")
        if buf:
            self.line(buf)
        self._totals()
        os.close(self._r)

    def close(self) -> None:
        """Restore stdout and stderr, let the thread write what is left and end."""
        os.dup2(self._saved[0], 1)  # the pipe's last writers close: the thread sees its end
        os.dup2(self._saved[1], 2)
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


def log_counts(log_path: str | Path) -> dict[str, int] | None:
    """What the router counted (`COUNTED`), read off its log and the log's rotated files
    (isapf.zsession.LOG_MAX_BYTES), oldest first: the last totals line's counts, and the
    counted lines after it (None without a log)."""
    p = Path(log_path)
    if not p.exists():
        return None
    counts = dict.fromkeys(COUNTED, 0)
    for f in [*(p.with_name(f"{p.name}.{k}") for k in range(9, 0, -1)), p]:
        try:
            with open(f, errors="replace") as fh:
                for line in fh:
                    if TOTALS in line:
                        counts.update({k: int(n) for k, n in _TOTAL_RE.findall(line)})
                    elif "universal::rx" in line:
                        counts["oversized"] += OVERSIZED in line
                    elif DENIED in line:
                        counts["acl_denied"] += 1
        except OSError:
            if f is p:
                return None
    return counts


def count_denials(log_path: str | Path) -> int | None:
    """Messages the router's ACL denied, read off its log (None without a log)."""
    c = log_counts(log_path)
    return None if c is None else c["acl_denied"]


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
