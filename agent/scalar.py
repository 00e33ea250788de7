"""One agent's brain step in Python floats: the same bits as `agent.brain.step`, faster.

An agent process steps a single agent, where `brain.step`'s numpy calls (some 400 per step
on arrays of 2 to 10 elements) cost far more than their arithmetic. This module performs the
same IEEE operations in the same order on Python floats, so its results are bit-for-bit those
of `brain.step` (`tests/test_scalar.py` checks it against `brain.step` on random inputs and
the swarm tests check the truth digests), and hence those of the batched in-process engine.

The order of summation is numpy's: `np.add.reduce` along a contiguous last axis is a pairwise
sum (`_psum`), along any other axis a left-to-right one (`_ssum`). Transcendental functions
(the RSS inversion's power) and the Fisher-matrix inverse stay numpy calls: numpy's SIMD
power and LAPACK's inverse are not libm's. Configurations this module does not cover (the
joint estimator, the paper's gradient construction, many references) go to `brain.step`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from agent import brain
from isapf import channel, detmath
from isapf.controller import MIN_DISTANCE
from isapf.estimators import _DET_TOL, _ROUNDOFF_STEP, _STEP_TOL
from isapf.fisher import MIN_D2

#: Above this many references (anchors + agents) numpy's vector arithmetic wins.
MAX_REFS = 24

_isfinite = math.isfinite
_sqrt = math.sqrt


def _psum(a: Sequence[float]) -> float:
    """numpy's pairwise sum of a contiguous array (`np.add.reduce(x, axis=-1)`)."""
    n = len(a)
    if n < 8:
        r = 0.0
        for x in a:
            r += x
        return r
    if n <= 128:
        r0, r1, r2, r3, r4, r5, r6, r7 = a[:8]
        i = 8
        end = n - n % 8
        while i < end:
            r0 += a[i]
            r1 += a[i + 1]
            r2 += a[i + 2]
            r3 += a[i + 3]
            r4 += a[i + 4]
            r5 += a[i + 5]
            r6 += a[i + 6]
            r7 += a[i + 7]
            i += 8
        r = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
        while i < n:
            r += a[i]
            i += 1
        return r
    m = n // 2
    m -= m % 8
    return _psum(a[:m]) + _psum(a[m:])


def _ssum(a: list[float]) -> float:
    """A left-to-right sum (`np.add.reduce` along a strided axis)."""
    r = 0.0
    for x in a:
        r += x
    return r


def _max(x: float, lo: float) -> float:
    """np.maximum(x, lo): NaN propagates."""
    return x if (x >= lo or x != x) else lo


def supports(cfg: brain.AgentConfig, obs: brain.Obs) -> bool:
    """Whether `step` computes this configuration (else it defers to `brain.step`)."""
    return (
        obs.est_override is None
        and obs.n_slot is None
        and supports_config(cfg, obs.a_rss.shape[-1])
    )


def supports_config(cfg: brain.AgentConfig, n_anchors: int) -> bool:
    """`supports` for every observation an `obs` message makes (no override, no slot map):
    what an agent process decides once, when it is configured."""
    o = cfg.options
    return (
        cfg.own.shape == (1,)
        and o.gradient == "exact"
        and o.objective in ("network", "own")
        and o.weights in ("inverse-variance", "paper")
        and o.filter == "none"
        and not o.adapt_is
        and o.goal_confidence == 0.0
        and _widths(cfg, n_anchors) <= MAX_REFS
    )


def _widths(cfg: brain.AgentConfig, n_anchors: int) -> int:
    """References the estimate runs over: anchors and agents, or the local network's."""
    if not cfg.bounded:
        return n_anchors + cfg.n_agents
    return (cfg.anchor_slots or n_anchors) + cfg.neighbours + 1


def _local(
    cfg: brain.AgentConfig,
    a_pos: list[list[float]],
    a_rss: list[float],
    a_heard: list[bool],
    n_pos: list[list[float]],
    n_var: list[float],
    n_info: list[list[float]],
    n_rss: list[float],
    n_heard: list[bool],
) -> tuple[Any, ...]:
    """brain.local_network for one agent: itself first, then its K nearest heard neighbours
    by measured range (ties: the lower slot), padding; heard anchors first (slot order)."""
    K = cfg.neighbours
    d = channel.distance(np.array(n_rss), cfg.params).tolist()
    inf = math.inf
    key = [di if (h and _isfinite(di)) else inf for di, h in zip(d, n_heard, strict=True)]
    order = sorted(range(len(key)), key=lambda j: (key[j], j))[:K]
    h = [key[j] != inf for j in order]
    pad = K - len(order)
    ln_pos = [[0.0, 0.0]] + [n_pos[j] if hj else [0.0, 0.0] for j, hj in zip(order, h)]
    ln_var = [0.0] + [n_var[j] if hj else 0.0 for j, hj in zip(order, h)]
    ln_info = [[0.0, 0.0, 0.0]] + [n_info[j] if hj else [0.0, 0.0, 0.0] for j, hj in zip(order, h)]
    ln_rss = [0.0] + [n_rss[j] if hj else 0.0 for j, hj in zip(order, h)]
    ln_heard = [False, *h]
    ln_pos += [[0.0, 0.0]] * pad
    ln_var += [0.0] * pad
    ln_info += [[0.0, 0.0, 0.0]] * pad
    ln_rss += [0.0] * pad
    ln_heard += [False] * pad
    A = cfg.anchor_slots
    if A > 0:
        idx = [b for b, hb in enumerate(a_heard) if hb][:A]
        n = A - len(idx)
        a_pos = [a_pos[b] for b in idx] + [[0.0, 0.0]] * n
        a_rss = [a_rss[b] for b in idx] + [0.0] * n
        a_heard = [True] * len(idx) + [False] * n
    return a_pos, a_rss, a_heard, ln_pos, ln_var, ln_info, ln_rss, ln_heard


