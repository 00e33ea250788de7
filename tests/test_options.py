"""The table of options (isapf/options.py): every option reaches every process it applies
to, whichever way it is given (flag, ISAPF_* variable, a scenario's [params]), and a bad
value is refused wherever it enters, with exit 2 and a message naming it."""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import Any

import pytest
from swarm_util import run_cli, summary

from isapf import compose, options, protocol
from isapf.options import BY_NAME, METHOD, TABLE, Options, UsageError
from isapf.scenario import ScenarioError, from_dict, load

ROOT = Path(__file__).resolve().parents[1]

#: A value other than the default for the options where the choice matters (the fault
#: plan's path is filled in per test). estimator: "joint" is centralised, so processes runs
#: keep the default and the in-process test checks "joint".
PICKED: dict[str, Any] = {
    "positions": "true",
    "gradient": "paper",
    "objective": "own",
    "estimator": "joint",
    "weights": "paper",
    "attraction": "combined",
    "d_star": 0.75,
    "fade_is": True,
    "u_max": 0.5,
    "gn_iters": 7,
    "prior_info": 2e-4,
    "seed": 3,
    "z_is": 0.3,
    "mode": "realtime",
    "rate": 50.0,
    "max_steps": 20,
    "join_timeout": 45.0,
    "step_timeout": 1.5,
    "lease_ms": 3000,
    "rmse_samples": 5,
    "faults": "PLAN",
    "log_level": "INFO",
}


def _other(o: options.Opt) -> Any:
    """A valid value other than the default, for an option not in PICKED (a new row)."""
    d = o.default_for("run")
    if o.choices:
        return next(c for c in o.choices if c != d)
    if o.kind is bool:
        return not d
    v = (d or 0) + 1 if o.kind is int else (d or 1.0) * 1.5
    return o.kind(min(v, o.hi)) if o.hi is not None else v


#: every option of the table, each with a value other than its default
VALUES: dict[str, Any] = {o.name: PICKED.get(o.name, _other(o)) for o in TABLE}

PLAN = """[[faults]]
id = "d"
kind = "drop"
node = "agent1"
probability = 0.1
step = 5
duration = 0.2
"""


def _values(tmp_path: Path, **over: Any) -> dict[str, Any]:
    """VALUES for a processes run: the in-process engine's own values keep their defaults."""
    plan = tmp_path / "plan.toml"
    plan.write_text(PLAN)
    inprocess = {o.name: o.default for o in METHOD if VALUES[o.name] in o.inprocess_only}
    return {**VALUES, "faults": str(plan), **inprocess, **over}


def test_values_cover_the_table():
    assert set(VALUES) == set(BY_NAME)
    for o in TABLE:
        options.check(o, VALUES[o.name], o.name)
        assert VALUES[o.name] != o.default_for("run"), o.name
        assert o.help and o.commands, o.name


def test_options_fields_are_the_method_rows():
    assert [o.name for o in METHOD] == list(Options.__dataclass_fields__)
    assert Options().to_dict() == {o.name: o.default for o in METHOD}
    assert Options().prior_info == 1e-4  # digests depend on it


# -- flag, environment and [params] -> launcher argv -> world -> world/config -> agent ---------


def _logged(log: Path, tag: str) -> dict[str, Any]:
    m = re.search(re.escape(tag) + r" (\{.*\})", log.read_text())
    assert m, f"{log.name}: no '{tag}' line"
    return json.loads(m.group(1))


def _check_arrived(out: Path, want: dict[str, Any], names: set[str] | None = None) -> None:
    """Each process of the run says what it runs with: compare with `want`."""
    names = set(want) if names is None else names
    logs = out / "logs"
    world = _logged(logs / "world-world.log", "options in effect")
    agent = _logged(logs / "agent-agent1.log", "options in effect")
    anchor = _logged(logs / "anchor-A1.log", "options in effect")
    router = _logged(logs / "router-router.log", "options in effect")
    configured = _logged(logs / "agent-agent1.log", "configured by the world")
    for role, got in (("world", world), ("agent", agent), ("anchor", anchor), ("router", router)):
        for o in options.rows(role):
            if o.name in names:
                assert got[o.name] == want[o.name], (role, o.name)
    for o in TABLE:
        if o.agent and o.name in names:
            assert configured[o.name] == want[o.name], ("world/config", o.name)
    s = summary(out)
    assert {k: s["options"][k] for k in s["options"] if k in names} == {
        k: want[k] for k in s["options"] if k in names
    }


