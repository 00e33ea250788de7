"""Figures of runs and of the force fields (the paper's Figs. 2, 3, 5 and 6), as PNG files.

Matplotlib is imported inside the functions (Agg canvas, no pyplot state), so that importing
this module costs nothing in the agent and world processes. Every figure says what it shows
in its title (scenario, positions, gradient, z_is) and labels its axes in metres.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from agent import brain as agent_brain
from isapf import controller, fisher
from isapf.options import Options
from isapf.record import PALETTE, RunRecord, read_run, waypoint_label
from isapf.scenario import Scenario, from_dict, load

log = logging.getLogger("isapf.plots")

#: Colours of the three forces (the paper's Fig. 2).
FORCE_COLORS = {"a": "tab:red", "r": "tab:green", "is": "tab:blue"}
DPI = 110


# -- helpers --------------------------------------------------------------------------------


def _figure(w: float, h: float) -> Any:
    """A matplotlib Figure (Agg, no pyplot state)."""
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), dpi=DPI, layout="constrained")


def _save(fig: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


def _options(rec: RunRecord) -> Options:
    """The run's options (from its metadata; the defaults where it has none)."""
    o = (rec.meta or {}).get("options")
    return Options.from_dict(o) if isinstance(o, dict) else Options()


def _info(rec: RunRecord) -> dict[str, Any]:
    """Scenario name, z_is, positions and gradient of a run (summary.json, else metadata)."""
    s = rec.summary or {}
    m = rec.meta or {}
    o, sc = m.get("options"), m.get("scenario")
    opts: dict[str, Any] = o if isinstance(o, dict) else {}
    scen: dict[str, Any] = sc if isinstance(sc, dict) else {}
    zis = s.get("zis", m.get("zis", m.get("z_is")))
    if zis is None:
        zis = (scen.get("params") or {}).get("z_is")
    return {
        "scenario": s.get("scenario") or scen.get("name") or rec.path.parent.name,
        "zis": None if zis is None else float(zis),
        "positions": s.get("positions") or opts.get("positions") or "?",
        "gradient": s.get("gradient") or opts.get("gradient") or "?",
    }


def _zis_text(zis: float | None) -> str:
    return "z_is = ?" if zis is None else f"z_is = {zis:g}"


def _title(info: dict[str, Any], what: str, zis: bool = True) -> str:
    t = f"{info['scenario']}: {what}\npositions: {info['positions']}, gradient: {info['gradient']}"
    return t + (f", {_zis_text(info['zis'])}" if zis else "")


def _scenario_dict(rec: RunRecord) -> dict[str, Any]:
    """The scenario of a run: from the recording's metadata, else loaded by name."""
    scen = rec.meta.get("scenario")
    if isinstance(scen, dict):
        return scen
    name = (rec.summary or {}).get("scenario")
    if isinstance(name, str):
        try:
            return load(name).to_dict()
        except Exception:
            pass
    return {}


def _agent_color(k: int) -> tuple[float, float, float]:
    return PALETTE[k % len(PALETTE)]


