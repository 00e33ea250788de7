"""The radio channel: Eq. 1 with the errata-1 sign, its inversion Eq. 2, the link rule H."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from isapf import channel, rng
from isapf.params import Params
from isapf.scenario import AgentSpec, AnchorSpec, Scenario
from world import brain as world_brain

P = Params()

channel_params = st.builds(
    Params,
    P0=st.floats(-80.0, 0.0),
    d0=st.floats(0.1, 10.0),
    n_p=st.floats(1.5, 4.5),
    sigma_db=st.floats(0.1, 8.0),
    sens_range=st.floats(1.0, 200.0),
)


def test_rss_sign_errata_1():
    # P0 = -36 dB at 1 m, n_p = 2.3: 10 m is 23 dB weaker, i.e. -59 dB (the printed "+" sign
    # would give -13 dB, stronger than at the reference distance).
    assert channel.rss(10.0, P) == pytest.approx(-59.0, abs=1e-12)
    assert channel.rss(1.0, P) == pytest.approx(P.P0, abs=1e-12)
    assert channel.rss(100.0, P) == pytest.approx(-82.0, abs=1e-12)
    # the noise-free RSS of 10 m inverts to 10 m (with "+" it would be 0.1 m)
    assert float(channel.distance(-59.0, P)) == pytest.approx(10.0, rel=1e-12)
    # farther is weaker: strictly decreasing in d
    d = np.geomspace(0.01, 1000.0, 500)
    assert np.all(np.diff(channel.rss(d, P)) < 0)


def test_printed_plus_sign_would_not_invert():
    # Eq. 2 applied to the printed Eq. 1 (+ sign) gives 0.1 m for 10 m: the reason for errata 1.
    plus = P.P0 + 10 * P.n_p * math.log10(10.0 / P.d0)
    assert float(channel.distance(plus, P)) == pytest.approx(0.1, rel=1e-12)


@settings(max_examples=60, deadline=None)
@given(p=channel_params, d=st.floats(1e-3, 1e4))
def test_round_trip_exact(p, d):
    # Eq. 2 inverts Eq. 1 (noise-free) to 1e-12 relative, for any channel parameters
    assert float(channel.distance(channel.rss(d, p), p)) == pytest.approx(d, rel=1e-12)


def test_round_trip_vectorised():
    d = np.geomspace(1e-3, 1e4, 2001).reshape(3, 667)
    back = channel.distance(channel.rss(d, P), P)
    assert back.shape == d.shape
    np.testing.assert_allclose(back, d, rtol=1e-12, atol=0)
    # and the other way round: rss(distance(P)) == P
    levels = np.linspace(-120.0, 0.0, 1001)
    np.testing.assert_allclose(channel.rss(channel.distance(levels, P), P), levels, atol=1e-11)


def test_sample_is_model_plus_scaled_noise():
    d = np.array([1.0, 5.0, 10.0, 30.0])
    noise = np.array([0.0, 1.0, -2.0, 0.5])
    out = channel.sample(d, noise, P)
    np.testing.assert_allclose(out, channel.rss(d, P) + P.sigma_db * noise, rtol=0, atol=1e-12)
    # the log-normal range: d_hat = d * 10^(-sigma n / (10 n_p))
    d_hat = channel.distance(out, P)
    np.testing.assert_allclose(
        d_hat, d * 10 ** (-P.sigma_db * noise / (10 * P.n_p)), rtol=1e-12, atol=0
    )


def test_sensitivity_is_rss_at_range():
    s = channel.sensitivity(P)
    assert isinstance(s, float)
    assert s == pytest.approx(P.P0 - 10 * P.n_p * math.log10(30.0), abs=1e-12)
    assert float(channel.distance(s, P)) == pytest.approx(P.sens_range, rel=1e-12)
    assert channel.sensitivity(P.with_(sens_range=10.0)) == pytest.approx(-59.0, abs=1e-12)


@settings(max_examples=40, deadline=None)
@given(p=channel_params)
def test_threshold_equivalent_to_range_rule(p):
    """P >= sensitivity <=> d_hat <= sens_range (except a floating-point tie at the boundary)."""
    s = channel.sensitivity(p)
    offsets = np.concatenate([-np.geomspace(1e-8, 40.0, 300), np.geomspace(1e-8, 40.0, 300)])
    levels = s + offsets
    by_rss = levels >= s
    by_range = channel.distance(levels, p) <= p.sens_range
    np.testing.assert_array_equal(by_rss, by_range)
    # and the sign is the right way round: stronger than the sensitivity means closer
    assert np.all(by_rss == (offsets > 0))


def _scenario(agents, anchors, **params):
    return Scenario(
        name="t",
        anchors=tuple(AnchorSpec(f"b{i}", tuple(map(float, a))) for i, a in enumerate(anchors)),
        agents=tuple(
            AgentSpec(f"a{i}", tuple(map(float, a)), ((0.0, 0.0),)) for i, a in enumerate(agents)
        ),
        params=Params(**params),
    )


def test_world_heard_mask_is_the_range_rule():
    """The world's H (RSS above the sensitivity) is d_hat <= sens_range, per link."""
    gen = np.random.default_rng(4)
    agents = gen.uniform(0, 60, (4, 2))
    anchors = gen.uniform(0, 60, (6, 2))
    scen = _scenario(agents, anchors, sens_range=25.0, sigma_db=4.0)
    cfg = world_brain.WorldConfig.for_scenario(scen, np.arange(50, dtype=np.uint64))
    truth = np.broadcast_to(scen.starts(), (50, 4, 2))
    a_rss, a_heard, g_rss, g_heard = world_brain.measure(cfg, 3, truth)
    p = scen.params
    np.testing.assert_array_equal(a_heard, channel.distance(a_rss, p) <= p.sens_range)
    off = ~np.eye(4, dtype=bool)
    np.testing.assert_array_equal(g_heard, (channel.distance(g_rss, p) <= p.sens_range) & off)
    # the noise is large here: some links are heard beyond range and some lost inside it
    da = np.linalg.norm(truth[:, :, None] - anchors, axis=-1)
    assert np.any(a_heard & (da > p.sens_range)) and np.any(~a_heard & (da < p.sens_range))
    # reciprocal RSS (P_ij = P_ji): the same sample on both ends of an agent-agent link
    np.testing.assert_array_equal(g_rss, np.swapaxes(g_rss, -1, -2))
    np.testing.assert_array_equal(g_heard, np.swapaxes(g_heard, -1, -2))
    assert not g_heard[..., np.arange(4), np.arange(4)].any()


def test_world_rss_uses_the_keyed_noise():
    """a_rss is the model at the true distance plus sigma_dB times the keyed normal draw."""
    gen = np.random.default_rng(5)
    agents = gen.uniform(0, 30, (2, 2))
    anchors = gen.uniform(0, 30, (3, 2))
    scen = _scenario(agents, anchors)
    cfg = world_brain.WorldConfig.for_scenario(scen, 7)
    a_rss, _, _, _ = world_brain.measure(cfg, 5, scen.starts())
    ka, kb = rng.pair_keys(scen.agent_keys()[:, None], scen.anchor_keys()[None, :])
    noise = rng.normal(7, rng.RSS, 5, ka, kb)
    d = np.linalg.norm(scen.starts()[:, None] - anchors, axis=-1)
    np.testing.assert_allclose(a_rss, channel.rss(d, P) + P.sigma_db * noise, atol=1e-12)
