"""A node's Zenoh configuration: client and router configs, connecting with retries, ports
and endpoints, and the connection flags with their ISAPF_* environment defaults."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import socket
import time
from pathlib import Path
from typing import Any

import zenoh

from isapf.options import BY_NAME, UsageError
from isapf.protocol import swarm_name

DEFAULT_LEASE_MS: int = BY_NAME["lease_ms"].default
ENV_PREFIX = "ISAPF_"


#: The largest message a session takes (Zenoh's transport/link/rx/max_message_size, 1 GiB by
#: default): above the largest legitimate one. Every per-step message is far below 1 MiB
#: (protocol.MAX_PAYLOAD); the world's result carries the whole ground truth, about 53 bytes
#: per agent and step measured (`message_limit` sizes a run's limit for it).
MAX_MESSAGE_SIZE = 4 << 20
_ZENOH_DEFAULT_MAX = 1 << 30


def message_limit(n_agents: int, max_steps: int) -> int:
    """A run's message size limit: 4 MiB, or more for a result that needs it (64 bytes per
    agent and step and 512 per agent, with half again as margin), in whole MiB."""
    need = (64 * n_agents * (max_steps + 1) + 512 * n_agents) * 3 // 2
    return max(MAX_MESSAGE_SIZE, -(-need // (1 << 20)) << 20)


#: How a client or a linked router reconnects: from 0.1 s, doubling, at most every 1 s.
_RETRY = json.dumps({"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2})


def env(name: str, default: str | None = None) -> str | None:
    """A setting from the environment (ISAPF_<NAME>), for compose deployments."""
    return os.environ.get(ENV_PREFIX + name.upper(), default)


def _transport(c: zenoh.Config, lease_ms: int) -> None:
    """Settings every isapf session shares (clients and routers)."""
    # a bound on what a peer may make this process reassemble: a config file's own limit
    # (`isapf secrets` writes the run's), else ISAPF_MAX_MESSAGE_SIZE (the launcher's), else
    # MAX_MESSAGE_SIZE; an oversized message is dropped (and logged) where it arrives
    key = "transport/link/rx/max_message_size"
    if int(json.loads(c.get_json(key))) == _ZENOH_DEFAULT_MAX:
        try:
            limit = int(env("max_message_size") or MAX_MESSAGE_SIZE)
        except ValueError:
            limit = MAX_MESSAGE_SIZE
        c.insert_json5(key, str(limit if limit > 0 else MAX_MESSAGE_SIZE))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    c.insert_json5("transport/link/tx/keep_alive", "4")
    # no shared-memory transport: its 16 MB pool per process (for messages over 3 KB, e.g. a
    # 32-agent swarm's observations) is counted in every node's memory, and a swarm's nodes
    # may sit on other hosts anyway
    c.insert_json5("transport/shared_memory/enabled", "false")
    # a peer that stops reading (a network partition, a hung process) fills its link's queue;
    # reliable BLOCK traffic to it then holds everything routed through here: close such a
    # link after half a lease instead of Zenoh's 5 s (FAULTS.md, network-level partition)
    c.insert_json5(
        "transport/link/tx/queue/congestion_control/block/wait_before_close",
        str(int(lease_ms) * 500),  # microseconds
    )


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
    # a finite first-connection timeout: NodeShell.open retries, checking for a stop signal
    # in between (a node blocked in zenoh.open would not see SIGTERM); later reconnections
    # after a router loss follow connect/retry below
    c.insert_json5("connect/timeout_ms", "1000")
    c.insert_json5("connect/exit_on_failure", "false")
    c.insert_json5(
        "connect/retry",
        _RETRY,
    )
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(listen))
    _transport(c, lease_ms)
    if user is not None and password is not None:
        c.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return c


class NoRouter(RuntimeError):
    """No router answered at the endpoints in time."""


def connect_session(
    cfg: zenoh.Config, endpoints: list[str], timeout_s: float = 30.0
) -> zenoh.Session:
    """zenoh.open, retried until a router answers or `timeout_s` passes (then NoRouter)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return zenoh.open(cfg)
        except zenoh.ZError as e:
            if time.monotonic() >= deadline:
                raise NoRouter(
                    f"no Zenoh router answered at {', '.join(endpoints)} within "
                    f"{timeout_s:g} s ({e})"
                ) from None
            time.sleep(0.2)


