"""Fault execution: a fault's start is recorded and handed to its executor (the world's own
radio masks are in the plan already; a node gets a fault command; the launcher acks)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from isapf.faults import Fault, FaultPlan
from world.control import Control
from world.events import EventLog
from world.recovery import RouterWatch


class FaultRunner:
    def __init__(
        self,
        plan: FaultPlan,
        events: EventLog,
        control: Control,
        router: RouterWatch,
        put: Callable[[str, dict[str, Any]], None],
        prefix: str,
        roles: dict[str, str],
        executor: str,
        ack_timeout: float,
        log: logging.Logger,
    ) -> None:
        self.plan = plan
        self.events = events
        self.control = control
        self.router = router
        self._put = put
        self.prefix = prefix
        self.roles = roles  # node id -> "agent" | "anchor"
        self.executor = executor
        self.ack_timeout = ack_timeout
        self.log = log
        self._router_fault: tuple[str, float] | None = None  # a router_restart running

    def start(
        self,
        f: Fault,
        step: int,
        drain: Callable[[float], Any],
        should_stop: Callable[[], bool],
    ) -> None:
        """Record a fault's start and have its executor apply it (world: radio masks, already
        in the plan; node: a fault command on its key; launcher: wait for its ack)."""
        self.events.emit("fault_start", f.node or "", detail=f.to_dict())
        if f.executor == "node":
            role = self.roles.get(f.node or "", "agent")
            msg = {
                "type": "fault",
                "fault_id": f.id,
                "kind": f.kind,
                "step": int(step),
                "duration_s": f.duration,
                "delay_ms": f.delay_ms,
                "probability": f.probability,
                # a drop's keyed draws: the node's own key, never the run's seed
                "seed": self.plan.node_key(f.node or ""),
            }
            if self.plan.lockstep:  # it lasts steps; the world ends it
                msg.update(lockstep=True, steps=f.steps())
            self._put(f"{self.prefix}/fault/{role}/{f.node}", msg)
            # lockstep: the node acknowledges once it applies it (the fault lands on its step)
            if self.plan.lockstep and self._wait_ack(f, drain, should_stop) is None:
                self.plan.not_applied(f.id, "the node did not acknowledge it")
                self.log.warning("fault %s was not acknowledged by %s", f.id, f.node)
        elif f.executor == "launcher":
            if not self.executor:
                self.log.warning(
                    "fault %s (%s) needs a launcher to execute it: not applied", f.id, f.kind
                )
                self.plan.not_applied(f.id, "no executor (start the swarm with isapf run)")
                return
            deadline = time.monotonic() + self.ack_timeout
            ack = self._wait_ack(f, drain, should_stop)
            if ack is None:
                self.plan.not_applied(f.id, "the executor did not acknowledge it")
                self.log.warning("fault %s was not acknowledged by the launcher", f.id)
            elif not ack.get("ok", True):
                self.plan.not_applied(f.id, str(ack.get("error")))
            elif f.kind == "router_restart":
                self._router_fault = (f.id, time.monotonic())
                self._hold_until_router_gone(f.id, deadline, drain, should_stop)

    def _wait_ack(
        self, f: Fault, drain: Callable[[float], Any], should_stop: Callable[[], bool]
    ) -> dict[str, Any] | None:
        """The executor's acknowledgement of a fault (ctl/fault_ack), or None after the ack
        timeout (the world holds the step meanwhile)."""
        deadline = time.monotonic() + self.ack_timeout
        while time.monotonic() < deadline and not should_stop():
            ack = self.control.take_ack(f.id)
            if ack is not None:
                return ack
            drain(0.02)
        return None

    def end(self, f: Fault) -> None:
        """A fault's end (lockstep: its end step): recorded, and a delay or drop told that its
        steps are over (a partitioned node cannot hear it: it asks the world itself)."""
        self.events.emit("fault_end", f.node or "", detail={"id": f.id, "kind": f.kind})
        if f.executor == "node" and self.plan.lockstep and f.kind != "partition":
            role = self.roles.get(f.node or "", "agent")
            msg = {"type": "fault", "fault_id": f.id, "kind": f.kind, "end": True}
            try:
                self._put(f"{self.prefix}/fault/{role}/{f.node}", msg)
            except Exception as e:  # the end is also in its steps: never fatal
                self.log.warning("fault %s: end not sent: %s", f.id, e)

    def end_router_fault(self, step: int) -> None:
        """Lockstep: a router_restart is over when the world has the router back (it held
        the step meanwhile): its end, at that step, with the hold's wall time."""
        if self._router_fault is None or self.router.down or not self.plan.lockstep:
            return
        fid, t0 = self._router_fault
        self._router_fault = None
        if self.plan.end_now(fid, step):
            self.plan.note_hold(fid, 1, time.monotonic() - t0, back=True)
            self.events.emit("fault_end", "", detail={"id": fid, "kind": "router_restart"})

    def _hold_until_router_gone(
        self,
        fid: str,
        deadline: float,
        drain: Callable[[float], Any],
        should_stop: Callable[[], bool],
    ) -> None:
        """A router_restart is acknowledged before the kill (the world could not hear it
        after): hold the step until the router is gone, so that the outage lands on its step
        and no step traffic is in flight when it dies (what the recorder lost of a step the
        world had finished would never be sent again)."""
        while time.monotonic() < deadline and not should_stop():
            if not self.router.ok():
                return
            drain(0.005)
        self.log.warning("fault %s: the router did not go away after the ack", fid)
