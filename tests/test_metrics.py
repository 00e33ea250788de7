"""The Monte-Carlo RMSE (`isapf.metrics.mc_rmse`): the estimator the agents run, at a cost
that grows with the links.

A bounded local network's RMSE must come from the references a bounded agent uses (its
heard anchors and its K nearest heard neighbours), not the whole swarm's: the reference here
is built from the dense draws and the agent's own `local_network`.
"""

from __future__ import annotations

import numpy as np
import pytest

from agent import brain
from agent.config import agent_config
from isapf import channel, engine, metrics, neighbourhood, rng, scenario
from isapf.estimators import wls_single
from isapf.observation import Obs
from isapf.params import Options
from isapf.rundir import beacons_used


def _mission(name: str, opts: Options, steps: int) -> tuple:
    scen = scenario.load(name).with_params(max_steps=steps)
    res = engine.simulate(scen, opts, [2], [0.3], record=True)[0]
    bp, bv = beacons_used(scen, res)
    return scen, res.truth, bp, bv


def _reference(scen, opts, seed, truth, bp, bv, samples):
    """RMSE per step from the dense draws, each agent's columns chosen by the agent's own
    `brain.local_network` and estimated as `brain.step` does."""
    p = scen.params
    T, na = truth.shape[:2]
    anchors = scen.anchor_positions()
    nb = anchors.shape[0]
    ak, bk = scen.agent_keys(), scen.anchor_keys()
    k1, k2 = rng.pair_keys(ak[:, None], bk[None, :])
    g1, g2 = rng.pair_keys(ak[:, None], ak[None, :])
    sens = channel.sensitivity(p)
    eye = np.eye(na, dtype=bool)
    ss = np.arange(samples)[:, None, None]
    cfg = agent_config(scen, opts, np.zeros((samples, na)), (samples, na), np.arange(na))
    assert cfg.bounded
    out = np.zeros(T)
    for t in range(T):
        x = truth[t]
        da = np.sqrt(((x[:, None, :] - anchors) ** 2).sum(-1))
        a_rss = channel.sample(
            np.maximum(da, 1e-3), rng.normal(seed, rng.MONTE_CARLO, t, ss, k1, k2), p
        )
        dg = np.sqrt(((x[:, None, :] - x[None, :, :]) ** 2).sum(-1))
        g_rss = channel.sample(
            np.maximum(dg, 1e-3), rng.normal(seed, rng.MONTE_CARLO, t, ss, g1, g2), p
        )
        obs = Obs(
            step=t,
            a_pos=np.broadcast_to(anchors, (samples, na, nb, 2)),
            a_rss=a_rss,
            a_heard=a_rss >= sens,
            n_pos=np.broadcast_to(bp[t], (samples, na, na, 2)),
            n_var=np.broadcast_to(bv[t], (samples, na, na)),
            n_info=np.zeros((samples, na, na, 3)),
            n_rss=g_rss,
            n_heard=(g_rss >= sens) & ~eye,
        )
        _, lo, _ = brain.local_network(cfg, obs)
        est = wls_single(
            np.concatenate([lo.a_pos, lo.n_pos], axis=-2),
            np.concatenate([np.zeros(lo.a_rss.shape), lo.n_var], axis=-1),
            channel.distance(np.concatenate([lo.a_rss, lo.n_rss], axis=-1), p),
            np.concatenate([lo.a_heard, lo.n_heard], axis=-1),
            np.broadcast_to(bp[t], (samples, na, 2)),
            np.broadcast_to(bv[t], (samples, na)),
            p.range_sd_factor,
            weights=opts.weights,
            iters=opts.gn_iters,
        ).pos
        out[t] = np.sqrt(((est - x) ** 2).sum(-1).sum(-1).mean() / na)
    return out


@pytest.mark.parametrize(
    ("name", "k"),
    [("field-16", 4), ("field-16", 2), ("swarm-8", 3), ("swarm-8", 1)],
)
def test_bounded_rmse_is_the_local_networks_estimate(name: str, k: int) -> None:
    opts = Options(neighbours=k)
    scen, truth, bp, bv = _mission(name, opts, 12)
    got = metrics.mc_rmse(scen, opts, 7, truth, bp, bv, samples=9)
    want = _reference(scen, opts, 7, truth, bp, bv, 9)
    np.testing.assert_array_equal(got, want)
    # the whole network's estimate differs: the K bound is really applied
    full = metrics.mc_rmse(scen, Options(neighbours=0), 7, truth, bp, bv, samples=9)
    assert not np.array_equal(got, full)


