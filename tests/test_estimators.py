"""Position estimators: per-agent and joint WLS by Gauss-Newton (Eq. 3, errata 9)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.optimize import least_squares

from isapf import channel, fisher, rng
from isapf.estimators import linear_start, range_weights, wls_joint, wls_single
from isapf.params import Params

P = Params()
S = P.range_sd_factor
#: The non-collaborative scenario's anchors (a three-anchor geometry).
TRI = np.array([[0.0, 20.0], [24.0, 20.0], [8.0, 0.0]])
TIGHT = dict(xtol=1e-15, ftol=1e-15, gtol=1e-15, method="lm")


def ranges(truth: np.ndarray, refs: np.ndarray, n: int, seed: int) -> np.ndarray:
    """n keyed noisy range sets (n, L) from truth (2,) to refs (L, 2) through the channel."""
    d = np.linalg.norm(truth - refs, axis=-1)
    noise = rng.normal(seed, rng.MONTE_CARLO, np.arange(n)[:, None], np.arange(len(refs)))
    return channel.distance(channel.sample(d, noise, P), P)


def single(refs, d_hat, prior, prior_var=1.0, ref_var=None, mask=None, **kw):
    n, L = d_hat.shape
    refs = np.broadcast_to(refs, (n, L, 2))
    ref_var = np.zeros((n, L)) if ref_var is None else np.broadcast_to(ref_var, (n, L))
    mask = np.ones((n, L), bool) if mask is None else np.broadcast_to(mask, (n, L))
    prior = np.broadcast_to(prior, (n, 2))
    return wls_single(refs, ref_var, d_hat, mask, prior, np.full(n, prior_var), S, **kw)


def wcost(pos, refs, d_hat, w):
    """The weighted objective of Eq. 3 for one agent: sum w (d_hat - |p - p_i|)^2."""
    return (w * (d_hat - np.linalg.norm(pos[..., None, :] - refs, axis=-1)) ** 2).sum(-1)


# -- weights (errata 9) ------------------------------------------------------------------


def test_range_weights_formulas():
    d = np.array([1.0, 10.0, 30.0])
    v = np.array([0.0, 0.4, 2.0])
    iv = range_weights(d, v, S)
    np.testing.assert_allclose(iv, 1.0 / (0.5 * v + (S * d) ** 2), rtol=1e-14)
    pw = range_weights(d, v, S, "paper")
    np.testing.assert_allclose(pw, 1.0 / np.sqrt(0.5 * v + (S * d) ** 2), rtol=1e-14)
    # the range std of the log-normal channel is ~S d: 0.5 m at 10 m (errata 2)
    assert pytest.approx(0.5, abs=0.01) == S * 10.0
    # an anchor closer is weighted more; a neighbour with variance less
    assert iv[0] > iv[1] > iv[2]
    assert range_weights(np.array(10.0), np.array(1.0), S) < range_weights(
        np.array(10.0), np.array(0.0), S
    )
    assert np.all(np.isfinite(range_weights(np.zeros(3), np.zeros(3), S)))
    with pytest.raises(ValueError, match="weights"):
        range_weights(d, v, S, "nope")


def test_linear_start_exact_on_noise_free_ranges():
    gen = np.random.default_rng(0)
    truth = gen.uniform(0, 40, (50, 2))
    refs = gen.uniform(0, 40, (50, 4, 2))
    d = np.linalg.norm(truth[:, None] - refs, axis=-1)
    p0, ok = linear_start(refs, d, np.ones((50, 4), bool))
    assert ok.all()
    np.testing.assert_allclose(p0, truth, atol=1e-8)
    # fewer than three references, or collinear ones, are flagged
    _, ok2 = linear_start(refs[:, :2], d[:, :2], np.ones((50, 2), bool))
    assert not ok2.any()
    line = np.array([[0.0, 0.0], [10.0, 0.0], [25.0, 0.0]])
    _, ok3 = linear_start(line, np.linalg.norm(truth[0] - line, axis=-1), np.ones(3, bool))
    assert not ok3
    # a masked-out reference does not count
    _, ok4 = linear_start(refs[0], d[0], np.array([True, True, False, False]))
    assert not ok4


# -- consistency with the CRB --------------------------------------------------------------


def test_wls_single_rmse_near_crb():
    """Inverse-variance WLS from the linear start: RMSE within 3 % of sqrt(CRB) (errata 9)."""
    truth = np.array([10.0, 10.0])
    n = 20_000
    d_hat = ranges(truth, TRI, n, seed=12345)
    e = single(TRI, d_hat, truth)
    assert e.determined.all()
    err = e.pos - truth
    rmse = np.sqrt((err**2).sum(-1).mean())
    crb = fisher.crb(truth[None], TRI, prior_info=0.0)
    # measured: +1.4 % (the errata quotes 1-2 %)
    assert rmse / np.sqrt(crb) == pytest.approx(1.0, abs=0.03)
    # the reported variance is the CRB at the estimate: on average close to the CRB
    assert e.var.mean() / crb == pytest.approx(1.0, abs=0.05)
    assert e.cov.shape == (n, 2, 2)
    np.testing.assert_allclose(e.var, e.cov[:, 0, 0] + e.cov[:, 1, 1], rtol=1e-12)
    sym = np.abs(e.cov - np.swapaxes(e.cov, -1, -2)).max(axis=(-1, -2))
    assert np.all(sym <= 1e-12 * e.var)


def test_paper_weights_run_and_differ():
    truth = np.array([10.0, 10.0])
    d_hat = ranges(truth, TRI, 20_000, seed=12345)
    iv = single(TRI, d_hat, truth)
    pw = single(TRI, d_hat, truth, weights="paper")
    assert np.all(np.isfinite(pw.pos)) and np.all(np.isfinite(pw.var))
    assert pw.determined.all()
    assert np.abs(pw.pos - iv.pos).max() > 1e-2
    rmse = {k: np.sqrt(((e.pos - truth) ** 2).sum(-1).mean()) for k, e in (("iv", iv), ("p", pw))}
    # 1/w (the paper's std weights) is less efficient than inverse-variance weights here
    # (measured: +2.8 % vs +1.4 % above sqrt(CRB))
    assert rmse["p"] > rmse["iv"]


# -- agreement with scipy.optimize.least_squares on the same objective --------------------


def _scipy_single(refs, d_hat, w, x0):
    def res(q):
        return np.sqrt(w) * (d_hat - np.linalg.norm(q - refs, axis=-1))

    return least_squares(res, x0, **TIGHT).x


@pytest.mark.parametrize("weights", ["inverse-variance", "paper"])
def test_gauss_newton_equals_scipy(weights):
    """Determined cases: GN converges to the minimiser scipy finds (to 1e-6 m)."""
    # five references, two of them neighbours with a reported variance
    refs = np.array([[0.0, 20.0], [24.0, 20.0], [8.0, 0.0], [20.0, 4.0], [2.0, 8.0]])
    ref_var = np.array([0.0, 0.0, 0.0, 0.3, 1.2])
    gen = np.random.default_rng(7)
    worst = 0.0
    for truth in gen.uniform([4.0, 4.0], [20.0, 17.0], (6, 2)):
        d_hat = ranges(truth, refs, 60, seed=int(truth[0] * 1000))
        e = single(refs, d_hat, truth + 1.0, ref_var=ref_var, weights=weights, iters=40)
        assert e.determined.all()
        w = range_weights(d_hat, np.broadcast_to(ref_var, d_hat.shape), S, weights)
        for i in range(len(d_hat)):
            x = _scipy_single(refs, d_hat[i], w[i], truth)
            worst = max(worst, float(np.linalg.norm(x - e.pos[i])))
    assert worst < 1e-6


def test_gauss_newton_default_iterations_converge_at_the_paper_geometry():
    """With the default iteration count, at the three-anchor geometry, GN is within 1e-4 m of
    the minimiser (measured ~3e-6 m worst over 400 samples with 8 iterations)."""
    truth = np.array([10.0, 10.0])
    d_hat = ranges(truth, TRI, 400, seed=99)
    e = single(TRI, d_hat, truth)
    w = range_weights(d_hat, np.zeros_like(d_hat), S)
    for i in range(len(d_hat)):
        assert np.linalg.norm(_scipy_single(TRI, d_hat[i], w[i], truth) - e.pos[i]) < 1e-4


def _hard_cases(n=400, L=3, seed=3):
    gen = np.random.default_rng(seed)
    refs = gen.uniform(0, 40, (n, L, 2))
    truth = gen.uniform(5, 35, (n, 2))
    d = np.linalg.norm(truth[:, None] - refs, axis=-1)
    d_hat = channel.distance(channel.sample(d, gen.standard_normal((n, L)), P), P)
    return refs, truth, d_hat


def test_gauss_newton_never_increases_the_cost():
    """A damped Gauss-Newton is a descent method: the cost after k+1 iterations is never above
    the cost after k (every sample determined by three random anchors)."""
    refs, truth, d_hat = _hard_cases()
    n, L = d_hat.shape
    mask = np.ones((n, L), bool)
    w = range_weights(d_hat, np.zeros((n, L)), S)
    p0, ok = linear_start(refs, d_hat, mask)
    costs = [wcost(p0, refs, d_hat, w)]
    for k in range(1, 13):
        e = wls_single(refs, np.zeros((n, L)), d_hat, mask, truth, np.ones(n), S, iters=k)
        costs.append(wcost(e.pos, refs, d_hat, w))
    C = np.array(costs)
    rising = (np.diff(C, axis=0) > 1e-12 * (1.0 + C[:-1])) & ok
    assert not rising.any(), f"cost rises for samples {np.flatnonzero(rising.any(0))}"


def test_gauss_newton_result_is_a_local_minimum_where_it_converges():
    """Where GN has settled (its last step was tiny), scipy started there does not move."""
    refs, truth, d_hat = _hard_cases(n=200, L=5, seed=4)
    n, L = d_hat.shape
    mask = np.ones((n, L), bool)
    e40 = wls_single(refs, np.zeros((n, L)), d_hat, mask, truth, np.ones(n), S, iters=40)
    e41 = wls_single(refs, np.zeros((n, L)), d_hat, mask, truth, np.ones(n), S, iters=41)
    settled = e40.determined & (np.linalg.norm(e41.pos - e40.pos, axis=-1) < 1e-10)
    assert settled.mean() > 0.9
    w = range_weights(d_hat, np.zeros((n, L)), S)
    for i in np.flatnonzero(settled):
        x = _scipy_single(refs[i], d_hat[i], w[i], e40.pos[i])
        assert np.linalg.norm(x - e40.pos[i]) < 1e-6


# -- under-determined and hostile inputs ----------------------------------------------------

UNDER = {
    "no reference": np.zeros((0, 2)),
    "one anchor": np.array([[0.0, 20.0]]),
    "two anchors": np.array([[0.0, 20.0], [24.0, 20.0]]),
    "collinear anchors": np.array([[0.0, 0.0], [10.0, 0.0], [25.0, 0.0]]),
    "collinear, agent near the line": np.array([[0.0, 8.0], [10.0, 9.0], [20.0, 10.0]]),
}


@pytest.mark.parametrize("name", list(UNDER))
def test_under_determined_returns_the_prior_regularised_estimate(name):
    refs = UNDER[name]
    truth = np.array([10.0, 10.0])
    prior = truth + np.array([0.3, -0.2])
    n = 500
    d_hat = ranges(truth, refs, n, seed=5) if len(refs) else np.zeros((n, 0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        e = single(refs, d_hat, prior, prior_var=0.5)
    assert not e.determined.any()
    assert np.all(np.isfinite(e.pos)) and np.all(np.isfinite(e.var))
    assert np.all(e.var > 0) and np.all(np.isfinite(e.cov))
    # the prior (std 0.5 m) holds the estimate: near the prior, never a wild reflection
    dist = np.linalg.norm(e.pos - prior, axis=-1)
    assert dist.max() < 2.0, dist.max()
    # the ranges add information: never more uncertain than the prior alone
    assert np.all(e.var <= 0.5 * (1 + 1e-6))
    if len(refs) == 0:
        np.testing.assert_array_equal(e.pos, np.broadcast_to(prior, (n, 2)))
        np.testing.assert_allclose(e.var, 0.5, rtol=1e-6)


def test_masked_references_do_not_count():
    """Three anchors of which two are masked out: the same as one anchor alone."""
    truth = np.array([10.0, 10.0])
    d_hat = ranges(truth, TRI, 50, seed=8)
    e = single(TRI, d_hat, truth, mask=np.array([True, False, False]))
    one = single(TRI[:1], d_hat[:, :1], truth)
    assert not e.determined.any()
    np.testing.assert_allclose(e.pos, one.pos, rtol=0, atol=1e-12)
    np.testing.assert_allclose(e.var, one.var, rtol=1e-12)


BAD = {
    "nan range": ("d_hat", np.nan),
    "inf range": ("d_hat", np.inf),
    "negative range": ("d_hat", -3.0),
    "zero range": ("d_hat", 0.0),
    "nan ref position": ("ref_pos", np.nan),
    "inf ref position": ("ref_pos", -np.inf),
    "nan ref variance": ("ref_var", np.nan),
    "inf ref variance": ("ref_var", np.inf),
    "negative ref variance": ("ref_var", -1.0),
}


@pytest.mark.parametrize("what", list(BAD))
def test_non_finite_inputs_are_masked(what):
    """A corrupt slot is treated exactly as an unheard one: nothing non-finite propagates."""
    field, value = BAD[what]
    refs = np.array([[0.0, 20.0], [24.0, 20.0], [8.0, 0.0], [20.0, 4.0]])
    truth = np.array([10.0, 10.0])
    n = 40
    d_hat = ranges(truth, refs, n, seed=9)
    ref_pos = np.broadcast_to(refs, (n, 4, 2)).copy()
    ref_var = np.zeros((n, 4))
    bad = {"d_hat": d_hat.copy(), "ref_pos": ref_pos.copy(), "ref_var": ref_var.copy()}
    slot = 1
    if field == "ref_pos":
        bad["ref_pos"][:, slot, 0] = value
    else:
        bad[field][:, slot] = value
    prior = np.broadcast_to(truth, (n, 2))
    pv = np.full(n, 1.0)
    mask = np.ones((n, 4), bool)
    got = wls_single(bad["ref_pos"], bad["ref_var"], bad["d_hat"], mask, prior, pv, S)
    masked = mask.copy()
    masked[:, slot] = False
    want = wls_single(ref_pos, ref_var, d_hat, masked, prior, pv, S)
    assert np.all(np.isfinite(got.pos)) and np.all(np.isfinite(got.var))
    assert np.all(np.isfinite(got.cov))
    np.testing.assert_array_equal(got.pos, want.pos)
    np.testing.assert_array_equal(got.var, want.var)
    np.testing.assert_array_equal(got.determined, want.determined)


def test_everything_corrupt_gives_the_prior():
    n = 10
    refs = np.full((n, 3, 2), np.nan)
    d_hat = np.full((n, 3), np.inf)
    prior = np.broadcast_to(np.array([3.0, 4.0]), (n, 2))
    e = wls_single(refs, np.zeros((n, 3)), d_hat, np.ones((n, 3), bool), prior, np.ones(n), S)
    np.testing.assert_array_equal(e.pos, prior)
    assert np.all(np.isfinite(e.var)) and not e.determined.any()


def test_batched_equals_one_by_one():
    """An element's estimate does not depend on the batch it is solved in (any leading dims)."""
    refs, truth, d_hat = _hard_cases(n=24, L=4, seed=11)
    mask = np.random.default_rng(1).random((24, 4)) < 0.8
    ref_var = np.random.default_rng(2).uniform(0, 1, (24, 4))
    prior = truth + 0.2
    pv = np.full(24, 0.3)
    e = wls_single(refs, ref_var, d_hat, mask, prior, pv, S)
    e2 = wls_single(
        refs.reshape(4, 6, 4, 2),
        ref_var.reshape(4, 6, 4),
        d_hat.reshape(4, 6, 4),
        mask.reshape(4, 6, 4),
        prior.reshape(4, 6, 2),
        pv.reshape(4, 6),
        S,
    )
    np.testing.assert_array_equal(e2.pos.reshape(24, 2), e.pos)
    np.testing.assert_array_equal(e2.var.reshape(24), e.var)
    for i in (0, 5, 17, 23):
        one = wls_single(refs[i], ref_var[i], d_hat[i], mask[i], prior[i], pv[i], S)
        np.testing.assert_array_equal(one.pos, e.pos[i])
        np.testing.assert_array_equal(one.var, e.var[i])


