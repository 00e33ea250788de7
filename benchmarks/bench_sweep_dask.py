"""Benchmark: the Fig. 4 study through a Dask LocalCluster (2 workers) beside `--jobs 2`.

Both are whole `isapf sweep` commands (process start, pool or cluster start-up included),
timed alternately in the SAME run (A, B, A, B, ...) so that the machine's load hits both
alike; the result is the ratio dask / local of the median wall times, and a check that the
two give the same rows (truth digests). Writes benchmarks/results/sweep_dask.json.

    .venv/bin/python benchmarks/bench_sweep_dask.py [--runs 10] [--reps 2]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def sweep(out: Path, runs: int, dask: bool) -> float:
    argv = [sys.executable, "-m", "isapf.cli", "sweep", "noncollaborative", "--runs", str(runs),
            "--jobs", "2", "--no-progress", "--no-plots", "--out", str(out)]  # fmt: skip
    if dask:
        argv += ["--executor", "dask"]
    t0 = time.perf_counter()
    subprocess.run(argv, check=True, cwd=ROOT, capture_output=True)
    return time.perf_counter() - t0


def digests(out: Path) -> dict[str, str]:
    rows = [json.loads(x) for x in (out / "runs.jsonl").read_text().splitlines()]
    return {json.dumps([r["cell"], r["run"]], sort_keys=True): r["truth_digest"] for r in rows}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=10, help="missions per cell (Fig. 4: 100)")
    ap.add_argument("--reps", type=int, default=2)
    a = ap.parse_args()
    times: dict[str, list[float]] = {"local": [], "dask": []}
    with tempfile.TemporaryDirectory() as tmp:
        same = True
        for k in range(a.reps):
            for mode in ("local", "dask"):
                out = Path(tmp) / f"{mode}{k}"
                times[mode].append(sweep(out, a.runs, mode == "dask"))
            same &= digests(Path(tmp) / f"local{k}") == digests(Path(tmp) / f"dask{k}")
    med = {m: statistics.median(v) for m, v in times.items()}
    res = {
        "missions": 20 * a.runs,
        "times_s": times,
        "median_s": med,
        "ratio_dask_over_local": med["dask"] / med["local"],
        "same_digests": same,
    }
    (ROOT / "benchmarks" / "results").mkdir(exist_ok=True)
    (ROOT / "benchmarks" / "results" / "sweep_dask.json").write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
