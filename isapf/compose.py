"""`isapf compose SCENARIO > docker-compose.yml`: a compose deployment of a scenario.

One container per node: the Zenoh router, the world (which also records and writes the run
directory to a mounted volume), and one service per anchor and per agent of the scenario.
Every node is configured by ISAPF_* environment variables and connects to the router by its
service name. A few values are compose-time variables with the generator's values as
defaults, so that a deployment can change them without regenerating the file:

    ISAPF_SEED, ISAPF_ZIS, ISAPF_MODE   the run (world)
    ISAPF_SWARM                          key prefix isapf/<swarm>/ (every node)
    ISAPF_LOG_LEVEL, ISAPF_LEASE_MS      every node
    ISAPF_RUNS                           host directory of the run directory (world)
    ISAPF_HOST_PORT                      [ip:]port where the host reaches the router
    ISAPF_IMAGE                          image of every service
    ISAPF_UID, ISAPF_GID                 user the world writes the run directory as

The scenario's node ids decide the services; changing the scenario means generating a new
file (the generator is pure: no I/O besides reading the scenario).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from isapf import options
from isapf.cmdline import HelpFormatter
from isapf.protocol import swarm_name
from isapf.scenario import Scenario, load
from isapf.zconfig import message_limit

ROUTER_PORT = 7447
#: where a scenario given as a TOML file is mounted in the world's container
SCENARIO_MOUNT = "/scenarios"
#: where the world writes the run directory in its container
RUNS_MOUNT = "/runs"
#: where a secured file mounts each node's credentials (`isapf secrets ... --base` this)
SECRETS_MOUNT = "/run/secrets"

_YAML_WORDS = {"y", "n", "yes", "no", "true", "false", "on", "off", "null", "~", ""}
_PLAIN = re.compile(r"^[A-Za-z_/][A-Za-z0-9_./-]*$")


def _var(name: str, default: Any) -> str:
    """A compose-time variable with a default: ${ISAPF_NAME:-default}."""
    return "${" + name + ":-" + str(default) + "}"


def _variables(values: dict[str, Any], services: str) -> dict[str, str]:
    """The compose-time variables of the table's options for these services (world/every)."""
    rows = [o for o in options.rows("compose") if o.compose == services]
    return {o.env_name: _var(o.env_name, options.format_value(o, values[o.name])) for o in rows}


def compose_variables(secure: bool = False) -> list[str]:
    """Every compose-time variable of a generated file (a secured one also ISAPF_SECRETS)."""
    table = [o.env_name for o in options.rows("compose") if o.compose in ("world", "every")]
    local = ["ISAPF_SWARM", "ISAPF_RUNS", "ISAPF_HOST_PORT", "ISAPF_IMAGE", "ISAPF_UID"]
    return [*table, *local, "ISAPF_GID", *(["ISAPF_SECRETS"] if secure else [])]


def secrets_command(scenario: str, swarm: str, *, tls: bool = False) -> str:
    """The `isapf secrets` command a secured compose file wants run beside it first."""
    extra = " --tls --host router" if tls else ""
    return (
        f"isapf secrets ./secrets --scenario {scenario} --swarm {swarm} "
        f"--base {SECRETS_MOUNT}{extra}"
    )


def service_names(scen: Scenario) -> dict[tuple[str, str], str]:
    """(role, node id) -> compose service name: the id in lower case (compose and DNS names),
    prefixed by the role where that would collide (ids differing only by case, an id named
    like the router or the world)."""
    taken = {"router", "world"}
    out: dict[tuple[str, str], str] = {}
    for role, ids in (("anchor", scen.anchor_ids), ("agent", scen.agent_ids)):
        for nid in ids:
            name = nid.lower()
            if name in taken:
                name = f"{role}-{name}"
            base, n = name, 2
            while name in taken:
                name, n = f"{base}-{n}", n + 1
            taken.add(name)
            out[(role, nid)] = name
    return out


_OPT = options.BY_NAME


