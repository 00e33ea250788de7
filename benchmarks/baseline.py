"""A straightforward single-mission simulator of IS-APF: the baseline for the Fig. 4 benchmark.

What a researcher would write first: one mission at a time, Python loops over agents and links
to build each Fisher matrix and the exact CRB gradient (errata 5 closed form, one term per
link), and `scipy.optimize.least_squares` for every position estimate. It draws its noise from
the same keyed `isapf.rng` streams as the engine (vectorised over the links of a step, as the
API invites), so it runs the *same missions*; it does not use the batched brains.

It reimplements the method, it does not call the engine's maths: estimates use the same cost
(inverse-variance or the paper's weights, the same linear start and prior handling as
`isapf.estimators.wls_single`) but a different solver (MINPACK Levenberg-Marquardt with an
analytic Jacobian, the fastest `least_squares` method for these small problems), so estimates
agree to the solver tolerance, not bit for bit.

Supported options: positions true/estimated, gradient exact (objective network or own),
estimator distributed, weights, attraction, fade_is, u_max. Usage:
``python benchmarks/baseline.py noncollaborative --zis 0.4 --seed 0 --positions true``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing it
    sys.path.insert(0, str(ROOT))

from isapf import rng  # noqa: E402
from isapf.params import PRIOR_INFO, Options  # noqa: E402
from isapf.scenario import Scenario  # noqa: E402
from isapf.scenario import load as load_scenario  # noqa: E402

_DET_TOL = 1e-9  # as isapf.estimators: relative determinant of a degenerate linear start
_MIN_DISTANCE = 1e-3  # as isapf.controller: clamp of the repulsive distance


@dataclass
class BaselineResult:
    seed: int
    z_is: float
    steps: int
    completed: bool
    truth: np.ndarray  # (steps+1, Na, 2)
    crb: np.ndarray  # (steps+1,) RMS CRB at the true positions, m
    path_length: np.ndarray  # (Na,)
    wall_s: float


# -- small 2x2 helpers on plain floats --------------------------------------------------


def _outer_scaled(c: float, rx: float, ry: float) -> tuple[float, float, float]:
    """c * r r^T as (xx, xy, yy)."""
    return c * rx * rx, c * rx * ry, c * ry * ry


def _link_info(rx: float, ry: float, gamma: float) -> tuple[float, float, float]:
    """A link's Fisher information gamma r r^T / d^4 (errata 3)."""
    d2 = rx * rx + ry * ry
    return _outer_scaled(gamma / (d2 * d2), rx, ry)


def _add_block(F: np.ndarray, na: int, i: int, j: int, m: tuple[float, float, float], s: float):
    """Add s * M to the (i, j) 2x2 block of F (ordered [x_1..x_Na, y_1..y_Na])."""
    xx, xy, yy = m
    F[i, j] += s * xx
    F[i, na + j] += s * xy
    F[na + i, j] += s * xy
    F[na + i, na + j] += s * yy


def _block(Q: np.ndarray, na: int, i: int, j: int) -> tuple[float, float, float, float]:
    return Q[i, j], Q[i, na + j], Q[na + i, j], Q[na + i, na + j]


def _grad_term(rx: float, ry: float, B: tuple[float, float, float, float], gamma: float):
    """-gamma (2 B r / d^4 - 4 (r^T B r) r / d^6): one link's gradient term (errata 5)."""
    b00, b01, b10, b11 = B
    brx = b00 * rx + b01 * ry
    bry = b10 * rx + b11 * ry
    rbr = rx * brx + ry * bry
    d2 = rx * rx + ry * ry
    d4 = d2 * d2
    c = 4.0 * rbr / (d4 * d2)
    return -gamma * (2.0 * brx / d4 - c * rx), -gamma * (2.0 * bry / d4 - c * ry)


# -- the method, one mission ------------------------------------------------------------


