"""The radio channel: log-distance RSS (Eq. 1 with the errata-1 sign), its inversion (Eq. 2)
and the connectivity rule H (the paper's "d_hat < sens_range"). "errata N" is section N of
docs/ERRATA.md."""

from __future__ import annotations

import numpy as np

from isapf import detmath
from isapf.params import Params


def rss(d: np.ndarray | float, p: Params) -> np.ndarray:
    """Noise-free RSS in dB at distance d: P0 - 10 n_p log10(d / d0) (Eq. 1, errata 1)."""
    return p.P0 - 10.0 * p.n_p * detmath.log10(np.asarray(d, dtype=np.float64) / p.d0)


def distance(P: np.ndarray | float, p: Params) -> np.ndarray:
    """Range from an RSS sample: d0 * 10^((P0 - P) / (10 n_p)) (Eq. 2)."""
    return p.d0 * detmath.exp10((p.P0 - np.asarray(P, dtype=np.float64)) / (10.0 * p.n_p))


def sensitivity(p: Params) -> float:
    """The weakest RSS that still counts as a link: the RSS at sens_range.

    A sample is heard iff P >= sensitivity, which is H = 1 iff d_hat <= sens_range (to one
    ulp at the boundary itself).
    """
    return float(rss(p.sens_range, p))


def sample(d: np.ndarray, noise: np.ndarray, p: Params) -> np.ndarray:
    """RSS samples: the model at distance d plus sigma_dB times standard-normal noise."""
    return rss(d, p) + p.sigma_db * noise