def _weights(d: list[float], v: list[float], m: list[bool], S: float, paper: bool) -> list[float]:
    """estimators.range_weights(...) * mask."""
    out = []
    for di, vi, mi in zip(d, v, m, strict=True):
        sd = S * di
        x = 0.5 * vi + sd * sd
        x = _max(x, 1e-12)
        w = 1.0 / _sqrt(x) if paper else 1.0 / x
        out.append(w * (1.0 if mi else 0.0))
    return out


def _eval(
    px: float,
    py: float,
    rx: list[float],
    ry: list[float],
    d: list[float],
    w: list[float],
    qx: float,
    qy: float,
    pw: float,
) -> tuple[float, float, float, float, float, float]:
    """estimators._eval for one element."""
    if len(rx) >= 8:
        return _eval_lists(px, py, rx, ry, d, w, qx, qy, pw)
    # fewer than 8 terms: numpy's pairwise sum is a running sum from 0.0. The loop body is
    # _eval_lists' on purpose: accumulating in place, not in lists, halved the whole step
    s_cost = s_nxx = s_nxy = s_nyy = s_c = s_cxx = s_cxy = s_cyy = s_gx = s_gy = 0.0
    skip = _isfinite(px) and _isfinite(py)  # a masked reference's terms: exact zeros
    for rxi, ryi, di, wi in zip(rx, ry, d, w, strict=True):
        if skip and wi == 0.0:
            continue  # (adding a signed zero to a running sum from 0.0 changes no bit)
        dx = px - rxi
        dy = py - ryi
        rho = _sqrt(dx * dx + dy * dy)
        inv = 1.0 / _max(rho, 1e-9)
        ux = dx * inv
        uy = dy * inv
        res = di - rho
        wr = wi * res
        s_cost += wr * res
        wux = wi * ux
        wuy = wi * uy
        s_nxx += wux * ux
        s_nxy += wux * uy
        s_nyy += wuy * uy
        c = wr * inv
        cux = c * ux
        cuy = c * uy
        s_c += c
        s_cxx += cux * ux
        s_cxy += cux * uy
        s_cyy += cuy * uy
        s_gx += wr * ux
        s_gy += wr * uy
    return _eval_tail(
        px, py, qx, qy, pw, s_cost, s_nxx, s_nxy, s_nyy, s_c, s_cxx, s_cxy, s_cyy, s_gx, s_gy
    )


def _eval_lists(
    px: float,
    py: float,
    rx: list[float],
    ry: list[float],
    d: list[float],
    w: list[float],
    qx: float,
    qy: float,
    pw: float,
) -> tuple[float, float, float, float, float, float]:
    """_eval from 8 to 15 terms: numpy's pairwise sum there combines the first 8 terms
    (its 8 accumulators, `_psum`) and adds the rest one by one, so only the first 8 rows
    are kept; from 16 terms on, `_eval_rows`. The terms' arithmetic is written out here as
    in `_eval` and `_eval_rows` on purpose: a shared generator and a shared running-sum
    function cost this, the agent's hottest path, 5-10 % (measured), for no change in bits."""
    if len(rx) >= 16:
        return _eval_rows(px, py, rx, ry, d, w, qx, qy, pw)
    skip = _isfinite(px) and _isfinite(py)
    rows: list[tuple[float, ...]] = []
    refs = zip(rx, ry, d, w, strict=True)
    for rxi, ryi, di, wi in refs:  # (the loop body is `_eval`'s, inlined: it is the hot path)
        if skip and wi == 0.0:
            rows.append(_ZEROS10)
        else:
            dx = px - rxi
            dy = py - ryi
            rho = _sqrt(dx * dx + dy * dy)
            inv = 1.0 / _max(rho, 1e-9)
            ux = dx * inv
            uy = dy * inv
            res = di - rho
            wr = wi * res
            wux = wi * ux
            wuy = wi * uy
            c = wr * inv
            cux = c * ux
            cuy = c * uy
            t = (wr * res, wux * ux, wux * uy, wuy * uy, c, cux * ux, cux * uy, cuy * uy, wr * ux, wr * uy)  # fmt: skip  # noqa: E501
            rows.append(t)
        if len(rows) == 8:
            break
    s_cost, s_nxx, s_nxy, s_nyy, s_c, s_cxx, s_cxy, s_cyy, s_gx, s_gy = [
        ((a + b) + (c + e)) + ((f + g) + (h + k)) for a, b, c, e, f, g, h, k in zip(*rows)
    ]
    for rxi, ryi, di, wi in refs:
        if skip and wi == 0.0:  # a masked reference: the +0.0 of its row (`_eval_rows`)
            s_cost += 0.0
            s_nxx += 0.0
            s_nxy += 0.0
            s_nyy += 0.0
            s_c += 0.0
            s_cxx += 0.0
            s_cxy += 0.0
            s_cyy += 0.0
            s_gx += 0.0
            s_gy += 0.0
            continue
        dx = px - rxi
        dy = py - ryi
        rho = _sqrt(dx * dx + dy * dy)
        inv = 1.0 / _max(rho, 1e-9)
        ux = dx * inv
        uy = dy * inv
        res = di - rho
        wr = wi * res
        s_cost += wr * res
        wux = wi * ux
        wuy = wi * uy
        s_nxx += wux * ux
        s_nxy += wux * uy
        s_nyy += wuy * uy
        c = wr * inv
        cux = c * ux
        cuy = c * uy
        s_c += c
        s_cxx += cux * ux
        s_cxy += cux * uy
        s_cyy += cuy * uy
        s_gx += wr * ux
        s_gy += wr * uy
    return _eval_tail(
        px, py, qx, qy, pw, s_cost, s_nxx, s_nxy, s_nyy, s_c, s_cxx, s_cxy, s_cyy, s_gx, s_gy
    )


