"""`isapf view`: the Foxglove WebSocket view of a live swarm, its page, and that a viewer
costs the swarm nothing (the truth digest of a watched run is the in-process engine's)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from swarm_util import ISAPF, kill_tree, run_cli, summary, swarm_name
from view_util import Chromium, FoxgloveClient, chromium_binary

from isapf.protocol import encode
from isapf.viewer import LiveState, Mailbox
from isapf.zsession import free_port

ROOT = Path(__file__).resolve().parents[1]
FIGURES = ROOT / "docs" / "figures"
RUN = ["collaborative", "--zis", "0.4", "--seed", "2", "--no-plots", "--rmse-samples", "0"]


# -- units --------------------------------------------------------------------------------------


def test_mailbox_keeps_the_newest_and_counts_the_dropped():
    box = Mailbox(max_events=3)
    for s in range(5):
        box.put("isapf/x/world/truth", bytes([s]), s)
        box.put_event("isapf/x/world/event", bytes([s]), s)
    items = box.take()
    assert [p for k, p, _ in items if k.endswith("truth")] == [bytes([4])]
    assert [p for k, p, _ in items if k.endswith("event")] == [bytes([2]), bytes([3]), bytes([4])]
    assert box.dropped["truth"] == 4 and box.dropped["event"] == 2
    assert box.take() == []


def _truth(step: int) -> bytes:
    return encode(
        {"type": "truth", "step": step, "ids": ["a1"], "pos": [[1.0 + step, 2.0]], "crb": 0.5}
    )


def _report(step: int) -> bytes:
    return encode(
        {
            "type": "report",
            "id": "a1",
            "step": step,
            "est": [1.0 + step + 0.3, 2.4],
            "var": 0.04,
            "u": [0.1, 0.0],
            "wp": 0,
            "done": False,
            "beacon": {"pos": [1.1, 2.0], "var": 0.05, "info": [1.0, 0.0, 1.0]},
        }
    )


def test_live_state_derives_the_recordings_scene_and_metrics():
    scen = {
        "agents": [{"id": "a1", "waypoints": [[5.0, 5.0]]}],
        "anchors": [{"id": "N1", "pos": [0.0, 0.0]}],
    }
    st = LiveState("x", scen)
    out = st.handle("isapf/x/world/truth", _truth(0), 1)
    topics = [o.topic for o in out]
    assert topics == ["isapf/x/world/truth", "scene"]
    ids = {e["id"] for e in json.loads(out[1].data)["entities"]}
    assert {"anchors", "waypoints/a1", "agent/a1/truth", "agent/a1/path"} <= ids
    out = st.handle("isapf/x/agent/a1/report", _report(0), 2)
    assert [o.topic for o in out] == ["isapf/x/agent/a1/report", "scene", "isapf/x/world/metrics"]
    met = json.loads(out[2].data)
    assert met["step"] == 0 and met["crb"] == 0.5
    assert met["rmse"] == pytest.approx((0.3**2 + 0.4**2) ** 0.5)
    obs = encode(
        {
            "type": "obs",
            "id": "a1",
            "step": 1,
            "links": [{"tx": "N1", "kind": "anchor", "rss": -60.0, "pos": [0.0, 0.0]}],
        }
    )
    out = st.handle("isapf/x/agent/a1/obs", obs, 3)
    links = json.loads(out[1].data)["entities"][0]
    assert links["id"] == "agent/a1/links" and len(links["lines"][0]["points"]) == 2
    assert st.handle("isapf/x/world/truth", b"\xc1garbage", 4) == []
    assert st.rejects.total == 1
    forged = _report(2).replace(b"a1", b"zz")  # an id that is not the scenario's
    assert st.handle("isapf/x/agent/zz/report", forged, 5) == []
    assert st.rejects.counts["unknown_agent"] == 1


def test_live_state_skips_unsubscribed_topics_but_keeps_the_paths():
    st = LiveState("x", None, path_every=1)
    for s in range(5):
        assert st.handle("isapf/x/world/truth", _truth(s), s, lambda t, k: False) == []
        assert st.handle("isapf/x/agent/a1/report", _report(s), s, lambda t, k: False) == []
    out = st.handle("isapf/x/world/truth", _truth(5), 5, lambda t, k: k == "scene")
    assert [o.topic for o in out] == ["scene"]
    path = next(e for e in json.loads(out[0].data)["entities"] if e["id"] == "agent/a1/path")
    assert len(path["lines"][0]["points"]) == 6  # steps 0..5, seen while nobody watched


def test_page_is_package_data_without_external_scripts():
    from isapf.viewpage import page_bytes

    html = page_bytes("index.html").decode()
    js = page_bytes("view.js").decode()
    assert re.findall(r'<script[^>]*src="([^"]+)"', html) == ["view.js"]
    assert "http://" not in html + js and "https://" not in html + js
    assert "foxglove.sdk.v1" not in js  # the subprotocol comes from config.json
    assert "getUint32" in js and '"subscribe"' in js


def test_foxglove_is_not_on_the_agents_import_path():
    code = (
        "import sys; from isapf.cli import build_parser; build_parser(); import agent.node; "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('foxglove', 'websockets')))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True
    )
    assert out.stdout.strip() == "[]"


def test_view_bad_flags_exit_2():
    p = run_cli(["view", "--port", "70000"], check=False, timeout=60)
    assert p.returncode == 2 and "--port" in p.stderr
    p = run_cli(["view", "--max-rate", "0", "--connect", "tcp/127.0.0.1:1"], check=False)
    assert p.returncode == 2 and "--max-rate 0" in p.stderr
    p = run_cli(["replay", "/nonexistent/run", "--view", "0"], check=False, timeout=60)
    assert p.returncode == 2 and "/nonexistent/run" in p.stderr


# -- real swarms --------------------------------------------------------------------------------


def _view_line(path: Path, timeout: float = 60.0) -> tuple[int, int]:
    """The WebSocket and page ports from the view's 'isapf view: ...' line."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists():
            m = re.search(r"ws://[^:]+:(\d+) .*page http://[^:]+:(\d+)/", path.read_text())
            if m:
                return int(m.group(1)), int(m.group(2))
        time.sleep(0.2)
    raise AssertionError(f"no 'isapf view' line in {path}")