def _draw_map(ax: Any, scen: dict[str, Any], *, waypoints: bool = True) -> None:
    """Anchors (triangles with ids), obstacles (discs), waypoints (lettered) and starts."""
    from matplotlib.patches import Circle

    for o in scen.get("obstacles", []) or []:
        ax.add_patch(
            Circle(
                tuple(o["pos"]),
                max(float(o.get("radius", 0.0)), 0.15),
                facecolor="0.6",
                edgecolor="0.3",
                alpha=0.6,
                zorder=1,
            )
        )
    anchors = scen.get("anchors", []) or []
    if anchors:
        xy = np.array([a["pos"] for a in anchors], dtype=float)
        ax.scatter(xy[:, 0], xy[:, 1], marker="^", s=110, c="k", zorder=5, label="anchors")
        for a in anchors:
            ax.annotate(
                str(a["id"]),
                a["pos"],
                xytext=(6, 6),
                textcoords="offset points",
                fontsize=9,
                zorder=6,
            )
    if not waypoints:
        return
    agents = scen.get("agents", []) or []
    for k, a in enumerate(agents):
        c = _agent_color(k)
        tag = f" ({a['id']})" if len(agents) > 1 else ""
        sx, sy = a["start"]
        ax.scatter([sx], [sy], marker="s", s=50, color=c, edgecolor="k", zorder=6)
        ax.annotate(
            "start" + tag, (sx, sy), xytext=(6, -12), textcoords="offset points", fontsize=8
        )
        for i, (x, y) in enumerate(a.get("waypoints", [])):
            ax.scatter([x], [y], marker="o", s=90, facecolor="white", edgecolor=c, lw=2, zorder=6)
            ax.annotate(
                waypoint_label(i),
                (x, y),
                xytext=(7, 5),
                textcoords="offset points",
                fontsize=11,
                fontweight="bold",
                color=c,
                zorder=7,
            )


def _legend(where: Any, axes: Any, **kw: Any) -> None:
    """A legend on `where` (an Axes or the Figure) if anything in `axes` has a label."""
    handles, labels = [], []
    for ax in axes if isinstance(axes, list | tuple) else [axes]:
        h, lab = ax.get_legend_handles_labels()
        handles += h
        labels += lab
    if handles:
        where.legend(handles, labels, **kw)


def _map_axes(ax: Any, adjustable: str = "datalim") -> None:
    ax.set_aspect("equal", adjustable=adjustable)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)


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
    if letters:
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
    for k, aid in enumerate(rec.agent_ids):
        c = _agent_color(k)
        ax.plot(rec.est[:, k, 0], rec.est[:, k, 1], ls="--", lw=0.7, color=c, alpha=0.7,
                label=f"{aid} estimated")  # fmt: skip
        ax.plot(rec.truth[:, k, 0], rec.truth[:, k, 1], lw=1.8, color=c, label=f"{aid} true")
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
    if len(rec.agent_ids) > 1:
        for k, aid in enumerate(rec.agent_ids):
            ax.plot(steps, err[:, k], lw=0.6, alpha=0.6, color=_agent_color(k),
                    label=f"{aid} |p - p_hat|")  # fmt: skip
    ax.plot(steps, rmse, color="tab:purple", lw=1.2, label=label)
    ax.plot(steps, rec.crb, color="k", ls=":", lw=1.2, label="CRB bound")
    _log_if_wide(ax, rmse, rec.crb)
    _error_axes(ax, rec, _title(info, "localization error along the mission"), "upper right")
    return _save(fig, out / "rmse.png")


def plot_forces(rec: RunRecord, out: Path) -> Path:
    """forces.png: |f_a|, |f_r|, |f_is| along the mission, one panel per agent."""
    info = _info(rec)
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


def plot_run(run_dir: str | Path, out_dir: str | Path | None = None) -> list[Path]:
    """paths.png, crb.png, rmse.png and forces.png of one run (directory or .mcap path)."""
    rec = read_run(run_dir)
    out = Path(out_dir) if out_dir is not None else rec.path.parent
    made = [plot_paths(rec, out), plot_crb(rec, out), plot_rmse(rec, out), plot_forces(rec, out)]
    scen = (rec.meta or {}).get("scenario")
    if isinstance(scen, dict):  # the paper's Fig. 2 for this run's scenario and options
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


# -- force fields (Fig. 2) ------------------------------------------------------------------


def _extent(scen: Any) -> tuple[float, float, float, float]:
    pts = [scen.anchor_positions(), scen.starts()]
    pts += [np.array(a.waypoints, dtype=float) for a in scen.agents]
    xy = np.concatenate([p.reshape(-1, 2) for p in pts])
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    for o in scen.obstacles:
        lo = np.minimum(lo, np.array(o.pos) - o.radius)
        hi = np.maximum(hi, np.array(o.pos) + o.radius)
    pad = np.maximum(0.1 * (hi - lo), 2.0)
    return (
        float(lo[0] - pad[0]),
        float(hi[0] + pad[0]),
        float(lo[1] - pad[1]),
        float(hi[1] + pad[1]),
    )


