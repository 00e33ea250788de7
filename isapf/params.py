"""Simulation parameters (Table I); the run's `Options` are defined in isapf/options.py.

Plain frozen dataclasses: a scenario carries its `Params`; a run carries its `Options`
(re-exported here, with the choices and PRIOR_INFO, for the modules that import them here).
"errata N" is section N of docs/ERRATA.md.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from isapf.detmath import LN10
from isapf.options import (
    ATTRACTIONS,
    ESTIMATORS,
    GRADIENTS,
    OBJECTIVES,
    POSITIONS,
    PRIOR_INFO,
    WEIGHTS,
    Options,
)

__all__ = [
    "ATTRACTIONS",
    "ESTIMATORS",
    "GRADIENTS",
    "OBJECTIVES",
    "PARAM_NAMES",
    "POSITIONS",
    "PRIOR_INFO",
    "WEIGHTS",
    "Options",
    "Params",
]


@dataclass(frozen=True)
class Params:
    """Table I of the paper plus the mission duration limit (errata 8)."""

    P0: float = -36.0  # dB, received power at d0
    d0: float = 1.0  # m
    n_p: float = 2.3  # path-loss exponent
    sigma_db: float = 0.5  # dB, RSS noise std
    sens_range: float = 30.0  # m
    z_a: float = 1.0
    z_r: float = 50.0
    z_is: float = 0.0
    eta_thres: float = 4.0  # m, repulsion influence range
    goal_thres: float = 0.10  # m
    sigma_tr: float = 1e-3  # m, transition noise std per axis
    mu: float = 0.2  # step size
    max_steps: int = 1500

    @property
    def gamma(self) -> float:
        """gamma = ((10 n_p) / (sigma_dB ln 10))^2 (errata 2)."""
        g = (10.0 * self.n_p) / (self.sigma_db * LN10)
        return g * g

    @property
    def range_sd_factor(self) -> float:
        """S: the log-normal range std is about S * d (errata 9)."""
        return self.sigma_db * LN10 / (10.0 * self.n_p)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def with_(self, **kw: Any) -> Params:
        return replace(self, **kw)


PARAM_NAMES = tuple(f.name for f in fields(Params))


def initial_variance(params: Params, options: Options) -> float:
    """The variance trace of an agent's belief at step 0 (both engines, and the world's
    beacon for an agent not yet heard): the motion noise's, plus `--start-sigma`'s (the true
    start is drawn around the one the agent believes)."""
    q, s = params.sigma_tr, options.start_sigma
    # x * x, not x**2 (libm's pow: docs/ARCHITECTURE.md, the truth path's arithmetic)
    return 2.0 * (q * q + s * s) if s > 0.0 else 2.0 * (q * q)
