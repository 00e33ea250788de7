"""The tracking filter's consistency: the ANEES of `--filter ekf` in both scenarios, by blocks
of seeds, against the exact chi-square band (REPRODUCTION.md section 7 quotes this table;
tests/test_tracking.py::test_tracking_filter_is_consistent checks the same numbers).

For R runs of Na agents, the NEES averaged over the runs and agents at one step is, for a
consistent filter, chi-square(2 R Na) / (R Na); its 95 % band is the exact quantiles. The
ANEES is that average over the steps too (1 to 200, z_is 0).

    python scripts/anees.py [--runs 100] [--blocks 3] [--steps 200]
"""

from __future__ import annotations

import argparse

from isapf.filter_study import nees, nees_band

SCENARIOS = ("noncollaborative", "collaborative")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--blocks", type=int, default=3)
    ap.add_argument("--steps", type=int, default=200)
    a = ap.parse_args()
    print("| scenario | seeds | ANEES | per step min-max | 95 % band (exact chi-square) |")
    print("|---|---|---|---|---|")
    for name in SCENARIOS:
        for b in range(a.blocks):
            seeds = list(range(b * a.runs, (b + 1) * a.runs))
            ne = nees(name, seeds, a.steps)
            lo, hi = nees_band(ne.shape[0], ne.shape[2])
            per = ne.mean(axis=(0, 2))
            print(
                f"| {name} | {seeds[0]}-{seeds[-1]} | {ne.mean():.3f} | "
                f"{per.min():.2f}-{per.max():.2f} | [{lo:.3f}, {hi:.3f}] |"
            )


if __name__ == "__main__":
    main()
