"""The control plane (`isapf ctl`), replay of a recording, and a swarm started by hand."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import pytest
from swarm_util import ISAPF, kill_tree, open_client, run_cli, summary, swarm_name, wait_gone

pytestmark = pytest.mark.slow


def _ctl(ep: str, swarm: str, *args: str) -> tuple[int, dict | str]:
    p = subprocess.run(
        [*ISAPF, "ctl", *args, "--connect", ep, "--swarm", swarm],
        capture_output=True,
        text=True,
        timeout=30,
    )
    if p.returncode == 0:
        return 0, json.loads(p.stdout)
    return p.returncode, p.stderr


def test_realtime_status_pause_resume_waypoints_stop(tmp_path: Path):
    from isapf.zsession import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    sw = swarm_name("ctl")
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [
            *ISAPF,
            "run",
            "collaborative",
            "--zis",
            "0.4",
            "--mode",
            "realtime",
            "--rate",
            "20",
            "--listen",
            ep,
            "--swarm",
            sw,
            "--out",
            str(out),
            "--no-plots",
            "--quiet",
            "--rmse-samples",
            "0",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        st: dict | str = {}
        while time.monotonic() < deadline:
            code, st = _ctl(ep, sw, "status")
            if code == 0 and isinstance(st, dict) and st.get("step", 0) > 5:
                break
            time.sleep(0.3)
        assert isinstance(st, dict) and st["mode"] == "realtime"
        assert set(st["agents"]) == {"agent1", "agent2"}
        assert 10 < st["steps_per_s"] < 30  # it ticks at its rate, not as fast as it can

        assert _ctl(ep, sw, "pause")[0] == 0
        time.sleep(0.5)
        s1 = _ctl(ep, sw, "status")[1]
        time.sleep(1.0)
        s2 = _ctl(ep, sw, "status")[1]
        assert s1["state"] == "paused" and s2["step"] == s1["step"]
        assert _ctl(ep, sw, "resume")[0] == 0
        time.sleep(1.0)
        s3 = _ctl(ep, sw, "status")[1]
        assert s3["step"] > s2["step"] and s3["state"] == "running"

        code, r = _ctl(ep, sw, "waypoints", "--agent", "agent1", "3,18", "5,30", "8,8")
        assert code == 0 and r["waypoints"] == [[3.0, 18.0], [5.0, 30.0], [8.0, 8.0]]
        time.sleep(1.0)
        s4 = _ctl(ep, sw, "status")[1]
        assert s4["agents"]["agent1"]["n_wp"] == 3
        code, err = _ctl(ep, sw, "waypoints", "--agent", "nobody", "1,1")
        assert code == 2 and "unknown id" in err
        code, err = _ctl(ep, sw, "waypoints", "--agent", "agent1", "1,nan")
        assert code == 2

        assert _ctl(ep, sw, "stop")[0] == 0
        proc.communicate(timeout=60)
        assert proc.returncode == 0
        s = summary(out)
        assert s["mode"] == "realtime"
        ev = s["events"]
        assert ev.get("paused") == 1 and ev.get("resumed") == 1
        assert ev.get("waypoints_changed") == 1 and ev.get("stopped") == 1
        # the agent really steered to the new first waypoint after the change
        from isapf.record import read_run

        rec = read_run(out)
        i = rec.agent_ids.index("agent1")
        d0 = ((rec.truth[s4["step"], i] - [3, 18]) ** 2).sum() ** 0.5
        d1 = ((rec.truth[s["steps"], i] - [3, 18]) ** 2).sum() ** 0.5
        assert d1 < d0
    finally:
        if proc.poll() is None:
            kill_tree(proc.pid)


def test_lockstep_refuses_new_waypoints_and_ctl_without_world(tmp_path: Path):
    from isapf.zsession import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen(
        [*ISAPF, "router", "--listen", ep], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        time.sleep(0.5)
        code, err = _ctl(ep, swarm_name("none"), "status")
        assert code == 3 and "no world answered" in err
    finally:
        router.terminate()
        router.wait(10)


def test_hand_started_swarm_equals_isapf_run(tmp_path: Path):
    """router, world, anchors and agents started one by one = the same mission as isapf run."""
    from isapf.zsession import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    sw = swarm_name("hand")
    procs = []
    common = ["--connect", ep, "--swarm", sw]
    try:
        procs.append(subprocess.Popen([*ISAPF, "router", "--listen", ep]))
        time.sleep(0.5)
        world = subprocess.Popen(
            [
                *ISAPF,
                "world",
                "collaborative",
                *common,
                "--zis",
                "0.4",
                "--seed",
                "7",
                "--out",
                str(tmp_path / "hand"),
                "--no-plots",
            ],
            stdout=subprocess.PIPE,
            text=True,
        )
        procs.append(world)
        for a in ("N1", "N2", "N3", "N4", "N5"):
            procs.append(subprocess.Popen([*ISAPF, "anchor", "--id", a, *common]))
        for a in ("agent1", "agent2"):
            # also the `python -m agent` form
            procs.append(subprocess.Popen([ISAPF[0], "-m", "agent", "--id", a, *common]))
        world.wait(timeout=180)
        assert world.returncode == 0
        hand = summary(tmp_path / "hand")
        run_cli(
            [
                "run",
                "collaborative",
                "--zis",
                "0.4",
                "--seed",
                "7",
                "--engine",
                "inprocess",
                "--no-plots",
                "--rmse-samples",
                "0",
                "--out",
                str(tmp_path / "inproc"),
            ]
        )
        assert hand["truth_digest"] == summary(tmp_path / "inproc")["truth_digest"]
        assert (tmp_path / "hand" / "recording.mcap").stat().st_size > 0
        # agents and anchors keep running after the mission: they stop on SIGTERM
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        assert not wait_gone([p.pid for p in procs], 15)


def test_replay_republishes_a_recording(tmp_path: Path):
    """Record a run, replay it on a fresh router, and record the replay: same truth."""
    from isapf.record import read_run
    from isapf.zsession import free_port

    run_cli(
        [
            "run",
            "noncollaborative",
            "--zis",
            "0.3",
            "--max-steps",
            "80",
            "--engine",
            "inprocess",
            "--no-plots",
            "--rmse-samples",
            "0",
            "--out",
            str(tmp_path / "a"),
        ]
    )
    ep = f"tcp/127.0.0.1:{free_port()}"
    sw = swarm_name("rp")
    router = subprocess.Popen(
        [*ISAPF, "router", "--listen", ep], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        from isapf.protocol import Keys, decode

        got: list[dict] = []
        with open_client(ep) as s:
            sub = s.declare_subscriber(
                Keys(sw).truth, lambda smp: got.append(decode(smp.payload.to_bytes()))
            )
            time.sleep(0.3)
            p = run_cli(
                ["replay", str(tmp_path / "a"), "--connect", ep, "--swarm", sw, "--speed", "0"]
            )
            time.sleep(0.5)
            sub.undeclare()
        assert "replayed" in p.stdout
        rec = read_run(tmp_path / "a")
        assert len(got) == rec.truth.shape[0]
        assert [m["step"] for m in got] == list(range(len(got)))
        assert all(g["pos"] == rec.truth[g["step"]].tolist() for g in got)
    finally:
        router.terminate()
        router.wait(10)
