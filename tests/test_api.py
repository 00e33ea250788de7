"""isapf as a library and a test tool (issue 25): the Python API at the package top, the
pytest fixture and assertions, run directories you can find and describe (endpoint.json,
--run DIR, isapf ls, isapf info), no silent overwrite, and the CLI's shared conventions."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from swarm_util import ISAPF, run_cli

import isapf
from isapf import testing
from isapf.api import options_of

ROOT = Path(__file__).resolve().parents[1]
PARTITION = ROOT / "examples" / "faults" / "partition.toml"
MISSION = {"engine": "inprocess", "seed": 1, "zis": 0.4, "rmse_samples": 0, "plots": False}


def _cli_digest(p: subprocess.CompletedProcess[str]) -> str:
    return next(ln.split()[1] for ln in p.stdout.splitlines() if "truth_digest" in ln)


# -- the API -------------------------------------------------------------------------------


def test_import_isapf_is_light():
    """An agent process imports the package: the API, numpy, zenoh, pandas stay out."""
    code = (
        "import sys, isapf; print(isapf.__version__); "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in "
        "('isapf', 'numpy', 'zenoh', 'pandas', 'matplotlib', 'argparse')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.splitlines() == [isapf.__version__, "['isapf']"]


def test_run_gives_the_cli_digest_and_a_second_run_there_exits_2(tmp_path: Path):
    api_dir, cli_dir = tmp_path / "api", tmp_path / "cli"
    r = isapf.run("collaborative", out=api_dir, **MISSION)
    flags = ["--engine", "inprocess", "--seed", "1", "--zis", "0.4", "--rmse-samples", "0"]
    p = run_cli(["run", "collaborative", *flags, "--out", str(cli_dir), "--no-plots"])
    assert r.digest == _cli_digest(p) == r.summary["truth_digest"]
    assert r.dir == api_dir and r.completed and r.steps == r.summary["steps"] > 0
    assert r.steps + 1 == r.record().T and not list(api_dir.glob("*.png"))  # plots=False
    assert r.argv[:3] == ["isapf", "run", "collaborative"]

    again = run_cli(["run", "collaborative", *flags, "--out", str(cli_dir)], check=False)
    assert again.returncode == 2 and "already holds a run" in again.stderr, again.stderr
    assert "--force" in again.stderr and "Traceback" not in again.stderr
    with pytest.raises(ValueError, match="already holds a run"):
        isapf.run("collaborative", out=api_dir, **MISSION)

    info = run_cli(["info", str(cli_dir)]).stdout
    assert f"steps:         {r.steps}" in info and f"digest:        {r.digest}" in info
    assert "isapf/<swarm>/world/truth" in info and "completed:     yes" in info
    js = json.loads(run_cli(["info", str(cli_dir), "--json"]).stdout)
    assert js["steps"] == r.steps and js["recording"]["messages"] > 0

    forced = isapf.run("collaborative", out=api_dir, force=True, **{**MISSION, "seed": 2})
    assert forced.digest != r.digest and forced.summary["seed"] == 2


def test_options_are_the_flags_of_isapf_run():
    """Every row of the options table that `isapf run` has is a keyword, and the run's own
    flags too; an unknown one is a TypeError naming it, a bad value a ValueError."""
    from isapf.options import rows

    kws = set(options_of("run"))
    assert {o.flag_name[2:].replace("-", "_") for o in rows("run")} <= kws
    assert {"engine", "out", "faults", "secure", "plots", "quiet", "force", "view"} <= kws
    with pytest.raises(TypeError, match="unknown option zzz"):
        isapf.run("collaborative", zzz=1)
    with pytest.raises(ValueError, match="--seed -1: must be >= 0"):
        isapf.run("collaborative", engine="inprocess", seed=-1)
    with pytest.raises(TypeError, match="fade_is='yes': expected True or False"):
        isapf.run("collaborative", fade_is="yes")


def test_method_options_and_faults_reach_the_run(tmp_path: Path):
    r = isapf.run(
        "collaborative",
        out=tmp_path / "r",
        faults=PARTITION,
        fade_is=True,
        d_star=2.0,
        max_steps=300,
        **MISSION,
    )
    assert r.summary["options"]["fade_is"] is True and r.summary["options"]["d_star"] == 2.0
    assert r.steps == 300 and not r.completed
    assert [e["step"] for e in r.events_of("node_lost", "agent1")] == [150]
    testing.assert_lost_and_recovered(r, "agent1", lost_at=150, recovered_at=250)
    with pytest.raises(AssertionError, match="mission not completed after 300 steps"):
        testing.assert_completed(r)
    with pytest.raises(AssertionError, match="agent2: never lost"):
        testing.assert_lost_and_recovered(r, "agent2")
    with pytest.raises(AssertionError, match=r"expected lost at step 140 \(\+-5\)"):
        testing.assert_lost_and_recovered(r, "agent1", lost_at=140, within=5)
    clean = isapf.run("collaborative", out=tmp_path / "c", max_steps=300, **MISSION)
    with pytest.raises(AssertionError, match="truth digests differ"):
        testing.assert_same_digest(r, clean)
    testing.assert_digest_differs(r, clean)
    testing.assert_no_missed_step(clean)


def test_sweep_and_load_runs(tmp_path: Path):
    pytest.importorskip("pandas")
    out = tmp_path / "sw"
    s = isapf.sweep(
        "collaborative", zis="0.2,0.4", runs=3, positions="estimated", out=out, plots=False
    )
    df = isapf.load_runs(out)
    assert len(df) == 6 == s.summary["missions_run"]  # a row a mission
    assert list(df.columns[:6]) == ["zis", "positions", "run", "seed", "completed", "steps"]
    assert sorted(set(df["zis"])) == [0.2, 0.4] and df["steps"].dtype.kind == "i"
    # sweep.json: a schema, no field overwritten, "not reached" is null plus a flag
    assert s.summary["schema"] == 2
    for row in s.rows:
        assert isinstance(row["crb_mean"], float) and row["crb_mean_stats"]["n"] == 3
        km, reached = row["steps_km_median"], row["steps_km_median_reached"]
        assert (km is None and reached is False) or (isinstance(km, float) and reached)


def test_sweep_json_not_reached_is_null(tmp_path: Path):
    s = isapf.sweep(
        "collaborative", zis="0.4", runs=2, positions="estimated", out=tmp_path, plots=False,
        grid=["max_steps=20"],
    )  # fmt: skip
    (row,) = s.rows
    assert row["completed"] == 0 and row["steps_km_median"] is None
    assert row["steps_km_median_reached"] is False


def test_load_runs_without_pandas_says_what_to_install(tmp_path: Path):
    code = textwrap.dedent(
        """
        import sys
        sys.modules["pandas"] = None  # not installed
        import isapf
        try:
            isapf.load_runs(".")
        except ImportError as e:
            print(e)
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "isapf[analysis]" in out.stdout


