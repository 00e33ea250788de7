"""Sweeps (isapf.sweep): flag parsing, the runs file, resume after a kill, parallel workers."""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # the checkout may not be installed into the venv
    sys.path.insert(0, str(ROOT))

from isapf import engine, scenario  # noqa: E402
from isapf.params import Options  # noqa: E402
from isapf.sweep import (  # noqa: E402
    COMPLETION_FILE,
    CRB_FILE,
    FIG4_FILE,
    META_FILE,
    RUNS_FILE,
    SWEEP_FILE,
    SweepError,
    add_parser,
    cmd_sweep,
    parse_positions,
    parse_zis,
    plot_sweep,
    read_runs,
    run_sweep,
)

SCEN = "noncollaborative"


def _lines(d: Path) -> list[dict]:
    return [json.loads(x) for x in (d / RUNS_FILE).read_text().splitlines() if x.strip()]


def _by_key(rows: list[dict]) -> dict[tuple, dict]:
    return {(r["zis"], r["positions"], r["run"]): r for r in rows}


def _strip_wall(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


# -- parse_zis / parse_positions -------------------------------------------------------------------


def test_parse_zis_inclusive_range_without_float_noise():
    z = parse_zis("0:0.9:0.1")
    assert z == [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]
    assert 0.30000000000000004 not in z
    assert parse_zis("0.2:0.2:0.1") == [0.2]
    assert parse_zis("0:1:0.25") == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert parse_zis("0:0.95:0.1")[-1] == 0.9  # stop not on the grid: not passed


def test_parse_zis_lists_and_mixed():
    assert parse_zis("0,0.3,0.6") == [0.0, 0.3, 0.6]
    assert parse_zis(" 0.4 ") == [0.4]
    assert parse_zis("0:0.4:0.2, 0.9") == [0.0, 0.2, 0.4, 0.9]
    assert parse_zis("-0") == [0.0]


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("", "expected START:STOP:STEP"),
        ("abc", "'abc' is not a number"),
        ("0:1", "START:STOP:STEP"),
        ("0:1:2:3", "START:STOP:STEP"),
        ("0:1:0", "step must be > 0"),
        ("0:1:-0.1", "step must be > 0"),
        ("1:0:0.1", "stop must be >= start"),
        ("-0.1", "must be >= 0"),
        ("0,0.3,0.3", "duplicate"),
        ("0:0.2:0.1,0.1", "duplicate"),
        ("0,,1", "empty value"),
        ("nan", "finite"),
        ("0:1:1e-9", "at most"),
    ],
)
def test_parse_zis_errors_name_the_flag(text, fragment):
    with pytest.raises(SweepError) as e:
        parse_zis(text)
    assert str(e.value).startswith("--zis: ")
    assert fragment in str(e.value)


def test_parse_positions():
    assert parse_positions("true,estimated") == ["true", "estimated"]
    assert parse_positions("estimated") == ["estimated"]
    for bad, frag in (("truth", "unknown mode 'truth'"), ("true,true", "duplicate"), ("", "")):
        with pytest.raises(SweepError, match="^--positions: " + frag):
            parse_positions(bad)


# -- a small sweep --------------------------------------------------------------------------------


def test_small_sweep_rows_counts_files_and_reproducible_rows(tmp_path):
    out = tmp_path / "sw"
    s = run_sweep(SCEN, [0.0, 0.3], 3, ["true"], seed=5, out_dir=out, progress=False)
    for f in (RUNS_FILE, META_FILE, SWEEP_FILE, FIG4_FILE, CRB_FILE):
        assert (out / f).exists(), f
    assert json.loads((out / SWEEP_FILE).read_text()) == s
    assert s["scenario"] == SCEN and s["seed"] == 5 and s["runs"] == 3
    assert [(r["zis"], r["positions"], r["runs"]) for r in s["rows"]] == [
        (0.0, "true", 3),
        (0.3, "true", 3),
    ]
    rows = _lines(out)
    assert len(rows) == 6
    assert sorted((r["zis"], r["run"], r["seed"]) for r in rows) == [
        (z, i, 5 + i) for z in (0.0, 0.3) for i in range(3)
    ]
    for r in rows:
        assert r["steps"] > 0 and r["completed"] is True
        assert r["crb_min"] <= r["crb_mean"] and r["path_length"] > 0
    for agg in s["rows"]:
        mine = [r for r in rows if r["zis"] == agg["zis"]]
        assert agg["steps_mean"] == pytest.approx(sum(r["steps"] for r in mine) / 3)
        assert agg["crb_min_mean"] == pytest.approx(sum(r["crb_min"] for r in mine) / 3)
        assert agg["completed_frac"] == 1.0
    # A row is reproducible alone, with its own seed (seed + run).
    r = next(r for r in rows if r["zis"] == 0.3 and r["run"] == 2)
    scen = scenario.load(SCEN)
    alone = engine.simulate(scen, Options(positions="true"), [5 + 2], [0.3])[0]
    assert alone.truth_digest == r["truth_digest"] and alone.steps == r["steps"]


