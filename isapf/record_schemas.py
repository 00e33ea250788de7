"""JSON Schemas of the protocol messages as recorded (one per message type) and the
recordings' JSON encoding."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import orjson

from isapf.protocol import SPECS
from isapf.record_consts import DIALECT

# -- JSON Schemas of the protocol messages --------------------------------------------------


def _num(desc: str) -> dict[str, Any]:
    return {"type": "number", "description": desc}


def _int(desc: str, minimum: int | None = 0) -> dict[str, Any]:
    s: dict[str, Any] = {"type": "integer", "description": desc}
    if minimum is not None:
        s["minimum"] = minimum
    return s


def _str(desc: str) -> dict[str, Any]:
    return {"type": "string", "maxLength": 256, "description": desc}


def _bool(desc: str) -> dict[str, Any]:
    return {"type": "boolean", "description": desc}


def _vec(n: int, desc: str) -> dict[str, Any]:
    return {
        "type": "array",
        "items": {"type": "number"},
        "minItems": n,
        "maxItems": n,
        "description": desc,
    }


def _obj(
    props: dict[str, Any], required: list[str], desc: str, *, extra: bool = True
) -> dict[str, Any]:
    return {
        "type": "object",
        "description": desc,
        "properties": props,
        "required": required,
        "additionalProperties": extra,
    }


_MALFORMED = _obj(
    {
        "incarnation": _int("the sending process's incarnation (as in its hello)"),
        "counts": {
            "type": "object",
            "additionalProperties": {"type": "integer", "minimum": 0},
            "maxProperties": 64,
            "description": "messages this process dropped, per kind, since it started",
        },
    },
    ["incarnation", "counts"],
    "the sender's own dropped-message counts (sent once it has dropped one)",
)
_INFO = "own anchor Fisher information at the estimate [Fxx, Fxy, Fyy], m^-2"
_LINK = _obj(
    {
        "tx": _str("transmitter id (an anchor or a neighbour agent)"),
        "kind": {"enum": ["anchor", "agent"], "description": "transmitter kind"},
        "rss": _num("received signal strength sample, dB (Eq. 1, errata 1)"),
        "pos": _vec(2, "transmitter's beaconed position [x, y], m"),
        "var": _num("transmitter's position variance (covariance trace), m^2") | {"minimum": 0},
        "info": _vec(3, "neighbour's " + _INFO),
        "seq": _int("transmitter's beacon sequence number"),
    },
    ["tx", "kind", "rss", "pos"],
    "one link the channel let through this step",
)

#: type -> (schema name, description, properties, required); `type` is always required.
_MESSAGES: dict[str, tuple[str, str, dict[str, Any], list[str]]] = {
    "hello": (
        "isapf.Hello",
        "a node announces itself (role, id, process)",
        {
            "role": _str("node role: world, agent, anchor, recorder, ctl ..."),
            "id": _str("node id"),
            "pid": _int("operating-system process id"),
            "host": _str("host name"),
            "version": _str("isapf version of the node"),
            "incarnation": _int("restart counter of the node"),
        },
        ["role", "id", "pid"],
    ),
    "beacon": (
        "isapf.Beacon",
        "an anchor's beacon: its surveyed position",
        {
            "id": _str("anchor id"),
            "pos": _vec(2, "surveyed position [x, y], m"),
            "P0": _num("received power at the reference distance d0, dB"),
            "seq": _int("beacon sequence number"),
            "malformed": _MALFORMED,
        },
        ["id", "pos", "seq"],
    ),
    "obs": (
        "isapf.Obs",
        "world -> agent: one step's measurements for one agent",
        {
            "id": _str("receiving agent id"),
            "step": _int("lockstep step t"),
            "links": {
                "type": "array",
                "items": _LINK,
                "maxItems": 4096,
                "description": "links heard this step (range, faults)",
            },
            "true_pos": {
                "type": ["array", "null"],
                "items": {"type": "number"},
                "minItems": 2,
                "maxItems": 2,
                "description": "agent's true position [x, y], m ('true positions' runs only)",
            },
            "run": _str("run id"),
        },
        ["id", "step", "links"],
    ),
    "report": (
        "isapf.Report",
        "agent -> world: estimate, command and mission state for step t (also its beacon)",
        {
            "id": _str("agent id"),
            "step": _int("lockstep step t"),
            "est": _vec(2, "position estimate [x, y] at step t, m"),
            "var": _num("estimate variance (covariance trace), m^2") | {"minimum": 0},
            "u": _vec(2, "command u(t) = mu (f_a + f_r + f_is) (Eq. 5), m per step"),
            "wp": _int("index of the current waypoint (= waypoints reached)"),
            "done": _bool("mission completed"),
            "beacon": _obj(
                {
                    "pos": _vec(2, "predicted position for step t+1 (est + u), m"),
                    "var": _num("its variance, m^2") | {"minimum": 0},
                    "info": _vec(3, _INFO),
                },
                ["pos", "var", "info"],
                "what neighbours receive with this agent's signal at step t+1",
            ),
            "forces": _obj(
                {
                    "a": _vec(2, "attractive force f_a (Eq. 7), dimensionless (x z_a)"),
                    "r": _vec(2, "repulsive force f_r (Eq. 9-10), dimensionless (x z_r)"),
                    "is": _vec(2, "information-seeking force f_is (Eq. 20), |f_is| = z_is"),
                },
                ["a", "r", "is"],
                "the three IS-APF forces at step t",
            ),
            "track": _obj(
                {
                    "cov": _vec(3, "the estimate's covariance [xx, xy, yy], m^2"),
                    "cusum": _num("the filter's divergence statistic") | {"minimum": 0},
                },
                ["cov", "cusum"],
                "the tracking filter's state (--filter ekf only)",
            ),
            "refs": _int("references (anchors and neighbours) used by the estimator"),
            "determined": _bool("ranges alone fixed the estimate (>= 3 references)"),
            "done_step": _int("step at which the mission was completed, -1 if not", -1),
            "run": _str("run id"),
            "malformed": _MALFORMED,
        },
        ["id", "step", "est", "var", "u", "wp", "done", "beacon"],
    ),
    "truth": (
        "isapf.Truth",
        "world -> observers: ground truth of step t",
        {
            "step": _int("lockstep step t"),
            "ids": {"type": "array", "items": _str("agent id"), "description": "agent ids"},
            "pos": {
                "type": "array",
                "items": _vec(2, "true position [x, y], m"),
                "description": "true positions, in the order of `ids`, m",
            },
            "crb": _num("RMS position error bound sqrt(tr(CRB) / Na) at the true positions, m"),
            "links": _int("number of links the channel let through"),
        },
        ["step", "ids", "pos", "crb"],
    ),
    "event": (
        "isapf.Event",
        "world -> observers: something happened (fault_start, fault_end, node_lost ...)",
        {
            "step": _int("step at which it happened"),
            "kind": _str("event kind"),
            "node": _str("node concerned"),
            "detail": {"description": "kind-specific detail (fault events: {id})"},
            "t": _num("wall-clock time, s since the Unix epoch"),
        },
        ["step", "kind"],
    ),
    "result": (
        "isapf.Result",
        "world -> observers: the run's summary (summary.json)",
        {"summary": {"type": "object", "description": "the run summary"}},
        ["summary"],
    ),
    "config": (
        "isapf.Config",
        "world -> nodes: the run's configuration",
        {
            "run": _str("run id"),
            "scenario": {"type": "object", "description": "the scenario (Scenario.to_dict)"},
            "options": {"type": "object", "description": "the run options (Options.to_dict)"},
            "seed": _int("run seed"),
            "z_is": _num("information-seeking weight z_is (Eq. 20), dimensionless"),
            "mode": _str("timing: lockstep or realtime"),
            "step": _int("step the run is at"),
            "waypoints": {"description": "waypoints changed since the start, per agent, m"},
            "resume": {"description": "what a restarted node resumes from"},
        },
        ["run", "scenario", "options", "seed", "z_is", "mode", "step"],
    ),
    "mission": (
        "isapf.Mission",
        "control plane: new waypoints for one agent",
        {
            "id": _str("agent id"),
            "waypoints": {
                "type": "array",
                "items": _vec(2, "waypoint [x, y], m"),
                "description": "the agent's new waypoints, m",
            },
            "step": _int("step from which they apply"),
        },
        ["id", "waypoints", "step"],
    ),
    "metrics": (
        "isapf.Metrics",
        "numbers per step for plotting: the CRB bound and the achieved RMSE",
        {
            "step": _int("lockstep step t"),
            "crb": _num("RMS position error bound sqrt(tr(CRB) / Na), m"),
            "rmse": {
                "type": ["number", "null"],
                "description": "RMS position error sqrt(sum |p - p_hat|^2 / Na), m",
            },
        },
        ["step", "crb"],
    ),
}


def _schema_parts(msg_type: str) -> tuple[str, str, dict[str, Any], list[str]]:
    """Name, description, properties and required fields; the protocol's SPECS decide which
    fields exist and which are required, the table above describes them."""
    camel = "".join(w.capitalize() for w in msg_type.split("_"))
    name, desc, props, required = _MESSAGES.get(
        msg_type, (f"isapf.{camel}", f"isapf {msg_type} message", {}, [])
    )
    props = dict(props)
    if msg_type in SPECS:
        spec, optional = SPECS[msg_type]
        for k in spec:
            props.setdefault(k, {"description": f"{k} (see isapf/protocol.py)"})
        required = [k for k in spec if k not in optional]
    return name, desc, props, required


def message_schema(msg_type: str) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of one message type, as written to recordings."""
    name, desc, props, required = _schema_parts(msg_type)
    return {
        "$schema": DIALECT,
        "title": name,
        "description": desc,
        "type": "object",
        "properties": {
            "type": {"const": msg_type, "description": "message type"},
            "v": {"type": "integer", "description": "protocol version"},
            **props,
        },
        "required": ["type", *required],
        "additionalProperties": True,
    }