# -- the joint estimator (Eq. 3 over all agents) -----------------------------------------

JOINT_ANCHORS = np.array([[0.0, 0.0], [40.0, 0.0], [0.0, 40.0], [40.0, 40.0], [20.0, 20.0]])
JOINT_TRUTH = np.array([[12.0, 18.0], [26.0, 24.0]])


def joint_ranges(anchors, truth, n, seed, sens=100.0):
    """Keyed noisy ranges for a network: anchor links (n, Na, Nb), reciprocal agent links."""
    na, nb = len(truth), len(anchors)
    da = np.linalg.norm(truth[:, None] - anchors[None], axis=-1)
    dg = np.linalg.norm(truth[:, None] - truth[None], axis=-1)
    k = np.arange(n)[:, None, None]
    noise_a = rng.normal(seed, rng.MONTE_CARLO, k, np.arange(na)[:, None], 100 + np.arange(nb))
    lo, hi = rng.pair_keys(np.arange(na)[:, None], np.arange(na)[None, :])
    noise_g = rng.normal(seed, rng.MONTE_CARLO, k, lo, hi)
    d_aa = channel.distance(channel.sample(da, noise_a, P), P)
    d_gg = channel.distance(channel.sample(np.maximum(dg, 1e-3), noise_g, P), P)
    m_aa = np.broadcast_to(da <= sens, d_aa.shape).copy()
    m_gg = np.broadcast_to((dg <= sens) & ~np.eye(na, dtype=bool), d_gg.shape).copy()
    return d_aa, m_aa, d_gg, m_gg


