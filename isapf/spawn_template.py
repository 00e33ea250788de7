"""The template process of `isapf.spawner` (`python -m isapf.spawn_template`): imports the
node code once and forks each agent or anchor from it on request, each child running what
`python -m <role>` runs. It sits on the commands' floor (it runs the roles' command lines);
the launcher's side of it, `isapf.spawner`, on the engines' floor.
"""

from __future__ import annotations

import contextlib
import gc
import json
import os
import select
import signal
import sys
import time
from typing import Any

from isapf.spawner import ROLES


def _child(req: dict[str, Any], out_fd: int) -> None:
    """In the forked child: become `python -m <role> ARGS` with its own log; never returns."""
    code = 1
    try:
        os.setsid()
        os.close(out_fd)
        fd = os.open(req["log"], os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.close(null)
        sys.stdin = open(0, closefd=False)  # noqa: SIM115 - the process's own fds
        sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
        sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
        for s in (signal.SIGINT, signal.SIGTERM, signal.SIGCHLD, signal.SIGPIPE):
            signal.signal(s, signal.SIG_DFL)
        os.environ.clear()
        os.environ.update(req["env"])
        os.environ["ISAPF_PARENT_PID"] = str(os.getppid())  # its parent is this template
        _set_name(str(req.get("name") or req["role"]))
        from isapf.nodes_cli import role_main

        sys.argv = [f"-m {req['role']}", *req["args"]]
        code = role_main(req["role"], list(req["args"]))
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:  # report anything, then exit
        import traceback

        traceback.print_exc()
        code = 1
    finally:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(int(code) & 0xFF)


def _set_name(name: str) -> None:
    """The process name `ps` and /proc/PID/comm show (15 bytes), e.g. the node id."""
    with contextlib.suppress(Exception):
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        libc.prctl(15, name.encode()[:15] + b"\0", 0, 0, 0)  # PR_SET_NAME


def _write(fd: int, msg: dict[str, Any]) -> None:
    os.write(fd, (json.dumps(msg) + "\n").encode())


def serve() -> int:
    """The template's loop: fork on request, report every child's exit; stop at EOF."""
    from isapf.zsession import die_with_parent

    die_with_parent()
    # what `python -m agent|anchor` imports, done once here
    import agent.node  # noqa: F401
    import anchor.node  # noqa: F401
    import isapf.cli
    import isapf.nodes_cli  # noqa: F401

    # what was imported is every fork's: out of their garbage collections (a full one walked
    # all of it, cold, in each of 136 processes) and so out of their copy-on-write pages
    gc.collect()
    gc.freeze()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the launcher decides when we stop
    out_fd = os.dup(1)
    os.dup2(2, 1)  # anything printed by mistake goes to the log, not into the answers
    inp = os.fdopen(0, "rb", buffering=0)
    buf = b""
    children: set[int] = set()
    open_in = True
    _write(out_fd, {"ready": os.getpid()})
    while open_in or children:
        if open_in:
            r, _, _ = select.select([inp], [], [], 0.05)
            if r:
                chunk = os.read(0, 65536)
                if not chunk:
                    open_in = False
                    for pid in children:  # the launcher is gone or done: so are they
                        with contextlib.suppress(ProcessLookupError):
                            os.kill(pid, signal.SIGTERM)
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    req = json.loads(line)
                    if req.get("role") not in ROLES:
                        _write(out_fd, {"tag": req.get("tag"), "error": "unknown role"})
                        continue
                    try:
                        pid = os.fork()
                    except OSError as e:
                        _write(out_fd, {"tag": req.get("tag"), "error": str(e)})
                        continue
                    if pid == 0:
                        _child(req, out_fd)
                    children.add(pid)
                    _write(out_fd, {"tag": req.get("tag"), "pid": pid})
        else:
            time.sleep(0.05)
        while children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                children.clear()
                break
            if pid == 0:
                break
            children.discard(pid)
            with contextlib.suppress(OSError):
                _write(out_fd, {"exit": pid, "code": os.waitstatus_to_exitcode(status)})
    return 0


if __name__ == "__main__":
    sys.exit(serve())
