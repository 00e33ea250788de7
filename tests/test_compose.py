"""The compose deployment (docker-compose.yml, isapf/compose.py): one service per node of the
scenario, consistent ISAPF_* environments, and a file that docker-compose accepts.

The docker-compose checks skip where docker-compose (Debian's v1, `apt-get install -y
docker-compose`) is not installed; the generator checks always run. Running the deployment
for real is tests/test_containers.py (podman).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from isapf import compose
from isapf.scenario import load

ROOT = Path(__file__).resolve().parent.parent
COMPOSE_FILE = ROOT / "docker-compose.yml"
#: how the committed docker-compose.yml is generated: a demo with information seeking on,
#: and a join timeout that leaves containers time to start on a slow host
COMMITTED: dict[str, Any] = {"scenario": "collaborative", "zis": 0.4, "join_timeout": 120.0}
COMMITTED_FLAGS = ["--zis", "0.4", "--join-timeout", "120"]
ROUTER = "tcp/router:7447"
DOCKER_COMPOSE = shutil.which("docker-compose")
needs_docker_compose = pytest.mark.skipif(
    DOCKER_COMPOSE is None,
    reason="docker-compose is not installed (apt-get install -y docker-compose)",
)


def check_deployment(d: dict[str, Any], scenario: str) -> None:
    """Every node of the scenario has its service, and every environment agrees."""
    scen = load(scenario)
    services = d["services"]
    role_of = {s: v["command"][0] for s, v in services.items()}
    assert role_of.pop("router") == "router"
    assert role_of.pop("world") == "world"
    by_node = {(role_of[s], services[s]["environment"]["ISAPF_ID"]): s for s in role_of}
    expected = {("anchor", a) for a in scen.anchor_ids} | {("agent", a) for a in scen.agent_ids}
    assert set(by_node) == expected, "one service per anchor and per agent, nothing else"
    assert len(services) == len(expected) + 2

    router = services["router"]
    assert router["environment"]["ISAPF_LISTEN"] == "tcp/0.0.0.0:7447"
    assert any(re.search(r":7447(/tcp)?$", str(p)) for p in router["ports"])
    swarms = {v["environment"]["ISAPF_SWARM"] for v in services.values()}
    assert len(swarms) == 1, f"one swarm for every node, got {swarms}"
    leases = {v["environment"]["ISAPF_LEASE_MS"] for v in services.values()}
    assert len(leases) == 1
    for name, v in services.items():
        env = v["environment"]
        assert all(k.startswith("ISAPF_") for k in env), name
        assert all(isinstance(x, str) for x in env.values()), f"{name}: env values are strings"
        assert list(v["networks"]) == ["isapf"], name
        if name != "router":
            assert env["ISAPF_CONNECT"] == ROUTER, name
            assert "router" in v["depends_on"], name
        assert v["image"] == router["image"], "every service runs the image the router builds"
    world = services["world"]["environment"]
    assert world["ISAPF_OUT"] == compose.RUNS_MOUNT
    assert any(re.search(r":/runs(:rw)?$", str(v)) for v in services["world"]["volumes"])
    assert world["ISAPF_SCENARIO"] in (scenario, f"/scenarios/{Path(scenario).name}")


# -- the generator ---------------------------------------------------------------------------


def test_committed_file_is_the_generated_one():
    """docker-compose.yml is `isapf compose collaborative --zis 0.4 --join-timeout 120`
    (regenerate it, do not edit it)."""
    assert COMPOSE_FILE.read_text() == compose.compose_yaml(**COMMITTED), (
        "docker-compose.yml is stale: isapf compose collaborative --zis 0.4 --join-timeout 120 "
        "> docker-compose.yml"
    )


@pytest.mark.parametrize("scenario", ["collaborative", "noncollaborative", "swarm-3"])
def test_services_cover_every_node(scenario: str):
    check_deployment(compose.compose_dict(scenario), scenario)


def test_collaborative_services_and_defaults():
    d = compose.compose_dict("collaborative")
    assert list(d["services"]) == [
        "router",
        "world",
        *("n1", "n2", "n3", "n4", "n5"),
        *("agent1", "agent2"),
    ]
    assert d["services"]["router"]["build"] == {"context": ".", "dockerfile": "Dockerfile"}
    assert (ROOT / "Dockerfile").is_file()
    w = d["services"]["world"]["environment"]
    assert w["ISAPF_SCENARIO"] == "collaborative"
    assert w["ISAPF_SEED"] == "${ISAPF_SEED:-0}"
    assert w["ISAPF_ZIS"] == "${ISAPF_ZIS:-0}"  # the table's default (isapf/options.py)
    assert w["ISAPF_MODE"] == "${ISAPF_MODE:-lockstep}"
    assert d["services"]["world"]["volumes"][0] == "${ISAPF_RUNS:-./runs/compose}:/runs"
    assert d["networks"] == {"isapf": {}}


def test_generator_options():
    d = compose.compose_dict(
        "noncollaborative",
        seed=7,
        zis=1.5,
        mode="realtime",
        swarm="lab",
        image="registry.example/isapf:1",
        world_args=["--max-steps", "50"],
        build=False,
    )
    s = d["services"]
    assert "build" not in s["router"]
    assert s["world"]["command"] == ["world", "--max-steps", "50"]
    w = s["world"]["environment"]
    assert (w["ISAPF_SEED"], w["ISAPF_ZIS"], w["ISAPF_MODE"]) == (
        "${ISAPF_SEED:-7}",
        "${ISAPF_ZIS:-1.5}",
        "${ISAPF_MODE:-realtime}",
    )
    assert {v["environment"]["ISAPF_SWARM"] for v in s.values()} == {"${ISAPF_SWARM:-lab}"}
    assert s["a1"]["image"] == "${ISAPF_IMAGE:-registry.example/isapf:1}"
    with pytest.raises(ValueError, match="mode"):
        compose.compose_dict("collaborative", mode="fast")


def test_scenario_file_is_mounted(tmp_path: Path):
    src = (ROOT / "isapf" / "scenarios" / "noncollaborative.toml").read_text()
    f = tmp_path / "mine.toml"
    # ("world" itself is a reserved id; "World" is not, and clashes once lower-cased)
    f.write_text(src.replace('"A1"', '"World"').replace('"A2"', '"a1"').replace('"A3"', '"A1"'))
    d = compose.compose_dict(str(f))
    check_deployment(d, str(f))
    w = d["services"]["world"]
    assert w["environment"]["ISAPF_SCENARIO"] == "/scenarios/mine.toml"
    assert f"{tmp_path.as_posix()}:/scenarios:ro" in w["volumes"]
    # ids that clash with the router/world or with each other once lower-cased
    names = compose.service_names(load(str(f)))
    assert names[("anchor", "World")] == "anchor-world"
    assert len(set(names.values())) == len(names)
    assert {names[("anchor", "a1")], names[("anchor", "A1")]} == {"a1", "anchor-a1"}


def test_bad_scenario_exits_2(capsys):
    assert compose.main(["no-such-scenario"]) == 2
    assert "unknown scenario" in capsys.readouterr().err


def test_module_prints_the_file():
    p = subprocess.run(
        [sys.executable, "-m", "isapf.compose", "collaborative", *COMMITTED_FLAGS],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    assert p.stdout == COMPOSE_FILE.read_text()


# -- docker-compose --------------------------------------------------------------------------


def _docker_compose(args: list[str], cwd: Path, env: dict[str, str] | None = None) -> str:
    assert DOCKER_COMPOSE is not None
    e = {k: v for k, v in os.environ.items() if not k.startswith("ISAPF_")}
    e.update(env or {})
    p = subprocess.run(
        [DOCKER_COMPOSE, *args], cwd=cwd, capture_output=True, text=True, timeout=120, env=e
    )
    assert p.returncode == 0, f"docker-compose {' '.join(args)}: {p.stderr}"
    return p.stdout


def _yaml(text: str) -> dict[str, Any] | None:
    """docker-compose's normalised YAML as a dict: PyYAML where some Python has it (Debian's
    docker-compose depends on python3-yaml), else None."""
    try:
        import yaml  # type: ignore[import-untyped]

        return yaml.safe_load(text)
    except ImportError:
        pass
    for py in ("/usr/bin/python3", shutil.which("python3")):
        if not py or not Path(py).exists():
            continue
        p = subprocess.run(
            [py, "-c", "import json,sys,yaml; json.dump(yaml.safe_load(sys.stdin), sys.stdout)"],
            input=text,
            capture_output=True,
            text=True,
            timeout=60,
        )
        if p.returncode == 0:
            return json.loads(p.stdout)
    return None


@needs_docker_compose
def test_docker_compose_validates_the_file():
    _docker_compose(["-f", str(COMPOSE_FILE), "config", "-q"], ROOT)
    services = _docker_compose(["-f", str(COMPOSE_FILE), "config", "--services"], ROOT).split()
    assert set(services) == set(compose.compose_dict("collaborative")["services"])


@needs_docker_compose
def test_docker_compose_resolves_one_consistent_deployment():
    """What docker-compose itself understood, variables resolved: defaults, then overrides."""
    out = _docker_compose(["-f", str(COMPOSE_FILE), "config"], ROOT)
    d = _yaml(out)
    if d is None:
        pytest.skip("no PyYAML to read docker-compose's output")
    check_deployment(d, "collaborative")
    w = d["services"]["world"]
    assert w["environment"]["ISAPF_SEED"] == "0"
    assert w["environment"]["ISAPF_ZIS"] == "0.4"
    assert w["environment"]["ISAPF_SWARM"] == "compose"
    assert w["volumes"][0] in (f"{ROOT}/runs/compose:/runs:rw", f"{ROOT}/runs/compose:/runs")

    env = {"ISAPF_SEED": "5", "ISAPF_ZIS": "0", "ISAPF_SWARM": "s2", "ISAPF_RUNS": "/tmp/r"}
    d = _yaml(_docker_compose(["-f", str(COMPOSE_FILE), "config"], ROOT, env))
    assert d is not None
    check_deployment(d, "collaborative")
    w = d["services"]["world"]["environment"]
    assert (w["ISAPF_SEED"], w["ISAPF_ZIS"], w["ISAPF_SWARM"]) == ("5", "0", "s2")
    assert {v["environment"]["ISAPF_SWARM"] for v in d["services"].values()} == {"s2"}
    assert d["services"]["world"]["volumes"][0].startswith("/tmp/r:/runs")


@needs_docker_compose
@pytest.mark.parametrize("scenario", ["noncollaborative", "swarm-3", "file"])
def test_docker_compose_validates_generated_files(tmp_path: Path, scenario: str):
    if scenario == "file":
        f = tmp_path / "scen" / "mine.toml"
        f.parent.mkdir()
        shutil.copy(ROOT / "isapf" / "scenarios" / "collaborative.toml", f)
        scenario = str(f)
    (tmp_path / "docker-compose.yml").write_text(compose.compose_yaml(scenario, build=False))
    _docker_compose(["config", "-q"], tmp_path)
    d = _yaml(_docker_compose(["config"], tmp_path))
    if d is not None:
        check_deployment(d, scenario)


@pytest.mark.parametrize("tls", [False, True], ids=["usrpwd", "mtls"])
def test_secured_file_mounts_each_node_its_own_credentials(tls: bool):
    d = compose.compose_dict("collaborative", secure=True, tls=tls, build=False)
    if not tls:  # (it checks the tcp endpoints)
        check_deployment(d, "collaborative")
    proto = "tls" if tls else "tcp"
    services = d["services"]
    assert services["router"]["environment"]["ISAPF_LISTEN"] == f"{proto}/0.0.0.0:7447"
    for name, v in services.items():
        env = v["environment"]
        mounts = [m for m in v.get("volumes", []) if ":/run/secrets/" in m]
        if name == "router":
            user = "router"
            assert any(m.endswith("/passwords.txt:ro") for m in mounts), mounts
        else:
            assert env["ISAPF_CONNECT"] == f"{proto}/router:7447"
            role = v["command"][0]
            user = "world" if role == "world" else f"{role}-{env['ISAPF_ID']}"
        mine = f"${{ISAPF_SECRETS:-./secrets}}/{user}.json5:/run/secrets/{user}.json5:ro"
        assert mine in mounts, (name, mounts)
        # only its own file (and the router its dictionary), read-only
        assert len(mounts) == (2 if name == "router" else 1) and all(
            m.endswith(":ro") for m in mounts
        )
        assert env["ISAPF_ZENOH_CONFIG"] == f"/run/secrets/{user}.json5"
        assert v["user"] == "${ISAPF_UID:-0}:${ISAPF_GID:-0}"
    text = compose.compose_yaml("collaborative", secure=True, swarm="s9")
    assert "isapf secrets ./secrets --scenario collaborative --swarm s9 --base /run/secrets" in (
        text
    )
    with pytest.raises(ValueError, match="--tls"):
        compose.compose_dict("collaborative", tls=True)


@needs_docker_compose
def test_docker_compose_validates_a_secured_file(tmp_path: Path):
    (tmp_path / "docker-compose.yml").write_text(
        compose.compose_yaml("collaborative", secure=True, build=False)
    )
    _docker_compose(["config", "-q"], tmp_path)
