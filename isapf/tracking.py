"""Temporal filtering of an agent's position (beyond the paper: REPRODUCTION.md section 7).

The paper localizes every step from that step's ranges alone (Eq. 3). Its framework (network
localization and navigation, the paper's ref. [7]) also filters over time with the state's
evolution model, and here that model is known to 1 mm: p(t+1) = p(t) + u(t) + nu, nu ~
N(0, sigma_tr^2 I) (Eq. 4). `--filter ekf` is an iterated extended Kalman filter: predict
with the agent's own command, then the maximum a posteriori position given the prediction
and the step's ranges, by Gauss-Newton. The ranges enter as log-ranges, whose noise is
exactly Gaussian with standard deviation S = sigma_dB ln 10 / (10 n_p) (Eq. 1, errata 1, 2,
9): no range bias, and the information is the paper's (gamma = 1 / S^2, errata 3). Where the
ranges disagree with the prediction beyond a chi-square gate (a kidnap, a mis-surveyed
anchor, a command that was not applied) the filter starts again from the step's WLS fix.
Pure and batched over any leading dimensions, like the brain.
"""

from __future__ import annotations

import numpy as np

from isapf import detmath


def _inv2(A: np.ndarray) -> np.ndarray:
    """Inverses of batched symmetric 2x2 matrices, in closed form."""
    a, b, d = A[..., 0, 0], A[..., 0, 1], A[..., 1, 1]
    det = a * d - b * b
    out = np.empty_like(A)
    out[..., 0, 0] = d / det
    out[..., 0, 1] = -b / det
    out[..., 1, 0] = -b / det
    out[..., 1, 1] = a / det
    return out


def predict_cov(cov: np.ndarray, moving: np.ndarray, sigma_tr: float) -> np.ndarray:
    """P(t|t-1) = P(t-1) + sigma_tr^2 I for an agent that moved (Eq. 4); a finished agent
    stands still and its covariance stays."""
    q = np.where(moving, sigma_tr * sigma_tr, 0.0)
    out = cov.copy()
    out[..., 0, 0] += q
    out[..., 1, 1] += q
    return out


#: CUSUM of the standardized update cost, (cost - n) / sqrt(2 n) per step (a chi-square with
#: n degrees of freedom for n ranges when the filter is right): drift and threshold. Their
#: false-alarm rate per step, from the CUSUM's Markov chain over chi-square(n) increments and
#: checked by Monte Carlo of the filter's own cost (isapf/filter_study.py,
#: scripts/cusum_false_alarm.py): 1.3e-8 with 3 ranges, 4.3e-8 with 2, 3.3e-7 with 1, all
#: under 1e-6 (the former limit 12 gave 5.1e-5 with 3 ranges: one false restart in ~20,000
#: steps). A bias of one range standard deviation on each of three ranges is caught in ~35
#: steps, of three in ~3, a gross kidnap in one.
CUSUM_DRIFT = 0.5
CUSUM_LIMIT = 25.0


def cusum(
    prev: np.ndarray, cost: np.ndarray, n: np.ndarray, drift: float = CUSUM_DRIFT
) -> np.ndarray:
    """One CUSUM step over the standardized cost; unchanged where there were no ranges."""
    k = np.maximum(n, 1.0)
    z = (cost - n) / np.sqrt(2.0 * k)
    return np.where(n > 0, np.maximum(0.0, prev + z - drift), prev)


