"""A node's Zenoh inputs and outputs: the inbox its callbacks feed, and the publisher that
outlives a partition and sends through the node's network faults."""

from __future__ import annotations

import contextlib
import queue
import threading
from dataclasses import dataclass, field
from typing import Protocol

import zenoh


class Sender(Protocol):
    """What a Pub sends through (the node shell, with its network faults)."""

    def send(self, pub: Pub, payload: bytes, step: int | None = None, message: int = 0) -> None:
        """Send `payload` on `pub`."""


@dataclass
class Inbox:
    """A thread-safe queue of (key, payload) that Zenoh callbacks feed."""

    q: queue.SimpleQueue[tuple[str, bytes]] = field(default_factory=queue.SimpleQueue)

    def callback(self, sample: zenoh.Sample) -> None:
        self.q.put((str(sample.key_expr), sample.payload.to_bytes()))

    def wake(self) -> None:
        """Make a waiting `get` return (None) now: a signal handler calls it after setting
        the node's stop. CPython 3.11's SimpleQueue.get(timeout) blocks for ever when a
        signal handler outlasts its deadline (tests/test_node_stop.py), so the timeout alone
        does not bring a stopping main loop round; `put` is safe in a signal handler."""
        self.q.put(_WAKE)

    def get(self, timeout: float | None) -> tuple[str, bytes] | None:
        try:
            item = (
                self.q.get(timeout=timeout)
                if timeout is None or timeout > 0
                else (self.q.get_nowait())
            )
        except queue.Empty:
            return None
        return None if item is _WAKE else item


#: What `Inbox.wake` puts (compared by identity: no message is this object).
_WAKE: tuple[str, bytes] = ("", b"")


class _Woken(Exception):
    """Raised by `Channel.wake` (from the signal handler) into a `recv` waiting in Zenoh."""


class Channel:
    """A subscription that the node's main thread reads itself: Zenoh's network thread
    puts each sample in a ring (the newest `size` kept), and `recv` takes it there. A
    callback would run on a thread of its own and hand the sample on through a queue: one
    thread switch and one GIL hand-over more per message, in every agent at every step
    (BENCHMARKS.md, field-100). A ring, not a FIFO: a full FIFO would hold up Zenoh's
    network thread, and the oldest samples are stale ones anyway.

    Declared through the node shell like a `Pub` (again on the new session after a
    partition). Zenoh's `recv` runs the node's signal handlers while it waits; `wake`,
    called from the handler, ends the wait."""

    def __init__(self, key: str, size: int = 256) -> None:
        self.key, self.size = key, size
        self.sub: zenoh.Subscriber[zenoh.Handler[zenoh.Sample]] | None = None
        self._waiting = False

    def declare(self, session: zenoh.Session) -> None:
        self.sub = session.declare_subscriber(self.key, zenoh.handlers.RingChannel(self.size))

    def undeclare(self) -> None:
        sub, self.sub = self.sub, None
        if sub is not None:  # (refused while the main thread waits in it: the session's
            with contextlib.suppress(Exception):  # close then ends that wait)
                sub.undeclare()

    def recv(self, stop: threading.Event) -> zenoh.Sample | None:
        """The next sample, waiting for it; None once `stop` is set, or while there is no
        session (partitioned) or it is closing (after a short wait: the caller loops)."""
        sub = self.sub
        if sub is None:
            stop.wait(0.05)
            return None
        try:
            self._waiting = True
            if stop.is_set():  # (set before the wait began: `wake` did not see it)
                return None
            return sub.recv()
        except _Woken:
            return None
        except zenoh.ZError:  # its session was closed (a partition, the end)
            stop.wait(0.05)
            return None
        finally:
            self._waiting = False

    def try_recv(self) -> zenoh.Sample | None:
        """A sample already received, or None (no wait)."""
        sub = self.sub
        if sub is None:
            return None
        try:
            return sub.try_recv()
        except zenoh.ZError:
            return None

    def wake(self) -> None:
        """End a `recv` waiting now (the signal handler runs on the main thread, inside
        Zenoh's wait: the exception ends it). Registered last: it may raise."""
        if self._waiting:
            raise _Woken


class Pub:
    """A publisher that survives the node's session being closed and reopened (partition
    faults), and applies the node's own network faults (drop, delay) to what it sends."""

    def __init__(self, shell: Sender, key: str) -> None:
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
