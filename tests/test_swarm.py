"""Multi-process integration tests: real router, world, anchor and agent processes on loopback.

Each test uses its own swarm name and a free port, so tests can run in parallel, and kills
whatever it started even when it fails.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from swarm_util import (
    ISAPF,
    alive_pids,
    descendants_of_env,
    kill_tree,
    run_cli,
    summary,
    swarm_name,
    wait_gone,
)

pytestmark = pytest.mark.slow


def _pair(
    tmp: Path, scen: str, zis: float, positions: str, seed: int = 3, max_steps: int | None = None
) -> tuple[dict, dict]:
    extra = ["--max-steps", str(max_steps)] if max_steps else []
    common = [
        scen,
        "--zis",
        str(zis),
        "--seed",
        str(seed),
        "--positions",
        positions,
        "--no-plots",
        "--rmse-samples",
        "0",
        "--quiet",
        *extra,
    ]
    run_cli(["run", *common, "--engine", "inprocess", "--out", str(tmp / "in")])
    run_cli(["run", *common, "--swarm", swarm_name("eq"), "--out", str(tmp / "proc")])
    return summary(tmp / "in"), summary(tmp / "proc")


@pytest.mark.parametrize("positions", ["estimated", "true"])
@pytest.mark.parametrize("zis", [0.0, 0.4])
@pytest.mark.parametrize("scen", ["noncollaborative", "collaborative"])
def test_processes_equal_inprocess(tmp_path: Path, scen: str, zis: float, positions: str):
    """The contract: a fault-free lockstep run over processes gives the in-process truth."""
    a, b = _pair(tmp_path, scen, zis, positions)
    assert b["engine"] == "processes" and a["engine"] == "inprocess"
    assert b["steps"] == a["steps"]
    assert b["truth_digest"] == a["truth_digest"]
    assert b["completed"] == a["completed"]
    for aid, s in a["agents"].items():
        assert b["agents"][aid]["steps"] == s["steps"]
        assert b["agents"][aid]["waypoints_reached"] == s["waypoints_reached"]
        assert b["agents"][aid]["path_length"] == pytest.approx(s["path_length"], abs=1e-9)
    assert b["crb_mean"] == pytest.approx(a["crb_mean"], rel=1e-12)
    assert b["events"].get("missed_step", 0) == 0
    assert not b["malformed"]


def test_collaborative_nodes_have_distinct_pids(tmp_path: Path):
    out = tmp_path / "run"
    p = run_cli(
        [
            "run",
            "collaborative",
            "--zis",
            "0.4",
            "--seed",
            "1",
            "--max-steps",
            "60",
            "--no-plots",
            "--rmse-samples",
            "0",
            "--quiet",
            "--swarm",
            swarm_name("pid"),
            "--out",
            str(out),
        ]
    )
    s = summary(out)
    nodes = s["nodes"]
    by_role: dict[str, list[dict]] = {}
    for n in nodes:
        by_role.setdefault(n["role"], []).append(n)
    assert len(by_role["world"]) == 1
    assert {n["id"] for n in by_role["anchor"]} == {"N1", "N2", "N3", "N4", "N5"}
    assert {n["id"] for n in by_role["agent"]} == {"agent1", "agent2"}
    pids = [n["pid"] for n in by_role["world"] + by_role["anchor"] + by_role["agent"]]
    assert all(isinstance(x, int) for x in pids)
    assert len(set(pids)) == 8
    assert s["launcher_pid"] not in pids
    assert s["launcher_pid"] != os.getpid()
    # every process it started is gone
    assert not alive_pids([n["pid"] for n in nodes if n.get("pid")])
    assert "completed" in p.stdout or "NOT completed" in p.stdout


def test_ctrl_c_stops_everything_and_keeps_the_record(tmp_path: Path):
    """SIGINT to the launcher mid-mission: no orphans, a readable recording, a summary.

    The mission is paused (ctl) before the signal, so that it cannot end first on a fast
    swarm (it is ~2,000 lockstep steps, a few seconds).
    """
    import json

    from isapf.record import read_run
    from isapf.zsession import free_port

    out = tmp_path / "run"
    ep = f"tcp/127.0.0.1:{free_port()}"
    sw = swarm_name("int")
    proc = subprocess.Popen(
        [
            *ISAPF,
            "run",
            "collaborative",
            "--zis",
            "0.9",
            "--seed",
            "2",
            # z_is 0.9 never completes: a mission of 50,000 steps outlasts the test's
            # ctl round trips however loaded the machine (2,000 steps did not once)
            "--max-steps",
            "50000",
            "--no-plots",
            "--rmse-samples",
            "0",
            "--quiet",
            "--listen",
            ep,
            "--swarm",
            sw,
            "--out",
            str(out),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )

    def ctl(verb: str) -> dict:
        p = subprocess.run(
            [*ISAPF, "ctl", verb, "--connect", ep, "--swarm", sw],
            capture_output=True,
            text=True,
            timeout=30,
        )
        return json.loads(p.stdout) if p.returncode == 0 else {}

    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if (out / "recording.mcap").exists() and (
                out / "recording.mcap"
            ).stat().st_size > 50_000:
                break
            time.sleep(0.2)
        assert ctl("pause"), "the world did not answer ctl pause"
        deadline = time.monotonic() + 30
        while ctl("status").get("state") != "paused" and time.monotonic() < deadline:
            time.sleep(0.2)
        assert proc.poll() is None, "the mission ended before it could be interrupted"
        kids = descendants_of_env(proc.pid)
        assert len(kids) >= 9  # router, world, 5 anchors, 2 agents
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 130, err
        assert not wait_gone(kids, 10.0)
        s = summary(out)
        assert s["interrupted"] is True
        assert s["steps"] > 0
        rec = read_run(out)
        assert rec.truth.shape[0] >= s["steps"]
    finally:
        if proc.poll() is None:
            kill_tree(proc.pid)


def test_world_crash_is_noticed(tmp_path: Path):
    """kill -9 of the world: the launcher stops the swarm and says so (exit 3)."""
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [
            *ISAPF,
            "run",
            "collaborative",
            "--zis",
            "0.9",
            "--seed",
            "2",
            "--no-plots",
            "--rmse-samples",
            "0",
            "--quiet",
            "--swarm",
            swarm_name("wc"),
            "--out",
            str(out),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        world = None
        deadline = time.monotonic() + 60
        while world is None and time.monotonic() < deadline:
            for pid in descendants_of_env(proc.pid):
                with open(f"/proc/{pid}/cmdline", "rb") as f:
                    if b"-m\0world\0" in f.read():
                        world = pid
            time.sleep(0.2)
        assert world is not None
        time.sleep(1.5)
        kids = descendants_of_env(proc.pid)
        os.kill(world, signal.SIGKILL)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 3, err
        assert "world" in err
        assert not wait_gone(kids, 10.0)
        s = summary(out)
        assert s["completed"] is False and s["aborted"]
    finally:
        if proc.poll() is None:
            kill_tree(proc.pid)


def test_barrier_names_missing_nodes(tmp_path: Path):
    """A world whose agents never come: the error names who is missing (exit 3)."""
    from isapf.zsession import free_port

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen(
        [*ISAPF, "router", "--listen", ep], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        time.sleep(0.5)
        p = subprocess.run(
            [
                *ISAPF,
                "world",
                "noncollaborative",
                "--connect",
                ep,
                "--swarm",
                swarm_name("bar"),
                "--join-timeout",
                "2",
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert p.returncode == 3
        for n in ("agent agent1", "anchor A1", "anchor A2", "anchor A3"):
            assert n in p.stderr
    finally:
        router.terminate()
        router.wait(10)


def test_bad_scenario_exits_2(tmp_path: Path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[[anchors]]\nid = "a"\npos = [0, "y"]\n')
    p = run_cli(["run", str(bad), "--out", str(tmp_path / "o")], check=False)
    assert p.returncode == 2
    assert "anchors[0].pos" in p.stderr
    assert not (tmp_path / "o").exists()


# Fault plans across engines (every kind, processes == in-process): tests/test_fault_examples.py
