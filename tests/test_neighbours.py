"""Bounded local networks (`neighbours = K`) and the `field-N` scenarios.

K >= N - 1 is the paper's full network: the digests of main before K existed. A bounded K
keeps the engines' contracts: the scalar brain's bits, batch independence, determinism.
"""

from __future__ import annotations

import math
import subprocess
from dataclasses import replace

import numpy as np
import pytest

from agent import brain, scalar
from isapf import engine, neighbourhood, scenario
from isapf.params import Options, Params

#: Missions (seed 3) whose full-network digests a K >= N - 1 must reproduce.
FULL = [("collaborative", 0.4), ("noncollaborative", 0.9), ("swarm-8", 0.3)]


def _full(name: str, z: float) -> str:
    """The mission's digest with the full network (no K), made here: nothing CPU-pinned."""
    return engine.simulate(scenario.load(name), Options(), [3], [z])[0].truth_digest


@pytest.mark.parametrize(("name", "z"), FULL)
def test_k_at_least_n_minus_1_is_todays_method(name: str, z: float) -> None:
    scen = scenario.load(name)
    na = len(scen.agents)
    full = _full(name, z)
    for k in (na - 1, 10**6):
        r = engine.simulate(scen, Options(neighbours=k), [3], [z])[0]
        assert r.truth_digest == full, k


def test_a_bounded_k_changes_the_mission_and_is_deterministic() -> None:
    scen = scenario.load("swarm-8")
    a = engine.simulate(scen, Options(neighbours=2), [3, 4], [0.3, 0.3])
    b = engine.simulate(scen, Options(neighbours=2), [3], [0.3])[0]
    assert a[0].truth_digest == b.truth_digest  # a mission in a batch = the mission alone
    assert b.truth_digest != _full("swarm-8", 0.3)
    assert b.completed


def test_local_network_picks_the_nearest_by_measured_range_ties_by_slot() -> None:
    p = Params()
    na, K = 6, 2
    cfg = brain.AgentConfig(
        params=p,
        options=Options(),
        own=np.array([0]),
        n_agents=na,
        waypoints=np.zeros((1, 1, 2)),
        n_wp=np.array([1]),
        obstacles=np.zeros((0, 2)),
        radii=np.zeros(0),
        z_is=np.array([0.0]),
        neighbours=K,
    )
    rss = np.array([[-40.0, -60.0, -50.0, -50.0, -45.0, -41.0]])
    heard = np.array([[False, True, True, True, True, False]])  # slot 5 is the nearest, unheard
    obs = brain.Obs(
        step=0,
        a_pos=np.zeros((1, 0, 2)),
        a_rss=np.zeros((1, 0)),
        a_heard=np.zeros((1, 0), bool),
        n_pos=np.arange(na * 2, dtype=float).reshape(1, na, 2),
        n_var=np.ones((1, na)),
        n_info=np.zeros((1, na, 3)),
        n_rss=rss,
        n_heard=heard,
    )
    _, lobs, onehot = brain.local_network(cfg, obs)
    # slot 4 (-45 dB) then the tie at -50 dB goes to slot 2, the lower one
    assert lobs.n_pos[0].tolist() == [[0.0, 0.0], [8.0, 9.0], [4.0, 5.0]]
    assert lobs.n_heard[0].tolist() == [False, True, True]
    assert onehot.tolist() == [True, False, False]


@pytest.mark.parametrize(("name", "k"), [("swarm-8", 2), ("field-16", None), ("field-36", 3)])
def test_scalar_equals_brain_with_k(name: str, k: int | None) -> None:
    from test_scalar import FIELDS, _slice, assert_same

    scen = scenario.load(name)
    opts = Options(**dict(scen.options)) if k is None else Options(neighbours=k)
    log: list[tuple[brain.Obs, brain.AgentState]] = []

    def keep(obs: brain.Obs, state: brain.AgentState) -> None:
        if obs.step % 11 == 0:
            log.append((obs, state))

    engine.simulate(scen, opts, [5], [0.4], on_observe=keep, links=False)  # as agents get it
    assert len(log) > 10
    for a in range(0, len(scen.agents), 3):
        cfg = engine.agent_config(scen, opts, np.array([0.4]), (1,), np.array([a]))
        assert cfg.bounded
        for obs, state in log:
            o = brain.Obs(step=obs.step, **{f: _slice(getattr(obs, f), a) for f in FIELDS})
            assert scalar.supports(cfg, o)
            s = brain.AgentState(**{f: _slice(v, a) for f, v in vars(state).items()})
            assert_same(cfg, s, o)


