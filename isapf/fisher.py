"""Fisher information, CRB and its gradient for range (RSS) localization (Eq. 11-20, errata 3-5).

Parameters are ordered [x_1..x_Na, y_1..y_Na] as in the paper. Everything is batched over
leading dimensions and built from link masks, so that a per-agent process and the batched
in-process engine run the same arithmetic. Public entry points: `fim`, `crb`, `crb_gradient`.
"errata N" is section N of docs/ERRATA.md.
"""

from __future__ import annotations

import numpy as np

from isapf.detmath import inv_spd, matmul
from isapf.neighbourhood import cross_within
from isapf.params import PRIOR_INFO, Params

_TABLE_I = Params()
#: Squared link length below which links are clamped (1 mm): coincident nodes stay finite.
MIN_D2 = 1e-6


def _defaults(gamma: float | None, sens_range: float | None) -> tuple[float, float]:
    return (
        _TABLE_I.gamma if gamma is None else float(gamma),
        _TABLE_I.sens_range if sens_range is None else float(sens_range),
    )


def link_masks(
    agents: np.ndarray, anchors: np.ndarray, sens_range: float
) -> tuple[np.ndarray, np.ndarray]:
    """Links by geometry: agent-anchor (..., Na, Nb) and agent-agent (..., Na, Na), d <= range."""
    ra = agents[..., :, None, :] - anchors[..., None, :, :]
    da = np.sqrt(ra[..., 0] ** 2 + ra[..., 1] ** 2)
    rg = agents[..., :, None, :] - agents[..., None, :, :]
    dg = np.sqrt(rg[..., 0] ** 2 + rg[..., 1] ** 2)
    na = agents.shape[-2]
    gg = (dg <= sens_range) & ~np.eye(na, dtype=bool)
    return da <= sens_range, gg


