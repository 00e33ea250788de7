"""Grids over any option (isapf.grid, isapf.sweep_run): cells, resume across grids, fault
plans, changed scenario parameters, and rows that reproduce alone with `isapf run`."""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from isapf import cli
from isapf.grid import SweepError, parse_axis
from isapf.params import Options
from isapf.sweep import RUNS_FILE, SWEEP_FILE, run_sweep

ROOT = Path(__file__).resolve().parents[1]
SCEN = "noncollaborative"
#: Short missions (some complete with true positions, some are capped): seconds per test.
SHORT = {"max_steps": [260]}
KW = dict(progress=False, plots=False)


def _lines(d: Path) -> list[dict]:
    return [json.loads(x) for x in (d / RUNS_FILE).read_text().splitlines() if x.strip()]


def _rows(d: Path) -> dict[tuple, dict]:
    """runs.jsonl rows by (cell key, run), without the wall time."""
    out = {}
    for r in _lines(d):
        k = (json.dumps(r["cell"], sort_keys=True), r["run"])
        assert k not in out, f"duplicate row {k}"
        out[k] = {a: v for a, v in r.items() if a != "wall_s"}
    return out


STAT_KEYS = (
    "completed_frac",
    "steps_mean",
    "steps_std",
    "completed",
    "completed_ci95",
    "capped",
    "steps_completed",
    "steps_km_median",
    "crb_min",
    "cell",
    "command",
)


def test_parse_axis_names_types_and_errors():
    assert parse_axis("gradient=exact,paper") == ("gradient", ["exact", "paper"])
    assert parse_axis("fade_is=false,true") == ("fade_is", [False, True])
    assert parse_axis("z_is=0:0.2:0.1") == ("zis", [0.0, 0.1, 0.2])
    assert parse_axis("d_star=1,3") == ("d_star", [1.0, 3.0])
    assert parse_axis("max_steps=100,200") == ("max_steps", [100, 200])
    assert parse_axis("faults=none,a.toml") == ("faults", [None, "a.toml"])
    for bad, frag in (
        ("gradient=bogus", "gradient 'bogus': expected one of"),
        ("fade_is=maybe", "'maybe' is not true or false"),
        ("max_steps=10.5", "whole numbers"),
        ("sens_range=-1", "params.sens_range: must be > 0"),
        ("u_max=-1", "u_max -1.0: must be >= 0"),
        ("bogus=1", "unknown axis 'bogus'"),
        ("gradient", "expected NAME=VALUES"),
        ("zis=0,0", "duplicate"),
    ):
        with pytest.raises(SweepError, match="--grid") as e:
            parse_axis(bad)
        assert frag in str(e.value), (bad, str(e.value))


def test_cli_bad_grid_exits_2_naming_the_value(tmp_path, capsys):
    out = str(tmp_path / "x")
    kill = tmp_path / "kill.toml"
    kill.write_text('[[faults]]\nid = "k"\nkind = "kill"\nnode = "agent1"\nstep = 10\n')
    for argv, frag in (
        (["--grid", "gradient=bogus"], "gradient 'bogus'"),
        (["--grid", "zis=0,1", "--zis", "0"], "give the axis once"),
        (["--grid", "fade_is=true", "--grid", "fade_is=false"], "given twice"),
        (["--grid", f"faults=none,{kill}"], "radio faults only, not kill"),
        (["--executor", "dask", "--jobs", "-3"], "--jobs"),
    ):
        assert cli.main(["sweep", SCEN, *argv, "--runs", "1", "--out", out]) == 2
        assert frag in capsys.readouterr().err, argv