def force_grid(
    scen: Any,
    *,
    z_is: float = 0.5,
    waypoint_index: int = 0,
    grid: int = 40,
    gradient: str | None = None,
    objective: str | None = None,
    agent: str | None = None,
    options: Options | None = None,
) -> dict[str, np.ndarray]:
    """The three forces and the command on a grid for one agent going to one waypoint
    (others at their starts), from the agents' own force code (`agent.brain.forces`), so
    with the run's `options` (attraction, d_star, fade_is, u_max, prior_info; `gradient`
    and `objective` override theirs).

    Returns X, Y (grid, grid) (a point that falls on an anchor or another agent is moved by
    1 mm), f_a, f_r, f_is, u (grid, grid, 2) and crb (grid, grid): the RMS CRB bound with the
    agent at each grid point, m. The IS gradient is the exact one at the true positions,
    batched over all grid points (the same arithmetic as fisher.crb_gradient).
    """
    o = options or Options()
    if gradient is not None:
        o = replace(o, gradient=gradient)
    if objective is not None:
        o = replace(o, objective=objective)
    p = scen.params
    ids = scen.agent_ids
    k = 0 if agent is None else ids.index(agent)
    wps = scen.agents[k].waypoints
    if not 0 <= waypoint_index < len(wps):
        raise ValueError(f"waypoint_index={waypoint_index}: {ids[k]} has {len(wps)} waypoints")
    goal = np.array(wps[waypoint_index], dtype=float)
    x0, x1, y0, y1 = _extent(scen)
    X, Y = np.meshgrid(np.linspace(x0, x1, grid), np.linspace(y0, y1, grid))
    P = np.stack([X.ravel(), Y.ravel()], axis=-1)  # (G, 2)
    anchors = scen.anchor_positions()
    starts = scen.starts()
    others = np.delete(starts, k, axis=0)
    # A grid point on an anchor or another agent (d = 0) has no finite information: move it 1 mm.
    refs = np.concatenate([anchors, others])
    near = np.linalg.norm(P[:, None, :] - refs, axis=-1).min(axis=-1) < 1e-3
    P[near] += 1e-3
    X, Y = P[:, 0].reshape(X.shape), P[:, 1].reshape(Y.shape)

    A = np.broadcast_to(starts, (len(P), *starts.shape)).copy()  # (G, Na, 2)
    A[:, k] = P
    aa, gg = fisher.link_masks(A, anchors, p.sens_range)
    F = fisher.regularised(
        fisher.assemble(fisher.fim_blocks(A, anchors, aa, gg, p.gamma)), o.prior_info
    )
    Finv = fisher.inv_spd(F)

    def grad() -> np.ndarray:
        return fisher.gradient(A, anchors, aa, gg, Finv, p.gamma, o.gradient, o.objective)[:, k]

    obst, radii = scen.obstacle_arrays()
    dist = np.linalg.norm(goal - P, axis=-1)
    f_a, f_r, f_is = agent_brain.forces(
        p,
        o,
        P,
        goal,
        dist,
        [(others, np.ones(len(others), bool)), (anchors, np.ones(len(anchors), bool))],
        obst,
        radii,
        np.full(len(P), z_is),
        grad,
    )
    u = controller.command(f_a + f_r + f_is, p.mu, o.u_max)
    crb = np.sqrt(fisher.trace(Finv) / len(ids))
    shape = (grid, grid)
    return {
        "X": X,
        "Y": Y,
        "f_a": f_a.reshape(*shape, 2),
        "f_r": f_r.reshape(*shape, 2),
        "f_is": f_is.reshape(*shape, 2),
        "u": u.reshape(*shape, 2),
        "crb": crb.reshape(shape),
        "goal": goal,
        "agent": np.array(ids[k]),
    }


