"""Recordings (isapf.record): exact round trips, schemas, Foxglove scenes, killed writers."""

from __future__ import annotations

import json
import math
import os
import queue
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from isapf import engine, protocol, record, record_writer, scenario
from isapf.params import Options

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def mission():
    """A short real mission (60 steps of the non-collaborative scenario) with its record."""
    scen = scenario.load("noncollaborative").with_params(max_steps=60)
    res = engine.simulate(scen, Options(), [7], [0.6], record=True)[0]
    return scen, res


@pytest.fixture(scope="module")
def collab():
    """Two agents, so that per-agent placement and ordering are exercised."""
    scen = scenario.load("collaborative").with_params(max_steps=80)
    res = engine.simulate(scen, Options(), [3], [0.3], record=True)[0]
    return scen, res


def mission_messages(scen, res, swarm="t", dt_ns=100_000_000):
    """(topic, message, log_time_ns) of an engine MissionResult, as the processes publish them:
    truth(t), each agent's report(t), then the metrics of step t."""
    keys = protocol.Keys(swarm)
    rec = res.record
    ids = scen.agent_ids
    for t in range(res.steps + 1):
        ns = t * dt_ns
        truth = {"type": "truth", "step": t, "ids": ids, "pos": res.truth[t].tolist()}
        yield keys.truth, truth | {"crb": float(res.crb[t])}, ns
        for k, aid in enumerate(ids):
            info = rec["info"][t, k].tolist() if "info" in rec else [0.0, 0.0, 0.0]
            msg = {
                "type": "report",
                "id": aid,
                "step": t,
                "est": rec["est"][t, k].tolist(),
                "var": float(rec["var"][t, k]),
                "u": rec["u"][t, k].tolist(),
                "wp": int(rec["wp"][t, k]),
                "done": bool(rec["done"][t, k]),
                "beacon": {
                    "pos": rec["beacon_pos"][t, k].tolist(),
                    "var": float(rec["beacon_var"][t, k]),
                    "info": info,
                },
                "forces": {
                    "a": rec["f_a"][t, k].tolist(),
                    "r": rec["f_r"][t, k].tolist(),
                    "is": rec["f_is"][t, k].tolist(),
                },
                "refs": int(rec["n_refs"][t, k]),
                "determined": bool(rec["determined"][t, k]),
            }
            yield keys.report(aid), msg, ns + dt_ns // 2
        rmse = float(np.sqrt(((res.truth[t] - rec["est"][t]) ** 2).sum(-1).mean()))
        metrics = {"type": "metrics", "step": t, "crb": float(res.crb[t]), "rmse": rmse}
        yield keys.prefix + "/world/metrics", metrics, ns + dt_ns // 2


def _messages(scen, res, swarm="t"):
    """The mission as protocol messages, each passed through encode/decode like on the wire."""
    out = []
    for topic, msg, ns in mission_messages(scen, res, swarm=swarm):
        if msg["type"] != "metrics":
            wire = {k: v for k, v in msg.items() if k != "type"}
            msg = protocol.decode(protocol.encode({"type": msg["type"], **wire}))
        out.append((topic, msg, ns))
    return out


def _write(path, scen, res, *, drop=lambda topic, msg: False, **kw):
    meta = {"scenario": scen.to_dict(), "options": Options().to_dict(), "seed": res.seed}
    with record.RecordWriter(path, meta=meta, swarm="t", **kw) as w:
        for topic, msg, ns in _messages(scen, res):
            if drop(topic, msg):
                continue
            if msg["type"] == "metrics":
                w.write_metrics(msg["step"], msg["crb"], msg["rmse"], ns)
            else:
                w.write(topic, msg, ns)
    return path


def _bits_equal(a: np.ndarray, b: np.ndarray) -> bool:
    a = np.ascontiguousarray(a, dtype=np.float64)
    b = np.ascontiguousarray(b, dtype=np.float64)
    return a.shape == b.shape and a.tobytes() == b.tobytes()


# -- round trip -----------------------------------------------------------------------------


@pytest.mark.parametrize("compression", ["auto", "none"])
def test_round_trip_is_bit_exact(tmp_path, mission, compression):
    scen, res = mission
    path = _write(tmp_path / "recording.mcap", scen, res, compression=compression)
    rr = record.read_run(tmp_path)
    rec = res.record
    assert rr.complete and rr.bad == 0
    assert rr.agent_ids == scen.agent_ids
    assert rr.steps == res.steps
    assert _bits_equal(rr.truth, res.truth)
    assert _bits_equal(rr.crb, res.crb)
    for name in ("est", "var", "u", "f_a", "f_r", "f_is"):
        assert _bits_equal(getattr(rr, name), rec[name]), name
    assert np.array_equal(rr.wp, rec["wp"].astype(float))
    assert np.array_equal(rr.done, rec["done"].astype(float))
    rmse = np.sqrt(((res.truth - rec["est"]) ** 2).sum(-1).mean(-1))
    assert rr.rmse is not None and _bits_equal(rr.rmse, rmse)
    assert rr.meta["seed"] == res.seed
    assert rr.meta["scenario"] == scen.to_dict()
    assert rr.counts["isapf/t/world/truth"] == res.steps + 1
    assert rr.counts["isapf/t/world/metrics"] == res.steps + 1
    assert rr.counts[record.SCENE_TOPIC] > res.steps
    att = record.read_attachment(path, "scenario.json")
    assert att is not None and json.loads(att) == scen.to_dict()


