"""Soak benchmark (issue 27): a realtime swarm left running, each process's memory sampled.

Runs `isapf run SCENARIO --mode realtime --rate R` for `--duration` seconds (from when every
node is up; then Ctrl-C, and the run writes its summary), samples every process's RSS and
PSS (psutil's memory_full_info) every `--sample` seconds, and reports, per role (launcher,
spawner, router, world, anchor, agent), the growth and the least-squares slope of each
process's RSS and PSS after `--warmup` seconds (the worst process of the role, and the
median for roles with many), the missed ticks (summary.json) and the recording's size and
files.

    .venv/bin/python benchmarks/bench_soak.py                     # field-100, 10 Hz, 30 min
    .venv/bin/python benchmarks/bench_soak.py --scenario field-16 --rate 20 --duration 180

Writes benchmarks/results/soak.json (or --json PATH) and prints a markdown table.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from isapf.scenario import load  # noqa: E402

ROLES = ("launcher", "spawner", "router", "world", "anchor", "agent", "view", "other")


def classify(proc: psutil.Process, launcher_pid: int, agents: set[str], anchors: set[str]) -> str:
    """The role of one process of the run: by pid, by the name the spawner gives each node
    (its id), else by its command line."""
    if proc.pid == launcher_pid:
        return "launcher"
    try:
        name, cmd = proc.name(), " ".join(proc.cmdline())
    except psutil.Error:
        return "other"
    if name in agents:
        return "agent"
    if name in anchors:
        return "anchor"
    if name == "world" or (" world" in cmd and "-m world" in cmd):
        return "world"
    if "spawn_template" in cmd or "spawner" in cmd:
        return "spawner"
    if "router" in cmd:
        return "router"
    if " view" in cmd:
        return "view"
    return "other"


def sample(
    launcher: psutil.Process, agents: set[str], anchors: set[str]
) -> dict[int, tuple[str, str, int, int]]:
    """pid -> (role, name, rss, pss) of the launcher and every process under it."""
    out: dict[int, tuple[str, str, int, int]] = {}
    try:
        procs = [launcher, *launcher.children(recursive=True)]
    except psutil.Error:
        return out
    for p in procs:
        try:
            mem = p.memory_full_info()
            out[p.pid] = (classify(p, launcher.pid, agents, anchors), p.name(), mem.rss, mem.pss)
        except psutil.Error:
            continue
    return out


def slope_per_min(ts: list[float], vs: list[float]) -> float:
    """Least-squares slope of vs over ts (s), per minute."""
    if len(ts) < 2:
        return float("nan")
    return float(np.polyfit(np.asarray(ts), np.asarray(vs, dtype=float), 1)[0] * 60.0)


def analyse(
    samples: list[tuple[float, dict[int, tuple[str, str, int, int]]]], warmup: float
) -> dict[str, Any]:
    """Per process after the warm-up: RSS/PSS growth (bytes, last - first) and slope (bytes
    per minute); then per role the worst process and the median."""
    series: dict[int, dict[str, Any]] = {}
    for t, snap in samples:
        if t < warmup:
            continue
        for pid, (role, name, rss, pss) in snap.items():
            s = series.setdefault(pid, {"role": role, "name": name, "t": [], "rss": [], "pss": []})
            s["t"].append(t)
            s["rss"].append(rss)
            s["pss"].append(pss)
    procs = []
    for pid, s in series.items():
        if len(s["t"]) < 2:
            continue
        procs.append(
            {
                "pid": pid,
                "role": s["role"],
                "name": s["name"],
                "samples": len(s["t"]),
                "rss_first": s["rss"][0],
                "rss_last": s["rss"][-1],
                "rss_growth": s["rss"][-1] - s["rss"][0],
                "pss_growth": s["pss"][-1] - s["pss"][0],
                "rss_slope_per_min": slope_per_min(s["t"], s["rss"]),
                "pss_slope_per_min": slope_per_min(s["t"], s["pss"]),
            }
        )
    roles: dict[str, Any] = {}
    for role in ROLES:
        mine = [p for p in procs if p["role"] == role]
        if not mine:
            continue
        worst = max(mine, key=lambda p: p["rss_growth"])
        roles[role] = {
            "processes": len(mine),
            "rss_first_mb": statistics.median(p["rss_first"] for p in mine) / 1e6,
            "rss_growth_max_mb": worst["rss_growth"] / 1e6,
            "rss_growth_median_mb": statistics.median(p["rss_growth"] for p in mine) / 1e6,
            "rss_slope_max_kb_min": max(p["rss_slope_per_min"] for p in mine) / 1e3,
            "rss_slope_median_kb_min": statistics.median(p["rss_slope_per_min"] for p in mine)
            / 1e3,
            "pss_growth_max_mb": max(p["pss_growth"] for p in mine) / 1e6,
            "pss_slope_max_kb_min": max(p["pss_slope_per_min"] for p in mine) / 1e3,
            "worst": worst["name"],
        }
    return {"roles": roles, "processes": procs}


def soak(
    *,
    scenario: str,
    rate: float,
    duration: float,
    every: float,
    warmup: float,
    zis: float = 1.5,
    out: Path,
    extra: list[str] | None = None,
    python: str = sys.executable,
    log: Any = None,
) -> dict[str, Any]:
    """Run one soak and return its report (see the module's docstring)."""
    scen = load(scenario)
    agents, anchors = set(scen.agent_ids), set(scen.anchor_ids)
    # the mission outlasts the samples (by a minute): none is taken while it ends
    steps = max(round(rate * (duration + 60.0)), 1)
    argv = [
        python,
        "-m",
        "isapf.cli",
        "run",
        scenario,
        "--zis",
        f"{zis:g}",
        "--mode",
        "realtime",
        "--rate",
        f"{rate:g}",
        "--max-steps",
        str(steps),
        "--rmse-samples",
        "0",
        "--no-plots",
        "--quiet",
        "--out",
        str(out),
        *(extra or []),
    ]
    errlog = open(out.parent / f"{out.name}.stderr", "wb")  # noqa: SIM115 - closed below
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=errlog, cwd=ROOT)
    launcher = psutil.Process(proc.pid)
    samples: list[tuple[float, dict[int, tuple[str, str, int, int]]]] = []
    t0: float | None = None  # when every node is up
    started = time.monotonic()
    deadline = started + duration + 600.0  # start-up, generously
    try:
        next_at = 0.0
        while proc.poll() is None and time.monotonic() < deadline:
            now = time.monotonic()
            if t0 is not None and now - t0 > duration + 1.0:
                break  # the samples are taken: the run is asked to stop (SIGINT, below)
            if t0 is None:
                snap = sample(launcher, agents, anchors)
                roles = {r for r, *_ in snap.values()}
                if "world" in roles and sum(r == "agent" for r, *_ in snap.values()) >= len(agents):
                    t0 = now  # (every node is up: the samples' clock starts)
                    next_at = 0.0
                else:
                    time.sleep(0.5)
                    continue
            t = now - t0
            if t >= next_at:
                samples.append((t, sample(launcher, agents, anchors)))
                if log is not None:
                    snap = samples[-1][1]
                    lr = [v[2] for v in snap.values() if v[0] == "launcher"]
                    wr = [v[2] for v in snap.values() if v[0] == "world"]
                    print(
                        f"soak t={t:6.0f}s launcher {lr[0] / 1e6 if lr else 0:.1f} MB "
                        f"world {wr[0] / 1e6 if wr else 0:.1f} MB",
                        file=log,
                        flush=True,
                    )
                next_at += every
            time.sleep(min(1.0, max(0.05, next_at - t)))
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=120)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        errlog.close()
    res = analyse(samples, warmup)
    summary: dict[str, Any] = {}
    sp = out / "summary.json"
    if sp.is_file():
        summary = json.loads(sp.read_text())
    files = sorted(out.glob("*.mcap"))
    res.update(
        {
            "scenario": scenario,
            "rate": rate,
            "duration_s": duration,
            "sample_s": every,
            "warmup_s": warmup,
            "returncode": proc.returncode,
            "steps": summary.get("steps"),
            "missed_ticks": (summary.get("events") or {}).get("missed_step", 0)
            if summary
            else None,
            "recording_files": [f.name for f in files],
            "recording_bytes": sum(f.stat().st_size for f in files),
            "argv": argv[2:],
        }
    )
    return res


