"""The compose deployment for real, with podman: build the image without a registry
(containers/build.sh: a debootstrap base, the project's wheels), run docker-compose.yml with
podman-compose (containers/up.sh), and check the run directory that the world wrote into
the mounted volume: the mission completed, every node ran in a container of its own, and
the ground truth is the in-process engine's (the determinism contract).

Marked `containers`: `make test` leaves it out. Run it with
    .venv/bin/python -m pytest -q -m containers tests/test_containers.py -s
It skips, naming the reason, where podman, podman-compose or debootstrap is missing (apt-get
install -y podman podman-compose debootstrap), without root, or where podman cannot run a
container. The first run builds the base image (debootstrap, 1-3 min); later runs reuse it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
import uuid
from pathlib import Path
from typing import Any

import pytest
from swarm_util import run_cli

from isapf.record import iter_messages
from isapf.scenario import load
from isapf.zsession import free_port

pytestmark = pytest.mark.containers

ROOT = Path(__file__).resolve().parent.parent
BUILD = ROOT / "containers" / "build.sh"
UP = ROOT / "containers" / "up.sh"
BASE = "localhost/isapf-base:bookworm"
IMAGE = "isapf:latest"
TIMES: dict[str, float] = {}


def _env(**kw: str) -> dict[str, str]:
    e = {k: v for k, v in os.environ.items() if not k.startswith("ISAPF_")}
    e["CONTAINERS_CONF"] = os.environ.get(
        "CONTAINERS_CONF", str(ROOT / "containers" / "containers.conf")
    )
    e.update(kw)
    return e


def _run(cmd: list[str], timeout: float, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        cmd, capture_output=True, text=True, timeout=timeout, env=_env(**env), cwd=ROOT
    )


def _missing() -> str | None:
    tools = [t for t in ("podman", "podman-compose", "debootstrap") if shutil.which(t) is None]
    if tools:
        return (
            f"{', '.join(tools)} not installed "
            "(apt-get install -y podman podman-compose debootstrap)"
        )
    if os.geteuid() != 0:
        return "needs root: debootstrap and the rootful podman of containers/README.md"
    return None


@pytest.fixture(scope="module")
def image() -> str:
    """The image of docker-compose.yml, built by containers/build.sh (timed)."""
    reason = _missing()
    if reason:
        pytest.skip(reason)
    t = time.monotonic()
    p = _run(["bash", str(BUILD), "--base-only"], 1200)
    TIMES["base_s"] = time.monotonic() - t
    if p.returncode != 0:
        pytest.skip(f"cannot build the Debian base image here: {(p.stderr or p.stdout)[-800:]}")
    p = _run(["podman", "run", "--rm", "--network=none", BASE, "true"], 120)
    if p.returncode != 0:
        pytest.skip(
            f"podman cannot run containers here (CONTAINERS_CONF={_env()['CONTAINERS_CONF']}; "
            f"containers/containers.conf is what works here): {p.stderr.strip()[-800:]}"
        )
    t = time.monotonic()
    p = _run(["bash", str(BUILD)], 1200)
    TIMES["image_s"] = time.monotonic() - t
    assert p.returncode == 0, f"containers/build.sh failed:\n{p.stdout}\n{p.stderr[-4000:]}"
    print(f"\n{p.stdout}")
    return IMAGE


def _hellos(run_dir: Path) -> dict[tuple[str, str], dict[str, Any]]:
    out: dict[tuple[str, str], dict[str, Any]] = {}
    for _key, m, _t in iter_messages(run_dir):
        if m.get("type") == "hello":
            out[(m["role"], m["id"])] = m
    return out


def _leftovers(project: str) -> list[str]:
    p = _run(
        ["podman", "ps", "-a", "-q", "--filter", f"label=io.podman.compose.project={project}"],
        60,
    )
    return p.stdout.split()


@pytest.mark.timeout(2400)
def test_compose_deployment_with_podman(image: str, tmp_path: Path):
    scen = load("collaborative")
    project = f"isapft{uuid.uuid4().hex[:6]}"
    runs = tmp_path / "runs"
    seed, zis, swarm = 3, 0.4, f"ct-{uuid.uuid4().hex[:6]}"
    env = {
        "ISAPF_PROJECT": project,
        "ISAPF_RUNS": str(runs),
        "ISAPF_HOST_PORT": f"127.0.0.1:{free_port()}",
        "ISAPF_SEED": str(seed),
        "ISAPF_ZIS": str(zis),
        "ISAPF_SWARM": swarm,
        "ISAPF_UP_TIMEOUT": "900",
    }
    t = time.monotonic()
    try:
        p = _run(["bash", str(UP)], 1200, **env)
    finally:
        TIMES["compose_run_s"] = time.monotonic() - t
        left = _leftovers(project)
        if left:  # up.sh tears down on every exit; this only guards against a crash of it
            _run(["podman", "rm", "-f", "-t", "2", *left], 120)
    assert p.returncode == 0, f"containers/up.sh exited {p.returncode}\n{p.stdout}\n{p.stderr}"
    assert not left, f"containers left behind by up.sh: {left}"
    net = _run(["podman", "network", "exists", f"{project}_isapf"], 60)
    assert net.returncode != 0, "the compose network was not removed"

    # the run directory the world wrote into the mounted volume
    s = json.loads((runs / "summary.json").read_text())
    assert s["completed"] is True, s
    assert (s["scenario"], s["engine"], s["seed"], s["zis"]) == (
        "collaborative",
        "processes",
        seed,
        zis,
    )
    assert s.get("swarm") == swarm
    assert all(a["completed"] for a in s["agents"].values())
    assert (runs / "recording.mcap").stat().st_size > 0
    assert (runs / "paths.png").is_file()

    # every node from its own container: each is PID 1 of its own PID namespace, and the
    # hostname in its hello is the id of the container of its service
    expected = {("world", "world")}
    expected |= {("anchor", a) for a in scen.anchor_ids} | {("agent", a) for a in scen.agent_ids}
    nodes = {(n["role"], n["id"]): n for n in s["nodes"]}
    assert set(nodes) == expected
    assert {n["pid"] for n in nodes.values()} == {1}
    lines = (runs / "containers.txt").read_text().split("\n")
    containers = {name: cid for cid, name in (ln.split() for ln in lines if ln.strip())}
    hellos = _hellos(runs)
    assert set(hellos) == expected
    hosts = {k: m["host"] for k, m in hellos.items()}
    assert len(set(hosts.values())) == len(expected), f"hosts are not distinct: {hosts}"
    for (role, nid), host in hosts.items():
        service = "world" if role == "world" else nid.lower()
        assert containers[f"{project}_{service}_1"].startswith(host), (role, nid, host)
    assert len(containers) == len(expected) + 1  # and the router
    for c in containers:
        log = (runs / "logs" / f"{c.removeprefix(project + '_')}.log").read_text()
        # the compose file's ISAPF_CPU_POLICY (batch) reached the node and took in its container
        assert '"cpu_policy": "batch"' in log, (c, log[-2000:])
        assert "cpu policy batch: refused" not in log, (c, log[-2000:])
    # healthy shutdown: the world ended by itself, every other node on SIGTERM (not SIGKILL)
    ended = dict(ln.split() for ln in (runs / "exit-codes.txt").read_text().splitlines())
    assert ended == dict.fromkeys(containers, "0"), ended

    # the determinism contract across containers: the in-process engine's ground truth
    run_cli(
        [
            *("run", "collaborative", "--engine", "inprocess"),
            *("--seed", str(seed), "--zis", str(zis), "--no-plots", "--rmse-samples", "0"),
            *("--quiet", "--out", str(tmp_path / "inprocess")),
        ]
    )
    ref = json.loads((tmp_path / "inprocess" / "summary.json").read_text())
    assert s["steps"] == ref["steps"]
    assert s["truth_digest"] == ref["truth_digest"]
    print(
        "\ntimes: "
        + ", ".join(f"{k} {v:.0f}" for k, v in TIMES.items())
        + f"; world loop {s['wall_s']:.1f} s for {s['steps']} steps"
    )


@pytest.mark.timeout(2400)
def test_secured_compose_deployment_with_podman(image: str, tmp_path: Path):
    """`isapf compose --secure`: every container logs in with its own credentials (mounted
    read-only, its file only), the router enforces the default-deny ACL; the mission
    completes with the in-process engine's ground truth, and the host's observer reads it."""
    project = f"isapfs{uuid.uuid4().hex[:6]}"
    runs = tmp_path / "runs"
    seed, zis, swarm = 2, 0.4, f"cs-{uuid.uuid4().hex[:6]}"
    file = tmp_path / "docker-compose.yml"
    p = run_cli(
        [
            "compose",
            "collaborative",
            "--secure",
            "--no-build",
            "--swarm",
            swarm,
            "--world-arg=--max-steps=300",
        ]
    )
    file.write_text(p.stdout)
    assert "ISAPF_ZENOH_CONFIG" in p.stdout
    sec = tmp_path / "secrets"
    run_cli(
        [
            "secrets",
            str(sec),
            "--scenario",
            "collaborative",
            "--swarm",
            swarm,
            "--base",
            "/run/secrets",
        ]
    )
    env = {
        "ISAPF_PROJECT": project,
        "ISAPF_RUNS": str(runs),
        "ISAPF_HOST_PORT": f"127.0.0.1:{free_port()}",
        "ISAPF_SEED": str(seed),
        "ISAPF_ZIS": str(zis),
        "ISAPF_UP_TIMEOUT": "900",
    }
    try:
        p = _run(["bash", str(UP), str(file)], 1200, **env)
    finally:
        left = _leftovers(project)
        if left:
            _run(["podman", "rm", "-f", "-t", "2", *left], 120)
    assert p.returncode == 0, f"containers/up.sh exited {p.returncode}\n{p.stdout}\n{p.stderr}"
    s = json.loads((runs / "summary.json").read_text())
    assert s["steps"] == 300, s
    assert s.get("swarm") == swarm
    router_log = (runs / "logs" / "router_1.log").read_text()
    assert "ACL on" in router_log, router_log[-2000:]
    run_cli(
        [
            *("run", "collaborative", "--engine", "inprocess", "--max-steps", "300"),
            *("--seed", str(seed), "--zis", str(zis), "--no-plots", "--rmse-samples", "0"),
            *("--quiet", "--out", str(tmp_path / "inprocess")),
        ]
    )
    ref = json.loads((tmp_path / "inprocess" / "summary.json").read_text())
    assert (s["steps"], s["truth_digest"]) == (ref["steps"], ref["truth_digest"])
