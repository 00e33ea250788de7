"""Every plan in examples/faults/ run as its comment says (the `isapf run ...` line of its
header, over real processes in lockstep), and what its comment claims, checked: completion,
the fault's start and end steps, node_lost / node_recovered, the truth_digest equal (or not)
to the clean run's, and equal to the in-process engine's with the same plan (which makes a
fault experiment reproducible: the engine is a function of scenario, seed and plan).
"""

from __future__ import annotations

import math
import shlex
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from swarm_util import agent_messages, run_cli, summary, swarm_name

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples" / "faults"
#: flags that change where the run goes and what it prints, never what it computes
QUIET = ("--no-plots", "--quiet", "--rmse-samples", "0")


class Run:
    def __init__(self, out: Path) -> None:
        from isapf.record import read_run

        self.out = out
        self.s = summary(out)
        self.rec = read_run(out)

    @property
    def digest(self) -> str:
        return str(self.s["truth_digest"])

    def k(self, aid: str) -> int:
        return list(self.rec.agent_ids).index(aid)

    def events(self, kind: str, node: str | None = None) -> list[dict[str, Any]]:
        return [
            e
            for e in self.rec.events
            if e["kind"] == kind and (node is None or e.get("node") == node)
        ]

    def steps_of(self, kind: str, node: str | None = None) -> list[int]:
        return [int(e["step"]) for e in self.events(kind, node)]

    def fault(self) -> dict[str, Any]:
        (f,) = self.s["faults"]
        assert f["applied"], f
        return dict(f)

    def messages(self, what: str) -> dict[tuple[str, int], dict[str, Any]]:
        return agent_messages(self.out, what)

    def completed(self) -> bool:
        return bool(self.s["completed"]) and all(v["completed"] for v in self.s["agents"].values())


def shipped_command(name: str) -> list[str]:
    """The `isapf run ...` arguments of an example's header comment."""
    for line in (EXAMPLES / f"{name}.toml").read_text().splitlines():
        text = line.lstrip("#").strip()
        if text.startswith("isapf run "):
            args = shlex.split(text)[1:]
            return [str(ROOT / a) if a.startswith("examples/") else a for a in args]
    raise AssertionError(f"{name}.toml: no `isapf run` line in its header")


def run_example(tmp: Path, name: str, *extra: str, tag: str = "") -> Run:
    out = tmp / f"{name}{tag}"
    args = [*shipped_command(name), *QUIET, "--swarm", swarm_name("ex"), "--timeout", "240"]
    run_cli([*args, *extra, "--out", str(out)], timeout=300)
    return Run(out)


class Ref:
    """The in-process engine's run of a plan (no recording: what the checks compare)."""

    def __init__(self, name: str | None) -> None:
        from isapf import engine
        from isapf.faults import FaultPlan, run_plan
        from isapf.params import Options
        from isapf.scenario import load

        args = shipped_command(name or "kill")
        scen = load(args[1])
        file = EXAMPLES / f"{name}.toml" if name else None
        plan = FaultPlan(scen, run_plan(scen, file, "lockstep")) if name else None
        seed, z_is = int(args[args.index("--seed") + 1]), float(args[args.index("--zis") + 1])
        (res,) = engine.simulate(scen, Options(), [seed], [z_is], faults=plan)
        self.digest = res.truth_digest
        self.faults = plan.applied(res.steps) if plan else []
        self.events = res.events or []
        self.completed = dict(zip(scen.agent_ids, res.agent_completed.tolist(), strict=True))

    def fault(self) -> dict[str, Any]:
        (f,) = self.faults
        return dict(f)

    def steps_of(self, kind: str, node: str | None = None) -> list[int]:
        return [
            int(e["step"])
            for e in self.events
            if e["kind"] == kind and (node is None or e.get("node") == node)
        ]


class Refs(dict):  # type: ignore[type-arg]
    """name -> Ref, each run when first asked for ("clean": no plan)."""

    def __missing__(self, name: str) -> Ref:
        self[name] = Ref(None if name == "clean" else name)
        return self[name]


