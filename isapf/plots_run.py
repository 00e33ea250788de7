"""The figures of one run: paths, CRB, RMSE and forces along the mission, marked with the
waypoints reached and the faults applied (the paper's Figs. 3 and 5 for one run).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from isapf.plots_base import (
    FORCE_COLORS,
    _agent_color,
    _draw_map,
    _figure,
    _info,
    _legend,
    _map_axes,
    _save,
    _scenario_dict,
    _title,
    many,
)
from isapf.record import RunRecord, waypoint_label


def arrivals(rec: RunRecord) -> list[tuple[int, int, int]]:
    """(step, agent slot, waypoint index) at which each waypoint was reached (wp increments)."""
    out = []
    for k in range(len(rec.agent_ids)):
        w = rec.wp[:, k]
        ok = np.flatnonzero(~np.isnan(w))
        prev = 0.0
        for s in ok:
            if w[s] > prev:
                for i in range(int(prev), int(w[s])):
                    out.append((int(s), k, i))
                prev = w[s]
    return sorted(out)


def fault_intervals(rec: RunRecord) -> list[tuple[int, int, str]]:
    """(start step, end step, label) of faults from fault_start / fault_end events."""
    open_: dict[str, tuple[int, str]] = {}
    out = []
    last = max(rec.steps, 0)
    for e in rec.events:
        dd = e.get("detail")
        d: dict[str, Any] = dd if isinstance(dd, dict) else {}
        fid = str(d.get("id", d.get("kind", e.get("node", "?"))))
        label = str(d.get("kind") or fid)
        if e.get("kind") == "fault_start":
            open_[fid] = (int(e.get("step", 0)), label)
        elif e.get("kind") == "fault_end" and fid in open_:
            s, lab = open_.pop(fid)
            out.append((s, int(e.get("step", s)), lab))
    out.extend((s, last, lab) for s, lab in open_.values())
    return sorted(out)


def _node_marks(rec: RunRecord) -> list[tuple[int, str, str]]:
    return [
        (int(e.get("step", 0)), str(e["kind"]), str(e.get("node", "")))
        for e in rec.events
        if e.get("kind") in ("node_lost", "node_recovered")
    ]


def _decorate_time(ax: Any, rec: RunRecord, *, letters: bool = True) -> None:
    """Shade faults, mark node loss/recovery, and mark waypoint arrivals with their letters."""
    from matplotlib.transforms import blended_transform_factory

    tr = blended_transform_factory(ax.transData, ax.transAxes)
    for i, (s, e, lab) in enumerate(fault_intervals(rec)):
        ax.axvspan(s, max(e, s + 0.5), color="tab:orange", alpha=0.15, lw=0, zorder=0)
        ax.text(s, 0.02 + 0.06 * (i % 3), f"fault: {lab}", transform=tr, fontsize=7, color="C1")
    seen = set()
    for s, kind, node in _node_marks(rec):
        col = "tab:red" if kind == "node_lost" else "tab:green"
        mark: str | None = None if kind in seen else kind.replace("_", " ")
        seen.add(kind)
        ax.axvline(s, color=col, ls=":", lw=1.2, label=mark, zorder=1)
        ax.text(s, 0.9, f" {node}", transform=tr, fontsize=7, color=col, rotation=90, va="top")
    if letters and not many(len(rec.agent_ids)):  # a swarm's arrivals would hide the plot
        labelled: set[int] = set()
        for s, k, i in arrivals(rec):
            c = _agent_color(k)
            arr: str | None = None
            if len(rec.agent_ids) > 1 and k not in labelled:
                arr = f"{rec.agent_ids[k]} reaches a waypoint"
                labelled.add(k)
            ax.axvline(s, color=c, ls="--", lw=0.8, alpha=0.7, zorder=1, label=arr)
            ax.text(
                s,
                1.0,
                waypoint_label(i),
                transform=tr,
                ha="center",
                va="bottom",
                fontsize=9,
                fontweight="bold",
                color=c,
            )


def _log_if_wide(ax: Any, *series: np.ndarray) -> None:
    vals = np.concatenate([np.asarray(s, float).ravel() for s in series if s is not None])
    vals = vals[np.isfinite(vals) & (vals > 0)]
    if vals.size and vals.max() / vals.min() > 30:
        ax.set_yscale("log")


def run_rmse(rec: RunRecord) -> tuple[np.ndarray, str]:
    """The recorded RMSE (metrics topic) or, without one, this run's per-step error."""
    if rec.rmse is not None and np.isfinite(rec.rmse).any():
        return rec.rmse, "RMSE (recorded)"
    err2 = ((rec.truth - rec.est) ** 2).sum(axis=-1)
    na = max(err2.shape[-1], 1)
    return np.sqrt(err2.sum(axis=-1) / na), "error of this run sqrt(mean_k |p - p_hat|^2)"


