"""`isapf view`: the Foxglove WebSocket view of a live swarm, its page, and that a viewer
costs the swarm nothing (the truth digest of a watched run is the in-process engine's); both
Foxglove subprotocols (also with Foxglove's own client library, `@foxglove/ws-protocol`);
a secured run's view: read-only, behind the run's token, over TLS."""

from __future__ import annotations

import base64
import contextlib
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

    # a certificate for serving (serverAuth), as `isapf secrets --tls` makes the view's
    return make_pki(["observer"], ["localhost", "127.0.0.1"], servers=["observer"])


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


def _client_only_cert() -> bytes:
    """A self-signed certificate for clientAuth only (what a node's is to become)."""
    import datetime as dt

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "observer")])
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now)
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
        .sign(key, hashes.SHA256())
    )
    return cert.public_bytes(serialization.Encoding.PEM)


def test_a_tls_run_serves_the_view_with_the_runs_certificate_or_not_at_all(tmp_path: Path):
    from isapf.view_cli import serves_tls, view_tls_files

    pki = _pki()
    cert, key = pki.certs["observer"]
    b64 = lambda b: base64.b64encode(b).decode()  # noqa: E731
    tls = {
        "root_ca_certificate_base64": b64(pki.ca),
        "connect_certificate_base64": b64(cert),
        "connect_private_key_base64": b64(key),
    }
    cfg = tmp_path / "observer.json5"
    cfg.write_text(json.dumps({"transport": {"link": {"tls": tls}}}))
    c, k = view_tls_files(cfg)
    assert (c.read_bytes(), k.read_bytes()) == (cert, key)
    assert (tmp_path / "view-ca.pem").read_bytes() == pki.ca
    for f in (c, k, tmp_path / "view-ca.pem"):
        assert oct(f.stat().st_mode & 0o777) == "0o600"
    assert serves_tls(cert) and not serves_tls(_client_only_cert())
    other = tmp_path / "node"
    other.mkdir()
    tls["connect_certificate_base64"] = b64(_client_only_cert())
    (other / "observer.json5").write_text(json.dumps({"transport": {"link": {"tls": tls}}}))
    with pytest.raises(ValueError, match="serverAuth"):
        view_tls_files(other / "observer.json5")
    assert not (other / "view-key.pem").exists()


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
        assert set_cookie is not None
        assert "HttpOnly" in set_cookie and "SameSite=Strict" in set_cookie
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


