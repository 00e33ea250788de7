"""The wire protocol: msgpack maps, versioned, validated on decode (README "Protocol").

Every message is a map with `v` (the protocol version) and `type`. `decode` checks the
version, the type's required fields, their types, vector shapes and finiteness, and string
sizes; anything else raises `BadMessage` with a short `kind` that nodes count (`Rejects`) and
log once per kind. Keys (all under `isapf/<swarm>/`) are built by `Keys`.
"""

from __future__ import annotations

import argparse
import logging
import math
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, replace
from typing import Any

import msgpack

from isapf import options as opt_table

VERSION = 1
#: Payloads above this are dropped unread (a hostile "huge payload").
MAX_PAYLOAD = 1 << 20
MAX_LINKS = 4096
MAX_STR = 256
#: At most this many kinds in a node's `malformed` counts (a report's or a beacon's).
MAX_KINDS = 64
#: Well-typed but impossible values are refused (kind `out_of_range`): any number beyond
#: MAX_ABS (a -1e308 or a 2**70 is no variance, information or force either), a position
#: (m) beyond MAX_COORD, a power (dB) beyond MAX_DB, a step beyond MAX_STEP (the table's
#: largest max_steps: a step 10^9 ahead is no step of any run).
MAX_ABS = 1e15
MAX_COORD = 1e6
MAX_DB = 1e3
MAX_STEP = int(opt_table.BY_NAME["max_steps"].hi or 10_000_000)

log = logging.getLogger("isapf.protocol")

#: Keys of the messages a `drop` fault draws for (rng.drop: seed, step, node, message).
MSG_REPORT = 0
MSG_BEACON = 1


class BadMessage(ValueError):
    """A message that is dropped; `kind` says why (counted per kind)."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind}: {detail}")
        self.kind = kind
        self.detail = detail


# -- field checkers ---------------------------------------------------------------------------


def _num(v: Any, name: str, bound: float = MAX_ABS) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise BadMessage("bad_type", f"{name}: expected a number, got {type(v).__name__}")
    if isinstance(v, int) and not -bound <= v <= bound:
        raise BadMessage("out_of_range", f"{name}: {v} beyond {bound:g}")
    f = float(v)
    if not math.isfinite(f):
        raise BadMessage("non_finite", f"{name}: {v!r}")
    if not -bound <= f <= bound:
        raise BadMessage("out_of_range", f"{name}: {f:g} beyond {bound:g}")
    return f


def _db(v: Any, name: str) -> float:
    """A power or an RSS sample, dB."""
    return _num(v, name, MAX_DB)


def _step(v: Any, name: str) -> int:
    """A step (or a count of steps): at most MAX_STEP."""
    return _int(v, name, 0, MAX_STEP)


def _int(v: Any, name: str, lo: int = 0, hi: int = 1 << 62) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise BadMessage("bad_type", f"{name}: expected an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise BadMessage("out_of_range", f"{name}: {v} not in [{lo}, {hi}]")
    return v


def _str(v: Any, name: str) -> str:
    if not isinstance(v, str):
        raise BadMessage("bad_type", f"{name}: expected a string, got {type(v).__name__}")
    if len(v) > MAX_STR:
        raise BadMessage("too_long", f"{name}: {len(v)} characters")
    return v


def _bool(v: Any, name: str) -> bool:
    if not isinstance(v, bool):
        raise BadMessage("bad_type", f"{name}: expected true/false, got {type(v).__name__}")
    return v


def _vec(v: Any, name: str, n: int, bound: float = MAX_ABS) -> list[float]:
    if not isinstance(v, list | tuple) or len(v) != n:
        raise BadMessage("bad_shape", f"{name}: expected {n} numbers")
    return [_num(x, f"{name}[{i}]", bound) for i, x in enumerate(v)]


def _nonneg(v: Any, name: str) -> float:
    f = _num(v, name)
    if f < 0:
        raise BadMessage("out_of_range", f"{name}: {f} < 0")
    return f


def _opt(check: Callable[[Any, str], Any]) -> Callable[[Any, str], Any]:
    def inner(v: Any, name: str) -> Any:
        return None if v is None else check(v, name)

    return inner


def _map(
    spec: dict[str, Callable[[Any, str], Any]], optional: tuple[str, ...] = ()
) -> Callable[[Any, str], dict[str, Any]]:
    def inner(v: Any, name: str) -> dict[str, Any]:
        if not isinstance(v, dict):
            raise BadMessage("bad_type", f"{name}: expected a map")
        return _check_fields(v, spec, optional, name)

    return inner


def _check_fields(
    msg: dict[str, Any],
    spec: dict[str, Callable[[Any, str], Any]],
    optional: tuple[str, ...],
    where: str,
) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, check in spec.items():
        if k not in msg:
            if k in optional:
                continue
            raise BadMessage("missing_field", f"{where}.{k}")
        out[k] = check(msg[k], f"{where}.{k}")
    return out


def _vec2(x: Any, n: str) -> list[float]:
    return _vec(x, n, 2)


def _pos2(x: Any, n: str) -> list[float]:
    """A position [x, y], m (or a displacement): within MAX_COORD."""
    return _vec(x, n, 2, MAX_COORD)


def _vec3(x: Any, n: str) -> list[float]:
    return _vec(x, n, 3)


_link_fields = _map(
    {
        "tx": _str,
        "kind": _str,
        "rss": _db,
        "pos": _pos2,
        "var": _nonneg,
        "info": _vec3,
        "seq": _int,
    },
    optional=("info", "var", "seq"),
)


def _link(v: Any, name: str) -> dict[str, Any]:
    m = _link_fields(v, name)
    if m["kind"] not in ("anchor", "agent"):
        raise BadMessage("bad_value", f"{name}.kind: {m['kind']!r}")
    return m


def _links(v: Any, name: str) -> list[dict[str, Any]]:
    if not isinstance(v, list):
        raise BadMessage("bad_type", f"{name}: expected a list")
    if len(v) > MAX_LINKS:
        raise BadMessage("too_long", f"{name}: {len(v)} links")
    return [_link(x, f"{name}[{i}]") for i, x in enumerate(v)]


def _any(x: Any, n: str) -> Any:
    return x


def _option(name: str) -> Callable[[Any, str], Any]:
    """A field that is the table's option `name` (isapf/options.py): its type and range."""
    row = opt_table.BY_NAME[name]

    def check(v: Any, n: str) -> Any:
        try:
            return opt_table.check(row, v, n)
        except opt_table.UsageError as e:
            raise BadMessage("bad_option", str(e)) from None

    return check


