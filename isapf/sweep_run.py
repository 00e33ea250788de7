"""Running a sweep: the grid's missions through the worker pool, the runs file, sweep.json.

`run_sweep` runs `runs` missions for every cell of the grid (`isapf.grid.cells`) through the
batched engine (`isapf.engine.simulate`), over the studies' pool (`isapf.pool`: in process,
local worker processes or a Dask cluster), and writes:

- ``DIR/runs.jsonl``: one JSON object per finished mission, appended and flushed as soon as
  it reaches this process (`isapf.runsfile`), so that a killed sweep loses nothing and
  `resume` continues it; each row carries its cell's full key and its `isapf run` command;
- ``DIR/sweep_meta.json``: the sweep's identity (scenario, seed, fixed options), checked on
  resume; rows of cells already in runs.jsonl are reused by any grid that holds them;
- ``DIR/sweep.json``: one aggregated row per cell (`isapf.stats`);
- the plots of `isapf.sweep_plots`.

Seeds (common random numbers): run i (0-based) of every cell uses seed ``seed + i``. Every
mission is reproducible alone, and its row says how: ``isapf run ... --engine inprocess``
gives the same truth digest (the engine's result does not depend on batch composition).
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from isapf import engine, pool, stats
from isapf import scenario as scenario_mod
from isapf.grid import (
    Cell,
    SweepError,
    canonical,
    cell_fault_file,
    cell_scenario,
    cells,
    clean,
    command,
    fault_plans,
    plan_key,
)
from isapf.params import POSITIONS, Options
from isapf.runsfile import RunsWriter, read_runs, row_key, write_json
from isapf.scenario import Scenario

RUNS_FILE = "runs.jsonl"
META_FILE = "sweep_meta.json"
SWEEP_FILE = "sweep.json"
META_VERSION = 2
#: The layout of sweep.json (its `schema` field). 2: `crb_mean` is the float of old and
#: `crb_mean_stats` its interval (it overwrote `crb_mean` before); `steps_km_median` is a number
#: or null with `steps_km_median_reached`, no longer the string "not reached".
SWEEP_SCHEMA = 2

#: Memory the engine's per-batch buffers may take (truth and CRB of every step), bytes.
_BATCH_BUDGET = 256 * 1024 * 1024
_MAX_BATCH = 2000


def scenario_digest(scen: Scenario) -> str:
    """sha256 of the scenario's canonical JSON form (geometry and parameters)."""
    blob = json.dumps(scen.to_dict(), sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()


def parse_positions(text: str | Sequence[str], flag: str = "--positions") -> list[str]:
    """Positions modes from ``true,estimated`` (or a list); errors name the flag."""
    items = [s.strip() for s in text.split(",")] if isinstance(text, str) else list(text)
    if not items or any(not s for s in items):
        raise SweepError(f"{flag}: expected a comma-separated list of {', '.join(POSITIONS)}")
    for s in items:
        if s not in POSITIONS:
            raise SweepError(f"{flag}: unknown mode {s!r} (expected {', '.join(POSITIONS)})")
    if len(set(items)) != len(items):
        raise SweepError(f"{flag}: duplicate mode in {text!r}")
    return items


def batch_cap(scen: Scenario) -> int:
    """How many missions one engine call takes: bounded by the per-step buffers' memory."""
    na = len(scen.agents)
    nb = len(scen.anchors)
    T = scen.params.max_steps + 1
    per = T * (na * 2 + 1) * 8 + 64 * 8 * na * (na + nb) * max(na, 4)
    return int(max(1, min(_MAX_BATCH, _BATCH_BUDGET // per)))


# -- the missions of a batch (runs in a worker) ---------------------------------------------------

#: One mission of a batch: (cell index, z_is, run index, seed).
Task = tuple[int, float, int, int]


def result_row(res: engine.MissionResult, max_steps: int, wall_s: float) -> dict[str, Any]:
    """What a worker sends back for one finished mission."""
    return {
        "seed": int(res.seed),
        "steps": int(res.steps),
        "completed": bool(res.completed),
        "capped": bool(not res.completed and res.steps >= max_steps),
        "path_length": float(np.sum(res.path_length)),
        "crb_mean": float(np.mean(res.crb)),
        "crb_min": float(np.min(res.crb)),
        "final_error": float(np.sqrt(np.mean(np.square(res.final_error)))),
        **_beyond(res),
        "truth_digest": res.truth_digest,
        "wall_s": round(float(wall_s), 6),
    }


def _beyond(res: engine.MissionResult) -> dict[str, Any]:
    """est_rms: the estimate's RMS true error over the mission; reach_error and
    reach_error_max: the median and the largest true distance to a waypoint at the step it
    was declared reached (None if none was); filter_restarts: the tracking filter's restarts
    over the mission's agents (0 without the filter); pcrb_mean: the posterior CRB's mean."""
    out: dict[str, Any] = {}
    if res.est_rms is not None:
        out["est_rms"] = float(np.sqrt(np.mean(np.square(res.est_rms))))
    if res.reach_error is not None:
        r = res.reach_error[np.isfinite(res.reach_error)]
        out["reach_error"] = float(np.median(r)) if r.size else None
        out["reach_error_max"] = float(np.max(r)) if r.size else None
    if res.filter_restarts is not None:
        out["filter_restarts"] = int(np.sum(res.filter_restarts))
    if res.pcrb is not None:
        out["pcrb_mean"] = float(np.mean(res.pcrb))
    return out


def run_batch(payload: tuple[Any, ...], emit: Callable[[Any], None]) -> None:
    """A pool task: run one batch of missions of one engine configuration, emitting
    (cell index, run index, result row) as each mission finishes."""
    scen, opts_d, plan, tasks = payload
    opts = Options.from_dict(opts_d)
    t0 = time.perf_counter()
    ms = scen.params.max_steps

    def done(res: engine.MissionResult, chunk: Sequence[Task]) -> None:
        c, _, run, _ = chunk[res.index]
        emit((c, run, result_row(res, ms, time.perf_counter() - t0)))

    def one(t: Task, res: engine.MissionResult) -> None:
        done(res, [t])

    if plan is None:
        engine.simulate(
            scen,
            opts,
            [t[3] for t in tasks],
            [t[1] for t in tasks],
            on_done=lambda r: done(r, tasks),
        )
        return
    from isapf.faults import FaultPlan

    for t in tasks:  # a fault plan's keyed draws: one mission per engine call
        fp = FaultPlan(scen, copy.deepcopy(plan))
        engine.simulate(scen, opts, [t[3]], [t[1]], faults=fp, on_done=functools.partial(one, t))


def _payloads(
    todo: Sequence[Task], grid: Sequence[Cell], scens: dict[int, Scenario], plans: dict, cap: int,
    jobs: int,
) -> list[tuple[Any, ...]]:  # fmt: skip
    """Batches of missions that share an engine configuration (options, scenario, faults),
    each of at most `cap`, cut so that every worker has work."""
    groups: dict[str, list[Task]] = {}
    for t in todo:
        c = grid[t[0]]
        k = canonical({**c.key, "zis": None})
        groups.setdefault(k, []).append(t)
    out = []
    for ts in groups.values():
        c = grid[ts[0][0]]
        size = max(1, min(cap, math.ceil(len(ts) / max(1, jobs))))
        plan = plans[plan_key(c)]
        if plan is not None:
            size = max(1, min(size, 8))
        for lo in range(0, len(ts), size):
            out.append((scens[ts[0][0]], c.options.to_dict(), plan, ts[lo : lo + size]))
    return out


# -- the sweep ------------------------------------------------------------------------------------


def _identity(scen: Scenario, seed: int, fixed: dict[str, Any]) -> dict[str, Any]:
    return {
        "scenario": scen.name,
        "scenario_digest": scenario_digest(scen),
        "seed": int(seed),
        "options": fixed,
    }


def _check_identity(meta: dict[str, Any], ident: dict[str, Any], path: Path) -> None:
    if meta.get("version") != META_VERSION:
        raise SweepError(
            f"{path}: holds a sweep of an older layout (version {meta.get('version')!r}); "
            "use another --out"
        )
    diffs = []
    for k in ("scenario", "scenario_digest", "seed"):
        if meta.get(k) != ident[k]:
            diffs.append(f"{k}: directory has {meta.get(k)!r}, asked {ident[k]!r}")
    old, new = meta.get("options", {}), ident["options"]
    for k in sorted(set(old) & set(new)):  # an option on either grid is a cell's, not fixed
        if old[k] != new[k]:
            diffs.append(f"options.{k}: directory has {old[k]!r}, asked {new[k]!r}")
    if diffs:
        raise SweepError(
            f"{path}: cannot resume: this directory holds a different sweep ("
            + "; ".join(diffs)
            + "); use another --out, or put the option on the grid"
        )


def run_sweep(
    scenario_name_or_path: str | Scenario,
    zis_values: Sequence[float],
    runs: int,
    positions_list: Sequence[str],
    *,
    seed: int = 0,
    jobs: int = 1,
    out_dir: str | Path,
    resume: bool = False,
    options: Options = Options(),  # noqa: B008 - frozen dataclass
    progress: bool = True,
    batch: int | None = None,
    plots: bool = True,
    grid: dict[str, list[Any]] | None = None,
    faults: str | None = None,
    executor: str = "local",
    scheduler: str | None = None,
) -> dict[str, Any]:
    """Run `runs` missions per cell of zis x positions x `grid` and write the sweep directory.

    `grid`: more axes (`isapf.grid.parse_axis`); `options` gives every option no axis
    varies. Run i of every cell uses seed ``seed + i``. `jobs`, `executor` and `scheduler`
    choose the pool (`isapf.pool`). `resume` continues a sweep in `out_dir` (same scenario,
    seed and fixed options, else SweepError; any grid, rows of shared cells are reused);
    without it `out_dir` must not hold a sweep yet. `batch` caps missions per engine call
    (default: memory bound). Returns the content of sweep.json.
    """
    if isinstance(scenario_name_or_path, Scenario):
        scen, scen_arg = scenario_name_or_path, scenario_name_or_path.name
    else:
        scen_arg = str(scenario_name_or_path)
        scen = scenario_mod.load(scen_arg)
    axes: dict[str, list[Any]] = dict(grid or {})
    axes["positions"] = parse_positions(list(positions_list))
    axes["zis"] = [clean(float(z)) for z in zis_values]
    if not axes["zis"]:
        raise SweepError("--zis: no values")
    if len(set(axes["zis"])) != len(axes["zis"]):
        raise SweepError("--zis: duplicate values")
    if any(z < 0 or not math.isfinite(z) for z in axes["zis"]):
        raise SweepError("--zis: values must be finite and >= 0")
    if isinstance(runs, bool) or int(runs) != runs or runs < 1:
        raise SweepError(f"--runs: expected a whole number >= 1, got {runs!r}")
    runs = int(runs)
    if isinstance(seed, bool) or int(seed) != seed or seed < 0 or seed + runs >= 2**63:
        raise SweepError(f"--seed: expected a whole number >= 0, got {seed!r}")
    seed = int(seed)
    if isinstance(jobs, bool) or int(jobs) != jobs or jobs < 1:
        raise SweepError(f"--jobs: expected a whole number >= 1, got {jobs!r}")
    if batch is not None and int(batch) < 1:
        raise SweepError(f"--batch: expected >= 1, got {batch!r}")
    if executor not in pool.EXECUTORS:
        raise SweepError(f"--executor {executor!r}: expected one of {', '.join(pool.EXECUTORS)}")
    the_cells = cells(axes, options, scen.params, faults)
    plans = fault_plans(scen, the_cells)

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta_path, runs_path = out / META_FILE, out / RUNS_FILE
    fixed = {k: v for k, v in options.to_dict().items() if k not in axes}
    ident = _identity(scen, seed, fixed)
    if meta_path.exists():
        if not resume:
            raise SweepError(
                f"{out}: already holds a sweep ({META_FILE}); pass --resume to continue it "
                "or choose another --out"
            )
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, ValueError) as e:
            raise SweepError(f"{meta_path}: unreadable sweep identity: {e}") from None
        _check_identity(meta, ident, meta_path)
    elif runs_path.exists() and runs_path.stat().st_size > 0:
        raise SweepError(
            f"{out}: holds {RUNS_FILE} without {META_FILE}: cannot tell which sweep it is"
        )
    grid_meta = {k: v for k, v in axes.items()}
    write_json(meta_path, {"version": META_VERSION, **ident, "grid": grid_meta, "runs": runs})

    old_rows, valid_len = read_runs(runs_path) if resume else ([], 0)
    done: dict[tuple[str, int], dict[str, Any]] = {}
    for r in old_rows:
        if int(r.get("seed", -1)) != seed + int(r["run"]):
            raise SweepError(f"{runs_path}: row {row_key(r)} has seed {r.get('seed')}")
        done.setdefault(row_key(r), r)
    keys = [c.key_text for c in the_cells]
    scens, files, ffiles = {}, {}, {}
    for i, c in enumerate(the_cells):
        scens[i], files[i] = cell_scenario(scen, c, out)
        ffiles[i] = cell_fault_file(c, out)
    todo: list[Task] = [
        (i, c.zis, r, seed + r)
        for i, c in enumerate(the_cells)
        for r in range(runs)
        if (keys[i], r) not in done
    ]
    total = len(the_cells) * runs
    caps = {i: batch_cap(s) if batch is None else int(batch) for i, s in scens.items()}
    cap = min(caps.values())
    # pieces per engine configuration: one per local worker; on Dask four per worker (rows
    # come back as a task ends, and a lost worker's rerun is smaller), --jobs or 8 workers
    # assumed for a --scheduler's cluster
    dask = scheduler is not None or executor == "dask"
    pieces = 4 * (jobs if jobs > 1 or scheduler is None else 8) if dask else jobs
    payloads = _payloads(todo, the_cells, scens, plans, cap, pieces)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=total - len(todo), unit="mission", file=sys.stderr,
                   desc=f"sweep {scen.name}", dynamic_ncols=True)  # fmt: skip
    writer = RunsWriter(runs_path, valid_len)
    t0 = time.perf_counter()

    def on_item(_: int, item: tuple[int, int, dict[str, Any]]) -> None:
        i, run, res = item
        c = the_cells[i]
        row = {"zis": clean(c.zis), "positions": c.options.positions, "run": run, **res}
        row["cell"] = c.key
        row["command"] = command(c, res["seed"], scen_arg, scen, files[i], ffiles[i])
        if (keys[i], run) in done:
            return  # a rerun of a lost worker's batch that had reached us already
        writer.write(row)
        done[(keys[i], run)] = row
        if bar is not None:
            bar.update(1)

    try:
        if payloads:
            pool.run(run_batch, payloads, on_item, jobs=jobs, executor=executor,
                     scheduler=scheduler)  # fmt: skip
    finally:
        writer.close()
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0

    missing = [(k, r) for k in keys for r in range(runs) if (k, r) not in done]
    if missing:
        raise RuntimeError(f"sweep ended with {len(missing)} missions missing")
    summary = {
        "schema": SWEEP_SCHEMA,
        "scenario": scen.name,
        "seed": seed,
        "runs": runs,
        "options": fixed,
        "zis": axes["zis"],
        "positions": axes["positions"],
        "grid": {k: v for k, v in axes.items() if k not in ("zis", "positions")},
        "intervals": stats.METHODS,
        "executor": "dask" if scheduler or executor == "dask" else "local",
        "missions_run": len(todo),
        "wall_s": round(wall, 3),
        "rows": [
            aggregate_cell(
                c,
                [done[(keys[i], r)] for r in range(runs)],
                command(c, seed, scen_arg, scen, files[i], ffiles[i]),
                seed,
            )
            for i, c in enumerate(the_cells)
        ],
    }
    write_json(out / SWEEP_FILE, summary)
    if plots:
        from isapf.sweep_plots import plot

        plot(summary, out)
    return summary


def _beyond_cell(rs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Over the runs of `_beyond`'s per-mission figures (runs without them skipped): medians
    of est_rms and reach_error; reach_error_p95 and reach_error_max, the 95th percentile and
    the largest of the runs' reach_error_max (a median hides the one waypoint declared
    reached far from it); filter_restarts, their sum, and runs_restarted, the runs with any;
    pcrb_mean, the mean of the runs' posterior CRB means."""
    out: dict[str, Any] = {}
    for key in ("est_rms", "reach_error"):
        v = [r[key] for r in rs if r.get(key) is not None]
        out[f"{key}_median"] = float(np.median(v)) if v else None
    m = [r["reach_error_max"] for r in rs if r.get("reach_error_max") is not None]
    out["reach_error_p95"] = float(np.percentile(m, 95)) if m else None
    out["reach_error_max"] = float(np.max(m)) if m else None
    fr = [int(r["filter_restarts"]) for r in rs if r.get("filter_restarts") is not None]
    out["filter_restarts"] = sum(fr) if fr else None
    out["runs_restarted"] = sum(1 for x in fr if x > 0) if fr else None
    pc = [r["pcrb_mean"] for r in rs if r.get("pcrb_mean") is not None]
    out["pcrb_mean"] = float(np.mean(pc)) if pc else None
    return out


def aggregate_cell(
    cell: Cell, rows: Sequence[dict[str, Any]], cmd: str, seed: int
) -> dict[str, Any]:
    """One sweep.json row. `steps_mean`, `steps_std` (ddof=1), `crb_min_mean` are means over
    ALL runs, capped missions included (kept as before); `stats.cell_stats` adds the honest
    statistics (completion interval, completed-only durations, Kaplan-Meier median)."""
    rs = sorted(rows, key=lambda r: r["run"])
    steps = np.array([r["steps"] for r in rs], dtype=np.float64)
    n = len(rs)

    def mean(key: str) -> float | None:
        return float(np.mean([r[key] for r in rs])) if rs else None

    head = {
        **cell.axes,
        "zis": clean(cell.zis),
        "positions": cell.options.positions,
    }
    older = {
        "runs": n,
        "completed_frac": mean("completed"),
        "steps_mean": float(steps.mean()) if n else None,
        "steps_std": float(steps.std(ddof=1)) if n > 1 else 0.0,
        "path_length_mean": mean("path_length"),
        "crb_mean": mean("crb_mean"),
        "crb_min_mean": mean("crb_min"),
    }
    tail = {"cell": cell.key, "seeds": [seed, seed + n - 1], "command": cmd}
    return _merged(head, older, _beyond_cell(rs), stats.cell_stats(rs), tail)


def _merged(*parts: dict[str, Any]) -> dict[str, Any]:
    """The parts as one row; a key two parts give is a bug (one would overwrite the other, as
    the interval of crb_mean once overwrote its float), not a silent loss."""
    out: dict[str, Any] = {}
    for p in parts:
        twice = set(out) & set(p)
        if twice:
            raise AssertionError(f"sweep.json row: {sorted(twice)} given twice")
        out.update(p)
    return out
