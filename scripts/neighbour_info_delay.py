"""How much a neighbour's one-step-late anchor information costs the IS direction.

In a distributed swarm a neighbour's anchor information reaches an agent a step late: the
neighbour computed it at its previous estimate with its previous step's heard set. This
script runs the collaborative scenario with true positions (so that only the information's
age differs from the full network) and, per agent and step where the IS force acts, the
angle between the force the agent used and minus the full-network exact CRB gradient at the
true positions; with `--neighbour-info reported` (the swarm's view) and `current` (recomputed
with this step's links, in process). Prints a markdown table (REPRODUCTION.md section 7).

    python scripts/neighbour_info_delay.py [--zis 0.4] [--seeds 1 2 3]
"""

from __future__ import annotations

import argparse

import numpy as np

from isapf import engine
from isapf.metrics import is_angles
from isapf.options import Options
from isapf.scenario import load


def angles(scen_name: str, zis: float, seed: int, info: str) -> np.ndarray:
    scen = load(scen_name)
    opts = Options(positions="true", neighbour_info=info)
    (r,) = engine.simulate(scen, opts, [seed], [zis], record=True)
    assert r.record is not None
    return is_angles(scen, opts, r.record, r.truth)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="collaborative")
    ap.add_argument("--zis", type=float, default=0.4)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    a = ap.parse_args()
    print("| neighbour info | seed | agent-steps | > 20 deg | median deg | max deg |")
    print("|---|---|---|---|---|---|")
    for info in ("reported", "current"):
        for s in a.seeds:
            x = angles(a.scenario, a.zis, s, info)
            print(
                f"| {info} | {s} | {x.size} | {int((x > 20).sum())} | "
                f"{np.median(x):.2f} | {x.max():.2f} |"
            )


if __name__ == "__main__":
    main()