def _eval_rows(
    px: float,
    py: float,
    rx: list[float],
    ry: list[float],
    d: list[float],
    w: list[float],
    qx: float,
    qy: float,
    pw: float,
) -> tuple[float, float, float, float, float, float]:
    """_eval's terms kept in lists, for numpy's 8-way pairwise sums."""
    rows: list[tuple[float, ...]] = []
    skip = _isfinite(px) and _isfinite(py)
    for rxi, ryi, di, wi in zip(rx, ry, d, w, strict=True):
        if skip and wi == 0.0:
            # a masked reference (padding, unheard): every term is a signed zero, and a +0.0
            # in its place changes no nonzero pairwise sum (numpy's grouping is kept)
            rows.append(_ZEROS10)
            continue
        dx = px - rxi
        dy = py - ryi
        rho = _sqrt(dx * dx + dy * dy)
        inv = 1.0 / _max(rho, 1e-9)
        ux = dx * inv
        uy = dy * inv
        res = di - rho
        wr = wi * res
        wux = wi * ux
        wuy = wi * uy
        c = wr * inv
        cux = c * ux
        cuy = c * uy
        rows.append(
            (
                wr * res,
                wux * ux,
                wux * uy,
                wuy * uy,
                c,
                cux * ux,
                cux * uy,
                cuy * uy,
                wr * ux,
                wr * uy,
            )
        )
    # one sequence per term (cost, N, C, gradient), each summed as numpy does
    return _eval_tail(px, py, qx, qy, pw, *(_psum(t) for t in zip(*rows, strict=True)))


_ZEROS10 = (0.0,) * 10


def _eval_tail(
    px: float,
    py: float,
    qx: float,
    qy: float,
    pw: float,
    s_cost: float,
    s_nxx: float,
    s_nxy: float,
    s_nyy: float,
    s_c: float,
    s_cxx: float,
    s_cxy: float,
    s_cyy: float,
    s_gx: float,
    s_gy: float,
) -> tuple[float, float, float, float, float, float]:
    """The prior's terms and the Newton/Gauss-Newton choice, from the link sums."""
    ex = px - qx
    ey = py - qy
    cost = s_cost + pw * (ex * ex + ey * ey)
    nxx = s_nxx + pw
    nxy = s_nxy
    nyy = s_nyy + pw
    hxx = nxx - s_c + s_cxx
    hxy = nxy + s_cxy
    hyy = nyy - s_c + s_cyy
    s = hxx + hyy
    if not ((hxx > 0) and (hxx * hyy - hxy * hxy > 1e-12 * (s * s))):
        hxx, hxy, hyy = nxx, nxy, nyy
    gx = s_gx - pw * ex
    gy = s_gy - pw * ey
    return cost, hxx, hxy, hyy, gx, gy


def _newton(
    px: float,
    py: float,
    rx: list[float],
    ry: list[float],
    d: list[float],
    w: list[float],
    qx: float,
    qy: float,
    pw: float,
    iters: int,
) -> tuple[float, float]:
    """estimators._gauss_newton for one element."""
    args = (rx, ry, d, w, qx, qy, pw)
    cur = _eval(px, py, *args)
    for _ in range(iters):
        cost, hxx, hxy, hyy, gx, gy = cur
        det = hxx * hyy - hxy * hxy
        ok = det > 0
        sdet = det if ok else 1.0
        sx = (hyy * gx - hxy * gy) / sdet
        sy = (hxx * gy - hxy * gx) / sdet
        if not (ok and _isfinite(sx) and _isfinite(sy)):
            sx = sy = 0.0
        d2 = sx * sx + sy * sy
        small = d2 < (_STEP_TOL * _STEP_TOL) * (1.0 + px * px + py * py)
        nx, ny = px + sx, py + sy
        new = _eval(nx, ny, *args)
        worse = not small and not (new[0] <= cost)
        if worse and d2 < _ROUNDOFF_STEP * _ROUNDOFF_STEP:
            small, worse = True, False
        step = 1.0
        while worse and step > 1e-6:
            step *= 0.5
            tx, ty = px + step * sx, py + step * sy
            new = _eval(tx, ty, *args)
            nx, ny = tx, ty
            worse = not (new[0] <= cost)
        if worse:  # no decrease along the step: keep p and stop
            return px, py
        px, py = nx, ny
        cur = new
        if small:
            break
    return px, py