def test_neighbours_flag_and_param_validation() -> None:
    with pytest.raises(ValueError, match="neighbours"):
        Options(neighbours=-1)
    with pytest.raises(ValueError, match="neighbours"):
        Options(neighbours=2.5)  # type: ignore[arg-type]
    with pytest.raises(scenario.ScenarioError, match=r"params\.neighbours"):
        scenario.from_dict(
            {
                "name": "x",
                "anchors": [{"id": "a", "pos": [0, 0]}],
                "agents": [{"id": "g", "start": [1, 1], "waypoints": [[2, 2]]}],
                "params": {"neighbours": 2.5},
            }
        )
    assert dict(scenario.load("swarm-64").options) == {"neighbours": scenario.SWARM_NEIGHBOURS}
    assert Options().neighbours == 0  # the paper's full network by default


# -- field-N ----------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 7, 16, 100, 1000])
def test_field_layout(n: int) -> None:
    s = scenario.load(f"field-{n}")
    assert s.name == f"field-{n}" and len(s.agents) == n
    assert dict(s.options)["neighbours"] == scenario.FIELD_NEIGHBOURS
    assert s == scenario.load(f"field-{n}")  # deterministic
    a = s.anchor_positions()
    pts = [np.array([g.start, *g.waypoints]) for g in s.agents]
    allp = np.concatenate(pts)
    # every waypoint and start is more than eta_thres from every anchor
    d = np.sqrt(((allp[:, None] - a[None]) ** 2).sum(-1))
    assert d.min() > s.params.eta_thres
    # anchors cover the area: every point has >= 3 anchors within sens_range
    assert ((d <= s.params.sens_range).sum(axis=1) >= 3).all()
    # tours stay in their own cells: two agents' tours never come within eta_thres
    cells = np.floor(np.array([p.mean(axis=0) for p in pts]) / scenario.FIELD_CELL)
    assert len({tuple(c) for c in cells}) == n
    for p, c in zip(pts, cells, strict=True):
        lo = c * scenario.FIELD_CELL + (scenario.FIELD_CELL / 2 - 4.0) - 1e-9
        assert (p >= lo).all() and (p <= lo + 8.0 + 2e-9).all()
    # constant density: area per agent about one cell, whatever n
    if n >= 16:
        span = allp.max(axis=0) - allp.min(axis=0) + scenario.FIELD_CELL
        assert 0.8 < span.prod() / (n * scenario.FIELD_CELL**2) < 1.5


def test_field_hears_a_bounded_number_of_others() -> None:
    """Agents within the hearing range stay the same few whatever N (cells are fixed)."""
    r = neighbourhood.hearing_range(Params())
    counts = []
    for n in (100, 1000):
        s = scenario.load(f"field-{n}")
        x = s.starts()
        i, j = neighbourhood.pairs_within(x, r + 2 * 4.0 * math.sqrt(2))
        deg = np.bincount(np.concatenate([i, j]), minlength=n)
        counts.append(deg.max())
    assert counts[0] == counts[1] <= 50


def test_field_mission_completes_in_process() -> None:
    scen = scenario.load("field-16")
    r = engine.simulate(scen, Options(**dict(scen.options)), [1], [0.3])[0]
    assert r.completed and r.steps < scen.params.max_steps


def test_hearing_range_bounds_every_draw() -> None:
    from isapf import channel

    p = Params()
    d = neighbourhood.hearing_range(p)
    assert channel.sample(np.array(d), np.array(neighbourhood.Z_MAX), p) < channel.sensitivity(p)
    assert math.sqrt(-2.0 * math.log(0.5 / 2**52)) < neighbourhood.Z_MAX


def test_anchor_slots_bounds_what_one_agent_hears() -> None:
    s = scenario.load("field-400")
    p = s.params
    a = s.anchor_positions()
    k = neighbourhood.anchor_slots(a, p)
    r = neighbourhood.hearing_range(p)
    q = np.random.default_rng(0).uniform(a.min() - r, a.max() + r, (4000, 2))
    worst = ((np.sqrt(((q[:, None] - a[None]) ** 2).sum(-1)) <= r).sum(axis=1)).max()
    assert worst <= k < len(a)


