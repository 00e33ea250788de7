"""The IS-APF controller (Eq. 4-10, 20) and the errata-6 options."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from isapf import controller, fisher
from isapf.params import Params

coord = st.floats(-30.0, 30.0, allow_nan=False, allow_infinity=False)
point = st.tuples(coord, coord).map(np.array)
H = 1e-6


def grad_fd(U, p: np.ndarray, h: float = H) -> np.ndarray:
    """Central differences of a scalar potential U at p (2,)."""
    g = np.zeros(2)
    for i in range(2):
        e = np.zeros(2)
        e[i] = h
        g[i] = (U(p + e) - U(p - e)) / (2 * h)
    return g


# -- Eq. 6-7: attraction ----------------------------------------------------------------


def U_conic(p, goal, z_a):
    return z_a * np.linalg.norm(goal - p)  # Eq. 6


def U_combined(p, goal, z_a, d_star):
    d = np.linalg.norm(goal - p)
    return z_a * d**2 / (2 * d_star) if d < d_star else z_a * (d - d_star / 2)


@settings(max_examples=60, deadline=None)
@given(p=point, goal=point, z_a=st.floats(0.1, 5.0))
def test_attractive_conic_formula_and_negative_gradient(p, goal, z_a):
    d = np.linalg.norm(goal - p)
    assume(d > 1e-3)
    f = controller.attractive(p, goal, z_a)
    np.testing.assert_allclose(f, z_a * (goal - p) / d, rtol=1e-12, atol=1e-14)  # Eq. 7
    assert np.linalg.norm(f) == pytest.approx(z_a, rel=1e-12)  # constant magnitude
    np.testing.assert_allclose(f, -grad_fd(lambda q: U_conic(q, goal, z_a), p), atol=1e-6)


def test_attractive_at_the_goal_is_zero_not_nan():
    f = controller.attractive(np.array([1.0, 2.0]), np.array([1.0, 2.0]), 1.0)
    np.testing.assert_array_equal(f, [0.0, 0.0])
    f = controller.attractive(np.array([1.0, 2.0]), np.array([1.0, 2.0]), 1.0, combined=True)
    np.testing.assert_array_equal(f, [0.0, 0.0])


@settings(max_examples=60, deadline=None)
@given(p=point, goal=point, z_a=st.floats(0.1, 5.0), d_star=st.floats(0.2, 5.0))
def test_attractive_combined_is_negative_gradient(p, goal, z_a, d_star):
    d = np.linalg.norm(goal - p)
    assume(d > 1e-3 and abs(d - d_star) > 1e-4)
    f = controller.attractive(p, goal, z_a, combined=True, d_star=d_star)
    want = z_a * (goal - p) / d_star if d < d_star else z_a * (goal - p) / d
    np.testing.assert_allclose(f, want, rtol=1e-12, atol=1e-14)
    fd = -grad_fd(lambda q: U_combined(q, goal, z_a, d_star), p)
    np.testing.assert_allclose(f, fd, atol=1e-6)


@pytest.mark.parametrize("d_star", [0.5, 1.0, 3.0])
def test_attractive_combined_continuous_at_d_star(d_star):
    goal = np.array([2.0, -1.0])
    direction = np.array([0.6, 0.8])
    z_a = 1.3
    fs = []
    for d in (d_star * (1 - 1e-9), d_star, d_star * (1 + 1e-9)):
        fs.append(
            controller.attractive(goal - d * direction, goal, z_a, combined=True, d_star=d_star)
        )
    for f in fs:
        np.testing.assert_allclose(f, z_a * direction, rtol=1e-8)
    # linear inside: half the distance, half the force
    half = controller.attractive(
        goal - 0.5 * d_star * direction, goal, z_a, combined=True, d_star=d_star
    )
    np.testing.assert_allclose(half, 0.5 * z_a * direction, rtol=1e-12)
    # the conic form is unchanged far away
    far = goal - 10 * d_star * direction
    np.testing.assert_array_equal(
        controller.attractive(far, goal, z_a, combined=True, d_star=d_star),
        controller.attractive(far, goal, z_a),
    )


# -- Eq. 8-10: repulsion ------------------------------------------------------------------


def U_rep(p, others, mask, z_r, eta, radii=0.0):
    """Eq. 8 summed over the obstacles (Eq. 10), d measured to each disc's edge."""
    d = np.linalg.norm(p - others, axis=-1) - radii
    u = np.where(d <= eta, 0.5 * z_r * (1 / d - 1 / eta) ** 2, 0.0)
    return float((u * mask).sum())


