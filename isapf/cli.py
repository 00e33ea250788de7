"""The `isapf` command: run, sweep, scenarios, plot, replay, ctl, and the node roles.

Exit codes: 0 done (a mission that did not complete is a result, not an error), 2 bad input
(the message names the field or flag), 3 the swarm could not run, 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from isapf.params import ATTRACTIONS, ESTIMATORS, GRADIENTS, OBJECTIVES, POSITIONS, WEIGHTS, Options

if TYPE_CHECKING:
    from isapf.faults import Fault, FaultPlan
    from isapf.scenario import Scenario

EXIT_BAD_INPUT = 2
EXIT_RUNTIME = 3


class UsageError(ValueError):
    """Bad flags or files: exit code 2 with a message naming what is wrong."""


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


def add_option_args(p: argparse.ArgumentParser, *, positions_multi: bool = False) -> None:
    """The method's options, shared by run, world and sweep."""
    g = p.add_argument_group("method options (defaults reproduce the paper)")
    if not positions_multi:
        g.add_argument(
            "--positions",
            choices=POSITIONS,
            default="estimated",
            help="controller fed by estimated positions (default) or the true ones "
            "(the paper's ideal conditions)",
        )
    g.add_argument(
        "--gradient",
        choices=GRADIENTS,
        default="exact",
        help="CRB gradient: exact closed form (errata 5, default), the paper's "
        "construction (paper), or as printed with the Eq. 16 typo (paper-printed)",
    )
    g.add_argument(
        "--objective",
        choices=OBJECTIVES,
        default="network",
        help="information-seeking objective: the network's CRB (default) or the agent's own block",
    )
    g.add_argument(
        "--estimator",
        choices=ESTIMATORS,
        default="distributed",
        help="per-agent WLS (default, what agent processes run) or the paper's "
        "joint Eq. 3 (in-process engine only)",
    )
    g.add_argument(
        "--weights",
        choices=WEIGHTS,
        default="inverse-variance",
        help="WLS weights: inverse variance (errata 9, default) or the paper's 1/w",
    )
    g.add_argument(
        "--attraction",
        choices=ATTRACTIONS,
        default="conic",
        help="conic (paper) or combined conic/quadratic within --d-star (errata 6)",
    )
    g.add_argument(
        "--d-star",
        type=float,
        default=1.0,
        help="radius (m) of the quadratic attraction and of --fade-is",
    )
    g.add_argument(
        "--fade-is",
        action="store_true",
        help="fade z_is by min(1, distance to goal / d*) (errata 6)",
    )
    g.add_argument(
        "--u-max",
        type=float,
        default=0.0,
        help="saturate the step to this length in m (0 = off, the paper)",
    )
    g.add_argument(
        "--gn-iters",
        type=int,
        default=20,
        help="at most this many Gauss-Newton iterations per estimate (each one "
        "stops when its step is below 1e-9 m)",
    )


def options_from(args: argparse.Namespace) -> Options:
    """The method's Options from the flags of `add_option_args`."""
    try:
        return Options(
            positions=args.positions,
            gradient=args.gradient,
            objective=args.objective,
            estimator=args.estimator,
            weights=args.weights,
            attraction=args.attraction,
            d_star=args.d_star,
            fade_is=args.fade_is,
            u_max=args.u_max,
            gn_iters=args.gn_iters,
        )
    except ValueError as e:
        raise UsageError(str(e)) from None


def load_scenario(name: str, max_steps: int | None = None) -> Scenario:
    """A scenario by name or path, with --max-steps applied."""
    from isapf.scenario import load

    scen = load(name)
    if max_steps is not None:
        if max_steps < 1:
            raise UsageError(f"--max-steps {max_steps}: must be >= 1")
        scen = scen.with_params(max_steps=max_steps)
    return scen


# -- run --------------------------------------------------------------------------------------