def _link_terms(r: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Safe link vectors: (r, d^2, mask as float); masked links get r=(1,0) and weight 0."""
    m = mask.astype(np.float64)
    r = np.where(mask[..., None], r, np.array([1.0, 0.0]))
    d2 = r[..., 0] ** 2 + r[..., 1] ** 2
    # a node on top of another: clamp at 1 mm, so the information is huge but finite
    d2 = np.maximum(d2, MIN_D2)
    return r, d2, m


def fim_blocks(
    agents: np.ndarray,
    anchors: np.ndarray,
    aa: np.ndarray,
    gg: np.ndarray,
    gamma: float,
    extra: np.ndarray | None = None,
) -> np.ndarray:
    """FIM as 2x2 blocks (..., Na, Na, 2, 2); each link adds gamma r r^T / d^4 (errata 3).

    `extra` (..., Na, 2, 2) is information added to each agent's own block (priors, or a
    neighbour's reported anchor information).
    """
    ra, d2a, ma = _link_terms(agents[..., :, None, :] - anchors[..., None, :, :], aa)
    ca = gamma * ma / (d2a * d2a)
    Ma = (ca[..., None, None] * ra[..., :, None]) * ra[..., None, :]  # (..., Na, Nb, 2, 2)
    rg, d2g, mg = _link_terms(agents[..., :, None, :] - agents[..., None, :, :], gg)
    cg = gamma * mg / (d2g * d2g)
    Mg = (cg[..., None, None] * rg[..., :, None]) * rg[..., None, :]  # (..., Na, Na, 2, 2)
    own = np.add.reduce(Ma, axis=-3) + np.add.reduce(Mg, axis=-3)
    if extra is not None:
        own = own + extra
    Fb = -Mg
    na = agents.shape[-2]
    idx = np.arange(na)
    Fb[..., idx, idx, :, :] = own
    return Fb


def assemble(Fb: np.ndarray) -> np.ndarray:
    """Blocks (..., Na, Na, 2, 2) -> matrix (..., 2Na, 2Na) in [x..., y...] order."""
    na = Fb.shape[-3]
    F = np.moveaxis(Fb, (-4, -3, -2, -1), (-3, -1, -4, -2))
    return np.ascontiguousarray(F).reshape(*Fb.shape[:-4], 2 * na, 2 * na)


def split(F: np.ndarray) -> np.ndarray:
    """Matrix (..., 2Na, 2Na) -> blocks (..., Na, Na, 2, 2); inverse of `assemble`."""
    na = F.shape[-1] // 2
    G = F.reshape(*F.shape[:-2], 2, na, 2, na)
    return np.ascontiguousarray(np.moveaxis(G, (-4, -3, -2, -1), (-2, -4, -1, -3)))


def regularised(F: np.ndarray, prior_info: float) -> np.ndarray:
    """F + prior_info * I: finite for any geometry (errata 3), never a pseudo-inverse."""
    if prior_info == 0.0:
        return F
    return F + prior_info * np.eye(F.shape[-1])


def trace(A: np.ndarray) -> np.ndarray:
    """Trace over the last two axes (batched)."""
    return np.trace(A, axis1=-2, axis2=-1)


def _gradient_terms(
    r: np.ndarray, d2: np.ndarray, m: np.ndarray, B: np.ndarray, gamma: float
) -> np.ndarray:
    """-gamma (2 B r / d^4 - 4 (r^T B r) r / d^6): the gradient of tr(B M) w.r.t. r (errata 5)."""
    Br = np.add.reduce(B * r[..., None, :], axis=-1)
    rBr = r[..., 0] * Br[..., 0] + r[..., 1] * Br[..., 1]
    d4 = d2 * d2
    g = 2.0 * Br / d4[..., None] - (4.0 * rBr / (d4 * d2))[..., None] * r
    return -gamma * m[..., None] * g


def _gram(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """[[x.x, x.y], [y.x, y.y]] over the last axis: (..., n) rows -> (..., 2, 2)."""
    xy = np.add.reduce(X * Y, axis=-1)
    return np.stack(
        [
            np.stack([np.add.reduce(X * X, axis=-1), xy], -1),
            np.stack([xy, np.add.reduce(Y * Y, axis=-1)], -1),
        ],
        -2,
    )


def gradient_exact(
    agents: np.ndarray,
    anchors: np.ndarray,
    aa: np.ndarray,
    gg: np.ndarray,
    Finv: np.ndarray,
    gamma: float,
    objective: str = "network",
) -> np.ndarray:
    """Closed-form gradient (..., Na, 2) of tr(F^-1) (network) or tr of each own block (own)."""
    na = agents.shape[-2]
    ra, d2a, ma = _link_terms(agents[..., :, None, :] - anchors[..., None, :, :], aa)
    rg, d2g, mg = _link_terms(agents[..., :, None, :] - agents[..., None, :, :], gg)
    if objective == "network":
        # B = (e_k - e_j)^T F^-2 (e_k - e_j) blockwise, as the Gram matrix of the difference of
        # F^-1's rows (see gradient_exact_own): no cancellation, positive semi-definite
        X, Y = Finv[..., :na, :], Finv[..., na:, :]
        Ba = _gram(X, Y)[..., :, None, :, :]
        Bg = _gram(X[..., :, None, :] - X[..., None, :, :], Y[..., :, None, :] - Y[..., None, :, :])
    elif objective == "own":
        G = split(Finv)  # (..., Na, Na, 2, 2)
        idx = np.arange(na)
        Gkk = G[..., idx, idx, :, :]  # (..., Na, 2, 2)
        Ba = matmul(Gkk, Gkk)[..., :, None, :, :]
        D = Gkk[..., :, None, :, :] - np.swapaxes(G, -3, -4)  # D[m, j] = G_mm - G_jm
        Bg = matmul(D, np.swapaxes(D, -1, -2))
    else:
        raise ValueError(f"objective={objective!r}: expected network or own")
    ga = _gradient_terms(ra, d2a, ma, Ba, gamma).sum(axis=-2)
    gg_ = _gradient_terms(rg, d2g, mg, Bg, gamma).sum(axis=-2)
    return ga + gg_


def _link_grad_sum(
    rx: np.ndarray,
    ry: np.ndarray,
    m: np.ndarray,
    bxx: np.ndarray,
    bxy: np.ndarray,
    byy: np.ndarray,
    gamma: float,
) -> tuple[np.ndarray, np.ndarray]:
    """sum over links of -gamma m (2 B r / d^4 - 4 (r^T B r) r / d^6), in components (errata 5).

    rx, ry, m (..., L); B's entries broadcast against them. Masked links must have a safe r.
    """
    d2 = np.maximum(rx * rx + ry * ry, MIN_D2)
    brx = bxx * rx + bxy * ry
    bry = bxy * rx + byy * ry
    rbr = rx * brx + ry * bry
    d4 = d2 * d2
    c1 = (-2.0 * gamma) * m / d4
    c2 = (4.0 * gamma) * m * rbr / (d4 * d2)
    gx = np.add.reduce(c1 * brx + c2 * rx, axis=-1)
    gy = np.add.reduce(c1 * bry + c2 * ry, axis=-1)
    return gx, gy


def gradient_exact_own(
    agents: np.ndarray,
    anchors: np.ndarray,
    aa: np.ndarray,
    gg: np.ndarray,
    Finv: np.ndarray,
    gamma: float,
    own: np.ndarray,
    objective: str = "network",
) -> np.ndarray:
    """Row `own` of `gradient_exact` (..., 2): what one agent needs, in O(Na) blocks.

    Network objective: B for a link (k, j) is (e_k - e_j)^T F^-2 (e_k - e_j) blockwise, the
    Gram matrix of the difference of F^-1's rows, formed before squaring (no cancellation of
    F^-2 terms, which reach 1e8 when a prior dominates), positive semi-definite by design; for
    an anchor link, the Gram matrix of row k. Own objective: from row k of F^-1. Written in
    components, and the slot selected with a one-hot mask (adding zeros is exact).
    """
    na = agents.shape[-2]
    oh = (np.arange(na) == own[..., None]).astype(np.float64)  # (..., Na)
    X, Y = Finv[..., :na, :], Finv[..., na:, :]  # rows x_j, y_j of F^-1: (..., Na, 2Na)
    xk = np.add.reduce(X * oh[..., :, None], axis=-2)  # row x_k: (..., 2Na)
    yk = np.add.reduce(Y * oh[..., :, None], axis=-2)
    px = np.add.reduce(agents[..., 0] * oh, axis=-1)
    py = np.add.reduce(agents[..., 1] * oh, axis=-1)
    ma = np.add.reduce(aa * oh[..., :, None], axis=-2)  # k's anchor links (0/1): (..., Nb)
    mg = np.add.reduce(gg * oh[..., :, None], axis=-2)  # k's agent links: (..., Na)
    ax = np.where(ma > 0, px[..., None] - anchors[..., 0], 1.0)
    ay = np.where(ma > 0, py[..., None] - anchors[..., 1], 0.0)
    gx_ = np.where(mg > 0, px[..., None] - agents[..., 0], 1.0)
    gy_ = np.where(mg > 0, py[..., None] - agents[..., 1], 0.0)
    if objective == "network":
        axx = np.add.reduce(xk * xk, axis=-1)[..., None]
        axy = np.add.reduce(xk * yk, axis=-1)[..., None]
        ayy = np.add.reduce(yk * yk, axis=-1)[..., None]
        Dx = xk[..., None, :] - X
        Dy = yk[..., None, :] - Y
        gxx = np.add.reduce(Dx * Dx, axis=-1)
        gxy = np.add.reduce(Dx * Dy, axis=-1)
        gyy = np.add.reduce(Dy * Dy, axis=-1)
    elif objective == "own":
        # G_kj blocks from row k: G_kj = [[xk[j], xk[Na+j]], [yk[j], yk[Na+j]]]
        a, b, c, d = xk[..., :na], xk[..., na:], yk[..., :na], yk[..., na:]
        kxx, kxy, kyx, kyy = (np.add.reduce(v * oh, axis=-1)[..., None] for v in (a, b, c, d))
        # anchors: B = G_kk G_kk
        axx = kxx * kxx + kxy * kyx
        axy = kxx * kxy + kxy * kyy
        ayy = kyx * kxy + kyy * kyy
        # agents: D = G_kk - G_jk = G_kk - G_kj^T; B = D D^T
        d11, d12, d21, d22 = kxx - a, kxy - c, kyx - b, kyy - d
        gxx = d11 * d11 + d12 * d12
        gxy = d11 * d21 + d12 * d22
        gyy = d21 * d21 + d22 * d22
    else:
        raise ValueError(f"objective={objective!r}: expected network or own")
    g1x, g1y = _link_grad_sum(ax, ay, ma, axx, axy, ayy, gamma)
    g2x, g2y = _link_grad_sum(gx_, gy_, mg, gxx, gxy, gyy, gamma)
    out = np.empty((*px.shape, 2))
    out[..., 0] = g1x + g2x
    out[..., 1] = g1y + g2y
    return out


def _paper_derivatives(
    agents: np.ndarray,
    anchors: np.ndarray,
    aa: np.ndarray,
    gg: np.ndarray,
    gamma: float,
    printed: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's F_dx, F_dy (Eq. 16-17): row k of each is differentiated by agent k's own
    coordinate. `printed=True` keeps the typo in dxFxx/dyFyy (errata 4)."""
    ra, d2a, ma = _link_terms(agents[..., :, None, :] - anchors[..., None, :, :], aa)
    rg, d2g, mg = _link_terms(agents[..., :, None, :] - agents[..., None, :, :], gg)
    cubic = 8.0 if printed else 4.0

    def entries(r, d2, m):
        dx, dy = r[..., 0], r[..., 1]
        d6 = d2 * d2 * d2
        g = gamma * m / d6
        xx_x = g * (2.0 * dx * d2 - cubic * (dx * dx * dx))
        xy_x = g * (dy * (d2 - 4.0 * dx**2))
        yy_x = g * (-4.0 * dx * dy**2)
        yy_y = g * (2.0 * dy * d2 - cubic * (dy * dy * dy))
        xy_y = g * (dx * (d2 - 4.0 * dy**2))
        xx_y = g * (-4.0 * dy * dx**2)
        return xx_x, xy_x, yy_x, xx_y, xy_y, yy_y

    ea = entries(ra, d2a, ma)
    eg = entries(rg, d2g, mg)
    na = agents.shape[-2]
    idx = np.arange(na)
    mats = []
    for a_term, g_term in zip(ea, eg):
        M = -g_term  # k != l: minus the pair term, H_k(l) via the mask
        M[..., idx, idx] = np.add.reduce(a_term, axis=-1) + np.add.reduce(g_term, axis=-1)
        mats.append(M)
    xx_x, xy_x, yy_x, xx_y, xy_y, yy_y = mats

    def merge(xx, xy, yy):
        top = np.concatenate([xx, xy], axis=-1)
        bottom = np.concatenate([np.swapaxes(xy, -1, -2), yy], axis=-1)
        return np.concatenate([top, bottom], axis=-2)

    return merge(xx_x, xy_x, yy_x), merge(xx_y, xy_y, yy_y)