def test_two_agents_and_mcap_library_reads_it(tmp_path, collab):
    from mcap.reader import make_reader

    scen, res = collab
    path = _write(tmp_path / "run.mcap", scen, res)
    rr = record.read_run(path)
    assert rr.agent_ids == ["agent1", "agent2"]
    assert _bits_equal(rr.truth, res.truth)
    assert _bits_equal(rr.est, res.record["est"])
    with open(path, "rb") as f:  # the indexed (seeking) reader, as Foxglove reads it
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == sum(rr.counts.values())
        names = {s.name for s in summary.schemas.values()}
        assert {"isapf.Truth", "isapf.Report", "isapf.Metrics", "foxglove.SceneUpdate"} <= names
        assert all(s.encoding == "jsonschema" for s in summary.schemas.values())
        assert all(c.message_encoding == "json" for c in summary.channels.values())
        md = {m.name: m.metadata for m in reader.iter_metadata()}
        assert json.loads(md["isapf"]["scenario"]) == scen.to_dict()
        assert all(isinstance(v, str) for v in md["isapf"].values())


def test_lost_messages_become_nan_rows(tmp_path, collab):
    scen, res = collab

    def drop(topic, msg):
        s = msg.get("step")
        if msg["type"] == "truth" and s in (5, 6):
            return True
        if msg["type"] == "report" and msg["id"] == "agent2" and s in (10, 11, 12):
            return True
        return msg["type"] == "report" and s == res.steps  # every last report lost

    _write(tmp_path / "run.mcap", scen, res, drop=drop)
    rr = record.read_run(tmp_path / "run.mcap")
    assert rr.steps == res.steps  # the last truth still counts
    assert np.isnan(rr.truth[5:7]).all()
    assert _bits_equal(rr.crb[5:7], res.crb[5:7])  # the metrics topic carries the CRB too
    assert not np.isnan(rr.truth[4]).any() and not np.isnan(rr.truth[7]).any()
    assert np.isnan(rr.est[10:13, 1]).all() and not np.isnan(rr.est[10:13, 0]).any()
    assert np.isnan(rr.wp[10:13, 1]).all() and np.isnan(rr.done[10:13, 1]).all()
    assert np.isnan(rr.est[-1]).all()
    keep = np.ones(res.steps + 1, bool)
    keep[[5, 6]] = False
    assert _bits_equal(rr.truth[keep], res.truth[keep])


def test_events_and_hostile_messages(tmp_path):
    with record.RecordWriter(tmp_path / "run.mcap", meta={"swarm": "x"}) as w:
        w.write("isapf/x/world/event", {"type": "event", "step": 9, "kind": "fault_end"}, 9)
        w.write(
            "isapf/x/world/event",
            {"type": "event", "step": 3, "kind": "fault_start", "detail": {"id": "f1"}},
            3,
        )
        w.write("isapf/x/world/truth", {"type": "truth", "step": -4, "ids": [], "pos": []}, 4)
        w.write("isapf/x/world/truth", {"type": "truth", "step": 10**12, "ids": [], "pos": []}, 5)
        w.write("isapf/x/agent/a/report", {"type": "report", "step": 2, "id": "a"}, 6)
        w.write("isapf/x/weird", {"type": "nonsense", "x": float("nan")}, 7)
        w.write_metrics(2, 0.5, None, 8)
    rr = record.read_run(tmp_path)
    assert [e["kind"] for e in rr.events] == ["fault_start", "fault_end"]
    assert rr.events[0]["detail"] == {"id": "f1"}
    assert rr.bad == 3  # two impossible steps, one report without fields
    assert rr.steps == 2 and rr.agent_ids == ["a"]
    assert rr.rmse is not None and np.isnan(rr.rmse).all() and rr.crb[2] == 0.5
    assert rr.counts["isapf/x/weird"] == 1


def test_close_is_idempotent_and_writes_after_close_are_dropped(tmp_path):
    w = record.RecordWriter(tmp_path / "a.mcap", meta={})
    w.write("isapf/s/world/truth", {"type": "truth", "step": 0, "ids": ["g"], "pos": [[1, 2]]}, 1)
    w.close()
    w.close()
    assert w.closed
    w.write("isapf/s/world/truth", {"type": "truth", "step": 1, "ids": ["g"], "pos": [[1, 2]]}, 2)
    w.write_metrics(1, 1.0, 1.0, 2)
    rr = record.read_run(tmp_path / "a.mcap")
    assert rr.complete and rr.steps == 0 and rr.truth[0, 0].tolist() == [1.0, 2.0]
    assert w.metrics_topic() == "isapf/s/world/metrics"  # swarm taken from the topics seen


