"""The CPU scheduling policy of a run's processes (`--cpu-policy`).

Ground floor (standard library only). `batch` is Linux's SCHED_BATCH: the same share of the
CPU as `normal` (SCHED_OTHER, at the same nice value), but a woken thread does not preempt
the one running; it waits for that one's time slice. When the world sends a step's
observations to 100 agents on 2 cores, each agent woken by its message would otherwise
interrupt the router as it forwards the rest, and each report would interrupt an agent to
wake the router, the world and the recorder: under batch they run one after another, with
fewer switches and warmer caches (BENCHMARKS.md, "SCHED_BATCH"). `isapf run` runs its
router, world, agents, anchors and its own recorder so, and an `isapf compose` file its
services; a node started on its own (`isapf agent`) keeps the normal policy unless asked.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator

from isapf.options import POLICIES

log = logging.getLogger("isapf.cpupolicy")


def set_cpu_policy(policy: str) -> bool:
    """Put the calling thread (and so every thread it starts after this) under `policy`;
    True if it took. Call it before the process starts its threads: Linux sets the policy
    per thread and a new thread inherits its creator's. Where the call is missing (not
    Linux) or refused (a container's seccomp), the process runs on under the policy it has
    and the log says so."""
    if policy not in POLICIES:
        raise ValueError(f"cpu policy {policy!r}: expected one of {', '.join(POLICIES)}")
    setter = getattr(os, "sched_setscheduler", None)
    if setter is None:
        log.info("cpu policy %s: not available on this system; running as it is", policy)
        return False
    code = os.SCHED_BATCH if policy == "batch" else os.SCHED_OTHER
    try:
        setter(0, code, os.sched_param(0))
    except OSError as e:
        log.warning("cpu policy %s: refused (%s); running as it is", policy, e)
        return False
    return True


def cpu_policy(tid: int = 0) -> str:
    """Thread `tid`'s policy (0: the calling thread's) by this module's names ("other":
    neither)."""
    getter = getattr(os, "sched_getscheduler", None)
    if getter is None:
        return "normal"
    code = getter(tid)
    return "batch" if code == os.SCHED_BATCH else "normal" if code == os.SCHED_OTHER else "other"


@contextlib.contextmanager
def cpu_policy_of(policy: str) -> Iterator[None]:
    """The calling thread under `policy` for the block (the threads it starts keep it), then
    back to the policy it had: the launcher's own threads, without leaving a caller (a test
    calling the CLI in its process) under batch."""
    before = cpu_policy()
    changed = before != policy and before in POLICIES and set_cpu_policy(policy)
    try:
        yield
    finally:
        if changed:
            set_cpu_policy(before)
