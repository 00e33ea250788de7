"""What every `isapf` command's --help shows besides its flags: a description and examples.

Kept beside the commands rather than in each of their modules, so that `--help` of every
command is checked in one place (tests/test_cli.py): a command without a description or
examples here and in its own parser is a failing test.
"""

from __future__ import annotations

import argparse
from typing import Any

from isapf.cmdline import HelpFormatter

#: A description for the commands whose parser has none.
DESCRIPTIONS: dict[str, str] = {
    "router": "Run a Zenoh router for a swarm: every node of a swarm (world, anchors, agents, "
    "recorder, views) connects to a router; `isapf run` starts an embedded one, a swarm "
    "started by hand or across hosts needs one per host (linked with --connect).",
    "world": "Run the world process of a swarm started by hand: it holds the truth (robot "
    "positions), simulates the radio, paces the steps (lockstep or realtime), answers "
    "`isapf ctl`, and with --out records the run directory. `isapf run` starts it for you.",
    "anchor": "Run one anchor process: it publishes its beacon (a fixed, known position) "
    "until the world's mission ends.",
    "agent": "Run one agent process: each step it takes the world's observation (its radio "
    "links), estimates its position, computes its information-seeking potential-field step "
    "and reports it to the world.",
    "ctl": "Control a running swarm through its world's ctl/* queryables: status, pause, "
    "resume, stop, new waypoints (realtime), or inject a fault (FAULTS.md). --run RUNDIR "
    "takes the endpoint and swarm from a run directory.",
    "replay": "Re-publish a recording on Zenoh at its recorded pace (or faster), under a "
    "swarm name of your choosing; with --view, serve it to Foxglove and the page instead.",
}

#: The examples of every command (what a user would type first).
EXAMPLES: dict[str, str] = {
    "run": """\
examples:
  isapf run collaborative --zis 0.4 --seed 1 --out runs/demo
  isapf run collaborative --engine inprocess --seed 1 --zis 0.4 --no-plots
  isapf run collaborative --faults examples/faults/partition.toml --out runs/partition
  isapf run --view collaborative                    # Foxglove ws://127.0.0.1:8765
  isapf run swarm-64 --out runs/s64 --force         # over the run already there""",
    "scenarios": """\
examples:
  isapf scenarios
  isapf scenarios --json collaborative
  isapf scenarios my_scenario.toml                  # check a file of your own""",
    "plot": """\
examples:
  isapf plot runs/demo
  isapf plot runs/a runs/b --out runs/compare       # overlaid
  isapf plot runs/fig4                              # a sweep directory""",
    "reproduce": """\
examples:
  isapf reproduce --out runs/paper
  isapf reproduce --out runs/paper-quick --runs 20 --jobs 2""",
    "router": """\
examples:
  isapf router --listen tcp/0.0.0.0:7447
  isapf router --listen tcp/0.0.0.0:7447 --connect tcp/10.0.0.1:7447   # a second host""",
    "world": """\
examples:
  isapf world collaborative --connect tcp/127.0.0.1:7447 --swarm demo --out runs/hand
  isapf world collaborative --swarm demo --mode realtime --rate 10 --paused""",
    "anchor": """\
examples:
  isapf anchor --id N1 --connect tcp/127.0.0.1:7447 --swarm demo""",
    "agent": """\
examples:
  isapf agent --id agent1 --connect tcp/127.0.0.1:7447 --swarm demo""",
    "ctl": """\
examples:
  isapf ctl status --run runs/demo                  # the run's endpoint and swarm
  isapf ctl stop runs/demo                          # the same: the run directory
  isapf ctl pause --connect tcp/127.0.0.1:7447 --swarm demo
  isapf ctl waypoints --run runs/demo --agent agent1 10,10 20,5
  isapf ctl fault --run runs/demo kind=kill node=agent1""",
    "replay": """\
examples:
  isapf replay runs/demo --connect tcp/127.0.0.1:7447 --swarm replayed --speed 4
  isapf replay runs/demo --view                     # serve it to Foxglove and the page""",
    "secrets": """\
examples:
  isapf secrets runs/creds --scenario collaborative --swarm demo
  isapf secrets runs/creds --scenario collaborative --swarm demo --tls""",
    "compose": """\
examples:
  isapf compose collaborative > docker-compose.yml && docker compose up
  isapf compose swarm-16 --secure --swarm s16 > compose.yml""",
    "view": """\
examples:
  isapf view --run runs/demo                        # the run's router and swarm
  isapf view --connect tcp/127.0.0.1:7447 --swarm demo --port 8765 --control""",
}


def complete_help(sub: Any) -> None:
    """Give every command of `sub` (argparse subparsers) a description (its own, else its
    --help line or DESCRIPTIONS) and its EXAMPLES, and the project's help format."""
    helps = {a.dest: a.help for a in getattr(sub, "_choices_actions", [])}
    for name, p in sub.choices.items():
        assert isinstance(p, argparse.ArgumentParser)
        if not p.description:
            p.description = DESCRIPTIONS.get(name) or helps.get(name)
        if not p.epilog and name in EXAMPLES:
            p.epilog = EXAMPLES[name]
        if p.formatter_class is argparse.HelpFormatter:
            p.formatter_class = HelpFormatter