def compose_dict(
    scenario: str | Scenario,
    *,
    seed: int = _OPT["seed"].default,
    zis: float = _OPT["z_is"].default,
    mode: str = _OPT["mode"].default,
    swarm: str = "compose",
    image: str = "isapf:latest",
    runs: str = "./runs/compose",
    host_port: str = f"127.0.0.1:{ROUTER_PORT}",
    lease_ms: int = _OPT["lease_ms"].default,
    log_level: str = _OPT["log_level"].default,
    join_timeout: float = _OPT["join_timeout"].default,
    cpu_policy: str = _OPT["cpu_policy"].default_for("compose"),
    world_args: Sequence[str] = (),
    build: bool = True,
    secure: bool = False,
    tls: bool = False,
) -> dict[str, Any]:
    """The compose file as a dict (what `compose_yaml` prints).

    `scenario`: a built-in name, a generated one (swarm-N), or a TOML path; a path is
    mounted read-only in the world's container (a relative path is relative to the compose
    file's directory). `world_args`: extra `isapf world` flags (e.g. --max-steps 300,
    --positions true). `build`: give the router service a build section (Dockerfile at the
    repository root; every service uses the image it tags). `secure`: every node logs in
    with its own credentials from `isapf secrets` (SECURITY.md), mounted read-only from
    ${ISAPF_SECRETS:-./secrets}: each container sees only its own file; `tls`: mutual TLS.
    """
    values = {"seed": seed, "z_is": zis, "mode": mode, "lease_ms": lease_ms}
    values |= {"log_level": log_level, "join_timeout": join_timeout, "cpu_policy": cpu_policy}
    for k, v in values.items():  # a UsageError (a ValueError) names the value
        values[k] = options.check(_OPT[k], v, k)
    if isinstance(scenario, Scenario):
        scen, scen_arg = scenario, scenario.name
    else:
        scen, scen_arg = load(scenario), scenario
    scen_file: Path | None = None
    if not scen.source.startswith(("builtin:", "generated:")):
        scen_file = Path(scen.source)  # load_file names the scenario by its path
        if not scen_file.is_file():
            raise ValueError(f"{scen.name}: {scen.source!r} is not the scenario's file")
    if tls and not secure:
        raise ValueError("--tls: needs --secure")
    proto = "tls" if tls else "tcp"
    connect = f"{proto}/router:{ROUTER_PORT}"
    secrets_dir = _var("ISAPF_SECRETS", "./secrets")
    owner = _var("ISAPF_UID", 0) + ":" + _var("ISAPF_GID", 0)

    def creds(user: str, *extra: str) -> dict[str, Any]:
        """A secured node's environment and mounts: its own client config, read-only; run
        as the files' owner (they are 0600), root by default like the world."""
        if not secure:
            return {}
        files = [f"{user}.json5", *extra]
        mounts = [f"{secrets_dir}/{f}:{SECRETS_MOUNT}/{f}:ro" for f in files]
        return {
            "env": {"ISAPF_ZENOH_CONFIG": f"{SECRETS_MOUNT}/{user}.json5"},
            "volumes": mounts,
            "user": owner,
        }

    common = {"ISAPF_SWARM": _var("ISAPF_SWARM", swarm), **_variables(values, "every")}
    # every session's message size limit, sized for the run's result (isapf/zconfig.py)
    steps = int(values.get("max_steps") or scen.params.max_steps)  # type: ignore[call-overload]
    limit = message_limit(len(scen.agents), steps)
    common["ISAPF_MAX_MESSAGE_SIZE"] = _var("ISAPF_MAX_MESSAGE_SIZE", str(limit))
    node_env = {"ISAPF_CONNECT": connect, **common}
    img = _var("ISAPF_IMAGE", image)

    def service(name: str, command: list[str], env: dict[str, str], **extra: Any) -> dict[str, Any]:
        # no hostname: the engine names each container's host by its id, so the hostnames in
        # the nodes' hello messages (the recording) tell which container ran which node
        s: dict[str, Any] = {"image": img, "command": command, "environment": env}
        s.update(extra)
        s["networks"] = ["isapf"]
        s.setdefault("stop_grace_period", "10s")
        s["restart"] = "no"
        return s

    rc = creds("router", "passwords.txt")
    router = service(
        "router",
        ["router"],
        {"ISAPF_LISTEN": f"{proto}/0.0.0.0:{ROUTER_PORT}", **common, **rc.get("env", {})},
        ports=[_var("ISAPF_HOST_PORT", host_port) + f":{ROUTER_PORT}"],
        **{k: v for k, v in rc.items() if k != "env"},
    )
    if build:
        # one build for every service: they all run the image it tags
        router = {"build": {"context": ".", "dockerfile": "Dockerfile"}, **router}
    services: dict[str, Any] = {"router": router}

    world_env = {
        "ISAPF_SCENARIO": scen_arg,
        **_variables(values, "world"),
        "ISAPF_OUT": RUNS_MOUNT,
        "ISAPF_JOIN_TIMEOUT": f"{float(join_timeout):g}",
        **node_env,
    }
    volumes = [_var("ISAPF_RUNS", runs) + f":{RUNS_MOUNT}"]
    if scen_file is not None:
        world_env["ISAPF_SCENARIO"] = f"{SCENARIO_MOUNT}/{scen_file.name}"
        volumes.append(f"{scen_file.parent.as_posix()}:{SCENARIO_MOUNT}:ro")
    wc = creds("world")
    world_env.update(wc.get("env", {}))
    volumes += wc.get("volumes", [])
    services["world"] = service(
        "world",
        ["world", *world_args],
        world_env,
        # the run directory is a bind mount: written as root by default (the image's user
        # could not write a directory that the engine created); ISAPF_UID/GID to write as you
        user=_var("ISAPF_UID", 0) + ":" + _var("ISAPF_GID", 0),
        volumes=volumes,
        depends_on=["router"],
        # on SIGTERM the world still writes summary.json and plots
        stop_grace_period="60s",
    )
    # agents wait for the world, anchors for its config: twice the world's join timeout
    node_join = f"{float(join_timeout) * 2:g}"
    for (role, nid), name in service_names(scen).items():
        nc = creds(f"{role}-{nid}")
        env = {"ISAPF_ID": nid, **node_env, "ISAPF_JOIN_TIMEOUT": node_join, **nc.pop("env", {})}
        services[name] = service(name, [role], env, depends_on=["router"], **nc)
    return {"services": services, "networks": {"isapf": {}}}


