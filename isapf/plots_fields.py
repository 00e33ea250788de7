"""The force fields of the paper's Fig. 2: the three forces and the command on a grid, from
the agents' own force code (`agent.brain.forces`), and their figure.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from agent import brain as agent_brain
from isapf import controller, detmath, fisher
from isapf.options import Options
from isapf.plots_base import (
    FORCE_COLORS,
    _agent_color,
    _draw_map,
    _figure,
    _map_axes,
    _save,
    _zis_text,
)
from isapf.record import waypoint_label
from isapf.scenario import Scenario, load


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
    Finv = detmath.inv_spd(F)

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