def true_crb(truth: np.ndarray, anchors: np.ndarray, gamma: float, sens: float) -> float:
    """sqrt(tr(F^-1) / Na) at the true positions, links by geometry (d <= sens_range)."""
    na = truth.shape[0]
    F = np.zeros((2 * na, 2 * na))
    for k in range(na):
        xk, yk = truth[k]
        for ax, ay in anchors:
            rx, ry = xk - ax, yk - ay
            if math.sqrt(rx * rx + ry * ry) <= sens:
                _add_block(F, na, k, k, _link_info(rx, ry, gamma), 1.0)
        for j in range(k + 1, na):
            rx, ry = xk - truth[j, 0], yk - truth[j, 1]
            if math.sqrt(rx * rx + ry * ry) <= sens:
                m = _link_info(rx, ry, gamma)
                _add_block(F, na, k, k, m, 1.0)
                _add_block(F, na, j, j, m, 1.0)
                _add_block(F, na, k, j, m, -1.0)
                _add_block(F, na, j, k, m, -1.0)
    F += PRIOR_INFO * np.eye(2 * na)
    return math.sqrt(np.trace(np.linalg.inv(F)) / na)


def range_weight(d_hat: float, ref_var: float, S: float, mode: str) -> float:
    v = max(0.5 * ref_var + (S * d_hat) ** 2, 1e-12)
    return 1.0 / math.sqrt(v) if mode == "paper" else 1.0 / v


def linear_start(refs: list[tuple[float, float, float, float]]):
    """Centred trilateration from (x, y, d_hat, w) references: (p0, ok), as the engine's."""
    n = len(refs)
    if n == 0:
        return (0.0, 0.0), False
    cx = sum(r[0] for r in refs) / n
    cy = sum(r[1] for r in refs) / n
    q = [r[0] ** 2 + r[1] ** 2 - r[2] ** 2 for r in refs]
    qbar = sum(q) / n
    a00 = a01 = a11 = b0 = b1 = 0.0
    for (x, y, _, _), qi in zip(refs, q):
        ax, ay, b = 2.0 * (x - cx), 2.0 * (y - cy), qi - qbar
        a00 += ax * ax
        a01 += ax * ay
        a11 += ay * ay
        b0 += ax * b
        b1 += ay * b
    det = a00 * a11 - a01 * a01
    scale = a00 + a11
    if n < 3 or not abs(det) > _DET_TOL * scale * scale:
        return (0.0, 0.0), False
    p = ((a11 * b0 - a01 * b1) / det, (a00 * b1 - a01 * b0) / det)
    return p, math.isfinite(p[0]) and math.isfinite(p[1])