def _wls(
    rx: list[float],
    ry: list[float],
    rv: list[float],
    rss: list[float],
    heard: list[bool],
    prior: tuple[float, float],
    prior_var: float,
    cfg: brain.AgentConfig,
) -> tuple[float, float, float, bool]:
    """estimators.wls_single for one element: (x, y, var, determined)."""
    p, o = cfg.params, cfg.options
    d_raw = channel.distance(np.array(rss), p).tolist()
    mask = [
        bool(h and _isfinite(di) and di > 0 and _isfinite(x) and _isfinite(y))
        and _isfinite(v)
        and v >= 0
        for h, di, x, y, v in zip(heard, d_raw, rx, ry, rv, strict=True)
    ]
    d = [di if m else 1.0 for di, m in zip(d_raw, mask, strict=True)]
    rx = [x if m else 0.0 for x, m in zip(rx, mask, strict=True)]
    ry = [y if m else 0.0 for y, m in zip(ry, mask, strict=True)]
    rv = [v if m else 0.0 for v, m in zip(rv, mask, strict=True)]
    S = p.range_sd_factor
    paper = o.weights == "paper"
    w = _weights(d, rv, mask, S, paper)
    w_iv = _weights(d, rv, mask, S, False) if paper else w

    # linear start (estimators.linear_start)
    m = [1.0 if mi else 0.0 for mi in mask]
    n = _psum(m)
    nn = _max(n, 1.0)
    cx = _ssum([mi * x for mi, x in zip(m, rx, strict=True)]) / nn
    cy = _ssum([mi * y for mi, y in zip(m, ry, strict=True)]) / nn
    q = [x * x + y * y - di * di for x, y, di in zip(rx, ry, d, strict=True)]
    qbar = _psum([mi * qi for mi, qi in zip(m, q, strict=True)]) / nn
    ax = [2.0 * (x - cx) * mi for x, mi in zip(rx, m, strict=True)]
    ay = [2.0 * (y - cy) * mi for y, mi in zip(ry, m, strict=True)]
    b = [(qi - qbar) * mi for qi, mi in zip(q, m, strict=True)]
    a00 = _ssum([x * x for x in ax])
    a01 = _ssum([x * y for x, y in zip(ax, ay, strict=True)])
    a10 = _ssum([y * x for x, y in zip(ax, ay, strict=True)])
    a11 = _ssum([y * y for y in ay])
    b0 = _ssum([x * bi for x, bi in zip(ax, b, strict=True)])
    b1 = _ssum([y * bi for y, bi in zip(ay, b, strict=True)])
    det = a00 * a11 - a01 * a10
    safe = det if det != 0.0 else 1.0
    x0 = (a11 * b0 - a01 * b1) / safe
    x1 = (a00 * b1 - a10 * b0) / safe
    scale = a00 + a11
    ok = n >= 3 and abs(det) > _DET_TOL * scale * scale and _isfinite(x0) and _isfinite(x1)

    prior_var = _max(prior_var, 1e-12)
    prior_w_full = 1.0 / (0.5 * prior_var)
    prior_w = 0.0 if ok else (_sqrt(prior_w_full) if paper else prior_w_full)
    px, py = (x0, x1) if ok else prior
    px, py = _newton(px, py, rx, ry, d, w, prior[0], prior[1], prior_w, o.gn_iters)

    # covariance from inverse-variance information at the solution
    j00, j01, j10, j11 = [], [], [], []
    skip = _isfinite(px) and _isfinite(py)
    for x, y, wi in zip(rx, ry, w_iv, strict=True):
        if skip and wi == 0.0:
            continue  # a masked reference adds signed zeros to these left-to-right sums
        dx = px - x
        dy = py - y
        rho = _max(_sqrt(dx * dx + dy * dy), 1e-9)
        ux = dx / rho
        uy = dy / rho
        wux = wi * ux
        wuy = wi * uy
        j00.append(wux * ux)
        j01.append(wux * uy)
        j10.append(wuy * ux)
        j11.append(wuy * uy)
    extra = (0.0 if ok else prior_w_full) + 1e-9
    ja, jb, jc, jd = _ssum(j00) + extra, _ssum(j01), _ssum(j10), _ssum(j11) + extra
    jdet = ja * jd - jb * jc
    c00, c01, c10, c11 = jd / jdet, -jb / jdet, -jc / jdet, ja / jdet
    finite = all(_isfinite(v) for v in (px, py, c00, c01, c10, c11))
    if not finite:
        return prior[0], prior[1], prior_var, False
    return px, py, c00 + c11, ok


def _sq(x: float) -> float:
    return x * x


def _unit(x: float, y: float) -> tuple[float, float]:
    """controller.unit for one vector."""
    n = _sqrt(x * x + y * y)
    if n > 0.0:
        return x / n, y / n
    return 0.0, 0.0