def known_types() -> list[str]:
    """Message types that get a schema: the protocol's, plus metrics."""
    return sorted({*SPECS, *_MESSAGES})


def schema_names() -> dict[str, str]:
    """Message type -> schema name (e.g. report -> isapf.Report)."""
    return {t: _schema_parts(t)[0] for t in known_types()}


# -- JSON encoding --------------------------------------------------------------------------


def _jsonable(x: Any) -> Any:
    """Replace numpy scalars/arrays and non-finite floats so that json.dumps gives valid JSON."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, bool | np.bool_):
        return bool(x)
    if isinstance(x, int | np.integer):
        return int(x)
    if isinstance(x, float | np.floating):
        f = float(x)
        return f if math.isfinite(f) else None
    if x is None or isinstance(x, str):
        return x
    return str(x)  # a Path, an enum...: its text rather than a failed recording


def dumps(msg: Any) -> bytes:
    """Compact JSON; floats shortest round-trip (exact float64), NaN/inf as null.

    orjson: the recorder encodes every message of the run, and the standard library's encoder
    was 40 % of its time (benchmarks/bench_swarm.py). What orjson refuses (keys that are not
    strings, integers beyond 64 bits, other types) goes through `_jsonable` first.
    """
    try:
        return orjson.dumps(msg, option=orjson.OPT_SERIALIZE_NUMPY)
    except TypeError:
        return orjson.dumps(_jsonable(msg))


def message_record(topic: str, msg: dict[str, Any]) -> tuple[str, str, dict[str, Any], bytes]:
    """One protocol message as a recording (or a live Foxglove channel) holds it: (topic,
    schema name, JSON Schema, JSON bytes)."""
    kind = str(msg.get("type", ""))
    return topic, _schema_parts(kind)[0], message_schema(kind), dumps(msg)
