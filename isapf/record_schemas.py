"""JSON Schemas of the protocol messages as recorded (one per message type) and the
recordings' JSON encoding."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import orjson

from isapf.protocol import MESSAGES
from isapf.record_consts import DIALECT

# -- JSON Schemas of the protocol messages --------------------------------------------------
# Generated from `protocol.MESSAGES` (each field's JSON Schema fragment and description live
# beside its validator); `metrics` is a recording-only type, described here.

#: Recording-only types: type -> (schema name, description, properties, required).
_RECORD_ONLY: dict[str, tuple[str, str, dict[str, Any], list[str]]] = {
    "metrics": (
        "isapf.Metrics",
        "numbers per step for plotting: the CRB bound and the achieved RMSE",
        {
            "step": {
                "type": "integer",
                "description": "lockstep step t",
                "minimum": 0,
            },
            "crb": {
                "type": "number",
                "description": "RMS position error bound sqrt(tr(CRB) / Na), m",
            },
            "rmse": {
                "type": ["number", "null"],
                "description": "RMS position error sqrt(sum |p - p_hat|^2 / Na), m",
            },
        },
        ["step", "crb"],
    ),
}


def _schema_parts(msg_type: str) -> tuple[str, str, dict[str, Any], list[str]]:
    """Name, description, properties and required fields of a type, from `protocol.MESSAGES`
    (or the recording-only table; an unknown type gets a generic, open schema)."""
    m = MESSAGES.get(msg_type)
    if m is not None:
        props = {k: f.schema for k, f in m.fields.items()}
        required = [k for k, f in m.fields.items() if not f.optional]
        return m.title, m.description, props, required
    camel = "".join(w.capitalize() for w in msg_type.split("_"))
    name, desc, props, required = _RECORD_ONLY.get(
        msg_type, (f"isapf.{camel}", f"isapf {msg_type} message", {}, [])
    )
    return name, desc, dict(props), list(required)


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
    return sorted({*MESSAGES, *_RECORD_ONLY})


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
