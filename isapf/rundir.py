"""Write a run directory (summary.json, recording.mcap, plots) for either engine.

The in-process engine's record is turned into the same protocol messages the processes
publish, so that `isapf plot` and `isapf replay` treat both engines' recordings alike.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from isapf import engine, metrics, summary
from isapf.params import Options, initial_variance
from isapf.protocol import Keys
from isapf.scenario import Scenario

log = logging.getLogger("isapf.rundir")

#: Nominal step period for recordings of lockstep runs (their clock is the step, not the wall).
STEP_NS = 100_000_000


def meta(scen: Scenario, opts: Options, **kw: Any) -> dict[str, Any]:
    return {"scenario": scen.to_dict(), "options": opts.to_dict(), **kw}


def _v(a: np.ndarray) -> list[float]:
    return [float(x) for x in a]


def inprocess_messages(
    scen: Scenario, opts: Options, res: engine.MissionResult, swarm: str
) -> list[tuple[str, dict[str, Any], int]]:
    """(topic, message, step) for every message an equivalent process run would publish."""
    k = Keys(swarm)
    rec = res.record
    assert rec is not None
    ids = scen.agent_ids
    out: list[tuple[str, dict[str, Any], int]] = []
    for a in scen.anchors:
        out.append(
            (k.beacon(a.id), {"type": "beacon", "id": a.id, "pos": list(a.pos), "seq": 0}, 0)
        )
    for t in range(res.steps + 1):
        out.append(
            (
                k.truth,
                {
                    "type": "truth",
                    "step": t,
                    "ids": ids,
                    "pos": res.truth[t].tolist(),
                    "crb": float(res.crb[t]),
                    "links": int(rec["a_heard"][t].sum() + rec["n_heard"][t].sum()),
                },
                t,
            )
        )
        for i, aid in enumerate(ids):
            links = []
            for j, a in enumerate(scen.anchors):
                if rec["a_heard"][t, i, j]:
                    links.append(
                        {
                            "tx": a.id,
                            "kind": "anchor",
                            "rss": float(rec["a_rss"][t, i, j]),
                            "pos": _v(rec["a_pos"][t, i, j]),
                        }
                    )
            for j, b in enumerate(ids):
                if rec["n_heard"][t, i, j]:
                    links.append(
                        {
                            "tx": b,
                            "kind": "agent",
                            "rss": float(rec["n_rss"][t, i, j]),
                            "pos": _v(rec["n_pos"][t, i, j]),
                            "var": float(rec["n_var"][t, i, j]),
                            "info": _v(rec["n_info"][t, i, j]),
                        }
                    )
            obs: dict[str, Any] = {"type": "obs", "id": aid, "step": t, "links": links}
            if opts.positions == "true":
                obs["true_pos"] = res.truth[t, i].tolist()
            if "sent" in rec and not rec["sent"][t, i]:
                continue  # out (a process or network fault): no observation, no report
            out.append((k.obs(aid), obs, t))
            if "rx" in rec and not rec["rx"][t, i]:
                continue  # its report was lost (a drop fault)
            out.append(
                (
                    k.report(aid),
                    {
                        "type": "report",
                        "id": aid,
                        "step": t,
                        "est": _v(rec["est"][t, i]),
                        "var": float(rec["var"][t, i]),
                        "u": _v(rec["u"][t, i]),
                        "wp": int(rec["wp"][t, i]),
                        "done": bool(rec["done"][t, i]),
                        "done_step": int(res.agent_steps[i]) if rec["done"][t, i] else -1,
                        "beacon": {
                            "pos": _v(rec["beacon_pos"][t, i]),
                            "var": float(rec["beacon_var"][t, i]),
                            "info": _v(rec["info"][t, i]),
                        },
                        "forces": {
                            "a": _v(rec["f_a"][t, i]),
                            "r": _v(rec["f_r"][t, i]),
                            "is": _v(rec["f_is"][t, i]),
                        },
                        "refs": int(rec["n_refs"][t, i]),
                        "determined": bool(rec["determined"][t, i]),
                    },
                    t,
                )
            )
    return out


def agents_summary(scen: Scenario, res: engine.MissionResult) -> dict[str, dict[str, Any]]:
    return {
        aid: {
            "completed": bool(res.agent_completed[i]),
            "steps": int(res.agent_steps[i]),
            "path_length": float(res.path_length[i]),
            "waypoints_reached": int(res.waypoints_reached[i]),
            "final_error": float(res.final_error[i]),
            **_reach(res, i),
        }
        for i, aid in enumerate(scen.agent_ids)
    }


def _reach(res: engine.MissionResult, i: int) -> dict[str, Any]:
    """`reach_error`: the true distance (m) to each waypoint at the step it was declared
    reached, in order (what "reached" meant under the estimate's uncertainty)."""
    if res.reach_error is None:
        return {}
    r = res.reach_error[i]
    out: dict[str, Any] = {"reach_error": [float(x) for x in r[np.isfinite(r)]]}
    if res.filter_restarts is not None:
        out["filter_restarts"] = int(res.filter_restarts[i])
    return out


def beacons_used(
    scen: Scenario, res: engine.MissionResult, opts: Options | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The agents' beacons the world handed out at each step (for the MC RMSE)."""
    rec = res.record
    assert rec is not None
    bp = np.empty_like(res.truth)
    bv = np.empty(res.truth.shape[:2])
    bp[0] = scen.starts()
    bv[0] = initial_variance(scen.params, opts or Options())
    bp[1:] = rec["beacon_pos"][: res.steps]
    bv[1:] = rec["beacon_var"][: res.steps]
    return bp, bv


#: Above this many agents `isapf run --engine inprocess` writes summary.json only: every link
#: and report of every step would take tens of GB at 1,000 agents (about 57 bytes per agent
#: pair per step for the dense record) and minutes to write; the mission itself is cheap.
FULL_RECORD_MAX_AGENTS = 256


def run_inprocess(
    scen: Scenario,
    opts: Options,
    *,
    seed: int,
    z_is: float,
    out: Path,
    rmse_samples: int = 100,
    swarm: str = "inprocess",
    faults: Any = None,
    crb_every: int = 1,
    progress: bool = False,
) -> dict[str, Any]:
    """`isapf run --engine inprocess`: one mission, its recording and summary (the CLI adds
    the plots: `isapf.plots.make_plots`).

    `faults` (a lockstep FaultPlan) is applied as the world process would apply it;
    `crb_every`: the network CRB at every k-th step only (`--crb-every`).
    """
    from isapf.record import RecordWriter

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if len(scen.agents) > FULL_RECORD_MAX_AGENTS:
        return _run_unrecorded(
            scen,
            opts,
            seed=seed,
            z_is=z_is,
            out=out,
            swarm=swarm,
            faults=faults,
            crb_every=crb_every,
        )
    t0 = time.monotonic()
    res = engine.simulate(
        scen, opts, [seed], [z_is], record=True, faults=faults, crb_every=crb_every
    )[0]
    wall = time.monotonic() - t0
    bp, bv = beacons_used(scen, res, opts)
    rmse = metrics.mission_rmse(
        scen, opts, seed, res.truth, bp, bv, samples=rmse_samples, progress=progress
    )
    base = time.time_ns()
    with RecordWriter(
        out / "recording.mcap",
        meta=meta(scen, opts, seed=seed, z_is=z_is, engine="inprocess", swarm=swarm),
    ) as w:
        for topic, msg, t in inprocess_messages(scen, opts, res, swarm):
            w.write(topic, msg, base + t * STEP_NS)
        event_key = Keys(swarm).event
        for ev in res.events or []:
            w.write(event_key, ev, base + ev["step"] * STEP_NS + 1)
        for t in range(res.steps + 1):
            w.write_metrics(
                t, float(res.crb[t]), None if rmse is None else float(rmse[t]), base + t * STEP_NS
            )
    s = _summary(scen, opts, res, seed, z_is, wall, rmse, faults, crb_every, {"swarm": swarm})
    summary.write(out / "summary.json", s)
    return s


def _run_unrecorded(
    scen: Scenario,
    opts: Options,
    *,
    seed: int,
    z_is: float,
    out: Path,
    swarm: str,
    faults: Any,
    crb_every: int = 1,
) -> dict[str, Any]:
    """A large in-process run: the mission and its summary.json, no recording (no RMSE,
    which needs the recorded beacons; no plots, which read the recording)."""
    from tqdm import tqdm

    t0 = time.monotonic()
    bar = tqdm(total=scen.params.max_steps + 1, desc=scen.name, unit="step", leave=False)
    res = engine.simulate(
        scen,
        opts,
        [seed],
        [z_is],
        faults=faults,
        on_observe=lambda obs, st: bar.update(1),
        crb_every=crb_every,
    )[0]
    bar.close()
    wall = time.monotonic() - t0
    (out / "recording.mcap").unlink(missing_ok=True)
    extra = {
        "swarm": swarm,
        "recording": f"none: more than {FULL_RECORD_MAX_AGENTS} agents in process",
    }
    s = _summary(scen, opts, res, seed, z_is, wall, None, faults, crb_every, extra)
    summary.write(out / "summary.json", s)
    return s


def _summary(
    scen: Scenario,
    opts: Options,
    res: engine.MissionResult,
    seed: int,
    z_is: float,
    wall: float,
    rmse: np.ndarray | None,
    faults: Any,
    crb_every: int,
    extra: dict[str, Any],
) -> dict[str, Any]:
    """An in-process run's summary.json (recorded or not)."""
    return summary.build(
        scen=scen,
        opts=opts,
        engine="inprocess",
        mode="lockstep",
        seed=seed,
        z_is=z_is,
        steps=res.steps,
        completed=res.completed,
        wall_s=wall,
        agents=agents_summary(scen, res),
        truth=res.truth,
        crb=res.crb,
        rmse=rmse,
        nodes=[{"role": "inprocess", "id": "engine", "pid": os.getpid()}],
        faults=faults.applied(res.steps) if faults is not None else [],
        events=_count_events(res.events),
        extra={**extra, "crb_every": crb_every, **summary.pcrb_fields(res.pcrb)},
    )


def _count_events(events: list[dict[str, Any]] | None) -> dict[str, int]:
    out: dict[str, int] = {}
    for e in events or []:
        out[e["kind"]] = out.get(e["kind"], 0) + 1
    return out
