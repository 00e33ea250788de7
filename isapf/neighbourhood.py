"""Bounded local networks: how far a link can be heard, how many anchors an agent can hear,
and the candidate links of a swarm found on a grid (numpy only: the agent imports it).

A link is heard iff its RSS sample is at least the sensitivity (`isapf.channel`); the keyed
normal draws are bounded (`Z_MAX`), so no link longer than `hearing_range` is ever heard.
The world's link lists and the agents' compact arrays use that bound: they hold every link
that can be heard, so they give the same results as the dense all-pairs arrays.
"""

from __future__ import annotations

import numpy as np

from isapf import detmath
from isapf.params import Params

#: Above every |z| that `isapf.rng.normal` can return: Box-Muller's radius is at most
#: sqrt(-2 ln(0.5 / 2^52)) = 8.5717 (the smallest uniform it draws), and |cos| <= 1.
Z_MAX = 8.6


def hearing_range(p: Params) -> float:
    """No link longer than this (m) is ever heard: d <= sens_range 10^(sigma Z_MAX / 10 n_p)."""
    return p.sens_range * float(detmath.exp10(p.sigma_db * Z_MAX / (10.0 * p.n_p))) * (1.0 + 1e-9)


def bounded(k: int, n_agents: int) -> bool:
    """Whether K neighbours bound an agent's local network (else the paper's full network)."""
    return 0 < k < n_agents - 1


def local_anchor_slots(anchors: np.ndarray, p: Params) -> int:
    """A bounded local network's anchor width: `anchor_slots`, or 0 (all anchors, the
    dense arrays) when that is every anchor anyway."""
    nb = np.asarray(anchors).reshape(-1, 2).shape[0]
    slots = anchor_slots(anchors, p)
    return slots if slots < nb else 0


def nearest(d: np.ndarray, usable: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """A bounded agent's choice of neighbours: the k usable columns of least measured range
    d (ties: the lower column), then padding. Returns their column indices (..., k) and
    whether each is a real one (False: padding)."""
    order = np.argsort(np.where(usable, d, np.inf), axis=-1, kind="stable")[..., :k]
    return order, np.take_along_axis(usable, order, axis=-1)


def heard_first(heard: np.ndarray, n: int) -> np.ndarray:
    """A bounded agent's anchor columns: the heard ones first, in slot order, cut to n."""
    return np.argsort(~heard, axis=-1, kind="stable")[..., :n]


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


def cross_within(points: np.ndarray, others: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """All (i, j) with |points[i] - others[j]| <= r, on a grid of cell side r.

    Returns index arrays sorted by (i, j). Work grows with the number of pairs found (and
    the cells of the grid the points span).
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    Q = np.asarray(others, dtype=np.float64).reshape(-1, 2)
    e = np.zeros(0, dtype=np.int64)
    if P.shape[0] == 0 or Q.shape[0] == 0:
        return e, e
    lo = np.minimum(P.min(axis=0), Q.min(axis=0))
    cq = np.floor((Q - lo) / r).astype(np.int64)
    cp = np.floor((P - lo) / r).astype(np.int64)
    gx = int(max(cq[:, 0].max(), cp[:, 0].max())) + 3
    gy = int(max(cq[:, 1].max(), cp[:, 1].max())) + 3
    if gx * gy > 16 * (P.shape[0] + Q.shape[0]) + 4096:  # sparse points: a coarser grid
        return _cross_sorted(P, Q, r)
    # cells shifted by one so that every neighbour cell of a point is inside the table
    kq = (cq[:, 0] + 1) * gy + (cq[:, 1] + 1)
    order = np.argsort(kq, kind="stable")
    count = np.bincount(kq, minlength=gx * gy)
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    kp = (cp[:, 0] + 1) * gy + (cp[:, 1] + 1)
    offs = np.array([dx * gy + dy for dx in (-1, 0, 1) for dy in (-1, 0, 1)])
    cells = kp[:, None] + offs[None, :]  # (n, 9)
    n = count[cells].ravel()
    tot = int(n.sum())
    if tot == 0:
        return e, e
    i = np.repeat(np.repeat(np.arange(P.shape[0]), 9), n)
    first = np.repeat(start[cells].ravel(), n)
    within = np.arange(tot) - np.repeat(np.cumsum(n) - n, n)
    j = order[first + within]
    d = P[i] - Q[j]
    keep = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] <= r * r
    i, j = i[keep], j[keep]
    o = np.argsort(i * np.int64(Q.shape[0]) + j, kind="stable")
    return i[o], j[o]


def _cross_sorted(P: np.ndarray, Q: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """cross_within for points spread over many empty cells: by sorted cell keys."""
    cq = np.floor(Q / r).astype(np.int64)
    kq = (cq[:, 0] << np.int64(32)) + cq[:, 1]
    order = np.argsort(kq, kind="stable")
    kq_sorted = kq[order]
    cp = np.floor(P / r).astype(np.int64)
    ii, jj = [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            k = ((cp[:, 0] + dx) << np.int64(32)) + (cp[:, 1] + dy)
            lo = np.searchsorted(kq_sorted, k, side="left")
            n = np.searchsorted(kq_sorted, k, side="right") - lo
            tot = int(n.sum())
            if tot == 0:
                continue
            ii.append(np.repeat(np.arange(P.shape[0]), n))
            jj.append(order[np.repeat(lo - (np.cumsum(n) - n), n) + np.arange(tot)])
    if not ii:
        e = np.zeros(0, dtype=np.int64)
        return e, e
    i, j = np.concatenate(ii), np.concatenate(jj)
    d = P[i] - Q[j]
    keep = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] <= r * r
    i, j = i[keep], j[keep]
    o = np.lexsort((j, i))
    return i[o], j[o]


def row_positions(rows: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Entries sorted by row (of n) -> each one's column position within its row, and the
    rows' widths: how link lists are packed into padded (n, width) arrays."""
    counts = np.bincount(rows, minlength=n)
    start = np.cumsum(counts) - counts
    return np.arange(rows.size) - start[rows], counts


def pairs_within(points: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """All unordered pairs (i < j) of points at most r apart, sorted by (i, j)."""
    i, j = cross_within(points, points, r)
    keep = i < j
    return i[keep], j[keep]