def compose_yaml(scenario: str | Scenario, **kw: Any) -> str:
    """The docker-compose.yml of a scenario (see `compose_dict` for the options)."""
    d = compose_dict(scenario, **kw)
    name = scenario.name if isinstance(scenario, Scenario) else scenario
    table = {"z_is" if k == "zis" else k: v for k, v in kw.items()}
    changed = {
        o.name: table[o.name]
        for o in options.rows("compose")
        if o.name in table and table[o.name] != o.default_for("compose")
    }
    flags = [*options.argv_for("compose", changed)]
    flags += ["--secure"] if kw.get("secure") else []
    flags += ["--tls"] if kw.get("tls") else []
    cmd = " ".join(["isapf compose", name, *flags])
    head = [
        f"# isapf on docker-compose: the {name} scenario, one container per node.",
        f"# Generated by `{cmd}`",
        "# (isapf/compose.py): regenerate, do not edit.",
        *(
            [
                "# Secured (SECURITY.md): first write the credentials beside this file, with",
                f"#   {secrets_command(name, kw.get('swarm', 'compose'), tls=bool(kw.get('tls')))}",
                "# (the ACL names the swarm: keep ISAPF_SWARM; ISAPF_UID/GID: the files' owner).",
            ]
            if kw.get("secure")
            else []
        ),
        "#   docker compose up --build --exit-code-from world   # docker users",
        "#   containers/build.sh && containers/up.sh [FILE]     # podman, no registry",
        "# The run directory (recording.mcap, summary.json, plots) appears in",
        f"# {kw.get('runs', './runs/compose')} beside this file (ISAPF_RUNS).",
        *_wrap(
            f"# Compose-time variables: {', '.join(compose_variables(bool(kw.get('secure'))))} "
            "(containers/README.md).",
            90,
        ),
    ]
    return "\n".join(head) + "\n" + _emit(d, 0) + "\n"


def _wrap(text: str, width: int) -> list[str]:
    lines, line = [], ""
    for word in text.split(" "):
        if line and len(line) + 1 + len(word) > width:
            lines.append(line)
            line = "#"
        line = f"{line} {word}" if line else word
    return [*lines, line]


# -- a small YAML emitter (block style, JSON-quoted scalars where plain ones could mislead) --


