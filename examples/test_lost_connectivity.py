"""Fault-injection tests as a user of isapf writes them: the fixture `isapf_run` (installed
with isapf, isapf/pytest_plugin.py) runs a real multi-process swarm on an embedded Zenoh
router, with its run directory under the test's tmp_path and every process stopped at
teardown; `isapf.testing` has the assertions. Run them with `pytest examples/`.
"""

from pathlib import Path

import pytest

from isapf.testing import (
    assert_completed,
    assert_digest_differs,
    assert_lost_and_recovered,
    assert_no_missed_step,
    assert_same_digest,
)

FAULTS = Path(__file__).parent / "faults"
MISSION = {"zis": 0.4, "seed": 1, "rmse_samples": 0}

pytestmark = pytest.mark.slow  # real swarms: seconds each (the project's slow tier)


def test_a_partitioned_agent_rejoins_and_completes(isapf_run):
    """agent1 is cut from the router at step 150 for 100 steps: the world sees it go and come
    back at those steps, and the mission still completes without a missed step."""
    r = isapf_run("collaborative", faults=FAULTS / "partition.toml", **MISSION)
    assert_lost_and_recovered(r, "agent1", lost_at=150, recovered_at=250)
    assert_no_missed_step(r)
    assert_completed(r)


def test_the_partition_changes_the_mission_the_same_way_every_time(isapf_run):
    """The processes swarm and the in-process engine, with the same seed and fault plan, give
    the same trajectories bit for bit; a clean run gives others."""
    plan = FAULTS / "partition.toml"
    swarm = isapf_run("collaborative", faults=plan, **MISSION)
    alone = isapf_run("collaborative", engine="inprocess", faults=plan, **MISSION)
    clean = isapf_run("collaborative", engine="inprocess", **MISSION)
    assert_same_digest(swarm, alone)
    assert_digest_differs(swarm, clean)


def test_a_slow_agent_is_waited_for(isapf_run):
    """agent1's computer is overloaded for two steps (2.5 s each, beyond the 2 s step
    deadline): lockstep waits for it, so no step is missed and the mission is the clean
    one."""
    slow = isapf_run("collaborative", faults=FAULTS / "slow.toml", **MISSION)
    clean = isapf_run("collaborative", engine="inprocess", **MISSION)
    assert_no_missed_step(slow)
    assert_same_digest(slow, clean)


def test_a_killed_agent_is_restarted_where_it_was(isapf_run):
    """kill -9 of agent2 at step 150; the launcher starts it again at step 250 and it carries
    on from its last report."""
    r = isapf_run("collaborative", faults=FAULTS / "kill.toml", **MISSION)
    assert_lost_and_recovered(r, "agent2", lost_at=150, recovered_at=250)
    assert_completed(r)
    assert r.summary["events"]["node_lost"] == 1
