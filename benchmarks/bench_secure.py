"""What securing the swarm costs (issue 10): lockstep steps/s of the collaborative scenario
over processes, unsecured, `--secure` (user/password + the default-deny ACL) and
`--secure --tls` (also mutual TLS), interleaved in one run so that every ratio is against
a baseline measured under the same load. The world's loop rate (`steps_per_s` of
summary.json) of each run; medians; every run's digest must be the same.

    .venv/bin/python benchmarks/bench_secure.py [--runs 3] [--steps 1500]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {"plain": [], "secure": ["--secure"], "secure+tls": ["--secure", "--tls"]}


def one(variant: str, steps: int, seed: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "run"
        argv = [sys.executable, "-m", "isapf.cli", "run", "collaborative", "--zis", "0.4"]
        argv += ["--seed", str(seed), "--max-steps", str(steps), "--no-plots", "--quiet"]
        argv += ["--rmse-samples", "0", "--out", str(out), *VARIANTS[variant]]
        subprocess.run(argv, check=True, capture_output=True, timeout=900)
        s = json.loads((out / "summary.json").read_text())
    return {
        "variant": variant,
        "steps_per_s": s["steps_per_s"],
        "steps": s["steps"],
        "truth_digest": s["truth_digest"],
        "acl_denied": (s.get("secured") or {}).get("acl_denied"),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "secure.json"))
    a = ap.parse_args(argv)
    load0 = os.getloadavg()[0]
    runs = []
    for i in range(a.runs):
        for v in VARIANTS:  # interleaved: the same load for every variant
            r = one(v, a.steps, a.seed)
            runs.append(r)
            print(f"run {i + 1}/{a.runs} {v:>10}: {r['steps_per_s']:.1f} steps/s", flush=True)
    digests = {r["truth_digest"] for r in runs}
    assert len(digests) == 1, f"the variants disagree: {digests}"
    med = {
        v: statistics.median(r["steps_per_s"] for r in runs if r["variant"] == v) for v in VARIANTS
    }
    res = {
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "load_start": load0,
        "load_end": os.getloadavg()[0],
        "steps": a.steps,
        "runs": runs,
        "median_steps_per_s": med,
        "ratio_secure": med["secure"] / med["plain"],
        "ratio_secure_tls": med["secure+tls"] / med["plain"],
    }
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=2) + "\n")
    print(f"| variant | steps/s (median of {a.runs}) | ratio to plain |")
    print("|---|---|---|")
    for v in VARIANTS:
        print(f"| {v} | {med[v]:.1f} | {med[v] / med['plain']:.2f} |")
    print(f"load average {load0:.2f} -> {res['load_end']:.2f}; digest {digests.pop()[:16]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