def _options(v: Any, name: str) -> dict[str, Any]:
    """The method's options: known keys only, each in its range (isapf/options.py)."""
    try:
        return opt_table.Options.from_dict(v, where=name).to_dict()
    except opt_table.UsageError as e:
        raise BadMessage("bad_option", str(e)) from None


def _ids(v: Any, name: str) -> list[str]:
    if not isinstance(v, list) or len(v) > MAX_LINKS:
        raise BadMessage("bad_type", f"{name}: expected a list of ids")
    return [_str(x, f"{name}[{i}]") for i, x in enumerate(v)]


def _points(v: Any, name: str) -> list[list[float]]:
    if not isinstance(v, list) or len(v) > MAX_LINKS:
        raise BadMessage("bad_type", f"{name}: expected a list of points")
    return [_pos2(x, f"{name}[{i}]") for i, x in enumerate(v)]


def _counts(v: Any, name: str) -> dict[str, int]:
    if not isinstance(v, dict):
        raise BadMessage("bad_type", f"{name}: expected a map of kind -> count")
    if len(v) > MAX_KINDS:
        raise BadMessage("too_long", f"{name}: {len(v)} kinds")
    return {_str(k, f"{name} key"): _int(n, f"{name}.{k}") for k, n in v.items()}


#: A node's own dropped-message counts, cumulative since its process started (the world sums
#: them over a node's incarnations: a restarted process counts from zero).
_malformed = _map({"incarnation": _int, "counts": _counts})


# -- message types ----------------------------------------------------------------------------
# One table (`MESSAGES`) holds, per message type, its key, publisher -> subscribers and, per
# field, its validator, its JSON Schema fragment (with the description) and its README note;
# `SPECS` (the validators), the recordings' JSON Schemas (isapf/record_schemas.py) and the
# README's protocol table (`markdown_table`) are derived from it.


def _jnum(desc: str) -> dict[str, Any]:
    return {"type": "number", "description": desc}


def _jnonneg(desc: str) -> dict[str, Any]:
    return {"type": "number", "description": desc, "minimum": 0}


def _jint(desc: str, minimum: int | None = 0) -> dict[str, Any]:
    s: dict[str, Any] = {"type": "integer", "description": desc}
    if minimum is not None:
        s["minimum"] = minimum
    return s


def _jstr(desc: str) -> dict[str, Any]:
    return {"type": "string", "maxLength": MAX_STR, "description": desc}


def _jbool(desc: str) -> dict[str, Any]:
    return {"type": "boolean", "description": desc}


def _jvec(n: int, desc: str) -> dict[str, Any]:
    return {
        "type": "array",
        "items": {"type": "number"},
        "minItems": n,
        "maxItems": n,
        "description": desc,
    }


def _jobj(props: dict[str, Any], required: list[str], desc: str) -> dict[str, Any]:
    return {
        "type": "object",
        "description": desc,
        "properties": props,
        "required": required,
        "additionalProperties": True,
    }


def _jany(desc: str) -> dict[str, Any]:
    return {"description": desc}


@dataclass(frozen=True)
class Field:
    """One field of a message: its validator, its JSON Schema fragment (with its description),
    whether it may be left out, and its note in the README's protocol table."""

    check: Callable[[Any, str], Any]
    schema: dict[str, Any]
    optional: bool = False
    note: str = ""

    @property
    def description(self) -> str:
        return str(self.schema.get("description", ""))