def test_refuses_existing_dir_without_resume_and_mismatched_resume(tmp_path):
    out = tmp_path / "sw"
    run_sweep(SCEN, [0.0], 1, ["true"], seed=0, out_dir=out, progress=False, plots=False)
    with pytest.raises(SweepError, match="--resume"):
        run_sweep(SCEN, [0.0], 1, ["true"], seed=0, out_dir=out, progress=False)
    with pytest.raises(SweepError, match="seed: directory has 0, asked 1"):
        run_sweep(SCEN, [0.0], 1, ["true"], seed=1, out_dir=out, resume=True, progress=False)
    with pytest.raises(SweepError, match=r"options\.gradient"):
        run_sweep(
            SCEN,
            [0.0],
            1,
            ["true"],
            out_dir=out,
            resume=True,
            progress=False,
            options=Options(gradient="paper"),
        )
    with pytest.raises(SweepError, match="scenario"):
        run_sweep("collaborative", [0.0], 1, ["true"], out_dir=out, resume=True, progress=False)
    # a changed parameter is a different scenario too
    scen = scenario.load(SCEN).with_params(max_steps=1000)
    with pytest.raises(SweepError, match="scenario_digest"):
        run_sweep(scen, [0.0], 1, ["true"], out_dir=out, resume=True, progress=False)
    # the same identity resumes (nothing to do) and may extend the grid
    s = run_sweep(SCEN, [0.0, 0.1], 1, ["true"], out_dir=out, resume=True, progress=False)
    assert s["missions_run"] == 1 and len(_lines(out)) == 2


def test_read_runs_ignores_only_a_truncated_last_line(tmp_path):
    p = tmp_path / RUNS_FILE
    good = json.dumps({"zis": 0.0, "positions": "true", "run": 0, "seed": 0}) + "\n"
    p.write_text(good + good.replace('"run": 0', '"run": 1') + '{"zis": 0.0, "posi')
    rows, n = read_runs(p)
    assert [r["run"] for r in rows] == [0, 1] and n == 2 * len(good)
    p.write_text(good + "garbage\n")  # a complete but broken last line: also a torn write
    assert len(read_runs(p)[0]) == 1
    p.write_text(good + "garbage\n" + good)
    with pytest.raises(SweepError, match="line 2"):
        read_runs(p)


def test_cli_wiring_and_flag_errors(tmp_path, capsys):
    ap = argparse.ArgumentParser(prog="isapf")
    sub = ap.add_subparsers(dest="cmd")
    add_parser(sub)
    args = ap.parse_args(["sweep", SCEN, "--zis", "0:0.1", "--out", str(tmp_path / "x")])
    assert args.func is cmd_sweep
    assert args.func(args) == 2
    assert "--zis: range '0:0.1' must be START:STOP:STEP" in capsys.readouterr().err
    args = ap.parse_args(["sweep", SCEN, "--positions", "true,bogus", "--out", str(tmp_path / "x")])
    assert cmd_sweep(args) == 2
    assert "--positions: unknown mode 'bogus'" in capsys.readouterr().err
    flags = ["--zis", "0", "--runs", "1", "--positions", "true", "--no-progress", "--no-plots"]
    args = ap.parse_args(["sweep", SCEN, *flags, "--out", str(tmp_path / "y")])
    assert cmd_sweep(args) == 0
    assert len(_lines(tmp_path / "y")) == 1


# -- parallel workers and resume after a kill ------------------------------------------------------


@pytest.mark.slow
def test_jobs2_gives_the_same_rows_as_jobs1(tmp_path):
    kw = dict(seed=3, progress=False, plots=False)
    grid = ([0.0, 0.4], 2, ["true", "estimated"])
    s1 = run_sweep(SCEN, *grid, jobs=1, out_dir=tmp_path / "j1", **kw)
    s2 = run_sweep(SCEN, *grid, jobs=2, out_dir=tmp_path / "j2", **kw)
    assert s1["rows"] == s2["rows"]
    r1, r2 = _by_key(_lines(tmp_path / "j1")), _by_key(_lines(tmp_path / "j2"))
    assert len(r1) == len(r2) == 8
    assert {k: v["truth_digest"] for k, v in r1.items()} == {
        k: v["truth_digest"] for k, v in r2.items()
    }
    assert _strip_wall(sorted(r1.values(), key=str)) == _strip_wall(sorted(r2.values(), key=str))


