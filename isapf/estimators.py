"""Position estimators: batched weighted least squares (Eq. 3, errata 9 of docs/ERRATA.md).

`wls_single` is the per-agent (distributed) form each agent process runs: its own position
from ranges to references (anchors, and neighbours whose reported variance enters the
weights), by damped Newton steps (Gauss-Newton's where the Hessian is not positive definite).
`wls_joint` is the paper's joint problem over all agents (Eq. 3), by damped Gauss-Newton,
used by the in-process engine's `--estimator joint`. Both are vectorised over any leading
dimensions, so that "a hundred location estimations at every location" is one call.

Variances here are traces of 2x2 covariances (m^2, the same units as the CRB); a reference's
per-axis position variance is taken as var / 2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from isapf.detmath import inv_spd, solve_spd
from isapf.fisher import assemble

#: Relative determinant below which a linear start is treated as degenerate (collinear refs).
_DET_TOL = 1e-9


@dataclass(frozen=True)
class Estimate:
    """Result of `wls_single`: position, covariance trace, and whether the ranges alone
    determined it (otherwise the prior regularised it)."""

    pos: np.ndarray  # (..., 2)
    var: np.ndarray  # (...)
    cov: np.ndarray  # (..., 2, 2)
    determined: np.ndarray  # (...) bool


def range_weights(
    d_hat: np.ndarray, ref_var: np.ndarray, S: float, mode: str = "inverse-variance"
) -> np.ndarray:
    """Residual weights: 1 / (sigma_pos^2 + (S d_hat)^2) (errata 9), or the paper's 1 / w with
    w = sqrt(sigma_pos^2 + sigma_dist^2) (Eq. 3) when mode == "paper"."""
    v = 0.5 * ref_var + (S * d_hat) ** 2
    v = np.maximum(v, 1e-12)
    if mode == "paper":
        return 1.0 / np.sqrt(v)
    if mode == "inverse-variance":
        return 1.0 / v
    raise ValueError(f"weights={mode!r}: expected inverse-variance or paper")


def _solve2(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Solve batched 2x2 systems in closed form; returns (x, det)."""
    a, c, d = A[..., 0, 0], A[..., 0, 1], A[..., 1, 1]
    det = a * d - c * A[..., 1, 0]
    safe = np.where(det != 0.0, det, 1.0)
    x0 = (d * b[..., 0] - c * b[..., 1]) / safe
    x1 = (a * b[..., 1] - A[..., 1, 0] * b[..., 0]) / safe
    return np.stack([x0, x1], axis=-1), det


