"""In-process engine at fixed density (`field-N`): cost per step for N = 100 ... 1,000.

Each size runs `--steps` lockstep steps of one mission (K = 4 from the scenario, link
lists, strips CRB) and, as the baseline measured in the same run, the dense path (K = 0:
the paper's full network, all-pairs arrays, dense CRB) at the sizes it can do. Prints a
Markdown table (CPU time per step: the machine is shared, and CPU time is what load inflates
least) and the fitted exponent b of time per step ~ N^b. Usage:

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_field.py [--steps 30] [--sizes ...]
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import replace

import numpy as np

from isapf import engine, scenario
from isapf.options import Options


def per_step(name: str, opts: Options, steps: int, **kw: object) -> float:
    """CPU seconds per step of one mission (CPU, not wall: the machine is shared)."""
    scen = scenario.load(name)
    scen = replace(scen, params=scen.params.with_(max_steps=steps))
    t, w = time.process_time(), time.perf_counter()
    engine.simulate(scen, opts, [1], [0.3], **kw)  # type: ignore[arg-type]
    cpu, wall = time.process_time() - t, time.perf_counter() - w
    print(
        f"    {name} {kw or ''} K={opts.neighbours}: cpu {cpu:.1f} s, wall {wall:.1f} s", flush=True
    )
    return cpu / (steps + 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--sizes", type=int, nargs="*", default=[100, 200, 400, 700, 1000])
    ap.add_argument("--dense-max", type=int, default=100, help="largest N for the baseline")
    a = ap.parse_args()
    rows = []
    for n in a.sizes:
        name = f"field-{n}"
        k = Options(**dict(scenario.load(name).options))
        t1 = per_step(name, k, a.steps)
        t10 = per_step(name, k, a.steps, crb_every=10)
        td = per_step(name, Options(), a.steps) if n <= a.dense_max else math.nan
        rows.append((n, t1, t10, td))
    print("\n| N | K=4, CRB every step | K=4, CRB every 10 | dense K=0 (baseline) | ratio |")
    print("|---|---|---|---|---|")
    for n, t1, t10, td in rows:
        ratio = f"{td / t1:.1f}x" if math.isfinite(td) else "-"
        dense = f"{td * 1e3:.0f} ms ({1 / td:.2f}/s)" if math.isfinite(td) else "-"
        print(
            f"| {n} | {t1 * 1e3:.1f} ms ({1 / t1:.1f} steps/s) | {t10 * 1e3:.1f} ms"
            f" ({1 / t10:.1f}/s) | {dense} | {ratio} |"
        )
    ns = np.log([r[0] for r in rows])
    for col, label in ((1, "CRB every step"), (2, "CRB every 10 steps")):
        b = np.polyfit(ns, np.log([r[col] for r in rows]), 1)[0]
        print(f"fitted exponent ({label}): time per step ~ N^{b:.2f}")
    d = [(r[0], r[3]) for r in rows if math.isfinite(r[3])]
    if len(d) >= 2:
        b = np.polyfit(np.log([x[0] for x in d]), np.log([x[1] for x in d]), 1)[0]
        print(f"fitted exponent (dense baseline): N^{b:.2f}")


if __name__ == "__main__":
    main()
