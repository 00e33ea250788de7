"""Benchmark the distributed swarm (issue 3), every ratio measured in this one run.

- the Zenoh round-trip floor: two processes ping-pong through an `isapf router` process;
- lockstep steps/s of the collaborative scenario over processes (the world's loop rate),
  against that floor and against the in-process engine on the same mission;
- scaling with N agent processes (generated `swarm-N`): steps/s, resident memory per agent
  process (sampled during the run), and the swarm's start-up time (launch to mission start);
- `--scale 2,8,32,64,100,256`: only the process-scaling table (issue 8): N agent processes of
  `field-N` (or `swarm-N` where there is no field-N), lockstep and realtime, steps/s, missed
  steps or ticks, agent RSS and USS, start-up; writes benchmarks/results/scale.json.

    .venv/bin/python benchmarks/bench_swarm.py [--quick] [--out benchmarks/results/swarm.json]
    .venv/bin/python benchmarks/bench_swarm.py --scale 2,8,32 --scale-steps 200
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
import threading
import time
from pathlib import Path
from typing import Any

import psutil

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable

PINGPONG = r"""
import sys, time, queue, zenoh
from isapf.zsession import client_config
role, ep, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
with zenoh.open(client_config([ep])) as s:
    if role == "pong":
        pub = s.declare_publisher("bench/pong", congestion_control=zenoh.CongestionControl.BLOCK)
        sub = s.declare_subscriber("bench/ping", lambda smp: pub.put(smp.payload))
        tok = s.liveliness().declare_token("bench/alive/pong")
        time.sleep(float(sys.argv[4]))
        sub.undeclare(); tok.undeclare(); pub.undeclare()
    else:
        q = queue.SimpleQueue()
        sub = s.declare_subscriber("bench/pong", lambda smp: q.put(smp.payload.to_bytes()))
        pub = s.declare_publisher("bench/ping", congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            if list(s.liveliness().get("bench/alive/**", timeout=0.5)):
                break
            time.sleep(0.1)
        time.sleep(0.3)
        payload = b"x" * 400   # about the size of an obs message
        lat = []
        for i in range(n):
            t = time.perf_counter(); pub.put(payload); q.get(timeout=10)
            lat.append(time.perf_counter() - t)
        sub.undeclare(); pub.undeclare()
        print(" ".join(f"{x:.9f}" for x in lat))
"""


def zenoh_floor(n: int = 3000) -> dict[str, Any]:
    """Median round trip of a two-process ping-pong through a router process."""
    from isapf.zsession import free_port, wait_port

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen(
        [PY, "-m", "isapf.cli", "router", "--listen", ep],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        wait_port("127.0.0.1", port)
        pong = subprocess.Popen(
            [PY, "-c", PINGPONG, "pong", ep, "0", "60"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        out = subprocess.run(
            [PY, "-c", PINGPONG, "ping", ep, str(n)],
            capture_output=True,
            text=True,
            timeout=120,
            check=True,
        ).stdout
        pong.terminate()
        pong.wait(10)
    finally:
        router.terminate()
        router.wait(10)
    lat = sorted(float(x) for x in out.split())
    med = statistics.median(lat)
    return {
        "round_trip_median_ms": med * 1e3,
        "round_trip_p90_ms": lat[int(0.9 * len(lat))] * 1e3,
        "samples": len(lat),
        # a lockstep step is two hops (world -> agent -> world): one round trip
        "floor_steps_per_s": 1.0 / med,
    }


class Sampler(threading.Thread):
    """Samples the resident memory of every process a launcher started while it runs (its
    children and theirs: nodes are forked by the spawner), and now and then the memory each
    keeps to itself (USS, from smaps: slower, so a few processes a round)."""

    def __init__(self, parent_pid: int, period: float = 1.0) -> None:
        super().__init__(daemon=True)
        self.parent = parent_pid
        self.period = period
        self.rss: dict[int, int] = {}
        self.uss: dict[int, int] = {}
        self.stop = threading.Event()

    def run(self) -> None:
        turn = 0
        while not self.stop.wait(self.period):
            try:
                kids = psutil.Process(self.parent).children(recursive=True)
            except psutil.Error:
                return
            for i, p in enumerate(kids):
                try:
                    rss = p.memory_info().rss
                    self.rss[p.pid] = max(self.rss.get(p.pid, 0), rss)
                    if i % 8 == turn % 8:
                        uss = p.memory_full_info().uss
                        self.uss[p.pid] = max(self.uss.get(p.pid, 0), uss)
                except psutil.Error:
                    continue
            turn += 1


def run_swarm(
    scenario: str,
    *,
    max_steps: int | None,
    zis: float = 0.3,
    seed: int = 1,
    extra: list[str] | None = None,
) -> dict[str, Any]:
    """One `isapf run` (processes, lockstep) in a child process; its numbers."""
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "run"
        argv = [
            PY,
            "-m",
            "isapf.cli",
            "run",
            scenario,
            "--zis",
            str(zis),
            "--seed",
            str(seed),
            "--out",
            str(out),
            "--no-plots",
            "--quiet",
            "--rmse-samples",
            "0",
            "--join-timeout",
            "180",
        ]
        argv += extra or []
        if max_steps:
            argv += ["--max-steps", str(max_steps)]
        t0 = time.monotonic()
        p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        sampler = Sampler(p.pid)
        sampler.start()
        _, err = p.communicate(timeout=3600)
        sampler.stop.set()
        wall = time.monotonic() - t0
        if p.returncode != 0:
            raise RuntimeError(f"isapf run {scenario} failed: {err[-2000:]}")
        s = json.loads((out / "summary.json").read_text())
        t_launch = s.get("startup_s")
        if t_launch is None:  # launchers before the join progress: the `started` event
            from isapf.record import read_run

            rec = read_run(out)
            started = next((e for e in rec.events if e["kind"] == "started"), None)
            procs = s.get("processes") or []
            if procs and started is not None:
                t_launch = started["t"] - min(x["t"] for x in procs)
    agent_pids = {n["pid"] for n in s["nodes"] if n["role"] == "agent" and n.get("pid")}
    rss = sorted(v for k, v in sampler.rss.items() if k in agent_pids)
    uss = sorted(v for k, v in sampler.uss.items() if k in agent_pids)
    na = len(s["agents"])
    missed = s["events"].get("missed_step", 0)
    return {
        "scenario": scenario,
        "mode": s.get("mode"),
        "agents": na,
        "anchors": sum(1 for n in s["nodes"] if n["role"] == "anchor"),
        "steps": s["steps"],
        "steps_per_s": s["steps_per_s"],
        "loop_s": s["loop_s"],
        "wall_s": wall,
        "startup_s": t_launch,
        "agent_rss_mb_median": (statistics.median(rss) / 2**20) if rss else None,
        "agent_rss_mb_max": (rss[-1] / 2**20) if rss else None,
        "agent_uss_mb_median": (statistics.median(uss) / 2**20) if uss else None,
        "truth_digest": s["truth_digest"],
        "missed_steps": missed,
        # realtime: a missed step is a missed tick of one agent
        "missed_pct": 100.0 * missed / max(na * (s["steps"] + 1), 1),
        "missed_by_agent_max": max((s.get("missed_by_agent") or {"": 0}).values()),
        "events": s["events"],
    }


def run_inprocess(
    scenario: str, *, max_steps: int | None, zis: float = 0.3, seed: int = 1, repeats: int = 3
) -> dict[str, Any]:
    from isapf import engine
    from isapf import scenario as sc
    from isapf.params import Options

    scen = sc.load(scenario)
    if max_steps:
        scen = scen.with_params(max_steps=max_steps)
    best = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = engine.simulate(scen, Options(), [seed], [zis])[0]
        dt = time.perf_counter() - t0
        best = dt if best is None else min(best, dt)
    return {"steps": r.steps, "steps_per_s": (r.steps + 1) / best, "truth_digest": r.truth_digest}


def brain_step(scenario: str = "collaborative", zis: float = 0.4, seed: int = 1) -> dict[str, Any]:
    """One agent's brain step as the agent process runs it (agent.scalar) against the batched
    numpy brain it replaced (agent.brain at leading shape (1,)), on every observation of the
    mission, with the bits compared."""
    import numpy as np

    from agent import brain, scalar
    from isapf import engine
    from isapf import scenario as sc
    from isapf.params import Options

    scen, opts = sc.load(scenario), Options()
    seen: list[tuple[Any, Any]] = []
    engine.simulate(scen, opts, [seed], [zis], on_observe=lambda o, st: seen.append((o, st)))
    fields = ("a_pos", "a_rss", "a_heard", "n_pos", "n_var", "n_info", "n_rss", "n_heard")
    items = []
    for k in range(len(scen.agents)):
        cfg = engine.agent_config(scen, opts, np.array([zis]), (1,), np.array([k]))
        for obs, st in seen:
            o = brain.Obs(step=obs.step, **{f: getattr(obs, f)[0, k : k + 1] for f in fields})
            items.append(
                (cfg, brain.AgentState(**{f: v[0, k : k + 1] for f, v in vars(st).items()}), o)
            )
    out: dict[str, Any] = {"scenario": scenario, "steps": len(items)}
    for name, fn in (("numpy_ms", brain.step), ("scalar_ms", scalar.step)):
        best = None
        for _ in range(3):
            t0 = time.perf_counter()
            for cfg, st, o in items:
                fn(cfg, st, o)
            dt = (time.perf_counter() - t0) / len(items) * 1e3
            best = dt if best is None else min(best, dt)
        out[name] = best
    out["same_bits"] = all(
        np.asarray(brain.step(c, s_, o)[1].u).tobytes()
        == np.asarray(scalar.step(c, s_, o)[1].u).tobytes()
        for c, s_, o in items
    )
    out["ratio"] = out["numpy_ms"] / out["scalar_ms"]
    return out


def scale_scenario(n: int) -> str:
    """`field-N` (constant density, bounded neighbourhoods) where it exists, else `swarm-N`."""
    from isapf import scenario as sc

    try:
        sc.load(f"field-{n}")
        return f"field-{n}"
    except Exception:
        return f"swarm-{n}"


def scaling(
    sizes: list[int], steps: int, rate: float, swarms: list[int] | None = None
) -> list[dict[str, Any]]:
    """N agent processes, lockstep and realtime (`rate` Hz), one run each, in this order:
    field-N for `sizes`, then swarm-N (the dense stress test) for `swarms`."""
    rows = []
    todo = [(n, scale_scenario(n)) for n in sizes] + [(n, f"swarm-{n}") for n in swarms or []]
    for n, scen in todo:
        row: dict[str, Any] = {"n": n, "scenario": scen}
        for mode in ("lockstep", "realtime"):
            print(f"{scen} {mode} ...", flush=True)
            extra = ["--mode", mode, "--rate", repr(rate)] if mode == "realtime" else []
            try:
                r = run_swarm(scen, max_steps=steps, extra=extra)
            except Exception as e:  # a size that fails is reported, not fatal
                r = {"error": str(e)[-600:]}
            row[mode] = r
            if "error" in r:
                print(f"  failed: {r['error'][-300:]}", flush=True)
            else:
                print(
                    f"  {r['steps_per_s']:.1f} steps/s, missed {r['missed_steps']} "
                    f"({r['missed_pct']:.2f} %), agent RSS {r['agent_rss_mb_median']:.1f} MB "
                    f"(USS {r['agent_uss_mb_median'] or 0:.1f}), start-up {r['startup_s']:.1f} s",
                    flush=True,
                )
        rows.append(row)
    return rows


def _mb(x: float | None) -> str:
    return "-" if not x else f"{x:.1f}"


def scaling_markdown(rows: list[dict[str, Any]], rate: float) -> str:
    lines = [
        f"| agent processes | scenario | lockstep steps/s | missed steps | realtime {rate:g} Hz: "
        "steps/s | missed ticks | agent RSS median / max (MB) | agent USS (MB) | start-up (s) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        lk, rt = row["lockstep"], row["realtime"]
        if "error" in lk:
            lines.append(f"| {row['n']} | {row['scenario']} | failed | | | | | | |")
            continue
        rts = (
            ("failed", "")
            if "error" in rt
            else (f"{rt['steps_per_s']:.1f}", f"{rt['missed_pct']:.2f} %")
        )
        lines.append(
            f"| {row['n']} | {row['scenario']} | {lk['steps_per_s']:.1f} | {lk['missed_steps']} "
            f"| {rts[0]} | {rts[1]} | {lk['agent_rss_mb_median']:.1f} / "
            f"{lk['agent_rss_mb_max']:.1f} | {_mb(lk['agent_uss_mb_median'])} "
            f"| {lk['startup_s']:.1f} |"
        )
    return "\n".join(lines)


def machine() -> dict[str, Any]:
    cpu = ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "nproc": os.cpu_count(),
        "cpu": cpu,
        "python": platform.python_version(),
        "loadavg_start": os.getloadavg(),
        "date": time.strftime("%Y-%m-%d %H:%M"),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer steps and sizes")
    ap.add_argument("--sizes", default="2,8,16,32")
    ap.add_argument(
        "--repeats", type=int, default=3, help="collaborative runs (the median is reported)"
    )
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "swarm.json"))
    ap.add_argument(
        "--scale",
        default="",
        help="only the process-scaling table for these N (e.g. 2,8,32,64,100,256): "
        "lockstep and realtime runs of field-N (swarm-N where field-N does not exist)",
    )
    ap.add_argument("--scale-steps", type=int, default=200, help="steps of each scaling run")
    ap.add_argument("--swarms", default="", help="with --scale: swarm-N runs too (e.g. 64)")
    ap.add_argument("--rate", type=float, default=10.0, help="realtime rate of the scaling runs")
    a = ap.parse_args()
    res: dict[str, Any] = {"machine": machine()}
    if a.scale:
        sizes = [int(x) for x in a.scale.split(",")]
        swarms = [int(x) for x in a.swarms.split(",") if x]
        res["process_scaling"] = scaling(sizes, a.scale_steps, a.rate, swarms)
        res["machine"]["loadavg_end"] = os.getloadavg()
        out = Path(a.out).with_name("scale.json") if a.out.endswith("swarm.json") else Path(a.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=2))
        print(scaling_markdown(res["process_scaling"], a.rate))
        return 0
    print("zenoh round-trip floor ...", flush=True)
    res["floor"] = zenoh_floor(1000 if a.quick else 3000)
    print(
        f"  median RTT {res['floor']['round_trip_median_ms']:.3f} ms -> "
        f"{res['floor']['floor_steps_per_s']:.0f} steps/s floor",
        flush=True,
    )
    print("agent brain step ...", flush=True)
    res["brain_step"] = bs = brain_step()
    print(
        f"  numpy brain {bs['numpy_ms']:.3f} ms, scalar {bs['scalar_ms']:.3f} ms "
        f"({bs['ratio']:.1f}x, same bits: {bs['same_bits']})",
        flush=True,
    )
    print(f"collaborative over processes ({a.repeats} runs) ...", flush=True)
    runs = [run_swarm("collaborative", max_steps=None, zis=0.4) for _ in range(a.repeats)]
    rates = sorted(r["steps_per_s"] for r in runs)
    collab = dict(runs[0])
    collab["steps_per_s"] = statistics.median(rates)
    collab["steps_per_s_runs"] = rates
    inproc = run_inprocess("collaborative", max_steps=None, zis=0.4)
    assert all(r["truth_digest"] == inproc["truth_digest"] for r in runs), "engines disagree"
    # the same swarm with agents that do almost nothing (true positions: no estimation; z_is 0:
    # no information-seeking gradient): what transport, world, router and recorder allow
    light = run_swarm("collaborative", max_steps=None, zis=0.0, extra=["--positions", "true"])
    res["collaborative"] = {
        "processes": collab,
        "light_agents": light,
        "inprocess": inproc,
        "ratio_to_floor": collab["steps_per_s"] / res["floor"]["floor_steps_per_s"],
        "ratio_to_inprocess": collab["steps_per_s"] / inproc["steps_per_s"],
    }
    print(
        f"  {collab['steps_per_s']:.0f} steps/s over processes, "
        f"{inproc['steps_per_s']:.0f} in process",
        flush=True,
    )
    res["scaling"] = []
    for n in [int(x) for x in a.sizes.split(",")]:
        print(f"swarm-{n} ...", flush=True)
        r = run_swarm(f"swarm-{n}", max_steps=100 if a.quick else 300)
        res["scaling"].append(r)
        print(
            f"  {r['steps_per_s']:.1f} steps/s, agent RSS {r['agent_rss_mb_median']:.1f} MB, "
            f"start-up {r['startup_s']:.1f} s",
            flush=True,
        )
    res["machine"]["loadavg_end"] = os.getloadavg()
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=2))
    print(markdown(res))
    return 0


def markdown(res: dict[str, Any]) -> str:
    f, c = res["floor"], res["collaborative"]
    lines = [
        "| measurement | value |",
        "|---|---|",
        "| Zenoh round trip, two processes via a router (median) | "
        f"{f['round_trip_median_ms']:.3f} ms |",
        f"| round-trip floor for a lockstep step | {f['floor_steps_per_s']:.0f} steps/s |",
        "| one agent's brain step: numpy brain (batched code at shape (1,)) / agent.scalar | "
        f"{res['brain_step']['numpy_ms']:.3f} / {res['brain_step']['scalar_ms']:.3f} ms "
        f"({res['brain_step']['ratio']:.1f}x; same bits: {res['brain_step']['same_bits']}) |",
        f"| collaborative, 9 processes, lockstep (median of "
        f"{len(c['processes']['steps_per_s_runs'])}) | {c['processes']['steps_per_s']:.0f} steps/s "
        f"(runs: {', '.join(f'{x:.0f}' for x in c['processes']['steps_per_s_runs'])}; "
        f"{c['ratio_to_floor']:.2f} x floor) |",
        "| same swarm, agents without estimation or IS gradient (true positions, z_is 0) | "
        f"{c['light_agents']['steps_per_s']:.0f} steps/s |",
        f"| collaborative, in-process engine (same mission, same digest) | "
        f"{c['inprocess']['steps_per_s']:.0f} steps/s (processes = "
        f"{c['ratio_to_inprocess']:.2f} x in-process) |",
        "",
        "| agents (processes) | steps/s | agent RSS median (MB) | agent RSS max (MB) "
        "| start-up (s) |",
        "|---|---|---|---|---|",
    ]
    for r in res["scaling"]:
        lines.append(
            f"| {r['agents']} | {r['steps_per_s']:.1f} | {r['agent_rss_mb_median']:.1f} | "
            f"{r['agent_rss_mb_max']:.1f} | {r['startup_s']:.1f} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
