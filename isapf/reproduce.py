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

from isapf import engine, fisher, plots, pool, scenario
from isapf.params import GRADIENTS, PRIOR_INFO, Options
from isapf.scenario import Scenario

NC, CO = "noncollaborative", "collaborative"
#: z_is of the path figures (Fig. 3a-d) and of the errata-6 study.
NC_ZIS = (0.0, 0.3, 0.6, 0.9)
#: z_is of Fig. 4 (the paper's range, 0.0 .. 0.9).
FIG4_ZIS = tuple(round(0.1 * i, 1) for i in range(10))
#: z_is of Fig. 5 (the paper names 0.4, 0.7 and 0.8) and Fig. 6 (0 and 0.4).
CO_CRB_ZIS = (0.0, 0.4, 0.7, 0.8)
CO_PATH_ZIS = (0.0, 0.4)
#: Weights of the gradient-mode path comparison (one agent: z_is 0.6; two agents: 0.4).
GRAD_ZIS = {NC: 0.6, CO: 0.4}
#: The errata-6 variants: label -> Options fields (estimated and true positions).
E6_VARIANTS: dict[str, dict[str, Any]] = {
    "paper (conic, plain z_is)": {},
    "combined, d*=1 m": {"attraction": "combined"},
    "fade_is, d*=1 m": {"fade_is": True},
    "combined + fade_is, d*=1 m": {"attraction": "combined", "fade_is": True},
    "fade_is, d*=3 m": {"fade_is": True, "d_star": 3.0},
}
#: Radius (m) around the current waypoint in which steps count as "oscillating near it".
NEAR_WP = 2.0
#: Random geometries per case for the gradient-angle statistics.
ANGLE_SAMPLES = 2000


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


# -- batched studies over worker processes ----------------------------------------------------


def _e6_metrics(scen: Scenario, res: engine.MissionResult) -> dict[str, Any]:
    """Outcome of one mission and how long it stayed near its waypoints (the oscillations)."""
    assert res.record is not None
    wps, n_wp = scen.waypoints_padded()
    wp = np.minimum(res.record["wp"], wps.shape[1] - 1)  # (T, Na) current waypoint index
    goal = np.take_along_axis(wps[None], wp[..., None, None].astype(int), axis=2)[..., 0, :]
    near = np.linalg.norm(res.truth - goal, axis=-1) < NEAR_WP
    near &= ~res.record["done"]
    step_len = np.linalg.norm(np.diff(res.truth, axis=0), axis=-1)
    return {
        "steps": int(res.steps),
        "completed": bool(res.completed),
        "waypoints_reached": int(res.waypoints_reached.sum()),
        "waypoints": int(n_wp.sum()),
        "path_length": float(res.path_length.sum()),
        "near_steps": int(near.sum()),
        "near_path": float((step_len * near[:-1]).sum()),
        "crb_min": float(res.crb.min()),
    }


def _e6_task(name: str, variant: str, positions: str, zis: list[float], seeds: list[int]):
    scen = scenario.load(name)
    opts = Options(positions=positions, **E6_VARIANTS[variant])
    res = engine.simulate(scen, opts, seeds, zis, record=True)
    return variant, positions, [(r.z_is, _e6_metrics(scen, r)) for r in res]


def errata6_study(runs: int, jobs: int, seed: int = 0, **where: Any) -> list[dict[str, Any]]:
    """Every E6_VARIANTS x {estimated, true} x NC_ZIS cell of the non-collaborative scenario,
    `runs` missions each (seeds seed..seed+runs-1): completion, steps, steps and path walked
    within NEAR_WP of the current waypoint."""
    seeds = list(range(seed, seed + runs))
    tasks = []
    for v in E6_VARIANTS:
        for p in ("estimated", "true"):
            n = runs if p == "estimated" else 1  # true positions: sigma_tr = 1e-3, one run
            zs = [z for z in NC_ZIS for _ in range(n)]
            tasks.append((NC, v, p, zs, [s for _ in NC_ZIS for s in seeds[:n]]))
    rows = []
    for variant, positions, ms in pool.map(_e6_task, tasks, jobs=jobs, **where):
        for z in NC_ZIS:
            m = [x for zz, x in ms if zz == z]

            def mean(k: str, m: list[dict[str, Any]] = m) -> float:
                return float(np.mean([x[k] for x in m]))

            rows.append(
                {
                    "variant": variant,
                    "options": E6_VARIANTS[variant],
                    "positions": positions,
                    "zis": z,
                    "runs": len(m),
                    "completed_frac": mean("completed"),
                    "steps_mean": mean("steps"),
                    "steps_std": float(np.std([x["steps"] for x in m], ddof=1))
                    if len(m) > 1
                    else 0.0,
                    "path_length_mean": mean("path_length"),
                    "near_steps_mean": mean("near_steps"),
                    "near_path_mean": mean("near_path"),
                    "waypoints_reached_mean": mean("waypoints_reached"),
                    "crb_min_mean": mean("crb_min"),
                }
            )
    order = {v: i for i, v in enumerate(E6_VARIANTS)}
    rows.sort(key=lambda r: (r["positions"] != "estimated", order[r["variant"]], r["zis"]))
    return rows


