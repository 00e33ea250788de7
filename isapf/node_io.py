"""A node's Zenoh inputs and outputs: the inbox its callbacks feed, and the publisher that
outlives a partition and sends through the node's network faults."""

from __future__ import annotations

import contextlib
import queue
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
