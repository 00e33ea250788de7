"""Long runs (issue 27): split recordings read as one run, the world's history on disk, bounded
scene paths, node logs rotated by size."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from isapf import protocol, record
from isapf.scene import Scene
from world.history import Spill


def _messages(n_agents: int, steps: int, seed: int = 0):
    """A run's truth and reports, as the recorder receives them (truth first each step)."""
    rng = np.random.default_rng(seed)
    keys = protocol.Keys("s")
    ids = [f"a{k}" for k in range(n_agents)]
    pos = rng.uniform(0, 50, (n_agents, 2))
    for t in range(steps):
        pos = pos + rng.normal(0, 0.3, pos.shape)
        ns = 1_000_000 * (t + 1)
        truth = {"type": "truth", "step": t, "ids": ids, "pos": pos.tolist(), "crb": 0.1 * t}
        yield keys.truth, truth, ns
        for k, aid in enumerate(ids):
            yield (
                f"isapf/s/agent/{aid}/report",
                {
                    "type": "report",
                    "step": t,
                    "id": aid,
                    "est": (pos[k] + 0.01).tolist(),
                    "var": 0.5,
                    "u": [0.1, 0.0],
                    "wp": 0,
                    "done": False,
                },
                ns + 1000 + k,
            )


def _write(path: Path, msgs, **kw) -> record.RecordWriter:
    meta = {"swarm": "s", "scenario": {"agents": [{"id": f"a{k}"} for k in range(3)]}}
    with record.RecordWriter(path, meta=meta, **kw) as w:
        for topic, m, ns in msgs:
            w.write(topic, m, ns)
        for t in range(0, 95, 7):
            w.write_metrics(t, 0.1 * t, 0.2 * t)
    return w


