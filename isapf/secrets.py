"""`isapf secrets DIR --scenario SCEN`: credentials and a default-deny ACL for a swarm.

Writes, owner-only (files 0600, the directory 0700):

    router.json5          the router's Zenoh config: user/password dictionary, the ACL
                          (router-<name>.json5 per router with --router, for linked routers)
    passwords.txt         the dictionary the router checks user/password logins against
    world.json5           one client config per node: its own user/password (and, with
    recorder.json5        --tls, its certificate, key and the CA, inline): each works as
    observer.json5        `--zenoh-config FILE` for the node's command
    viewer.json5          (viewer: an observer that only reads; operator: one with control)
    operator.json5
    view-cert.pem         with --tls: the view's server certificate and key (wss, https),
    view-key.pem          signed by a CA of their own (view-ca.pem), which no node trusts
    view-ca.pem
    anchor-<id>.json5
    agent-<id>.json5
    secrets.json          what was generated (no secret in it)

The ACL (SECURITY.md) is default-deny, generated from the protocol's table (isapf/acl.py),
and names each node by its user (and, with --tls, also by its certificate's common name).
What a node may receive is allowed on the router's EGRESS, key by key, so a wider
subscription (`isapf/**`) does not get around it.
"""

from __future__ import annotations

import argparse
import base64
import datetime as dt
import ipaddress
import json
import os
import secrets as _rand
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from isapf.acl import ALL_MESSAGES as ALL_MESSAGES  # moved to isapf/acl.py, kept here
from isapf.acl import READ_VERBS as READ_VERBS
from isapf.acl import Node, acl, node_user, nodes_of, router_user
from isapf.protocol import swarm_name
from isapf.scenario import Scenario
from isapf.zconfig import message_limit

PASSWORDS = "passwords.txt"
MANIFEST = "secrets.json"


# -- TLS ----------------------------------------------------------------------------------------


@dataclass
class Pki:
    """A CA and the certificates it signed: PEM bytes by name (`<user>`, `<user>-key`)."""

    ca: bytes
    certs: dict[str, tuple[bytes, bytes]]


def make_pki(
    users: Iterable[str], hosts: Sequence[str], days: int = 365, *, servers: Iterable[str] = ()
) -> Pki:
    """A fresh CA (its key is not kept) and a certificate per user, CN = the user name. TLS by
    role: a server's (a router's, in `servers`) is for serverAuth and clientAuth (linked
    routers connect to each other) and valid for `hosts` (DNS names or IP addresses); every
    other one is for clientAuth only, with no host name, so that a node's certificate cannot
    serve as the router."""
    servers = set(servers)
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    now = dt.datetime.now(dt.UTC)
    start, end = now - dt.timedelta(minutes=5), now + dt.timedelta(days=days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (
        x509.CertificateBuilder()
        .subject_name(name("isapf-ca"))
        .issuer_name(name("isapf-ca"))
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .sign(ca_key, hashes.SHA256())
    )
    sans: list[x509.GeneralName] = []
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    pem = serialization.Encoding.PEM
    certs = {}
    for u in users:
        key = ec.generate_private_key(ec.SECP256R1())
        server = u in servers
        uses = [ExtendedKeyUsageOID.CLIENT_AUTH]
        if server:
            uses.insert(0, ExtendedKeyUsageOID.SERVER_AUTH)
        b = (
            x509.CertificateBuilder()
            .subject_name(name(u))
            .issuer_name(ca.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage(uses), critical=False)
        )
        if server:
            b = b.add_extension(x509.SubjectAlternativeName(sans), critical=False)
        cert = b.sign(ca_key, hashes.SHA256())
        certs[u] = (
            cert.public_bytes(pem),
            key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()),
        )
    return Pki(ca.public_bytes(pem), certs)


def _b64(b: bytes) -> str:
    return base64.b64encode(b).decode()


def _tls_section(pki: Pki, user: str, *, listen: bool) -> dict[str, Any]:
    cert, key = pki.certs[user]
    d: dict[str, Any] = {
        "root_ca_certificate_base64": _b64(pki.ca),
        "enable_mtls": True,
        "verify_name_on_connect": True,
        "connect_certificate_base64": _b64(cert),
        "connect_private_key_base64": _b64(key),
    }
    if listen:
        d["listen_certificate_base64"] = _b64(cert)
        d["listen_private_key_base64"] = _b64(key)
    return d