@pytest.fixture(scope="module")
def ref() -> Refs:
    return Refs()


def check_common(r: Run, ref: Refs, name: str, *, clean_digest: bool) -> None:
    """What every example claims: it completes, its fault starts and ends at the plan's
    steps, and its digest is the in-process engine's, and the clean run's or not."""
    assert r.completed(), {a: v["waypoints_reached"] for a, v in r.s["agents"].items()}
    f = r.fault()
    ip = ref[name].fault()
    assert (f["started_step"], f["ended_step"]) == (ip["started_step"], ip["ended_step"])
    assert f["ended_step"] is not None
    assert r.steps_of("fault_end") == [f["ended_step"]]
    assert r.digest == ref[name].digest, "processes and in-process differ"
    assert (r.digest == ref["clean"].digest) is clean_digest
    assert f["out_steps"] == ip["out_steps"]


def links_of(obs: dict[str, Any], kind: str | None = None) -> set[str]:
    return {ln["tx"] for ln in obs["links"] if kind is None or ln["kind"] == kind}


def test_inprocess_engine_emulates_every_kind_in_steps(ref: Refs):
    """What the examples claim, in process (no swarm: fast): a stop and a kill of the same
    steps are the same run; delay, restart and router_restart change nothing in steps; a
    node taken out is lost at its start and back at its end; drops are keyed draws."""
    clean = ref["clean"].digest
    assert ref["kill"].digest == ref["stop"].digest != clean
    for name in ("delay", "restart", "router_restart", "slow"):
        assert ref[name].digest == clean, name
    for name in ("drop", "partition", "kill", "link_cut", "beacon_loss", "bursty"):
        assert ref[name].digest != clean, name
    p = ref["partition"]
    assert p.steps_of("node_lost", "agent1") == [150]
    assert p.steps_of("node_recovered", "agent1") == [250]
    assert p.completed["agent1"]
    d = ref["drop"]
    assert 15 <= len(d.steps_of("missed_step", "agent1")) == d.fault()["out_steps"] <= 45


@pytest.mark.parametrize(
    "fault, needle",
    [
        ('kind = "kill"\nnode = "agent2"\ntime = 2.0', "faults[0].time"),
        ('kind = "stop"\nnode = "agent2"\nstep = 1990\nduration = 20', "faults[0].duration"),
        ('kind = "kill"\nnode = "agent2"\nstep = 5\nrestart_after = 5000', "restart_after"),
    ],
)
def test_a_lockstep_plan_counts_in_steps(tmp_path: Path, fault: str, needle: str):
    """Lockstep refuses a start in seconds and a fault that would end after the last step
    (exit 2, the field named, nothing started)."""
    plan = tmp_path / "p.toml"
    plan.write_text("[[faults]]\n" + fault + "\n")
    out = tmp_path / "o"
    p = run_cli(["run", "collaborative", "--faults", str(plan), "--out", str(out)], check=False)
    assert p.returncode == 2, p.stderr
    assert needle in p.stderr and "Traceback" not in p.stderr
    assert not out.exists()


# -- radio ------------------------------------------------------------------------------------


def test_anchor_offset(tmp_path: Path, ref: Refs):
    r = run_example(tmp_path, "anchor_offset")
    check_common(r, ref, "anchor_offset", clean_digest=False)
    assert (r.fault()["started_step"], r.fault()["ended_step"]) == (200, 350)
    err = np.sqrt(((r.rec.est - r.rec.truth) ** 2).sum(axis=-1))
    assert np.nanmean(err[220:350]) > np.nanmean(err[150:200])  # biased during the fault


def test_anchor_silence(tmp_path: Path, ref: Refs):
    r = run_example(tmp_path, "anchor_silence")
    check_common(r, ref, "anchor_silence", clean_digest=False)
    obs = r.messages("obs")
    heard = [t for (a, t), m in obs.items() if "N5" in links_of(m)]
    assert heard and not [t for t in heard if 200 <= t < 400]
    assert any(t < 200 for t in heard) and any(t >= 400 for t in heard)