@dataclass(frozen=True)
class Message:
    """One message type: its key (under isapf/<swarm>/), publisher -> subscribers, schema
    title and description, and its fields in wire order."""

    key: str
    route: str
    title: str
    description: str
    fields: dict[str, Field]
    note: str = ""
    #: roles that put it (on their own `<role>/<id>` where the key has them): the router's
    #: ACL (isapf/acl.py) is generated from these three
    senders: tuple[str, ...] = ()
    #: roles it is delivered to (agents and anchors: on their own `<id>` only)
    receivers: tuple[str, ...] = ()
    #: a queryable's: roles that may ask it (agents and anchors: their own `<id>` only)
    askers: tuple[str, ...] = ()


def _fd(
    check: Callable[[Any, str], Any],
    schema: dict[str, Any],
    note: str = "",
    *,
    optional: bool = False,
) -> Field:
    return Field(check, schema, optional, note)


_MALFORMED_SCHEMA = _jobj(
    {
        "incarnation": _jint("the sending process's incarnation (as in its hello)"),
        "counts": {
            "type": "object",
            "additionalProperties": {"type": "integer", "minimum": 0},
            "maxProperties": MAX_KINDS,
            "description": "messages this process dropped, per kind, since it started",
        },
    },
    ["incarnation", "counts"],
    "the sender's own dropped-message counts (sent once it has dropped one)",
)
_INFO = "own anchor Fisher information at the estimate [Fxx, Fxy, Fyy], m^-2"
_LINK_SCHEMA = _jobj(
    {
        "tx": _jstr("transmitter id (an anchor or a neighbour agent)"),
        "kind": {"enum": ["anchor", "agent"], "description": "transmitter kind"},
        "rss": _jnum("received signal strength sample, dB (Eq. 1, errata 1)"),
        "pos": _jvec(2, "transmitter's beaconed position [x, y], m"),
        "var": _jnonneg("transmitter's position variance (covariance trace), m^2"),
        "info": _jvec(3, "neighbour's " + _INFO),
        "seq": _jint("transmitter's beacon sequence number"),
    },
    ["tx", "kind", "rss", "pos"],
    "one link the channel let through this step",
)

#: Schema fragments of the run options the config message carries (`_option` validates them).
_OPTION_SCHEMAS: dict[str, dict[str, Any]] = {
    "seed": _jint("run seed"),
    "z_is": _jnum("information-seeking weight z_is (Eq. 20), dimensionless"),
    "mode": _jstr("timing: lockstep or realtime"),
}


def _option_field(o: opt_table.Opt) -> Field:
    return _fd(_option(o.name), _OPTION_SCHEMAS.get(o.name) or _jany(o.help))


