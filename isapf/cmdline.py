"""What every `isapf` command line shares: the help format, the exit codes and their
error handling, and loading a scenario argument. Nothing here imports a command module;
each command module exposes `add_parser(sub)` and isapf/cli.py lists them.

Exit codes: 0 done (a mission that did not complete is a result, not an error), 2 bad input
(the message names the field, flag, variable or value), 3 the swarm could not run,
130 interrupted.
"""

from __future__ import annotations

import argparse
import logging
import re
import sys
from typing import TYPE_CHECKING

from isapf.options import UsageError

if TYPE_CHECKING:
    from isapf.scenario import Scenario

EXIT_BAD_INPUT = 2
EXIT_RUNTIME = 3
EXIT_INTERRUPTED = 130

__all__ = [
    "EXIT_BAD_INPUT",
    "EXIT_RUNTIME",
    "HelpFormatter",
    "UsageError",
    "load_scenario",
    "run_parser",
]


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Each flag's default after its help, unless there is none to show (None, False, "", [])
    or the help already says it ("(default ...", "default: ...", "..., default)")."""

    _SAYS_DEFAULT = re.compile(r"\(default\b|\bdefault[:)]")

    def _get_help_string(self, action: argparse.Action) -> str | None:
        d = action.default
        nothing = d is None or d is False or d == "" or d == []
        if nothing or self._SAYS_DEFAULT.search(action.help or ""):
            return action.help
        return super()._get_help_string(action)


def load_scenario(name: str, max_steps: int | None = None) -> Scenario:
    """A scenario by name or path, with --max-steps applied."""
    from isapf.scenario import load

    scen = load(name)
    if max_steps is not None:
        if max_steps < 1:
            raise UsageError(f"--max-steps {max_steps}: must be >= 1")
        scen = scen.with_params(max_steps=max_steps)
    return scen


def run_parser(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> int:
    """Parse `argv` and run the chosen command's `func`, mapping errors to exit codes."""
    from isapf.faults import FaultError
    from isapf.scenario import ScenarioError
    from isapf.zsession import NoRouter

    args, extra = parser.parse_known_args(argv)
    if extra:
        # `isapf ctl waypoints --agent a1 --connect E 10,10 20,5`: argparse leaves positionals
        # that follow options; the verbs that take them get them back
        if getattr(args, "command", None) == "ctl" and not any(x.startswith("-") for x in extra):
            args.points = [*args.points, *extra]
        else:
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_BAD_INPUT
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except (ScenarioError, FaultError, UsageError) as e:
        print(f"isapf {args.command}: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except NoRouter as e:
        print(f"isapf {args.command}: {e}", file=sys.stderr)
        return EXIT_RUNTIME
    except KeyboardInterrupt:
        print("isapf: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
