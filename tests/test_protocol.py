"""The wire protocol: valid messages round-trip; anything else is a BadMessage, never a crash."""

from __future__ import annotations

import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from isapf.protocol import (
    MAX_ABS,
    MAX_COORD,
    MAX_DB,
    MAX_PAYLOAD,
    MAX_STEP,
    VERSION,
    BadMessage,
    Keys,
    Rejects,
    decode,
    encode,
)

# (the validators refuse what is well-typed but impossible: numbers beyond these bounds)
finite = st.floats(-MAX_ABS, MAX_ABS, allow_nan=False, width=64)
coord = st.floats(-MAX_COORD, MAX_COORD, allow_nan=False, width=64)
power = st.floats(-MAX_DB, MAX_DB, allow_nan=False, width=64)
nonneg = st.floats(min_value=0, max_value=MAX_ABS, allow_nan=False)
vec2 = st.lists(finite, min_size=2, max_size=2)
pos2 = st.lists(coord, min_size=2, max_size=2)
vec3 = st.lists(finite, min_size=3, max_size=3)
ident = st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789_-", min_size=1, max_size=12)
step = st.integers(min_value=0, max_value=MAX_STEP)
tok = st.integers(min_value=0, max_value=2**62)

malformed = st.fixed_dictionaries(
    {
        "incarnation": st.integers(0, 2**31),
        "counts": st.dictionaries(ident, st.integers(0, 10**9), max_size=6),
    }
)
link = st.fixed_dictionaries(
    {"tx": ident, "kind": st.sampled_from(["anchor", "agent"]), "rss": power, "pos": pos2},
    optional={"var": nonneg, "info": vec3},
)
obs = st.fixed_dictionaries(
    {"type": st.just("obs"), "id": ident, "step": step, "links": st.lists(link, max_size=12)},
    optional={"true_pos": pos2, "run": ident, "tok": tok},
)
report = st.fixed_dictionaries(
    {
        "type": st.just("report"),
        "id": ident,
        "step": step,
        "est": pos2,
        "var": nonneg,
        "u": pos2,
        "wp": st.integers(0, 100),
        "done": st.booleans(),
        "beacon": st.fixed_dictionaries({"pos": pos2, "var": nonneg, "info": vec3}),
    },
    optional={
        "forces": st.fixed_dictionaries({"a": vec2, "r": vec2, "is": vec2}),
        "track": st.fixed_dictionaries(
            {"cov": vec3, "cusum": nonneg}, optional={"restarts": st.integers(0, 10**6)}
        ),
        "refs": st.integers(0, 100),
        "determined": st.booleans(),
        "done_step": st.integers(-1, 10**6),
        "malformed": malformed,
        "tok": tok,
        "incarnation": st.integers(0, 2**31),
    },
)
beacon = st.fixed_dictionaries(
    {"type": st.just("beacon"), "id": ident, "pos": pos2, "seq": st.integers(0, 10**9)},
    optional={"malformed": malformed, "P0": power},
)
truth = st.fixed_dictionaries(
    {
        "type": st.just("truth"),
        "step": step,
        "ids": st.lists(ident, max_size=5),
        "pos": st.lists(pos2, max_size=5),
        "crb": finite,
    },
    optional={"run": ident, "tok": tok},
)
valid = st.one_of(obs, report, beacon, truth)


@settings(max_examples=300, deadline=None)
@given(valid)
def test_valid_messages_round_trip(msg):
    out = decode(encode(msg))
    for k, v in msg.items():
        assert out[k] == v


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=2048))
def test_garbage_is_bad_message_never_a_crash(data):
    try:
        decode(data)
    except BadMessage as e:
        assert e.kind
    # anything else propagates and fails the test


junk = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=5)
    | st.binary(max_size=5),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=5), c, max_size=4),
    max_leaves=12,
)


@settings(max_examples=500, deadline=None)
@given(valid, st.data())
def test_mutated_fields_are_rejected_or_valid(msg, data):
    """Replace one field by arbitrary junk: decode either accepts a valid value or raises."""
    key = data.draw(st.sampled_from(sorted(msg)))
    m = dict(msg)
    m[key] = data.draw(junk)
    try:
        out = decode(encode(m))
    except BadMessage:
        return

    # accepted: then everything numeric in it is finite
    def check(x):
        if isinstance(x, float):
            assert math.isfinite(x)
        elif isinstance(x, dict):
            for v in x.values():
                check(v)
        elif isinstance(x, list):
            for v in x:
                check(v)

    if key != "detail":
        check(out)


_GOOD_REPORT = {
    "type": "report",
    "id": "a",
    "step": 1,
    "est": [0, 0],
    "var": 0,
    "u": [0, 0],
    "wp": 0,
    "done": False,
    "beacon": {"pos": [0, 0], "var": 0, "info": [0, 0, 0]},
}