def simulate_mission(
    scen: Scenario, opts: Options, seed: int, z_is: float, *, tol: float = 1e-8
) -> BaselineResult:
    """One mission of the IS-APF method, loop by loop (see the module docstring)."""
    if opts.gradient != "exact" or opts.estimator != "distributed":
        raise ValueError("the baseline implements gradient=exact, estimator=distributed")
    t_start = time.perf_counter()
    p = scen.params
    na, nb = len(scen.agents), len(scen.anchors)
    anchors = scen.anchor_positions()
    akeys, bkeys = scen.agent_keys(), scen.anchor_keys()
    ka, kb = rng.pair_keys(akeys[:, None], bkeys[None, :])
    ga, gb = rng.pair_keys(akeys[:, None], akeys[None, :])
    wps = [list(a.waypoints) for a in scen.agents]
    obstacles = [(o.pos[0], o.pos[1], o.radius) for o in scen.obstacles]
    gamma, S, sens_range = p.gamma, p.range_sd_factor, p.sens_range
    sens_db = p.P0 - 10.0 * p.n_p * math.log10(p.sens_range / p.d0)
    with_truth = opts.positions == "true"

    truth = scen.starts().copy()
    v0 = 2.0 * p.sigma_tr**2
    beacon_pos = truth.copy()  # what each agent beacons: its predicted position
    beacon_var = [v0] * na
    beacon_info = [(0.0, 0.0, 0.0)] * na
    wp = [0] * na
    done = [False] * na
    path = np.zeros(na)
    truth_log = [truth.copy()]
    crb_log = []

    t = 0
    while True:
        crb_log.append(true_crb(truth, anchors, gamma, sens_range))
        # the radio channel at the true positions (Eq. 1, errata 1), one draw per link
        na_noise = rng.normal(seed, rng.RSS, t, ka, kb)
        gg_noise = rng.normal(seed, rng.RSS, t, ga, gb)
        a_rss = [[0.0] * nb for _ in range(na)]
        g_rss = [[0.0] * na for _ in range(na)]
        for k in range(na):
            for j in range(nb):
                d = math.hypot(truth[k, 0] - anchors[j, 0], truth[k, 1] - anchors[j, 1])
                a_rss[k][j] = rss(max(d, 1e-3), p) + p.sigma_db * na_noise[k, j]
            for j in range(na):
                d = math.hypot(truth[k, 0] - truth[j, 0], truth[k, 1] - truth[j, 1])
                g_rss[k][j] = rss(max(d, 1e-3), p) + p.sigma_db * gg_noise[k, j]

        new_est, new_var, us, new_done, new_info = [], [], [], [], []
        for k in range(na):
            heard_a = [j for j in range(nb) if a_rss[k][j] >= sens_db]
            heard_n = [j for j in range(na) if j != k and g_rss[k][j] >= sens_db]
            # 1. localize
            if with_truth:
                est, var = (float(truth[k, 0]), float(truth[k, 1])), 0.0
            else:
                refs = []
                for j in heard_a:
                    d = distance(a_rss[k][j], p)
                    refs.append((anchors[j, 0], anchors[j, 1], d, 0.0))
                for j in heard_n:
                    d = distance(g_rss[k][j], p)
                    refs.append((beacon_pos[j, 0], beacon_pos[j, 1], d, beacon_var[j]))
                est, var = localize(refs, beacon_pos[k], beacon_var[k], S, opts, tol)
            # 2. waypoints
            goal = wps[k][min(wp[k], len(wps[k]) - 1)]
            dist = math.hypot(goal[0] - est[0], goal[1] - est[1])
            wpk = wp[k] + (1 if (not done[k] and dist <= p.goal_thres) else 0)
            dk = done[k] or wpk >= len(wps[k])
            wp[k] = wpk
            goal = wps[k][min(wpk, len(wps[k]) - 1)]
            dist = math.hypot(goal[0] - est[0], goal[1] - est[1])
            # 3. forces and command
            fx = fy = 0.0
            if not dk:
                ax_, ay_ = _unit(goal[0] - est[0], goal[1] - est[1])
                fa = (p.z_a * ax_, p.z_a * ay_)
                if opts.attraction == "combined" and dist < opts.d_star:
                    fa = (
                        p.z_a * (goal[0] - est[0]) / opts.d_star,
                        p.z_a * (goal[1] - est[1]) / opts.d_star,
                    )
                rx = ry = 0.0
                others = [(beacon_pos[j, 0], beacon_pos[j, 1], 0.0) for j in heard_n]
                others += [(anchors[j, 0], anchors[j, 1], 0.0) for j in heard_a]
                others += obstacles
                for ox, oy, rad in others:
                    ux, uy = est[0] - ox, est[1] - oy
                    d = max(math.sqrt(ux * ux + uy * uy) - rad, _MIN_DISTANCE)
                    if d <= p.eta_thres:
                        mag = p.z_r / (d * d) * (1.0 / d - 1.0 / p.eta_thres)
                        ux, uy = _unit(ux, uy)
                        rx += mag * ux
                        ry += mag * uy
                z = z_is
                if opts.fade_is:
                    z = z_is * min(1.0, dist / opts.d_star)
                ix = iy = 0.0
                if z > 0:
                    gx, gy = is_gradient(
                        k,
                        est,
                        heard_a,
                        heard_n,
                        anchors,
                        beacon_pos,
                        beacon_info,
                        gamma,
                        sens_range,
                        opts,
                    )
                    gx, gy = _unit(gx, gy)
                    ix, iy = -z * gx, -z * gy
                fx, fy = fa[0] + rx + ix, fa[1] + ry + iy
            ux, uy = p.mu * fx, p.mu * fy
            if opts.u_max > 0:
                n = math.sqrt(ux * ux + uy * uy)
                if n > opts.u_max:
                    ux, uy = ux * (opts.u_max / n), uy * (opts.u_max / n)
            info = [0.0, 0.0, 0.0]
            for j in heard_a:
                m = _link_info(est[0] - anchors[j, 0], est[1] - anchors[j, 1], gamma)
                info = [info[0] + m[0], info[1] + m[1], info[2] + m[2]]
            new_est.append(est)
            new_var.append(var)
            us.append((ux, uy))
            new_done.append(dk)
            new_info.append(tuple(info))
        for k in range(na):  # the step's reports become the next step's beacons
            beacon_pos[k] = (new_est[k][0] + us[k][0], new_est[k][1] + us[k][1])
            beacon_var[k] = new_var[k] + 2.0 * p.sigma_tr**2 if not new_done[k] else new_var[k]
            beacon_info[k] = new_info[k]
            done[k] = new_done[k]
        if all(done) or t >= p.max_steps:
            break
        # 4. transition (Eq. 4); robots that are done hold still
        noise = rng.normal(seed, rng.TRANSITION, t, akeys[:, None], np.arange(2)[None, :])
        for k in range(na):
            if not done[k]:
                nx = truth[k, 0] + us[k][0] + p.sigma_tr * noise[k, 0]
                ny = truth[k, 1] + us[k][1] + p.sigma_tr * noise[k, 1]
                dx, dy = nx - truth[k, 0], ny - truth[k, 1]
                path[k] += math.sqrt(dx * dx + dy * dy)
                truth[k] = (nx, ny)
        truth_log.append(truth.copy())
        t += 1
    return BaselineResult(
        seed=int(seed),
        z_is=float(z_is),
        steps=t,
        completed=all(done),
        truth=np.array(truth_log),
        crb=np.array(crb_log),
        path_length=path,
        wall_s=time.perf_counter() - t_start,
    )


