"""Benchmark a watched swarm (issue 13): the collaborative run's lockstep step rate over
processes without a viewer, with `isapf run --view` and a Foxglove client that reads every
frame, and with a client that subscribes to everything and never reads (a stalled viewer).

Each ratio is against the runs without a viewer measured in this same invocation,
interleaved (A, B, C, A, B, C, ...), median of the repeats.

    .venv/bin/python benchmarks/bench_view.py [--repeats 3] [--steps 1500]
"""

from __future__ import annotations

import argparse
import json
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
sys.path.insert(0, str(ROOT / "tests"))

from view_util import FoxgloveClient  # noqa: E402
from websockets.exceptions import ConnectionClosed  # noqa: E402

from isapf.zsession import free_port  # noqa: E402

RUN = ["collaborative", "--zis", "0.4", "--seed", "1", "--no-plots", "--rmse-samples", "0"]


def _client(port: int, read: bool, stop: threading.Event, frames: list[int]) -> None:
    deadline = time.monotonic() + 60
    c = None
    while c is None and time.monotonic() < deadline and not stop.is_set():
        try:
            c = FoxgloveClient(f"ws://127.0.0.1:{port}", timeout=1.0)
        except OSError:
            time.sleep(0.1)
    if c is None:
        return
    c.subscribe_topics(lambda t: True)
    n = 0
    if read:
        try:
            while not stop.is_set():
                for _ in c.messages(timeout=0.5):
                    n += 1
                    if stop.is_set():
                        break
        except ConnectionClosed:  # the run ended: its view went away
            pass
    else:  # take the advertisements and subscribe, then never read again
        try:
            for _ in c.messages(timeout=2.0):
                break
        except ConnectionClosed:
            pass
        stop.wait()
    frames.append(n)
    c.abort()


def _role(cmd: list[str]) -> str:
    if "view" in cmd:
        return "view"
    for role in ("router", "world", "agent", "anchor"):
        if role in cmd:
            return role
    return "other"  # e.g. the spawner that starts the agent and anchor processes


def _sample_cpu(proc: subprocess.Popen[bytes]) -> dict[str, float]:
    """CPU seconds (user + system) of the launcher's children by role, sampled until it ends
    (the last sample before each child exits)."""
    last: dict[int, tuple[str, float]] = {}
    while proc.poll() is None:
        try:
            kids = psutil.Process(proc.pid).children(recursive=True)
        except psutil.Error:
            break
        for ch in kids:
            try:
                t = ch.cpu_times()
                last[ch.pid] = (_role(ch.cmdline()), t.user + t.system)
            except psutil.Error:
                pass
        time.sleep(0.25)
    out: dict[str, float] = {}
    for role, t in last.values():
        out[role] = round(out.get(role, 0.0) + t, 3)
    return out


def one_run(kind: str, steps: int, tmp: Path) -> dict[str, Any]:
    out = tmp / f"{kind}-{time.monotonic_ns()}"
    argv = [sys.executable, "-m", "isapf.cli", "run", *RUN, "--quiet", "--out", str(out)]
    argv += ["--max-steps", str(steps)]
    stop = threading.Event()
    frames: list[int] = []
    th = None
    if kind != "none":
        port = free_port()
        argv += ["--view", str(port)]
        th = threading.Thread(target=_client, args=(port, kind == "reading", stop, frames))
        th.start()
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    cpu = _sample_cpu(proc)
    if proc.wait() != 0:
        raise SystemExit(f"isapf run failed: {' '.join(argv)}")
    stop.set()
    if th is not None:
        th.join(30)
    s = json.loads((out / "summary.json").read_text())
    return {
        "steps_per_s": s["steps_per_s"],
        "steps": s["steps"],
        "cpu_s": cpu,
        "truth_digest": s["truth_digest"],
        "frames": frames[0] if frames else None,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "view.json"))
    a = ap.parse_args()
    kinds = ("none", "reading", "stalled")
    res: dict[str, list[dict[str, Any]]] = {k: [] for k in kinds}
    with tempfile.TemporaryDirectory() as d:
        for r in range(a.repeats):
            for k in kinds:
                res[k].append(one_run(k, a.steps, Path(d)))
                print(f"repeat {r} {k}: {res[k][-1]}", file=sys.stderr, flush=True)
    med = {k: statistics.median(x["steps_per_s"] for x in v) for k, v in res.items()}
    per_k = {  # CPU seconds per 1,000 mission steps, by role (robust to the machine's load)
        k: {
            role: round(
                statistics.median(1000 * x["cpu_s"].get(role, 0.0) / max(x["steps"], 1) for x in v),
                3,
            )
            for role in ("view", "router", "world")
        }
        for k, v in res.items()
    }
    digests = {x["truth_digest"] for v in res.values() for x in v}
    summary = {
        "scenario": "collaborative, z_is 0.4, seed 1, lockstep, processes",
        "steps": a.steps,
        "repeats": a.repeats,
        "median_steps_per_s": med,
        "ratio_reading_viewer": med["reading"] / med["none"],
        "ratio_stalled_viewer": med["stalled"] / med["none"],
        "cpu_s_per_1000_steps": per_k,
        "one_truth_digest": len(digests) == 1,
        "runs": res,
    }
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps({k: v for k, v in summary.items() if k != "runs"}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