def test_repulsive_formula_single_obstacle():
    z_r, eta = 50.0, 4.0
    p = np.array([1.0, 1.0])
    o = np.array([[1.0 + 1.8, 1.0 + 2.4]])  # d = 3
    f = controller.repulsive(p, o, np.array([True]), z_r, eta)
    d = 3.0
    mag = z_r / d**2 * (1 / d - 1 / eta)  # Eq. 9
    np.testing.assert_allclose(f, mag * np.array([-0.6, -0.8]), rtol=1e-12)  # away from it


@settings(max_examples=60, deadline=None)
@given(
    p=point,
    others=st.lists(point, min_size=1, max_size=5).map(np.array),
    mask=st.lists(st.booleans(), min_size=5, max_size=5).map(np.array),
    z_r=st.floats(1.0, 100.0),
    eta=st.floats(1.0, 8.0),
    with_radii=st.booleans(),
)
def test_repulsive_is_negative_gradient_of_eq8(p, others, mask, z_r, eta, with_radii):
    m = mask[: len(others)]
    radii = np.linspace(0.2, 1.0, len(others)) if with_radii else 0.0
    d = np.linalg.norm(p - others, axis=-1) - radii
    # stay clear of the clamp and of the influence boundary (the force is C0 there)
    assume(np.all(d > 0.3) and np.all(np.abs(d - eta) > 1e-3))
    f = controller.repulsive(p, others, m, z_r, eta, radii)
    fd = -grad_fd(lambda q: U_rep(q, others, m, z_r, eta, radii), p)
    np.testing.assert_allclose(f, fd, rtol=1e-6, atol=1e-6 * max(1.0, np.abs(fd).max()))


def test_repulsion_zero_beyond_eta_and_continuous_at_eta():
    z_r, eta = 50.0, 4.0
    p = np.zeros(2)
    for d in (eta * (1 + 1e-12), 4.5, 10.0, 1e6):
        f = controller.repulsive(p, np.array([[d, 0.0]]), np.array([True]), z_r, eta)
        np.testing.assert_array_equal(f, [0.0, 0.0])
    # magnitude -> 0 as d -> eta from inside
    inside = controller.repulsive(
        p, np.array([[eta * (1 - 1e-9), 0.0]]), np.array([True]), z_r, eta
    )
    assert np.linalg.norm(inside) < 1e-8
    # and grows monotonically as the obstacle approaches
    mags = [
        np.linalg.norm(controller.repulsive(p, np.array([[d, 0.0]]), np.array([True]), z_r, eta))
        for d in np.linspace(0.2, eta, 50)
    ]
    assert np.all(np.diff(mags) < 0)


def test_repulsion_mask_and_sum():
    z_r, eta = 50.0, 4.0
    p = np.zeros(2)
    o = np.array([[2.0, 0.0], [0.0, 3.0], [-1.0, -1.0]])
    each = [controller.repulsive(p, o[i : i + 1], np.array([True]), z_r, eta) for i in range(3)]
    both = controller.repulsive(p, o, np.array([True, False, True]), z_r, eta)
    np.testing.assert_allclose(both, each[0] + each[2], rtol=1e-12)  # Eq. 10
    none = controller.repulsive(p, o, np.zeros(3, bool), z_r, eta)
    np.testing.assert_array_equal(none, [0.0, 0.0])


def test_repulsion_near_coincident_is_large_but_finite():
    z_r, eta = 50.0, 4.0
    p = np.zeros(2)
    f = controller.repulsive(p, np.array([[1e-9, 0.0]]), np.array([True]), z_r, eta)
    assert np.all(np.isfinite(f)) and f[0] < -1e6  # pushed away, clamped at MIN_DISTANCE
    d = controller.MIN_DISTANCE
    assert -f[0] == pytest.approx(z_r / d**2 * (1 / d - 1 / eta), rel=1e-12)
    # exactly coincident: no direction to push in, but nothing non-finite either
    f0 = controller.repulsive(p, np.array([[0.0, 0.0]]), np.array([True]), z_r, eta)
    assert np.all(np.isfinite(f0))
    # inside a disc obstacle: pushed out, away from its centre
    f1 = controller.repulsive(p, np.array([[0.5, 0.0]]), np.array([True]), z_r, eta, radii=2.0)
    assert np.all(np.isfinite(f1)) and f1[0] < 0


