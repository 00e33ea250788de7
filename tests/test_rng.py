"""Keyed random draws: pure functions of (seed, stream, keys) (README.md, "The swarm of
processes", determinism)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from isapf import rng

u64 = st.integers(0, 2**64 - 1)


def test_entity_key_stable_and_distinct():
    # a stable 64-bit key of the name (blake2b): the same in every process, every run
    assert rng.entity_key("agent1") == rng.entity_key("agent1")
    assert 0 <= rng.entity_key("agent1") < 2**64
    names = [f"agent{i}" for i in range(200)] + [f"anchor{i}" for i in range(200)]
    assert len({rng.entity_key(n) for n in names}) == len(names)
    # pinned value: a change of the key derivation changes every recorded run
    import hashlib

    want = int.from_bytes(hashlib.blake2b(b"N1", digest_size=8).digest(), "little")
    assert rng.entity_key("N1") == want


@settings(max_examples=50, deadline=None)
@given(seed=u64, stream=st.integers(1, 5), t=st.integers(0, 10**6), a=u64, b=u64)
def test_same_keys_same_numbers_regardless_of_batch(seed, stream, t, a, b):
    """A draw depends only on its keys, never on the shape of the batch it is drawn in."""
    one = rng.normal(seed, stream, t, a, b)
    ka = np.array([a, 1, 2, a], dtype=np.uint64)
    kb = np.array([b, b, 3], dtype=np.uint64)
    grid = rng.normal(seed, stream, t, ka[:, None], kb[None, :])  # (4, 3)
    assert grid.shape == (4, 3)
    assert grid[0, 0] == one.item() and grid[3, 0] == one.item()
    # a batch of seeds broadcast against the key grid (the engine's (B, Na, M) layout)
    seeds = np.array([seed, (seed + 1) % 2**64, seed], dtype=np.uint64)
    big = rng.normal(seeds[:, None, None], stream, t, ka[:, None], kb[None, :])
    assert big.shape == (3, 4, 3)
    np.testing.assert_array_equal(big[0], grid)
    np.testing.assert_array_equal(big[2], grid)
    # and uniform likewise
    assert rng.uniform(seed, stream, t, a, b).item() == rng.uniform(seeds, stream, t, a, b)[0]


def test_batch_independence_elementwise():
    """Every element of a big broadcast draw equals the scalar draw of its keys."""
    ka = np.array([rng.entity_key(f"a{i}") for i in range(5)], dtype=np.uint64)
    kb = np.array([rng.entity_key(f"b{i}") for i in range(4)], dtype=np.uint64)
    seeds = np.array([0, 1, 2**63, 2**64 - 1], dtype=np.uint64)
    big = rng.normal(seeds[:, None, None], rng.RSS, 17, ka[:, None], kb[None, :])
    for s in range(4):
        for i in range(5):
            for j in range(4):
                assert big[s, i, j] == rng.normal(int(seeds[s]), rng.RSS, 17, ka[i], kb[j]).item()
    # a sub-batch (a mission alone) gives the same bits
    np.testing.assert_array_equal(
        rng.normal(seeds[2:3, None, None], rng.RSS, 17, ka[:, None], kb[None, :]), big[2:3]
    )


def test_key_types_agree():
    # python ints, numpy ints and uint64 arrays of the same values are the same keys
    a = rng.normal(5, rng.TRANSITION, 3, 12, 1)
    assert rng.normal(np.uint64(5), rng.TRANSITION, np.int64(3), np.uint64(12), 1) == a
    assert rng.normal(np.array(5), rng.TRANSITION, 3, np.array([12]), np.array([1]))[0] == a


def test_different_seeds_steps_keys_streams_differ():
    k = np.arange(1000, dtype=np.uint64)
    base = rng.normal(1, rng.RSS, 0, k)
    variants = {
        "seed": rng.normal(2, rng.RSS, 0, k),
        "seed high bit": rng.normal(1 + 2**63, rng.RSS, 0, k),
        "step": rng.normal(1, rng.RSS, 1, k),
        "stream": rng.normal(1, rng.TRANSITION, 0, k),
        "key": rng.normal(1, rng.RSS, 0, k + np.uint64(1000)),
        "extra key": rng.normal(1, rng.RSS, 0, k, 0),
    }
    for name, v in variants.items():
        assert np.all(v != base), name
        # and uncorrelated, not just different
        assert abs(np.corrcoef(v, base)[0, 1]) < 0.15, name
    # neighbouring keys are distinct
    assert len(np.unique(base)) == base.size


def test_key_order_matters_but_pair_keys_are_order_free():
    a = np.array([rng.entity_key(f"x{i}") for i in range(30)], dtype=np.uint64)
    b = np.array([rng.entity_key(f"y{i}") for i in range(30)], dtype=np.uint64)
    # ordered keys: (a, b) and (b, a) are different draws
    assert np.all(rng.normal(3, rng.RSS, 9, a, b) != rng.normal(3, rng.RSS, 9, b, a))
    # the unordered pair: the same draw from both ends of a link (reciprocal RSS)
    lo, hi = rng.pair_keys(a, b)
    lo2, hi2 = rng.pair_keys(b, a)
    np.testing.assert_array_equal(lo, lo2)
    np.testing.assert_array_equal(hi, hi2)
    assert np.all(lo <= hi)
    assert lo.dtype == np.uint64 and hi.dtype == np.uint64
    np.testing.assert_array_equal(
        rng.normal(3, rng.RSS, 9, lo, hi), rng.normal(3, rng.RSS, 9, *rng.pair_keys(b, a))
    )
    # a key matrix from pair keys is symmetric
    ka, kb = rng.pair_keys(a[:, None], a[None, :])
    m = rng.normal(3, rng.RSS, 9, ka, kb)
    np.testing.assert_array_equal(m, m.T)


def test_pair_keys_large_values():
    # keys above 2^63 must not wrap in the comparison
    a = np.array([2**64 - 1, 2**63, 5], dtype=np.uint64)
    b = np.array([1, 2**63 + 1, 2**64 - 2], dtype=np.uint64)
    lo, hi = rng.pair_keys(a, b)
    np.testing.assert_array_equal(lo, np.array([1, 2**63, 5], dtype=np.uint64))
    np.testing.assert_array_equal(hi, np.array([2**64 - 1, 2**63 + 1, 2**64 - 2], dtype=np.uint64))


N_MC = 100_000


def test_normal_moments():
    x = rng.normal(2024, rng.MONTE_CARLO, np.arange(N_MC))
    n = x.size
    # standard errors: mean 1/sqrt(n), std 1/sqrt(2n), skew sqrt(6/n), kurtosis sqrt(24/n)
    assert abs(x.mean()) < 5 / np.sqrt(n)
    assert abs(x.std() - 1.0) < 5 / np.sqrt(2 * n)
    assert abs(stats.skew(x)) < 5 * np.sqrt(6 / n)
    assert abs(stats.kurtosis(x, fisher=False) - 3.0) < 5 * np.sqrt(24 / n)
    assert stats.kstest(x, "norm").pvalue > 1e-4
    # the tails are there: P(|x| > 3) = 0.0027
    assert abs(np.mean(np.abs(x) > 3) - 0.0027) < 5 * np.sqrt(0.0027 / n)
    assert np.all(np.isfinite(x))


def test_normal_moments_over_a_key_grid():
    # the engine draws over (seed, step, pair) grids: moments hold over such a grid too
    seeds = np.arange(50, dtype=np.uint64)[:, None, None]
    x = rng.normal(seeds, rng.RSS, np.arange(200)[None, :, None], np.arange(10)[None, None, :])
    x = x.ravel()
    assert abs(x.mean()) < 5 / np.sqrt(x.size)
    assert abs(x.std() - 1.0) < 5 / np.sqrt(2 * x.size)
    assert abs(stats.kurtosis(x, fisher=False) - 3.0) < 5 * np.sqrt(24 / x.size)
    # lag-one correlation along consecutive keys and steps is nil
    g = x.reshape(50, 200, 10)
    for a, b in ((g[:, :-1], g[:, 1:]), (g[..., :-1], g[..., 1:]), (g[:-1], g[1:])):
        assert abs(np.corrcoef(a.ravel(), b.ravel())[0, 1]) < 5 / np.sqrt(a.size)


def test_uniform_open_interval_and_moments():
    u = rng.uniform(99, rng.BEACON_LOSS, np.arange(N_MC), 7)
    assert u.dtype == np.float64
    assert np.all(u > 0.0) and np.all(u < 1.0)
    assert abs(u.mean() - 0.5) < 5 * np.sqrt(1 / 12 / N_MC)
    assert abs(u.var() - 1 / 12) < 0.002
    assert stats.kstest(u, "uniform").pvalue > 1e-4


def test_uniform_low_end_is_positive(monkeypatch):
    # the smallest hash maps to a positive number (so log(u) in Box-Muller is finite)
    monkeypatch.setattr(rng, "hash_keys", lambda *a: np.zeros(3, dtype=np.uint64))
    u = rng.uniform(0, 1, 0)
    assert np.all(u > 0.0)
    assert np.all(np.isfinite(rng.normal(0, 1, 0)))


def test_uniform_high_end_is_below_one(monkeypatch):
    # regression: (2^53 - 1) + 0.5 rounded to 2^53 in float64, so the top hash gave exactly 1.0
    top = np.array([2**64 - 1, 2**64 - 1024, 2**64 - 2048, 2**64 - 4096], dtype=np.uint64)
    monkeypatch.setattr(rng, "hash_keys", lambda *a: top)
    u = rng.uniform(0, 1, 0)
    assert np.all(u < 1.0), u


def test_streams_are_distinct_constants():
    streams = [rng.RSS, rng.TRANSITION, rng.MONTE_CARLO, rng.BEACON_LOSS, rng.HOSTILE]
    assert len(set(streams)) == len(streams)


def test_pinned_values():
    """Pin a few draws: a change of the generator silently changes every recorded digest."""
    h = rng.hash_keys(1, rng.RSS, 2, 3)
    assert h.dtype == np.uint64
    again = rng.hash_keys(np.uint64(1), rng.RSS, np.int64(2), np.uint64(3))
    np.testing.assert_array_equal(h, again)
    # a reference implementation of the documented mixer (SplitMix64 finaliser) in Python ints
    M = 2**64 - 1

    def mix(z):
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M
        return z ^ (z >> 31)

    G = 0x9E3779B97F4A7C15

    def ref(seed, stream, *keys):
        z = mix((seed + G) & M)
        z = mix(z ^ ((stream * G) & M))
        for k in keys:
            z = mix(z ^ ((k + G) & M))
        return z

    for args in ((1, 1, 2, 3), (0, 2, 0), (2**64 - 1, 3, 2**64 - 1, 5, 0), (7, 5)):
        assert int(rng.hash_keys(*args).item()) == ref(*args), args