def test_thread_safe(tmp_path):
    n_threads, n = 6, 300
    with record.RecordWriter(tmp_path / "run.mcap", meta={}, chunk_size=4096) as w:

        def work(k: int) -> None:
            for s in range(n):
                msg = {
                    "type": "report",
                    "id": f"g{k}",
                    "step": s,
                    "est": [k + s / 7, -s / 3],
                    "var": 0.1,
                    "u": [0.0, 0.0],
                    "wp": 0,
                    "done": False,
                    "beacon": {"pos": [0.0, 0.0], "var": 0.1, "info": [0.0, 0.0, 0.0]},
                }
                w.write(f"isapf/s/agent/g{k}/report", msg, s * 1000 + k)

        threads = [threading.Thread(target=work, args=(k,)) for k in range(n_threads)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    rr = record.read_run(tmp_path)
    assert rr.bad == 0 and rr.steps == n - 1
    assert len(rr.agent_ids) == n_threads
    s = np.arange(n)
    for k in range(n_threads):
        assert _bits_equal(rr.est[:, k, 0], k + s / 7)
        assert _bits_equal(rr.est[:, k, 1], -s / 3)


def test_file_size_of_a_long_run(tmp_path, collab):
    """1,500 steps, 2 agents with scene and metrics stays around 2 MB (measured: ~2.0 MB)."""
    scen = scenario.load("collaborative").with_params(goal_thres=1e-9, max_steps=1500)
    res = engine.simulate(scen, Options(), [1], [0.3], record=True)[0]
    assert res.steps == 1500
    path = _write(tmp_path / "run.mcap", scen, res)
    size = path.stat().st_size
    assert size < 4_000_000, size
    assert record.read_run(path).steps == 1500


# -- killed writers ---------------------------------------------------------------------------

_CHILD = textwrap.dedent(
    """
    import sys, time
    from isapf.record import RecordWriter
    w = RecordWriter(sys.argv[1], meta={"swarm": "k", "seed": 1}, chunk_size=8192)
    s = 0
    while True:
        pos = [[s * 0.1, 1.0 / (s + 3)], [-s * 0.1, 2.0 / (s + 7)]]
        w.write("isapf/k/world/truth",
                {"type": "truth", "step": s, "ids": ["a", "b"], "pos": pos, "crb": 1.0 / (s + 1)},
                s * 1000)
        w.write_metrics(s, 1.0 / (s + 1), 0.5, s * 1000 + 1)
        s += 1
        if s % 50 == 0:
            time.sleep(0.002)
    """
)


def test_sigkill_mid_stream_leaves_a_readable_file(tmp_path):
    path = tmp_path / "run.mcap"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(path)], env=env, cwd=ROOT)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if path.exists() and path.stat().st_size > 150_000:
                break
            assert proc.poll() is None, "the writer died by itself"
            time.sleep(0.01)
        else:
            pytest.fail("the writer wrote nothing")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    rr = record.read_run(path)
    assert not rr.complete
    assert rr.meta == {"swarm": "k", "seed": 1}
    assert rr.steps > 100 and rr.bad == 0
    s = np.arange(rr.steps + 1)
    assert _bits_equal(rr.truth[:, 0, 0], s * 0.1)
    assert _bits_equal(rr.truth[:, 1, 1], 2.0 / (s + 7))
    assert _bits_equal(rr.crb, 1.0 / (s + 1))
    assert rr.rmse is not None and np.all(rr.rmse[: rr.steps] == 0.5)

    # What the mcap library itself does with such a file (documented in isapf.record):
    from mcap.reader import NonSeekingReader, make_reader

    with open(path, "rb") as f, pytest.raises(Exception):  # noqa: B017 - several types
        list(make_reader(f).iter_messages())  # SeekingReader: needs the footer
    n = 0
    with open(path, "rb") as f, pytest.raises(Exception):  # noqa: B017
        for _ in NonSeekingReader(f).iter_messages(log_time_order=False):
            n += 1
    assert n >= 2 * rr.steps  # ...but yields every complete chunk before raising


def test_any_truncation_reads(tmp_path, mission):
    scen, res = mission
    data = _write(tmp_path / "run.mcap", scen, res, chunk_size=2048).read_bytes()
    rng = np.random.default_rng(0)
    last = -2
    for cut in sorted({0, 5, 8, 30, *rng.integers(0, len(data), 60).tolist(), len(data) - 1}):
        p = tmp_path / "cut.mcap"
        p.write_bytes(data[:cut])
        rr = record.read_run(p)
        assert rr.steps >= last  # more bytes never read as fewer steps
        last = rr.steps
        if not rr.agent_ids:  # cut before the metadata and the first truth
            assert rr.steps == -1
            continue
        ok = ~np.isnan(rr.truth[:, 0, 0])
        assert _bits_equal(rr.truth[ok], res.truth[: rr.steps + 1][ok])


