"""A node stops when told, even when the signal comes in the middle of its inbox wait.

CPython 3.11's `SimpleQueue.get(timeout)` blocks for ever when a signal handler runs past
the wait's deadline (it computes a negative remaining time, which means "no timeout"): on a
loaded machine an agent told to stop then hung in its main loop until the launcher killed it
(one run in three at field-100). The node's signal handler wakes the inbox.
"""

from __future__ import annotations

import subprocess
import sys

LOOP = """
import faulthandler, os, signal, threading, time
from isapf.node_io import Inbox
from isapf.zsession import NodeShell

class Node(NodeShell):
    role = "agent"

n = Node("agent1", "s", ["tcp/127.0.0.1:9"])
inbox = Inbox()
if {wake}:
    n.wake_on_stop(inbox.wake)  # as the agent and the world do
n.install_signals()
handler = signal.getsignal(signal.SIGTERM)

def slow(signum, frame):
    time.sleep(0.3)  # the handler outlasts the wait's 0.2 s, as on a loaded machine
    handler(signum, frame)

signal.signal(signal.SIGTERM, slow)
threading.Timer(0.1, os.kill, (os.getpid(), signal.SIGTERM)).start()
t0 = time.monotonic()
while not n.stop.is_set():  # the agent's main loop
    inbox.get(0.2)
faulthandler.cancel_dump_traceback_later()
print(round(time.monotonic() - t0, 2))
"""


def _run(wake: bool) -> subprocess.CompletedProcess[str] | None:
    try:
        return subprocess.run(
            [sys.executable, "-c", LOOP.format(wake=wake)],
            capture_output=True,
            text=True,
            timeout=4,
        )
    except subprocess.TimeoutExpired:
        return None


def test_a_signal_during_the_inbox_wait_stops_the_main_loop() -> None:
    r = _run(wake=True)
    assert r is not None, "the main loop did not see its stop"
    assert r.returncode == 0, r.stderr
    assert float(r.stdout) < 1.5


def test_without_the_wake_the_wait_outlives_its_timeout() -> None:
    """The interpreter's behaviour the wake is for (if a later Python fixes it, this fails
    and the note in `Inbox.wake` can go)."""
    r = _run(wake=False)
    assert r is None or float(r.stdout) > 1.5
