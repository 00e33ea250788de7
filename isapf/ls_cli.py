"""`isapf ls [--connect E]`: the swarms on a router, from their nodes' liveliness tokens
(`isapf/<swarm>/alive/<role>/<id>`), each with its scenario and step (asked of its world:
`world/config` and `ctl/status`; a swarm whose world does not answer shows "-").

Read-only: it declares no token, publisher or queryable of its own.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from typing import Any

from isapf.zsession import add_connection_args, connect_list

__all__ = ["add_parser", "list_swarms"]


def list_swarms(session: Any, timeout: float = 2.0) -> list[dict[str, Any]]:
    """[{swarm, nodes: {role: count}, scenario, step, state}] of every swarm the router knows."""
    from isapf.protocol import BadMessage, decode

    nodes: dict[str, dict[str, set[str]]] = defaultdict(lambda: defaultdict(set))
    for r in session.liveliness().get("isapf/*/alive/**", timeout=timeout):
        if r.ok is None:
            continue
        parts = str(r.ok.key_expr).split("/")
        if len(parts) >= 5 and parts[0] == "isapf" and parts[2] == "alive":
            nodes[parts[1]][parts[3]].add("/".join(parts[4:]))
    out = []
    for swarm in sorted(nodes):
        row: dict[str, Any] = {
            "swarm": swarm,
            "nodes": {role: len(ids) for role, ids in sorted(nodes[swarm].items())},
            "scenario": None,
            "step": None,
            "state": None,
        }
        for r in session.get(f"isapf/{swarm}/world/config", timeout=timeout):
            if r.ok is None:
                continue
            try:
                cfg = decode(r.ok.payload.to_bytes())
            except BadMessage:
                continue
            scen = cfg.get("scenario")
            if isinstance(scen, dict):
                row["scenario"] = scen.get("name")
        for r in session.get(f"isapf/{swarm}/ctl/status", payload=b"{}", timeout=timeout):
            if r.ok is None:
                continue
            try:
                st = json.loads(r.ok.payload.to_bytes())
            except ValueError:
                continue
            if isinstance(st, dict):
                row["step"], row["state"] = st.get("step"), st.get("state")
                row["max_steps"] = st.get("max_steps")
        out.append(row)
    return out


def cmd_ls(args: argparse.Namespace) -> int:
    from isapf import options
    from isapf.runfind import apply_run
    from isapf.zsession import client_config, connect_session

    apply_run(args)  # --run DIR: that run's router
    options.resolve(args, "ctl")
    eps = connect_list(args)
    kw = {"lease_ms": args.lease_ms, "user": args.user, "password": args.password,
          "config_file": args.zenoh_config}  # fmt: skip
    with connect_session(client_config(eps, **kw), eps, timeout_s=args.timeout) as s:
        rows = list_swarms(s, timeout=args.timeout)
    if args.json:
        print(json.dumps({"router": eps, "swarms": rows}, indent=2))
        return 0
    if not rows:
        print(f"no swarm on {', '.join(eps)}")
        return 0
    head = ("SWARM", "SCENARIO", "STEP", "STATE", "NODES")
    table = [head]
    for r in rows:
        step = "-" if r["step"] is None else f"{r['step']}/{r.get('max_steps') or '?'}"
        nodes = ", ".join(f"{n} {role}" for role, n in r["nodes"].items())
        table.append((r["swarm"], r["scenario"] or "-", step, r["state"] or "-", nodes))
    w = [max(len(str(row[i])) for row in table) for i in range(len(head) - 1)]
    for row in table:
        print("  ".join(f"{c:<{w[i]}}" for i, c in enumerate(row[:-1])) + "  " + row[-1])
    return 0


def add_parser(sub: Any) -> None:
    from isapf import options
    from isapf.cmdline import HelpFormatter

    p = sub.add_parser(
        "ls",
        help="list the swarms on a router (scenario, step, nodes)",
        description="List the swarms a router knows, from their nodes' liveliness tokens, "
        "each with its scenario and step (asked of its world) and its nodes by role.",
        epilog="examples:\n  isapf ls                                   # tcp/127.0.0.1:7447\n"
        "  isapf ls --connect tcp/10.0.0.1:7447 --json",
        formatter_class=HelpFormatter,
    )
    p.add_argument(
        "--timeout", type=float, default=2.0, help="seconds to wait for the router and answers"
    )
    p.add_argument("--json", action="store_true", help="machine-readable")
    add_connection_args(p)
    from isapf.runfind import add_run_arg

    add_run_arg(p)
    options.add_args(p, "ctl")
    p.set_defaults(func=cmd_ls)
