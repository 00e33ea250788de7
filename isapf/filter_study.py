"""The tracking filter, measured (issue 26): its consistency (the ANEES against the exact
chi-square band), and how often the CUSUM restart test of `isapf.tracking` fires when
nothing is wrong, and how fast it fires when something is.

Two independent measurements of the false-alarm rate per step:
- `alarm_rate`: the CUSUM as a Markov chain on [0, limit) (Brook and Evans 1972) over the
  standardized chi-square(n) increments that a consistent filter's update cost gives; the
  renewal rate of alarms is 1 / ARL0, the mean steps from 0 to an alarm;
- `filter_costs` + `count_alarms`: Monte Carlo of the filter's own update cost
  (`tracking.map_update` on random anchor geometries, the truth a random walk with the
  motion noise, log-normal ranges), fed through the same CUSUM with the restart's reset.

scripts/cusum_false_alarm.py and scripts/anees.py print them; tests/test_tracking.py checks
them. Analysis code (scipy), not the agent's.
"""

from __future__ import annotations

import numpy as np
from scipy import stats

from isapf import engine, tracking
from isapf.options import Options
from isapf.params import Params
from isapf.scenario import load


def nees(scen_name: str, seeds: list[int], steps: int) -> np.ndarray:
    """(runs, steps, agents) NEES of `--filter ekf` at z_is 0, steps 1..T (T: the shortest
    run), by the in-process engine."""
    scen = load(scen_name).with_params(max_steps=steps)
    res = engine.simulate(scen, Options(filter="ekf"), seeds, [0.0] * len(seeds), record=True)
    T = min(r.steps for r in res)
    out = []
    for r in res:
        assert r.record is not None
        err = r.record["est"][: T + 1] - r.truth[: T + 1]
        out.append(tracking.nees(err, r.record["cov"][: T + 1]))
    return np.stack(out)[:, 1:]


def nees_band(runs: int, agents: int) -> tuple[float, float]:
    """The exact 95 % band of a consistent filter's NEES averaged over runs x agents at one
    step: chi-square(2 R Na) / (R Na)."""
    k = runs * agents
    lo, hi = stats.chi2.ppf([0.025, 0.975], 2 * k)
    return float(lo / k), float(hi / k)


def _chain(n: int, drift: float, limit: float, noncentrality: float, cells: int) -> float:
    """ARL from 0: the CUSUM x' = max(0, x + (c - n)/sqrt(2n) - drift), c ~ chi-square(n)
    (noncentral with `noncentrality`), discretized as a chain on {0} and `cells` cells."""
    w = limit / cells
    mids = np.concatenate([[0.0], (np.arange(cells) + 0.5) * w])
    edges = np.arange(cells + 1) * w
    sd = np.sqrt(2.0 * n)
    dist = stats.ncx2(n, noncentrality) if noncentrality > 0 else stats.chi2(n)
    Q = np.empty((cells + 1, cells + 1))
    for i, x in enumerate(mids):
        F = dist.cdf(n + sd * (edges - x + drift))
        Q[i, 0] = F[0]
        Q[i, 1:] = np.diff(F)
    return float(np.linalg.solve(np.eye(cells + 1) - Q, np.ones(cells + 1))[0])


def alarm_rate(
    n: int,
    drift: float = tracking.CUSUM_DRIFT,
    limit: float = tracking.CUSUM_LIMIT,
    cells: int = 600,
) -> float:
    """False alarms per step of the CUSUM with n ranges a step (1 / ARL0)."""
    return 1.0 / _chain(n, drift, limit, 0.0, cells)


def detection_steps(
    n: int,
    noncentrality: float,
    drift: float = tracking.CUSUM_DRIFT,
    limit: float = tracking.CUSUM_LIMIT,
    cells: int = 600,
) -> float:
    """Mean steps to an alarm when the cost is noncentral chi-square(n, noncentrality): a
    bias of b range standard deviations on each of n ranges is noncentrality ~ n b^2."""
    return _chain(n, drift, limit, noncentrality, cells)


def filter_costs(
    chains: int, steps: int, n: int = 3, seed: int = 0, params: Params | None = None
) -> np.ndarray:
    """(steps, chains) update costs of the tracking filter on `chains` independent agents,
    each with n anchors at random in a 20 m square and a true position in its middle
    that walks with the motion noise; the ranges are exact log-normal (the channel's model,
    S = params.range_sd_factor). The first 20 steps (the prior's transient) are dropped."""
    p = params or Params()
    S, q = p.range_sd_factor, p.sigma_tr
    g = np.random.default_rng(seed)
    ref = g.uniform(-10.0, 10.0, (chains, n, 2))
    truth = g.uniform(-3.0, 3.0, (chains, 2))
    x = truth + q * g.standard_normal((chains, 2))
    P = np.broadcast_to(q * q * np.eye(2), (chains, 2, 2)).copy()
    out = np.empty((steps, chains))
    zeros, mask = np.zeros((chains, n)), np.ones((chains, n), dtype=bool)
    moving = np.ones(chains, dtype=bool)
    for t in range(steps + 20):
        truth = truth + q * g.standard_normal((chains, 2))
        rho = np.sqrt(((truth[:, None, :] - ref) ** 2).sum(-1))
        d = rho * np.exp(S * g.standard_normal((chains, n)))
        P_pred = tracking.predict_cov(P, moving, q)
        x, P, cost, _ = tracking.map_update(ref, zeros, d, mask, x, P_pred, S)
        if t >= 20:
            out[t - 20] = cost
    return out


def count_alarms(
    costs: np.ndarray,
    n: int,
    drift: float = tracking.CUSUM_DRIFT,
    limit: float = tracking.CUSUM_LIMIT,
) -> int:
    """Alarms of the CUSUM over (steps, chains) costs, reset to 0 after each (the restart)."""
    c = np.zeros(costs.shape[1])
    nn = np.full(costs.shape[1], float(n))
    alarms = 0
    for row in costs:
        c = tracking.cusum(c, row, nn, drift)
        hit = ~(c <= limit)
        alarms += int(hit.sum())
        c = np.where(hit, 0.0, c)
    return alarms
