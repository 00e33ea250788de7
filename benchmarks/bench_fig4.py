"""Benchmark: the whole Fig. 4 study through `isapf.sweep.run_sweep`, beside a baseline.

The study: z_is 0.0..0.9 by 0.1, 100 runs each, true and estimated positions (2,000 missions
of the non-collaborative scenario). It is timed with jobs=2 and jobs=1. The straightforward
baseline (`benchmarks/baseline.py`: one mission at a time, Python loops over agents and links,
scipy least_squares per estimate) is too slow to run on all 2,000 missions in a benchmark, so
it runs on a stratified subset of the *same* missions (`--subset` runs of every cell, default
2 -> 40 missions), and the engine is timed on that same subset too. Reported:

- the full study's wall time (measured);
- per-mission time of the baseline and of the engine on the subset, and their ratio (same
  missions, measured);
- the baseline's time for the full study, EXTRAPOLATED from its measured time per simulated
  step in each positions mode times the full study's step counts, and the resulting ratio.

Also checks that the baseline reproduces the engine's missions (true positions: trajectory
deviation and step counts; estimated positions: agreement of step statistics).
Writes benchmarks/results/fig4.json and prints a markdown table.

    .venv/bin/python benchmarks/bench_fig4.py [--subset 2] [--wait-quiet 0.3]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
for _p in (str(ROOT), str(HERE)):
    if _p not in sys.path:  # run from a checkout without installing it
        sys.path.insert(0, _p)

import baseline  # noqa: E402

from isapf import engine, scenario  # noqa: E402
from isapf.params import Options  # noqa: E402
from isapf.sweep import RUNS_FILE, parse_zis, run_sweep  # noqa: E402

MODES = ("true", "estimated")


def loadavg() -> list[float]:
    return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]


def machine() -> dict[str, Any]:
    """nproc, CPU model, versions and the checkout's commit (and whether it is dirty)."""
    model = "unknown"
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            model = line.split(":", 1)[1].strip()
            break

    def git(*args: str) -> str:
        try:
            return subprocess.run(
                ["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10
            ).stdout
        except (OSError, subprocess.SubprocessError):
            return ""

    import scipy

    dirty = git("status", "--porcelain", "--", "isapf", "agent", "world")
    return {
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "nproc": len(os.sched_getaffinity(0)),
        "cpu_model": model,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "commit": git("rev-parse", "--short", "HEAD").strip(),
        "dirty_engine_files": [ln[3:] for ln in dirty.splitlines() if ln.strip()],
    }


def wait_quiet(threshold: float, max_wait: float) -> float:
    """Wait (up to max_wait s) until the 1-min load average drops below threshold."""
    t0 = time.monotonic()
    while loadavg()[0] >= threshold and time.monotonic() - t0 < max_wait:
        time.sleep(5)
    return time.monotonic() - t0


def cpu_seconds() -> float:
    """CPU time of this process and its reaped children (the sweep's workers)."""
    s = resource.getrusage(resource.RUSAGE_SELF)
    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def timed(fn, *a, **kw) -> tuple[Any, float, float, list[float]]:
    """(result, wall s, cpu s, load average before)."""
    la = loadavg()
    c0, t0 = cpu_seconds(), time.perf_counter()
    out = fn(*a, **kw)
    return out, time.perf_counter() - t0, cpu_seconds() - c0, la


def run_full_study(scen_name, zis, runs, seed, jobs, tmp: Path) -> dict[str, Any]:
    out = tmp / f"jobs{jobs}"
    summary, wall, cpu, la = timed(
        run_sweep,
        scen_name,
        zis,
        runs,
        list(MODES),
        seed=seed,
        jobs=jobs,
        out_dir=out,
        progress=False,
        plots=False,
    )
    rows = [json.loads(x) for x in (out / RUNS_FILE).read_text().splitlines() if x.strip()]
    return {
        "jobs": jobs,
        "missions": len(rows),
        "wall_s": wall,
        "cpu_s": cpu,
        "loadavg_before": la,
        "rows": {(r["zis"], r["positions"], r["run"]): r for r in rows},
        "summary": summary,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="noncollaborative")
    ap.add_argument("--zis", default="0:0.9:0.1")
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--subset", type=int, default=2, help="baseline runs per (z_is, positions)")
    ap.add_argument("--jobs", default="2,1", help="job counts to time the full study with")
    ap.add_argument("--no-single", action="store_true", help="skip engine one-mission-per-call")
    ap.add_argument("--wait-quiet", type=float, default=0.0, help="wait for loadavg < this")
    ap.add_argument("--max-wait", type=float, default=600.0)
    ap.add_argument("--out", default=str(HERE / "results" / "fig4.json"))
    a = ap.parse_args(argv)

    zis = parse_zis(a.zis)
    scen = scenario.load(a.scenario)
    jobs_list = [int(j) for j in a.jobs.split(",")]
    info = machine()
    waited = wait_quiet(a.wait_quiet, a.max_wait) if a.wait_quiet > 0 else 0.0
    info["waited_for_quiet_s"] = round(waited, 1)
    info["loadavg_start"] = loadavg()
    print(f"machine: {info['nproc']} x {info['cpu_model']}, load {info['loadavg_start']}")

    # 1. the full study, timed
    full = {}
    with tempfile.TemporaryDirectory(prefix="bench_fig4_") as tmp:
        for j in jobs_list:
            full[j] = run_full_study(a.scenario, zis, a.runs, a.seed, j, Path(tmp))
            print(
                f"full study jobs={j}: {full[j]['wall_s']:.1f} s wall, {full[j]['cpu_s']:.1f} s CPU"
            )
    ref_rows = full[jobs_list[0]]["rows"]
    same_across_jobs = all(
        {k: r["truth_digest"] for k, r in full[j]["rows"].items()}
        == {k: r["truth_digest"] for k, r in ref_rows.items()}
        for j in jobs_list
    )
    n_full = len(ref_rows)
    full_steps = {
        m: sum(r["steps"] + 1 for r in ref_rows.values() if r["positions"] == m) for m in MODES
    }

    # 2. the stratified subset: `subset` runs of every cell, the same missions as the study's
    cells = [(m, z) for m in MODES for z in zis]
    subset = [(m, z, i) for m, z in cells for i in range(a.subset)]
    n_sub = len(subset)

    # 2a. engine on the subset, as the sweep runs it (one batch per positions mode)
    eng: dict[tuple, engine.MissionResult] = {}

    def engine_subset() -> None:
        for m in MODES:
            mine = [s for s in subset if s[0] == m]
            res = engine.simulate(
                scen,
                Options(positions=m),
                [a.seed + i for _, _, i in mine],
                [z for _, z, _ in mine],
            )
            for r in res:
                eng[mine[r.index]] = r

    _, eng_wall, eng_cpu, eng_la = timed(engine_subset)
    print(f"engine, subset of {n_sub} (batched): {eng_wall:.2f} s")

    # 2b. engine one mission per call (no batching), for reference
    single_wall = None
    if not a.no_single:

        def engine_single() -> None:
            for m, z, i in subset:
                engine.simulate(scen, Options(positions=m), [a.seed + i], [z])

        _, single_wall, _, _ = timed(engine_single)
        print(f"engine, subset one mission per call: {single_wall:.2f} s")

    # 2c. the baseline on the same missions
    base: dict[tuple, baseline.BaselineResult] = {}

    base_cpu_each: dict[tuple, float] = {}

    def baseline_subset() -> None:
        for m, z, i in subset:
            c0 = time.process_time()
            base[(m, z, i)] = baseline.simulate_mission(scen, Options(positions=m), a.seed + i, z)
            base_cpu_each[(m, z, i)] = time.process_time() - c0

    _, base_wall, base_cpu, base_la = timed(baseline_subset)
    print(f"baseline, subset of {n_sub}: {base_wall:.2f} s")

    # 3. agreement: the baseline against the engine on the same missions
    agree: dict[str, Any] = {}
    for m in MODES:
        ks = [s for s in subset if s[0] == m]
        dev = []
        for k in ks:
            e, b = eng[k], base[k]
            n = min(e.steps, b.steps) + 1
            dev.append(float(np.abs(e.truth[:n] - b.truth[:n]).max()))
        es = np.array([eng[k].steps for k in ks], float)
        bs = np.array([base[k].steps for k in ks], float)
        per_z = {
            f"{z:g}": {
                "engine_steps": [int(eng[(m, z, i)].steps) for i in range(a.subset)],
                "baseline_steps": [int(base[(m, z, i)].steps) for i in range(a.subset)],
            }
            for z in zis
        }
        agree[m] = {
            "missions": len(ks),
            "steps_equal": int((es == bs).sum()),
            "max_truth_deviation_m": max(dev),
            "median_truth_deviation_m": float(np.median(dev)),
            "engine_steps_mean": float(es.mean()),
            "baseline_steps_mean": float(bs.mean()),
            "engine_steps_std": float(es.std(ddof=1)),
            "baseline_steps_std": float(bs.std(ddof=1)),
            "completed_equal": int(sum(eng[k].completed == base[k].completed for k in ks)),
            "per_zis": per_z,
        }
    # the engine's subset missions are the study's missions (batch composition is irrelevant)
    subset_is_study = all(
        eng[(m, z, i)].truth_digest == ref_rows[(z, m, i)]["truth_digest"] for m, z, i in subset
    )

    # 4. per-mission times, ratios, extrapolation
    base_steps = {m: sum(base[s].steps + 1 for s in subset if s[0] == m) for m in MODES}
    base_time = {m: sum(base[s].wall_s for s in subset if s[0] == m) for m in MODES}
    per_step = {m: base_time[m] / base_steps[m] for m in MODES}
    base_full_steps = sum(per_step[m] * full_steps[m] for m in MODES)
    cpu_per_step = {
        m: sum(base_cpu_each[s] for s in subset if s[0] == m) / base_steps[m] for m in MODES
    }
    base_full_cpu = sum(cpu_per_step[m] * full_steps[m] for m in MODES)
    # a second estimate: mean baseline time per cell times the cell's runs
    base_full_cells = sum(
        np.mean([base[(m, z, i)].wall_s for i in range(a.subset)]) * a.runs for m, z in cells
    )
    res: dict[str, Any] = {
        "machine": info,
        "study": {
            "scenario": a.scenario,
            "zis": zis,
            "runs": a.runs,
            "positions": list(MODES),
            "seed": a.seed,
            "missions": n_full,
            "steps_total": full_steps,
        },
        "full_study": {
            str(j): {
                "wall_s": full[j]["wall_s"],
                "cpu_s": full[j]["cpu_s"],
                "per_mission_ms": 1e3 * full[j]["wall_s"] / n_full,
                "loadavg_before": full[j]["loadavg_before"],
            }
            for j in jobs_list
        },
        "same_rows_across_jobs": same_across_jobs,
        "subset": {
            "runs_per_cell": a.subset,
            "missions": n_sub,
            "engine_batched_s": eng_wall,
            "engine_batched_cpu_s": eng_cpu,
            "engine_single_call_s": single_wall,
            "baseline_s": base_wall,
            "baseline_cpu_s": base_cpu,
            "engine_per_mission_ms": 1e3 * eng_wall / n_sub,
            "baseline_per_mission_ms": 1e3 * base_wall / n_sub,
            "baseline_per_step_ms": {m: 1e3 * per_step[m] for m in MODES},
            "ratio_baseline_over_engine_batched": base_wall / eng_wall,
            "ratio_baseline_over_engine_single_call": (
                base_wall / single_wall if single_wall else None
            ),
            "loadavg_before": {"engine": eng_la, "baseline": base_la},
            "engine_missions_equal_study_rows": subset_is_study,
        },
        "extrapolated": {
            "note": "baseline NOT run on all missions: its measured time per step in each "
            "positions mode (subset) x the full study's step counts",
            "baseline_full_study_s": base_full_steps,
            "baseline_full_study_s_by_cell_means": float(base_full_cells),
            **{f"ratio_jobs{j}": base_full_steps / full[j]["wall_s"] for j in jobs_list},
            "baseline_full_study_cpu_s": base_full_cpu,
            "note_cpu": "CPU seconds, less sensitive to other load: baseline CPU extrapolated "
            "as above / the engine's CPU for the whole study (all processes)",
            **{f"ratio_cpu_jobs{j}": base_full_cpu / full[j]["cpu_s"] for j in jobs_list},
        },
        "agreement": agree,
        "loadavg_end": loadavg(),
    }
    goal_wall = min(full[j]["wall_s"] for j in jobs_list)
    best_ratio = max(res["extrapolated"][f"ratio_jobs{j}"] for j in jobs_list)
    res["goal"] = {
        "under_60_s": goal_wall < 60.0,
        "at_least_30x": best_ratio >= 30.0,
        "best_wall_s": goal_wall,
        "best_ratio_extrapolated": best_ratio,
    }
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2) + "\n")
    print()
    print(markdown(res))
    print(f"\nwrote {out}")
    return 0


