"""Zenoh session helpers and the shell every node shares (README.md, "The swarm of processes").

Nodes are clients of a router, multicast scouting off, explicit endpoints, a short transport
lease (so a hung or partitioned node is noticed in ~2-3 s), and they wait for the router at
start. Callbacks only hand samples to a queue: the node's main loop does the work.
"""

from __future__ import annotations

import contextlib
import ctypes
import faulthandler
import logging
import logging.handlers
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from isapf import __version__
from isapf.node_faults import NetFault, NetFaults, NodeFaults, fault_confirmed
from isapf.node_io import Inbox, Pub
from isapf.protocol import BadMessage, Keys, Rejects, decode, encode
from isapf.zconfig import (
    DEFAULT_LEASE_MS,
    ENV_PREFIX,
    NoRouter,
    add_connection_args,
    client_config,
    connect_list,
    connect_session,
    endpoint_hostport,
    env,
    free_port,
    router_config,
    wait_port,
)

log = logging.getLogger("isapf.zenoh")

#: Seconds after SIGINT/SIGTERM after which a node that has not exited dumps its threads'
#: stacks to its log (below the launcher's 5 s before SIGKILL).
STUCK_DUMP_S = 3.0

__all__ = [
    "DEFAULT_LEASE_MS",
    "ENV_PREFIX",
    "Inbox",
    "NetFault",
    "NetFaults",
    "NoRouter",
    "NodeShell",
    "Pub",
    "add_connection_args",
    "client_config",
    "connect_list",
    "connect_session",
    "die_with_parent",
    "endpoint_hostport",
    "env",
    "fault_confirmed",
    "free_port",
    "router_config",
    "setup_logging",
    "wait_port",
]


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