def rss(d: float, p) -> float:
    return p.P0 - 10.0 * p.n_p * math.log10(d / p.d0)


def distance(P: float, p) -> float:
    return p.d0 * 10.0 ** ((p.P0 - P) / (10.0 * p.n_p))


def _unit(x: float, y: float) -> tuple[float, float]:
    n = math.sqrt(x * x + y * y)
    return (x / n, y / n) if n > 0 else (0.0, 0.0)


def localize(refs, prior, prior_var: float, S: float, opts: Options, tol: float):
    """Per-agent WLS (Eq. 3 for one agent, errata 9) with least_squares; (est, var)."""
    refs = [
        (x, y, d, v)
        for x, y, d, v in refs
        if math.isfinite(d) and d > 0 and math.isfinite(x) and math.isfinite(y) and v >= 0
    ]
    p0, ok = linear_start(refs)
    prior = np.array(prior, dtype=float)
    prior_var = max(prior_var, 1e-12)
    prior_w_full = 1.0 / (0.5 * prior_var)
    prior_w = 0.0
    if not ok:
        prior_w = math.sqrt(prior_w_full) if opts.weights == "paper" else prior_w_full
    if refs:
        ref_xy = np.array([(r[0], r[1]) for r in refs])
        d_hat = np.array([r[2] for r in refs])
        sw = np.sqrt([range_weight(r[2], r[3], S, opts.weights) for r in refs])
        sp = math.sqrt(prior_w)

        def fun(q):
            rho = np.sqrt(((q - ref_xy) ** 2).sum(axis=1))
            res = sw * (d_hat - rho)
            return np.concatenate([res, sp * (q - prior)]) if prior_w else res

        def jac(q):
            diff = q - ref_xy
            rho = np.maximum(np.sqrt((diff**2).sum(axis=1)), 1e-9)
            J = -(sw / rho)[:, None] * diff
            return np.vstack([J, sp * np.eye(2)]) if prior_w else J

        x0 = np.array(p0) if ok else prior.copy()
        pos = least_squares(fun, x0, jac=jac, method="lm", ftol=tol, xtol=tol, gtol=tol).x
    else:
        pos = prior.copy()
    # covariance trace from inverse-variance information at the solution (+ prior if used)
    j00 = j01 = j11 = 0.0
    for x, y, d, v in refs:
        ux, uy = pos[0] - x, pos[1] - y
        rho = max(math.sqrt(ux * ux + uy * uy), 1e-9)
        ux, uy = ux / rho, uy / rho
        w = range_weight(d, v, S, "inverse-variance")
        j00 += w * ux * ux
        j01 += w * ux * uy
        j11 += w * uy * uy
    extra = (0.0 if ok else prior_w_full) + 1e-9
    j00 += extra
    j11 += extra
    det = j00 * j11 - j01 * j01
    var = (j00 + j11) / det
    if not (math.isfinite(var) and math.isfinite(pos[0]) and math.isfinite(pos[1])):
        return (float(prior[0]), float(prior[1])), prior_var
    return (float(pos[0]), float(pos[1])), var


