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
    """An upper bound on how many anchors one agent can hear, wherever it is.

    Anchors are counted on a grid of cells of side r/4 (r = `hearing_range`): a disc of
    radius r lies in a window of 9 x 9 cells, so the largest window sum bounds the largest
    disc count. At most the number of anchors.
    """
    a = np.asarray(anchors, dtype=np.float64).reshape(-1, 2)
    nb = a.shape[0]
    if nb <= 1:
        return nb
    c = hearing_range(p) / 4.0
    w = 9
    cell = np.floor((a - a.min(axis=0)) / c).astype(np.int64)
    gx, gy = (max(int(v) + 1, w) for v in cell.max(axis=0))
    h = np.zeros((gx, gy), dtype=np.int64)
    np.add.at(h, (cell[:, 0], cell[:, 1]), 1)
    S = np.zeros((gx + 1, gy + 1), dtype=np.int64)
    S[1:, 1:] = h.cumsum(axis=0).cumsum(axis=1)
    win = S[w:, w:] - S[:-w, w:] - S[w:, :-w] + S[:-w, :-w]
    return min(nb, int(win.max()))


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
