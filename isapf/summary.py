"""summary.json: the run's outcome, in the same form for both engines (README.md, "Outputs")."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from isapf import __version__
from isapf.digest import truth_digest as _digest
from isapf.params import Options
from isapf.provenance import provenance
from isapf.scenario import Scenario


def _finite(x: Any) -> Any:
    """JSON has no NaN/inf: map them to None, recursively."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    if isinstance(x, np.generic):
        return _finite(x.item())
    return x


def build(
    *,
    scen: Scenario,
    opts: Options,
    engine: str,
    mode: str,
    seed: int,
    z_is: float,
    steps: int,
    completed: bool,
    wall_s: float,
    agents: dict[str, dict[str, Any]],
    truth: np.ndarray | None,
    crb: np.ndarray,
    rmse: np.ndarray | None,
    nodes: list[dict[str, Any]],
    faults: list[dict[str, Any]] | None = None,
    events: dict[str, int] | None = None,
    extra: dict[str, Any] | None = None,
    truth_digest: str | None = None,
) -> dict[str, Any]:
    """The summary dict: the contract's fields first, then what else a user wants to see.
    `truth_digest`: the digest of a truth not given (None: a run too long to carry it)."""
    if truth_digest is None:
        assert truth is not None, "a truth or its digest"
        truth_digest = _digest(truth)
    crb = np.asarray(crb, dtype=np.float64)
    s: dict[str, Any] = {
        "scenario": scen.name,
        "engine": engine,
        "mode": mode,
        "positions": opts.positions,
        "zis": float(z_is),
        "seed": int(seed),
        "gradient": opts.gradient,
        "objective": opts.objective,
        "estimator": opts.estimator,
        "completed": bool(completed),
        "steps": int(steps),
        "wall_s": float(wall_s),
        "agents": agents,
        **_reach_and_restarts(agents),
        "crb_mean": float(np.mean(crb)) if crb.size else None,
        "crb_min": float(np.min(crb)) if crb.size else None,
        "rmse_mean": float(np.mean(rmse)) if rmse is not None and len(rmse) else None,
        "truth_digest": truth_digest,
        "nodes": nodes,
        "faults": faults or [],
        "events": dict(events or {}),
        "options": opts.to_dict(),
        "params": scen.params.to_dict(),
        "reconstruction": scen.reconstruction,
        "version": __version__,
        "provenance": provenance(wall_s),
    }
    if extra:
        s.update(extra)
    return _finite(s)


def pcrb_fields(pcrb: Any) -> dict[str, Any]:
    """The posterior CRB's summary (both engines): its mean, minimum and last value over the
    steps (RMS m, beside the one-step crb_mean and crb_min); {} where it was not computed."""
    if pcrb is None or not len(pcrb):
        return {}
    a = np.asarray(pcrb, dtype=np.float64)
    return {"pcrb_mean": float(a.mean()), "pcrb_min": float(a.min()), "pcrb_final": float(a[-1])}


def _reach_and_restarts(agents: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """reach_error_max: the largest true distance to a waypoint at the step it was declared
    reached, over the agents (None: none was); filter_restarts: the tracking filter's
    restarts over the agents (None where the engine does not report them)."""
    reach = [float(x) for a in agents.values() for x in a.get("reach_error") or []]
    fr = [a["filter_restarts"] for a in agents.values() if a.get("filter_restarts") is not None]
    return {
        "reach_error_max": max(reach) if reach else None,
        "filter_restarts": int(sum(fr)) if fr else None,
    }


def write(path: Path, summary: dict[str, Any]) -> None:
    """Write atomically (a reader never sees half a summary)."""
    path = Path(path)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    os.replace(tmp, path)


def read(path: Path) -> dict[str, Any]:
    p = Path(path)
    if p.is_dir():
        p = p / "summary.json"
    return json.loads(p.read_text())
