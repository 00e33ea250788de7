"""Who is there: hellos, liveliness tokens (with a debounce that tells a node's loss from the
router's), the join barrier's list of the missing, and what each node says it dropped."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from isapf.protocol import BadMessage, Rejects, sum_counts
from isapf.scenario import Scenario
from world.events import EventLog
from world.state import AgentSlot, AnchorSlot

#: A token's loss is held this long before it counts: when the router goes, every token
#: vanishes at once, before the session itself notices the router is gone.
LOSS_DEBOUNCE_S = 0.25

#: Incarnations (processes) of one node whose counts are kept; more are not counted.
MAX_INCARNATIONS = 64


class Presence:
    def __init__(self, scen: Scenario, node_id: str, events: EventLog, rejects: Rejects) -> None:
        self.node_id = node_id
        self.events = events
        self.rejects = rejects
        self.agents = {a.id: AgentSlot(a.id, i) for i, a in enumerate(scen.agents)}
        self.anchors = {a.id: AnchorSlot(a.id, i) for i, a in enumerate(scen.anchors)}
        self.others: dict[tuple[str, str], dict[str, Any]] = {}  # hellos of other roles
        self.hosts: dict[tuple[str, str], str | None] = {}
        #: what each agent and anchor says it dropped: id -> incarnation -> kind -> count
        self.node_malformed: dict[str, dict[int, dict[str, int]]] = {}
        self._pending_loss: dict[tuple[str, str], float] = {}
        #: the mission runs (losses and recoveries are events then, not before or after)
        self.running = False
        #: nodes a lockstep fault has out or due back: their losses and returns are the
        #: plan's events (world.fault_holds), not liveliness's
        self.quiet: dict[str, str] = {}

    def slots(self) -> list[AgentSlot | AnchorSlot]:
        return [*self.agents.values(), *self.anchors.values()]

    def slot(self, role: str, nid: str) -> AgentSlot | AnchorSlot | None:
        if role == "agent":
            return self.agents.get(nid)
        if role == "anchor":
            return self.anchors.get(nid)
        return None

    def alive_mask(self) -> tuple[np.ndarray, np.ndarray]:
        ag = np.array([s.alive for s in self.agents.values()], dtype=bool)
        an = np.array([a.alive for a in self.anchors.values()], dtype=bool)
        return ag, an

    def all_done(self) -> bool:
        return all(s.report is not None and s.report["done"] for s in self.agents.values())

    def missing(self) -> list[str]:
        """Who the barrier still waits for."""
        miss = [f"agent {a.id}" for a in self.agents.values() if not (a.joined and a.alive)]
        miss += [f"anchor {a.id}" for a in self.anchors.values() if a.pos is None or not a.alive]
        return miss

    # -- hellos -------------------------------------------------------------------------------
    def on_hello(self, m: dict[str, Any], log: Any, role: str, nid: str, key: str = "") -> None:
        """A hello on `hello/<role>/<id>`: role and id are the key's (a payload naming
        another is refused: `wrong_sender`). A node's first hello joins it; a hello of
        another process (incarnation) is a restart only if the world saw the node's token go
        since its last hello (else `forged_hello`), and never one of an earlier process
        (`replayed`); a hello of the current process must say what its first said."""
        if m["role"] != role or m["id"] != nid:
            self.rejects.add(
                BadMessage("wrong_sender", f"hello of {m['role']} {m['id']!r} on {key}"), key
            )
            return
        if role == "world":
            if nid == self.node_id and m["pid"] == os.getpid():
                return  # our own hello
            if len(self.others) < MAX_INCARNATIONS or (role, nid) in self.others:
                self.others[(role, nid)] = {
                    "role": role,
                    "id": nid,
                    "pid": m["pid"],
                    "host": m.get("host"),
                }
            return
        s = self.slot(role, nid)
        if s is None:
            self.rejects.add(BadMessage("unknown_sender", f"{role} {nid!r} not in the scenario"))
            return
        inc = m.get("incarnation")
        if s.joined and inc == s.incarnation:
            if (m["pid"], m.get("host"), m.get("version")) != (s.pid, s.host, s.version):
                self.rejects.add(BadMessage("forged_hello", f"{nid}: pid {m['pid']}"), key)
            return  # the same process again (e.g. back from a partition)
        if s.joined:
            if inc in s.seen:
                self.rejects.add(BadMessage("replayed", f"hello of {nid}'s process {inc}"), key)
                return
            if not s.lost_since_hello:
                # a second process claiming a live node's id: not a restart
                self.rejects.add(BadMessage("forged_hello", f"{nid} pid {m['pid']}"), key)
                return
            if isinstance(s, AgentSlot):
                # a new process: its liveliness token reports the recovery (node_recovered)
                self.events.counts["restarts"] += 1
                s.resend = True  # if the world waits for it, it needs this step's obs
            log.info("%s %s restarted (pid %s)", role, nid, m["pid"])
        s.pid, s.incarnation, s.joined = m["pid"], inc, True
        s.host, s.version = m.get("host"), m.get("version")
        if len(s.seen) < MAX_INCARNATIONS:
            s.seen.append(inc)
        self.hosts[(role, nid)] = m.get("host")
        s.lost_since_hello = False
        if isinstance(s, AgentSlot):
            s.responsive = True

    def on_beacon(self, aid: str, m: dict[str, Any], key: str) -> None:
        """An anchor's beacon (on its own key): its position, fixed once heard."""
        a = self.anchors.get(aid)
        if a is None:
            self.rejects.add(BadMessage("unknown_sender", f"beacon on {key}"), key)
            return
        if m["id"] != a.id:
            self.rejects.add(BadMessage("wrong_sender", f"beacon of {m['id']!r} on {key}"), key)
            return
        pos = (m["pos"][0], m["pos"][1])
        if a.pos is not None and pos != a.pos:
            self.rejects.add(
                BadMessage("inconsistent_beacon", f"anchor {a.id} moved to {pos}"), key
            )
            return
        a.seq = max(a.seq, m["seq"])
        a.pos = pos
        a.beacon_t = time.monotonic()
        if "malformed" in m:
            self.note_malformed(a.id, m["malformed"])

    # -- liveliness ---------------------------------------------------------------------------
    def settled(self, role: str, nid: str) -> bool:
        """No token loss of this node waits for its debounce (a restart's old token)."""
        return (role, nid) not in self._pending_loss

    def on_liveliness(self, key: str, alive: bool) -> None:
        parts = key.split("/")
        if len(parts) < 2:
            return
        role, nid = parts[-2], parts[-1]
        slot = self.slot(role, nid)
        if slot is None:
            return
        if not alive:
            self._pending_loss.setdefault((role, nid), time.monotonic())
            slot.lost_since_hello = True  # a new incarnation may say hello (a restart)
            return
        if self._pending_loss.pop((role, nid), None) is not None and slot.alive:
            return  # a flap shorter than the debounce
        if slot.lost_by_router:
            slot.lost_by_router = False
            slot.alive = True
            if isinstance(slot, AgentSlot):
                slot.responsive = True
            self.events.counts["reconnects"] += 1
            return
        was = slot.alive
        slot.alive = True
        if self.running and not was and nid not in self.quiet:
            if isinstance(slot, AgentSlot):
                slot.responsive = True  # wait for it again (e.g. a process that was stopped)
            self.events.emit("node_recovered", nid, role=role)

    def resolve_losses(
        self, router_ok: Callable[[], bool], router_lost: Callable[[], None]
    ) -> None:
        """Decide the token losses older than the debounce: the router, or the nodes."""
        if not self._pending_loss:
            return
        now = time.monotonic()
        due = [k for k, t0 in self._pending_loss.items() if now - t0 >= LOSS_DEBOUNCE_S]
        if not due:
            return
        live = sum(x.alive for x in self.slots())
        router_gone = not router_ok() or (
            len(self._pending_loss) >= 3 and len(self._pending_loss) >= 0.75 * max(live, 1)
        )
        for k in due:
            del self._pending_loss[k]
            slot = self.slot(*k)
            if slot is None or not slot.alive:
                continue
            slot.alive = False
            slot.lost_since_hello = True
            if router_gone:
                slot.lost_by_router = True
                if self.running:  # not the swarm being stopped after the mission
                    router_lost()
            elif self.running and slot.id not in self.quiet:
                self.events.emit("node_lost", slot.id, role=k[0])

    # -- what the nodes dropped ---------------------------------------------------------------
    def note_malformed(self, nid: str, field: dict[str, Any]) -> None:
        """A node's own counts (cumulative in its process): the highest seen per kind, kept
        per incarnation so that a restarted process, counting from zero, adds to them."""
        incs = self.node_malformed.setdefault(nid, {})
        inc = field["incarnation"]
        if inc not in incs and len(incs) >= MAX_INCARNATIONS:
            return
        cur = incs.setdefault(inc, {})
        for kind, n in field["counts"].items():
            if n > cur.get(kind, 0):
                cur[kind] = n

    def malformed_by_node(self) -> dict[str, dict[str, int]]:
        """Dropped messages per node and kind: the world's own, then each anchor's and agent's
        (summed over its processes); a node that dropped nothing has an empty map."""
        out = {self.node_id: dict(self.rejects.counts)}
        for nid in [*self.anchors, *self.agents]:
            out[nid] = dict(sum_counts(self.node_malformed.get(nid, {}).values()))
        return out
