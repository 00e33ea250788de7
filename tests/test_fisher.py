"""Fisher information, CRB and its gradient (Eq. 11-20; errata 2-5).

Finite-difference references use the 5-point central stencil
f'(x) ~ (-f(x+2h) + 8 f(x+h) - 8 f(x-h) + f(x-2h)) / (12 h) with h = 1e-4 m: truncation
error ~ (h / d)^4 at the >= 1 m separations used here. The CRB reference is computed
independently of the code under test, from the errata-3 link rule, in extended precision
(x86 long double, eps ~ 1e-19), so that its round-off (~ eps cond(F) f / h) stays far below
the 1e-6 tolerance even at ill-conditioned geometries (cond(F) up to ~1e6).
No link length is within 10 h of the sensing range, so no step crosses the boundary.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from isapf import fisher
from isapf.params import PRIOR_INFO, Params

GAMMA = Params().gamma
H = 1e-4
MARGIN = 10 * H  # no link length within this of sens_range
MIN_SEP = 1.0  # m between any two points


# -- helpers --------------------------------------------------------------------------------


def fd5(f, x0: np.ndarray, h: float = H) -> np.ndarray:
    """5-point central differences of scalar f at x0 (any shape), per coordinate."""
    out = np.zeros(x0.shape)
    for idx in np.ndindex(x0.shape):

        def at(s, idx=idx):
            x = x0.copy()
            x[idx] += s * h
            return f(x)

        out[idx] = (-at(2) + 8 * at(1) - 8 * at(-1) + at(-2)) / (12 * h)
    return out


def all_link_lengths(agents: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    da = np.linalg.norm(agents[:, None] - anchors[None], axis=-1).ravel()
    iu = np.triu_indices(len(agents), 1)
    dg = np.linalg.norm(agents[:, None] - agents[None], axis=-1)[iu]
    return np.concatenate([da, dg])


def separated(agents: np.ndarray, anchors: np.ndarray) -> bool:
    pts = np.concatenate([agents, anchors])
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    return bool(d[np.triu_indices(len(pts), 1)].min(initial=np.inf) >= MIN_SEP)


LD = np.longdouble


def _inverse_ld(F):
    """Gauss-Jordan inverse with partial pivoting, in the dtype of F (long double)."""
    n = F.shape[0]
    M = np.concatenate([F.copy(), np.eye(n, dtype=F.dtype)], axis=1)
    for c in range(n):
        piv = c + int(np.argmax(np.abs(M[c:, c])))
        M[[c, piv]] = M[[piv, c]]
        M[c] = M[c] / M[c, c]
        for r in range(n):
            if r != c:
                M[r] = M[r] - M[r, c] * M[c]
    return M[:, n:]


def ref_objective(agents, anchors, sens, prior, k=None):
    """tr((F + prior I)^-1) (k None) or tr of agent k's own block, F built from the errata-3
    rule in long double (links decided on the float64 distances)."""
    A = np.asarray(agents, dtype=LD)
    B = np.asarray(anchors, dtype=LD).reshape(-1, 2)
    na = len(A)
    F = np.zeros((2 * na, 2 * na), dtype=LD)
    g = LD(GAMMA)

    def add(i, j, r):
        d2 = r[0] * r[0] + r[1] * r[1]
        if math.sqrt(float(d2)) > sens:
            return
        M = g * np.outer(r, r) / (d2 * d2)
        ii, jj = [i, i + na], [j, j + na] if j is not None else None
        F[np.ix_(ii, ii)] += M
        if jj is not None:
            F[np.ix_(jj, jj)] += M
            F[np.ix_(ii, jj)] -= M
            F[np.ix_(jj, ii)] -= M

    for i in range(na):
        for b in B:
            add(i, None, A[i] - b)
        for j in range(i + 1, na):
            add(i, j, A[i] - A[j])
    Fi = _inverse_ld(F + LD(prior) * np.eye(2 * na, dtype=LD))
    if k is None:
        return Fi.trace()
    return Fi[k, k] + Fi[k + na, k + na]


def rel_err(got: np.ndarray, want: np.ndarray, floor: float = 1e-300) -> float:
    """Norm-wise relative error; `floor` is the scale below which a gradient counts as zero."""
    scale = max(float(np.linalg.norm(want)), floor)
    return float(np.linalg.norm(got - want)) / scale


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    c = (a * b).sum(-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def random_geometry(gen, na, nb, sens_lo=12.0, sens_hi=35.0, size=40.0):
    """Points in a size x size square, >= MIN_SEP apart, no link near the range boundary."""
    while True:
        A = gen.uniform(0, size, (na, 2))
        B = gen.uniform(0, size, (nb, 2))
        sens = gen.uniform(sens_lo, sens_hi)
        if separated(A, B) and np.abs(all_link_lengths(A, B) - sens).min() > MARGIN:
            return A, B, sens


def _points(n):
    c = st.floats(0.0, 40.0, allow_nan=False, allow_infinity=False)
    return st.lists(st.tuples(c, c), min_size=n, max_size=n).map(np.array)


@st.composite
def geometries(draw, na_range=(1, 4), nb_range=(3, 6), sens=(10.0, 35.0)):
    na = draw(st.integers(*na_range))
    nb = draw(st.integers(*nb_range))
    A = draw(_points(na)).reshape(-1, 2)
    B = draw(_points(nb)).reshape(-1, 2)
    s = draw(st.floats(*sens))
    from hypothesis import assume

    assume(separated(A, B))
    assume(np.abs(all_link_lengths(A, B) - s).min(initial=np.inf) > MARGIN)
    return A, B, s


def check_exact_gradient(A, B, sens, objective):
    """crb_gradient(exact) against FD of the objective; returns (relative error, prior used).

    A prior-dominated geometry (an agent with < 3 non-collinear references) has CRB ~ 1e4 and
    an ill-conditioned F: the FD of trace(F^-1) is then round-off limited, so those cases are
    checked with a larger (still exact, the same in both) regulariser.
    """
    prior = PRIOR_INFO
    if fisher.crb(A, B, gamma=GAMMA, sens_range=sens) > 1e3:
        prior = 0.1
    # a gradient below 1e-3 of the objective's own scale counts as zero (all links cut): FD
    # round-off there is ~eps f / h
    floor = 1e-3 * fisher.crb(A, B, gamma=GAMMA, sens_range=sens, prior_info=prior)
    g = fisher.crb_gradient(
        A, B, gamma=GAMMA, sens_range=sens, objective=objective, prior_info=prior
    )
    assert g.shape == A.shape
    A_ld = A.astype(LD)
    if objective == "network":
        fd = fd5(lambda X: ref_objective(X, B, sens, prior), A_ld)
    else:
        fd = np.zeros_like(A)
        for k in range(len(A)):

            def f(X, k=k):
                return ref_objective(X, B, sens, prior, k)

            fd[k] = fd5(f, A_ld)[k]
    return rel_err(g, fd, floor), prior


# -- Table I / errata 2 ------------------------------------------------------------------


def test_gamma_table_I_uses_natural_log():
    p = Params()
    assert p.gamma == pytest.approx(399.1, abs=0.05)
    assert p.gamma == pytest.approx(((10 * 2.3) / (0.5 * math.log(10))) ** 2, rel=1e-15)
    # the printed "log10" read literally (log10(10) = 1) would give 2116
    assert abs(p.gamma - ((10 * 2.3) / 0.5) ** 2) > 1000
    # range std about 5 % of the distance (errata 2 and 9)
    assert p.range_sd_factor == pytest.approx(0.050, abs=5e-4)
    assert p.range_sd_factor == pytest.approx(1 / math.sqrt(p.gamma), rel=1e-12)


def test_defaults_from_table_I():
    gen = np.random.default_rng(0)
    A = gen.uniform(0, 50, (3, 2))
    B = gen.uniform(0, 50, (5, 2))
    np.testing.assert_array_equal(
        fisher.fim(A, B), fisher.fim(A, B, gamma=Params().gamma, sens_range=30.0)
    )
    assert fisher.crb(A, B) == fisher.crb(A, B, gamma=Params().gamma, sens_range=30.0)
    np.testing.assert_array_equal(
        fisher.crb_gradient(A, B),
        fisher.crb_gradient(A, B, gamma=Params().gamma, sens_range=30.0, method="exact"),
    )
    # the default range is 30 m, inclusive: links at 29.99 and 30 count, 30.01 does not
    for d, counted in ((29.99, True), (30.0, True), (30.01, False)):
        F = fisher.fim(np.array([[0.0, 0.0]]), np.array([[d, 0.0]]))
        assert (F[0, 0] > 0) == counted, d
        if counted:
            assert F[0, 0] == pytest.approx(Params().gamma / d**2, rel=1e-14)


# -- FIM structure (errata 3) -------------------------------------------------------------


def test_fim_single_link_value_and_ordering():
    # one agent-anchor link along x: information gamma / d^2 in x only
    F = fisher.fim(np.array([[3.0, 4.0]]), np.array([[13.0, 4.0]]), gamma=2.0, sens_range=100.0)
    np.testing.assert_allclose(F, [[2.0 / 100, 0.0], [0.0, 0.0]], atol=1e-18)
    # two agents: agent 1 ranges to an anchor along x, agent 2 along y; no agent-agent link.
    # Order [x_1, x_2, y_1, y_2]: F = diag(g/d1^2, 0, 0, g/d2^2)
    A = np.array([[0.0, 0.0], [100.0, 0.0]])
    B = np.array([[5.0, 0.0], [100.0, 2.0]])
    F = fisher.fim(A, B, gamma=1.0, sens_range=10.0)
    assert F.shape == (4, 4)
    np.testing.assert_allclose(F, np.diag([1 / 25, 0.0, 0.0, 1 / 4]), atol=1e-18)


def test_agent_agent_link_is_plus_minus_M():
    # two agents, no anchors: F = [[M, -M], [-M, M]] in blocks, M = gamma r r^T / d^4
    A = np.array([[1.0, 2.0], [4.0, 6.0]])
    r = A[0] - A[1]
    M = 3.0 * np.outer(r, r) / np.dot(r, r) ** 2
    F = fisher.fim(A, np.zeros((0, 2)), gamma=3.0, sens_range=10.0)
    # x_1, x_2, y_1, y_2
    want = np.array(
        [
            [M[0, 0], -M[0, 0], M[0, 1], -M[0, 1]],
            [-M[0, 0], M[0, 0], -M[0, 1], M[0, 1]],
            [M[1, 0], -M[1, 0], M[1, 1], -M[1, 1]],
            [-M[1, 0], M[1, 0], -M[1, 1], M[1, 1]],
        ]
    )
    np.testing.assert_allclose(F, want, rtol=1e-14, atol=1e-18)
    # and nothing when the two are out of range
    np.testing.assert_array_equal(fisher.fim(A, np.zeros((0, 2)), gamma=3.0, sens_range=4.9), 0)


def test_fim_is_the_sum_of_link_terms():
    """Rebuild F from the errata-3 rule, link by link, at a geometry with some links cut."""
    gen = np.random.default_rng(11)
    A, B, sens = random_geometry(gen, 4, 6, 15.0, 25.0)
    na = len(A)
    want = np.zeros((2 * na, 2 * na))

    def idx(k):
        return [k, k + na]

    cut = 0
    for k in range(na):
        for b in B:
            r = A[k] - b
            if np.linalg.norm(r) <= sens:
                want[np.ix_(idx(k), idx(k))] += GAMMA * np.outer(r, r) / np.dot(r, r) ** 2
            else:
                cut += 1
        for j in range(k + 1, na):
            r = A[k] - A[j]
            if np.linalg.norm(r) > sens:
                cut += 1
                continue
            M = GAMMA * np.outer(r, r) / np.dot(r, r) ** 2
            want[np.ix_(idx(k), idx(k))] += M
            want[np.ix_(idx(j), idx(j))] += M
            want[np.ix_(idx(k), idx(j))] -= M
            want[np.ix_(idx(j), idx(k))] -= M
    assert cut > 0  # the cut-link path is exercised
    F = fisher.fim(A, B, gamma=GAMMA, sens_range=sens)
    np.testing.assert_allclose(F, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())


@settings(max_examples=60, deadline=None)
@given(geo=geometries(na_range=(1, 5), nb_range=(0, 6)))
def test_fim_symmetric_psd(geo):
    A, B, sens = geo
    F = fisher.fim(A, B, gamma=GAMMA, sens_range=sens)
    na = len(A)
    assert F.shape == (2 * na, 2 * na)
    np.testing.assert_allclose(F, F.T, rtol=0, atol=1e-12 * max(1.0, np.abs(F).max()))
    ev = np.linalg.eigvalsh(0.5 * (F + F.T))
    assert ev.min() >= -1e-9 * max(1.0, ev.max())
    # anchor links only in the own blocks: with every agent-agent link cut the coupling
    # blocks are exactly zero
    Fa = fisher.fim(A + np.arange(na)[:, None] * 1000.0, B, gamma=GAMMA, sens_range=sens)
    Fb = fisher.split(Fa)
    for k in range(na):
        for j in range(na):
            if k != j:
                assert np.all(Fb[k, j] == 0.0)


def test_agent_agent_information_conserves_translation():
    # with agent-agent links only, moving every agent by the same vector is unobservable:
    # F (1 (x) e) = 0 for e in {x, y}
    gen = np.random.default_rng(3)
    A = gen.uniform(0, 20, (4, 2))
    F = fisher.fim(A, np.zeros((0, 2)), gamma=GAMMA, sens_range=100.0)
    ones = np.ones(4)
    for v in (np.concatenate([ones, 0 * ones]), np.concatenate([0 * ones, ones])):
        np.testing.assert_allclose(F @ v, 0.0, atol=1e-12 * np.abs(F).max())


def test_assemble_split_round_trip_and_batching():
    gen = np.random.default_rng(5)
    A = gen.uniform(0, 40, (7, 3, 2))
    B = gen.uniform(0, 40, (7, 4, 2))
    aa, gg = fisher.link_masks(A, B, 25.0)
    Fb = fisher.fim_blocks(A, B, aa, gg, GAMMA)
    F = fisher.assemble(Fb)
    assert F.shape == (7, 6, 6)
    np.testing.assert_array_equal(fisher.split(F), Fb)
    for i in range(7):
        np.testing.assert_allclose(
            F[i], fisher.fim(A[i], B[i], gamma=GAMMA, sens_range=25.0), rtol=1e-13, atol=1e-15
        )
    # inv_spd closed form (2x2) and general case agree with numpy
    M = F + PRIOR_INFO * np.eye(6)
    np.testing.assert_allclose(fisher.inv_spd(M), np.linalg.inv(M), rtol=1e-9)
    own = Fb[:, 0, 0] + np.eye(2)
    np.testing.assert_allclose(fisher.inv_spd(own), np.linalg.inv(own), rtol=1e-12)


def test_crb_value_equilateral():
    # agent at the centre of an equilateral triangle of anchors at distance d:
    # F = (3/2) gamma / d^2 I, CRB = 4 d^2 / (3 gamma)
    d = 10.0
    ang = np.radians([90.0, 210.0, 330.0])
    B = d * np.stack([np.cos(ang), np.sin(ang)], -1)
    A = np.zeros((1, 2))
    assert fisher.crb(A, B, prior_info=0.0) == pytest.approx(4 * d**2 / (3 * GAMMA), rel=1e-12)
    # the default regulariser changes a well-posed CRB by ~1e-5 relative only
    assert fisher.crb(A, B) == pytest.approx(4 * d**2 / (3 * GAMMA), rel=1e-4)
    assert fisher.crb(A, B) < fisher.crb(A, B, prior_info=0.0)
    # and the gradient vanishes at the centre by symmetry
    np.testing.assert_allclose(fisher.crb_gradient(A, B), 0.0, atol=1e-12)


def test_crb_is_trace_of_inverse():
    gen = np.random.default_rng(8)
    A, B, sens = random_geometry(gen, 3, 5, 30.0, 40.0)
    F = fisher.fim(A, B, gamma=GAMMA, sens_range=sens)
    want = np.trace(np.linalg.inv(F + PRIOR_INFO * np.eye(6)))
    assert fisher.crb(A, B, gamma=GAMMA, sens_range=sens) == pytest.approx(want, rel=1e-10)
    want0 = np.trace(np.linalg.inv(F))
    got0 = fisher.crb(A, B, gamma=GAMMA, sens_range=sens, prior_info=0.0)
    assert got0 == pytest.approx(want0, rel=1e-10)


# (agents, anchors, singular?): fewer than three non-collinear references. Two ranges fix a
# point locally unless the agent is collinear with the anchors; collinear anchors likewise.
SINGULAR = {
    "no anchor": ([[5.0, 5.0]], [], True),
    "one anchor": ([[5.0, 5.0]], [[0.0, 0.0]], True),
    "two anchors, agent collinear": ([[5.0, 0.0]], [[0.0, 0.0], [10.0, 0.0]], True),
    "two anchors, agent beyond them": ([[15.0, 0.0]], [[0.0, 0.0], [10.0, 0.0]], True),
    "two anchors, agent off the line": ([[5.0, 5.0]], [[0.0, 0.0], [10.0, 0.0]], False),
    "collinear anchors, agent on the line": (
        [[5.0, 0.0]],
        [[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]],
        True,
    ),
    "collinear anchors, agent off the line": (
        [[5.0, 5.0]],
        [[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]],
        False,
    ),
    "two agents linked, one anchor": ([[5.0, 5.0], [8.0, 9.0]], [[0.0, 0.0]], True),
    "two agents, one out of range": (
        [[5.0, 5.0], [90.0, 0.0]],
        [[0.0, 0.0], [10.0, 0.0], [5.0, 12.0]],
        True,
    ),
    "two agents on one line": (
        [[5.0, 0.0], [12.0, 0.0]],
        [[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]],
        True,
    ),
}


@pytest.mark.parametrize("name", list(SINGULAR))
def test_singular_geometries_finite(name):
    """Finite CRB and gradients via the regulariser, no exception, no warning (errata 3)."""
    agents, anchors, singular = SINGULAR[name]
    A = np.array(agents, dtype=float)
    B = np.array(anchors, dtype=float).reshape(-1, 2)
    F = fisher.fim(A, B)
    assert (np.linalg.matrix_rank(F, tol=1e-9 * max(1.0, np.abs(F).max())) < F.shape[0]) == (
        singular
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        c = fisher.crb(A, B)
        assert np.isfinite(c) and c > 0
        if singular:
            # regularised, not pseudo-inverted: an unobservable direction v costs
            # v^T (F + eps I)^-1 v = 1 / eps
            assert c >= 1.0 / PRIOR_INFO * (1 - 1e-9)
        else:
            assert c < 10.0
        for method in fisher_methods():
            for obj in ("network", "own"):
                g = fisher.crb_gradient(A, B, method=method, objective=obj)
                assert g.shape == A.shape and np.all(np.isfinite(g)), (method, obj)
        # a larger prior makes the bound smaller, never infinite
        assert fisher.crb(A, B, prior_info=1.0) < c


def fisher_methods():
    return ("exact", "paper", "paper-printed")


def test_bad_inputs_raise_value_error():
    A = np.zeros((1, 2))
    B = np.ones((3, 2))
    with pytest.raises(ValueError, match="agents"):
        fisher.fim(np.zeros((3,)), B)
    with pytest.raises(ValueError, match="anchors"):
        fisher.crb(A, np.array([[np.nan, 0.0]]))
    with pytest.raises(ValueError, match="method"):
        fisher.crb_gradient(A + 5, B * [[1, 2], [3, 4], [5, 6]], method="nope")
    with pytest.raises(ValueError, match="objective"):
        fisher.crb_gradient(A + 5, B * [[1, 2], [3, 4], [5, 6]], objective="nope")


# -- Step 1 (Eq. 16) against finite differences of the FIM (errata 4) -------------------


def _paper_blocks(A, B, sens, printed):
    aa, gg = fisher.link_masks(A, B, sens)
    Fdx, Fdy = fisher._paper_derivatives(A, B, aa, gg, GAMMA, printed)
    na = len(A)
    out = {}
    for axis, D in (("x", Fdx), ("y", Fdy)):
        assert D.shape == (2 * na, 2 * na)
        out[f"d{axis}Fxx"] = D[:na, :na]
        out[f"d{axis}Fxy"] = D[:na, na:]
        out[f"d{axis}Fyy"] = D[na:, na:]
        # Eq. 17: the lower-left block is the transpose of dFxy
        np.testing.assert_array_equal(D[na:, :na], D[:na, na:].T)
    return out


def _fd_rowwise(A, B, sens):
    """FD of the FIM entries, row-wise: [d_a F_bc]_{k,l} = dF_bc[k,l] / d a_k (agent k's own)."""
    na = len(A)
    sl = {"x": slice(0, na), "y": slice(na, 2 * na)}
    out = {}
    for ai, axis in enumerate("xy"):
        for name in ("xx", "xy", "yy"):
            out[f"d{axis}F{name}"] = np.zeros((na, na))
        for k in range(na):

            def F(s, k=k, ai=ai):
                X = A.copy()
                X[k, ai] += s * H
                return fisher.fim(X, B, gamma=GAMMA, sens_range=sens)

            D = (-F(2) + 8 * F(1) - 8 * F(-1) + F(-2)) / (12 * H)
            for name in ("xx", "xy", "yy"):
                blk = D[sl[name[0]], sl[name[1]]]
                out[f"d{axis}F{name}"][k] = blk[k]
    return out


def _block_err(got, want, allblocks):
    """Max-abs error relative to the block, or to 1e-3 of the largest block (a block that is
    exactly zero, e.g. dxFyy when every link is along x, has FD round-off only)."""
    floor = 1e-3 * max(np.abs(w).max() for w in allblocks.values())
    return float(np.abs(got - want).max() / max(np.abs(want).max(), floor))


STEP1_SEEDS = [0, 1, 2, 3, 4, 5]


@pytest.mark.parametrize("seed", STEP1_SEEDS)
def test_step1_corrected_entries_match_fd(seed):
    gen = np.random.default_rng(100 + seed)
    A, B, sens = random_geometry(gen, 1 + seed % 4, 3 + seed % 4, 15.0, 35.0)
    got = _paper_blocks(A, B, sens, printed=False)
    want = _fd_rowwise(A, B, sens)
    for name in want:
        assert _block_err(got[name], want[name], want) < 1e-7, name


@settings(max_examples=40, deadline=None)
@given(geo=geometries(na_range=(2, 4), nb_range=(3, 6), sens=(15.0, 35.0)))
def test_step1_corrected_entries_match_fd_hypothesis(geo):
    A, B, sens = geo
    got = _paper_blocks(A, B, sens, printed=False)
    want = _fd_rowwise(A, B, sens)
    if all(np.abs(w).max() == 0.0 for w in want.values()):
        for name in want:  # every link cut: the paper's matrices are zero too
            assert np.all(got[name] == 0.0), name
        return
    for name in want:
        assert _block_err(got[name], want[name], want) < 1e-7, name


@pytest.mark.parametrize("seed", STEP1_SEEDS)
def test_step1_printed_typo_does_not_match(seed):
    """Errata 4: the printed dxFxx (and its y counterpart dyFyy) is wrong; the rest is right."""
    gen = np.random.default_rng(100 + seed)
    A, B, sens = random_geometry(gen, 1 + seed % 4, 3 + seed % 4, 15.0, 35.0)
    got = _paper_blocks(A, B, sens, printed=True)
    want = _fd_rowwise(A, B, sens)
    for name in want:
        err = _block_err(got[name], want[name], want)
        if name in ("dxFxx", "dyFyy"):
            assert err > 0.1, name
        else:
            assert err < 1e-7, name


def test_step1_printed_entry_single_link():
    # one agent, one anchor link r = (dx, dy): the printed dxFxx is
    # gamma 2 (dx d^2 - 4 dx^3) / d^6, the derivative is gamma (2 dx d^2 - 4 dx^3) / d^6
    A = np.array([[3.0, 1.0]])
    B = np.array([[0.0, 0.0]])
    dx, dy, d2 = 3.0, 1.0, 10.0
    aa, gg = fisher.link_masks(A, B, 100.0)
    Fdx, _ = fisher._paper_derivatives(A, B, aa, gg, 1.0, printed=True)
    assert Fdx[0, 0] == pytest.approx(2 * (dx * d2 - 4 * dx**3) / d2**3, rel=1e-14)
    Fdx, _ = fisher._paper_derivatives(A, B, aa, gg, 1.0, printed=False)
    assert Fdx[0, 0] == pytest.approx((2 * dx * d2 - 4 * dx**3) / d2**3, rel=1e-14)
    assert Fdx[0, 1] == pytest.approx(dy * (d2 - 4 * dx**2) / d2**3, rel=1e-14)
    assert Fdx[1, 1] == pytest.approx(-4 * dx * dy**2 / d2**3, rel=1e-14)


# -- the exact CRB gradient (errata 5) against FD of the CRB ------------------------------


@settings(max_examples=80, deadline=None)
@given(geo=geometries(), objective=st.sampled_from(["network", "own"]))
def test_exact_gradient_matches_fd_hypothesis(geo, objective):
    A, B, sens = geo
    err, prior = check_exact_gradient(A, B, sens, objective)
    assert err < 1e-6, (err, prior)


@pytest.mark.parametrize("objective", ["network", "own"])
@pytest.mark.parametrize("seed", range(8))
def test_exact_gradient_matches_fd_fixed(seed, objective):
    gen = np.random.default_rng(seed)
    na, nb = 1 + seed % 4, 3 + (seed * 7) % 4
    A, B, sens = random_geometry(gen, na, nb, 15.0, 30.0)
    err, _ = check_exact_gradient(A, B, sens, objective)
    assert err < 1e-6


@pytest.mark.parametrize("objective", ["network", "own"])
def test_exact_gradient_with_cut_links_and_agent_links(objective):
    # a fixed geometry that has both agent-agent links and cut links of both kinds
    A = np.array([[5.0, 5.0], [15.0, 8.0], [30.0, 30.0], [22.0, 14.0]])
    B = np.array([[0.0, 0.0], [20.0, 0.0], [0.0, 20.0], [38.0, 38.0], [40.0, 10.0]])
    sens = 18.0
    aa, gg = fisher.link_masks(A, B, sens)
    assert (~aa).any() and gg.any() and (~gg[~np.eye(4, dtype=bool)]).any()
    assert np.abs(all_link_lengths(A, B) - sens).min() > MARGIN
    err, prior = check_exact_gradient(A, B, sens, objective)
    assert prior == PRIOR_INFO
    assert err < 1e-6


@pytest.mark.parametrize("objective", ["network", "own"])
def test_exact_gradient_regularised_geometries(objective):
    # under-determined agents (two anchors, short range): the gradient of the regularised
    # objective is still exact, for any prior
    gen = np.random.default_rng(21)
    for _ in range(10):
        A, B, sens = random_geometry(gen, 3, 2, 10.0, 20.0)
        for prior in (1e-2, 1.0):
            g = fisher.crb_gradient(
                A, B, gamma=GAMMA, sens_range=sens, objective=objective, prior_info=prior
            )
            fd = np.zeros_like(A)
            for k in range(3):

                def f(X, k=k, B=B, s=sens, p=prior):
                    return ref_objective(X, B, s, p, None if objective == "network" else k)

                fd[k] = fd5(f, A.astype(LD))[k]
            floor = 1e-3 * fisher.crb(A, B, gamma=GAMMA, sens_range=sens, prior_info=prior)
            assert rel_err(g, fd, floor) < 1e-6


# -- paper construction vs exact (errata 5) ---------------------------------------------


@pytest.mark.parametrize("objective", ["network", "own"])
def test_paper_equals_exact_for_one_agent(objective):
    gen = np.random.default_rng(31)
    for _ in range(30):
        # every anchor in range: well-conditioned F, agreement to round-off
        A, B, sens = random_geometry(gen, 1, int(gen.integers(3, 7)), 100.0, 101.0)
        e = fisher.crb_gradient(A, B, gamma=GAMMA, sens_range=sens, objective=objective)
        p = fisher.crb_gradient(
            A, B, gamma=GAMMA, sens_range=sens, objective=objective, method="paper"
        )
        assert rel_err(p, e) < 1e-12
    for _ in range(30):
        # some anchors cut (possibly prior-dominated, cond(F) up to ~1e8): agreement to the
        # round-off of the two different formulas
        A, B, sens = random_geometry(gen, 1, int(gen.integers(3, 7)), 12.0, 30.0)
        e = fisher.crb_gradient(A, B, gamma=GAMMA, sens_range=sens, objective=objective)
        p = fisher.crb_gradient(
            A, B, gamma=GAMMA, sens_range=sens, objective=objective, method="paper"
        )
        assert rel_err(p, e, 1e-12) < 1e-6


@pytest.mark.parametrize("objective", ["network", "own"])
def test_paper_equals_exact_for_unlinked_agents(objective):
    # three agents in separate 40 m cells, 100 m apart: no agent-agent link
    gen = np.random.default_rng(32)
    for _ in range(20):
        parts = [random_geometry(gen, 1, 3, 45.0, 50.0)[:2] for _ in range(3)]
        A = np.concatenate([a + 100.0 * i for i, (a, _) in enumerate(parts)])
        B = np.concatenate([b + 100.0 * i for i, (_, b) in enumerate(parts)])
        _, gg = fisher.link_masks(A, B, 50.0)
        assert not gg.any()
        e = fisher.crb_gradient(A, B, sens_range=50.0, objective=objective)
        p = fisher.crb_gradient(A, B, sens_range=50.0, objective=objective, method="paper")
        assert rel_err(p, e) < 1e-12


@pytest.mark.parametrize("objective", ["network", "own"])
def test_paper_printed_differs_from_exact(objective):
    gen = np.random.default_rng(33)
    angles = []
    for _ in range(100):
        A, B, sens = random_geometry(gen, 1, int(gen.integers(3, 6)), 100.0, 101.0)
        e = fisher.crb_gradient(A, B, sens_range=sens, objective=objective)
        p = fisher.crb_gradient(A, B, sens_range=sens, objective=objective, method="paper-printed")
        angles.append(angle_deg(p, e)[0])
    angles = np.array(angles)
    # errata 5: median ~20 degrees for one agent (17.2 here), 11 % pointing uphill here
    assert np.median(angles) > 5.0
    assert np.mean(angles > 90.0) > 0.02


def _two_linked_stats(objective, method, n=200, seed=34):
    gen = np.random.default_rng(seed)
    angles = []
    for _ in range(n):
        A, B, sens = random_geometry(gen, 2, int(gen.integers(3, 6)), 100.0, 101.0)
        e = fisher.crb_gradient(A, B, sens_range=sens, objective=objective)
        p = fisher.crb_gradient(A, B, sens_range=sens, objective=objective, method=method)
        angles.extend(angle_deg(p, e))
    angles = np.array(angles)
    return float(np.median(angles)), float(np.mean(angles > 90.0))


@pytest.mark.parametrize("objective", ["network", "own"])
def test_paper_is_not_the_gradient_for_linked_agents(objective):
    """Errata 5: for two linked agents the paper's construction is not the gradient.

    Reproduced here (200 geometries, 2 agents linked, 3-5 anchors, 40 m square, points >= 1 m
    apart, all links in range; angle per agent between the paper's and the exact gradient):
      network: paper median 9.5 deg, 8.5 % uphill; paper-printed 28.0 deg, 18.5 % uphill
      own:     paper median 3.8 deg, 2.8 % uphill; paper-printed 24.4 deg, 13.2 % uphill
    ERRATA 5 quotes a median 6-13 deg and 6-11 % uphill for the paper mode (network objective)
    and ~20 deg, 12-16 % uphill with the printed typo for one agent (17.2 deg, 11 % here, see
    test_paper_printed_differs_from_exact).
    """
    med, up = _two_linked_stats(objective, "paper")
    med_p, up_p = _two_linked_stats(objective, "paper-printed")
    print(
        f"\n{objective}: paper median {med:.1f} deg, {100 * up:.1f} % uphill; "
        f"paper-printed median {med_p:.1f} deg, {100 * up_p:.1f} % uphill"
    )
    assert med > 1.0
    assert up > 0.0
    assert med_p > med


def test_gradient_batched_equals_single():
    """The brains call `gradient` batched over missions: same numbers as one at a time."""
    gen = np.random.default_rng(40)
    geos = [random_geometry(gen, 3, 4, 25.0, 25.0 + 1e-9) for _ in range(5)]
    A = np.stack([g[0] for g in geos])
    B = np.stack([g[1] for g in geos])
    aa, gg = fisher.link_masks(A, B, 25.0)
    Finv = fisher.inv_spd(
        fisher.regularised(fisher.assemble(fisher.fim_blocks(A, B, aa, gg, GAMMA)), PRIOR_INFO)
    )
    for method in fisher_methods():
        for obj in ("network", "own"):
            G = fisher.gradient(A, B, aa, gg, Finv, GAMMA, method, obj)
            for i in range(5):
                one = fisher.crb_gradient(A[i], B[i], sens_range=25.0, method=method, objective=obj)
                np.testing.assert_allclose(G[i], one, rtol=1e-9, atol=1e-15)
