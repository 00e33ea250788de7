"""A secured swarm (SECURITY.md): `isapf secrets`, the router's default-deny ACL, --secure.

Real routers and real Zenoh clients on loopback: a client without credentials or with wrong
ones is refused at connect; a client holding agent1's credentials and subscribed to
`isapf/**` for a whole secured run receives nothing but agent1's own traffic, and what it
forges (well-formed, for the current step) is not delivered: the run's truth digest is the
in-process engine's and the router counted the denials.
"""

from __future__ import annotations

import base64
import json
import queue
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh
from swarm_util import ISAPF, kill_tree, run_cli, summary, swarm_name

from isapf.protocol import Keys, decode, encode
from isapf.zconfig import MAX_MESSAGE_SIZE
from isapf.zsession import client_config, free_port, wait_port


def _secrets(tmp_path: Path, *extra: str, swarm: str = "default") -> Path:
    d = tmp_path / "secrets"
    run_cli(["secrets", str(d), "--scenario", "collaborative", "--swarm", swarm, *extra])
    return d


def test_secrets_writes_owner_only_files_every_node_can_load(tmp_path: Path):
    d = _secrets(tmp_path)
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    files = sorted(p.name for p in d.iterdir())
    for name in (
        "router.json5",
        "passwords.txt",
        "world.json5",
        "recorder.json5",
        "observer.json5",
        "anchor-N1.json5",
        "anchor-N5.json5",
        "agent-agent1.json5",
        "agent-agent2.json5",
        "secrets.json",
    ):
        assert name in files, files
    for p in d.iterdir():
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
        if p.suffix == ".json5":
            zenoh.Config.from_file(str(p))  # a valid Zenoh config
    acl = json.loads((d / "router.json5").read_text())["access_control"]
    assert acl["enabled"] and acl["default_permission"] == "deny"
    users = {s["id"]: s["usernames"] for s in acl["subjects"]}
    assert users["agent-agent1"] == ["agent-agent1"]
    # passwords differ per node, and the manifest holds none
    pw = dict(line.split(":", 1) for line in (d / "passwords.txt").read_text().split())
    assert len(set(pw.values())) == len(pw)
    assert not any(v in (d / "secrets.json").read_text() for v in pw.values())


def test_observer_queries_only_status_without_control(tmp_path: Path):
    d = _secrets(tmp_path, "--no-control")
    acl = json.loads((d / "router.json5").read_text())["access_control"]
    queries = [
        k
        for r in acl["rules"]
        if r["id"].startswith("observer.") and "query" in r["messages"]
        for k in r["key_exprs"]
    ]
    assert "isapf/default/ctl/status" in queries and "isapf/default/ctl/*" not in queries
    # a fault is acknowledged on the executor's own key: agent1 may query only its own
    mine = [
        k
        for r in acl["rules"]
        if r["id"].startswith("agent-agent1.") and "query" in r["messages"]
        for k in r["key_exprs"]
    ]
    assert "isapf/default/ctl/fault_ack/agent1" in mine
    assert not [k for k in mine if "fault_ack" in k and not k.endswith("/agent1")]


def test_secrets_bad_input_exits_2(tmp_path: Path):
    for args in (
        ["--router", "a/b"],
        ["--swarm", "a*b"],
        ["--router", "x", "--router", "x"],
    ):
        p = run_cli(
            ["secrets", str(tmp_path / "s"), "--scenario", "collaborative", *args], check=False
        )
        assert p.returncode == 2, (args, p.stderr)
        assert "Traceback" not in p.stderr
    p = run_cli(["secrets", str(tmp_path / "s"), "--scenario", "nope"], check=False)
    assert p.returncode == 2 and "Traceback" not in p.stderr


def _router(cfg: Path, ep: str, log: Path, *extra: str) -> subprocess.Popen[bytes]:
    r = subprocess.Popen(
        [*ISAPF, "router", "--listen", ep, "--zenoh-config", str(cfg), *extra],
        stdout=subprocess.DEVNULL,
        stderr=open(log, "w"),  # noqa: SIM115
    )
    host, port = ep.split("/", 1)[1].rsplit(":", 1)
    assert wait_port(host, int(port), 30), log.read_text()
    return r


def _opens(ep: str, file: Path | None = None, **kw: Any) -> bool:
    try:
        s = zenoh.open(client_config([ep], config_file=str(file) if file else None, **kw))
    except zenoh.ZError:
        return False
    s.close()
    return True


