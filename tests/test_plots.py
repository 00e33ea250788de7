"""Figures (isapf.plots): run plots, comparisons, the force fields of Fig. 2."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_record import mission_messages

from isapf import engine, fisher, plots, record, scenario
from isapf.params import Options

ROOT = Path(__file__).resolve().parents[1]

EVENTS = [
    (20, "fault_start", "", {"id": "cut1", "kind": "link_cut"}),
    (35, "fault_end", "", {"id": "cut1", "kind": "link_cut"}),
    (40, "node_lost", "agent1", {"role": "agent"}),
    (44, "node_recovered", "agent1", {"role": "agent"}),
    (50, "fault_start", "A2", {"id": "silence", "kind": "anchor_silent"}),  # never ends
]


def make_run(
    d: Path, name: str, z_is: float, *, steps: int, positions: str = "estimated", summary=True
):
    """A run directory as `isapf run` leaves it: recording.mcap (+ summary.json), with events."""
    scen = scenario.load(name).with_params(max_steps=steps)
    opts = Options(positions=positions)
    res = engine.simulate(scen, opts, [5], [z_is], record=True)[0]
    d.mkdir(parents=True, exist_ok=True)
    meta = {"scenario": scen.to_dict(), "options": opts.to_dict(), "seed": 5, "zis": z_is}
    with record.RecordWriter(d / "recording.mcap", meta=meta, swarm="p") as w:
        for topic, msg, ns in mission_messages(scen, res, swarm="p"):
            if msg["type"] == "metrics":
                w.write_metrics(msg["step"], msg["crb"], msg["rmse"], ns)
                continue
            w.write(topic, msg, ns)
            if msg["type"] == "truth":
                for s, kind, node, detail in EVENTS:
                    if s == msg["step"]:
                        ev = {"type": "event", "step": s, "kind": kind, "node": node}
                        w.write("isapf/p/world/event", ev | {"detail": detail}, ns)
    if summary:
        s = {
            "scenario": name,
            "zis": z_is,
            "positions": positions,
            "gradient": opts.gradient,
            "completed": res.completed,
            "steps": res.steps,
        }
        (d / "summary.json").write_text(json.dumps(s))
    return d, scen, res


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    # long enough to reach waypoint A whatever the (reconstructed) layout: find the arrival
    scen = scenario.load("noncollaborative").with_params(max_steps=1000)
    probe = engine.simulate(scen, Options(), [5], [0.6], record=True)[0]
    first = int(np.flatnonzero(np.diff(probe.record["wp"][:, 0]) > 0)[0]) + 1
    steps = max(first + 40, 160)
    return make_run(tmp_path_factory.mktemp("runs") / "nc", "noncollaborative", 0.6, steps=steps)


def _png_ok(p: Path, min_bytes: int = 15_000) -> None:
    assert p.is_file(), p
    assert p.stat().st_size > min_bytes, (p, p.stat().st_size)
    w, h = plots.png_size(p)
    assert 400 <= w <= 3000 and 300 <= h <= 2000, (p, w, h)


def test_importing_plots_does_not_import_matplotlib():
    code = "import sys, isapf.plots; print('matplotlib' in sys.modules)"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True
    )
    assert out.stdout.strip() == "False"


def test_plot_run_writes_its_pngs(run_dir):
    d, _, _ = run_dir
    made = plots.plot_run(d)
    assert [p.name for p in made] == [
        "paths.png",
        "crb.png",
        "rmse.png",
        "forces.png",
        "force_fields.png",
    ]
    assert all(p.parent == d for p in made)
    for p in made:
        _png_ok(p)


def test_plot_run_out_dir_and_mcap_path(run_dir, tmp_path):
    d, _, _ = run_dir
    made = plots.plot_run(d / "recording.mcap", tmp_path / "figs")
    assert all(p.parent == tmp_path / "figs" for p in made) and len(made) == 5


def test_plot_run_two_agents_without_summary(tmp_path):
    d, _, _ = make_run(tmp_path / "c", "collaborative", 0.4, steps=120, summary=False)
    for p in plots.plot_run(d):
        _png_ok(p)


def test_plot_run_of_a_truncated_recording(run_dir, tmp_path):
    d, _, res = run_dir
    data = (d / "recording.mcap").read_bytes()
    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / "recording.mcap").write_bytes(data[: len(data) * 2 // 3])
    rec = record.read_run(cut)
    assert not rec.complete and 0 < rec.steps < res.steps
    for p in plots.plot_run(cut):
        _png_ok(p, 10_000)


def test_arrivals_and_fault_intervals(run_dir):
    d, _, res = run_dir
    rec = record.read_run(d)
    wp = res.record["wp"][:, 0]
    expect = [(int(s), 0, int(wp[s - 1])) for s in np.flatnonzero(np.diff(wp) > 0) + 1]
    assert plots.arrivals(rec) == expect and expect  # the mission reaches waypoint A
    assert plots.fault_intervals(rec) == [(20, 35, "link_cut"), (50, res.steps, "anchor_silent")]
    assert [e["kind"] for e in rec.events][:4] == [
        "fault_start",
        "fault_end",
        "node_lost",
        "node_recovered",
    ]


def test_rmse_without_metrics_is_computed(tmp_path, run_dir):
    _, scen, res = run_dir
    with record.RecordWriter(tmp_path / "recording.mcap", meta={"scenario": scen.to_dict()}) as w:
        for topic, msg, ns in mission_messages(scen, res):
            if msg["type"] != "metrics":
                w.write(topic, msg, ns)
    rec = record.read_run(tmp_path)
    assert rec.rmse is None
    y, label = plots.run_rmse(rec)
    expect = np.sqrt(((res.truth - res.record["est"]) ** 2).sum(-1).mean(-1))
    assert np.allclose(y, expect, rtol=0, atol=0) and "this run" in label
    _png_ok(plots.plot_rmse(rec, tmp_path))


@pytest.mark.parametrize("what", ["paths", "crb", "rmse"])
def test_plot_compare(tmp_path_factory, tmp_path, what):
    base = tmp_path_factory.getbasetemp() / "compare"
    dirs = []
    for z in (0.9, 0.0, 0.3):
        d = base / f"z{z}"
        if not (d / "recording.mcap").exists():
            make_run(d, "noncollaborative", z, steps=150, positions="true")
        dirs.append(d)
    out = plots.plot_compare(dirs, tmp_path / f"cmp_{what}.png", what=what)
    _png_ok(out)


def test_plot_compare_rejects_bad_input(run_dir, tmp_path):
    d, _, _ = run_dir
    with pytest.raises(ValueError):
        plots.plot_compare([d], tmp_path / "x.png", what="nope")
    with pytest.raises(ValueError):
        plots.plot_compare([], tmp_path / "x.png")


@pytest.mark.parametrize("name", ["noncollaborative", "collaborative"])
def test_force_fields_fast_and_drawn(tmp_path, name):
    """Fig. 2 in < 2 s (CPU time, so that a loaded machine does not fail it); the fields
    themselves (1,600 grid points, batched) in a small fraction of that."""
    import matplotlib.figure  # noqa: F401 - the one-off import is not the figure's cost

    scen = scenario.load(name)
    t0 = time.process_time()
    plots.force_grid(scen, z_is=0.5, waypoint_index=1, grid=40)
    t_grid = time.process_time() - t0
    t0 = time.process_time()
    out = plots.force_fields(scen, tmp_path / "ff.png", z_is=0.5, waypoint_index=1, grid=40)
    t_fig = time.process_time() - t0
    _png_ok(out, 50_000)
    assert t_grid < 0.5, t_grid
    assert t_fig < 2.0, t_fig


@pytest.mark.parametrize("gradient", ["exact", "paper", "paper-printed"])
def test_force_grid_matches_fisher_crb_gradient(gradient):
    scen = scenario.load("collaborative")
    f = plots.force_grid(scen, z_is=0.7, waypoint_index=0, grid=9, gradient=gradient)
    p = scen.params
    starts = scen.starts()
    rng = np.random.default_rng(2)
    for i, j in rng.integers(0, 9, size=(12, 2)):
        agents = starts.copy()
        agents[0] = [f["X"][i, j], f["Y"][i, j]]
        g = fisher.crb_gradient(
            agents,
            scen.anchor_positions(),
            gamma=p.gamma,
            sens_range=p.sens_range,
            method=gradient,
        )[0]
        want = -0.7 * g / np.linalg.norm(g)
        assert np.allclose(f["f_is"][i, j], want, rtol=1e-12, atol=1e-15)
        crb = fisher.crb(agents, scen.anchor_positions(), gamma=p.gamma, sens_range=p.sens_range)
        assert f["crb"][i, j] == pytest.approx(np.sqrt(crb / 2), rel=1e-12)


def test_force_grid_fields_are_what_the_controller_says():
    scen = scenario.load("noncollaborative")
    f = plots.force_grid(scen, z_is=0.5, waypoint_index=0, grid=30)
    goal = np.array(scen.agents[0].waypoints[0])
    P = np.stack([f["X"], f["Y"]], -1)
    d = goal - P
    unit = d / np.linalg.norm(d, axis=-1, keepdims=True)
    assert np.allclose(f["f_a"], scen.params.z_a * unit)
    # repulsion only within eta_thres of an anchor, pointing away from it
    da = np.linalg.norm(P[..., None, :] - scen.anchor_positions(), axis=-1).min(-1)
    nr = np.linalg.norm(f["f_r"], axis=-1)
    assert np.all(nr[da > scen.params.eta_thres] == 0) and np.all(nr[da < 3.0] > 0)
    assert np.allclose(np.linalg.norm(f["f_is"], axis=-1), 0.5)
    with pytest.raises(ValueError):
        plots.force_grid(scen, waypoint_index=7)


def test_force_grid_honours_the_runs_options():
    """The field is the agents' own force code: attraction, fade_is and u_max show in it."""
    scen = scenario.load("noncollaborative")
    base = plots.force_grid(scen, z_is=0.8, grid=20)
    goal = base["goal"]
    P = np.stack([base["X"], base["Y"]], -1)
    dist = np.linalg.norm(goal - P, axis=-1)
    near = dist < 1.0
    assert near.any()
    quad = plots.force_grid(scen, z_is=0.8, grid=20, options=Options(attraction="combined"))
    # quadratic within d*: weaker than the conic pull close to the goal
    na, nq = (np.linalg.norm(f["f_a"], axis=-1)[near] for f in (base, quad))
    assert np.all(nq < na)
    fade = plots.force_grid(scen, z_is=0.8, grid=20, options=Options(fade_is=True))
    fi = np.linalg.norm(fade["f_is"], axis=-1)
    assert np.allclose(fi[near], 0.8 * dist[near]) and np.allclose(fi[dist > 1.0], 0.8)
    capped = plots.force_grid(scen, z_is=0.8, grid=20, options=Options(u_max=0.3))
    assert np.linalg.norm(capped["u"], axis=-1).max() <= 0.3 + 1e-12
    assert np.linalg.norm(base["u"], axis=-1).max() > 0.3