def test_wls_joint_rmse_near_joint_crb():
    n = 10_000
    d_aa, m_aa, d_gg, m_gg = joint_ranges(JOINT_ANCHORS, JOINT_TRUTH, n, seed=1)
    np.testing.assert_array_equal(d_gg, np.swapaxes(d_gg, -1, -2))  # reciprocal
    prior = np.broadcast_to(JOINT_TRUTH, (n, 2, 2))
    Pj, var = wls_joint(JOINT_ANCHORS, d_aa, m_aa, d_gg, m_gg, prior, np.ones((n, 2)), S)
    assert Pj.shape == (n, 2, 2) and var.shape == (n, 2)
    err2 = ((Pj - JOINT_TRUTH) ** 2).sum(axis=(-1, -2))
    crb = fisher.crb(JOINT_TRUTH, JOINT_ANCHORS, sens_range=100.0, prior_info=0.0)
    # measured: +1.1 %
    assert np.sqrt(err2.mean() / crb) == pytest.approx(1.0, abs=0.03)
    assert var.sum(-1).mean() / crb == pytest.approx(1.0, abs=0.05)
    # and the cooperative link helps: the joint CRB is below the sum of the solo bounds
    solo = sum(fisher.crb(t[None], JOINT_ANCHORS, prior_info=0.0) for t in JOINT_TRUTH)
    assert crb < solo


