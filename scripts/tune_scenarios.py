"""Reconstruct the paper's two scenario layouts (ERRATA 7) by design and by search.

The paper prints no coordinates. This script scores candidate layouts against the statements
the paper's text and figures make (ERRATA 7, Section IV.A) with the in-process engine, and
prints the best ones. It is how `isapf/scenarios/*.toml` were chosen; rerun it to check them:

    .venv/bin/python scripts/tune_scenarios.py check              # score the shipped layouts
    .venv/bin/python scripts/tune_scenarios.py search-nc --n 120   # random search, non-collab.
    .venv/bin/python scripts/tune_scenarios.py search-c --n 60     # random search, collaborative

Non-collaborative family (three anchors, the agent starts next to the upper-left anchor):
anchors A1 = (0, H), A2 = (W, H), A3 = (x3, 0); start (5, H) and waypoint A = (W - a, H) on
the line between the two upper anchors (the first segment is the bad geometry); B inside the
triangle near its left edge; C inside near its right edge. Hard constraints (true positions,
z_is = 0, 0.1, ..., 0.9): every mission completes; mission steps grow with z_is; the minimum
CRB along the path falls with z_is; at z_is = 0 the CRB maximum is at A and B is a local
maximum after the global minimum; every anchor is heard at every step; after leaving the
start the agent keeps >= 4 m (eta_thres) from every anchor, so repulsion never meets the
attraction and the information-seeking pull head on (the local minimum that trapped the first
draft near A3). Score: the relative fall of the minimum CRB from z_is = 0 to 0.9, minus a
penalty for long missions (the Fig. 4 study runs 2,000 of them).

Collaborative family: anchors on the corners of a square of side S and one in the centre;
two agents whose missions cross the square so that they are more than sens_range apart at
some steps (the agent-agent link is lost) and far corners are out of range. Hard constraints
(true positions): both agents complete for every z_is, keep > eta_thres / 2 from the centre
anchor and from each other, lose some anchor links and the agent-agent link at some steps.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from isapf import engine, scenario
from isapf.params import Options
from isapf.scenario import Scenario, from_dict

ZIS = tuple(round(0.1 * i, 1) for i in range(10))
#: Collaborative: the largest RMS CRB a mission may reach (m). A geometry with two nearly
#: collinear references is prior-dominated (CRB ~ 50 m): avoided, it also keeps the Fisher
#: matrices well conditioned for the engine-vs-baseline comparison.
CRB_MAX = 5.0
SEP = 1e-3  # m: step-to-step noise of the CRB with sigma_tr = 1e-3 m is far below this


# -- building candidates ----------------------------------------------------------------------


def layout(
    name: str,
    anchors: dict[str, tuple[float, float]],
    agents: dict[str, tuple[tuple[float, float], list[tuple[float, float]]]],
    max_steps: int,
) -> Scenario:
    """A Scenario from plain coordinates (rounded to 0.1 m, as the TOML files hold them)."""

    def r(p: tuple[float, float]) -> list[float]:
        return [round(float(p[0]), 1) + 0.0, round(float(p[1]), 1) + 0.0]

    return from_dict(
        {
            "name": name,
            "reconstruction": True,
            "params": {"max_steps": max_steps},
            "anchors": [{"id": k, "pos": r(v)} for k, v in anchors.items()],
            "agents": [
                {"id": k, "start": r(s), "waypoints": [r(w) for w in wps]}
                for k, (s, wps) in agents.items()
            ],
        },
        where=f"candidate:{name}",
    )


def nc_candidate(rng: np.random.Generator) -> tuple[Scenario, dict[str, float]]:
    """A random member of the non-collaborative family (see the module docstring)."""
    while True:
        H = float(rng.uniform(15, 21))
        W = float(rng.uniform(18, 24))
        x3 = float(rng.uniform(3, 9))
        a = float(rng.uniform(4.5, 6.5))
        A1, A2, A3 = np.array([0.0, H]), np.array([W, H]), np.array([x3, 0.0])
        centroid = (A1 + A2 + A3) / 3

        def inside(P: np.ndarray, Q: np.ndarray, u: float, v: float) -> np.ndarray:
            """The point a fraction u along edge PQ, v metres into the triangle."""
            e = Q - P
            n = np.array([-e[1], e[0]]) / np.linalg.norm(e)
            if np.dot(centroid - (P + u * e), n) < 0:  # noqa: B023
                n = -n
            return P + u * e + v * n

        bu, bv = float(rng.uniform(0.35, 0.85)), float(rng.uniform(1.0, 5.0))
        cu, cv = float(rng.uniform(0.35, 0.85)), float(rng.uniform(1.0, 5.0))
        B = inside(A1, A3, bu, bv)
        C = inside(A2, A3, cu, cv)
        # the Z of the paper's description: A -> B goes down-left across the triangle, B -> C
        # goes right across it again (B left of the centroid, C right of it)
        if B[0] < centroid[0] - 1.5 and C[0] > centroid[0] + 1.5:
            break
    knobs = dict(H=H, W=W, x3=x3, a=a, bu=bu, bv=bv, cu=cu, cv=cv)
    scen = layout(
        "noncollaborative",
        {"A1": tuple(A1), "A2": tuple(A2), "A3": tuple(A3)},
        {"agent1": ((5.0, H), [(W - a, H), tuple(B), tuple(C)])},
        max_steps=3000,
    )
    return scen, knobs


#: The collaborative layout the local search perturbs (the shipped one).
C_BASE = {
    "agent1": ((4.0, 22.0), [(37.0, 20.0), (20.0, 6.0)]),
    "agent2": ((33.0, 5.0), [(3.0, 30.0), (8.0, 20.0)]),
}


def c_candidate(rng: np.random.Generator) -> tuple[Scenario, dict[str, float]]:
    """The collaborative base layout with every agent point moved by up to 3 m (S = 40 m).

    The base: agent1 left edge -> right edge (past the centre anchor) -> bottom; agent2 bottom
    right -> top-left (past the centre anchor) -> left edge. The first legs cross near the
    centre; the agents are out of range of each other at the start and when agent1 is at the
    right edge and agent2 at the top-left, and back within 20 m at the end.
    """
    S = 40.0
    anchors = {"N1": (0.0, 0.0), "N2": (S, 0.0), "N3": (0.0, S), "N4": (S, S), "N5": (S / 2, S / 2)}
    agents = {}
    knobs = {}
    for k, (start, wps) in C_BASE.items():
        pts = [start, *wps]
        moved = [
            tuple(float(np.clip(c + rng.uniform(-3, 3), 3.0, S - 3.0)) for c in p) for p in pts
        ]
        agents[k] = (moved[0], moved[1:])
        for i, p in enumerate(moved):
            knobs[f"{k[-1]}{i}x"], knobs[f"{k[-1]}{i}y"] = p
    scen = layout("collaborative", anchors, agents, max_steps=3000)
    return scen, knobs


# -- scoring ----------------------------------------------------------------------------------


def arrivals(wp: np.ndarray, n: int) -> list[int]:
    """Step at which each of n waypoints was reached (-1: never), from the recorded index."""
    return [int(np.argmax(wp > i)) if (wp > i).any() else -1 for i in range(n)]


def dist_to_line(P: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    e = (b - a) / np.linalg.norm(b - a)
    r = P - a
    return np.abs(r[..., 0] * e[1] - r[..., 1] * e[0])


@dataclass
class NCRow:
    z: float
    steps: int
    completed: bool
    path_length: float
    crb_min: float
    t_min: int
    t_max: int
    arr: list[int]
    heard_all: bool
    d_anchor_after_start: float
    d_line_first: float
    b_local_max: bool


def nc_rows(
    scen: Scenario, zis: tuple[float, ...] = ZIS, seed: int = 0, positions: str = "true"
) -> list[NCRow]:
    """One mission per z_is (one seed: with sigma_tr = 1e-3 m the runs barely differ)."""
    res = engine.simulate(
        scen, Options(positions=positions), [seed] * len(zis), list(zis), record=True
    )
    A = scen.anchor_positions()
    upper = A[np.argsort(A[:, 1])[-2:]]
    rows = []
    for r in res:
        assert r.record is not None
        wp = r.record["wp"][:, 0]
        arr = arrivals(wp, len(scen.agents[0].waypoints))
        c, tr = r.crb, r.truth[:, 0]
        d_anc = np.linalg.norm(tr[:, None] - A[None], axis=-1)
        leave = int(np.argmax(np.linalg.norm(tr - tr[0], axis=-1) > 4.0))
        tA = arr[0] if arr[0] >= 0 else len(tr) - 1
        tB = arr[1]
        b_max = False
        if tB > 0:
            w = 15
            b_max = bool(c[tB] >= c[max(0, tB - w) : tB + w].max() - SEP) and int(np.argmin(c)) < tB
        rows.append(
            NCRow(
                z=float(r.z_is),
                steps=int(r.steps),
                completed=bool(r.completed),
                path_length=float(r.path_length[0]),
                crb_min=float(c.min()),
                t_min=int(np.argmin(c)),
                t_max=int(np.argmax(c)),
                arr=arr,
                heard_all=bool(r.record["a_heard"].all()),
                d_anchor_after_start=float(d_anc[leave:].min()),
                d_line_first=float(dist_to_line(tr[: tA + 1], upper[0], upper[1]).max()),
                b_local_max=b_max,
            )
        )
    return rows


def nc_score(rows: list[NCRow]) -> tuple[float, list[str]]:
    """(score, failed constraints): score is the relative fall of the minimum CRB."""
    fails = []
    z0 = rows[0]
    if not all(r.completed for r in rows):
        fails.append("not all complete: " + ",".join(f"{r.z:g}" for r in rows if not r.completed))
    steps = [r.steps for r in rows]
    if any(b <= a for a, b in itertools.pairwise(steps)):
        fails.append(f"steps not increasing {steps}")
    mins = [r.crb_min for r in rows]
    if any(b >= a for a, b in itertools.pairwise(mins)):
        fails.append("crb_min not falling " + " ".join(f"{m:.4f}" for m in mins))
    if abs(z0.t_max - z0.arr[0]) > 5:
        fails.append(f"z=0 CRB max at step {z0.t_max}, A reached at {z0.arr[0]}")
    if not z0.b_local_max:
        fails.append("z=0: B is not a local max after the global min")
    if not all(r.heard_all for r in rows):
        fails.append("an anchor link was lost")
    dmin = min(r.d_anchor_after_start for r in rows)
    if dmin < 4.0:
        fails.append(f"came within {dmin:.2f} m of an anchor")
    if z0.d_line_first > 0.3:
        fails.append(f"first segment {z0.d_line_first:.2f} m off the upper anchors' line")
    drop = (mins[0] - mins[-1]) / mins[0]
    # the figures' statements for every z_is, not only for the plain APF: soft
    a_max = np.mean([abs(r.t_max - r.arr[0]) <= 5 for r in rows])
    b_max = np.mean([r.b_local_max for r in rows])
    return drop + 0.02 * (a_max + b_max) - 1e-5 * max(steps), fails


def nc_report(rows: list[NCRow]) -> str:
    out = ["  z_is steps done   path  crb_min  t_min t_max arrivals      B-max dAnc"]
    for r in rows:
        out.append(
            f"  {r.z:4.1f} {r.steps:5d} {r.completed!s:5} {r.path_length:6.1f} {r.crb_min:8.4f}"
            f" {r.t_min:5d} {r.t_max:5d} {r.arr!s:14} {r.b_local_max!s:5} "
            f"{r.d_anchor_after_start:4.1f}"
        )
    return "\n".join(out)


@dataclass
class CRow:
    z: float
    steps: int
    completed: bool
    agent_steps: list[int]
    crb_mean: float
    crb_min: float
    crb_max: float
    anchor_lost_frac: float
    agent_link_lost_frac: float
    d_centre: float
    d_agents: float
    link_early: bool  # the agents hear each other in the first 100 steps
    link_late: bool  # ... and again, < 20 m apart, in the last quarter of the mission


def c_rows(
    scen: Scenario, zis: tuple[float, ...] = ZIS, seed: int = 0, positions: str = "true"
) -> list[CRow]:
    res = engine.simulate(
        scen, Options(positions=positions), [seed] * len(zis), list(zis), record=True
    )
    A = scen.anchor_positions()
    centre = A[np.argmin(np.linalg.norm(A - A.mean(axis=0), axis=1))]
    rows = []
    for r in res:
        assert r.record is not None
        ah, nh = r.record["a_heard"], r.record["n_heard"]
        tr = r.truth
        rows.append(
            CRow(
                z=float(r.z_is),
                steps=int(r.steps),
                completed=bool(r.completed),
                agent_steps=[int(s) for s in r.agent_steps],
                crb_mean=float(r.crb.mean()),
                crb_min=float(r.crb.min()),
                crb_max=float(r.crb.max()),
                anchor_lost_frac=float(1 - ah.mean()),
                agent_link_lost_frac=float(1 - nh[:, 0, 1].mean()),
                d_centre=float(np.linalg.norm(tr - centre, axis=-1).min()),
                d_agents=float(np.linalg.norm(tr[:, 0] - tr[:, 1], axis=-1).min()),
                link_early=bool(nh[:100, 0, 1].any()),
                link_late=bool(
                    (
                        nh[3 * r.steps // 4 :, 0, 1]
                        & (
                            np.linalg.norm(
                                tr[3 * r.steps // 4 :, 0] - tr[3 * r.steps // 4 :, 1], axis=-1
                            )
                            < 20
                        )
                    ).any()
                ),
            )
        )
    return rows


def c_score(rows: list[CRow], eta: float = 4.0) -> tuple[float, list[str]]:
    fails = []
    if not all(r.completed for r in rows):
        fails.append("not all complete: " + ",".join(f"{r.z:g}" for r in rows if not r.completed))
    if min(r.d_centre for r in rows) <= eta / 2:
        fails.append(f"centre anchor approached to {min(r.d_centre for r in rows):.2f} m")
    if min(r.d_agents for r in rows) <= eta / 2:
        fails.append(f"agents approached to {min(r.d_agents for r in rows):.2f} m")
    if min(r.anchor_lost_frac for r in rows) <= 0:
        fails.append("no anchor link lost")
    if min(r.agent_link_lost_frac for r in rows) <= 0.02:
        fails.append("agent-agent link (almost) never lost")
    if max(r.crb_max for r in rows) > CRB_MAX:
        fails.append(f"CRB reaches {max(r.crb_max for r in rows):.1f} m (near-singular geometry)")
    if not all(r.link_early and r.link_late for r in rows):
        fails.append("agents not in range early and again late in the mission")
    steps = max(r.steps for r in rows)
    margin = min(min(r.d_centre for r in rows), min(r.d_agents for r in rows))
    return margin - 1e-3 * steps, fails


def c_report(rows: list[CRow]) -> str:
    out = [
        "  z_is steps done  agent_steps   crb_mean crb_min crb_max anc_lost gg_lost d_ctr"
        " d_gg early late"
    ]
    for r in rows:
        out.append(
            f"  {r.z:4.1f} {r.steps:5d} {r.completed!s:5} {r.agent_steps!s:12} {r.crb_mean:8.4f}"
            f" {r.crb_min:7.4f} {r.crb_max:7.2f} {r.anchor_lost_frac:8.2f}"
            f" {r.agent_link_lost_frac:7.2f} {r.d_centre:5.2f} {r.d_agents:4.2f}"
            f" {r.link_early!s:5} {r.link_late!s:5}"
        )
    return "\n".join(out)


# -- command line -----------------------------------------------------------------------------


def _print_scen(scen: Scenario) -> None:
    d = scen.to_dict()
    print("  anchors:", {a["id"]: a["pos"] for a in d["anchors"]})
    for a in d["agents"]:
        print(f"  {a['id']}: start {a['start']} waypoints {a['waypoints']}")


def search(kind: str, n: int, seed: int, top: int) -> list[dict[str, Any]]:
    rng = np.random.default_rng(seed)
    make, rows_of, score_of, report = (
        (nc_candidate, nc_rows, nc_score, nc_report)
        if kind == "nc"
        else (c_candidate, c_rows, c_score, c_report)
    )
    found = []
    t0 = time.perf_counter()
    for i in range(n):
        scen, knobs = make(rng)
        rows = rows_of(scen)
        score, fails = score_of(rows)  # type: ignore[arg-type]
        tag = "OK " if not fails else f"x{len(fails)} "
        print(
            f"[{i + 1}/{n} {time.perf_counter() - t0:5.0f}s] {tag}score {score:+.4f} "
            + " ".join(f"{k}={v:.2f}" for k, v in knobs.items())
            + ("" if not fails else f"  ({fails[0]})"),
            flush=True,
        )
        if not fails:
            found.append({"score": score, "knobs": knobs, "scenario": scen.to_dict()})
            print(report(rows))  # type: ignore[arg-type]
    found.sort(key=lambda f: -f["score"])
    print(f"\n{len(found)} of {n} candidates satisfy every constraint; best {top}:")
    for f in found[:top]:
        print(json.dumps({"score": round(f["score"], 4), **f["scenario"]}))
    return found


def check() -> int:
    bad = 0
    for name, rows_of, score_of, report in (
        ("noncollaborative", nc_rows, nc_score, nc_report),
        ("collaborative", c_rows, c_score, c_report),
    ):
        scen = scenario.load(name)
        print(f"{name} (max_steps {scen.params.max_steps}):")
        _print_scen(scen)
        for positions in ("true", "estimated"):
            rows = rows_of(scen, positions=positions)
            print(f" positions={positions}")
            print(report(rows))  # type: ignore[arg-type]
            if positions == "true":
                score, fails = score_of(rows)  # type: ignore[arg-type]
                print(f" score {score:+.4f}; " + ("all constraints hold" if not fails else ""))
                for f in fails:
                    print(f"   FAILS: {f}")
                bad += bool(fails)
    return 1 if bad else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("what", choices=("check", "search-nc", "search-c"))
    ap.add_argument("--n", type=int, default=60, help="candidates to try")
    ap.add_argument("--seed", type=int, default=1, help="search seed")
    ap.add_argument("--top", type=int, default=5, help="best candidates to print")
    a = ap.parse_args(argv)
    if a.what == "check":
        return check()
    search("nc" if a.what == "search-nc" else "c", a.n, a.seed, a.top)
    return 0


if __name__ == "__main__":
    sys.exit(main())
