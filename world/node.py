"""The world process: owns the ground truth, emulates the radio, paces the mission.

A thin Zenoh shell around `world.brain`, its concerns in modules of their own: presence and
the join barrier (`world.presence`), the mission loop and its pacing (`world.pacing`), report
collection (`world.collect`), control (`world.control`), fault execution
(`world.fault_exec`), router-loss recovery (`world.recovery`), events (`world.events`) and
the result (`world.result`). This module wires them: subscriptions, queryables, the inbox.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from typing import Any

import numpy as np
import zenoh

from isapf.faults import FaultPlan
from isapf.params import Options
from isapf.protocol import MAX_STEP, BadMessage, decode, encode
from isapf.scenario import Scenario
from isapf.tokens import StepTokens
from isapf.zsession import Inbox, NodeShell
from world import brain
from world.collect import Collector
from world.control import Control, status_of
from world.events import EventLog
from world.fault_exec import FaultRunner
from world.fault_holds import FaultHolds
from world.messages import config_message
from world.pacing import run_mission
from world.presence import Presence
from world.recovery import RECONNECT_GRACE_S, RouterWatch
from world.result import build_result
from world.state import AgentSlot, AnchorSlot, Record, WorldOptions

__all__ = ["AgentSlot", "AnchorSlot", "WorldNode", "WorldOptions"]

#: The largest query body the world reads (ctl/* and fault acknowledgements: JSON objects of
#: a few hundred bytes; `ctl waypoints` of a long mission a few KiB).
MAX_QUERY_BODY = 64 << 10


def key_of(query: zenoh.Query) -> str:
    return str(query.key_expr)


class WorldNode(NodeShell):
    role = "world"
    RECONNECT_GRACE_S = RECONNECT_GRACE_S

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
        if self.max_steps == 0:  # no step limit: until `isapf ctl stop` or Ctrl-C
            self.max_steps = MAX_STEP
        self.faults = faults or FaultPlan.empty(scen)
        self.faults.seed = int(seed)
        self.faults.set_realtime(wopts.mode == "realtime")
        self.inbox = Inbox()
        self.wake_on_stop(self.inbox.wake)
        self.t = 0
        self._state = "waiting"
        #: this run's step tokens: every message of a step carries its token (replays don't)
        self.tokens = StepTokens.new()
        self.events = EventLog(
            self.log,
            lambda ev: self.put(self.keys.event, ev),
            lambda: self.t,
            self._held,
            self.tokens.event,
        )
        self.presence = Presence(scen, self.node_id, self.events, self.rejects)
        self.agents = self.presence.agents
        self.anchors = self.presence.anchors
        self.router = RouterWatch(
            lambda: self.session,
            self.events,
            self.presence,
            wopts.join_timeout,
            self.log,
            lambda: self.t,
        )
        self.control = Control(
            list(self.agents), wopts.mode, self.faults, lambda: self.t, self.status
        )
        self.control.token = self.tokens
        roles = {a.id: "agent" for a in scen.agents}
        roles.update({a.id: "anchor" for a in scen.anchors})
        self.fault_runner = FaultRunner(
            self.faults,
            self.events,
            self.control,
            self.router,
            self.put,
            self.keys.prefix,
            roles,
            wopts.fault_executor,
            wopts.fault_ack_timeout,
            self.log,
        )
        self.collector = Collector(
            wopts,
            self.presence,
            self.events,
            self.router,
            self.rejects,
            self.drain,
            self.should_stop,
        )
        self.run_id = f"{swarm}-{os.getpid()}-{int(time.time())}"
        self.record = Record()
        self.wcfg = brain.WorldConfig.for_scenario(
            scen, np.array([self.seed], dtype=np.uint64), opts
        )
        self.waypoints = {a.id: [list(w) for w in a.waypoints] for a in scen.agents}
        self.last_crb: float | None = None
        self._t0 = time.monotonic()
        self.loop_t0: float | None = None
        self.result: dict[str, Any] | None = None
        self.holds = FaultHolds(self)
        self.presence.quiet = self.holds.quiet  # the plan's losses are the plan's events

    @property
    def state(self) -> str:
        """waiting (the barrier), running (the mission), finished."""
        return self._state

    @state.setter
    def state(self, value: str) -> None:
        self._state = value
        self.presence.running = value == "running"

    def _held(self) -> bool:
        return self.router.down

    def event(
        self, kind: str, node: str = "", detail: dict[str, Any] | None = None, **kw: Any
    ) -> None:
        """Record an event at the current step (and publish it); `detail` and `kw` merge."""
        self.events.emit(kind, node, detail, **kw)

    def should_stop(self) -> bool:
        return self.stop.is_set() or self.control.stop_requested.is_set()

    # -- zenoh wiring ---------------------------------------------------------------------------
    def _wire(self) -> None:
        assert self.session is not None
        k = self.keys
        self.subscribe(f"{k.prefix}/hello/**", self.inbox.callback)
        self.subscribe(f"{k.prefix}/anchor/*/beacon", self.inbox.callback)
        self.subscribe(f"{k.prefix}/agent/*/report", self.inbox.callback)
        self.subscribe(f"{k.prefix}/agent/*/busy", self.inbox.callback)

        def on_alive(sample: zenoh.Sample) -> None:
            kind = "alive+" if sample.kind == zenoh.SampleKind.PUT else "alive-"
            self.inbox.q.put((kind, str(sample.key_expr).encode()))  # type: ignore[arg-type]

        self.alive_subscriber(f"{k.prefix}/alive/**", on_alive)
        # the run's configuration: world/config (observers) and world/config/<id>, a node's
        # own (its waypoints, its last report): the ACL lets each node ask only its own key
        self.queryable(f"{k.prefix}/world/config", self._on_config)
        self.queryable(f"{k.prefix}/world/config/*", self._on_config)
        self.queryable(f"{k.prefix}/ctl/*", self._on_ctl)
        self.queryable(k.fault_ack("*"), self._on_fault_ack)
        self.obs_pub = {a: self.publisher(k.obs(a)) for a in self.agents}
        self.truth_pub = self.publisher(k.truth)

    def config_message(self, agent_id: str | None = None) -> dict[str, Any]:
        """What a node needs to run (and, on a restart, the agent's last reported state)."""
        return config_message(
            self.scen,
            self.opts,
            run_id=self.run_id,
            z_is=self.z_is,
            mode=self.wopts.mode,
            step=self.t,
            waypoints=self.waypoints.get(agent_id) if agent_id is not None else None,
            slot=self.agents.get(agent_id) if agent_id is not None else None,
            rate=self.wopts.rate if self.wopts.mode == "realtime" else None,
            busy_s=self.wopts.step_timeout / 4.0,
            tok_key=self.tokens.hex,
        )

    def _on_config(self, query: zenoh.Query) -> None:
        """world/config/<id>: that node's configuration (the id is read off the key, which the
        ACL lets only that node ask); world/config: the run's, no node's own state."""
        try:
            key = str(query.key_expr)
            base = f"{self.keys.prefix}/world/config"
            agent_id = key[len(base) + 1 :] if key.startswith(base + "/") else None
            if agent_id is not None and agent_id not in self.agents:
                agent_id = None  # an anchor's (or an unknown id's): the run's configuration
            with self.control.lock:
                payload = encode(self.config_message(agent_id))
            query.reply(query.key_expr, payload)
        except Exception as e:  # a bad query must never take the world down
            self.log.warning("config query failed: %s", e)

    def _on_ctl(self, query: zenoh.Query) -> None:
        verb = str(query.key_expr).rsplit("/", 1)[-1]
        self._answer(query, lambda body: self.control.handle(verb, body))

    def _answer(self, query: zenoh.Query, handle: Any) -> None:
        """A control query's JSON body (an object, or none) handed to `handle`; its answer, or
        the error, as the reply (a bad query must never take the world down)."""
        try:
            body: dict[str, Any] = {}
            # capped before it is read, let alone parsed (on Zenoh's thread): a control body
            # is a few hundred bytes; a bigger one is refused and counted (query_too_large)
            size = len(query.payload) if query.payload is not None else 0
            if size > MAX_QUERY_BODY:
                self.rejects.add(BadMessage("query_too_large", f"{size} bytes"), key_of(query))
                raise ValueError(f"body of {size} bytes (at most {MAX_QUERY_BODY})")
            raw = query.payload.to_bytes() if query.payload is not None else b""
            if raw:
                body = json.loads(raw.decode())
                if not isinstance(body, dict):
                    raise ValueError("body must be a JSON object")
            query.reply(query.key_expr, json.dumps(handle(body)).encode())
        except Exception as e:
            with contextlib.suppress(Exception):
                query.reply_err(json.dumps({"ok": False, "error": str(e)}).encode())

    def _on_fault_ack(self, query: zenoh.Query) -> None:
        """A fault's acknowledgement, from the key of the node (or launcher) that sends it; one
        for another's fault is counted (malformed: wrong_sender) and refused."""
        key = str(query.key_expr)
        sender = key.rsplit("/", 1)[-1]

        def ack(body: dict[str, Any]) -> dict[str, Any]:
            try:
                return self.control.ack(sender, body)
            except PermissionError as e:
                self.rejects.add(BadMessage("wrong_sender", str(e)), key)
                raise

        self._answer(query, ack)

    def apply_commands(self) -> None:
        self.control.apply(self.events, self.waypoints, self.put, self.keys.prefix)

    # -- message handling ---------------------------------------------------------------------
    def _handle(self, key: str, payload: bytes) -> dict[str, Any] | None:
        """Dispatch one inbox item; returns a valid report (for the step loop) or None.

        A message's sender is its key's (`hello/<role>/<id>`, `agent/<id>/report` ...): one
        whose payload names another is refused (`wrong_sender`), as is one of another run
        (`wrong_run`) or whose step token is not its step's (`replayed`: a copy of an
        earlier message, its step shifted or not)."""
        if key in ("alive+", "alive-"):
            self.presence.on_liveliness(payload.decode(), key == "alive+")
            return None
        try:
            m = decode(payload)
        except BadMessage as e:
            self.rejects.add(e, key)
            return None
        parts = key.split("/")
        t = m["type"]
        if t == "hello" and len(parts) >= 5 and parts[-3] == "hello":
            self.presence.on_hello(m, self.log, parts[-2], parts[-1], key)
        elif t == "beacon" and len(parts) >= 4 and parts[-1] == "beacon":
            self.presence.on_beacon(parts[-2], m, key)
        elif t in ("report", "busy") and len(parts) >= 4 and parts[-1] == t:
            slot = self.agents.get(parts[-2])
            if slot is None:
                self.rejects.add(BadMessage("unknown_sender", f"{t} on {key}"), key)
                return None
            if m["id"] != slot.id:
                self.rejects.add(BadMessage("wrong_sender", f"{t} of {m['id']!r} on {key}"), key)
                return None
            if m.get("run") != self.run_id:  # agents always send it: a report without is forged
                self.rejects.add(BadMessage("wrong_run", f"run={m.get('run')!r}"), key)
                return None
            if m["step"] > self.t:  # (no agent is ahead of the world)
                self.rejects.add(BadMessage("wrong_step", f"{t} {m['step']} at {self.t}"), key)
                return None
            if not self.tokens.ok(m["step"], m.get("tok")):
                self.rejects.add(BadMessage("replayed", f"{t} of step {m['step']}"), key)
                return None
            if t == "report":
                if slot.joined and m.get("incarnation") != slot.incarnation:
                    # another process than the one whose hello the world took
                    why = f"report of process {m.get('incarnation')} of {slot.id}"
                    self.rejects.add(BadMessage("wrong_incarnation", why), key)
                    return None
                return m
            if m["step"] == self.t:  # (an earlier step's is late: nothing to wait for)
                self.collector.on_busy(slot.id, m["step"])
        else:
            self.rejects.add(BadMessage("unexpected_type", f"{t} on {key}"), key)
        return None

    def drain(self, timeout: float) -> list[dict[str, Any]]:
        """Handle inbox items for up to `timeout` s (at least one wait); return the reports."""
        out = []
        item = self.inbox.get(timeout)
        while item is not None:
            r = self._handle(*item)
            if r is not None:
                out.append(r)
            item = self.inbox.get(0)
        self.presence.resolve_losses(self.router.ok, self.router.lost)
        if self.router.down:
            self.router.check_back()
        self.events.flush_due()
        return out

    # -- the mission --------------------------------------------------------------------------
    def barrier(self) -> bool:
        """Wait for every node of the scenario (at most join_timeout), naming who is missing."""
        deadline = time.monotonic() + self.wopts.join_timeout
        last_log = 0.0
        while not self.should_stop():
            self.drain(0.05)
            miss = self.presence.missing()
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
            self.control.paused.set()
        self.state = "running"
        self.event("started", nodes=len(self.agents) + len(self.anchors))
        try:
            run_mission(self)
        except Exception as e:
            self.log.exception("the world failed at step %d", self.t)
            self.state = "finished"
            self._publish_result(completed=False, aborted=f"world error: {type(e).__name__}: {e}")
            return 1
        self.state = "finished"
        self._publish_result(completed=self.presence.all_done())
        return 0

    def status(self) -> dict[str, Any]:
        """What `isapf ctl status` says, built when asked (never on the step's hot path)."""
        return status_of(
            self.presence,
            self.waypoints,
            step=self.t,
            crb=self.last_crb,
            loop_t0=self.loop_t0,
            state="paused" if self.control.paused.is_set() else self.state,
            max_steps=self.max_steps,
            mode=self.wopts.mode,
        )

    # -- result -------------------------------------------------------------------------------
    def malformed_by_node(self) -> dict[str, dict[str, int]]:
        return self.presence.malformed_by_node()

    def build_result(self, completed: bool, aborted: str | None = None) -> dict[str, Any]:
        return build_result(
            self.presence,
            self.record,
            self.waypoints,
            completed=completed,
            aborted=aborted,
            events=dict(self.events.counts),
            faults=self.faults.applied(max(self.record.n - 1, 0)),
            mode=self.wopts.mode,
            wall=time.monotonic() - (self.loop_t0 or self._t0),
            run_id=self.run_id,
        )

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
            self.drain(0.05)

    def _on_result(self, query: zenoh.Query) -> None:
        with contextlib.suppress(Exception):
            query.reply(query.key_expr, encode({"type": "result", "summary": self.result}))
