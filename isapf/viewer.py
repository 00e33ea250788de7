"""`isapf view`: a running swarm (or a recording) served live over the Foxglove WebSocket
protocol, with the recording's topics, schemas and 3-D scene, and a page of our own.

An observer: it subscribes to the swarm's truth, reports, observations and events, asks the
world for the run's configuration, and never publishes. It never slows the swarm: Zenoh's
callbacks only overwrite the newest message of each key (a `Mailbox`; older ones are dropped
and counted), a publishing thread turns what is there into Foxglove messages at most
`max_rate` times a second, and the SDK's server drops a slow client's oldest messages instead
of queueing them (`message_backlog_size`). A viewer that goes away costs nothing.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from isapf.protocol import MAX_PAYLOAD, BadMessage, Rejects, decode, encode

log = logging.getLogger("isapf.view")

#: The WebSocket subprotocols the view accepts (isapf/view_ws.py): the SDK's, and the spec's.
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
SUBPROTOCOL = SUBPROTOCOLS[0]
#: Swarm-independent copies of the metrics and the events (only sent to a client that
#: subscribed to them), so that one Foxglove layout file fits every run (isapf/page/).
METRICS_ALIAS, EVENTS_ALIAS = "metrics", "events"
#: Control verbs the view offers as Foxglove services (with --control), and the read-only one.
CONTROL_VERBS = ("pause", "resume", "stop")
#: Events kept between two publishing rounds; older ones are dropped (and counted).
MAX_EVENTS = 256
#: Agents the view keeps state for before it knows the scenario.
MAX_AGENTS = 4096


class Mailbox:
    """Latest-wins hand-over from Zenoh's callbacks to the publishing thread.

    `put` keeps only the newest payload of each key (an overwritten one is a dropped frame);
    events queue up to `MAX_EVENTS`. Both are O(1) under a lock and never block for long.
    """

    def __init__(self, max_events: int = MAX_EVENTS) -> None:
        self._lock = threading.Lock()
        self._latest: dict[str, tuple[bytes, int]] = {}
        self._events: deque[tuple[str, bytes, int]] = deque(maxlen=max_events)
        self.dropped: Counter[str] = Counter()
        self.received = 0

    def put(self, key: str, payload: bytes, ns: int) -> None:
        with self._lock:
            self.received += 1
            if key in self._latest:
                self.dropped[key.rsplit("/", 1)[-1]] += 1
            self._latest[key] = (payload, ns)

    def put_event(self, key: str, payload: bytes, ns: int) -> None:
        with self._lock:
            self.received += 1
            if len(self._events) == self._events.maxlen:
                self.dropped["event"] += 1
            self._events.append((key, payload, ns))

    def take(self) -> list[tuple[str, bytes, int]]:
        """Everything waiting, oldest first (events by arrival, then the newest of each key)."""
        with self._lock:
            latest, self._latest = self._latest, {}
            events = list(self._events)
            self._events.clear()
        items = events + [(k, p, ns) for k, (p, ns) in latest.items()]
        items.sort(key=lambda it: it[2])
        return items


@dataclass
class Output:
    """One Foxglove-bound message: topic, schema kind (a protocol type, "metrics" or
    "scene"), JSON bytes and log time."""

    topic: str
    kind: str
    data: bytes
    ns: int


@dataclass
class LiveState:
    """Turns protocol messages into the recording's topics: the message itself, the scene
    (record's scene builder) and the metrics (CRB of the truth; RMSE of this run's estimates,
    sqrt(sum |p - p_hat|^2 / Na) over the agents that reported that step)."""

    swarm: str
    scenario: dict[str, Any] | None = None
    path_every: int = 25
    max_path_points: int = 250
    rejects: Rejects = field(default_factory=lambda: Rejects(log))
    counts: Counter[str] = field(default_factory=Counter)
    step: int = -1

    def __post_init__(self) -> None:
        from isapf.record import _Scene

        self._scene = _Scene(self.scenario, self.path_every, self.max_path_points)
        self._truths: dict[int, dict[str, Any]] = {}  # recent truths by step
        self._reports: dict[str, dict[str, Any]] = {}  # newest report by agent
        self._metric_step = -1

    def set_scenario(self, scenario: dict[str, Any]) -> None:
        """The run's scenario (from the world's config): anchors, waypoints, obstacles."""
        from isapf.record import _Scene

        self.scenario = scenario
        old = self._scene
        self._scene = _Scene(scenario, self.path_every, self.max_path_points)
        self._scene.paths = old.paths  # keep the paths drawn so far
        self._scene.path_state = old.path_state

    def _known(self, aid: str) -> bool:
        """An agent of the scenario (before it is known: one of the first MAX_AGENTS seen), so
        that forged ids cannot grow the view's state without bound."""
        agents = (self.scenario or {}).get("agents")
        if isinstance(agents, list):
            return any(isinstance(a, dict) and str(a.get("id")) == aid for a in agents)
        return aid in self._reports or len(self._reports) < MAX_AGENTS

    @property
    def metrics_topic(self) -> str:
        return f"isapf/{self.swarm}/world/metrics"

    def handle(
        self, key: str, payload: bytes, ns: int, wants: Callable[[str, str], bool] | None = None
    ) -> list[Output]:
        """Decode (a malformed message is counted and dropped) and derive the outputs; only
        those of topics that `wants(topic, kind)` (someone subscribed), but the scene's state
        (the paths) follows every truth message all the same."""
        from isapf.record import SCENE_TOPIC, dumps

        try:
            m = decode(payload, max_size=MAX_PAYLOAD)
        except BadMessage as e:
            self.rejects.add(e, key)
            return []
        kind = m["type"]
        if kind in ("report", "obs") and not self._known(str(m["id"])):
            self.rejects.add(BadMessage("unknown_agent", f"id={str(m['id'])[:40]!r}"), key)
            return []
        want = wants or (lambda _t, _k: True)
        self.counts[kind] += 1
        topics = [key] if want(key, kind) else []
        if kind == "event" and want(EVENTS_ALIAS, kind):
            topics.append(EVENTS_ALIAS)
        data = dumps(m) if topics else b""
        out = [Output(t, kind, data, ns) for t in topics]
        scene = want(SCENE_TOPIC, "scene")
        upd = self._scene.update(kind, m, ns) if scene or kind == "truth" else None
        if scene and upd is not None and upd["entities"]:
            out.append(Output(SCENE_TOPIC, "scene", dumps(upd), ns))
        if kind == "truth":
            self.step = max(self.step, int(m["step"]))
            self._truths[int(m["step"])] = m
            for s in [s for s in self._truths if s < self.step - 64]:
                del self._truths[s]
        elif kind == "report":
            self._reports[str(m["id"])] = m
        if kind in ("truth", "report") and (
            want(self.metrics_topic, "metrics") | want(METRICS_ALIAS, "metrics")
        ):
            met = self._metrics(ns)
            if met is not None:
                mdata = dumps(met)
                if want(self.metrics_topic, "metrics"):
                    out.append(Output(self.metrics_topic, "metrics", mdata, ns))
                if want(METRICS_ALIAS, "metrics"):
                    out.append(Output(METRICS_ALIAS, "metrics", mdata, ns))
        return out

    def _metrics(self, ns: int) -> dict[str, Any] | None:
        """The newest step with both a truth and reports from every agent it lists."""
        steps = {int(r["step"]) for r in self._reports.values()}
        for s in sorted(steps, reverse=True):
            if s <= self._metric_step or s not in self._truths:
                continue
            t = self._truths[s]
            se, n = 0.0, len(t["ids"])
            for aid, p in zip(t["ids"], t["pos"]):
                r = self._reports.get(str(aid))
                if r is None or int(r["step"]) != s:
                    break
                se += (float(r["est"][0]) - p[0]) ** 2 + (float(r["est"][1]) - p[1]) ** 2
            else:
                self._metric_step = s
                rmse = math.sqrt(se / n) if n and math.isfinite(se) else None
                return {"type": "metrics", "step": s, "crb": t["crb"], "rmse": rmse}
        return None


