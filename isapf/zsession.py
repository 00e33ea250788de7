"""Zenoh session helpers and the shell every node shares (DESIGN.md, "Zenoh facts").

Nodes are clients of a router, multicast scouting off, explicit endpoints, a short transport
lease (so a hung or partitioned node is noticed in ~2-3 s), and they wait for the router at
start. Callbacks only hand samples to a queue: the node's main loop does the work.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import logging
import os
import queue
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from isapf import __version__
from isapf.protocol import Keys, encode

log = logging.getLogger("isapf.zenoh")

DEFAULT_LEASE_MS = 2500
ENV_PREFIX = "ISAPF_"


def env(name: str, default: str | None = None) -> str | None:
    """A setting from the environment (ISAPF_<NAME>), for compose deployments."""
    return os.environ.get(ENV_PREFIX + name.upper(), default)


def client_config(
    connect: list[str],
    *,
    mode: str = "client",
    listen: list[str] | None = None,
    lease_ms: int = DEFAULT_LEASE_MS,
    user: str | None = None,
    password: str | None = None,
    config_file: str | None = None,
) -> zenoh.Config:
    """A node's session config: explicit endpoints, no multicast, short lease, wait for router."""
    c = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("connect/timeout_ms", "-1")
    c.insert_json5("connect/exit_on_failure", "false")
    c.insert_json5(
        "connect/retry",
        json.dumps({"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}),
    )
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    c.insert_json5("transport/link/tx/keep_alive", "4")
    if user is not None and password is not None:
        c.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return c


def router_config(
    listen: list[str], *, lease_ms: int = DEFAULT_LEASE_MS, config_file: str | None = None
) -> zenoh.Config:
    """The embedded router's config: listens on explicit endpoints, no scouting."""
    c = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    c.insert_json5("mode", '"router"')
    c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    c.insert_json5("transport/link/tx/keep_alive", "4")
    return c


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free now (the embedded router listens on it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def wait_port(host: str, port: int, timeout: float = 10.0) -> bool:
    """Wait until something accepts TCP connections on host:port."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=0.2):
            return True
        time.sleep(0.05)
    return False


def endpoint_hostport(endpoint: str) -> tuple[str, int] | None:
    """('127.0.0.1', 7447) from 'tcp/127.0.0.1:7447', or None for other transports."""
    if not endpoint.startswith("tcp/"):
        return None
    hp = endpoint[4:].split("#")[0]
    host, _, port = hp.rpartition(":")
    try:
        return host.strip("[]"), int(port)
    except ValueError:
        return None


def die_with_parent() -> None:
    """Ask the kernel to SIGTERM this process when its parent dies (no orphans)."""
    if not sys.platform.startswith("linux"):
        return
    with contextlib.suppress(Exception):
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    ppid = os.environ.get("ISAPF_PARENT_PID")
    if ppid and os.getppid() != int(ppid):
        os.kill(os.getpid(), signal.SIGTERM)


@dataclass
class Inbox:
    """A thread-safe queue of (key, payload) that Zenoh callbacks feed."""

    q: queue.SimpleQueue[tuple[str, bytes]] = field(default_factory=queue.SimpleQueue)

    def callback(self, sample: zenoh.Sample) -> None:
        self.q.put((str(sample.key_expr), sample.payload.to_bytes()))

    def get(self, timeout: float | None) -> tuple[str, bytes] | None:
        try:
            return (
                self.q.get(timeout=timeout)
                if timeout is None or timeout > 0
                else (self.q.get_nowait())
            )
        except queue.Empty:
            return None


class NodeShell:
    """What every node process shares: session, liveliness token, hello, signals, clean close.

    Subclasses implement `run()`; `stop` is set by SIGINT/SIGTERM (and by `ctl stop`).
    """

    role = "node"

    def __init__(
        self,
        node_id: str,
        swarm: str,
        connect: list[str],
        *,
        lease_ms: int = DEFAULT_LEASE_MS,
        user: str | None = None,
        password: str | None = None,
        config_file: str | None = None,
    ) -> None:
        self.node_id = node_id
        self.keys = Keys(swarm)
        self.connect = connect
        self.stop = threading.Event()
        self._cfg = client_config(
            connect, lease_ms=lease_ms, user=user, password=password, config_file=config_file
        )
        self.session: zenoh.Session | None = None
        self._undeclare: list[Any] = []
        self.log = logging.getLogger(f"isapf.{self.role}.{node_id}")
        self.incarnation = int(time.time() * 1000) % (1 << 31)

    # -- lifecycle ------------------------------------------------------------------------
    def install_signals(self) -> None:
        def handler(signum: int, _frame: Any) -> None:
            self.log.info("signal %s: stopping", signal.Signals(signum).name)
            self.stop.set()

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

    def open(self) -> zenoh.Session:
        self.session = zenoh.open(self._cfg)
        return self.session

    def keep(self, entity: Any) -> Any:
        """Remember a declared entity so that close() undeclares it (never leave one open)."""
        self._undeclare.append(entity)
        return entity

    def subscribe(self, key: str, callback: Callable[[zenoh.Sample], None]) -> Any:
        assert self.session is not None
        return self.keep(self.session.declare_subscriber(key, callback))

    def publisher(self, key: str) -> zenoh.Publisher:
        assert self.session is not None
        return self.keep(
            self.session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
        )

    def announce(self) -> None:
        """Liveliness token (presence) and a hello with role, id and pid."""
        assert self.session is not None
        self.keep(self.session.liveliness().declare_token(self.keys.alive(self.role, self.node_id)))
        self.put(
            self.keys.hello(self.role, self.node_id),
            {
                "type": "hello",
                "role": self.role,
                "id": self.node_id,
                "pid": os.getpid(),
                "host": socket.gethostname(),
                "version": __version__,
                "incarnation": self.incarnation,
            },
        )

    def put(self, key: str, msg: dict[str, Any]) -> None:
        assert self.session is not None
        self.session.put(key, encode(msg), congestion_control=zenoh.CongestionControl.BLOCK)

    def close(self) -> None:
        for e in reversed(self._undeclare):
            with contextlib.suppress(Exception):
                e.undeclare()
        self._undeclare.clear()
        if self.session is not None:
            with contextlib.suppress(Exception):
                self.session.close()
            self.session = None

    def run(self) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def main(self) -> int:
        """Open, run, always close; returns the exit code."""
        die_with_parent()
        self.install_signals()
        try:
            self.open()
            return self.run()
        except KeyboardInterrupt:
            return 130
        finally:
            self.close()


def add_connection_args(p: Any) -> None:
    """--connect/--swarm/--lease-ms, with ISAPF_* environment defaults (compose)."""
    p.add_argument(
        "--connect",
        action="append",
        default=None,
        help="router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable; env ISAPF_CONNECT, "
        "comma-separated)",
    )
    p.add_argument(
        "--swarm",
        default=env("swarm", "default"),
        help="swarm name: every key lives under isapf/<swarm>/ (env ISAPF_SWARM)",
    )
    p.add_argument(
        "--lease-ms",
        type=int,
        default=int(env("lease_ms", str(DEFAULT_LEASE_MS)) or DEFAULT_LEASE_MS),
        help="transport lease: a silent peer is declared gone after this (env ISAPF_LEASE_MS)",
    )
    p.add_argument("--user", default=env("user"), help="Zenoh user (env ISAPF_USER)")
    p.add_argument("--password", default=env("password"), help="Zenoh password (ISAPF_PASSWORD)")
    p.add_argument(
        "--zenoh-config",
        default=env("zenoh_config"),
        help="a Zenoh JSON5 config file to start from",
    )
    p.add_argument("--log-level", default=env("log_level", "INFO"), help="DEBUG, INFO, WARNING")


def connect_list(args: Any) -> list[str]:
    if args.connect:
        return list(args.connect)
    e = env("connect")
    if e:
        return [x.strip() for x in e.split(",") if x.strip()]
    return ["tcp/127.0.0.1:7447"]


def setup_logging(level: str, role: str, node_id: str) -> None:
    logging.basicConfig(
        level=getattr(logging, str(level).upper(), logging.INFO),
        format=f"%(asctime)s {role}/{node_id} %(levelname)s %(message)s",
        stream=sys.stderr,
    )