def _scalar(v: Any) -> str:
    if isinstance(v, bool) or v is None:
        return json.dumps(v)
    if isinstance(v, int | float):
        return json.dumps(str(v))  # compose wants strings in environments
    s = str(v)
    if _PLAIN.match(s) and s.lower() not in _YAML_WORDS:
        return s
    return json.dumps(s)


def _key(k: str) -> str:
    return k if _PLAIN.match(k) and k.lower() not in _YAML_WORDS else json.dumps(k)


def _emit(v: Any, indent: int) -> str:
    pad = "  " * indent
    lines: list[str] = []
    for k, x in v.items():
        if isinstance(x, dict):
            if not x:
                lines.append(f"{pad}{_key(k)}: {{}}")
            else:
                lines.append(f"{pad}{_key(k)}:")
                lines.append(_emit(x, indent + 1))
        elif isinstance(x, list | tuple):
            lines.append(f"{pad}{_key(k)}: [{', '.join(_scalar(e) for e in x)}]")
        else:
            lines.append(f"{pad}{_key(k)}: {_scalar(x)}")
    return "\n".join(lines)


# -- command line (wired as `isapf compose` by isapf/cli.py; also `python -m isapf.compose`) --


def compose_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario name, swarm-N, or a .toml path")
    p.add_argument("--swarm", type=swarm_name, default="compose", help="default of ISAPF_SWARM")
    p.add_argument("--image", default="isapf:latest", help="default of ISAPF_IMAGE")
    p.add_argument("--runs", default="./runs/compose", help="default of ISAPF_RUNS")
    p.add_argument(
        "--host-port",
        default=f"127.0.0.1:{ROUTER_PORT}",
        help="default of ISAPF_HOST_PORT: [ip:]port where the host reaches the router",
    )
    p.add_argument("--no-build", action="store_true", help="no build section (image only)")
    p.add_argument(
        "--secure",
        action="store_true",
        help="every node logs in with its own credentials of `isapf secrets`, mounted "
        "read-only from ISAPF_SECRETS (default ./secrets); the router enforces their "
        "default-deny ACL (SECURITY.md)",
    )
    p.add_argument("--tls", action="store_true", help="with --secure: mutual TLS as well")
    p.add_argument(
        "--world-arg",
        action="append",
        default=[],
        help="extra `isapf world` flag (repeatable), e.g. --world-arg=--max-steps=300",
    )
    # --seed, --zis, --mode, --lease-ms, --log-level, --cpu-policy, --join-timeout: the defaults
    # of the file's compose variables (the world's join timeout; anchors and agents wait twice
    # as long)
    options.add_args(p, "compose")
    p.set_defaults(func=cmd_compose)


def cmd_compose(args: argparse.Namespace) -> int:
    try:
        options.resolve(args, "compose", environ={})  # the generator is pure: no environment
        text = compose_yaml(
            args.scenario,
            seed=args.seed,
            zis=args.z_is,
            mode=args.mode,
            swarm=args.swarm,
            image=args.image,
            runs=args.runs,
            host_port=args.host_port,
            lease_ms=args.lease_ms,
            log_level=args.log_level,
            join_timeout=args.join_timeout,
            cpu_policy=args.cpu_policy,
            world_args=args.world_arg,
            build=not args.no_build,
            secure=args.secure,
            tls=args.tls,
        )
    except ValueError as e:  # ScenarioError is a ValueError
        print(f"isapf compose: {e}", file=sys.stderr)
        return 2
    sys.stdout.write(text)
    if args.secure:
        cmd = secrets_command(args.scenario, args.swarm, tls=args.tls)
        print(f"isapf compose: secured; write its credentials with: {cmd}", file=sys.stderr)
    return 0


def add_parser(sub: Any) -> None:
    """Register `isapf compose`."""
    compose_parser(
        sub.add_parser(
            "compose",
            help="print a docker-compose.yml for a scenario (one container per node)",
            description="Print a docker-compose.yml that runs the scenario with one container "
            "per node: the router, the world (which writes the run directory), every anchor "
            "and every agent. The flags set the defaults of its ISAPF_* compose variables.",
            formatter_class=HelpFormatter,
        )
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="isapf compose", description=__doc__.splitlines()[0], formatter_class=HelpFormatter
    )
    compose_parser(p)
    args = p.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