@pytest.mark.parametrize("path", ["flag", "env"])
def test_every_option_reaches_every_process(tmp_path: Path, path: str):
    want = _values(tmp_path)
    out = tmp_path / "run"
    args = ["run", "noncollaborative", "--out", str(out), "--no-plots", "--quiet"]
    env: dict[str, str] = {}
    if path == "flag":
        args += options.argv_for("run", want)
    else:
        env = {o.env_name: options.format_value(o, want[o.name]) for o in options.rows("run")}
    run_cli(args, env=env, timeout=120)
    _check_arrived(out, want)
    s = summary(out)
    assert (s["seed"], s["zis"], s["mode"], s["steps"]) == (3, 0.3, "realtime", 20)


def _scenario_file(tmp_path: Path, params: dict[str, Any]) -> Path:
    raw = load("noncollaborative").to_dict()
    raw["params"] = {**{"max_steps": 20}, **params}
    lines = [f"name = {json.dumps(raw['name'])}", "reconstruction = true"]
    for a in raw["anchors"]:
        lines += ["[[anchors]]", f'id = "{a["id"]}"', f"pos = {a['pos']}"]
    for g in raw["agents"]:
        lines += ["[[agents]]", f'id = "{g["id"]}"', f"start = {g['start']}"]
        lines.append(f"waypoints = {g['waypoints']}")
    lines.append("[params]")
    lines += [f"{k} = {json.dumps(v)}" for k, v in raw["params"].items()]
    f = tmp_path / "mine.toml"
    f.write_text("\n".join(lines) + "\n")
    return f


def test_every_params_key_of_a_scenario_takes_effect(tmp_path: Path):
    """[params] z_is = 0.3 (and every other option key) is the run's value, in every process."""
    want = _values(tmp_path)
    keys = set(options.TOML_KEYS)
    assert keys == {o.name for o in METHOD} | {"z_is"}
    f = _scenario_file(tmp_path, {k: want[k] for k in keys})
    out = tmp_path / "run"
    quiet = ["--no-plots", "--quiet", "--log-level", "INFO"]  # INFO: each process says its values
    run_cli(["run", str(f), "--out", str(out), *quiet], timeout=120)
    _check_arrived(out, want, keys)
    s = summary(out)
    assert s["zis"] == 0.3 and s["params"]["z_is"] == 0.3
    # a flag still wins over the file; so does the environment
    out2 = tmp_path / "run2"
    run_cli(
        ["run", str(f), "--engine", "inprocess", "--zis", "0.1", "--out", str(out2), "--no-plots"],
        env={"ISAPF_GRADIENT": "exact"},
    )
    s2 = summary(out2)
    assert (s2["zis"], s2["options"]["gradient"], s2["options"]["weights"]) == (
        0.1,
        "exact",
        "paper",
    )


def test_inprocess_and_sweep_take_the_method_options(tmp_path: Path):
    want = {**VALUES, "mode": "lockstep", "faults": None}
    out = tmp_path / "run"
    flags = options.argv_for("run", {k: v for k, v in want.items() if k != "faults"})
    run_cli(["run", "noncollaborative", "--engine", "inprocess", "--out", str(out), *flags])
    s = summary(out)
    assert s["options"] == {o.name: want[o.name] for o in METHOD}
    assert (s["seed"], s["zis"], s["steps"]) == (3, 0.3, 20)
    from isapf import sweep

    ap = argparse.ArgumentParser()
    sweep._add_arguments(ap)
    args = ap.parse_args(["noncollaborative", "--out", "x", *options.argv_for("sweep", want)])
    got = sweep.options_from_args(args)
    assert got.to_dict() == {**{o.name: want[o.name] for o in METHOD}, "positions": "estimated"}
    assert args.seed == 3


@pytest.mark.parametrize("role", ["world", "agent", "anchor", "router", "ctl", "replay"])
def test_node_commands_read_the_environment(role: str):
    """What a compose file sets: ISAPF_* variables are each node command's defaults."""
    from isapf.nodes_cli import add_parsers

    p = argparse.ArgumentParser()
    add_parsers(p.add_subparsers(dest="command"))
    env = {o.env_name: options.format_value(o, VALUES[o.name]) for o in options.rows(role)}
    args = p.parse_args([role, *{"replay": ["x"], "ctl": ["status"]}.get(role, [])])
    got = options.resolve(args, role, environ=env)
    assert got == {o.name: VALUES[o.name] for o in options.rows(role)}
    assert got  # every node command has options from the table