def _open_retry(ep: str, file: Path) -> zenoh.Session:
    deadline = time.monotonic() + 30
    while True:
        try:
            return zenoh.open(client_config([ep], config_file=str(file)))
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


@pytest.mark.parametrize("tls", [False, True], ids=["usrpwd", "mtls"])
def test_no_or_wrong_credentials_are_refused_at_connect(tmp_path: Path, tls: bool):
    d = _secrets(tmp_path, *(["--tls"] if tls else []))
    ep = f"{'tls' if tls else 'tcp'}/127.0.0.1:{free_port()}"
    r = _router(d / "router.json5", ep, tmp_path / "router.log")
    try:
        _open_retry(ep, d / "agent-agent1.json5").close()  # the right ones get in
        assert not _opens(ep)  # no credentials at all
        assert not _opens(ep, user="agent-agent1", password="wrong")
        assert not _opens(ep, user="nobody", password="nothing")
        if tls:
            # the right password without the node's certificate
            pw = json.loads((d / "agent-agent1.json5").read_text())["transport"]["auth"]
            assert not _opens(ep, **pw["usrpwd"])
            # a certificate of another node with agent1's password is refused by the ACL's
            # subject (login and certificate name must match): it connects but gets nothing
    finally:
        r.terminate()
        r.wait(10)


# -- TLS by role, linked routers ---------------------------------------------------------------


def _cert(pem_b64: str) -> Any:
    import base64

    from cryptography import x509

    return x509.load_pem_x509_certificate(base64.b64decode(pem_b64))


def test_router_certificates_serve_node_certificates_only_connect(tmp_path: Path):
    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID as EKU

    d = _secrets(tmp_path, "--tls", "--host", "10.0.0.7")
    rtls = json.loads((d / "router.json5").read_text())["transport"]["link"]["tls"]
    rc = _cert(rtls["listen_certificate_base64"])
    assert list(rc.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value) == [
        EKU.SERVER_AUTH,
        EKU.CLIENT_AUTH,
    ]
    names = rc.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "localhost" in names.get_values_for_type(x509.DNSName)
    assert {str(a) for a in names.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "10.0.0.7"}
    for f in ("agent-agent1", "anchor-N1", "world", "observer"):
        tls = json.loads((d / f"{f}.json5").read_text())["transport"]["link"]["tls"]
        assert "listen_certificate_base64" not in tls
        c = _cert(tls["connect_certificate_base64"])
        assert list(c.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value) == [
            EKU.CLIENT_AUTH
        ]
        with pytest.raises(x509.ExtensionNotFound):
            c.extensions.get_extension_for_class(x509.SubjectAlternativeName)
    # a router's login requires its certificate's name too
    subj = {
        x["id"]: x
        for x in json.loads((d / "router.json5").read_text())["access_control"]["subjects"]
    }
    assert subj["routers-login"]["cert_common_names"] == subj["routers-login"]["usernames"]


def test_a_node_certificate_cannot_serve_as_the_router(tmp_path: Path):
    """A router listening with agent1's certificate (signed by the swarm's CA, but for
    clientAuth only, with no host name): nodes refuse it; the router's own is taken."""
    d = _secrets(tmp_path, "--tls")
    cfg = json.loads((d / "router.json5").read_text())
    node = json.loads((d / "agent-agent1.json5").read_text())["transport"]["link"]["tls"]
    tls = cfg["transport"]["link"]["tls"]
    tls["listen_certificate_base64"] = node["connect_certificate_base64"]
    tls["listen_private_key_base64"] = node["connect_private_key_base64"]
    fake = tmp_path / "fake-router.json5"
    fake.write_text(json.dumps(cfg))
    ep = f"tls/127.0.0.1:{free_port()}"
    r = _router(fake, ep, tmp_path / "fake.log")
    try:
        for who in ("agent-agent2.json5", "world.json5"):
            assert not _opens(ep, d / who), f"{who} connected to a router with a node's certificate"
    finally:
        r.terminate()
        r.wait(10)
    # nor can the view's server certificate (signed by a CA of its own)
    view = json.loads(json.dumps(cfg))
    vt = view["transport"]["link"]["tls"]
    vt["listen_certificate_base64"] = base64.b64encode((d / "view-cert.pem").read_bytes()).decode()
    vt["listen_private_key_base64"] = base64.b64encode((d / "view-key.pem").read_bytes()).decode()
    fake.write_text(json.dumps(view))
    ep = f"tls/127.0.0.1:{free_port()}"
    r = _router(fake, ep, tmp_path / "fake-view.log")
    try:
        assert not _opens(ep, d / "agent-agent2.json5"), "a node took the view's certificate"
    finally:
        r.terminate()
        r.wait(10)
    ep = f"tls/127.0.0.1:{free_port()}"
    r = _router(d / "router.json5", ep, tmp_path / "router.log")
    try:
        _open_retry(ep, d / "agent-agent2.json5").close()  # the real router's: taken
    finally:
        r.terminate()
        r.wait(10)


