"""Benchmark: how fast the swarm notices each fault kind and how fast it recovers (FAULTS.md).

Every fault kind runs `--runs` times (default 5) on the collaborative scenario over real
processes (`isapf run --faults`), plus the network-level partition (an agent in its own
network namespace, iptables DROP; root only). Times come from the world's events (each
carries the wall clock `t` at which the world decided it) and the fault's start event:

- detection: from the fault's start to the world's reaction (node_lost, router_lost, the
  first missed_step), seconds;
- recovery: from the end of the fault (lockstep: its fault_end event, at its end step;
  realtime: its start + its duration, the executor's timing) to the node being back
  (node_recovered, router_recovered), seconds; for radio faults, steps from the end of the
  fault until the affected agent's 10-step mean estimate error is back under 1.5 m (the
  world applies radio faults at their step: detection is not a question);
- lockstep, from summary.json: the steps the node was out (`out_steps`), the steps the world
  held waiting for it (`held_steps`) and the wall time of that hold (`hold_s`).

Medians (and min-max) over the runs; writes benchmarks/results/faults.json and prints a
markdown table.

    .venv/bin/python benchmarks/bench_faults.py [--runs 5] [--kinds kill,stop] [--no-netns]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
if str(ROOT) not in sys.path:  # run from a checkout without installing it
    sys.path.insert(0, str(ROOT))

ISAPF = [sys.executable, "-m", "isapf.cli"]
SCEN = "collaborative"
RESULTS = HERE / "results" / "faults.json"
S = 100  # the fault's start step (lockstep)
ERR_OK = 1.5  # m, a 10-step mean estimate error that counts as recovered


def _toml(faults: list[dict[str, Any]]) -> str:
    def val(v: Any) -> str:
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    return "\n".join(
        "[[faults]]\n" + "\n".join(f"{k} = {val(v)}" for k, v in f.items()) + "\n" for f in faults
    )


def run_swarm(
    tmp: Path, name: str, fault: dict[str, Any] | None, *, seed: int, zis: float, extra=()
) -> tuple[dict[str, Any], Any]:
    from isapf.record import read_run

    out = tmp / name
    args = [
        *ISAPF,
        "run",
        SCEN,
        "--zis",
        str(zis),
        "--seed",
        str(seed),
        "--rmse-samples",
        "0",
        "--no-plots",
        "--quiet",
        "--max-steps",
        "6000",
        "--timeout",
        "300",
        *extra,
        "--out",
        str(out),
    ]
    if fault is not None:
        plan = tmp / f"{name}.toml"
        plan.write_text(_toml([fault]))
        args += ["--faults", str(plan)]
    p = subprocess.run(args, capture_output=True, text=True, timeout=400)
    if p.returncode != 0:
        raise RuntimeError(f"{name}: isapf run exited {p.returncode}: {p.stderr[-2000:]}")
    return json.loads((out / "summary.json").read_text()), read_run(out)


def _ev(rec: Any, kind: str, node: str | None = None) -> list[dict[str, Any]]:
    return [e for e in rec.events if e["kind"] == kind and (node is None or e["node"] == node)]


def _first(rec: Any, kind: str, node: str | None = None, after: int = -1) -> dict[str, Any] | None:
    evs = [e for e in _ev(rec, kind, node) if e["step"] >= after]
    return evs[0] if evs else None


def _err(rec: Any, aid: str) -> np.ndarray:
    k = rec.agent_ids.index(aid)
    return np.sqrt(((rec.est[:, k] - rec.truth[:, k]) ** 2).sum(-1))


def _recovery_steps(rec: Any, aids: list[str], end: int) -> int | None:
    """Steps from `end` until every agent's 10-step mean error is under ERR_OK."""
    errs = [_err(rec, a) for a in aids]
    for s in range(end, rec.steps - 9):
        if all(np.nanmean(e[s : s + 10]) <= ERR_OK for e in errs):
            return s - end
    return None


# -- measurements: (summary, record) -> {metric: value} -----------------------------------------


