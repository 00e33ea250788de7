"""Swarms at scale, the process side: forked start-up with join progress, the memory check
before a swarm starts, and a lockstep that waits for slow agents instead of missing steps."""

from __future__ import annotations

from pathlib import Path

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
    small, big = capacity.estimate(load("swarm-8")), capacity.estimate(load("swarm-256"))
    assert big.total_mb > 10 * small.total_mb
    assert big.agent_mb > small.agent_mb  # a bigger local network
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