def is_gradient(k, est, heard_a, heard_n, anchors, beacon_pos, beacon_info, gamma, sens, opts):
    """Gradient of the CRB objective w.r.t. agent k's own position, from what k knows.

    k's local network: itself at its estimate with its heard anchors; each heard neighbour at
    its beaconed position with its reported anchor information; neighbour-neighbour links by
    geometry. F is built link by link, then the closed-form gradient sums one term per link.
    """
    na = beacon_pos.shape[0]
    pos = [tuple(beacon_pos[j]) for j in range(na)]
    pos[k] = est
    F = np.zeros((2 * na, 2 * na))
    for j in heard_a:
        _add_block(
            F, na, k, k, _link_info(est[0] - anchors[j, 0], est[1] - anchors[j, 1], gamma), 1.0
        )
    links = [(k, j) for j in heard_n]
    for a, j in enumerate(heard_n):
        for l in heard_n[a + 1 :]:
            if (pos[j][0] - pos[l][0]) ** 2 + (pos[j][1] - pos[l][1]) ** 2 <= sens**2:
                links.append((j, l))
    for i, j in links:
        m = _link_info(pos[i][0] - pos[j][0], pos[i][1] - pos[j][1], gamma)
        _add_block(F, na, i, i, m, 1.0)
        _add_block(F, na, j, j, m, 1.0)
        _add_block(F, na, i, j, m, -1.0)
        _add_block(F, na, j, i, m, -1.0)
    for j in heard_n:
        _add_block(F, na, j, j, beacon_info[j], 1.0)
    F += opts.prior_info * np.eye(2 * na)
    Finv = np.linalg.inv(F)
    gx = gy = 0.0
    if opts.objective == "network":
        Q = Finv @ Finv
        Bk = _block(Q, na, k, k)
        for j in heard_a:
            tx, ty = _grad_term(est[0] - anchors[j, 0], est[1] - anchors[j, 1], Bk, gamma)
            gx, gy = gx + tx, gy + ty
        for j in heard_n:
            qjj, qkj, qjk = _block(Q, na, j, j), _block(Q, na, k, j), _block(Q, na, j, k)
            B = tuple(Bk[i] + qjj[i] - qkj[i] - qjk[i] for i in range(4))
            tx, ty = _grad_term(est[0] - pos[j][0], est[1] - pos[j][1], B, gamma)
            gx, gy = gx + tx, gy + ty
    else:  # "own": d tr(own block of F^-1)
        G = np.array(_block(Finv, na, k, k)).reshape(2, 2)
        Bk = tuple((G @ G).ravel())
        for j in heard_a:
            tx, ty = _grad_term(est[0] - anchors[j, 0], est[1] - anchors[j, 1], Bk, gamma)
            gx, gy = gx + tx, gy + ty
        for j in heard_n:
            D = G - np.array(_block(Finv, na, j, k)).reshape(2, 2)
            B = tuple((D @ D.T).ravel())
            tx, ty = _grad_term(est[0] - pos[j][0], est[1] - pos[j][1], B, gamma)
            gx, gy = gx + tx, gy + ty
    return gx, gy


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario")
    ap.add_argument("--zis", type=float, default=0.4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--positions", default="true", choices=("true", "estimated"))
    a = ap.parse_args(argv)
    r = simulate_mission(load_scenario(a.scenario), Options(positions=a.positions), a.seed, a.zis)
    print(f"steps={r.steps} completed={r.completed} wall={r.wall_s:.2f}s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