@pytest.mark.slow
def test_processes_equal_inprocess_on_field_16_with_k_4(tmp_path) -> None:
    """A real swarm: 16 agent and 9 anchor processes, K = 4 from the scenario's [params];
    the CRB every 7th step (`--crb-every`) in both engines, the same series."""
    from swarm_util import run_cli, summary, swarm_name

    common = ["field-16", "--zis", "0.3", "--seed", "2", "--max-steps", "120"]
    common += ["--no-plots", "--rmse-samples", "0", "--quiet", "--crb-every", "7"]
    run_cli(["run", *common, "--engine", "inprocess", "--out", str(tmp_path / "in")])
    run_cli(["run", *common, "--swarm", swarm_name("k4"), "--out", str(tmp_path / "proc")])
    a, b = summary(tmp_path / "in"), summary(tmp_path / "proc")
    assert b["engine"] == "processes" and a["engine"] == "inprocess"
    assert a["options"]["neighbours"] == b["options"]["neighbours"] == 4
    assert b["steps"] == a["steps"]
    assert b["truth_digest"] == a["truth_digest"]
    assert b["events"].get("missed_step", 0) == 0
    assert a["crb_every"] == b["crb_every"] == 7
    assert a["crb_mean"] == pytest.approx(b["crb_mean"], rel=1e-12)
    assert a["crb_min"] == pytest.approx(b["crb_min"], rel=1e-12)


# -- the world's work on links -------------------------------------------------------------------


@pytest.mark.parametrize(("name", "k"), [("swarm-16", 4), ("field-36", 3)])
def test_link_lists_give_the_dense_paths_bits(name: str, k: int) -> None:
    """Observations on link lists (work growing with the links) = the all-pairs arrays."""
    from dataclasses import replace

    scen = scenario.load(name)
    scen = replace(scen, params=scen.params.with_(max_steps=150))
    o = Options(neighbours=k)
    a = engine.simulate(scen, o, [2, 5], [0.3, 0.0], links=False)
    b = engine.simulate(scen, o, [2, 5], [0.3, 0.0], links=True)
    for x, y in zip(a, b, strict=True):
        assert x.truth_digest == y.truth_digest
        assert np.array_equal(x.crb, y.crb)


@pytest.mark.parametrize(("name", "dense_anchors"), [("field-36", False), ("swarm-16", True)])
def test_link_lists_cut_the_links_a_fault_cuts(name: str, dense_anchors: bool) -> None:
    """The world process observes on link lists with its faults' (and presence's) cuts:
    each agent hears exactly the links, with the RSS, that the dense arrays give."""
    from isapf.observation import LinkFaults
    from world import brain as wb
    from world import links as wl

    scen = scenario.load(name)
    na, nb = len(scen.agents), len(scen.anchors)
    rnd = np.random.default_rng(7)
    truth = (scen.starts() + rnd.normal(0.0, 2.0, (na, 2)))[None]
    cfg = wb.WorldConfig.for_scenario(scen, np.array([4], dtype=np.uint64))
    bea = wb.Beacons(
        scen.anchor_positions()[None], truth.copy(), np.full((1, na), 0.1), np.zeros((1, na, 3))
    )
    gg = rnd.random((1, na, na)) < 0.3
    gg = gg | gg.transpose(0, 2, 1)
    cuts = LinkFaults(aa_cut=rnd.random((1, na, nb)) < 0.3, gg_cut=gg)
    for t, f in ((3, None), (4, cuts)):
        d = wb.observe(cfg, t, truth, bea, with_truth=False, faults=f)
        lo = wl.observe_links(
            cfg, t, truth, bea, with_truth=False, dense_anchors=dense_anchors, faults=f
        )
        assert lo.n_slot is not None
        for i in range(na):
            got = {
                int(j): r for j, r, h in zip(lo.n_slot[0, i], lo.n_rss[0, i], lo.n_heard[0, i]) if h
            }
            want = {int(j): r for j, r in enumerate(d.n_rss[0, i]) if d.n_heard[0, i, j]}
            assert got == want
            if dense_anchors:
                assert np.array_equal(lo.a_heard[0, i], d.a_heard[0, i])
            else:
                assert lo.a_slot is not None
                got_a = {
                    int(j): r
                    for j, r, h in zip(lo.a_slot[0, i], lo.a_rss[0, i], lo.a_heard[0, i])
                    if h
                }
                want_a = {int(j): r for j, r in enumerate(d.a_rss[0, i]) if d.a_heard[0, i, j]}
                assert got_a == want_a
        if f is not None:  # the cuts did cut something that was heard
            assert (wb.observe(cfg, t, truth, bea, with_truth=False).n_heard & gg).any()