def _start_run(out: Path, *extra: str) -> subprocess.Popen[bytes]:
    out.mkdir(parents=True, exist_ok=True)
    return subprocess.Popen(
        [*ISAPF, "run", *RUN, "--quiet", "--out", str(out), *extra],
        stdout=subprocess.DEVNULL,
        stderr=open(out / "launcher.log", "wb"),
    )


@pytest.mark.slow
def test_foxglove_client_sees_the_runs_agents_and_steps(tmp_path: Path):
    """A Foxglove-protocol client on `isapf run --view`: scene and metrics decode to the
    run's agents and advancing steps, while another client that never reads is connected;
    the control plane is offered as services."""
    out = tmp_path / "run"
    port = free_port()
    run = _start_run(out, "--max-steps", "1500", "--view", str(port), "--swarm", swarm_name("v"))
    try:
        ws_port, _ = _view_line(out / "logs" / "view-view.log")
        assert ws_port == port
        stalled = FoxgloveClient(f"ws://127.0.0.1:{port}")  # subscribes to all, never reads
        stalled.subscribe_topics(lambda t: True)
        next(stalled.messages(timeout=5.0), None)
        c = FoxgloveClient(f"ws://127.0.0.1:{port}")
        c.subscribe_topics(lambda t: t == "scene" or t.endswith(("/world/metrics", "/world/truth")))
        entity_ids: set[str] = set()
        metric_steps: list[int] = []
        truth_ids: set[str] = set()
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and (len(metric_steps) < 20 or not entity_ids):
            for topic, m, ns in c.messages(timeout=2.0):
                assert ns > 0
                if topic == "scene":
                    entity_ids |= {e["id"] for e in m["entities"]}
                elif topic.endswith("/world/metrics"):
                    metric_steps.append(m["step"])
                    assert m["crb"] > 0 and (m["rmse"] is None or m["rmse"] >= 0)
                else:
                    truth_ids |= set(m["ids"])
                if len(metric_steps) >= 20 and "anchors" in entity_ids:
                    break
            if run.poll() is not None:
                break
        assert c.server_info is not None and "services" in c.server_info["capabilities"]
        assert {"ctl/status", "ctl/pause", "ctl/resume", "ctl/stop"} <= set(c.services)
        if run.poll() is None:  # the world's status through the Foxglove service call
            st = c.call("ctl/status", {})
            assert st["ok"] and set(st["agents"]) == {"agent1", "agent2"}
        schemas = {ch["topic"]: ch["schemaName"] for ch in c.channels.values()}
        assert schemas["scene"] == "foxglove.SceneUpdate"
        assert any(
            t.endswith("/world/metrics") and s == "isapf.Metrics" for t, s in schemas.items()
        )
        assert truth_ids == {"agent1", "agent2"}
        for a in ("agent1", "agent2"):
            assert {f"agent/{a}/truth", f"agent/{a}/estimate", f"agent/{a}/links"} <= entity_ids
        assert "anchors" in entity_ids and "waypoints/agent1" in entity_ids
        assert len(metric_steps) >= 20 and metric_steps == sorted(metric_steps)
        assert metric_steps[-1] > metric_steps[0]
        c.close()
        stalled.abort()
        assert run.wait(300) == 0
    finally:
        kill_tree(run.pid)
    assert summary(out)["completed"] in (True, False)