def test_beacon_loss(tmp_path: Path, ref: Refs):
    r = run_example(tmp_path, "beacon_loss")
    check_common(r, ref, "beacon_loss", clean_digest=False)
    obs = r.messages("obs")
    n = {t: 0 for t in range(r.s["steps"] + 1)}
    for (_, t), m in obs.items():
        n[t] += len(m["links"])
    before = np.mean([n[t] for t in range(50, 100)])
    during = np.mean([n[t] for t in range(100, min(250, r.s["steps"]))])
    assert 0.3 * before < during < 0.7 * before  # about half of the links


def test_bursty(tmp_path: Path, ref: Refs):
    """Gilbert-Elliott loss over processes: the in-process engine's digest (keyed states and
    losses), not the clean run's, and fewer links heard during the fault (a 31 % mean loss)."""
    r = run_example(tmp_path, "bursty")
    check_common(r, ref, "bursty", clean_digest=False)
    obs = r.messages("obs")
    n = {t: 0 for t in range(r.s["steps"] + 1)}
    for (_, t), m in obs.items():
        n[t] += len(m["links"])
    before = np.mean([n[t] for t in range(50, 100)])
    during = np.mean([n[t] for t in range(100, min(250, r.s["steps"]))])
    assert 0.45 * before < during < 0.85 * before


def test_link_cut(tmp_path: Path, ref: Refs):
    r = run_example(tmp_path, "link_cut")
    check_common(r, ref, "link_cut", clean_digest=False)
    obs = r.messages("obs")
    assert any("agent2" in links_of(obs[("agent1", t)]) for t in range(200))
    for t in range(200, 350):
        assert "agent2" not in links_of(obs[("agent1", t)])
        assert links_of(obs[("agent1", t)], "anchor")


def test_link_cut_node(tmp_path: Path, ref: Refs):
    r = run_example(tmp_path, "link_cut_node")
    check_common(r, ref, "link_cut_node", clean_digest=False)
    obs, k = r.messages("obs"), r.k("agent1")
    for t in range(200, 260):
        assert obs[("agent1", t)]["links"] == []
        assert "agent1" not in links_of(obs[("agent2", t)])
        # dead reckoning: the estimate follows its own commands
        if t < 259:
            np.testing.assert_allclose(
                r.rec.est[t + 1, k], r.rec.est[t, k] + r.rec.u[t, k], atol=1e-9
            )
    assert obs[("agent1", 260)]["links"]


# -- network ------------------------------------------------------------------------------------


def test_delay(tmp_path: Path, ref: Refs):
    r = run_example(tmp_path, "delay")
    check_common(r, ref, "delay", clean_digest=True)
    assert r.s["events"].get("missed_step", 0) == 0
    from isapf.record import iter_messages

    t_ns = {m["step"]: ns for topic, m, ns in iter_messages(r.out) if topic.endswith("/truth")}
    dt = np.diff([t_ns[t] for t in range(100, 200)]) / 1e9
    assert (dt > 0.045).sum() >= 50, dt  # the delay did happen (a lower bound: load adds)


def test_slow(tmp_path: Path, ref: Refs):
    r = run_example(tmp_path, "slow")
    check_common(r, ref, "slow", clean_digest=True)
    assert r.s["events"].get("missed_step", 0) == 0
    from isapf.record import iter_messages

    t_ns = {m["step"]: ns for topic, m, ns in iter_messages(r.out) if topic.endswith("/truth")}
    assert (t_ns[102] - t_ns[100]) / 1e9 > 2 * 2.5  # its two steps took 2.5 s longer each