class FoxgloveServer:
    """The Foxglove SDK's WebSocket server, with a channel per topic made on first use, and
    the control plane as services (`ctl/status`, and with control `ctl/pause|resume|stop`).

    The SDK listens on loopback at a port of its own; clients reach it through the front door
    (isapf/view_ws.py) on `host:port`, which accepts both subprotocols, checks `token` and
    serves TLS when given a certificate and key (PEM)."""

    def __init__(
        self,
        *,
        host: str,
        port: int,
        name: str,
        ctl: Callable[[str], bytes] | None = None,
        control: bool = False,
        backlog: int = 64,
        token: str | None = None,
        tls: tuple[bytes, bytes] | None = None,
    ) -> None:
        import foxglove
        from foxglove.websocket import Capability

        from isapf.view_ws import FrontDoor, server_ssl_context

        self._fx = foxglove
        self.ctx = foxglove.Context()
        self._channels: dict[str, Any] = {}
        self.verbs: tuple[str, ...] = ()
        services = []
        if ctl is not None:
            self.verbs = ("status", *(CONTROL_VERBS if control else ()))
            services = [self._service(v, ctl) for v in self.verbs]
        self.server = foxglove.start_server(
            name=name,
            host="127.0.0.1",
            port=0,
            context=self.ctx,
            capabilities=[Capability.Services] if services else [],
            supported_encodings=["json"],
            services=services or None,
            message_backlog_size=backlog,
        )
        self.sdk_port = int(self.server.port)
        self.tls = tls is not None
        try:
            self.door = FrontDoor(
                host,
                port,
                self.sdk_port,
                token=token,
                ssl_context=server_ssl_context(*tls) if tls is not None else None,
            )
        except BaseException:
            self.server.stop()
            raise
        self.port = self.door.port
        self.sent = 0
        # the layout file's topics, advertised from the start (the others on first use)
        from isapf.record_consts import SCENE_TOPIC

        for topic, kind in ((SCENE_TOPIC, "scene"), (METRICS_ALIAS, "metrics")):
            self._channel(topic, kind)
        self._channel(EVENTS_ALIAS, "event")

    def url(self, host: str) -> str:
        """The endpoint's URL for Foxglove (with the token when there is one)."""
        from urllib.parse import quote

        tok = f"/?token={quote(self.door.token)}" if self.door.token else ""
        return f"{'wss' if self.tls else 'ws'}://{host}:{self.port}{tok}"

    def _service(self, verb: str, ctl: Callable[[str], bytes]) -> Any:
        from foxglove import MessageSchema, Schema, Service, ServiceSchema

        def schema(name: str, body: dict[str, Any]) -> Any:
            data = json.dumps(body).encode()
            return MessageSchema(
                encoding="json", schema=Schema(name=name, encoding="jsonschema", data=data)
            )

        req = schema("isapf.CtlRequest", {"type": "object", "properties": {}})
        resp = schema(
            "isapf.CtlReply",
            {"type": "object", "properties": {"ok": {"type": "boolean"}, "state": {}}},
        )

        def handler(_request: Any) -> bytes:
            if verb not in self.verbs:  # never offered: refused, whatever the client sends
                raise RuntimeError(f"ctl/{verb} is not offered by this view")
            return ctl(verb)

        return Service(
            f"ctl/{verb}",
            schema=ServiceSchema(f"isapf.Ctl{verb.capitalize()}", request=req, response=resp),
            handler=handler,
        )

    def _channel(self, topic: str, kind: str) -> Any:
        ch = self._channels.get(topic)
        if ch is None:
            from isapf.record import known_types, message_schema, scene_update_schema

            if kind == "scene":
                schema = scene_update_schema()
            elif kind in known_types():
                schema = message_schema(kind)
            else:
                schema = None
            ch = self._fx.Channel(topic, schema=schema, message_encoding="json", context=self.ctx)
            self._channels[topic] = ch
        return ch

    def wants(self, topic: str, kind: str) -> bool:
        """Whether a client subscribed to `topic` (its channel is advertised on first ask)."""
        return bool(self._channel(topic, kind).has_sinks())

    def log(self, o: Output) -> None:
        self._channel(o.topic, o.kind).log(o.data, log_time=o.ns)
        self.sent += 1

    def stop(self) -> None:
        self.door.stop()
        self.server.stop()