def _repulsive(
    ex: float,
    ey: float,
    ox: list[float],
    oy: list[float],
    mask: list[bool],
    z_r: float,
    eta: float,
    radii: list[float] | None = None,
) -> tuple[float, float]:
    """controller.repulsive for one agent."""
    fx, fy = [], []
    for i, (x, y, m) in enumerate(zip(ox, oy, mask, strict=True)):
        dx = ex - x
        dy = ey - y
        dc = _sqrt(dx * dx + dy * dy)
        dd = _max(dc - (radii[i] if radii is not None else 0.0), MIN_DISTANCE)
        mag = z_r / (dd * dd) * (1.0 / dd - 1.0 / eta) if (m and dd <= eta) else 0.0
        ux, uy = _unit(dx, dy)
        fx.append(mag * ux)
        fy.append(mag * uy)
    return _ssum(fx), _ssum(fy)


def _link_grad_sum(
    rx: list[float],
    ry: list[float],
    m: list[float],
    bxx: list[float],
    bxy: list[float],
    byy: list[float],
    gamma: float,
) -> tuple[float, float]:
    """fisher._link_grad_sum for one agent's links (errata 5)."""
    tx, ty = [], []
    c1g, c2g = -2.0 * gamma, 4.0 * gamma
    for x, y, mi, a, b, c in zip(rx, ry, m, bxx, bxy, byy, strict=True):
        d2 = _max(x * x + y * y, MIN_D2)
        brx = a * x + b * y
        bry = b * x + c * y
        rbr = x * brx + y * bry
        d4 = d2 * d2
        c1 = c1g * mi / d4
        c2 = c2g * mi * rbr / (d4 * d2)
        tx.append(c1 * brx + c2 * x)
        ty.append(c1 * bry + c2 * y)
    return _psum(tx), _psum(ty)


def _is_gradient(
    cfg: brain.AgentConfig,
    k: int,
    ex: float,
    ey: float,
    a_pos: list[list[float]],
    a_heard: list[bool],
    n_pos: list[list[float]],
    n_heard: list[bool],
    n_info: list[list[float]],
) -> tuple[float, float]:
    """brain.is_gradient with the exact gradient (fisher.gradient_exact_own), one agent."""
    p, o = cfg.params, cfg.options
    gamma = p.gamma
    na = cfg.n_agents
    pos = [[ex, ey] if j == k else n_pos[j] for j in range(na)]
    r2 = p.sens_range * p.sens_range
    # links: own anchors; own <-> heard neighbours; heard neighbours among themselves
    gg = [[False] * na for _ in range(na)]
    for i in range(na):
        for j in range(na):
            if i == j:
                continue
            if (i == k and n_heard[j]) or (n_heard[i] and j == k):
                gg[i][j] = True
            elif n_heard[i] and n_heard[j]:
                dx = pos[i][0] - pos[j][0]
                dy = pos[i][1] - pos[j][1]
                gg[i][j] = dx * dx + dy * dy <= r2
    # Fisher blocks (fisher.fim_blocks): own[i] = sum over anchors + sum over agents + extra.
    # With a prior, F + prior * I adds +0.0 off the diagonal (turning -0.0 into +0.0): done
    # here entry by entry, so the matrix is built once
    prior = o.prior_info
    zero = prior * 0.0 if prior != 0.0 else -0.0
    off_zero = -0.0 + zero
    F = [[0.0] * (2 * na) for _ in range(2 * na)]
    for i in range(na):
        sxx: list[float] = []
        sxy: list[float] = []
        syx: list[float] = []
        syy: list[float] = []
        for b, (bx, by) in enumerate(a_pos):
            h = i == k and a_heard[b]
            if not h:
                continue  # c = 0: exact +0.0 terms of left-to-right sums, left out
            rx, ry = (pos[i][0] - bx, pos[i][1] - by) if h else (1.0, 0.0)
            d2 = _max(rx * rx + ry * ry, MIN_D2)
            c = gamma * (1.0 if h else 0.0) / (d2 * d2)
            sxx.append(c * rx * rx)
            sxy.append(c * rx * ry)
            syx.append(c * ry * rx)
            syy.append(c * ry * ry)
        gxx: list[float] = []
        gxy: list[float] = []
        gyx: list[float] = []
        gyy: list[float] = []
        for j in range(na):
            h = gg[i][j]
            if not h:
                # no link: c = 0 and every block entry is +0.0 (left out of the
                # left-to-right sums below); the off-diagonal is -0.0, or +0.0 once the
                # prior's +0.0 is added (`zero` below)
                if j != i:
                    F[i][j] = F[i][na + j] = F[na + i][j] = F[na + i][na + j] = off_zero
                continue
            rx, ry = (pos[i][0] - pos[j][0], pos[i][1] - pos[j][1]) if h else (1.0, 0.0)
            d2 = _max(rx * rx + ry * ry, MIN_D2)
            c = gamma * (1.0 if h else 0.0) / (d2 * d2)
            mxx, mxy, myx, myy = c * rx * rx, c * rx * ry, c * ry * rx, c * ry * ry
            gxx.append(mxx)
            gxy.append(mxy)
            gyx.append(myx)
            gyy.append(myy)
            if j != i:
                F[i][j] = -mxx + zero
                F[i][na + j] = -mxy + zero
                F[na + i][j] = -myx + zero
                F[na + i][na + j] = -myy + zero
        inf = n_info[i]
        F[i][i] = _ssum(sxx) + _ssum(gxx) + inf[0]
        F[i][na + i] = _ssum(sxy) + _ssum(gxy) + inf[1] + zero
        F[na + i][i] = _ssum(syx) + _ssum(gyx) + inf[1] + zero
        F[na + i][na + i] = _ssum(syy) + _ssum(gyy) + inf[2]
    if prior != 0.0:
        for r in range(2 * na):
            F[r][r] += prior
    Finv_a = detmath.inv_spd(np.array(F))
    Finv = Finv_a.tolist()
    X, Y = Finv[:na], Finv[na:]
    oh = [1.0 if j == k else 0.0 for j in range(na)]
    finite = bool(np.isfinite(Finv_a).all())
    if finite:
        # the one-hot sums below, left to right from 0.0 over finite entries: row k + 0.0
        xk = [v + 0.0 for v in X[k]]
        yk = [v + 0.0 for v in Y[k]]
    else:
        xk = [_ssum([X[j][c] * oh[j] for j in range(na)]) for c in range(2 * na)]
        yk = [_ssum([Y[j][c] * oh[j] for j in range(na)]) for c in range(2 * na)]
    px = _psum([pos[j][0] * oh[j] for j in range(na)])
    py = _psum([pos[j][1] * oh[j] for j in range(na)])
    ma = [1.0 if a_heard[b] else 0.0 for b in range(len(a_pos))]
    mg = [1.0 if gg[k][j] else 0.0 for j in range(na)]
    ax = [px - a[0] if m > 0 else 1.0 for a, m in zip(a_pos, ma, strict=True)]
    ay = [py - a[1] if m > 0 else 0.0 for a, m in zip(a_pos, ma, strict=True)]
    gx_ = [px - q[0] if m > 0 else 1.0 for q, m in zip(pos, mg, strict=True)]
    gy_ = [py - q[1] if m > 0 else 0.0 for q, m in zip(pos, mg, strict=True)]
    nb = len(a_pos)
    if o.objective == "network":
        # numpy's own pairwise sums along contiguous rows, as `brain` computes them
        xka, yka = np.array(xk), np.array(yk)
        dX, dY = xka - Finv_a[:na], yka - Finv_a[na:]
        axx = [float(np.add.reduce(xka * xka))] * nb
        axy = [float(np.add.reduce(xka * yka))] * nb
        ayy = [float(np.add.reduce(yka * yka))] * nb
        bxx = np.add.reduce(dX * dX, axis=-1).tolist()
        bxy = np.add.reduce(dX * dY, axis=-1).tolist()
        byy = np.add.reduce(dY * dY, axis=-1).tolist()
    else:  # own
        xa, xb, ya, yb = xk[:na], xk[na:], yk[:na], yk[na:]
        kxx, kxy, kyx, kyy = (_psum([v[j] * oh[j] for j in range(na)]) for v in (xa, xb, ya, yb))
        axx = [kxx * kxx + kxy * kyx] * nb
        axy = [kxx * kxy + kxy * kyy] * nb
        ayy = [kyx * kxy + kyy * kyy] * nb
        bxx, bxy, byy = [], [], []
        for j in range(na):
            d11, d12, d21, d22 = kxx - xa[j], kxy - ya[j], kyx - xb[j], kyy - yb[j]
            bxx.append(d11 * d11 + d12 * d12)
            bxy.append(d11 * d21 + d12 * d22)
            byy.append(d21 * d21 + d22 * d22)
    g1x, g1y = _link_grad_sum(ax, ay, ma, axx, axy, ayy, gamma)
    g2x, g2y = _link_grad_sum(gx_, gy_, mg, bxx, bxy, byy, gamma)
    return g1x + g2x, g1y + g2y