def _scipy_joint(anchors, d_aa, m_aa, d_gg, m_gg, w_aa, w_gg, x0):
    na = len(x0)
    iu = [(k, j) for k in range(na) for j in range(k + 1, na) if m_gg[k, j]]

    def res(q):
        q = q.reshape(na, 2)
        ra = np.sqrt(w_aa) * (d_aa - np.linalg.norm(q[:, None] - anchors[None], axis=-1))
        rg = [np.sqrt(w_gg[k, j]) * (d_gg[k, j] - np.linalg.norm(q[k] - q[j])) for k, j in iu]
        return np.concatenate([ra[m_aa], np.array(rg)])

    return least_squares(res, x0.ravel(), **TIGHT).x.reshape(na, 2)


@pytest.mark.parametrize("weights", ["inverse-variance", "paper"])
def test_wls_joint_equals_scipy(weights):
    """Three linked agents, some anchor links cut, each agent hearing >= 3 anchors: GN
    converges to the minimiser scipy finds on the same joint objective (each link once).

    Note (not a bug, Gauss-Newton itself): with sens_range = 30 m agent 3 hears two anchors
    and is fixed through its links to the others; there GN converges linearly and slowly
    (0.6 m off after 8 iterations, 2e-5 m after 40, and with the paper's weights one sample
    is still 2e-4 m off after 1000 iterations)."""
    n = 60
    anchors = JOINT_ANCHORS
    truth = np.array([[12.0, 18.0], [26.0, 24.0], [30.0, 8.0]])
    d_aa, m_aa, d_gg, m_gg = joint_ranges(anchors, truth, n, seed=2, sens=32.0)
    assert not m_aa.all() and m_gg.any()  # some anchor links are out of range
    assert np.all(m_aa.sum(-1) >= 3)
    prior = np.broadcast_to(truth + 0.5, (n, 3, 2))
    Pj, var = wls_joint(
        anchors, d_aa, m_aa, d_gg, m_gg, prior, np.ones((n, 3)), S, weights=weights, iters=200
    )
    w_aa = range_weights(d_aa, np.zeros_like(d_aa), S, weights)
    w_gg = range_weights(d_gg, np.zeros_like(d_gg), S, weights)
    worst = 0.0
    for i in range(n):
        x = _scipy_joint(anchors, d_aa[i], m_aa[i], d_gg[i], m_gg[i], w_aa[i], w_gg[i], truth)
        worst = max(worst, float(np.abs(x - Pj[i]).max()))
    assert worst < 1e-6
    assert np.all(np.isfinite(var)) and np.all(var > 0)