# -- files --------------------------------------------------------------------------------------


def _write(path: Path, text: str) -> None:
    """Write a file readable by its owner only (created 0600, never world-readable)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)


@dataclass
class Secrets:
    """What `generate` wrote: the directory, the nodes, the routers, TLS or not."""

    dir: Path
    swarm: str
    nodes: list[Node]
    routers: list[str]
    tls: bool

    def client(self, role: str, node_id: str | None = None) -> Path:
        """The client config file of a node."""
        return self.dir / f"{node_user(role, node_id or role)}.json5"

    def router(self, name: str = "router") -> Path:
        return self.dir / f"{router_user(name)}.json5"

    def login(self, role: str, node_id: str | None = None) -> tuple[str, str]:
        u = node_user(role, node_id or role)
        n = next(n for n in self.nodes if n.user == u)
        return n.user, n.password


def generate(
    out: Path,
    scen: Scenario,
    swarm: str = "default",
    *,
    tls: bool = False,
    routers: Sequence[str] = ("router",),
    hosts: Sequence[str] = ("localhost", "127.0.0.1"),
    control: bool = True,
    base: str | None = None,
    max_message_size: int | None = None,
) -> Secrets:
    """Write every file of the swarm's credentials into `out` (see the module docstring).

    `base` is the directory the router will read `passwords.txt` from (default: `out`);
    `routers` names the routers of a multi-host deployment (one per host); every config
    limits the messages it takes to `max_message_size` (default: sized for the scenario's
    result, isapf/zconfig.py `message_limit`)."""
    out = Path(out)
    out.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    limit = max_message_size or message_limit(len(scen.agents), scen.params.max_steps)
    rx = {"rx": {"max_message_size": int(limit)}}
    nodes = nodes_of(scen)
    rpass = {r: _rand.token_urlsafe(24) for r in routers}
    logins = [(n.user, n.password) for n in nodes] + [(router_user(r), rpass[r]) for r in routers]
    _write(out / PASSWORDS, "".join(f"{u}:{pw}\n" for u, pw in logins))
    rusers = [router_user(r) for r in routers]
    pki = make_pki([u for u, _ in logins], hosts, servers=rusers) if tls else None
    # a router that accepted our connection is named by its Zenoh id without TLS
    zids = {r: "1" + _rand.token_hex(16)[1:] for r in routers}  # Zenoh: no leading 0
    policy = acl(
        nodes,
        swarm,
        routers=routers,
        tls=tls,
        control=control,
        router_zids=list(zids.values()) if len(routers) > 1 and not tls else (),
    )
    dict_path = str(Path(base) / PASSWORDS) if base else str((out / PASSWORDS).resolve())
    for r in routers:
        u = router_user(r)
        cfg: dict[str, Any] = {
            "mode": "router",
            "transport": {
                "auth": {"usrpwd": {"user": u, "password": rpass[r], "dictionary_file": dict_path}},
                "link": dict(rx),
            },
            "access_control": policy,
        }
        if len(routers) > 1:
            cfg["id"] = zids[r]
        if pki is not None:
            cfg["transport"]["link"]["tls"] = _tls_section(pki, u, listen=True)
        _write(out / f"{u}.json5", json.dumps(cfg, indent=2) + "\n")
    for n in nodes:
        ccfg: dict[str, Any] = {
            "mode": "client",
            "transport": {
                "auth": {"usrpwd": {"user": n.user, "password": n.password}},
                "link": dict(rx),
            },
        }
        if pki is not None:
            ccfg["transport"]["link"]["tls"] = _tls_section(pki, n.user, listen=False)
        _write(out / n.file, json.dumps(ccfg, indent=2) + "\n")
    if tls:
        # the view's wss/https certificate (isapf/view_cli.py uses view-cert.pem/view-key.pem
        # when present): a server's, but from a CA of its own, which no node trusts, so that
        # it cannot serve as the router either
        vpki = make_pki(["view"], hosts, servers=["view"])
        vcert, vkey = vpki.certs["view"]
        for name, data in (
            ("view-cert.pem", vcert),
            ("view-key.pem", vkey),
            ("view-ca.pem", vpki.ca),
        ):
            _write(out / name, data.decode())
    manifest = {
        "scenario": scen.name,
        "swarm": swarm,
        "tls": tls,
        "control": control,
        "routers": {router_user(r): f"{router_user(r)}.json5" for r in routers},
        "nodes": [{"role": n.role, "id": n.id, "user": n.user, "file": n.file} for n in nodes],
    }
    _write(out / MANIFEST, json.dumps(manifest, indent=2) + "\n")
    return Secrets(out, swarm, nodes, list(routers), tls)


# -- CLI ----------------------------------------------------------------------------------------


def cmd_secrets(args: argparse.Namespace) -> int:
    from isapf.cmdline import UsageError, load_scenario
    from isapf.protocol import Keys

    try:
        Keys(args.swarm)
    except ValueError as e:
        raise UsageError(f"--swarm: {e}") from None
    routers = args.router or ["router"]
    for r in routers:
        if not r or not all(c.isalnum() or c in "-_" for c in r):
            raise UsageError(f"--router {r!r}: letters, digits, '-' and '_' only")
    if len(set(routers)) != len(routers):
        raise UsageError(f"--router: names repeat ({', '.join(routers)})")
    if len(routers) > 1 and not args.tls and not args.insecure_router_links:
        raise UsageError(
            f"--router {' --router '.join(routers)} without --tls: linked routers would trust "
            "each other by Zenoh id, which a node with valid credentials could claim; add "
            "--tls (or --insecure-router-links for a test bench)"
        )
    out = Path(args.dir)
    if out.exists() and not out.is_dir():
        raise UsageError(f"DIR {args.dir}: exists and is not a directory")
    scen = load_scenario(args.scenario)
    hosts = ["localhost", "127.0.0.1", *(args.host or [])]
    s = generate(
        out,
        scen,
        args.swarm,
        tls=args.tls,
        routers=routers,
        hosts=hosts,
        control=not args.no_control,
        base=args.base,
    )
    print(
        f"isapf secrets: {len(s.nodes)} clients and {len(routers)} router config(s) for "
        f"{scen.name!r}, swarm {args.swarm!r}{', mutual TLS' if args.tls else ''} in {out}/",
        file=sys.stderr,
    )
    for r in routers:
        print(f"  router: isapf router --zenoh-config {s.router(r)}", file=sys.stderr)
    print(f"  nodes:  --zenoh-config {out}/<user>.json5 (see {out}/{MANIFEST})", file=sys.stderr)
    return 0


def add_parser(sub: Any) -> None:
    from isapf.cmdline import HelpFormatter

    p = sub.add_parser(
        "secrets",
        help="write credentials and a default-deny ACL for a scenario's swarm",
        description="Write, owner-only, the router's Zenoh config (user/password dictionary "
        "and a default-deny ACL generated from the scenario and the key space) and one "
        "client config per node (world, recorder, observer, each anchor, each agent), each "
        "usable as --zenoh-config FILE. See SECURITY.md.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("dir", metavar="DIR", help="directory to write (created 0700)")
    p.add_argument("--scenario", required=True, help="scenario name or TOML file")
    p.add_argument(
        "--swarm",
        type=swarm_name,
        default=os.environ.get("ISAPF_SWARM", "default"),
        help="swarm name the ACL is for: keys isapf/<swarm>/... (env ISAPF_SWARM)",
    )
    p.add_argument(
        "--tls",
        action="store_true",
        help="also mutual TLS: a CA and a certificate per node and router (the ACL then "
        "checks the certificate's name too); endpoints become tls/HOST:PORT",
    )
    p.add_argument(
        "--router",
        action="append",
        metavar="NAME",
        help="one router per host, linked with `isapf router --connect` (repeatable; "
        "writes router-NAME.json5 each)",
    )
    p.add_argument(
        "--insecure-router-links",
        action="store_true",
        help="allow more than one --router without --tls (linked routers then trust each "
        "other by Zenoh id: not for production)",
    )
    p.add_argument(
        "--host",
        action="append",
        metavar="HOST",
        help="with --tls: a DNS name or IP address the routers are reached at (repeatable; "
        "localhost and 127.0.0.1 always)",
    )
    p.add_argument(
        "--no-control",
        action="store_true",
        help="the observer may only ask ctl/status (no pause, stop, waypoints, fault)",
    )
    p.add_argument(
        "--base",
        help="directory the router reads passwords.txt from (default DIR; e.g. a "
        "container's mount point)",
    )
    p.set_defaults(func=cmd_secrets)