class NodeShell(NodeFaults):
    """What every node process shares: session, liveliness token, hello, signals, clean close,
    and the node-side network faults (delay, drop, partition).

    Subclasses implement `run()`; `stop` is set by SIGINT/SIGTERM. Every declaration goes
    through the shell, which can replay them on a new session after a partition.
    """

    role = "node"
    #: Fault commands confirmed with the world at once; more are dropped (`fault_flood`).
    MAX_FAULT_CHECKS = 4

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
        self._wakers: list[Callable[[], None]] = []
        self._cfg = client_config(
            connect, lease_ms=lease_ms, user=user, password=password, config_file=config_file
        )
        self.session: zenoh.Session | None = None
        self._decls: list[tuple[str, Any]] = []  # what to declare again on a new session
        self._live: list[Any] = []  # declared entities of the current session
        self._announced = False
        self._lock = threading.RLock()
        self.net = NetFaults()
        # fault commands being confirmed with the world at once: forged ones would otherwise
        # start a thread each (2 s of waiting) and pile up under a flood
        self._fault_checks = threading.BoundedSemaphore(self.MAX_FAULT_CHECKS)
        self._delayed: list[tuple[float, int, Pub, bytes]] = []
        self._delay_cv = threading.Condition()
        self._delay_seq = 0
        self._delay_thread: threading.Thread | None = None
        self.partitioned = threading.Event()
        self.log = logging.getLogger(f"isapf.{self.role}.{node_id}")
        #: dropped messages (bad fault commands here; the node's own inputs in subclasses),
        #: counted per kind, logged once a kind; agents and anchors send the counts along
        self.rejects = Rejects(self.log)
        self.incarnation = int(time.time() * 1000) % (1 << 31)

    # -- lifecycle ------------------------------------------------------------------------
    def wake_on_stop(self, wake: Callable[[], None]) -> None:
        """Call `wake` (e.g. `Inbox.wake`) from the signal handler, after setting `stop`."""
        self._wakers.append(wake)

    def install_signals(self) -> None:
        def handler(signum: int, _frame: Any) -> None:
            self.log.info("signal %s: stopping", signal.Signals(signum).name)
            self.stop.set()
            for wake in self._wakers:  # e.g. the inbox its main loop may be waiting on
                wake()
            # a node still here after STUCK_DUMP_S says where each of its threads is, in
            # its log (the launcher kills it at its own deadline, a few seconds on)
            faulthandler.dump_traceback_later(STUCK_DUMP_S, exit=False)

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

    def open(self) -> zenoh.Session | None:
        """Connect to the router, waiting for it as long as it takes (None if stopped first)."""
        waited = False
        while True:
            try:
                self.session = zenoh.open(self._cfg)
                if waited:
                    self.log.info("connected to the router")
                return self.session
            except zenoh.ZError as e:
                if self.stop.is_set():
                    return None
                if not waited:
                    self.log.info("waiting for a router at %s (%s)", ", ".join(self.connect), e)
                    waited = True
                if self.stop.wait(0.2):
                    return None

    def _declare(self, kind: str, spec: Any) -> Any:
        assert self.session is not None
        s = self.session
        e: Any
        if kind == "sub":
            e = s.declare_subscriber(spec[0], spec[1])
        elif kind == "pub":
            spec.declare(s)
            e = spec
        elif kind == "queryable":
            e = s.declare_queryable(spec[0], spec[1])
        elif kind == "alive_sub":
            e = s.liveliness().declare_subscriber(spec[0], spec[1], history=True)
        elif kind == "token":
            e = s.liveliness().declare_token(spec)
        else:  # pragma: no cover
            raise ValueError(kind)
        self._live.append(e)
        return e

    def _record(self, kind: str, spec: Any) -> Any:
        with self._lock:
            self._decls.append((kind, spec))
            return self._declare(kind, spec)

    def keep(self, entity: Any) -> Any:
        """Remember an entity declared directly on the session, so that close() undeclares it."""
        self._live.append(entity)
        return entity

    def subscribe(self, key: str, callback: Callable[[zenoh.Sample], None]) -> Any:
        return self._record("sub", (key, callback))

    def queryable(self, key: str, callback: Callable[[zenoh.Query], None]) -> Any:
        return self._record("queryable", (key, callback))

    def alive_subscriber(self, key: str, callback: Callable[[zenoh.Sample], None]) -> Any:
        return self._record("alive_sub", (key, callback))

    def publisher(self, key: str) -> Pub:
        return self._record("pub", Pub(self, key))

    def fetch_config(self, timeout_s: float) -> dict[str, Any] | None:
        """Ask the world for this node's configuration, on its own key world/config/<id>
        (retrying until it answers, `timeout_s` passes, or we are stopped); a bad reply is
        logged and asked again."""
        assert self.session is not None
        deadline = time.monotonic() + timeout_s
        last = 0.0
        while not self.stop.is_set() and time.monotonic() < deadline:
            for reply in self.session.get(
                f"{self.keys.prefix}/world/config/{self.node_id}", timeout=1.0
            ):
                if reply.ok is None:
                    continue
                try:
                    return decode(reply.ok.payload.to_bytes(), "config")
                except BadMessage as e:
                    self.log.warning("bad config reply: %s", e)
            if time.monotonic() - last > 5:
                self.log.info("waiting for the world of swarm %r", self.keys.swarm)
                last = time.monotonic()
            self.stop.wait(0.1)
        return None

    def hello_message(self) -> dict[str, Any]:
        return {
            "type": "hello",
            "role": self.role,
            "id": self.node_id,
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "version": __version__,
            "incarnation": self.incarnation,
        }

    def announce(self) -> None:
        """Liveliness token (presence) and a hello with role, id and pid."""
        self._record("token", self.keys.alive(self.role, self.node_id))
        self._announced = True
        self.put(self.keys.hello(self.role, self.node_id), self.hello_message())

    def put(self, key: str, msg: dict[str, Any]) -> None:
        with self._lock:
            if self.session is None or self.partitioned.is_set():
                return
            self.session.put(key, encode(msg), congestion_control=zenoh.CongestionControl.BLOCK)

    # -- node-side faults ---------------------------------------------------------------------
    def listen_for_faults(self) -> None:
        self.subscribe(f"{self.keys.prefix}/fault/{self.role}/{self.node_id}", self._on_fault)

    #: A node partitioned in lockstep looks for the world's end of its partition this often.
    PROBE_S = 0.1

    def partition_until_ended(self, fault_id: str) -> None:
        """Lockstep: cut this node from the router until the world has ended the partition
        (at its end step). Every PROBE_S the node opens a session that declares nothing (the
        world does not see it back) and asks ctl/fault_check; once the answer is `ended`, that
        session becomes the node's own, with everything declared again."""
        with self._lock:
            self.partitioned.set()
            self._close_session()
        self.log.warning("partitioned from the router until the world ends %s", fault_id)
        while not self.stop.wait(self.PROBE_S):
            try:
                probe = zenoh.open(self._cfg)
            except zenoh.ZError:
                continue
            if fault_confirmed(
                probe, self.keys, fault_id, "partition", self.node_id, ended=True, timeout=1.0
            ):
                with self._lock:
                    self.session = probe
                    self._rejoin()
                self.log.warning("partition over: reconnected")
                return
            with contextlib.suppress(Exception):
                probe.close()

    def partition(self, duration_s: float) -> None:
        """Cut this node from the router: close the session, wait, open a new one and declare
        everything again (the node keeps its state, like a robot whose radio link dropped)."""
        with self._lock:
            self.partitioned.set()
            self._close_session()
        self.log.warning("partitioned from the router for %.1f s", duration_s)
        self.stop.wait(duration_s)
        if self.stop.is_set():
            return
        with self._lock:
            try:
                self.open()
            except BaseException:
                self.partitioned.clear()
                raise
            self._rejoin()
        self.log.warning("partition over: reconnected")

    def _rejoin(self) -> None:
        """On a new session (with the lock held): declare everything again, end the
        partition, and say hello again if the node had."""
        try:
            for kind, spec in self._decls:
                self._declare(kind, spec)
        finally:
            self.partitioned.clear()
        if self._announced:
            self.put(self.keys.hello(self.role, self.node_id), self.hello_message())

    def _close_session(self) -> None:
        for e in reversed(self._live):
            with contextlib.suppress(Exception):
                e.undeclare()
        self._live.clear()
        if self.session is not None:
            with contextlib.suppress(Exception):
                self.session.close()
            self.session = None

    def close(self) -> None:
        with self._lock:
            self._close_session()
        with self._delay_cv:
            self._delay_cv.notify_all()

    def run(self) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def main(self) -> int:
        """Open, run, always close; returns the exit code."""
        die_with_parent()
        self.install_signals()
        try:
            if self.open() is None:
                return 0  # stopped while waiting for the router
            return self.run()
        except KeyboardInterrupt:
            return 130
        finally:
            self.stop.set()
            self.close()


