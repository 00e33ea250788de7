"""The swarm's clients (user names, fresh passwords) and the router's default-deny ACL.

The ACL is generated from the protocol's table (`protocol.MESSAGES`: each message's senders,
receivers and askers) and the control queryables (`QUERYABLES`): every message a role
sends is allowed, everything else is denied. What a node may receive is allowed on the
router's EGRESS, key by key (SECURITY.md); `isapf/secrets.py` writes it into the router's
config.
"""

from __future__ import annotations

import secrets as _rand
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from isapf.protocol import MESSAGES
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

    role: str  # world, recorder, observer, viewer, operator, anchor, agent
    id: str
    user: str
    password: str = field(repr=False)

    @property
    def file(self) -> str:
        return f"{self.user}.json5"


def node_user(role: str, node_id: str) -> str:
    """The user name (and file stem, and certificate CN) of a node."""
    return role if role in SINGLE_ROLES else f"{role}-{node_id}"


def router_user(name: str) -> str:
    return "router" if name == "router" else f"router-{name}"


def nodes_of(scen: Scenario) -> list[Node]:
    """Every client of a scenario's swarm, each with a fresh random password: the world, the
    recorder, the observer (`isapf ctl`; control unless --no-control), a viewer that only
    reads and an operator with control (two logins for a view), each anchor and agent."""

    def mk(role: str, nid: str) -> Node:
        return Node(role, nid, node_user(role, nid), _rand.token_urlsafe(24))

    out = [mk(r, r) for r in SINGLE_ROLES]
    out += [mk("anchor", a) for a in scen.anchor_ids]
    out += [mk("agent", g) for g in scen.agent_ids]
    return out


# -- the ACL, generated from the protocol's routes ----------------------------------------------

#: Roles with one login each (the others have one per node id).
SINGLE_ROLES = ("world", "recorder", "observer", "viewer", "operator")
#: Logins that observe (receive everything but the world's secrets): the protocol's
#: "observer" role is each of these, with or without control.
OBSERVER_LOGINS = ("observer", "viewer", "operator")
#: Roles whose keys carry their own id: such a node sends and receives on its own only.
OWN_ROLES = ("agent", "anchor")
#: What may be asked besides the messages' queryables (protocol.ROUTES' askers): key ->
#: roles. CONTROL is an observer with control (the operator; the observer unless
#: --no-control); `<id>`: the asking node's own.
CONTROL = "control"
QUERYABLES: dict[str, tuple[str, ...]] = {
    "world/config": ("recorder", "observer"),
    "ctl/status": ("agent", "recorder", "observer"),
    "ctl/fault_check": ("agent", "anchor"),
    # a lockstep node-side fault (delay, drop, slow, partition) is acknowledged by its node
    # before the world sends the fault's step (world/fault_exec.py), on its own key
    "ctl/fault_ack/<id>": ("agent", "anchor"),
    "ctl/fault_ack/launcher": ("recorder",),  # process and router faults
    "ctl/stop": ("recorder", CONTROL),
    "ctl/*": (CONTROL,),
}


def protocol_role(n: Node) -> str:
    """The role of protocol.ROUTES a login plays (a viewer and an operator observe)."""
    return "observer" if n.role in OBSERVER_LOGINS else n.role


def _key(p: str, pattern: str, n: Node) -> str:
    """A key pattern of the protocol for node `n`: its own role and id (agents, anchors), or
    any (observers)."""
    own = n.role in OWN_ROLES
    return f"{p}/" + pattern.replace("<role>", n.role if own else "*").replace(
        "<id>", n.id if own else "*"
    )


def grants(n: Node, p: str, control: bool) -> dict[str, list[str]]:
    """What a (non-world) node may do, by kind: `put` (ingress), `receive` (put egress),
    `query` (ingress, and its replies' egress): key expressions generated from
    protocol.MESSAGES' senders, receivers and askers and from QUERYABLES."""
    role = protocol_role(n)
    can_control = n.role == "operator" or (n.role == "observer" and control)
    puts, receives, queries = [], [], []
    for m in MESSAGES.values():
        if role in m.senders:
            puts.append(_key(p, m.key, n))
        if role in m.receivers:
            receives.append(_key(p, m.key, n))
        if role in m.askers:
            queries.append(_key(p, m.key, n))
    for key, who in QUERYABLES.items():
        if role in who or (can_control and CONTROL in who):
            queries.append(_key(p, key, n))
    return {"put": _unique(puts), "receive": _unique(receives), "query": _unique(queries)}


def _unique(xs: list[str]) -> list[str]:
    return list(dict.fromkeys(xs))


def _rules_of(n: Node, p: str, control: bool) -> list[tuple[list[str], str, list[str]]]:
    """(messages, flow, key expressions) a node is allowed; everything else is denied."""
    if n.role == "world":
        # the world owns the truth (and the seed): it may put obs, missions, faults and
        # world/**, receive everything and answer every query
        return [(list(ALL_MESSAGES), f, [f"{p}/**"]) for f in ("ingress", "egress")]
    g = grants(n, p, control)
    rules: list[tuple[list[str], str, list[str]]] = [
        # others' subscriptions and queryables (their key expressions, never data): without
        # them a publisher would see nobody interested and drop its puts at the source
        (["declare_subscriber", "declare_queryable"], "egress", [f"{p}/**"]),
        # any subscription may be declared (isapf/** too): what is delivered is decided on
        # the EGRESS, message by message, and only what the node receives passes there
        (["declare_subscriber"], "ingress", [f"{p}/**"]),
    ]
    if g["put"]:
        rules.append((["put"], "ingress", g["put"]))
    if g["receive"]:
        rules.append((["put"], "egress", g["receive"]))
    if g["query"]:
        rules += [(["query"], "ingress", g["query"]), (["reply"], "egress", g["query"])]
    if n.role in OWN_ROLES:
        rules.append((["liveliness_token"], "ingress", [f"{p}/alive/{n.role}/{n.id}"]))
    else:  # observers watch who is there
        rules += [
            (
                ["declare_liveliness_subscriber", "liveliness_query"],
                "ingress",
                [f"{p}/alive/**"],
            ),
            (["liveliness_token", "reply"], "egress", [f"{p}/alive/**"]),
        ]
    return rules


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
    login: dict[str, Any] = {"id": "routers-login", "usernames": rusers}
    if tls:  # a router's login requires its certificate's name too, as a node's does
        login["cert_common_names"] = rusers
    subjects.append(login)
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
