"""The world's result (the summary's source): truth and its digest, per-agent outcomes, the
nodes that took part, event and drop counts, the faults as applied."""

from __future__ import annotations

import os
import socket
from typing import Any

import numpy as np

from isapf.digest import truth_digest
from isapf.protocol import sum_counts
from world.presence import Presence
from world.state import Record


def nodes(presence: Presence) -> list[dict[str, Any]]:
    """Every node that took part: role, id, pid and host (in containers pids repeat)."""
    p = presence
    out = [{"role": "world", "id": p.node_id, "pid": os.getpid(), "host": socket.gethostname()}]
    out += [
        {"role": "anchor", "id": a.id, "pid": a.pid, "host": p.hosts.get(("anchor", a.id))}
        for a in p.anchors.values()
    ]
    out += [
        {"role": "agent", "id": a.id, "pid": a.pid, "host": p.hosts.get(("agent", a.id))}
        for a in p.agents.values()
    ]
    out += sorted(p.others.values(), key=lambda d: (d["role"], d["id"]))
    return out


def agent_outcomes(
    presence: Presence, record: Record, waypoints: dict[str, list[list[float]]]
) -> tuple[np.ndarray | None, str, int, dict[str, dict[str, Any]]]:
    """The truth (steps+1, Na, 2) (None: a run past RESULT_AGENT_STEPS, streamed), its
    digest, the step count and each agent's outcome."""
    na = len(presence.agents)
    steps = max(record.n - 1, 0)
    long = record.streamed
    truth: np.ndarray | None = None
    if long is None:
        truth = record.truth.array().reshape(-1, na, 2)
        digest = truth_digest(truth)
    else:
        digest = long.digest()
    agents = {}
    for s in presence.agents.values():
        r = s.report or {}
        if long is None:
            assert truth is not None
            tr = truth[:, s.index]
            n = len(tr)
            path = float(np.sqrt((np.diff(tr, axis=0) ** 2).sum(axis=-1)).sum()) if n else 0.0
            end = tr[-1] if n else None
        else:  # (the same sum in another order: blocks, then step by step)
            path = float(long.path[s.index])
            end = None if long.last is None else long.last[s.index]
        done = bool(r.get("done", False))
        fe = (
            float(np.sqrt(((np.array(r["est"]) - end) ** 2).sum()))
            if r and end is not None
            else None
        )
        agents[s.id] = {
            "completed": done,
            "steps": int(_done_step(r, record)) if done else steps,
            "path_length": path,
            "waypoints_reached": int(min(r.get("wp", 0), len(waypoints[s.id]))),
            "final_error": fe,
            "reach_error": list(record.reach.get(s.id, [])),
            "filter_restarts": int((r.get("track") or {}).get("restarts", 0)),
        }
    return truth, digest, steps, agents


def note_reached(
    record: Record,
    aid: str,
    last: dict[str, Any] | None,
    report: dict[str, Any],
    pos: np.ndarray,
    waypoints: list[list[float]],
) -> None:
    """If this report declares a waypoint reached (its wp went up), the agent's true distance
    to it at that step (summary.json: agents.*.reach_error, as the in-process engine)."""
    prev = int(last["wp"]) if last else 0
    if report["wp"] > prev and prev < len(waypoints):
        d = float(np.sqrt(((pos - np.asarray(waypoints[prev])) ** 2).sum()))
        record.reach.setdefault(aid, []).append(d)


def _done_step(report: dict[str, Any], record: Record) -> int:
    """The step at which an agent completed its mission (its mission duration)."""
    ds = int(report.get("done_step", -1))
    return ds if ds >= 0 else record.n - 1


def build_result(
    presence: Presence,
    record: Record,
    waypoints: dict[str, list[list[float]]],
    *,
    completed: bool,
    aborted: str | None,
    events: dict[str, int],
    faults: list[dict[str, Any]],
    mode: str,
    wall: float,
    run_id: str,
) -> dict[str, Any]:
    truth, digest, steps, agents = agent_outcomes(presence, record, waypoints)
    by_node = presence.malformed_by_node()
    whole = truth is not None
    return {
        "steps": steps,
        "completed": bool(completed and not aborted),
        "aborted": aborted,
        "truth": truth.tolist() if truth is not None else None,
        "truth_digest": digest,
        "crb": record.crb.tolist(),
        "pcrb": record.pcrb.tolist() if len(record.pcrb) else None,
        "beacon_pos": record.beacon_pos.tolist() if whole else None,
        "beacon_var": record.beacon_var.tolist() if whole else None,
        "agents": agents,
        "nodes": nodes(presence),
        "events": events,
        "malformed": dict(sum_counts(by_node.values())),
        "malformed_by_node": by_node,
        "faults": faults,
        "mode": mode,
        # per agent: steps it missed (lockstep) or ticks (realtime); who could not keep up
        "missed_by_agent": {s.id: s.missed for s in presence.agents.values()},
        "loop_s": wall,
        "steps_per_s": (steps + 1) / wall if wall > 0 else None,
        "run": run_id,
    }
