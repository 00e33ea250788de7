"""The truth path's transcendental functions and small linear algebra, in plain IEEE arithmetic.

numpy picks its float64 exp/log/log10/power loops by CPU at run time (AVX-512 builds use other
polynomials than the libm fallback), glibc's libm picks FMA variants by CPU, and OpenBLAS picks
its kernels (and so the order of every dot product inside `inv`, `solve` and `@`) by CPU. Each
choice changes last bits, and a trajectory amplifies them. Everything here is built from +, -,
*, /, sqrt, frexp, ldexp, rint and comparisons only, which IEEE 754 rounds exactly on every
CPU, element by element, so the same inputs give the same bits on any x86-64 (or other IEEE)
machine (docs/ARCHITECTURE.md, "Determinism"). The polynomials are fdlibm's (the same as
musl's), within about 1 ulp of the exact values (tests/test_detmath.py).
"""

from __future__ import annotations

import numpy as np

# ln 2 split so that k * LN2_HI is exact for |k| < 2^11 (fdlibm)
LN2_HI = 6.93147180369123816490e-01
LN2_LO = 1.90821492927058770002e-10
INV_LN2 = 1.44269504088896338700e00
# ln 10 split so that a 26-bit y times LN10_HI is exact (tests check both halves)
LN10 = 2.302585092994046
LN10_HI = 2.3025850653648376
LN10_LO = 2.762920825460924e-08
LN10_LO2 = -2.1707562233822494e-16  # LN10 + LN10_LO2 ~ ln 10 beyond double precision
INV_LN10 = 4.34294481903251816668e-01
LOG10_2HI = 3.01029995663611771306e-01
LOG10_2LO = 3.69423907715893078616e-13
TWO_PI_HI = 6.283185307179586
TWO_PI_LO = 2.4492935982947064e-16
_SQRT_HALF = 0.7071067811865476
_SPLIT = 134217729.0  # 2^27 + 1: Dekker's splitter

# log(1 + f) = f - f^2/2 + s (f^2/2 + R(s^2)), s = f / (2 + f) (fdlibm e_log.c)
_LG = (
    6.666666666666735130e-01,
    3.999999999940941908e-01,
    2.857142874366239149e-01,
    2.222219843214978396e-01,
    1.818357216161805012e-01,
    1.531383769920937332e-01,
    1.479819860511658591e-01,
)
# exp(r) on |r| <= ln2/2 (fdlibm e_exp.c)
_P = (
    1.66666666666666019037e-01,
    -2.77777777770155933842e-03,
    6.61375632143793436117e-05,
    -1.65339022054652515390e-06,
    4.13813679705723846039e-08,
)
# sin and cos on |x| <= pi/4 (fdlibm k_sin.c, k_cos.c, in musl's evaluation order)
_S = (
    -1.66666666666666324348e-01,
    8.33333333332248946124e-03,
    -1.98412698298579493134e-04,
    2.75573137070700676789e-06,
    -2.50507602534068634195e-08,
    1.58969099521155010221e-10,
)
_C = (
    4.16666666666666019037e-02,
    -1.38888888888741095749e-03,
    2.48015872894767294178e-05,
    -2.75573143513906633035e-07,
    2.08757232129817482790e-09,
    -1.13596475577881948265e-11,
)
# exp overflows above this, and is 0 below the other (in double precision)
_EXP_MAX = 709.782712893383973096
_EXP_MIN = -745.13321910194110842


