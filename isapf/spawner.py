"""Start many agent and anchor processes fast: fork them from a template process.

`python -m agent` imports numpy, zenoh and the node code again in every process: ~0.3 s of
CPU each, 30 s for a 100-agent swarm on 2 cores, most of its start-up. The launcher instead
starts one template process (`python -m isapf.spawn_template`) that imports the node code once and
forks each node from it on request (a few ms each); every node is still its own OS process,
with its own session, log file and pid, and runs exactly what `python -m <role>` runs.

The template is single-threaded (a fork copies only the calling thread) and never opens a
Zenoh session. It dies with the launcher, and its children with it (PR_SET_PDEATHSIG).
Requests and answers are JSON lines on its stdin/stdout:
    -> {"tag": 1, "role": "agent", "args": [...], "env": {...}, "log": "path"}
    <- {"tag": 1, "pid": 1234}            (or {"tag": 1, "error": "..."})
    <- {"exit": 1234, "code": -9}          (a child ended: its exit code, -N for signal N)
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

#: The roles the template can fork (what it imports).
ROLES = ("agent", "anchor")


# -- the launcher's side ---------------------------------------------------------------------


class SpawnError(RuntimeError):
    """The template could not start or fork a node."""


class Forked:
    """A node forked by the template, with the part of Popen's interface the launcher uses."""

    def __init__(self, spawner: Spawner, pid: int, argv: list[str]) -> None:
        self.spawner = spawner
        self.pid = pid
        self.args = argv
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            self.returncode = self.spawner.exit_code(self.pid)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() >= deadline:
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
            time.sleep(0.01)
        assert self.returncode is not None
        return self.returncode


class Spawner:
    """The launcher's handle on a template process."""

    def __init__(self, log_path: Path, env: dict[str, str]) -> None:
        log_path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)  # owner-only
        with os.fdopen(fd, "ab") as logf:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "isapf.spawn_template"],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=logf,
                env=env,
                start_new_session=True,
            )
        self.log_path = log_path
        self._lock = threading.Lock()
        self._cv = threading.Condition()
        self._answers: dict[int, dict[str, Any]] = {}
        self._exits: dict[int, int] = {}
        self._tag = 0
        self.ready = threading.Event()
        self.template_pid: int | None = None
        self._alive, self._alive_at = True, 0.0
        threading.Thread(target=self._read, daemon=True, name="spawner").start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            try:
                m = json.loads(line)
            except ValueError:
                continue
            with self._cv:
                if "ready" in m:
                    self.template_pid = int(m["ready"])
                    self.ready.set()
                elif "exit" in m:
                    self._exits[int(m["exit"])] = int(m["code"])
                elif "tag" in m:
                    self._answers[int(m["tag"])] = m
                self._cv.notify_all()
        with self._cv:  # the template is gone
            self._cv.notify_all()

    def alive(self) -> bool:
        now = time.monotonic()  # asked for every child every 0.1 s: one waitpid will do
        if now - self._alive_at > 0.05:
            self._alive, self._alive_at = self.proc.poll() is None, now
        return self._alive

    def wait_ready(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while not self.ready.wait(0.1):
            if not self.alive() or time.monotonic() > deadline:
                return False
        return True

    def spawn(
        self, role: str, args: list[str], env: dict[str, str], log: Path, name: str = ""
    ) -> Forked:
        if not self.wait_ready(120.0):
            raise SpawnError(f"the spawner did not start (see {self.log_path})")
        with self._lock:
            self._tag += 1
            tag = self._tag
            req = {"tag": tag, "role": role, "args": args, "env": env, "log": str(log)}
            req["name"] = name
            assert self.proc.stdin is not None
            try:
                self.proc.stdin.write((json.dumps(req) + "\n").encode())
                self.proc.stdin.flush()
            except OSError as e:
                raise SpawnError(f"the spawner is gone: {e} (see {self.log_path})") from None
        deadline = time.monotonic() + 30.0
        with self._cv:
            while tag not in self._answers:
                if not self.alive() or time.monotonic() > deadline:
                    raise SpawnError(f"the spawner did not answer (see {self.log_path})")
                self._cv.wait(0.1)
            ans = self._answers.pop(tag)
        if "error" in ans:
            raise SpawnError(f"could not fork {role}: {ans['error']}")
        return Forked(self, int(ans["pid"]), [sys.executable, "-m", role, *args])

    def exit_code(self, pid: int) -> int | None:
        with self._cv:
            code = self._exits.get(pid)
        if code is not None or self.alive():
            return code
        # the template died: its children got SIGTERM (PR_SET_PDEATHSIG) or are going
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return -signal.SIGTERM
        except PermissionError:
            return None
        return None

    def close(self, timeout: float = 5.0) -> None:
        """EOF to the template: it SIGTERMs what is left, reaps, and exits."""
        with self._lock, contextlib.suppress(OSError):
            if self.proc.stdin is not None:
                self.proc.stdin.close()
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(2.0)