def cmd_run(args: argparse.Namespace) -> int:
    from isapf.faults import run_plan
    from isapf.launcher import Launcher, LaunchError, LaunchSpec
    from isapf.rundir import run_inprocess

    scen = load_scenario(args.scenario, args.max_steps)
    faults = run_plan(scen, args.faults, args.mode)  # validated before anything starts
    opts = options_from(args)
    out = Path(args.out or f"runs/{scen.name}-z{args.zis:g}-s{args.seed}-{args.engine}")
    if not 0.0 <= args.zis <= 10.0:
        raise UsageError(f"--zis {args.zis}: expected a weight in [0, 10]")
    if args.engine == "inprocess":
        if args.mode != "lockstep":
            raise UsageError("--mode realtime needs --engine processes")
        s = run_inprocess(
            scen,
            opts,
            seed=args.seed,
            z_is=args.zis,
            out=out,
            plots=not args.no_plots,
            rmse_samples=args.rmse_samples,
            faults=_inprocess_faults(scen, faults),
        )
    else:
        if opts.estimator == "joint":
            raise UsageError("--estimator joint is centralised: it needs --engine inprocess")
        spec = LaunchSpec(
            scen=scen,
            scenario_arg=args.scenario,
            opts=opts,
            seed=args.seed,
            z_is=args.zis,
            out=out,
            mode=args.mode,
            rate=args.rate,
            listen=args.listen,
            connect=args.connect,
            swarm=args.swarm,
            join_timeout=args.join_timeout,
            step_timeout=args.step_timeout,
            lease_ms=args.lease_ms,
            faults_file=args.faults,
            plots=not args.no_plots,
            progress=not args.quiet,
            rmse_samples=args.rmse_samples,
            log_level=args.log_level,
            max_steps=args.max_steps,
            timeout=args.timeout,
            restart=args.restart,
        )
        try:
            s = Launcher(spec).run()
        except LaunchError as e:
            print(f"isapf run: {e}", file=sys.stderr)
            print(f"isapf run: what was recorded is in {out}", file=sys.stderr)
            return EXIT_RUNTIME
    _print_run(s, out)
    return 0


def _inprocess_faults(scen: Scenario, plan: list[Fault]) -> FaultPlan | None:
    """The run's fault plan for the in-process engine: every kind, in steps (lockstep;
    isapf.fault_emulation says what process and network faults do there)."""
    from isapf.faults import FaultPlan

    return FaultPlan(scen, plan) if plan else None


def _print_run(s: dict[str, Any], out: Path) -> None:
    ag = s["agents"]
    if len(ag) <= 4:
        agents = ", ".join(
            f"{k}: {'done' if v.get('completed') else 'not done'} in {v.get('steps')} steps"
            for k, v in ag.items()
        )
    else:
        done = sum(bool(v.get("completed")) for v in ag.values())
        agents = f"{done} of {len(ag)} agents completed their missions"
    rm = s.get("rmse_mean")
    crb = (
        f"crb mean {s['crb_mean']:.3f} m, min {s['crb_min']:.3f} m"
        if s.get("crb_mean") is not None
        else "no steps"
    )
    print(
        f"{s['scenario']} [{s['engine']}, {s['mode']}, positions={s['positions']}, "
        f"z_is={s['zis']:g}, seed={s['seed']}]: "
        f"{'completed' if s['completed'] else 'NOT completed'} in {s['steps']} steps "
        f"({s['wall_s']:.1f} s); {crb}"
        + (f"; rmse mean {rm:.3f} m" if rm is not None else "")
        + f"\n  {agents}\n  truth_digest {s['truth_digest']}\n  -> {out}/"
    )


