"""The Monte-Carlo RMSE after a large mission (`isapf.metrics.mc_rmse`): all-pairs arrays
(what `isapf run` did for every mission before, K or not) against a bounded network's link
lists (its agents' K nearest), in one run, each in a child process of its own so that its
peak memory is its own.

Usage: python benchmarks/bench_rmse.py [--scenario field-100] [--steps 10] [--samples 100]
Writes benchmarks/results/rmse.json. The per-step cost is what matters: a mission's RMSE is
steps x that (200 steps of field-100: 200 x the figure).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def child(name: str, steps: int, samples: int, k: int | None) -> None:
    """One measurement: CPU s per step and peak RSS, printed as JSON."""
    import numpy as np

    from isapf import engine, metrics, scenario
    from isapf.params import Options
    from isapf.rundir import beacons_used

    scen = scenario.load(name).with_params(max_steps=steps - 1)
    opts = Options(**dict(scen.options))
    res = engine.simulate(scen, opts, [1], [0.3], record=True)[0]
    bp, bv = beacons_used(scen, res)
    run_opts = opts if k is None else Options(**{**dict(scen.options), "neighbours": k})
    t0 = time.process_time()
    r = metrics.mc_rmse(scen, run_opts, 1, res.truth, bp, bv, samples=samples)
    cpu = time.process_time() - t0
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out = {"cpu_s_per_step": cpu / len(r), "peak_rss_mb": peak_mb, "rmse_mean": float(np.mean(r))}
    print(json.dumps(out))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", default="field-100")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--samples", type=int, default=100)
    ap.add_argument("--child", choices=["dense", "links"], help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        child(a.scenario, a.steps, a.samples, 0 if a.child == "dense" else None)
        return 0
    rows = {}
    for how in ("dense", "links"):
        cmd = [sys.executable, __file__, "--child", how, "--scenario", a.scenario]
        cmd += ["--steps", str(a.steps), "--samples", str(a.samples)]
        rows[how] = json.loads(subprocess.check_output(cmd, text=True).strip().splitlines()[-1])
    d, lk = rows["dense"], rows["links"]
    print(f"{a.scenario}, {a.samples} samples, {a.steps} steps")
    print("| path | CPU per step | peak RSS | RMSE mean |")
    print("|---|---|---|---|")
    for how, r in rows.items():
        print(f"| {how} | {r['cpu_s_per_step']:.3f} s | {r['peak_rss_mb']:.0f} MB | "
              f"{r['rmse_mean']:.3f} m |")  # fmt: skip
    ratio = lk["cpu_s_per_step"] / d["cpu_s_per_step"]
    print(f"links / dense: {ratio:.3f}x CPU, {lk['peak_rss_mb'] / d['peak_rss_mb']:.3f}x memory")
    out = HERE / "results" / "rmse.json"
    out.write_text(json.dumps({"scenario": a.scenario, "samples": a.samples, **rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
