"""isapf.detmath: the truth path's own transcendentals and small linear algebra.

Accuracy against libm and LAPACK (within an ulp or two, or round-off), the split constants
against high-precision values, and the property that makes the contract: a result does not
depend on the batch an element is in (no SIMD lane or kernel choice can show through).
"""

from __future__ import annotations

import math
from decimal import Decimal, getcontext

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from isapf import detmath


def _ulps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance in units in the last place (of b)."""
    return np.abs(a - b) / np.spacing(np.abs(b))


def test_split_constants_are_exact() -> None:
    getcontext().prec = 60
    ln10 = Decimal(10).ln()
    assert float(ln10) == detmath.LN10
    assert Decimal(detmath.LN10_HI) + Decimal(detmath.LN10_LO) == Decimal(detmath.LN10)
    # LN10_HI has 26 significant bits: a 26-bit number times it is exact
    m, _ = math.frexp(detmath.LN10_HI)
    assert (m * 2**26) == int(m * 2**26)
    assert float(ln10 - Decimal(detmath.LN10)) == detmath.LN10_LO2
    ln2 = Decimal(2).ln()
    assert abs(float(ln2 - Decimal(detmath.LN2_HI)) - detmath.LN2_LO) < 1e-25
    assert float(1 / ln10) == detmath.INV_LN10
    assert abs(float(Decimal(2).log10() - Decimal(detmath.LOG10_2HI)) - detmath.LOG10_2LO) < 1e-27
    assert 2 * math.pi == detmath.TWO_PI_HI

    # Machin: pi = 16 atan(1/5) - 4 atan(1/239)
    def atan_inv(x: int) -> Decimal:
        s, t, n, sign = Decimal(0), Decimal(1) / x, 1, 1
        while t / n > Decimal(10) ** -50:
            s, t, n, sign = s + sign * t / n, t / (x * x), n + 2, -sign
        return s

    two_pi = 2 * (16 * atan_inv(5) - 4 * atan_inv(239))
    assert float(two_pi - Decimal(detmath.TWO_PI_HI)) == detmath.TWO_PI_LO


@pytest.fixture(scope="module")
def samples() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(7)
    return {
        "pos": np.concatenate(
            [
                np.exp(rng.uniform(-700, 700, 100_000)),
                rng.uniform(1e-6, 200.0, 100_000),
                rng.uniform(0.5, 2.0, 100_000),
                (np.arange(1, 4097) * 2.0**-52),  # the uniforms of isapf.rng near 0
            ]
        ),
        "arg": np.concatenate([rng.uniform(-30, 30, 100_000), rng.uniform(-700, 700, 50_000)]),
        "e10": rng.uniform(-12.0, 12.0, 200_000),
        "turn": np.concatenate([rng.uniform(0, 1, 200_000), rng.uniform(-50, 50, 50_000)]),
    }


def test_log_log10_within_an_ulp_of_libm(samples: dict[str, np.ndarray]) -> None:
    x = samples["pos"]
    ref = np.array([math.log(v) for v in x])
    ok = ref != 0.0
    assert _ulps(detmath.log(x), ref)[ok].max() <= 1.0
    ref10 = np.array([math.log10(v) for v in x])
    ok = ref10 != 0.0
    assert _ulps(detmath.log10(x), ref10)[ok].max() <= 2.0
    assert detmath.log(1.0) == 0.0 and detmath.log10(1.0) == 0.0
    assert detmath.log10(1000.0) == 3.0 and detmath.log10(0.01) == -2.0


def test_exp_exp10_within_ulps_of_libm(samples: dict[str, np.ndarray]) -> None:
    x = samples["arg"]
    ref = np.array([math.exp(v) for v in x])
    assert _ulps(detmath.exp(x), ref).max() <= 1.0
    y = samples["e10"]
    ref10 = np.array([math.pow(10.0, v) for v in y])
    assert _ulps(detmath.exp10(y), ref10).max() <= 2.0
    assert detmath.exp(0.0) == 1.0 and detmath.exp10(0.0) == 1.0
    assert detmath.exp10(2.0) == 100.0


def test_cos2pi_within_round_off(samples: dict[str, np.ndarray]) -> None:
    u = samples["turn"]
    # reference: reduce the turn exactly, then libm on the small angle
    red = u - np.rint(u)
    ref = np.array([math.cos(2.0 * math.pi * v) for v in red])
    assert np.max(np.abs(detmath.cos2pi(u) - ref)) <= 4e-16
    assert detmath.cos2pi(0.0) == 1.0 and detmath.cos2pi(0.5) == -1.0
    assert detmath.cos2pi(0.25) == 0.0 or abs(detmath.cos2pi(0.25)) < 1e-300


def test_special_values() -> None:
    with np.errstate(all="ignore"):
        v = np.array([0.0, -1.0, np.inf, np.nan, -0.0])
        ref = np.log(v)
    got = detmath.log(v)
    assert np.array_equal(got, ref, equal_nan=True)
    assert np.array_equal(detmath.log10(v), ref / math.log(10.0), equal_nan=True)
    assert np.array_equal(
        detmath.exp(np.array([-np.inf, np.inf, np.nan, 710.0, -746.0])),
        np.array([0.0, np.inf, np.nan, np.inf, 0.0]),
        equal_nan=True,
    )
    assert np.isnan(detmath.cos2pi(np.inf))
    # subnormal results and arguments
    assert detmath.exp(-740.0) == math.exp(-740.0)
    assert detmath.log(5e-324) == math.log(5e-324)


floats = st.floats(min_value=1e-300, max_value=1e300, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(hnp.arrays(np.float64, st.integers(1, 40), elements=floats), st.integers(0, 39))
def test_an_element_does_not_depend_on_its_batch(x: np.ndarray, i: int) -> None:
    """The same element alone, in a batch, or at another offset gives the same bits."""
    i = i % len(x)
    for f, arg in (
        (detmath.log, x),
        (detmath.log10, x),
        (detmath.exp, np.log(x) / 3.0),
        (detmath.exp10, np.log10(x) / 7.0),
        (detmath.cos2pi, x % 7.0),
    ):
        whole = f(arg)
        alone = f(arg[i : i + 1])
        shifted = f(np.concatenate([[1.0], arg]))[1:]
        assert whole[i].tobytes() == alone[0].tobytes()
        assert whole.tobytes() == shifted.tobytes()


def _spd(rng: np.random.Generator, batch: int, n: int) -> np.ndarray:
    a = rng.normal(size=(batch, n, n))
    return a @ np.swapaxes(a, -1, -2) + 0.1 * np.eye(n)


@pytest.mark.parametrize("n", [2, 3, 4, 6, 10, 24])
def test_inv_and_solve_against_lapack(n: int) -> None:
    rng = np.random.default_rng(n)
    a = _spd(rng, 50, n)
    b = rng.normal(size=(50, n))
    cond = np.linalg.cond(a)
    inv = detmath.inv_spd(a)
    err = np.abs(inv - np.linalg.inv(a)).max(axis=(-1, -2)) / np.abs(inv).max(axis=(-1, -2))
    assert np.all(err <= 50 * np.finfo(float).eps * cond)
    x = detmath.solve_spd(a, b)
    res = np.abs(np.einsum("kij,kj->ki", a, x) - b).max(axis=-1)
    assert np.all(res <= 50 * np.finfo(float).eps * cond * np.abs(x).max(axis=-1) * n)


def test_solve_raises_on_a_singular_matrix() -> None:
    with pytest.raises(np.linalg.LinAlgError):
        detmath.solve_spd(np.zeros((1, 3, 3)), np.ones((1, 3)))


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 8), st.integers(1, 6), st.integers(1, 6), st.integers(0, 2**32 - 1))
def test_matmul_and_inverse_do_not_depend_on_the_batch(b: int, n: int, m: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(b, n, m))
    y = rng.normal(size=(b, m, n))
    np.testing.assert_allclose(detmath.matmul(x, y), x @ y, rtol=1e-12, atol=1e-12)
    whole = detmath.matmul(x, y)
    assert whole[-1].tobytes() == detmath.matmul(x[-1:], y[-1:])[0].tobytes()
    a = _spd(rng, b, n)
    inv = detmath.inv_spd(a)
    assert inv[-1].tobytes() == detmath.inv_spd(a[-1:])[0].tobytes()


@settings(max_examples=100, deadline=None)
@given(hnp.arrays(np.float64, st.integers(1, 20), elements=st.floats(-30.0, 30.0)))
def test_an_extreme_neighbour_does_not_change_an_elements_bits(x: np.ndarray) -> None:
    """The fast path (every element in range) and the careful one give the same bits."""
    for f, extreme in ((detmath.exp, 800.0), (detmath.exp10, 500.0), (detmath.exp, np.nan)):
        alone = f(x)
        mixed = f(np.concatenate([x, [extreme]]))[:-1]
        assert alone.tobytes() == mixed.tobytes()