# -- schemas and scenes -----------------------------------------------------------------------


def _mini_validate(inst: Any, schema: dict[str, Any], where: str = "$") -> None:
    """The subset of JSON Schema that isapf's schemas use (when jsonschema is not installed)."""
    types = schema.get("type")
    if types is not None:
        types = [types] if isinstance(types, str) else types
        py = {
            "object": dict,
            "array": list,
            "string": str,
            "boolean": bool,
            "null": type(None),
        }
        ok = False
        for t in types:
            if t == "number":
                ok |= isinstance(inst, int | float) and not isinstance(inst, bool)
            elif t == "integer":
                ok |= isinstance(inst, int) and not isinstance(inst, bool)
            else:
                ok |= isinstance(inst, py[t])
        assert ok, f"{where}: {inst!r} is not {types}"
    if "const" in schema:
        assert inst == schema["const"], where
    if "enum" in schema:
        assert inst in schema["enum"], where
    if "minimum" in schema and isinstance(inst, int | float):
        assert inst >= schema["minimum"], where
    if "maximum" in schema and isinstance(inst, int | float):
        assert inst <= schema["maximum"], where
    if isinstance(inst, dict):
        for k in schema.get("required", []):
            assert k in inst, f"{where}: missing {k}"
        for k, sub in schema.get("properties", {}).items():
            if k in inst:
                _mini_validate(inst[k], sub, f"{where}.{k}")
    if isinstance(inst, list):
        assert len(inst) >= schema.get("minItems", 0), where
        assert len(inst) <= schema.get("maxItems", 1 << 30), where
        if "items" in schema:
            for i, x in enumerate(inst):
                _mini_validate(x, schema["items"], f"{where}[{i}]")


def _validator():
    try:
        import jsonschema
    except ImportError:
        return None
    return jsonschema