def _error_axes(ax: Any, rec: RunRecord, title: str, legend_loc: str) -> None:
    """An error-along-the-mission panel: faults, losses and arrivals marked, labels, legend."""
    _decorate_time(ax, rec)
    ax.set_xlabel("step")
    ax.set_ylabel("RMS position error [m]")
    ax.grid(True, alpha=0.3)
    _legend(ax, ax, loc=legend_loc, fontsize=8)
    ax.set_title(title, fontsize=10, pad=14)


# -- one run --------------------------------------------------------------------------------


def plot_paths(rec: RunRecord, out: Path) -> Path:
    """paths.png: true path (solid) and estimated path (thin, dashed) of every agent on the map."""
    info = _info(rec)
    fig = _figure(8.5, 6.5)
    ax = fig.add_subplot()
    _draw_map(ax, _scenario_dict(rec))
    swarm = many(len(rec.agent_ids))
    for k, aid in enumerate(rec.agent_ids):
        c = _agent_color(k)
        est = None if swarm and k else "estimated (dashed)" if swarm else f"{aid} estimated"
        true = None if swarm and k else "true (solid)" if swarm else f"{aid} true"
        ax.plot(rec.est[:, k, 0], rec.est[:, k, 1], ls="--", lw=0.7, color=c, alpha=0.7,
                label=est)  # fmt: skip
        ax.plot(rec.truth[:, k, 0], rec.truth[:, k, 1], lw=1.0 if swarm else 1.8, color=c,
                label=true)  # fmt: skip
    _map_axes(ax)
    _legend(fig, ax, loc="outside right upper", fontsize=8)
    ax.set_title(_title(info, "paths"), fontsize=10)
    return _save(fig, out / "paths.png")


def plot_crb(rec: RunRecord, out: Path) -> Path:
    """crb.png: the RMS CRB bound along the mission (and the RMSE if recorded), arrivals marked."""
    info = _info(rec)
    fig = _figure(8, 4.5)
    ax = fig.add_subplot()
    steps = np.arange(rec.T)
    ax.plot(steps, rec.crb, color="k", lw=1.5, label="CRB bound sqrt(tr(CRB)/Na)")
    series = [rec.crb]
    if rec.rmse is not None and np.isfinite(rec.rmse).any():
        ax.plot(steps, rec.rmse, color="tab:purple", lw=1.0, alpha=0.8, label="RMSE (recorded)")
        series.append(rec.rmse)
    _log_if_wide(ax, *series)
    _error_axes(ax, rec, _title(info, "CRB along the mission"), legend_loc="best")
    return _save(fig, out / "crb.png")


