"""The view's public WebSocket endpoint: both Foxglove subprotocols, the run's token, TLS.

The Foxglove SDK's server (foxglove-sdk 0.30) accepts only the subprotocol `foxglove.sdk.v1`
and answers a client that offers only `foxglove.websocket.v1` (the protocol's spec, Lichtblick,
Foxglove Studio before 2025, `@foxglove/ws-protocol`'s examples) with HTTP 400, and it has no
setting for that. The two are the same protocol under two names (Foxglove's own stance, and
why Lichtblick and Flora just added the new name), so this front door accepts either, picks
`foxglove.sdk.v1` when both are offered, and relays every frame unchanged to the SDK's server,
which listens on loopback only. The front door is also where the view checks the run's token
(`?token=...` in the URL; refused with 403 without it) and serves `wss://` with `--tls`.

Relaying keeps the SDK's behaviour towards a slow client: a frame is read from the SDK only
once the previous one was handed to the client's socket, so a client that stops reading stops
the relay and the SDK drops its oldest messages (`message_backlog_size`) instead of anyone
queueing them; a client that does not answer pings is dropped after `ping_timeout`.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import logging
import ssl
import threading
from concurrent.futures import Future
from http import HTTPStatus
from typing import Any
from urllib.parse import parse_qs, urlsplit

log = logging.getLogger("isapf.view")

#: The subprotocols a client may offer, in the order the front door prefers them.
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
#: What the SDK's own server accepts (the front door's side of each relayed connection).
SDK_SUBPROTOCOL = "foxglove.sdk.v1"
#: Largest frame a client may send (subscribe, service calls, ...): hostile input is bounded.
MAX_CLIENT_FRAME = 1 << 20
#: Clients served at once; one more gets HTTP 503.
MAX_CLIENTS = 32
#: The websockets library's per-connection logging (a line, with a traceback, for every
#: failed handshake: a port scanner would fill the log); refusals are counted instead.
_QUIET = logging.getLogger("isapf.view.ws")
_QUIET.setLevel(logging.CRITICAL)
_QUIET.propagate = False


def token_ok(given: str | None, token: str | None) -> bool:
    """Whether a request carries the run's token (always, when the view has none)."""
    if token is None:
        return True
    return given is not None and hmac.compare_digest(given.encode(), token.encode())


def query_token(path: str) -> str | None:
    """The `token` parameter of a request path (None without one)."""
    vals = parse_qs(urlsplit(path).query).get("token")
    return vals[0] if vals else None


def server_ssl_context(cert_pem: bytes, key_pem: bytes) -> ssl.SSLContext:
    """A TLS server context from PEM bytes (written to a private temporary directory, since
    Python's ssl module loads certificates from files only)."""
    import os
    import tempfile

    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    with tempfile.TemporaryDirectory(prefix="isapf-view-") as d:
        os.chmod(d, 0o700)
        cert, key = os.path.join(d, "cert.pem"), os.path.join(d, "key.pem")
        for path, data in ((cert, cert_pem), (key, key_pem)):
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "wb") as f:
                f.write(data)
        ctx.load_cert_chain(cert, key)
    return ctx


class FrontDoor:
    """A WebSocket server on (host, port) relaying each client to the SDK's server on
    127.0.0.1:`upstream_port`; its own thread and asyncio loop. `port` is the bound port."""

    def __init__(
        self,
        host: str,
        port: int,
        upstream_port: int,
        *,
        token: str | None = None,
        ssl_context: ssl.SSLContext | None = None,
        max_clients: int = MAX_CLIENTS,
    ) -> None:
        self.upstream = f"ws://127.0.0.1:{upstream_port}"
        self.token = token
        self.max_clients = max_clients
        self.clients = 0
        self.refused: dict[str, int] = {"token": 0, "busy": 0}
        self.negotiated: dict[str, int] = dict.fromkeys(SUBPROTOCOLS, 0)
        self._loop = asyncio.new_event_loop()
        self._stopped: asyncio.Event | None = None
        started: Future[int] = Future()
        self._thread = threading.Thread(
            target=self._run, args=(host, port, ssl_context, started), name="view-ws", daemon=True
        )
        self._thread.start()
        self.port = started.result(timeout=30)  # raises what binding raised (port in use)

    # -- the loop's thread ---------------------------------------------------------------------
    def _run(self, host: str, port: int, ctx: ssl.SSLContext | None, started: Future[int]) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._serve(host, port, ctx, started))
        except BaseException as e:  # binding failed: the constructor raises it
            if not started.done():
                started.set_exception(e)
            else:
                log.warning("view websocket: %s", e)
        finally:
            self._loop.close()

    async def _serve(
        self, host: str, port: int, ctx: ssl.SSLContext | None, started: Future[int]
    ) -> None:
        from websockets.asyncio.server import serve

        self._stopped = asyncio.Event()
        async with serve(
            self._handle,
            host,
            port,
            subprotocols=list(SUBPROTOCOLS),  # type: ignore[arg-type]
            process_request=self._check,
            ssl=ctx,
            compression=None,
            max_size=MAX_CLIENT_FRAME,
            server_header="isapf-view",
            logger=_QUIET,  # a failed handshake is the client's problem: no log line each
        ) as server:
            bound = next(iter(server.sockets)).getsockname()[1]
            started.set_result(int(bound))
            await self._stopped.wait()

    def _check(self, connection: Any, request: Any) -> Any:
        """Before the handshake: the token, then room for one more client."""
        if not token_ok(query_token(request.path), self.token):
            self.refused["token"] += 1
            return connection.respond(
                HTTPStatus.FORBIDDEN,
                "isapf view: this endpoint needs the run's token: use the URL that `isapf run` "
                "or `isapf view` printed (...?token=...)\n",
            )
        if self.clients >= self.max_clients:
            self.refused["busy"] += 1
            return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, "isapf view: too many\n")
        return None

    async def _handle(self, client: Any) -> None:
        from websockets.asyncio.client import connect

        self.clients += 1
        if client.subprotocol in self.negotiated:
            self.negotiated[client.subprotocol] += 1
        try:
            async with connect(
                self.upstream,
                subprotocols=[SDK_SUBPROTOCOL],  # type: ignore[list-item]
                compression=None,
                max_size=None,  # the SDK's scene updates: as large as it makes them
                ping_interval=None,
                open_timeout=10,
            ) as sdk:
                await self._relay(client, sdk)
        except Exception as e:  # the SDK's server gone (shutdown), a client that vanished
            log.debug("view websocket client: %s", e)
        finally:
            self.clients -= 1

    @staticmethod
    async def _relay(client: Any, sdk: Any) -> None:
        """Frames both ways, unchanged, one at a time; the first side to close ends both."""

        async def pump(src: Any, dst: Any) -> None:
            with contextlib.suppress(Exception):
                async for frame in src:
                    await dst.send(frame)

        tasks = [asyncio.create_task(pump(client, sdk)), asyncio.create_task(pump(sdk, client))]
        _, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for t in pending:
            t.cancel()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(asyncio.gather(*pending, return_exceptions=True), 5)
        for ws in (client, sdk):
            with contextlib.suppress(Exception):
                await asyncio.wait_for(ws.close(), 2)

    def stop(self) -> None:
        """Close the listening socket and every relayed connection."""
        if self._stopped is not None and self._thread.is_alive():
            with contextlib.suppress(RuntimeError):  # the loop already closed
                self._loop.call_soon_threadsafe(self._stopped.set)
        self._thread.join(15)