def linear_start(
    ref_pos: np.ndarray, d_hat: np.ndarray, mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Linear least-squares position from >= 3 non-collinear ranges (centred trilateration).

    Subtracting the mean of |p|^2 - 2 p_i.p + |p_i|^2 = d_i^2 over the references removes
    |p|^2 and leaves a 2x2 normal system. Returns (p0, ok).
    """
    m = mask.astype(np.float64)
    n = np.add.reduce(m, axis=-1)
    nn = np.maximum(n, 1.0)
    c = np.add.reduce(m[..., None] * ref_pos, axis=-2) / nn[..., None]
    q = ref_pos[..., 0] ** 2 + ref_pos[..., 1] ** 2 - d_hat**2
    qbar = np.add.reduce(m * q, axis=-1) / nn
    A = 2.0 * (ref_pos - c[..., None, :]) * m[..., None]
    b = (q - qbar[..., None]) * m
    AtA = np.add.reduce(A[..., :, :, None] * A[..., :, None, :], axis=-3)
    Atb = np.add.reduce(A * b[..., None], axis=-2)
    p0, det = _solve2(AtA, Atb)
    scale = AtA[..., 0, 0] + AtA[..., 1, 1]
    ok = (n >= 3) & (np.abs(det) > _DET_TOL * scale * scale) & np.all(np.isfinite(p0), axis=-1)
    return p0, ok


def _eval(
    px: np.ndarray,
    py: np.ndarray,
    rx: np.ndarray,
    ry: np.ndarray,
    d_hat: np.ndarray,
    w: np.ndarray,
    qx: np.ndarray,
    qy: np.ndarray,
    prior_w: np.ndarray,
) -> tuple[np.ndarray, ...]:
    """Cost, step matrix [hxx, hxy, hyy] and right-hand side [gx, gy] at (px, py).

    The matrix is the exact Hessian (Newton: Gauss-Newton's sum of w u u^T minus the residual
    curvature w r (I - u u^T) / rho) where that is positive definite, else Gauss-Newton's.
    Newton converges quadratically; Gauss-Newton only linearly on noisy ranges. Written
    component-wise (x and y arrays of shape (..., L)): fewer, cheaper array operations.
    """
    dx = px[..., None] - rx
    dy = py[..., None] - ry
    rho = np.sqrt(dx * dx + dy * dy)
    inv = 1.0 / np.maximum(rho, 1e-9)
    ux = dx * inv
    uy = dy * inv
    res = d_hat - rho
    wr = w * res
    ex = px - qx
    ey = py - qy
    cost = np.add.reduce(wr * res, axis=-1) + prior_w * (ex * ex + ey * ey)
    wux = w * ux
    wuy = w * uy
    nxx = np.add.reduce(wux * ux, axis=-1) + prior_w
    nxy = np.add.reduce(wux * uy, axis=-1)
    nyy = np.add.reduce(wuy * uy, axis=-1) + prior_w
    # Newton: minus the residual curvature sum_i c_i (I - u_i u_i^T), c_i = w_i r_i / rho_i
    c = wr * inv
    cux = c * ux
    cuy = c * uy
    csum = np.add.reduce(c, axis=-1)
    hxx = nxx - csum + np.add.reduce(cux * ux, axis=-1)
    hxy = nxy + np.add.reduce(cux * uy, axis=-1)
    hyy = nyy - csum + np.add.reduce(cuy * uy, axis=-1)
    pd = (hxx > 0) & (hxx * hyy - hxy * hxy > 1e-12 * (hxx + hyy) ** 2)
    hxx = np.where(pd, hxx, nxx)
    hxy = np.where(pd, hxy, nxy)
    hyy = np.where(pd, hyy, nyy)
    gx = np.add.reduce(wr * ux, axis=-1) - prior_w * ex
    gy = np.add.reduce(wr * uy, axis=-1) - prior_w * ey
    return cost, hxx, hxy, hyy, gx, gy


#: A step shorter than this (relative to 1 + |p|, in m) ends the iteration for that element.
_STEP_TOL = 1e-9
#: A step this short that raises the cost is round-off at the optimum, not a bad direction.
_ROUNDOFF_STEP = 1e-6


def _gauss_newton(
    p: np.ndarray,
    ref_pos: np.ndarray,
    d_hat: np.ndarray,
    w: np.ndarray,
    prior_pos: np.ndarray,
    prior_w: np.ndarray,
    iters: int,
) -> np.ndarray:
    """Newton (Gauss-Newton where the Hessian is not positive definite) with step halving,
    each element frozen once its step is below _STEP_TOL.

    Freezing is per element, so an element's result never depends on what else is in the
    batch (nor on when the loop stops for the others).
    """
    lead = p.shape[:-1]
    L = ref_pos.shape[-2]
    n = int(np.prod(lead))

    def rows_of(a: np.ndarray, tail: tuple[int, ...]) -> np.ndarray:
        return np.broadcast_to(a, lead + tail).reshape((n, *tail))

    args = (
        rows_of(ref_pos[..., 0], (L,)),
        rows_of(ref_pos[..., 1], (L,)),
        rows_of(d_hat, (L,)),
        rows_of(w, (L,)),
        rows_of(prior_pos[..., 0], ()),
        rows_of(prior_pos[..., 1], ()),
        rows_of(prior_w, ()),
    )
    px, py = rows_of(p[..., 0], ()).copy(), rows_of(p[..., 1], ()).copy()
    # the elements still iterating (`rows` of the batch): the others are set aside in
    # (ox, oy) once they are half the batch, so that the work follows the active ones
    ox, oy, rows = px.copy(), py.copy(), np.arange(n)
    cost, hxx, hxy, hyy, gx, gy = _eval(px, py, *args)
    active = np.ones(px.shape, dtype=bool)
    for _ in range(iters):
        det = hxx * hyy - hxy * hxy
        ok = (det > 0) & active
        sdet = np.where(ok, det, 1.0)
        sx = (hyy * gx - hxy * gy) / sdet
        sy = (hxx * gy - hxy * gx) / sdet
        good = ok & np.isfinite(sx) & np.isfinite(sy)
        sx = np.where(good, sx, 0.0)
        sy = np.where(good, sy, 0.0)
        # converged elements take their (tiny) step without a cost test: at the optimum the
        # cost cannot go down any more and round-off would send them into halving
        d2 = sx * sx + sy * sy
        small = d2 < (_STEP_TOL * _STEP_TOL) * (1.0 + px * px + py * py)
        nx, ny = px + sx, py + sy
        new = _eval(nx, ny, *args)
        worse = active & ~small & ~(new[0] <= cost)
        # a sub-micron step whose cost went up is round-off at the optimum: converged
        flat = worse & (d2 < _ROUNDOFF_STEP * _ROUNDOFF_STEP)
        small = small | flat
        worse = worse & ~flat
        step = 1.0
        while worse.any() and step > 1e-6:
            # halve the step of each element whose cost went up, until it goes down (only
            # those are evaluated: an element's result does not depend on the others)
            step *= 0.5
            wi = np.flatnonzero(worse)
            tx, ty = px[wi] + step * sx[wi], py[wi] + step * sy[wi]
            trial = _eval(tx, ty, *(a[wi] for a in args))
            nx[wi], ny[wi] = tx, ty
            for a, b in zip(new, trial):
                a[wi] = b
            worse = np.zeros_like(worse)
            worse[wi] = ~(trial[0] <= cost[wi])
        if worse.any():  # no decrease along the step: keep p and stop iterating it
            nx, ny = np.where(worse, px, nx), np.where(worse, py, ny)
            new = tuple(np.where(worse, a, b) for a, b in zip((cost, hxx, hxy, hyy, gx, gy), new))
            active = active & ~worse
        px, py = nx, ny
        cost, hxx, hxy, hyy, gx, gy = new
        active = active & ~small
        if not active.any():
            break
        if 2 * int(np.count_nonzero(active)) <= active.size and active.size >= 64:
            done = ~active
            ox[rows[done]], oy[rows[done]] = px[done], py[done]
            rows, px, py = rows[active], px[active], py[active]
            args = tuple(a[active] for a in args)
            cost, hxx, hxy, hyy, gx, gy = (a[active] for a in (cost, hxx, hxy, hyy, gx, gy))
            active = active[active]
    ox[rows], oy[rows] = px, py
    return np.stack([ox, oy], axis=-1).reshape((*lead, 2))


def wls_single(
    ref_pos: np.ndarray,
    ref_var: np.ndarray,
    d_hat: np.ndarray,
    mask: np.ndarray,
    prior_pos: np.ndarray,
    prior_var: np.ndarray,
    S: float,
    *,
    weights: str = "inverse-variance",
    iters: int = 20,
) -> Estimate:
    """Per-agent WLS by damped Newton from a linear LS start (Eq. 3 for one agent, errata 9).

    ref_pos (..., L, 2), ref_var/d_hat/mask (..., L); prior_pos (..., 2), prior_var (...).
    When the ranges do not determine the position (fewer than three non-collinear
    references), the prior (the agent's dead-reckoned track) regularises the problem; with no
    reference at all the estimate is the prior. Non-finite inputs are masked out.
    """
    mask = mask & np.isfinite(d_hat) & (d_hat > 0) & np.all(np.isfinite(ref_pos), axis=-1)
    mask = mask & np.isfinite(ref_var) & (ref_var >= 0)
    d_hat = np.where(mask, d_hat, 1.0)
    ref_pos = np.where(mask[..., None], ref_pos, 0.0)
    ref_var = np.where(mask, ref_var, 0.0)
    w = range_weights(d_hat, ref_var, S, weights) * mask
    # the covariance below always uses inverse-variance weights (the same array by default)
    w_iv = w if weights == "inverse-variance" else range_weights(d_hat, ref_var, S) * mask

    p0, ok = linear_start(ref_pos, d_hat, mask)
    prior_var = np.maximum(prior_var, 1e-12)
    prior_w_full = 1.0 / (0.5 * prior_var)
    prior_w = np.where(ok, 0.0, np.sqrt(prior_w_full) if weights == "paper" else prior_w_full)
    p = np.where(ok[..., None], p0, prior_pos)
    p = _gauss_newton(p, ref_pos, d_hat, w, prior_pos, prior_w, iters)

    # Covariance from inverse-variance information at the solution (plus the prior if used).
    diff = p[..., None, :] - ref_pos
    rho = np.maximum(np.sqrt(diff[..., 0] ** 2 + diff[..., 1] ** 2), 1e-9)
    u = diff / rho[..., None]
    wu = w_iv[..., None] * u
    J = np.add.reduce(wu[..., :, :, None] * u[..., :, None, :], axis=-3)
    prior_info = np.where(ok, 0.0, prior_w_full)
    J[..., 0, 0] += prior_info + 1e-9
    J[..., 1, 1] += prior_info + 1e-9
    cov = inv_spd(J)
    finite = np.all(np.isfinite(p), axis=-1) & np.all(np.isfinite(cov), axis=(-1, -2))
    pos = np.where(finite[..., None], p, prior_pos)
    var = np.where(finite, cov[..., 0, 0] + cov[..., 1, 1], prior_var)
    cov = np.where(finite[..., None, None], cov, 0.5 * prior_var[..., None, None] * np.eye(2))
    return Estimate(pos=pos, var=var, cov=cov, determined=ok & finite)


def wls_joint(
    anchors: np.ndarray,
    d_aa: np.ndarray,
    m_aa: np.ndarray,
    d_gg: np.ndarray,
    m_gg: np.ndarray,
    prior_pos: np.ndarray,
    prior_var: np.ndarray,
    S: float,
    *,
    weights: str = "inverse-variance",
    iters: int = 8,
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's joint WLS over all agents' positions (Eq. 3), by batched Gauss-Newton.

    anchors (..., Nb, 2); d_aa/m_aa (..., Na, Nb) ranges and links to anchors; d_gg/m_gg
    (..., Na, Na) symmetric agent-agent ranges and links. Agents whose own links number fewer
    than three get their prior as a regulariser. Returns (positions (..., Na, 2), var (..., Na)).
    """
    na = prior_pos.shape[-2]
    eye_na = np.eye(na, dtype=bool)
    m_gg = m_gg & ~eye_na & np.isfinite(d_gg) & (d_gg > 0)
    m_aa = m_aa & np.isfinite(d_aa) & (d_aa > 0)
    d_aa = np.where(m_aa, d_aa, 1.0)
    d_gg = np.where(m_gg, d_gg, 1.0)
    w_aa = range_weights(d_aa, np.zeros_like(d_aa), S, weights) * m_aa
    w_gg = range_weights(d_gg, np.zeros_like(d_gg), S, weights) * m_gg

    # Start: each agent's linear fix from its anchors, else its prior.
    anc = np.broadcast_to(anchors[..., None, :, :], (*m_aa.shape, 2))
    p0, ok = linear_start(anc, d_aa, m_aa)
    P = np.where(ok[..., None], p0, prior_pos)
    # The prior regularises an agent exactly where `wls_single` would use it: where the
    # linear start over all its references (anchors, and the other agents at their priors)
    # fails; weighted as there, 1/variance, or its square root with the paper's weights
    # (before, "fewer than 3 links" and 1/variance in both modes: issue 12's audit).
    others = np.broadcast_to(prior_pos[..., None, :, :], (*m_gg.shape, 2))
    _, ok_all = linear_start(
        np.concatenate([anc, others], axis=-2),
        np.concatenate([d_aa, d_gg], axis=-1),
        np.concatenate([m_aa, m_gg], axis=-1),
    )
    prior_full = 1.0 / (0.5 * np.maximum(prior_var, 1e-12))
    prior_w = np.where(ok_all, 0.0, np.sqrt(prior_full) if weights == "paper" else prior_full)
    idx = np.arange(na)

    def system(P: np.ndarray):
        da = P[..., :, None, :] - anchors[..., None, :, :]
        ra = np.maximum(np.sqrt(da[..., 0] ** 2 + da[..., 1] ** 2), 1e-9)
        ua = da / ra[..., None]
        resa = d_aa - ra
        dg = P[..., :, None, :] - P[..., None, :, :]
        rg = np.maximum(np.sqrt(dg[..., 0] ** 2 + dg[..., 1] ** 2), 1e-9)
        ug = dg / rg[..., None]
        resg = d_gg - rg
        dp = P - prior_pos
        cost = (
            (w_aa * resa**2).sum(axis=(-1, -2))
            + 0.5 * (w_gg * resg**2).sum(axis=(-1, -2))
            + np.add.reduce(prior_w * (dp[..., 0] ** 2 + dp[..., 1] ** 2), axis=-1)
        )
        Ma = np.add.reduce((w_aa[..., None] * ua)[..., :, None] * ua[..., None, :], axis=-3)
        Mg = (w_gg[..., None, None] * ug[..., :, None]) * ug[..., None, :]
        Nb = -Mg
        own = Ma + np.add.reduce(Mg, axis=-3) + prior_w[..., None, None] * np.eye(2)
        Nb[..., idx, idx, :, :] = own
        g = (
            np.add.reduce(w_aa[..., None] * ua * resa[..., None], axis=-2)
            + np.add.reduce(w_gg[..., None] * ug * resg[..., None], axis=-2)
            - prior_w[..., None] * dp
        )
        return cost, Nb, g

    for _ in range(iters):
        cost, Nb, g = system(P)
        N = assemble(Nb) + 1e-12 * np.eye(2 * na)
        rhs = np.concatenate([g[..., 0], g[..., 1]], axis=-1)
        try:
            delta = solve_spd(N, rhs)
        except np.linalg.LinAlgError:
            break
        delta = np.stack([delta[..., :na], delta[..., na:]], axis=-1)
        delta = np.where(np.isfinite(delta), delta, 0.0)
        # per element, the first of P + delta, P + delta/2, ... that does not raise the cost
        take = np.zeros(cost.shape, dtype=bool)
        newP = P
        step = 1.0
        while step > 1e-6 and not take.all():
            c_t, _, _ = system(P + step * delta)
            ok = ~take & (c_t <= cost)
            newP = np.where(ok[..., None, None], P + step * delta, newP)
            take = take | ok
            step *= 0.5
        P = newP

    # Variance of each agent: trace of its block of the inverse normal matrix (inverse-variance).
    # `system` reads w_aa and w_gg from this scope, so rebinding them here changes its weights.
    w_aa = range_weights(d_aa, np.zeros_like(d_aa), S) * m_aa
    w_gg = range_weights(d_gg, np.zeros_like(d_gg), S) * m_gg
    _, Nb, _ = system(P)
    Ninv = inv_spd(assemble(Nb) + 1e-9 * np.eye(2 * na))
    var = Ninv[..., idx, idx] + Ninv[..., idx + na, idx + na]
    finite = np.all(np.isfinite(P), axis=-1) & np.isfinite(var)
    P = np.where(finite[..., None], P, prior_pos)
    var = np.where(finite, var, prior_var)
    return P, var
