"""Determinism (README.md, "The swarm of processes"): every draw is keyed, so a mission's
ground truth depends only on (scenario, options, seed, z_is) -- not on the batch it runs in,
nor on call order."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from isapf import engine, scenario
from isapf.params import Options

#: Missions are capped so the whole file stays fast; 60 steps cover start-up, links coming and
#: going in the collaborative scenario, and the first waypoint approach.
CAP = 60
PAPER = ("noncollaborative", "collaborative")


def capped(name: str, steps: int = CAP) -> scenario.Scenario:
    return scenario.load(name).with_params(max_steps=steps)


def run(scen, opts, seeds, zis, **kw):
    return engine.simulate(scen, opts, list(seeds), list(zis), **kw)


@pytest.mark.parametrize("name", PAPER)
def test_same_seed_same_digest(name):
    scen = capped(name)
    opts = Options()
    a = run(scen, opts, [7], [0.4])[0]
    b = run(scen, opts, [7], [0.4])[0]
    assert a.truth_digest == b.truth_digest
    np.testing.assert_array_equal(a.truth, b.truth)
    np.testing.assert_array_equal(a.crb, b.crb)
    np.testing.assert_array_equal(a.final_error, b.final_error)
    assert a.steps == b.steps == CAP


@pytest.mark.parametrize("name", PAPER)
@pytest.mark.parametrize("positions", ["estimated", "true"])
def test_other_seed_other_digest(name, positions):
    scen = capped(name, 30)
    opts = Options(positions=positions)
    a, b = run(scen, opts, [7, 8], [0.4, 0.4])
    assert a.truth_digest != b.truth_digest
    # the start is the scenario's, the same for every seed; the first move already differs
    np.testing.assert_array_equal(a.truth[0], b.truth[0])
    assert not np.array_equal(a.truth[1:], b.truth[1:])


def test_seed_sensitivity_is_not_low_bits_only():
    scen = capped("noncollaborative", 20)
    digests = {r.truth_digest for r in run(scen, Options(), [0, 1, 2**32, 2**63], [0.0] * 4)}
    assert len(digests) == 4


def test_truth_digest_contract():
    """sha256 of the float64 truth (steps+1, agents, 2), C order, agents sorted by id."""
    scen = capped("collaborative", 25)
    r = run(scen, Options(), [3], [0.4])[0]
    assert r.truth.shape == (r.steps + 1, len(scen.agents), 2)
    assert r.truth.dtype == np.float64
    want = hashlib.sha256(np.ascontiguousarray(r.truth, dtype=np.float64).tobytes()).hexdigest()
    assert r.truth_digest == want == engine.truth_digest(r.truth)
    np.testing.assert_array_equal(r.truth[0], scen.starts())
    assert scen.agent_ids == sorted(scen.agent_ids)


@pytest.mark.parametrize("name", PAPER)
@pytest.mark.parametrize("positions", ["estimated", "true"])
def test_mission_in_a_batch_equals_mission_alone(name, positions):
    scen = capped(name)
    opts = Options(positions=positions)
    seeds = [11, 22, 33, 44]
    zis = [0.0, 0.4, 0.9, 0.4]
    batch = run(scen, opts, seeds, zis)
    assert [r.index for r in batch] == [0, 1, 2, 3]
    for s, z, rb in zip(seeds, zis, batch):
        alone = run(scen, opts, [s], [z])[0]
        assert (rb.seed, rb.z_is) == (s, z)
        assert rb.truth_digest == alone.truth_digest, (s, z)
        np.testing.assert_array_equal(rb.truth, alone.truth)
        np.testing.assert_array_equal(rb.crb, alone.crb)
        np.testing.assert_array_equal(rb.final_error, alone.final_error)
    # and the batch order does not matter either
    rev = run(scen, opts, seeds[::-1], zis[::-1])
    for rb, rr in zip(batch, rev[::-1]):
        assert rb.truth_digest == rr.truth_digest


def _short_scenario(goal_thres: float) -> scenario.Scenario:
    """Two agents with nearby waypoints: missions finish at different steps, so the engine
    compacts finished missions out of the running batch."""
    return scenario.from_dict(
        {
            "name": "short",
            "params": {"max_steps": 150, "goal_thres": goal_thres},
            "anchors": [
                {"id": "A1", "pos": [0.0, 20.0]},
                {"id": "A2", "pos": [24.0, 20.0]},
                {"id": "A3", "pos": [8.0, 0.0]},
            ],
            "agents": [
                {"id": "agent1", "start": [6.0, 10.0], "waypoints": [[8.0, 11.0]]},
                {"id": "agent2", "start": [16.0, 10.0], "waypoints": [[15.0, 12.0], [13, 13]]},
            ],
        }
    )


@pytest.mark.parametrize(
    ("positions", "goal_thres"), [("true", 0.1), ("estimated", 1.0)], ids=["true", "estimated"]
)
def test_batch_compaction_keeps_missions_bit_identical(positions, goal_thres):
    scen = _short_scenario(goal_thres)
    opts = Options(positions=positions)
    seeds = [1, 2, 3, 4, 5, 6]
    zis = [0.0, 0.9, 0.3, 0.6, 0.0, 0.9]
    done = []
    batch = run(scen, opts, seeds, zis, on_done=done.append)
    steps = [r.steps for r in batch]
    # the point of the test: missions end at different steps (some maybe at the cap)
    assert len(set(steps)) >= 3, steps
    assert sorted(r.index for r in done) == list(range(6))
    # on_done is called as missions finish: in order of their end step
    assert [r.steps for r in done] == sorted(r.steps for r in done)
    for s, z, rb in zip(seeds, zis, batch):
        alone = run(scen, opts, [s], [z])[0]
        assert rb.steps == alone.steps
        assert rb.truth_digest == alone.truth_digest, (s, z)
        np.testing.assert_array_equal(rb.agent_steps, alone.agent_steps)
        np.testing.assert_array_equal(rb.waypoints_reached, alone.waypoints_reached)
        np.testing.assert_array_equal(rb.path_length, alone.path_length)


def test_agent_order_in_the_file_does_not_matter():
    """Agents and anchors are keyed by id and sorted: listing them in another order in the
    TOML gives the same mission, bit for bit."""
    raw = scenario.load("collaborative").to_dict()
    raw.pop("params")
    raw["params"] = {"max_steps": 40}
    a = scenario.from_dict(dict(raw))
    raw2 = dict(raw)
    raw2["agents"] = raw["agents"][::-1]
    raw2["anchors"] = raw["anchors"][::-1]
    b = scenario.from_dict(raw2)
    ra = run(a, Options(), [9], [0.4])[0]
    rb = run(b, Options(), [9], [0.4])[0]
    assert ra.truth_digest == rb.truth_digest


@pytest.mark.parametrize("name", PAPER)
def test_joint_estimator_runs_and_is_deterministic(name):
    scen = capped(name, 40)
    opts = Options(estimator="joint")
    batch = run(scen, opts, [5, 6], [0.4, 0.0])
    for r in batch:
        assert r.steps == 40
        assert np.all(np.isfinite(r.truth)) and np.all(np.isfinite(r.final_error))
        assert np.all(r.final_error < 10.0)
    alone = run(scen, opts, [6], [0.0])[0]
    assert alone.truth_digest == batch[1].truth_digest
    # and it is a different estimator from the distributed one
    dist = run(scen, Options(), [6], [0.0])[0]
    assert dist.truth_digest != alone.truth_digest


@pytest.mark.parametrize(
    "opts",
    [
        Options(gradient="paper"),
        Options(gradient="paper-printed", objective="own"),
        Options(attraction="combined", fade_is=True, u_max=0.15),
        Options(weights="paper"),
    ],
    ids=["paper", "printed-own", "remedies", "paper-weights"],
)
def test_options_are_deterministic_and_batch_independent(opts):
    scen = capped("collaborative", 30)
    batch = run(scen, opts, [1, 2], [0.7, 0.3])
    alone = run(scen, opts, [2], [0.3])[0]
    again = run(scen, opts, [2], [0.3])[0]
    assert batch[1].truth_digest == alone.truth_digest == again.truth_digest
    assert np.all(np.isfinite(batch[0].truth))


def test_record_does_not_change_the_truth():
    scen = capped("noncollaborative", 30)
    plain = run(scen, Options(), [4], [0.5])[0]
    rec = run(scen, Options(), [4], [0.5], record=True)[0]
    assert rec.truth_digest == plain.truth_digest
    assert rec.record is not None and rec.record["est"].shape[0] == rec.steps + 1


def test_seeds_and_zis_lengths_must_match():
    with pytest.raises(ValueError):
        engine.simulate(capped("noncollaborative", 5), Options(), [1, 2], [0.0])