def test_repulsion_batched():
    gen = np.random.default_rng(0)
    p = gen.uniform(0, 10, (6, 3, 2))
    o = gen.uniform(0, 10, (6, 3, 4, 2))
    m = gen.random((6, 3, 4)) < 0.7
    F = controller.repulsive(p, o, m, 50.0, 4.0)
    assert F.shape == (6, 3, 2)
    for i, j in ((0, 0), (3, 2), (5, 1)):
        np.testing.assert_array_equal(
            F[i, j], controller.repulsive(p[i, j], o[i, j], m[i, j], 50.0, 4.0)
        )


# -- Eq. 20 and the errata-6 fade ----------------------------------------------------------


def test_info_seeking_force():
    g = np.array([[3.0, 4.0], [0.0, 0.0], [-1e-30, 0.0]])
    f = controller.info_seeking(g, np.array([0.5, 0.5, 0.9]))
    np.testing.assert_allclose(f[0], [-0.3, -0.4], rtol=1e-14)  # -z_is c / |c|
    np.testing.assert_array_equal(f[1], [0.0, 0.0])  # no gradient, no force
    np.testing.assert_allclose(f[2], [0.9, 0.0], rtol=1e-14)  # normalised: magnitude z_is
    # scalar z_is broadcasts
    np.testing.assert_allclose(controller.info_seeking(g[:1], 0.4), [[-0.24, -0.32]], rtol=1e-14)
    # downhill on the CRB: a small step along f_is lowers the CRB
    A = np.array([[5.0, 9.0]])
    B = np.array([[0.0, 20.0], [24.0, 20.0], [8.0, 0.0]])
    f = controller.info_seeking(fisher.crb_gradient(A, B), 0.9)
    assert fisher.crb(A + 1e-3 * f, B) < fisher.crb(A, B)


def test_faded_zis():
    z = controller.faded_zis(0.8, np.array([0.0, 0.25, 0.5, 1.0, 2.0, 100.0]), 0.5)
    np.testing.assert_allclose(z, [0.0, 0.4, 0.8, 0.8, 0.8, 0.8], rtol=1e-15)
    zb = controller.faded_zis(np.array([0.2, 0.9]), np.array([0.1, 0.1]), 1.0)
    np.testing.assert_allclose(zb, [0.02, 0.09], rtol=1e-14)


def _settle(z_is, fade, d_star=1.0, steps=400):
    """Iterate Eq. 4-5 with combined attraction and an IS force of fixed direction away from
    the goal (a CRB gradient that does not vanish at the waypoint)."""
    p_ = Params()
    goal = np.zeros(2)
    away = np.array([1.0, 0.0])
    pos = np.array([0.0, 0.0])
    for _ in range(steps):
        f_a = controller.attractive(pos, goal, p_.z_a, combined=True, d_star=d_star)
        dist = np.linalg.norm(goal - pos)
        z = controller.faded_zis(z_is, dist, d_star) if fade else z_is
        f_is = controller.info_seeking(-away, z)
        pos = pos + controller.command(f_a + f_is, p_.mu)
    return float(np.linalg.norm(pos - goal))


def test_errata6_is_holds_the_agent_off_the_goal_and_fading_releases_it():
    # plain: held at z_is d* / z_a from the goal, beyond goal_thres = 0.1 m for z_is > 0.1
    for z in (0.2, 0.4, 0.9):
        assert _settle(z, fade=False) == pytest.approx(z * 1.0 / 1.0, rel=1e-6)
        assert _settle(z, fade=False) > Params().goal_thres
    # faded: reaches the goal
    for z in (0.2, 0.4, 0.9):
        assert _settle(z, fade=True) < 1e-6


def test_errata6_conic_step_is_constant():
    # the conic attraction steps mu z_a = 0.2 m however close the goal is (twice goal_thres)
    p_ = Params()
    for d in (5.0, 0.5, 0.15):
        u = controller.command(
            controller.attractive(np.array([d, 0.0]), np.zeros(2), p_.z_a), p_.mu
        )
        assert np.linalg.norm(u) == pytest.approx(0.2, rel=1e-12)


# -- Eq. 5 and Eq. 4 -----------------------------------------------------------------------


