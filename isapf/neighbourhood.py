"""Bounded local networks: how far a link can be heard, how many anchors an agent can hear,
and the candidate links of a swarm found on a grid (numpy only: the agent imports it).

A link is heard iff its RSS sample is at least the sensitivity (`isapf.channel`); the keyed
normal draws are bounded (`Z_MAX`), so no link longer than `hearing_range` is ever heard.
The world's link lists and the agents' compact arrays use that bound: they hold every link
that can be heard, so they give the same results as the dense all-pairs arrays.
"""

from __future__ import annotations

import numpy as np

from isapf.params import Params

#: Above every |z| that `isapf.rng.normal` can return: Box-Muller's radius is at most
#: sqrt(-2 ln(0.5 / 2^52)) = 8.5717 (the smallest uniform it draws), and |cos| <= 1.
Z_MAX = 8.6


def hearing_range(p: Params) -> float:
    """No link longer than this (m) is ever heard: d <= sens_range 10^(sigma Z_MAX / 10 n_p)."""
    return p.sens_range * 10.0 ** (p.sigma_db * Z_MAX / (10.0 * p.n_p)) * (1.0 + 1e-9)


def anchor_slots(anchors: np.ndarray, p: Params) -> int:
    """How many anchors one agent can hear at most, wherever it is: the largest number of
    anchors in a disc of radius r = `hearing_range`.

    A disc holding a set of two or more points can be moved until two of them lie on its
    circle, so the largest count is found among the discs through two anchors at most 2r
    apart (two centres each), counted with a relative margin of 1e-9.
    """
    a = np.asarray(anchors, dtype=np.float64).reshape(-1, 2)
    nb = a.shape[0]
    if nb <= 1:
        return nb
    r = hearing_range(p)
    i, j = pairs_within(a, 2.0 * r)
    if i.size == 0:
        return 1
    mid = 0.5 * (a[i] + a[j])
    half = 0.5 * (a[j] - a[i])
    h2 = half[:, 0] ** 2 + half[:, 1] ** 2
    off = np.sqrt(np.maximum(r * r - h2, 0.0) / np.maximum(h2, 1e-300))[:, None]
    normal = np.stack([-half[:, 1], half[:, 0]], axis=-1) * off
    centres = np.concatenate([mid + normal, mid - normal])
    ci, _ = cross_within(centres, a, r * (1.0 + 1e-9))
    return min(nb, max(1, int(np.bincount(ci, minlength=centres.shape[0]).max())))


def _grid(points: np.ndarray, c: float) -> np.ndarray:
    return np.floor(points / c).astype(np.int64)


def _key(cell: np.ndarray) -> np.ndarray:
    return (cell[:, 0] << np.int64(32)) + cell[:, 1]


def cross_within(points: np.ndarray, others: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """All (i, j) with |points[i] - others[j]| <= r, on a grid of cell side r.

    Returns index arrays sorted by (i, j). Work grows with the number of pairs found.
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    Q = np.asarray(others, dtype=np.float64).reshape(-1, 2)
    if P.shape[0] == 0 or Q.shape[0] == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e
    cq = _grid(Q, r)
    kq = _key(cq)
    order = np.argsort(kq, kind="stable")
    kq_sorted = kq[order]
    cp = _grid(P, r)
    ii, jj = [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            k = _key(cp + np.array([dx, dy]))
            lo = np.searchsorted(kq_sorted, k, side="left")
            hi = np.searchsorted(kq_sorted, k, side="right")
            n = hi - lo
            tot = int(n.sum())
            if tot == 0:
                continue
            i = np.repeat(np.arange(P.shape[0]), n)
            start = np.repeat(lo - np.concatenate([[0], np.cumsum(n)[:-1]]), n)
            j = order[start + np.arange(tot)]
            ii.append(i)
            jj.append(j)
    if not ii:
        e = np.zeros(0, dtype=np.int64)
        return e, e
    i = np.concatenate(ii)
    j = np.concatenate(jj)
    d = P[i] - Q[j]
    keep = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] <= r * r
    i, j = i[keep], j[keep]
    o = np.lexsort((j, i))
    return i[o], j[o]


def pairs_within(points: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """All unordered pairs (i < j) of points at most r apart, sorted by (i, j)."""
    i, j = cross_within(points, points, r)
    keep = i < j
    return i[keep], j[keep]