MESSAGES: dict[str, Message] = {
    "hello": Message(
        "hello/<role>/<id>",
        "every node → world",
        "isapf.Hello",
        "a node announces itself (role, id, process)",
        {
            "role": _fd(_str, _jstr("node role: world, agent, anchor, recorder, ctl ...")),
            "id": _fd(_str, _jstr("node id")),
            "pid": _fd(_int, _jint("operating-system process id")),
            "host": _fd(_str, _jstr("host name"), optional=True),
            "version": _fd(_str, _jstr("isapf version of the node"), optional=True),
            "incarnation": _fd(_int, _jint("restart counter of the node"), optional=True),
        },
    ),
    "beacon": Message(
        "anchor/<id>/beacon",
        "anchor → world",
        "isapf.Beacon",
        "an anchor's beacon: its surveyed position",
        {
            "id": _fd(_str, _jstr("anchor id")),
            "pos": _fd(_pos2, _jvec(2, "surveyed position [x, y], m"), "[x, y]"),
            "P0": _fd(
                _db,
                _jnum("received power at the reference distance d0, dB"),
                "(received power at d0, dB)",
                optional=True,
            ),
            "seq": _fd(_int, _jint("beacon sequence number")),
            "malformed": _fd(_malformed, _MALFORMED_SCHEMA, optional=True),
        },
    ),
    "obs": Message(
        "agent/<id>/obs",
        "world → that agent",
        "isapf.Obs",
        "world -> agent: one step's measurements for one agent",
        {
            "id": _fd(_str, _jstr("receiving agent id")),
            "step": _fd(_step, _jint("lockstep step t")),
            "links": _fd(
                _links,
                {
                    "type": "array",
                    "items": _LINK_SCHEMA,
                    "maxItems": MAX_LINKS,
                    "description": "links heard this step (range, faults)",
                },
                "[{`tx`, `kind` anchor\\|agent, `rss` dB, `pos` [x, y], `var` m², "
                "`info` [Fxx, Fxy, Fyy] (agents), `seq`}]",
            ),
            "true_pos": _fd(
                _opt(_pos2),
                {
                    "type": ["array", "null"],
                    "items": {"type": "number"},
                    "minItems": 2,
                    "maxItems": 2,
                    "description": "agent's true position [x, y], m ('true positions' runs only)",
                },
                "[x, y] (true-position runs only)",
                optional=True,
            ),
            "run": _fd(_str, _jstr("run id"), optional=True),
            "tok": _fd(
                _int,
                _jint("the step's token (isapf/tokens.py): ties the message to its step"),
                optional=True,
            ),
        },
    ),
    "report": Message(
        "agent/<id>/report",
        "agent → world, recorder",
        "isapf.Report",
        "agent -> world: estimate, command and mission state for step t (also its beacon)",
        {
            "id": _fd(_str, _jstr("agent id")),
            "step": _fd(_step, _jint("lockstep step t")),
            "est": _fd(_pos2, _jvec(2, "position estimate [x, y] at step t, m"), "[x, y]"),
            "var": _fd(_nonneg, _jnonneg("estimate variance (covariance trace), m^2")),
            "u": _fd(
                _pos2,
                _jvec(2, "command u(t) = mu (f_a + f_r + f_is) (Eq. 5), m per step"),
                "[ux, uy] m/step",
            ),
            "wp": _fd(
                _int,
                _jint("index of the current waypoint (= waypoints reached)"),
                "(waypoints reached)",
            ),
            "done": _fd(_bool, _jbool("mission completed")),
            "beacon": _fd(
                _map({"pos": _pos2, "var": _nonneg, "info": _vec3}),
                _jobj(
                    {
                        "pos": _jvec(2, "predicted position for step t+1 (est + u), m"),
                        "var": _jnonneg("its variance, m^2"),
                        "info": _jvec(3, _INFO),
                    },
                    ["pos", "var", "info"],
                    "what neighbours receive with this agent's signal at step t+1",
                ),
                "{`pos` (est+u), `var`, `info`}",
            ),
            "forces": _fd(
                _map({"a": _vec2, "r": _vec2, "is": _vec2}),
                _jobj(
                    {
                        "a": _jvec(2, "attractive force f_a (Eq. 7), dimensionless (x z_a)"),
                        "r": _jvec(2, "repulsive force f_r (Eq. 9-10), dimensionless (x z_r)"),
                        "is": _jvec(2, "information-seeking force f_is (Eq. 20), |f_is| = z_is"),
                    },
                    ["a", "r", "is"],
                    "the three IS-APF forces at step t",
                ),
                "{`a`, `r`, `is`}",
                optional=True,
            ),
            "track": _fd(
                _map({"cov": _vec3, "cusum": _nonneg, "restarts": _int}, ("restarts",)),
                _jobj(
                    {
                        "cov": _jvec(3, "the estimate's covariance [xx, xy, yy], m^2"),
                        "cusum": _jnonneg("the filter's divergence statistic"),
                        "restarts": _jint("the filter's restarts from the fix so far"),
                    },
                    ["cov", "cusum"],
                    "the tracking filter's state (--filter ekf only)",
                ),
                "{`cov`, `cusum`, `restarts`} (`--filter ekf`)",
                optional=True,
            ),
            "refs": _fd(
                _int,
                _jint("references (anchors and neighbours) used by the estimator"),
                optional=True,
            ),
            "determined": _fd(
                _bool,
                _jbool("ranges alone fixed the estimate (>= 3 references)"),
                optional=True,
            ),
            "done_step": _fd(
                lambda x, n: _int(x, n, -1, MAX_STEP),
                _jint("step at which the mission was completed, -1 if not", -1),
                optional=True,
            ),
            "run": _fd(_str, _jstr("run id"), optional=True),
            "malformed": _fd(_malformed, _MALFORMED_SCHEMA, optional=True),
            "incarnation": _fd(
                _int, _jint("the sending process's incarnation (as in its hello)"), optional=True
            ),
            "tok": _fd(
                _int,
                _jint("the step's token (isapf/tokens.py): ties the message to its step"),
                optional=True,
            ),
        },
    ),
    "truth": Message(
        "world/truth",
        "world → observers",
        "isapf.Truth",
        "world -> observers: ground truth of step t",
        {
            "step": _fd(_step, _jint("lockstep step t")),
            "ids": _fd(
                _ids, {"type": "array", "items": _jstr("agent id"), "description": "agent ids"}
            ),
            "pos": _fd(
                _points,
                {
                    "type": "array",
                    "items": _jvec(2, "true position [x, y], m"),
                    "description": "true positions, in the order of `ids`, m",
                },
                "[[x, y]...]",
            ),
            "crb": _fd(
                _num,
                _jnum("RMS position error bound sqrt(tr(CRB) / Na) at the true positions, m"),
                "(RMS bound, m)",
            ),
            "links": _fd(_int, _jint("number of links the channel let through"), optional=True),
            "run": _fd(_str, _jstr("run id"), optional=True),
            "tok": _fd(
                _int,
                _jint("the step's token (isapf/tokens.py): ties the message to its step"),
                optional=True,
            ),
        },
    ),
    "event": Message(
        "world/event",
        "world → observers",
        "isapf.Event",
        "world -> observers: something happened (fault_start, fault_end, node_lost ...)",
        {
            "step": _fd(_step, _jint("step at which it happened")),
            "kind": _fd(_str, _jstr("event kind")),
            "node": _fd(_str, _jstr("node concerned"), optional=True),
            "detail": _fd(_any, _jany("kind-specific detail (fault events: {id})"), optional=True),
            "t": _fd(
                _num, _jnum("wall-clock time, s since the Unix epoch"), "(unix s)", optional=True
            ),
            "tok": _fd(
                _int,
                _jint("the step's token (isapf/tokens.py): ties the message to its step"),
                optional=True,
            ),
        },
    ),
    "result": Message(
        "world/result",
        "world → launcher/recorder (also a queryable)",
        "isapf.Result",
        "world -> observers: the run's summary (summary.json)",
        {
            "summary": _fd(
                _any,
                {"type": "object", "description": "the run summary"},
                ": the world's part of summary.json, with the ground truth",
            )
        },
    ),
    "config": Message(
        "world/config/<id>",
        "world → that node (a queryable; `world/config`: observers)",
        "isapf.Config",
        "world -> a node: the run's configuration and its own state (never the seed)",
        {
            "run": _fd(_str, _jstr("run id")),
            "scenario": _fd(
                _any, {"type": "object", "description": "the scenario (Scenario.to_dict)"}
            ),
            "options": _fd(
                _options, {"type": "object", "description": "the run options (Options.to_dict)"}
            ),
            # the run's options an agent takes from the world (isapf/options.py: z_is, mode;
            # never the seed), each checked against the table
            **{o.name: _option_field(o) for o in opt_table.RUN if o.agent},
            "step": _fd(_step, _jint("step the run is at")),
            "waypoints": _fd(
                _any,
                _jany("waypoints changed since the start, per agent, m"),
                optional=True,
            ),
            "resume": _fd(
                _any,
                _jany("what a restarted node resumes from"),
                "(a restarted agent's last report)",
                optional=True,
            ),
            "rate": _fd(_nonneg, _jany("realtime tick rate, Hz"), optional=True),
            "busy_s": _fd(
                _nonneg,
                _jany("how often a slow agent says it is still computing, s"),
                optional=True,
            ),
            "tok_key": _fd(
                _str,
                _jany("the run's step-token key, hex (isapf/tokens.py)"),
                optional=True,
            ),
        },
    ),
    "mission": Message(
        "agent/<id>/mission",
        "world → agent",
        "isapf.Mission",
        "control plane: new waypoints for one agent",
        {
            "id": _fd(_str, _jstr("agent id")),
            "waypoints": _fd(
                _points,
                {
                    "type": "array",
                    "items": _jvec(2, "waypoint [x, y], m"),
                    "description": "the agent's new waypoints, m",
                },
                "[[x, y]...]",
            ),
            "step": _fd(_step, _jint("step from which they apply")),
            "tok": _fd(
                _int,
                _jint("the step's token (isapf/tokens.py): ties the message to its step"),
                optional=True,
            ),
        },
        "(realtime `ctl waypoints`)",
    ),
    # agent -> world: "I hold step `step`'s observation and am still computing" (a slow agent
    # is waited for in lockstep; a silent one is a missed step)
    "busy": Message(
        "agent/<id>/busy",
        "agent → world",
        "isapf.Busy",
        "agent -> world: it holds step `step`'s observation and is still computing",
        {
            "id": _fd(_str, _jany("agent id")),
            "step": _fd(_step, _jany("the step whose observation it holds")),
            "run": _fd(_str, _jany("run id")),
            "tok": _fd(_int, _jany("that step's token"), optional=True),
        },
        ": still computing step `step` (every `busy_s` while it holds an unanswered observation)",
    ),
    "fault": Message(
        "fault/<role>/<id>",
        "world → node",
        "isapf.Fault",
        "world -> node: start (or end) a network fault at this node",
        {
            "fault_id": _fd(_str, _jany("fault id (as in the plan)")),
            "kind": _fd(
                _str,
                _jany("fault kind: delay, drop, slow, partition"),
                "delay\\|drop\\|slow\\|partition",
            ),
            "duration_s": _fd(
                _opt(_nonneg),
                _jany("realtime: how long it lasts, s (null: to the end)"),
                optional=True,
            ),
            "delay_ms": _fd(_nonneg, _jany("delay and slow: added delay, ms"), optional=True),
            "probability": _fd(
                _nonneg, _jany("drop: probability of dropping a message"), optional=True
            ),
            "step": _fd(_step, _jany("lockstep: the first step it applies to"), optional=True),
            "steps": _fd(
                _opt(_step),
                _jany("lockstep: how many steps it lasts (null: to the end)"),
                "(lockstep: it lasts steps)",
                optional=True,
            ),
            "lockstep": _fd(
                _bool, _jany("counted in steps (lockstep) rather than seconds"), optional=True
            ),
            "seed": _fd(
                _int,
                _jany("the node's own key of a drop's keyed draws (never the run's seed)"),
                "(the node's own key of a drop's keyed draws)",
                optional=True,
            ),
            "end": _fd(
                _bool, _jany("the world ended this fault"), "(the world ended it)", optional=True
            ),
        },
    ),
}

