"""The secured router's ACL, role by role and message by message (SECURITY.md).

The ACL is generated from the protocol's table (`protocol.MESSAGES`: senders, receivers,
askers) and `acl.QUERYABLES`. Here every login of a scenario's swarm is walked through the
whole table on a real router: it puts every message type on its own key and on another
node's, subscribes to everything while the world puts every message type, asks every
queryable, declares a queryable of its own and liveliness tokens. What its row allows
passes; everything else is not delivered, and the router counts exactly those denials.
"""

from __future__ import annotations

import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh
from swarm_util import ISAPF, run_cli

from isapf import acl, protocol
from isapf.router import log_counts
from isapf.zsession import client_config, free_port, wait_port

SWARM = "acl"
P = f"isapf/{SWARM}"
#: (login file stem, role, id, another node's id of the same kind)
LOGINS = [
    ("world", "world", "world", "world"),
    ("recorder", "recorder", "recorder", "agent2"),
    ("observer", "observer", "observer", "agent2"),
    ("viewer", "viewer", "viewer", "agent2"),
    ("operator", "operator", "operator", "agent2"),
    ("anchor-N1", "anchor", "N1", "N2"),
    ("agent-agent1", "agent", "agent1", "agent2"),
]
CTL_VERBS = ("status", "pause", "resume", "stop", "waypoints", "fault", "fault_check")


def test_every_message_type_has_a_route_and_the_acl_follows_it():
    """protocol.ROUTES covers MESSAGES; an agent may put exactly its hello, report and busy
    (the heartbeat a slow agent sends: missing from the hand-written ACL, it was denied)."""
    assert set(protocol.ROUTES) == set(protocol.MESSAGES)
    for t, m in protocol.MESSAGES.items():
        assert m.senders, t
        assert set(m.senders + m.receivers + m.askers) <= set(protocol.ROLES), t
    node = acl.Node("agent", "agent1", "agent-agent1", "pw")
    g = acl.grants(node, P, control=True)
    assert g["put"] == [
        f"{P}/hello/agent/agent1",
        f"{P}/agent/agent1/report",
        f"{P}/agent/agent1/busy",
    ]
    assert f"{P}/world/config/agent1" in g["query"]
    assert not [k for k in g["query"] if k.endswith("/world/config")]  # not the bare one
    viewer = acl.grants(acl.Node("viewer", "viewer", "viewer", "pw"), P, control=True)
    operator = acl.grants(acl.Node("operator", "operator", "operator", "pw"), P, control=False)
    assert f"{P}/ctl/*" not in viewer["query"] and f"{P}/ctl/stop" not in viewer["query"]
    assert f"{P}/ctl/*" in operator["query"]


# -- the walk on a real router ------------------------------------------------------------------


def _inst(pattern: str, role: str, nid: str) -> str:
    return f"{P}/" + pattern.replace("<role>", role).replace("<id>", nid)


def _own(login_role: str) -> bool:
    return login_role in acl.OWN_ROLES


@dataclass
class Expect:
    """A login's row of the table: what it may put, receive and ask."""

    role: str  # the login's role (viewer, operator: observers)
    nid: str
    other: str
    control: bool = True
    puts: dict[str, bool] = field(default_factory=dict)  # key -> allowed
    receives: dict[str, bool] = field(default_factory=dict)
    queries: dict[str, bool] = field(default_factory=dict)

    def __post_init__(self) -> None:
        pr = "observer" if self.role in acl.OBSERVER_LOGINS else self.role
        world = self.role == "world"
        ctl = self.role == "operator" or (self.role == "observer" and self.control)
        other_role = self.role if _own(self.role) else "agent"
        for m in protocol.MESSAGES.values():
            mine = _inst(m.key, self.role if _own(self.role) else other_role, self.nid)
            theirs = _inst(m.key, other_role, self.other)
            for key, is_own in ((mine, True), (theirs, False)):
                ok_key = is_own or not _own(self.role)
                self.puts[key] = world or (pr in m.senders and _own(self.role) and is_own)
                self.receives[key] = world or (pr in m.receivers and ok_key)
                if m.askers or m.key.startswith("world/config"):
                    self.queries[key] = world or (pr in m.askers and ok_key)
        asks = {
            "world/config": pr in ("recorder", "observer"),
            "ctl/fault_ack/launcher": pr == "recorder",
            f"ctl/fault_ack/{self.nid}": _own(self.role),
            f"ctl/fault_ack/{self.other}": False,
        }
        for v in CTL_VERBS:
            asks[f"ctl/{v}"] = (
                ctl
                or (v == "status" and pr in ("agent", "recorder", "observer"))
                or (v == "fault_check" and pr in ("agent", "anchor"))
                or (v == "stop" and pr == "recorder")
            )
        for k, ok in asks.items():
            self.queries[f"{P}/{k}"] = world or ok


