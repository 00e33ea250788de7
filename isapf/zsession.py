"""Zenoh session helpers and the shell every node shares (README.md, "The swarm of processes").

Nodes are clients of a router, multicast scouting off, explicit endpoints, a short transport
lease (so a hung or partitioned node is noticed in ~2-3 s), and they wait for the router at
start. Callbacks only hand samples to a queue: the node's main loop does the work.
"""

from __future__ import annotations

import contextlib
import ctypes
import heapq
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

from isapf import __version__, rng
from isapf.options import BY_NAME
from isapf.protocol import BadMessage, Keys, Rejects, decode, encode, swarm_name

log = logging.getLogger("isapf.zenoh")

DEFAULT_LEASE_MS: int = BY_NAME["lease_ms"].default
ENV_PREFIX = "ISAPF_"


def env(name: str, default: str | None = None) -> str | None:
    """A setting from the environment (ISAPF_<NAME>), for compose deployments."""
    return os.environ.get(ENV_PREFIX + name.upper(), default)


def _transport(c: zenoh.Config, lease_ms: int) -> None:
    """Settings every isapf session shares (clients and routers)."""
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
        json.dumps({"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}),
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
            json.dumps({"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}),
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


def fault_confirmed(
    session: zenoh.Session | None,
    keys: Keys,
    fault_id: str,
    kind: str,
    node: str | None,
    *,
    ended: bool = False,
    timeout: float = 2.0,
) -> bool:
    """Whether the world (asked on ctl/fault_check) started this fault, of this kind, on this
    node (with `ended`: and has ended it): a fault command is a put, which anyone on the
    router could forge."""
    if session is None:
        return False
    body = json.dumps({"id": fault_id}).encode()
    try:
        for reply in session.get(keys.ctl("fault_check"), payload=body, timeout=timeout):
            if reply.ok is None:
                continue
            r = json.loads(reply.ok.payload.to_bytes())
            f = r.get("fault") or {}
            if r.get("started") and f.get("kind") == kind and f.get("node") == node:
                return bool(r.get("ended")) if ended else True
    except Exception as e:
        log.debug("fault_check: %s", e)
    return False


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


class Pub:
    """A publisher that survives the node's session being closed and reopened (partition
    faults), and applies the node's own network faults (drop, delay) to what it sends."""

    def __init__(self, shell: NodeShell, key: str) -> None:
        self.shell = shell
        self.key = key
        self.pub: zenoh.Publisher | None = None

    def declare(self, session: zenoh.Session) -> None:
        self.pub = session.declare_publisher(
            self.key,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )

    def put(self, payload: bytes, step: int | None = None, message: int = 0) -> None:
        """Send (through the node's network faults); `step` and `message` key a drop's
        draw (a report: its step; a beacon: its sequence number)."""
        self.shell.send(self, payload, step, message)

    def undeclare(self) -> None:
        if self.pub is not None:
            with contextlib.suppress(Exception):
                self.pub.undeclare()
            self.pub = None


@dataclass
class NetFault:
    """One running delay or drop of this node. Lockstep: it acts on the messages of its steps
    [first, end) (a report's step), and on unstepped ones (beacons) until the world ends it;
    realtime: until its wall-clock duration is over."""

    id: str
    kind: str
    value: float  # drop: probability; delay: seconds
    seed: int = 0
    first: int | None = None
    end: int | None = None

    def covers(self, step: int | None, message: int) -> bool:
        if self.first is None or step is None or message != 0:
            return True
        return step >= self.first and (self.end is None or step < self.end)


@dataclass
class NetFaults:
    """Network faults a node applies to its own outgoing traffic (fault kinds delay, drop).
    A drop's draw is keyed by (seed, step, node, message) (rng.drop): the world, which knows
    the plan, draws the same number and does not wait for a report that is dropped."""

    running: dict[str, NetFault] = field(default_factory=dict)
    dropped: int = 0
    delayed: int = 0
    sent: int = 0  # messages without a step: their draws are keyed by this count

    def drops(self, node: str, step: int | None, message: int) -> bool:
        if step is None:
            step, message = self.sent, message + 2
        return any(
            f.kind == "drop"
            and f.covers(step, message)
            and rng.drop(f.seed, f.value, step, node, message)
            for f in list(self.running.values())
        )

    def delay_s(self, step: int | None, message: int, kind: str = "delay") -> float:
        ds = [
            f.value
            for f in list(self.running.values())
            if f.kind == kind and f.covers(step, message)
        ]
        return max(ds, default=0.0)

    def slow_s(self, step: int) -> float:
        """The compute fault `slow`: extra seconds an agent's brain step of `step` takes (not a
        network fault, but applied by the same shell code)."""
        return self.delay_s(step, 0, "slow")


class NodeShell:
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
    def install_signals(self) -> None:
        def handler(signum: int, _frame: Any) -> None:
            self.log.info("signal %s: stopping", signal.Signals(signum).name)
            self.stop.set()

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
        """Ask the world for the run's configuration (retrying until it answers, `timeout_s`
        passes, or we are stopped); a bad reply is logged and asked again."""
        assert self.session is not None
        deadline = time.monotonic() + timeout_s
        last = 0.0
        while not self.stop.is_set() and time.monotonic() < deadline:
            for reply in self.session.get(
                f"{self.keys.prefix}/world/config?id={self.node_id}", timeout=1.0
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

    # -- sending with the node's network faults -------------------------------------------------
    def send(self, pub: Pub, payload: bytes, step: int | None = None, message: int = 0) -> None:
        net = self.net
        if self.partitioned.is_set():
            return
        if net.running:
            net.sent += step is None
            if net.drops(self.node_id, step, message):
                net.dropped += 1
                return
            delay = net.delay_s(step, message)
            if delay > 0.0:
                net.delayed += 1
                self._schedule(pub, payload, time.monotonic() + delay)
                return
        with self._lock:
            if pub.pub is not None:
                pub.pub.put(payload)

    def _schedule(self, pub: Pub, payload: bytes, due: float) -> None:
        with self._delay_cv:
            self._delay_seq += 1
            heapq.heappush(self._delayed, (due, self._delay_seq, pub, payload))
            self._delay_cv.notify()
        if self._delay_thread is None:
            self._delay_thread = threading.Thread(
                target=self._delay_loop, daemon=True, name="net-delay"
            )
            self._delay_thread.start()

    def _delay_loop(self) -> None:
        while not self.stop.is_set():
            with self._delay_cv:
                while not self._delayed and not self.stop.is_set():
                    self._delay_cv.wait(0.5)
                if not self._delayed:
                    continue
                due, _, pub, payload = self._delayed[0]
                wait = due - time.monotonic()
                if wait > 0:
                    self._delay_cv.wait(wait)
                    continue
                heapq.heappop(self._delayed)
            with self._lock:
                if pub.pub is not None and not self.partitioned.is_set():
                    with contextlib.suppress(Exception):
                        pub.pub.put(payload)

    # -- node-side faults ---------------------------------------------------------------------
    def listen_for_faults(self) -> None:
        self.subscribe(f"{self.keys.prefix}/fault/{self.role}/{self.node_id}", self._on_fault)

    def _on_fault(self, sample: zenoh.Sample) -> None:
        try:
            m = decode(sample.payload.to_bytes(), "fault")
        except BadMessage as e:
            self.rejects.add(e, str(sample.key_expr))
            return
        if not self._fault_checks.acquire(blocking=False):
            self.rejects.add(
                BadMessage("fault_flood", f"{m['fault_id']}: {self.MAX_FAULT_CHECKS} pending")
            )
            return
        # never close the session from inside its own callback: a thread does the work
        threading.Thread(target=self.apply_fault, args=(m,), daemon=True, name="fault").start()

    def apply_fault(self, m: dict[str, Any]) -> None:
        """delay / drop / slow, partition: for `steps` steps in lockstep (the world ends them: a
        message with `end`, or, for a partition, its answer to the node's probes), for
        `duration_s` seconds in realtime (none: to the end).

        Called with one of `_fault_checks` taken (by `_on_fault`); frees it once the world has
        answered whether it started (or, for an end, ended) this fault."""
        kind, dur, fid = m["kind"], m.get("duration_s"), m["fault_id"]
        end = bool(m.get("end"))
        try:
            ok = fault_confirmed(self.session, self.keys, fid, kind, self.node_id, ended=end)
        finally:
            self._fault_checks.release()
        if not ok:
            self.rejects.add(BadMessage("unconfirmed_fault", f"{fid} ({kind})"))
            return
        if end:
            if self.net.running.pop(fid, None) is not None:
                self.log.warning("fault %s: %s ended", fid, kind)
            return
        lockstep = bool(m.get("lockstep"))
        steps = m.get("steps")
        n, unit = (steps, "steps") if lockstep else (dur, "s")
        how_long = None if n is None else f"{n:g} {unit}"
        self.log.warning("fault %s: %s for %s", fid, kind, how_long or "the rest of the run")
        if kind in ("delay", "drop") or (kind == "slow" and self.role == "agent"):
            first = int(m.get("step", 0)) if lockstep else None
            value = m.get("delay_ms", 0.0) / 1000.0 if kind != "drop" else m.get("probability")
            self.net.running[fid] = NetFault(
                fid,
                kind,
                float(value if value is not None else 1.0),
                seed=int(m.get("seed", 0)),
                first=first,
                end=None if first is None or steps is None else first + int(steps),
            )
            if lockstep:
                self._ack_fault(fid)
        elif kind == "partition":
            if lockstep:
                self._ack_fault(fid)  # (before the cut: the world could not hear it after)
                self.partition_until_ended(fid)
            else:
                self.partition(dur if dur is not None else 5.0)
            return
        else:
            self.log.warning("fault kind %r is not applied by nodes", kind)
            return
        if dur is not None and not lockstep:
            self.stop.wait(dur)
            self.net.running.pop(fid, None)
            self.log.warning("fault %s: %s ended", fid, kind)

    def _ack_fault(self, fault_id: str) -> None:
        """Lockstep: tell the world the fault is applied (it holds the fault's step until
        then, so that the fault lands on its step)."""
        body = json.dumps({"id": fault_id, "ok": True}).encode()
        for _ in range(10):
            session = self.session
            if session is None:
                return
            with contextlib.suppress(Exception):
                if list(session.get(self.keys.ctl("fault_ack"), payload=body, timeout=1.0)):
                    return
            if self.stop.wait(0.1):
                return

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
                    try:
                        for kind, spec in self._decls:
                            self._declare(kind, spec)
                    finally:
                        self.partitioned.clear()
                    if self._announced:
                        self.put(self.keys.hello(self.role, self.node_id), self.hello_message())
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
                for kind, spec in self._decls:
                    self._declare(kind, spec)
            finally:
                self.partitioned.clear()
            if self._announced:
                self.put(self.keys.hello(self.role, self.node_id), self.hello_message())
        self.log.warning("partition over: reconnected")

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


def add_connection_args(p: Any) -> None:
    """--connect/--swarm/--user/--password/--zenoh-config, with ISAPF_* environment defaults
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
    p.add_argument("--password", default=env("password"), help="Zenoh password (ISAPF_PASSWORD)")
    p.add_argument(
        "--zenoh-config",
        default=env("zenoh_config"),
        help="a Zenoh JSON5 config file to start from",
    )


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
        force=True,  # the CLI configured a default before the role was known
    )
