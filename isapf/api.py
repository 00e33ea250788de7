"""The Python API at the package top: `isapf.run`, `isapf.sweep`, `isapf.load_runs`.

`isapf.run(scenario, **options)` is `isapf run SCENARIO --flag value ...`: each keyword is a
flag of `isapf run` in snake case (`engine`, `seed`, `zis`, `faults`, `out`, `max_steps`,
`rmse_samples`, `mode`, `secure`, every method option, ...), and `--no-X` is `X=False`
(`plots=False`). The accepted keywords are read off the command's own parser, which the
table of options (isapf/options.py) builds, so a new option is a keyword without a line
here; an unknown one is a TypeError naming it, a bad value the CLI's UsageError (a
ValueError). The run is the command's own code path, so its digest is the CLI's.
Unlike the command, the API shows no progress bar unless `quiet=False`.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["Run", "RunError", "Sweep", "load_runs", "options_of", "run", "sweep"]


class RunError(RuntimeError):
    """The swarm could not run (the CLI's exit code 3); `dir` holds what was recorded."""

    def __init__(self, message: str, dir: Path) -> None:
        super().__init__(message)
        self.dir = dir


# -- keywords from a command's parser -----------------------------------------------------------


class _RaisingParser(argparse.ArgumentParser):
    """A parser whose errors are exceptions, not an exit (the API's callers are programs)."""

    def error(self, message: str) -> Any:  # type: ignore[override]
        from isapf.options import UsageError

        raise UsageError(message)


@dataclass(frozen=True)
class _Kw:
    """One keyword of the API: the parser action it sets and how."""

    action: argparse.Action
    flag: str
    inverted: bool = False  # X=False means --no-X (a store_true --no-X flag)


def _keywords(parser: argparse.ArgumentParser) -> dict[str, _Kw]:
    """Keyword -> flag of every optional argument of `parser` (help excluded)."""
    out: dict[str, _Kw] = {}
    for a in parser._actions:
        longs = [o for o in a.option_strings if o.startswith("--")]
        if not longs or isinstance(a, argparse._HelpAction | argparse._VersionAction):
            continue
        flag = longs[0]
        name = flag[2:].replace("-", "_")
        if isinstance(a, argparse._StoreTrueAction) and name.startswith("no_"):
            out[name[3:]] = _Kw(a, flag, inverted=True)  # plots=False for --no-plots
            out[name] = _Kw(a, flag)
            continue
        out[name] = _Kw(a, flag)
        out.setdefault(a.dest, _Kw(a, flag))  # z_is as well as zis
    return out


def _text(v: Any) -> str:
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _argv_of(kws: dict[str, _Kw], options: dict[str, Any], what: str) -> list[str]:
    """The command line of `options` (TypeError for an unknown keyword, naming it)."""
    unknown = sorted(set(options) - set(kws))
    if unknown:
        raise TypeError(
            f"{what}: unknown option{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} "
            f"(known: {', '.join(sorted(k for k in kws if not k.startswith('no_')))})"
        )
    argv: list[str] = []
    for name, v in options.items():
        kw = kws[name]
        a = kw.action
        if v is None:
            continue
        if isinstance(a, argparse.BooleanOptionalAction):
            if not isinstance(v, bool):
                raise TypeError(f"{what}: {name}={v!r}: expected True or False")
            argv.append(kw.flag if v else "--no-" + kw.flag[2:])
        elif isinstance(a, argparse._StoreTrueAction):
            if not isinstance(v, bool):
                raise TypeError(f"{what}: {name}={v!r}: expected True or False")
            if v != kw.inverted:
                argv.append(kw.flag)
        elif isinstance(a, argparse._AppendAction) or a.nargs in ("+", "*"):
            for x in [v] if isinstance(v, str | Path) else list(v):
                argv.append(f"{kw.flag}={_text(x)}")
        elif a.nargs == "?" and v is True:
            argv.append(kw.flag)  # --view alone: its default port
        else:
            if isinstance(v, bool):
                raise TypeError(f"{what}: {name}={v!r}: expected a value, not a bool")
            argv.append(f"{kw.flag}={_text(v)}")
    return argv


def _command_parser(add: Callable[[Any], Any], name: str) -> argparse.ArgumentParser:
    top = _RaisingParser(prog="isapf")
    sub = top.add_subparsers(dest="command")
    add(sub)
    p = sub.choices[name]
    assert isinstance(p, argparse.ArgumentParser)
    return p


def _run_parser() -> argparse.ArgumentParser:
    from isapf import cli

    return _command_parser(cli.add_run, "run")


def _sweep_parser() -> argparse.ArgumentParser:
    from isapf import sweep as sweep_cli

    return _command_parser(sweep_cli.add_parser, "sweep")


def options_of(command: str = "run") -> list[str]:
    """The keywords `isapf.run` (or `isapf.sweep`) accepts, sorted."""
    p = _run_parser() if command == "run" else _sweep_parser()
    return sorted(k for k in _keywords(p) if not k.startswith("no_"))


def _parse(
    parser: argparse.ArgumentParser, scenario: Any, options: dict[str, Any], what: str
) -> tuple[argparse.Namespace, list[str]]:
    if not isinstance(scenario, str | Path):
        raise TypeError(f"{what}: scenario must be a name or a path, not {type(scenario).__name__}")
    argv = [str(scenario), *_argv_of(_keywords(parser), options, what)]
    args = parser.parse_args(argv)
    args.command = what.split(".")[-1]
    return args, argv


class _Tee(io.TextIOBase):
    """stderr as it was, and a copy kept (the CLI's error lines become the exception's text)."""

    def __init__(self, to: Any) -> None:
        self.to = to
        self.kept: list[str] = []

    def write(self, s: str) -> int:
        self.kept.append(s)
        return self.to.write(s)

    def flush(self) -> None:
        self.to.flush()

    def isatty(self) -> bool:
        return bool(getattr(self.to, "isatty", lambda: False)())

    def fileno(self) -> int:
        return int(self.to.fileno())


@contextlib.contextmanager
def _captured() -> Iterator[tuple[io.StringIO, _Tee]]:
    out, err = io.StringIO(), _Tee(sys.stderr)
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        yield out, err


def _failure(err: _Tee, prefix: str) -> str:
    lines = "".join(err.kept).splitlines()
    mine = [ln[len(prefix) :].strip() for ln in lines if ln.startswith(prefix)]
    return "; ".join(mine) or (lines[-1] if lines else "failed")


# -- run ------------------------------------------------------------------------------------


@dataclass
class Run:
    """A finished run: its directory and summary.json (README.md, "Outputs")."""

    dir: Path
    summary: dict[str, Any]
    argv: list[str] = field(default_factory=list)  # `isapf run ...` it was
    output: str = ""  # what the command printed
    _record: Any = field(default=None, repr=False)

    @classmethod
    def open(cls, run_dir: str | Path) -> Run:
        """A run directory written before (by the CLI or the API)."""
        d = Path(run_dir)
        p = d / "summary.json"
        try:
            return cls(d, json.loads(p.read_text()))
        except (OSError, ValueError) as e:
            raise FileNotFoundError(f"{d}: no readable summary.json ({e})") from None

    @property
    def digest(self) -> str:
        """The truth digest: sha256 of the mission's true trajectories (isapf/digest.py)."""
        return str(self.summary["truth_digest"])

    @property
    def completed(self) -> bool:
        return bool(self.summary["completed"])

    @property
    def steps(self) -> int:
        return int(self.summary["steps"])

    @property
    def swarm(self) -> str | None:
        return self.summary.get("swarm")

    @property
    def endpoint(self) -> str | None:
        return self.summary.get("endpoint")

    def record(self) -> Any:
        """The recording's arrays (`isapf.record.RunRecord`: truth, est, crb, rmse, events,
        counts per topic ...), read once."""
        if self._record is None:
            from isapf.record_reader import read_run

            self._record = read_run(self.dir)
        return self._record

    @property
    def events(self) -> list[dict[str, Any]]:
        """The world's events in step order ({"step", "kind", "node", "detail", ...})."""
        try:
            return list(self.record().events)
        except FileNotFoundError:
            return []

    def events_of(self, kind: str, node: str | None = None) -> list[dict[str, Any]]:
        """The events of one kind (and node)."""
        return [
            e
            for e in self.events
            if e.get("kind") == kind and (node is None or e.get("node") == node)
        ]

    def __repr__(self) -> str:
        s = self.summary
        digest = str(s.get("truth_digest") or "")[:12]
        return (
            f"Run({str(self.dir)!r}, scenario={s.get('scenario')!r}, "
            f"engine={s.get('engine')!r}, steps={s.get('steps')}, "
            f"completed={s.get('completed')}, digest={digest})"
        )


def run(scenario: str | Path, **options: Any) -> Run:
    """Run one mission as `isapf run` would and return it (see the module docstring).

    >>> r = isapf.run("collaborative", engine="inprocess", seed=1, zis=0.4, plots=False)
    >>> r.completed, r.steps, r.digest
    """
    from isapf import cli

    options.setdefault("quiet", True)
    args, argv = _parse(_run_parser(), scenario, options, "isapf.run")
    if args.engine != "inprocess" and threading.current_thread() is not threading.main_thread():
        raise RuntimeError(
            "isapf.run: a swarm of processes is started from the main thread (it stops its "
            "processes on SIGINT/SIGTERM); use engine='inprocess' here, or a subprocess"
        )
    with _captured() as (out, err):
        code = cli.cmd_run(args)
    text = out.getvalue()
    d = Path(_out_of(text) or args.out or "")
    if code != 0:
        raise RunError(_failure(err, "isapf run:"), d)
    r = Run.open(d)
    r.argv, r.output = ["isapf", "run", *argv], text
    return r


def _out_of(text: str) -> str | None:
    """The run directory the command printed (`  -> DIR/`)."""
    for line in text.splitlines()[::-1]:
        s = line.strip()
        if s.startswith("-> "):
            return s[3:].rstrip("/") or "/"
    return None


# -- sweep ----------------------------------------------------------------------------------


@dataclass
class Sweep:
    """A finished sweep: its directory and sweep.json; `runs()` is runs.jsonl in pandas."""

    dir: Path
    summary: dict[str, Any]

    @property
    def rows(self) -> list[dict[str, Any]]:
        """sweep.json's rows: one per cell."""
        return list(self.summary.get("rows", []))

    def runs(self) -> Any:
        """`load_runs(self.dir)`: a pandas DataFrame, a row a mission."""
        return load_runs(self.dir)


def sweep(scenario: str | Path, **options: Any) -> Sweep:
    """Run a sweep as `isapf sweep` would (`out` is required; `zis`, `runs`, `grid=[...]`,
    `jobs`, every method option ...) and return it."""
    from isapf import sweep as sweep_cli
    from isapf.sweep_run import SWEEP_FILE

    options.setdefault("no_progress", True)
    args, _ = _parse(_sweep_parser(), scenario, options, "isapf.sweep")
    with _captured() as (_out, err):
        code = sweep_cli.main(args)
    d = Path(args.out)
    if code == 2:
        from isapf.options import UsageError

        raise UsageError(_failure(err, "isapf sweep: error:"))
    if code != 0:
        raise RunError(_failure(err, "isapf sweep:"), d)
    return Sweep(d, json.loads((d / SWEEP_FILE).read_text()))


# -- analysis -------------------------------------------------------------------------------


def load_runs(sweep_dir: str | Path) -> Any:
    """A sweep's runs.jsonl as a pandas DataFrame, a row a mission (the cell's axes flattened
    to columns `cell.*`). pandas is the optional extra `isapf[analysis]`."""
    try:
        import pandas as pd
    except ImportError:
        raise ImportError(
            "isapf.load_runs needs pandas: pip install 'isapf[analysis]' (or pip install pandas)"
        ) from None
    from isapf.runsfile import read_runs
    from isapf.sweep_run import RUNS_FILE

    d = Path(sweep_dir)
    path = d / RUNS_FILE if d.is_dir() else d
    if not path.is_file():
        raise FileNotFoundError(f"{d}: no {RUNS_FILE} (not a sweep directory)")
    rows, _ = read_runs(path)
    df = pd.json_normalize(rows, sep=".") if rows else pd.DataFrame()
    first = [c for c in ("zis", "positions", "run", "seed", "completed", "steps") if c in df]
    return df[first + [c for c in df.columns if c not in first]]
