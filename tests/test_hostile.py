"""Hostile input: a peer that publishes junk and forgeries on every key of a running swarm.

The peer (this file run as a script) is a separate process on the same router. For the whole
run it publishes, on every key under `isapf/<swarm>/` that the swarm uses and on made-up ones:
garbage bytes, empty payloads, msgpack that is not a map, wrong and missing versions, unknown
types, every message type with missing fields, wrong types, NaN and +-inf, wrong shapes,
over-long strings and huge payloads; and, once the mission runs (it learns the run id and the
step from the traffic it reads), forgeries: reports and observations claiming another agent's
id or a wrong step (with and without the right run id), hellos and beacons claiming the
scenario's nodes, liveliness tokens claiming them, queries with junk bodies. The swarm must
not crash and the lockstep result (truth_digest) must equal the clean run's with the same seed.

What a put-only peer that reads the traffic can still do is listed in FAULTS.md ("Hostile
input"): it needs the router's ACL to close.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from swarm_util import ISAPF, kill_tree, run_cli, summary, swarm_name

from isapf.protocol import sum_counts

AGENTS = ("agent1", "agent2")
ANCHORS = ("N1", "N2", "N3", "N4", "N5")
NAN, INF = math.nan, math.inf


# -- the hostile peer ---------------------------------------------------------------------------


def _nested(depth: int) -> Any:
    x: Any = 1
    for _ in range(depth):
        x = [x]
    return x


def _junk_messages(rnd: random.Random) -> list[Any]:
    """Payloads that are wrong in form: every one must be dropped by validation."""
    import msgpack

    def pack(m: Any) -> bytes:
        return msgpack.packb(m, use_bin_type=True)

    good_report = {
        "v": 1,
        "type": "report",
        "id": "agent1",
        "step": 3,
        "est": [1.0, 2.0],
        "var": 0.1,
        "u": [0.0, 0.0],
        "wp": 0,
        "done": False,
        "beacon": {"pos": [1.0, 2.0], "var": 0.1, "info": [0.0, 0.0, 0.0]},
    }
    out: list[Any] = [
        b"",
        b"\x00",
        bytes(rnd.getrandbits(8) for _ in range(64)),
        b"\xc1" * 16,  # never-used msgpack byte
        b"\xdf\xff\xff\xff\xff",  # map32 claiming 4G entries
        b"\xdd\x7f\xff\xff\xff",  # array32 claiming 2G items
        b"not msgpack at all",
        json.dumps({"v": 1, "type": "report"}).encode(),
        pack([1, 2, 3]),
        pack("a string"),
        pack(42),
        pack(None),
        pack({}),
        pack({"type": "report"}),  # no version
        pack({**good_report, "v": 2}),
        pack({**good_report, "v": "1"}),
        pack({**good_report, "v": None}),
        pack({"v": 1, "type": "nonsense"}),
        pack({"v": 1, "type": 7}),
        pack({1: 2, "v": 1, "type": "hello"}),  # non-string map key
        pack({"v": 1, "type": "report", "id": "agent1"}),  # missing fields
        pack({**good_report, "step": "3"}),
        pack({**good_report, "step": -1}),
        pack({**good_report, "step": True}),
        pack({**good_report, "step": 1 << 63}),
        pack({**good_report, "est": [NAN, 1.0]}),
        pack({**good_report, "est": [INF, 1.0]}),
        pack({**good_report, "est": [-INF, -INF]}),
        pack({**good_report, "var": -1.0}),
        pack({**good_report, "var": NAN}),
        pack({**good_report, "est": [1.0]}),
        pack({**good_report, "est": [1.0, 2.0, 3.0]}),
        pack({**good_report, "est": "1,2"}),
        pack({**good_report, "beacon": {"pos": [1.0, 2.0]}}),
        pack({**good_report, "beacon": [1, 2]}),
        pack({**good_report, "done": "yes"}),
        pack({**good_report, "id": "x" * 10_000}),
        pack({**good_report, "id": 5}),
        pack({"v": 1, "type": "obs", "id": "agent1", "step": 1, "links": "none"}),
        pack(
            {
                "v": 1,
                "type": "obs",
                "id": "agent1",
                "step": 1,
                "links": [{"tx": "N1", "kind": "anchor", "rss": NAN, "pos": [0.0, 0.0]}],
            }
        ),
        pack(
            {
                "v": 1,
                "type": "obs",
                "id": "agent1",
                "step": 1,
                "links": [{"tx": "N1", "kind": "laser", "rss": -50.0, "pos": [0.0, 0.0]}],
            }
        ),
        pack({"v": 1, "type": "obs", "id": "agent1", "step": 1, "links": [{}] * 5000}),
        pack({"v": 1, "type": "beacon", "id": "N1", "pos": [INF, 0.0], "seq": 0}),
        pack({"v": 1, "type": "beacon", "id": "N1", "pos": [0.0, 0.0], "seq": -5}),
        pack({"v": 1, "type": "hello", "role": "agent", "id": "agent1", "pid": "1"}),
        pack({"v": 1, "type": "hello", "role": ["agent"], "id": "agent1", "pid": 1}),
        pack({"v": 1, "type": "truth", "step": 1, "ids": "agent1", "pos": [], "crb": 1.0}),
        pack({"v": 1, "type": "truth", "step": 1, "ids": [], "pos": [[NAN, 0.0]], "crb": 1.0}),
        pack({"v": 1, "type": "event", "step": "x", "kind": "node_lost"}),
        pack({"v": 1, "type": "result"}),
        pack({"v": 1, "type": "config", "run": 1}),
        pack({"v": 1, "type": "mission", "id": "agent1", "waypoints": [[NAN, 1.0]], "step": 0}),
        pack({"v": 1, "type": "mission", "id": "agent1", "waypoints": "home", "step": 0}),
        pack({"v": 1, "type": "fault", "fault_id": "x", "kind": "partition", "duration_s": -1.0}),
        pack({"v": 1, "type": "fault", "fault_id": 3, "kind": "drop"}),
        pack({"v": 1, "type": "fault", "kind": "partition"}),
        pack(_nested(40)),  # deep nesting
    ]
    return out


def _huge(rnd: random.Random) -> list[bytes]:
    import msgpack

    return [
        b"\x00" * (1_500_000),  # over the protocol's size limit
        msgpack.packb({"v": 1, "type": "report", "id": "a" * 900_000}),  # under it: bad field
        msgpack.packb({"v": 1, "type": "truth", "step": 0, "ids": ["x"] * 60_000}),
    ]


def _forgeries(run: str, t: int) -> list[tuple[str, dict[str, Any]]]:
    """(key suffix, message) that claim real ids but are wrong for the world (the step, the
    run, the id): the swarm must drop them. `run`/`t` are what the peer read off the wire."""
    far = t + 100_000
    past = t - 3  # the world is at step t or later: t - 3 is over (used once t >= 3)
    wrong = (far, past, 0) if t >= 3 else (far,)

    def report(aid: str, step: int, run_id: str | None, est: tuple[float, float] = (5.0, 5.0)):
        m: dict[str, Any] = {
            "type": "report",
            "id": aid,
            "step": step,
            "est": list(est),
            "var": 0.01,
            "u": [0.3, -0.3],
            "wp": 1,
            "done": True,
            "done_step": step,
            "beacon": {"pos": list(est), "var": 0.01, "info": [1.0, 0.0, 1.0]},
        }
        if run_id is not None:
            m["run"] = run_id
        return m

    def obs(aid: str, step: int, run_id: str | None) -> dict[str, Any]:
        m: dict[str, Any] = {
            "type": "obs",
            "id": aid,
            "step": step,
            "links": [{"tx": "N1", "kind": "anchor", "rss": -20.0, "pos": [100.0, 100.0]}],
        }
        if run_id is not None:
            m["run"] = run_id
        return m

    out: list[tuple[str, dict[str, Any]]] = []
    for a, b in ((AGENTS[0], AGENTS[1]), (AGENTS[1], AGENTS[0])):
        # another agent's id on this agent's key, at the current step, with the right run
        out.append((f"agent/{a}/report", report(b, t, run)))
        # this agent's id at wrong steps: far ahead, just behind; right, wrong and no run id
        for step in wrong:
            for rid in (run, "forged-run", None):
                out.append((f"agent/{a}/report", report(a, step, rid)))
        out.append((f"agent/{a}/report", report(a, t, "forged-run")))
        out.append((f"agent/{a}/report", report(a, t, None)))
        # observations claiming to come from the world: wrong run, no run, old steps
        out.append((f"agent/{a}/obs", obs(a, t + 1, "forged-run")))
        out.append((f"agent/{a}/obs", obs(a, far, None)))
        if t >= 3:
            out.append((f"agent/{a}/obs", obs(a, past, run)))
        out.append((f"agent/{a}/obs", obs(b, t + 1, run)))  # another agent's obs
        out.append((f"agent/{a}/obs", obs(a, far, run)))  # the right run, far ahead
        # commands only the world gives: a new mission (lockstep has none), a fault
        out.append(
            (
                f"agent/{a}/mission",
                {"type": "mission", "id": a, "waypoints": [[1.0, 1.0]], "step": t},
            )
        )
        for kind in ("partition", "drop", "delay"):
            out.append(
                (
                    f"fault/agent/{a}",
                    {
                        "type": "fault",
                        "fault_id": f"forged-{kind}",
                        "kind": kind,
                        "duration_s": 5.0,
                        "probability": 1.0,
                        "delay_ms": 3000.0,
                        "step": t,
                    },
                )
            )
        # a second process claiming a live agent's id (a new incarnation)
        out.append(
            (
                f"hello/agent/{a}",
                {"type": "hello", "role": "agent", "id": a, "pid": 1, "incarnation": 12345},
            )
        )
    out.append(
        ("hello/agent/agent99", {"type": "hello", "role": "agent", "id": "agent99", "pid": 2})
    )
    out.append(("hello/anchor/Z9", {"type": "hello", "role": "anchor", "id": "Z9", "pid": 3}))
    for i, n in enumerate(ANCHORS):
        other = ANCHORS[(i + 1) % len(ANCHORS)]
        # a moved anchor, another anchor's id on this key, an unknown anchor
        out.append(
            (f"anchor/{n}/beacon", {"type": "beacon", "id": n, "pos": [-7.0, 3.0], "seq": 9})
        )
        out.append(
            (f"anchor/{n}/beacon", {"type": "beacon", "id": other, "pos": [1.0, 1.0], "seq": 1})
        )
    out.append(("anchor/Z9/beacon", {"type": "beacon", "id": "Z9", "pos": [1.0, 1.0], "seq": 0}))
    out.append(
        (
            "fault/anchor/N5",
            {"type": "fault", "fault_id": "forged-p", "kind": "partition", "duration_s": 9.0},
        )
    )
    # the world's own messages: a fault_start the launcher would execute, a finished mission
    for kind, node in (("kill", AGENTS[0]), ("stop", AGENTS[1]), ("router_restart", "")):
        detail = {"kind": kind, "id": f"forged-{kind}", "step": t, "duration": 5.0}
        if node:
            detail["node"] = node
        ev = {"type": "event", "step": t, "kind": "fault_start", "node": node, "detail": detail}
        out.append(("world/event", ev))
    out.append(
        ("world/event", {"type": "event", "step": t, "kind": "node_lost", "node": AGENTS[0]})
    )
    forged_summary = {"steps": 1, "completed": True, "truth": [], "truth_digest": "0" * 64}
    out.append(("world/result", {"type": "result", "summary": forged_summary}))
    out.append(
        (
            "world/truth",
            {
                "type": "truth",
                "step": t + 1,
                "ids": list(AGENTS),
                "pos": [[0, 0], [1, 1]],
                "crb": 1.0,
            },
        )
    )
    # a report from an agent that is not in the scenario, types on keys they do not belong to
    out.append(("agent/agent99/report", report("agent99", t, run)))
    out.append(("anchor/N1/beacon", report(AGENTS[0], t, run)))
    out.append(("hello/agent/agent1", report(AGENTS[0], t, run)))
    out.append((f"agent/{AGENTS[0]}/report", obs(AGENTS[0], t, run)))
    return out


def hostile_main(argv: list[str] | None = None) -> int:
    """Publish junk and forgeries until killed (or --seconds)."""
    import zenoh

    from isapf.protocol import Keys, decode, encode
    from isapf.zsession import client_config, connect_session

    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--swarm", required=True)
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--stats", help="write counts here (JSON) now and then")
    args = ap.parse_args(argv)
    keys = Keys(args.swarm)
    pre = keys.prefix
    rnd = random.Random(1234)
    junk = _junk_messages(rnd)
    huge = _huge(rnd)
    topics = [
        *(f"hello/{r}/{n}" for r, ns in (("agent", AGENTS), ("anchor", ANCHORS)) for n in ns),
        "hello/world/world",
        *(f"anchor/{n}/beacon" for n in ANCHORS),
        *(f"agent/{a}/{k}" for a in AGENTS for k in ("obs", "report", "mission")),
        *(f"fault/agent/{a}" for a in AGENTS),
        *(f"fault/anchor/{n}" for n in ANCHORS),
        "world/truth",
        "world/event",
        "world/result",
        "world/config",
        "ctl/fault",
        "ctl/stop",
        "agent/agent99/report",
        "anchor/Z9/beacon",
        "no/such/key",
        "x",
    ]
    seen = {"run": None, "step": 0}
    stats = {"puts": 0, "huge": 0, "forged": 0, "queries": 0, "tokens": 0}
    lock = threading.Lock()

    def on_obs(sample: zenoh.Sample) -> None:
        """The run id, from the world's observations: the first that decodes with a run id.

        None of our junk decodes with one, and we forge only once we know it, so until then
        every such obs is the world's (at whatever step we joined: waiting for step 0 raced
        with the peer's own start-up and left it forging nothing).
        """
        try:
            m = decode(sample.payload.to_bytes(), "obs")
        except Exception:
            return  # our own junk, or something else's
        if m.get("run") and seen["run"] is None:
            with lock:
                seen["run"] = m["run"]

    def on_status(step: int) -> None:
        with lock:
            seen["step"] = max(seen["step"], step)

    def on_term(signum: int, frame: Any) -> None:
        """The final counts, then out at once: the test stops us with SIGTERM, and a
        Zenoh session closed from a signal handler need not return."""
        if args.stats:
            Path(args.stats).write_text(json.dumps(stats))
        os._exit(0)

    signal.signal(signal.SIGTERM, on_term)
    deadline = time.monotonic() + args.seconds
    with connect_session(client_config([args.connect]), [args.connect], 60.0) as s:
        sub = s.declare_subscriber(f"{pre}/agent/*/obs", on_obs)
        tokens: list[Any] = []
        i = 0
        last_stats = 0.0
        try:
            while time.monotonic() < deadline:
                i += 1
                for topic in topics:
                    s.put(f"{pre}/{topic}", junk[(i + len(topic)) % len(junk)])
                    stats["puts"] += 1
                if i % 3 == 0:
                    for topic in topics[:: max(1, len(topics) // 6)]:
                        s.put(f"{pre}/{topic}", rnd.choice(junk))
                if i % 10 == 0:  # often enough that a loaded machine's short run still gets some
                    s.put(f"{pre}/{rnd.choice(topics)}", huge[(i // 10) % len(huge)])
                    stats["huge"] += 1
                if i % 5 == 0:  # the world's step, asked (our own forgeries carry steps too)
                    for r in s.get(f"{pre}/ctl/status", timeout=0.5):
                        if r.ok is not None:
                            with contextlib.suppress(Exception):
                                on_status(int(json.loads(r.ok.payload.to_bytes())["step"]))
                with lock:
                    run, t = seen["run"], seen["step"]
                if run is not None and i % 2 == 0:  # the mission runs: forge claims of real ids
                    for suffix, m in _forgeries(run, t):
                        s.put(f"{pre}/{suffix}", encode(m))
                        stats["forged"] += 1
                    if i % 10 == 0 and len(tokens) < 8:
                        for key in ("alive/agent/agent1", "alive/anchor/N5", "alive/world/world"):
                            tokens.append(s.liveliness().declare_token(f"{pre}/{key}"))
                            stats["tokens"] += 1
                    elif i % 10 == 6 and tokens:
                        for tok in tokens:
                            tok.undeclare()
                        tokens.clear()
                    if i % 7 == 0:
                        for verb, body in (
                            ("ctl/fault", b"{not json"),
                            ("ctl/fault", b'{"kind": "kill"}'),
                            ("ctl/fault", b'{"kind": "kill", "node": "agent1", "step": -1}'),
                            ("ctl/waypoints", b'{"agent": "agent1", "waypoints": [[1, 2]]}'),
                            ("ctl/fault_ack", b'{"id": 5}'),
                            ("ctl/nonsense", b"\xff\xfe"),
                            ("ctl/status", b"[]"),
                            ("world/config?id=" + "z" * 300, b""),
                            ("world/config?id=agent1;x=%00", b"\x00"),
                        ):
                            for _ in s.get(f"{pre}/{verb}", payload=body, timeout=0.5):
                                pass
                            stats["queries"] += 1
                if args.stats and time.monotonic() - last_stats > 0.5:
                    Path(args.stats).write_text(json.dumps(stats))
                    last_stats = time.monotonic()
                time.sleep(0.004)
        finally:
            for tok in tokens:
                tok.undeclare()
            sub.undeclare()
    return 0


# -- the replaying peer (issue 28) --------------------------------------------------------------

#: Fields that hold a step (or a counter like one): shifted in replayed copies.
STEP_FIELDS = ("t", "step", "tick", "seq", "k")
#: Shifts of a step field: far away, and within the mission (where a copy could pass for the
#: step to come: +1, +2 hit the next steps, +1000 a mission of ~1900 steps).
SHIFTS = (-1000, -1, 1, 2, 10, 100, 500, 1000, 10**9)
#: What each field is replaced by in turn.
FIELD_VALUES: tuple[Any, ...] = ("x", None, [1, 2, 3], {"a": 1}, NAN, INF, -1e308, 2**70)


def replay_mutants(payload: bytes, rnd: random.Random) -> list[bytes]:
    """A genuine message's replays: an exact copy, junk made of it (random bytes, a
    truncated copy, never-used bytes, empty), each field in turn replaced by wrong values
    (and a list field by NaNs), each step-like field shifted, and the version raised."""
    import msgpack

    out = [payload, bytes(rnd.getrandbits(8) for _ in range(len(payload) or 8))]
    out += [payload[: max(1, len(payload) // 2)], b"\xc1", b""]
    try:
        m = msgpack.unpackb(payload, raw=False)
    except Exception:
        return out
    if not isinstance(m, dict):
        return out

    def pack(x: dict[str, Any]) -> None:
        with contextlib.suppress(OverflowError, TypeError, ValueError):  # 2**70 does not pack
            out.append(msgpack.packb(x, use_bin_type=True))

    for k in m:
        if k in ("v", "type"):
            continue
        for v in FIELD_VALUES:
            pack({**m, k: v})
        if isinstance(m[k], list) and m[k]:
            pack({**m, k: [NAN] * len(m[k])})
    for k in STEP_FIELDS:
        if isinstance(m.get(k), int | float) and not isinstance(m.get(k), bool):
            for d in SHIFTS:
                pack({**m, k: m[k] + d})
    if isinstance(m.get("v"), int):
        pack({**m, "v": m["v"] + 99})
    return out


def replay_main(argv: list[str] | None = None) -> int:
    """Subscribe to the whole swarm, keep the first message seen on each key (and, with
    --recent, the latest every so often), and publish its mutants over and over (until
    killed, or --seconds)."""
    import hashlib

    from isapf.protocol import Keys
    from isapf.zsession import client_config, connect_session

    ap = argparse.ArgumentParser()
    ap.add_argument("--replay", action="store_true")
    ap.add_argument("--connect", required=True)
    ap.add_argument("--swarm", required=True)
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--recent", type=float, default=0.0, help="also replay a copy this recent")
    ap.add_argument("--stats", help="write counts here (JSON) now and then")
    args = ap.parse_args(argv)
    keys = Keys(args.swarm)
    rnd = random.Random(28)
    lock = threading.Lock()
    first: dict[str, bytes] = {}
    recent: dict[str, tuple[float, bytes]] = {}
    ours: set[bytes] = set()  # digests of what we put (we hear our own puts)
    stats = {"puts": 0, "keys": 0, "copies": 0}

    def on_sample(sample: Any) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        if len(payload) > 1 << 16:
            return  # (the world's result: too large to replay in a loop)
        if hashlib.blake2b(payload, digest_size=16).digest() in ours:
            return
        now = time.monotonic()
        with lock:
            first.setdefault(key, payload)
            if args.recent and now - recent.get(key, (-1e9, b""))[0] > args.recent:
                recent[key] = (now, payload)

    def on_term(signum: int, frame: Any) -> None:
        if args.stats:
            Path(args.stats).write_text(json.dumps(stats))
        os._exit(0)

    signal.signal(signal.SIGTERM, on_term)
    deadline = time.monotonic() + args.seconds
    with connect_session(client_config([args.connect]), [args.connect], 60.0) as s:
        sub = s.declare_subscriber(keys.all, on_sample)
        cache: dict[bytes, list[bytes]] = {}
        last_stats = 0.0
        try:
            while time.monotonic() < deadline:
                with lock:
                    items = list(first.items()) + [(k, p) for k, (_, p) in recent.items()]
                if not items:
                    time.sleep(0.01)
                    continue
                for key, payload in items:
                    muts = cache.get(payload)
                    if muts is None:
                        muts = cache[payload] = replay_mutants(payload, rnd)
                        for x in muts:
                            ours.add(hashlib.blake2b(x, digest_size=16).digest())
                    for x in rnd.sample(muts, min(len(muts), 12)):
                        s.put(key, x)
                        stats["puts"] += 1
                    stats["copies"] += 1
                    time.sleep(0.001)
                stats["keys"] = len(items)
                if len(cache) > 512 or len(ours) > 200_000:
                    cache.clear()
                    ours.clear()
                if args.stats and time.monotonic() - last_stats > 0.5:
                    Path(args.stats).write_text(json.dumps(stats))
                    last_stats = time.monotonic()
        finally:
            sub.undeclare()
    return 0


# -- the test -----------------------------------------------------------------------------------


@pytest.mark.slow
def test_hostile_traffic_never_changes_a_lockstep_result(tmp_path: Path):
    from isapf.zsession import free_port

    common = ["collaborative", "--zis", "0.4", "--seed", "5", "--no-plots", "--rmse-samples", "0"]
    run_cli(["run", *common, "--engine", "inprocess", "--quiet", "--out", str(tmp_path / "clean")])
    clean = summary(tmp_path / "clean")

    ep = f"tcp/127.0.0.1:{free_port()}"
    sw = swarm_name("hostile")
    stats_path = tmp_path / "hostile.json"
    peer_log = open(tmp_path / "hostile.log", "w")  # noqa: SIM115
    peer = subprocess.Popen(
        [sys.executable, __file__, "--connect", ep, "--swarm", sw, "--stats", str(stats_path)],
        stdout=peer_log,
        stderr=subprocess.STDOUT,
    )
    out = tmp_path / "hostile"
    try:
        p = subprocess.run(
            [*ISAPF, "run", *common, "--listen", ep, "--swarm", sw, "--quiet", "--out", str(out)],
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert peer.poll() is None, "the hostile peer died: see hostile.log"
    finally:
        peer.terminate()
        try:
            peer.wait(15)
        except subprocess.TimeoutExpired:
            kill_tree(peer.pid)
        peer_log.close()
    assert p.returncode == 0, p.stderr[-3000:]
    s = summary(out)
    stats = json.loads(stats_path.read_text())
    # the peer really was hostile throughout: junk, huge payloads, forgeries, tokens, queries
    assert stats["puts"] > 1000 and stats["huge"] > 5
    assert stats["forged"] > 100 and stats["tokens"] > 0 and stats["queries"] > 0
    # ... and the lockstep result is the clean run's
    assert s["truth_digest"] == clean["truth_digest"]
    assert s["steps"] == clean["steps"] and s["completed"] == clean["completed"]
    for aid, a in clean["agents"].items():
        assert s["agents"][aid]["waypoints_reached"] == a["waypoints_reached"]
    # nothing crashed, nobody was lost, restarted, or missed a step; no fault was executed
    ev = s["events"]
    for k in ("node_lost", "missed_step", "restarts", "router_lost", "fault_start"):
        assert ev.get(k, 0) == 0, (k, ev)
    assert s["executed_faults"] == []
    assert s["error"] is None
    started = [(h["role"], h["id"]) for h in s["processes"]]
    assert len(started) == len(set(started)) == 1 + 1 + len(ANCHORS) + len(AGENTS)
    for log in (out / "logs").glob("*.log"):
        assert "Traceback" not in log.read_text(errors="replace"), log.name
    # what was dropped was counted, by kind
    mal = s["malformed"]
    for kind in (
        "undecodable",
        "wrong_version",
        "unknown_type",
        "bad_type",
        "non_finite",
        "missing_field",
        "too_large",
        "unknown_sender",
        "wrong_step",
        "wrong_run",
        "forged_hello",
        "inconsistent_beacon",
    ):
        assert mal.get(kind, 0) > 0, (kind, mal)
    # ... per node: the agents and anchors sent theirs along (reports, beacons); the totals
    # are the sum of every node's
    by = s["malformed_by_node"]
    assert set(by) == {"world", "recorder", *ANCHORS, *AGENTS}, sorted(by)
    assert dict(sum_counts(by.values())) == mal
    for aid in AGENTS:
        # junk on its obs/mission keys, forged obs, a mission in lockstep, forged faults
        for kind in ("undecodable", "wrong_version", "wrong_run", "unexpected_type"):
            assert by[aid].get(kind, 0) > 0, (aid, kind, by[aid])
        assert by[aid].get("unconfirmed_fault", 0) > 0, (aid, by[aid])
    for n in ANCHORS:  # junk on its fault key
        assert sum(by[n].values()) > 0, (n, by[n])
    assert by["N5"].get("unconfirmed_fault", 0) > 0, by["N5"]
    assert by["world"].get("forged_hello", 0) > 0 and by["recorder"].get("undecodable", 0) > 0


def test_the_world_adds_up_a_nodes_counts_over_its_processes():
    """A node's counts are cumulative in its process: the world keeps the highest per kind
    (a late message never lowers them) and adds up the processes (a restart starts at 0)."""
    from isapf.cmdline import load_scenario
    from isapf.params import Options
    from isapf.protocol import encode
    from world.node import WorldNode, WorldOptions

    w = WorldNode(
        load_scenario("collaborative"),
        Options(),
        seed=1,
        z_is=0.4,
        wopts=WorldOptions(),
        swarm="unit",
        connect=[],
    )
    w.presence.note_malformed("agent1", {"incarnation": 11, "counts": {"bad_type": 3}})
    w.presence.note_malformed(
        "agent1", {"incarnation": 11, "counts": {"bad_type": 5, "wrong_run": 1}}
    )
    w.presence.note_malformed(
        "agent1", {"incarnation": 11, "counts": {"bad_type": 4}}
    )  # a late one
    w.presence.note_malformed("agent1", {"incarnation": 12, "counts": {"bad_type": 2}})  # restarted
    # an anchor's come with its beacons, through the decoder
    beacon = {"type": "beacon", "id": "N1", "pos": [0.0, 0.0], "seq": 0}
    key = w.keys.beacon("N1")
    w._handle(key, encode({**beacon, "malformed": {"incarnation": 3, "counts": {"too_large": 1}}}))
    w._handle(key, encode({**beacon, "malformed": {"incarnation": 3, "counts": {"x": -1}}}))
    by = w.malformed_by_node()
    assert by["agent1"] == {"bad_type": 7, "wrong_run": 1}
    assert by["N1"] == {"too_large": 1} and by["agent2"] == {}
    assert by["world"] == {"out_of_range": 1}  # the beacon with a bad count was dropped
    res = w.build_result(completed=False)
    assert res["malformed_by_node"] == by
    assert res["malformed"] == {"bad_type": 7, "wrong_run": 1, "too_large": 1, "out_of_range": 1}


# -- replays and mutants (issue 28) -------------------------------------------------------------

REPLAY_SCEN = ["collaborative", "--zis", "0.8", "--seed", "23", "--no-plots", "--rmse-samples", "0"]


def _unit_world() -> Any:
    from isapf.cmdline import load_scenario
    from isapf.params import Options
    from world.node import WorldNode, WorldOptions

    return WorldNode(
        load_scenario("collaborative"),
        Options(),
        seed=1,
        z_is=0.4,
        wopts=WorldOptions(),
        swarm="unit",
        connect=[],
    )


def _report(w: Any, aid: str, step: int) -> dict[str, Any]:
    return {
        "type": "report",
        "id": aid,
        "step": step,
        "est": [4.0, 22.0],
        "var": 0.1,
        "u": [0.3, -0.1],
        "wp": 0,
        "done": False,
        "done_step": -1,
        "beacon": {"pos": [4.3, 21.9], "var": 0.1, "info": [1.0, 0.0, 1.0]},
        "forces": {"a": [1.0, 0.0], "r": [0.0, 0.0], "is": [0.0, 0.8]},
        "refs": 2,
        "determined": False,
        "run": w.run_id,
        "tok": w.tokens(step),
        "incarnation": 1,
    }


def _hello(role: str, nid: str, pid: int, inc: int, host: str = "h") -> dict[str, Any]:
    return {"type": "hello", "role": role, "id": nid, "pid": pid, "host": host, "incarnation": inc}


def test_the_world_takes_a_step_only_from_its_own_step_s_messages():
    """A report's step token must be its step's: the step-0 report replayed as step 1000 (the
    copy that reset the truth in issue 28), or any mutant of it, is never taken at step 1000;
    a busy message likewise."""
    from isapf.protocol import encode

    w = _unit_world()
    w._handle(w.keys.hello("agent", "agent1"), encode(_hello("agent", "agent1", 10, 1)))
    key = w.keys.report("agent1")
    genuine = _report(w, "agent1", 0)
    w.t = 0
    assert w._handle(key, encode(genuine)) is not None
    w.t = 1000
    taken = []
    for x in replay_mutants(encode(genuine), random.Random(1)):
        r = w._handle(key, x)
        if r is not None:
            taken.append(r)
    # what passes is an exact copy (late for step 0), never a report for the step at hand
    assert taken and all(r["step"] == 0 for r in taken), taken
    assert w._handle(key, encode({**genuine, "step": 1000})) is None
    assert w._handle(key, encode(_report(w, "agent1", 1000))) is not None  # the real one
    # another agent's report on this key, an unknown agent's key, a report without a token
    assert w._handle(key, encode(_report(w, "agent2", 1000))) is None
    assert w._handle(w.keys.report("x"), encode(_report(w, "x", 1000))) is None
    no_tok = _report(w, "agent1", 1000)
    del no_tok["tok"]
    assert w._handle(key, encode(no_tok)) is None
    # a report of another process than the one whose hello the world took
    assert w._handle(key, encode({**_report(w, "agent1", 1000), "incarnation": 2})) is None
    assert w.rejects.counts["wrong_incarnation"] == 1
    busy = {"type": "busy", "id": "agent1", "step": 1000, "run": w.run_id}
    w._handle(w.keys.busy("agent1"), encode({**busy, "tok": w.tokens(0)}))
    assert "agent1" not in w.collector._busy
    w._handle(w.keys.busy("agent1"), encode({**busy, "tok": w.tokens(1000)}))
    assert w.collector._busy["agent1"][0] == 1000
    c = w.rejects.counts
    assert c["replayed"] >= 3 and c["wrong_sender"] >= 1 and c["unknown_sender"] >= 1, c
    assert c["out_of_range"] > 0 and c["wrong_version"] > 0 and c["undecodable"] > 0, c


def test_a_hello_s_sender_is_its_key_s_and_only_a_seen_loss_lets_a_new_process_in():
    """Identity comes from the key (`hello/<role>/<id>`); a hello of the current process must
    say what its first said; a new process is a restart only after its token went; a hello
    of an earlier process is a replay (it must not undo the restart)."""
    from isapf.protocol import encode

    w = _unit_world()
    k1 = w.keys.hello("agent", "agent1")
    w._handle(k1, encode(_hello("agent", "x", 10, 1)))  # another id on agent1's key
    w._handle(k1, encode(_hello("x", "agent1", 10, 1)))  # another role
    w._handle(w.keys.hello("agent", "x"), encode(_hello("agent", "x", 10, 1)))
    w._handle(w.keys.hello("x", "y"), encode(_hello("x", "y", 10, 1)))
    assert not w.agents["agent1"].joined and not w.presence.others
    w._handle(k1, encode(_hello("agent", "agent1", 10, 1)))
    s = w.agents["agent1"]
    assert s.joined and (s.pid, s.incarnation) == (10, 1)
    w._handle(k1, encode(_hello("agent", "agent1", 10, 1, host="x")))  # a mutant
    w._handle(k1, encode(_hello("agent", "agent1", 11, 2)))  # a second process, token alive
    assert (s.pid, s.incarnation, s.host) == (10, 1, "h")
    c = w.rejects.counts
    assert c["wrong_sender"] == 2 and c["unknown_sender"] == 2 and c["forged_hello"] == 2, c
    # the world sees its token go: a new process may take over; the old one's hello replayed
    # in between must not (it would leave the restart refused as forged)
    w.presence.on_liveliness(w.keys.alive("agent", "agent1"), False)
    w._handle(k1, encode(_hello("agent", "agent1", 10, 1)))  # the old process's, again
    assert s.lost_since_hello
    w._handle(k1, encode(_hello("agent", "agent1", 12, 3)))
    assert (s.pid, s.incarnation) == (12, 3) and w.events.counts["restarts"] == 1
    w._handle(k1, encode(_hello("agent", "agent1", 10, 1)))
    assert (s.pid, s.incarnation) == (12, 3) and c["replayed"] == 1, c
    # anchors: the same rules
    ka = w.keys.hello("anchor", "N1")
    w._handle(ka, encode(_hello("anchor", "N1", 20, 1)))
    w._handle(ka, encode(_hello("anchor", "N1", 21, 2)))
    assert w.anchors["N1"].pid == 20 and c["forged_hello"] == 3


def test_an_agent_takes_only_its_own_step_s_observation():
    """An obs replayed with its step shifted (+1, the next step; +1000) carries another
    step's token: refused (`replayed`), as are the mutants; the world's own is taken."""
    from agent.node import AgentNode
    from isapf.protocol import decode, encode

    w = _unit_world()
    a = AgentNode("agent1", "unit", [])
    a.configure(decode(encode(w.config_message("agent1")), "config"))
    key = w.keys.obs("agent1")

    def obs(step: int, tok_step: int | None = None) -> dict[str, Any]:
        return {
            "type": "obs",
            "id": "agent1",
            "step": step,
            "links": [{"tx": "N1", "kind": "anchor", "rss": -60.0, "pos": [0.0, 0.0]}],
            "run": w.run_id,
            "tok": w.tokens(step if tok_step is None else tok_step),
        }

    assert a._take((key, encode(obs(0))), None) is not None
    a.last_step = 999
    for x in replay_mutants(encode(obs(0)), random.Random(2)):
        m = a._take((key, x), None)
        assert m is None, m
    assert a._take((key, encode(obs(1000, 0))), None) is None
    assert a._take((key, encode(obs(1000, 999))), None) is None
    assert a._take((key, encode({**obs(1000), "id": "agent2"})), None) is None
    assert a._take((key, encode(obs(1000))), None)["step"] == 1000
    assert a.rejects.counts["replayed"] >= 2 and a.rejects.counts["wrong_sender"] >= 1


def _recording_ids(out: Path) -> set[str]:
    """Every agent or anchor id a recording names: in its keys and in its messages."""
    from isapf.record_reader import iter_messages

    ids: set[str] = set()
    for topic, m, _ in iter_messages(out / "recording.mcap"):
        parts = topic.split("/")
        if len(parts) >= 4 and parts[2] in ("agent", "anchor"):
            ids.add(parts[3])
        if len(parts) >= 5 and parts[2] in ("hello", "fault") and parts[3] != "world":
            ids.add(parts[4])
        t = m.get("type")
        if t in ("obs", "report", "busy", "mission", "beacon") or (
            t == "hello" and m.get("role") != "world"
        ):
            ids.add(m["id"])
        elif t == "truth":
            ids.update(m["ids"])
        elif t == "event" and m.get("node"):
            ids.add(m["node"])
        for ln in m.get("links") or [] if t == "obs" else []:
            ids.add(ln["tx"])
    return ids


def test_the_recorder_records_only_what_the_world_accepts(tmp_path: Path):
    """The recording filter (isapf/record_filter.py) against the world's own messages and
    their replays: the genuine ones are recorded once, no copy of another step's, no id
    outside the scenario."""
    from isapf.protocol import decode, encode
    from isapf.record_filter import RecordFilter

    w = _unit_world()
    scen = w.scen
    f = RecordFilter(w.keys, scen.agent_ids, scen.anchor_ids, lambda: w.config_message())

    def admit(key: str, payload: bytes) -> str | None:
        try:
            m = decode(payload)
        except Exception:
            return "undecodable"
        return f.admit(key, m)

    rep0 = encode(_report(w, "agent1", 0))
    truth0 = encode(
        {
            "type": "truth",
            "step": 0,
            "ids": scen.agent_ids,
            "pos": [[4.0, 22.0], [33.0, 5.0]],
            "crb": 3.3,
            "run": w.run_id,
            "tok": w.tokens(0),
        }
    )
    w.events.emit("started", nodes=7)
    ev = dict(w.events.last)
    event0 = encode(ev)
    hello = encode(_hello("agent", "agent1", 10, 1))
    beacon = encode({"type": "beacon", "id": "N1", "pos": [0.0, 0.0], "seq": 0})
    cases = [
        (w.keys.report("agent1"), rep0),
        (w.keys.truth, truth0),
        (w.keys.event, event0),
        (w.keys.hello("agent", "agent1"), hello),
        (w.keys.beacon("N1"), beacon),
    ]
    for key, payload in cases:
        assert admit(key, payload) is None, key  # the genuine message
        for x in replay_mutants(payload, random.Random(3)):
            why = admit(key, x)
            if why is None:  # a beacon's counter is not the world's to check (as the world)
                assert key.endswith("beacon") and decode(x)["pos"] == [0.0, 0.0], decode(x)
    assert admit(w.keys.report("agent1"), encode(_report(w, "agent1", 1))) is None
    assert admit(w.keys.report("agent1"), encode(_report(w, "agent2", 2))) == "wrong_sender"
    assert admit(w.keys.report("x"), encode(_report(w, "x", 2))) == "unknown_sender"
    assert admit(w.keys.report("agent1"), encode({**_report(w, "agent1", 2), "tok": 1})) == (
        "replayed"
    )
    assert admit(w.keys.hello("agent", "agent1"), encode(_hello("agent", "x", 1, 1))) == (
        "wrong_sender"
    )
    assert admit(w.keys.hello("x", "y"), encode(_hello("x", "y", 1, 1))) == "unknown_sender"
    assert admit(f"{w.keys.prefix}/no/such", rep0) == "unexpected_type"
    forged = {"type": "result", "summary": {"run": "forged", "truth": []}}
    assert admit(w.keys.result, encode(forged)) == "wrong_run"


def _hog() -> subprocess.Popen[bytes]:
    """A CPU-bound process beside the run: who gets a core first decides which copy of a
    message arrives first."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def _replay_round(tmp: Path, clean: dict[str, Any], *, hog: bool, recent: float) -> None:
    """One run of REPLAY_SCEN over processes beside a replaying peer (and a CPU hog): the
    in-process digest, the scenario's ids only, the copies counted as dropped."""
    from isapf.record_reader import iter_messages, read_run
    from isapf.zsession import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    sw = swarm_name("replay")
    stats_path = tmp / "peer.json"
    peer_log = open(tmp / "peer.log", "w")  # noqa: SIM115
    argv = [sys.executable, __file__, "--replay", "--connect", ep, "--swarm", sw]
    argv += ["--recent", str(recent), "--stats", str(stats_path)]
    peer = subprocess.Popen(argv, stdout=peer_log, stderr=subprocess.STDOUT)
    hogp = _hog() if hog else None
    out = tmp / "run"
    cmd = [*ISAPF, "run", *REPLAY_SCEN, "--listen", ep, "--swarm", sw, "--quiet", "--out", str(out)]
    try:
        p = subprocess.run(
            cmd,
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert peer.poll() is None, "the replaying peer died: see peer.log"
    finally:
        for proc in (peer, hogp):
            if proc is None:
                continue
            proc.terminate()
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                kill_tree(proc.pid)
        peer_log.close()
    assert p.returncode == 0, p.stderr[-3000:]
    s = summary(out)
    stats = json.loads(stats_path.read_text())
    assert stats["puts"] > 2000 and stats["keys"] >= 10, stats  # it did replay, on every key
    assert s["truth_digest"] == clean["truth_digest"], (s["events"], s["malformed"])
    assert s["steps"] == clean["steps"] and s["completed"] == clean["completed"]
    mal = s["malformed"]
    for kind in ("replayed", "out_of_range", "wrong_sender", "undecodable", "wrong_version"):
        assert mal.get(kind, 0) > 0, (kind, mal)
    by = s["malformed_by_node"]
    assert by["world"].get("replayed", 0) > 0 and by["recorder"].get("replayed", 0) > 0, by
    assert sum(by[a].get("replayed", 0) for a in AGENTS) > 0, by
    assert s["events"].get("restarts", 0) == 0 and s["events"].get("node_lost", 0) == 0
    # the recording: the scenario's ids only, the world's truth (every step once)
    assert _recording_ids(out) <= {*AGENTS, *ANCHORS}, _recording_ids(out)
    assert s["recorded"]["truth"] == s["steps"] + 1 and s["recorded"]["result"] == 1
    rec = read_run(out)
    results = [m for _, m, _ in iter_messages(out / "recording.mcap") if m.get("type") == "result"]
    world_truth = results[0]["summary"]["truth"]
    assert rec.truth.tolist() == world_truth
    for log in (out / "logs").glob("*.log"):
        assert "Traceback" not in log.read_text(errors="replace"), log.name


@pytest.fixture(scope="module")
def replay_clean(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("replay") / "clean"
    run_cli(["run", *REPLAY_SCEN, "--engine", "inprocess", "--quiet", "--out", str(out)])
    return summary(out)


@pytest.mark.parametrize("hog", [False, True], ids=["plain", "cpu-hog"])
def test_replayed_traffic_never_changes_a_lockstep_result(
    tmp_path: Path, replay_clean: dict[str, Any], hog: bool
):
    """Issue 28: a peer replays the first message seen on each key (and a recent one) as
    mutants, step shifts that land within the mission among them: the digest is the
    in-process engine's, the recording holds only the scenario's ids."""
    _replay_round(tmp_path, replay_clean, hog=hog, recent=0.3)


@pytest.mark.slow
@pytest.mark.parametrize("round_", range(6))
def test_replayed_traffic_never_changes_a_lockstep_result_over_rounds(
    tmp_path: Path, replay_clean: dict[str, Any], round_: int
):
    """More rounds (timing decides which copy arrives first): every other one with a CPU
    hog, first-seen copies only or recent ones too."""
    _replay_round(tmp_path, replay_clean, hog=round_ % 2 == 1, recent=(0.0, 0.3, 1.0)[round_ % 3])


if __name__ == "__main__":
    sys.exit(replay_main() if "--replay" in sys.argv else hostile_main())
