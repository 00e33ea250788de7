"""`isapf view`: the Foxglove WebSocket view of a live swarm, its page, and that a viewer
costs the swarm nothing (the truth digest of a watched run is the in-process engine's); both
Foxglove subprotocols (also with Foxglove's own client library, `@foxglove/ws-protocol`);
a secured run's view: read-only, behind the run's token, over TLS."""

from __future__ import annotations

import base64
import fcntl
import json
import os
import re
import shutil
import signal
import ssl
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from swarm_util import ISAPF, kill_tree, run_cli, summary, swarm_name
from view_util import (
    LEGACY_SUBPROTOCOL,
    SUBPROTOCOL,
    Chromium,
    FoxgloveClient,
    chromium_binary,
    ws_connect,
)
from websockets.exceptions import InvalidStatus

from isapf.protocol import encode
from isapf.viewer import EVENTS_ALIAS, METRICS_ALIAS, FoxgloveServer, LiveState, Mailbox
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
    topics = [o.topic for o in out]
    assert topics == ["isapf/x/agent/a1/report", "scene", "isapf/x/world/metrics", "metrics"]
    assert out[2].data == out[3].data  # the swarm-independent copy, for the layout file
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


# -- the front door: both subprotocols, the token, TLS; the page's token; the layout -----------


def _fake_world(verb: str) -> bytes:
    """What the view's ctl callback returns (the world's reply), for tests without a swarm."""
    return json.dumps({"ok": True, "verb": verb}).encode()


def _refused(url: str, subprotocols: list[str] | None, **kw) -> int:
    """The HTTP status a WebSocket handshake is refused with."""
    with pytest.raises(InvalidStatus) as e:
        ws_connect(url, subprotocols=subprotocols, open_timeout=10, **kw)
    return e.value.response.status_code


def test_the_view_takes_either_foxglove_subprotocol_and_refuses_without_the_token():
    fx = FoxgloveServer(host="127.0.0.1", port=0, name="t", ctl=_fake_world, token="s3cret")
    try:
        url = f"ws://127.0.0.1:{fx.port}/?token=s3cret"
        assert fx.url("127.0.0.1") == url
        for offered in ((LEGACY_SUBPROTOCOL,), (SUBPROTOCOL,), (LEGACY_SUBPROTOCOL, SUBPROTOCOL)):
            c = FoxgloveClient(url, subprotocols=offered, timeout=10)
            next(c.messages(timeout=1.0), None)  # serverInfo, advertiseServices
            assert c.ws.subprotocol == (SUBPROTOCOL if SUBPROTOCOL in offered else offered[0])
            assert c.server_info is not None and c.server_info["name"] == "t"
            assert set(c.services) == {"ctl/status"}  # no --control: read-only
            assert c.call("ctl/status", {}) == {"ok": True, "verb": "status"}
            c.close()
        assert fx.door.negotiated == {SUBPROTOCOL: 2, LEGACY_SUBPROTOCOL: 1}
        base = f"ws://127.0.0.1:{fx.port}"
        assert _refused(f"{base}/", [LEGACY_SUBPROTOCOL]) == 403
        assert _refused(f"{base}/?token=s3creT", [SUBPROTOCOL]) == 403
        assert _refused(f"{base}/?token=", [SUBPROTOCOL]) == 403
        assert _refused(url, None) == 400  # no subprotocol: not a Foxglove client
        assert _refused(url, ["foxglove.websocket.v2"]) == 400
        assert fx.door.refused["token"] == 3
        # the SDK's own server (loopback, behind the door) takes foxglove.sdk.v1 only: what
        # Lichtblick and older Foxglove Studio met before the door
        assert _refused(f"ws://127.0.0.1:{fx.sdk_port}", [LEGACY_SUBPROTOCOL]) == 400
    finally:
        fx.stop()


def test_with_control_the_view_offers_pause_resume_stop_and_only_then():
    calls: list[str] = []

    def world(verb: str) -> bytes:
        calls.append(verb)
        return _fake_world(verb)

    for control, want in ((False, {"ctl/status"}), (True, {f"ctl/{v}" for v in CTL_ALL})):
        fx = FoxgloveServer(host="127.0.0.1", port=0, name="t", ctl=world, control=control)
        try:
            c = FoxgloveClient(fx.url("127.0.0.1"), subprotocols=(LEGACY_SUBPROTOCOL,))
            next(c.messages(timeout=1.0), None)
            assert set(c.services) == want
            if control:
                assert c.call("ctl/pause", {}) == {"ok": True, "verb": "pause"}
            c.close()
        finally:
            fx.stop()
    assert calls == ["pause"]


CTL_ALL = ("status", "pause", "resume", "stop")


def _pki():
    from isapf.secrets import make_pki

    return make_pki(["observer"], ["localhost", "127.0.0.1"])


