"""The `isapf` command line: bad input exits 2 with a message naming it (cli.py's contract)."""

from __future__ import annotations

from pathlib import Path

import pytest
from swarm_util import run_cli


@pytest.mark.parametrize(
    "args,needle",
    [
        (["anchor"], "isapf anchor: --id is required"),
        (["agent"], "isapf agent: --id is required"),
        (["ctl", "waypoints", "--agent", "agent1"], "needs --agent ID and points"),
        (["ctl", "waypoints", "--agent", "agent1", "1,x"], "'1,x' is not a point X,Y"),
        (["ctl", "fault"], "needs KEY=VALUE fields"),
        (["ctl", "fault", "kind"], "'kind' is not KEY=VALUE"),
        (["world", "noncollaborative", "--estimator", "joint"], "--estimator joint is central"),
        (["world", "noncollaborative", "--max-steps", "-1"], "--max-steps -1: must be >= 0"),
    ],
)
def test_bad_node_and_ctl_arguments_exit_2(args: list[str], needle: str):
    """(run_cli is `python -m isapf.cli`: the UsageError nodes_cli raises is caught there too)"""
    p = run_cli(args, check=False, timeout=60, env={"ISAPF_ID": ""})
    assert p.returncode == 2, p.stderr
    assert needle in p.stderr and "Traceback" not in p.stderr


def test_replay_of_a_missing_recording_exits_2(tmp_path: Path):
    p = run_cli(["replay", str(tmp_path / "nothing")], check=False, timeout=60)
    assert p.returncode == 2, p.stderr
    assert "isapf replay:" in p.stderr and "no recording" in p.stderr
    assert "Traceback" not in p.stderr


def test_every_help_reads_well():
    """`isapf COMMAND --help`: every flag explained, no "(default: None)", no default said
    twice, and the defaults that exist are shown."""
    from isapf.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    for name, p in sub.choices.items():
        text = p.format_help()
        for junk in ("(default: None)", "(default: False)", "(default: )", "(default: [])"):
            assert junk not in text, (name, junk)
        fmt = p._get_formatter()
        for a in p._actions:
            assert a.help, f"isapf {name} {a.option_strings or a.dest}: no help"
            assert fmt._expand_help(a).count("(default") <= 1, (name, a.dest)
    run = " ".join(sub.choices["run"].format_help().split())
    assert "--zis ZIS information-seeking weight z_is (Eq. 20), in [0, 2]" in run
    assert "(default: 0.0; env ISAPF_ZIS)" in run
    assert "--max-steps MAX_STEPS mission duration limit (steps; 0: none, until `isapf ctl" in run
    assert "stop` or Ctrl-C) (default: the scenario's; env" in run
