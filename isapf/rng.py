"""Keyed random draws: every number is a pure function of (seed, stream, keys).

The determinism contract: README.md, "The swarm of processes".

A counter-based generator (SplitMix64 finaliser over the key words), vectorised in numpy:
no draw depends on call order, batch size or message arrival, so the in-process engine and
the processes draw bit-identical noise.
"""

from __future__ import annotations

import hashlib

import numpy as np

from isapf import detmath

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)
_S12 = np.uint64(12)

# Streams: one per kind of draw, so that adding a kind never shifts another.
RSS = 1
TRANSITION = 2
MONTE_CARLO = 3
BEACON_LOSS = 4
HOSTILE = 5
SCENARIO = 6  # generated scenarios' layouts (seed 0)
DROP = 7
START = 8  # --start-sigma: the agents' true starts around the scenario's
BURSTY = 9  # bursty_loss: the links' Gilbert-Elliott transitions and losses


def entity_key(name: str) -> int:
    """A stable 64-bit key for an entity id (agents and anchors are keyed by name, not index)."""
    return int.from_bytes(hashlib.blake2b(name.encode(), digest_size=8).digest(), "little")


def _mix(z: np.ndarray) -> np.ndarray:
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


def hash_keys(seed: int | np.ndarray, stream: int, *keys: np.ndarray | int) -> np.ndarray:
    """64-bit hash of the key words, broadcast over array keys."""
    with np.errstate(over="ignore"):
        s = np.asarray(seed)
        s = (
            s.astype(np.uint64)
            if s.dtype.kind in "iu"
            else np.asarray(int(seed) % (1 << 64), np.uint64)
        )
        h = _mix(s + _GOLDEN)
        h = _mix(h ^ (np.uint64(stream) * _GOLDEN))
        for k in keys:
            kk = np.asarray(k)
            if kk.dtype != np.uint64:
                kk = (kk.astype(np.int64) if kk.dtype.kind in "iub" else kk).astype(np.uint64)
            h = _mix(h ^ (kk + _GOLDEN))
    return np.ascontiguousarray(h)


def uniform(seed: int | np.ndarray, stream: int, *keys: np.ndarray | int) -> np.ndarray:
    """Uniform draws in the open interval (0, 1), one per broadcast key.

    52 bits plus one half: (k + 0.5) / 2^52 is exact in float64 and never 0 or 1.
    """
    return _unit(hash_keys(seed, stream, *keys))


_C1 = np.uint64(0xD6E8FEB86659FD93)
_C2 = np.uint64(0xA5CB9243F0E2A4B1)


def _unit(h: np.ndarray) -> np.ndarray:
    return ((h >> _S12).astype(np.float64) + 0.5) * (1.0 / 4503599627370496.0)


def normal(seed: int | np.ndarray, stream: int, *keys: np.ndarray | int) -> np.ndarray:
    """Standard normal draws (Box-Muller on two keyed uniforms), one per broadcast key.

    One hash chain over the keys, split into the two uniforms at the end.
    """
    h = hash_keys(seed, stream, *keys)
    with np.errstate(over="ignore"):
        u1 = _unit(_mix(h ^ _C1))
        u2 = _unit(_mix(h ^ _C2))
    return np.sqrt(-2.0 * detmath.log(u1)) * detmath.cos2pi(u2)


def drop(seed: int, probability: float, step: int, node: str, message: int) -> bool:
    """Whether a `drop` fault loses a node's message: keyed by (seed, step, node, message), so
    the node that drops it and the world that stops waiting for it draw the same number."""
    k = np.array([step, entity_key(node), message], dtype=np.uint64)
    u = uniform(seed, DROP, k[0:1], k[1:2], k[2:3])[0]
    return bool(u < probability)


def pair_keys(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Order-free key of a link: reciprocal RSS noise is keyed by the unordered pair."""
    a = np.asarray(a, dtype=np.uint64)
    b = np.asarray(b, dtype=np.uint64)
    return np.minimum(a, b), np.maximum(a, b)