# -- the pytest plugin ----------------------------------------------------------------------


def test_the_fixture_stops_what_a_run_left_also_when_the_test_fails(tmp_path: Path):
    """A user's test file outside the project: the fixture comes with the installed package
    (entry point pytest11); its run dir is under tmp_path; a process left running while a
    run was going is stopped at teardown of a failing test."""
    pids = tmp_path / "pids.json"
    (tmp_path / "test_user.py").write_text(
        textwrap.dedent(
            f"""
            import json, subprocess
            from isapf.testing import assert_completed, assert_lost_and_recovered

            def test_partition(isapf_run, tmp_path):
                r = isapf_run("collaborative", zis=0.4, seed=1, rmse_samples=0,
                              faults={str(PARTITION)!r})
                assert r.dir.parent == tmp_path and r.summary["engine"] == "processes"
                assert_lost_and_recovered(r, "agent1", lost_at=150, recovered_at=250)
                assert_completed(r)

            def test_fails_with_a_process_left(isapf_run):
                with isapf_run.tracking():  # as if a run had left it
                    left = subprocess.Popen(["sleep", "600"])
                isapf_run("collaborative", engine="inprocess", max_steps=5, rmse_samples=0)
                json.dump({{"left": left.pid}}, open({str(pids)!r}, "w"))
                assert False, "the test fails"
            """
        )
    )
    p = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test_user.py"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=240,
        env={**os.environ, "PYTEST_ADDOPTS": ""},
    )
    assert "1 failed, 1 passed" in p.stdout, p.stdout + p.stderr
    left = json.loads(pids.read_text())["left"]
    assert not Path(f"/proc/{left}").exists()


# -- run directories you can find ---------------------------------------------------------------