def test_both_anchor_layouts_are_exercised() -> None:
    """field-16's anchors are all in reach (dense columns), field-64's are not (slots)."""
    small = scenario.load("field-16")
    large = scenario.load("field-64")
    assert neighbourhood.local_anchor_slots(small.anchor_positions(), small.params) == 0
    assert neighbourhood.local_anchor_slots(large.anchor_positions(), large.params) > 0


def test_bounded_rmse_with_anchor_slots() -> None:
    opts = Options(neighbours=4)
    scen, truth, bp, bv = _mission("field-64", opts, 4)
    got = metrics.mc_rmse(scen, opts, 3, truth, bp, bv, samples=4)
    np.testing.assert_array_equal(got, _reference(scen, opts, 3, truth, bp, bv, 4))


def test_dense_rmse_does_not_depend_on_its_chunks() -> None:
    """The dense path's chunks of steps (sized by memory) do not change a bit."""
    opts = Options()
    scen, truth, bp, bv = _mission("collaborative", opts, 30)
    one = metrics.mc_rmse(scen, opts, 5, truth, bp, bv, samples=20, budget=1)
    big = metrics.mc_rmse(scen, opts, 5, truth, bp, bv, samples=20, budget=1 << 30)
    np.testing.assert_array_equal(one, big)
    assert np.all(np.isfinite(one)) and np.all(one > 0)


def test_progress_is_told_every_step() -> None:
    for k in (0, 2):
        opts = Options(neighbours=k)
        scen, truth, bp, bv = _mission("swarm-8", opts, 5)
        told: list[int] = []
        metrics.mc_rmse(scen, opts, 1, truth, bp, bv, samples=3, on_steps=told.append)
        assert sum(told) == len(truth)


def test_bounded_rmse_memory_grows_with_the_links_not_n_squared() -> None:
    """field-256's RMSE for one step: the link-list path's peak memory is a small part of the
    all-pairs path's (here ~1/17: its arrays are (samples, N, links), not (samples, N, N))."""
    import tracemalloc

    opts = Options(neighbours=4)
    scen, truth, bp, bv = _mission("field-256", opts, 1)
    peaks = []
    for o in (opts, Options()):  # the bounded network, then the paper's full one
        tracemalloc.start()
        metrics.mc_rmse(scen, o, 1, truth[:1], bp[:1], bv[:1], samples=10)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    assert 8 * peaks[0] < peaks[1], peaks


@pytest.mark.parametrize(("name", "k"), [("field-16", 4), ("swarm-8", 0)])
def test_rmse_shared_among_workers_is_the_same(name: str, k: int) -> None:
    """Steps shared among spawned workers: the same bits as in this process, every step
    told to the progress callback once."""
    opts = Options(neighbours=k)
    scen, truth, bp, bv = _mission(name, opts, 9)
    one = metrics.mc_rmse(scen, opts, 4, truth, bp, bv, samples=6, jobs=1)
    told: list[int] = []
    two = metrics.mc_rmse(scen, opts, 4, truth, bp, bv, samples=6, jobs=2, on_steps=told.append)
    np.testing.assert_array_equal(one, two)
    assert sum(told) == len(truth)


def test_rmse_falls_back_to_this_process_when_workers_fail(monkeypatch, caplog) -> None:
    """A pool that cannot start costs the run nothing: the same RMSE, and a warning."""

    def broken(*a, **k):
        raise OSError("no processes here")

    opts = Options(neighbours=4)
    scen, truth, bp, bv = _mission("field-16", opts, 5)
    one = metrics.mc_rmse(scen, opts, 4, truth, bp, bv, samples=3, jobs=1)
    monkeypatch.setattr(metrics, "_mc_rmse_shared", broken)
    with caplog.at_level("WARNING", logger="isapf.metrics"):
        two = metrics.mc_rmse(scen, opts, 4, truth, bp, bv, samples=3, jobs=2)
    np.testing.assert_array_equal(one, two)
    assert "rmse workers failed" in caplog.text


def test_ctrl_c_in_the_rmse_skips_it_and_keeps_the_summary(tmp_path, monkeypatch) -> None:
    """The mission is over when the RMSE runs: Ctrl-C then costs the RMSE, not the run."""
    import json

    from isapf import rundir

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(metrics, "mc_rmse", interrupted)
    scen = scenario.load("collaborative").with_params(max_steps=20)
    try:
        s = rundir.run_inprocess(scen, Options(), seed=1, z_is=0.4, out=tmp_path, rmse_samples=5)
    except KeyboardInterrupt:
        pytest.fail("Ctrl-C in the RMSE reached the caller: no summary")
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert s["rmse_mean"] is None and on_disk["rmse_mean"] is None
    assert on_disk["truth_digest"] == s["truth_digest"]
