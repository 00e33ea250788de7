"""What securing the swarm costs (issue 10): lockstep steps/s of the collaborative scenario
over processes, unsecured, `--secure` (user/password + the default-deny ACL) and
`--secure --tls` (also mutual TLS), interleaved in one run so that every ratio is against
a baseline measured under the same load. The world's loop rate (`steps_per_s` of
summary.json) of each run; medians; every run's digest must be the same. And the floor under
it: the median round trip of an agent1 report -> world -> agent1 obs ping-pong (two client
processes) through a plain router, a secured one and a secured TLS one, interleaved.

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


PINGPONG = r"""
import queue, sys, time, zenoh
from isapf.zsession import client_config
role, ep, sw, cfg, n = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4] or None, int(sys.argv[5])
report, obs = f"isapf/{sw}/agent/agent1/report", f"isapf/{sw}/agent/agent1/obs"
with zenoh.open(client_config([ep], config_file=cfg)) as s:
    if role == "pong":  # the world: every report back as an obs
        pub = s.declare_publisher(obs, congestion_control=zenoh.CongestionControl.BLOCK)
        sub = s.declare_subscriber(report, lambda smp: pub.put(smp.payload))
        print("ready", flush=True)
        sys.stdin.read()
        sub.undeclare(); pub.undeclare()
    else:
        q = queue.SimpleQueue()
        sub = s.declare_subscriber(obs, lambda smp: q.put(1))
        pub = s.declare_publisher(report, congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.5)
        payload, lat = b"x" * 400, []  # about the size of an obs message
        for i in range(n):
            t = time.perf_counter(); pub.put(payload); q.get(timeout=10)
            lat.append(time.perf_counter() - t)
        sub.undeclare(); pub.undeclare()
        print(" ".join(f"{x:.9f}" for x in lat))
"""


def round_trip(variant: str, n: int) -> float:
    """Median report -> obs round trip (s) through a router of this variant."""
    from isapf.scenario import load
    from isapf.secrets import generate
    from isapf.zsession import free_port, wait_port

    with tempfile.TemporaryDirectory() as d:
        tls = variant == "secure+tls"
        ep = f"{'tls' if tls else 'tcp'}/127.0.0.1:{free_port()}"
        router = [sys.executable, "-m", "isapf.cli", "router", "--listen", ep]
        world = agent = ""
        if variant != "plain":
            sec = generate(Path(d) / "s", load("collaborative"), "bench", tls=tls)
            router += ["--zenoh-config", str(sec.router())]
            world, agent = str(sec.client("world")), str(sec.client("agent", "agent1"))
        r = subprocess.Popen(router, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            wait_port("127.0.0.1", int(ep.rsplit(":", 1)[1]), 30)
            py = [sys.executable, "-c", PINGPONG]
            pong = subprocess.Popen(
                [*py, "pong", ep, "bench", world, "0"],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
            )
            assert pong.stdout is not None and pong.stdout.readline().strip() == "ready"
            ping = subprocess.run(
                [*py, "ping", ep, "bench", agent, str(n)],
                capture_output=True,
                text=True,
                timeout=300,
                check=True,
            )
            pong.communicate("", timeout=30)
        finally:
            r.terminate()
            r.wait(10)
        return statistics.median(float(x) for x in ping.stdout.split())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "secure.json"))
    ap.add_argument("--pings", type=int, default=2000, help="round trips per router, per run")
    a = ap.parse_args(argv)
    load0 = os.getloadavg()[0]
    rtt: dict[str, list[float]] = {v: [] for v in VARIANTS}
    for i in range(a.runs):
        for v in VARIANTS:
            rtt[v].append(round_trip(v, a.pings))
            print(f"round trip {i + 1}/{a.runs} {v:>10}: {rtt[v][-1] * 1e3:.3f} ms", flush=True)
    rtt_med = {v: statistics.median(x) for v, x in rtt.items()}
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
        "round_trip_ms": {v: [x * 1e3 for x in rtt[v]] for v in VARIANTS},
        "median_round_trip_ms": {v: x * 1e3 for v, x in rtt_med.items()},
    }
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=2) + "\n")
    print(f"| variant | steps/s (median of {a.runs}) | ratio to plain |")
    print("|---|---|---|")
    for v in VARIANTS:
        print(f"| {v} | {med[v]:.1f} | {med[v] / med['plain']:.2f} |")
    print("| router | round trip, ms (median) | ratio to plain |")
    print("|---|---|---|")
    for v in VARIANTS:
        print(f"| {v} | {rtt_med[v] * 1e3:.3f} | {rtt_med[v] / rtt_med['plain']:.2f} |")
    print(f"load average {load0:.2f} -> {res['load_end']:.2f}; digest {digests.pop()[:16]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