def test_split_recording_is_complete_files_read_as_one_run(tmp_path: Path):
    """--split-every: consecutive files, each with its own header, metadata, scenario and
    footer (an indexed reader reads each alone), a part starting at each multiple of N; the
    reader reads the set as the single file's run (every array bit for bit, the counts of
    every protocol topic) and a part named by its own path alone."""
    msgs = list(_messages(3, 95))
    (tmp_path / "split").mkdir()
    (tmp_path / "one").mkdir()
    _write(tmp_path / "one" / "recording.mcap", msgs)
    split = _write(tmp_path / "split" / "recording.mcap", msgs, split_every=30)
    names = [p.name for p in split.paths]
    assert names == [
        "recording.mcap",
        "recording-00001.mcap",
        "recording-00002.mcap",
        "recording-00003.mcap",
    ]
    assert [p.name for p in record.find_mcaps(tmp_path / "split")] == names
    for k, p in enumerate(split.paths):
        with open(p, "rb") as f:
            r = make_reader(f)
            summ = r.get_summary()
            assert summ is not None and summ.statistics.message_count > 0
            steps = [
                m["step"]
                for _, ch, msg in r.iter_messages()
                if ch.topic == "isapf/s/world/truth"
                for m in [__import__("json").loads(msg.data)]
            ]
        assert steps[0] == 30 * k and steps[-1] == min(30 * k + 29, 94)
        assert record.read_attachment(p) is not None  # scenario.json in every part
        alone = record.read_run(p)
        assert alone.complete and alone.meta["swarm"] == "s"
        scene = [m for t, m, _ in record.iter_messages(p) if t == record.SCENE_TOPIC]
        ids = {e["id"] for m in scene for e in m["entities"]}
        assert {"agent/a0/path", "agent/a0/truth"} <= ids  # each part draws its paths
    a, b = record.read_run(tmp_path / "one"), record.read_run(tmp_path / "split")
    assert a.complete and b.complete and a.steps == b.steps == 94
    for name in ("truth", "est", "var", "u", "crb", "rmse", "wp", "done"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.tobytes() == y.tobytes(), name
    proto = {t: n for t, n in a.counts.items() if t != record.SCENE_TOPIC}
    assert proto == {t: n for t, n in b.counts.items() if t != record.SCENE_TOPIC}
    got = [(t, m) for t, m, _ in record.iter_messages(tmp_path / "split") if t != "scene"]
    assert got == [(t, m) for t, m, _ in record.iter_messages(tmp_path / "one") if t != "scene"]
    # `isapf info` reads the set as one run: every file, every message, one duration
    from isapf.info import recording_info

    one, parts = recording_info(tmp_path / "one"), recording_info(tmp_path / "split")
    assert [Path(f).name for f in parts["files"]] == names and parts["complete"]
    assert parts["bytes"] == sum(p.stat().st_size for p in split.paths)
    for key in ("start_ns", "end_ns", "duration_s"):
        assert parts[key] == one[key], key
    drop_scene = lambda c: {t: n for t, n in c.items() if t != record.SCENE_TOPIC}  # noqa: E731
    assert drop_scene(parts["topics"]) == drop_scene(one["topics"])


def test_split_recording_cut_short_reads_up_to_the_cut(tmp_path: Path):
    """A split run killed mid-part: the parts before it complete, the last without a footer;
    read as one run: every step recorded, `complete` False."""
    msgs = list(_messages(2, 70))
    w = record.RecordWriter(tmp_path / "recording.mcap", meta={"swarm": "s"}, split_every=25)
    for topic, m, ns in msgs:
        w.write(topic, m, ns)
    w.flush()  # (no close: as a kill leaves it)
    r = record.read_run(tmp_path)
    assert len(w.paths) == 3 and not r.complete and r.steps == 69
    assert not np.isnan(r.truth).any()
    w.close()
    assert record.read_run(tmp_path).complete


def test_split_every_must_be_positive(tmp_path: Path):
    with pytest.raises(ValueError, match="split_every"):
        record.RecordWriter(tmp_path / "r.mcap", meta={}, split_every=0)
    with pytest.raises(ValueError, match="split_bytes"):
        record.RecordWriter(tmp_path / "r.mcap", meta={}, split_bytes=0)


def test_split_by_size_starts_a_file_at_the_first_truth_past_the_size(tmp_path: Path):
    """split_bytes: a new file at the first truth once the file has that many bytes (on disk:
    chunks are finished at least every flush_interval_s), each holding whole steps, and the
    set reads as the single file's run."""
    msgs = list(_messages(3, 200))
    (tmp_path / "one").mkdir()
    (tmp_path / "split").mkdir()
    _write(tmp_path / "one" / "recording.mcap", msgs)
    w = _write(
        tmp_path / "split" / "recording.mcap",
        msgs,
        split_bytes=20_000,
        chunk_size=4096,
    )
    assert len(w.paths) >= 3
    for p in w.paths[:-1]:
        assert p.stat().st_size >= 20_000
    a, b = record.read_run(tmp_path / "one"), record.read_run(tmp_path / "split")
    assert b.complete and a.truth.tobytes() == b.truth.tobytes() and a.steps == b.steps
    first_steps = []
    for p in w.paths:
        steps = [m["step"] for t, m, _ in record.iter_messages(p) if t == "isapf/s/world/truth"]
        reps = {m["step"] for t, m, _ in record.iter_messages(p) if t.endswith("/report")}
        first_steps.append(steps[0])
        assert reps == set(steps)  # a step's reports are in its truth's file
    assert first_steps == sorted(first_steps) and first_steps[0] == 0


@pytest.mark.parametrize("n", [0, 1, 5000, 20011])
def test_spill_gives_back_what_a_list_of_arrays_did(n: int):
    """The world's history on disk: bit for bit what np.array(list of rows) made, the rows
    copied (the caller reuses its array), for the truth's, the CRB's and the variances'
    shapes, empty included."""
    rng = np.random.default_rng(n)
    rows = rng.normal(size=(n, 7, 2)) * 1e3
    s2, s0, s1 = Spill(), Spill(), Spill()
    buf = np.zeros((7, 2))
    for r in rows:
        buf[:] = r
        s2.append(buf)
        s0.append(float(r[0, 0]))
        s1.append(r[:, 1])
    assert len(s2) == n
    want2 = np.array(list(rows)).reshape(-1, 7, 2)
    assert s2.array().reshape(-1, 7, 2).tobytes() == want2.tobytes()
    assert s0.tolist() == [float(r[0, 0]) for r in rows]
    assert s1.tolist() == np.array([r[:, 1] for r in rows]).tolist()
    assert s2.tolist() == np.array(list(rows)).tolist()
    if n:
        assert np.array_equal(s2.last, rows[-1])
    with pytest.raises(ValueError, match="shape"):
        s2.append(np.zeros(3)) if n else s2.append(np.zeros(3)) or s2.append(np.zeros(4))


def test_scene_path_keeps_every_kth_point_and_the_last():
    """An agent's path in the scene stays bounded over any number of steps: every k-th true
    position (k doubling) and the latest; what is drawn ends at the latest and is at most
    max_points + 1 points, evenly spread."""
    sc = Scene(None, path_every=1, max_points=10)
    for s in range(5000):
        upd = sc.from_truth({"step": s, "ids": ["a"], "pos": [[float(s), 0.0]]}, s)
        path = sc.paths["a"]
        assert path[-1][0] == s and len(path) <= 21
        _, k, sample = sc.path_state["a"]
        kept = [p[0] for p in (path if sample else path[:-1])]
        assert kept == list(range(0, len(kept) * k, k))
        line = next(e for e in upd["entities"] if e["id"] == "agent/a/path")["lines"][0]
        xs = [p["x"] for p in line["points"]]
        assert len(xs) <= 11 and xs[-1] == s and xs == sorted(xs)
    assert k == 512 and max(np.diff(xs[:-1])) == min(np.diff(xs[:-1]))


def test_node_log_rotates_by_size(tmp_path: Path):
    """A node whose stderr is a file (a run's logs/ROLE-ID.log) rotates it past
    ISAPF_LOG_MAX_BYTES: ROLE-ID.log.1 ..., the oldest dropped; what is written to stderr
    itself (native output, tracebacks) follows to the new file."""
    log = tmp_path / "agent-a1.log"
    code = textwrap.dedent(
        """
        import logging, os, sys
        from isapf.zsession import setup_logging
        setup_logging("INFO", "agent", "a1")
        for i in range(400):
            logging.getLogger("isapf.agent").info("line %04d %s", i, "x" * 40)
        os.write(2, b"native after\\n")
        """
    )
    with open(log, "ab") as f:
        subprocess.run(
            [sys.executable, "-c", code],
            stderr=f,
            check=True,
            env={**os.environ, "ISAPF_LOG_MAX_BYTES": "4000"},
        )
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["agent-a1.log", "agent-a1.log.1", "agent-a1.log.2", "agent-a1.log.3"]
    assert all((tmp_path / n).stat().st_size <= 4000 for n in files)
    text = log.read_text()
    assert "line 0399" in text and text.endswith("native after\n")
    assert "line 0000" not in "".join((tmp_path / n).read_text() for n in files)


def test_a_long_runs_result_has_the_digest_and_outcomes_without_the_arrays(monkeypatch):
    """Past RESULT_AGENT_STEPS the world streams the truth: its result carries the same
    digest, each agent's path length (the same up to the order of the sum) and final error,
    not the arrays, whose files are dropped; below it, the truth as before."""
    from types import SimpleNamespace

    from isapf.digest import truth_digest
    from world import history, result, state
    from world.state import AgentSlot, Record

    rng = np.random.default_rng(5)
    truth = np.cumsum(rng.normal(0, 0.2, (3001, 4, 2)), axis=0)
    slots = {
        f"a{k}": AgentSlot(f"a{k}", k, report={"est": [1.0, 2.0], "wp": 1, "done": False})
        for k in range(4)
    }
    presence = SimpleNamespace(agents=slots)
    wps = {a: [[0.0, 0.0]] for a in slots}

    def recorded() -> Record:
        rec = Record()
        for t, row in enumerate(truth):
            rec.add(row, 0.1 * t, row + 0.5, np.ones(4))
        return rec

    rec = recorded()
    whole, d0, steps0, ag0 = result.agent_outcomes(presence, rec, wps)
    assert rec.streamed is None and whole is not None and whole.tobytes() == truth.tobytes()
    assert d0 == truth_digest(truth) and steps0 == 3000
    monkeypatch.setattr(state, "RESULT_AGENT_STEPS", 1000)
    monkeypatch.setattr(history, "BUFFER_BYTES", 512)  # rows reach the file before the bound
    real = history.Spill.blocks
    monkeypatch.setattr(history.Spill, "blocks", lambda self, _max=0: real(self, 4096))  # many
    rec = recorded()
    assert rec.streamed is not None and rec.n == 3001 and rec.crb.tolist()[-1] == 300.0
    assert all(sp._f is None for sp in (rec.truth, rec.beacon_pos, rec.beacon_var))
    none, d1, steps1, ag1 = result.agent_outcomes(presence, rec, wps)
    assert none is None and d1 == d0 and steps1 == steps0
    for a in slots:
        assert ag1[a]["path_length"] == pytest.approx(ag0[a]["path_length"], rel=1e-12)
        assert ag1[a]["final_error"] == ag0[a]["final_error"]


def test_packed_chunk_indexes_make_the_same_summary(tmp_path: Path, monkeypatch):
    """The writer keeps each chunk's index serialized (record_writer._PackedChunkIndex): the
    file's summary lists the same chunk indexes as the mcap writer's own, and an indexed
    reader finds every message through them."""
    import json

    from isapf import record_writer

    msgs = list(_messages(3, 300))

    def summary_of(path: Path):
        with open(path, "rb") as f:
            r = make_reader(f)
            got = [(ch.topic, json.loads(m.data)) for _, ch, m in r.iter_messages()]
            return r.get_summary().chunk_indexes, got

    w = _write(tmp_path / "packed.mcap", msgs, chunk_size=4096)
    kept = w._writer._Writer__chunk_indices  # type: ignore[attr-defined]
    assert kept and all(isinstance(x, record_writer._PackedChunkIndex) for x in kept)
    monkeypatch.setattr(record_writer, "PACK_CHUNK_INDEXES", False)
    _write(tmp_path / "plain.mcap", msgs, chunk_size=4096)
    a, got_a = summary_of(tmp_path / "packed.mcap")
    b, got_b = summary_of(tmp_path / "plain.mcap")
    assert len(a) > 20 and a == b
    assert all(ci.message_index_offsets for ci in a)
    assert got_a == got_b and len(got_a) >= len(msgs)
