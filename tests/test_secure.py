"""A secured swarm (SECURITY.md): `isapf secrets`, the router's default-deny ACL, --secure.

Real routers and real Zenoh clients on loopback: a client without credentials or with wrong
ones is refused at connect; a client holding agent1's credentials and subscribed to
`isapf/**` for a whole secured run receives nothing but agent1's own traffic, and what it
forges (well-formed, for the current step) is not delivered: the run's truth digest is the
in-process engine's and the router counted the denials.
"""

from __future__ import annotations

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

    def _forge(self) -> None:
        p, n = self.keys.prefix, 0
        while not self.stop.is_set():
            try:
                t, run = self.q.get(timeout=0.2)
            except queue.Empty:
                continue
            n += 1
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
    assert stat.S_IMODE((out / "secrets").stat().st_mode) == 0o700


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
