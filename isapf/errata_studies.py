"""The errata studies of `isapf reproduce`: the paper's vs the exact CRB gradient (ERRATA 5)
and the attraction/fade_is remedies (ERRATA 6), their numbers and figures.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from isapf import detmath, engine, fisher, pool, scenario, stats
from isapf.params import GRADIENTS, PRIOR_INFO, Options
from isapf.scenario import Scenario

NC, CO = "noncollaborative", "collaborative"
#: z_is of the path figures (Fig. 3a-d) and of the errata-6 study.
NC_ZIS = (0.0, 0.3, 0.6, 0.9)
#: The errata-6 variants: label -> Options fields (estimated and true positions).
E6_VARIANTS: dict[str, dict[str, Any]] = {
    "paper (conic, plain z_is)": {},
    "combined, d*=1 m": {"attraction": "combined"},
    "fade_is, d*=1 m": {"fade_is": True},
    "combined + fade_is, d*=1 m": {"attraction": "combined", "fade_is": True},
    "fade_is, d*=3 m": {"fade_is": True, "d_star": 3.0},
}
#: Radius (m) around the current waypoint in which steps count as "oscillating near it".
NEAR_WP = 2.0
#: Random geometries per case for the gradient-angle statistics.
ANGLE_SAMPLES = 2000


# -- batched studies over worker processes ----------------------------------------------------


def _e6_metrics(scen: Scenario, res: engine.MissionResult) -> dict[str, Any]:
    """Outcome of one mission and how long it stayed near its waypoints (the oscillations)."""
    assert res.record is not None
    wps, n_wp = scen.waypoints_padded()
    wp = np.minimum(res.record["wp"], wps.shape[1] - 1)  # (T, Na) current waypoint index
    goal = np.take_along_axis(wps[None], wp[..., None, None].astype(int), axis=2)[..., 0, :]
    near = np.linalg.norm(res.truth - goal, axis=-1) < NEAR_WP
    near &= ~res.record["done"]
    step_len = np.linalg.norm(np.diff(res.truth, axis=0), axis=-1)
    return {
        "steps": int(res.steps),
        "completed": bool(res.completed),
        "waypoints_reached": int(res.waypoints_reached.sum()),
        "waypoints": int(n_wp.sum()),
        "path_length": float(res.path_length.sum()),
        "near_steps": int(near.sum()),
        "near_path": float((step_len * near[:-1]).sum()),
        "crb_min": float(res.crb.min()),
    }


def _e6_task(name: str, variant: str, positions: str, zis: list[float], seeds: list[int]):
    scen = scenario.load(name)
    opts = Options(positions=positions, **E6_VARIANTS[variant])
    res = engine.simulate(scen, opts, seeds, zis, record=True)
    return variant, positions, [(r.z_is, _e6_metrics(scen, r)) for r in res]


def errata6_study(runs: int, jobs: int, seed: int = 0, **where: Any) -> list[dict[str, Any]]:
    """Every E6_VARIANTS x {estimated, true} x NC_ZIS cell of the non-collaborative scenario,
    `runs` missions each (seeds seed..seed+runs-1): completion, steps, steps and path walked
    within NEAR_WP of the current waypoint."""
    seeds = list(range(seed, seed + runs))
    tasks = []
    for v in E6_VARIANTS:
        for p in ("estimated", "true"):
            n = runs if p == "estimated" else 1  # true positions: sigma_tr = 1e-3, one run
            zs = [z for z in NC_ZIS for _ in range(n)]
            tasks.append((NC, v, p, zs, [s for _ in NC_ZIS for s in seeds[:n]]))
    rows = []
    for variant, positions, ms in pool.map(_e6_task, tasks, jobs=jobs, **where):
        for z in NC_ZIS:
            m = [x for zz, x in ms if zz == z]

            def mean(k: str, m: list[dict[str, Any]] = m) -> float:
                return float(np.mean([x[k] for x in m]))

            rows.append(
                {
                    "variant": variant,
                    "options": E6_VARIANTS[variant],
                    "positions": positions,
                    "zis": z,
                    "runs": len(m),
                    "completed_frac": mean("completed"),
                    "steps_mean": mean("steps"),
                    "steps_std": float(np.std([x["steps"] for x in m], ddof=1))
                    if len(m) > 1
                    else 0.0,
                    "path_length_mean": mean("path_length"),
                    "near_steps_mean": mean("near_steps"),
                    "near_path_mean": mean("near_path"),
                    "waypoints_reached_mean": mean("waypoints_reached"),
                    "crb_min_mean": mean("crb_min"),
                    # the honest statistics (isapf/stats.py): a capped mission never enters
                    # a duration; what the figure shows
                    "completed_ci95": list(
                        stats.wilson(sum(bool(x["completed"]) for x in m), len(m)) or ()
                    )
                    or None,
                    "steps_completed": stats.mean_ci([x["steps"] for x in m if x["completed"]]),
                    "near_steps_completed": stats.mean_ci(
                        [x["near_steps"] for x in m if x["completed"]]
                    ),
                }
            )
    order = {v: i for i, v in enumerate(E6_VARIANTS)}
    rows.sort(key=lambda r: (r["positions"] != "estimated", order[r["variant"]], r["zis"]))
    return rows


# -- ERRATA 5: paper vs exact gradient -------------------------------------------------------------


def _angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    c = (a * b).sum(-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _batched_gradients(
    A: np.ndarray, B: np.ndarray, sens: float, gamma: float, objective: str = "network"
) -> dict[str, np.ndarray]:
    """Gradients (n, Na, 2) of the CRB for each mode, for geometries A (n, Na, 2), B (n, Nb, 2)."""
    aa, gg = fisher.link_masks(A, B, sens)
    F = fisher.regularised(fisher.assemble(fisher.fim_blocks(A, B, aa, gg, gamma)), PRIOR_INFO)
    Finv = detmath.inv_spd(F)
    return {m: fisher.gradient(A, B, aa, gg, Finv, gamma, m, objective) for m in GRADIENTS}


def random_geometries(
    gen: np.random.Generator, n: int, na: int, size: float = 40.0, min_sep: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """n geometries: na agents and 3-5 anchors uniform in a size x size square, >= min_sep
    apart (errata 5's setting: every link in range). Anchor counts vary by geometry; absent
    anchors are placed 1e6 m away (out of any range)."""
    As: list[np.ndarray] = []
    Bs: list[np.ndarray] = []
    while len(As) < n:
        nb = int(gen.integers(3, 6))
        A = gen.uniform(0, size, (na, 2))
        B = gen.uniform(0, size, (nb, 2))
        P = np.concatenate([A, B])
        d = np.linalg.norm(P[:, None] - P[None], axis=-1) + np.eye(len(P)) * 1e9
        if d.min() < min_sep:
            continue
        As.append(A)
        Bs.append(np.concatenate([B, np.full((5 - nb, 2), 1e6)]))
    return np.stack(As), np.stack(Bs)


def _stats(ang: np.ndarray) -> dict[str, float]:
    ang = ang[np.isfinite(ang)]
    return {
        "n": int(ang.size),
        "median_deg": round(float(np.median(ang)), 2),
        "p90_deg": round(float(np.percentile(ang, 90)), 2),
        "uphill_frac": round(float(np.mean(ang > 90.0)), 4),
    }


def gradient_angle_study(
    seed: int = 0, n: int = ANGLE_SAMPLES, mission: engine.MissionResult | None = None
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Angles between the paper's (with and without the Eq. 16 typo) and the exact gradient:
    random geometries with 1 and 2 (linked) agents, and (if given) the steps of a
    collaborative mission where the two agents are linked."""
    from isapf.params import Params

    p = Params()
    gen = np.random.default_rng(seed)
    out: dict[str, Any] = {}
    raw: dict[str, np.ndarray] = {}
    sens = 1e3  # every link among the points in range (errata 5's setting)
    for na in (1, 2):
        A, B = random_geometries(gen, n, na)
        g = _batched_gradients(A, B, sens, p.gamma)
        for m in ("paper", "paper-printed"):
            key = f"{na}_agent{'s' if na > 1 else ''}/{m}"
            ang = _angles(g[m], g["exact"]).ravel()
            out[key] = _stats(ang)
            raw[key] = ang
    if mission is not None:
        scen = scenario.load(CO)
        T = mission.truth  # (T, 2, 2)
        Bm = np.broadcast_to(scen.anchor_positions(), (len(T), *scen.anchor_positions().shape))
        g = _batched_gradients(T, Bm, p.sens_range, p.gamma)
        _, gg = fisher.link_masks(T, Bm, p.sens_range)
        linked = gg[:, 0, 1]
        for m in ("paper", "paper-printed"):
            key = f"collaborative_mission_linked/{m}"
            ang = _angles(g[m][linked], g["exact"][linked]).ravel()
            out[key] = {**_stats(ang), "linked_steps": int(linked.sum()), "steps": len(T)}
            raw[key] = ang
    return out, raw


def _plot_angles(raw: dict[str, np.ndarray], stats: dict[str, Any], path: Path) -> Path:
    from matplotlib.figure import Figure

    keys = [k for k in raw if raw[k].size]
    ncols = 2
    nrows = -(-len(keys) // ncols)
    fig = Figure(figsize=(5.0 * ncols, 3.2 * nrows + 0.5), dpi=100, layout="constrained")
    grid = fig.subplots(nrows, ncols, squeeze=False)
    axes = grid.ravel()
    for ax in axes[len(keys) :]:
        ax.set_visible(False)
    bins = np.linspace(0, 180, 37)
    for ax, k in zip(axes, keys, strict=False):
        a = raw[k]
        ax.hist(a, bins=bins, color="tab:blue" if "printed" not in k else "tab:red", alpha=0.8)
        ax.axvline(90, color="k", ls=":", lw=1)
        s = stats[k]
        ax.set_title(
            f"{k.replace('/', ': ')}\nmedian {s['median_deg']:.1f} deg, "
            f"{100 * s['uphill_frac']:.1f} % uphill (n={s['n']})",
            fontsize=9,
        )
        ax.set_xlabel("angle to the exact gradient [deg]")
        ax.set_yscale("log")
        ax.set_xlim(0, 180)
        ax.set_ylabel("count")
    fig.suptitle(
        "ERRATA 5: the paper's construction (Eqs. 16-19) vs the exact CRB gradient\n"
        "random geometries (40 m square, 3-5 anchors, all links in range), and the\n"
        "collaborative mission's linked steps (z_is = 0.4, true positions); blue: paper, "
        "red: as printed (Eq. 16 typo)",
        fontsize=10,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


# -- ERRATA 6 figure -------------------------------------------------------------------------------


def _e6_point(r: dict[str, Any], key: str) -> tuple[float | None, tuple[float, float]]:
    """(value, (lower, upper) error bar lengths) of an errata-6 row's statistic."""
    if key == "completed_frac":
        v, ci = r["completed_frac"], r.get("completed_ci95")
    else:
        s = r.get(key) or {}
        v, ci = s.get("mean"), s.get("ci95")
    if v is None:
        return None, (0.0, 0.0)
    return v, (0.0, 0.0) if not ci else (v - ci[0], ci[1] - v)


def _plot_e6(rows: list[dict[str, Any]], path: Path) -> Path:
    from matplotlib.figure import Figure

    est = [r for r in rows if r["positions"] == "estimated"]
    fig = Figure(figsize=(15, 4.4), dpi=100, layout="constrained")
    axes = fig.subplots(1, 3)
    panels = (
        ("completed_frac", "missions completed (fraction, Wilson 95 %)"),
        ("steps_completed", "steps of completed missions (mean, t 95 %)"),
        ("near_steps_completed", f"steps within {NEAR_WP:g} m of the waypoint (completed)"),
    )
    for ax, (key, label) in zip(axes, panels, strict=True):
        for i, v in enumerate(E6_VARIANTS):
            rs = sorted((r for r in est if r["variant"] == v), key=lambda r: r["zis"])
            pts = [(r["zis"] + (i - 2) * 0.012, *_e6_point(r, key)) for r in rs]
            pts = [p for p in pts if p[1] is not None]  # no completed mission: no point
            if not pts:
                continue
            x, y, err = zip(*pts)
            ax.errorbar(x, y, yerr=np.array(err).T, fmt="o-", capsize=2, label=v,
                        color=f"C{i}")  # fmt: skip
        ax.set_xlabel("$z_{is}$")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="lower left")
    runs = est[0]["runs"] if est else 0
    fig.suptitle(
        f"ERRATA 6 remedies, non-collaborative scenario, estimated positions "
        f"({runs} runs per point; durations of completed missions only, a capped one never "
        "averaged in)",
        fontsize=10,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path
