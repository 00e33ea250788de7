"""The tracking filter's restart test: its false-alarm rate per step, measured three ways.

1. the CUSUM's Markov chain over chi-square(n) increments (`filter_study.alarm_rate`), at the
   constants of isapf/tracking.py and at the former limit 12, with its detection delays;
2. Monte Carlo of the filter's own update cost (`filter_study.filter_costs`), alarms counted
   with the restart's reset;
3. in missions: fault-free `--filter ekf --adapt-is` runs of both scenarios, their
   `filter_restarts` over their agent-steps (0 restarts in N: the rate is below 3 / N at
   95 %).

Prints markdown tables (REPRODUCTION.md section 7).

    python scripts/cusum_false_alarm.py [--chains 1000] [--steps 1000] [--runs 100]
        [--parts chain,mc,missions] [--limit 25]
"""

from __future__ import annotations

import argparse

import numpy as np

from isapf import engine, filter_study, tracking
from isapf.options import Options
from isapf.scenario import load

OLD_LIMIT = 12.0


def chain_table() -> None:
    print(f"CUSUM drift {tracking.CUSUM_DRIFT}, limit {tracking.CUSUM_LIMIT} (former: 12)\n")
    print("| ranges n | false alarms / step | former | steps to catch 1 sd | 3 sd | kidnap |")
    print("|---|---|---|---|---|---|")
    for n in range(1, 7):
        new = filter_study.alarm_rate(n)
        old = filter_study.alarm_rate(n, tracking.CUSUM_DRIFT, OLD_LIMIT)
        d1, d3, dk = (filter_study.detection_steps(n, n * b * b) for b in (1.0, 3.0, 100.0))
        print(f"| {n} | {new:.1e} | {old:.1e} | {d1:.1f} | {d3:.1f} | {dk:.1f} |")


def monte_carlo(chains: int, steps: int, seed: int) -> None:
    costs = filter_study.filter_costs(chains, steps, 3, seed=seed)
    N = costs.size
    print(f"\nMonte Carlo of the filter's cost, 3 anchors: {N:.1e} agent-steps, mean "
          f"{costs.mean():.4f} (chi-square(3): 3), variance {costs.var():.3f} (6)\n")  # fmt: skip
    print("| limit | alarms | per step | chain |")
    print("|---|---|---|---|")
    for lim in (OLD_LIMIT, 16.0, 20.0, tracking.CUSUM_LIMIT):
        a = filter_study.count_alarms(costs, 3, tracking.CUSUM_DRIFT, lim)
        rate = f"{a / N:.1e}" if a else f"0 (< {3 / N:.1e})"
        chain = filter_study.alarm_rate(3, tracking.CUSUM_DRIFT, lim)
        print(f"| {lim:g} | {a} | {rate} | {chain:.1e} |")


def missions(runs: int) -> None:
    print(f"\nFault-free missions, --filter ekf --adapt-is, {runs} seeds a cell, CUSUM limit "
          f"{tracking.CUSUM_LIMIT:g}\n")  # fmt: skip
    print("| scenario | start_sigma | z_is | restarts | agent-steps | per step |")
    print("|---|---|---|---|---|---|")
    total = steps = 0
    for name in ("noncollaborative", "collaborative"):
        scen = load(name)
        for ss in (0.0, 1.0):
            opts = Options(filter="ekf", adapt_is=True, start_sigma=ss)
            for z in (0.0, 0.9):
                res = engine.simulate(scen, opts, list(range(runs)), [z] * runs)
                fr = sum(int(np.sum(r.filter_restarts)) for r in res)
                n = sum(int(np.sum(r.agent_steps)) for r in res)
                rate = f"{fr / n:.1e}" if fr else f"0 (< {3 / n:.1e})"
                print(f"| {name} | {ss:g} | {z:g} | {fr} | {n} | {rate} |")
                total, steps = total + fr, steps + n
    rate = f"{total / steps:.1e}" if total else f"0 (< {3 / steps:.1e})"
    print(f"| all | | | {total} | {steps} | {rate} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chains", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument(
        "--parts", default="chain,mc,missions", help="which of chain, mc, missions to run"
    )
    ap.add_argument(
        "--limit",
        type=float,
        default=tracking.CUSUM_LIMIT,
        help="the CUSUM limit the missions run with (e.g. 12, the former one)",
    )
    a = ap.parse_args()
    tracking.CUSUM_LIMIT = a.limit  # the brain reads it at each step
    parts = set(a.parts.split(","))
    if "chain" in parts:
        chain_table()
    if "mc" in parts:
        monte_carlo(a.chains, a.steps, a.seed)
    if "missions" in parts:
        missions(a.runs)


if __name__ == "__main__":
    main()
