"""The view's own page: one static HTML + JS file (package data in isapf/page/), served over
HTTP (HTTPS with `--tls`) beside the Foxglove WebSocket, plus `config.json` telling the page
where that is.

With a token (a secured run's), every request needs it: `?token=...` in the URL that `isapf
run` or `isapf view` printed, after which the page's own requests carry it in a cookie
(HttpOnly, SameSite=Strict, this port's); anything else gets 403 and no byte of the page.
"""

from __future__ import annotations

import json
import logging
import ssl
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any

log = logging.getLogger("isapf.view")

#: URL path -> (file in isapf/page/, content type).
FILES = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/view.js": ("view.js", "text/javascript; charset=utf-8"),
}


def page_bytes(name: str) -> bytes:
    """A file of the page, from the installed package."""
    return (resources.files("isapf") / "page" / name).read_bytes()


class PageServer:
    """A small threaded HTTP server for the page; `config` is served as /config.json."""

    def __init__(
        self,
        host: str,
        port: int,
        config: dict[str, Any],
        *,
        token: str | None = None,
        ssl_context: ssl.SSLContext | None = None,
    ) -> None:
        from http.cookies import CookieError, SimpleCookie

        from isapf.view_ws import query_token, token_ok

        cfg = json.dumps(config).encode()
        cache = {path: (page_bytes(name), ctype) for path, (name, ctype) in FILES.items()}
        self.refused = 0
        server = self

        class Handler(BaseHTTPRequestHandler):
            timeout = 10  # a client that sends nothing (or no TLS handshake) is dropped

            def setup(self) -> None:
                super().setup()
                if isinstance(self.request, ssl.SSLSocket):
                    self.request.do_handshake()  # here, not in the accepting thread

            def _authorized(self) -> tuple[bool, bool]:
                """(the request carries the token, it came in the URL: set the cookie)"""
                if token is None:
                    return True, False
                if token_ok(query_token(self.path), token):
                    return True, True
                jar: SimpleCookie = SimpleCookie()
                try:
                    jar.load(self.headers.get("Cookie", ""))
                except CookieError:
                    return False, False
                c = jar.get(server.cookie)
                return token_ok(c.value if c is not None else None, token), False

            def do_GET(self) -> None:
                ok, from_url = self._authorized()
                if not ok:
                    server.refused += 1
                    self.send_error(
                        403,
                        "isapf view: this page needs the run's token",
                        "Open the URL that `isapf run` or `isapf view` printed "
                        "(http://HOST:PORT/?token=...).",
                    )
                    return
                path = self.path.split("?", 1)[0]
                if path == "/config.json":
                    body, ctype = cfg, "application/json"
                elif path in cache:
                    body, ctype = cache[path]
                else:
                    self.send_error(404)
                    return
                self.send_response(200)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.send_header("Referrer-Policy", "no-referrer")
                self.send_header("X-Content-Type-Options", "nosniff")
                if from_url and token is not None:
                    secure = "; Secure" if ssl_context is not None else ""
                    self.send_header(
                        "Set-Cookie",
                        f"{server.cookie}={token}; Path=/; HttpOnly; SameSite=Strict{secure}",
                    )
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, fmt: str, *args: Any) -> None:
                # (the request line carries the token: never logged)
                log.debug("page: %s", (fmt % args).split("?", 1)[0])

        self.httpd = ThreadingHTTPServer((host, port), Handler)
        self.httpd.daemon_threads = True

        def quiet(_request: Any, addr: Any) -> None:  # a failed handshake, a vanished client
            log.debug("page: client %s dropped", addr)

        self.httpd.handle_error = quiet  # type: ignore[method-assign,assignment]
        if ssl_context is not None:
            self.httpd.socket = ssl_context.wrap_socket(
                self.httpd.socket, server_side=True, do_handshake_on_connect=False
            )
        self.port = int(self.httpd.server_address[1])
        self.cookie = f"isapf_view_{self.port}"  # cookies are per host, not per port
        self._thread = threading.Thread(
            target=self.httpd.serve_forever, name="view-page", daemon=True
        )

    def start(self) -> PageServer:
        self._thread.start()
        return self

    def stop(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
