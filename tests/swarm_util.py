"""Helpers for tests that start real swarms: unique swarm names, free ports, cleanup."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import psutil

ISAPF = [sys.executable, "-m", "isapf.cli"]


def swarm_name(tag: str = "t") -> str:
    return f"{tag}-{uuid.uuid4().hex[:8]}"


def run_cli(
    args: list[str], *, timeout: float = 300, check: bool = True, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    e = dict(os.environ)
    if env:
        e.update(env)
    p = subprocess.run([*ISAPF, *args], capture_output=True, text=True, timeout=timeout, env=e)
    if check and p.returncode != 0:
        raise AssertionError(
            f"isapf {' '.join(args)} exited {p.returncode}\n"
            f"stdout:\n{p.stdout}\nstderr:\n{p.stderr[-4000:]}"
        )
    return p


def open_client(endpoint: str, timeout: float = 30.0) -> Any:
    """A Zenoh client session on `endpoint`, retried until the router there accepts it: a
    router process just started may take seconds to listen on a loaded machine."""
    import zenoh

    from isapf.zsession import client_config

    deadline = time.monotonic() + timeout
    while True:
        try:
            return zenoh.open(client_config([endpoint]))
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def summary(out: Path) -> dict[str, Any]:
    return json.loads((Path(out) / "summary.json").read_text())


def alive_pids(pids: list[int]) -> list[int]:
    out = []
    for pid in pids:
        with contextlib.suppress(psutil.NoSuchProcess):
            p = psutil.Process(pid)
            if p.status() != psutil.STATUS_ZOMBIE:
                out.append(pid)
    return out


def descendants_of_env(parent_pid: int) -> list[int]:
    """Processes that a launcher with this pid started (they carry ISAPF_PARENT_PID)."""
    out = []
    for p in psutil.process_iter(["pid", "environ", "status"]):
        with contextlib.suppress(psutil.Error):
            env = p.info.get("environ") or {}
            if env.get("ISAPF_PARENT_PID") == str(parent_pid) and p.info["status"] != "zombie":
                out.append(p.info["pid"])
    return out


def wait_gone(pids: list[int], timeout: float = 10.0) -> list[int]:
    deadline = time.monotonic() + timeout
    left = alive_pids(pids)
    while left and time.monotonic() < deadline:
        time.sleep(0.1)
        left = alive_pids(left)
    return left


def kill_tree(pid: int) -> None:
    """Last-resort cleanup of a launcher and everything it started."""
    kids = descendants_of_env(pid)
    for p in [pid, *kids]:
        with contextlib.suppress(ProcessLookupError):
            os.kill(p, signal.SIGKILL)


def agent_messages(out: Path, what: str) -> dict[tuple[str, int], dict[str, Any]]:
    """A run directory's last recorded `obs` or `report` message of each (agent, step)."""
    from isapf.record import iter_messages

    found = {}
    for topic, m, _ in iter_messages(out):
        parts = topic.split("/")
        if len(parts) >= 5 and parts[-1] == what and parts[-3] == "agent":
            found[(parts[-2], int(m["step"]))] = m
    return found