#: The roles of a swarm (isapf/acl.py): the world; the observers (the recorder is the
#: launcher's; an observer is `isapf ctl` or a viewer); the nodes, keyed by their own id.
ROLES = ("world", "recorder", "observer", "anchor", "agent")
OBSERVERS = ("recorder", "observer")
#: type -> (senders, receivers, askers): who may send each message and who receives it, as
#: the route column says; the secured router's ACL allows exactly this (isapf/acl.py).
ROUTES: dict[str, tuple[tuple[str, ...], tuple[str, ...], tuple[str, ...]]] = {
    "hello": (("agent", "anchor"), ("world", *OBSERVERS), ()),
    "beacon": (("anchor",), ("world", *OBSERVERS), ()),
    "obs": (("world",), ("agent", *OBSERVERS), ()),
    "report": (("agent",), ("world", *OBSERVERS), ()),
    "truth": (("world",), OBSERVERS, ()),
    "event": (("world",), OBSERVERS, ()),
    "result": (("world",), OBSERVERS, OBSERVERS),
    "config": (("world",), (), ("agent", "anchor")),
    "mission": (("world",), ("agent", *OBSERVERS), ()),
    "busy": (("agent",), ("world", *OBSERVERS), ()),
    "fault": (("world",), ("agent", "anchor", *OBSERVERS), ()),
}
for _t, (_s, _r, _a) in ROUTES.items():
    MESSAGES[_t] = replace(MESSAGES[_t], senders=_s, receivers=_r, askers=_a)

