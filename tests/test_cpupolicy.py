"""`--cpu-policy` (isapf/cpupolicy.py): `isapf run` puts every process it starts, and each
of their threads, under SCHED_BATCH by default, or keeps them normal when asked; the
launcher's own policy is set for the run and given back after it."""

from __future__ import annotations

import os
import subprocess
import threading
import time
from pathlib import Path

import psutil
import pytest
from swarm_util import ISAPF, kill_tree, summary

from isapf.cpupolicy import cpu_policy, cpu_policy_of, set_cpu_policy

pytestmark = pytest.mark.skipif(
    not hasattr(os, "sched_setscheduler"), reason="Linux scheduling policies"
)


def _in_thread(fn):  # type: ignore[no-untyped-def]
    """Run `fn` on a fresh thread (a policy is per thread: the test's own stays as it is)."""
    box: dict[str, object] = {}

    def run() -> None:
        try:
            box["v"] = fn()
        except BaseException as e:  # pragma: no cover - re-raised below
            box["e"] = e

    t = threading.Thread(target=run)
    t.start()
    t.join()
    if "e" in box:
        raise box["e"]  # type: ignore[misc]
    return box["v"]


def test_a_thread_started_under_batch_inherits_it_and_the_block_gives_it_back():
    def body() -> tuple[str, str, str, str]:
        before = cpu_policy()
        seen: list[str] = []
        with cpu_policy_of("batch"):
            inside = cpu_policy()
            t = threading.Thread(target=lambda: seen.append(cpu_policy()))
            t.start()
            t.join()
        return before, inside, seen[0], cpu_policy()

    before, inside, child, after = _in_thread(body)
    assert before == "normal"
    assert (inside, child) == ("batch", "batch")
    assert after == "normal"


def test_set_cpu_policy_names_a_bad_policy():
    with pytest.raises(ValueError, match=r"'fifo'.*batch, normal"):
        set_cpu_policy("fifo")


def _policies(root: psutil.Process) -> dict[str, set[str]]:
    """Every descendant's threads' policies, by process name (comm)."""
    out: dict[str, set[str]] = {}
    for p in root.children(recursive=True):
        try:
            name = p.name()
            tids = [t.id for t in p.threads()]
        except psutil.Error:
            continue
        for tid in tids:
            try:
                pol = cpu_policy(tid)
            except OSError:
                continue  # a thread that just ended
            out.setdefault(name, set()).add(pol)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["batch", "normal"])
def test_every_process_of_a_run_runs_under_the_policy(tmp_path: Path, policy: str):
    out = tmp_path / "run"
    args = ["run", "noncollaborative", "--mode", "realtime", "--rate", "10", "--max-steps", "80"]
    args += ["--out", str(out), "--no-plots", "--quiet", "--rmse-samples", "0"]
    if policy == "normal":
        args += ["--cpu-policy", "normal"]  # (batch is the default: no flag)
    p = subprocess.Popen([*ISAPF, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        root = psutil.Process(p.pid)
        seen: dict[str, set[str]] = {}
        launcher: set[str] = set()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and p.poll() is None:
            if {"agent1", "A1", "A3"} <= set(_policies(root)):
                time.sleep(0.5)  # every node has joined and started its threads
                seen = _policies(root)
                launcher = {cpu_policy(t.id) for t in root.threads()}
                break
            time.sleep(0.1)
        stdout, _ = p.communicate(timeout=120)
    finally:
        kill_tree(p.pid)
    assert p.returncode == 0, stdout.decode(errors="replace")[-3000:]
    assert {"agent1", "A1", "A3"} <= set(seen), seen
    assert len(seen) >= 5, seen  # python (router, world, template), agent1, A1..A3
    for name, pols in seen.items():
        assert pols == {policy}, (name, pols)
    assert policy in launcher  # its recorder's threads
    assert summary(out)["steps"] == 80
    # and the test process is as it was: the launcher gave its policy back
    assert _in_thread(cpu_policy) == "normal"