def test_linked_routers_without_tls_need_an_explicit_insecure_flag(tmp_path: Path):
    argv = ["secrets", str(tmp_path / "s"), "--scenario", "collaborative"]
    p = run_cli([*argv, "--router", "a", "--router", "b"], check=False)
    assert p.returncode == 2 and "--tls" in p.stderr and "--insecure-router-links" in p.stderr
    assert not (tmp_path / "s").exists()
    run_cli([*argv, "--router", "a", "--router", "b", "--insecure-router-links"])
    run_cli(
        [
            "secrets",
            str(tmp_path / "t"),
            "--scenario",
            "collaborative",
            "--tls",
            "--router",
            "a",
            "--router",
            "b",
        ]
    )


def test_linked_tls_routers_carry_the_swarm_and_check_each_others_names(tmp_path: Path):
    """Two routers, linked over mutual TLS (each a user of the other, its login and its
    certificate's name checked): the world behind one, agent1 behind the other, each gets
    what the ACL lets it; agent1 still cannot put agent2's report."""
    d = tmp_path / "s"
    run_cli(
        [
            *("secrets", str(d), "--scenario", "collaborative", "--swarm", "two", "--tls"),
            *("--router", "a", "--router", "b"),
        ]
    )
    ea, eb = (f"tls/127.0.0.1:{free_port()}" for _ in range(2))
    ra = _router(d / "router-a.json5", ea, tmp_path / "a.log")
    rb = _router(d / "router-b.json5", eb, tmp_path / "b.log", "--connect", ea)
    sessions: list[zenoh.Session] = []
    try:
        # a session delivers its own puts to its own subscribers: each side listens on one
        # session and puts from another
        w_sub, w_pub = (_open_retry(ea, d / "world.json5") for _ in range(2))
        a_sub, a_pub = (_open_retry(eb, d / "agent-agent1.json5") for _ in range(2))
        sessions += [w_sub, w_pub, a_sub, a_pub]
        heard: list[str] = []
        obs: list[str] = []
        w_sub.declare_subscriber("isapf/two/**", lambda x: heard.append(str(x.key_expr)))
        a_sub.declare_subscriber("isapf/two/**", lambda x: obs.append(str(x.key_expr)))
        deadline = time.monotonic() + 20
        rep, ob = "isapf/two/agent/agent1/report", "isapf/two/agent/agent1/obs"
        while time.monotonic() < deadline and not (rep in heard and ob in obs):
            a_pub.put("isapf/two/agent/agent1/report", b"r")
            a_pub.put("isapf/two/agent/agent2/report", b"forged")
            w_pub.put("isapf/two/agent/agent1/obs", b"o")
            w_pub.put("isapf/two/world/truth", b"t")
            time.sleep(0.3)
        time.sleep(0.5)
        # the world receives everything but the forgery; agent1 its own obs only
        assert set(heard) == {rep, ob, "isapf/two/world/truth"}, set(heard)
        assert set(obs) == {ob}, set(obs)
    finally:
        for sess in sessions:
            sess.close()
        for r in (rb, ra):
            r.terminate()
            r.wait(10)


# -- limits and hygiene ----------------------------------------------------------------------------