def _arr(*v: float) -> np.ndarray:
    return np.array([v], dtype=np.float64)


@dataclass(slots=True)
class Lists:
    """One observation as the scalar step reads it: every anchor slot (unheard: zeros); the
    neighbours of a bounded agent only heard ones, in slot order, itself left out; of an
    unbounded agent every slot (itself and the unheard: positions and information zero)."""

    step: Any
    a_pos: list[list[float]]
    a_rss: list[float]
    a_heard: list[bool]
    n_pos: list[list[float]]
    n_var: list[float]
    n_info: list[list[float]]
    n_rss: list[float]
    n_heard: list[bool]
    true_pos: list[float] | None


@dataclass(slots=True)
class Mem:
    """What the step carries to the next one (the parts of `brain.AgentState` it reads)."""

    beacon_x: float
    beacon_y: float
    beacon_var: float
    wp: int
    done: bool
    done_step: int

    @classmethod
    def of(cls, state: brain.AgentState) -> Mem:
        bx, by = state.beacon_pos[0].tolist()
        return cls(
            bx,
            by,
            float(state.beacon_var[0]),
            int(state.wp[0]),
            bool(state.done[0]),
            int(state.done_step[0]),
        )


@dataclass(slots=True)
class Out:
    """A step's results in Python numbers (`brain.Report` and the new state, unbatched)."""

    step: Any
    ex: float
    ey: float
    var: float
    ux: float
    uy: float
    wp: int
    done: bool
    done_step: int
    f_a: tuple[float, float]
    f_r: tuple[float, float]
    f_is: tuple[float, float]
    beacon_var: float
    info: tuple[float, float, float]
    determined: bool
    n_refs: int

    def mem(self) -> Mem:
        """What the next step reads: the beacon is the estimate plus the command."""
        bx, by = self.ex + self.ux, self.ey + self.uy
        return Mem(bx, by, self.beacon_var, self.wp, self.done, self.done_step)