def test_wls_joint_one_agent_equals_wls_single():
    truth = np.array([10.0, 10.0])
    n = 50
    d_hat = ranges(truth, TRI, n, seed=3)
    e = single(TRI, d_hat, truth, iters=40)
    Pj, var = wls_joint(
        TRI,
        d_hat[:, None, :],
        np.ones((n, 1, 3), bool),
        np.zeros((n, 1, 1)),
        np.zeros((n, 1, 1), bool),
        np.broadcast_to(truth, (n, 1, 2)),
        np.ones((n, 1)),
        S,
        iters=40,
    )
    np.testing.assert_allclose(Pj[:, 0], e.pos, atol=1e-7)
    np.testing.assert_allclose(var[:, 0], e.var, rtol=1e-4)


def test_wls_joint_under_determined_and_corrupt_inputs():
    """An agent with < 3 links is held by its prior; NaN/inf ranges are masked; all finite."""
    n = 30
    truth = np.array([[12.0, 18.0], [80.0, 80.0]])  # agent 2 far from every anchor
    d_aa, m_aa, d_gg, m_gg = joint_ranges(JOINT_ANCHORS, truth, n, seed=4, sens=30.0)
    assert m_aa[:, 1].sum() == 0 and not m_gg.any()
    d_aa[:, 0, 0] = np.nan
    d_aa[:, 0, 1] = np.inf
    m_aa[:, 0, :2] = True
    d_gg[:, 0, 1] = d_gg[:, 1, 0] = np.nan
    m_gg[:, 0, 1] = m_gg[:, 1, 0] = True
    prior = np.broadcast_to(truth + 0.3, (n, 2, 2))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Pj, var = wls_joint(JOINT_ANCHORS, d_aa, m_aa, d_gg, m_gg, prior, np.ones((n, 2)), S)
    assert np.all(np.isfinite(Pj)) and np.all(np.isfinite(var))
    np.testing.assert_allclose(Pj[:, 1], prior[:, 1], atol=1e-9)  # nothing heard: the prior
    assert np.all(np.linalg.norm(Pj[:, 0] - truth[0], axis=-1) < 5.0)