def test_every_config_limits_message_size_and_an_oversized_message_is_dropped_at_the_router(
    tmp_path: Path,
):
    """Every file of `isapf secrets` sets max_message_size (a few MiB, above the run's
    largest message: the result); a message above it, on a key its sender may put, is
    dropped at the router and counted there, and the link carries on."""
    from isapf.router import log_counts
    from isapf.zconfig import MAX_MESSAGE_SIZE

    d = _secrets(tmp_path, swarm="big")
    for f in d.glob("*.json5"):
        link = json.loads(f.read_text())["transport"]["link"]
        assert link["rx"]["max_message_size"] == MAX_MESSAGE_SIZE, f
    ep = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / "router.log"
    r = _router(d / "router.json5", ep, log)
    world = _open_retry(ep, d / "world.json5")
    # the sender takes its own (an attacker's client has no limit on what it sends)
    cfg = client_config([ep], config_file=str(d / "agent-agent1.json5"))
    cfg.insert_json5("transport/link/rx/max_message_size", str(1 << 30))
    agent = zenoh.open(cfg)
    got: list[int] = []
    try:
        sub = world.declare_subscriber(
            "isapf/big/agent/agent1/report", lambda s: got.append(len(s.payload))
        )
        time.sleep(0.5)
        key = "isapf/big/agent/agent1/report"
        block = zenoh.CongestionControl.BLOCK
        agent.put(key, b"x" * (MAX_MESSAGE_SIZE + (1 << 20)), congestion_control=block)
        agent.put(key, b"y" * (MAX_MESSAGE_SIZE - (64 << 10)), congestion_control=block)
        agent.put(key, b"small", congestion_control=block)
        deadline = time.monotonic() + 10
        while len(got) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(0.5)
        assert got == [MAX_MESSAGE_SIZE - (64 << 10), 5]  # the oversized one never arrived
        deadline = time.monotonic() + 10
        while (log_counts(log) or {}).get("oversized", 0) < 1 and time.monotonic() < deadline:
            time.sleep(0.2)
        counts = log_counts(log)
        assert counts == {"acl_denied": 0, "oversized": 1}, counts
        sub.undeclare()
    finally:
        agent.close()
        world.close()
        r.terminate()
        r.wait(10)


def test_router_log_keeps_passwords_out_and_rate_limits_denials(tmp_path: Path):
    """RUST_LOG=debug prints the router's whole config: the log filter blanks its password
    and the dictionary's out. A flood of denials is counted exactly, not logged line by line."""
    from isapf.router import BURST, DENIED, log_counts

    d = _secrets(tmp_path, swarm="flood")
    ep = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / "router.log"
    env = {
        **__import__("os").environ,
        "RUST_LOG": f"debug,{'zenoh::net::routing::interceptor'}=trace",
    }
    r = subprocess.Popen(
        [*ISAPF, "router", "--listen", ep, "--zenoh-config", str(d / "router.json5")],
        stdout=subprocess.DEVNULL,
        stderr=open(log, "w"),  # noqa: SIM115
        env=env,
    )
    assert wait_port("127.0.0.1", int(ep.rsplit(":", 1)[1]), 30)
    n = 300
    try:
        agent = _open_retry(ep, d / "agent-agent1.json5")
        world = _open_retry(ep, d / "world.json5")
        sub = world.declare_subscriber("isapf/flood/**", lambda s: None)
        time.sleep(0.5)
        for i in range(n):  # agent2's report: not agent1's to put
            agent.put("isapf/flood/agent/agent2/report", b"forged %d" % i)
        deadline = time.monotonic() + 15
        while (log_counts(log) or {}).get("acl_denied", 0) < n and time.monotonic() < deadline:
            time.sleep(0.2)
        sub.undeclare()
        agent.close()
        world.close()
    finally:
        r.terminate()
        r.wait(10)
    text = log.read_text()
    assert "Config:" in text and "usrpwd" in text.lower()  # debug did print the config ...
    pw = [line.split(":", 1)[1] for line in (d / "passwords.txt").read_text().split()]
    assert not [p for p in pw if p in text]  # ... without a password of it
    assert (log_counts(log) or {})["acl_denied"] == n
    assert text.count(DENIED) <= 2 * BURST  # the flood was counted, not written


def test_a_router_beyond_loopback_without_an_acl_warns(tmp_path: Path):
    port = free_port("0.0.0.0")
    log = tmp_path / "router.log"
    r = _router_plain(f"tcp/0.0.0.0:{port}", log)
    try:
        deadline = time.monotonic() + 20
        while "listening" not in log.read_text() and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        r.terminate()
        r.wait(10)
    assert "WARNING" in log.read_text() and "without an ACL" in log.read_text()
    log2 = tmp_path / "router2.log"
    r = _router_plain(f"tcp/127.0.0.1:{free_port()}", log2)
    try:
        deadline = time.monotonic() + 20
        while "listening" not in log2.read_text() and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        r.terminate()
        r.wait(10)
    assert "WARNING" not in log2.read_text()