def test_2x2x2_grid_gives_the_rows_of_the_eight_one_cell_sweeps(tmp_path):
    grid = {"gradient": ["exact", "paper"], "fade_is": [False, True], **SHORT}
    s = run_sweep(SCEN, [0.0, 0.6], 2, ["true"], seed=4, grid=grid, out_dir=tmp_path / "g", **KW)
    assert len(s["rows"]) == 8 and s["missions_run"] == 16
    big = _rows(tmp_path / "g")
    assert len(big) == 16
    n = 0
    for g in ("exact", "paper"):
        for f in (False, True):
            for z in (0.0, 0.6):
                d = tmp_path / f"one-{g}-{f}-{z}"
                one = run_sweep(
                    SCEN,
                    [z],
                    2,
                    ["true"],
                    seed=4,
                    options=Options(gradient=g, fade_is=f),
                    grid=SHORT,
                    out_dir=d,
                    **KW,
                )
                rows = _rows(d)
                assert rows.items() <= big.items()
                (cell,) = one["rows"]
                (want,) = [
                    r
                    for r in s["rows"]
                    if r["gradient"] == g and r["fade_is"] == f and r["zis"] == z
                ]
                assert {k: cell[k] for k in STAT_KEYS} == {k: want[k] for k in STAT_KEYS}
                n += len(rows)
    assert n == 16
    assert any(r["completed"] for r in s["rows"]) and any(r["capped"] for r in s["rows"])


def test_resume_across_grids_reuses_shared_cells(tmp_path):
    out = tmp_path / "r"
    run_sweep(SCEN, [0.0, 0.3], 1, ["true"], grid=SHORT, out_dir=out, **KW)
    first = _rows(out)
    grid = {"gradient": ["exact", "paper"], **SHORT}
    s = run_sweep(SCEN, [0.0, 0.3], 1, ["true"], grid=grid, out_dir=out, resume=True, **KW)
    assert s["missions_run"] == 2  # only the paper cells ran
    fresh = run_sweep(SCEN, [0.0, 0.3], 1, ["true"], grid=grid, out_dir=tmp_path / "f", **KW)
    assert _rows(out) == _rows(tmp_path / "f") and first.items() <= _rows(out).items()
    assert s["rows"] == fresh["rows"]


def _run_command(cmd: str, out: Path) -> str:
    argv = shlex.split(cmd)
    assert argv[:2] == ["isapf", "run"]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "isapf.cli",
            *argv[1:],
            "--no-plots",
            "--rmse-samples",
            "0",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=120,
    )
    assert p.returncode == 0, p.stderr
    return json.loads((out / "summary.json").read_text())["truth_digest"]


def test_changed_parameters_and_fault_plans_reproduce_with_isapf_run(tmp_path):
    plan = str(ROOT / "examples" / "faults" / "beacon_loss.toml")
    grid = {"sens_range": [20.0], "faults": [None, plan], **SHORT}
    s = run_sweep(SCEN, [0.3], 2, ["estimated"], seed=2, grid=grid, out_dir=tmp_path / "p", **KW)
    rows = _lines(tmp_path / "p")
    assert len(rows) == 4 and len(s["rows"]) == 2
    by_f = {r["cell"]["faults"] and r["cell"]["faults"]["file"]: r for r in rows if r["run"] == 1}
    assert by_f[None]["truth_digest"] != by_f[plan]["truth_digest"]  # the plan took effect
    assert (tmp_path / "p" / "scenarios").is_dir()  # sens_range: a scenario file of its own
    for r in by_f.values():
        assert "scenarios/" in r["command"] and "--seed 3" in r["command"]
        assert _run_command(r["command"], tmp_path / f"run{len(r['command'])}") == r["truth_digest"]


def test_a_fault_process_parameter_is_an_axis(tmp_path):
    """--grid fault.p_good_bad=...: each value is a cell of its own plan (the plan file's
    bursty_loss with that field set, written to DIR/faults/), its rows' commands reproduce
    them with `isapf run`, and a field without a plan, or that no fault of the plan has, is a
    GridError naming the axis."""
    plan = str(ROOT / "examples" / "faults" / "bursty.toml")
    grid = {"faults": [plan], "fault.p_good_bad": [0.05, 0.4], "max_steps": [300]}
    s = run_sweep("collaborative", [0.4], 1, ["estimated"], seed=4, grid=grid,
                  out_dir=tmp_path / "g", **KW)  # fmt: skip
    rows = _lines(tmp_path / "g")
    assert len(rows) == 2 and len(s["rows"]) == 2
    assert {r["cell"]["faults"]["set"]["p_good_bad"] for r in rows} == {0.05, 0.4}
    assert rows[0]["truth_digest"] != rows[1]["truth_digest"]
    files = sorted((tmp_path / "g" / "faults").glob("bursty-*.toml"))
    assert len(files) == 2
    for r in rows:
        f = shlex.split(r["command"])[shlex.split(r["command"]).index("--faults") + 1]
        assert f"p_good_bad = {r['cell']['faults']['set']['p_good_bad']}" in Path(f).read_text()
        assert (
            _run_command(r["command"], tmp_path / f"run{r['truth_digest'][:6]}")
            == r["truth_digest"]
        )
    with pytest.raises(SweepError, match=r"fault\.p_good_bad.*give the plan"):
        run_sweep("collaborative", [0.4], 1, ["estimated"], grid={"fault.p_good_bad": [0.1]},
                  out_dir=tmp_path / "e1", **KW)  # fmt: skip
    drop = str(ROOT / "examples" / "faults" / "beacon_loss.toml")
    with pytest.raises(SweepError, match=r"fault\.loss_bad: no fault"):
        run_sweep("collaborative", [0.4], 1, ["estimated"],
                  grid={"faults": [drop], "fault.loss_bad": [0.5]}, out_dir=tmp_path / "e2",
                  **KW)  # fmt: skip
    assert parse_axis("fault.p_good_bad=0:0.2:0.1") == ("fault.p_good_bad", [0.0, 0.1, 0.2])