def test_wls_joint_never_increases_the_cost():
    gen = np.random.default_rng(5)
    n, na, nb = 300, 2, 4
    anchors = gen.uniform(0, 40, (n, nb, 2))
    truth = gen.uniform(0, 40, (n, na, 2))
    da = np.linalg.norm(truth[:, :, None] - anchors[:, None], axis=-1)
    dg = np.linalg.norm(truth[:, :, None] - truth[:, None], axis=-1)
    ng = np.triu(gen.standard_normal(dg.shape), 1)
    ng = ng + np.swapaxes(ng, -1, -2)  # reciprocal
    d_aa = channel.distance(channel.sample(da, gen.standard_normal(da.shape), P), P)
    d_gg = channel.distance(channel.sample(np.maximum(dg, 1e-3), ng, P), P)
    m_aa = np.ones(da.shape, bool)
    m_gg = np.broadcast_to(~np.eye(na, dtype=bool), dg.shape)
    w_aa = range_weights(d_aa, np.zeros_like(d_aa), S)
    w_gg = range_weights(d_gg, np.zeros_like(d_gg), S)

    def cost(Pj):
        a = np.linalg.norm(Pj[:, :, None] - anchors[:, None], axis=-1)
        g = np.linalg.norm(Pj[:, :, None] - Pj[:, None], axis=-1)
        return (w_aa * (d_aa - a) ** 2).sum((-1, -2)) + 0.5 * (w_gg * m_gg * (d_gg - g) ** 2).sum(
            (-1, -2)
        )

    C = []
    for k in range(1, 15):
        Pj, _ = wls_joint(anchors, d_aa, m_aa, d_gg, m_gg, truth, np.ones((n, na)), S, iters=k)
        C.append(cost(Pj))
    C = np.array(C)
    rising = np.diff(C, axis=0) > 1e-12 * (1.0 + C[:-1])
    assert not rising.any(), f"cost rises for samples {np.flatnonzero(rising.any(0))}"


