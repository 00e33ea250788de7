"""Helpers for the view tests: a Foxglove WebSocket client (the protocol's JSON and binary
frames, by hand, with `websockets`) and a headless Chromium driven over CDP."""

from __future__ import annotations

import contextlib
import json
import shutil
import struct
import subprocess
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from websockets.sync.client import ClientConnection, connect

SUBPROTOCOL = "foxglove.sdk.v1"
LEGACY_SUBPROTOCOL = "foxglove.websocket.v1"


def ws_connect(url: str, **kw: Any) -> ClientConnection:
    """A synchronous WebSocket connection (entered as the context manager websockets wants;
    closed with .close())."""
    return connect(url, **kw).__enter__()


class FoxgloveClient:
    """Connects, records advertised channels, subscribes by topic, decodes JSON messages."""

    def __init__(
        self,
        url: str,
        timeout: float = 30.0,
        subprotocols: tuple[str, ...] = (SUBPROTOCOL,),
        **kw: Any,
    ) -> None:
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.ws = ws_connect(url, subprotocols=list(subprotocols), **kw)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        self.channels: dict[int, dict[str, Any]] = {}
        self.services: dict[str, int] = {}
        self.server_info: dict[str, Any] | None = None
        self._subs: dict[int, str] = {}  # subscription id -> topic
        self._wanted: set[str] = set()

    def subscribe_topics(self, match: Any) -> None:
        """Subscribe to every channel (advertised now or later) whose topic `match(topic)`."""
        self._match = match
        self._subscribe_new()

    def _subscribe_new(self) -> None:
        match = getattr(self, "_match", None)
        if match is None:
            return
        subs = []
        have = set(self._subs.values())
        for cid, ch in self.channels.items():
            if ch["topic"] not in have and match(ch["topic"]):
                sid = len(self._subs) + 1
                self._subs[sid] = ch["topic"]
                subs.append({"id": sid, "channelId": cid})
        if subs:
            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def messages(self, timeout: float = 1.0) -> Iterator[tuple[str, dict[str, Any], int]]:
        """(topic, decoded message, log time ns) of subscribed channels, until `timeout`
        passes without a frame."""
        while True:
            try:
                frame = self.ws.recv(timeout=timeout)
            except TimeoutError:
                return
            if isinstance(frame, str):
                m = json.loads(frame)
                if m["op"] == "serverInfo":
                    self.server_info = m
                elif m["op"] == "advertise":
                    for ch in m["channels"]:
                        self.channels[ch["id"]] = ch
                    self._subscribe_new()
                elif m["op"] == "advertiseServices":
                    for sv in m["services"]:
                        self.services[sv["name"]] = sv["id"]
                continue
            if frame[0] == 1:
                sid, ns = struct.unpack_from("<IQ", frame, 1)
                yield self._subs[sid], json.loads(frame[13:]), ns

    def call(self, service: str, request: dict[str, Any], timeout: float = 10.0) -> Any:
        """Call a service (JSON request) and return its decoded JSON response."""
        sid, cid, enc = self.services[service], 1 + len(self._subs) * 1000, b"json"
        head = struct.pack("<BIII", 2, sid, cid, len(enc))
        self.ws.send(head + enc + json.dumps(request).encode())
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            frame = self.ws.recv(timeout=timeout)
            if isinstance(frame, str):
                m = json.loads(frame)
                if m["op"] == "serviceCallFailure" and m["callId"] == cid:
                    raise RuntimeError(m["message"])
            elif frame[0] == 3 and struct.unpack_from("<II", frame, 1) == (sid, cid):
                n = struct.unpack_from("<I", frame, 9)[0]
                return json.loads(frame[13 + n :])
        raise TimeoutError(service)

    def abort(self) -> None:
        """Drop the TCP connection without a closing handshake (a vanished viewer)."""
        with contextlib.suppress(Exception):
            self.ws.socket.close()

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.ws.close()


# -- headless Chromium over the DevTools protocol ----------------------------------------------


def chromium_binary() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        p = shutil.which(name)
        if p:
            return p
    return None


CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--remote-allow-origins=*",
    "--window-size=1400,900",
]


class Chromium:
    """A headless Chromium with a fresh profile; `evaluate` and `screenshot` over CDP."""

    def __init__(self, binary: str, url: str, profile: Path, timeout: float = 60.0) -> None:
        profile.mkdir(parents=True, exist_ok=True)
        self.proc = subprocess.Popen(
            [
                binary,
                *CHROMIUM_FLAGS,
                f"--user-data-dir={profile}",
                "--remote-debugging-port=0",
                url,
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        port_file = profile / "DevToolsActivePort"
        deadline = time.monotonic() + timeout
        while not (port_file.exists() and port_file.read_text().strip()):
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise RuntimeError("chromium did not start its DevTools endpoint")
            time.sleep(0.2)
        port = int(port_file.read_text().split()[0])
        page = None
        while page is None:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as r:
                pages = [t for t in json.loads(r.read()) if t.get("type") == "page"]
            page = pages[0] if pages else None
            if page is None:
                if time.monotonic() > deadline:
                    raise RuntimeError("chromium opened no page")
                time.sleep(0.2)
        self.ws = ws_connect(page["webSocketDebuggerUrl"], max_size=64 << 20)
        self._id = 0

    def cdp(self, method: str, **params: Any) -> dict[str, Any]:
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            m = json.loads(self.ws.recv(timeout=30))
            if m.get("id") == self._id:
                if "error" in m:
                    raise RuntimeError(f"{method}: {m['error']}")
                return m["result"]

    def evaluate(self, expr: str) -> Any:
        r = self.cdp("Runtime.evaluate", expression=expr, returnByValue=True)
        return r["result"].get("value")

    def screenshot(self, path: Path) -> None:
        import base64

        data = self.cdp("Page.captureScreenshot", format="png")["data"]
        path.write_bytes(base64.b64decode(data))

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.ws.close()
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