def map_update(
    ref_pos: np.ndarray,
    ref_var: np.ndarray,
    d_hat: np.ndarray,
    mask: np.ndarray,
    x_pred: np.ndarray,
    P_pred: np.ndarray,
    S: float,
    *,
    iters: int = 10,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The iterated EKF update: argmin_p sum_i w_i (ln d_i - ln |p - r_i|)^2 + |p - x_pred|^2
    in the metric P_pred^-1, by damped Gauss-Newton from the prediction.

    ref_pos (..., L, 2), ref_var/d_hat/mask (..., L) as for `estimators.wls_single`; a
    reference's position variance (var/2 per axis) adds (var/2)/d^2 to its log-range
    variance S^2. Returns (x, P, cost, n): P the inverse Gauss-Newton information at x, the
    cost there (chi-square with n degrees of freedom when the prediction is right) and n
    the number of ranges used.
    """
    mask = mask & np.isfinite(d_hat) & (d_hat > 0) & np.all(np.isfinite(ref_pos), axis=-1)
    mask = mask & np.isfinite(ref_var) & (ref_var >= 0)
    d_hat = np.where(mask, d_hat, 1.0)
    ref_pos = np.where(mask[..., None], ref_pos, 0.0)
    w = mask / (S * S + 0.5 * np.where(mask, ref_var, 0.0) / (d_hat * d_hat))
    ln_d = detmath.log(d_hat)
    Lam = _inv2(P_pred)
    lxx, lxy, lyy = Lam[..., 0, 0], Lam[..., 0, 1], Lam[..., 1, 1]
    rx, ry = ref_pos[..., 0], ref_pos[..., 1]
    qx, qy = x_pred[..., 0], x_pred[..., 1]

    def system(px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, ...]:
        # component-wise, element by element: no result depends on the batch it is in
        dx = px[..., None] - rx
        dy = py[..., None] - ry
        rho2 = np.maximum(dx * dx + dy * dy, 1e-18)
        r = ln_d - 0.5 * detmath.log(rho2)
        jx = dx / rho2  # d ln rho / dp
        jy = dy / rho2
        ex = px - qx
        ey = py - qy
        wr = w * r
        cost = np.add.reduce(wr * r, axis=-1) + (
            lxx * ex * ex + 2.0 * lxy * ex * ey + lyy * ey * ey
        )
        hxx = np.add.reduce(w * jx * jx, axis=-1) + lxx
        hxy = np.add.reduce(w * jx * jy, axis=-1) + lxy
        hyy = np.add.reduce(w * jy * jy, axis=-1) + lyy
        gx = np.add.reduce(wr * jx, axis=-1) - (lxx * ex + lxy * ey)
        gy = np.add.reduce(wr * jy, axis=-1) - (lxy * ex + lyy * ey)
        return cost, hxx, hxy, hyy, gx, gy

    px, py = qx.copy(), qy.copy()
    cur = system(px, py)
    active = np.ones(px.shape, dtype=bool)
    for _ in range(iters):
        cost, hxx, hxy, hyy, gx, gy = cur
        det = hxx * hyy - hxy * hxy
        ok = active & (det > 0)
        sdet = np.where(ok, det, 1.0)
        sx = np.where(ok, (hyy * gx - hxy * gy) / sdet, 0.0)
        sy = np.where(ok, (hxx * gy - hxy * gx) / sdet, 0.0)
        good = np.isfinite(sx) & np.isfinite(sy)
        sx, sy = np.where(good, sx, 0.0), np.where(good, sy, 0.0)
        small = sx * sx + sy * sy < 1e-20
        todo = ok & good & ~small
        a = 1.0
        while todo.any() and a > 1e-4:
            # per element, the first of p + s, p + s/2, ... that does not raise the cost
            tx, ty = px + a * sx, py + a * sy
            trial = system(tx, ty)
            take = todo & (trial[0] <= cost)
            px, py = np.where(take, tx, px), np.where(take, ty, py)
            cur = tuple(np.where(take, t, c) for t, c in zip(trial, cur))
            todo = todo & ~take
            a *= 0.5
        active = ok & good & ~small & ~todo  # converged or stuck elements stop here
        if not active.any():
            break
    cost, hxx, hxy, hyy, _, _ = cur
    det = hxx * hyy - hxy * hxy
    P = np.empty((*px.shape, 2, 2))
    P[..., 0, 0] = hyy / det
    P[..., 0, 1] = -hxy / det
    P[..., 1, 0] = -hxy / det
    P[..., 1, 1] = hxx / det
    p = np.stack([px, py], axis=-1)
    n = np.add.reduce(mask, axis=-1).astype(np.float64)
    bad = ~(np.all(np.isfinite(p), axis=-1) & np.all(np.isfinite(P), axis=(-1, -2)))
    cost = np.where(bad, np.inf, cost)
    return p, P, cost, n


def confidence_radius(cov: np.ndarray, confidence: float) -> np.ndarray:
    """A radius r with P(|e| <= r) >= confidence for e ~ N(0, cov): the isotropic bound with
    the largest eigenvalue, r = sqrt(-2 lambda_max ln(1 - confidence))."""
    a, b, d = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    half = 0.5 * (a + d)
    lam = half + np.sqrt(np.maximum(0.25 * (a - d) ** 2 + b * b, 0.0))
    return np.sqrt(np.maximum(lam, 0.0) * (-2.0 * float(detmath.log(1.0 - confidence))))


def nees(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Normalized estimation error squared e^T P^-1 e: chi-square with 2 degrees of freedom
    (mean 2) for a consistent estimator."""
    return np.einsum("...i,...ij,...j->...", err, _inv2(cov), err)
