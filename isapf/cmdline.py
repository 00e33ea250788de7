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
EXIT_PIPE = 141  # 128 + SIGPIPE: the reader went away (`isapf scenarios | head -1`)
#: --jobs of every command that has one (sweep, reproduce): 0 = every core.
JOBS_DEFAULT = 0

__all__ = [
    "EXIT_BAD_INPUT",
    "EXIT_RUNTIME",
    "JOBS_DEFAULT",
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

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        """An "examples:" block is kept as written (command lines are not reflowed)."""
        if text.startswith("examples:"):
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return super()._fill_text(text, width, indent)


def add_jobs_arg(p: argparse.ArgumentParser, what: str = "worker processes") -> None:
    """`--jobs`, with the same default in every command."""
    p.add_argument("--jobs", type=int, default=JOBS_DEFAULT, help=f"{what} (0 = all cores)")


def jobs_of(jobs: int, flag: str = "--jobs") -> int:
    """--jobs as a number of workers (0 = all cores); UsageError below 0."""
    import os

    if jobs < 0:
        raise UsageError(f"{flag}: expected a whole number >= 0, got {jobs}")
    return jobs if jobs > 0 else (os.cpu_count() or 1)


#: Flags whose value is optional and a number (`--view [PORT]`).
_OPTIONAL_NUMBER_FLAGS = ("--view",)


def optional_values_first(argv: list[str]) -> list[str]:
    """`isapf run --view collaborative`: a flag of an optional number followed by a word that
    is no number takes no value; it moves after the word, so that argparse does not read the
    word (the scenario) as the flag's value."""
    out = list(argv)
    i = 0
    while i < len(out) - 1:
        nxt = out[i + 1]
        if out[i] in _OPTIONAL_NUMBER_FLAGS and not nxt.startswith("-") and not nxt.isdigit():
            out[i], out[i + 1] = nxt, out[i]
            i += 1
        i += 1
    return out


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

    args, extra = parser.parse_known_args(
        optional_values_first(sys.argv[1:] if argv is None else list(argv))
    )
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
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, not at exit
        return code
    except BrokenPipeError:
        return _pipe_closed()
    except (ScenarioError, FaultError, UsageError) as e:
        print(f"isapf {args.command}: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except NoRouter as e:
        print(f"isapf {args.command}: {e}", file=sys.stderr)
        return EXIT_RUNTIME
    except KeyboardInterrupt:
        print("isapf: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _pipe_closed() -> int:
    """The reader of stdout went away: end quietly (no traceback, nothing at exit)."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    return EXIT_PIPE
