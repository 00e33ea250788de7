"""Will a swarm fit in this machine's memory? Checked by `isapf run` before it starts one.

The estimate is what each process keeps to itself, measured (BENCHMARKS.md, "Start-up and
memory"): agents and anchors are forked from one template process (isapf/spawner.py), so the
imported code is shared and each adds its own memory only, which grows with the size of its
local network (its Fisher matrix is 2N x 2N). The available memory is the kernel's
MemAvailable, or the cgroup's limit if that is lower, or ISAPF_MEMORY_MB if it is set.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from isapf.scenario import Scenario

#: Private memory of one agent process (MB) at a small local network, measured at 32 agents
#: (13-14 MB), with a margin.
AGENT_MB = 18.0
ANCHOR_MB = 15.0
#: template (shared code, counted once), router, world, the launcher and its recorder
FIXED_MB = 45.0 + 60.0 + 60.0 + 90.0
#: per agent in the world (observations, record), the router (a link) and the recorder
PER_AGENT_SHARED_MB = 0.6
ENV = "ISAPF_MEMORY_MB"


class TooLarge(RuntimeError):
    """The swarm would not fit in the memory available; the message says how much of each."""


@dataclass
class Estimate:
    agents: int
    anchors: int
    agent_mb: float
    total_mb: float


def estimate(scen: Scenario) -> Estimate:
    """Memory (MB) a swarm of processes for `scen` needs, all processes together."""
    na, nb = len(scen.agents), len(scen.anchors)
    n = 2 * na  # the size of an agent's Fisher matrix when it hears every other agent
    k = dict(scen.options).get("neighbours")  # K: a bounded local network
    if isinstance(k, int) and k > 0:
        n = 2 * min(na, k + 1)
    # a few n x n float64 arrays live at once in the brain's step
    agent_mb = AGENT_MB + 6 * 8 * n * n / 2**20
    total = FIXED_MB + na * (agent_mb + PER_AGENT_SHARED_MB) + nb * ANCHOR_MB
    return Estimate(na, nb, agent_mb, total)


def available_mb() -> tuple[float, str]:
    """Memory this swarm may use (MB), and where the number comes from."""
    forced = os.environ.get(ENV)
    if forced:
        try:
            return float(forced), ENV
        except ValueError:
            raise TooLarge(f"{ENV}={forced!r}: expected a number of megabytes") from None
    avail, where = float("inf"), "unknown"
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail, where = int(line.split()[1]) / 1024, "MemAvailable in /proc/meminfo"
    except OSError:
        pass
    try:  # cgroup v2: a container's limit
        cg = Path("/sys/fs/cgroup")
        lim = (cg / "memory.max").read_text().strip()
        if lim != "max":
            free = (int(lim) - int((cg / "memory.current").read_text())) / 2**20
            if free < avail:
                avail, where = free, "the cgroup's memory.max"
    except (OSError, ValueError):
        pass
    return avail, where


def check_fits(scen: Scenario) -> Estimate:
    """Raise TooLarge, naming the estimate and the memory available, if it does not fit."""
    est = estimate(scen)
    avail, where = available_mb()
    if est.total_mb > avail:
        raise TooLarge(
            f"{scen.name}: a swarm of {est.agents} agent and {est.anchors} anchor processes "
            f"needs about {est.total_mb / 1024:.1f} GB ({est.agent_mb:.0f} MB per agent), but "
            f"{avail / 1024:.1f} GB is available ({where}): run fewer agents, free memory, or "
            f"set {ENV} to allow more"
        )
    return est
