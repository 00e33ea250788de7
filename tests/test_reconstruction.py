"""The shipped paper layouts are reconstructions: they must satisfy what the paper says.

The paper prints no coordinates (ERRATA 7). Each statement of ERRATA 7 and of the paper's
Section IV.A that a layout can be held to is checked here on the built-in scenarios, with
the in-process engine (layouts chosen with scripts/tune_scenarios.py):

- non-collaborative: three anchors, waypoints A, B, C, every anchor heard throughout; the first
  segment runs along the line between the two upper anchors; A is the CRB maximum of the path;
  B is the local maximum after the global minimum; the last two segments pass the low-CRB
  region inside the anchor triangle; every z_is in 0..0.9 completes with true positions;
- collaborative: five anchors, one in the centre that the agents pass within its repulsion
  range and avoid (> eta_thres / 2), two agents that keep > eta_thres / 2 apart and lose some
  anchor links and their own link at some steps;
- the sweep claims (Fig. 3c, Fig. 4): with true positions, mission steps and path length grow
  with z_is and the minimum CRB along the path falls; with estimated positions missions take
  longer and paths are longer than with true positions.
"""

from __future__ import annotations

from itertools import pairwise

import numpy as np
import pytest

from isapf import engine, scenario
from isapf.params import Options, Params

ZIS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
#: Steps around a waypoint arrival within which "the maximum is at the waypoint" holds.
NEAR = 3


def arrivals(wp: np.ndarray, n: int) -> list[int]:
    """Step at which each waypoint was reached, from the recorded waypoint index (-1: never)."""
    return [int(np.argmax(wp > i)) if (wp > i).any() else -1 for i in range(n)]