def markdown(res: dict[str, Any]) -> str:
    """The results as a markdown table (what BENCHMARKS.md shows)."""
    f, s, x = res["full_study"], res["subset"], res["extrapolated"]
    n = res["study"]["missions"]
    lines = ["| measure | value |", "|---|---|"]
    for j, v in f.items():
        lines.append(
            f"| full study ({n} missions), jobs={j}: wall (CPU) | "
            f"**{v['wall_s']:.1f} s** ({v['cpu_s']:.1f} s CPU), "
            f"{v['per_mission_ms']:.1f} ms/mission |"
        )
    lines += [
        f"| subset ({s['missions']} missions): engine, batched | {s['engine_batched_s']:.2f} s, "
        f"{s['engine_per_mission_ms']:.1f} ms/mission |",
    ]
    if s["engine_single_call_s"]:
        lines.append(
            f"| subset: engine, one mission per call | {s['engine_single_call_s']:.2f} s, "
            f"{1e3 * s['engine_single_call_s'] / s['missions']:.1f} ms/mission |"
        )
    ps = s["baseline_per_step_ms"]
    lines += [
        f"| subset: baseline | {s['baseline_s']:.2f} s, {s['baseline_per_mission_ms']:.1f} "
        f"ms/mission ({ps['true']:.3f} / {ps['estimated']:.3f} ms per step, true / estimated) |",
        f"| ratio baseline / engine, same {s['missions']} missions (batched engine) | "
        f"**{s['ratio_baseline_over_engine_batched']:.1f}x** |",
    ]
    if s["ratio_baseline_over_engine_single_call"]:
        lines.append(
            f"| ratio baseline / engine, same missions, engine one mission per call | "
            f"{s['ratio_baseline_over_engine_single_call']:.2f}x |"
        )
    lines.append(
        f"| baseline, full study, **extrapolated** (per-step time x study steps) | "
        f"{x['baseline_full_study_s']:.0f} s (by cell means: "
        f"{x['baseline_full_study_s_by_cell_means']:.0f} s) |"
    )
    for j in f:
        lines.append(
            f"| ratio baseline / engine, full study, jobs={j} (**extrapolated**) | "
            f"**{x[f'ratio_jobs{j}']:.0f}x** |"
        )
    for j in f:
        lines.append(
            f"| ratio of CPU time, baseline (extrapolated, {x['baseline_full_study_cpu_s']:.0f} s) "
            f"/ engine, full study, jobs={j} | {x[f'ratio_cpu_jobs{j}']:.0f}x |"
        )
    for m, g in res["agreement"].items():
        lines.append(
            f"| agreement, {m} positions ({g['missions']} missions) | steps equal "
            f"{g['steps_equal']}/{g['missions']}; max truth deviation "
            f"{g['max_truth_deviation_m']:.1e} m "
            f"(median {g['median_truth_deviation_m']:.1e}); steps mean±std engine "
            f"{g['engine_steps_mean']:.0f}±{g['engine_steps_std']:.0f}, baseline "
            f"{g['baseline_steps_mean']:.0f}±{g['baseline_steps_std']:.0f} |"
        )
    m = res["machine"]
    lines.append(
        f"| machine | {m['nproc']} x {m['cpu_model']}; load avg at start {m['loadavg_start']}, "
        f"end {res['loadavg_end']}; {m['date']}; commit {m['commit']}"
        + (
            f" (+ uncommitted: {', '.join(m['dirty_engine_files'])})"
            if m["dirty_engine_files"]
            else ""
        )
        + " |"
    )
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