# -- ERRATA 5: paper vs exact gradient -------------------------------------------------------------


def _angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    c = (a * b).sum(-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _batched_gradients(
    A: np.ndarray, B: np.ndarray, sens: float, gamma: float, objective: str = "network"
) -> dict[str, np.ndarray]:
    """Gradients (n, Na, 2) of the CRB for each mode, for geometries A (n, Na, 2), B (n, Nb, 2)."""
    aa, gg = fisher.link_masks(A, B, sens)
    F = fisher.regularised(fisher.assemble(fisher.fim_blocks(A, B, aa, gg, gamma)), PRIOR_INFO)
    Finv = fisher.inv_spd(F)
    return {m: fisher.gradient(A, B, aa, gg, Finv, gamma, m, objective) for m in GRADIENTS}


def random_geometries(
    gen: np.random.Generator, n: int, na: int, size: float = 40.0, min_sep: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """n geometries: na agents and 3-5 anchors uniform in a size x size square, >= min_sep
    apart (errata 5's setting: every link in range). Anchor counts vary by geometry; absent
    anchors are placed 1e6 m away (out of any range)."""
    As: list[np.ndarray] = []
    Bs: list[np.ndarray] = []
    while len(As) < n:
        nb = int(gen.integers(3, 6))
        A = gen.uniform(0, size, (na, 2))
        B = gen.uniform(0, size, (nb, 2))
        P = np.concatenate([A, B])
        d = np.linalg.norm(P[:, None] - P[None], axis=-1) + np.eye(len(P)) * 1e9
        if d.min() < min_sep:
            continue
        As.append(A)
        Bs.append(np.concatenate([B, np.full((5 - nb, 2), 1e6)]))
    return np.stack(As), np.stack(Bs)


def _stats(ang: np.ndarray) -> dict[str, float]:
    ang = ang[np.isfinite(ang)]
    return {
        "n": int(ang.size),
        "median_deg": round(float(np.median(ang)), 2),
        "p90_deg": round(float(np.percentile(ang, 90)), 2),
        "uphill_frac": round(float(np.mean(ang > 90.0)), 4),
    }


def gradient_angle_study(
    seed: int = 0, n: int = ANGLE_SAMPLES, mission: engine.MissionResult | None = None
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Angles between the paper's (with and without the Eq. 16 typo) and the exact gradient:
    random geometries with 1 and 2 (linked) agents, and (if given) the steps of a
    collaborative mission where the two agents are linked."""
    from isapf.params import Params

    p = Params()
    gen = np.random.default_rng(seed)
    out: dict[str, Any] = {}
    raw: dict[str, np.ndarray] = {}
    sens = 1e3  # every link among the points in range (errata 5's setting)
    for na in (1, 2):
        A, B = random_geometries(gen, n, na)
        g = _batched_gradients(A, B, sens, p.gamma)
        for m in ("paper", "paper-printed"):
            key = f"{na}_agent{'s' if na > 1 else ''}/{m}"
            ang = _angles(g[m], g["exact"]).ravel()
            out[key] = _stats(ang)
            raw[key] = ang
    if mission is not None:
        scen = scenario.load(CO)
        T = mission.truth  # (T, 2, 2)
        Bm = np.broadcast_to(scen.anchor_positions(), (len(T), *scen.anchor_positions().shape))
        g = _batched_gradients(T, Bm, p.sens_range, p.gamma)
        _, gg = fisher.link_masks(T, Bm, p.sens_range)
        linked = gg[:, 0, 1]
        for m in ("paper", "paper-printed"):
            key = f"collaborative_mission_linked/{m}"
            ang = _angles(g[m][linked], g["exact"][linked]).ravel()
            out[key] = {**_stats(ang), "linked_steps": int(linked.sum()), "steps": len(T)}
            raw[key] = ang
    return out, raw


def _plot_angles(raw: dict[str, np.ndarray], stats: dict[str, Any], path: Path) -> Path:
    from matplotlib.figure import Figure

    keys = [k for k in raw if raw[k].size]
    ncols = 2
    nrows = -(-len(keys) // ncols)
    fig = Figure(figsize=(5.0 * ncols, 3.2 * nrows + 0.5), dpi=100, layout="constrained")
    grid = fig.subplots(nrows, ncols, squeeze=False)
    axes = grid.ravel()
    for ax in axes[len(keys) :]:
        ax.set_visible(False)
    bins = np.linspace(0, 180, 37)
    for ax, k in zip(axes, keys, strict=False):
        a = raw[k]
        ax.hist(a, bins=bins, color="tab:blue" if "printed" not in k else "tab:red", alpha=0.8)
        ax.axvline(90, color="k", ls=":", lw=1)
        s = stats[k]
        ax.set_title(
            f"{k.replace('/', ': ')}\nmedian {s['median_deg']:.1f} deg, "
            f"{100 * s['uphill_frac']:.1f} % uphill (n={s['n']})",
            fontsize=9,
        )
        ax.set_xlabel("angle to the exact gradient [deg]")
        ax.set_yscale("log")
        ax.set_xlim(0, 180)
        ax.set_ylabel("count")
    fig.suptitle(
        "ERRATA 5: the paper's construction (Eqs. 16-19) vs the exact CRB gradient\n"
        "random geometries (40 m square, 3-5 anchors, all links in range), and the\n"
        "collaborative mission's linked steps (z_is = 0.4, true positions); blue: paper, "
        "red: as printed (Eq. 16 typo)",
        fontsize=10,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


# -- ERRATA 6 figure -------------------------------------------------------------------------------


def _plot_e6(rows: list[dict[str, Any]], path: Path) -> Path:
    from matplotlib.figure import Figure

    est = [r for r in rows if r["positions"] == "estimated"]
    fig = Figure(figsize=(15, 4.4), dpi=100, layout="constrained")
    axes = fig.subplots(1, 3)
    panels = (
        ("completed_frac", "missions completed (fraction)"),
        ("steps_mean", "mission steps (mean)"),
        ("near_steps_mean", f"steps within {NEAR_WP:g} m of the current waypoint"),
    )
    for ax, (key, label) in zip(axes, panels, strict=True):
        for i, v in enumerate(E6_VARIANTS):
            rs = sorted((r for r in est if r["variant"] == v), key=lambda r: r["zis"])
            x = np.array([r["zis"] for r in rs]) + (i - 2) * 0.012
            y = [r[key] for r in rs]
            if key == "steps_mean":
                ax.errorbar(x, y, yerr=[r["steps_std"] for r in rs], fmt="o-", capsize=2,
                            label=v, color=f"C{i}")  # fmt: skip
            else:
                ax.plot(x, y, "o-", label=v, color=f"C{i}")
        ax.set_xlabel("$z_{is}$")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="lower left")
    runs = est[0]["runs"] if est else 0
    fig.suptitle(
        f"ERRATA 6 remedies, non-collaborative scenario, estimated positions "
        f"({runs} runs per point; max_steps caps the missions that do not complete)",
        fontsize=10,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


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
    ap.add_argument("--jobs", type=int, default=0, help="worker processes (0 = all cores)")
    ap.add_argument(
        "--executor",
        choices=pool.EXECUTORS,
        default="local",
        help="the studies' pool: local worker processes or a Dask LocalCluster of --jobs",
    )
    ap.add_argument("--scheduler", metavar="tcp://HOST:8786", help="a Dask cluster's scheduler")
    ap.add_argument("--seed", type=int, default=0, help="seed of the first run (default 0)")
    ap.add_argument("--work", help="run and sweep directories (default OUT/work)")
    ap.add_argument("--quiet", action="store_true", help="no progress output")
    ap.set_defaults(func=cmd_reproduce)
    return ap


def cmd_reproduce(args: argparse.Namespace) -> int:
    try:
        reproduce(
            args.out,
            runs=args.runs,
            jobs=args.jobs or None,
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


__all__ = ["add_parser", "cmd_reproduce", "errata6_study", "gradient_angle_study", "reproduce"]
