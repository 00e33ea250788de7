"""Fault plans and the radio faults over real processes (`isapf run --faults`): each checks an
invariant before the fault (the run equals the clean one up to the fault's step, bit for bit)
and again after recovery (the mission completes, the estimate error returns under a bound,
the record is complete), plus what the swarm must do during the fault (FAULTS.md). The
network and process faults in lockstep are checked by tests/test_fault_examples.py (one test
per example plan); this file keeps the lone agent's kill and the realtime faults.

The clean reference is the in-process engine with the same scenario and seed (the contract of
test_swarm.py: a fault-free lockstep run over processes gives the same truth).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from swarm_util import agent_messages, run_cli, summary, swarm_name

EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "faults"
SCEN = "collaborative"
SEED = 1
ZIS = 0.4
SIGMA_TR = 0.001  # the scenario's motion noise (params.sigma_tr)
#: the mean estimate error over the 150 steps after a fault's recovery that an agent must be
#: back under (m), or twice its mean error in the clean run if that is more. Clean runs of
#: this mission stay at 0.3-1.9 m over 50-step windows; an agent alone in a corner of poor
#: geometry (its neighbour parked out of range after a long outage) at 2-2.7 m; an estimate
#: that was lost, or a restart from anywhere but the last estimate, is off by 5 m or more.
ERR_BOUND = 3.0


# -- helpers ------------------------------------------------------------------------------------


def _toml_value(v: Any) -> str:
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def write_plan(path: Path, faults: list[dict[str, Any]]) -> Path:
    lines = []
    for f in faults:
        lines.append("[[faults]]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in f.items()]
        lines.append("")
    path.write_text("\n".join(lines))
    return path


@dataclass
class Run:
    s: dict[str, Any]  # summary.json
    rec: Any  # isapf.record.RunRecord
    out: Path

    @property
    def ids(self) -> list[str]:
        return list(self.rec.agent_ids)

    def k(self, aid: str) -> int:
        return self.ids.index(aid)

    def events(self, kind: str, node: str | None = None) -> list[dict[str, Any]]:
        return [
            e
            for e in self.rec.events
            if e["kind"] == kind and (node is None or e.get("node") == node)
        ]

    def messages(self, what: str) -> dict[tuple[str, int], dict[str, Any]]:
        """The last recorded obs/report message of each (agent, step)."""
        return agent_messages(self.out, what)

    def error(self) -> np.ndarray:
        """(T, Na) estimate error against the truth (nan where there is no report)."""
        return np.sqrt(((self.rec.est - self.rec.truth) ** 2).sum(axis=-1))


def _read(out: Path) -> Run:
    from isapf.record import read_run

    return Run(summary(out), read_run(out), out)


def clean_run(
    tmp_factory: Any, *, zis: float = ZIS, seed: int = SEED, extra=(), scen: str = SCEN
) -> Run:
    """The in-process run of the same mission (~1.5 s; made by each test, so that the
    reference is always the code under test)."""
    out = tmp_factory.mktemp("clean") / "run"
    run_cli(
        [
            "run",
            scen,
            "--engine",
            "inprocess",
            "--zis",
            str(zis),
            "--seed",
            str(seed),
            "--rmse-samples",
            "0",
            "--no-plots",
            "--quiet",
            *extra,
            "--out",
            str(out),
        ]
    )
    return _read(out)


def faulted_run(
    tmp: Path,
    faults: list[dict[str, Any]] | None,
    *,
    zis: float = ZIS,
    seed: int = SEED,
    extra: tuple[str, ...] = (),
    name: str = "run",
    scen: str = SCEN,
) -> Run:
    out = tmp / name
    args = [
        "run",
        scen,
        "--zis",
        str(zis),
        "--seed",
        str(seed),
        "--rmse-samples",
        "0",
        "--no-plots",
        "--quiet",
        "--swarm",
        swarm_name("f"),
        "--timeout",
        "240",
        *extra,
        "--out",
        str(out),
    ]
    if faults is not None:
        args += ["--faults", str(write_plan(tmp / f"{name}.toml", faults))]
    run_cli(args, timeout=300)
    return _read(out)


def assert_error_back(r: Run, clean: Run, aid: str, t0: int, n: int = 150) -> None:
    """The estimate error of `aid` over steps t0..t0+n is back under the bound."""
    k = r.k(aid)
    bound = max(ERR_BOUND, 2.0 * float(np.nanmean(clean.error()[:, clean.k(aid)])))
    e = r.error()[t0 : t0 + n, k]  # (shorter if the mission ends before)
    assert np.isfinite(e).sum() >= min(20, n), f"{aid}: too few reports after step {t0}"
    assert np.nanmean(e) < bound, (aid, t0, float(np.nanmean(e)), bound)


def assert_same_as_inprocess(r: Run, tmp_factory: Any, plan: Path, **kw: Any) -> None:
    """A radio-fault run over processes = the in-process engine with the same plan."""
    inproc = clean_run(tmp_factory, extra=("--faults", str(plan)), **kw)
    assert r.s["truth_digest"] == inproc.s["truth_digest"]
    assert [(f["id"], f["started_step"], f["ended_step"]) for f in r.s["faults"]] == [
        (f["id"], f["started_step"], f["ended_step"]) for f in inproc.s["faults"]
    ]


def window(clean: Run, start: int = 100, duration: int = 100) -> tuple[int, int]:
    """A radio fault's (step, duration): after the agents have localised, over well before
    the end of the mission (the clean one: a faulted mission can be shorter or longer)."""
    assert start + duration + 100 < clean.s["steps"], (start, duration, clean.s["steps"])
    return start, duration


def same_prefix(a: Run, b: Run, upto: int) -> bool:
    """Truth identical, bit for bit, at steps 0..upto."""
    return bool(np.array_equal(a.rec.truth[: upto + 1], b.rec.truth[: upto + 1]))


def assert_record_complete(r: Run, absent: dict[str, set[int]] | None = None) -> None:
    """The recording is closed, holds the truth of every step, and a report of every agent at
    every step until it was done, except at the steps listed in `absent`."""
    rec = r.rec
    assert rec.complete, "the recording has no footer"
    assert rec.steps == r.s["steps"]
    assert not np.isnan(rec.truth[: rec.steps + 1]).any()
    assert [e["step"] for e in r.events("finished")] == [r.s["steps"]]
    for aid in r.ids:
        k = r.k(aid)
        done = np.nonzero(rec.done[:, k] == 1.0)[0]
        last = int(done[0]) if len(done) else rec.steps
        missing = {t for t in range(last + 1) if np.isnan(rec.est[t, k, 0])}
        assert missing <= (absent or {}).get(aid, set()), (aid, sorted(missing)[:10])


def assert_completed(r: Run) -> None:
    assert r.s["completed"], {a: v["waypoints_reached"] for a, v in r.s["agents"].items()}
    assert all(v["completed"] for v in r.s["agents"].values())


def fault_entry(r: Run, fid: str) -> dict[str, Any]:
    (f,) = [f for f in r.s["faults"] if f["id"] == fid]
    assert f["applied"], f
    return f


def links_of(obs: dict[str, Any], kind: str | None = None) -> set[str]:
    return {ln["tx"] for ln in obs["links"] if kind is None or ln["kind"] == kind}


# -- examples -----------------------------------------------------------------------------------


def test_every_example_loads_and_covers_every_kind():
    """examples/faults/*.toml: valid plans for `isapf run collaborative --faults`, one per
    kind, each with a comment header that says what it does."""
    from isapf.faults import KINDS, load_plan_file
    from isapf.scenario import load

    scen = load(SCEN)
    kinds = set()
    files = sorted(EXAMPLES.glob("*.toml"))
    assert files
    for f in files:
        text = f.read_text()
        header = [ln for ln in text.splitlines() if ln.startswith("#")]
        assert text.startswith("#") and len(header) >= 2, f"{f.name}: no comment header"
        assert "isapf run collaborative" in text, f"{f.name}: no command in the header"
        plan = load_plan_file(f, scen)
        assert plan, f.name
        kinds |= {p.kind for p in plan}
    assert kinds == set(KINDS)


def test_bad_plans_name_the_field(tmp_path: Path):
    from isapf.faults import load_plan_file
    from isapf.scenario import ScenarioError, load

    scen = load(SCEN)
    cases = [
        ({"kind": "kill", "step": 1}, "faults[0].node"),
        ({"kind": "kill", "node": "nobody", "step": 1}, "faults[0].node"),
        ({"kind": "anchor_silence", "node": "agent1", "step": 1}, "faults[0].node"),
        ({"kind": "link_cut", "step": 1}, "link_cut needs"),
        ({"kind": "beacon_loss", "probability": 2.0, "step": 1}, "faults[0].probability"),
        ({"kind": "bursty_loss", "p_good_bad": 0.1, "step": 1}, "needs p_good_bad and"),
        (
            {"kind": "bursty_loss", "p_good_bad": 0.1, "p_bad_good": 1.5, "step": 1},
            "faults[0].p_bad_good",
        ),
        (
            {"kind": "bursty_loss", "p_good_bad": 0, "p_bad_good": 0, "step": 1},
            "faults[0].p_bad_good",
        ),
        ({"kind": "delay", "node": "agent1", "step": 1}, "faults[0].delay_ms"),
        ({"kind": "stop", "node": "agent1"}, "needs a start"),
        ({"kind": "stop", "node": "agent1", "step": 1, "time": 1.0}, "not both"),
        ({"kind": "stop", "node": "agent1", "step": -1}, "faults[0].step"),
        ({"kind": "anchor_offset", "node": "N1", "step": 1}, "faults[0].offset"),
        ({"kind": "kill", "node": "agent1", "step": 1, "color": "red"}, "faults[0].color"),
        ({"kind": "explode", "step": 1}, "faults[0].kind"),
    ]
    for raw, needle in cases:
        p = write_plan(tmp_path / "bad.toml", [raw])
        with pytest.raises(ScenarioError, match=needle.replace("[", r"\[").replace("]", r"\]")):
            load_plan_file(p, scen)


def test_a_fault_id_in_the_scenario_and_the_plan_file_is_refused(tmp_path: Path):
    """Scenario [[faults]] and --faults FILE together: the ids must differ (the default ids,
    kind-index, collide easily), or the second fault would silently never start."""
    from isapf.faults import run_plan
    from isapf.scenario import ScenarioError, load

    stop = {"kind": "stop", "node": "agent1", "step": 5}
    builtin = Path(__file__).resolve().parents[1] / "isapf" / "scenarios" / f"{SCEN}.toml"
    scen_file = tmp_path / "with_faults.toml"
    scen_file.write_text(
        builtin.read_text() + "\n" + write_plan(tmp_path / "s.toml", [stop]).read_text()
    )
    scen = load(str(scen_file))
    plan = write_plan(tmp_path / "plan.toml", [{**stop, "node": "agent2"}])
    with pytest.raises(ScenarioError, match=r"plan.toml: faults\[0\].id: 'stop-0' is also"):
        run_plan(scen, plan)
    ok = write_plan(tmp_path / "ok.toml", [{**stop, "node": "agent2", "id": "other"}])
    got = [(f.id, f.node) for f in run_plan(scen, ok)]
    assert got == [("stop-0", "agent1"), ("other", "agent2")]
    out = tmp_path / "o"
    p = run_cli(["run", str(scen_file), "--faults", str(plan), "--out", str(out)], check=False)
    assert p.returncode == 2 and "is also the id" in p.stderr
    assert not out.exists()


# -- radio ------------------------------------------------------------------------------------


@pytest.mark.slow
def test_link_cut_between_two_agents(tmp_path: Path, tmp_path_factory: Any):
    clean = clean_run(tmp_path_factory)
    S, D = window(clean)
    r = faulted_run(
        tmp_path,
        [
            {
                "id": "cut",
                "kind": "link_cut",
                "between": ["agent1", "agent2"],
                "step": S,
                "duration": D,
            }
        ],
    )
    # before: the clean run, bit for bit, and the agents heard each other
    assert same_prefix(r, clean, S)
    assert_same_as_inprocess(r, tmp_path_factory, tmp_path / "run.toml")
    obs = r.messages("obs")
    assert any("agent2" in links_of(obs[("agent1", t)]) for t in range(S))
    # during: not one agent-agent link, in either direction; anchors still heard
    for t in range(S, S + D):
        if ("agent1", t) in obs:
            assert "agent2" not in links_of(obs[("agent1", t)])
            assert links_of(obs[("agent1", t)], "anchor")
        if ("agent2", t) in obs:
            assert "agent1" not in links_of(obs[("agent2", t)])
    # accounting: the fault window in the summary and in the recording
    f = fault_entry(r, "cut")
    assert (f["started_step"], f["ended_step"]) == (S, S + D)
    assert [e["step"] for e in r.events("fault_start")] == [S]
    assert [e["step"] for e in r.events("fault_end")] == [S + D]
    # after: links come back where the agents are in range, the mission completes
    d = np.sqrt(((r.rec.truth[:, 0] - r.rec.truth[:, 1]) ** 2).sum(-1))
    after = [t for t in range(S + D, r.s["steps"]) if d[t] < 20 and ("agent1", t) in obs]
    assert after and any("agent2" in links_of(obs[("agent1", t)]) for t in after)
    assert_completed(r)
    assert_record_complete(r)
    assert r.s["events"].get("missed_step", 0) == 0


@pytest.mark.slow
def test_link_cut_of_one_node_dead_reckons(tmp_path: Path, tmp_path_factory: Any):
    """All links of agent1 cut: it dead-reckons, its variance grows by the motion noise,
    its information stays finite, and it localises again afterwards."""
    clean = clean_run(tmp_path_factory)
    S, D = window(clean, 120, 40)
    r = faulted_run(
        tmp_path,
        [{"id": "iso", "kind": "link_cut", "node": "agent1", "step": S, "duration": D}],
    )
    assert same_prefix(r, clean, S)
    assert_same_as_inprocess(r, tmp_path_factory, tmp_path / "run.toml")
    k = r.k("agent1")
    rec, obs, rep = r.rec, r.messages("obs"), r.messages("report")
    assert_error_back(r, clean, "agent1", S - 50, n=50)
    for t in range(S, S + D):
        assert obs[("agent1", t)]["links"] == []  # hears nothing
        assert "agent1" not in links_of(obs[("agent2", t)])  # heard by nobody
        assert rep[("agent1", t)]["refs"] == 0
        assert np.isfinite(rep[("agent1", t)]["beacon"]["info"]).all()
        assert np.isfinite(rec.f_is[t, k]).all() and np.isfinite(rec.u[t, k]).all()
    for t in range(S, S + D - 1):
        # dead reckoning: the estimate follows its own command, the variance grows by
        # the motion noise of one step (2 sigma_tr^2: x and y)
        np.testing.assert_allclose(rec.est[t + 1, k], rec.est[t, k] + rec.u[t, k], atol=1e-9)
        # (the estimator's weak regularising prior takes a part in 1e3 of it)
        assert rec.var[t + 1, k] - rec.var[t, k] == pytest.approx(2 * SIGMA_TR**2, rel=1e-2)
    # after: measurements again; the error is back under the bound within 20 steps
    assert obs[("agent1", S + D)]["links"]
    assert_error_back(r, clean, "agent1", S + D + 10)
    assert_completed(r)
    assert_record_complete(r)


@pytest.mark.slow
def test_beacon_loss_is_reproducible(tmp_path: Path, tmp_path_factory: Any):
    P = 0.5
    clean = clean_run(tmp_path_factory)
    S, D = window(clean)
    plan = [{"id": "loss", "kind": "beacon_loss", "probability": P, "step": S, "duration": D}]
    a = faulted_run(tmp_path, plan, name="a")
    b = faulted_run(tmp_path, plan, name="b")
    # the same seed and plan: the same run (keyed draws), different from the clean one
    assert a.s["truth_digest"] == b.s["truth_digest"]
    assert a.s["truth_digest"] != clean.s["truth_digest"]
    assert_same_as_inprocess(a, tmp_path_factory, tmp_path / "a.toml")
    assert same_prefix(a, clean, S)
    # during: about half of the links are lost
    obs = a.messages("obs")
    heard = {
        t: sum(len(obs[(x, t)]["links"]) for x in a.ids if (x, t) in obs) for t in obs_steps(obs)
    }
    before = np.mean([heard[t] for t in range(S - 50, S)])
    end = min(S + D, a.s["steps"])
    during = np.mean([heard[t] for t in range(S, end)])
    assert 0.3 * before < during < 0.7 * before
    # after: the mission completes, the estimates are good at the end
    assert_completed(a)
    assert_record_complete(a)
    for aid in a.ids:
        assert_error_back(a, clean, aid, S + D + 10)


def obs_steps(obs: dict[tuple[str, int], Any]) -> list[int]:
    return sorted({t for _, t in obs})


@pytest.mark.slow
def test_anchor_silence(tmp_path: Path, tmp_path_factory: Any):
    clean = clean_run(tmp_path_factory)
    S, D = window(clean)
    r = faulted_run(
        tmp_path, [{"id": "mute", "kind": "anchor_silence", "node": "N5", "step": S, "duration": D}]
    )
    assert same_prefix(r, clean, S)
    assert_same_as_inprocess(r, tmp_path_factory, tmp_path / "run.toml")
    obs = r.messages("obs")
    heard = lambda t: any("N5" in links_of(obs[(x, t)]) for x in r.ids if (x, t) in obs)  # noqa: E731
    assert all(heard(t) for t in range(S - 20, S))  # the centre anchor: heard by everyone
    assert not any(heard(t) for t in range(S, S + D))
    assert all(heard(t) for t in range(S + D, min(S + D + 20, r.s["steps"])))
    f = fault_entry(r, "mute")
    assert (f["started_step"], f["ended_step"]) == (S, S + D)
    assert_completed(r)
    assert_record_complete(r)


@pytest.mark.slow
def test_anchor_offset_biases_then_recovers(tmp_path: Path, tmp_path_factory: Any):
    DX = 4.0
    clean = clean_run(tmp_path_factory)
    S, D = window(clean)
    r = faulted_run(
        tmp_path,
        [
            {
                "id": "off",
                "kind": "anchor_offset",
                "node": "N5",
                "offset": [DX, 0.0],
                "step": S,
                "duration": D,
            }
        ],
    )
    assert same_prefix(r, clean, S)
    assert_same_as_inprocess(r, tmp_path_factory, tmp_path / "run.toml")
    obs = r.messages("obs")

    def n5(t: int) -> list[list[float]]:
        return [ln["pos"] for x in r.ids for ln in obs[(x, t)]["links"] if ln["tx"] == "N5"]

    assert all(p == [20.0, 20.0] for t in range(S - 5, S) for p in n5(t))
    assert all(p == [20.0 + DX, 20.0] for t in range(S, S + D) for p in n5(t))
    assert all(p == [20.0, 20.0] for t in range(S + D, S + D + 5) for p in n5(t))
    err = r.error()
    before = np.nanmean(err[S - 50 : S])
    during = np.nanmean(err[S + 20 : S + D])
    assert during > before  # the wrong anchor pulls the estimates off
    for aid in r.ids:
        assert_error_back(r, clean, aid, S + D + 30)
    assert_completed(r)
    assert_record_complete(r)


def _check_recovered_state(r: Run, aid: str, step: int) -> int:
    """The new process, started at `step` (the old one's last report is step - 1: a process
    fault lands before its step's observations), resumed from that last report: the same
    waypoint, and an estimate next to the last one (the robot held still; not the truth).
    Returns the step of its first report."""
    rep = r.messages("report")
    assert (aid, step - 1) in rep
    after = min(t for (a, t) in rep if a == aid and t >= step)
    last, first = rep[(aid, step - 1)], rep[(aid, after)]
    assert first["wp"] == last["wp"]  # mission progress kept
    d = math.dist(first["est"], last["beacon"]["pos"])
    assert d < 3.0 * math.sqrt(last["beacon"]["var"]) + 1.0, (first["est"], last["beacon"])
    pids = [p["pid"] for p in r.s["processes"] if p["id"] == aid]
    assert len(pids) == 2 and pids[0] != pids[1]  # really a new process
    return after


# -- network and process faults in lockstep: tests/test_fault_examples.py runs each example ----


@pytest.mark.slow
def test_kill_of_the_only_agent_holds_its_end_step(tmp_path: Path, tmp_path_factory: Any):
    """No agent left: the lockstep world runs the fault's steps without waiting for anyone
    (the plan has it out), then holds the end step until the new process has rejoined; the
    run is the in-process engine's with the same plan."""
    S, D = 100, 40
    plan = [{"id": "k9", "kind": "kill", "node": "agent1", "step": S, "duration": D}]
    r = faulted_run(tmp_path, plan, zis=0.0, scen="noncollaborative")
    inproc = clean_run(
        tmp_path_factory,
        zis=0.0,
        scen="noncollaborative",
        extra=("--faults", str(tmp_path / "run.toml")),
    )
    assert r.s["truth_digest"] == inproc.s["truth_digest"]
    assert [e["step"] for e in r.events("node_lost", "agent1")] == [S]
    assert [e["step"] for e in r.events("node_recovered", "agent1")] == [S + D]
    assert r.s["events"].get("missed_step", 0) == 0
    k = r.k("agent1")
    assert np.all(r.rec.truth[S + 1 : S + D + 1, k] == r.rec.truth[S + 1, k])
    assert _check_recovered_state(r, "agent1", S) == S + D  # its first report: the end step
    f = fault_entry(r, "k9")
    assert (f["out_steps"], f["held_steps"], f["back"]) == (D, 1, True)
    assert_completed(r)


# -- realtime and runtime faults ----------------------------------------------------------------


@pytest.mark.slow
def test_realtime_kill_holds_the_robot_and_runtime_faults(tmp_path: Path):
    """Realtime: a radio fault timed in seconds, a runtime fault through `isapf ctl fault`,
    and a killed agent whose robot holds still while the world keeps ticking."""
    import subprocess
    import time

    from swarm_util import ISAPF, kill_tree

    from isapf.zsession import free_port

    rate = 20.0
    ep = f"tcp/127.0.0.1:{free_port()}"
    sw = swarm_name("rt")
    plan = write_plan(
        tmp_path / "plan.toml",
        [
            {"id": "mute", "kind": "anchor_silence", "node": "N5", "time": 0.5, "duration": 1.0},
            {"id": "k9", "kind": "kill", "node": "agent2", "time": 2.5},
        ],
    )
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [
            *ISAPF,
            "run",
            SCEN,
            "--zis",
            "0.4",
            "--mode",
            "realtime",
            "--rate",
            str(rate),
            "--max-steps",
            "100",
            "--listen",
            ep,
            "--swarm",
            sw,
            "--faults",
            str(plan),
            "--out",
            str(out),
            "--no-plots",
            "--quiet",
            "--rmse-samples",
            "0",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        ctl = None
        while time.monotonic() < deadline:
            p = subprocess.run(
                [
                    *ISAPF,
                    "ctl",
                    "fault",
                    "kind=link_cut",
                    'between=["agent1","N1"]',
                    "duration=1.0",
                    "id=rt-cut",
                    "--connect",
                    ep,
                    "--swarm",
                    sw,
                ],
                capture_output=True,
                text=True,
                timeout=30,
            )
            if p.returncode == 0:
                ctl = json.loads(p.stdout)
                break
            time.sleep(0.3)
        assert ctl is not None and ctl["fault"]["id"] == "rt-cut"
        p = subprocess.run(
            [*ISAPF, "ctl", "fault", "kind=kill", "node=nobody", "--connect", ep, "--swarm", sw],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert p.returncode == 2 and "fault.node" in p.stderr
        proc.communicate(timeout=120)
        assert proc.returncode == 0
    finally:
        if proc.poll() is None:
            kill_tree(proc.pid)
    r = _read(out)
    assert r.s["mode"] == "realtime"
    obs = r.messages("obs")
    # a radio fault timed in seconds: about duration x rate steps without N5
    mute = [
        t
        for t in obs_steps(obs)
        if ("agent1", t) in obs and "N5" not in links_of(obs[("agent1", t)])
    ]
    assert 0.6 * rate <= len(mute) <= 1.5 * rate, mute
    f = fault_entry(r, "mute")
    assert 0.3 * rate <= f["started_step"] <= 0.8 * rate
    # the runtime fault was applied and recorded
    cut = fault_entry(r, "rt-cut")
    assert cut["ended_step"] is not None
    cut_steps = [t for t in range(cut["started_step"], cut["ended_step"]) if ("agent1", t) in obs]
    assert cut_steps and not any("N1" in links_of(obs[("agent1", t)]) for t in cut_steps)
    # the kill: the world keeps ticking at its rate, the dead robot holds still
    (lost,) = r.events("node_lost", "agent2")
    k = r.k("agent2")
    assert r.s["steps"] > lost["step"] + 10
    tr = r.rec.truth[lost["step"] + 1 :, k]
    assert np.all(tr == tr[0])
    assert r.s["steps_per_s"] == pytest.approx(rate, rel=0.3)


def test_a_fault_is_acknowledged_only_by_its_executor():
    """ctl/fault_ack/<sender>: a node acknowledges its own node-side faults, the launcher the
    process faults; anything else is refused (and, secured, the router lets each node query
    only its own key: tests/test_secure.py)."""
    from isapf.fault_parse import parse_plan
    from isapf.faults import FaultPlan
    from isapf.scenario import load
    from world.control import Control

    scen = load(SCEN)
    faults = parse_plan(
        [
            {"id": "d", "kind": "drop", "node": "agent2", "probability": 0.5, "step": 5},
            {"id": "k", "kind": "kill", "node": "agent1", "step": 9, "duration": 3},
        ],
        scen,
        where="test",
    )
    c = Control(list(scen.agent_ids), "lockstep", FaultPlan(scen, faults), lambda: 0, dict)
    for sender, fid in (("agent1", "d"), ("launcher", "d"), ("agent1", "k"), ("agent2", "k")):
        with pytest.raises(PermissionError, match=fid):
            c.ack(sender, {"id": fid, "ok": True})
    assert c.take_ack("d") is None and c.take_ack("k") is None
    assert c.ack("agent2", {"id": "d", "ok": True}) == {"ok": True}
    assert c.ack("launcher", {"id": "k", "ok": True}) == {"ok": True}
    assert c.take_ack("d") == {"id": "d", "ok": True} and c.take_ack("k") is not None
    with pytest.raises(ValueError, match="no fault"):
        c.ack("agent2", {"id": "nope"})
    with pytest.raises(ValueError, match="ctl/fault_ack/"):
        c.handle("fault_ack", {"id": "d"})


def test_bursty_loss_is_a_keyed_gilbert_elliott_chain():
    """bursty_loss: the links' states are a function of (seed, start, step) however often and
    in whatever order they are asked for; over a long fault their bad fraction is the chain's
    stationary p_gb / (p_gb + p_bg), their bursts last 1 / p_bg steps on average, and the
    loss in each state is its own (here 0 in the good state, 1 in the bad one)."""
    from isapf.faults import FaultPlan, parse_plan
    from isapf.scenario import load

    scen = load(SCEN)
    pgb, pbg, T = 0.05, 0.25, 4000
    row = {"kind": "bursty_loss", "p_good_bad": pgb, "p_bad_good": pbg, "step": 10, "id": "b"}

    def plan(seed: int) -> FaultPlan:
        p = FaultPlan(scen, parse_plan([row], scen))
        p.seed = seed
        return p

    a = plan(3)
    f = a.faults[0]
    states = np.stack([np.concatenate([x.ravel() for x in a._bursty_state(t, f)])
                       for t in range(10, 10 + T)])  # fmt: skip
    b = plan(3)  # asked out of order, and again: the same states
    for t in (10 + T - 1, 500, 17, 500, 10):
        got = np.concatenate([x.ravel() for x in b._bursty_state(t, f)])
        np.testing.assert_array_equal(got, states[t - 10])
    assert not np.array_equal(
        np.concatenate([x.ravel() for x in plan(4)._bursty_state(500, f)]), states[490]
    )  # another seed, other draws
    pi = pgb / (pgb + pbg)
    n = states.size
    lam = 1 - pgb - pbg  # the chain's correlation from one step to the next
    assert abs(states.mean() - pi) < 4 * math.sqrt(pi * (1 - pi) / n * (1 + lam) / (1 - lam))
    runs = []  # the lengths of the bad bursts
    for col in states.T:
        edges = np.flatnonzero(np.diff(np.concatenate([[0], col.astype(int), [0]])))
        runs += list(edges[1::2] - edges[::2])
    assert abs(np.mean(runs) - 1 / pbg) < 0.1 / pbg
    # the losses: loss_bad = 1 where bad, loss_good = 0 where good
    lf = a.link_faults(600, (np.ones(2, bool), np.ones(5, bool)), np.ones(2, bool))
    bad_a, bad_g = a._bursty_state(600, f)
    assert lf is not None
    np.testing.assert_array_equal(lf.aa_cut[0], bad_a)
    np.testing.assert_array_equal(lf.gg_cut[0], bad_g | bad_g.T)