#: type -> (field validators, optional fields): what `decode` checks (derived from MESSAGES).
SPECS: dict[str, tuple[dict[str, Callable[[Any, str], Any]], tuple[str, ...]]] = {
    t: (
        {k: f.check for k, f in m.fields.items()},
        tuple(k for k, f in m.fields.items() if f.optional),
    )
    for t, m in MESSAGES.items()
}

#: Rows of the README's protocol table that are not messages: (key, kind, route, what).
_OTHER_ROWS = (
    ("alive/<role>/<id>", "liveliness token", "every node", "presence (kill -9 is seen in ms)"),
    (
        "ctl/<verb>",
        "queryable",
        "`isapf ctl` → world",
        "status, pause, resume, stop, waypoints, fault, fault_check (JSON bodies)",
    ),
    (
        "ctl/fault_ack/<id>",
        "queryable",
        "a fault's executor → world",
        "`id`, `ok`, `error`: node `<id>` (or `launcher`) has applied its fault; taken only "
        "from the fault's executor",
    ),
)


def markdown_table() -> str:
    """README.md's protocol table, generated from `MESSAGES` (`python -m isapf.protocol
    --markdown`)."""
    lines = [
        "| key (under `isapf/<swarm>/`) | type | publisher → subscribers | fields |",
        "|---|---|---|---|",
    ]
    for t, m in MESSAGES.items():
        cells = []
        for k, f in m.fields.items():
            sep = "" if f.note.startswith(":") else " "
            cells.append(f"`{k}`" + (sep + f.note if f.note else ""))
        what = ", ".join(cells)
        if m.note:
            what += ("" if m.note.startswith(":") else " ") + m.note
        lines.append(f"| `{m.key}` | {t} | {m.route} | {what} |")
    for key, kind, route, what in _OTHER_ROWS:
        lines.append(f"| `{key}` | {kind} | {route} | {what} |")
    return "\n".join(lines) + "\n"


# -- fast paths for the per-step messages ------------------------------------------------------
# The same checks as SPECS, written out for speed; on any failure they return None and the
# generic validator runs to name the problem (it stays the authority).


def _ok_num(x: Any, b: float = MAX_ABS) -> bool:
    t = type(x)
    return (t is float or t is int) and -b <= x <= b  # (nan compares false)


def _ok_vec(v: Any, n: int, b: float = MAX_ABS) -> bool:
    if type(v) is not list or len(v) != n:
        return False
    for x in v:
        t = type(x)
        if not ((t is float or t is int) and -b <= x <= b):
            return False
    return True


def _ok_str(v: Any) -> bool:
    return type(v) is str and len(v) <= MAX_STR


def _ok_int(v: Any) -> bool:
    return type(v) is int and 0 <= v <= 1 << 62


def _ok_step(v: Any) -> bool:
    return type(v) is int and 0 <= v <= MAX_STEP


def _fast_tok(m: dict[str, Any], out: dict[str, Any]) -> bool:
    """Copy an optional `tok` into `out`; False if it is invalid."""
    if "tok" in m:
        if not _ok_int(m["tok"]):
            return False
        out["tok"] = m["tok"]
    return True


def _fast_malformed(v: Any, out: dict[str, Any]) -> bool:
    """Check a `malformed` field and copy it into `out`; False if it is invalid."""
    if type(v) is not dict or not _ok_int(v.get("incarnation")):
        return False
    c = v.get("counts")
    if type(c) is not dict or len(c) > MAX_KINDS:
        return False
    if not all(_ok_str(k) and _ok_int(n) for k, n in c.items()):
        return False
    out["malformed"] = {"incarnation": v["incarnation"], "counts": c}
    return True