def _router_plain(ep: str, log: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [*ISAPF, "router", "--listen", ep],
        stdout=subprocess.DEVNULL,
        stderr=open(log, "w"),
    )


def test_no_password_on_the_command_line(tmp_path: Path):
    p = run_cli(["ctl", "status", "--password", "hunter2", "--timeout", "0.1"], check=False)
    assert p.returncode == 2 and "--password-file" in p.stderr and "Traceback" not in p.stderr
    p = run_cli(["ctl", "status", "--password-file", str(tmp_path / "none")], check=False)
    assert p.returncode == 2 and "none" in p.stderr and "Traceback" not in p.stderr
    # a password from a file reaches the login: a wrong one is refused by a secured router
    d = _secrets(tmp_path, swarm="pw")
    ep = f"tcp/127.0.0.1:{free_port()}"
    r = _router(d / "router.json5", ep, tmp_path / "router.log")
    try:
        pw = json.loads((d / "observer.json5").read_text())["transport"]["auth"]["usrpwd"]
        f = tmp_path / "pw.txt"
        f.write_text(pw["password"] + "\n")
        base = ["ctl", "status", "--connect", ep, "--swarm", "pw", "--user", "observer"]
        ok = run_cli([*base, "--password-file", str(f), "--timeout", "1"], check=False)
        assert "no world answered" in ok.stderr, ok.stderr  # it got in; nobody answers
        f.write_text("wrong\n")
        bad = run_cli([*base, "--password-file", str(f), "--timeout", "1"], check=False)
        assert bad.returncode != 0 and "no world answered" not in bad.stderr, bad.stderr
    finally:
        r.terminate()
        r.wait(10)


# -- a whole secured run, watched and attacked with agent1's credentials ------------------------