@pytest.mark.parametrize(
    "bad,kind",
    [
        ({"v": 2, "type": "beacon", "id": "a", "pos": [0, 0], "seq": 1}, "wrong_version"),
        ({"type": "beacon", "id": "a", "pos": [0, 0], "seq": 1}, "wrong_version"),
        ({"v": VERSION, "type": "nonsense"}, "unknown_type"),
        (
            {"v": VERSION, "type": "beacon", "id": "a", "pos": [0, float("nan")], "seq": 1},
            "non_finite",
        ),
        (
            {"v": VERSION, "type": "beacon", "id": "a", "pos": [0, float("inf")], "seq": 1},
            "non_finite",
        ),
        ({"v": VERSION, "type": "beacon", "id": "a", "pos": [0], "seq": 1}, "bad_shape"),
        ({"v": VERSION, "type": "beacon", "id": "a", "pos": [0, 0], "seq": "1"}, "bad_type"),
        ({"v": VERSION, "type": "beacon", "id": "a", "pos": [0, 0]}, "missing_field"),
        ({"v": VERSION, "type": "beacon", "id": "a" * 1000, "pos": [0, 0], "seq": 1}, "too_long"),
        (
            {
                "v": VERSION,
                "type": "report",
                "id": "a",
                "step": -1,
                "est": [0, 0],
                "var": 0,
                "u": [0, 0],
                "wp": 0,
                "done": False,
                "beacon": {"pos": [0, 0], "var": 0, "info": [0, 0, 0]},
            },
            "out_of_range",
        ),
        (
            {
                "v": VERSION,
                "type": "report",
                "id": "a",
                "step": 1,
                "est": [0, 0],
                "var": -1.0,
                "u": [0, 0],
                "wp": 0,
                "done": False,
                "beacon": {"pos": [0, 0], "var": 0, "info": [0, 0, 0]},
            },
            "out_of_range",
        ),
    ],
)
def test_bad_messages_name_their_kind(bad, kind):
    with pytest.raises(BadMessage) as e:
        decode(msgpack.packb(bad))
    assert e.value.kind == kind


_OBS = {"v": VERSION, "type": "obs", "id": "a", "step": 1, "run": "r", "tok": 5}
_LINK = {"tx": "N1", "kind": "anchor", "rss": -40.0, "pos": [1.0, 2.0]}
_TRUTH = {"v": VERSION, "type": "truth", "step": 1, "ids": ["a"], "pos": [[1.0, 2.0]], "crb": 1.0}


@pytest.mark.parametrize(
    "bad",
    [
        {**_GOOD_REPORT, "v": VERSION, "est": [-1e308, 0.0]},
        {**_GOOD_REPORT, "v": VERSION, "est": [0.0, 2e6]},
        {**_GOOD_REPORT, "v": VERSION, "u": [1e7, 0.0]},
        {**_GOOD_REPORT, "v": VERSION, "var": 1e308},
        {**_GOOD_REPORT, "v": VERSION, "step": 10**9},
        {**_GOOD_REPORT, "v": VERSION, "step": MAX_STEP + 1},
        {**_GOOD_REPORT, "v": VERSION, "done_step": 10**9},
        {**_GOOD_REPORT, "v": VERSION, "beacon": {"pos": [1e308, 0], "var": 0, "info": [0] * 3}},
        {**_GOOD_REPORT, "v": VERSION, "beacon": {"pos": [0, 0], "var": 0, "info": [0, 1e300, 0]}},
        {"v": VERSION, "type": "beacon", "id": "a", "pos": [1e308, 0.0], "seq": 1},
        {"v": VERSION, "type": "beacon", "id": "a", "pos": [0.0, 0.0], "seq": 1, "P0": -1e308},
        {"v": VERSION, "type": "beacon", "id": "a", "pos": [0.0, 0.0], "seq": 1, "P0": 1e4},
        {**_OBS, "links": [{**_LINK, "rss": -1e308}]},
        {**_OBS, "links": [{**_LINK, "pos": [-1e308, 0.0]}]},
        {**_OBS, "links": [], "true_pos": [1e308, 0.0]},
        {**_OBS, "links": [], "step": 10**9},
        {**_TRUTH, "pos": [[1e308, 0.0]]},
        {**_TRUTH, "crb": 1e308},
        {**_TRUTH, "step": 10**9},
        {"v": VERSION, "type": "busy", "id": "a", "step": 10**9, "run": "r"},
        {"v": VERSION, "type": "event", "step": 10**9, "kind": "started"},
        {"v": VERSION, "type": "mission", "id": "a", "waypoints": [[1e308, 0]], "step": 0},
    ],
)
def test_impossible_values_are_out_of_range(bad):
    """Well-typed but impossible (a position or power of +-1e308, a step 10^9 ahead):
    refused by the validators (fast path and generic alike), counted as out_of_range."""
    with pytest.raises(BadMessage) as e:
        decode(msgpack.packb(bad))
    assert e.value.kind == "out_of_range", e.value