def router_config(
    listen: list[str],
    *,
    lease_ms: int = DEFAULT_LEASE_MS,
    config_file: str | None = None,
    connect: list[str] | None = None,
) -> zenoh.Config:
    """The embedded router's config: listens on explicit endpoints, no scouting; `connect`
    links it to other routers (one per host), retried until they answer."""
    c = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    c.insert_json5("mode", '"router"')
    c.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(connect))
        # zenoh.open fails after a second without the other router (run_router opens again:
        # a first connection that failed is not retried in the background); once linked, a
        # lost link is reconnected by Zenoh, following connect/retry
        c.insert_json5("connect/timeout_ms", "1000")
        c.insert_json5("connect/exit_on_failure", "true")
        c.insert_json5(
            "connect/retry",
            _RETRY,
        )
    _transport(c, lease_ms)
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


def add_connection_args(p: Any) -> None:
    """--connect/--swarm/--user/--password-file/--zenoh-config, with ISAPF_* environment defaults
    (compose); --lease-ms and --log-level come from the table of options (isapf/options.py)."""
    p.add_argument(
        "--connect",
        action="append",
        default=None,
        help="router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable; env ISAPF_CONNECT, "
        "comma-separated)",
    )
    p.add_argument(
        "--swarm",
        type=swarm_name,
        default=env("swarm", "default"),
        help="swarm name: every key lives under isapf/<swarm>/ (env ISAPF_SWARM)",
    )
    p.add_argument("--user", default=env("user"), help="Zenoh user (env ISAPF_USER)")
    # no secret on argv (every local user reads it in ps): a file, or the environment
    p.add_argument(
        "--password-file",
        dest="password",
        type=read_secret,
        default=_password_default(),
        metavar="FILE",
        help="a file holding the Zenoh password (env ISAPF_PASSWORD_FILE, or the password "
        "itself in ISAPF_PASSWORD)",
    )
    p.add_argument("--password", action=_NoSecretOnArgv, help=argparse.SUPPRESS)
    p.add_argument(
        "--zenoh-config",
        default=env("zenoh_config"),
        help="a Zenoh JSON5 config file to start from",
    )


def read_secret(path: str) -> str:
    """The secret in a file (its first line; an argparse `type`: a missing file exits 2)."""
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise argparse.ArgumentTypeError(f"{path}: {e.strerror}") from None
    secret = text.splitlines()[0].strip() if text.strip() else ""
    if not secret:
        raise argparse.ArgumentTypeError(f"{path}: empty")
    return secret


def _password_default() -> str | None:
    f = env("password_file")
    if f:
        try:
            return read_secret(f)
        except argparse.ArgumentTypeError as e:
            raise SystemExit(f"ISAPF_PASSWORD_FILE: {e}") from None
    return env("password")


class _NoSecretOnArgv(argparse.Action):
    """`--password` on the command line: refused (exit 2), pointing at the file and the
    environment."""

    def __call__(self, parser: Any, namespace: Any, values: Any, option: Any = None) -> None:
        parser.error(
            "--password: a password on the command line is visible to every local user "
            "(ps, /proc); use --password-file FILE, or ISAPF_PASSWORD / ISAPF_PASSWORD_FILE"
        )


def connect_list(args: Any) -> list[str]:
    """The router endpoints: --connect, else ISAPF_CONNECT, else the local default; each
    checked as Zenoh parses it (UsageError, exit 2, naming the bad one)."""
    if args.connect:
        eps = list(args.connect)
    elif e := env("connect"):
        eps = [x.strip() for x in e.split(",") if x.strip()]
    else:
        return ["tcp/127.0.0.1:7447"]
    for ep in eps:
        check_endpoint("--connect", ep)
    return eps


def check_endpoint(flag: str, endpoint: str) -> str:
    """A Zenoh endpoint (`tcp/127.0.0.1:7447`) as Zenoh itself parses it, or UsageError
    naming the flag (before anything starts, not a traceback from deep in a launch)."""
    try:
        zenoh.Config().insert_json5("connect/endpoints", json.dumps([endpoint]))
    except zenoh.ZError as e:
        why = str(e).split('msg: "', 1)[-1].split(" at /", 1)[0].rstrip('"')
        raise UsageError(f"{flag} {endpoint!r}: not a Zenoh endpoint ({why})") from None
    return endpoint
