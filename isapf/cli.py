"""The `isapf` command: run, sweep, scenarios, plot, replay, ctl, and the node roles.

The top of the house: nothing imports this module. Each command module exposes
`add_parser(sub)` and is listed in `build_parser`; exit codes and error handling are in
isapf/cmdline.py, every shared option in isapf/options.py.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from isapf import options
from isapf.cmdline import EXIT_RUNTIME, HelpFormatter, UsageError, load_scenario, run_parser
from isapf.cpupolicy import cpu_policy_of
from isapf.protocol import swarm_name
from isapf.provenance import platform_tag

if TYPE_CHECKING:
    from isapf.faults import Fault, FaultPlan
    from isapf.scenario import Scenario


# -- run --------------------------------------------------------------------------------------


def cmd_run(args: argparse.Namespace) -> int:
    from isapf.faults import run_plan
    from isapf.launcher import Launcher, LaunchError, LaunchSpec
    from isapf.rundir import run_inprocess

    options.check_flags(args, "run")
    scen = load_scenario(args.scenario)
    options.resolve(args, "run", scen)  # flag, else ISAPF_*, else the file's [params]
    if args.max_steps is not None:
        scen = scen.with_params(max_steps=args.max_steps)
    faults = run_plan(scen, args.faults, args.mode)  # validated before anything starts
    opts = options.options_from(args)
    out = Path(args.out or f"runs/{scen.name}-z{args.z_is:g}-s{args.seed}-{args.engine}")
    from isapf.runfind import claim
    from isapf.zconfig import check_endpoint

    for flag, ep in (("--listen", args.listen), ("--connect", args.connect)):
        if ep:
            check_endpoint(flag, ep)
    if args.engine == "inprocess":
        if args.mode != "lockstep":
            raise UsageError("--mode realtime needs --engine processes")
        if args.max_steps == 0 or args.duration is not None or args.split_every is not None:
            raise UsageError("--max-steps 0, --duration, --split-every: need --engine processes")
    else:  # the processes engine's checks, before anything starts or is written
        options.check_processes(opts)
        from isapf.capacity import TooLarge, check_fits

        try:  # before anything starts
            check_fits(scen)
        except TooLarge as e:
            raise UsageError(str(e)) from None
        if args.split_mb < 0:
            raise UsageError(f"--split-mb {args.split_mb}: expected 0 (never) or more")
        if args.tls and not args.secure:
            raise UsageError("--tls: needs --secure")
        if args.control and args.view is None:
            raise UsageError("--control: needs --view")
        if args.secure and args.connect:
            raise UsageError(
                "--secure: secures the embedded router; to join a router of your own, "
                "give it `isapf secrets` files (--connect with --zenoh-config per node)"
            )
    out = claim(out, force=args.force)  # never over another run, unless --force
    args.out = str(out)
    if args.engine == "inprocess":
        s = run_inprocess(
            scen,
            opts,
            seed=args.seed,
            z_is=args.z_is,
            out=out,
            rmse_samples=args.rmse_samples,
            faults=_inprocess_faults(scen, faults),
            crb_every=args.crb_every,
            progress=not args.quiet,
        )
    else:
        spec = LaunchSpec(
            scen=scen,
            scenario_arg=args.scenario,
            opts=opts,
            seed=args.seed,
            z_is=args.z_is,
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
            progress=not args.quiet,
            rmse_samples=args.rmse_samples,
            crb_every=args.crb_every,
            log_level=args.log_level,
            cpu_policy=args.cpu_policy,
            max_steps=0 if args.duration is not None and args.max_steps is None else args.max_steps,
            timeout=args.timeout,
            duration=args.duration,
            split_every=args.split_every,
            split_mb=args.split_mb,
            restart=args.restart,
            view=args.view,
            view_control=args.control,
            secure=args.secure,
            tls=args.tls,
        )
        try:
            with cpu_policy_of(args.cpu_policy):  # the launcher's recorder threads too
                s = Launcher(spec).run()
        except LaunchError as e:
            print(f"isapf run: {e}", file=sys.stderr)
            print(f"isapf run: what was recorded is in {out}", file=sys.stderr)
            _plots(args, out)
            return EXIT_RUNTIME
        except KeyboardInterrupt:  # stopped by Ctrl-C: its summary is written, and its plots
            _plots(args, out)
            raise
    _plots(args, out)
    _print_run(s, out)
    return 0


def _plots(args: argparse.Namespace, out: Path) -> None:
    """The run's figures, once its recording and summary are on disk (a run of the engines
    writes no figure: the plots sit on the floor above them)."""
    if not args.no_plots and (out / "summary.json").exists() and (out / "recording.mcap").exists():
        from isapf.plots import make_plots

        make_plots(out)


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
        + f"\n  {agents}\n  truth_digest {s['truth_digest']}"
        + f"\n  platform {platform_tag(s.get('provenance'))}\n  -> {out}/"
    )


def _positive(kind: Any) -> Any:
    """An argparse type: a number of `kind` above 0."""

    def parse(text: str) -> Any:
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: expected a number") from None
        if not v > 0:
            raise argparse.ArgumentTypeError(f"{text}: expected a number above 0")
        return v

    return parse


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
    p.add_argument("--out", help="run directory (default runs/<scenario>-z<zis>-s<seed>-<engine>)")
    p.add_argument("--listen", help="embedded router endpoint (default tcp/127.0.0.1:<free port>)")
    p.add_argument("--connect", help="join an existing router instead of starting one")
    p.add_argument(
        "--secure",
        action="store_true",
        help="fresh credentials in the run directory (secrets/), a default-deny ACL on the "
        "embedded router, every node logs in as itself (SECURITY.md)",
    )
    p.add_argument("--tls", action="store_true", help="with --secure: mutual TLS as well")
    p.add_argument(
        "--swarm", type=swarm_name, help="swarm name (key prefix isapf/<swarm>/); default: random"
    )
    p.add_argument("--timeout", type=float, help="give up after this many seconds")
    p.add_argument(
        "--duration",
        type=_positive(float),
        metavar="SECONDS",
        help="stop the mission this long after it started, with its summary and plots "
        "(no step limit unless --max-steps)",
    )
    p.add_argument(
        "--split-every",
        type=_positive(int),
        metavar="STEPS",
        help="write the recording as consecutive files, a new one every STEPS steps "
        "(recording.mcap, recording-00001.mcap, ...; each readable alone, read as one run)",
    )
    p.add_argument(
        "--split-mb",
        type=int,
        default=256,
        metavar="MB",
        help="also a new recording file once one has MB megabytes (0: never)",
    )
    p.add_argument(
        "--restart",
        choices=("never", "on-failure"),
        default="never",
        help="restart policy for an agent or anchor process that dies",
    )
    p.add_argument("--no-plots", action="store_true", help="skip the plots")
    p.add_argument(
        "--force", action="store_true", help="overwrite a run already in --out (else exit 2)"
    )
    p.add_argument("--quiet", "--no-progress", action="store_true", help="no progress bar")
    from isapf import view_cli

    view_cli.add_view_flag(
        p, "also serve the run live (an `isapf view` process beside it)", control=True
    )
    options.add_args(p, "run")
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
    print(
        "\nswarm-N (N = 1..512) is generated: N agents crossing a circle, 9 anchors, K = 8."
        "\nfield-N (N = 1..10000) is generated at constant density: one agent per 15 m cell,"
        " anchors on a 30 m lattice, K = 4."
    )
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
        if not (d / "sweep.json").exists():
            from isapf.info import check_recording

            check_recording(d)  # junk is refused, not drawn as empty figures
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
    from isapf import __version__

    p.add_argument("--version", action="version", version=f"isapf {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    from isapf import compare, compose, info, ls_cli, nodes_cli, reproduce, sweep, view_cli

    add_run(sub)
    sweep.add_parser(sub)
    compare.add_parser(sub)
    add_scenarios(sub)
    add_plot(sub)
    reproduce.add_parser(sub)
    nodes_cli.add_parsers(sub)
    from isapf import secrets

    secrets.add_parser(sub)
    compose.add_parser(sub)
    view_cli.add_parser(sub)
    info.add_parser(sub)
    ls_cli.add_parser(sub)
    from isapf.cli_help import complete_help

    complete_help(sub)  # a description and examples for every command
    return p


def main(argv: list[str] | None = None) -> int:
    return run_parser(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