def force_fields(
    scenario: Any,
    out_path: str | Path,
    *,
    z_is: float = 0.5,
    waypoint_index: int = 0,
    grid: int = 40,
    gradient: str | None = None,
    objective: str | None = None,
    agent: str | None = None,
    options: Options | None = None,
) -> Path:
    """The paper's Fig. 2: attractive (red), repulsive (green) and information-seeking (blue)
    force fields, normalized arrows, for one agent going to one waypoint."""
    scen = scenario if isinstance(scenario, Scenario) else load(str(scenario))
    f = force_grid(
        scen,
        z_is=z_is,
        waypoint_index=waypoint_index,
        grid=grid,
        gradient=gradient,
        objective=objective,
        agent=agent,
        options=options,
    )
    gradient = gradient or (options or Options()).gradient
    X, Y = f["X"], f["Y"]
    cell = min(X[0, 1] - X[0, 0], Y[1, 0] - Y[0, 0]) if grid > 1 else 1.0
    sd = scen.to_dict()
    aid = str(f["agent"])
    k = scen.agent_ids.index(aid)
    fig = _figure(16, 5.6)
    axes = fig.subplots(1, 3, sharex=True, sharey=True)
    panels = (
        ("f_a", "a", "attractive force f_a"),
        ("f_r", "r", "repulsive force f_r"),
        ("f_is", "is", f"information-seeking force f_is ({_zis_text(z_is)}, gradient: {gradient})"),
    )
    for ax, (key, col, title) in zip(axes, panels):
        if key == "f_is":
            cs = ax.contourf(X, Y, f["crb"], levels=20, cmap="Blues", alpha=0.35, zorder=0)
            cb = fig.colorbar(cs, ax=ax, shrink=0.8)
            cb.set_label("CRB bound with the agent here [m]")
        v = f[key]
        n = np.hypot(v[..., 0], v[..., 1])
        with np.errstate(invalid="ignore", divide="ignore"):
            U = np.where(n > 0, v[..., 0] / n, np.nan)
            V = np.where(n > 0, v[..., 1] / n, np.nan)
        ax.quiver(X, Y, U, V, color=FORCE_COLORS[col], angles="xy", scale_units="xy",
                  scale=1.0 / (0.8 * cell), pivot="mid", width=0.003, zorder=3)  # fmt: skip
        _draw_map(ax, sd, waypoints=False)
        gx, gy = f["goal"]
        ax.scatter([gx], [gy], marker="*", s=220, color="gold", edgecolor="k", zorder=7)
        ax.annotate(
            f"goal {waypoint_label(waypoint_index)}",
            (gx, gy),
            xytext=(8, 6),
            textcoords="offset points",
            fontsize=10,
            fontweight="bold",
        )
        for j, a in enumerate(scen.agents):
            if j != k:
                ax.scatter([a.start[0]], [a.start[1]], marker="o", s=60,
                           color=_agent_color(j), edgecolor="k", zorder=7)  # fmt: skip
                ax.annotate(a.id, a.start, xytext=(6, -12), textcoords="offset points", fontsize=8)
        _map_axes(ax, "box")
        ax.set_xlim(X.min() - cell, X.max() + cell)
        ax.set_ylim(Y.min() - cell, Y.max() + cell)
        ax.set_title(title, fontsize=10)
    others = " (other agents at their starts)" if len(scen.agents) > 1 else ""
    fig.suptitle(
        f"{scen.name}: normalized force fields for {aid} going to waypoint "
        f"{waypoint_label(waypoint_index)}{others}",
        fontsize=11,
    )
    return _save(fig, Path(out_path))


def png_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of a PNG from its header (no image library needed)."""
    with open(path, "rb") as fh:
        head = fh.read(24)
    if head[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError(f"{path}: not a PNG")
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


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
