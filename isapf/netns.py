"""Network namespaces for partition tests: a node in its own namespace, joined to the host by
a veth pair, whose traffic iptables can drop (a partition at the network level, which the
node's own code does not know about). Pure subprocess calls to `ip` and `iptables`; needs root.

    with NetNS.create() as ns:                 # namespace + veth, host 10.a.b.1, ns 10.a.b.2
        subprocess.Popen(ns.exec_argv([python, "-m", "agent", "--connect",
                                       f"tcp/{ns.host_ip}:7447", ...]))
        ns.block()                             # DROP everything in and out of the namespace
        ns.unblock()
    # the namespace (and with it the veth pair) is gone, even on an exception
"""

from __future__ import annotations

import contextlib
import os
import random
import shutil
import subprocess
import uuid
from dataclasses import dataclass, field

#: The iptables rules of NetNS.block, per chain: drop every packet not on the loopback.
_DROP = {
    "INPUT": ("!", "-i", "lo", "-j", "DROP"),
    "OUTPUT": ("!", "-o", "lo", "-j", "DROP"),
}


class NetnsError(RuntimeError):
    """A namespace, link or rule could not be set up (the message has the command's stderr)."""


def _run(argv: list[str], check: bool = True) -> subprocess.CompletedProcess[str]:
    p = subprocess.run(argv, capture_output=True, text=True, timeout=30)
    if check and p.returncode != 0:
        raise NetnsError(f"{' '.join(argv)}: exit {p.returncode}: {p.stderr.strip()}")
    return p


def unavailable() -> str | None:
    """Why namespaces cannot be used here (None: they can): root, ip, iptables, a namespace
    that can be created and in which iptables runs."""
    if os.geteuid() != 0:
        return "needs root (ip netns, iptables)"
    for tool in ("ip", "iptables"):
        if shutil.which(tool) is None:
            return f"needs {tool} (apt-get install iproute2 iptables)"
    try:
        with NetNS.create(veth=False) as ns:
            ns.run(["iptables", "-L", "OUTPUT", "-n"])
    except (NetnsError, OSError, subprocess.TimeoutExpired) as e:
        return f"network namespaces or iptables do not work here: {e}"
    return None


@dataclass
class NetNS:
    """One named network namespace, optionally with a veth pair to the host."""

    name: str
    host_if: str = ""
    ns_if: str = ""
    host_ip: str = ""
    ns_ip: str = ""
    blocked: bool = False
    _made: list[str] = field(default_factory=list)

    @classmethod
    def create(cls, *, veth: bool = True, tag: str = "isapf") -> NetNS:
        """A new namespace with a unique name (and a veth pair on a random 10.x.y.0/30)."""
        u = uuid.uuid4().hex[:6]
        ns = cls(name=f"{tag}-{u}")
        try:
            _run(["ip", "netns", "add", ns.name])
            ns._made.append("netns")
            ns.run(["ip", "link", "set", "lo", "up"])
            if veth:
                ns.host_if, ns.ns_if = f"vh{u}", f"vn{u}"  # <= 15 characters
                a, b = random.randint(16, 250), random.randint(0, 63) * 4
                ns.host_ip, ns.ns_ip = f"10.{a}.{b}.1", f"10.{a}.{b}.2"
                _run(["ip", "link", "add", ns.host_if, "type", "veth", "peer", "name", ns.ns_if])
                ns._made.append("veth")
                _run(["ip", "link", "set", ns.ns_if, "netns", ns.name])
                _run(["ip", "addr", "add", f"{ns.host_ip}/30", "dev", ns.host_if])
                _run(["ip", "link", "set", ns.host_if, "up"])
                ns.run(["ip", "addr", "add", f"{ns.ns_ip}/30", "dev", ns.ns_if])
                ns.run(["ip", "link", "set", ns.ns_if, "up"])
        except BaseException:
            ns.delete()
            raise
        return ns

    def exec_argv(self, argv: list[str]) -> list[str]:
        """The command line that runs `argv` inside the namespace."""
        return ["ip", "netns", "exec", self.name, *argv]

    def run(self, argv: list[str], check: bool = True) -> subprocess.CompletedProcess[str]:
        return _run(self.exec_argv(argv), check=check)

    def block(self) -> None:
        """Drop every packet into and out of the namespace (except its loopback)."""
        for chain, rule in _DROP.items():
            self.run(["iptables", "-I", chain, "1", *rule])
        self.blocked = True

    def unblock(self) -> None:
        """Remove the rules of `block` (quietly if they are not there)."""
        for chain, rule in _DROP.items():
            self.run(["iptables", "-D", chain, *rule], check=False)
        self.blocked = False

    def delete(self) -> None:
        """Remove the namespace (its end of the veth goes with it) and the host end."""
        if "veth" in self._made:
            _run(["ip", "link", "del", self.host_if], check=False)
        if "netns" in self._made:
            _run(["ip", "netns", "del", self.name], check=False)
        self._made.clear()

    def __enter__(self) -> NetNS:
        return self

    def __exit__(self, *exc: object) -> None:
        with contextlib.suppress(Exception):
            self.delete()


def leftovers(tag: str = "isapf") -> list[str]:
    """Namespaces with this tag that are still there (for tests that check their cleanup)."""
    p = _run(["ip", "netns", "list"], check=False)
    return [ln.split()[0] for ln in p.stdout.splitlines() if ln.startswith(f"{tag}-")]


def link(a: NetNS, b: NetNS) -> tuple[str, str]:
    """A veth pair between two namespaces (two hosts on one wire): returns (a's IP, b's IP).
    The pair goes when either namespace is deleted."""
    u = uuid.uuid4().hex[:6]
    ia, ib = f"va{u}", f"vb{u}"
    x, y = random.randint(16, 250), random.randint(0, 63) * 4
    ipa, ipb = f"10.{x}.{y}.1", f"10.{x}.{y}.2"
    _run(["ip", "link", "add", ia, "type", "veth", "peer", "name", ib])
    try:
        _run(["ip", "link", "set", ia, "netns", a.name])
        _run(["ip", "link", "set", ib, "netns", b.name])
    except BaseException:
        _run(["ip", "link", "del", ia], check=False)
        raise
    a.run(["ip", "addr", "add", f"{ipa}/30", "dev", ia])
    a.run(["ip", "link", "set", ia, "up"])
    b.run(["ip", "addr", "add", f"{ipb}/30", "dev", ib])
    b.run(["ip", "link", "set", ib, "up"])
    return ipa, ipb
