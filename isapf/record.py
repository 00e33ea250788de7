"""Run recordings as MCAP files: protocol messages, Foxglove scenes and metrics (README "Records").

A recording holds every protocol message it is given (JSON message encoding, one JSON Schema
per message type, topics = the Zenoh key expressions), the run's metadata (an MCAP metadata
record named "isapf" whose values are JSON strings, and an attachment `scenario.json`), a
Foxglove 3-D scene on topic `scene` (`foxglove.SceneUpdate`, derived from truth and report
messages) and a numeric topic `isapf/<swarm>/world/metrics` for Foxglove's Plot panel.

Scene: true positions (labelled spheres) with every truth message, estimates (a sphere and a
translucent disc of radius sqrt(var)) with every report, radio links (line lists from the
agent to each transmitter it heard) with every obs message; anchors (cubes), lettered waypoints,
obstacles (cylinders) and each agent's true path (a line strip decimated to at most
`max_path_points` points, so the file stays O(steps)) are re-sent every `path_every` truth
steps, so that after a seek in Foxglove they are back within that many steps. Plot panel:
`"isapf/<swarm>/world/metrics".crb` and `.rmse`, or `"isapf/<swarm>/world/truth".crb`.

Crash safety: messages go into small chunks (`chunk_size`, 64 KiB uncompressed by default),
and each finished chunk is flushed to the operating system at once (and at least every
`flush_interval_s`), so a process killed with SIGKILL leaves a file whose only loss is the
chunk in progress; the file then has no summary or footer. Of the `mcap` library's readers,
`mcap.reader.make_reader` on a seekable file gives a `SeekingReader`, which starts from the
footer and summary and raises on such a file (`InvalidMagic`, `RecordLengthLimitExceeded` or
another `McapError`, depending on where the cut fell). The `NonSeekingReader` (what
`make_reader` returns for a pipe, or `mcap.reader.NonSeekingReader(f)`, best with
`iter_messages(log_time_order=False)`) and `mcap.stream_reader.StreamReader` read from the
start and yield every complete record before raising `EndOfFile` (or `struct.error`) at the
cut: they tolerate truncation if the caller catches that. `read_run` and `iter_messages`
use a `StreamReader` that yields whole chunks, decode each under its CRC, and stop quietly at
the first incomplete record, so a truncated recording reads as far as it was written.

Size (measured): a 1,500-step, 2-agent collaborative run is 2.0 MB with truth, reports,
metrics and scene (1.1 MB of it protocol messages), 2.6 MB when the agents' obs messages are
recorded too (lz4). Without compression it would be ~7 MB.

Compression: `mcap` 1.x compresses chunks with zstd (`zstandard`) or lz4 (`lz4`), each only
if that package is importable, otherwise it raises `UnsupportedCompressionError`; only
"none" needs nothing. `compression="auto"` takes lz4 when importable (it is here), else none.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import orjson
from mcap.records import Attachment, Chunk, Footer, Metadata, Schema
from mcap.records import Channel as McapChannel
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from isapf import __version__

log = logging.getLogger("isapf.record")

#: The file name of the recording inside a run directory.
MCAP_NAME = "recording.mcap"
#: The topic of the Foxglove 3-D scene.
SCENE_TOPIC = "scene"
#: Name of the MCAP metadata record holding the run's metadata.
META_NAME = "isapf"
#: JSON Schema dialect of every schema written.
DIALECT = "https://json-schema.org/draft/2020-12/schema"
#: Largest step `read_run` accepts (a hostile step number must not allocate terabytes).
MAX_STEPS = 10_000_000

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
    from isapf.protocol import SPECS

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
    from isapf.protocol import SPECS

    return sorted({*SPECS, *_MESSAGES})


def schema_names() -> dict[str, str]:
    """Message type -> schema name (e.g. report -> isapf.Report)."""
    return {t: _schema_parts(t)[0] for t in known_types()}


# -- Foxglove SceneUpdate schema (inlined: no $ref) -----------------------------------------


def _fx_obj(title: str, props: dict[str, Any], required: list[str] | None = None) -> dict[str, Any]:
    return {
        "title": title,
        "type": "object",
        "properties": props,
        "required": list(props) if required is None else required,
    }


def _fx_num() -> dict[str, Any]:
    return {"type": "number"}


def _fx_time(title: str = "time") -> dict[str, Any]:
    return _fx_obj(
        title,
        {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
        },
    )


def _fx_vec3(title: str = "foxglove.Vector3") -> dict[str, Any]:
    return _fx_obj(title, {"x": _fx_num(), "y": _fx_num(), "z": _fx_num()})


def _fx_pose() -> dict[str, Any]:
    quat = _fx_obj(
        "foxglove.Quaternion", {"x": _fx_num(), "y": _fx_num(), "z": _fx_num(), "w": _fx_num()}
    )
    return _fx_obj("foxglove.Pose", {"position": _fx_vec3(), "orientation": quat})


def _fx_color() -> dict[str, Any]:
    return _fx_obj(
        "foxglove.Color", {"r": _fx_num(), "g": _fx_num(), "b": _fx_num(), "a": _fx_num()}
    )


def _fx_array(items: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": items}


def scene_update_schema() -> dict[str, Any]:
    """JSON Schema of `foxglove.SceneUpdate` (the primitives isapf uses, Foxglove's layout)."""
    prim = {
        "cubes": _fx_obj(
            "foxglove.CubePrimitive",
            {"pose": _fx_pose(), "size": _fx_vec3(), "color": _fx_color()},
        ),
        "spheres": _fx_obj(
            "foxglove.SpherePrimitive",
            {"pose": _fx_pose(), "size": _fx_vec3(), "color": _fx_color()},
        ),
        "cylinders": _fx_obj(
            "foxglove.CylinderPrimitive",
            {
                "pose": _fx_pose(),
                "size": _fx_vec3(),
                "bottom_scale": _fx_num(),
                "top_scale": _fx_num(),
                "color": _fx_color(),
            },
        ),
        "lines": _fx_obj(
            "foxglove.LinePrimitive",
            {
                "type": {
                    "enum": [0, 1, 2],
                    "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST",
                },
                "pose": _fx_pose(),
                "thickness": _fx_num(),
                "scale_invariant": {"type": "boolean"},
                "points": _fx_array(_fx_vec3("foxglove.Point3")),
                "color": _fx_color(),
                "colors": _fx_array(_fx_color()),
                "indices": _fx_array({"type": "integer", "minimum": 0}),
            },
        ),
        "texts": _fx_obj(
            "foxglove.TextPrimitive",
            {
                "pose": _fx_pose(),
                "billboard": {"type": "boolean"},
                "font_size": _fx_num(),
                "scale_invariant": {"type": "boolean"},
                "color": _fx_color(),
                "text": {"type": "string"},
            },
        ),
    }
    # Primitive kinds isapf never emits: always empty arrays (Foxglove requires the keys).
    empty = {"type": "array", "maxItems": 0}
    entity_props: dict[str, Any] = {
        "timestamp": _fx_time(),
        "frame_id": {"type": "string"},
        "id": {"type": "string"},
        "lifetime": _fx_obj(
            "duration",
            {"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0}},
        ),
        "frame_locked": {"type": "boolean"},
        "metadata": _fx_array(
            _fx_obj(
                "foxglove.KeyValuePair", {"key": {"type": "string"}, "value": {"type": "string"}}
            )
        ),
        "arrows": empty,
        "cubes": _fx_array(prim["cubes"]),
        "spheres": _fx_array(prim["spheres"]),
        "cylinders": _fx_array(prim["cylinders"]),
        "lines": _fx_array(prim["lines"]),
        "triangles": empty,
        "texts": _fx_array(prim["texts"]),
        "models": empty,
    }
    deletion = _fx_obj(
        "foxglove.SceneEntityDeletion",
        {"timestamp": _fx_time(), "type": {"enum": [0, 1]}, "id": {"type": "string"}},
    )
    return {
        "$schema": DIALECT,
        "title": "foxglove.SceneUpdate",
        "description": "An update to the entities displayed in a 3D scene",
        "type": "object",
        "properties": {
            "deletions": _fx_array(deletion),
            "entities": _fx_array(_fx_obj("foxglove.SceneEntity", entity_props)),
        },
        "required": ["deletions", "entities"],
    }


#: Keys every SceneEntity must carry (Foxglove's schema requires them all).
ENTITY_KEYS = (
    "timestamp",
    "frame_id",
    "id",
    "lifetime",
    "frame_locked",
    "metadata",
    "arrows",
    "cubes",
    "spheres",
    "cylinders",
    "lines",
    "triangles",
    "texts",
    "models",
)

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


# -- Foxglove scene building ----------------------------------------------------------------

#: Matplotlib's tab10, so that Foxglove and the PNG plots colour agents alike.
PALETTE = (
    (0.122, 0.467, 0.706),
    (1.000, 0.498, 0.055),
    (0.173, 0.627, 0.173),
    (0.839, 0.153, 0.157),
    (0.580, 0.404, 0.741),
    (0.549, 0.337, 0.294),
    (0.890, 0.467, 0.761),
    (0.498, 0.498, 0.498),
    (0.737, 0.741, 0.133),
    (0.090, 0.745, 0.812),
)


def _color(rgb: tuple[float, float, float], a: float = 1.0) -> dict[str, float]:
    return {"r": rgb[0], "g": rgb[1], "b": rgb[2], "a": a}


def _r(v: float) -> float:
    """Scene coordinates rounded to 0.1 mm (the scene is for looking at; messages keep bits)."""
    return round(float(v), 4)


def _pose(x: float, y: float, z: float = 0.0) -> dict[str, Any]:
    return {
        "position": {"x": _r(x), "y": _r(y), "z": z},
        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
    }


def _stamp(ns: int) -> dict[str, int]:
    ns = max(int(ns), 0)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _entity(eid: str, ns: int, **prims: list[dict[str, Any]]) -> dict[str, Any]:
    e: dict[str, Any] = {
        "timestamp": _stamp(ns),
        "frame_id": "world",
        "id": eid,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [],
    }
    for k in ENTITY_KEYS[6:]:
        e[k] = prims.get(k, [])
    return e


def _text(
    x: float, y: float, text: str, rgb: tuple[float, float, float], size: float = 14.0
) -> dict[str, Any]:
    return {
        "pose": _pose(x, y, 0.6),
        "billboard": True,
        "font_size": size,
        "scale_invariant": True,
        "color": _color(rgb),
        "text": text,
    }


def waypoint_label(i: int) -> str:
    """A, B, C, ... Z, AA, AB ... (the paper's waypoint letters)."""
    s = ""
    i += 1
    while i:
        i, rem = divmod(i - 1, 26)
        s = chr(ord("A") + rem) + s
    return s


class _Scene:
    """Builds SceneUpdate messages from truth and report messages (state: paths so far)."""

    def __init__(self, scenario: dict[str, Any] | None, path_every: int, max_points: int):
        self.scenario = scenario or {}
        self.path_every = max(1, int(path_every))
        self.max_points = max(2, int(max_points))
        self.colors: dict[str, tuple[float, float, float]] = {}
        for a in self.scenario.get("agents", []) or []:
            self._agent_color(str(a.get("id")))
        self.paths: dict[str, list[tuple[int, float, float]]] = {}
        self.last_refresh: int | None = None

    def _agent_color(self, aid: str) -> tuple[float, float, float]:
        if aid not in self.colors:
            self.colors[aid] = PALETTE[len(self.colors) % len(PALETTE)]
        return self.colors[aid]

    def static_entities(self, ns: int) -> list[dict[str, Any]]:
        """Anchors (cubes), waypoints (lettered spheres) and obstacles (cylinders)."""
        out = []
        grey = (0.35, 0.35, 0.35)
        anchors = self.scenario.get("anchors", []) or []
        if anchors:
            cubes, texts = [], []
            for a in anchors:
                x, y = a["pos"]
                cubes.append(
                    {"pose": _pose(x, y, 0.3), "size": {"x": 0.6, "y": 0.6, "z": 0.6}}
                    | {"color": _color(grey)}
                )
                texts.append(_text(x, y + 0.8, str(a["id"]), grey))
            out.append(_entity("anchors", ns, cubes=cubes, texts=texts))
        for a in self.scenario.get("agents", []) or []:
            rgb = self._agent_color(str(a["id"]))
            spheres, texts = [], []
            for i, (x, y) in enumerate(a.get("waypoints", [])):
                spheres.append(
                    {
                        "pose": _pose(x, y),
                        "size": {"x": 0.4, "y": 0.4, "z": 0.4},
                        "color": _color(rgb, 0.5),
                    }
                )
                texts.append(_text(x, y + 0.6, waypoint_label(i), rgb))
            out.append(_entity(f"waypoints/{a['id']}", ns, spheres=spheres, texts=texts))
        obstacles = self.scenario.get("obstacles", []) or []
        if obstacles:
            cyl = []
            for o in obstacles:
                x, y = o["pos"]
                d = 2.0 * float(o.get("radius", 0.0)) or 0.2
                cyl.append(
                    {
                        "pose": _pose(x, y, 0.25),
                        "size": {"x": d, "y": d, "z": 0.5},
                        "bottom_scale": 1.0,
                        "top_scale": 1.0,
                        "color": _color((0.2, 0.2, 0.2), 0.6),
                    }
                )
            out.append(_entity("obstacles", ns, cylinders=cyl))
        return out

    def _path_entity(self, aid: str, ns: int) -> dict[str, Any]:
        pts = self.paths.get(aid, [])
        stride = max(1, math.ceil(len(pts) / self.max_points))
        sel = pts[::stride]
        if pts and sel[-1] is not pts[-1]:
            sel.append(pts[-1])
        line = {
            "type": 0,
            "pose": _pose(0.0, 0.0),
            "thickness": 2.0,
            "scale_invariant": True,
            "points": [{"x": _r(x), "y": _r(y), "z": 0.0} for _, x, y in sel],
            "color": _color(self._agent_color(aid), 0.9),
            "colors": [],
            "indices": [],
        }
        return _entity(f"agent/{aid}/path", ns, lines=[line])

    def update(self, kind: str, msg: dict[str, Any], ns: int) -> dict[str, Any] | None:
        """The SceneUpdate a truth, report or obs message makes (None: nothing to draw)."""
        fn = {"truth": self.from_truth, "report": self.from_report, "obs": self.from_obs}.get(kind)
        return None if fn is None else fn(msg, ns)

    def from_truth(self, msg: dict[str, Any], ns: int) -> dict[str, Any] | None:
        try:
            step = int(msg["step"])
            pairs = [(str(i), float(p[0]), float(p[1])) for i, p in zip(msg["ids"], msg["pos"])]
        except (KeyError, TypeError, ValueError, IndexError):
            return None
        ents = []
        refresh = self.last_refresh is None or step - self.last_refresh >= self.path_every
        if refresh:
            ents.extend(self.static_entities(ns))
        for aid, x, y in pairs:
            if not (math.isfinite(x) and math.isfinite(y)):
                continue
            rgb = self._agent_color(aid)
            path = self.paths.setdefault(aid, [])
            if not path or path[-1][0] < step:
                path.append((step, x, y))
            sphere = {
                "pose": _pose(x, y, 0.25),
                "size": {"x": 0.5, "y": 0.5, "z": 0.5},
                "color": _color(rgb),
            }
            ents.append(
                _entity(f"agent/{aid}/truth", ns, spheres=[sphere], texts=[_text(x, y, aid, rgb)])
            )
            if refresh:
                ents.append(self._path_entity(aid, ns))
        if refresh:
            self.last_refresh = step
        return {"deletions": [], "entities": ents}

    def from_obs(self, msg: dict[str, Any], ns: int) -> dict[str, Any] | None:
        """Radio links the channel let through to one agent this step (Eq. 1's links): a line
        from the agent's last true position to each transmitter's beaconed one."""
        try:
            aid = str(msg["id"])
            tx = [
                (str(lk["kind"]), float(lk["pos"][0]), float(lk["pos"][1])) for lk in msg["links"]
            ]
        except (KeyError, TypeError, ValueError, IndexError):
            return None
        path = self.paths.get(aid)
        tp = msg.get("true_pos")
        if path:
            x, y = path[-1][1], path[-1][2]
        elif isinstance(tp, list) and len(tp) == 2:
            x, y = float(tp[0]), float(tp[1])
        else:
            return None
        rgb = self._agent_color(aid)
        lines = []
        for kind, rgba in (("anchor", _color((0.5, 0.5, 0.5), 0.5)), ("agent", _color(rgb, 0.8))):
            pts = []
            for k, tx_x, tx_y in tx:
                if k == kind and math.isfinite(tx_x) and math.isfinite(tx_y):
                    pts += [{"x": _r(x), "y": _r(y), "z": 0.05}]
                    pts += [{"x": _r(tx_x), "y": _r(tx_y), "z": 0.05}]
            lines.append(
                {
                    "type": 2,  # LINE_LIST: one segment per link
                    "pose": _pose(0.0, 0.0),
                    "thickness": 1.0,
                    "scale_invariant": True,
                    "points": pts,
                    "color": rgba,
                    "colors": [],
                    "indices": [],
                }
            )
        return {"deletions": [], "entities": [_entity(f"agent/{aid}/links", ns, lines=lines)]}

    def from_report(self, msg: dict[str, Any], ns: int) -> dict[str, Any] | None:
        try:
            aid = str(msg["id"])
            x, y = float(msg["est"][0]), float(msg["est"][1])
            var = float(msg.get("var", 0.0))
        except (KeyError, TypeError, ValueError, IndexError):
            return None
        if not (math.isfinite(x) and math.isfinite(y)):
            return None
        rgb = self._agent_color(aid)
        sd = math.sqrt(var) if math.isfinite(var) and var > 0 else 0.0
        d = min(max(2.0 * sd, 0.05), 50.0)
        spheres = [
            {
                "pose": _pose(x, y, 0.15),
                "size": {"x": 0.3, "y": 0.3, "z": 0.3},
                "color": _color(rgb, 0.6),
            },
            {  # a flat disc of radius sqrt(var): the 1-sigma RMS error of the estimate
                "pose": _pose(x, y, 0.01),
                "size": {"x": d, "y": d, "z": 0.02},
                "color": _color(rgb, 0.2),
            },
        ]
        return {
            "deletions": [],
            "entities": [_entity(f"agent/{aid}/estimate", ns, spheres=spheres)],
        }


# -- the writer -----------------------------------------------------------------------------


class _FlushingFile:
    """A file that `mcap.writer.Writer` writes to; chunk writes reach the OS immediately."""

    def __init__(self, path: Path) -> None:
        self._f = open(path, "wb")  # noqa: SIM115 - closed by RecordWriter.close
        self._pos = 0

    def write(self, data: bytes) -> int:
        n = self._f.write(data)
        self._pos += n
        return n

    def tell(self) -> int:
        """The bytes written so far, counted: the file's own tell() is an lseek system call
        per message (it released the GIL, and the recorder thread then waited to get it back)."""
        return self._pos

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def _compression(name: str) -> CompressionType:
    if name == "auto":
        try:
            import lz4.frame  # noqa: F401
        except ImportError:
            return CompressionType.NONE
        return CompressionType.LZ4
    table = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}
    if name not in table:
        raise ValueError(f"compression={name!r}: expected auto, none, lz4 or zstd")
    return table[name]


class RecordWriter:
    """An MCAP recording of one run: thread-safe, a context manager, readable after a kill."""

    def __init__(
        self,
        path: str | Path,
        *,
        meta: dict[str, Any],
        swarm: str | None = None,
        compression: str = "auto",
        chunk_size: int = 64 * 1024,
        flush_interval_s: float = 1.0,
        scene: bool = True,
        path_every: int = 25,
        max_path_points: int = 250,
    ) -> None:
        """Open `path` (truncating it) and write the header, metadata and scenario.json."""
        self.path = Path(path)
        self.meta = dict(meta)
        self.swarm = swarm or self.meta.get("swarm")
        self._lock = threading.Lock()
        self._closed = False
        comp = _compression(compression)  # fail before creating the file
        self._file = _FlushingFile(self.path)
        self._writer = Writer(
            self._file,  # type: ignore[arg-type]
            chunk_size=int(chunk_size),
            compression=comp,
        )
        self._flush_interval = float(flush_interval_s)
        self._last_flush = time.monotonic()
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._seq: Counter[int] = Counter()
        self.counts: Counter[str] = Counter()
        self._truth_ns: dict[int, int] = {}  # step -> log time of its truth message
        self._last_ns = 0
        scen = self.meta.get("scenario")
        self._scene = (
            _Scene(scen if isinstance(scen, dict) else None, path_every, max_path_points)
            if scene
            else None
        )
        w = self._writer
        w.start(profile="", library=f"isapf/{__version__}")
        w.add_metadata(META_NAME, {str(k): dumps(v).decode() for k, v in self.meta.items()})
        body = scen if isinstance(scen, dict) else self.meta
        w.add_attachment(
            create_time=time.time_ns(),
            log_time=0,
            name="scenario.json",
            media_type="application/json",
            data=json.dumps(_jsonable(body), indent=2).encode(),
        )
        self._file.flush()

    # -- context manager ----------------------------------------------------------------
    def __enter__(self) -> RecordWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    # -- channels -----------------------------------------------------------------------
    def _schema_id(self, kind: str) -> int:
        if kind not in self._schemas:
            if kind == "scene":
                name, body = "foxglove.SceneUpdate", scene_update_schema()
            elif kind in known_types():
                name, body = _schema_parts(kind)[0], message_schema(kind)
            else:
                self._schemas[kind] = 0  # unknown type: schemaless JSON
                return 0
            self._schemas[kind] = self._writer.register_schema(
                name=name, encoding="jsonschema", data=json.dumps(body).encode()
            )
        return self._schemas[kind]

    def _channel(self, topic: str, kind: str) -> int:
        key = (topic, kind)
        if key not in self._channels:
            self._channels[key] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=self._schema_id(kind)
            )
        return self._channels[key]

    def _add(self, topic: str, kind: str, data: bytes, ns: int) -> None:
        cid = self._channel(topic, kind)
        before = self._file.tell()
        self._writer.add_message(
            channel_id=cid, log_time=ns, data=data, publish_time=ns, sequence=self._seq[cid]
        )
        self._seq[cid] += 1
        self.counts[topic] += 1
        now = time.monotonic()
        if self._file.tell() != before:  # a chunk was finished: hand it to the OS now
            self._file.flush()
            self._last_flush = now
        elif now - self._last_flush >= self._flush_interval:
            self._writer.flush()
            self._file.flush()
            self._last_flush = now

    # -- public API ---------------------------------------------------------------------
    def write(self, topic: str, msg: dict[str, Any], log_time_ns: int) -> None:
        """Record one protocol message (a decoded dict with "type"); derive the scene from it."""
        kind = str(msg.get("type", ""))
        ns = max(int(log_time_ns), 0)
        data = dumps(msg)
        with self._lock:
            if self._closed:
                log.debug("write to a closed recording dropped (%s)", topic)
                return
            if self.swarm is None and topic.startswith("isapf/"):
                self.swarm = topic.split("/")[1]
            self._add(topic, kind, data, ns)
            self._last_ns = max(self._last_ns, ns)
            if kind == "truth" and isinstance(msg.get("step"), int):
                self._truth_ns[msg["step"]] = ns
            if self._scene is not None and kind in ("truth", "report", "obs"):
                upd = self._scene.update(kind, msg, ns)
                if upd is not None and upd["entities"]:
                    self._add(SCENE_TOPIC, "scene", dumps(upd), ns)

    def metrics_topic(self) -> str:
        """isapf/<swarm>/world/metrics (swarm from the constructor, meta or the topics seen)."""
        return f"isapf/{self.swarm or 'default'}/world/metrics"

    def write_metrics(
        self, step: int, crb: float, rmse: float | None, log_time_ns: int | None = None
    ) -> None:
        """Record the numbers a Plot panel wants for step t: CRB bound and RMSE, in m.

        Without `log_time_ns`, the metrics take the log time of step t's truth message, so that
        metrics computed after the run still line up with the mission on Foxglove's timeline.
        """
        msg = {"type": "metrics", "step": int(step), "crb": crb, "rmse": rmse}
        data = dumps(msg)
        with self._lock:
            if self._closed:
                return
            if log_time_ns is None:
                log_time_ns = self._truth_ns.get(int(step), self._last_ns)
            self._add(self.metrics_topic(), "metrics", data, max(int(log_time_ns), 0))

    def flush(self) -> None:
        """Finish the chunk in progress and hand everything to the OS."""
        with self._lock:
            if not self._closed:
                self._writer.flush()
                self._file.flush()
                self._last_flush = time.monotonic()

    def close(self) -> None:
        """Write the summary and footer (indexed file) and close; safe to call twice."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
                self._file.flush()
            finally:
                self._file.close()


# -- reading --------------------------------------------------------------------------------


@dataclass
class RunRecord:
    """A recording read back as arrays indexed by step; steps nobody reported are NaN."""

    path: Path
    meta: dict[str, Any]
    agent_ids: list[str]
    steps: int  # last step seen (-1: none)
    truth: np.ndarray  # (T, Na, 2) m
    est: np.ndarray  # (T, Na, 2) m
    var: np.ndarray  # (T, Na) m^2
    u: np.ndarray  # (T, Na, 2) m per step
    f_a: np.ndarray  # (T, Na, 2)
    f_r: np.ndarray  # (T, Na, 2)
    f_is: np.ndarray  # (T, Na, 2)
    wp: np.ndarray  # (T, Na) float: waypoint index, NaN where no report
    done: np.ndarray  # (T, Na) float: 1.0 done, 0.0 not, NaN where no report
    crb: np.ndarray  # (T,) m, from truth messages (metrics where a truth is missing)
    rmse: np.ndarray | None  # (T,) m, from metrics messages (None: no metrics topic)
    events: list[dict[str, Any]] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    complete: bool = False  # footer read: the writer closed the file
    bad: int = 0  # messages that could not be decoded or placed
    summary: dict[str, Any] | None = None  # summary.json beside the recording, if any

    @property
    def T(self) -> int:
        return self.steps + 1


def find_mcap(run_dir_or_mcap_path: str | Path) -> Path:
    """The recording of a run directory (recording.mcap, else the first *.mcap by name), or
    the path itself."""
    p = Path(run_dir_or_mcap_path)
    if p.is_dir():
        if (p / MCAP_NAME).is_file():
            return p / MCAP_NAME
        found = sorted(p.glob("*.mcap"))
        if not found:
            raise FileNotFoundError(f"{p}: no .mcap recording in this run directory")
        return found[0]
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such recording")
    return p


def iter_records(f: Any) -> Iterator[Any]:
    """Every complete MCAP record of a stream in file order; stops quietly at a truncation."""
    reader = StreamReader(f, emit_chunks=True, validate_crcs=False)
    it = reader.records
    while True:
        try:
            rec = next(it)
        except StopIteration:
            return
        except Exception as e:  # EndOfFile, struct.error, bad lengths: the cut of a killed run
            log.debug("recording ends early: %s", type(e).__name__)
            return
        if isinstance(rec, Chunk):
            try:
                inner = breakup_chunk(rec, validate_crc=True)
            except Exception as e:  # an incomplete or corrupt last chunk
                log.debug("dropped an unreadable chunk: %s", type(e).__name__)
                return
            yield from inner
        else:
            yield rec


def iter_messages(path: str | Path) -> Iterator[tuple[str, dict[str, Any], int]]:
    """(topic, decoded JSON message, log_time_ns) in file order, tolerant of truncation."""
    for kind, a, b, c in _iter_all(find_mcap(path)):
        if kind == "message":
            yield a, b, c


def _iter_all(path: Path) -> Iterator[tuple[str, Any, Any, Any]]:
    channels: dict[int, McapChannel] = {}
    with open(path, "rb") as f:
        for rec in iter_records(f):
            if isinstance(rec, Schema):
                continue
            if isinstance(rec, McapChannel):
                channels[rec.id] = rec
            elif isinstance(rec, McapMessage):
                ch = channels.get(rec.channel_id)
                if ch is None or ch.message_encoding != "json":
                    yield "bad", None, None, None
                    continue
                try:
                    msg = json.loads(rec.data)
                except ValueError:
                    yield "bad", ch.topic, None, None
                    continue
                yield "message", ch.topic, msg, rec.log_time
            elif isinstance(rec, Metadata):
                yield "metadata", rec.name, rec.metadata, None
            elif isinstance(rec, Attachment):
                yield "attachment", rec.name, rec.data, None
            elif isinstance(rec, Footer):
                yield "footer", None, None, None


def _vec2(v: Any) -> tuple[float, float]:
    x, y = v
    return float(x), float(y)


def read_run(run_dir_or_mcap_path: str | Path) -> RunRecord:
    """Read a recording (complete or cut short by a kill) into per-step arrays."""
    path = find_mcap(run_dir_or_mcap_path)
    meta: dict[str, Any] = {}
    counts: Counter[str] = Counter()
    truths: dict[int, dict[str, Any]] = {}
    reports: dict[tuple[int, str], dict[str, Any]] = {}
    metrics: dict[int, dict[str, Any]] = {}
    events: list[dict[str, Any]] = []
    complete = False
    bad = 0
    have_metrics = False
    for kind, a, b, c in _iter_all(path):
        if kind == "message":
            topic, msg, ns = a, b, c
            counts[topic] += 1
            if topic == SCENE_TOPIC or not isinstance(msg, dict):
                continue
            t = msg.get("type")
            step = msg.get("step")
            if t in ("truth", "report", "metrics", "event") and not (
                isinstance(step, int) and not isinstance(step, bool) and 0 <= step <= MAX_STEPS
            ):
                bad += 1
                continue
            step = cast(int, step)  # checked above for the types that use it
            if t == "truth":
                truths[step] = msg
            elif t == "report":
                reports[(step, str(msg.get("id")))] = msg
            elif t == "metrics":
                have_metrics = True
                metrics[step] = msg
            elif t == "event":
                events.append({**msg, "log_time_ns": ns})
        elif kind == "metadata" and a == META_NAME:
            for k, v in b.items():
                try:
                    meta[k] = json.loads(v)
                except ValueError:
                    meta[k] = v
        elif kind == "footer":
            complete = True
        elif kind == "bad":
            bad += 1

    ids: list[str] = []
    scen = meta.get("scenario")
    if isinstance(scen, dict):
        ids = sorted(str(a["id"]) for a in scen.get("agents", []) if isinstance(a, dict))
    extra = {str(i) for m in truths.values() for i in (m.get("ids") or [])}
    extra |= {aid for _, aid in reports}
    ids += sorted(extra - set(ids))
    slot = {aid: k for k, aid in enumerate(ids)}
    steps = max([*truths, *(s for s, _ in reports), *metrics], default=-1)
    T, Na = steps + 1, len(ids)

    def nan(*shape: int) -> np.ndarray:
        return np.full(shape, np.nan)

    truth, est, u = nan(T, Na, 2), nan(T, Na, 2), nan(T, Na, 2)
    f_a, f_r, f_is = nan(T, Na, 2), nan(T, Na, 2), nan(T, Na, 2)
    var, wp, done = nan(T, Na), nan(T, Na), nan(T, Na)
    crb = nan(T)
    rmse = nan(T) if have_metrics else None
    for s, m in truths.items():
        try:
            for aid, p in zip(m["ids"], m["pos"]):
                truth[s, slot[str(aid)]] = _vec2(p)
            crb[s] = float(m["crb"])
        except (KeyError, TypeError, ValueError):
            bad += 1
    for (s, aid), m in reports.items():
        k = slot[aid]
        try:
            est[s, k] = _vec2(m["est"])
            var[s, k] = float(m["var"])
            u[s, k] = _vec2(m["u"])
            wp[s, k] = float(m["wp"])
            done[s, k] = 1.0 if m["done"] else 0.0
            fo = m.get("forces")
            if isinstance(fo, dict):
                f_a[s, k], f_r[s, k], f_is[s, k] = _vec2(fo["a"]), _vec2(fo["r"]), _vec2(fo["is"])
        except (KeyError, TypeError, ValueError):
            bad += 1
    if rmse is not None:
        for s, m in metrics.items():
            v = m.get("rmse")
            if isinstance(v, int | float) and not isinstance(v, bool):
                rmse[s] = float(v)
            if np.isnan(crb[s]) and isinstance(m.get("crb"), int | float):
                crb[s] = float(m["crb"])
    events.sort(key=lambda e: (e.get("step", 0), e.get("log_time_ns", 0)))
    summary = None
    sp = path.parent / "summary.json"
    if sp.is_file():
        try:
            summary = json.loads(sp.read_text())
        except (OSError, ValueError):
            summary = None
    return RunRecord(
        path=path,
        meta=meta,
        agent_ids=ids,
        steps=steps,
        truth=truth,
        est=est,
        var=var,
        u=u,
        f_a=f_a,
        f_r=f_r,
        f_is=f_is,
        wp=wp,
        done=done,
        crb=crb,
        rmse=rmse,
        events=events,
        counts=dict(counts),
        complete=complete,
        bad=bad,
        summary=summary,
    )


def read_attachment(run_dir_or_mcap_path: str | Path, name: str = "scenario.json") -> bytes | None:
    """The bytes of a named attachment (e.g. scenario.json), or None."""
    for kind, a, b, _ in _iter_all(find_mcap(run_dir_or_mcap_path)):
        if kind == "attachment" and a == name:
            return b
    return None
