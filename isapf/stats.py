"""Honest per-cell statistics of a sweep: pure functions of the missions' outcomes (numpy only).

- completion: the binomial fraction with a **Wilson score** 95 % interval (well-behaved at 0 and
  1 completed, where the normal interval collapses);
- duration of the *completed* missions: mean, std, median, and a **Student t** 95 % interval of
  the mean;
- a censoring-aware duration: the **Kaplan-Meier** median of the mission steps, a capped
  mission being right-censored at its last step (null, with `steps_km_median_reached`
  false, when the survival curve never falls to 0.5, e.g. when most missions are capped);
- summaries of CRB and estimate-error values: mean with a t interval.

A capped mission (not completed when max_steps ran out) never enters a duration mean; the
sweep's older fields that do include them (`steps_mean`, `steps_std`) are kept and say so.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

#: The two-sided 95 % normal quantile.
Z95 = 1.959963984540054
#: Two-sided 95 % Student t quantiles for 1..30 degrees of freedom (standard tables).
_T95 = (
    12.706205, 4.302653, 3.182446, 2.776445, 2.570582, 2.446912, 2.364624, 2.306004,
    2.262157, 2.228139, 2.200985, 2.178813, 2.160369, 2.144787, 2.131450, 2.119905,
    2.109816, 2.100922, 2.093024, 2.085963, 2.079614, 2.073873, 2.068658, 2.063899,
    2.059539, 2.055529, 2.051831, 2.048407, 2.045230, 2.042272,
)  # fmt: skip
#: What sweep.json says about its intervals.
METHODS = {
    "completion": "Wilson score interval, 95 %",
    "mean": "Student t interval of the mean, 95 %",
    "km_median": "Kaplan-Meier median of steps; capped missions right-censored at max_steps",
}
NOT_REACHED = "not reached"  # how tables show a median the curve never reached


def t95(df: int) -> float:
    """Two-sided 95 % quantile of Student's t with `df` degrees of freedom (df >= 1).

    Table for df <= 30, beyond it the Cornish-Fisher expansion around the normal quantile
    (error < 1e-6 there).
    """
    if df < 1:
        raise ValueError(f"t95: df must be >= 1, got {df}")
    if df <= len(_T95):
        return _T95[df - 1]
    z = Z95
    g1 = (z**3 + z) / 4
    g2 = (5 * z**5 + 16 * z**3 + 3 * z) / 96
    g3 = (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / 384
    return z + g1 / df + g2 / df**2 + g3 / df**3


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float] | None:
    """Wilson score interval of a binomial proportion k/n (None when n == 0)."""
    if n == 0:
        return None
    if not 0 <= k <= n:
        raise ValueError(f"wilson: need 0 <= k <= n, got k={k}, n={n}")
    p = k / n
    z2 = z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    lo, hi = max(0.0, centre - half), min(1.0, centre + half)
    if k == 0:
        lo = 0.0
    if k == n:
        hi = 1.0
    return (lo, hi)


def mean_ci(values: Sequence[float] | np.ndarray) -> dict[str, Any]:
    """n, mean, std (ddof=1), median and the t 95 % interval of the mean (None when n < 2)."""
    x = np.asarray(values, dtype=np.float64)
    n = int(x.size)
    if n == 0:
        return {"n": 0, "mean": None, "std": None, "median": None, "ci95": None}
    m = float(x.mean())
    if n == 1:
        return {"n": 1, "mean": m, "std": None, "median": m, "ci95": None}
    s = float(x.std(ddof=1))
    h = t95(n - 1) * s / math.sqrt(n)
    return {"n": n, "mean": m, "std": s, "median": float(np.median(x)), "ci95": [m - h, m + h]}


def kaplan_meier(
    times: Sequence[float] | np.ndarray, events: Sequence[bool] | np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The Kaplan-Meier survival curve: (distinct event times, S just after each).

    `events[i]` is True when mission i ended by completing at times[i], False when it was
    censored there (capped). Censored missions at a time t count as at risk at t.
    """
    t = np.asarray(times, dtype=np.float64)
    e = np.asarray(events, dtype=bool)
    if t.shape != e.shape:
        raise ValueError("kaplan_meier: times and events differ in length")
    ev_times = np.unique(t[e])
    at_risk = (t[None, :] >= ev_times[:, None]).sum(axis=1)
    deaths = ((t[None, :] == ev_times[:, None]) & e[None, :]).sum(axis=1)
    surv = np.cumprod(1.0 - deaths / at_risk)
    return ev_times, surv


def km_median(
    times: Sequence[float] | np.ndarray, events: Sequence[bool] | np.ndarray
) -> float | None:
    """The Kaplan-Meier median: the first event time where S(t) <= 0.5; None if never."""
    ev_times, surv = kaplan_meier(times, events)
    hit = np.flatnonzero(surv <= 0.5 + 1e-12)
    return float(ev_times[hit[0]]) if hit.size else None


def cell_stats(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The honest statistics of one cell's mission rows (see the module docstring)."""
    n = len(rows)
    done = np.array([bool(r["completed"]) for r in rows], dtype=bool)
    steps = np.array([r["steps"] for r in rows], dtype=np.float64)
    capped = np.array([bool(r.get("capped", not r["completed"])) for r in rows], dtype=bool)
    k = int(done.sum())
    ci = wilson(k, n)
    km = km_median(steps, done) if n else None
    out: dict[str, Any] = {
        "completed": k,
        "completed_ci95": list(ci) if ci is not None else None,
        "capped": int(capped.sum()),
        "capped_frac": float(capped.mean()) if n else None,
        "steps_completed": mean_ci(steps[done]),
        # a number or null, never a string: a column of one type in pandas
        "steps_km_median": km,
        "steps_km_median_reached": (km is not None) if n else None,
        "crb_min": mean_ci([r["crb_min"] for r in rows]),
        "crb_min_completed": mean_ci([r["crb_min"] for r, d in zip(rows, done) if d]),
        "crb_mean_stats": mean_ci([r["crb_mean"] for r in rows]),
    }
    errs = [r["final_error"] for r in rows if r.get("final_error") is not None]
    if errs:
        sq = mean_ci(np.square(errs))
        rmse = math.sqrt(sq["mean"])
        lo_hi = None
        if sq["ci95"] is not None:
            lo_hi = [math.sqrt(max(0.0, sq["ci95"][0])), math.sqrt(sq["ci95"][1])]
        out["final_rmse"] = {"n": sq["n"], "rmse": rmse, "ci95": lo_hi}
    return out