def dist_to_line(P: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    e = (b - a) / np.linalg.norm(b - a)
    r = P - a
    return np.abs(r[..., 0] * e[1] - r[..., 1] * e[0])


def inside_triangle(P: np.ndarray, T: np.ndarray) -> np.ndarray:
    def side(p, a, b):
        return (b[0] - a[0]) * (p[..., 1] - a[1]) - (b[1] - a[1]) * (p[..., 0] - a[0])

    s = np.stack([side(P, T[i], T[(i + 1) % 3]) for i in range(3)])
    return (s > 0).all(axis=0) | (s < 0).all(axis=0)


def seg_point_dist(c: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from point c to segment ab."""
    e = b - a
    t = float(np.clip(np.dot(c - a, e) / np.dot(e, e), 0.0, 1.0))
    return float(np.linalg.norm(a + t * e - c))


# -- non-collaborative ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def nc():
    scen = scenario.load("noncollaborative")
    res = engine.simulate(scen, Options(positions="true"), [0] * len(ZIS), list(ZIS), record=True)
    return scen, {r.z_is: r for r in res}


def test_files_declare_reconstructions():
    for name, na, nb in (("noncollaborative", 1, 3), ("collaborative", 2, 5)):
        s = scenario.load(name)
        assert s.reconstruction is True
        assert "RECONSTRUCTION" in s.description
        assert len(s.agents) == na and len(s.anchors) == nb
        # Table I as printed (errata 8); only the mission duration limit is the scenario's
        assert s.params == Params(max_steps=s.params.max_steps)


def test_nc_three_anchors_waypoints_abc(nc):
    scen, _ = nc
    assert len(scen.anchors) == 3 and len(scen.agents) == 1
    assert len(scen.agents[0].waypoints) == 3


def _upper(scen):
    A = scen.anchor_positions()
    order = np.argsort(A[:, 1])
    return A[order[-2]], A[order[-1]], A[order[0]]


def test_nc_first_segment_runs_along_the_upper_anchors_line(nc):
    scen, res = nc
    r = res[0.0]
    u1, u2, _ = _upper(scen)
    tA = arrivals(r.record["wp"][:, 0], 3)[0]
    path = r.truth[: tA + 1, 0]
    # close along the line ...
    assert dist_to_line(path, u1, u2).max() < 0.1
    # ... and between the two anchors (projection inside the segment), over at least 10 m
    e = (u2 - u1) / np.linalg.norm(u2 - u1)
    s = (path - u1) @ e
    assert s.min() > 0 and s.max() < np.linalg.norm(u2 - u1)
    assert s.max() - s.min() > 10.0
    # the bad geometry: on that line the CRB is higher than off it, half-way along the segment
    from isapf import fisher

    mid = path[len(path) // 2]
    n = np.array([-e[1], e[0]])
    on = fisher.crb(mid[None], scen.anchor_positions())
    off = min(fisher.crb((mid + 2.0 * sgn * n)[None], scen.anchor_positions()) for sgn in (-1, 1))
    assert on > off


def test_nc_information_seeking_leaves_the_bad_line(nc):
    """The reduction in the first segment: with z_is > 0 the path leaves the upper line."""
    scen, res = nc
    u1, u2, _ = _upper(scen)
    dev = []
    for z in (0.0, 0.3, 0.6, 0.9):
        r = res[z]
        tA = arrivals(r.record["wp"][:, 0], 3)[0]
        dev.append(dist_to_line(r.truth[: tA + 1, 0], u1, u2).max())
    assert all(b > a for a, b in pairwise(dev))
    assert dev[-1] > 2.0


@pytest.mark.parametrize("z", [0.0, 0.3, 0.6, 0.9])
def test_nc_waypoint_a_is_the_crb_maximum(nc, z):
    _, res = nc
    r = res[z]
    tA = arrivals(r.record["wp"][:, 0], 3)[0]
    assert abs(int(np.argmax(r.crb)) - tA) <= NEAR


@pytest.mark.parametrize("z", [0.0, 0.3, 0.6, 0.9])
def test_nc_b_is_the_local_maximum_after_the_global_minimum(nc, z):
    _, res = nc
    r = res[z]
    tA, tB, _ = arrivals(r.record["wp"][:, 0], 3)
    c = r.crb
    t_min = int(np.argmin(c))
    assert tA < t_min < tB  # the global minimum is in the second segment
    # from the global minimum the CRB rises to B and falls after it: B is the first local
    # maximum after the minimum (within NEAR steps, at the CRB's step-to-step resolution)
    after = c[t_min : tB + 15]
    assert abs(t_min + int(np.argmax(after)) - tB) <= NEAR
    assert c[tB + 15] < c[tB]


def test_nc_last_two_segments_pass_the_low_crb_region_inside_the_triangle(nc):
    scen, res = nc
    r = res[0.0]
    T = scen.anchor_positions()
    tA, tB, tC = arrivals(r.record["wp"][:, 0], 3)
    c, P = r.crb, r.truth[:, 0]
    for lo, hi in ((tA, tB), (tB, tC)):
        seg = slice(lo, hi + 1)
        k = lo + int(np.argmin(c[seg]))
        assert inside_triangle(P[k], T)  # the segment's lowest CRB is inside the triangle
        assert c[k] < min(c[lo], c[hi]) - 0.05  # a valley between the two waypoints
        assert inside_triangle(P[seg], T).mean() > 0.8
    # the low-CRB region: the two valleys are the lowest values of the whole path
    assert c[tA:].min() < c[: tA + 1].min()


def test_nc_every_anchor_in_range_throughout(nc):
    scen, res = nc
    A = scen.anchor_positions()
    p = scen.params
    for z, r in res.items():
        assert r.record["a_heard"].all(), f"z_is={z}: an anchor link was lost"
        d = np.linalg.norm(r.truth[:, 0, None] - A, axis=-1)
        # not only heard: far inside the range (5 % range noise: 25 m is 4 sigma from 30 m)
        assert d.max() < p.sens_range - 5.0


def test_nc_every_zis_completes_and_no_trap_near_an_anchor(nc):
    """The first draft trapped the agent ~3 m from its lower anchor for z_is >= 0.7 (repulsion,
    attraction and information seeking in balance): here every z_is completes and, once it has
    left the start, the agent never enters an anchor's repulsion range (eta_thres)."""
    scen, res = nc
    A = scen.anchor_positions()
    for z, r in res.items():
        assert r.completed, f"z_is={z} did not complete in {r.steps} steps"
        P = r.truth[:, 0]
        leave = int(np.argmax(np.linalg.norm(P - P[0], axis=-1) > scen.params.eta_thres))
        d = np.linalg.norm(P[leave:, None] - A, axis=-1)
        assert d.min() > scen.params.eta_thres
    assert max(r.steps for r in res.values()) < scen.params.max_steps


def test_nc_sweep_claims_along_the_full_grid(nc):
    """Fig. 3c / Fig. 4 with true positions: steps and path length grow with z_is, the minimum
    CRB falls (one mission per z_is; sigma_tr = 1e-3 m makes runs barely differ)."""
    _, res = nc
    steps = [res[z].steps for z in ZIS]
    mins = [res[z].crb.min() for z in ZIS]
    assert all(b > a for a, b in pairwise(steps)), steps
    assert all(b < a for a, b in pairwise(mins)), mins
    assert (mins[0] - mins[-1]) / mins[0] > 0.05  # a visible fall (8.5 % measured)
    length = [float(res[z].path_length[0]) for z in (0.0, 0.3, 0.6, 0.9)]
    assert all(b > a for a, b in pairwise(length)), length


def test_nc_sweep_acceptance(tmp_path):
    """`isapf sweep noncollaborative --zis 0,0.3,0.6,0.9 --runs 20 --positions true`."""
    from isapf.sweep import run_sweep

    s = run_sweep(
        "noncollaborative",
        [0.0, 0.3, 0.6, 0.9],
        20,
        ["true"],
        out_dir=tmp_path / "sweep",
        progress=False,
        plots=False,
    )
    rows = sorted(s["rows"], key=lambda r: r["zis"])
    assert all(r["completed_frac"] == 1.0 for r in rows)
    steps = [r["steps_mean"] for r in rows]
    mins = [r["crb_min_mean"] for r in rows]
    assert all(b > a for a, b in pairwise(steps)), steps
    assert all(b < a for a, b in pairwise(mins)), mins


@pytest.mark.slow
def test_nc_estimated_positions_take_longer():
    """Fig. 3b / Fig. 4 with estimated positions: fluctuations and oscillations near waypoints
    make paths longer and missions slower than with true positions (10 runs per z_is)."""
    scen = scenario.load("noncollaborative")
    zs = [0.0, 0.3, 0.6]
    seeds = list(range(10))
    out = {}
    for positions in ("true", "estimated"):
        res = engine.simulate(
            scen,
            Options(positions=positions),
            [s for _ in zs for s in seeds],
            [z for z in zs for _ in seeds],
        )
        for z in zs:
            rs = [r for r in res if r.z_is == z]
            out[positions, z] = (
                np.mean([r.steps for r in rs]),
                np.mean([r.path_length[0] for r in rs]),
                np.mean([r.completed for r in rs]),
            )
    for z in zs:
        assert out["estimated", z][0] > 1.5 * out["true", z][0]
        assert out["estimated", z][1] > 1.5 * out["true", z][1]
        assert out["estimated", z][2] == 1.0


# -- collaborative --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def co():
    scen = scenario.load("collaborative")
    res = engine.simulate(scen, Options(positions="true"), [0] * len(ZIS), list(ZIS), record=True)
    return scen, {r.z_is: r for r in res}


def _centre(scen):
    A = scen.anchor_positions()
    i = int(np.argmin(np.linalg.norm(A - A.mean(axis=0), axis=1)))
    return i, A[i]


def test_co_five_anchors_one_in_the_centre(co):
    scen, _ = co
    A = scen.anchor_positions()
    assert len(A) == 5 and len(scen.agents) == 2
    i, c = _centre(scen)
    others = np.delete(A, i, axis=0)
    assert np.linalg.norm(c - others.mean(axis=0)) < 1.0
    # the centre anchor is surrounded by the others (inside their convex hull)
    ang = np.sort(np.arctan2(*(others - c).T[::-1]))
    assert np.max(np.diff(np.concatenate([ang, ang[:1] + 2 * np.pi]))) < np.pi


def test_co_missions_pass_the_centre_anchor_and_avoid_it(co):
    scen, res = co
    _, c = _centre(scen)
    eta = scen.params.eta_thres
    # planned legs (straight lines between start and waypoints) come within eta of the centre
    # anchor: its repulsion acts, for both agents
    for a in scen.agents:
        pts = [np.array(a.start), *(np.array(w) for w in a.waypoints)]
        near = min(seg_point_dist(c, p, q) for p, q in pairwise(pts))
        assert near < eta, a.id
    for z, r in res.items():
        d = np.linalg.norm(r.truth - c, axis=-1)
        assert d.min() > eta / 2, f"z_is={z}: {d.min():.2f} m from the centre anchor"


def test_co_agents_keep_apart(co):
    scen, res = co
    for z, r in res.items():
        d = np.linalg.norm(r.truth[:, 0] - r.truth[:, 1], axis=-1)
        assert d.min() > scen.params.eta_thres / 2, f"z_is={z}: agents {d.min():.2f} m apart"


def test_co_links_to_anchors_and_between_agents_are_lost_at_some_steps(co):
    scen, res = co
    for z, r in res.items():
        ah, nh = r.record["a_heard"], r.record["n_heard"]
        for k, a in enumerate(scen.agent_ids):
            assert not ah[:, k].all(), f"z_is={z}: {a} never loses an anchor"
            assert ah[:, k].any(axis=-1).all()  # but always hears some anchor
        link = nh[:, 0, 1]
        assert (nh[:, 0, 1] == nh[:, 1, 0]).all()  # reciprocal
        assert not link.all() and link.any(), f"z_is={z}"
        lost = ~link
        assert lost.mean() > 0.05  # lost for a while, not a flicker
        # intermittent: in range, out of range, and in range again
        first_on = int(np.argmax(link))
        assert lost[first_on:].any() and link[first_on + int(np.argmax(lost[first_on:])) :].any()


def test_co_every_zis_completes_with_true_positions(co):
    scen, res = co
    for z, r in res.items():
        assert r.completed, f"z_is={z}"
        assert r.steps < scen.params.max_steps


def test_co_claims_mission_time_not_monotone_and_no_clear_crb_reduction(co):
    """Section IV.A.2: the mission time does not necessarily increase with z_is, and the CRB
    does not fall steadily with z_is as in the non-collaborative scenario."""
    _, res = co
    steps = [res[z].steps for z in ZIS]
    assert any(b < a for a, b in pairwise(steps)), steps
    mins = [res[z].crb.min() for z in ZIS]
    assert any(b > a for a, b in pairwise(mins)), mins


@pytest.mark.slow
def test_co_estimated_positions_sometimes_an_agent_cannot_complete():
    """Section IV.A.2: with estimated positions oscillations near waypoints may continue for
    long periods, and an agent may not complete its mission (here at high z_is)."""
    scen = scenario.load("collaborative")
    res = engine.simulate(scen, Options(positions="estimated"), list(range(10)), [0.9] * 10)
    assert not all(r.agent_completed.all() for r in res)


# -- the figure set --------------------------------------------------------------------------


def test_reproduce_cli_parser():
    import argparse

    from isapf.reproduce import add_parser, cmd_reproduce

    ap = argparse.ArgumentParser(prog="isapf")
    sub = ap.add_subparsers(dest="command")
    add_parser(sub)
    a = ap.parse_args(["reproduce", "--out", "x", "--runs", "7", "--jobs", "1"])
    assert a.func is cmd_reproduce and a.runs == 7 and a.jobs == 1 and a.out == "x"
    assert cmd_reproduce(argparse.Namespace(**{**vars(a), "runs": 0})) == 2


@pytest.mark.slow
def test_reproduce_writes_the_figure_set(tmp_path):
    import json

    from isapf.plots import png_size
    from isapf.reproduce import reproduce

    out = tmp_path / "figs"
    n = reproduce(out, runs=2, jobs=1, work_dir=tmp_path / "work", progress=False)
    for name in n["figures"]:
        w, h = png_size(out / name)
        assert 300 < w < 2500 and 200 < h < 2000, name
    for f in ("fig2_force_fields", "fig3a_paths_true", "fig3d_rmse_estimated", "fig4_steps"):
        assert f"{f}.png" in n["figures"]
    saved = json.loads((out / "numbers.json").read_text())
    assert saved["fig4"]["runs"] == 2 and len(saved["fig4"]["rows"]) == 20
    assert saved["made_by"]["version"] and len(saved["made_by"]["commit"] or "x" * 40) == 40
    e6 = saved["errata6"]["rows"][0]  # completed-only durations with intervals, what it shows
    assert e6["steps_completed"]["n"] <= e6["runs"] and len(e6["completed_ci95"]) == 2
    # ERRATA 5: the paper's construction is the exact gradient for one agent
    assert saved["gradient_angles"]["1_agent/paper"]["median_deg"] < 1e-6
    assert saved["gradient_angles"]["2_agents/paper"]["median_deg"] > 1.0