@pytest.mark.slow
def test_a_viewer_that_vanishes_mid_run_leaves_the_truth_unchanged(tmp_path: Path):
    """`isapf view --no-links` joins a running swarm; its client vanishes (no closing
    handshake), then the view process is SIGKILLed, mid-run: the run's truth digest is the
    in-process one."""
    steps = ["--max-steps", "1200"]
    run_cli(
        ["run", *RUN, *steps, "--quiet", "--engine", "inprocess", "--out", str(tmp_path / "in")]
    )
    router = free_port()
    swarm = swarm_name("vk")
    out = tmp_path / "proc"
    run = _start_run(out, *steps, "--listen", f"tcp/127.0.0.1:{router}", "--swarm", swarm)
    view_log = tmp_path / "view.log"
    view = subprocess.Popen(
        [
            *ISAPF,
            "view",
            "--connect",
            f"tcp/127.0.0.1:{router}",
            "--swarm",
            swarm,
            "--port",
            "0",
            "--no-links",
        ],
        stdout=subprocess.DEVNULL,
        stderr=open(view_log, "wb"),  # noqa: SIM115
    )
    try:
        ws_port, _ = _view_line(view_log)
        c = FoxgloveClient(f"ws://127.0.0.1:{ws_port}")
        c.subscribe_topics(lambda t: True)
        seen_steps: set[int] = set()
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and len(seen_steps) < 10 and run.poll() is None:
            for topic, m, _ in c.messages(timeout=2.0):
                if topic.endswith("/world/truth"):
                    seen_steps.add(m["step"])
                if len(seen_steps) >= 10:
                    break
        assert len(seen_steps) >= 10, "the view showed no steps"
        assert not [ch for ch in c.channels.values() if ch["topic"].endswith("/obs")]  # --no-links
        assert run.poll() is None, "the run ended before the viewer left: make it longer"
        c.abort()
        time.sleep(0.5)
        os.kill(view.pid, signal.SIGKILL)
        view.wait(10)
        assert run.wait(300) == 0
    finally:
        if view.poll() is None:
            view.kill()
        kill_tree(run.pid)
    a, b = summary(tmp_path / "in"), summary(out)
    assert b["engine"] == "processes" and b["steps"] == a["steps"]
    assert b["truth_digest"] == a["truth_digest"]