def test_command_and_saturation():
    f = np.array([[3.0, 4.0], [0.3, 0.4], [0.0, 0.0]])
    np.testing.assert_allclose(controller.command(f, 0.2), 0.2 * f, rtol=1e-15)  # Eq. 5
    u = controller.command(f, 0.2, u_max=0.5)
    np.testing.assert_allclose(np.linalg.norm(u[0]), 0.5, rtol=1e-12)  # saturated
    np.testing.assert_allclose(u[0] / np.linalg.norm(u[0]), [0.6, 0.8], rtol=1e-12)  # same way
    np.testing.assert_array_equal(u[1], 0.2 * f[1])  # below the limit: untouched
    np.testing.assert_array_equal(u[2], [0.0, 0.0])
    # u_max = 0 means no saturation
    big = f * 100
    np.testing.assert_array_equal(controller.command(big, 0.2, 0.0), 0.2 * big)


@settings(max_examples=40, deadline=None)
@given(f=point, mu=st.floats(0.01, 1.0), u_max=st.floats(0.01, 2.0))
def test_saturation_property(f, mu, u_max):
    u = controller.command(f, mu, u_max)
    assert np.linalg.norm(u) <= u_max * (1 + 1e-12)
    if np.linalg.norm(mu * f) <= u_max:
        np.testing.assert_array_equal(u, mu * f)
    elif np.linalg.norm(f) > 0:
        assert abs(u[0] * f[1] - u[1] * f[0]) <= 1e-9 * np.linalg.norm(u) * np.linalg.norm(f)


def test_transition():
    pos = np.array([[1.0, 2.0]])
    u = np.array([[0.1, -0.2]])
    noise = np.array([[1.5, -0.5]])
    np.testing.assert_allclose(
        controller.transition(pos, u, noise, 1e-3), pos + u + 1e-3 * noise, rtol=1e-15
    )


def test_unit():
    v = np.array([[3.0, 4.0], [0.0, 0.0], [1e-150, 0.0]])
    np.testing.assert_allclose(controller.unit(v), [[0.6, 0.8], [0.0, 0.0], [1.0, 0.0]])


# -- the agent brain composes the forces as Eq. 5 says ---------------------------------------


@pytest.mark.parametrize("gradient", ["exact", "paper", "paper-printed"])
def test_agent_brain_command_is_eq5_with_eq20(gradient):
    """One agent, true positions: u = mu (f_a + f_r + f_is), f_is = -z_is unit(grad CRB)."""
    from agent import brain as agent_brain
    from isapf import engine, scenario
    from isapf.params import Options
    from world import brain as world_brain

    scen = scenario.load("noncollaborative")
    opts = Options(positions="true", gradient=gradient)
    z_is = 0.6
    # (1, 1, 2): off the anchor line, within eta of anchor A1 (so f_r is not zero)
    truth = scen.starts()[None] + np.array([[[-3.0, -2.0]]])
    cfg = engine.agent_config(scen, opts, np.array([[z_is]]), (1, 1), np.arange(1))
    state = agent_brain.initial_state(cfg, truth)
    wcfg = world_brain.WorldConfig.for_scenario(scen, np.array([5], dtype=np.uint64))
    beacons = world_brain.Beacons(
        anchor_pos=scen.anchor_positions()[None],
        agent_pos=truth.copy(),
        agent_var=state.var.copy(),
        agent_info=np.zeros((1, 1, 3)),
    )
    obs = world_brain.observe(wcfg, 0, truth, beacons, with_truth=True)
    assert obs.a_heard.all()
    _, rep = agent_brain.step(cfg, state, obs)
    p = scen.params
    np.testing.assert_array_equal(rep.est, truth)
    np.testing.assert_allclose(rep.u, controller.command(rep.f_a + rep.f_r + rep.f_is, p.mu))
    goal = np.array(scen.agents[0].waypoints[0])
    np.testing.assert_allclose(rep.f_a[0, 0], controller.attractive(truth[0, 0], goal, p.z_a))
    g = fisher.crb_gradient(truth[0], scen.anchor_positions(), method=gradient)
    np.testing.assert_allclose(rep.f_is[0, 0], -z_is * g[0] / np.linalg.norm(g[0]), rtol=1e-9)
    assert np.linalg.norm(rep.f_r) > 0.1
    np.testing.assert_allclose(
        rep.f_r[0, 0],
        controller.repulsive(
            truth[0, 0], scen.anchor_positions(), np.ones(3, bool), p.z_r, p.eta_thres
        ),
    )
