"""`isapf sweep`: grids of in-process missions (the paper's Fig. 4 study and any other).

The command's flags; the work is in `isapf.grid` (axes and cells), `isapf.sweep_run` (running
and aggregating), `isapf.stats` (the statistics), `isapf.pool` (local processes or a Dask
cluster) and `isapf.sweep_plots`. The names below are this module's API of old.
"""

from __future__ import annotations

import argparse
import sys
import textwrap
import types
from pathlib import Path
from typing import Any

from isapf import options as options_table
from isapf import scenario as scenario_mod
from isapf.grid import SweepError, axis_names, parse_axis, parse_zis
from isapf.params import Options
from isapf.pool import EXECUTORS, PoolError
from isapf.runsfile import read_runs
from isapf.sweep_plots import COLOURS, COMPLETION_FILE, CRB_FILE, FIG4_FILE, plot, plot_sweep
from isapf.sweep_run import (
    META_FILE,
    RUNS_FILE,
    SWEEP_FILE,
    batch_cap,
    command,
    parse_positions,
    run_sweep,
    scenario_digest,
)

__all__ = [
    "COLOURS",
    "COMPLETION_FILE",
    "CRB_FILE",
    "FIG4_FILE",
    "META_FILE",
    "RUNS_FILE",
    "SWEEP_FILE",
    "SweepError",
    "add_parser",
    "batch_cap",
    "cmd_sweep",
    "command",
    "main",
    "parse_positions",
    "parse_zis",
    "plot",
    "plot_sweep",
    "read_runs",
    "run_sweep",
    "scenario_digest",
]


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``isapf sweep`` on an argparse subparsers object (sets ``func=cmd_sweep``)."""
    from isapf.cmdline import HelpFormatter

    class _Formatter(HelpFormatter, argparse.RawDescriptionHelpFormatter):
        """Defaults shown, description and examples kept as written."""

    ap = subparsers.add_parser(
        "sweep",
        help="run a grid of in-process missions (the Fig. 4 study and any other)",
        description=(
            "Run RUNS missions for every cell of a grid (z_is x positions, and any --grid\n"
            "axis: a method option, a scenario [params] key, fault plans) with the batched\n"
            "in-process engine. Run i of every cell uses seed SEED+i; its row in runs.jsonl\n"
            "holds the `isapf run` command that reproduces it alone. Writes runs.jsonl\n"
            "(appended as missions finish), sweep.json (per cell: completion with a Wilson\n"
            "95 % interval, durations of the completed missions with a t interval, the\n"
            "Kaplan-Meier median of steps with capped missions censored), fig4_steps.png,\n"
            "crb_min.png and completion.png."
        ),
        epilog="examples:\n"
        "  isapf sweep noncollaborative --runs 100 --jobs 2 --out runs/fig4\n"
        "  isapf sweep noncollaborative --positions estimated --runs 20 --out runs/remedies \\\n"
        "    --grid zis=0,0.3,0.6,0.9 --grid attraction=conic,combined \\\n"
        "    --grid fade_is=false,true --grid d_star=1,3\n"
        "  isapf sweep collaborative --grid faults=none,examples/faults/beacon_loss.toml \\\n"
        "    --runs 10 --out runs/faults\n"
        "  isapf sweep noncollaborative --scheduler tcp://HOST:8786 --out runs/fig4\n\n"
        + textwrap.fill("grid axes: " + ", ".join(axis_names()), 78),
        formatter_class=_Formatter,
    )
    _add_arguments(ap)
    ap.set_defaults(func=cmd_sweep)
    return ap


def _add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("scenario", metavar="SCENARIO", help="built-in name or .toml path")
    ap.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="NAME=VALUES",
        help="an axis of the grid (repeatable): NAME a method option, a scenario [params] "
        "key, zis, faults, or fault.FIELD (a field of the plan's faults, e.g. "
        "fault.p_good_bad of a bursty_loss); VALUES a,b,c or START:STOP:STEP (STOP "
        "included), true/false, 'none' for no fault plan; the cells are the cartesian product",
    )
    ap.add_argument(
        "--zis", default=None, help="z_is values: START:STOP:STEP and/or a,b,c (default 0:0.9:0.1)"
    )
    ap.add_argument("--runs", type=int, default=100, help="missions per cell")
    ap.add_argument("--positions", default=None, help="positions modes (default true,estimated)")
    ap.add_argument("--faults", help="a fault plan TOML for every cell (radio faults)")
    from isapf.cmdline import add_jobs_arg

    add_jobs_arg(ap)
    ap.add_argument(
        "--executor",
        choices=EXECUTORS,
        default="local",
        help="local: this machine's worker processes; dask: a Dask LocalCluster of --jobs "
        "workers (or the cluster of --scheduler)",
    )
    ap.add_argument(
        "--scheduler",
        metavar="tcp://HOST:8786",
        help="run the batches on this Dask scheduler's workers (implies --executor dask); "
        "results still stream into --out on this machine",
    )
    ap.add_argument("--resume", action="store_true", help="continue the sweep in --out")
    ap.add_argument("--out", required=True, help="output directory")
    # the table's flags (isapf/options.py): `run` and `sweep` spell them alike; run i of
    # every cell uses seed SEED+i
    options_table.add_args(ap, "sweep")
    ap.add_argument("--batch", type=int, default=None, help="missions per engine call")
    ap.add_argument(
        "--quiet", "--no-progress", dest="no_progress", action="store_true", help="no progress bar"
    )
    ap.add_argument("--no-plots", action="store_true", help="skip the PNGs")


def options_from_args(args: argparse.Namespace, scen: Any = None) -> Options:
    """The sweep's fixed Options: each flag, else its ISAPF_* variable, else the scenario
    file's [params] key, else the default (positions is the sweep's own axis)."""
    options_table.resolve(args, "sweep", scen)
    return options_table.options_from(args, positions="estimated")


def grid_from_args(args: argparse.Namespace) -> tuple[list[float], list[str], dict[str, Any]]:
    """(z_is values, positions modes, the other axes) from --grid and the shorthands."""
    axes: dict[str, Any] = {}
    for spec in args.grid:
        name, values = parse_axis(spec)
        if name in axes:
            raise SweepError(f"--grid {spec}: axis {name!r} given twice")
        axes[name] = values
    for name, flag in (("zis", "--zis"), ("positions", "--positions"), ("faults", "--faults")):
        if name in axes and getattr(args, name) is not None:
            raise SweepError(f"{flag} and --grid {name}=...: give the axis once")
    zis = axes.pop("zis", None) or parse_zis(args.zis or "0:0.9:0.1")
    positions = axes.pop("positions", None) or parse_positions(args.positions or "true,estimated")
    return zis, positions, axes


def main(args: argparse.Namespace) -> int:
    """``isapf sweep``: returns the exit code (2 for a bad flag or directory)."""
    try:
        zis, positions, axes = grid_from_args(args)
        from isapf.cmdline import jobs_of

        jobs = jobs_of(args.jobs)
        opts = options_from_args(args, scenario_mod.load(args.scenario))  # sets args.seed
        summary = run_sweep(
            args.scenario,
            zis,
            args.runs,
            positions,
            seed=args.seed,
            jobs=jobs,
            out_dir=args.out,
            resume=args.resume,
            options=opts,
            progress=not args.no_progress,
            batch=args.batch,
            plots=not args.no_plots,
            grid=axes,
            faults=args.faults,
            executor="dask" if args.scheduler else args.executor,
            scheduler=args.scheduler,
        )
    except (SweepError, scenario_mod.ScenarioError, ValueError) as e:
        print(f"isapf sweep: error: {e}", file=sys.stderr)
        return 2
    except PoolError as e:
        print(f"isapf sweep: {e}", file=sys.stderr)
        return 3
    print(
        f"{summary['missions_run']} missions in {summary['wall_s']:.1f} s -> "
        f"{Path(args.out) / SWEEP_FILE}"
    )
    return 0


cmd_sweep = main


if __name__ == "__main__":
    _ap = argparse.ArgumentParser(prog="python -m isapf.sweep")
    _add_arguments(_ap)
    sys.exit(main(_ap.parse_args()))


class _SweepModule(types.ModuleType):
    """`isapf.sweep` is this module and the API's `isapf.sweep(scenario, **options)` at once
    (isapf/api.py; found by name, as the package top finds it)."""

    def __call__(self, scenario: Any, **options: Any) -> Any:
        import importlib

        return importlib.import_module("isapf.api").sweep(scenario, **options)


sys.modules[__name__].__class__ = _SweepModule