@pytest.mark.slow
def test_a_running_swarm_is_found_by_its_run_dir_and_by_ls(tmp_path: Path):
    out = tmp_path / "live"
    proc = subprocess.Popen(
        [*ISAPF, "run", "collaborative", "--mode", "realtime", "--rate", "20", "--out",
         str(out), "--quiet", "--no-plots", "--rmse-samples", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        ep_file = out / "endpoint.json"
        deadline = time.monotonic() + 60
        while not ep_file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        ep = json.loads(ep_file.read_text())
        assert ep["scenario"] == "collaborative" and ep["endpoint"].startswith("tcp/")
        status = None
        while time.monotonic() < deadline:
            st = run_cli(["ctl", "status", "--run", str(out)], check=False, timeout=30)
            if st.returncode == 0 and json.loads(st.stdout).get("step", 0) > 0:
                status = json.loads(st.stdout)
                break
            time.sleep(0.3)
        assert status is not None and status["state"] == "running"
        ls = json.loads(run_cli(["ls", "--connect", ep["endpoint"], "--json"]).stdout)
        (row,) = [s for s in ls["swarms"] if s["swarm"] == ep["swarm"]]
        assert row["scenario"] == "collaborative" and row["step"] >= status["step"]
        assert row["nodes"] == {"agent": 2, "anchor": 5, "world": 1}
        text = run_cli(["ls", "--connect", ep["endpoint"]]).stdout
        assert ep["swarm"] in text and "2 agent, 5 anchor, 1 world" in text
        running = run_cli(["info", str(out)]).stdout
        assert "running (no summary yet)" in running and ep["swarm"] in running
        assert run_cli(["ctl", "stop", str(out)]).returncode == 0  # the directory, as --run
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=30)
    info = run_cli(["info", str(out)]).stdout
    s = json.loads((out / "summary.json").read_text())
    assert f"digest:        {s['truth_digest']}" in info and f"steps:         {s['steps']}" in info
    bad = run_cli(["ctl", "status", "--run", str(out), "--timeout", "2"], check=False)
    assert bad.returncode == 3 and "Traceback" not in bad.stderr  # its router is gone


# -- the CLI's conventions ----------------------------------------------------------------------


def _commands():
    from isapf.cli import build_parser

    return next(a for a in build_parser()._actions if a.dest == "command").choices


def test_version_and_a_closed_pipe():
    v = run_cli(["--version"])
    assert v.stdout.strip() == f"isapf {isapf.__version__}"
    p = subprocess.run(
        f"{' '.join(ISAPF)} scenarios | head -1", shell=True, capture_output=True, text=True
    )
    assert p.stdout.startswith("collaborative") and p.stderr == "", p.stderr


def test_every_command_has_a_description_examples_and_no_empty_choice():
    for name, p in _commands().items():
        assert p.description, name
        assert p.epilog and p.epilog.startswith(("examples:", "example:")), name
        assert "\n  isapf " in p.format_help(), name  # the examples kept as written
        for a in p._actions:
            assert "" not in (a.choices or ()), (name, a.dest)


def test_quiet_and_jobs_alike_everywhere():
    cmds = _commands()
    for name in ("run", "sweep", "reproduce"):
        flags = {o for a in cmds[name]._actions for o in a.option_strings}
        assert {"--quiet", "--no-progress"} <= flags, name
    jobs = {n: a.default for n, p in cmds.items() for a in p._actions if a.dest == "jobs"}
    assert set(jobs) == {"sweep", "reproduce"} and len(set(jobs.values())) == 1


@pytest.mark.parametrize(
    "argv,scenario,view",
    [
        (["run", "--view", "collaborative"], "collaborative", 8765),
        (["run", "collaborative", "--view"], "collaborative", 8765),
        (["run", "--view", "9000", "collaborative"], "collaborative", 9000),
        (["run", "--view", "collaborative", "--seed", "3"], "collaborative", 8765),
    ],
)
def test_view_without_a_port_does_not_take_the_scenario(argv, scenario, view):
    from isapf.cli import build_parser
    from isapf.cmdline import optional_values_first

    a = build_parser().parse_args(optional_values_first(argv))
    assert (a.scenario, a.view) == (scenario, view)


def test_a_cell_scenario_file_is_toml_whatever_its_text():
    """A sweep cell's scenario file is written by tomli-w: non-ASCII names and keys, quotes
    and backslashes read back the same."""
    import tomllib

    import tomli_w

    from isapf.grid import _scenario_text
    from isapf.scenario import from_dict, load

    d = load("collaborative").to_dict()
    d |= {"name": "découpe-é", "description": 'ünïcode "quoted" \\ back'}
    scen = from_dict(d, where="test")
    assert from_dict(tomllib.loads(_scenario_text(scen)), where="back").to_dict() == scen.to_dict()
    assert tomllib.loads(tomli_w.dumps({"clé": {"ñ": 1}})) == {"clé": {"ñ": 1}}


def test_every_example_in_the_help_parses():
    """The examples of every --help are command lines `isapf` accepts as written."""
    import shlex

    from isapf.cli import build_parser
    from isapf.cmdline import optional_values_first

    parser = build_parser()
    parser.error = lambda msg: pytest.fail(f"{line}: {msg}")  # type: ignore[method-assign]
    n = 0
    for name, p in _commands().items():
        text = (p.epilog or "").replace("\\\n", " ")
        for line in text.splitlines()[1:]:
            cmd = line.split("#")[0].split(">")[0].split("|")[0].split("&&")[0].strip()
            if not cmd.startswith("isapf "):
                continue
            argv = shlex.split(cmd)[1:]
            a, extra = parser.parse_known_args(optional_values_first(argv))
            assert a.command == name and (not extra or name == "ctl"), line
            n += 1
    assert n >= 30