def m_process(node: str, back_s: float | None) -> Callable[[dict, Any], dict[str, Any]]:
    """`back_s`: the realtime duration (s); lockstep times recovery from the fault_end."""

    def f(s: dict, rec: Any) -> dict[str, Any]:
        (start,) = _ev(rec, "fault_start")
        lost = _first(rec, "node_lost", node)
        miss = _first(rec, "missed_step", node)
        back = _first(rec, "node_recovered", node, after=lost["step"] if lost else 0)
        end = _first(rec, "fault_end")
        out: dict[str, Any] = {"completed": s["completed"]}
        if miss:
            out["first_missed_step_s"] = miss["t"] - start["t"]
        if lost:
            out["detect_s"] = lost["t"] - start["t"]
        if back and s.get("mode") == "lockstep" and end:
            out["recover_s"] = back["t"] - end["t"]
        elif back and back_s is not None:
            out["recover_s"] = back["t"] - (start["t"] + back_s)
        if back and lost:
            out["outage_steps"] = back["step"] - lost["step"]
            out["outage_s"] = back["t"] - lost["t"]
        # back in service: its first report after it is back (or after the fault's step if it
        # never was lost), from the fault's start
        first = _first_report_time(rec, node, back["step"] if back else start["step"])
        if first is not None:
            out["first_report_after_s"] = first - start["t"]
        out["restarts"] = s["events"].get("restarts", 0)
        return out

    return f


def _first_report_time(rec: Any, node: str, step: int) -> float | None:
    from isapf.record import iter_messages

    for topic, m, ns in iter_messages(rec.path):
        if topic.endswith(f"/agent/{node}/report") and m.get("step", -1) >= step:
            return ns / 1e9
    return None


def m_router(down_s: float) -> Callable[[dict, Any], dict[str, Any]]:
    def f(s: dict, rec: Any) -> dict[str, Any]:
        (start,) = _ev(rec, "fault_start")
        lost, back = _first(rec, "router_lost"), _first(rec, "router_recovered")
        out: dict[str, Any] = {
            "completed": s["completed"],
            "reconnects": s["events"].get("reconnects", 0),
        }
        if lost:
            out["detect_s"] = lost["t"] - start["t"]
        if back:
            out["recover_s"] = back["t"] - (start["t"] + down_s)
        return out

    return f


def m_radio(aids: list[str]) -> Callable[[dict, Any], dict[str, Any]]:
    def f(s: dict, rec: Any) -> dict[str, Any]:
        (fl,) = s["faults"]
        end = fl["ended_step"] if fl["ended_step"] is not None else rec.steps
        s0 = fl["started_step"]
        errs = [_err(rec, a) for a in aids]
        roll = [np.convolve(np.nan_to_num(e[s0:end]), np.ones(10) / 10, "valid") for e in errs]
        return {
            "completed": s["completed"],
            "recover_steps": _recovery_steps(rec, aids, end),
            "err_before_m": float(np.nanmean([np.nanmean(e[s0 - 50 : s0]) for e in errs])),
            "err_during_m": float(np.nanmean([np.nanmean(e[s0:end]) for e in errs])),
            "err_worst10_during_m": float(max(r.max() for r in roll)),
        }

    return f


def m_delay(ms: float) -> Callable[[dict, Any], dict[str, Any]]:
    def f(s: dict, rec: Any) -> dict[str, Any]:
        from isapf.record import iter_messages

        t_ns = {
            m["step"]: ns for topic, m, ns in iter_messages(rec.path) if topic.endswith("/truth")
        }
        (start,) = _ev(rec, "fault_start")
        (end,) = _ev(rec, "fault_end")
        dt_in = np.diff([t_ns[t] for t in range(start["step"], end["step"])]) / 1e6
        dt_out = np.diff([t_ns[t] for t in range(end["step"] + 5, end["step"] + 60)]) / 1e6
        return {
            "completed": s["completed"],
            "step_ms_during": float(np.median(dt_in)),
            "step_ms_after": float(np.median(dt_out)),
            "missed_steps": s["events"].get("missed_step", 0),
        }

    return f