_BEACON = {"v": VERSION, "type": "beacon", "id": "a", "pos": [0, 0], "seq": 1}


@pytest.mark.parametrize(
    "field,kind",
    [
        ([1, 2], "bad_type"),
        ({"counts": {"bad_type": 1}}, "missing_field"),
        ({"incarnation": -1, "counts": {}}, "out_of_range"),
        ({"incarnation": 1, "counts": {"bad_type": -1}}, "out_of_range"),
        ({"incarnation": 1, "counts": {"bad_type": 1.5}}, "bad_type"),
        ({"incarnation": 1, "counts": {"x" * 1000: 1}}, "too_long"),
        ({"incarnation": 1, "counts": {f"k{i}": 1 for i in range(65)}}, "too_long"),
        ({"incarnation": 1, "counts": "bad_type=1"}, "bad_type"),
    ],
)
def test_a_nodes_malformed_counts_are_validated(field, kind):
    """The counts an agent or anchor sends along are checked like every other field."""
    for base in (_BEACON, {**_GOOD_REPORT, "v": VERSION}):
        with pytest.raises(BadMessage) as e:
            decode(msgpack.packb({**base, "malformed": field}))
        assert e.value.kind == kind, base["type"]
    ok = {"incarnation": 7, "counts": {"bad_type": 3, "wrong_run": 1}}
    assert decode(msgpack.packb({**_BEACON, "malformed": ok}))["malformed"] == ok


def test_rejects_field_is_none_until_something_is_dropped():
    r = Rejects()
    assert r.field(5) is None
    r.add(BadMessage("bad_type", "x"))
    r.add(BadMessage("bad_type", "x"))
    assert r.field(5) == {"incarnation": 5, "counts": {"bad_type": 2}}
    decode(encode({**_GOOD_REPORT, "malformed": r.field(5)}))  # valid on the wire


def test_huge_payload_is_dropped_unread():
    with pytest.raises(BadMessage) as e:
        decode(b"\x00" * (MAX_PAYLOAD + 1))
    assert e.value.kind == "too_large"


def test_expect_type():
    m = encode({"type": "beacon", "id": "a", "pos": [0, 0], "seq": 1})
    with pytest.raises(BadMessage) as e:
        decode(m, "obs")
    assert e.value.kind == "unexpected_type"


def test_rejects_count_and_log_once(caplog):
    r = Rejects()
    for _ in range(5):
        r.add(BadMessage("bad_type", "x"), "k")
    r.add(BadMessage("non_finite", "y"), "k")
    assert r.counts == {"bad_type": 5, "non_finite": 1}
    assert r.total == 6
    assert sum("dropped a malformed message" in rec.message for rec in caplog.records) == 2


def test_keys_live_under_the_swarm_prefix():
    k = Keys("demo")
    for key in (
        k.beacon("A1"),
        k.obs("a"),
        k.report("a"),
        k.truth,
        k.event,
        k.result,
        k.ctl("status"),
        k.hello("agent", "a"),
        k.alive("agent", "a"),
    ):
        assert key.startswith("isapf/demo/")
    for bad in ("", "a/b", "a*", "x$"):
        with pytest.raises(ValueError):
            Keys(bad)


# -- the fast validators agree with the generic one -----------------------------------------


def _generic(m, t=None):
    from isapf.protocol import SPECS, _check_fields

    t = t or m["type"]
    spec, optional = SPECS[t]
    return _check_fields(m, spec, optional, t)


@settings(max_examples=400, deadline=None)
@given(valid)
def test_fast_paths_equal_generic_on_valid(msg):
    from isapf.protocol import _FAST

    m = msgpack.unpackb(encode(msg), raw=False)
    fast = _FAST[m["type"]](m)
    assert fast is not None
    assert fast == _generic(m)


@settings(max_examples=1000, deadline=None)
@given(valid, st.data())
def test_fast_paths_never_accept_what_generic_rejects(msg, data):
    """Mutate a field (or a link's field): a fast accept implies a generic accept, same value."""
    from isapf.protocol import _FAST

    m = msgpack.unpackb(encode(msg), raw=False)
    t = m["type"]
    fn = _FAST[t]
    target = m
    if m["type"] == "obs" and m["links"] and data.draw(st.booleans()):
        target = m["links"][data.draw(st.integers(0, len(m["links"]) - 1))]
    elif m["type"] == "report" and data.draw(st.booleans()):
        target = m["beacon"]
    if "malformed" in m and data.draw(st.booleans()):  # a node's counts, or one of them
        target = m["malformed"]
        if target["counts"] and data.draw(st.booleans()):
            target = target["counts"]
    key = data.draw(st.sampled_from(sorted(target)))
    target[key] = data.draw(junk)
    fast = fn(m)
    if fast is None:
        return
    try:
        assert fast == _generic(m, t)
    except BadMessage as e:  # pragma: no cover - this is the failure the test looks for
        raise AssertionError(f"fast path accepted what the generic rejects: {e}") from None