def add_run(sub: Any) -> None:
    p = sub.add_parser(
        "run",
        help="run one mission (a multi-process swarm by default)",
        description="Run one mission and write its run directory: summary.json, "
        "recording.mcap (every message, Foxglove-readable) and plots. By default every agent "
        "and anchor is its own process on an embedded Zenoh router.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("scenario", help="a built-in scenario (isapf scenarios), swarm-N, or a .toml")
    p.add_argument(
        "--engine",
        choices=("processes", "inprocess"),
        default="processes",
        help="processes: one OS process per node over Zenoh; inprocess: the same "
        "brains wired directly (fast, same result for the same seed)",
    )
    p.add_argument("--zis", type=float, default=0.0, help="information-seeking weight z_is")
    p.add_argument("--seed", type=int, default=0, help="run seed (all noise is keyed by it)")
    p.add_argument("--out", help="run directory (default runs/<scenario>-z<zis>-s<seed>-<engine>)")
    p.add_argument("--max-steps", type=int, help="mission duration limit (default: scenario's)")
    p.add_argument(
        "--mode",
        choices=("lockstep", "realtime"),
        default="lockstep",
        help="lockstep: reproducible, as fast as the swarm answers; realtime: the "
        "world ticks at --rate and a late command is not applied",
    )
    p.add_argument("--rate", type=float, default=10.0, help="realtime tick rate (Hz)")
    p.add_argument("--listen", help="embedded router endpoint (default tcp/127.0.0.1:<free port>)")
    p.add_argument("--connect", help="join an existing router instead of starting one")
    p.add_argument("--swarm", help="swarm name (key prefix isapf/<swarm>/); default: random")
    p.add_argument("--faults", help="a fault plan TOML (see examples/faults/)")
    p.add_argument(
        "--join-timeout", type=float, default=60.0, help="seconds to wait for every node to join"
    )
    p.add_argument(
        "--step-timeout",
        type=float,
        default=2.0,
        help="lockstep deadline (s) for an agent's report",
    )
    p.add_argument("--lease-ms", type=int, default=2500, help="Zenoh transport lease (ms)")
    p.add_argument("--timeout", type=float, help="give up after this many seconds")
    p.add_argument(
        "--restart",
        choices=("never", "on-failure"),
        default="never",
        help="restart policy for an agent or anchor process that dies",
    )
    p.add_argument(
        "--rmse-samples",
        type=int,
        default=100,
        help="Monte-Carlo estimates per step for the RMSE (0 = skip)",
    )
    p.add_argument("--no-plots", action="store_true", help="skip the plots")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--log-level", default="WARNING", help="log level of the node processes")
    add_option_args(p)
    p.set_defaults(func=cmd_run)


# -- scenarios ----------------------------------------------------------------------------------


def cmd_scenarios(args: argparse.Namespace) -> int:
    from isapf.scenario import load, names

    scens = [load(n) for n in (args.names or names())]
    if args.json:
        print(json.dumps({"scenarios": [s.to_dict() for s in scens]}, indent=2))
        return 0
    for s in scens:
        tag = " (reconstruction)" if s.reconstruction else ""
        print(
            f"{s.name}{tag}: {_n(len(s.agents), 'agent')}, {_n(len(s.anchors), 'anchor')}, "
            f"{_n(len(s.obstacles), 'obstacle')}, max_steps {s.params.max_steps}"
        )
        if s.description:
            print(f"    {s.description}")
    print("\nswarm-N (any N) is generated: N agents crossing a circle, 9 anchors.")
    return 0


def _n(k: int, word: str) -> str:
    return f"{k} {word}{'' if k == 1 else 's'}"


def add_scenarios(sub: Any) -> None:
    p = sub.add_parser(
        "scenarios",
        help="list the built-in scenarios",
        description="List built-in scenarios, or validate your own TOML files.",
    )
    p.add_argument("names", nargs="*", help="scenario names or .toml files (default: built-ins)")
    p.add_argument("--json", action="store_true", help="machine-readable listing")
    p.set_defaults(func=cmd_scenarios)


# -- plot ---------------------------------------------------------------------------------------


def cmd_plot(args: argparse.Namespace) -> int:
    from isapf import plots

    dirs = [Path(d) for d in args.dirs]
    for d in dirs:
        if not (d / "recording.mcap").exists() and not (d / "sweep.json").exists():
            raise UsageError(f"{d}: not a run directory (no recording.mcap) or sweep directory")
    made: list[Path] = []
    if len(dirs) == 1 and (dirs[0] / "sweep.json").exists():
        from isapf.sweep import plot_sweep

        made += plot_sweep(dirs[0])
    elif len(dirs) == 1:
        made += plots.plot_run(dirs[0], Path(args.out) if args.out else None)
    else:
        out = Path(args.out or "runs/compare")
        out.mkdir(parents=True, exist_ok=True)
        for what in ("paths", "crb"):
            p = plots.plot_compare(dirs, out / f"compare_{what}.png", what=what)
            made.append(p)
    for m in made:
        print(m)
    return 0


def add_plot(sub: Any) -> None:
    p = sub.add_parser(
        "plot",
        help="plot a run directory (or compare several)",
        description="Plots of a run: paths, CRB, RMSE and forces along the "
        "mission (fault intervals shaded). Several run directories are overlaid "
        "with a legend per z_is; a sweep directory gives the Fig. 4 plot.",
    )
    p.add_argument("dirs", nargs="+", help="run directories (or one sweep directory)")
    p.add_argument("--out", help="where to write (default: the run directory)")
    p.set_defaults(func=cmd_plot)


# -- main ---------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="isapf",
        description="Information-seeking artificial potential fields: a swarm of agent and "
        "anchor processes over Eclipse Zenoh, an in-process engine, sweeps and plots.",
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    add_run(sub)
    try:
        from isapf import sweep

        sweep.add_parser(sub)
    except ImportError:  # pragma: no cover - during development
        pass
    add_scenarios(sub)
    add_plot(sub)
    from isapf import reproduce

    reproduce.add_parser(sub)
    from isapf import compose, nodes_cli

    nodes_cli.add_parsers(sub)
    compose.compose_parser(
        sub.add_parser(
            "compose",
            help="print a docker-compose.yml for a scenario (one container per node)",
            description="Print a docker-compose.yml that runs the scenario with one container "
            "per node: the router, the world (which writes the run directory), every anchor "
            "and every agent. The flags set the defaults of its ISAPF_* compose variables.",
            formatter_class=HelpFormatter,
        )
    )
    return p


def main(argv: list[str] | None = None) -> int:
    from isapf.faults import FaultError
    from isapf.scenario import ScenarioError
    from isapf.zsession import NoRouter

    parser = build_parser()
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
        return 130


if __name__ == "__main__":
    # `python -m isapf.cli`: run the imported module's main, not this __main__ copy, whose
    # UsageError would not be the one that nodes_cli raises (it imports isapf.cli)
    from isapf.cli import main as _main

    sys.exit(_main())