@pytest.mark.slow
def test_killed_grid_sweep_resumes_without_loss_or_duplicates(tmp_path):
    argv = [
        SCEN,
        "--grid",
        "gradient=exact,paper",
        "--grid",
        "max_steps=200",
        "--zis",
        "0,0.5",
        "--positions",
        "true",
        "--runs",
        "2",
        "--batch",
        "1",
        "--no-progress",
        "--no-plots",
    ]
    assert cli.main(["sweep", *argv, "--out", str(tmp_path / "ref")]) == 0
    out = tmp_path / "killed"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-m", "isapf.cli", "sweep", *argv, "--out", str(out)], env=env, cwd=ROOT
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if (out / RUNS_FILE).exists() and (out / RUNS_FILE).read_text().count("\n") >= 2:
                break
            time.sleep(0.005)
        assert proc.poll() is None, "the sweep ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    n = len(_lines(out))
    assert 2 <= n < 8 and not (out / SWEEP_FILE).exists()
    assert cli.main(["sweep", *argv, "--out", str(out), "--resume"]) == 0
    assert _rows(out) == _rows(tmp_path / "ref")  # _rows fails on a duplicate
    a = json.loads((out / SWEEP_FILE).read_text())
    b = json.loads((tmp_path / "ref" / SWEEP_FILE).read_text())
    assert a["rows"] == b["rows"] and a["missions_run"] == 8 - n


def test_compare_table_and_figure(tmp_path, capsys):
    grid = {"fade_is": [False, True], "max_steps": [120]}
    run_sweep(SCEN, [0.3], 1, ["true"], grid=grid, out_dir=tmp_path / "a", **KW)
    argv = ["compare", str(tmp_path / "a"), "--where", "fade_is=true", "--out"]
    assert cli.main([*argv, str(tmp_path / "c.png")]) == 0
    out = capsys.readouterr().out
    assert "| cell | runs | completed [95 % CI]" in out and out.count("\n") == 3
    assert (tmp_path / "c.png").stat().st_size > 1000
    assert cli.main(["compare", str(tmp_path / "nothing")]) == 2
    assert cli.main(["compare", str(tmp_path / "a"), "--where", "bogus"]) == 2


def test_compare_labels_an_option_fixed_in_one_sweep_and_an_axis_in_another(tmp_path):
    """One sweep fixes filter=none, the other puts filter on its grid: the labels name the
    fixed value as the CLI spells it (filter=none), never Python's None."""
    from isapf.compare import labels, load_rows

    run_sweep(SCEN, [0.3], 1, ["true"], grid={"max_steps": [60]}, out_dir=tmp_path / "a", **KW)
    grid = {"max_steps": [60], "filter": ["none", "ekf"]}
    run_sweep(SCEN, [0.3], 1, ["true"], grid=grid, out_dir=tmp_path / "b", **KW)
    rows = load_rows([str(tmp_path / "a"), str(tmp_path / "b")], ["zis=0.3"])
    labs = labels(rows)
    assert labs == ["sweep=a, filter=none", "sweep=b, filter=none", "sweep=b, filter=ekf"]
    assert not any("None" in lab for lab in labs)
