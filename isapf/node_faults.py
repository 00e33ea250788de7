"""Node-side faults: whether the world confirms a fault command, the delay/drop/slow windows a
node applies to what it sends, and the shell's code that applies them (a mixin of
isapf.zsession.NodeShell, whose __init__ sets the attributes)."""

from __future__ import annotations

import contextlib
import heapq
import json
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import zenoh

from isapf import keyed
from isapf.node_io import Pub
from isapf.protocol import BadMessage, Keys, Rejects, decode

log = logging.getLogger("isapf.zenoh")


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
class NetFault:
    """One running delay or drop of this node. Lockstep: it acts on the messages of its steps
    [first, end) (a report's step), and on unstepped ones (beacons) until the world ends it;
    realtime: until its wall-clock duration is over."""

    id: str
    kind: str
    value: float  # drop: probability; delay: seconds
    seed: int = 0  # the node's own key (isapf/keyed.py), never the run's seed
    first: int | None = None
    end: int | None = None

    def covers(self, step: int | None, message: int) -> bool:
        if self.first is None or step is None or message != 0:
            return True
        return step >= self.first and (self.end is None or step < self.end)


@dataclass
class NetFaults:
    """Network faults a node applies to its own outgoing traffic (fault kinds delay, drop).
    A drop's draw is keyed by (the node's key, step, node, message) (keyed.drop): the world,
    which knows the plan and derives the same key from the seed, draws the same number and
    does not wait for a report that is dropped."""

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
            and keyed.drop(f.seed, f.value, step, node, message)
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


class NodeFaults:
    """The node shell's network and compute faults (delay, drop, slow) and fault commands."""

    role: str
    node_id: str
    keys: Keys
    session: zenoh.Session | None
    stop: threading.Event
    net: NetFaults
    partitioned: threading.Event
    rejects: Rejects
    log: logging.Logger
    MAX_FAULT_CHECKS: int
    _lock: Any
    _fault_checks: threading.BoundedSemaphore
    _delayed: list[tuple[float, int, Pub, bytes]]
    _delay_cv: threading.Condition
    _delay_seq: int
    _delay_thread: threading.Thread | None

    def partition_until_ended(self, fault_id: str) -> None:
        """Lockstep partition (isapf.zsession.NodeShell)."""
        raise NotImplementedError

    def partition(self, duration_s: float) -> None:
        """Realtime partition (isapf.zsession.NodeShell)."""
        raise NotImplementedError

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
                key = self.keys.fault_ack(self.node_id)
                if list(session.get(key, payload=body, timeout=1.0)):
                    return
            if self.stop.wait(0.1):
                return