@pytest.mark.slow
def test_replay_view_serves_a_recording(tmp_path: Path):
    """`isapf replay DIR --view`: the recording's truth and scene, paced (0.1 s a step / 4)."""
    rec = tmp_path / "in"
    run_cli(
        ["run", *RUN, "--max-steps", "200", "--quiet", "--engine", "inprocess", "--out", str(rec)]
    )
    log = tmp_path / "replay.log"
    p = subprocess.Popen(
        [*ISAPF, "replay", str(rec), "--view", "0", "--page-port", "0", "--speed", "4"],
        stdout=subprocess.DEVNULL,
        stderr=open(log, "wb"),  # noqa: SIM115
    )
    try:
        ws_port, _ = _view_line(log)
        c = FoxgloveClient(f"ws://127.0.0.1:{ws_port}")
        c.subscribe_topics(lambda t: t == "scene" or t.endswith("/world/truth"))
        steps, ents = set(), set()
        for topic, m, _ in c.messages(timeout=5.0):
            if topic == "scene":
                ents |= {e["id"] for e in m["entities"]}
            else:
                steps.add(m["step"])
        c.close()
    finally:
        p.send_signal(signal.SIGINT)
        p.wait(20)
    assert p.returncode == 0 and "recording served (" in log.read_text()
    assert len(steps) >= 5 and max(steps) == 200
    assert {"anchors", "agent/agent1/truth", "agent/agent2/estimate"} <= ents


# -- the page in headless Chromium --------------------------------------------------------------


@pytest.mark.slow
def test_the_page_draws_the_agents_and_the_step_advances(tmp_path: Path):
    """Headless Chromium opens the page during a run: both agents drawn, the step advances,
    pause/resume buttons reach the world. Writes docs/figures/view_page.png when
    ISAPF_UPDATE_FIGURES=1 (the README's screenshot)."""
    binary = chromium_binary()
    if binary is None:
        pytest.skip("chromium is not installed (make test installs Debian's chromium as root)")
    out = tmp_path / "run"
    port = free_port()
    run = _start_run(
        out,
        "--mode",
        "realtime",
        "--rate",
        "20",
        "--max-steps",
        "900",
        "--view",
        str(port),
        "--swarm",
        swarm_name("vc"),
    )
    browser = None
    try:
        _, page_port = _view_line(out / "logs" / "view-view.log")
        browser = Chromium(binary, f"http://127.0.0.1:{page_port}/", tmp_path / "profile")

        def page_state() -> dict:
            return (
                browser.evaluate(
                    "({step: +document.body.dataset.step, drawn: +document.body.dataset.drawn, "
                    "rows: document.querySelectorAll('#agents tbody tr').length, "
                    "state: document.getElementById('state').textContent, "
                    "pause: !document.getElementById('pause').disabled})"
                )
                or {}
            )

        def wait_for(cond, timeout: float = 90.0) -> dict:
            deadline = time.monotonic() + timeout
            st: dict = {}
            while time.monotonic() < deadline:
                st = page_state()
                try:
                    if st and cond(st):
                        return st
                except (KeyError, TypeError):  # a field not set yet (null): not yet
                    pass
                time.sleep(0.5)
            raise AssertionError(f"page state {st}")

        # (before the page's first frame its data attributes are unset: +undefined is NaN,
        # which comes back as null)
        first = wait_for(lambda s: (s.get("step") or 0) > 0 and s.get("drawn") == 2)
        later = wait_for(lambda s: (s.get("step") or 0) > first["step"] + 20)
        assert later["rows"] == 2 and later["pause"]
        browser.evaluate("document.getElementById('pause').click()")
        wait_for(lambda s: s["state"] == "paused", 30)
        time.sleep(2.0)  # what was in flight when the world paused has been drawn by now
        paused = page_state()
        time.sleep(2.0)
        assert page_state()["step"] == paused["step"]  # the world stopped stepping
        browser.evaluate("document.getElementById('resume').click()")
        resumed = wait_for(lambda s: s["state"] == "running" and s["step"] > paused["step"] + 5)
        wait_for(lambda s: s["step"] > 300, 120)
        shot = tmp_path / "view_page.png"
        browser.screenshot(shot)
        assert shot.stat().st_size > 10_000 and resumed["drawn"] == 2
        if os.environ.get("ISAPF_UPDATE_FIGURES") == "1":
            (FIGURES / "view_page.png").write_bytes(shot.read_bytes())
        browser.evaluate("document.getElementById('stop').click()")
        assert run.wait(120) == 0
    finally:
        if browser is not None:
            browser.close()
        kill_tree(run.pid)