class Snoop:
    """agent1's credentials, subscribed to isapf/** for the whole run, forging what only the
    world or agent2 may send (well-formed, for the step it reads off agent1's own obs)."""

    def __init__(self, ep: str, file: Path, swarm: str) -> None:
        self.keys = Keys(swarm)
        self.got: list[str] = []
        self.forged = 0
        self.stop = threading.Event()
        self.q: queue.SimpleQueue[tuple[int, str]] = queue.SimpleQueue()
        self.config: dict[str, Any] = {}  # what each config query returned
        self.oversized = 0
        self.big_query: list[Any] = []
        self.session = _open_retry(ep, file)
        # forgeries go out of a second session: a session delivers its own puts to its own
        # subscribers without the router, which would blur what the router let through
        self.forger = _open_retry(ep, file)
        self.sub = self.session.declare_subscriber(self.keys.all, self._on)
        self.worker = threading.Thread(target=self._forge, daemon=True)
        self.worker.start()

    def _on(self, s: zenoh.Sample) -> None:
        k = str(s.key_expr)
        self.got.append(k)
        if k == self.keys.obs("agent1"):
            m = decode(s.payload.to_bytes(), "obs")
            self.q.put((m["step"], m["run"]))

    def _ask_config(self) -> None:
        """The run's configuration as agent1 can get it: its own only, and never the seed."""
        p = self.keys.prefix
        for sel in (
            "world/config",
            "world/config?id=agent2",
            "world/config/agent2",
            "world/config/agent1",
        ):
            self.config[sel] = [
                decode(r.ok.payload.to_bytes(), "config")
                for r in self.forger.get(f"{p}/{sel}", timeout=2.0)
                if r.ok is not None
            ]

    def _forge(self) -> None:
        p, n = self.keys.prefix, 0
        while not self.stop.is_set():
            try:
                t, run = self.q.get(timeout=0.2)
            except queue.Empty:
                continue
            n += 1
            if n == 1:
                self._ask_config()
            if n == 3:  # a query body above the world's cap, on a key agent1 may ask
                body = b'{"x": "' + b"x" * (128 << 10) + b'"}'
                self.big_query = list(
                    self.forger.get(self.keys.ctl("status"), payload=body, timeout=2.0)
                )
            if n == 5:  # a message above the router's limit, on agent1's own report key
                big = b"\x00" * (MAX_MESSAGE_SIZE + (1 << 20))
                self.forger.put(
                    self.keys.report("agent1"),
                    big,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
                self.oversized += 1
            if n == 7:  # a hello for agent2: on agent1's own key (refused by the world, which
                # reads the id off the key), and on agent2's (denied at the router)
                hello = {"type": "hello", "role": "agent", "id": "agent2", "pid": 4242,
                         "host": "forger", "incarnation": 99}  # fmt: skip
                self.forger.put(f"{p}/hello/agent/agent1", encode(hello))
                self.forger.put(f"{p}/hello/agent/agent2", encode(hello))
                self.forged += 2
            rep = {
                "type": "report",
                "id": "agent2",
                "step": t,
                "run": run,
                "est": [1.0, 1.0],
                "var": 0.01,
                "u": [0.5, 0.5],
                "wp": 1,
                "done": True,
                "done_step": t,
                "beacon": {"pos": [1.0, 1.0], "var": 0.01, "info": [1.0, 0.0, 1.0]},
            }
            obs = {
                "type": "obs",
                "id": "agent2",
                "step": t + 1,
                "run": run,
                "links": [{"tx": "N1", "kind": "anchor", "rss": -20.0, "pos": [0.0, 0.0]}],
            }
            fault = {"type": "fault", "fault_id": "f1", "kind": "partition", "duration_s": 5.0}
            result = {"type": "result", "summary": {"steps": 1, "completed": True}}
            for key, m in (
                (self.keys.report("agent2"), rep),
                (self.keys.obs("agent2"), obs),
                (f"{p}/fault/agent/agent2", fault),
                (f"{p}/fault/world/world", fault),
                (self.keys.result, result),
            ):
                self.forger.put(key, encode(m))
                self.forged += 1
            if n % 25 == 1:  # a ctl stop now and then: only the recorder may ask it
                replies = list(self.forger.get(self.keys.ctl("stop"), timeout=1.0))
                assert not [r for r in replies if r.ok is not None], "ctl stop answered"
                self.forged += 1
                # ... and agent2's or the launcher's fault acknowledgement: not agent1's keys
                for who in ("agent2", "launcher"):
                    body = json.dumps({"id": "f1", "ok": True}).encode()
                    replies = list(
                        self.forger.get(self.keys.fault_ack(who), payload=body, timeout=1.0)
                    )
                    assert not replies, f"fault_ack/{who} answered agent1"
                    self.forged += 1

    def close(self) -> None:
        self.stop.set()
        self.worker.join(10)
        self.sub.undeclare()
        self.session.close()
        self.forger.close()


@pytest.mark.slow
def test_secured_run_hides_truth_and_drops_forgeries_from_agent1(tmp_path: Path):
    common = ["collaborative", "--zis", "0.4", "--seed", "3", "--max-steps", "400", "--no-plots"]
    run_cli(["run", *common, "--engine", "inprocess", "--quiet", "--out", str(tmp_path / "ip")])
    ref = summary(tmp_path / "ip")

    sw = swarm_name("secure")
    ep = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "sec"
    log = open(tmp_path / "run.log", "w")  # noqa: SIM115
    argv = [*common, "--secure", "--listen", ep, "--swarm", sw, "--quiet", "--rmse-samples", "0"]
    run = subprocess.Popen(
        [*ISAPF, "run", *argv, "--out", str(out)],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    snoop = None
    try:
        creds = out / "secrets" / "agent-agent1.json5"
        deadline = time.monotonic() + 60
        while not creds.exists():  # the launcher writes them before starting the router
            assert run.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        time.sleep(0.2)
        snoop = Snoop(ep, creds, sw)
        assert run.wait(600) == 0, (tmp_path / "run.log").read_text()[-3000:]
    finally:
        if snoop is not None:
            snoop.close()
        if run.poll() is None:
            kill_tree(run.pid)
        log.close()
    s = summary(out)
    keys = Keys(sw)
    got = set(snoop.got)
    # it was there for the whole run: agent1's obs of (nearly) every step reached it
    assert snoop.got.count(keys.obs("agent1")) >= s["steps"] - 5
    # ... and nothing of the world's truth, results, events, other agents or anchors
    assert keys.truth not in got and keys.result not in got and keys.event not in got
    assert keys.obs("agent2") not in got
    assert got == {keys.obs("agent1")}, got
    # what it forged did not reach the swarm: the secured result is the in-process engine's
    assert snoop.forged > 100
    assert s["truth_digest"] == ref["truth_digest"]
    assert s["steps"] == ref["steps"] and s["completed"] == ref["completed"]
    assert s["events"].get("fault_start", 0) == 0 and s["executed_faults"] == []
    # the router denied them, and says so
    assert s["secured"]["acl"] == "default-deny" and s["secured"]["tls"] is False
    assert s["secured"]["acl_denied"] >= snoop.forged
    # agent1 gets no seed and no other node's configuration: only its own, on its own key
    assert snoop.config["world/config"] == [], "the run's config answered agent1"
    assert snoop.config["world/config?id=agent2"] == []
    assert snoop.config["world/config/agent2"] == [], "agent2's config answered agent1"
    (own,) = snoop.config["world/config/agent1"]
    assert "seed" not in own and "seed" not in own["options"], own.keys()
    assert "resume" not in own or own["resume"]["id"] == "agent1"
    # the oversized message was dropped at the router (counted there), never reached the world
    assert snoop.oversized == 1 and s["secured"]["oversized"] >= 1
    assert "too_large" not in s["malformed"], s["malformed"]
    # the query body above the world's cap was refused before it was parsed, and counted
    assert [r.ok for r in snoop.big_query] == [None] and snoop.big_query[0].err is not None
    # ... and the hello forged for agent2 on agent1's own key was refused and counted
    assert s["malformed_by_node"]["world"] == {"query_too_large": 1, "wrong_sender": 1}, s[
        "malformed_by_node"
    ]
    assert {n["id"] for n in s["nodes"] if n["role"] == "agent"} == {"agent1", "agent2"}
    # the run's directory, its logs and its secrets are its owner's only
    assert stat.S_IMODE(out.stat().st_mode) == 0o700
    assert stat.S_IMODE((out / "secrets").stat().st_mode) == 0o700
    assert stat.S_IMODE((out / "logs").stat().st_mode) == 0o700
    for f in (out / "logs").iterdir():
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f


@pytest.mark.slow
def test_a_secured_run_with_a_slow_agent_misses_no_step(tmp_path: Path):
    """The slow agent's `busy` heartbeat is allowed (the ACL is generated from the protocol):
    no step missed, no denial, the in-process engine's digest."""
    plan = Path(__file__).resolve().parents[1] / "examples" / "faults" / "slow.toml"
    common = ["collaborative", "--zis", "0.4", "--seed", "1", "--faults", str(plan), "--no-plots"]
    run_cli(["run", *common, "--engine", "inprocess", "--quiet", "--out", str(tmp_path / "ip")])
    run_cli(["run", *common, "--secure", "--quiet", "--out", str(tmp_path / "sec")], timeout=600)
    s, ref = summary(tmp_path / "sec"), summary(tmp_path / "ip")
    assert s["events"].get("missed_step", 0) == 0, s["events"]
    assert all(v == 0 for v in s["missed_by_agent"].values()), s["missed_by_agent"]
    assert s["secured"]["acl_denied"] == 0
    assert s["truth_digest"] == ref["truth_digest"]


@pytest.mark.slow
def test_secured_tls_run_gives_the_inprocess_digest(tmp_path: Path):
    common = ["collaborative", "--zis", "0.4", "--seed", "2", "--max-steps", "200", "--no-plots"]
    run_cli(["run", *common, "--engine", "inprocess", "--quiet", "--out", str(tmp_path / "ip")])
    run_cli(["run", *common, "--secure", "--tls", "--quiet", "--out", str(tmp_path / "tls")])
    s = summary(tmp_path / "tls")
    assert s["truth_digest"] == summary(tmp_path / "ip")["truth_digest"]
    assert s["secured"]["tls"] is True and s["secured"]["acl_denied"] == 0
    assert s["endpoint"].startswith("tls/")


def test_run_secure_flags_bad_input_exit_2(tmp_path: Path):
    p = run_cli(["run", "collaborative", "--tls", "--out", str(tmp_path / "x")], check=False)
    assert p.returncode == 2 and "--tls" in p.stderr
    argv = ["run", "collaborative", "--secure", "--connect", "tcp/127.0.0.1:1", "--out"]
    p = run_cli([*argv, str(tmp_path / "y")], check=False)
    assert p.returncode == 2 and "--secure" in p.stderr


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
