"""Swarms at scale, the process side: forked start-up with join progress, the memory check
before a swarm starts, and a lockstep that waits for slow agents instead of missing steps."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from swarm_util import alive_pids, run_cli, summary, swarm_name

from isapf import capacity
from isapf.scenario import load


def test_too_large_swarm_is_refused_before_it_starts(tmp_path: Path):
    out = tmp_path / "run"
    est = capacity.estimate(load("swarm-64"))
    limit = int(est.total_mb / 2)
    p = run_cli(
        ["run", "swarm-64", "--max-steps", "5", "--out", str(out)],
        check=False,
        env={capacity.ENV: str(limit)},
        timeout=60,
    )
    assert p.returncode == 2, p.stderr
    err = p.stderr
    assert "swarm-64" in err and "64 agent" in err
    assert f"{est.total_mb / 1024:.1f} GB" in err  # the estimate
    assert f"{limit / 1024:.1f} GB is available" in err and capacity.ENV in err
    assert "Traceback" not in err
    assert not out.exists()  # nothing was started, nothing written


def test_memory_estimate_grows_with_the_swarm_and_names_a_bad_limit(monkeypatch):
    from dataclasses import replace

    small, big = capacity.estimate(load("swarm-8")), capacity.estimate(load("swarm-256"))
    assert big.total_mb > 8 * small.total_mb
    unbounded = capacity.estimate(replace(load("swarm-256"), options=()))
    assert unbounded.agent_mb > big.agent_mb  # K = 8 bounds an agent's local network
    monkeypatch.setenv(capacity.ENV, "lots")
    with pytest.raises(capacity.TooLarge, match="ISAPF_MEMORY_MB='lots'"):
        capacity.check_fits(load("swarm-8"))


@pytest.mark.slow
def test_forked_nodes_join_with_progress_and_match_the_inprocess_engine(tmp_path: Path):
    """Agents and anchors are forked from the spawner (one process each, their own pids);
    the launcher shows the join progress and the step rate; same digest as in process."""
    common = ["swarm-8", "--zis", "0.3", "--seed", "2", "--max-steps", "40", "--no-plots"]
    common += ["--rmse-samples", "0"]
    run_cli(["run", *common, "--engine", "inprocess", "--quiet", "--out", str(tmp_path / "in")])
    p = run_cli(["run", *common, "--swarm", swarm_name("fork"), "--out", str(tmp_path / "p")])
    a, b = summary(tmp_path / "in"), summary(tmp_path / "p")
    assert b["truth_digest"] == a["truth_digest"]
    assert "isapf: joined 17/17: mission started at" in p.stderr
    assert "steps/s (lockstep), 0 missed steps; start-up" in p.stderr
    assert b["startup_s"] > 0
    nodes = [n for n in b["nodes"] if n["role"] in ("agent", "anchor")]
    pids = {n["pid"] for n in nodes}
    assert len(pids) == 17 and None not in pids
    assert isinstance(b["spawner_pid"], int)
    assert not alive_pids([*pids, b["spawner_pid"]])  # every one of them is gone


def _plan(path: Path, faults: list[dict]) -> Path:
    lines = []
    for f in faults:
        lines.append("[[faults]]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in f.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def _run(tmp: Path, name: str, *args: str) -> tuple[dict, Any]:
    from isapf.record import read_run

    out = tmp / name
    base = ["run", "collaborative", "--zis", "0.4", "--seed", "1", "--no-plots", "--quiet"]
    run_cli([*base, "--rmse-samples", "0", *args, "--out", str(out)], timeout=300)
    return summary(out), read_run(out)


def _step_times(out: Path) -> dict[int, float]:
    from isapf.record import iter_messages

    return {m["step"]: ns / 1e9 for topic, m, ns in iter_messages(out) if topic.endswith("/truth")}


@pytest.mark.slow
def test_agents_slower_than_the_step_deadline_are_waited_for(tmp_path: Path):
    """Both agents slowed beyond the step deadline (the `slow` fault: 1.2 s and 0.9 s a step
    against a 0.5 s step timeout) for 3 s: no missed step, the run is the clean one bit for
    bit, and the steps are slow only while the fault lasts (no backlog after it)."""
    S, DUR, TIMEOUT = 60, 3.0, 0.5
    delays = {"agent1": 1200.0, "agent2": 900.0}
    plan = _plan(
        tmp_path / "slow.toml",
        [
            {"id": f"slow-{a}", "kind": "slow", "node": a, "delay_ms": ms, "step": S}
            | {"duration": DUR}
            for a, ms in delays.items()
        ],
    )
    clean, _ = _run(tmp_path, "clean", "--engine", "inprocess", "--max-steps", "200")
    s, rec = _run(
        tmp_path,
        "slow",
        "--max-steps",
        "200",
        "--step-timeout",
        str(TIMEOUT),
        "--swarm",
        swarm_name("slow"),
        "--faults",
        str(plan),
    )
    assert s["events"].get("missed_step", 0) == 0, s["events"]
    assert s["missed_by_agent"] == {"agent1": 0, "agent2": 0}
    assert s["truth_digest"] == clean["truth_digest"]  # every report was waited for
    assert s["events"].get("slow_step", 0) >= 2  # it did wait beyond the deadline
    ends = [e["step"] for e in rec.events if e["kind"] == "fault_end"]
    assert len(ends) == 2
    end = max(ends)
    t = _step_times(tmp_path / "slow")
    slow = [k for k in range(S, s["steps"]) if t[k + 1] - t[k] > 0.9 * min(delays.values()) / 1e3]
    # slowed steps: while the fault lasted (~DUR / delay of them), none after its end
    assert slow and min(slow) >= S and max(slow) <= end + 1, (slow, end)
    assert len(slow) <= DUR / (min(delays.values()) / 1e3) + 2, slow


@pytest.mark.slow
def test_realtime_agent_that_cannot_keep_up_catches_up_without_a_backlog(tmp_path: Path):
    """Realtime at 10 Hz, agent1 slowed to 350 ms a step for 2 s: it misses ticks (counted
    for it in summary.json), meanwhile answers the newest step it has (every 3rd or 4th),
    and keeps up again as soon as the fault ends: no queue of stale steps to work through."""
    rate, delay, t0, dur = 10.0, 350.0, 2.0, 2.0
    slow = {"id": "slow1", "kind": "slow", "node": "agent1", "delay_ms": delay, "time": t0}
    plan = _plan(tmp_path / "slow.toml", [slow | {"duration": dur}])
    s, rec = _run(
        tmp_path,
        "rt",
        "--mode",
        "realtime",
        "--rate",
        str(rate),
        "--max-steps",
        "80",
        "--swarm",
        swarm_name("rts"),
        "--faults",
        str(plan),
    )
    missed = s["missed_by_agent"]
    assert missed["agent1"] > 0 and missed["agent1"] > missed["agent2"], missed
    # at most the ticks of the fault's duration (and a margin for its edges) are missed: a
    # backlog would go on costing ticks after the fault
    assert missed["agent1"] <= dur * rate + 8, missed  # (a few ticks lost to a busy machine)
    k = rec.agent_ids.index("agent1")
    answered = [t for t in range(rec.steps + 1) if not np.isnan(rec.est[t, k, 0])]
    (start,) = [e["step"] for e in rec.events if e["kind"] == "fault_start"]
    (end,) = [e["step"] for e in rec.events if e["kind"] == "fault_end"]
    during = [t for t in answered if start + 1 < t < end]
    assert during, "agent1 answered nothing while slow"
    gaps = np.diff(during)
    assert gaps.min() >= 2, during  # it skipped to the newest step, not the next one
    # after the fault: it answers (nearly) every tick again
    after = range(end + 3, rec.steps + 1)
    assert len(after) >= 10
    late = sorted(set(after) - set(answered))
    assert len(late) <= max(2, len(after) // 10), late
