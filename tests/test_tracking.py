"""Beyond the paper (REPRODUCTION.md section 7): the tracking filter, adaptive weights and the
confidence goal test, checked against finite differences, Monte Carlo and fault runs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from isapf import controller, engine, tracking
from isapf.faults import FaultPlan, parse_plan
from isapf.options import Options
from isapf.scenario import load

EKF = Options(filter="ekf")


def _geometry(rng: np.random.Generator, n: int):
    ref = rng.uniform(-15, 15, (n, 2))
    p = rng.uniform(-5, 5, 2)
    d = np.linalg.norm(p - ref, axis=-1) * np.exp(0.05 * rng.standard_normal(n))
    return ref, d, p


def _cost(p, ref, var, d, x_pred, P_pred, S):
    rho = np.linalg.norm(p - ref, axis=-1)
    w = 1.0 / (S * S + 0.5 * var / (d * d))
    e = p - x_pred
    return float(np.sum(w * (np.log(d) - np.log(rho)) ** 2) + e @ np.linalg.inv(P_pred) @ e)


@pytest.mark.parametrize("seed", range(6))
def test_map_update_is_the_minimum_and_its_information(seed: int):
    """x is a stationary point of the MAP cost (central differences), and P the inverse of the
    Gauss-Newton information there: sum w j j^T + P_pred^-1, j = d ln rho / dp."""
    rng = np.random.default_rng(seed)
    n = 3 + seed % 3
    ref, d, p = _geometry(rng, n)
    var = rng.uniform(0, 0.2, n) * (rng.random(n) < 0.5)
    A = rng.standard_normal((2, 2))
    P_pred = 0.05 * (A @ A.T + 0.2 * np.eye(2))
    x_pred = p + rng.multivariate_normal(np.zeros(2), P_pred)
    S = 0.05
    x, P, cost, nn = tracking.map_update(
        ref[None], var[None], d[None], np.ones((1, n), bool), x_pred[None], P_pred[None], S
    )
    x, P = x[0], P[0]
    assert nn[0] == n and math.isclose(cost[0], _cost(x, ref, var, d, x_pred, P_pred, S))
    h = 1e-6
    for i in range(2):
        e = np.eye(2)[i] * h
        g = (
            _cost(x + e, ref, var, d, x_pred, P_pred, S)
            - _cost(x - e, ref, var, d, x_pred, P_pred, S)
        ) / (2 * h)
        assert abs(g) < 1e-5 * (1 + cost[0])
    diff = x - ref
    rho2 = (diff**2).sum(-1)
    j = diff / rho2[:, None]
    w = 1.0 / (S * S + 0.5 * var / (d * d))
    H = (w[:, None, None] * j[:, :, None] * j[:, None, :]).sum(0) + np.linalg.inv(P_pred)
    np.testing.assert_allclose(P, np.linalg.inv(H), rtol=1e-9)


def test_map_update_without_ranges_is_the_prediction():
    x_pred = np.array([[1.0, 2.0]])
    P_pred = np.array([[[0.3, 0.1], [0.1, 0.2]]])
    x, P, cost, n = tracking.map_update(
        np.zeros((1, 2, 2)),
        np.zeros((1, 2)),
        np.ones((1, 2)),
        np.zeros((1, 2), bool),
        x_pred,
        P_pred,
        0.05,
    )
    np.testing.assert_array_equal(x, x_pred)
    np.testing.assert_allclose(P, P_pred, rtol=1e-12)
    assert n[0] == 0 and cost[0] == 0.0


@settings(max_examples=40, deadline=None)
@given(
    a=st.floats(1e-4, 2.0),
    b=st.floats(1e-4, 2.0),
    rho=st.floats(-0.95, 0.95),
    c=st.sampled_from([0.5, 0.9, 0.95, 0.99]),
)
def test_confidence_radius_holds_its_probability(a: float, b: float, rho: float, c: float):
    """P(|e| <= r) >= c for e ~ N(0, cov) (Monte Carlo, 20,000 draws, 3-sigma slack)."""
    cov = np.array([[a, rho * math.sqrt(a * b)], [rho * math.sqrt(a * b), b]])
    r = float(tracking.confidence_radius(cov, c))
    e = np.random.default_rng(1).multivariate_normal(np.zeros(2), cov, 20_000)
    frac = float((np.linalg.norm(e, axis=-1) <= r).mean())
    assert frac >= c - 3 * math.sqrt(c * (1 - c) / 20_000)
    # and not absurdly loose: the isotropic bound is exact for an isotropic covariance
    if abs(rho) < 1e-9 and a == b:
        assert frac <= c + 3 * math.sqrt(c * (1 - c) / 20_000)


@settings(max_examples=60, deadline=None)
@given(
    z=st.floats(0.0, 0.9),
    ang_a=st.floats(0, 2 * math.pi),
    ang_i=st.floats(0, 2 * math.pi),
    dist=st.floats(0.0, 10.0),
    radius=st.floats(0.1, 5.0),
)
def test_adaptive_zis(z, ang_a, ang_i, dist, radius):
    """0 <= z' <= z; unchanged beyond the radius or where f_is does not oppose f_a."""
    fa = np.array([math.cos(ang_a), math.sin(ang_a)])
    di = np.array([math.cos(ang_i), math.sin(ang_i)])
    out = float(controller.adaptive_zis(z, fa, di, np.array(dist), radius))
    assert 0.0 <= out <= z + 1e-15
    if dist >= radius or fa @ di >= 0:
        assert out == pytest.approx(z, abs=1e-15)
    if dist == 0.0 and fa @ di == pytest.approx(-1.0):
        assert out == pytest.approx(0.0, abs=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("scen_name", ["noncollaborative", "collaborative"])
@pytest.mark.parametrize("block", [0, 1, 2])
def test_tracking_filter_is_consistent(scen_name: str, block: int):
    """NEES over 100 runs of 200 steps (seeds 100 b .. 100 b + 99), both scenarios: the
    average over runs, agents and steps inside the exact 95 % band of a consistent filter's
    average over runs and agents, chi-square(2 R Na) / (R Na) (neither over- nor
    under-confident); no step's average above twice its top. scripts/anees.py prints them."""
    from scipy import stats

    from isapf.filter_study import nees, nees_band

    ne = nees(scen_name, list(range(100 * block, 100 * block + 100)), 200)
    lo, hi = nees_band(ne.shape[0], ne.shape[2])
    k = ne.shape[0] * ne.shape[2]
    assert (lo, hi) == pytest.approx(tuple(stats.chi2.ppf([0.025, 0.975], 2 * k) / k))
    anees = float(ne.mean())
    assert lo <= anees <= hi, (anees, lo, hi)
    per_step = ne.mean(axis=(0, 2))
    assert np.isfinite(per_step).all() and float(per_step.max()) < 2 * hi


def test_filter_is_tighter_than_wls_and_finite():
    """The filter's estimate beats the per-step fix by far, at the same true trajectory
    statistics (z_is 0, where the path does not depend much on the estimate)."""
    scen = load("noncollaborative").with_params(max_steps=150)
    seeds = list(range(8))
    a = engine.simulate(scen, Options(), seeds, [0.0] * 8, record=True)
    b = engine.simulate(scen, EKF, seeds, [0.0] * 8, record=True)

    def err(rs: list) -> float:
        e = [np.linalg.norm(r.record["est"][1:] - r.truth[1:], axis=-1).mean() for r in rs]
        return float(np.mean(e))

    assert err(b) < 0.2 * err(a)
    for r in b:
        assert np.isfinite(r.record["cov"]).all() and np.isfinite(r.record["est"]).all()


def _faulted(kind_rows: list[dict], steps: int, opts: Options = EKF, seed: int = 1):
    scen = load("noncollaborative").with_params(max_steps=steps)
    plan = FaultPlan(scen, parse_plan(kind_rows, scen))
    (r,) = engine.simulate(scen, opts, [seed], [0.0], record=True, faults=plan)
    err = np.linalg.norm(r.record["est"] - r.truth[: len(r.record["est"])], axis=-1)[:, 0]
    var = r.record["var"][:, 0]
    return err, var


def test_filter_survives_dropouts():
    """Every anchor cut for 60 steps: the filter dead-reckons (its variance grows with the
    motion noise, above the clean run's; its error stays small) and goes on after."""
    cuts = [
        {"kind": "anchor_silence", "node": a, "step": 50, "duration": 60, "id": f"s-{a}"}
        for a in ("A1", "A2", "A3")
    ]
    err, var = _faulted(cuts, 200)
    assert np.isfinite(err).all() and np.isfinite(var).all()
    _, clean_var = _faulted([], 200)
    assert var[109] > var[49] and var[109] > clean_var[109]  # grew while nothing was heard
    assert err[50:111].max() < 0.2  # dead reckoning at 1 mm per step
    assert err[111:].max() < 0.1


def test_filter_recovers_after_a_kidnap():
    """A mis-surveyed anchor (4 m) for 100 steps drags the estimate; the filter restarts from
    the ranges (CUSUM) and is back within 0.1 m soon after the fault ends."""
    fault = [
        {
            "kind": "anchor_offset",
            "node": "A3",
            "offset": [4.0, 0.0],
            "step": 40,
            "duration": 100,
            "id": "k",
        }
    ]
    err, _ = _faulted(fault, 260)
    assert err[120:140].max() > 0.3  # the fault did move the estimate
    assert err[200:].max() < 0.1, err[140:200].round(2)


def test_new_options_are_off_by_default_and_change_the_run():
    scen = load("noncollaborative").with_params(max_steps=300)
    base = engine.simulate(scen, Options(), [2], [0.6])[0]
    again = engine.simulate(scen, Options(filter="none", adapt_is=False), [2], [0.6])[0]
    assert base.truth_digest == again.truth_digest
    for o in (EKF, Options(adapt_is=True), Options(filter="ekf", goal_confidence=0.9)):
        assert engine.simulate(scen, o, [2], [0.6])[0].truth_digest != base.truth_digest


def test_reach_error_is_the_true_distance_at_reached():
    scen = load("noncollaborative")
    (r,) = engine.simulate(scen, Options(positions="true"), [1], [0.0], record=True)
    wp = r.record["wp"][:, 0]
    hits = np.flatnonzero(np.diff(wp) > 0) + 1
    wps = np.array(scen.agents[0].waypoints)
    expect = [np.linalg.norm(r.truth[t, 0] - wps[wp[t - 1]]) for t in hits]
    got = r.reach_error[0][np.isfinite(r.reach_error[0])]
    np.testing.assert_allclose(got, expect)
    assert (got <= scen.params.goal_thres).all()  # true positions: reached means reached


@pytest.mark.slow
def test_new_options_processes_equal_inprocess(tmp_path):
    """Every new option on, over real processes: the in-process engine's truth, bit for bit
    (the agent processes run the numpy brain for these options: agent/scalar.supports)."""
    from swarm_util import run_cli, summary, swarm_name

    common = [
        "collaborative", "--zis", "0.4", "--seed", "3", "--filter", "ekf", "--adapt-is",
        "--attraction", "combined", "--goal-confidence", "0.9", "--max-steps", "400",
        "--no-plots", "--rmse-samples", "0", "--quiet",
    ]  # fmt: skip
    run_cli(["run", *common, "--engine", "inprocess", "--out", str(tmp_path / "in")])
    run_cli(["run", *common, "--swarm", swarm_name("trk"), "--out", str(tmp_path / "proc")])
    a, b = summary(tmp_path / "in"), summary(tmp_path / "proc")
    assert b["engine"] == "processes" and a["steps"] == b["steps"]
    assert a["truth_digest"] == b["truth_digest"]
    assert a["options"]["filter"] == b["options"]["filter"] == "ekf"
    for aid in a["agents"]:  # the world reports the true distance at "reached" as the engine
        assert a["agents"][aid]["reach_error"] == b["agents"][aid]["reach_error"]
        assert len(a["agents"][aid]["reach_error"]) == a["agents"][aid]["waypoints_reached"]
        assert a["agents"][aid]["filter_restarts"] == b["agents"][aid]["filter_restarts"]
    assert a["filter_restarts"] == b["filter_restarts"] is not None
    assert a["reach_error_max"] == b["reach_error_max"] is not None
    for k in ("pcrb_mean", "pcrb_min", "pcrb_final"):  # the world's recursion is the engine's
        assert a[k] == b[k] is not None, k


def test_neighbour_info_current_removes_the_delay():
    """With a neighbour's information one step late the local IS direction can be far from the
    full network's; recomputed with the step's links (in process) it is the same to < 1 deg."""
    from isapf.metrics import is_angles

    scen = load("collaborative").with_params(max_steps=200)
    out = {}
    for info in ("reported", "current"):
        opts = Options(positions="true", neighbour_info=info)
        (r,) = engine.simulate(scen, opts, [1], [0.4], record=True)
        out[info] = is_angles(scen, opts, r.record, r.truth)
    assert out["current"].size > 50 and out["current"].max() < 1.0
    assert out["reported"].max() > 5.0


def test_neighbour_info_current_is_refused_over_processes(tmp_path):
    from swarm_util import run_cli

    p = run_cli(
        ["run", "collaborative", "--neighbour-info", "current", "--out", str(tmp_path)],
        check=False,
    )
    assert p.returncode == 2 and "--neighbour-info current" in p.stderr


def test_start_sigma_draws_the_true_start_and_the_prior():
    """--start-sigma S: the true starts are the scenario's plus S times keyed normals (one
    draw per seed, agent and axis: other seeds, other starts), the agents believe the
    scenario's start with variance 2 (sigma_tr^2 + S^2), and S = 0 is the known start."""
    scen = load("collaborative").with_params(max_steps=30)
    seeds = list(range(40))
    res = engine.simulate(scen, Options(start_sigma=1.0), seeds, [0.0] * 40, record=True)
    d = np.stack([r.truth[0] for r in res]) - scen.starts()  # (runs, agents, 2)
    assert abs(d.std() - 1.0) < 0.2 and abs(d.mean()) < 0.3
    assert len({tuple(x.ravel().round(9)) for x in d}) == 40
    for r in res:  # step 0: each agent localizes from the start it believes, not the true one
        assert np.isfinite(r.record["est"][0]).all()
    (again,) = engine.simulate(scen, Options(start_sigma=1.0), [7], [0.0])
    np.testing.assert_array_equal(again.truth[0], res[7].truth[0])  # keyed: not batch order
    (known,) = engine.simulate(scen, Options(), [7], [0.0])
    np.testing.assert_array_equal(known.truth[0], scen.starts())
    from agent.brain import initial_state
    from agent.config import agent_config

    o = Options(start_sigma=1.0, filter="ekf")
    cfg = agent_config(scen, o, np.zeros(2), (2,), np.arange(2))
    st = initial_state(cfg, scen.starts())
    np.testing.assert_array_equal(st.est, scen.starts())
    sig2 = scen.params.sigma_tr**2 + 1.0
    np.testing.assert_allclose(st.var, 2 * sig2)
    np.testing.assert_allclose(st.cov, np.broadcast_to(sig2 * np.eye(2), (2, 2, 2)))


@pytest.mark.slow
def test_start_sigma_processes_equal_inprocess(tmp_path):
    """--start-sigma over real processes: the world draws the true starts, the agents believe
    the scenario's with the prior, and the truth is the in-process engine's, bit for bit."""
    from swarm_util import run_cli, summary, swarm_name

    common = [
        "collaborative", "--zis", "0.4", "--seed", "3", "--start-sigma", "1", "--max-steps",
        "300", "--no-plots", "--rmse-samples", "0", "--quiet",
    ]  # fmt: skip
    run_cli(["run", *common, "--engine", "inprocess", "--out", str(tmp_path / "in")])
    run_cli(["run", *common, "--swarm", swarm_name("ss"), "--out", str(tmp_path / "proc")])
    a, b = summary(tmp_path / "in"), summary(tmp_path / "proc")
    assert b["engine"] == "processes" and a["steps"] == b["steps"]
    assert a["truth_digest"] == b["truth_digest"]
    assert a["options"]["start_sigma"] == b["options"]["start_sigma"] == 1.0
    run_cli(["run", *common[:5], *common[7:], "--engine", "inprocess", "--out",
             str(tmp_path / "known")])  # fmt: skip
    assert summary(tmp_path / "known")["truth_digest"] != a["truth_digest"]


@pytest.mark.slow
def test_restart_test_false_alarms_are_rarer_than_one_in_a_million():
    """The CUSUM's false-alarm rate per step, two ways (isapf/filter_study.py): its Markov
    chain over chi-square(n) increments is under 1e-6 for 1 to 6 ranges at the constants; and
    Monte Carlo of the filter's own update cost (4e5 agent-steps, 3 anchors) is chi-square(3)
    in mean and variance, alarms at the chain's rate at the former limit 12 (~5e-5), and not
    once at the constants. A bias of 3 sd on each of three ranges is still caught in ~3 steps."""
    from isapf import filter_study as cs

    for n in range(1, 7):
        assert cs.alarm_rate(n) <= 1e-6, n
    assert cs.alarm_rate(3, 0.5, 12.0) > 4e-5  # what the issue measured (one in ~20,000)
    costs = cs.filter_costs(500, 800, 3, seed=7)
    N = costs.size
    assert abs(costs.mean() - 3.0) < 4 * math.sqrt(6.0 / N)
    assert abs(costs.var() - 6.0) < 0.3
    expect = cs.alarm_rate(3, 0.5, 12.0) * N  # ~20 alarms
    got = cs.count_alarms(costs, 3, 0.5, 12.0)
    assert abs(got - expect) < 4 * math.sqrt(expect) + 1, (got, expect)
    assert cs.count_alarms(costs, 3) == 0
    assert cs.detection_steps(3, 27.0) < 5  # 3 sd on each of 3 ranges
    assert cs.detection_steps(3, 1e4) <= 2  # a kidnap


def test_goal_confidence_without_the_filter_uses_the_fix_covariances_largest_eigenvalue():
    """--goal-confidence with the per-step WLS: the margin is r_C of lambda_max of the fix's
    covariance, not of its mean eigenvalue (trace / 2): a waypoint between the two radii is
    not reached."""
    from dataclasses import replace

    from agent import brain
    from agent.config import agent_config
    from isapf import channel
    from isapf.estimators import wls_single

    scen = load("noncollaborative").with_params(max_steps=12, goal_thres=6.0)
    seen: list = []
    engine.simulate(scen, Options(), [4], [0.0], on_observe=lambda o, s: seen.append((o, s)))
    obs, state = seen[10]
    p, C = scen.params, 0.9
    ref_pos = np.concatenate([obs.a_pos, obs.n_pos], axis=-2)
    ref_var = np.concatenate([np.zeros(obs.a_rss.shape), obs.n_var], axis=-1)
    mask = np.concatenate([obs.a_heard, obs.n_heard & False], axis=-1)
    d = channel.distance(np.concatenate([obs.a_rss, obs.n_rss], axis=-1), p)
    e = wls_single(ref_pos, ref_var, d, mask, state.beacon_pos, state.beacon_var,
                   p.range_sd_factor)  # fmt: skip
    lam = np.linalg.eigvalsh(e.cov[0, 0])
    assert lam[1] > 1.2 * lam.mean()  # an anisotropic fix
    r_max = float(tracking.confidence_radius(e.cov[0, 0], C))
    r_mid = float(tracking.confidence_radius(0.5 * lam.sum() * np.eye(2), C))
    assert r_mid < r_max < p.goal_thres
    gap = 0.5 * (r_max + r_mid)  # the waypoint where d + r_mid < thres < d + r_max
    wp = e.pos[0, 0] + np.array([p.goal_thres - gap, 0.0])
    opts = Options(goal_confidence=C)
    cfg = agent_config(scen, opts, np.zeros((1, 1)), (1, 1), np.arange(1))
    cfg = replace(cfg, waypoints=np.broadcast_to(wp, cfg.waypoints.shape).copy())
    _, rep = brain.step(cfg, state, obs)
    np.testing.assert_array_equal(rep.est, e.pos)
    assert rep.wp[0, 0] == 0  # lambda_max: not reached (trace / 2 would have reached it)
    far = replace(cfg, waypoints=np.broadcast_to(e.pos[0, 0] + [p.goal_thres - r_max - 0.01, 0.0],
                                                  cfg.waypoints.shape).copy())  # fmt: skip
    assert brain.step(far, state, obs)[1].wp[0, 0] == 1


def test_posterior_crb_is_the_last_block_of_the_trajectorys_information():
    """The posterior CRB (Tichavsky's recursion, world.brain.pcrb_*) at step T is the inverse
    of the whole trajectory's information, prior + ranges at each true position + the
    random walk's links between steps, at its last state (the recursion is exact for additive
    Gaussian motion); and the filter's error over runs does not beat it by much."""
    from agent.brain import anchor_information

    scen = load("noncollaborative").with_params(max_steps=30)
    (r,) = engine.simulate(scen, Options(start_sigma=0.5), [3], [0.0])
    assert r.pcrb is not None and r.pcrb.shape == (31,)
    p, T = scen.params, 30
    A = scen.anchor_positions()
    n = 2 * (T + 1)
    J = np.zeros((n, n))
    J[:2, :2] = np.eye(2) / (p.sigma_tr**2 + 0.25)
    q = 1.0 / p.sigma_tr**2
    for t in range(T + 1):
        f = anchor_information(r.truth[t, 0][None], A[None], np.ones((1, 3), bool), p.gamma)[0]
        J[2 * t : 2 * t + 2, 2 * t : 2 * t + 2] += [[f[0], f[1]], [f[1], f[2]]]
        if t < T:  # x(t+1) = x(t) + u + nu: the link's information q [[I, -I], [-I, I]]
            i, j = slice(2 * t, 2 * t + 2), slice(2 * t + 2, 2 * t + 4)
            J[i, i] += q * np.eye(2)
            J[j, j] += q * np.eye(2)
            J[i, j] -= q * np.eye(2)
            J[j, i] -= q * np.eye(2)
    last = np.linalg.inv(J)[-2:, -2:]
    assert r.pcrb[T] == pytest.approx(math.sqrt(np.trace(last)), rel=1e-9)
    # the filter, over 40 runs: its RMS error at the last step is at least near the bound
    res = engine.simulate(scen, Options(filter="ekf", start_sigma=0.5), list(range(40)),
                          [0.0] * 40, record=True)  # fmt: skip
    err2 = [np.sum((x.record["est"][T] - x.truth[T]) ** 2) for x in res]
    bound2 = [x.pcrb[T] ** 2 for x in res]
    assert math.sqrt(np.mean(err2)) > 0.7 * math.sqrt(np.mean(bound2))