@pytest.mark.parametrize("weights", ["inverse-variance", "paper"])
def test_wls_joint_prior_rule_and_weight_match_wls_single(weights):
    """Issue 12's audit: one agent with two anchor links (under-determined) gets the same
    estimate from the joint and the per-agent WLS, in both weight modes (the same prior rule:
    "the linear start failed", and the same prior weight)."""
    truth = np.array([10.0, 10.0])
    n = 40
    d_hat = ranges(truth, TRI, n, seed=7)
    m = np.ones((n, 3), bool)
    m[:, 2] = False
    prior = np.broadcast_to(truth + 0.4, (n, 2))
    e = wls_single(
        np.broadcast_to(TRI, (n, 3, 2)), np.zeros((n, 3)), d_hat, m, prior, np.full(n, 0.5), S,
        weights=weights, iters=60,
    )  # fmt: skip
    Pj, _ = wls_joint(
        TRI, d_hat[:, None, :], m[:, None, :], np.zeros((n, 1, 1)), np.zeros((n, 1, 1), bool),
        prior[:, None, :], np.full((n, 1), 0.5), S, weights=weights, iters=60,
    )  # fmt: skip
    assert not e.determined.any()
    np.testing.assert_allclose(Pj[:, 0], e.pos, atol=1e-6)