def test_compose_variables_come_from_the_table():
    d = compose.compose_dict("noncollaborative", seed=3, zis=0.3, mode="realtime", lease_ms=3000)
    w = d["services"]["world"]["environment"]
    for o in options.rows("compose"):
        if o.compose:
            assert o.env_name in w, o.name
    assert (
        w["ISAPF_ZIS"] == "${ISAPF_ZIS:-0.3}" and w["ISAPF_LEASE_MS"] == "${ISAPF_LEASE_MS:-3000}"
    )
    assert d["services"]["a1"]["environment"]["ISAPF_LEASE_MS"] == "${ISAPF_LEASE_MS:-3000}"
    assert set(compose.compose_variables()) >= {o.env_name for o in TABLE if o.compose}


# -- bad values: refused where they enter -------------------------------------------------------


@pytest.mark.parametrize(
    "args,needle",
    [
        (["run", "noncollaborative", "--seed", "-1"], "--seed -1: must be >= 0"),
        (
            ["run", "collaborative", "--mode", "realtime", "--rate", "0"],
            "--rate 0.0: must be > 0",
        ),
        (["world", "--zis", "5"], "--zis 5.0: must be <= 2"),
        (["run", "noncollaborative", "--rmse-samples", "-5"], "--rmse-samples -5: must be >= 0"),
        (["run", "noncollaborative", "--step-timeout", "0"], "--step-timeout 0.0: must be > 0"),
        (["run", "noncollaborative", "--lease-ms", "0"], "--lease-ms 0: must be >= 100"),
        (["world", "noncollaborative", "--step-timeout", "0"], "--step-timeout 0.0: must be > 0"),
        (["agent", "--id", "a1", "--lease-ms", "0"], "--lease-ms 0: must be >= 100"),
        (["router", "--lease-ms", "0"], "--lease-ms 0: must be >= 100"),
        (["sweep", "noncollaborative", "--out", "x", "--zis", "0,5"], "--zis 5.0: must be <= 2"),
        (["run", "noncollaborative", "--d-star", "0"], "--d-star 0.0: must be > 0"),
        (["run", "noncollaborative", "--prior-info", "nan"], "--prior-info nan: expected a fin"),
        (["compose", "collaborative", "--zis", "-1"], "--zis -1.0: must be >= 0"),
        (["run", "noncollaborative", "--swarm", "a/b"], "swarm name 'a/b': must be non-empty"),
        (["agent", "--id", "a1", "--swarm", "a*"], "swarm name 'a*': must be non-empty"),
    ],
    ids=lambda v: v if isinstance(v, str) else " ".join(v[:4]),
)
def test_bad_flag_exits_2_naming_it(args: list[str], needle: str):
    p = run_cli(args, check=False, timeout=60)
    assert p.returncode == 2, p.stderr
    assert needle in p.stderr and "Traceback" not in p.stderr


def _junk_run(tmp: Path) -> Path:
    """A directory whose recording.mcap is junk."""
    d = tmp / "junk"
    d.mkdir()
    (d / "recording.mcap").write_bytes(bytes(range(256)) * 20)
    return d


def _a_file(tmp: Path) -> Path:
    f = tmp / "a-file"
    f.write_text("not a directory")
    return f


@pytest.mark.parametrize(
    "args,code,needle",
    [
        # an --out that cannot be a directory (under a file: refused even as root)
        (["run", "noncollaborative", "--engine", "inprocess", "--out", "{file}/run"], 2,
         "cannot write the run directory"),
        (["run", "noncollaborative", "--out", "{file}/run"], 2, "cannot write the run directory"),
        (["run", "noncollaborative", "--listen", "garbage", "--out", "{tmp}/r"], 2,
         "--listen 'garbage': not a Zenoh endpoint"),
        (["ctl", "status", "--connect", "nonsense"], 2, "--connect 'nonsense': not a Zenoh"),
        (["plot", "{junk}"], 2, "no readable step in this recording"),
        (["info", "{file}"], 2, "no such run directory"),
        (["ctl", "status", "--run", "{tmp}"], 2, "no endpoint recorded"),
        # no router there: said, and exit 3 within the view's join timeout (5 s)
        (["view", "--connect", "tcp/127.0.0.1:1", "--port", "0"], 3, "no Zenoh router answered"),
    ],
    ids=lambda v: " ".join(v[:3]) if isinstance(v, list) else str(v),
)  # fmt: skip
def test_bad_input_exits_2_or_3_within_seconds(
    tmp_path: Path, args: list[str], code: int, needle: str
):
    subs = {"tmp": str(tmp_path), "file": str(_a_file(tmp_path))}
    if any("{junk}" in a for a in args):
        subs["junk"] = str(_junk_run(tmp_path))
    p = run_cli([a.format(**subs) for a in args], check=False, timeout=30)
    assert p.returncode == code, p.stderr
    assert needle in p.stderr and "Traceback" not in p.stderr
    assert not list(tmp_path.glob("junk/*.png"))  # nothing drawn of junk