def lists_of_obs(cfg: brain.AgentConfig, obs: brain.Obs) -> Lists:
    """A `brain.Obs` (leading shape (1,)) as the step's lists."""
    k = int(cfg.own[0])
    if cfg.bounded:
        nh = obs.n_heard[0].copy()
        nh[k] = False
        idx = np.flatnonzero(nh)
        n_heard = [True] * idx.size
        n_pos = obs.n_pos[0][idx].tolist()
        n_info = obs.n_info[0][idx].tolist()
        n_var = obs.n_var[0][idx].tolist()
        n_rss = obs.n_rss[0][idx].tolist()
    else:
        n_heard = [bool(h) and j != k for j, h in enumerate(obs.n_heard[0].tolist())]
        n_pos = [
            xy if h else [0.0, 0.0] for xy, h in zip(obs.n_pos[0].tolist(), n_heard, strict=True)
        ]
        n_info = [
            v if h else [0.0, 0.0, 0.0]
            for v, h in zip(obs.n_info[0].tolist(), n_heard, strict=True)
        ]
        n_var = obs.n_var[0].tolist()
        n_rss = obs.n_rss[0].tolist()
    tp = None if obs.true_pos is None else obs.true_pos[0].tolist()
    return Lists(
        obs.step,
        obs.a_pos[0].tolist(),
        obs.a_rss[0].tolist(),
        obs.a_heard[0].tolist(),
        n_pos,
        n_var,
        n_info,
        n_rss,
        n_heard,
        tp,
    )


def step(
    cfg: brain.AgentConfig, state: brain.AgentState, obs: brain.Obs
) -> tuple[brain.AgentState, brain.Report]:
    """`brain.step` for one agent (leading shape (1,)), in Python floats where that is exact."""
    if not supports(cfg, obs):
        return brain.step(cfg, state, obs)
    out = advance(cfg, Mem.of(state), lists_of_obs(cfg, obs))
    return state_of(out), report_of(out)


def state_of(out: Out) -> brain.AgentState:
    """The new `brain.AgentState` (leading shape (1,)) of a step's results."""
    return brain.AgentState(
        est=_arr(out.ex, out.ey),
        var=_arr(out.var)[0],
        wp=np.array([out.wp], dtype=np.int64),
        done=np.array([out.done]),
        beacon_pos=_arr(out.ex + out.ux, out.ey + out.uy),
        beacon_var=_arr(out.beacon_var)[0],
        done_step=np.array([out.done_step], dtype=np.int64),
    )


def report_of(out: Out) -> brain.Report:
    """The `brain.Report` (leading shape (1,)) of a step's results."""
    return brain.Report(
        step=out.step,
        est=_arr(out.ex, out.ey),
        var=_arr(out.var)[0],
        u=_arr(out.ux, out.uy),
        wp=np.array([out.wp], dtype=np.int64),
        done=np.array([out.done]),
        f_a=_arr(*out.f_a),
        f_r=_arr(*out.f_r),
        f_is=_arr(*out.f_is),
        beacon_pos=_arr(out.ex + out.ux, out.ey + out.uy),
        beacon_var=_arr(out.beacon_var)[0],
        info=_arr(*out.info),
        determined=np.array([out.determined]),
        n_refs=np.array([out.n_refs], dtype=np.int64),
    )


@dataclass(frozen=True, slots=True)
class _Consts:
    """A config's numbers the step reads, in Python numbers: made once per config (its numpy
    reads and, bounded, a dataclass `replace` every step cost more than their arithmetic)."""

    own: int
    local_cfg: brain.AgentConfig  # the bounded agent's local network (itself slot 0), or cfg
    waypoints: list[list[float]]
    n_wp: int
    z_is: float
    obstacles: list[list[float]]
    radii: list[float]


def _consts(cfg: brain.AgentConfig) -> _Consts:
    hit = _CONSTS.get(id(cfg))
    if hit is not None and hit[0] is cfg:
        return hit[1]
    lcfg = (
        replace(cfg, own=np.zeros_like(cfg.own), n_agents=cfg.neighbours + 1, neighbours=0)
        if cfg.bounded
        else cfg
    )
    c = _Consts(
        int(cfg.own[0]),
        lcfg,
        cfg.waypoints[0].tolist(),
        int(cfg.n_wp[0]),
        float(cfg.z_is[0]),
        cfg.obstacles.tolist(),
        cfg.radii.tolist(),
    )
    if len(_CONSTS) >= 8:
        _CONSTS.clear()
    _CONSTS[id(cfg)] = (cfg, c)  # (cfg kept: its id is not reused while it is here)
    return c


_CONSTS: dict[int, tuple[brain.AgentConfig, _Consts]] = {}


