"""The swarm's clients (user names, fresh passwords) and the router's default-deny ACL.

What a node may receive is allowed on the router's EGRESS, key by key (SECURITY.md);
`isapf/secrets.py` writes it into the router's config.
"""

from __future__ import annotations

import secrets as _rand
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from isapf.scenario import Scenario

#: Every message kind the Zenoh ACL knows (eclipse-zenoh 1.10).
ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
)
#: ctl verbs that only read (what the observer may ask without control).
READ_VERBS = ("status",)


@dataclass
class Node:
    """One client of the router: its role, id, user name and password."""

    role: str  # world, recorder, observer, anchor, agent
    id: str
    user: str
    password: str = field(repr=False)

    @property
    def file(self) -> str:
        return f"{self.user}.json5"


def node_user(role: str, node_id: str) -> str:
    """The user name (and file stem, and certificate CN) of a node."""
    return role if role in ("world", "recorder", "observer") else f"{role}-{node_id}"


def router_user(name: str) -> str:
    return "router" if name == "router" else f"router-{name}"


def nodes_of(scen: Scenario) -> list[Node]:
    """Every client of a scenario's swarm, each with a fresh random password."""

    def mk(role: str, nid: str) -> Node:
        return Node(role, nid, node_user(role, nid), _rand.token_urlsafe(24))

    out = [mk("world", "world"), mk("recorder", "recorder"), mk("observer", "observer")]
    out += [mk("anchor", a) for a in scen.anchor_ids]
    out += [mk("agent", g) for g in scen.agent_ids]
    return out


# -- the ACL ------------------------------------------------------------------------------------


def _rules_of(n: Node, p: str, control: bool) -> list[tuple[list[str], str, list[str]]]:
    """(messages, flow, key expressions) a node is allowed; everything else is denied."""
    if n.role == "world":
        # the world owns the truth: it may put obs, missions, faults and world/**
        return [(list(ALL_MESSAGES), f, [f"{p}/**"]) for f in ("ingress", "egress")]
    if n.role in ("recorder", "observer"):
        reads = [f"{p}/ctl/status", f"{p}/world/config", f"{p}/world/result"]
        if n.role == "recorder":  # the launcher: stops the run, acknowledges process faults
            queries = [*reads, f"{p}/ctl/stop", f"{p}/ctl/fault_ack/launcher"]
        else:
            queries = [*reads, f"{p}/ctl/*"] if control else reads
        return [
            (["declare_subscriber"], "ingress", [f"{p}/**"]),
            (["declare_queryable"], "egress", [f"{p}/**"]),
            (["put"], "egress", [f"{p}/**"]),
            (["declare_liveliness_subscriber", "liveliness_query"], "ingress", [f"{p}/alive/**"]),
            (["liveliness_token", "reply"], "egress", [f"{p}/alive/**"]),
            (["query"], "ingress", queries),
            (["reply"], "egress", queries),
        ]
    r, i = n.role, n.id
    own_in = [f"{p}/fault/{r}/{i}"]
    puts = [f"{p}/hello/{r}/{i}"]
    # fault_ack: a lockstep node-side fault (delay, drop, slow, partition) is acknowledged by
    # its node before the world sends the fault's step (world/fault_exec.py), on its own key
    queries = [f"{p}/world/config", f"{p}/ctl/fault_check", f"{p}/ctl/fault_ack/{i}"]
    if r == "agent":
        own_in += [f"{p}/agent/{i}/obs", f"{p}/agent/{i}/mission"]
        puts.append(f"{p}/agent/{i}/report")
        queries.append(f"{p}/ctl/status")  # to verify a step jump (agent/node.py)
    else:
        puts.append(f"{p}/anchor/{i}/beacon")
    return [
        # others' subscriptions and queryables (their key expressions, never data): without
        # them a publisher would see nobody interested and drop its puts at the source
        (["declare_subscriber", "declare_queryable"], "egress", [f"{p}/**"]),
        (["put"], "ingress", puts),
        (["liveliness_token"], "ingress", [f"{p}/alive/{r}/{i}"]),
        # any subscription may be declared (isapf/** too): what is delivered is decided on
        # the EGRESS, message by message, and only the node's own inputs pass there
        (["declare_subscriber"], "ingress", [f"{p}/**"]),
        (["put"], "egress", own_in),
        (["query"], "ingress", queries),
        (["reply"], "egress", queries),
    ]


def acl(
    nodes: Sequence[Node],
    swarm: str,
    *,
    routers: Sequence[str] = ("router",),
    tls: bool = False,
    control: bool = True,
    router_zids: Sequence[str] = (),
) -> dict[str, Any]:
    """The router's access_control section: default deny, one policy per node."""
    p = f"isapf/{swarm}"
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for n in nodes:
        ids = []
        for k, (msgs, flow, keys) in enumerate(_rules_of(n, p, control)):
            rid = f"{n.user}.{k}"
            rules.append(
                {
                    "id": rid,
                    "messages": msgs,
                    "flows": [flow],
                    "permission": "allow",
                    "key_exprs": keys,
                }
            )
            ids.append(rid)
        subj: dict[str, Any] = {"id": n.user, "usernames": [n.user]}
        if tls:  # both must match: the login and the certificate
            subj["cert_common_names"] = [n.user]
        subjects.append(subj)
        policies.append({"id": n.user, "rules": ids, "subjects": [n.user]})
    # linked routers: everything of the swarm; a router that accepted our connection has no
    # user on our side, so it is named by its certificate (TLS) or its Zenoh id (no TLS)
    rusers = [router_user(r) for r in routers]
    rules.append(
        {
            "id": "routers",
            "messages": list(ALL_MESSAGES),
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": [f"{p}/**"],
        }
    )
    subjects.append({"id": "routers-login", "usernames": rusers})
    rsubj = ["routers-login"]
    if tls:
        subjects.append({"id": "routers-cert", "cert_common_names": rusers})
        rsubj.append("routers-cert")
    elif router_zids:
        subjects.append({"id": "routers-zid", "zids": list(router_zids)})
        rsubj.append("routers-zid")
    policies.append({"id": "routers", "rules": ["routers"], "subjects": rsubj})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
