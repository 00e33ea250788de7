"""What K costs on a 32-agent swarm (`swarm-32`, every agent hears every other).

For K = 2, 4, 8 against the full network (K = 0, the paper): the angle between the
K-bounded and the full-network IS (CRB) gradient on the same observations (every 10th step
of the full mission, every agent), and each K's own mission: steps, mean and minimum CRB.
Usage: python benchmarks/bench_neighbours.py [--zis 0.3] [--seed 1]
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from agent import brain
from isapf import engine, scenario
from isapf.options import Options


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--zis", type=float, default=0.3)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    scen = scenario.load("swarm-32")
    na = len(scen.agents)
    log: list[tuple[brain.Obs, brain.AgentState]] = []

    def keep(obs: brain.Obs, st: brain.AgentState) -> None:
        if obs.step % 10 == 0:
            log.append((obs, st))

    full = engine.simulate(scen, Options(), [a.seed], [a.zis], on_observe=keep)[0]
    ks = (2, 4, 8)
    angles: dict[int, list[float]] = {k: [] for k in ks}
    for obs, st in log:
        cfg0 = engine.agent_config(scen, Options(), np.array([a.zis]), (1, na), np.arange(na))
        _, r0 = brain.step(cfg0, st, obs)
        moving = ~r0.done[0]
        for k in ks:
            cfg = replace(cfg0, neighbours=k)
            _, rk = brain.step(cfg, st, obs)
            f0, fk = r0.f_is[0][moving], rk.f_is[0][moving]
            c = (f0 * fk).sum(-1) / np.maximum(
                np.linalg.norm(f0, axis=-1) * np.linalg.norm(fk, axis=-1), 1e-300
            )
            angles[k] += np.degrees(np.arccos(np.clip(c, -1.0, 1.0))).tolist()
    print(f"swarm-32, z_is = {a.zis}, seed {a.seed}; angles over {len(log)} steps x agents\n")
    print("| K | gradient angle to K=0: median / 90th pct / max | steps | completed |"
          " mean CRB (m) | min CRB (m) |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    print(f"| all (0) | - | {full.steps} | {full.completed} | {full.crb.mean():.4f} |"
          f" {full.crb.min():.4f} |")  # fmt: skip
    for k in ks:
        r = engine.simulate(scen, Options(neighbours=k), [a.seed], [a.zis])[0]
        x = np.array(angles[k])
        print(
            f"| {k} | {np.median(x):.1f} / {np.percentile(x, 90):.1f} / {x.max():.1f} deg |"
            f" {r.steps} | {r.completed} | {r.crb.mean():.4f} | {r.crb.min():.4f} |"
        )


if __name__ == "__main__":
    main()