def plot_rmse(rec: RunRecord, out: Path) -> Path:
    """rmse.png: the localization error along the mission, with the CRB bound for reference."""
    info = _info(rec)
    fig = _figure(8, 4.5)
    ax = fig.add_subplot()
    steps = np.arange(rec.T)
    rmse, label = run_rmse(rec)
    err = np.sqrt(((rec.truth - rec.est) ** 2).sum(axis=-1))
    if many(len(rec.agent_ids)):
        _band(ax, steps, err, "tab:blue", f"|p - p_hat| of the {len(rec.agent_ids)} agents")
    elif len(rec.agent_ids) > 1:
        for k, aid in enumerate(rec.agent_ids):
            ax.plot(steps, err[:, k], lw=0.6, alpha=0.6, color=_agent_color(k),
                    label=f"{aid} |p - p_hat|")  # fmt: skip
    ax.plot(steps, rmse, color="tab:purple", lw=1.2, label=label)
    ax.plot(steps, rec.crb, color="k", ls=":", lw=1.2, label="CRB bound")
    _log_if_wide(ax, rmse, rec.crb)
    _error_axes(ax, rec, _title(info, "localization error along the mission"), "upper right")
    return _save(fig, out / "rmse.png")


def _band(ax: Any, steps: np.ndarray, v: np.ndarray, color: Any, label: str) -> None:
    """The median over agents (columns of v) and its 10-90 % band (NaN = not recorded)."""
    import warnings

    with warnings.catch_warnings():  # a step no agent recorded is a gap, not a warning
        warnings.simplefilter("ignore", RuntimeWarning)
        lo, mid, hi = np.nanpercentile(v, [10, 50, 90], axis=1)
    ax.fill_between(steps, lo, hi, color=color, alpha=0.2, lw=0, label=f"{label}: 10-90 %")
    ax.plot(steps, mid, color=color, lw=1.0, label=f"{label}: median")


def plot_forces(rec: RunRecord, out: Path) -> Path:
    """forces.png: |f_a|, |f_r|, |f_is| along the mission, one panel per agent (a swarm: one
    panel, each force's median over the agents and its 10-90 % band)."""
    info = _info(rec)
    if many(len(rec.agent_ids)):
        fig = _figure(8, 4.5)
        ax = fig.add_subplot()
        steps = np.arange(rec.T)
        for key, arr, name in (
            ("a", rec.f_a, "attractive |f_a|"),
            ("r", rec.f_r, "repulsive |f_r|"),
            ("is", rec.f_is, "information-seeking |f_is|"),
        ):
            _band(ax, steps, np.hypot(arr[..., 0], arr[..., 1]), FORCE_COLORS[key], name)
        _decorate_time(ax, rec)
        ax.set_xlabel("step")
        ax.set_ylabel("force magnitude")
        ax.grid(True, alpha=0.3)
        _legend(ax, ax, loc="upper right", fontsize=8)
        ax.set_title(_title(info, f"IS-APF forces over {len(rec.agent_ids)} agents"), fontsize=10)
        return _save(fig, out / "forces.png")
    na = max(len(rec.agent_ids), 1)
    fig = _figure(8, 2.6 * na + 0.8)
    axes = fig.subplots(na, 1, sharex=True, squeeze=False)[:, 0]
    steps = np.arange(rec.T)
    for k, ax in enumerate(axes):
        if k < len(rec.agent_ids):
            for key, arr, name in (
                ("a", rec.f_a, "attractive |f_a|"),
                ("r", rec.f_r, "repulsive |f_r|"),
                ("is", rec.f_is, "information-seeking |f_is|"),
            ):
                ax.plot(steps, np.hypot(arr[:, k, 0], arr[:, k, 1]), lw=1.0,
                        color=FORCE_COLORS[key], label=name)  # fmt: skip
            ax.set_title(rec.agent_ids[k], fontsize=9, loc="left", pad=14)
        _decorate_time(ax, rec)
        ax.set_ylabel("force magnitude")
        ax.grid(True, alpha=0.3)
        _legend(ax, ax, loc="upper right", fontsize=8)
    axes[-1].set_xlabel("step")
    fig.suptitle(_title(info, "IS-APF forces"), fontsize=10)
    return _save(fig, out / "forces.png")