def m_drop(node: str, dur: float) -> Callable[[dict, Any], dict[str, Any]]:
    def f(s: dict, rec: Any) -> dict[str, Any]:
        (start,) = _ev(rec, "fault_start")
        miss = _ev(rec, "missed_step", node)
        out: dict[str, Any] = {"completed": s["completed"], "missed_steps": len(miss)}
        if miss:
            out["detect_s"] = miss[0]["t"] - start["t"]
            if s.get("mode") == "realtime":
                out["last_miss_after_end_s"] = miss[-1]["t"] - (start["t"] + dur)
        return out

    return f


def fault_steps(s: dict) -> dict[str, Any]:
    """What the fault did in steps, and the world's hold for it (summary.json, lockstep)."""
    if s.get("mode") != "lockstep" or len(s.get("faults", [])) != 1:
        return {}
    (f,) = s["faults"]
    return {k: f[k] for k in ("out_steps", "held_steps", "hold_s") if k in f}


#: kind -> (fault table, extra run args, z_is, measurement, what the reference run is for)
CASES: dict[str, tuple[dict[str, Any], tuple[str, ...], float, Any]] = {
    "link_cut": (
        {"kind": "link_cut", "between": ["agent1", "agent2"], "step": S, "duration": 100},
        (),
        0.4,
        m_radio(["agent1", "agent2"]),
    ),
    "link_cut_node": (
        {"kind": "link_cut", "node": "agent1", "step": S, "duration": 40},
        (),
        0.4,
        m_radio(["agent1"]),
    ),
    "beacon_loss": (
        {"kind": "beacon_loss", "probability": 0.5, "step": S, "duration": 100},
        (),
        0.4,
        m_radio(["agent1", "agent2"]),
    ),
    "anchor_silence": (
        {"kind": "anchor_silence", "node": "N5", "step": S, "duration": 100},
        (),
        0.4,
        m_radio(["agent1", "agent2"]),
    ),
    "anchor_offset": (
        {"kind": "anchor_offset", "node": "N5", "offset": [4.0, 0.0], "step": S, "duration": 100},
        (),
        0.4,
        m_radio(["agent1", "agent2"]),
    ),
    "delay": (
        {"kind": "delay", "node": "agent1", "delay_ms": 40.0, "step": S, "duration": 100},
        (),
        0.4,
        m_delay(40.0),
    ),
    "drop": (
        {"kind": "drop", "node": "agent1", "probability": 0.5, "step": S, "duration": 100},
        (),
        0.4,
        m_drop("agent1", 1.5),
    ),
    "partition": (
        {"kind": "partition", "node": "agent1", "step": S, "duration": 100},
        (),
        0.4,
        m_process("agent1", 2.5),
    ),
    "router_restart": (
        {"kind": "router_restart", "down_s": 1.0, "step": S},
        (),
        0.4,
        m_router(1.0),
    ),
    "kill": (
        {"kind": "kill", "node": "agent2", "duration": 100, "step": S},
        (),
        0.0,
        m_process("agent2", 1.0),
    ),
    "kill_anchor": (
        {"kind": "kill", "node": "N5", "duration": 50, "step": 50},
        (),
        0.0,
        m_process("N5", 0.5),
    ),
    "stop": (
        {"kind": "stop", "node": "agent2", "duration": 100, "step": S},
        (),
        0.0,
        m_process("agent2", 4.0),
    ),
    "restart": (
        {"kind": "restart", "node": "agent2", "step": S},
        (),
        0.0,
        m_process("agent2", 0.0),
    ),
}


