"""What the cross-CPU determinism costs: this checkout against a baseline tree, alternating.

isapf/detmath.py replaced numpy's dispatched exp/log/power and LAPACK's inverse in the truth
path. This measures, in subprocesses that alternate between this checkout and `--baseline TREE`
(a git worktree of the commit before, run with the same venv through PYTHONPATH):
- the in-process engine's CPU per mission-step at batch widths 200 and 2,000 (collaborative,
  z_is 0.4: information seeking on), and at 200 for noncollaborative;
- one agent's step (agent/scalar.py, what an agent process runs) on observations recorded from
  a field-100 mission (K = 5 neighbours, z_is 0.3 and 0) and a collaborative one (z_is 0.4).
Each figure is the median over `--rounds`, and the ratio is new / baseline.

    git worktree add /tmp/old 63158ab
    .venv/bin/python benchmarks/bench_detmath.py --baseline /tmp/old --rounds 5
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

_PROBE = r"""
import json, sys, time
import numpy as np
from agent import brain, scalar
from isapf import engine, scenario
from isapf.params import Options

out = {}
def sweep(name, width, steps, z):
    scen = scenario.load(name).with_params(max_steps=steps)
    t = time.process_time()
    rs = engine.simulate(scen, Options(**dict(scen.options)), list(range(width)), [z] * width)
    return (time.process_time() - t) / sum(r.steps for r in rs) * 1e6

for name, w, s, z in [("collaborative", 200, 300, 0.4), ("collaborative", 2000, 100, 0.4),
                      ("noncollaborative", 200, 300, 0.4)]:
    out[f"sweep {name} width {w} z_is {z} (us per mission-step)"] = sweep(name, w, s, z)

FIELDS = [f for f in brain.Obs.__dataclass_fields__ if f != "step"]
def agent_step(name, z, cap, k):
    scen = scenario.load(name).with_params(max_steps=cap)
    opts = Options(**dict(scen.options))
    log = []
    keep = lambda o, s: log.append((o, s)) if o.step % 5 == 0 else None
    engine.simulate(scen, opts, [3], [z], on_observe=keep)
    cfg = engine.agent_config(scen, opts, np.array([z]), (1,), np.array([k]))
    sl = lambda a: None if a is None else np.ascontiguousarray(a[0, k : k + 1])
    items = [(brain.Obs(step=o.step, **{f: sl(getattr(o, f)) for f in FIELDS}),
              brain.AgentState(**{f: sl(v) for f, v in vars(s).items()})) for o, s in log]
    best = []
    for _ in range(3):
        t = time.process_time()
        for o, s in items:
            scalar.step(cfg, s, o)
        best.append((time.process_time() - t) / len(items) * 1e6)
    return min(best)

for name, z, cap, k in [("field-100", 0.3, 100, 44), ("field-100", 0.0, 100, 44),
                        ("collaborative", 0.4, 300, 0)]:
    out[f"agent step {name} z_is {z} (us)"] = agent_step(name, z, cap, k)
print(json.dumps(out))
"""


def _probe(tree: Path) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": f"{tree}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    p = subprocess.run(
        [sys.executable, "-c", _PROBE],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(p.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", type=Path, required=True, help="a worktree of the older commit")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks/results/detmath.json")
    a = ap.parse_args()
    new: list[dict[str, float]] = []
    old: list[dict[str, float]] = []
    for r in range(a.rounds):
        for tree, acc in (
            ((a.baseline, old), (ROOT, new)) if r % 2 else ((ROOT, new), (a.baseline, old))
        ):
            acc.append(_probe(tree))
        print(f"round {r + 1}/{a.rounds} done", file=sys.stderr)
    rows = {}
    for key in new[0]:
        n = statistics.median(x[key] for x in new)
        o = statistics.median(x[key] for x in old)
        rows[key] = {"new": n, "baseline": o, "ratio": n / o}
        print(f"{key:58s} baseline {o:9.1f}  new {n:9.1f}  ratio {n / o:5.2f}x")
    a.json.write_text(json.dumps({"rounds": a.rounds, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
