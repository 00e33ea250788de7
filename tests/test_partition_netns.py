"""A partition at the network level: one agent runs in its own network namespace, joined to
the host (where the router, the world, the anchors and the other agent run) by a veth pair;
iptables inside the namespace drops all its traffic for a few seconds. The node's code knows
nothing of it (unlike the `partition` fault, which its shell applies to itself).

The swarm must notice (node_lost, through the transport lease), go on without it (lockstep
does not stall), and take it back when the link returns (node_recovered); the mission then
completes. Needs root, `ip` and `iptables` (Debian: iproute2, iptables); skips otherwise.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from swarm_util import ISAPF, summary, swarm_name, wait_gone

pytestmark = pytest.mark.netns

BLOCK_S = 4.0  # > the 2.5 s transport lease
LEASE_MS = 2500


@pytest.fixture(scope="module")
def netns_ok() -> None:
    from isapf import netns

    why = netns.unavailable()
    if why:
        pytest.skip(why)


def _status(ep: str, sw: str) -> dict | None:
    p = subprocess.run(
        [*ISAPF, "ctl", "status", "--connect", ep, "--swarm", sw, "--timeout", "1"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    return json.loads(p.stdout) if p.returncode == 0 else None


def test_iptables_partition_is_noticed_survived_and_healed(netns_ok: None, tmp_path: Path):
    from isapf import netns
    from isapf.record import read_run
    from isapf.zsession import free_port

    procs: list[subprocess.Popen] = []
    logs = tmp_path / "logs"
    logs.mkdir()

    def start(name: str, argv: list[str]) -> subprocess.Popen:
        f = open(logs / f"{name}.log", "w")  # noqa: SIM115 - the child holds it
        p = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        f.close()
        procs.append(p)
        return p

    sw = swarm_name("netns")
    out = tmp_path / "run"
    # the collaborative scenario with agent1 crossing the square six times (~2,000 steps), so
    # that it is still on its mission when agent2 is cut off, however fast the swarm runs
    import isapf

    text = (Path(isapf.__file__).parent / "scenarios" / "collaborative.toml").read_text()
    legs = "[37.0, 20.0], [4.0, 22.0], " * 5 + "[37.0, 20.0], [20.0, 6.0]"
    long = text.replace("waypoints = [[37.0, 20.0], [20.0, 6.0]]", f"waypoints = [{legs}]")
    assert long != text
    scen = tmp_path / "long.toml"
    scen.write_text(long)
    with netns.NetNS.create() as ns:
        try:
            ep = f"tcp/{ns.host_ip}:{free_port(ns.host_ip)}"
            common = ["--connect", ep, "--swarm", sw, "--lease-ms", str(LEASE_MS)]
            start("router", [*ISAPF, "router", "--listen", ep, "--lease-ms", str(LEASE_MS)])
            time.sleep(0.5)
            world = start(
                "world",
                [
                    *ISAPF,
                    "world",
                    str(scen),
                    *common,
                    "--zis",
                    "0.0",
                    "--seed",
                    "3",
                    "--max-steps",
                    "6000",
                    "--out",
                    str(out),
                    "--no-plots",
                ],
            )
            for a in ("N1", "N2", "N3", "N4", "N5"):
                start(f"anchor-{a}", [*ISAPF, "anchor", "--id", a, *common])
            start("agent1", [*ISAPF, "agent", "--id", "agent1", *common])
            # agent2 lives in the namespace: all its traffic crosses the veth pair
            start(
                "agent2", ns.exec_argv([sys.executable, "-m", "agent", "--id", "agent2", *common])
            )

            deadline = time.monotonic() + 90
            st = None
            while time.monotonic() < deadline and world.poll() is None:
                st = _status(ep, sw)
                if st and st.get("state") == "running" and st["step"] >= 30:
                    break
                time.sleep(0.05)
            assert st and st["step"] >= 30, f"the mission did not start: {st}"
            t_block = time.time()
            ns.block()
            time.sleep(BLOCK_S)
            ns.unblock()
            t_unblock = time.time()
            world.wait(timeout=240)
            assert world.returncode == 0, (logs / "world.log").read_text()[-3000:]
        finally:
            for p in procs:
                if p.poll() is None:
                    p.terminate()
            left = wait_gone([p.pid for p in procs], 15)
            for pid in left:
                subprocess.run(["kill", "-9", str(pid)], check=False)
    assert ns.name not in netns.leftovers()

    s = summary(out)
    rec = read_run(out)
    ev = {k: [e for e in rec.events if e["kind"] == k and e.get("node") == "agent2"] for k in (
        "node_lost", "node_recovered", "missed_step")}  # fmt: skip
    # noticed: through the lease (the node's process never knew it was cut off)
    assert len(ev["node_lost"]) == 1, rec.events
    lost = ev["node_lost"][0]
    detect = lost["t"] - t_block
    assert 0.5 < detect < LEASE_MS / 1000 + 3.0, detect
    # survived: the world went on without it (lockstep did not stall), agent2 held still,
    # and the other agent was never held up by the black-holed link (no missed step)
    assert not [e for e in rec.events if e["kind"] == "missed_step" and e["node"] != "agent2"]
    assert s["events"].get("router_lost", 0) == 0
    (back,) = ev["node_recovered"]
    assert back["step"] - lost["step"] > 20
    k1, k2 = rec.agent_ids.index("agent1"), rec.agent_ids.index("agent2")
    # the other agent reported at every step of the outage and moved on with its mission
    # (which it was still on when agent2 was lost; it may finish during the outage)
    d1 = rec.done[lost["step"] : back["step"], k1]
    assert not np.isnan(d1).any() and d1[0] == 0.0
    end = lost["step"] + (int(np.argmax(d1 == 1.0)) if (d1 == 1.0).any() else len(d1))
    steps1 = np.linalg.norm(np.diff(rec.truth[lost["step"] : end + 1, k1], axis=0), axis=-1)
    assert np.all(steps1 > 0.0) and steps1.sum() > 0.5  # its commands applied at every step
    tr = rec.truth[lost["step"] + 1 : back["step"] + 1, k2]
    assert np.all(tr == tr[0])
    # healed: back after the link returned, reporting again, the mission completes
    heal = back["t"] - t_unblock
    assert -0.5 < heal < 10.0, heal
    assert s["completed"], s["agents"]
    assert not np.isnan(rec.est[back["step"] + 5 : back["step"] + 50, k2]).any()
    assert rec.complete and not np.isnan(rec.truth[: rec.steps + 1]).any()
    print(
        f"netns partition: detected in {detect:.2f} s, healed {heal:.2f} s after the link came back"
    )