def _all_decoded(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        for sch, ch, m in reader.iter_messages():
            yield sch, ch, json.loads(m.data)


def test_messages_validate_against_their_schemas(tmp_path, collab):
    scen, res = collab
    path = _write(tmp_path / "run.mcap", scen, res)
    with record.RecordWriter(tmp_path / "extra.mcap", meta={}) as w:
        w.write(
            "isapf/t/hello/agent/agent1", {"type": "hello", "role": "agent", "id": "a", "pid": 3}, 1
        )
        w.write(
            "isapf/t/anchor/A1/beacon", {"type": "beacon", "id": "A1", "pos": [0, 1], "seq": 2}, 2
        )
        w.write(
            "isapf/t/agent/agent1/obs",
            {
                "type": "obs",
                "id": "agent1",
                "step": 0,
                "links": [{"tx": "A1", "kind": "anchor", "rss": -60.5, "pos": [0.0, 1.0]}],
                "true_pos": None,
            },
            3,
        )
        w.write("isapf/t/world/event", {"type": "event", "step": 1, "kind": "node_lost"}, 4)
        w.write("isapf/t/world/result", {"type": "result", "summary": {"completed": True}}, 5)
        config = {
            "type": "config",
            "run": "r1",
            "scenario": {"name": "x"},
            "options": {},
            "seed": 1,
            "z_is": 0.3,
            "mode": "lockstep",
            "step": 0,
        }
        w.write("isapf/t/ctl/config", config, 6)
        mission = {"type": "mission", "id": "agent1", "waypoints": [[1.0, 2.0]], "step": 4}
        w.write("isapf/t/ctl/mission", mission, 7)
    js = _validator()
    seen = set()
    for p in (path, tmp_path / "extra.mcap"):
        for sch, _ch, msg in _all_decoded(p):
            assert sch is not None and sch.encoding == "jsonschema"
            schema = json.loads(sch.data)
            assert schema["$schema"] == record.DIALECT or sch.name == "foxglove.SceneUpdate"
            seen.add(sch.name)
            _mini_validate(msg, schema)
            if js is not None:
                js.Draft202012Validator.check_schema(schema)
                js.Draft202012Validator(schema).validate(msg)
    written = ("hello", "beacon", "obs", "report", "truth", "event", "result", "config")
    names = record.schema_names()
    assert seen == {*(names[t] for t in (*written, "mission", "metrics")), "foxglove.SceneUpdate"}
    for t in record.known_types():  # types not exercised here still get well-formed schemas
        schema = record.message_schema(t)
        assert schema["title"] == names[t] and "type" in schema["required"]
        if js is not None:
            js.Draft202012Validator.check_schema(schema)
    # A wrong message does not validate (the schemas are not vacuous).
    bad = {"type": "report", "id": "a", "step": 1, "est": [1.0], "var": -1}
    with pytest.raises(AssertionError):
        _mini_validate(bad, record.message_schema("report"))
    if js is not None:
        with pytest.raises(js.ValidationError):
            js.validate(bad, record.message_schema("report"))


def test_report_schema_describes_every_protocol_field():
    for t, (spec, optional) in protocol.SPECS.items():
        schema = record.message_schema(t)
        assert set(spec) <= set(schema["properties"]), t
        assert set(schema["required"]) == {"type", *(k for k in spec if k not in optional)}, t
        for k in spec:
            assert schema["properties"][k].get("description"), (t, k)


def test_scene_updates_follow_foxglove_structure(tmp_path, collab):
    scen, res = collab
    path = _write(tmp_path / "run.mcap", scen, res, path_every=25)
    fox = record.scene_update_schema()
    ids: dict[str, int] = {}
    path_points: dict[str, list[int]] = {}
    for sch, ch, msg in _all_decoded(path):
        if ch.topic != record.SCENE_TOPIC:
            continue
        assert sch.name == "foxglove.SceneUpdate" and ch.message_encoding == "json"
        _mini_validate(msg, fox)
        assert set(msg) == {"deletions", "entities"}
        for e in msg["entities"]:
            assert set(e) == set(record.ENTITY_KEYS)
            assert e["frame_id"] == "world"
            assert set(e["timestamp"]) == {"sec", "nsec"}
            ids[e["id"]] = ids.get(e["id"], 0) + 1
            for line in e["lines"]:
                assert line["type"] == 0  # LINE_STRIP
                path_points.setdefault(e["id"], []).append(len(line["points"]))
            for prim in ("cubes", "spheres", "cylinders", "texts"):
                for p in e[prim]:
                    assert {"pose", "color"} <= set(p)
                    assert set(p["pose"]["position"]) == {"x", "y", "z"}
    T = res.steps + 1
    assert ids["agent/agent1/truth"] == T and ids["agent/agent2/estimate"] == T
    refreshes = -(-T // 25)
    assert ids["anchors"] == refreshes and ids["waypoints/agent1"] == refreshes
    assert ids["agent/agent1/path"] == refreshes
    assert path_points["agent/agent2/path"] == sorted(path_points["agent/agent2/path"])
    with open(path, "rb") as f:
        from mcap.reader import make_reader

        anchors = next(
            json.loads(m.data)
            for _, ch, m in make_reader(f).iter_messages(topics=[record.SCENE_TOPIC])
        )["entities"][0]
    assert anchors["id"] == "anchors" and len(anchors["cubes"]) == len(scen.anchors)
    assert [t["text"] for t in anchors["texts"]] == scen.anchor_ids


def _field_messages(n: int, steps: int, interleave: bool, seed: int = 0):
    """(topic, message, log_time_ns) of an n-agent run shaped like a field run's: per step an
    obs per agent (~12 links: anchors and neighbours), the truth, a report per agent. In step
    order (obs, truth, reports) or, `interleave`, each step's obs and reports in alternating
    runs, the truth among them, as the recorder receives them from a swarm of processes."""
    rng = np.random.default_rng(seed)
    keys = protocol.Keys("f")
    ids = [f"agent{k}" for k in range(n)]
    anchors = [[float(x), float(y)] for x, y in rng.uniform(0, 100, (8, 2))]
    pos = rng.uniform(0, 100, (n, 2))
    out = []
    for t in range(steps):
        base = 1_000_000_000 * (t + 1)
        pos = pos + rng.normal(0, 0.3, (n, 2))
        obs, reports = [], []
        for k, aid in enumerate(ids):
            links = [
                {"tx": f"anchor{j}", "kind": "anchor", "rss": -60.0, "pos": anchors[j]}
                for j in rng.choice(8, 4, replace=False)
            ]
            links += [
                {
                    "tx": ids[j],
                    "kind": "agent",
                    "rss": -70.0,
                    "pos": pos[j].tolist(),
                    "var": 0.5,
                    "info": [1.0, 0.0, 1.0],
                }
                for j in rng.choice(n, 8, replace=False)
                if j != k
            ]
            obs.append(
                (
                    keys.obs(aid),
                    {
                        "type": "obs",
                        "id": aid,
                        "step": t,
                        "links": links,
                        "true_pos": pos[k].tolist(),
                    },
                )
            )
            est = (pos[k] + rng.normal(0, 0.5, 2)).tolist()
            rep = {"type": "report", "id": aid, "step": t, "est": est, "var": 0.4}
            if k % 3 == 0:
                rep["track"] = {"cov": [0.3, 0.05, 0.2], "cusum": 0.0}
            reports.append((keys.report(aid), rep))
        truth = (keys.truth, {"type": "truth", "step": t, "ids": ids, "pos": pos.tolist()})
        if interleave:  # runs of 1-39 obs, then of reports, ... (as in a field-100 recording)
            step = []
            while obs or reports:
                for q in (obs, reports):
                    cut = int(rng.integers(1, 40))
                    step += q[:cut]
                    del q[:cut]
            step.insert(int(rng.integers(len(step) // 2, len(step))), truth)
        else:
            step = [*obs, truth, *reports]
        out += [(topic, msg, base + 1000 * i) for i, (topic, msg) in enumerate(step)]
    return out


def _scene_states(updates, times):
    """Foxglove's scene (entity id -> entity; a message's deletions first, then its entities
    replace theirs by id) as of each of `times` and after the last of `updates`, which are
    (log_time_ns, SceneUpdate) in file order, played in log-time order."""
    scene: dict[str, Any] = {}
    states = []
    todo = sorted(times)
    for ns, upd in sorted(updates, key=lambda u: u[0]):  # stable: file order at a tie
        while todo and todo[0] < ns:
            states.append(dict(scene))
            todo.pop(0)
        for d in upd["deletions"]:
            scene = {} if d["type"] == 1 else {k: v for k, v in scene.items() if k != d["id"]}
        scene.update((e["id"], e) for e in upd["entities"])
    states += [dict(scene) for _ in todo]
    return [*states, scene]


@pytest.mark.parametrize("interleave", [False, True])
def test_scene_batches_show_what_one_update_per_message_shows(tmp_path, interleave):
    """The recording merges consecutive scene updates into one SceneUpdate: as Foxglove plays
    it (replace by id), the scene at each step's truth and at the end is the one that the
    updates message by message make; no SceneUpdate holds an id twice; a 100-agent step
    makes 3 scene messages in step order (a few more with obs and reports interleaved)."""
    n, steps = 100, 12  # two refreshes of paths and statics (path_every=10)
    msgs = _field_messages(n, steps, interleave)
    scen = {"anchors": [{"id": "a", "pos": [0.0, 0.0]}]}
    meta = {"scenario": scen}
    with record.RecordWriter(tmp_path / "r.mcap", meta=meta, swarm="f", path_every=10) as w:
        for topic, msg, ns in msgs:
            w.write(topic, msg, ns)
    batched = [(ns, m) for t, m, ns in record.iter_messages(w.path) if t == record.SCENE_TOPIC]
    ref = record._Scene(scen, path_every=10, max_points=250)
    single = [(ns, u) for _, m, ns in msgs if (u := ref.update(m["type"], m, ns))]
    truth_ns = [ns for _, m, ns in msgs if m["type"] == "truth"]
    got, want = _scene_states(batched, truth_ns), _scene_states(single, truth_ns)
    assert len(got) == steps + 1 and all(len(s) >= 2 * n for s in want[1:])
    for s, (a, b) in enumerate(zip(got, want)):
        assert a == b, f"the scene differs at step {s}"
    for _, m in batched:
        assert len({e["id"] for e in m["entities"]}) == len(m["entities"])
    assert sum(len(m["entities"]) for _, m in batched) == sum(len(u["entities"]) for _, u in single)
    cap = record_writer.SCENE_BATCH_MAX  # an update larger than that is a message by itself
    big = [u["entities"] for _, u in single if len(u["entities"]) > cap]
    assert [m["entities"] for _, m in batched if len(m["entities"]) > cap] == big
    assert len(big) == 2  # the refreshes: 100 true positions, 100 paths, the anchors
    per_step = len(batched) / steps
    assert per_step == 3 if not interleave else per_step < 25, per_step


def test_scene_batches_are_written_by_size_flush_and_age(tmp_path):
    """A scene batch is written when full (SCENE_BATCH_MAX entities), before an entity whose
    id it holds, at `flush()` (so a kill then loses none of it), and once older than
    `flush_interval_s` (0: every update alone)."""
    cap = record_writer.SCENE_BATCH_MAX
    msgs = [m for m in _field_messages(cap + 10, 1, False) if m[1]["type"] == "obs"]

    def scene_sizes(path):
        return [len(m["entities"]) for t, m, _ in record.iter_messages(path) if t == "scene"]

    with record.RecordWriter(tmp_path / "a.mcap", meta={}, swarm="f") as w:
        for topic, msg, ns in msgs:
            w.write(topic, msg, ns)
        assert scene_sizes(w.path) == [cap]  # full: written (the rest pending)
        w.flush()
        assert scene_sizes(w.path) == [cap, 10]  # on disk, no footer yet
    with record.RecordWriter(tmp_path / "b.mcap", meta={}, swarm="f", flush_interval_s=0) as w:
        for topic, msg, ns in msgs:
            w.write(topic, msg, ns)
    assert scene_sizes(w.path) == [1] * len(msgs)
    with record.RecordWriter(tmp_path / "c.mcap", meta={}, swarm="f") as w:
        for topic, msg, ns in msgs[:3] + msgs[1:2] + msgs[3:4]:  # agent1's obs twice
            w.write(topic, msg, ns)
        for s in range(3):  # truth after truth (a recorder that hears nothing else)
            w.write(
                "isapf/f/world/truth",
                {"type": "truth", "step": s, "ids": ["a"], "pos": [[s, 0]]},
                s,
            )
    assert scene_sizes(w.path) == [3, 2, 2, 1, 1]  # step 0: its truth and path


def test_scene_path_is_bounded():
    sc = record._Scene(None, path_every=1, max_points=100)
    sizes = []
    for s in range(2000):
        upd = sc.from_truth({"step": s, "ids": ["a"], "pos": [[s * 0.1, 0.0]]}, s)
        line = next(e for e in upd["entities"] if e["id"] == "agent/a/path")["lines"][0]
        sizes.append(len(line["points"]))
    assert max(sizes) <= 101
    assert line["points"][-1]["x"] == pytest.approx(199.9)  # always ends at the last point


def test_scene_links_round_each_end_once_and_stay_bounded(monkeypatch):
    """An obs message's link lines: every end rounded to 0.1 mm as `_r` does (the rounding is
    kept per point: anchors repeat in every obs), the agent's own end first in each segment;
    the kept points start over at their bound."""
    from isapf import scene as scene_mod

    monkeypatch.setattr(scene_mod, "_POINTS_KEPT", 8)
    sc = scene_mod.Scene(None, path_every=1, max_points=10)
    rng = np.random.default_rng(3)
    for step in range(40):
        own = rng.uniform(-50, 50, 2).tolist()
        links = [
            {"kind": "anchor", "tx": "A1", "pos": [1.23456789, -2.00004999], "rss": -50.0},
            {"kind": "agent", "tx": "b", "pos": rng.uniform(-50, 50, 2).tolist(), "rss": -60.0},
            {"kind": "anchor", "tx": "A2", "pos": [float("nan"), 0.0], "rss": -50.0},
        ]
        upd = sc.from_obs({"id": "a", "step": step, "links": links, "true_pos": own}, step)
        anchors, agents = upd["entities"][0]["lines"]
        assert [(p["x"], p["y"], p["z"]) for p in anchors["points"]] == [
            (round(own[0], 4), round(own[1], 4), 0.05),
            (1.2346, -2.0, 0.05),
        ]  # (the NaN anchor draws no line)
        b = links[1]["pos"]
        assert [(p["x"], p["y"]) for p in agents["points"]] == [
            (round(own[0], 4), round(own[1], 4)),
            (round(b[0], 4), round(b[1], 4)),
        ]
        assert len(sc._points) <= 8


def test_scene_pose_keeps_a_negative_zero_yaw():
    from isapf import scene as scene_mod

    for x, y in ((1.00004, -3.00006), (0.0, -0.0)):
        for yaw in (0.0, -0.0, 0.5):
            want = {
                "position": {"x": round(x, 4), "y": round(y, 4), "z": 0.2},
                "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)},
            }
            got = scene_mod._pose(x, y, 0.2, yaw)
            assert json.dumps(got) == json.dumps(want)


def test_waypoint_labels():
    assert [record.waypoint_label(i) for i in (0, 1, 2, 25, 26, 27)] == [
        "A",
        "B",
        "C",
        "Z",
        "AA",
        "AB",
    ]


def test_dumps_is_exact_and_valid_json():
    rng = np.random.default_rng(1)
    xs = rng.standard_normal(1000) * 10.0 ** rng.uniform(-300, 300, 1000)
    xs = np.concatenate([xs, [5e-324, 1.7976931348623157e308, -0.0, 0.1 + 0.2]])
    back = json.loads(record.dumps({"x": xs.tolist()}))["x"]
    assert np.asarray(back).tobytes() == xs.tobytes()
    d = json.loads(record.dumps({"a": np.float64("nan"), "b": np.int64(3), "c": np.bool_(True)}))
    assert d == {"a": None, "b": 3, "c": True}


def test_importing_record_does_not_import_matplotlib():
    out = subprocess.run(
        [sys.executable, "-c", "import sys, isapf.record; print('matplotlib' in sys.modules)"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=True,
    )
    assert out.stdout.strip() == "False"


def test_metrics_default_to_the_time_of_their_truth(tmp_path):
    with record.RecordWriter(tmp_path / "r.mcap", meta={}, swarm="m") as w:
        for s in range(5):
            truth = {"type": "truth", "step": s, "ids": ["a"], "pos": [[s, 0.0]], "crb": 1.0}
            w.write("isapf/m/world/truth", truth, 1_000 + 10 * s)
        for s in range(6):
            w.write_metrics(s, 1.0, 0.5)  # after the run, as the recorder does
    times = {
        m["step"]: ns
        for topic, m, ns in record.iter_messages(tmp_path / "r.mcap")
        if topic == "isapf/m/world/metrics"
    }
    assert times == {0: 1000, 1: 1010, 2: 1020, 3: 1030, 4: 1040, 5: 1040}


def test_recorder_metrics_take_the_time_of_their_truth(tmp_path):
    """isapf.recorder.Recorder (the processes' recorder) writes the metrics after the run:
    each step's metrics still carry the log time of that step's truth message."""
    from types import SimpleNamespace

    from isapf.recorder import Recorder

    class Subscriber:  # a subscription with a channel handler: iterable until undeclared
        def __init__(self) -> None:
            self.q: queue.SimpleQueue[Any] = queue.SimpleQueue()

        def __iter__(self):
            while (sample := self.q.get()) is not None:
                yield sample

        def undeclare(self) -> None:
            self.q.put(None)

    class Session:  # what Recorder uses of a zenoh.Session
        def declare_subscriber(self, key, handler):
            self.sub = Subscriber()
            return self.sub

    keys = protocol.Keys("m")
    session = Session()
    rec = Recorder(session, keys, tmp_path / "r.mcap", meta={"swarm": "m"}).start()
    for s in range(4):
        truth = {"type": "truth", "step": s, "ids": ["a"], "pos": [[s, 0.0]], "crb": 1.0}
        payload = SimpleNamespace(to_bytes=lambda m=truth: protocol.encode(m))
        session.sub.q.put(SimpleNamespace(key_expr=keys.truth, payload=payload))
        time.sleep(0.002)  # distinct log times
    rec.stop_listening()
    rec.write_metrics(np.ones(4), np.full(4, 0.5))
    rec.close()
    times: dict[str, dict[int, int]] = {"truth": {}, "metrics": {}}
    for topic, m, ns in record.iter_messages(tmp_path / "r.mcap"):
        if topic.startswith("isapf/"):
            times[m["type"]][m["step"]] = ns
    assert len(set(times["truth"].values())) == 4
    assert times["metrics"] == times["truth"]


def test_meta_with_odd_values_and_bad_compression(tmp_path):
    with pytest.raises(ValueError):
        record.RecordWriter(tmp_path / "x.mcap", meta={}, compression="brotli")
    assert not (tmp_path / "x.mcap").exists()
    meta = {"out": tmp_path, "zis": np.float64(0.3), "n": np.int64(2), "bad": float("inf")}
    with record.RecordWriter(tmp_path / "y.mcap", meta=meta):
        pass
    rr = record.read_run(tmp_path / "y.mcap")
    assert rr.meta == {"out": str(tmp_path), "zis": 0.3, "n": 2, "bad": None}
    assert rr.complete and rr.steps == -1 and rr.truth.shape == (0, 0, 2)


@pytest.mark.parametrize("theta", [0.0, 0.3, -1.1, 1.5707963267948966])
def test_the_filters_covariance_is_drawn_as_its_one_sigma_ellipse(theta: float):
    """A report with `track.cov` (`--filter ekf`) draws the covariance's 1-sigma ellipse
    (axes and rotation); one without it, the disc of radius sqrt(var)."""
    import math

    from isapf.scene import Scene, ellipse_axes

    c, s = math.cos(theta), math.sin(theta)
    R = np.array([[c, -s], [s, c]])
    cov = R @ np.diag([4.0, 0.25]) @ R.T
    a, b, yaw = ellipse_axes([cov[0, 0], cov[0, 1], cov[1, 1]])  # type: ignore[misc]
    assert (a, b) == pytest.approx((2.0, 0.5))
    u = np.array([math.cos(yaw), math.sin(yaw)])  # the major axis, up to its sign
    assert abs(u @ R[:, 0]) == pytest.approx(1.0)
    back = a * a * np.outer(u, u) + b * b * np.outer([-u[1], u[0]], [-u[1], u[0]])
    assert back == pytest.approx(cov)
    assert ellipse_axes([float("nan"), 0.0, 1.0]) is None and ellipse_axes("x") is None

    sc = Scene(scenario.load("collaborative").to_dict(), path_every=25, max_points=250)
    rep = {"id": "agent1", "est": [1.0, 2.0], "var": 4.25}
    track = {"cov": [cov[0, 0], cov[0, 1], cov[1, 1]], "cusum": 0.0}
    for msg, size in ((rep, (2 * math.sqrt(4.25),) * 2), ({**rep, "track": track}, (4.0, 1.0))):
        upd = sc.from_report(msg, 0)
        assert upd is not None
        ell = upd["entities"][0]["spheres"][1]
        assert (ell["size"]["x"], ell["size"]["y"]) == pytest.approx(size)
        q = ell["pose"]["orientation"]
        got = 2.0 * math.atan2(q["z"], q["w"]) if "track" in msg else 0.0
        assert got == pytest.approx(yaw if "track" in msg else 0.0)