class Router:
    def __init__(self, tmp: Path) -> None:
        self.dir = tmp / "secrets"
        run_cli(["secrets", str(self.dir), "--scenario", "collaborative", "--swarm", SWARM])
        self.ep = f"tcp/127.0.0.1:{free_port()}"
        self.log = tmp / "router.log"
        self.proc = subprocess.Popen(
            [
                *ISAPF,
                "router",
                "--listen",
                self.ep,
                "--zenoh-config",
                str(self.dir / "router.json5"),
            ],
            stdout=subprocess.DEVNULL,
            stderr=open(self.log, "w"),  # noqa: SIM115
        )
        host, port = self.ep.split("/", 1)[1].rsplit(":", 1)
        assert wait_port(host, int(port), 30), self.log.read_text()

    def session(self, login: str) -> zenoh.Session:
        deadline = time.monotonic() + 30
        while True:
            try:
                return zenoh.open(
                    client_config([self.ep], config_file=str(self.dir / f"{login}.json5"))
                )
            except zenoh.ZError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)

    def denied(self) -> int:
        """The router's denial count once it is up to date (unchanged over 2.5 s)."""
        last, since = -1, time.monotonic()
        while True:
            c = (log_counts(self.log) or {}).get("acl_denied", 0)
            if c != last:
                last, since = c, time.monotonic()
            elif time.monotonic() - since > 2.5:
                return c
            time.sleep(0.25)

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(10)


def _payload(t: str) -> bytes:
    return protocol.encode({"type": t})


def _walk(r: Router, login: str, e: Expect) -> tuple[dict[str, Any], int]:
    """Every operation of the table for one login; what passed, and how many must be denied."""
    got: dict[str, Any] = {}
    sink = r.session("world")
    me = r.session(login)
    world_out = r.session("world")  # the world's puts come from a session other than the sink
    denied = 0
    try:
        time.sleep(0.3)
        # puts: the world (another session) listens to everything
        heard: list[str] = []
        sub = sink.declare_subscriber(f"{P}/**", lambda s: heard.append(str(s.key_expr)))
        time.sleep(0.5)
        for key in e.puts:
            me.put(key, _payload("hello"), congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(1.0)
        sub.undeclare()
        got["puts"] = {k: k in heard for k in e.puts}
        denied += sum(not ok for ok in e.puts.values())
        # receives: the login subscribes to everything, the world puts every message
        rec: list[str] = []
        msub = me.declare_subscriber(f"{P}/**", lambda s: rec.append(str(s.key_expr)))
        time.sleep(0.5)
        for key in e.receives:
            world_out.put(key, _payload("obs"), congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(1.0)
        msub.undeclare()
        got["receives"] = {k: k in rec for k in e.receives}
        denied += sum(not ok for ok in e.receives.values())
        # queries: the world answers everything
        q = sink.declare_queryable(f"{P}/**", lambda qr: qr.reply(qr.key_expr, b"ok"))
        time.sleep(0.5)
        pending = {k: me.get(k, timeout=1.5) for k in e.queries}
        got["queries"] = {k: any(x.ok is not None for x in h) for k, h in pending.items()}
        q.undeclare()
        denied += sum(not ok for ok in e.queries.values())
        # replies: a queryable of the login's own, asked by the world
        if e.role != "world":
            mine = me.declare_queryable(f"{P}/ctl/status", lambda qr: qr.reply(qr.key_expr, b"me"))
            time.sleep(0.5)
            got["replies"] = [
                x for x in sink.get(f"{P}/ctl/status", timeout=1.0) if x.ok is not None
            ]
            mine.undeclare()
            denied += 1
        # liveliness: its own token and another node's
        own_tok = f"{P}/alive/{e.role}/{e.nid}" if _own(e.role) else f"{P}/alive/observer/x"
        other_tok = f"{P}/alive/agent/{e.other}"
        toks = [me.liveliness().declare_token(k) for k in (own_tok, other_tok)]
        time.sleep(0.5)
        alive = {
            str(x.ok.key_expr) for x in sink.liveliness().get(f"{P}/alive/**", timeout=1.0) if x.ok
        }
        got["alive"] = alive
        for t in toks:
            t.undeclare()
        if e.role != "world":
            denied += 1 if _own(e.role) else 2
    finally:
        for s in (me, sink, world_out):
            s.close()
    return got, denied


@pytest.mark.slow
def test_each_role_passes_what_its_row_allows_and_nothing_else(tmp_path: Path):
    r = Router(tmp_path)
    try:
        for login, role, nid, other in LOGINS:
            e = Expect(role, nid, other)
            before = r.denied()
            got, must = _walk(r, login, e)
            after = r.denied()
            for kind in ("puts", "receives", "queries"):
                want = getattr(e, kind)
                wrong = {k: (want[k], got[kind][k]) for k in want if want[k] != got[kind][k]}
                assert not wrong, f"{login} {kind} (allowed, passed): {wrong}"
            if role != "world":
                assert got["replies"] == [], f"{login}'s queryable answered the world"
                own_tok = f"{P}/alive/{role}/{nid}"
                assert got["alive"] == ({own_tok} if _own(role) else set()), (login, got["alive"])
            # every denied operation was counted by the router, and nothing else was denied
            assert after - before == must, f"{login}: {after - before} denials, not {must}"
            print(
                f"{login}: {sum(e.puts.values())} puts, {sum(e.receives.values())} receives, "
                f"{sum(e.queries.values())} queries allowed; {must} denied, router counted "
                f"{after - before}"
            )
    finally:
        r.close()