class Pump:
    """The publishing thread: takes what the mailbox holds, at most `max_rate` times a second,
    and logs the outputs of subscribed topics to the server (no client: little work)."""

    def __init__(
        self, box: Mailbox, state: LiveState, server: FoxgloveServer, max_rate: float = 30.0
    ) -> None:
        self.box, self.state, self.server = box, state, server
        self.period = 1.0 / max(max_rate, 0.1)
        self.stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="view-pump", daemon=True)
        self.config_source: Callable[[], dict[str, Any] | None] | None = None

    def start(self) -> Pump:
        self._thread.start()
        return self

    def _loop(self) -> None:
        last_cfg = 0.0
        while not self.stop.is_set():
            t0 = time.monotonic()
            if (
                self.state.scenario is None
                and self.config_source is not None
                and t0 - last_cfg > 1.0
            ):
                last_cfg = t0
                try:
                    scen = self.config_source()
                except Exception as e:  # the world is not up yet, or gone
                    log.debug("config: %s", e)
                    scen = None
                if scen is not None:
                    self.state.set_scenario(scen)
            self.round()
            self.stop.wait(max(0.0, self.period - (time.monotonic() - t0)))

    def round(self) -> int:
        """One publishing round; returns how many messages went out."""
        n = 0
        for key, payload, ns in self.box.take():
            for o in self.state.handle(key, payload, ns, self.server.wants):
                try:
                    self.server.log(o)
                    n += 1
                except Exception as e:  # a closed server at shutdown
                    log.debug("log %s: %s", o.topic, e)
        return n

    def join(self, timeout: float = 5.0) -> None:
        self.stop.set()
        self._thread.join(timeout)


