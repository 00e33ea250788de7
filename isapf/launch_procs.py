"""The processes a processes-engine run starts: each child's command line, log and state, and
the group that starts, restarts and stops them (through the template process of
isapf/spawner.py, or one exec each)."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from isapf.spawner import ROLES as FORKED_ROLES
from isapf.spawner import Forked, Spawner

log = logging.getLogger("isapf.launcher")


class LaunchError(RuntimeError):
    """The swarm could not run (a node missing, the world or router died)."""


@dataclass
class Child:
    role: str
    id: str
    argv: list[str]
    env: dict[str, str]
    log_path: Path
    popen: subprocess.Popen[bytes] | Forked | None = None
    restarts: int = 0
    expected_exit: bool = False
    stopped: bool = False  # SIGSTOPped by a fault

    @property
    def pid(self) -> int | None:
        return self.popen.pid if self.popen is not None else None

    def alive(self) -> bool:
        return self.popen is not None and self.popen.poll() is None


@dataclass
class ProcessGroup:
    """The processes a launcher started, with their logs; stops them all on the way out."""

    log_dir: Path
    children: dict[tuple[str, str], Child] = field(default_factory=dict)
    history: list[dict[str, Any]] = field(default_factory=list)
    #: forks agents and anchors from one template process (isapf/spawner.py); None: exec
    spawner: Spawner | None = None
    spawner_pid: int | None = None
    #: what every child's environment adds (e.g. ISAPF_MAX_MESSAGE_SIZE, the run's limit)
    env: dict[str, str] = field(default_factory=dict)

    def start_spawner(self) -> None:
        """Start the template process (it imports the node code while the router starts);
        ISAPF_SPAWN=exec starts every node with its own `python -m <role>` instead."""
        if os.environ.get("ISAPF_SPAWN") == "exec":
            return
        e = {**os.environ, **self.env}
        e["ISAPF_PARENT_PID"] = str(os.getpid())
        e.setdefault("PYTHONUNBUFFERED", "1")
        self.spawner = Spawner(self.log_dir / "spawner.log", e)
        self.spawner_pid = self.spawner.proc.pid

    def start(
        self, role: str, node_id: str, argv: list[str], env: dict[str, str] | None = None
    ) -> Child:
        self.log_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        e = {**os.environ, **self.env}
        e["ISAPF_PARENT_PID"] = str(os.getpid())
        e.setdefault("PYTHONUNBUFFERED", "1")
        if role == "world":
            # its one big BLAS call (the network CRB of the record, never fed back to the
            # agents) is 15x slower on 2 threads when the cores are busy: OpenBLAS's threads
            # spin while the swarm's processes wait for a core (BENCHMARKS.md)
            e.setdefault("OPENBLAS_NUM_THREADS", "1")
            # a loaded launcher may take seconds to ask for the result; it stops the world
            # as soon as it has it
            e.setdefault("ISAPF_RESULT_LINGER", "10")
        if env:
            e.update(env)
        key = (role, node_id)
        child = self.children.get(key) or Child(
            role, node_id, argv, e, self.log_dir / f"{role}-{node_id}.log"
        )
        child.argv, child.env = argv, e
        sp = self.spawner
        if sp is not None and role in FORKED_ROLES and argv[1:3] == ["-m", role] and sp.alive():
            child.popen = sp.spawn(role, argv[3:], e, child.log_path, name=node_id)
        else:
            # owner-only: a log may hold what a node was told (a router's debug log, its config)
            fd = os.open(child.log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
            logf = os.fdopen(fd, "ab")
            child.popen = subprocess.Popen(
                argv,
                env=e,
                stdout=logf,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
            )
            logf.close()
        child.expected_exit = False
        child.stopped = False
        self.children[key] = child
        self.history.append({"role": role, "id": node_id, "pid": child.pid, "t": time.time()})
        return child

    def get(self, role: str, node_id: str) -> Child:
        try:
            return self.children[(role, node_id)]
        except KeyError:
            raise LaunchError(f"no {role} {node_id!r} was started by this launcher") from None

    def restart(self, role: str, node_id: str) -> Child:
        c = self.get(role, node_id)
        if c.alive():
            self.terminate(c)
        c.restarts += 1
        return self.start(role, node_id, c.argv, None)

    def kill(self, c: Child, sig: int = signal.SIGKILL) -> None:
        if c.popen is not None and c.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(c.popen.pid, sig)

    def terminate(self, c: Child, timeout: float = 5.0) -> None:
        c.expected_exit = True
        if c.popen is None or c.popen.poll() is not None:
            return
        if c.stopped:
            self.kill(c, signal.SIGCONT)
        self.kill(c, signal.SIGTERM)
        try:
            c.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill(c, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                c.popen.wait(2.0)

    def exited(self) -> list[Child]:
        """Children that exited without being asked to."""
        out = []
        for c in self.children.values():
            if c.popen is not None and c.popen.poll() is not None and not c.expected_exit:
                c.expected_exit = True  # report once
                out.append(c)
        return out

    def stop_all(
        self, timeout: float = 5.0, order: tuple[str, ...] = ("agent", "anchor", "world", "router")
    ) -> None:
        """SIGTERM everything (router last), then SIGKILL what is left after `timeout`."""
        by_role = {r: [c for c in self.children.values() if c.role == r] for r in order}
        others = [c for c in self.children.values() if c.role not in order]
        for group in [*(by_role[r] for r in order), others]:
            for c in group:
                c.expected_exit = True
                if c.alive():
                    if c.stopped:
                        self.kill(c, signal.SIGCONT)
                    self.kill(c, signal.SIGTERM)
            deadline = time.monotonic() + timeout
            for c in group:
                if c.popen is None:
                    continue
                try:
                    c.popen.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    log.warning("%s %s did not stop on SIGTERM: killing it", c.role, c.id)
                    self.kill(c)
                    with contextlib.suppress(subprocess.TimeoutExpired):
                        c.popen.wait(2.0)
        if self.spawner is not None and all(
            not c.alive() for c in self.children.values() if isinstance(c.popen, Forked)
        ):
            self.spawner.close()
            self.spawner = None


def node_argv(role: str, *args: str) -> list[str]:
    """Command line of a node process (`python -m <role> ...`; the router's is
    `python -m isapf.nodes_cli router ...`)."""
    if role == "router":
        return [sys.executable, "-m", "isapf.nodes_cli", "router", *args]
    return [sys.executable, "-m", role, *args]
