"""`fisher.crb_strips`: the vectorised fills give bit for bit the trace of the per-strip
loops they replaced (`_crb_strips_loops`, kept here as the reference), and the dense trace
to round-off."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from isapf import fisher
from isapf.neighbourhood import cross_within
from isapf.params import PRIOR_INFO, Params

GAMMA = Params().gamma


def _crb_strips_loops(
    agents: np.ndarray,
    anchors: np.ndarray,
    gamma: float,
    sens_range: float,
    prior_info: float = PRIOR_INFO,
) -> float:
    """`crb_strips` as it was: the blocks filled agent by agent and strip by strip."""
    P = np.asarray(agents, dtype=np.float64).reshape(-1, 2)
    B = np.asarray(anchors, dtype=np.float64).reshape(-1, 2)
    na = P.shape[0]
    ia, ja = cross_within(P, B, sens_range * (1 + 1e-9))
    ra = P[ia] - B[ja]
    keep = np.sqrt(ra[:, 0] ** 2 + ra[:, 1] ** 2) <= sens_range
    ia, ra = ia[keep], ra[keep]
    ig, jg = cross_within(P, P, sens_range * (1 + 1e-9))
    rg = P[ig] - P[jg]
    keep = (np.sqrt(rg[:, 0] ** 2 + rg[:, 1] ** 2) <= sens_range) & (ig != jg)
    ig, jg, rg = ig[keep], jg[keep], rg[keep]

    def outer(r: np.ndarray) -> np.ndarray:
        d2 = np.maximum(r[:, 0] ** 2 + r[:, 1] ** 2, fisher.MIN_D2)
        c = gamma / (d2 * d2)
        return (c[:, None, None] * r[:, :, None]) * r[:, None, :]

    own = np.zeros((na, 2, 2))
    np.add.at(own, ia, outer(ra))
    Mg = outer(rg)
    np.add.at(own, ig, Mg)
    own += prior_info * np.eye(2)
    width = sens_range * (1 + 1e-6)
    strip = np.floor((P[:, 0] - P[:, 0].min()) / width).astype(np.int64)
    _, strip = np.unique(strip, return_inverse=True)
    order = np.lexsort((np.arange(na), strip))
    ns = np.bincount(strip)
    start = np.concatenate([[0], np.cumsum(ns)])
    local = np.empty(na, dtype=np.int64)
    local[order] = np.arange(na) - start[strip[order]]
    S = len(ns)
    D = [np.zeros((2 * n, 2 * n)) for n in ns]
    C = [np.zeros((2 * ns[s], 2 * ns[s + 1])) for s in range(S - 1)]
    for a in range(na):
        s, k = strip[a], 2 * local[a]
        D[s][k : k + 2, k : k + 2] = own[a]
    sa, sb = strip[ig], strip[jg]
    for s in range(S):
        m = (sa == s) & (sb == s)
        if m.any():
            ka, kb = 2 * local[ig[m]], 2 * local[jg[m]]
            for u in range(2):
                for v in range(2):
                    np.add.at(D[s], (ka + u, kb + v), -Mg[m][:, u, v])
        if s + 1 < S:
            m = (sa == s) & (sb == s + 1)
            if m.any():
                ka, kb = 2 * local[ig[m]], 2 * local[jg[m]]
                for u in range(2):
                    for v in range(2):
                        np.add.at(C[s], (ka + u, kb + v), -Mg[m][:, u, v])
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


@st.composite
def clouds(draw, max_agents: int = 300):
    """Agents (and anchors) over an area several link ranges wide; on a coarse grid with
    some probability, so that points coincide, share a column or sit a range apart."""
    na = draw(st.integers(1, max_agents))
    nb = draw(st.integers(0, 20))
    sens = draw(st.floats(5.0, 40.0))
    width = sens * draw(st.floats(0.5, 12.0))
    height = sens * draw(st.floats(0.2, 4.0))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    P = rng.uniform(0.0, 1.0, (na + nb, 2)) * [width, height]
    if draw(st.booleans()):
        step = sens * draw(st.sampled_from([0.25, 0.5, 1.0]))
        P = np.round(P / step) * step
    return P[:na], P[na:], sens


@settings(max_examples=300, deadline=None)
@given(cloud=clouds())
def test_crb_strips_is_bit_identical_to_the_loops(cloud):
    P, B, sens = cloud
    want = _crb_strips_loops(P, B, GAMMA, sens)
    got = fisher.crb_strips(P, B, GAMMA, sens)
    assert np.array_equal(np.float64(got), np.float64(want), equal_nan=True)


@settings(max_examples=40, deadline=None)
@given(cloud=clouds(max_agents=80))
def test_crb_strips_is_the_dense_trace(cloud):
    P, B, sens = cloud
    if np.unique(np.vstack([P, B]), axis=0).shape[0] < P.shape[0] + B.shape[0]:
        return  # coincident nodes: the 1 mm clamp makes F too ill-conditioned to compare
    dense = fisher.crb(P, B, gamma=GAMMA, sens_range=sens)
    # round-off grows with F's condition (agents heard by nobody hold only the prior):
    # measured up to ~60 eps cond(F) on random clouds; 1e-7 where F is well conditioned
    aa, gg = fisher.link_masks(P[None], B, sens)
    F = fisher.regularised(
        fisher.assemble(fisher.fim_blocks(P[None], B, aa, gg, GAMMA)), PRIOR_INFO
    )
    rel = max(1e-7, 1e3 * np.finfo(float).eps * np.linalg.cond(F[0]))
    assert fisher.crb_strips(P, B, GAMMA, sens) == pytest.approx(dense, rel=rel)