def _fast_obs(m: dict[str, Any]) -> dict[str, Any] | None:
    links = m.get("links")
    if not (
        _ok_str(m.get("id"))
        and _ok_step(m.get("step"))
        and type(links) is list
        and len(links) <= MAX_LINKS
    ):
        return None
    for ln in links:
        if type(ln) is not dict:
            return None
        kind = ln.get("kind")
        if not (
            _ok_str(ln.get("tx"))
            and (kind == "anchor" or kind == "agent")
            and _ok_num(ln.get("rss"), MAX_DB)
            and _ok_vec(ln.get("pos"), 2, MAX_COORD)
        ):
            return None
        if "var" in ln and not (_ok_num(ln["var"]) and ln["var"] >= 0):
            return None
        if "info" in ln and not _ok_vec(ln["info"], 3):
            return None
        if "seq" in ln and not _ok_int(ln["seq"]):
            return None
    out = {"id": m["id"], "step": m["step"], "links": links}
    if "true_pos" in m:
        tp = m["true_pos"]
        if tp is not None and not _ok_vec(tp, 2, MAX_COORD):
            return None
        out["true_pos"] = tp
    if "run" in m:
        if not _ok_str(m["run"]):
            return None
        out["run"] = m["run"]
    if not _fast_tok(m, out):
        return None
    return out


def _fast_report(m: dict[str, Any]) -> dict[str, Any] | None:
    b = m.get("beacon")
    if not (
        _ok_str(m.get("id"))
        and _ok_step(m.get("step"))
        and _ok_vec(m.get("est"), 2, MAX_COORD)
        and _ok_num(m.get("var"))
        and m["var"] >= 0
        and _ok_vec(m.get("u"), 2, MAX_COORD)
        and _ok_int(m.get("wp"))
        and type(m.get("done")) is bool
        and type(b) is dict
        and _ok_vec(b.get("pos"), 2, MAX_COORD)
        and _ok_num(b.get("var"))
        and b["var"] >= 0
        and _ok_vec(b.get("info"), 3)
    ):
        return None
    out = {k: m[k] for k in ("id", "step", "est", "var", "u", "wp", "done")}
    out["beacon"] = {"pos": b["pos"], "var": b["var"], "info": b["info"]}
    if "forces" in m:
        f = m["forces"]
        if not (
            type(f) is dict
            and _ok_vec(f.get("a"), 2)
            and _ok_vec(f.get("r"), 2)
            and _ok_vec(f.get("is"), 2)
        ):
            return None
        out["forces"] = {"a": f["a"], "r": f["r"], "is": f["is"]}
    if "track" in m:
        tr = m["track"]
        if not (
            type(tr) is dict
            and _ok_vec(tr.get("cov"), 3)
            and _ok_num(tr.get("cusum"))
            and tr["cusum"] >= 0
            and ("restarts" not in tr or _ok_step(tr["restarts"]))
        ):
            return None
        out["track"] = {"cov": tr["cov"], "cusum": tr["cusum"]}
        if "restarts" in tr:
            out["track"]["restarts"] = tr["restarts"]
    if "refs" in m:
        if not _ok_int(m["refs"]):
            return None
        out["refs"] = m["refs"]
    if "determined" in m:
        if type(m["determined"]) is not bool:
            return None
        out["determined"] = m["determined"]
    if "done_step" in m:
        ds = m["done_step"]
        if not (type(ds) is int and -1 <= ds <= MAX_STEP):
            return None
        out["done_step"] = ds
    if "run" in m:
        if not _ok_str(m["run"]):
            return None
        out["run"] = m["run"]
    if "malformed" in m and not _fast_malformed(m["malformed"], out):
        return None
    if "incarnation" in m:
        if not _ok_int(m["incarnation"]):
            return None
        out["incarnation"] = m["incarnation"]
    if not _fast_tok(m, out):
        return None
    return out


def _fast_truth(m: dict[str, Any]) -> dict[str, Any] | None:
    ids, pos = m.get("ids"), m.get("pos")
    if not (
        _ok_step(m.get("step"))
        and type(ids) is list
        and len(ids) <= MAX_LINKS
        and type(pos) is list
        and len(pos) <= MAX_LINKS
        and _ok_num(m.get("crb"))
    ):
        return None
    if not all(_ok_str(i) for i in ids) or not all(_ok_vec(q, 2, MAX_COORD) for q in pos):
        return None
    out = {"step": m["step"], "ids": ids, "pos": pos, "crb": m["crb"]}
    if "links" in m:
        if not _ok_int(m["links"]):
            return None
        out["links"] = m["links"]
    if "run" in m:
        if not _ok_str(m["run"]):
            return None
        out["run"] = m["run"]
    if not _fast_tok(m, out):
        return None
    return out


def _fast_beacon(m: dict[str, Any]) -> dict[str, Any] | None:
    if not (_ok_str(m.get("id")) and _ok_vec(m.get("pos"), 2, MAX_COORD) and _ok_int(m.get("seq"))):
        return None
    out = {"id": m["id"], "pos": m["pos"], "seq": m["seq"]}
    if "P0" in m:
        if not _ok_num(m["P0"], MAX_DB):
            return None
        out["P0"] = m["P0"]
    if "malformed" in m and not _fast_malformed(m["malformed"], out):
        return None
    return out


_FAST = {"obs": _fast_obs, "report": _fast_report, "truth": _fast_truth, "beacon": _fast_beacon}


