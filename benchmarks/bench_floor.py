"""The floor under a swarm's lockstep rate: the same run with the agents' brains and without.

Runs `isapf run SCENARIO` over processes (lockstep, the recording written as always) with the
real agents, and with the null brain of `benchmarks/floor/sitecustomize.py` (each agent answers
every step with its first step's report, standing still: its node shell, the world, the router
and the recorder do all their work, the brain's arithmetic is left out), alternating the two
for `--rounds` rounds. For each run: the world's loop rate and the CPU each role spent per step
over the mission loop, sampled from /proc (psutil) every `--period` s. The null brain's rate is
what this machine allows whatever the brains cost: the floor of the transport, the node shells
and the world.

`--baseline TREE` runs another checkout (a git worktree of an older commit, with its own
.venv) in each round as well, so that a change's ratio comes from the same minutes;
`--baseline-args` gives its runs flags of their own (`--baseline . --baseline-args
"--cpu-policy normal"`: this checkout against itself with one option changed).

    .venv/bin/python benchmarks/bench_floor.py [--scenario field-100] [--steps 400] [--rounds 3]
    git worktree add /tmp/base a1c81f5 && (cd /tmp/base && make venv)
    .venv/bin/python benchmarks/bench_floor.py --baseline /tmp/base --no-null
    .venv/bin/python benchmarks/bench_floor.py --no-null --baseline . \
        --baseline-args "--cpu-policy normal"
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import psutil

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
FLOOR_DIR = ROOT / "benchmarks" / "floor"
ROLES = ("agent", "anchor", "world", "router", "launcher")


class CpuSampler(threading.Thread):
    """Every `period` s: (time, user+system CPU s) of each process under `parent`."""

    def __init__(self, parent: int, period: float) -> None:
        super().__init__(daemon=True)
        self.parent, self.period = parent, period
        self.series: dict[int, list[tuple[float, float]]] = {}
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.wait(self.period):
            try:
                root = psutil.Process(self.parent)
                procs = [root, *root.children(recursive=True)]
            except psutil.Error:
                return
            now = time.monotonic()
            for p in procs:
                try:
                    c = p.cpu_times()
                except psutil.Error:
                    continue
                self.series.setdefault(p.pid, []).append((now, c.user + c.system))

    def cpu_between(self, pid: int, t0: float, t1: float) -> float:
        """CPU s of `pid` between t0 and t1 (linear between samples; 0 outside its life)."""
        s = self.series.get(pid, [])
        return _at(s, t1) - _at(s, t0)


def _at(s: list[tuple[float, float]], t: float) -> float:
    if not s:
        return 0.0
    if t <= s[0][0]:
        return s[0][1]
    for (ta, ca), (tb, cb) in itertools.pairwise(s):
        if ta <= t <= tb:
            return ca + (cb - ca) * (t - ta) / max(tb - ta, 1e-9)
    return s[-1][1]


def run_once(
    scenario: str,
    steps: int,
    null: bool,
    period: float,
    tree: Path = ROOT,
    extra: tuple[str, ...] = (),
    label: str | None = None,
) -> dict[str, Any]:
    """One lockstep run (of the checkout `tree`, with its .venv, and `extra` flags); its rate
    and CPU per step by role over the mission loop."""
    env = dict(os.environ)
    if null:
        env["ISAPF_NULL_BRAIN"] = "1"
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(FLOOR_DIR), env.get("PYTHONPATH")]))
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "run"
        py = PY if tree == ROOT else str(tree / ".venv" / "bin" / "python")
        argv = [py, "-m", "isapf.cli", "run", scenario, "--max-steps", str(steps), "--out",
                str(out), "--no-plots", "--quiet", "--rmse-samples", "0", *extra]  # fmt: skip
        pipe = subprocess.PIPE
        p = subprocess.Popen(argv, env=env, cwd=tree, stdout=pipe, stderr=pipe, text=True)
        sampler = CpuSampler(p.pid, period)
        sampler.start()
        _, err = p.communicate(timeout=3600)
        sampler.stop.set()
        if p.returncode != 0:
            raise RuntimeError(f"isapf run {scenario} failed: {err[-2000:]}")
        s = json.loads((out / "summary.json").read_text())
    role = {n["pid"]: n["role"] for n in s["nodes"] if n.get("pid")}
    role[p.pid] = "launcher"
    world = next(pid for pid, r in role.items() if r == "world")
    t1 = sampler.series[world][-1][0]  # the world's last sample: its loop has ended
    t0 = t1 - s["loop_s"]
    cpu = dict.fromkeys(ROLES, 0.0)
    for pid in sampler.series:
        r = role.get(pid)
        if r in cpu:
            cpu[r] += sampler.cpu_between(pid, t0, t1)
    n = max(s["steps"], 1)
    ms = {r: 1e3 * c / n for r, c in cpu.items()}
    return {
        "brain": label or ("null" if null else "real" if tree == ROOT else "baseline"),
        "tree": str(tree),
        "args": list(extra),
        "steps": s["steps"],
        "steps_per_s": s["steps_per_s"],
        "missed_steps": s["events"].get("missed_step", 0),
        "cpu_ms_per_step": ms,
        "cpu_ms_per_step_total": sum(ms.values()),
        "agent_cpu_ms_per_agent_step": ms["agent"] / max(len(s["agents"]), 1),
        "truth_digest": s["truth_digest"],
    }


def markdown(res: dict[str, Any]) -> str:
    lines = [
        "| brain | steps/s (runs) | median | CPU ms a step: agents / anchors / world / router "
        "/ launcher | total | agent CPU per agent step |",
        "|---|---|---|---|---|---|",
    ]
    for b in ("real", "null", "baseline"):
        runs = [r for r in res["runs"] if r["brain"] == b]
        if not runs:
            continue
        rates = [r["steps_per_s"] for r in runs]
        med = {k: statistics.median(r["cpu_ms_per_step"][k] for r in runs) for k in ROLES}
        tot = statistics.median(r["cpu_ms_per_step_total"] for r in runs)
        per = statistics.median(r["agent_cpu_ms_per_agent_step"] for r in runs)
        lines.append(
            f"| {b} | {', '.join(f'{x:.1f}' for x in rates)} | **{statistics.median(rates):.1f}**"
            f" | {' / '.join(f'{med[k]:.1f}' for k in ROLES)} | {tot:.0f} | {per:.2f} ms |"
        )
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="field-100")
    ap.add_argument("--steps", type=int, default=400, help="--max-steps of each run")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of (real, null)")
    ap.add_argument("--period", type=float, default=0.5, help="CPU sampling period, s")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "floor.json"))
    ap.add_argument(
        "--baseline",
        type=Path,
        help="another checkout (with its own .venv) to run in each round too, e.g. a git "
        "worktree of an older commit: the ratio against it comes from the same minutes",
    )
    ap.add_argument(
        "--baseline-args",
        default="",
        help='flags for the baseline\'s runs only, e.g. "--cpu-policy normal"',
    )
    ap.add_argument("--no-null", action="store_true", help="leave out the null-brain runs")
    a = ap.parse_args()
    res: dict[str, Any] = {
        "scenario": a.scenario,
        "steps": a.steps,
        "cpus": len(os.sched_getaffinity(0)),
        "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "runs": [],
    }
    plan: list[tuple[bool, Path, tuple[str, ...], str | None]] = [(False, ROOT, (), None)]
    if not a.no_null:
        plan.append((True, ROOT, (), None))
    if a.baseline is not None:
        extra = tuple(shlex.split(a.baseline_args))
        plan.append((False, a.baseline.resolve(), extra, "baseline"))
        res["baseline"] = str(a.baseline.resolve())
        res["baseline_args"] = list(extra)
    for i in range(a.rounds):
        for null, tree, extra, label in plan:
            r = run_once(a.scenario, a.steps, null, a.period, tree, extra, label)
            res["runs"].append(r)
            c = r["cpu_ms_per_step"]
            print(
                f"round {i + 1}/{a.rounds} {r['brain']:8s}: {r['steps_per_s']:5.1f} steps/s, "
                f"{r['missed_steps']} missed, CPU {r['cpu_ms_per_step_total']:.0f} ms a step "
                f"({', '.join(f'{k} {v:.1f}' for k, v in c.items())})",
                flush=True,
            )
    res["load_end"] = os.getloadavg()
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=2))
    print(markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