def netns_partition(tmp: Path, seed: int, block_s: float = 4.0) -> dict[str, Any]:
    """One agent in a network namespace, its traffic dropped by iptables for `block_s`."""
    from isapf import netns
    from isapf.record import read_run
    from isapf.zsession import free_port

    sw = f"bench-netns-{os.getpid()}-{seed}"
    out = tmp / f"netns-{seed}"
    procs: list[subprocess.Popen[bytes]] = []
    with netns.NetNS.create() as ns:
        try:
            ep = f"tcp/{ns.host_ip}:{free_port(ns.host_ip)}"
            common = ["--connect", ep, "--swarm", sw]
            quiet: dict[str, Any] = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
            procs.append(subprocess.Popen([*ISAPF, "router", "--listen", ep], **quiet))
            time.sleep(0.5)
            world = subprocess.Popen(
                [
                    *ISAPF,
                    "world",
                    SCEN,
                    *common,
                    *("--zis", "0", "--seed", str(seed)),
                    *("--max-steps", "6000", "--out", str(out), "--no-plots"),
                ],
                **quiet,
            )
            procs.append(world)
            for a in ("N1", "N2", "N3", "N4", "N5"):
                procs.append(subprocess.Popen([*ISAPF, "anchor", "--id", a, *common], **quiet))
            procs.append(subprocess.Popen([*ISAPF, "agent", "--id", "agent1", *common], **quiet))
            argv = ns.exec_argv([sys.executable, "-m", "agent", "--id", "agent2", *common])
            procs.append(subprocess.Popen(argv, **quiet))
            deadline = time.monotonic() + 90
            while time.monotonic() < deadline:
                p = subprocess.run(
                    [*ISAPF, "ctl", "status", *common, "--timeout", "1"],
                    capture_output=True,
                    text=True,
                )
                if p.returncode == 0 and json.loads(p.stdout).get("step", 0) >= 30:
                    break
                time.sleep(0.05)
            t_block = time.time()
            ns.block()
            time.sleep(block_s)
            ns.unblock()
            t_unblock = time.time()
            world.wait(timeout=300)
        finally:
            for p in procs:
                if p.poll() is None:
                    p.terminate()
            for p in procs:
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    p.kill()
    s = json.loads((out / "summary.json").read_text())
    rec = read_run(out)
    lost = _first(rec, "node_lost", "agent2")
    back = _first(rec, "node_recovered", "agent2", after=lost["step"] if lost else 0)
    res: dict[str, Any] = {
        "completed": s["completed"],
        "others_missed": len([e for e in _ev(rec, "missed_step") if e["node"] != "agent2"]),
    }
    if lost:
        res["detect_s"] = lost["t"] - t_block
    if back:
        res["recover_s"] = back["t"] - t_unblock
    return res


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {"runs": len(rows)}
    keys = sorted({k for r in rows for k in r})
    for k in keys:
        vals = [r[k] for r in rows if k in r and r[k] is not None]
        if not vals:
            out[k] = None
        elif all(isinstance(v, bool) for v in vals):
            out[k] = f"{sum(vals)}/{len(rows)}"
        elif all(isinstance(v, int | float) for v in vals):
            out[k] = {
                "median": float(np.median(vals)),
                "min": float(min(vals)),
                "max": float(max(vals)),
                "n": len(vals),
            }
        else:
            out[k] = sorted({str(v) for v in vals})
    return out


#: Kinds whose times are wall-clock (process and network faults): also measured in realtime.
REALTIME_KINDS = ("kill", "kill_anchor", "stop", "restart", "partition", "router_restart")
#: Realtime durations (s) of the cases whose lockstep duration is in steps.
REALTIME_DURATION = {
    "kill": 1.0,
    "kill_anchor": 0.5,
    "stop": 4.0,
    "partition": 2.5,
    "delay": 1.5,
    "drop": 1.5,
}


