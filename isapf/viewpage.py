"""The view's own page: one static HTML + JS file (package data in isapf/page/), served over
plain HTTP beside the Foxglove WebSocket, plus `config.json` telling the page where that is."""

from __future__ import annotations

import json
import logging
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

    def __init__(self, host: str, port: int, config: dict[str, Any]) -> None:
        cfg = json.dumps(config).encode()
        cache = {path: (page_bytes(name), ctype) for path, (name, ctype) in FILES.items()}

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:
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
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, fmt: str, *args: Any) -> None:
                log.debug("page: " + fmt, *args)

        self.httpd = ThreadingHTTPServer((host, port), Handler)
        self.httpd.daemon_threads = True
        self.port = int(self.httpd.server_address[1])
        self._thread = threading.Thread(
            target=self.httpd.serve_forever, name="view-page", daemon=True
        )

    def start(self) -> PageServer:
        self._thread.start()
        return self

    def stop(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