def table(r: dict[str, Any]) -> str:
    lines = [
        f"soak: {r['scenario']} realtime {r['rate']:g} Hz, {r['duration_s']:g} s, samples every "
        f"{r['sample_s']:g} s, after {r['warmup_s']:g} s of warm-up",
        "",
        "| role | processes | RSS at warm-up (MB, median) | RSS growth (MB, max) | "
        "RSS slope (KB/min, max / median) | PSS growth (MB, max) | PSS slope (KB/min, max) |",
        "|---|---|---|---|---|---|---|",
    ]
    for role, v in r["roles"].items():
        lines.append(
            f"| {role} | {v['processes']} | {v['rss_first_mb']:.1f} | "
            f"{v['rss_growth_max_mb']:+.2f} | {v['rss_slope_max_kb_min']:+.0f} / "
            f"{v['rss_slope_median_kb_min']:+.0f} | {v['pss_growth_max_mb']:+.2f} | "
            f"{v['pss_slope_max_kb_min']:+.0f} |"
        )
    lines += [
        "",
        f"steps {r['steps']}, missed ticks {r['missed_ticks']}, recording "
        f"{r['recording_bytes'] / 1e6:.1f} MB in {len(r['recording_files'])} file(s)",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="field-100")
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--duration", type=float, default=1800.0, help="seconds of mission")
    ap.add_argument("--sample", type=float, default=30.0, help="seconds between samples")
    ap.add_argument("--warmup", type=float, default=60.0, help="seconds not in the slope")
    ap.add_argument("--zis", type=float, default=1.5, help="1.5: the agents hover, no end")
    ap.add_argument("--split-every", type=int, default=None, help="isapf run --split-every")
    ap.add_argument("--out", type=Path, default=None, help="the run directory (default: tmp)")
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "soak.json")
    a = ap.parse_args(argv)
    extra = [] if a.split_every is None else ["--split-every", str(a.split_every)]
    with tempfile.TemporaryDirectory(prefix="isapf-soak-") as tmp:
        out = a.out or Path(tmp) / "run"
        r = soak(
            scenario=a.scenario,
            rate=a.rate,
            duration=a.duration,
            every=a.sample,
            warmup=a.warmup,
            zis=a.zis,
            out=out,
            extra=extra,
            log=sys.stderr,
        )
    r["date"] = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    r["cpus"] = os.cpu_count()
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(r, indent=2) + "\n")
    print(table(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
