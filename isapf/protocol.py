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
from dataclasses import dataclass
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


def _num(v: Any, name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise BadMessage("bad_type", f"{name}: expected a number, got {type(v).__name__}")
    f = float(v)
    if not math.isfinite(f):
        raise BadMessage("non_finite", f"{name}: {v!r}")
    return f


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


def _vec(v: Any, name: str, n: int) -> list[float]:
    if not isinstance(v, list | tuple) or len(v) != n:
        raise BadMessage("bad_shape", f"{name}: expected {n} numbers")
    return [_num(x, f"{name}[{i}]") for i, x in enumerate(v)]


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


def _vec3(x: Any, n: str) -> list[float]:
    return _vec(x, n, 3)


_link_fields = _map(
    {
        "tx": _str,
        "kind": _str,
        "rss": _num,
        "pos": _vec2,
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
    return [_vec2(x, f"{name}[{i}]") for i, x in enumerate(v)]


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

SPECS: dict[str, tuple[dict[str, Callable[[Any, str], Any]], tuple[str, ...]]] = {
    "hello": (
        {"role": _str, "id": _str, "pid": _int, "host": _str, "version": _str, "incarnation": _int},
        ("host", "version", "incarnation"),
    ),
    "beacon": (
        {"id": _str, "pos": _vec2, "P0": _num, "seq": _int, "malformed": _malformed},
        ("P0", "malformed"),
    ),
    "obs": (
        {"id": _str, "step": _int, "links": _links, "true_pos": _opt(_vec2), "run": _str},
        ("true_pos", "run"),
    ),
    "report": (
        {
            "id": _str,
            "step": _int,
            "est": _vec2,
            "var": _nonneg,
            "u": _vec2,
            "wp": _int,
            "done": _bool,
            "beacon": _map({"pos": _vec2, "var": _nonneg, "info": _vec3}),
            "forces": _map({"a": _vec2, "r": _vec2, "is": _vec2}),
            "track": _map({"cov": _vec3, "cusum": _nonneg}),
            "refs": _int,
            "determined": _bool,
            "done_step": lambda x, n: _int(x, n, -1),
            "run": _str,
            "malformed": _malformed,
        },
        ("forces", "track", "refs", "determined", "done_step", "run", "malformed"),
    ),
    "truth": (
        {"step": _int, "ids": _ids, "pos": _points, "crb": _num, "links": _int},
        ("links",),
    ),
    "event": (
        {"step": _int, "kind": _str, "node": _str, "detail": _any, "t": _num},
        ("detail", "t", "node"),
    ),
    "result": ({"summary": _any}, ()),
    "config": (
        {
            "run": _str,
            "scenario": _any,
            "options": _options,
            # the run's options an agent takes from the world (isapf/options.py: seed, z_is,
            # mode), each checked against the table
            **{o.name: _option(o.name) for o in opt_table.RUN if o.agent},
            "step": _int,
            "waypoints": _any,
            "resume": _any,
            "rate": _nonneg,
            "busy_s": _nonneg,
        },
        ("waypoints", "resume", "rate", "busy_s"),
    ),
    "mission": ({"id": _str, "waypoints": _points, "step": _int}, ()),
    # agent -> world: "I hold step `step`'s observation and am still computing" (a slow agent
    # is waited for in lockstep; a silent one is a missed step)
    "busy": ({"id": _str, "step": _int, "run": _str}, ()),
    "fault": (
        {
            "fault_id": _str,
            "kind": _str,
            "duration_s": _opt(_nonneg),
            "delay_ms": _nonneg,
            "probability": _nonneg,
            "step": _int,
            "steps": _opt(_int),
            "lockstep": _bool,
            "seed": _int,
            "end": _bool,
        },
        ("duration_s", "delay_ms", "probability", "step", "steps", "lockstep", "seed", "end"),
    ),
}


# -- fast paths for the per-step messages ------------------------------------------------------
# The same checks as SPECS, written out for speed; on any failure they return None and the
# generic validator runs to name the problem (it stays the authority).


def _ok_num(x: Any) -> bool:
    t = type(x)
    return (t is float and x - x == 0.0) or t is int  # x - x is nan for nan and inf


def _ok_vec(v: Any, n: int) -> bool:
    if type(v) is not list or len(v) != n:
        return False
    for x in v:
        t = type(x)
        if not ((t is float and x - x == 0.0) or t is int):
            return False
    return True


def _ok_str(v: Any) -> bool:
    return type(v) is str and len(v) <= MAX_STR


def _ok_step(v: Any) -> bool:
    return type(v) is int and 0 <= v <= 1 << 62


def _fast_malformed(v: Any, out: dict[str, Any]) -> bool:
    """Check a `malformed` field and copy it into `out`; False if it is invalid."""
    if type(v) is not dict or not _ok_step(v.get("incarnation")):
        return False
    c = v.get("counts")
    if type(c) is not dict or len(c) > MAX_KINDS:
        return False
    if not all(_ok_str(k) and _ok_step(n) for k, n in c.items()):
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
            and _ok_num(ln.get("rss"))
            and _ok_vec(ln.get("pos"), 2)
        ):
            return None
        if "var" in ln and not (_ok_num(ln["var"]) and ln["var"] >= 0):
            return None
        if "info" in ln and not _ok_vec(ln["info"], 3):
            return None
        if "seq" in ln and not _ok_step(ln["seq"]):
            return None
    out = {"id": m["id"], "step": m["step"], "links": links}
    if "true_pos" in m:
        tp = m["true_pos"]
        if tp is not None and not _ok_vec(tp, 2):
            return None
        out["true_pos"] = tp
    if "run" in m:
        if not _ok_str(m["run"]):
            return None
        out["run"] = m["run"]
    return out


def _fast_report(m: dict[str, Any]) -> dict[str, Any] | None:
    b = m.get("beacon")
    if not (
        _ok_str(m.get("id"))
        and _ok_step(m.get("step"))
        and _ok_vec(m.get("est"), 2)
        and _ok_num(m.get("var"))
        and m["var"] >= 0
        and _ok_vec(m.get("u"), 2)
        and _ok_step(m.get("wp"))
        and type(m.get("done")) is bool
        and type(b) is dict
        and _ok_vec(b.get("pos"), 2)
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
        ):
            return None
        out["track"] = {"cov": tr["cov"], "cusum": tr["cusum"]}
    if "refs" in m:
        if not _ok_step(m["refs"]):
            return None
        out["refs"] = m["refs"]
    if "determined" in m:
        if type(m["determined"]) is not bool:
            return None
        out["determined"] = m["determined"]
    if "done_step" in m:
        ds = m["done_step"]
        if not (type(ds) is int and -1 <= ds <= 1 << 62):
            return None
        out["done_step"] = ds
    if "run" in m:
        if not _ok_str(m["run"]):
            return None
        out["run"] = m["run"]
    if "malformed" in m and not _fast_malformed(m["malformed"], out):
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
    if not all(_ok_str(i) for i in ids) or not all(_ok_vec(q, 2) for q in pos):
        return None
    out = {"step": m["step"], "ids": ids, "pos": pos, "crb": m["crb"]}
    if "links" in m:
        if not _ok_step(m["links"]):
            return None
        out["links"] = m["links"]
    return out


def _fast_beacon(m: dict[str, Any]) -> dict[str, Any] | None:
    if not (_ok_str(m.get("id")) and _ok_vec(m.get("pos"), 2) and _ok_step(m.get("seq"))):
        return None
    out = {"id": m["id"], "pos": m["pos"], "seq": m["seq"]}
    if "P0" in m:
        if not _ok_num(m["P0"]):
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

    @property
    def all(self) -> str:
        return f"{self.prefix}/**"
