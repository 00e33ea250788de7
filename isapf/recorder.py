"""Record a swarm's traffic to MCAP as it happens, and turn the world's result into a summary.

Subscribes to `isapf/<swarm>/**` through a Zenoh channel; a pump thread only queues its
samples, a writer thread decodes (validates) and writes them. Messages that fail validation,
or that the world would not accept (`admit`: isapf/record_filter.py), are counted, not
recorded.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from isapf import metrics, summary
from isapf.params import Options
from isapf.protocol import MAX_PAYLOAD, BadMessage, Keys, Rejects, decode, sum_counts
from isapf.scenario import Scenario

log = logging.getLogger("isapf.recorder")

#: The world's result carries the whole ground truth: allow it to be large.
RESULT_MAX = 256 << 20

#: Samples the subscription's Zenoh channel holds while this process's Python is busy (a
#: garbage collection, the writer holding the GIL): Zenoh's network thread keeps reading our
#: link meanwhile, so the router does not wait on us (with a Python callback it did, and held
#: up every node's traffic: realtime ticks missed by all agents at once). ~40 steps at field-100.
CHANNEL_SAMPLES = 8192


#: The recording's chunks (uncompressed): the writer finishes one at least every second
#: anyway (what a kill loses), and it keeps an index entry per chunk and channel until the file
#: closes: 64 KiB chunks made ~20 a second at field-16, 1.5 MB of the recorder's memory a
#: minute; 1 MiB chunks make about one a second (isapf/record.py, "Crash safety").
CHUNK_SIZE = 1 << 20


class Recorder:
    """Writes every valid message under the swarm's prefix to an MCAP file."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        path: Path,
        meta: dict[str, Any],
        on_message: Callable[[str, dict[str, Any]], None] | None = None,
        admit: Any = None,
        split_every: int | None = None,
        split_bytes: int | None = None,
    ) -> None:
        from isapf.record import RecordWriter

        #: the world's rules (a `record_filter.RecordFilter`): what it refuses is not recorded
        self.admit = admit
        self.session = session
        self.keys = keys
        self.writer = RecordWriter(
            path,
            meta=meta,
            split_every=split_every,
            split_bytes=split_bytes,
            chunk_size=CHUNK_SIZE,
        )
        self.on_message = on_message
        self.q: queue.SimpleQueue[tuple[str, bytes, int] | None] = queue.SimpleQueue()
        self.rejects = Rejects(log)
        self.counts: Counter[str] = Counter()
        self.result: dict[str, Any] | None = None
        self.result_event = threading.Event()
        self.result_hint = threading.Event()  # a result was published (not yet confirmed)
        #: the last truth message only: the run's truth is the world's result's, or (the world
        #: lost) read back from the recording (`recorded_truth`), so memory stays flat
        self.last_truth: dict[str, Any] | None = None
        self._sub: Any = None
        self._thread = threading.Thread(target=self._loop, name="recorder", daemon=True)
        #: events (faults the launcher executes) and hellos (join progress) are handed to
        #: on_message by a thread of their own, not after the writer's backlog
        self._urgent: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        self._hello = f"{keys.prefix}/hello/"
        self._closed = False

    def start(self) -> Recorder:
        self._sub = self.session.declare_subscriber(
            self.keys.all, zenoh.handlers.FifoChannel(CHANNEL_SAMPLES)
        )
        self._pump = threading.Thread(
            target=self._pump_loop, args=(self._sub,), name="recorder-pump", daemon=True
        )
        self._pump.start()
        self._thread.start()
        threading.Thread(target=self._urgent_loop, name="recorder-events", daemon=True).start()
        return self

    def _is_urgent(self, key: str) -> bool:
        return key == self.keys.event or key.startswith(self._hello)

    def _urgent_loop(self) -> None:
        while True:
            key, payload = self._urgent.get()
            if self.on_message is None:
                continue
            try:  # (the writer counts what does not decode, or is not admitted)
                m = decode(payload)
            except BadMessage:
                continue
            if self.admit is not None and self.admit.sender(key, m) is not None:
                continue
            try:
                self.on_message(key, m)
            except Exception as e:
                log.debug("on_message: %s", e)

    def _pump_loop(self, sub: Any) -> None:
        """Samples from the subscription's channel to `_cb`, until it is undeclared."""
        try:
            for sample in sub:
                self._cb(sample)
        except Exception as e:  # (a closing session)
            log.debug("recorder channel: %s", e)

    def _cb(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if key == self.keys.result:
            # at once, not after the writer's backlog: the world lingers only a moment for
            # the launcher to ask for its result (what the hint leads to, fetch_result)
            self.result_hint.set()
        payload = sample.payload.to_bytes()
        if self._is_urgent(key):
            self._urgent.put((key, payload))
        self.q.put((key, payload, time.time_ns()))

    def _loop(self) -> None:
        # (not at a lower priority: a writer thread holding the GIL without a core would
        # stall the session's callbacks, and through them the router's link to us)
        while True:
            item = self.q.get()
            if item is None:
                return
            key, payload, t_ns = item
            try:
                m = decode(payload, max_size=RESULT_MAX if key == self.keys.result else MAX_PAYLOAD)
            except BadMessage as e:
                self.rejects.add(e, key)
                continue
            why = None if self.admit is None else self.admit.admit(key, m)
            if why is not None:
                self.rejects.add(BadMessage(why, f"{m['type']} not recorded"), key)
                continue
            self.counts[m["type"]] += 1
            try:
                self.writer.write(key, m, t_ns)
            except Exception as e:  # the recording must not take the run down
                log.warning("could not record a %s message: %s", m["type"], e)
            if m["type"] == "truth":
                self.last_truth = m
            elif m["type"] == "result" and key == self.keys.result:
                # a put can be forged: the result is taken from the world's queryable
                # (fetch_result), which the world declares before it publishes
                self.result_hint.set()
            if self.on_message is not None and not self._is_urgent(key):
                try:
                    self.on_message(key, m)
                except Exception as e:
                    log.debug("on_message: %s", e)

    def fetch_result(self, timeout: float = 2.0) -> dict[str, Any] | None:
        """The world's result, asked for if the published one was missed."""
        if self.result is not None:
            return self.result
        for reply in self.session.get(self.keys.result, timeout=timeout):
            if reply.ok is None:
                continue
            try:
                m = decode(reply.ok.payload.to_bytes(), "result", max_size=RESULT_MAX)
            except BadMessage as e:
                self.rejects.add(e, self.keys.result)
                continue
            self.result = m["summary"]
            self.result_event.set()
        return self.result

    def stop_listening(self) -> None:
        """Undeclare the subscriber and let the writer drain what was queued."""
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception as e:
                log.debug("undeclare: %s", e)
            self._sub = None
            self._pump.join(timeout=5)  # what the channel still held reaches the queue first
        self.q.put(None)
        # a backlog drains at the writer's pace: wait while it makes progress
        left = self.q.qsize()
        while self._thread.is_alive():
            self._thread.join(timeout=10)
            now = self.q.qsize()
            if now >= left:
                break
            left = now

    def recorded_truth(self, na: int) -> tuple[np.ndarray, np.ndarray, int]:
        """The truth (T, na, 2), CRB (T,) and last step of the truth messages recorded so far,
        read back from the recording's files (what a summary has when the world is lost)."""
        from isapf.record_reader import _iter_all

        self.writer.flush()
        pos: dict[int, Any] = {}
        crb: dict[int, float] = {}
        for path in self.writer.paths:
            for kind, _topic, m, _ns in _iter_all(path):
                if kind != "message" or not isinstance(m, dict) or m.get("type") != "truth":
                    continue
                step = m.get("step")
                if isinstance(step, int) and "pos" in m:
                    pos[step], crb[step] = m["pos"], m.get("crb", np.nan)
        steps = sorted(pos)
        truth = np.array([pos[t] for t in steps], dtype=np.float64).reshape(-1, na, 2)
        return truth, np.array([crb[t] for t in steps], dtype=np.float64), (steps or [0])[-1]

    def write_metrics(self, crb: np.ndarray, rmse: np.ndarray | None) -> None:
        """Record step t's CRB and RMSE at the log time of step t's truth message, so that
        metrics computed after the run line up with the mission on Foxglove's timeline."""
        for t in range(len(crb)):
            self.writer.write_metrics(t, float(crb[t]), None if rmse is None else float(rmse[t]))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._thread.is_alive():
            self.stop_listening()
        self.writer.close()


def finish_run(
    rec: Recorder,
    *,
    out: Path,
    scen: Scenario,
    opts: Options,
    seed: int,
    z_is: float,
    mode: str,
    wall_s: float,
    extra_nodes: list[dict[str, Any]] | None = None,
    rmse_samples: int = 100,
    extra: dict[str, Any] | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """The summary from the world's result; a partial one if the world died. `progress`:
    a bar on stderr while the Monte-Carlo RMSE is computed (tens of seconds at 100 agents)."""

    res = rec.result
    na = len(scen.agents)
    digest = None
    if res is not None and res.get("truth") is None:
        # a run too long for its result to carry the arrays (world.result.RESULT_AGENT_STEPS):
        # the world's digest, and no Monte-Carlo RMSE (it would need every step's beacons)
        truth, digest = None, str(res["truth_digest"])
        crb = np.array(res["crb"], dtype=np.float64)
        if rmse_samples > 0:
            log.warning("a run of %s steps has no post-mission RMSE", res.get("steps"))
        rmse = None
    elif res is not None:
        truth = np.array(res["truth"], dtype=np.float64).reshape(-1, na, 2)
        crb = np.array(res["crb"], dtype=np.float64)
        bp = np.array(res["beacon_pos"], dtype=np.float64).reshape(-1, na, 2)
        bv = np.array(res["beacon_var"], dtype=np.float64).reshape(-1, na)
        rmse = metrics.mission_rmse(
            scen, opts, seed, truth, bp, bv, samples=rmse_samples, progress=progress
        )
        del bp, bv
    if res is not None:
        rec.write_metrics(crb, rmse)
        nodes = list(res["nodes"])
        agents = res["agents"]
        steps, completed = res["steps"], res["completed"]
        faults, events = res.get("faults", []), dict(res.get("events", {}))
        # per node since the world counted the agents' and anchors' too; before, its own only
        by_node = dict(res.get("malformed_by_node") or {"world": res.get("malformed", {})})
        more = {
            "loop_s": res.get("loop_s"),
            "steps_per_s": res.get("steps_per_s"),
            "missed_by_agent": res.get("missed_by_agent"),
            "aborted": res.get("aborted"),
            "run": res.get("run"),
            **summary.pcrb_fields(res.get("pcrb")),
        }
    else:
        # the world is gone: summarise what the recording saw, and say so
        truth, crb, steps = rec.recorded_truth(na)
        rmse = None
        nodes, agents, faults, events, by_node = [], {}, [], {}, {}
        completed = False
        more = {"aborted": "world lost; summary from the recording"}
    if extra_nodes:
        have = {(n["role"], n["id"]) for n in nodes}
        nodes += [n for n in extra_nodes if (n["role"], n["id"]) not in have]
    by_node["recorder"] = dict(rec.rejects.counts)
    s = summary.build(
        scen=scen,
        opts=opts,
        engine="processes",
        mode=mode,
        seed=seed,
        z_is=z_is,
        steps=steps,
        completed=completed,
        wall_s=wall_s,
        agents=agents,
        truth=truth,
        truth_digest=digest,
        crb=crb,
        rmse=rmse,
        nodes=nodes,
        faults=faults,
        events=events,
        extra={
            **more,
            "malformed": dict(sum_counts(by_node.values())),
            "malformed_by_node": by_node,
            "recorded": dict(rec.counts),
            **(extra or {}),
        },
    )
    rec.close()
    summary.write(Path(out) / "summary.json", s)
    return s