def test_drop(tmp_path: Path, ref: Refs):
    r = run_example(tmp_path, "drop")
    check_common(r, ref, "drop", clean_digest=False)
    missed = r.steps_of("missed_step")
    assert missed == r.steps_of("missed_step", "agent1")
    assert missed and all(100 <= t < 200 for t in missed)
    assert len(missed) == r.fault()["out_steps"] == ref["drop"].fault()["out_steps"]
    assert missed == ref["drop"].steps_of("missed_step")  # the same keyed draws
    k = r.k("agent1")
    for t in missed:
        assert np.isnan(r.rec.est[t, k, 0])  # its report never came
        assert np.array_equal(r.rec.truth[t + 1, k], r.rec.truth[t, k])  # held still
    assert r.s["events"].get("node_lost", 0) == 0


def test_partition(tmp_path: Path, ref: Refs):
    """The acceptance case: the long-mission agent partitioned; it completes, fault_end
    recorded, node_recovered once."""
    r = run_example(tmp_path, "partition")
    check_common(r, ref, "partition", clean_digest=False)
    assert r.s["agents"]["agent1"]["completed"]
    assert r.steps_of("node_lost", "agent1") == [150]
    assert r.steps_of("node_recovered", "agent1") == [250]
    assert r.steps_of("fault_end") == [250]
    f = r.fault()
    assert f["out_steps"] == 100 and f["held_steps"] == 1 and f["back"] is True
    assert f["hold_s"] > 0
    k = r.k("agent1")
    tr = r.rec.truth[151:251, k]
    assert np.all(tr == tr[0])  # its robot held still while it was out
    other = r.rec.truth[:, 1 - k]
    assert math.dist(other[150], other[250]) > 1.0  # the world ran on without it


def test_router_restart(tmp_path: Path, ref: Refs):
    r = run_example(tmp_path, "router_restart")
    check_common(r, ref, "router_restart", clean_digest=True)
    ev = r.s["events"]
    assert ev.get("router_lost") == 1 and ev.get("router_recovered") == 1
    assert ev.get("reconnects", 0) == 7  # 5 anchors + 2 agents
    assert ev.get("missed_step", 0) == 0 and ev.get("node_lost", 0) == 0
    assert r.fault()["ended_step"] == 200 and r.fault()["hold_s"] >= 1.5


# -- process ------------------------------------------------------------------------------------


def check_resumed(r: Run, aid: str, start: int, back: int) -> None:
    """A new process, back at step `back`, resumed from the last report of the old one (the
    step before the fault's `start`): the same waypoint, an estimate next to the last one
    (not the truth)."""
    rep = r.messages("report")
    last = rep[(aid, start - 1)]
    first = rep[(aid, back)]
    assert first["wp"] == last["wp"]
    d = math.dist(first["est"], last["beacon"]["pos"])
    assert d < 3.0 * math.sqrt(last["beacon"]["var"]) + 1.0
    pids = [p["pid"] for p in r.s["processes"] if p["id"] == aid]
    assert len(pids) == 2 and pids[0] != pids[1]


def check_out(r: Run, aid: str, s0: int, s1: int) -> None:
    """Out for [s0, s1): lost at s0, back at s1 (once each), no report, robot still."""
    assert r.steps_of("node_lost", aid) == [s0]
    assert r.steps_of("node_recovered", aid) == [s1]
    k = r.k(aid)
    assert np.isnan(r.rec.est[s0:s1, k, 0]).all()
    assert not np.isnan(r.rec.est[s1, k, 0])
    tr = r.rec.truth[s0 + 1 : s1 + 1, k]
    assert np.all(tr == tr[0])
    obs = r.messages("obs")
    other = [a for a in r.rec.agent_ids if a != aid]
    assert not any(aid in links_of(obs[(o, t)]) for o in other for t in range(s0, s1 + 1))
    f = r.fault()
    assert f["out_steps"] == s1 - s0 and f["held_steps"] == 1 and f["back"] is True
    assert r.s["events"].get("missed_step", 0) == 0  # the world never waited for it


