"""Figures of runs and of the force fields (the paper's Figs. 2, 3, 5 and 6), as PNG files.

This module draws a run's set (`plot_run`, `make_plots`) and the figures of several runs
(`plot_compare`, `plot_paths_grid`); one run's figures are in `plots_run.py`, the force
fields in `plots_fields.py`, what they share in `plots_base.py` (all importable from here).
Matplotlib is imported inside the functions (Agg canvas, no pyplot state), so that importing
this module costs nothing in the agent and world processes. Every figure says what it shows
in its title (scenario, positions, gradient, z_is) and labels its axes in metres.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from isapf.plots_base import (
    _agent_color,
    _draw_map,
    _figure,
    _info,
    _legend,
    _map_axes,
    _options,
    _save,
    _scenario_dict,
    _title,
    _zis_text,
    png_size,
)
from isapf.plots_fields import (
    force_fields,
    force_grid,
)
from isapf.plots_run import (
    _log_if_wide,
    arrivals,
    fault_intervals,
    plot_crb,
    plot_forces,
    plot_paths,
    plot_rmse,
    run_rmse,
)
from isapf.record import read_run
from isapf.scenario import from_dict

log = logging.getLogger("isapf.plots")

#: The run's force-field figure (Fig. 2) is drawn for swarms of at most this many agents.
FIELDS_MAX_AGENTS = 16


def plot_run(run_dir: str | Path, out_dir: str | Path | None = None) -> list[Path]:
    """paths.png, crb.png, rmse.png and forces.png of one run (directory or .mcap path)."""
    rec = read_run(run_dir)
    out = Path(out_dir) if out_dir is not None else rec.path.parent
    made = [plot_paths(rec, out), plot_crb(rec, out), plot_rmse(rec, out), plot_forces(rec, out)]
    scen = (rec.meta or {}).get("scenario")
    if isinstance(scen, dict) and len(rec.agent_ids) > FIELDS_MAX_AGENTS:
        log.info(
            "force fields not drawn for %d agents (at most %d: the figure needs a Fisher matrix "
            "over the whole swarm at each of its grid points)",
            len(rec.agent_ids),
            FIELDS_MAX_AGENTS,
        )
    elif isinstance(scen, dict):  # the paper's Fig. 2 for this run's scenario and options
        try:
            info = _info(rec)
            made.append(
                force_fields(
                    from_dict(scen, where="recording"),
                    out / "force_fields.png",
                    z_is=info["zis"] if info["zis"] else 0.5,
                    options=_options(rec),
                )
            )
        except Exception as e:  # a field plot must never cost the other plots
            log.warning("force fields of %s not drawn: %s", run_dir, e)
    return made


# -- several runs ---------------------------------------------------------------------------


def _common(infos: list[dict[str, Any]], key: str) -> str:
    vals = {str(i[key]) for i in infos}
    return vals.pop() if len(vals) == 1 else "mixed"


def plot_compare(run_dirs: Sequence[str | Path], out_path: str | Path, what: str = "paths") -> Path:
    """Overlay runs (e.g. z_is 0, 0.3, 0.6, 0.9) with a legend per z_is: the paper's Figs. 3, 5, 6.

    what: "paths" (true paths on the map), "crb" (CRB along the mission) or "rmse".
    """
    if what not in ("paths", "crb", "rmse"):
        raise ValueError(f"what={what!r}: expected paths, crb or rmse")
    if not run_dirs:
        raise ValueError("plot_compare needs at least one run directory")
    recs = [read_run(d) for d in run_dirs]
    infos = [_info(r) for r in recs]
    order = sorted(range(len(recs)), key=lambda i: (infos[i]["zis"] is None, infos[i]["zis"] or 0))
    head = {
        "scenario": _common(infos, "scenario"),
        "positions": _common(infos, "positions"),
        "gradient": _common(infos, "gradient"),
    }
    # one legend entry per run: z_is, plus whatever else differs between the runs
    varying = [k for k in ("positions", "gradient", "scenario") if head[k] == "mixed"]
    labels = [", ".join([_zis_text(i["zis"]), *(str(i[k]) for k in varying)]) for i in infos]
    import matplotlib

    cmap = matplotlib.colormaps["viridis"]
    n = len(order)
    colors = {i: cmap(0.9 * j / max(n - 1, 1)) for j, i in enumerate(order)}
    if what == "paths":
        fig = _figure(8.5, 6.5)
        ax = fig.add_subplot()
        _draw_map(ax, _scenario_dict(recs[order[0]]))
        styles = ["-", "--", "-.", ":"]
        for i in order:
            r = recs[i]
            for k in range(len(r.agent_ids)):
                ax.plot(r.truth[:, k, 0], r.truth[:, k, 1], color=colors[i], lw=1.4,
                        ls=styles[k % len(styles)],
                        label=labels[i] if k == 0 else None)  # fmt: skip
        _map_axes(ax)
        ids = max((r.agent_ids for r in recs), key=len)
        if len(ids) > 1:
            for k, aid in enumerate(ids):
                ax.plot([], [], color="0.4", ls=styles[k % len(styles)], label=aid)
        _legend(fig, ax, loc="outside right upper", fontsize=8)
        ax.set_title(_title(head, "paths per z_is", zis=False), fontsize=10)
    else:
        fig = _figure(8, 4.5)
        ax = fig.add_subplot()
        series = []
        for i in order:
            r = recs[i]
            y = r.crb if what == "crb" else run_rmse(r)[0]
            series.append(y)
            ax.plot(np.arange(r.T), y, color=colors[i], lw=1.2, label=labels[i])
            hit = [st for st, _, _ in arrivals(r) if st < len(y)]
            ax.plot(hit, y[hit], "o", color=colors[i], ms=4, zorder=4)
        _log_if_wide(ax, *series)
        ax.set_xlabel("step")
        ax.set_ylabel(
            "CRB bound sqrt(tr(CRB)/Na) [m]" if what == "crb" else "RMS position error [m]"
        )
        ax.grid(True, alpha=0.3)
        ax.plot([], [], "o", color="0.4", ms=4, label="waypoint reached")
        _legend(ax, ax, loc="best", fontsize=8)
        label = "CRB along the mission" if what == "crb" else "RMSE along the mission"
        ax.set_title(_title(head, f"{label} per z_is", zis=False), fontsize=10)
    return _save(fig, Path(out_path))


__all__ = [
    "arrivals",
    "fault_intervals",
    "force_fields",
    "force_grid",
    "make_plots",
    "plot_compare",
    "plot_crb",
    "plot_forces",
    "plot_paths",
    "plot_paths_grid",
    "plot_rmse",
    "plot_run",
    "png_size",
    "run_rmse",
]


def plot_paths_grid(
    run_dirs: Sequence[str | Path],
    out_path: str | Path,
    *,
    ncols: int = 2,
    titles: Sequence[str] | None = None,
    suptitle: str | None = None,
) -> Path:
    """Several runs side by side, one map panel each (the paper's Fig. 6: rows true and
    estimated positions, columns z_is): every agent's true path (solid) and estimate (thin,
    dashed), waypoints lettered. Panel titles default to positions, z_is and the outcome."""
    if not run_dirs:
        raise ValueError("plot_paths_grid needs at least one run directory")
    recs = [read_run(d) for d in run_dirs]
    n = len(recs)
    ncols = max(1, min(ncols, n))
    nrows = -(-n // ncols)
    fig = _figure(5.2 * ncols + 1.6, 4.6 * nrows + 0.6)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    pts = [r.truth.reshape(-1, 2) for r in recs]
    sc = _scenario_dict(recs[0])  # one extent: every run's path and the first run's map
    pts += [np.array(a["pos"], float).reshape(-1, 2) for a in sc.get("anchors", [])]
    for a in sc.get("agents", []):
        pts += [np.array([a["start"], *a["waypoints"]], float).reshape(-1, 2)]
    xy = np.concatenate(pts)
    xy = xy[np.isfinite(xy).all(axis=1)]
    lo, hi = xy.min(axis=0) - 2.0, xy.max(axis=0) + 2.0
    for i, ax in enumerate(axes.ravel()):
        if i >= n:
            ax.set_visible(False)
            continue
        rec = recs[i]
        info = _info(rec)
        _draw_map(ax, _scenario_dict(rec))
        for k, aid in enumerate(rec.agent_ids):
            c = _agent_color(k)
            if info["positions"] != "true":
                ax.plot(rec.est[:, k, 0], rec.est[:, k, 1], ls="--", lw=0.5, color=c, alpha=0.5,
                        label=f"{aid} estimated" if i == 0 else None)  # fmt: skip
            ax.plot(rec.truth[:, k, 0], rec.truth[:, k, 1], lw=1.5, color=c,
                    label=f"{aid} true" if i == 0 else None)  # fmt: skip
        _map_axes(ax, "box")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        if titles is not None and i < len(titles):
            t = titles[i]
        else:
            s = rec.summary or {}
            done = s.get("completed")
            t = (
                f"positions: {info['positions']}, {_zis_text(info['zis'])}\n"
                f"{s.get('steps', rec.steps)} steps"
                + ("" if done is None else (", completed" if done else ", NOT completed"))
            )
        ax.set_title(t, fontsize=9)
    handles, labels = [], []
    for ax in axes.ravel():
        h, lab = ax.get_legend_handles_labels()
        for hh, ll in zip(h, lab):
            if ll not in labels:
                handles.append(hh)
                labels.append(ll)
    if handles:
        fig.legend(handles, labels, loc="outside right upper", fontsize=8)
    infos = [_info(r) for r in recs]
    head = f"{_common(infos, 'scenario')}: paths (gradient: {_common(infos, 'gradient')})"
    fig.suptitle(suptitle or head, fontsize=11)
    return _save(fig, Path(out_path))


def make_plots(out: Path) -> list[Path]:
    """Plots of a run directory; a plotting failure is logged, never loses the run."""
    try:
        return plot_run(out)
    except Exception as e:  # the record and summary are already safe on disk
        log.warning("plots failed for %s: %s", out, e)
        return []
