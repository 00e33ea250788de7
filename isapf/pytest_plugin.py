"""The pytest plugin of isapf, registered by installing it (entry point `pytest11`).

The fixture `isapf_run` is `isapf.run` (isapf/api.py) with the run directory under the
test's `tmp_path` unless `out=` is given, no plots unless `plots=True`, and every process a
run started stopped at teardown, also when the test failed or was interrupted. The
assertions of fault tests are in `isapf.testing` (re-exported here).

    from isapf.testing import assert_completed, assert_lost_and_recovered

    def test_partition(isapf_run):
        r = isapf_run("collaborative", zis=0.4, seed=1, faults="examples/faults/partition.toml")
        assert_lost_and_recovered(r, "agent1", lost_at=150, recovered_at=250)
        assert_completed(r)
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from isapf.testing import (
    assert_completed,
    assert_digest_differs,
    assert_lost_and_recovered,
    assert_no_missed_step,
    assert_same_digest,
)

__all__ = [
    "Runner",
    "assert_completed",
    "assert_digest_differs",
    "assert_lost_and_recovered",
    "assert_no_missed_step",
    "assert_same_digest",
    "isapf_run",
]

# -- processes ---------------------------------------------------------------------------------


def _stat(pid: int) -> tuple[int, int] | None:
    """(parent pid, start time in clock ticks) of a live process, from /proc (Linux)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    rest = text[text.rindex(")") + 2 :].split()  # after "pid (comm) "
    if rest[0] == "Z":
        return None  # a zombie is gone already
    return int(rest[1]), int(rest[19])


def descendants(root: int | None = None) -> set[tuple[int, int]]:
    """(pid, start time) of every live descendant of `root` (default: this process)."""
    root = os.getpid() if root is None else root
    kids: dict[int, list[tuple[int, int]]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            st = _stat(int(d))
            if st is not None:
                kids.setdefault(st[0], []).append((int(d), st[1]))
    out: set[tuple[int, int]] = set()
    todo = [root]
    while todo:
        for pid, start in kids.get(todo.pop(), []):
            if (pid, start) not in out:
                out.add((pid, start))
                todo.append(pid)
    return out


def _alive(p: tuple[int, int]) -> bool:
    st = _stat(p[0])
    return st is not None and st[1] == p[1]


def stop_processes(procs: set[tuple[int, int]], grace_s: float = 3.0) -> list[int]:
    """SIGTERM, then SIGKILL after `grace_s`, every process of `procs` still alive (a pid
    reused by another process since is left alone); returns the pids it had to signal."""
    live = [p for p in procs if _alive(p)]
    for pid, _ in live:
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    while time.monotonic() < deadline and any(_alive(p) for p in live):
        time.sleep(0.05)
    for p in live:
        if _alive(p):
            with contextlib.suppress(OSError):
                os.kill(p[0], signal.SIGKILL)
    for pid, _ in live:  # reap our own children (no zombies left behind)
        with contextlib.suppress(OSError):
            os.waitpid(pid, os.WNOHANG)
    return [pid for pid, _ in live]


# -- the fixture ---------------------------------------------------------------------------


class Runner:
    """What the fixture `isapf_run` is: call it as `isapf.run`; `runs` are the runs it made,
    `started` the processes they started."""

    def __init__(self, tmp_path: Path, *, plots: bool = False) -> None:
        self.tmp_path = Path(tmp_path)
        self.plots = plots
        self.runs: list[Any] = []
        self.started: set[tuple[int, int]] = set()

    def __call__(self, scenario: str | Path, **options: Any) -> Any:
        import isapf

        options.setdefault("plots", self.plots)
        if options.get("out") is None:
            name = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(str(scenario)).stem)
            options["out"] = self.tmp_path / f"run{len(self.runs) + 1}-{name}"
        with self.tracking():
            r = isapf.run(scenario, **options)
        self.runs.append(r)
        return r

    def sweep(self, scenario: str | Path, **options: Any) -> Any:
        """`isapf.sweep`, its directory under tmp_path unless `out=` is given."""
        import isapf

        options.setdefault("plots", self.plots)
        if options.get("out") is None:
            options["out"] = self.tmp_path / f"sweep{len(self.runs) + 1}"
        with self.tracking():
            s = isapf.sweep(scenario, **options)
        self.runs.append(s)
        return s

    @contextlib.contextmanager
    def tracking(self) -> Iterator[None]:
        """Remember every process started meanwhile (stopped at teardown if still alive)."""
        before = descendants()
        try:
            yield
        finally:
            self.started |= descendants() - before

    def close(self) -> list[int]:
        """Stop every process the runs started that is still alive (the pids it stopped)."""
        return stop_processes(self.started)


@pytest.fixture
def isapf_run(tmp_path: Path) -> Iterator[Runner]:
    """`isapf.run` for a test: the run directory under tmp_path, no plots (plots=True for
    them), and at teardown every process it started stopped, pass or fail."""
    runner = Runner(tmp_path)
    try:
        yield runner
    finally:
        runner.close()