def fault_step(kind: str) -> int:
    """The lockstep step at which a case's fault starts."""
    return int(CASES[kind][0].get("step", S))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--kinds", help="comma-separated subset of: " + ", ".join(CASES) + ", netns")
    ap.add_argument("--no-netns", action="store_true", help="skip the namespace partition")
    ap.add_argument("--out", default=None, help=f"results file (default {RESULTS.name})")
    ap.add_argument(
        "--realtime",
        type=float,
        metavar="HZ",
        help="run the process and network faults in realtime mode at HZ, each fault at a time "
        f"(the lockstep start step / HZ); kinds: {', '.join(REALTIME_KINDS)}",
    )
    args = ap.parse_args(argv)
    if args.out is None:
        args.out = str(RESULTS if not args.realtime else RESULTS.with_name("faults_realtime.json"))
    if args.realtime:
        kinds = args.kinds.split(",") if args.kinds else list(REALTIME_KINDS)
        bad = [k for k in kinds if k not in REALTIME_KINDS]
        if bad:
            ap.error(f"--realtime: {', '.join(bad)} not measured in realtime mode")
    else:
        kinds = args.kinds.split(",") if args.kinds else [*CASES, "netns"]
    if args.no_netns and "netns" in kinds:
        kinds.remove("netns")
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="bench-faults-") as td:
        tmp = Path(td)
        for kind in kinds:
            rows = []
            t0 = time.monotonic()
            for i in range(args.runs):
                seed = 1 + i
                try:
                    if kind == "netns":
                        from isapf import netns

                        why = netns.unavailable()
                        if why:
                            print(f"netns: skipped ({why})")
                            break
                        rows.append(netns_partition(tmp, seed))
                    else:
                        fault, extra, zis, measure = CASES[kind]
                        if args.realtime:
                            fault = {k: v for k, v in fault.items() if k != "step"}
                            fault["time"] = fault_step(kind) / args.realtime
                            if kind in REALTIME_DURATION:
                                fault["duration"] = REALTIME_DURATION[kind]
                            extra = (*extra, "--mode", "realtime", "--rate", str(args.realtime))
                        s, rec = run_swarm(
                            tmp,
                            f"{kind}-{i}",
                            {"id": kind, **fault},
                            seed=seed,
                            zis=zis,
                            extra=extra,
                        )
                        rows.append({**measure(s, rec), **fault_steps(s)})
                except Exception as e:  # report and go on with the other kinds
                    rows.append({"error": f"{type(e).__name__}: {e}"[:300]})
                print(f"{kind} run {i + 1}/{args.runs}: {rows[-1]}", flush=True)
            if rows:
                results[kind] = summarise(rows)
                results[kind]["wall_s"] = time.monotonic() - t0
    doc = {
        "date": dt.datetime.now().isoformat(timespec="seconds"),
        "host": platform.node(),
        "cpus": os.cpu_count(),
        "load": os.getloadavg(),
        "scenario": SCEN,
        "start_step": S,
        "mode": f"realtime {args.realtime:g} Hz" if args.realtime else "lockstep",
        "command": " ".join(["benchmarks/bench_faults.py", *(argv or sys.argv[1:])]),
        "results": results,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=2))
    print(table(doc))
    return 0


def _fmt(v: Any, unit: str = "") -> str:
    if isinstance(v, dict):
        return f"{v['median']:.2f}{unit} ({v['min']:.2f}-{v['max']:.2f})"
    return "-" if v is None else str(v)


def table(doc: dict[str, Any]) -> str:
    lines = [
        "| fault | detection | recovery | other | completed |",
        "|---|---|---|---|---|",
    ]
    for kind, r in doc["results"].items():
        det = _fmt(r.get("detect_s"), " s") if "detect_s" in r else "-"
        if "recover_s" in r:
            rec = _fmt(r.get("recover_s"), " s")
        elif "recover_steps" in r:
            rec = _fmt(r.get("recover_steps"), " steps")
        else:
            rec = "-"
        other = {
            k: _fmt(v)
            for k, v in r.items()
            if k not in ("detect_s", "recover_s", "recover_steps", "completed", "runs", "wall_s")
        }
        lines.append(
            f"| {kind} | {det} | {rec} | {', '.join(f'{k} {v}' for k, v in other.items())} "
            f"| {r.get('completed', '-')} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