#: A node's log (its stderr, when that is a file: the run directory's logs/ROLE-ID.log) is
#: rotated once it passes this size: ROLE-ID.log.1 ... .LOG_BACKUPS, the oldest dropped.
#: ISAPF_LOG_MAX_BYTES overrides it (0: never rotate).
LOG_MAX_BYTES = 64 << 20
LOG_BACKUPS = 3


class RotatingStderr(logging.handlers.RotatingFileHandler):
    """The log records of a node whose stderr is a file, rotated by size; at each rollover
    the process's stderr (and stdout, if it was the same file) moves to the new file too, so
    that native (Zenoh) output and tracebacks follow it."""

    def __init__(self, path: str, max_bytes: int, fds: tuple[int, ...]) -> None:
        super().__init__(path, maxBytes=max_bytes, backupCount=LOG_BACKUPS, encoding="utf-8")
        self.fds = fds

    def doRollover(self) -> None:
        with contextlib.suppress(OSError, ValueError):
            sys.stderr.flush()
        super().doRollover()
        if self.stream is not None:
            for fd in self.fds:
                with contextlib.suppress(OSError):
                    os.dup2(self.stream.fileno(), fd)


def _stderr_file() -> tuple[str, tuple[int, ...]] | None:
    """The regular file that fd 2 writes to, and the fds (1, 2) that write to it."""
    import stat

    try:
        st = os.fstat(2)
        path = os.readlink("/proc/self/fd/2")
    except OSError:
        return None
    if not stat.S_ISREG(st.st_mode) or not os.path.isabs(path) or path.endswith(" (deleted)"):
        return None
    fds = [2]
    with contextlib.suppress(OSError):
        o = os.fstat(1)
        if (o.st_dev, o.st_ino) == (st.st_dev, st.st_ino):
            fds.append(1)
    return path, tuple(fds)


def setup_logging(level: str, role: str, node_id: str) -> None:
    """The node's log: stderr, rotated by size when it is a file (`LOG_MAX_BYTES`)."""
    fmt = f"%(asctime)s {role}/{node_id} %(levelname)s %(message)s"
    lvl = getattr(logging, str(level).upper(), logging.INFO)
    try:
        max_bytes = int(os.environ.get("ISAPF_LOG_MAX_BYTES", LOG_MAX_BYTES))
    except ValueError:
        max_bytes = LOG_MAX_BYTES
    target = _stderr_file() if max_bytes > 0 else None
    if target is not None:
        h = RotatingStderr(target[0], max_bytes, target[1])
        h.setFormatter(logging.Formatter(fmt))
        logging.basicConfig(level=lvl, handlers=[h], force=True)
        return
    logging.basicConfig(
        level=lvl,
        format=fmt,
        stream=sys.stderr,
        force=True,  # the CLI configured a default before the role was known
    )
