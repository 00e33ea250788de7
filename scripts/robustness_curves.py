"""Robustness curves: completion, reach error and the estimate's RMS against bursty link loss.

Every link of the scenario loses its beacons in Gilbert-Elliott bursts for the whole mission
(`bursty_loss`, examples/faults/bursty.toml: bad with p_good_bad, good again with
p_bad_good = 0.2, i.e. bursts of 5 steps on average, all lost when bad, none when good), the
mean loss fraction p_good_bad / (p_good_bad + 0.2) from 0 to 50 %, swept as a grid axis
(`--grid fault.p_good_bad=...`). Two methods: the paper's, and `--filter ekf --adapt-is`.
Writes two sweep directories under --out (their rows reproduce alone with `isapf run`),
prints a markdown table and draws DIR/robustness.png (REPRODUCTION.md section 7).

    python scripts/robustness_curves.py [--scenario noncollaborative] [--zis 0.3]
        [--runs 100] [--jobs 1] [--out runs/robustness]
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from isapf.grid import clean
from isapf.options import Options
from isapf.sweep import run_sweep

P_BAD_GOOD = 0.2
LOSSES = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)
METHODS = {
    "paper": Options(),
    "ekf + adapt-is": Options(filter="ekf", adapt_is=True),
}
PLAN = """# bursty_loss on every link for the whole mission (scripts/robustness_curves.py sets
# p_good_bad per cell: the mean loss is p_good_bad / (p_good_bad + p_bad_good)).
#   isapf run collaborative --faults THIS_FILE
[[faults]]
id = "bursty"
kind = "bursty_loss"
p_good_bad = 0.1
p_bad_good = {pbg}
loss_good = 0.0
loss_bad = 1.0
step = 0
"""


def p_good_bad(loss: float) -> float:
    """The G->B probability whose stationary bad fraction (all lost when bad) is `loss`."""
    return clean(P_BAD_GOOD * loss / (1.0 - loss))


def curves(scenario: str, zis: float, runs: int, jobs: int, out: Path) -> list[dict[str, Any]]:
    out.mkdir(parents=True, exist_ok=True)
    plan = out / "bursty_mission.toml"
    plan.write_text(PLAN.format(pbg=P_BAD_GOOD))
    pgb = [p_good_bad(x) for x in LOSSES]
    rows = []
    for name, opts in METHODS.items():
        d = out / name.replace(" + ", "-").replace(" ", "-")
        s = run_sweep(
            scenario, [zis], runs, ["estimated"], jobs=jobs, out_dir=d, resume=d.exists(),
            options=opts, grid={"faults": [str(plan)], "fault.p_good_bad": pgb},
            plots=False, progress=False,
        )  # fmt: skip
        for r in s["rows"]:
            g = r["fault.p_good_bad"]
            rows.append({"method": name, "loss": g / (g + P_BAD_GOOD), **r})
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| method | mean loss | completed [95 % CI] | reach error median / p95 m | "
        "est. error RMS median m | filter restarts |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        ci = r.get("completed_ci95") or [float("nan")] * 2

        def m(k: str, r: dict[str, Any] = r) -> str:
            return "-" if r.get(k) is None else f"{r[k]:.3f}"

        lines.append(
            f"| {r['method']} | {r['loss']:.0%} | {r['completed_frac']:.2f} [{ci[0]:.2f}, "
            f"{ci[1]:.2f}] | {m('reach_error_median')} / {m('reach_error_p95')} | "
            f"{m('est_rms_median')} | {r.get('filter_restarts')} |"
        )
    return "\n".join(lines)


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    for name in METHODS:
        rs = sorted((r for r in rows if r["method"] == name), key=lambda r: r["loss"])
        x = [100 * r["loss"] for r in rs]
        ax[0].plot(x, [r["completed_frac"] for r in rs], "o-", label=name)
        ax[1].plot(x, [r["reach_error_median"] for r in rs], "o-", label=f"{name}: median")
        ax[1].plot(x, [r["reach_error_p95"] for r in rs], "s--", label=f"{name}: p95")
        ax[2].plot(x, [r["est_rms_median"] for r in rs], "o-", label=name)
    for a, t in zip(ax, ("completed", "reach error (m)", "estimate RMS error (m)"), strict=True):
        a.set_xlabel("mean link loss (%)")
        a.set_title(t)
        a.grid(alpha=0.3)
    ax[0].set_ylim(0.0, 1.05)
    ax[1].set_yscale("log")
    ax[2].set_yscale("log")
    ax[0].legend(fontsize=8)
    ax[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="noncollaborative")
    ap.add_argument("--zis", type=float, default=0.3)
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--out", default="runs/robustness")
    a = ap.parse_args()
    out = Path(a.out)
    rows = curves(a.scenario, a.zis, a.runs, a.jobs, out)
    plot(rows, out / "robustness.png")
    print(f"{a.scenario}, z_is {a.zis:g}, {a.runs} runs a point\n")
    print(table(rows))
    print(f"\n-> {out / 'robustness.png'}")


if __name__ == "__main__":
    main()