def advance(cfg: brain.AgentConfig, mem: Mem, obs: Lists) -> Out:
    """One step of a configuration `supports` covers, on the step's lists."""
    p, o = cfg.params, cfg.options
    cc = _consts(cfg)
    k = cc.own
    a_pos, a_heard, a_rss = obs.a_pos, obs.a_heard, obs.a_rss
    # repulsion: every heard neighbour and anchor. Its sums run left to right, so leaving out
    # the unheard slots (each adds an exact zero) gives the same bits at O(links), not O(N)
    a_all = [xy for xy, h in zip(a_pos, a_heard, strict=True) if h]
    a_all_heard = [True] * len(a_all)
    n_pos, n_var, n_info, n_rss, n_heard = obs.n_pos, obs.n_var, obs.n_info, obs.n_rss, obs.n_heard
    r_pos = [xy for xy, h in zip(n_pos, n_heard, strict=True) if h]
    r_heard = [True] * len(r_pos)
    lcfg, lk = cfg, k
    if cfg.bounded:
        # the local network takes only heard neighbours (`_local`): only they are listed,
        # in slot order, so its tie-break by slot is unchanged
        a_pos, a_rss, a_heard, n_pos, n_var, n_info, n_rss, n_heard = _local(
            cfg, a_pos, a_rss, a_heard, n_pos, n_var, n_info, n_rss, n_heard
        )
        lcfg = cc.local_cfg
        lk = 0

    n_refs = sum(a_heard) + sum(n_heard)
    if o.positions == "true":
        if obs.true_pos is None:
            raise ValueError("positions=true needs the true position in the observation")
        ex, ey = obs.true_pos
        var, determined = 0.0, True
    else:
        refs = a_pos + n_pos
        ex, ey, var, determined = _wls(
            [r[0] for r in refs],
            [r[1] for r in refs],
            [0.0] * len(a_pos) + n_var,
            a_rss + n_rss,
            a_heard + n_heard,
            (mem.beacon_x, mem.beacon_y),
            mem.beacon_var,
            cfg,
        )

    # waypoints
    wps = cc.waypoints
    n_wp = cc.n_wp
    wp = mem.wp
    was_done = mem.done
    gx, gy = wps[min(wp, len(wps) - 1)]
    dist = _sqrt(_sq(gx - ex) + _sq(gy - ey))
    reached = not was_done and dist <= p.goal_thres
    wp += reached
    done = was_done or wp >= n_wp
    done_step = int(obs.step) if done and not was_done else mem.done_step
    if reached:
        gx, gy = wps[min(wp, len(wps) - 1)]
        dist = _sqrt(_sq(gx - ex) + _sq(gy - ey))

    # forces and command
    dx, dy = gx - ex, gy - ey
    ux, uy = _unit(dx, dy)
    fax, fay = p.z_a * ux, p.z_a * uy
    if o.attraction == "combined" and dist < o.d_star:
        fax, fay = p.z_a * dx / o.d_star, p.z_a * dy / o.d_star
    z_r, eta = p.z_r, p.eta_thres
    r1 = _repulsive(ex, ey, [q[0] for q in r_pos], [q[1] for q in r_pos], r_heard, z_r, eta)
    r2 = _repulsive(ex, ey, [q[0] for q in a_all], [q[1] for q in a_all], a_all_heard, z_r, eta)
    frx, fry = r1[0] + r2[0], r1[1] + r2[1]
    if cc.obstacles:
        ob = cc.obstacles
        r3 = _repulsive(
            ex,
            ey,
            [q[0] for q in ob],
            [q[1] for q in ob],
            [True] * len(ob),
            z_r,
            eta,
            cc.radii,
        )
        frx, fry = frx + r3[0], fry + r3[1]
    z_is = cc.z_is
    if o.fade_is:
        z_is = z_is * min(1.0, dist / o.d_star)
    fix = fiy = 0.0
    if z_is > 0:
        vx, vy = _unit(*_is_gradient(lcfg, lk, ex, ey, a_pos, a_heard, n_pos, n_heard, n_info))
        fix, fiy = -z_is * vx, -z_is * vy
    if done:
        fax = fay = frx = fry = fix = fiy = 0.0
    ux_, uy_ = p.mu * (fax + frx + fix), p.mu * (fay + fry + fiy)
    if o.u_max > 0.0:
        n = _sqrt(ux_ * ux_ + uy_ * uy_)
        scale = o.u_max / (n if n > 0 else 1.0) if n > o.u_max else 1.0
        ux_, uy_ = ux_ * scale, uy_ * scale
    beacon_var = var + 2.0 * (p.sigma_tr * p.sigma_tr) if not done else var

    # own anchor information at the estimate (brain.anchor_information)
    gamma = p.gamma
    ixx, ixy, iyy = [], [], []
    for (x, y), h in zip(a_pos, a_heard, strict=True):
        if not h:  # c = gamma * 0 / 1 = +0.0: each term is +0.0
            ixx.append(0.0)
            ixy.append(0.0)
            iyy.append(0.0)
            continue
        rx, ry = (ex - x, ey - y) if h else (1.0, 0.0)
        d2 = rx * rx + ry * ry
        c = gamma * (1.0 if h else 0.0) / (d2 * d2)
        ixx.append(c * rx * rx)
        ixy.append(c * rx * ry)
        iyy.append(c * ry * ry)

    return Out(
        obs.step,
        ex,
        ey,
        var,
        ux_,
        uy_,
        wp,
        done,
        done_step,
        (fax, fay),
        (frx, fry),
        (fix, fiy),
        beacon_var,
        (_psum(ixx), _psum(ixy), _psum(iyy)),
        determined,
        n_refs,
    )
