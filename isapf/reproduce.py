"""`isapf reproduce`: the paper's figures (Figs. 2-6) and the errata studies, in one command.

Everything runs in process (`isapf.engine`, `isapf.rundir.run_inprocess`, `isapf.sweep`) on the
built-in scenarios, which are RECONSTRUCTIONS of the paper's layouts (ERRATA 7: the paper
prints no coordinates). Writes into OUT:

- ``fig2_force_fields.png``: attractive, repulsive and information-seeking force fields;
- ``fig3a_paths_true.png``, ``fig3b_paths_estimated.png``: non-collaborative paths, several z_is;
- ``fig3c_crb_true.png`` (CRB along the mission), ``fig3d_rmse_estimated.png`` (RMSE, 100
  Monte-Carlo estimates per step);
- ``fig4_steps.png``, ``fig4_crb_min.png``: mission steps and minimum CRB vs z_is (sweep of
  RUNS missions per z_is, true and estimated positions); ``collab_steps.png``,
  ``collab_crb_min.png``: the same for the collaborative scenario (RUNS // 5 missions);
- ``fig5_collab_crb.png``: collaborative CRB vs step, several z_is;
- ``fig6_collab_paths.png``: collaborative paths, z_is 0 and 0.4, true and estimated;
- ``gradient_angles.png``, ``gradient_paths_noncollaborative.png``,
  ``gradient_paths_collaborative.png``: exact vs paper vs paper-printed gradient (ERRATA 5);
- ``errata6_remedies.png``: conic vs combined attraction, fade_is (ERRATA 6);
- ``numbers.json``: every number the figures show (REPRODUCTION.md quotes them);

and keeps its run and sweep directories under WORK (default OUT/work): a second call resumes
the sweep instead of running it again. ``reproduce(out_dir, runs=100, jobs=None)`` is the API;
``add_parser`` / ``cmd_reproduce`` wire ``isapf reproduce --out DIR [--runs N] [--jobs J]``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from isapf import engine, plots, pool, scenario
from isapf.errata_studies import (
    ANGLE_SAMPLES,
    CO,
    E6_VARIANTS,
    NC,
    NC_ZIS,
    NEAR_WP,
    _plot_angles,
    _plot_e6,
    errata6_study,
    gradient_angle_study,
    random_geometries,
)
from isapf.params import GRADIENTS, Options
from isapf.scenario import Scenario

#: z_is of Fig. 4 (the paper's range, 0.0 .. 0.9).
FIG4_ZIS = tuple(round(0.1 * i, 1) for i in range(10))
#: z_is of Fig. 5 (the paper names 0.4, 0.7 and 0.8) and Fig. 6 (0 and 0.4).
CO_CRB_ZIS = (0.0, 0.4, 0.7, 0.8)
CO_PATH_ZIS = (0.0, 0.4)
#: Weights of the gradient-mode path comparison (one agent: z_is 0.6; two agents: 0.4).
GRAD_ZIS = {NC: 0.6, CO: 0.4}


class _Clock:
    def __init__(self, progress: bool) -> None:
        self.t0 = time.perf_counter()
        self.progress = progress

    def say(self, msg: str) -> None:
        if self.progress:
            print(f"[{time.perf_counter() - self.t0:6.1f} s] {msg}", flush=True)


def _ztag(z: float) -> str:
    return f"z{z:.1f}"


# -- runs ---------------------------------------------------------------------------------------


def _run(
    work: Path,
    scen: Scenario,
    opts: Options,
    z: float,
    seed: int,
    rmse: bool,
) -> tuple[Path, dict[str, Any]]:
    """One in-process run directory (recording + summary), reused if it holds this run."""
    from isapf.rundir import run_inprocess
    from isapf.sweep_run import scenario_digest

    d = work / "runs" / f"{scen.name}-{opts.positions}-{opts.gradient}-{_ztag(z)}-s{seed}"
    ident = {
        "scenario_digest": scenario_digest(scen),
        "options": opts.to_dict(),
        "zis": z,
        "seed": seed,
        "rmse": rmse,
    }
    marker = d / "reproduce.json"
    if marker.exists() and (d / "summary.json").exists() and (d / "recording.mcap").exists():
        try:
            if json.loads(marker.read_text()) == ident:
                return d, json.loads((d / "summary.json").read_text())
        except ValueError:
            pass
    s = run_inprocess(scen, opts, seed=seed, z_is=z, out=d, rmse_samples=100 if rmse else 0)
    marker.write_text(json.dumps(ident) + "\n")
    return d, s


def _rmse_min(d: Path, window: int = 25) -> float | None:
    """The minimum of the RMSE along a run, smoothed over `window` steps (Fig. 3d's minima)."""
    from isapf.record import read_run

    r = read_run(d).rmse
    if r is None or not np.isfinite(r).any() or len(r) < window:
        return None
    m = np.convolve(np.nan_to_num(r, nan=np.nanmean(r)), np.ones(window) / window, "valid")
    return round(float(m.min()), 4)


def _run_row(s: dict[str, Any]) -> dict[str, Any]:
    return {
        "zis": s["zis"],
        "positions": s["positions"],
        "gradient": s["gradient"],
        "steps": s["steps"],
        "completed": s["completed"],
        "path_length": round(sum(a["path_length"] for a in s["agents"].values()), 3),
        "crb_mean": round(s["crb_mean"], 4),
        "crb_min": round(s["crb_min"], 4),
        "rmse_mean": None if s.get("rmse_mean") is None else round(s["rmse_mean"], 4),
        "agents": {
            k: {"steps": v["steps"], "completed": v["completed"]} for k, v in s["agents"].items()
        },
    }


# -- Fig. 4 ----------------------------------------------------------------------------------------


def _sweep(
    work: Path, name: str, runs: int, jobs: int, seed: int, progress: bool, **where: Any
) -> tuple[Path, dict[str, Any]]:
    """The Fig. 4 study of a scenario in WORK/sweep-NAME-rRUNS (resumed if already there)."""
    from isapf.sweep_run import SweepError, run_sweep

    out = work / f"sweep-{name}-r{runs}"
    grid = (list(FIG4_ZIS), runs, ["true", "estimated"])
    kw: dict[str, Any] = dict(seed=seed, jobs=jobs, out_dir=out, progress=progress, **where)
    try:
        return out, run_sweep(name, *grid, resume=True, **kw)
    except SweepError:
        # another sweep (an older layout or seed) in our own work directory: start afresh
        shutil.rmtree(out)
        return out, run_sweep(name, *grid, **kw)


# -- the whole set ---------------------------------------------------------------------------------


def reproduce(
    out_dir: str | Path,
    runs: int = 100,
    jobs: int | None = None,
    executor: str = "local",
    scheduler: str | None = None,
    *,
    seed: int = 0,
    work_dir: str | Path | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Write the figure set into out_dir (see the module docstring); return numbers.json's
    content. `runs`: missions per z_is for Fig. 4 (runs // 5, at least 5, for the
    collaborative sweep and the errata-6 study); `jobs`: worker processes (default: all
    cores)."""
    if isinstance(runs, bool) or int(runs) != runs or runs < 1:
        raise ValueError(f"runs: expected a whole number >= 1, got {runs!r}")
    runs = int(runs)
    jobs = int(jobs) if jobs else (os.cpu_count() or 1)
    if jobs < 1:
        raise ValueError(f"jobs: expected >= 1, got {jobs!r}")
    # the studies' one pool (isapf/pool.py): local processes or a Dask cluster
    where: dict[str, Any] = {"executor": "dask" if scheduler else executor, "scheduler": scheduler}
    out = Path(out_dir)
    work = Path(work_dir) if work_dir is not None else out / "work"
    out.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    clock = _Clock(progress)
    nc, co = scenario.load(NC), scenario.load(CO)
    numbers: dict[str, Any] = {
        "made_by": made_by(),  # the code that made these figures
        "scenarios": {NC: nc.to_dict(), CO: co.to_dict()},
        "reconstruction": True,
        "seed": seed,
        "runs": runs,
    }
    made: list[Path] = []

    clock.say("Fig. 2: force fields")
    made.append(plots.force_fields(nc, out / "fig2_force_fields.png", z_is=0.5, grid=26))

    clock.say(f"Fig. 3: non-collaborative runs, z_is {', '.join(f'{z:g}' for z in NC_ZIS)}")
    fig3: dict[str, list[Path]] = {}
    numbers["fig3"] = []
    for positions in ("true", "estimated"):
        opts = Options(positions=positions)
        dirs = []
        for z in NC_ZIS:
            d, s = _run(work, nc, opts, z, seed, rmse=positions == "estimated")
            dirs.append(d)
            numbers["fig3"].append({**_run_row(s), "rmse_min_smoothed25": _rmse_min(d)})
        fig3[positions] = dirs
    made.append(plots.plot_compare(fig3["true"], out / "fig3a_paths_true.png", "paths"))
    made.append(plots.plot_compare(fig3["estimated"], out / "fig3b_paths_estimated.png", "paths"))
    made.append(plots.plot_compare(fig3["true"], out / "fig3c_crb_true.png", "crb"))
    made.append(plots.plot_compare(fig3["estimated"], out / "fig3d_rmse_estimated.png", "rmse"))

    clock.say(f"Fig. 4: sweep, {len(FIG4_ZIS)} z_is x 2 modes x {runs} runs, {jobs} jobs")
    sweep_dir, sw = _sweep(work, NC, runs, jobs, seed, progress, **where)
    for src, dst in (("fig4_steps.png", "fig4_steps.png"), ("crb_min.png", "fig4_crb_min.png")):
        shutil.copyfile(sweep_dir / src, out / dst)
        made.append(out / dst)
    numbers["fig4"] = {"runs": runs, "rows": sw["rows"], "wall_s": sw["wall_s"]}

    co_runs = max(5, runs // 5)
    clock.say(f"collaborative sweep, {len(FIG4_ZIS)} z_is x 2 modes x {co_runs} runs")
    sweep_dir, sw = _sweep(work, CO, co_runs, jobs, seed, progress, **where)
    for src, dst in (("fig4_steps.png", "collab_steps.png"), ("crb_min.png", "collab_crb_min.png")):
        shutil.copyfile(sweep_dir / src, out / dst)
        made.append(out / dst)
    numbers["collab_sweep"] = {"runs": co_runs, "rows": sw["rows"], "wall_s": sw["wall_s"]}

    clock.say("Figs. 5-6: collaborative runs")
    numbers["fig5"], numbers["fig6"] = [], []
    d5 = []
    for z in CO_CRB_ZIS:
        d, s = _run(work, co, Options(positions="true"), z, seed, rmse=False)
        d5.append(d)
        numbers["fig5"].append(_run_row(s))
    made.append(plots.plot_compare(d5, out / "fig5_collab_crb.png", "crb"))
    d6 = []
    for positions in ("true", "estimated"):
        for z in CO_PATH_ZIS:
            d, s = _run(work, co, Options(positions=positions), z, seed, rmse=False)
            d6.append(d)
            numbers["fig6"].append(_run_row(s))
    made.append(
        plots.plot_paths_grid(
            d6,
            out / "fig6_collab_paths.png",
            ncols=2,
            suptitle=f"{CO}: paths, z_is 0 (left) and 0.4 (right); top true, bottom estimated",
        )
    )

    clock.say("ERRATA 5: exact vs paper vs paper-printed gradients")
    numbers["gradient_paths"] = {}
    mission = None
    for scen in (nc, co):
        z = GRAD_ZIS[scen.name]
        dirs, rows = [], []
        for g in GRADIENTS:
            d, s = _run(work, scen, Options(positions="true", gradient=g), z, seed, rmse=False)
            dirs.append(d)
            rows.append(_run_row(s))
        numbers["gradient_paths"][scen.name] = rows
        made.append(plots.plot_compare(dirs, out / f"gradient_paths_{scen.name}.png", "paths"))
        if scen.name == CO:
            mission = engine.simulate(scen, Options(positions="true"), [seed], [z])[0]
    stats, raw = gradient_angle_study(seed, ANGLE_SAMPLES, mission)
    numbers["gradient_angles"] = stats
    made.append(_plot_angles(raw, stats, out / "gradient_angles.png"))

    e6_runs = max(5, runs // 5)
    clock.say(f"ERRATA 6: attraction and fade_is variants, {e6_runs} runs per point")
    rows6 = errata6_study(e6_runs, jobs, seed, **where)
    numbers["errata6"] = {"runs": e6_runs, "near_waypoint_m": NEAR_WP, "rows": rows6}
    made.append(_plot_e6(rows6, out / "errata6_remedies.png"))

    numbers["figures"] = [p.name for p in made]
    numbers["wall_s"] = round(time.perf_counter() - clock.t0, 1)
    (out / "numbers.json").write_text(json.dumps(numbers, indent=1, default=float) + "\n")
    clock.say(f"done: {len(made)} figures and numbers.json in {out}")
    if progress:
        print(summary_text(numbers), flush=True)
    return numbers


def made_by() -> dict[str, Any]:
    """The code that makes the figures: isapf's version, and the git commit of its checkout
    (with `dirty` when it had uncommitted changes; None outside a git checkout)."""
    import subprocess

    from isapf import __version__

    root = Path(__file__).resolve().parents[1]
    out: dict[str, Any] = {"version": __version__, "commit": None, "dirty": None}
    try:
        git = ["git", "-C", str(root)]
        head = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True)
        if head.returncode == 0:
            out["commit"] = head.stdout.strip()
            st = subprocess.run([*git, "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True)  # fmt: skip
            out["dirty"] = bool(st.stdout.strip()) if st.returncode == 0 else None
    except OSError:  # no git on this machine
        pass
    return out


def summary_text(numbers: dict[str, Any]) -> str:
    """The headline numbers, as printed at the end of a run."""
    lines = ["Fig. 4 (non-collaborative sweep): z_is, positions, completed, steps, min CRB"]
    for r in numbers["fig4"]["rows"]:
        lines.append(
            f"  {r['zis']:.1f} {r['positions']:9} {r['completed_frac']:.2f} "
            f"{r['steps_mean']:7.1f} +- {r['steps_std']:6.1f}  {r['crb_min_mean']:.4f}"
        )
    lines.append("ERRATA 5 (angle to the exact gradient): median deg, uphill %")
    for k, s in numbers["gradient_angles"].items():
        lines.append(f"  {k:42} {s['median_deg']:6.2f} {100 * s['uphill_frac']:5.1f}")
    return "\n".join(lines)


# -- command line ------------------------------------------------------------------------------


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``isapf reproduce`` on an argparse subparsers object (func=cmd_reproduce)."""
    ap = subparsers.add_parser(
        "reproduce",
        help="write the paper's figures (Figs. 2-6) and the errata studies",
        description="Run the paper's simulation study in process on the built-in (reconstructed) "
        "scenarios and write its figures, the exact-vs-paper gradient comparison (ERRATA 5), the "
        "errata-6 remedies and numbers.json into OUT.",
    )
    ap.add_argument("--out", required=True, help="output directory for the figures")
    ap.add_argument("--runs", type=int, default=100, help="missions per z_is for Fig. 4 (100)")
    from isapf.cmdline import add_jobs_arg

    add_jobs_arg(ap)
    ap.add_argument(
        "--executor",
        choices=pool.EXECUTORS,
        default="local",
        help="the studies' pool: local worker processes or a Dask LocalCluster of --jobs",
    )
    ap.add_argument("--scheduler", metavar="tcp://HOST:8786", help="a Dask cluster's scheduler")
    ap.add_argument("--seed", type=int, default=0, help="seed of the first run (default 0)")
    ap.add_argument("--work", help="run and sweep directories (default OUT/work)")
    ap.add_argument("--quiet", "--no-progress", action="store_true", help="no progress output")
    ap.set_defaults(func=cmd_reproduce)
    return ap


def cmd_reproduce(args: argparse.Namespace) -> int:
    from isapf.cmdline import jobs_of

    try:
        reproduce(
            args.out,
            runs=args.runs,
            jobs=jobs_of(args.jobs),
            executor=args.executor,
            scheduler=args.scheduler,
            seed=args.seed,
            work_dir=args.work,
            progress=not args.quiet,
        )
    except ValueError as e:
        print(f"isapf reproduce: error: {e}", file=sys.stderr)
        return 2
    except pool.PoolError as e:
        print(f"isapf reproduce: {e}", file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    _ap = argparse.ArgumentParser(prog="python -m isapf.reproduce")
    _sub = _ap.add_subparsers(dest="command", required=True)
    add_parser(_sub)
    _args = _ap.parse_args(["reproduce", *sys.argv[1:]])
    sys.exit(cmd_reproduce(_args))


#: errata6_study, gradient_angle_study, random_geometries, E6_VARIANTS: isapf/errata_studies.py
__all__ = [
    "E6_VARIANTS",
    "add_parser",
    "cmd_reproduce",
    "errata6_study",
    "gradient_angle_study",
    "random_geometries",
    "reproduce",
]