def test_obstacles_are_drawn_and_repel(tmp_path):
    toml = tmp_path / "obst.toml"
    toml.write_text(
        'name = "obst"\n'
        "[[anchors]]\nid = 'B1'\npos = [0.0, 0.0]\n"
        "[[anchors]]\nid = 'B2'\npos = [20.0, 0.0]\n"
        "[[anchors]]\nid = 'B3'\npos = [10.0, 15.0]\n"
        "[[agents]]\nid = 'g'\nstart = [2.0, 5.0]\nwaypoints = [[18.0, 5.0]]\n"
        "[[obstacles]]\npos = [10.0, 5.0]\nradius = 1.5\n"
    )
    scen = scenario.load(str(toml))
    f = plots.force_grid(scen, grid=25)
    P = np.stack([f["X"], f["Y"]], -1)
    near = np.linalg.norm(P - [10.0, 5.0], axis=-1) < 3.0
    assert np.all(np.linalg.norm(f["f_r"], axis=-1)[near] > 0)
    _png_ok(plots.force_fields(scen, tmp_path / "ff.png", grid=25), 30_000)
    d, _, _ = make_run(tmp_path / "run", str(toml), 0.5, steps=80)
    for p in plots.plot_run(d):
        _png_ok(p, 10_000)


def test_plots_of_an_empty_recording_warn_nothing(tmp_path):
    import warnings

    record.RecordWriter(tmp_path / "recording.mcap", meta={}).close()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        made = plots.plot_run(tmp_path)
        made.append(plots.plot_compare([tmp_path], tmp_path / "c.png", what="crb"))
    assert all(p.stat().st_size > 1000 for p in made)


def test_a_swarms_run_plots_are_drawn_as_a_swarm(tmp_path, caplog):
    """Above MANY_AGENTS agents: one force panel of bands (not a panel per agent), no
    per-agent legend; above FIELDS_MAX_AGENTS no force-field figure, and a log says why."""
    d, _, _ = make_run(tmp_path / "f", "field-25", 0.3, steps=20)
    with caplog.at_level("INFO", logger="isapf.plots"):
        made = plots.plot_run(d)
    assert [p.name for p in made] == ["paths.png", "crb.png", "rmse.png", "forces.png"]
    assert "force fields not drawn for 25 agents" in caplog.text
    for p in made:
        _png_ok(p)
    w, h = plots.png_size(d / "forces.png")
    assert h < w  # one panel, not 25 stacked
    # a small swarm keeps a panel per agent
    d2, _, _ = make_run(tmp_path / "s", "swarm-4", 0.3, steps=20)
    plots.plot_run(d2)
    w2, h2 = plots.png_size(d2 / "forces.png")
    assert h2 > w2