@pytest.mark.slow
def test_killed_sweep_resumes_to_the_uninterrupted_result(tmp_path):
    grid = dict(zis_values=[0.0, 0.3], runs=2, positions_list=["true", "estimated"], seed=7)
    ref = run_sweep(SCEN, **grid, out_dir=tmp_path / "ref", progress=False, plots=False)

    out = tmp_path / "killed"
    code = (
        "from isapf.sweep import run_sweep\n"
        f"run_sweep({SCEN!r}, {grid['zis_values']!r}, {grid['runs']}, "
        f"{grid['positions_list']!r}, seed={grid['seed']}, out_dir={str(out)!r}, "
        "progress=False, plots=False, batch=1)\n"  # one mission per call: rows trickle in
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, cwd=str(ROOT))
    try:
        deadline = time.monotonic() + 120
        runs = out / RUNS_FILE
        while time.monotonic() < deadline and proc.poll() is None:
            if runs.exists() and runs.read_text().count("\n") >= 2:
                break
            time.sleep(0.005)
        assert proc.poll() is None, "the sweep ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    partial = _lines(out)
    assert 2 <= len(partial) < 8
    assert not (out / SWEEP_FILE).exists()
    with open(out / RUNS_FILE, "a") as f:  # as if killed in the middle of a write
        f.write('{"zis": 0.3, "positions": "estimated", "ru')

    s = run_sweep(SCEN, **grid, out_dir=out, resume=True, progress=False, plots=False)
    assert s["missions_run"] == 8 - len(partial)
    assert s["rows"] == ref["rows"]
    rows = _lines(out)  # parses every line: the torn line was cut off
    assert len(rows) == 8 and len(_by_key(rows)) == 8
    want = {k: v["truth_digest"] for k, v in _by_key(_lines(tmp_path / "ref")).items()}
    assert {k: v["truth_digest"] for k, v in _by_key(rows).items()} == want


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
def test_killed_parallel_sweep_workers_exit_and_resume_with_jobs2(tmp_path):
    grid = dict(zis_values=[0.0, 0.6], runs=3, positions_list=["estimated"], seed=11)
    ref = run_sweep(SCEN, **grid, out_dir=tmp_path / "ref", progress=False, plots=False)
    out = tmp_path / "killed"
    code = (
        "from isapf.sweep import run_sweep\n"
        f"run_sweep({SCEN!r}, {grid['zis_values']!r}, {grid['runs']}, "
        f"{grid['positions_list']!r}, seed={grid['seed']}, out_dir={str(out)!r}, "
        "progress=False, plots=False, batch=1, jobs=2)\n"
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, cwd=str(ROOT))
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 120
        runs = out / RUNS_FILE
        while time.monotonic() < deadline and proc.poll() is None:
            if runs.exists() and runs.read_text().count("\n") >= 1:
                break
            time.sleep(0.005)
        assert proc.poll() is None, "the sweep ended before it could be killed"
        workers = [
            c for c in _children(proc.pid) if "spawn_main" in Path(f"/proc/{c}/cmdline").read_text()
        ]
        assert len(workers) == 2
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        t0 = time.monotonic()
        while any(_alive(w) for w in workers) and time.monotonic() - t0 < 10:
            time.sleep(0.05)
        assert not any(_alive(w) for w in workers), "orphaned workers kept running"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        for w in workers:  # only the workers this test started
            if _alive(w):
                os.kill(w, signal.SIGKILL)
    n_partial = len(_lines(out))
    assert 1 <= n_partial < 6
    s = run_sweep(SCEN, **grid, out_dir=out, resume=True, jobs=2, progress=False, plots=False)
    assert s["missions_run"] == 6 - n_partial and s["rows"] == ref["rows"]
    want = {k: v["truth_digest"] for k, v in _by_key(_lines(tmp_path / "ref")).items()}
    assert {k: v["truth_digest"] for k, v in _by_key(_lines(out)).items()} == want


def test_options_other_than_positions_reach_the_engine(tmp_path):
    opts = Options(gradient="paper", positions="estimated")
    s = run_sweep(
        SCEN, [0.5], 1, ["true"], options=opts, out_dir=tmp_path / "o", progress=False, plots=False
    )
    assert s["options"]["gradient"] == "paper" and "positions" not in s["options"]
    row = _lines(tmp_path / "o")[0]
    alone = engine.simulate(scenario.load(SCEN), replace(opts, positions="true"), [0], [0.5])[0]
    assert alone.truth_digest == row["truth_digest"]


def test_plot_sweep_redraws_from_sweep_json(tmp_path):
    out = tmp_path / "p"
    run_sweep(SCEN, [0.0, 0.2], 1, ["true"], out_dir=out, progress=False, plots=False)
    assert not (out / FIG4_FILE).exists()
    made = plot_sweep(out)
    assert [p.name for p in made] == [FIG4_FILE, CRB_FILE, COMPLETION_FILE]
    assert all(p.stat().st_size > 1000 for p in made)
    with pytest.raises(SweepError, match="sweep summary"):
        plot_sweep(tmp_path / "nothing")


@pytest.mark.parametrize("name", ["noncollaborative", "collaborative"])
def test_benchmark_baseline_reproduces_engine_missions_with_true_positions(name):
    """benchmarks/baseline.py (loops + least_squares) runs the engine's missions."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import baseline
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    scen = scenario.load(name)
    opts = Options(positions="true")
    e = engine.simulate(scen, opts, [1], [0.4])[0]
    b = baseline.simulate_mission(scen, opts, 1, 0.4)
    assert b.steps == e.steps and b.completed == e.completed
    assert np.abs(b.truth - e.truth).max() < 1e-9
    assert np.abs(b.crb - e.crb).max() < 1e-9
    assert np.allclose(b.path_length, e.path_length, rtol=0, atol=1e-9)
