"""A secured swarm across two hosts: two network namespaces on one veth wire, a router in
each, linked (`isapf router --connect`), mutual TLS and the ACL of `isapf secrets --router a
--router b --tls`. The world and the anchors join the router of host A, the agents the
router of host B: every obs and report crosses the link between the routers.

- the run's truth digest equals the in-process engine's;
- iptables on host B cuts the link between the routers for a few seconds: the world notices
  both agents lost (transport lease), goes on without them (lockstep does not stall, they
  hold still), takes them back when the link returns, and the mission completes.
Needs root, `ip` and `iptables`; skips otherwise.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from swarm_util import ISAPF, run_cli, summary, swarm_name, wait_gone

pytestmark = pytest.mark.netns

LEASE_MS = 2500
BLOCK_S = 8.0  # > the lease + two step timeouts (2 s)
PORT = 7447
ANCHORS = ("N1", "N2", "N3", "N4", "N5")
AGENTS = ("agent1", "agent2")


@pytest.fixture(scope="module")
def netns_ok() -> None:
    from isapf import netns

    why = netns.unavailable()
    if why:
        pytest.skip(why)


def _two_host_swarm(
    tmp: Path, scen: str, run_args: list[str], during: Callable[..., None] | None = None
) -> Path:
    """Run the scenario across two namespaced hosts; `during(ns_a, ns_b, status)` is called
    once the mission runs. Returns the run directory (written by the world)."""
    from isapf import netns

    procs: list[subprocess.Popen] = []
    logs = tmp / "logs"
    logs.mkdir(parents=True)
    out = tmp / "run"
    sw = swarm_name("hosts")

    def start(ns: netns.NetNS, name: str, argv: list[str]) -> subprocess.Popen:
        f = open(logs / f"{name}.log", "w")  # noqa: SIM115 - the child holds it
        p = subprocess.Popen(
            ns.exec_argv([sys.executable, "-m", "isapf.cli", *argv]),
            stdout=f,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
        )
        f.close()
        procs.append(p)
        return p

    with netns.NetNS.create(veth=False) as a, netns.NetNS.create(veth=False) as b:
        try:
            ip_a, ip_b = netns.link(a, b)
            sec = tmp / "secrets"
            run_cli(
                [
                    "secrets",
                    str(sec),
                    "--scenario",
                    scen,
                    "--swarm",
                    sw,
                    "--tls",
                    "--router",
                    "a",
                    "--router",
                    "b",
                    "--host",
                    ip_a,
                    "--host",
                    ip_b,
                ]
            )
            local = f"tls/127.0.0.1:{PORT}"
            lease = ["--lease-ms", str(LEASE_MS)]
            start(
                a,
                "router-a",
                [
                    "router",
                    "--zenoh-config",
                    str(sec / "router-a.json5"),
                    "--listen",
                    local,
                    "--listen",
                    f"tls/{ip_a}:{PORT}",
                    *lease,
                ],
            )
            start(
                b,
                "router-b",
                [
                    "router",
                    "--zenoh-config",
                    str(sec / "router-b.json5"),
                    "--listen",
                    local,
                    "--connect",
                    f"tls/{ip_a}:{PORT}",
                    *lease,
                ],
            )
            common = ["--connect", local, "--swarm", sw, *lease]

            def creds(user: str) -> list[str]:
                return ["--zenoh-config", str(sec / f"{user}.json5")]

            world = start(
                a,
                "world",
                [
                    "world",
                    scen,
                    *common,
                    *creds("world"),
                    *run_args,
                    "--out",
                    str(out),
                    "--no-plots",
                ],
            )
            for n in ANCHORS:
                start(a, f"anchor-{n}", ["anchor", "--id", n, *common, *creds(f"anchor-{n}")])
            for g in AGENTS:
                start(b, g, ["agent", "--id", g, *common, *creds(f"agent-{g}")])

            def status() -> dict | None:
                p = subprocess.run(
                    [
                        *a.exec_argv([*ISAPF, "ctl", "status", *common, *creds("observer")]),
                        "--timeout",
                        "1",
                    ],
                    capture_output=True,
                    text=True,
                    timeout=30,
                )
                return json.loads(p.stdout) if p.returncode == 0 else None

            if during is not None:
                deadline = time.monotonic() + 120
                st = None
                while time.monotonic() < deadline and world.poll() is None:
                    st = status()
                    if st and st.get("state") == "running" and st["step"] >= 30:
                        break
                    time.sleep(0.05)
                assert st and st["step"] >= 30, (
                    f"the mission did not start: {st}, world exit {world.poll()}\n"
                    + (logs / "world.log").read_text()[-2000:]
                )
                during(a, b, status)
            world.wait(timeout=300)
            assert world.returncode == 0, (logs / "world.log").read_text()[-3000:]
        finally:
            for p in procs:
                if p.poll() is None:
                    p.terminate()
            for pid in wait_gone([p.pid for p in procs], 15):
                subprocess.run(["kill", "-9", str(pid)], check=False)
    assert a.name not in netns.leftovers() and b.name not in netns.leftovers()
    return out


def test_two_hosts_two_linked_routers_give_the_inprocess_digest(netns_ok: None, tmp_path: Path):
    args = ["--zis", "0.4", "--seed", "4", "--max-steps", "300"]
    run_cli(
        [
            "run",
            "collaborative",
            *args,
            "--engine",
            "inprocess",
            "--quiet",
            "--no-plots",
            "--out",
            str(tmp_path / "ip"),
        ]
    )
    out = _two_host_swarm(tmp_path / "hosts", "collaborative", args)
    s = summary(out)
    assert s["truth_digest"] == summary(tmp_path / "ip")["truth_digest"]
    assert s["steps"] == 300 and s["events"].get("node_lost", 0) == 0


@pytest.mark.slow
def test_a_partition_between_the_routers_is_survived(netns_ok: None, tmp_path: Path):
    import isapf
    from isapf.record import read_run

    # agent1 crosses the square six times: still on its mission when the link is cut
    text = (Path(isapf.__file__).parent / "scenarios" / "collaborative.toml").read_text()
    legs = "[37.0, 20.0], [4.0, 22.0], " * 5 + "[37.0, 20.0], [20.0, 6.0]"
    long = text.replace("waypoints = [[37.0, 20.0], [20.0, 6.0]]", f"waypoints = [{legs}]")
    assert long != text
    scen = tmp_path / "long.toml"
    scen.write_text(long)
    times: dict[str, float] = {}

    def cut(a, b, status) -> None:
        times["block"] = time.time()
        b.block()  # host B's side of the wire: the routers' link, nothing else
        time.sleep(BLOCK_S)
        b.unblock()
        times["unblock"] = time.time()

    out = _two_host_swarm(
        tmp_path / "hosts",
        str(scen),
        ["--zis", "0.0", "--seed", "3", "--max-steps", "6000"],
        during=cut,
    )
    s = summary(out)
    rec = read_run(out)
    ev = {
        (k, g): [e for e in rec.events if e["kind"] == k and e.get("node") == g]
        for k in ("node_lost", "node_recovered")
        for g in AGENTS
    }
    for g in AGENTS:
        # noticed through the lease of the routers' link, once; back after the link returned
        assert len(ev["node_lost", g]) == 1, rec.events
        assert len(ev["node_recovered", g]) == 1, rec.events
        lost, back = ev["node_lost", g][0], ev["node_recovered", g][0]
        assert 0.5 < lost["t"] - times["block"] < LEASE_MS / 1000 + 3.0
        assert -0.5 < back["t"] - times["unblock"] < 15.0
        # the world went on (lockstep did not stall): with no agent alive, a step per step
        # timeout, for the ~5 s between the loss and the link's return
        assert back["step"] - lost["step"] >= 2
        k = rec.agent_ids.index(g)
        tr = rec.truth[lost["step"] + 1 : back["step"] + 1, k]
        assert np.all(tr == tr[0])  # cut off, it held still
        assert not np.isnan(rec.est[back["step"] + 5 : back["step"] + 50, k]).any()
    # the anchors share the world's host: never lost; the world's router never went away
    assert not [e for e in rec.events if e["kind"] == "node_lost" and e["node"] in ANCHORS]
    assert s["events"].get("router_lost", 0) == 0
    assert s["completed"], s["agents"]
    assert rec.complete and not np.isnan(rec.truth[: rec.steps + 1]).any()