def test_the_view_serves_wss_and_https_with_the_given_certificate():
    from isapf.view_ws import server_ssl_context
    from isapf.viewpage import PageServer

    pki, other = _pki(), _pki()
    cert, key = pki.certs["observer"]
    fx = FoxgloveServer(host="127.0.0.1", port=0, name="t", ctl=_fake_world, tls=(cert, key))
    pages = PageServer(
        "127.0.0.1", 0, {"swarm": "x"}, token="tk", ssl_context=server_ssl_context(cert, key)
    ).start()
    try:
        trust = ssl.create_default_context(cadata=pki.ca.decode())
        assert fx.url("127.0.0.1").startswith("wss://")
        c = FoxgloveClient(fx.url("127.0.0.1"), subprotocols=(LEGACY_SUBPROTOCOL,), ssl=trust)
        next(c.messages(timeout=1.0), None)
        assert c.call("ctl/status", {})["ok"]
        c.close()
        with pytest.raises(ssl.SSLCertVerificationError):  # another CA's client
            ws_connect(
                fx.url("127.0.0.1"),
                subprotocols=[SUBPROTOCOL],
                ssl=ssl.create_default_context(cadata=other.ca.decode()),
            )
        with pytest.raises(Exception):  # noqa: B017  plain ws:// on a TLS endpoint
            ws_connect(f"ws://127.0.0.1:{fx.port}", subprotocols=[SUBPROTOCOL], open_timeout=5)
        url = f"https://127.0.0.1:{pages.port}/?token=tk"
        with urllib.request.urlopen(url, context=trust, timeout=10) as r:
            assert r.status == 200 and b"view.js" in r.read()
    finally:
        pages.stop()
        fx.stop()


def _get(url: str, cookie: str | None = None) -> tuple[int, bytes, str | None]:
    """(status, body, Set-Cookie) of a GET."""
    req = urllib.request.Request(url, headers={"Cookie": cookie} if cookie else {})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.read(), r.headers.get("Set-Cookie")
    except urllib.error.HTTPError as e:
        return e.code, e.read(), None


def test_the_page_refuses_a_request_without_the_token():
    from isapf.viewpage import PageServer, page_bytes

    pages = PageServer("127.0.0.1", 0, {"swarm": "x", "token": "t0k"}, token="t0k").start()
    try:
        base = f"http://127.0.0.1:{pages.port}"
        js = page_bytes("view.js")
        for path in ("/", "/index.html", "/view.js", "/config.json", "/?token=t0K", "/?token="):
            status, body, _ = _get(base + path)
            assert status == 403 and js[:200] not in body and b"t0k" not in body, path
        assert _get(base + "/view.js", cookie=f"{pages.cookie}=wrong")[0] == 403
        assert pages.refused == 7
        status, body, set_cookie = _get(base + "/?token=t0k")
        assert status == 200 and b'<script src="view.js">' in body
        assert set_cookie is not None and "HttpOnly" in set_cookie and "SameSite=Strict" in set_cookie
        cookie = set_cookie.split(";", 1)[0]
        assert _get(base + "/view.js", cookie)[:2] == (200, js)  # the page's own requests
        status, body, _ = _get(base + "/config.json", cookie)
        assert status == 200 and json.loads(body)["token"] == "t0k"
    finally:
        pages.stop()
    open_pages = PageServer("127.0.0.1", 0, {"swarm": "x"}).start()  # no token: open
    try:
        assert _get(f"http://127.0.0.1:{open_pages.port}/view.js")[0] == 200
    finally:
        open_pages.stop()


def _mosaic_leaves(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    return _mosaic_leaves(node["first"]) + _mosaic_leaves(node["second"])


def test_the_layout_file_shows_what_the_view_serves():
    """The shipped Foxglove/Lichtblick layout: a 3-D panel on `scene`, plots of the CRB and
    the RMSE, the events; each message path names a topic the view serves and a field its
    messages carry (the swarm-independent copies, so one file fits every run)."""
    from isapf.view_cli import layout_path

    layout = json.loads(Path(layout_path()).read_text())
    panels = layout["configById"]
    assert sorted(_mosaic_leaves(layout["layout"])) == sorted(panels)
    by_kind: dict[str, list[dict]] = {}
    for pid, cfg in panels.items():
        by_kind.setdefault(pid.split("!")[0], []).append(cfg)
    assert set(by_kind) == {"3D", "Plot", "StateTransitions", "RawMessages"}
    # what the view sends on its topics
    st = LiveState("x", {"agents": [{"id": "a1", "waypoints": [[5.0, 5.0]]}], "anchors": []})
    event = encode({"type": "event", "step": 0, "kind": "node_lost", "node": "a1"})
    sent: dict[str, dict] = {}
    for key, payload in (
        ("isapf/x/world/truth", _truth(0)),
        ("isapf/x/agent/a1/report", _report(0)),
        ("isapf/x/world/event", event),
    ):
        for o in st.handle(key, payload, 1):
            sent[o.topic] = json.loads(o.data)
    assert {METRICS_ALIAS, EVENTS_ALIAS, "scene"} <= set(sent)
    assert [set(c["topics"]) for c in by_kind["3D"]] == [{"scene"}]
    paths = [p["value"] for c in by_kind["Plot"] + by_kind["StateTransitions"] for p in c["paths"]]
    assert {"metrics.crb", "metrics.rmse", "events.kind"} <= set(paths)
    for path in paths:
        topic, fld = path.split(".", 1)
        assert fld in sent[topic], path
    assert [c["topicPath"] for c in by_kind["RawMessages"]] == [EVENTS_ALIAS]
    p = run_cli(["view", "--help"], timeout=60)
    assert "Lichtblick" in p.stdout and "foxglove.websocket.v1" in p.stdout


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
