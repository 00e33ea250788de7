"""Simulation parameters (Table I) and the controller/estimator options (errata 6, 9).

Plain frozen dataclasses: a scenario carries its `Params`; a run carries its `Options`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

#: Information (m^-2) added to every Fisher matrix's diagonal so that a geometry with fewer
#: than three non-collinear references stays finite (errata 3): a prior of std 100 m, which
#: changes a well-posed CRB by ~1e-5 relative.
PRIOR_INFO = 1e-4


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
        return ((10.0 * self.n_p) / (self.sigma_db * math.log(10.0))) ** 2

    @property
    def range_sd_factor(self) -> float:
        """S: the log-normal range std is about S * d (errata 9)."""
        return self.sigma_db * math.log(10.0) / (10.0 * self.n_p)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def with_(self, **kw: Any) -> Params:
        return replace(self, **kw)


GRADIENTS = ("exact", "paper", "paper-printed")
OBJECTIVES = ("network", "own")
POSITIONS = ("estimated", "true")
ESTIMATORS = ("distributed", "joint")
WEIGHTS = ("inverse-variance", "paper")
ATTRACTIONS = ("conic", "combined")
FILTERS = ("none", "ekf")


@dataclass(frozen=True)
class Options:
    """How a run computes: which gradient, estimator and controller variants.

    The defaults are the paper's method with its errata fixed: the exact gradient (errata 5)
    and inverse-variance weights (errata 9); `gradient="paper"` (Steps 1-3, Eq. 16 corrected)
    or `"paper-printed"`, and `weights="paper"`, select the paper's own constructions. The
    errata-6 remedies (`attraction="combined"`, `fade_is`, `u_max`) are off by default so
    that the paper's plain controller is what a run reproduces.
    """

    positions: str = "estimated"
    gradient: str = "exact"
    objective: str = "network"
    estimator: str = "distributed"
    weights: str = "inverse-variance"
    attraction: str = "conic"
    d_star: float = 1.0  # m: quadratic-attraction radius and IS fade radius
    fade_is: bool = False
    u_max: float = 0.0  # m per step; 0 = no saturation
    gn_iters: int = 20  # at most this many WLS iterations per estimate
    prior_info: float = PRIOR_INFO
    # Beyond the paper (its Section V future work; REPRODUCTION.md section 7), off by default:
    filter: str = "none"  # "ekf": fuse each WLS fix with the known motion (Eq. 4)
    adapt_is: bool = False  # lower z_is where f_is antagonizes f_a near the goal
    adapt_radius: float = 3.0  # m: the "near the goal" of adapt_is
    goal_confidence: float = 0.0  # > 0: reached only if within goal_thres with this probability

    def __post_init__(self) -> None:
        for name, allowed in (
            ("positions", POSITIONS),
            ("gradient", GRADIENTS),
            ("objective", OBJECTIVES),
            ("estimator", ESTIMATORS),
            ("weights", WEIGHTS),
            ("attraction", ATTRACTIONS),
            ("filter", FILTERS),
        ):
            value = getattr(self, name)
            if value not in allowed:
                raise ValueError(f"option {name}={value!r}: expected one of {', '.join(allowed)}")
        if self.d_star <= 0:
            raise ValueError(f"option d_star={self.d_star}: must be > 0")
        if self.u_max < 0:
            raise ValueError(f"option u_max={self.u_max}: must be >= 0")
        if self.adapt_radius <= 0:
            raise ValueError(f"option adapt_radius={self.adapt_radius}: must be > 0")
        if not 0.0 <= self.goal_confidence < 1.0:
            raise ValueError(
                f"option goal_confidence={self.goal_confidence}: must be in [0, 1) (0 = off)"
            )
        if self.gn_iters < 1:
            raise ValueError(f"option gn_iters={self.gn_iters}: must be >= 1")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Options:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


PARAM_NAMES = tuple(f.name for f in fields(Params))
