"""The agent's brain: localize, follow waypoints, compute the IS-APF command (pure, no I/O).

Batched over any leading dimensions: the in-process engine runs it with every agent of every
mission at once; the agent process runs `agent.scalar.step`, the same operations in the same
order on Python floats for its one agent, so both compute the same bits. Slots: the
scenario's anchors (sorted by id) and agents (sorted by id; an agent's own slot is masked).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from isapf import channel, controller, detmath, fisher, neighbourhood, tracking
from isapf.estimators import Estimate, wls_single
from isapf.observation import Obs
from isapf.params import Options, Params, initial_variance


@dataclass(frozen=True)
class AgentConfig:
    """What an agent knows before the mission: its slot, waypoints, obstacles, parameters."""

    params: Params
    options: Options
    own: np.ndarray  # (...) int, own slot among the scenario's agents
    n_agents: int
    waypoints: np.ndarray  # (..., W, 2)
    n_wp: np.ndarray  # (...) int
    obstacles: np.ndarray  # (Nob, 2)
    radii: np.ndarray  # (Nob,)
    z_is: np.ndarray  # (...) float
    #: K: at most this many neighbour agents in the estimate and the IS objective, the
    #: nearest by measured range (ties: the lower slot); 0, or K >= n_agents - 1: all heard
    neighbours: int = 0
    #: with K bounding: the anchors' compact width (at least what an agent can hear), 0 = all
    anchor_slots: int = 0

    @property
    def bounded(self) -> bool:
        """Whether K bounds the local network (else the paper's full network)."""
        return neighbourhood.bounded(self.neighbours, self.n_agents)


@dataclass(frozen=True)
class AgentState:
    est: np.ndarray  # (..., 2) last estimate
    var: np.ndarray  # (...) its covariance trace, m^2
    wp: np.ndarray  # (...) index of the current waypoint
    done: np.ndarray  # (...) bool
    beacon_pos: np.ndarray  # (..., 2) predicted position for the next step (est + u)
    beacon_var: np.ndarray  # (...) its variance
    done_step: np.ndarray  # (...) int, step at which the mission was completed, -1 if not
    cov: np.ndarray | None = None  # (..., 2, 2) the estimate's covariance (--filter ekf only)
    cusum: np.ndarray | None = None  # (...) the filter's divergence statistic (--filter ekf)
    restarts: np.ndarray | None = None  # (...) int: the filter's restarts so far (--filter ekf)


@dataclass(frozen=True)
class Report:
    step: int
    est: np.ndarray
    var: np.ndarray
    u: np.ndarray
    wp: np.ndarray
    done: np.ndarray
    f_a: np.ndarray
    f_r: np.ndarray
    f_is: np.ndarray
    beacon_pos: np.ndarray
    beacon_var: np.ndarray
    info: np.ndarray  # (..., 3) own anchor information at the estimate
    determined: np.ndarray  # (...) bool: ranges alone fixed the estimate
    n_refs: np.ndarray  # (...) int: references used
    cov: np.ndarray | None = None  # (..., 2, 2) the estimate's covariance (--filter ekf only)
    reset: np.ndarray | None = None  # (...) bool: the filter fell back on the fix (gate)


def initial_state(cfg: AgentConfig, start: np.ndarray) -> AgentState:
    """At step 0 an agent believes it is at the scenario's start, with the motion-noise
    variance (and `--start-sigma`'s, where its true start was drawn around it)."""
    shape = start.shape[:-1]
    v0 = np.full(shape, initial_variance(cfg.params, cfg.options))
    cov = cus = restarts = None
    if cfg.options.filter == "ekf":
        cov = np.broadcast_to(0.5 * v0[..., None, None] * np.eye(2), (*shape, 2, 2)).copy()
        cus = np.zeros(shape)
        restarts = np.zeros(shape, dtype=np.int64)
    return AgentState(
        est=start.copy(),
        var=v0,
        wp=np.zeros(shape, dtype=np.int64),
        done=np.zeros(shape, dtype=bool),
        beacon_pos=start.copy(),
        beacon_var=v0.copy(),
        done_step=np.full(shape, -1, dtype=np.int64),
        cov=cov,
        cusum=cus,
        restarts=restarts,
    )


def _canonical(obs: Obs, onehot: np.ndarray) -> Obs:
    """Make what unheard slots hold irrelevant, so that the transport (arrays in process,
    messages over Zenoh) cannot change a result. The estimator and the link terms mask by
    the heard flags themselves; what enters the Fisher matrix unmasked is fixed here."""
    nh = obs.n_heard & ~onehot
    return replace(
        obs,
        n_pos=np.where(nh[..., None], obs.n_pos, 0.0),
        n_info=np.where(nh[..., None], obs.n_info, 0.0),
        n_heard=nh,
    )


def anchor_information(
    est: np.ndarray, a_pos: np.ndarray, a_heard: np.ndarray, gamma: float
) -> np.ndarray:
    """Own information from anchor links at the estimate, [xx, xy, yy] (errata 3)."""
    r = est[..., None, :] - a_pos
    r = np.where(a_heard[..., None], r, np.array([1.0, 0.0]))
    d2 = r[..., 0] ** 2 + r[..., 1] ** 2
    c = gamma * a_heard / (d2 * d2)
    rx, ry = r[..., 0], r[..., 1]
    out = np.empty((*est.shape[:-1], 3))
    out[..., 0] = np.add.reduce(c * rx * rx, axis=-1)
    out[..., 1] = np.add.reduce(c * rx * ry, axis=-1)
    out[..., 2] = np.add.reduce(c * ry * ry, axis=-1)
    return out


def is_gradient(cfg: AgentConfig, est: np.ndarray, obs: Obs, onehot: np.ndarray) -> np.ndarray:
    """Gradient of the CRB objective w.r.t. the agent's own position, from what it knows.

    The local network: the agent at its estimate with its heard anchors; each heard neighbour
    at its beaconed position, carrying its reported anchor information; neighbour-neighbour
    links by geometry. Unheard agents' slots decouple (prior information only).
    """
    p = cfg.params
    nh = obs.n_heard
    positions = np.where(onehot[..., None], est[..., None, :], obs.n_pos)
    aa = onehot[..., :, None] & obs.a_heard[..., None, :]
    dj = positions[..., :, None, :] - positions[..., None, :, :]
    near = (dj[..., 0] ** 2 + dj[..., 1] ** 2) <= p.sens_range * p.sens_range
    eye = np.eye(cfg.n_agents, dtype=bool)
    gg = (
        (onehot[..., :, None] & nh[..., None, :])
        | (nh[..., :, None] & onehot[..., None, :])
        | (nh[..., :, None] & nh[..., None, :] & near & ~eye)
    )
    info = obs.n_info
    extra = np.empty((*info.shape[:-1], 2, 2))
    extra[..., 0, 0] = info[..., 0]
    extra[..., 0, 1] = info[..., 1]
    extra[..., 1, 0] = info[..., 1]
    extra[..., 1, 1] = info[..., 2]
    Fb = fisher.fim_blocks(positions, obs.a_pos, aa, gg, p.gamma, extra)
    F = fisher.regularised(fisher.assemble(Fb), cfg.options.prior_info)
    Finv = detmath.inv_spd(F)
    if cfg.options.gradient == "exact":
        return fisher.gradient_exact_own(
            positions, obs.a_pos, aa, gg, Finv, p.gamma, cfg.own, cfg.options.objective
        )
    g = fisher.gradient(
        positions, obs.a_pos, aa, gg, Finv, p.gamma, cfg.options.gradient, cfg.options.objective
    )
    return np.add.reduce(g * onehot[..., None], axis=-2)


def local_network(cfg: AgentConfig, obs: Obs) -> tuple[AgentConfig, Obs, np.ndarray]:
    """The agent's bounded local network: itself (slot 0) and its K nearest heard neighbours
    by measured range (ties: the lower slot; then padding), with its heard anchors in slot
    order padded to `anchor_slots` (if set). `obs` must be canonical (own slot unheard).

    Returns the local config (own = 0, n_agents = K + 1), observation and own one-hot. What
    unheard columns the observation holds does not change the result (dense or link lists).
    """
    K = cfg.neighbours
    m = obs.n_rss.shape[-1]
    if m < K:  # fewer columns than K (link lists): pad with unheard ones
        obs = _pad_columns(obs, K - m)
    d = channel.distance(obs.n_rss, cfg.params)
    usable = obs.n_heard & np.isfinite(d)
    order, h = neighbourhood.nearest(d, usable, K)
    lead = h.shape[:-1]

    def pick(a: np.ndarray) -> np.ndarray:
        """Own slot (zeros) first, then the chosen columns (zero where padding)."""
        if a.ndim == h.ndim:
            v = np.where(h, np.take_along_axis(a, order, axis=-1), 0.0)
            return np.concatenate([np.zeros((*lead, 1)), v], axis=-1)
        v = np.where(h[..., None], np.take_along_axis(a, order[..., None], axis=-2), 0.0)
        return np.concatenate([np.zeros((*lead, 1, a.shape[-1])), v], axis=-2)

    n_heard = np.concatenate([np.zeros((*lead, 1), dtype=bool), h], axis=-1)
    a_pos, a_rss, a_heard = obs.a_pos, obs.a_rss, obs.a_heard
    A = cfg.anchor_slots
    if A > 0:
        if a_rss.shape[-1] < A:  # fewer anchor columns than slots: pad with unheard ones
            n = A - a_rss.shape[-1]
            a_pos = np.concatenate([a_pos, np.zeros((*a_pos.shape[:-2], n, 2))], axis=-2)
            a_rss = np.concatenate([a_rss, np.zeros((*a_rss.shape[:-1], n))], axis=-1)
            a_heard = np.concatenate([a_heard, np.zeros((*a_heard.shape[:-1], n), bool)], -1)
        ao = neighbourhood.heard_first(a_heard, A)
        ah = np.take_along_axis(a_heard, ao, axis=-1)
        a_pos = np.where(ah[..., None], np.take_along_axis(a_pos, ao[..., None], axis=-2), 0.0)
        a_rss = np.where(ah, np.take_along_axis(a_rss, ao, axis=-1), 0.0)
        a_heard = ah
    lobs = replace(
        obs,
        a_pos=a_pos,
        a_rss=a_rss,
        a_heard=a_heard,
        n_pos=pick(obs.n_pos),
        n_var=pick(obs.n_var),
        n_info=pick(obs.n_info),
        n_rss=pick(obs.n_rss),
        n_heard=n_heard,
        n_slot=None,
        a_slot=None,
    )
    lcfg = replace(cfg, own=np.zeros_like(cfg.own), n_agents=K + 1, neighbours=0)
    return lcfg, lobs, np.arange(K + 1) == 0


def _pad_columns(obs: Obs, n: int) -> Obs:
    """n more neighbour columns, unheard and zero."""
    lead = obs.n_rss.shape[:-1]

    def cat(a: np.ndarray, *tail: int) -> np.ndarray:
        return np.concatenate([a, np.zeros((*lead, n, *tail), a.dtype)], axis=len(lead))

    return replace(
        obs,
        n_pos=cat(obs.n_pos, 2),
        n_var=cat(obs.n_var),
        n_info=cat(obs.n_info, 3),
        n_rss=cat(obs.n_rss),
        n_heard=cat(obs.n_heard),
    )


def forces(
    p: Params,
    o: Options,
    est: np.ndarray,
    goal: np.ndarray,
    dist: np.ndarray,
    refs: Sequence[tuple[np.ndarray, np.ndarray]],
    obstacles: np.ndarray,
    radii: np.ndarray,
    z_is: np.ndarray | float,
    gradient: Callable[[], np.ndarray],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """f_a, f_r, f_is at `est` (Eq. 7, 9-10, 20 with the errata-6 options): repulsion from
    each (positions, heard) of `refs` in order, then the obstacles; `gradient()` (the IS
    objective's, asked only when some z_is > 0). The one sum of the forces: the agents'
    step and the plots' force fields both call it."""
    f_a = controller.attractive(
        est, goal, p.z_a, combined=o.attraction == "combined", d_star=o.d_star
    )
    (pos0, heard0), *rest = refs
    f_r = controller.repulsive(est, pos0, heard0, p.z_r, p.eta_thres)
    for pos, heard in rest:
        f_r = f_r + controller.repulsive(est, pos, heard, p.z_r, p.eta_thres)
    if obstacles.shape[0]:
        f_r = f_r + controller.repulsive(
            est,
            obstacles,
            np.ones(obstacles.shape[0], bool),
            p.z_r,
            p.eta_thres,
            radii,
        )
    if o.fade_is:
        z_is = controller.faded_zis(z_is, dist, o.d_star)
    if np.any(np.asarray(z_is) > 0):
        grad = gradient()
        if o.adapt_is:
            z_is = controller.adaptive_zis(z_is, f_a, -controller.unit(grad), dist, o.adapt_radius)
        f_is = controller.info_seeking(grad, z_is)
    else:
        f_is = np.zeros_like(f_a)
    return f_a, f_r, f_is


def step(cfg: AgentConfig, state: AgentState, obs: Obs) -> tuple[AgentState, Report]:
    """One lockstep step: localize at step t, update the waypoint, command u(t).

    With K bounding (`AgentConfig.bounded`) the estimate, the IS gradient and the reported
    anchor information use the local network (`local_network`); repulsion keeps every heard
    neighbour and anchor (collision avoidance is not the estimate's business).
    """
    p, o = cfg.params, cfg.options
    if obs.n_slot is None:
        onehot = np.arange(cfg.n_agents) == cfg.own[..., None]
    else:
        if not cfg.bounded:
            raise ValueError("link-list observations need a bounded local network (K)")
        onehot = obs.n_slot == cfg.own[..., None]
    obs = _canonical(obs, onehot)
    full = obs
    if cfg.bounded:
        cfg, obs, onehot = local_network(cfg, obs)

    # 1. Localize (Eq. 3, per agent), dead-reckon without references.
    n_refs = np.add.reduce(obs.a_heard, axis=-1) + np.add.reduce(obs.n_heard, axis=-1)
    cov = reset = cus = cov_wls = restarts = None
    if o.positions == "true":
        if obs.true_pos is None:
            raise ValueError("positions=true needs the true position in the observation")
        est, var = obs.true_pos, np.zeros(est_shape(obs))
        determined = np.ones(est_shape(obs), dtype=bool)
        if o.filter == "ekf":
            cov = np.zeros((*est_shape(obs), 2, 2))
    elif obs.est_override is not None:
        est, var = obs.est_override
        determined = n_refs >= 3
    else:
        ref_pos = np.concatenate([obs.a_pos, obs.n_pos], axis=-2)
        ref_var = np.concatenate([np.zeros(obs.a_rss.shape), obs.n_var], axis=-1)
        mask = np.concatenate([obs.a_heard, obs.n_heard], axis=-1)
        d_hat = channel.distance(np.concatenate([obs.a_rss, obs.n_rss], axis=-1), p)
        e = wls_single(
            ref_pos,
            ref_var,
            d_hat,
            mask,
            state.beacon_pos,
            state.beacon_var,
            p.range_sd_factor,
            weights=o.weights,
            iters=o.gn_iters,
        )
        est, var, determined = e.pos, e.var, e.determined
        cov_wls = e.cov  # for --goal-confidence: lambda_max of the fix's covariance
        if o.filter == "ekf":
            est, cov, cus, reset = _track(cfg, state, e, ref_pos, ref_var, d_hat, mask)
            before = state.restarts if state.restarts is not None else np.zeros(reset.shape, int)
            restarts = before + reset
            var = cov[..., 0, 0] + cov[..., 1, 1]

    # 2. Waypoints: reached when within goal_thres of the position the controller uses.
    goal = _waypoint(cfg.waypoints, state.wp)
    dist = _dist(goal, est)
    margin: np.ndarray | float = 0.0
    if o.goal_confidence > 0.0:  # the filter's covariance, else the WLS fix's, else var/2 I
        c = cov if cov is not None else cov_wls
        margin = tracking.confidence_radius(c if c is not None else _iso(var), o.goal_confidence)
    reached = ~state.done & (dist + margin <= p.goal_thres)
    wp = state.wp + reached
    done = state.done | (wp >= cfg.n_wp)
    done_step = np.where(done & ~state.done, obs.step, state.done_step)
    if reached.any():
        goal = _waypoint(cfg.waypoints, wp)
        dist = _dist(goal, est)

    # 3. Forces (Eq. 7, 9-10, 20) and the command (Eq. 5).
    f_a, f_r, f_is = forces(
        p,
        o,
        est,
        goal,
        dist,
        [(full.n_pos, full.n_heard), (full.a_pos, full.a_heard)],
        cfg.obstacles,
        cfg.radii,
        cfg.z_is,
        lambda: is_gradient(cfg, est, obs, onehot),
    )
    moving = ~done
    f_a, f_r, f_is = (np.where(moving[..., None], f, 0.0) for f in (f_a, f_r, f_is))
    u = controller.command(f_a + f_r + f_is, p.mu, o.u_max)

    beacon_var = np.where(moving, var + 2.0 * (p.sigma_tr * p.sigma_tr), var)
    info = anchor_information(est, obs.a_pos, obs.a_heard, p.gamma)
    new = AgentState(
        est=est,
        var=var,
        wp=wp,
        done=done,
        beacon_pos=est + u,
        beacon_var=beacon_var,
        done_step=done_step,
        cov=cov,
        cusum=cus,
        restarts=restarts,
    )
    rep = Report(
        step=obs.step,
        est=est,
        var=var,
        u=u,
        wp=wp,
        done=done,
        f_a=f_a,
        f_r=f_r,
        f_is=f_is,
        beacon_pos=new.beacon_pos,
        beacon_var=beacon_var,
        info=info,
        determined=determined,
        n_refs=n_refs,
        cov=cov,
        reset=reset,
    )
    return new, rep


def _iso(var: np.ndarray) -> np.ndarray:
    """The isotropic covariance (var / 2) I of a variance trace."""
    return 0.5 * np.asarray(var)[..., None, None] * np.eye(2)


def _track(
    cfg: AgentConfig,
    state: AgentState,
    e: Estimate,
    ref_pos: np.ndarray,
    ref_var: np.ndarray,
    d_hat: np.ndarray,
    mask: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`--filter ekf`: the prediction (the last beacon: estimate + command, Eq. 4) updated
    with this step's ranges (isapf.tracking.map_update). Where the ranges keep disagreeing
    with the track (its CUSUM passes the limit) and alone fix the position, the filter
    restarts from that fix: a kidnap or a wrong prior is recovered."""
    P0 = state.cov if state.cov is not None else _iso(state.var)
    P_pred = tracking.predict_cov(P0, ~state.done, cfg.params.sigma_tr)
    x, P, cost, n = tracking.map_update(
        ref_pos, ref_var, d_hat, mask, state.beacon_pos, P_pred, cfg.params.range_sd_factor
    )
    prev = state.cusum if state.cusum is not None else np.zeros(cost.shape)
    cus = tracking.cusum(prev, cost, n)
    reset = e.determined & ~(cus <= tracking.CUSUM_LIMIT)
    x = np.where(reset[..., None], e.pos, x)
    P = np.where(reset[..., None, None], e.cov, P)
    cus = np.where(reset, 0.0, cus)
    return x, P, cus, reset


def _waypoint(waypoints: np.ndarray, wp: np.ndarray) -> np.ndarray:
    """waypoints[..., min(wp, W-1), :] per element (a one-hot sum: exact, and cheap)."""
    w = waypoints.shape[-2]
    oh = (np.arange(w) == np.minimum(wp, w - 1)[..., None]).astype(np.float64)
    return np.add.reduce(waypoints * oh[..., None], axis=-2)


def _dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = a - b
    return np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])


def est_shape(obs: Obs) -> tuple[int, ...]:
    """The agents' leading shape (...) of an observation."""
    return obs.a_rss.shape[:-1]