def encode(msg: dict[str, Any]) -> bytes:
    """Pack a message (adds the version)."""
    m = {"v": VERSION, **msg}
    return msgpack.packb(m, use_bin_type=True)


def decode(
    payload: bytes, expect: str | tuple[str, ...] | None = None, *, max_size: int = MAX_PAYLOAD
) -> dict[str, Any]:
    """Unpack and validate; raise BadMessage (with a kind to count) on anything wrong."""
    if len(payload) > max_size:
        raise BadMessage("too_large", f"{len(payload)} bytes")
    try:
        m = msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=True,
            max_bin_len=MAX_PAYLOAD,
            max_str_len=MAX_PAYLOAD,
            max_array_len=1 << 16,
            max_map_len=1 << 12,
        )
    except Exception as e:  # msgpack raises several types for garbage
        raise BadMessage("undecodable", type(e).__name__) from None
    if not isinstance(m, dict):
        raise BadMessage("bad_type", "top level is not a map")
    v = m.get("v")
    if v != VERSION:
        raise BadMessage("wrong_version", f"v={v!r}")
    t = m.get("type")
    if not isinstance(t, str) or t not in SPECS:
        raise BadMessage("unknown_type", f"type={t!r}"[:80])
    if expect is not None and t not in ((expect,) if isinstance(expect, str) else expect):
        raise BadMessage("unexpected_type", f"type={t!r}")
    fast = _FAST.get(t)
    if fast is not None:
        r = fast(m)
        if r is not None:
            r["type"] = t
            return r
    spec, optional = SPECS[t]
    out = _check_fields(m, spec, optional, t)
    out["type"] = t
    return out


@dataclass
class Rejects:
    """Counts dropped messages per kind; logs the first of each kind only."""

    counts: Counter[str]

    def __init__(self, logger: logging.Logger | None = None) -> None:
        self.counts = Counter()
        self._log = logger or log

    def add(self, err: BadMessage, key: str = "") -> None:
        first = err.kind not in self.counts
        self.counts[err.kind] += 1
        if first:
            self._log.warning(
                "dropped a malformed message on %s (%s); further ones of this "
                "kind are only counted",
                key or "?",
                err,
            )

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def field(self, incarnation: int) -> dict[str, Any] | None:
        """The `malformed` field of a report or beacon (None while nothing was dropped)."""
        if not self.counts:
            return None
        return {"incarnation": incarnation, "counts": dict(self.counts.most_common(MAX_KINDS))}


def sum_counts(maps: Iterable[Mapping[str, int]]) -> Counter[str]:
    """Kind -> count maps added up (summary.json's `malformed` from `malformed_by_node`)."""
    total: Counter[str] = Counter()
    for m in maps:
        total.update(m)
    return total


def swarm_name(text: str) -> str:
    """A swarm name that can prefix key expressions (an argparse `type`: the command exits 2
    naming it)."""
    if not text or any(c in text for c in "/*$?#"):
        raise argparse.ArgumentTypeError(
            f"swarm name {text!r}: must be non-empty, without / * $ ? #"
        )
    return text


class Keys:
    """Key expressions of one swarm: everything lives under isapf/<swarm>/ (contract)."""

    def __init__(self, swarm: str) -> None:
        try:
            swarm_name(swarm)
        except argparse.ArgumentTypeError as e:
            raise ValueError(str(e)) from None
        self.swarm = swarm
        self.prefix = f"isapf/{swarm}"

    def beacon(self, anchor: str) -> str:
        return f"{self.prefix}/anchor/{anchor}/beacon"

    def obs(self, agent: str) -> str:
        return f"{self.prefix}/agent/{agent}/obs"

    def report(self, agent: str) -> str:
        return f"{self.prefix}/agent/{agent}/report"

    def busy(self, agent: str) -> str:
        return f"{self.prefix}/agent/{agent}/busy"

    def hello(self, role: str, node: str) -> str:
        return f"{self.prefix}/hello/{role}/{node}"

    def alive(self, role: str, node: str) -> str:
        return f"{self.prefix}/alive/{role}/{node}"

    @property
    def truth(self) -> str:
        return f"{self.prefix}/world/truth"

    @property
    def event(self) -> str:
        return f"{self.prefix}/world/event"

    @property
    def result(self) -> str:
        return f"{self.prefix}/world/result"

    def ctl(self, verb: str) -> str:
        return f"{self.prefix}/ctl/{verb}"

    def fault_ack(self, executor: str) -> str:
        """Where `executor` (a node's id, or "launcher") acknowledges the faults it applies:
        one key each, so that a secured router lets a node acknowledge only its own."""
        return f"{self.prefix}/ctl/fault_ack/{executor}"

    @property
    def all(self) -> str:
        return f"{self.prefix}/**"


def main(argv: list[str] | None = None) -> int:
    """`python -m isapf.protocol --markdown`: print README.md's protocol table."""
    ap = argparse.ArgumentParser(prog="python -m isapf.protocol", description=main.__doc__)
    ap.add_argument("--markdown", action="store_true", help="print the README's protocol table")
    args = ap.parse_args(argv)
    if not args.markdown:
        ap.print_help()
        return 2
    print(markdown_table(), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