def _f64(x: np.ndarray | float) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def _log_parts(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """x = 2^k (1 + f) with 1 + f in [sqrt(1/2), sqrt(2)); returns (k, f, hfsq, s (hfsq + R))."""
    m, e = np.frexp(x)
    low = m < _SQRT_HALF
    m = np.where(low, m + m, m)  # exact
    k = (e - low).astype(np.float64)
    f = m - 1.0  # exact (Sterbenz)
    s = f / (2.0 + f)
    z = s * s
    w = z * z
    t1 = w * (_LG[1] + w * (_LG[3] + w * _LG[5]))
    t2 = z * (_LG[0] + w * (_LG[2] + w * (_LG[4] + w * _LG[6])))
    hfsq = 0.5 * f * f
    return k, f, hfsq, s * (hfsq + (t2 + t1))


def _log_special(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """log's values at 0, negative numbers, inf and nan, as IEEE (and libm) give them."""
    if np.all((x > 0.0) & (x < np.inf)):
        return y
    y = np.where(x == 0.0, -np.inf, y)
    y = np.where(x == np.inf, np.inf, y)
    return np.where((x < 0.0) | np.isnan(x), np.nan, y)


def log(x: np.ndarray | float) -> np.ndarray:
    """Natural logarithm, elementwise (fdlibm's algorithm)."""
    x = _f64(x)
    with np.errstate(all="ignore"):
        k, f, hfsq, q = _log_parts(x)
        y = k * LN2_HI - ((hfsq - (q + k * LN2_LO)) - f)
    return _log_special(x, y)


def log10(x: np.ndarray | float) -> np.ndarray:
    """Base-10 logarithm, elementwise: k log10(2) + log(1 + f) / ln 10 in split constants."""
    x = _f64(x)
    with np.errstate(all="ignore"):
        k, f, hfsq, q = _log_parts(x)
        lm = f - (hfsq - q)  # log(1 + f)
        y = k * LOG10_2HI + (k * LOG10_2LO + INV_LN10 * lm)
    return _log_special(x, y)


def _exp_hilo(t_hi: np.ndarray, t_lo: np.ndarray) -> np.ndarray:
    """exp(t_hi + t_lo) for a small correction t_lo (fdlibm's reduction and rational step)."""
    k = np.rint(t_hi * INV_LN2)
    hi = t_hi - k * LN2_HI  # exact
    lo = k * LN2_LO - t_lo
    r = hi - lo
    t = r * r
    c = r - t * (_P[0] + t * (_P[1] + t * (_P[2] + t * (_P[3] + t * _P[4]))))
    y = 1.0 - ((lo - (r * c) / (2.0 - c)) - hi)
    if t_hi.size and t_hi.min() > -700.0 and t_hi.max() < 700.0:  # the usual case: no limit
        return np.ldexp(y, k.astype(np.int64))
    kk = np.where(np.isfinite(k), k, 0.0).astype(np.int64)
    # 2^k in two factors, so that results near the overflow and underflow limits stay exact
    half = kk // 2
    out = np.ldexp(np.ldexp(y, half), kk - half)
    t = t_hi + t_lo
    out = np.where(t > _EXP_MAX, np.inf, out)
    out = np.where(t < _EXP_MIN, 0.0, out)
    return np.where(np.isnan(t), np.nan, out)


def exp(x: np.ndarray | float) -> np.ndarray:
    """e^x, elementwise."""
    x = _f64(x)
    with np.errstate(all="ignore"):
        return _exp_hilo(x, np.zeros_like(x))


def exp10(x: np.ndarray | float) -> np.ndarray:
    """10^x, elementwise: x ln 10 is formed in double-double (Dekker, no FMA) before exp."""
    x = _f64(x)
    with np.errstate(all="ignore"):
        usual = x.size and x.min() > -300.0 and x.max() < 300.0
        # beyond +-400, 10^x is 0 or inf anyway; the clip keeps the split finite
        xc = x if usual else np.clip(x, -400.0, 400.0)
        c = _SPLIT * xc
        xh = c - (c - xc)
        xl = xc - xh
        t_hi = xh * LN10_HI  # exact: 26 x 26 bits
        t_lo = xh * LN10_LO + xl * LN10 + xc * LN10_LO2
        hi = t_hi + t_lo
        lo = t_lo - (hi - t_hi)
        out = _exp_hilo(hi, lo)
        return out if usual else np.where(np.isnan(x), np.nan, out)


def _sin_kernel(x: np.ndarray) -> np.ndarray:
    z = x * x
    w = z * z
    r = _S[1] + z * (_S[2] + z * _S[3]) + z * w * (_S[4] + z * _S[5])
    return x + (z * x) * (_S[0] + z * r)


def _cos_kernel(x: np.ndarray) -> np.ndarray:
    z = x * x
    w = z * z
    r = z * (_C[0] + z * (_C[1] + z * _C[2])) + w * w * (_C[3] + z * (_C[4] + z * _C[5]))
    hz = 0.5 * z
    w = 1.0 - hz
    return w + (((1.0 - w) - hz) + z * r)


def cos2pi(u: np.ndarray | float) -> np.ndarray:
    """cos(2 pi u), elementwise: the turn u is reduced exactly to a quarter, then fdlibm's
    kernels (Box-Muller's angle, isapf.rng.normal)."""
    u = _f64(u)
    with np.errstate(all="ignore"):
        q = np.rint(4.0 * u)
        r = u - 0.25 * q  # exact: |r| <= 1/8
        a = r * TWO_PI_HI + r * TWO_PI_LO
        n = np.where(np.isfinite(q), np.mod(q, 4.0), 0.0)
        c = _cos_kernel(a)
        s = _sin_kernel(a)
        out = np.where(n == 0.0, c, np.where(n == 1.0, -s, np.where(n == 2.0, -c, s)))
    return np.where(np.isfinite(u), out, np.nan)


def matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b over the last two axes (batched), summed left to right: no BLAS kernel, so no
    CPU-chosen order of the products' sum."""
    a = _f64(a)
    b = _f64(b)
    return np.add.reduce(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def _gauss_jordan(m: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Reduce [A | B] (..., n, n + p) in place to [I | A^-1 B] without pivoting (A SPD); returns
    (m, the pivots (..., n))."""
    piv = np.empty((*m.shape[:-2], n))
    for k in range(n):
        p = m[..., k, k].copy()
        piv[..., k] = p
        m[..., k, :] /= p[..., None]
        col = m[..., :, k].copy()
        col[..., k] = 0.0
        m -= col[..., :, None] * m[..., k, None, :]
    return m, piv


def inv_spd(a: np.ndarray) -> np.ndarray:
    """Inverse of a batch (..., n, n) of symmetric positive-definite matrices: the closed form
    for 2x2, Gauss-Jordan (no pivoting is needed for SPD) above."""
    a = _f64(a)
    n = a.shape[-1]
    if n == 2:
        p, b, c, d = a[..., 0, 0], a[..., 0, 1], a[..., 1, 0], a[..., 1, 1]
        det = p * d - b * c
        out = np.empty_like(a)
        out[..., 0, 0] = d / det
        out[..., 0, 1] = -b / det
        out[..., 1, 0] = -c / det
        out[..., 1, 1] = p / det
        return out
    m = np.concatenate([a, np.broadcast_to(np.eye(n), a.shape)], axis=-1)
    with np.errstate(all="ignore"):
        m, _ = _gauss_jordan(m, n)
    return m[..., n:]


def solve_spd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with a x = b for a batch of SPD matrices a (..., n, n) and vectors b (..., n).

    Raises numpy.linalg.LinAlgError where a pivot is zero or not finite, as `np.linalg.solve`
    does for a singular matrix."""
    a = _f64(a)
    n = a.shape[-1]
    bb = np.broadcast_to(_f64(b), a.shape[:-1])[..., None]
    m = np.concatenate([a, bb], axis=-1)
    with np.errstate(all="ignore"):
        m, piv = _gauss_jordan(m, n)
    if not np.all(np.isfinite(piv) & (piv != 0.0)):
        raise np.linalg.LinAlgError("singular matrix")
    return m[..., n]
