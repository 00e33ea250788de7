"""The plots of a sweep (from its sweep.json): steps, minimum CRB and completion vs z_is.

One line per combination of the grid's other axes (the Fig. 4 colours when only the
positions mode varies). Steps are those of the *completed* missions (mean, t 95 % interval)
with the Kaplan-Meier median as a hollow marker; a cell where missions were capped is
marked with an x and its capped count; completion carries its Wilson 95 % interval.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from isapf.grid import SweepError

FIG4_FILE = "fig4_steps.png"
CRB_FILE = "crb_min.png"
COMPLETION_FILE = "completion.png"
#: Colours of the paper's Fig. 4: true positions blue, estimated positions orange.
COLOURS = {"true": "tab:blue", "estimated": "tab:orange"}


def series(rows: list[dict[str, Any]], grid: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """Rows grouped by the values of the axes but zis that vary (label -> rows by zis)."""
    names = [n for n in ("positions", *grid) if len({repr(r.get(n)) for r in rows}) > 1]
    out: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        label = ", ".join(f"{n}={r.get(n)}" for n in names if n in r)
        if names in (["positions"], []):
            label = f"{r['positions']} positions"
        out.setdefault(label, []).append(r)
    return {k: sorted(v, key=lambda r: r["zis"]) for k, v in out.items()}


def _ci(r: dict[str, Any], key: str) -> tuple[float | None, tuple[float, float] | None]:
    """(value, (lower, upper) error bar lengths) of a row's statistic, old layouts too."""
    s = r.get(key)
    if key == "completed_frac":
        v = r.get("completed_frac")
        ci = r.get("completed_ci95")
    elif isinstance(s, dict):
        v, ci = s.get("mean"), s.get("ci95")
    else:
        v, ci = (
            {"steps_completed": r.get("steps_mean"), "crb_min": r.get("crb_min_mean")}.get(key),
            None,
        )
    if v is None:
        return None, None
    return v, None if ci is None else (v - ci[0], ci[1] - v)


def plot(summary: dict[str, Any], out_dir: Path) -> list[Path]:
    """The three PNGs of a sweep into out_dir."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = summary["rows"]
    groups = series(rows, summary.get("grid", {}))
    zs = sorted({r["zis"] for r in rows})
    dz = (min(np.diff(zs)) if len(zs) > 1 else 0.1) * 0.6 / max(1, len(groups))
    paths = []
    for fname, key, ylabel in (
        (FIG4_FILE, "steps_completed", "mission steps of completed missions (mean, 95 % CI)"),
        (CRB_FILE, "crb_min", "min RMS CRB along the path, m (mean, 95 % CI)"),
        (COMPLETION_FILE, "completed_frac", "missions completed (fraction, Wilson 95 % CI)"),
    ):
        fig, ax = plt.subplots(figsize=(7.0, 4.4))
        marked = False
        for j, (label, rs) in enumerate(groups.items()):
            colour = COLOURS.get(label.split()[0]) if len(groups) <= 2 else f"C{j % 10}"
            pts = [(r, *_ci(r, key)) for r in rs]
            pts = [p for p in pts if p[1] is not None]
            if not pts:
                continue
            x = np.array([p[0]["zis"] for p in pts]) + (j - (len(groups) - 1) / 2) * dz
            y = np.array([p[1] for p in pts])
            err = np.array([p[2] if p[2] is not None else (0.0, 0.0) for p in pts]).T
            ax.errorbar(x, y, yerr=err, fmt="o-", capsize=3, color=colour, label=label, ms=4)
            if key == "steps_completed":
                km = [(xx, p[0].get("steps_km_median")) for xx, p in zip(x, pts)]
                km = [(xx, v) for xx, v in km if isinstance(v, int | float)]
                if km:
                    lab = "_" if j else "Kaplan-Meier median (capped censored)"
                    ax.plot(*zip(*km), "o", mfc="none", color=colour, ms=9, label=lab)
            capped = [(xx, yy, p[0].get("capped", 0)) for xx, yy, p in zip(x, y, pts)]
            capped = [c for c in capped if c[2]]
            for xx, yy, k in capped:
                ax.plot(xx, yy, "kx", ms=9, label="_" if marked else "cell with capped missions")
                ax.annotate(f"{k} capped", (xx, yy), fontsize=6, xytext=(3, 3),
                            textcoords="offset points")  # fmt: skip
                marked = True
        ax.set_xlabel("information-seeking weight $z_{is}$")
        ax.set_ylabel(ylabel, fontsize=9)
        ax.set_title(f"{summary['scenario']}: {summary.get('runs')} runs per point")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
        fig.tight_layout()
        path = out_dir / fname
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)
    return paths


def plot_sweep(out_dir: str | Path) -> list[Path]:
    """Redraw the plots of a finished sweep directory from its sweep.json."""
    out = Path(out_dir)
    try:
        summary = json.loads((out / "sweep.json").read_text())
    except (OSError, ValueError) as e:
        raise SweepError(f"{out / 'sweep.json'}: cannot read the sweep summary: {e}") from None
    return plot(summary, out)