# -- the swarm side ---------------------------------------------------------------------------


class SwarmFeed:
    """The observer's Zenoh session: subscriptions that fill a Mailbox, config and control
    queries. Read-only: it declares no publisher, queryable or liveliness token."""

    def __init__(self, session: Any, swarm: str, box: Mailbox, *, links: bool = True) -> None:
        from isapf.protocol import Keys

        self.session = session
        self.keys = Keys(swarm)
        self.box = box
        k = self.keys
        self._subs = [
            session.declare_subscriber(k.truth, self._latest),
            session.declare_subscriber(f"{k.prefix}/agent/*/report", self._latest),
            session.declare_subscriber(k.event, self._event),
        ]
        if links:
            self._subs.append(session.declare_subscriber(f"{k.prefix}/agent/*/obs", self._latest))

    def _latest(self, sample: Any) -> None:
        self.box.put(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())

    def _event(self, sample: Any) -> None:
        self.box.put_event(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())

    def scenario(self) -> dict[str, Any] | None:
        """The run's scenario, asked from the world's config queryable (None: no answer)."""
        for reply in self.session.get(f"{self.keys.prefix}/world/config", timeout=1.0):
            if reply.ok is None:
                continue
            try:
                m = decode(reply.ok.payload.to_bytes(), "config")
            except BadMessage as e:
                log.warning("bad config reply: %s", e)
                continue
            scen = m.get("scenario")
            if isinstance(scen, dict):
                return scen
        return None

    def ctl(self, verb: str) -> bytes:
        """Ask the world's control queryable; its JSON reply, or raise with its error."""
        replies = list(self.session.get(self.keys.ctl(verb), payload=b"{}", timeout=3.0))
        if not replies:
            raise RuntimeError(f"no world answered on {self.keys.ctl(verb)}")
        r = replies[0]
        if r.ok is not None:
            return bytes(r.ok.payload.to_bytes())
        err = r.err.payload.to_bytes().decode(errors="replace") if r.err else "?"
        raise RuntimeError(err)

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception as e:
                log.debug("undeclare: %s", e)


# -- a recording as the source ------------------------------------------------------------------


def feed_recording(
    path: Any, box: Mailbox, *, speed: float, stop: threading.Event, swarm: str | None = None
) -> int:
    """Hand a recording's protocol messages to the mailbox at the recorded pace (`speed` x;
    0 = as fast as possible), the same way a live swarm's reach it; returns how many."""
    from isapf.record import iter_messages

    t_first: int | None = None
    wall0 = time.monotonic()
    n = 0
    for topic, msg, t_ns in iter_messages(path):
        if stop.is_set():
            break
        if not topic.startswith("isapf/") or not isinstance(msg, dict):
            continue
        kind = msg.get("type")
        if kind not in ("truth", "report", "obs", "event"):
            continue
        if swarm:
            parts = topic.split("/", 2)
            topic = f"isapf/{swarm}/{parts[2]}" if len(parts) == 3 else topic
        if t_first is None:
            t_first = t_ns
        if speed > 0:
            delay = wall0 + (t_ns - t_first) / 1e9 / speed - time.monotonic()
            if delay > 0 and stop.wait(delay):
                break
        m = dict(msg)
        m.pop("v", None)
        try:
            payload = encode(m)
        except Exception:
            continue  # not re-encodable: skipped like any malformed record
        now = time.time_ns()
        (box.put_event if kind == "event" else box.put)(topic, payload, now)
        n += 1
    return n