def gradient_paper(
    agents: np.ndarray,
    anchors: np.ndarray,
    aa: np.ndarray,
    gg: np.ndarray,
    Finv: np.ndarray,
    gamma: float,
    objective: str = "network",
    printed: bool = False,
) -> np.ndarray:
    """The paper's Step 1-3 construction (Eq. 16-19).

    `network`: for agent k, tr(-F^-1 R_k F_dx F^-1) with R_k keeping rows k and k+Na, the part
    of F_dx the construction attributes to agent k, traced as Eq. 11 asks. `own`: Eq. 19 as
    printed, the diagonal entries k and k+Na of -F^-1 F_dx F^-1.
    """
    Fdx, Fdy = _paper_derivatives(agents, anchors, aa, gg, gamma, printed)
    na = agents.shape[-2]
    idx = np.arange(na)
    if objective == "own":
        Cx = -matmul(matmul(Finv, Fdx), Finv)
        Cy = -matmul(matmul(Finv, Fdy), Finv)
        cx = Cx[..., idx, idx] + Cx[..., idx + na, idx + na]
        cy = Cy[..., idx, idx] + Cy[..., idx + na, idx + na]
        return np.stack([cx, cy], axis=-1)
    if objective != "network":
        raise ValueError(f"objective={objective!r}: expected network or own")
    F2 = matmul(Finv, Finv)
    # tr(F^-2 R_k D) = sum over the two rows {k, k+Na} of (D F^-2)[r, r]
    Px = np.add.reduce(Fdx * np.swapaxes(F2, -1, -2), axis=-1)  # (..., 2Na): row-wise dot
    Py = np.add.reduce(Fdy * np.swapaxes(F2, -1, -2), axis=-1)
    cx = -(Px[..., idx] + Px[..., idx + na])
    cy = -(Py[..., idx] + Py[..., idx + na])
    return np.stack([cx, cy], axis=-1)


