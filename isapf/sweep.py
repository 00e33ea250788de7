"""Parameter sweeps over z_is and the positions mode (the paper's Fig. 4 study), in process.

`run_sweep` runs `runs` missions for every (z_is, positions) cell through the batched engine
(`isapf.engine.simulate`), optionally split over worker processes, and writes:

- ``DIR/runs.jsonl``: one JSON object per finished mission, appended and flushed as soon as
  the mission finishes (fsync'd every 0.25 s and at the end), so that a killed sweep loses
  nothing and `resume` continues it;
- ``DIR/sweep_meta.json``: the sweep's identity (scenario, seed, options), checked on resume;
- ``DIR/sweep.json``: one aggregated row per (z_is, positions);
- ``DIR/fig4_steps.png`` and ``DIR/crb_min.png``: the Fig. 4 plot and the minimum-CRB plot.

Seeds (common random numbers): run i (0-based) of every cell uses seed ``seed + i``, so the
cells of one run index share their noise streams and differ only by z_is and the positions
mode. Every mission is reproducible alone:
``engine.simulate(scen, replace(options, positions=p), [seed + i], [z])`` gives the same
truth digest as its row (the engine's result does not depend on batch composition).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from isapf import engine
from isapf import options as options_table
from isapf import scenario as scenario_mod
from isapf.params import POSITIONS, Options
from isapf.scenario import Scenario

RUNS_FILE = "runs.jsonl"
META_FILE = "sweep_meta.json"
SWEEP_FILE = "sweep.json"
FIG4_FILE = "fig4_steps.png"
CRB_FILE = "crb_min.png"
META_VERSION = 1

#: Colours of the paper's Fig. 4: true positions blue, estimated positions orange.
COLOURS = {"true": "tab:blue", "estimated": "tab:orange"}

#: Memory the engine's per-batch buffers may take (truth and CRB of every step), bytes.
_BATCH_BUDGET = 256 * 1024 * 1024
_MAX_BATCH = 2000
_MAX_ZIS = 10_000


class SweepError(ValueError):
    """A sweep that cannot run as asked (bad flag, or a directory holding another sweep)."""


# -- flag parsing -------------------------------------------------------------------------------


def _number(text: str, flag: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise SweepError(f"{flag}: {what} {text!r} is not a number") from None
    if not math.isfinite(v):
        raise SweepError(f"{flag}: {what} {text!r} must be finite")
    return v


def _clean(v: float) -> float:
    """Round away float noise (0.30000000000000004 -> 0.3) and negative zero."""
    return float(round(v, 9)) + 0.0


def parse_zis(text: str, flag: str = "--zis") -> list[float]:
    """z_is values from ``START:STOP:STEP`` (STOP included) and/or comma-separated numbers.

    ``0:0.9:0.1`` -> [0.0, 0.1, ..., 0.9]; ``0,0.3,0.6``; items may be mixed
    (``0:0.4:0.2,0.9``). Values are rounded to 9 decimals so that ranges give clean keys;
    they must be >= 0 and distinct. Errors name the flag.
    """
    if not isinstance(text, str) or not text.strip():
        raise SweepError(
            f"{flag}: expected START:STOP:STEP or comma-separated values, got {text!r}"
        )
    out: list[float] = []
    for item in text.split(","):
        item = item.strip()
        if not item:
            raise SweepError(f"{flag}: empty value in {text!r}")
        if ":" in item:
            parts = item.split(":")
            if len(parts) != 3:
                raise SweepError(f"{flag}: range {item!r} must be START:STOP:STEP")
            a, b, step = (
                _number(s.strip(), flag, w) for s, w in zip(parts, ("start", "stop", "step"))
            )
            if step <= 0:
                raise SweepError(f"{flag}: range {item!r}: step must be > 0")
            if b < a:
                raise SweepError(f"{flag}: range {item!r}: stop must be >= start")
            n = math.floor((b - a) / step + 1e-9) + 1
            if n > _MAX_ZIS:
                raise SweepError(f"{flag}: range {item!r} gives {n} values (at most {_MAX_ZIS})")
            out.extend(_clean(a + k * step) for k in range(n))
        else:
            out.append(_clean(_number(item, flag, "value")))
    for v in out:
        if v < 0:
            raise SweepError(f"{flag}: z_is must be >= 0, got {v:g}")
    seen: set[float] = set()
    for v in out:
        if v in seen:
            raise SweepError(f"{flag}: duplicate value {v:g} in {text!r}")
        seen.add(v)
    return out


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


# -- identity, rows and the runs file -------------------------------------------------------------


def _zkey(z: float) -> float:
    return _clean(float(z))


def scenario_digest(scen: Scenario) -> str:
    """sha256 of the scenario's canonical JSON form (geometry and parameters)."""
    blob = json.dumps(scen.to_dict(), sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()


def _identity(scen: Scenario, seed: int, options: Options) -> dict[str, Any]:
    opts = options.to_dict()
    opts.pop("positions", None)  # the sweep's own axis
    return {
        "scenario": scen.name,
        "scenario_digest": scenario_digest(scen),
        "seed": int(seed),
        "options": opts,
    }


def _check_identity(meta: dict[str, Any], ident: dict[str, Any], path: Path) -> None:
    diffs = []
    for k in ("scenario", "scenario_digest", "seed"):
        if meta.get(k) != ident[k]:
            diffs.append(f"{k}: directory has {meta.get(k)!r}, asked {ident[k]!r}")
    old, new = meta.get("options", {}), ident["options"]
    for k in sorted(set(old) | set(new)):
        if old.get(k) != new.get(k):
            diffs.append(f"options.{k}: directory has {old.get(k)!r}, asked {new.get(k)!r}")
    if diffs:
        raise SweepError(
            f"{path}: cannot resume: this directory holds a different sweep ("
            + "; ".join(diffs)
            + "); use another --out"
        )


def mission_row(
    res: engine.MissionResult, zis: float, positions: str, run: int, wall_s: float
) -> dict[str, Any]:
    """The runs.jsonl object of one finished mission."""
    return {
        "zis": _zkey(zis),
        "positions": positions,
        "run": int(run),
        "seed": int(res.seed),
        "steps": int(res.steps),
        "completed": bool(res.completed),
        "path_length": float(np.sum(res.path_length)),
        "crb_mean": float(np.mean(res.crb)),
        "crb_min": float(np.min(res.crb)),
        "truth_digest": res.truth_digest,
        "wall_s": round(float(wall_s), 6),
    }


def _row_key(row: dict[str, Any]) -> tuple[float, str, int]:
    return (_zkey(row["zis"]), str(row["positions"]), int(row["run"]))


def read_runs(path: Path) -> tuple[list[dict[str, Any]], int]:
    """Rows of a runs.jsonl and the byte length of its valid part.

    A truncated or unparsable *last* line (a sweep killed mid-write) is ignored, and the
    writer cuts it off before appending; a bad line anywhere else is an error.
    """
    if not path.exists():
        return [], 0
    segments = path.read_bytes().split(b"\n")
    complete, tail = segments[:-1], segments[-1]  # tail: bytes after the last newline
    last_nonblank = max((n for n, s in enumerate(complete) if s.strip()), default=-1)
    rows: list[dict[str, Any]] = []
    valid = 0
    for n, line in enumerate(complete):
        if line.strip():
            try:
                row = json.loads(line)
                if not isinstance(row, dict):
                    raise ValueError("not a JSON object")
                _row_key(row)
            except (ValueError, KeyError, TypeError) as e:
                if n == last_nonblank and not tail.strip():
                    break
                raise SweepError(f"{path}: line {n + 1} is not a run record ({e})") from None
            rows.append(row)
        valid += len(line) + 1
    return rows, valid


class _RunsWriter:
    """Appends rows to runs.jsonl: each row is written and flushed at once (a killed sweep
    loses nothing), and fsync'd at most every FSYNC_S seconds and at close (an OS crash
    loses at most that much). Missions finish in bursts; one fsync per row cost ~0.4-4 ms
    each here, seconds over a 2,000-mission study."""

    FSYNC_S = 0.25

    def __init__(self, path: Path, valid_len: int) -> None:
        self.path = path
        self.f = open(path, "ab")  # noqa: SIM115 - closed in close()
        if self.f.tell() > valid_len:
            self.f.truncate(valid_len)  # drop a truncated last line before appending
            self.f.seek(valid_len)
        self.synced = time.monotonic()
        self.dirty = False

    def write(self, row: dict[str, Any]) -> None:
        self.f.write((json.dumps(row, sort_keys=True) + "\n").encode())
        self.f.flush()
        self.dirty = True
        if time.monotonic() - self.synced >= self.FSYNC_S:
            self.sync()

    def sync(self) -> None:
        if self.dirty:
            os.fsync(self.f.fileno())
            self.dirty = False
        self.synced = time.monotonic()

    def close(self) -> None:
        try:
            self.sync()
        finally:
            self.f.close()


# -- aggregation and plots ------------------------------------------------------------------------


def aggregate(
    rows: Iterable[dict[str, Any]], zis: Sequence[float], positions: Sequence[str]
) -> list[dict[str, Any]]:
    """One row per (positions, z_is): means over runs; steps_std is the sample std (ddof=1)."""
    cells: dict[tuple[float, str], list[dict[str, Any]]] = {}
    for r in rows:
        cells.setdefault((_zkey(r["zis"]), r["positions"]), []).append(r)
    out = []
    for p in positions:
        for z in sorted(_zkey(v) for v in zis):
            rs = sorted(cells.get((z, p), []), key=lambda r: r["run"])
            steps = np.array([r["steps"] for r in rs], dtype=np.float64)
            n = len(rs)

            def mean(key: str, rs: list[dict[str, Any]] = rs) -> float | None:
                return float(np.mean([r[key] for r in rs])) if rs else None

            out.append(
                {
                    "zis": z,
                    "positions": p,
                    "runs": n,
                    "completed_frac": mean("completed"),
                    "steps_mean": float(steps.mean()) if n else None,
                    "steps_std": float(steps.std(ddof=1)) if n > 1 else 0.0,
                    "path_length_mean": mean("path_length"),
                    "crb_mean": mean("crb_mean"),
                    "crb_min_mean": mean("crb_min"),
                }
            )
    return out


def plot(summary: dict[str, Any], out_dir: Path) -> list[Path]:
    """Fig. 4 (mission steps vs z_is, std whiskers) and the minimum-CRB plot, as PNGs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = summary["rows"]
    modes = list(dict.fromkeys(r["positions"] for r in rows))
    zs = sorted({r["zis"] for r in rows})
    dz = (min(np.diff(zs)) if len(zs) > 1 else 0.1) * 0.08
    paths = []
    for fname, key, err, ylabel in (
        (FIG4_FILE, "steps_mean", "steps_std", "mission steps"),
        (CRB_FILE, "crb_min_mean", None, "min RMS CRB along the path (m)"),
    ):
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        any_inc = False
        for j, p in enumerate(modes):
            rs = [r for r in rows if r["positions"] == p and r[key] is not None]
            x = np.array([r["zis"] for r in rs]) + (j - (len(modes) - 1) / 2) * dz
            y = np.array([r[key] for r in rs])
            label = f"{p} positions"
            if err is not None:
                yerr = [r[err] for r in rs]
                ax.errorbar(x, y, yerr=yerr, fmt="o-", capsize=3, color=COLOURS.get(p), label=label)
            else:
                ax.plot(x, y, "o-", color=COLOURS.get(p), label=label)
            inc = np.array([(r["completed_frac"] or 0.0) < 1.0 for r in rs], dtype=bool)
            if inc.any():
                ax.plot(x[inc], y[inc], "kx", ms=8, label="_" if any_inc else "not all completed")
                any_inc = True
        ax.set_xlabel("information-seeking weight $z_{is}$")
        ax.set_ylabel(ylabel)
        runs = summary.get("runs")
        ax.set_title(f"{summary['scenario']}: {runs} runs per point")
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        path = out_dir / fname
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)
    return paths


def plot_sweep(out_dir: str | Path) -> list[Path]:
    """Redraw the plots of a finished sweep directory from its sweep.json."""
    out = Path(out_dir)
    try:
        summary = json.loads((out / SWEEP_FILE).read_text())
    except (OSError, ValueError) as e:
        raise SweepError(f"{out / SWEEP_FILE}: cannot read the sweep summary: {e}") from None
    return plot(summary, out)


# -- running missions ----------------------------------------------------------------------

#: A mission to run: (positions, z_is, run index, seed).
Task = tuple[str, float, int, int]


def batch_cap(scen: Scenario) -> int:
    """How many missions one engine call takes: bounded by the per-step buffers' memory."""
    na = len(scen.agents)
    nb = len(scen.anchors)
    T = scen.params.max_steps + 1
    per = T * (na * 2 + 1) * 8 + 64 * 8 * na * (na + nb) * max(na, 4)
    return int(max(1, min(_MAX_BATCH, _BATCH_BUDGET // per)))


def _run_tasks(
    scen: Scenario,
    options: Options,
    tasks: Sequence[Task],
    emit: Callable[[dict[str, Any]], None],
    batch: int,
) -> None:
    """Run tasks through engine.simulate, one positions mode per call, `batch` at a time."""
    modes = list(dict.fromkeys(t[0] for t in tasks))
    for p in modes:
        mine = [t for t in tasks if t[0] == p]
        opts = replace(options, positions=p)
        for lo in range(0, len(mine), batch):
            chunk = mine[lo : lo + batch]
            t0 = time.perf_counter()

            def on_done(res: engine.MissionResult, chunk: Sequence[Task] = chunk, t0=t0) -> None:
                pos, z, run, _ = chunk[res.index]
                emit(mission_row(res, z, pos, run, time.perf_counter() - t0))

            engine.simulate(
                scen, opts, [t[3] for t in chunk], [t[1] for t in chunk], on_done=on_done
            )


def _worker(
    wid: int,
    scen: Scenario,
    options: dict[str, Any],
    tasks: list[Task],
    batch: int,
    queue: Any,
    parent: int,
) -> None:
    """Worker process entry (spawn): run its share, send each row as it finishes.

    Exits by itself when the parent sweep dies (e.g. SIGKILL), instead of running on orphaned.
    """
    import threading

    def exit_with_parent() -> None:
        while True:
            time.sleep(0.5)
            if os.getppid() != parent:
                os._exit(3)

    threading.Thread(target=exit_with_parent, name="parent-watch", daemon=True).start()
    try:
        _run_tasks(
            scen, Options.from_dict(options), tasks, lambda r: queue.put(("row", wid, r)), batch
        )
        queue.put(("done", wid, None))
    except BaseException:
        queue.put(("error", wid, traceback.format_exc()))


def _run_parallel(
    scen: Scenario,
    options: Options,
    tasks: Sequence[Task],
    emit: Callable[[dict[str, Any]], None],
    jobs: int,
    batch: int,
) -> None:
    """Split tasks round-robin over `jobs` spawned workers (never fork: Zenoh may be loaded)."""
    import multiprocessing as mp
    import queue as queue_mod

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    shares = [list(tasks[w::jobs]) for w in range(jobs)]
    procs = {}  # worker id -> process
    for w, share in enumerate(shares):
        if not share:
            continue
        pr = ctx.Process(
            target=_worker,
            args=(
                w,
                scen,
                options.to_dict(),
                share,
                max(1, min(batch, len(share))),
                q,
                os.getpid(),
            ),
            name=f"isapf-sweep-{w}",
            daemon=True,
        )
        procs[w] = pr
    try:
        for pr in procs.values():
            pr.start()
        pending = set(procs)
        while pending:
            try:
                kind, wid, payload = q.get(timeout=1.0)
            except queue_mod.Empty:
                for wid, pr in procs.items():
                    if wid in pending and not pr.is_alive() and q.empty():
                        raise RuntimeError(
                            f"sweep worker {wid} died (exit code {pr.exitcode})"
                        ) from None
                continue
            if kind == "row":
                emit(payload)
            elif kind == "done":
                pending.discard(wid)
            else:
                raise RuntimeError(f"sweep worker {wid} failed:\n{payload}")
        for pr in procs.values():
            pr.join()
    finally:
        for pr in procs.values():
            if pr.is_alive():
                pr.terminate()
                pr.join(5)
        q.close()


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
) -> dict[str, Any]:
    """Run `runs` missions per (z_is, positions) cell and write the sweep directory.

    Run i of every cell uses seed ``seed + i`` (common random numbers across z_is and modes).
    `options.positions` is replaced by each mode of `positions_list`. With `jobs` > 1 the
    missions are split over spawned worker processes. `resume` continues a sweep killed in
    `out_dir` (same scenario, seed and options, else SweepError); without it `out_dir` must
    not hold a sweep yet. `batch` caps missions per engine call (default: memory bound).
    Returns the content of sweep.json.
    """
    scen = (
        scenario_name_or_path
        if isinstance(scenario_name_or_path, Scenario)
        else scenario_mod.load(str(scenario_name_or_path))
    )
    zis = [_zkey(z) for z in zis_values]
    if not zis:
        raise SweepError("--zis: no values")
    if len(set(zis)) != len(zis):
        raise SweepError("--zis: duplicate values")
    if any(z < 0 or not math.isfinite(z) for z in zis):
        raise SweepError("--zis: values must be finite and >= 0")
    positions = parse_positions(list(positions_list))
    if isinstance(runs, bool) or int(runs) != runs or runs < 1:
        raise SweepError(f"--runs: expected a whole number >= 1, got {runs!r}")
    runs = int(runs)
    if isinstance(seed, bool) or int(seed) != seed or seed < 0 or seed + runs >= 2**63:
        raise SweepError(f"--seed: expected a whole number >= 0, got {seed!r}")
    seed = int(seed)
    if isinstance(jobs, bool) or int(jobs) != jobs or jobs < 1:
        raise SweepError(f"--jobs: expected a whole number >= 1, got {jobs!r}")
    cap = batch_cap(scen) if batch is None else int(batch)
    if cap < 1:
        raise SweepError(f"batch: expected >= 1, got {batch!r}")

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta_path, runs_path = out / META_FILE, out / RUNS_FILE
    ident = _identity(scen, seed, options)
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
    meta = {
        "version": META_VERSION,
        **ident,
        "grid": {"zis": zis, "runs": runs, "positions": positions},
    }
    tmp = meta_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(meta, indent=2) + "\n")
    os.replace(tmp, meta_path)

    old_rows, valid_len = read_runs(runs_path) if resume else ([], 0)
    done: dict[tuple[float, str, int], dict[str, Any]] = {}
    for r in old_rows:
        if int(r.get("seed", -1)) != seed + int(r["run"]):
            raise SweepError(f"{runs_path}: row {_row_key(r)} has seed {r.get('seed')}")
        done.setdefault(_row_key(r), r)
    tasks: list[Task] = [
        (p, z, i, seed + i)
        for p in positions
        for z in zis
        for i in range(runs)
        if (z, p, i) not in done
    ]
    total = len(positions) * len(zis) * runs

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=total,
            initial=total - len(tasks),
            unit="mission",
            file=sys.stderr,
            desc=f"sweep {scen.name}",
            dynamic_ncols=True,
        )
    writer = _RunsWriter(runs_path, valid_len)
    t0 = time.perf_counter()

    def emit(row: dict[str, Any]) -> None:
        writer.write(row)
        done.setdefault(_row_key(row), row)
        if bar is not None:
            bar.update(1)

    try:
        if tasks:
            if jobs == 1:
                _run_tasks(scen, options, tasks, emit, cap)
            else:
                _run_parallel(scen, options, tasks, emit, min(jobs, len(tasks)), cap)
    finally:
        writer.close()
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0

    wanted = {(z, p, i) for p in positions for z in zis for i in range(runs)}
    missing = wanted - set(done)
    if missing:
        raise RuntimeError(f"sweep ended with {len(missing)} missions missing")
    summary = {
        "scenario": scen.name,
        "seed": seed,
        "runs": runs,
        "options": ident["options"],
        "zis": zis,
        "positions": positions,
        "missions_run": len(tasks),
        "wall_s": round(wall, 3),
        "rows": aggregate((done[k] for k in wanted), zis, positions),
    }
    tmp = (out / SWEEP_FILE).with_suffix(".tmp")
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    os.replace(tmp, out / SWEEP_FILE)
    if plots:
        plot(summary, out)
    return summary


# -- command line --------------------------------------------------------------------------


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``isapf sweep`` on an argparse subparsers object (sets ``func=cmd_sweep``)."""
    ap = subparsers.add_parser(
        "sweep",
        help="run the z_is x positions study (Fig. 4) in process",
        description="Run RUNS missions for every (z_is, positions) cell with the batched "
        "in-process engine; run i of every cell uses seed SEED+i. Writes runs.jsonl "
        "(appended as missions finish), sweep.json, fig4_steps.png and crb_min.png.",
    )
    _add_arguments(ap)
    ap.set_defaults(func=cmd_sweep)
    return ap


def _add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("scenario", metavar="SCENARIO", help="built-in name or .toml path")
    ap.add_argument("--zis", default="0:0.9:0.1", help="START:STOP:STEP and/or a,b,c")
    ap.add_argument("--runs", type=int, default=100, help="missions per cell (default 100)")
    ap.add_argument("--positions", default="true,estimated", help="true,estimated")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (0 = all cores)")
    ap.add_argument("--resume", action="store_true", help="continue the sweep in --out")
    ap.add_argument("--out", required=True, help="output directory")
    # the table's flags (isapf/options.py): `run` and `sweep` spell them alike; run i of
    # every cell uses seed SEED+i
    options_table.add_args(ap, "sweep")
    ap.add_argument("--batch", type=int, default=None, help="missions per engine call")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--no-plots", action="store_true", help="skip the PNGs")


def options_from_args(args: argparse.Namespace, scen: Scenario | None = None) -> Options:
    """The sweep's Options: each flag, else its ISAPF_* variable, else the scenario file's
    [params] key, else the default (positions is the sweep's own axis)."""
    options_table.resolve(args, "sweep", scen)
    return options_table.options_from(args, positions="estimated")


def main(args: argparse.Namespace) -> int:
    """``isapf sweep``: returns the exit code (2 for a bad flag or directory)."""
    try:
        zis = parse_zis(args.zis)
        for z in zis:  # the table's range of z_is (isapf/options.py)
            options_table.check(options_table.BY_NAME["z_is"], z, "--zis")
        positions = parse_positions(args.positions)
        jobs = args.jobs if args.jobs > 0 else (os.cpu_count() or 1)
        opts = options_from_args(args, scenario_mod.load(args.scenario))
        summary = run_sweep(
            args.scenario,
            zis,
            args.runs,
            positions,
            seed=args.seed,
            jobs=jobs,
            out_dir=args.out,
            resume=args.resume,
            options=opts,
            progress=not args.no_progress,
            batch=args.batch,
            plots=not args.no_plots,
        )
    except (SweepError, scenario_mod.ScenarioError, ValueError) as e:
        print(f"isapf sweep: error: {e}", file=sys.stderr)
        return 2
    print(
        f"{summary['missions_run']} missions in {summary['wall_s']:.1f} s -> "
        f"{Path(args.out) / SWEEP_FILE}"
    )
    return 0


cmd_sweep = main


if __name__ == "__main__":
    _ap = argparse.ArgumentParser(prog="python -m isapf.sweep")
    _add_arguments(_ap)
    sys.exit(main(_ap.parse_args()))
