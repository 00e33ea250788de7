"""The world process: owns the ground truth, emulates the radio, paces the mission.

A thin Zenoh shell around `world.brain`: it waits for every agent and anchor of the scenario
(a barrier that names who is missing), then for each step publishes one observation per agent
and the ground truth, collects the agents' reports (lockstep: all of them, or a deadline;
realtime: whatever arrived by the tick), applies the transition and goes on. Control
(`isapf ctl`) is served by queryables; presence comes from liveliness tokens.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from isapf.engine import truth_digest
from isapf.faults import FaultPlan
from isapf.params import Options
from isapf.protocol import BadMessage, decode, encode, sum_counts
from isapf.scenario import Scenario
from isapf.zsession import Inbox, NodeShell
from world import brain
from world.fault_holds import FaultHolds


@dataclass
class AgentSlot:
    id: str
    index: int
    joined: bool = False
    alive: bool = False
    pid: int | None = None
    incarnation: int | None = None
    last_step: int = -1  # last step it reported
    report: dict[str, Any] | None = None  # its last valid report
    responsive: bool = True
    missed: int = 0
    lost_since_hello: bool = False
    lost_by_router: bool = False
    resend: bool = False  # a new process that missed this step's observation


@dataclass
class AnchorSlot:
    id: str
    index: int
    pos: tuple[float, float] | None = None
    seq: int = -1
    alive: bool = False
    pid: int | None = None
    lost_by_router: bool = False
    beacon_t: float = 0.0  # monotonic time of its last beacon


@dataclass
class WorldOptions:
    mode: str = "lockstep"
    rate: float = 10.0
    step_timeout: float = 2.0
    join_timeout: float = 30.0
    start_paused: bool = False
    max_steps: int | None = None
    #: who executes process/router faults: "launcher" (isapf run) or "" (nobody: they are
    #: recorded as not applied)
    fault_executor: str = ""
    fault_ack_timeout: float = 5.0


@dataclass
class Record:
    """What the world keeps of the mission for its result (the summary's source)."""

    truth: list[np.ndarray] = field(default_factory=list)
    crb: list[float] = field(default_factory=list)
    beacon_pos: list[np.ndarray] = field(default_factory=list)
    beacon_var: list[np.ndarray] = field(default_factory=list)


@dataclass
class _ObsLists:
    """One step's observations and beacons as Python lists, built once for all the agents'
    messages (indexing numpy arrays element by element was most of the world's time at 32
    agents). tolist() gives the same floats that float() of each element gives."""

    anchor_ids: list[str]
    agent_ids: list[str]
    a_heard: list[list[bool]]
    a_rss: list[list[float]]
    a_pos: list[list[float]]
    n_heard: list[list[bool]]
    n_rss: list[list[float]]
    g_pos: list[list[float]]
    g_var: list[float]
    g_info: list[list[float]]
    true_pos: list[list[float]] | None

    @classmethod
    def of(cls, obs: Any, beacons: brain.Beacons, scen: Scenario) -> _ObsLists:
        return cls(
            anchor_ids=[a.id for a in scen.anchors],
            agent_ids=[g.id for g in scen.agents],
            a_heard=obs.a_heard[0].tolist(),
            a_rss=obs.a_rss[0].tolist(),
            a_pos=beacons.anchor_pos[0].tolist(),
            n_heard=obs.n_heard[0].tolist(),
            n_rss=obs.n_rss[0].tolist(),
            g_pos=beacons.agent_pos[0].tolist(),
            g_var=beacons.agent_var[0].tolist(),
            g_info=beacons.agent_info[0].tolist(),
            true_pos=None if obs.true_pos is None else obs.true_pos[0].tolist(),
        )


class WorldNode(NodeShell):
    role = "world"

    def __init__(
        self,
        scen: Scenario,
        opts: Options,
        *,
        seed: int,
        z_is: float,
        wopts: WorldOptions,
        faults: FaultPlan | None = None,
        swarm: str,
        connect: list[str],
        **kw: Any,
    ) -> None:
        super().__init__("world", swarm, connect, **kw)
        self.scen = scen
        self.opts = opts
        self.seed = int(seed)
        self.z_is = float(z_is)
        self.wopts = wopts
        self.max_steps = wopts.max_steps if wopts.max_steps is not None else scen.params.max_steps
        self.faults = faults or FaultPlan.empty(scen)
        self.faults.seed = int(seed)
        self.faults.set_realtime(wopts.mode == "realtime")
        self.inbox = Inbox()
        #: what each agent and anchor says it dropped: id -> incarnation -> kind -> count
        self.node_malformed: dict[str, dict[int, dict[str, int]]] = {}
        self.events: list[dict[str, Any]] = []
        self.event_counts: Counter[str] = Counter()
        self.agents = {a.id: AgentSlot(a.id, i) for i, a in enumerate(scen.agents)}
        self.anchors = {a.id: AnchorSlot(a.id, i) for i, a in enumerate(scen.anchors)}
        self.others: dict[tuple[str, str], dict[str, Any]] = {}  # hellos of other roles
        self._hosts: dict[tuple[str, str], str | None] = {}
        self.t = 0
        self.state = "waiting"
        self.paused = threading.Event()
        self.stop_requested = threading.Event()
        self._state_lock = threading.Lock()
        self._commands: list[tuple[str, dict[str, Any]]] = []
        self._acks: dict[str, dict[str, Any]] = {}
        self.router_down = False
        self._router_t0 = 0.0
        self._unsent: list[dict[str, Any]] = []  # events emitted while the router was away
        self._flush_at: float | None = None  # when to publish them (observers reconnected)
        self._none_alive_since: float | None = None
        self._pending_loss: dict[tuple[str, str], float] = {}
        self._agent_role = {a.id: "agent" for a in scen.agents}
        self._agent_role.update({a.id: "anchor" for a in scen.anchors})
        self.run_id = f"{swarm}-{os.getpid()}-{int(time.time())}"
        self.record = Record()
        self.wcfg = brain.WorldConfig.for_scenario(
            scen, np.array([self.seed], dtype=np.uint64), opts
        )
        self._waypoints = {a.id: [list(w) for w in a.waypoints] for a in scen.agents}
        self._last_crb: float | None = None
        self._t0 = time.monotonic()
        self._loop_t0: float | None = None
        self.result: dict[str, Any] | None = None
        self.holds = FaultHolds(self)
        self.presence = self  # (the split's name for the presence bookkeeping)
        self._router_fault: tuple[str, float] | None = None

    # -- events -------------------------------------------------------------------------------
    def event(
        self, kind: str, node: str = "", detail: dict[str, Any] | None = None, **kw: Any
    ) -> None:
        """Record an event at the current step (and publish it); `detail` and `kw` merge."""
        detail = {**(detail or {}), **kw}
        ev = {
            "type": "event",
            "step": int(self.t),
            "kind": kind,
            "node": node,
            "detail": detail,
            "t": time.time(),
        }
        self.events.append(ev)
        self.event_counts[kind] += 1
        level = 20 if kind not in ("node_lost", "missed_step", "barrier_timeout") else 30
        self.log.log(level, "event %s %s %s", kind, node, detail or "")
        if self.router_down or kind == "router_lost" or self._flush_at is not None:
            self._unsent.append(ev)  # nobody would hear it: published when the router is back
        elif self.session is not None:
            with contextlib.suppress(Exception):
                self.put(self.keys.event, ev)

    # -- zenoh wiring ---------------------------------------------------------------------------
    def _wire(self) -> None:
        assert self.session is not None
        k = self.keys
        self.subscribe(f"{k.prefix}/hello/**", self.inbox.callback)
        self.subscribe(f"{k.prefix}/anchor/*/beacon", self.inbox.callback)
        self.subscribe(f"{k.prefix}/agent/*/report", self.inbox.callback)

        def on_alive(sample: zenoh.Sample) -> None:
            kind = "alive+" if sample.kind == zenoh.SampleKind.PUT else "alive-"
            self.inbox.q.put((kind, str(sample.key_expr).encode()))  # type: ignore[arg-type]

        self.alive_subscriber(f"{k.prefix}/alive/**", on_alive)
        self.queryable(f"{k.prefix}/world/config", self._on_config)
        self.queryable(f"{k.prefix}/ctl/*", self._on_ctl)
        self.obs_pub = {a: self.publisher(k.obs(a)) for a in self.agents}
        self.truth_pub = self.publisher(k.truth)

    def config_message(self, agent_id: str | None = None) -> dict[str, Any]:
        """What a node needs to run: scenario, options, seed, z_is, and (on a restart) the
        agent's last reported state, so that it recovers its estimate and mission progress."""
        msg: dict[str, Any] = {
            "type": "config",
            "run": self.run_id,
            "scenario": self.scen.to_dict(),
            "options": self.opts.to_dict(),
            "seed": self.seed,
            "z_is": self.z_is,
            "mode": self.wopts.mode,
            "step": int(self.t),
        }
        if agent_id in self.agents:
            slot = self.agents[agent_id]
            msg["waypoints"] = self._waypoints[agent_id]
            if slot.report is not None:
                msg["resume"] = slot.report
        return msg

    def _on_config(self, query: zenoh.Query) -> None:
        try:
            params = query.selector.parameters
            agent_id = params.get("id") if params is not None else None
            with self._state_lock:
                payload = encode(self.config_message(agent_id))
            query.reply(query.key_expr, payload)
        except Exception as e:  # a bad query must never take the world down
            self.log.warning("config query failed: %s", e)

    def _on_ctl(self, query: zenoh.Query) -> None:
        verb = str(query.key_expr).rsplit("/", 1)[-1]
        try:
            body: dict[str, Any] = {}
            if query.payload is not None:
                raw = query.payload.to_bytes()
                if raw:
                    body = json.loads(raw.decode())
                    if not isinstance(body, dict):
                        raise ValueError("body must be a JSON object")
            reply = self.control(verb, body)
            query.reply(query.key_expr, json.dumps(reply).encode())
        except Exception as e:
            with contextlib.suppress(Exception):
                query.reply_err(json.dumps({"ok": False, "error": str(e)}).encode())

    def control(self, verb: str, body: dict[str, Any]) -> dict[str, Any]:
        """Handle one control command (called from Zenoh's thread; keeps to flags and a queue)."""
        if verb == "status":
            return {"ok": True, **self.status()}
        if verb == "pause":
            self.paused.set()
            self._enqueue("paused", {})
            return {"ok": True, "state": "paused"}
        if verb == "resume":
            self.paused.clear()
            self._enqueue("resumed", {})
            return {"ok": True, "state": "running"}
        if verb == "stop":
            self.stop_requested.set()
            self.paused.clear()
            return {"ok": True, "state": "stopping"}
        if verb == "waypoints":
            agent = body.get("agent")
            wps = body.get("waypoints")
            if agent not in self.agents:
                raise ValueError(f"agent: unknown id {agent!r} (known: {', '.join(self.agents)})")
            if not isinstance(wps, list) or not wps:
                raise ValueError("waypoints: expected a non-empty list of [x, y]")
            pts = []
            for i, w in enumerate(wps):
                if (
                    not isinstance(w, list)
                    or len(w) != 2
                    or not all(isinstance(c, int | float) and np.isfinite(c) for c in w)
                ):
                    raise ValueError(f"waypoints[{i}]: expected [x, y] finite numbers")
                pts.append([float(w[0]), float(w[1])])
            if self.wopts.mode != "realtime":
                raise ValueError(
                    "waypoints: new waypoints are accepted in realtime runs only "
                    "(a lockstep run stays reproducible)"
                )
            self._enqueue("waypoints", {"agent": agent, "waypoints": pts})
            return {"ok": True, "agent": agent, "waypoints": pts}
        if verb == "fault":
            spec = self.faults.validate_runtime(body, mode=self.wopts.mode, now_step=self.t)
            self._enqueue("fault", spec)
            return {"ok": True, "fault": spec}
        if verb == "fault_check":
            # executors ask before they apply a fault command (a put can be forged)
            fid = body.get("id")
            f = next((g for g in self.faults.faults if g.id == fid), None)
            started = f is not None and self.faults.is_started(f.id)
            ended = f is not None and self.faults.is_ended(f.id)
            fd = f.to_dict() if f else None
            return {"ok": True, "started": started, "ended": ended, "fault": fd}
        if verb == "fault_ack":
            fid = body.get("id")
            if not isinstance(fid, str):
                raise ValueError("id: expected the fault id")
            with self._state_lock:
                self._acks[fid] = body
            return {"ok": True}
        if verb == "start":
            self._enqueue("start", {})
            return {"ok": True}
        raise ValueError(
            f"unknown control verb {verb!r} (status, pause, resume, stop, waypoints, fault)"
        )

    def _enqueue(self, kind: str, body: dict[str, Any]) -> None:
        with self._state_lock:
            self._commands.append((kind, body))

    def _take_commands(self) -> list[tuple[str, dict[str, Any]]]:
        with self._state_lock:
            cmds, self._commands = self._commands, []
        return cmds

    # -- message handling ---------------------------------------------------------------------
    def _handle(self, key: str, payload: bytes) -> dict[str, Any] | None:
        """Dispatch one inbox item; returns a valid report (for the step loop) or None."""
        if key in ("alive+", "alive-"):
            self._on_liveliness(payload.decode(), key == "alive+")
            return None
        try:
            m = decode(payload)
        except BadMessage as e:
            self.rejects.add(e, key)
            return None
        parts = key.split("/")
        t = m["type"]
        if t == "hello":
            self._on_hello(m)
        elif t == "beacon" and len(parts) >= 4 and parts[-1] == "beacon":
            a = self.anchors.get(parts[-2])
            if a is None or m["id"] != a.id:
                self.rejects.add(BadMessage("unknown_sender", f"beacon from {m['id']!r}"), key)
                return None
            pos = (m["pos"][0], m["pos"][1])
            if a.pos is not None and pos != a.pos:
                self.rejects.add(
                    BadMessage("inconsistent_beacon", f"anchor {a.id} moved to {pos}"), key
                )
                return None
            a.seq = max(a.seq, m["seq"])
            a.pos = pos
            a.beacon_t = time.monotonic()
            if "malformed" in m:
                self._note_malformed(a.id, m["malformed"])
        elif t == "report" and len(parts) >= 4 and parts[-1] == "report":
            slot = self.agents.get(parts[-2])
            if slot is None or m["id"] != slot.id:
                self.rejects.add(BadMessage("unknown_sender", f"report from {m['id']!r}"), key)
                return None
            if m.get("run") != self.run_id:  # agents always send it: a report without is forged
                self.rejects.add(BadMessage("wrong_run", f"run={m.get('run')!r}"), key)
                return None
            return m
        else:
            self.rejects.add(BadMessage("unexpected_type", f"{t} on {key}"), key)
        return None

    #: Incarnations (processes) of one node whose counts are kept; more are not counted.
    MAX_INCARNATIONS = 64

    def note_malformed(self, nid: str, field: dict[str, Any]) -> None:
        self._note_malformed(nid, field)

    def _note_malformed(self, nid: str, field: dict[str, Any]) -> None:
        """A node's own counts (cumulative in its process): the highest seen per kind, kept
        per incarnation so that a restarted process, counting from zero, adds to them."""
        incs = self.node_malformed.setdefault(nid, {})
        inc = field["incarnation"]
        if inc not in incs and len(incs) >= self.MAX_INCARNATIONS:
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

    def _on_hello(self, m: dict[str, Any]) -> None:
        role, nid = m["role"], m["id"]
        if role == "agent" and nid in self.agents:
            s = self.agents[nid]
            if s.joined and s.incarnation != m.get("incarnation"):
                if not s.lost_since_hello:
                    # a second process claiming a live agent's id: not a restart
                    self.rejects.add(BadMessage("forged_hello", f"{nid} pid {m['pid']}"))
                    return
                # a new process: its liveliness token reports the recovery (node_recovered)
                self.event_counts["restarts"] += 1
                s.resend = True  # if the world waits for it, it needs this step's obs
                self.log.info("agent %s restarted (pid %s)", nid, m["pid"])
            s.pid, s.incarnation, s.joined = m["pid"], m.get("incarnation"), True
            self._hosts[("agent", nid)] = m.get("host")
            s.lost_since_hello = False
            s.responsive = True
        elif role == "anchor" and nid in self.anchors:
            self.anchors[nid].pid = m["pid"]
            self._hosts[("anchor", nid)] = m.get("host")
        elif role == "world" and nid == self.node_id and m["pid"] == os.getpid():
            return  # our own hello
        elif role in ("agent", "anchor"):
            self.rejects.add(BadMessage("unknown_sender", f"{role} {nid!r} not in the scenario"))
        else:
            self.others[(role, nid)] = {
                "role": role,
                "id": nid,
                "pid": m["pid"],
                "host": m.get("host"),
            }

    #: After a router outage, what observers must see is sent again this much later: the
    #: clients' reconnect retry period (zsession.client_config, at most 1 s) and a margin.
    RECONNECT_GRACE_S = 1.2

    #: A token's loss is held this long before it counts: when the router goes, every token
    #: vanishes at once, before the session itself notices the router is gone.
    LOSS_DEBOUNCE_S = 0.25

    def _slot(self, role: str, nid: str) -> AgentSlot | AnchorSlot | None:
        if role == "agent":
            return self.agents.get(nid)
        if role == "anchor":
            return self.anchors.get(nid)
        return None

    def _on_liveliness(self, key: str, alive: bool) -> None:
        parts = key.split("/")
        if len(parts) < 2:
            return
        role, nid = parts[-2], parts[-1]
        slot = self._slot(role, nid)
        if slot is None:
            return
        if not alive:
            self._pending_loss.setdefault((role, nid), time.monotonic())
            if isinstance(slot, AgentSlot):
                slot.lost_since_hello = True  # a new incarnation may say hello (a restart)
            return
        if self._pending_loss.pop((role, nid), None) is not None and slot.alive:
            return  # a flap shorter than the debounce
        if slot.lost_by_router:
            slot.lost_by_router = False
            slot.alive = True
            if isinstance(slot, AgentSlot):
                slot.responsive = True
            self.event_counts["reconnects"] += 1
            return
        was = slot.alive
        slot.alive = True
        if self.state == "running" and not was and nid not in self.holds.quiet:
            if isinstance(slot, AgentSlot):
                slot.responsive = True  # wait for it again (e.g. a process that was stopped)
            self.event("node_recovered", nid, role=role)

    def _resolve_losses(self) -> None:
        """Decide the token losses older than the debounce: the router, or the nodes."""
        if not self._pending_loss:
            return
        now = time.monotonic()
        due = [k for k, t0 in self._pending_loss.items() if now - t0 >= self.LOSS_DEBOUNCE_S]
        if not due:
            return
        slots: list[AgentSlot | AnchorSlot] = [*self.agents.values(), *self.anchors.values()]
        live = sum(x.alive for x in slots)
        router_gone = not self._router_ok() or (
            len(self._pending_loss) >= 3 and len(self._pending_loss) >= 0.75 * max(live, 1)
        )
        for k in due:
            del self._pending_loss[k]
            slot = self._slot(*k)
            if slot is None or not slot.alive:
                continue
            slot.alive = False
            if isinstance(slot, AgentSlot):
                slot.lost_since_hello = True
            if router_gone:
                slot.lost_by_router = True
                if self.state == "running":  # not the swarm being stopped after the mission
                    self._router_lost()
            elif self.state == "running" and slot.id not in self.holds.quiet:
                self.event("node_lost", slot.id, role=k[0])

    def _drain(self, timeout: float) -> list[dict[str, Any]]:
        """Handle inbox items for up to `timeout` s (at least one wait); return the reports."""
        out = []
        item = self.inbox.get(timeout)
        while item is not None:
            r = self._handle(*item)
            if r is not None:
                out.append(r)
            item = self.inbox.get(0)
        self._resolve_losses()
        if self.router_down:
            self._check_router_back()
        if self._flush_at is not None and time.monotonic() >= self._flush_at:
            self._flush_at = None
            for ev in self._unsent:  # the events of the outage, for the recording
                with contextlib.suppress(Exception):
                    self.put(self.keys.event, ev)
            self._unsent.clear()
        return out

    # -- barrier ------------------------------------------------------------------------------
    def missing(self) -> list[str]:
        miss = [f"agent {a.id}" for a in self.agents.values() if not (a.joined and a.alive)]
        miss += [f"anchor {a.id}" for a in self.anchors.values() if a.pos is None or not a.alive]
        return miss

    def barrier(self) -> bool:
        deadline = time.monotonic() + self.wopts.join_timeout
        last_log = 0.0
        while not self.stop.is_set() and not self.stop_requested.is_set():
            self._drain(0.05)
            miss = self.missing()
            if not miss:
                return True
            now = time.monotonic()
            if now > deadline:
                self.event("barrier_timeout", missing=miss)
                self.log.error(
                    "these nodes did not join within %.0f s: %s",
                    self.wopts.join_timeout,
                    ", ".join(miss),
                )
                return False
            if now - last_log > 5:
                self.log.info("waiting for %d node(s): %s", len(miss), ", ".join(miss[:8]))
                last_log = now
        return False

    # -- the mission --------------------------------------------------------------------------
    def run(self) -> int:
        self._wire()
        self.announce()
        self.log.info(
            "world of swarm %r: scenario %s, %d agents, %d anchors, mode %s",
            self.keys.swarm,
            self.scen.name,
            len(self.agents),
            len(self.anchors),
            self.wopts.mode,
        )
        if not self.barrier():
            self._publish_result(completed=False, aborted="barrier")
            return 3
        if self.wopts.start_paused:
            self.paused.set()
        self.state = "running"
        self.event("started", nodes=len(self.agents) + len(self.anchors))
        try:
            self.mission()
        except Exception as e:
            self.log.exception("the world failed at step %d", self.t)
            self.state = "finished"
            self._publish_result(completed=False, aborted=f"world error: {type(e).__name__}: {e}")
            return 1
        self.state = "finished"
        self._publish_result(completed=self._all_done())
        return 0

    def _all_done(self) -> bool:
        return all(s.report is not None and s.report["done"] for s in self.agents.values())

    def _beacons(self, t: int) -> tuple[brain.Beacons, np.ndarray]:
        na = len(self.agents)
        nb = len(self.anchors)
        apos = np.zeros((1, nb, 2))
        for a in self.anchors.values():
            apos[0, a.index] = a.pos if a.pos is not None else (0.0, 0.0)
        apos = self.faults.anchor_positions(t, apos)
        pos = np.zeros((1, na, 2))
        var = np.zeros((1, na))
        info = np.zeros((1, na, 3))
        fresh = np.zeros(na, dtype=bool)
        starts = self.scen.starts()
        v0 = 2.0 * self.scen.params.sigma_tr**2
        for s in self.agents.values():
            r = s.report
            if r is None:
                pos[0, s.index], var[0, s.index] = starts[s.index], v0
                fresh[s.index] = t == 0 and s.alive
            else:
                b = r["beacon"]
                pos[0, s.index], var[0, s.index], info[0, s.index] = b["pos"], b["var"], b["info"]
                fresh[s.index] = s.alive and s.last_step == t - 1
        return brain.Beacons(apos, pos, var, info), fresh

    def _obs_message(self, L: _ObsLists, k: int, t: int) -> dict[str, Any]:
        """Agent k's `obs` message: every link it hears, with the transmitter's beacon."""
        links: list[dict[str, Any]] = []
        for j, heard in enumerate(L.a_heard[k]):
            if heard:
                links.append(
                    {
                        "tx": L.anchor_ids[j],
                        "kind": "anchor",
                        "rss": L.a_rss[k][j],
                        "pos": L.a_pos[j],
                    }
                )
        for j, heard in enumerate(L.n_heard[k]):
            if heard:
                links.append(
                    {
                        "tx": L.agent_ids[j],
                        "kind": "agent",
                        "rss": L.n_rss[k][j],
                        "pos": L.g_pos[j],
                        "var": L.g_var[j],
                        "info": L.g_info[j],
                    }
                )
        msg: dict[str, Any] = {
            "type": "obs",
            "id": L.agent_ids[k],
            "step": t,
            "links": links,
            "run": self.run_id,
        }
        if L.true_pos is not None:
            msg["true_pos"] = L.true_pos[k]
        return msg

    def mission(self) -> None:
        na = len(self.agents)
        truth = self.scen.starts()[None].copy()
        self._loop_t0 = time.monotonic()
        self.faults.set_realtime(self.wopts.mode == "realtime")  # fault times: from the start
        period = 1.0 / self.wopts.rate if self.wopts.mode == "realtime" else None
        next_tick = time.monotonic()
        t = 0
        rss_next = (0, brain.rss_noise(self.wcfg, 0))  # (step, its RSS noise)
        while True:
            self.t = t
            self._apply_commands()
            if self.paused.is_set():
                while self.paused.is_set() and not self._should_stop():
                    self._drain(0.05)
                    self._apply_commands()
                next_tick = time.monotonic()  # the clock restarts after a pause
            if period is not None and next_tick + period < time.monotonic():
                # the world fell behind its rate: skip ahead rather than burst through steps
                self.event_counts["tick_overrun"] += 1
                next_tick = time.monotonic()
            if self._should_stop():
                self.event("stopped")
                break
            starts, ends = self.faults.transitions(t)
            for f in starts:
                self._start_fault(f)
                self.holds.started(f)
            for f in ends:
                self._end_fault(f)
            self.holds.hold_anchors(self._drain, self._should_stop)
            beacons, fresh = self._beacons(t)
            lf = self.faults.link_faults(t, self.holds.alive_mask(self._alive_mask()), fresh)
            obs = brain.observe(
                self.wcfg,
                t,
                truth,
                beacons,
                with_truth=self.opts.positions == "true",
                faults=lf,
                noise=rss_next[1] if rss_next[0] == t else None,
            )
            lists = _ObsLists.of(obs, beacons, self.scen)
            expected = set()
            out, back = self.holds.out(), self.holds.returning
            dropped = self.holds.dropped()
            for s in self.agents.values():
                if s.id in out:
                    continue  # the plan has it out: no observation, not waited for
                if (s.alive and s.joined) or s.id in back:
                    self.obs_pub[s.id].put(encode(self._obs_message(lists, s.index, t)))
                    s.resend = False
                    if s.responsive and s.id not in back and s.id not in dropped:
                        expected.add(s.id)
            # the agents are computing now: the ground-truth bookkeeping is off their path
            crb = float(brain.true_crb(self.wcfg, truth)[0])
            self.record.truth.append(truth[0].copy())
            self.record.crb.append(crb)
            self.record.beacon_pos.append(beacons.agent_pos[0].copy())
            self.record.beacon_var.append(beacons.agent_var[0].copy())
            truth_msg = encode(
                {
                    "type": "truth",
                    "step": t,
                    "ids": list(self.agents),
                    "pos": truth[0].tolist(),
                    "crb": crb,
                    "links": int(obs.a_heard.sum() + obs.n_heard.sum()),
                }
            )
            self.truth_pub.put(truth_msg)
            # keyed draws of this step's motion and the next step's RSS, also while they compute
            motion = brain.transition_noise(self.wcfg, t)
            rss_next = (t + 1, brain.rss_noise(self.wcfg, t + 1))
            planned = out | dropped | set(back)  # the plan says who does not answer now
            if not expected:
                # nobody answers: wait (a step timeout) for the agents that may catch up
                # rather than race to max_steps; with none alive, this paces the world
                expected = {
                    s.id
                    for s in self.agents.values()
                    if s.alive and s.joined and s.id not in planned
                }

            def republish(ids: set[str], lists: _ObsLists = lists, t: int = t, m=truth_msg):
                self.truth_pub.put(m)  # the recording may have missed it too
                for aid in sorted(ids):
                    k = self.agents[aid].index
                    self.obs_pub[aid].put(encode(self._obs_message(lists, k, t)))

            if expected or len(planned) < na:
                reports = self._collect(t, expected, period, next_tick, republish)
            else:
                reports = {}  # every agent is out, lost or due back by the plan
            reports = {a: r for a, r in reports.items() if a not in out and a not in dropped}
            if back:
                self.holds.hold_agents(reports, republish, self._drain, self._should_stop)
            self._end_router_fault(t)
            u = np.zeros((1, na, 2))
            moving = np.zeros((1, na), dtype=bool)
            for aid, r in reports.items():
                s = self.agents[aid]
                s.report, s.last_step = r, t
                u[0, s.index] = r["u"]
                moving[0, s.index] = not r["done"]
            self._last_crb = crb
            if t >= self.max_steps or (self._all_done() and not self.faults.pending()):
                break  # (a lockstep mission does not end while a fault is still to end)
            truth = brain.transition(self.wcfg, t, truth, u, moving, motion)
            t += 1
            if period is not None:
                next_tick += period
        self.t = t
        self.event("finished", steps=t, completed=self._all_done())

    def _start_fault(self, f: Any) -> None:
        """Record a fault's start and have its executor apply it (world: radio masks, already
        in the plan; node: a fault command on its key; launcher: wait for its ack)."""
        self.event("fault_start", f.node or "", detail=f.to_dict())
        if f.executor == "node":
            role = self._agent_role.get(f.node or "", "agent")
            msg = {
                "type": "fault",
                "fault_id": f.id,
                "kind": f.kind,
                "step": int(self.t),
                "duration_s": f.duration,
                "delay_ms": f.delay_ms,
                "probability": f.probability,
                "seed": self.seed,
            }
            if self.wopts.mode != "realtime":
                msg.update(lockstep=True, steps=f.steps())
            self.put(f"{self.keys.prefix}/fault/{role}/{f.node}", msg)
        elif f.executor == "launcher":
            if not self.wopts.fault_executor:
                self.log.warning(
                    "fault %s (%s) needs a launcher to execute it: not applied", f.id, f.kind
                )
                self.faults.not_applied(f.id, "no executor (start the swarm with isapf run)")
                return
            deadline = time.monotonic() + self.wopts.fault_ack_timeout
            while time.monotonic() < deadline and not self._should_stop():
                with self._state_lock:
                    ack = self._acks.pop(f.id, None)
                if ack is not None:
                    if not ack.get("ok", True):
                        self.faults.not_applied(f.id, str(ack.get("error")))
                    elif f.kind == "router_restart":
                        self._router_fault = (f.id, time.monotonic())
                        self._hold_until_router_gone(f.id, deadline)
                    return
                self._drain(0.02)
            self.faults.not_applied(f.id, "the executor did not acknowledge it")
            self.log.warning("fault %s was not acknowledged by the launcher", f.id)

    def _end_fault(self, f: Any) -> None:
        """A fault's end step: recorded; a node-executed one is told (lockstep: its steps
        are over); a node the fault had out is due back (the hold)."""
        self.event("fault_end", f.node or "", detail={"id": f.id, "kind": f.kind})
        if f.executor == "node" and self.wopts.mode != "realtime" and f.kind != "partition":
            role = self._agent_role.get(f.node or "", "agent")
            msg = {"type": "fault", "fault_id": f.id, "kind": f.kind, "end": True}
            with contextlib.suppress(Exception):
                self.put(f"{self.keys.prefix}/fault/{role}/{f.node}", msg)
        self.holds.ended(f)

    def _end_router_fault(self, t: int) -> None:
        """Lockstep: a router_restart ends when the world has the router back (it held the
        step meanwhile)."""
        if self._router_fault is None or self.router_down or self.wopts.mode == "realtime":
            return
        fid, t0 = self._router_fault
        self._router_fault = None
        if self.faults.end_now(fid, t):
            self.faults.note_hold(fid, 1, time.monotonic() - t0, back=True)
            self.event("fault_end", "", detail={"id": fid, "kind": "router_restart"})

    def _hold_until_router_gone(self, fid: str, deadline: float) -> None:
        """A router_restart is acknowledged before the kill (the world could not hear it
        after): hold the step until the router is gone, so that the outage lands on its step
        and no step traffic is in flight when it dies (what the recorder lost of a step the
        world had finished would never be sent again)."""
        while time.monotonic() < deadline and not self._should_stop():
            if not self._router_ok():
                return
            self._drain(0.005)
        self.log.warning("fault %s: the router did not go away after the ack", fid)

    def _router_ok(self) -> bool:
        try:
            return self.session is not None and len(self.session.info.routers_zid()) > 0
        except Exception:
            return False

    def _router_lost(self) -> None:
        if not self.router_down:
            self.router_down = True
            self._router_t0 = time.monotonic()
            self.event("router_lost")
            self.log.warning("router lost at step %d: holding the mission", self.t)

    def _check_router_back(self) -> None:
        """Router up again and every node it took away is back: the outage is over."""
        if not self.router_down or not self._router_ok():
            return
        slots: list[AgentSlot | AnchorSlot] = [*self.agents.values(), *self.anchors.values()]
        if any(x.lost_by_router for x in slots):
            if time.monotonic() - self._router_t0 < self.wopts.join_timeout:
                return
            for x in slots:  # they did not come back: they are lost for real
                if x.lost_by_router:
                    x.lost_by_router = False
                    self.event("node_lost", x.id, reason="not back after the router")
        self.router_down = False
        # observers (the recorder) have no token to wait for: they reconnect on the nodes'
        # retry schedule, so the outage's events (and the held step) go out one period later
        self._flush_at = time.monotonic() + self.RECONNECT_GRACE_S
        self.event("router_recovered", down_s=round(time.monotonic() - self._router_t0, 3))

    def _wait_router(self) -> None:
        """Lockstep holds the step while the router is away (so the run stays reproducible)."""
        self._router_lost()
        while self.router_down and not self._should_stop():
            self._drain(0.05)
            self._check_router_back()

    def _should_stop(self) -> bool:
        return self.stop.is_set() or self.stop_requested.is_set()

    def _alive_mask(self) -> tuple[np.ndarray, np.ndarray]:
        ag = np.array([s.alive for s in self.agents.values()], dtype=bool)
        an = np.array([a.alive for a in self.anchors.values()], dtype=bool)
        return ag, an

    def _collect(
        self,
        t: int,
        expected: set[str],
        period: float | None,
        next_tick: float,
        republish: Any = None,
    ) -> dict[str, dict[str, Any]]:
        """Reports for step t: lockstep waits for every expected agent (or the deadline);
        realtime takes what arrived before the next tick. If the router goes away during a
        lockstep step, the step is held and its observations are sent again afterwards."""
        got: dict[str, dict[str, Any]] = {}
        resend_at: float | None = None
        if period is None:
            deadline = time.monotonic() + self.wopts.step_timeout
        else:
            deadline = next_tick + period
        if period is None and not expected:
            # no agent alive: a step timeout a step, while one may come back (a restart), for
            # at most join_timeout; then the mission runs out as fast as it goes
            if self._none_alive_since is None:
                self._none_alive_since = time.monotonic()
            if time.monotonic() - self._none_alive_since > self.wopts.join_timeout:
                deadline = time.monotonic()
        else:
            self._none_alive_since = None
        while True:
            if period is None and (self.router_down or not self._router_ok()):
                self._wait_router()
                resend_at = time.monotonic() + self.RECONNECT_GRACE_S
                deadline = resend_at + self.wopts.step_timeout
                continue
            if resend_at is not None and time.monotonic() >= resend_at:
                resend_at = None  # the held step again, for who missed it (and its truth)
                if republish is not None:
                    republish(expected - got.keys())
            now = time.monotonic()
            # an agent that died while we waited is no longer expected (unless what looked
            # like its death was the router going away: checked above on the next turn)
            expected = {a for a in expected if self.agents[a].alive}
            if period is None and expected and expected <= got.keys():
                break
            if now >= deadline or self._should_stop():
                break
            again = {a for a in expected - got.keys() if self.agents[a].resend}
            if again and republish is not None:  # restarted within the loss debounce
                for a in again:
                    self.agents[a].resend = False
                republish(again)
            for r in self._drain(min(0.05, max(deadline - now, 0.0))):
                aid, step = r["id"], r["step"]
                if step == t and aid not in got:
                    got[aid] = r
                    if "malformed" in r:  # only from a report taken for the step
                        self._note_malformed(aid, r["malformed"])
                    if not self.agents[aid].responsive:
                        self.agents[aid].responsive = True
                        self.event("node_recovered", aid, role="agent", reason="responsive")
                elif step == t:
                    self.event_counts["duplicate_report"] += 1
                elif step < t:
                    self.event_counts["late_report"] += 1
                    if not self.agents[aid].responsive:
                        self.agents[aid].responsive = True
                else:
                    self.rejects.add(BadMessage("wrong_step", f"{aid} step {step} at {t}"))
        for aid in expected - got.keys():
            s = self.agents[aid]
            s.missed += 1
            if period is None:
                s.responsive = False
            self.event("missed_step", aid, mode=self.wopts.mode)
        return got

    def _apply_commands(self) -> None:
        for kind, body in self._take_commands():
            if kind == "paused":
                self.event("paused")
            elif kind == "resumed":
                self.event("resumed")
            elif kind == "waypoints":
                aid = body["agent"]
                self._waypoints[aid] = body["waypoints"]
                self.put(
                    f"{self.keys.prefix}/agent/{aid}/mission",
                    {
                        "type": "mission",
                        "id": aid,
                        "waypoints": body["waypoints"],
                        "step": int(self.t),
                    },
                )
                self.event("waypoints_changed", aid, waypoints=body["waypoints"])
            elif kind == "fault":
                self.faults.add_runtime(body)

    def status(self) -> dict[str, Any]:
        """What `isapf ctl status` says, built when asked (never on the step's hot path)."""
        t, crb = self.t, self._last_crb
        agents = {}
        for s in self.agents.values():
            r = s.report or {}
            agents[s.id] = {
                "alive": s.alive,
                "responsive": s.responsive,
                "wp": r.get("wp", 0),
                "n_wp": len(self._waypoints[s.id]),
                "done": r.get("done", False),
                "est": r.get("est"),
                "var": r.get("var"),
                "missed": s.missed,
            }
        elapsed = time.monotonic() - (self._loop_t0 or time.monotonic())
        return {
            "state": "paused" if self.paused.is_set() else self.state,
            "step": t,
            "max_steps": self.max_steps,
            "mode": self.wopts.mode,
            "crb": crb,
            "steps_per_s": (t + 1) / elapsed if elapsed > 0 else None,
            "agents": agents,
            "anchors": {a.id: {"alive": a.alive, "pos": a.pos} for a in self.anchors.values()},
        }

    # -- result -------------------------------------------------------------------------------
    def nodes(self) -> list[dict[str, Any]]:
        """Every node that took part: role, id, pid and host (in containers pids repeat)."""
        out = [
            {"role": "world", "id": self.node_id, "pid": os.getpid(), "host": socket.gethostname()}
        ]
        out += [
            {"role": "anchor", "id": a.id, "pid": a.pid, "host": self._hosts.get(("anchor", a.id))}
            for a in self.anchors.values()
        ]
        out += [
            {"role": "agent", "id": a.id, "pid": a.pid, "host": self._hosts.get(("agent", a.id))}
            for a in self.agents.values()
        ]
        out += sorted(self.others.values(), key=lambda d: (d["role"], d["id"]))
        return out

    def build_result(self, completed: bool, aborted: str | None = None) -> dict[str, Any]:
        truth = np.array(self.record.truth).reshape(-1, len(self.agents), 2)
        steps = max(len(self.record.truth) - 1, 0)
        agents = {}
        for s in self.agents.values():
            r = s.report or {}
            tr = truth[:, s.index]
            path = float(np.sqrt((np.diff(tr, axis=0) ** 2).sum(axis=-1)).sum()) if len(tr) else 0.0
            done = bool(r.get("done", False))
            fe = (
                float(np.sqrt(((np.array(r["est"]) - tr[-1]) ** 2).sum()))
                if r and len(tr)
                else None
            )
            agents[s.id] = {
                "completed": done,
                "steps": int(self._done_step(s.index)) if done else steps,
                "path_length": path,
                "waypoints_reached": int(min(r.get("wp", 0), len(self._waypoints[s.id]))),
                "final_error": fe,
            }
        wall = time.monotonic() - (self._loop_t0 or self._t0)
        by_node = self.malformed_by_node()
        return {
            "steps": steps,
            "completed": bool(completed and not aborted),
            "aborted": aborted,
            "truth": truth.tolist(),
            "truth_digest": truth_digest(truth),
            "crb": self.record.crb,
            "beacon_pos": np.array(self.record.beacon_pos).tolist(),
            "beacon_var": np.array(self.record.beacon_var).tolist(),
            "agents": agents,
            "nodes": self.nodes(),
            "events": dict(self.event_counts),
            "malformed": dict(sum_counts(by_node.values())),
            "malformed_by_node": by_node,
            "faults": self.faults.applied(steps),
            "mode": self.wopts.mode,
            "loop_s": wall,
            "steps_per_s": (steps + 1) / wall if wall > 0 else None,
            "run": self.run_id,
        }

    def _done_step(self, k: int) -> int:
        """The step at which agent k completed its mission (its mission duration)."""
        r = self.agents[self.scen.agents[k].id].report or {}
        ds = int(r.get("done_step", -1))
        return ds if ds >= 0 else len(self.record.truth) - 1

    def _publish_result(self, completed: bool, aborted: str | None = None) -> None:
        self.result = self.build_result(completed, aborted)
        if self.session is not None:
            # the queryable first: recorders confirm a published result by asking for it
            with contextlib.suppress(Exception):
                self.queryable(self.keys.result, self._on_result)
            with contextlib.suppress(Exception):
                self.session.put(
                    self.keys.result,
                    encode({"type": "result", "summary": self.result}),
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
        # give late subscribers a moment to ask for it, unless we are being stopped
        end = time.monotonic() + float(os.environ.get("ISAPF_RESULT_LINGER", "1.0"))
        while time.monotonic() < end and not self.stop.is_set():
            self._drain(0.05)

    def _on_result(self, query: zenoh.Query) -> None:
        with contextlib.suppress(Exception):
            query.reply(query.key_expr, encode({"type": "result", "summary": self.result}))
