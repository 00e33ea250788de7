"""Lockstep faults in steps, the world's side (FAULTS.md "Lockstep and realtime").

The plan says who is out at a step (a kill, stop or partition: no observation, no report,
nobody hears it, its robot holds still) and whose report a `drop` loses (the node draws the
same keyed number): the world does not wait for either, and never decides by the wall clock.
At a fault's end step the world holds that step until the node is back (it answers the
step's observation: restarted and rejoined, reconnected, or continued), for at most the
grace (--join-timeout), and records what the hold cost. The node's liveliness still tells
the world about it, but while the plan has it out its losses and returns are the plan's
events (node_lost at the start, node_recovered once it is back), at fixed steps.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from isapf.faults import HELD, Fault

#: While the world holds a step for a node, it sends the node that step's observation
#: again this often (it may have subscribed again after the first one went out).
REPUBLISH_S = 0.25


@dataclass
class Returning:
    fault: Fault
    since: float  # monotonic time of the end step's start (the hold's start)


class FaultHolds:
    def __init__(self, w: Any) -> None:  # the WorldNode (it drives this: no import up)
        self.w = w
        #: node -> the fault that has it out or returning (its liveliness events are quiet)
        self.quiet: dict[str, str] = {}
        self.returning: dict[str, Returning] = {}

    @property
    def lockstep(self) -> bool:
        return self.w.wopts.mode != "realtime"

    def _role(self, node: str) -> str:
        return "agent" if node in self.w.agents else "anchor"

    # -- starts and ends ----------------------------------------------------------------------
    def starting(self, f: Fault) -> None:
        """Before the executor applies a fault: its node's liveliness is quiet from now on
        (the token of a killed or restarted process goes while the world waits for the ack)."""
        if self.lockstep and f.kind in HELD and f.node is not None:
            self.quiet[f.node] = f.id

    def started(self, f: Fault) -> None:
        """After the executor applied a fault: a node it takes out is lost, at this step."""
        if f.node is None or self.quiet.get(f.node) != f.id:
            return
        if not self.w.faults.was_applied(f.id):
            del self.quiet[f.node]
            return
        self.w.event("node_lost", f.node, role=self._role(f.node), reason=f.kind, fault=f.id)

    def ended(self, f: Fault) -> None:
        """A fault's end step: its node is expected back at this step (the hold)."""
        if self.lockstep and f.node is not None and self.quiet.get(f.node) == f.id:
            self.returning[f.node] = Returning(f, time.monotonic())

    def out(self) -> set[str]:
        """The nodes the plan has out at this step (lockstep)."""
        return self.w.faults.out(self.w.t) if self.lockstep else set()

    def alive_mask(self, mask: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Who transmits at this step: the plan decides for the nodes it has out (silent)
        and for those due back (heard), liveliness for every other node."""
        if not self.lockstep or not self.quiet:
            return mask
        ag, an = mask[0].copy(), mask[1].copy()
        out = self.out()
        for node in self.quiet:
            on = node not in out
            if node in self.w.agents:
                ag[self.w.agents[node].index] = on
            elif node in self.w.anchors:
                an[self.w.anchors[node].index] = on
        return ag, an

    def fresh(self, fresh: np.ndarray) -> np.ndarray:
        """Whose beacon is of the step before: for the nodes the plan has out or due back,
        whether their last report is (not whether their token is there: a restarted
        process's old token may go a moment before its step's observations)."""
        if not self.lockstep or not self.quiet:
            return fresh
        fresh = fresh.copy()
        for node in self.quiet:
            s = self.w.agents.get(node)
            if s is not None:
                t = self.w.t
                fresh[s.index] = t == 0 or (s.report is not None and s.last_step == t - 1)
        return fresh

    def dropped(self) -> set[str]:
        """Agents whose report of this step a drop loses: a missed step, recorded now (the
        world does not wait for it); their robots hold still."""
        if not self.lockstep:
            return set()
        out = set()
        for aid in self.w.agents:
            f = self.w.faults.drop_fault(self.w.t, aid)
            if f is not None:
                out.add(aid)
                self.w.faults.note_dropped(f.id)
                self.w.agents[aid].missed += 1
                self.w.event("missed_step", aid, mode="lockstep", fault=f.id)
        return out

    # -- the hold -----------------------------------------------------------------------------
    def hold_anchors(self, drain: Callable[[float], Any], should_stop: Callable[[], bool]) -> None:
        """Before the step's observations: an anchor due back has beaconed again."""
        for node, r in list(self.returning.items()):
            if node not in self.w.anchors:
                continue
            a = self.w.anchors[node]
            deadline = r.since + self.w.wopts.join_timeout
            settled = self.w.presence.settled
            while not (a.alive and a.beacon_t > r.since and settled("anchor", node)):
                if time.monotonic() > deadline or should_stop():
                    self._not_back(node, r)
                    break
                drain(0.01)
            else:
                self._back(node, r)

    def hold_agents(
        self,
        got: dict[str, dict[str, Any]],
        republish: Callable[[set[str]], None],
        drain: Callable[[float], list[dict[str, Any]]],
        should_stop: Callable[[], bool],
    ) -> None:
        """After the step's other reports: wait for each agent due back to answer this
        step's observation (and to be alive, with no loss of an old token still pending),
        sending it again every REPUBLISH_S."""
        waiting = {a: r for a, r in self.returning.items() if a in self.w.agents}
        t = self.w.t
        last = time.monotonic()
        while waiting:
            now = time.monotonic()
            for aid, r in list(waiting.items()):
                s = self.w.agents[aid]
                if aid in got and s.alive and self.w.presence.settled("agent", aid):
                    del waiting[aid]
                    self._back(aid, r)
                elif now > r.since + self.w.wopts.join_timeout or should_stop():
                    del waiting[aid]
                    self._not_back(aid, r)
            if not waiting:
                break
            again = {a for a in waiting if self.w.agents[a].resend}
            if now - last >= REPUBLISH_S:
                again = set(waiting)
                last = now
            if again:
                for a in again:
                    self.w.agents[a].resend = False
                republish(again)
            for rep in drain(0.02):
                if rep["step"] == t and rep["id"] in waiting and rep["id"] not in got:
                    got[rep["id"]] = rep
                    if "malformed" in rep:
                        self.w.presence.note_malformed(rep["id"], rep["malformed"])

    def _back(self, node: str, r: Returning) -> None:
        del self.returning[node]
        self.quiet.pop(node, None)
        if node in self.w.agents:
            self.w.agents[node].responsive = True
        hold = time.monotonic() - r.since
        self.w.faults.note_hold(r.fault.id, 1, hold, back=True)
        self.w.event(
            "node_recovered", node, role=self._role(node), reason=r.fault.kind, fault=r.fault.id
        )

    def _not_back(self, node: str, r: Returning) -> None:
        del self.returning[node]
        self.quiet.pop(node, None)
        if node in self.w.agents:
            self.w.agents[node].responsive = False  # not waited for until it answers again
        hold = time.monotonic() - r.since
        self.w.faults.note_hold(r.fault.id, 1, hold, back=False)
        self.w.event("node_not_back", node, fault=r.fault.id, waited_s=round(hold, 3))
