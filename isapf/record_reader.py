"""Reading a run's recording (MCAP), as far as it was written (isapf/record.py has the
format)."""

from __future__ import annotations

import json
import logging
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
from mcap.records import Attachment, Chunk, Footer, Metadata, Schema
from mcap.records import Channel as McapChannel
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader, breakup_chunk

from isapf.record_consts import MAX_STEPS, MCAP_NAME, META_NAME, SCENE_TOPIC

log = logging.getLogger("isapf.record")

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


def part_name(k: int) -> str:
    """The file name of part k of a split recording (`isapf run --split-every`): part 0 is
    recording.mcap, then recording-00001.mcap, recording-00002.mcap, ..."""
    return MCAP_NAME if k == 0 else f"{MCAP_NAME[: -len('.mcap')]}-{k:05d}.mcap"


def find_mcaps(run_dir_or_mcap_path: str | Path) -> list[Path]:
    """The files of a run's recording in order: `find_mcap`'s, and when that is
    recording.mcap, the parts that follow it (a split recording, read as one run). A part
    named by its own path is read alone (each part is complete on its own)."""
    first = find_mcap(run_dir_or_mcap_path)
    if first.name != MCAP_NAME:
        return [first]
    parts = [first]
    k = 1
    while (nxt := first.parent / part_name(k)).is_file():
        parts.append(nxt)
        k += 1
    return parts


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
    """(topic, decoded JSON message, log_time_ns) in file order, tolerant of truncation; a
    split recording's parts one after the other."""
    for part in find_mcaps(path):
        for kind, a, b, c in _iter_all(part):
            if kind == "message":
                yield a, b, c


def _iter_all(path: Path) -> Iterator[tuple[str, Any, Any, Any]]:
    """Every record of one file, decoded: (kind, ...) (channels are per file)."""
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
    """Read a recording (complete or cut short by a kill; one file or a split one's parts)
    into per-step arrays."""
    parts = find_mcaps(run_dir_or_mcap_path)
    path = parts[0]
    meta: dict[str, Any] = {}
    counts: Counter[str] = Counter()
    truths: dict[int, dict[str, Any]] = {}
    reports: dict[tuple[int, str], dict[str, Any]] = {}
    metrics: dict[int, dict[str, Any]] = {}
    events: list[dict[str, Any]] = []
    footers = 0
    bad = 0
    have_metrics = False
    for kind, a, b, c in (r for part in parts for r in _iter_all(part)):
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
            footers += 1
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
        complete=footers == len(parts),
        bad=bad,
        summary=summary,
    )


def read_attachment(run_dir_or_mcap_path: str | Path, name: str = "scenario.json") -> bytes | None:
    """The bytes of a named attachment (e.g. scenario.json), or None."""
    for kind, a, b, _ in _iter_all(find_mcap(run_dir_or_mcap_path)):
        if kind == "attachment" and a == name:
            return b
    return None