def test_kill(tmp_path: Path, ref: Refs):
    r = run_example(tmp_path, "kill")
    check_common(r, ref, "kill", clean_digest=False)
    check_out(r, "agent2", 150, 250)
    assert r.s["events"].get("restarts") == 1
    check_resumed(r, "agent2", 150, 250)


def test_stop(tmp_path: Path, ref: Refs):
    r = run_example(tmp_path, "stop")
    check_common(r, ref, "stop", clean_digest=False)
    check_out(r, "agent2", 150, 250)
    assert r.s["events"].get("restarts", 0) == 0  # the same process came back
    assert r.digest == ref["kill"].digest  # as its comment says


def test_restart(tmp_path: Path, ref: Refs):
    r = run_example(tmp_path, "restart")
    check_common(r, ref, "restart", clean_digest=True)
    assert r.steps_of("node_lost", "agent2") == r.steps_of("node_recovered", "agent2") == [150]
    assert r.s["events"].get("restarts") == 1
    assert "forged_hello" not in r.s["malformed"]
    check_resumed(r, "agent2", 150, 150)


#: the kinds whose effect is not the world's own masks: run twice over processes
TWICE = ("delay", "drop", "kill", "partition", "restart", "router_restart", "slow", "stop")


@pytest.mark.slow
@pytest.mark.parametrize("name", TWICE)
def test_two_runs_give_the_same_digest(name: str, tmp_path: Path):
    a = run_example(tmp_path, name, tag="-a")
    b = run_example(tmp_path, name, tag="-b")
    assert a.digest == b.digest
    assert a.s["faults"][0]["out_steps"] == b.s["faults"][0]["out_steps"]
    assert a.s["events"].get("missed_step", 0) == b.s["events"].get("missed_step", 0)


@pytest.mark.slow
def test_a_node_that_never_comes_back_is_recorded_and_the_mission_goes_on(tmp_path: Path):
    """agent2 SIGSTOPped by the plan and then SIGKILLed from outside (restart never): at the
    fault's end step the world holds for it, a bounded time (--join-timeout), then records
    `node_not_back` and runs on without it; agent1 completes its mission."""
    import os
    import signal
    import subprocess
    import time

    import psutil
    from swarm_util import ISAPF, descendants_of_env, kill_tree

    plan = tmp_path / "gone.toml"
    plan.write_text(
        '[[faults]]\nid = "gone"\nkind = "stop"\nnode = "agent2"\nstep = 150\nduration = 1500\n'
    )
    out = tmp_path / "run"
    argv = [*ISAPF, "run", "collaborative", "--zis", "0.4", "--seed", "1", "--faults", str(plan)]
    argv += [*QUIET, "--join-timeout", "15", "--swarm", swarm_name("gone"), "--out", str(out)]
    log = open(tmp_path / "run.log", "w")  # noqa: SIM115
    proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT)
    try:
        killed = None
        deadline = time.monotonic() + 120
        while killed is None and proc.poll() is None and time.monotonic() < deadline:
            for pid in descendants_of_env(proc.pid):
                try:
                    p = psutil.Process(pid)
                    if p.name() == "agent2" and p.status() == psutil.STATUS_STOPPED:
                        os.kill(pid, signal.SIGKILL)
                        killed = pid
                        break
                except psutil.Error:
                    continue
            time.sleep(0.02)
        assert killed is not None, (
            "agent2 was never seen stopped: " + ((tmp_path / "run.log").read_text()[-2000:])
        )
        proc.wait(240)
    finally:
        if proc.poll() is None:
            kill_tree(proc.pid)
        log.close()
    r = Run(out)
    gone = r.events("node_not_back", "agent2")
    assert len(gone) == 1 and gone[0]["step"] == 1650, r.events("node_not_back")
    assert not r.events("node_recovered", "agent2")
    assert r.s["agents"]["agent1"]["completed"] and not r.s["agents"]["agent2"]["completed"]
    # it went on after the hold: steps past the fault's end
    assert r.s["steps"] > 1650
