"""Runs that go on (issue 27): memory that stays flat in every process of a realtime swarm, a
run with no step limit stopped by `isapf ctl stop` or Ctrl-C with its summary and plots, a
--duration, a split recording read as one run."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from swarm_util import ISAPF, kill_tree, summary, swarm_name

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_soak import soak  # noqa: E402

pytestmark = pytest.mark.slow

#: What a process's RSS may grow by per minute after the warm-up (least-squares slope over
#: the samples). This test on main's code at 63158ab failed with the launcher at 14.2 MB/min
#: (+20.4 MB in 90 s) and the world at 1.4 MB/min (issue 27); a flat process's allocator
#: steps stay well under the bound over 90 s.
SLOPE_MAX_MB_MIN = 1.0


def test_memory_stays_flat_in_a_realtime_soak(tmp_path: Path):
    """field-16 in realtime at 20 Hz for 150 s (3,000 steps): after 60 s of warm-up, no
    process (launcher and its recorder, router, world, anchors, agents) grows its RSS faster
    than SLOPE_MAX_MB_MIN, sampled every 10 s."""
    r = soak(
        scenario="field-16",
        rate=20.0,
        duration=150.0,
        every=10.0,
        warmup=60.0,
        out=tmp_path / "run",
    )
    procs = r["processes"]
    roles = {p["role"] for p in procs}
    assert {"launcher", "world", "router", "agent", "anchor"} <= roles, roles
    assert sum(p["role"] == "agent" for p in procs) == 16
    assert all(p["samples"] >= 8 for p in procs), [(p["name"], p["samples"]) for p in procs]
    worst = max(procs, key=lambda p: p["rss_slope_per_min"])
    report = json.dumps(r["roles"], indent=1)
    assert worst["rss_slope_per_min"] < SLOPE_MAX_MB_MIN * 1e6, (
        f"{worst['role']} {worst['name']} grows {worst['rss_slope_per_min'] / 1e6:.2f} MB/min "
        f"({worst['rss_growth'] / 1e6:+.1f} MB after the warm-up)\n{report}"
    )
    assert r["steps"] and r["steps"] > 2000


def _ctl(ep: str, swarm: str, *args: str) -> tuple[int, dict | str]:
    p = subprocess.run(
        [*ISAPF, "ctl", *args, "--connect", ep, "--swarm", swarm],
        capture_output=True,
        text=True,
        timeout=30,
    )
    return (0, json.loads(p.stdout)) if p.returncode == 0 else (p.returncode, p.stderr)


def _start(
    out: Path, *extra: str, ep: str | None = None, sw: str | None = None, scen="collaborative"
):
    args = [*ISAPF, "run", str(scen), "--zis", "1.5", "--mode", "realtime", "--rate", "20"]
    args += ["--rmse-samples", "0", "--quiet", "--out", str(out), *extra]
    if ep is not None and sw is not None:
        args += ["--listen", ep, "--swarm", sw]
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_step(ep: str, sw: str, step: int, timeout: float = 90.0) -> dict:
    deadline = time.monotonic() + timeout
    st: dict | str = {}
    while time.monotonic() < deadline:
        code, st = _ctl(ep, sw, "status")
        if code == 0 and isinstance(st, dict) and st.get("step", 0) >= step:
            return st
        time.sleep(0.5)
    raise AssertionError(f"the run did not reach step {step}: {st}")


def test_no_step_limit_runs_until_ctl_stop_then_writes_summary_and_plots(tmp_path: Path):
    """`--max-steps 0`: the mission passes the scenario's max_steps (collaborative's, made
    100; z_is 1.5 keeps the agents from finishing) and goes on until `isapf ctl stop`; then
    the run exits 0 with its summary (its digest that of the recording's truth) and plots,
    its recording split in files of 50 steps read as one run."""
    from isapf.digest import truth_digest
    from isapf.record import find_mcaps, read_run
    from isapf.zsession import free_port

    toml = (ROOT / "isapf" / "scenarios" / "collaborative.toml").read_text()
    assert "max_steps = 2000" in toml
    scen = tmp_path / "short.toml"
    scen.write_text(toml.replace("max_steps = 2000", "max_steps = 100"))
    ep, sw = f"tcp/127.0.0.1:{free_port()}", swarm_name("nolimit")
    out = tmp_path / "run"
    proc = _start(out, "--max-steps", "0", "--split-every", "50", ep=ep, sw=sw, scen=scen)
    try:
        st = _wait_step(ep, sw, 160)
        assert st["max_steps"] > 100
        assert _ctl(ep, sw, "stop")[0] == 0
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, err[-3000:]
    finally:
        if proc.poll() is None:
            kill_tree(proc.pid)
    s = summary(out)
    assert s["steps"] >= 160 and not s["completed"] and s["events"].get("stopped") == 1
    parts = find_mcaps(out)
    assert len(parts) >= 4 and parts[1].name == "recording-00001.mcap"
    rec = read_run(out)
    assert rec.complete and rec.steps >= s["steps"]
    assert truth_digest(rec.truth[: s["steps"] + 1]) == s["truth_digest"]
    for png in ("paths.png", "crb.png", "forces.png"):
        assert (out / png).stat().st_size > 0, png


def test_duration_stops_the_mission_and_ctrl_c_writes_the_summary(tmp_path: Path):
    """`--duration 8`: the mission (no step limit) stops ~8 s after it started, exit 0, with
    its summary; a run with no limit stopped by Ctrl-C (SIGINT) writes its summary and plots
    too (exit 130)."""
    out = tmp_path / "dur"
    t0 = time.monotonic()
    p = _start(out, "--duration", "8", "--no-plots")
    _, err = p.communicate(timeout=120)
    assert p.returncode == 0, err[-3000:]
    s = summary(out)
    assert 100 <= s["steps"] <= 8 * 20 + 40, s["steps"]  # 20 Hz for ~8 s
    assert time.monotonic() - t0 < 90

    out2 = tmp_path / "sigint"
    p = _start(out2, "--max-steps", "0")
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and not (out2 / "recording.mcap").exists():
            time.sleep(0.5)
        time.sleep(10)
        p.send_signal(signal.SIGINT)
        p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            kill_tree(p.pid)
    s2 = summary(out2)
    assert s2["interrupted"] and s2["steps"] > 20 and p.returncode == 130
    assert np.isfinite(s2["crb_mean"])
    assert (out2 / "paths.png").stat().st_size > 0  # and its plots