def gradient(
    agents: np.ndarray,
    anchors: np.ndarray,
    aa: np.ndarray,
    gg: np.ndarray,
    Finv: np.ndarray,
    gamma: float,
    method: str = "exact",
    objective: str = "network",
) -> np.ndarray:
    """Dispatch on the gradient mode: exact (errata 5), paper, paper-printed."""
    if method == "exact":
        return gradient_exact(agents, anchors, aa, gg, Finv, gamma, objective)
    if method == "paper":
        return gradient_paper(agents, anchors, aa, gg, Finv, gamma, objective, printed=False)
    if method == "paper-printed":
        return gradient_paper(agents, anchors, aa, gg, Finv, gamma, objective, printed=True)
    raise ValueError(f"method={method!r}: expected exact, paper or paper-printed")


def _as_xy(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[-1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")
    return a


def fim(
    agents: np.ndarray,
    anchors: np.ndarray,
    *,
    gamma: float | None = None,
    sens_range: float | None = None,
) -> np.ndarray:
    """Fisher information (2Na, 2Na) of agent positions, ordered [x_1..x_Na, y_1..y_Na]."""
    g, rng = _defaults(gamma, sens_range)
    A, B = _as_xy(agents, "agents"), _as_xy(anchors, "anchors").reshape(-1, 2)
    aa, gg = link_masks(A, B, rng)
    return assemble(fim_blocks(A, B, aa, gg, g))


def crb(
    agents: np.ndarray,
    anchors: np.ndarray,
    *,
    gamma: float | None = None,
    sens_range: float | None = None,
    prior_info: float = PRIOR_INFO,
) -> float:
    """CRB = trace(F^-1) in m^2 (Eq. 11), with F regularised by prior_info * I (errata 3)."""
    g, rng = _defaults(gamma, sens_range)
    F = regularised(fim(agents, anchors, gamma=g, sens_range=rng), prior_info)
    return float(trace(inv_spd(F)))


def crb_gradient(
    agents: np.ndarray,
    anchors: np.ndarray,
    *,
    gamma: float | None = None,
    sens_range: float | None = None,
    method: str = "exact",
    objective: str = "network",
    prior_info: float = PRIOR_INFO,
) -> np.ndarray:
    """Gradient (Na, 2) of the CRB objective w.r.t. each agent's position.

    The information-seeking force (Eq. 20) is -z_is times its unit vector.
    """
    g, rng = _defaults(gamma, sens_range)
    A, B = _as_xy(agents, "agents"), _as_xy(anchors, "anchors").reshape(-1, 2)
    aa, gg = link_masks(A, B, rng)
    Finv = inv_spd(regularised(assemble(fim_blocks(A, B, aa, gg, g)), prior_info))
    return gradient(A, B, aa, gg, Finv, g, method, objective)


#: Above this many agents the network CRB is computed by strips (`crb_strips`), below it
#: by the dense inverse (the paper's scenarios' bits, as before).
DENSE_CRB_MAX = 64


def crb_strips(
    agents: np.ndarray,
    anchors: np.ndarray,
    gamma: float,
    sens_range: float,
    prior_info: float = PRIOR_INFO,
) -> float:
    """tr((F + prior I)^-1) (Eq. 11) from the links only, without the dense 2N x 2N inverse.

    Agents are cut into vertical strips wider than the link range, so F is block
    tridiagonal over the strips; the diagonal blocks of its inverse come from one forward
    (Schur complements) and one backward sweep. Work: links plus strips x (agents per
    strip)^3, instead of (2N)^3. Equal to the dense trace to round-off (tests).
    """
    P = np.asarray(agents, dtype=np.float64).reshape(-1, 2)
    B = np.asarray(anchors, dtype=np.float64).reshape(-1, 2)
    na = P.shape[0]
    # the same link rule as link_masks: d <= sens_range
    ia, ja = cross_within(P, B, sens_range * (1 + 1e-9))
    ra = P[ia] - B[ja]
    keep = np.sqrt(ra[:, 0] ** 2 + ra[:, 1] ** 2) <= sens_range
    ia, ra = ia[keep], ra[keep]
    ig, jg = cross_within(P, P, sens_range * (1 + 1e-9))
    rg = P[ig] - P[jg]
    keep = (np.sqrt(rg[:, 0] ** 2 + rg[:, 1] ** 2) <= sens_range) & (ig != jg)
    ig, jg, rg = ig[keep], jg[keep], rg[keep]

    def outer(r: np.ndarray) -> np.ndarray:
        d2 = np.maximum(r[:, 0] ** 2 + r[:, 1] ** 2, MIN_D2)
        c = gamma / (d2 * d2)
        return (c[:, None, None] * r[:, :, None]) * r[:, None, :]

    own = np.zeros((na, 2, 2))
    np.add.at(own, ia, outer(ra))
    Mg = outer(rg)
    np.add.at(own, ig, Mg)
    own += prior_info * np.eye(2)

    width = sens_range * (1 + 1e-6)
    strip = np.floor((P[:, 0] - P[:, 0].min()) / width).astype(np.int64)
    _, strip = np.unique(strip, return_inverse=True)  # empty strips dropped
    order = np.lexsort((np.arange(na), strip))
    ns = np.bincount(strip)
    start = np.concatenate([[0], np.cumsum(ns)])
    local = np.empty(na, dtype=np.int64)
    local[order] = np.arange(na) - start[strip[order]]
    S = len(ns)
    # every strip's D_s (2n_s x 2n_s) and C_s (2n_s x 2n_{s+1}), C-ordered, in one flat buffer
    # each: the fills are one assignment and one add.at, each entry summed in link order as
    # per-strip add.at calls sum it (the own blocks and the link blocks never overlap)
    n2 = 2 * ns
    offD = np.concatenate([[0], np.cumsum(n2 * n2)])
    offC = np.concatenate([[0], np.cumsum(n2[:-1] * n2[1:])])
    u = np.arange(2)[:, None]
    v = np.arange(2)[None, :]
    k = 2 * local[:, None, None]
    bufD = np.zeros(offD[-1])
    bufD[offD[strip, None, None] + (k + u) * n2[strip, None, None] + k + v] = own
    bufC = np.zeros(offC[-1])
    sa, sb = strip[ig], strip[jg]
    ka, kb = 2 * local[ig, None, None], 2 * local[jg, None, None]
    m = sa == sb
    s_ = sa[m, None, None]
    np.add.at(bufD, (offD[s_] + (ka[m] + u) * n2[s_] + kb[m] + v).ravel(), -Mg[m].ravel())
    m = sb == sa + 1
    s_ = sa[m, None, None]
    np.add.at(bufC, (offC[s_] + (ka[m] + u) * n2[s_ + 1] + kb[m] + v).ravel(), -Mg[m].ravel())
    D = [bufD[offD[s] : offD[s + 1]].reshape(n2[s], n2[s]) for s in range(S)]
    # C_s as arrays of their own, as before: the products see the very same operands
    C = [bufC[offC[s] : offC[s + 1]].reshape(n2[s], n2[s + 1]).copy() for s in range(S - 1)]
    # forward: Schur complements; backward: the inverse's diagonal blocks
    Sinv: list[np.ndarray] = []
    Sc = D[0]
    for s in range(S):
        if s > 0:
            Sc = D[s] - C[s - 1].T @ Sinv[s - 1] @ C[s - 1]
        Sinv.append(np.linalg.inv(Sc))
    G = Sinv[-1]
    total = float(np.trace(G))
    for s in range(S - 2, -1, -1):
        X = Sinv[s] @ C[s]
        G = Sinv[s] + X @ G @ X.T
        total += float(np.trace(G))
    return total
