"""Command lines of the node roles (`isapf router|world|anchor|agent`, `python -m <role>`),
of the control plane (`isapf ctl`), and of `isapf replay`.

Every shared flag comes from the table of options (isapf/options.py), with its ISAPF_*
environment default (what a compose file sets).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

from isapf import options
from isapf.cmdline import HelpFormatter, UsageError, load_scenario, run_parser
from isapf.cpupolicy import set_cpu_policy
from isapf.zsession import add_connection_args, connect_list, env, setup_logging


def _start(args: argparse.Namespace, role: str, node_id: str, scen: Any = None) -> None:
    """Resolve the role's options (flag, else ISAPF_*, else the scenario file's [params],
    else the default), set up its log and say there what it runs with."""
    values = options.resolve(args, role, scen)
    setup_logging(args.log_level, role, node_id)
    if "cpu_policy" in values:  # before the node starts its threads: they inherit it
        set_cpu_policy(values["cpu_policy"])
    logging.getLogger(f"isapf.{role}").info("options in effect %s", options.in_effect(values))


def _node_kw(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "lease_ms": args.lease_ms,
        "user": args.user,
        "password": args.password,
        "config_file": args.zenoh_config,
    }


# -- router -------------------------------------------------------------------------------------


def cmd_router(args: argparse.Namespace) -> int:
    from isapf.router import run_router

    _start(args, "router", "router")
    listen = args.listen or [x for x in (env("listen") or "tcp/127.0.0.1:7447").split(",") if x]
    connect = args.connect or [x for x in (env("router_connect") or "").split(",") if x]
    return run_router(
        listen,
        lease_ms=args.lease_ms,
        config_file=args.zenoh_config,
        connect=connect,
        acl_log=args.acl_log,
    )


def router_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--listen",
        action="append",
        help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; env "
        "ISAPF_LISTEN, default tcp/127.0.0.1:7447)",
    )
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="link to another router, e.g. tcp/10.0.0.1:7447 (one router per host; "
        "repeatable; env ISAPF_ROUTER_CONNECT, comma-separated)",
    )
    p.add_argument(
        "--zenoh-config",
        default=env("zenoh_config"),
        help="a Zenoh JSON5 config to start from (ACL, auth, TLS: see `isapf secrets`)",
    )
    p.add_argument(
        "--acl-log",
        choices=("count", "detail", "off"),
        default=env("acl_log", "count"),
        help="with an ACL: log one line per denied message (count), every ACL decision "
        "with subject and key (detail, slow), or nothing (env ISAPF_ACL_LOG)",
    )
    options.add_args(p, "router")
    p.set_defaults(func=cmd_router)


# -- world --------------------------------------------------------------------------------------


def cmd_world(args: argparse.Namespace) -> int:
    from isapf.faults import FaultPlan, run_plan
    from world.node import WorldNode, WorldOptions

    options.check_flags(args, "world")
    if not args.scenario:
        raise UsageError("a scenario is required (or ISAPF_SCENARIO)")
    scen = load_scenario(args.scenario)
    _start(args, "world", "world", scen)
    if args.max_steps is not None:  # (0: no limit; the nodes are told the largest step)
        from isapf.record_consts import MAX_STEPS

        scen = scen.with_params(max_steps=args.max_steps or MAX_STEPS)
    opts = options.options_from(args)
    options.check_processes(opts)
    faults = run_plan(scen, args.faults, args.mode)
    wopts = WorldOptions(
        mode=args.mode,
        rate=args.rate,
        step_timeout=args.step_timeout,
        crb_every=args.crb_every,
        join_timeout=args.join_timeout,
        start_paused=args.paused,
        max_steps=args.max_steps,
        fault_executor="" if args.fault_executor == "none" else args.fault_executor,
    )
    node = WorldNode(
        scen,
        opts,
        seed=args.seed,
        z_is=args.z_is,
        wopts=wopts,
        faults=FaultPlan(scen, faults),
        swarm=args.swarm,
        connect=connect_list(args),
        **_node_kw(args),
    )
    if args.out:
        return _world_with_recorder(node, args)
    return node.main()


def _world_with_recorder(node: Any, args: argparse.Namespace) -> int:
    """`isapf world --out DIR`: the world also records and writes the run directory (for
    swarms started by hand)."""

    from isapf.record_filter import RecordFilter
    from isapf.recorder import Recorder, finish_run
    from isapf.rundir import meta
    from isapf.zsession import client_config, connect_session

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    session = connect_session(
        client_config(connect_list(args), **_node_kw(args)),
        connect_list(args),
        timeout_s=args.join_timeout,
    )
    t0 = time.monotonic()
    rec = Recorder(
        session,
        node.keys,
        out / "recording.mcap",
        meta(
            node.scen,
            node.opts,
            seed=node.seed,
            z_is=node.z_is,
            engine="processes",
            mode=node.wopts.mode,
            swarm=node.keys.swarm,
        ),
        admit=RecordFilter.for_session(
            session, node.keys, node.scen.agent_ids, node.scen.anchor_ids
        ),
    ).start()
    try:
        code = node.main()
        rec.result_event.wait(3.0)
        if rec.result is None and node.result is not None:
            rec.result = node.result
    finally:
        rec.stop_listening()
        s = finish_run(
            rec,
            out=out,
            scen=node.scen,
            opts=node.opts,
            seed=node.seed,
            z_is=node.z_is,
            mode=node.wopts.mode,
            wall_s=time.monotonic() - t0,
            extra={"swarm": node.keys.swarm},
        )
        session.close()
    if not args.no_plots:
        from isapf.plots import make_plots

        make_plots(out)
    print(f"summary: {out / 'summary.json'} (truth_digest {s['truth_digest']})")
    return code


def world_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "scenario",
        nargs="?",
        default=env("scenario"),
        help="scenario name or .toml (env ISAPF_SCENARIO)",
    )
    add_connection_args(p)
    p.add_argument("--paused", action="store_true", help="start paused (isapf ctl resume)")
    p.add_argument(
        "--fault-executor",
        default="none",
        choices=("none", "launcher"),
        help="who executes process/router faults: none (they are recorded as not applied) "
        "or launcher (isapf run sets it)",
    )
    p.add_argument(
        "--out",
        default=env("out"),
        help="also record and write the run directory here (hand-started swarms; env ISAPF_OUT)",
    )
    p.add_argument("--no-plots", action="store_true", help="with --out: skip the plots")
    options.add_args(p, "world")
    p.set_defaults(func=cmd_world)


# -- anchor / agent ---------------------------------------------------------------------------


def cmd_anchor(args: argparse.Namespace) -> int:
    from anchor.node import AnchorNode

    if not args.id:
        raise UsageError("--id is required (or ISAPF_ID)")
    _start(args, "anchor", args.id)
    pos = tuple(args.pos) if args.pos else None
    node = AnchorNode(
        args.id,
        args.swarm,
        connect_list(args),
        pos=pos,
        rate=args.rate,
        join_timeout=args.join_timeout,
        **_node_kw(args),
    )
    return node.main()


def anchor_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--id", default=env("id"), help="anchor id (env ISAPF_ID)")
    p.add_argument(
        "--pos",
        type=float,
        nargs=2,
        metavar=("X", "Y"),
        help="surveyed position (default: the scenario's, asked from the world)",
    )
    p.add_argument("--rate", type=float, default=5.0, help="beacons per second")
    add_connection_args(p)
    options.add_args(p, "anchor")
    p.set_defaults(func=cmd_anchor)


def cmd_agent(args: argparse.Namespace) -> int:
    from agent.node import AgentNode

    if not args.id:
        raise UsageError("--id is required (or ISAPF_ID)")
    _start(args, "agent", args.id)
    node = AgentNode(
        args.id, args.swarm, connect_list(args), join_timeout=args.join_timeout, **_node_kw(args)
    )
    return node.main()


def agent_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--id", default=env("id"), help="agent id (env ISAPF_ID)")
    add_connection_args(p)
    options.add_args(p, "agent")
    p.set_defaults(func=cmd_agent)


# -- ctl ----------------------------------------------------------------------------------------


def cmd_ctl(args: argparse.Namespace) -> int:

    from isapf.protocol import Keys
    from isapf.runfind import apply_run
    from isapf.zsession import client_config, connect_session

    if args.verb in ("status", "pause", "resume", "stop") and args.points:
        # `isapf ctl stop RUNDIR`: the run directory as the verb's one argument (= --run)
        if len(args.points) != 1 or getattr(args, "run_dir", None):
            raise UsageError(f"{args.verb}: takes at most one argument, a run directory")
        args.run_dir = args.points[0]
        args.points = []
    apply_run(args)  # --run DIR: the run's endpoint and swarm
    options.resolve(args, "ctl")
    body: dict[str, Any] = {}
    if args.verb == "waypoints":
        if not args.agent or not args.points:
            raise UsageError("waypoints: needs --agent ID and points X,Y ...")
        body = {"agent": args.agent, "waypoints": [_point(p) for p in args.points]}
    elif args.verb == "fault":
        if not args.points:
            raise UsageError("fault: needs KEY=VALUE fields, e.g. kind=kill node=agent1")
        body = _fault_fields(args.points)
    keys = Keys(args.swarm)
    with connect_session(
        client_config(connect_list(args), **_node_kw(args)),
        connect_list(args),
        timeout_s=args.timeout,
    ) as s:
        replies = list(
            s.get(keys.ctl(args.verb), payload=json.dumps(body).encode(), timeout=args.timeout)
        )
    if not replies:
        print(
            f"isapf ctl: no world answered on {keys.ctl(args.verb)} (is swarm "
            f"{args.swarm!r} running?)",
            file=sys.stderr,
        )
        return 3
    code = 0
    for r in replies:
        if r.ok is not None:
            print(json.dumps(json.loads(r.ok.payload.to_bytes()), indent=2))
        else:
            err = r.err.payload.to_bytes().decode(errors="replace") if r.err else "?"
            print(f"isapf ctl {args.verb}: {err}", file=sys.stderr)
            code = 2
    return code


def _point(text: str) -> list[float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"{text!r} is not a point X,Y") from None
    return [x, y]


def _fault_fields(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for it in items:
        if "=" not in it:
            raise UsageError(f"fault: {it!r} is not KEY=VALUE")
        k, v = it.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def ctl_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "verb",
        choices=("status", "pause", "resume", "stop", "waypoints", "fault"),
        help="status: step, state, rate, each agent; waypoints: new waypoints for an agent "
        "(realtime only); fault: inject a fault (FAULTS.md)",
    )
    p.add_argument(
        "points",
        nargs="*",
        help="for waypoints: X,Y ...; for fault: KEY=VALUE ... (kind=..., node=...); for "
        "status, pause, resume, stop: optionally the run directory (as --run)",
    )
    p.add_argument("--agent", help="for waypoints: the agent id")
    p.add_argument(
        "--timeout", type=float, default=3.0, help="seconds to wait for the router and the world"
    )
    add_connection_args(p)
    from isapf.runfind import add_run_arg

    add_run_arg(p)
    options.add_args(p, "ctl")
    p.set_defaults(func=cmd_ctl)


# -- replay / record ---------------------------------------------------------------------------


def cmd_replay(args: argparse.Namespace) -> int:
    from isapf.replay import replay

    if args.view is not None:
        from isapf.runfind import recorded_swarm
        from isapf.view_cli import replay_view

        if args.swarm is None:  # the view names the swarm the run had
            args.swarm = recorded_swarm(args.dir)
        options.resolve(args, "replay")
        return replay_view(args)
    _start(args, "replay", "replay")
    try:
        n = replay(
            Path(args.dir),
            connect_list(args),
            swarm=args.swarm,
            speed=args.speed,
            topics=args.topic,
            session_kw=_node_kw(args),
        )
    except FileNotFoundError as e:  # raised before connecting: a bad argument
        raise UsageError(str(e)) from None
    print(f"replayed {n} messages")
    return 0


def replay_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", help="run directory (or a .mcap file)")
    p.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="1 = recorded pace, 10 = ten times faster, 0 = as fast as possible",
    )
    p.add_argument("--topic", action="append", help="only these topics (glob, repeatable)")
    from isapf.view_cli import add_serving_args, add_view_flag

    add_view_flag(p, "serve the recording live instead of publishing it on Zenoh")
    add_serving_args(p)
    add_connection_args(p)
    options.add_args(p, "replay")
    p.set_defaults(func=cmd_replay, swarm=None)


def add_parsers(sub: Any) -> None:
    fmt = HelpFormatter

    router_parser(
        sub.add_parser("router", help="run a Zenoh router for a swarm", formatter_class=fmt)
    )
    world_parser(
        sub.add_parser(
            "world", help="run the world process (truth, radio, pacing)", formatter_class=fmt
        )
    )
    anchor_parser(sub.add_parser("anchor", help="run one anchor process", formatter_class=fmt))
    agent_parser(sub.add_parser("agent", help="run one agent process", formatter_class=fmt))
    ctl_parser(
        sub.add_parser(
            "ctl",
            help="control a running swarm (status, pause, resume, stop, waypoints, fault)",
            formatter_class=fmt,
        )
    )
    replay_parser(
        sub.add_parser("replay", help="re-publish a recording on Zenoh", formatter_class=fmt)
    )


def role_main(role: str, argv: list[str] | None = None) -> int:
    """`python -m world|anchor|agent` (and the launcher's router): the same as `isapf <role>`."""
    p = argparse.ArgumentParser(prog="isapf")
    add_parsers(p.add_subparsers(dest="command", metavar="COMMAND"))
    return run_parser(p, [role, *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    # `python -m isapf.nodes_cli ROLE ...` (how the launcher starts the router)
    sys.exit(role_main(sys.argv[1] if len(sys.argv) > 1 else "", sys.argv[2:]))
