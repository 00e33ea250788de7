"""The truth digest: the contract by which runs are compared (DESIGN: determinism)."""

from __future__ import annotations

import hashlib

import numpy as np


def truth_digest(truth: np.ndarray) -> str:
    """sha256 of the float64 ground truth (steps+1, agents, 2), C order, agents sorted by id."""
    return hashlib.sha256(np.ascontiguousarray(truth, dtype=np.float64).tobytes()).hexdigest()