def test_the_views_token_comes_from_a_file_the_environment_or_its_login(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    import argparse

    from isapf.cmdline import UsageError
    from isapf.view_cli import read_token, view_token, write_token

    path = write_token(tmp_path)
    assert oct(path.stat().st_mode & 0o777) == "0o600"
    tok = read_token(path)
    assert len(tok) >= 32 and read_token(write_token(tmp_path)) != tok  # fresh each time
    ns = argparse.Namespace
    monkeypatch.delenv("ISAPF_VIEW_TOKEN", raising=False)
    path.write_text("from-file\n")
    assert view_token(ns(token_file=str(path), zenoh_config=None, user=None)) == "from-file"
    assert view_token(ns(token_file=None, zenoh_config=None, user=None)) is None  # unsecured
    made = view_token(ns(token_file=None, zenoh_config="observer.json5", user=None))
    assert made and len(made) >= 32  # a view that logs in is never left open
    monkeypatch.setenv("ISAPF_VIEW_TOKEN", "from-env")
    assert view_token(ns(token_file=None, zenoh_config="observer.json5", user=None)) == "from-env"
    for text in ("", "\n", "two words\n"):
        path.write_text(text)
        with pytest.raises(UsageError, match="--token-file"):
            read_token(path)
    with pytest.raises(UsageError, match="--token-file"):
        read_token(tmp_path / "missing")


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


VIEW_LINE = re.compile(r"Foxglove (wss?://[^:]+:(\d+)\S*) .*page (https?://[^:]+:(\d+)/\S*)")


def _view_urls(path: Path, timeout: float = 60.0) -> tuple[str, str]:
    """The WebSocket and page URLs (with the token, if any) from the view's 'isapf view:'
    line, or the launcher's 'isapf: view:' line."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists():
            m = VIEW_LINE.search(path.read_text())
            if m:
                return m.group(1).rstrip(","), m.group(3).rstrip(",")
        time.sleep(0.2)
    raise AssertionError(f"no view line in {path}")


def _view_line(path: Path, timeout: float = 60.0) -> tuple[int, int]:
    """The WebSocket and page ports from the view's 'isapf view: ...' line."""
    ws, page = _view_urls(path, timeout)
    return int(ws.split(":")[2].split("/")[0]), int(page.split(":")[2].split("/")[0])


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
    run = _start_run(
        out, "--max-steps", "1500", "--view", str(port), "--control", "--swarm", swarm_name("v")
    )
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


@pytest.mark.slow
def test_a_secured_runs_view_is_read_only_behind_the_token_over_tls(tmp_path: Path):
    """`isapf run --secure --tls --view PORT` without --control: wss and https with the
    run's certificate, both behind the token `isapf run` prints (secrets/view-token, 0600);
    a client with it gets the swarm's messages and `ctl/status` and no stop, pause or resume;
    without it the WebSocket and the page refuse."""
    out = tmp_path / "run"
    port = free_port()
    run = _start_run(
        out,
        *("--secure", "--tls", "--mode", "realtime", "--rate", "20", "--max-steps", "3000"),
        *("--view", str(port), "--swarm", swarm_name("vs")),
    )
    try:
        ws_url, page_url = _view_urls(out / "launcher.log")  # what `isapf run` printed
        token_file = out / "secrets" / "view-token"
        token = token_file.read_text().strip()
        assert oct(token_file.stat().st_mode & 0o777) == "0o600" and len(token) >= 32
        assert ws_url == f"wss://127.0.0.1:{port}/?token={token}"
        assert page_url == f"https://127.0.0.1:{port + 1}/?token={token}"
        assert "read-only" in (out / "launcher.log").read_text()
        assert (ws_url, page_url) == _view_urls(out / "logs" / "view-view.log")  # the view's
        view_log = (out / "logs" / "view-view.log").read_text()
        assert token not in " ".join(_proc_cmdlines(run.pid))  # a file, never argv
        m = re.search(r"Foxglove/Lichtblick layout: (\S+)", view_log)
        assert m and Path(m.group(1)).is_file() and m.group(1).endswith("foxglove-layout.json")
        observer = json.loads((out / "secrets" / "observer.json5").read_text())
        ca = base64.b64decode(observer["transport"]["link"]["tls"]["root_ca_certificate_base64"])
        # the view's own CA, for clients: not the nodes' (no node certificate can serve it)
        assert (out / "secrets" / "view-ca.pem").read_bytes() != ca
        trust = ssl.create_default_context(cafile=str(out / "secrets" / "view-ca.pem"))
        c = FoxgloveClient(ws_url, subprotocols=(LEGACY_SUBPROTOCOL,), ssl=trust, timeout=60)
        c.subscribe_topics(lambda t: t.endswith("/world/truth"))
        steps: set[int] = set()
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and len(steps) < 10 and run.poll() is None:
            for _, m, _ in c.messages(timeout=2.0):
                steps.add(m["step"])
                if len(steps) >= 10:
                    break
        assert len(steps) >= 10, "the secured view showed no steps"
        assert set(c.services) == {"ctl/status"}  # no ctl/stop, ctl/pause, ctl/resume
        st = c.call("ctl/status", {})
        assert st["ok"] and set(st["agents"]) == {"agent1", "agent2"}
        c.close()
        base = f"wss://127.0.0.1:{port}"
        assert _refused(f"{base}/", [SUBPROTOCOL], ssl=trust) == 403
        assert _refused(f"{base}/?token=x{token}", [LEGACY_SUBPROTOCOL], ssl=trust) == 403
        for url, want in ((page_url.split("?")[0], 403), (page_url, 200)):
            try:
                with urllib.request.urlopen(url, context=trust, timeout=10) as r:
                    status = r.status
            except urllib.error.HTTPError as e:
                status = e.code
            assert status == want, url
        assert run.poll() is None, "the run ended before the checks: make it longer"
    finally:
        _stop_run(run)


def _proc_cmdlines(pid: int) -> list[str]:
    """The command lines of a process and its descendants."""
    import psutil

    procs = [psutil.Process(pid), *psutil.Process(pid).children(recursive=True)]
    out = []
    for p in procs:
        with contextlib.suppress(psutil.Error):
            out.append(" ".join(p.cmdline()))
    return out


def _stop_run(run: subprocess.Popen[bytes]) -> None:
    """Ctrl-C the run (its view and nodes stop with it), then make sure nothing is left."""
    if run.poll() is None:
        run.send_signal(signal.SIGINT)
        with contextlib.suppress(subprocess.TimeoutExpired):
            run.wait(60)
    kill_tree(run.pid)


# -- Foxglove's own client library (npm @foxglove/ws-protocol, with node) -----------------------

NODE_DIR = Path(__file__).resolve().parent / "node"


@pytest.fixture(scope="session")
def foxglove_client_js() -> Path:
    """tests/node/foxglove_client.mjs with its packages installed (`npm ci` from the lock file,
    once; skips, saying why, without node or npm or when the registry is unreachable)."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("node and npm are needed for the @foxglove/ws-protocol client test")
    with open(NODE_DIR / ".install.lock", "w") as lock:  # pytest-xdist workers: one installs
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (NODE_DIR / "node_modules" / "@foxglove" / "ws-protocol").is_dir():
            try:
                p = subprocess.run(
                    [npm, "ci", "--no-audit", "--no-fund", "--prefix", str(NODE_DIR)],
                    capture_output=True,
                    text=True,
                    timeout=300,
                )
            except subprocess.TimeoutExpired:
                pytest.skip("npm ci of tests/node timed out (registry unreachable?)")
            if p.returncode != 0:
                why = p.stderr.strip()[-300:]
                pytest.skip(f"npm ci of tests/node failed (registry unreachable?): {why}")
    return NODE_DIR / "foxglove_client.mjs"


def _node_client(script: Path, url: str, subprotocols: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        ["node", str(script), url, subprotocols, "30"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=script.parent,
    )


@pytest.mark.slow
def test_foxglove_client_library_connects_with_either_subprotocol(
    tmp_path: Path, foxglove_client_js: Path
):
    """`FoxgloveClient` of @foxglove/ws-protocol 0.8.0 on `isapf run --view`: one offering
    only foxglove.websocket.v1 (as Lichtblick and older Foxglove Studio do), one only
    foxglove.sdk.v1; each connects, gets the channels and their messages, and calls
    ctl/status; the run's view is read-only (no --control)."""
    out = tmp_path / "run"
    port = free_port()
    swarm = swarm_name("vn")
    run = _start_run(
        out,
        *("--mode", "realtime", "--rate", "20", "--max-steps", "3000"),
        *("--view", str(port), "--swarm", swarm),
    )
    results = {}
    try:
        ws_url, _ = _view_urls(out / "logs" / "view-view.log")
        assert ws_url == f"ws://127.0.0.1:{port}"
        clients = {
            proto: _node_client(foxglove_client_js, ws_url, proto)
            for proto in (LEGACY_SUBPROTOCOL, SUBPROTOCOL)
        }
        for proto, p in clients.items():
            stdout, stderr = p.communicate(timeout=150)
            assert p.returncode == 0, f"{proto}: {stdout} {stderr[-2000:]}"
            results[proto] = json.loads(stdout.strip().splitlines()[-1])
        assert run.poll() is None, "the run ended before the clients did: make it longer"
    finally:
        _stop_run(run)
    for proto, r in results.items():
        assert r["subprotocol"] == proto and r["error"] is None
        assert r["serverInfo"]["op"] == "serverInfo"
        assert "services" in r["serverInfo"]["capabilities"]
        assert r["channels"]["scene"] == "foxglove.SceneUpdate"
        assert r["channels"][f"isapf/{swarm}/world/truth"] == "isapf.Truth"
        assert r["channels"][METRICS_ALIAS] == "isapf.Metrics"
        assert r["messages"] >= 30
        steps = r["truthSteps"]
        assert len(steps) >= 3 and steps == sorted(steps) and steps[-1] > steps[0]
        assert r["services"] == ["ctl/status"]
        assert r["status"]["ok"] and set(r["status"]["agents"]) == {"agent1", "agent2"}


# -- the page in headless Chromium --------------------------------------------------------------


@pytest.mark.slow
def test_the_page_draws_the_agents_and_the_step_advances(tmp_path: Path):
    """Headless Chromium opens the page of a secured run with --control, by the URL with the
    token that `isapf run` printed: both agents drawn, the step advances, pause/resume
    buttons reach the world. Writes docs/figures/view_page.png when ISAPF_UPDATE_FIGURES=1
    (the README's screenshot)."""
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
        "--control",
        "--secure",
        "--swarm",
        swarm_name("vc"),
    )
    browser = None
    try:
        _, page_url = _view_urls(out / "launcher.log")
        assert "?token=" in page_url
        browser = Chromium(binary, page_url, tmp_path / "profile")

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