@pytest.mark.parametrize("n", [70, 150])
def test_strips_crb_equals_the_dense_crb(n: int) -> None:
    from isapf import fisher

    s = scenario.load(f"field-{n}")
    p = s.params
    x = s.starts() + np.random.default_rng(n).normal(0.0, 3.0, (n, 2))
    x[: n // 5, 0] = x[0, 0]  # agents on one vertical line: a strip boundary case
    dense = fisher.crb(x, s.anchor_positions(), gamma=p.gamma, sens_range=p.sens_range)
    strips = fisher.crb_strips(x, s.anchor_positions(), p.gamma, p.sens_range)
    assert strips == pytest.approx(dense, rel=1e-9)


def test_crb_every_flag_is_checked() -> None:
    from swarm_util import ISAPF

    p = subprocess.run(
        [*ISAPF, "run", "field-16", "--crb-every", "0"], capture_output=True, text=True, timeout=60
    )
    assert p.returncode == 2 and "--crb-every" in p.stderr


def test_crb_every_k_holds_the_last_value() -> None:
    from dataclasses import replace

    scen = scenario.load("swarm-8")
    scen = replace(scen, params=scen.params.with_(max_steps=40))
    a = engine.simulate(scen, Options(), [1], [0.3])[0]
    b = engine.simulate(scen, Options(), [1], [0.3], crb_every=10)[0]
    assert a.truth_digest == b.truth_digest
    assert np.array_equal(a.crb[::10], b.crb[::10])
    assert np.array_equal(b.crb[10:20], np.full(10, b.crb[10]))


def test_a_large_inprocess_run_writes_its_summary_without_a_recording(tmp_path) -> None:
    from isapf import rundir

    n = rundir.FULL_RECORD_MAX_AGENTS + 1
    scen = scenario.load(f"field-{n}")
    scen = replace(scen, params=scen.params.with_(max_steps=3))
    s = rundir.run_inprocess(scen, Options(neighbours=4), seed=1, z_is=0.3, out=tmp_path)
    assert s["steps"] == 3 and s["recording"].startswith("none")
    assert (tmp_path / "summary.json").exists() and not (tmp_path / "recording.mcap").exists()
    r = engine.simulate(scen, Options(neighbours=4), [1], [0.3])[0]
    assert s["truth_digest"] == r.truth_digest


@pytest.mark.slow
def test_a_bounded_swarm_with_faults_gives_the_inprocess_digest(tmp_path) -> None:
    """The world process on link lists with a fault plan's cuts (a link cut, a silent anchor)
    and a process fault (presence): the in-process engine, which emulates the same plan on
    the dense arrays, gives the same truth digest and the same fault steps."""
    from swarm_util import run_cli, summary, swarm_name

    plan = tmp_path / "plan.toml"
    plan.write_text(
        '[[faults]]\nid = "cut"\nkind = "link_cut"\nbetween = ["agent00000", "agent00001"]\n'
        "step = 10\nduration = 50\n\n"
        '[[faults]]\nid = "quiet"\nkind = "anchor_silence"\nnode = "anchor00000"\n'
        "step = 20\nduration = 50\n\n"
        '[[faults]]\nid = "hang"\nkind = "stop"\nnode = "agent00005"\nstep = 30\nduration = 20\n'
    )
    common = ["field-16", "--zis", "0.3", "--seed", "2", "--max-steps", "120", "--faults"]
    common += [str(plan), "--no-plots", "--rmse-samples", "0", "--quiet"]
    run_cli(["run", *common, "--engine", "inprocess", "--out", str(tmp_path / "in")])
    run_cli(["run", *common, "--swarm", swarm_name("kf"), "--out", str(tmp_path / "proc")])
    a, b = summary(tmp_path / "in"), summary(tmp_path / "proc")
    assert b["engine"] == "processes" and a["options"]["neighbours"] == 4
    assert b["truth_digest"] == a["truth_digest"]
    steps = {f["id"]: (f["started_step"], f["ended_step"]) for f in b["faults"]}
    assert steps == {f["id"]: (f["started_step"], f["ended_step"]) for f in a["faults"]}
    assert steps == {"cut": (10, 60), "quiet": (20, 70), "hang": (30, 50)}
    assert b["events"].get("missed_step", 0) == 0
    # ... and the plan did change the mission (else the cuts would be untested)
    clean = common[: common.index("--faults")] + common[common.index("--faults") + 2 :]
    run_cli(["run", *clean, "--engine", "inprocess", "--out", str(tmp_path / "clean")])
    assert summary(tmp_path / "clean")["truth_digest"] != a["truth_digest"]
