"""What every figure shares: the figure and its file, a run's facts (options, z_is, scenario),
the map (anchors, obstacles, waypoints), legends and titles. Matplotlib inside functions.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from isapf.options import Options
from isapf.record import PALETTE, RunRecord, waypoint_label
from isapf.scenario import load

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


#: Above this many agents a run's figures draw the swarm (bands over agents, unlabelled
#: markers), not each agent (a legend entry, a panel, lettered waypoints per agent).
MANY_AGENTS = 8


def many(n: int) -> bool:
    """Whether n agents are drawn as a swarm (`MANY_AGENTS`)."""
    return n > MANY_AGENTS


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
        for a in anchors if len(anchors) <= 2 * MANY_AGENTS else ():  # a lattice: no ids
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
    if many(len(agents)):  # a swarm: its starts and waypoints as small unlabelled markers
        cols = [_agent_color(k) for k in range(len(agents))]
        st = np.array([a["start"] for a in agents], dtype=float).reshape(-1, 2)
        ax.scatter(st[:, 0], st[:, 1], marker="s", s=12, c=cols, zorder=6, label="starts")
        wp = [(w, c) for a, c in zip(agents, cols) for w in a.get("waypoints", [])]
        if wp:
            xy = np.array([w for w, _ in wp], dtype=float)
            edges = [c for _, c in wp]
            ax.scatter(xy[:, 0], xy[:, 1], marker="o", s=14, facecolor="white",
                       edgecolors=edges, lw=1, zorder=6, label="waypoints")  # fmt: skip
        return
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


def png_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of a PNG from its header (no image library needed)."""
    with open(path, "rb") as fh:
        head = fh.read(24)
    if head[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError(f"{path}: not a PNG")
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