@pytest.mark.parametrize(
    "env,needle",
    [
        ({"ISAPF_SEED": "-1"}, "ISAPF_SEED -1: must be >= 0"),
        ({"ISAPF_SEED": "x"}, "ISAPF_SEED='x': expected a whole number"),
        ({"ISAPF_RATE": "0"}, "ISAPF_RATE 0.0: must be > 0"),
        ({"ISAPF_GRADIENT": "steepest"}, "ISAPF_GRADIENT 'steepest': expected one of exact"),
        ({"ISAPF_FADE_IS": "maybe"}, "ISAPF_FADE_IS='maybe': expected 1/0"),
    ],
    ids=lambda v: next(iter(v)) if isinstance(v, dict) else "",
)
def test_bad_environment_exits_2_naming_it(env: dict[str, str], needle: str):
    p = run_cli(["run", "noncollaborative", "--engine", "inprocess"], check=False, env=env)
    assert p.returncode == 2, p.stderr
    assert needle in p.stderr and "Traceback" not in p.stderr


def _scen(params: dict[str, Any]) -> dict[str, Any]:
    raw = load("noncollaborative").to_dict()
    raw["params"] = params
    return raw


@pytest.mark.parametrize(
    "params,needle",
    [
        ({"z_is": 5.0}, "params.z_is 5.0: must be <= 2"),
        ({"gradient": "steepest"}, "params.gradient 'steepest': expected one of"),
        ({"u_max": -1.0}, "params.u_max -1.0: must be >= 0"),
        ({"zis": 0.9}, "params.zis: unknown parameter"),
        ({"seed": 3}, "params.seed: unknown parameter"),  # a run setting, not the file's
    ],
)
def test_a_params_key_takes_effect_or_is_refused(params: dict[str, Any], needle: str):
    with pytest.raises(ScenarioError, match=re.escape(needle)):
        from_dict(_scen(params), where="mine.toml")


def test_a_scenario_file_with_a_bad_key_exits_2(tmp_path: Path):
    f = _scenario_file(tmp_path, {"z_is": 9.0})
    p = run_cli(["run", str(f), "--engine", "inprocess"], check=False)
    assert p.returncode == 2 and "params.z_is 9.0: must be <= 2" in p.stderr, p.stderr


def test_world_options_are_checked():
    from world.state import WorldOptions

    with pytest.raises(UsageError, match="world option rate 0: must be > 0"):
        WorldOptions(mode="realtime", rate=0)
    with pytest.raises(UsageError, match=re.escape("world option step_timeout -1.0: must be > 0")):
        WorldOptions(step_timeout=-1.0)


def test_options_from_dict_refuses_unknown_and_bad_keys():
    with pytest.raises(UsageError, match="unknown option neighbors"):
        Options.from_dict({"neighbors": 3})
    with pytest.raises(UsageError, match=r"options.gn_iters 0: must be >= 1"):
        Options.from_dict({"gn_iters": 0})
    assert Options.from_dict({"gradient": "paper"}) == Options(gradient="paper")


@pytest.mark.parametrize(
    "field,value",
    [
        ("options", {"gradient": "steepest"}),
        ("options", {"unknown": 1}),
        ("options", {"d_star": -1.0}),
        ("z_is", 50.0),
        ("mode", "fast"),
    ],
)
def test_a_config_message_with_a_bad_option_is_dropped(field: str, value: Any):
    """The world's configuration, as an agent decodes it: a bad option is a BadMessage
    (logged, counted and asked again), never an agent configured with it."""
    good = {
        "type": "config",
        "run": "r",
        "scenario": {},
        "options": Options().to_dict(),
        "z_is": 0.0,
        "mode": "lockstep",
        "step": 0,
    }
    assert protocol.decode(protocol.encode(good), "config")["options"] == Options().to_dict()
    with pytest.raises(protocol.BadMessage) as e:
        protocol.decode(protocol.encode({**good, field: value}), "config")
    assert e.value.kind == "bad_option"
