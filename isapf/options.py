"""Every option of the `isapf` commands, defined once: name, type, default, range, help,
environment variable, scenario-file key and the commands it applies to.

Ground floor (standard library only). The method's options are the fields of `Options`
(each field's metadata is its row); the run's and the transport's are the rows of `RUN`.
From `TABLE` come every command's flags (`add_args`), the environment defaults and the
scenario-file values (`resolve`), the argv the launcher passes to nodes (`argv_for`), the
world's configuration check (`check_config`) and the compose variables. A new option is
one row here: its flag, variable, file key, message field and check follow.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any

ENV_PREFIX = "ISAPF_"

#: Information (m^-2) added to every Fisher matrix's diagonal so that a geometry with fewer
#: than three non-collinear references stays finite (docs/ERRATA.md, errata 3): a prior of std
#: 100 m, which changes a well-posed CRB by ~1e-5 relative.
PRIOR_INFO = 1e-4

GRADIENTS = ("exact", "paper", "paper-printed")
OBJECTIVES = ("network", "own")
POSITIONS = ("estimated", "true")
ESTIMATORS = ("distributed", "joint")
WEIGHTS = ("inverse-variance", "paper")
ATTRACTIONS = ("conic", "combined")
FILTERS = ("none", "ekf")
NEIGHBOUR_INFO = ("reported", "current")
MODES = ("lockstep", "realtime")
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")
POLICIES = ("batch", "normal")  # --cpu-policy (isapf/cpupolicy.py)

#: Commands that take the method's options.
METHOD_COMMANDS = frozenset({"run", "world", "sweep"})
#: Commands of the node processes (what `python -m <role>` runs).
NODE_COMMANDS = frozenset({"world", "agent", "anchor", "router"})


class UsageError(ValueError):
    """Bad flags, environment or files: exit code 2 with a message naming what is wrong."""


@dataclass(frozen=True)
class Opt:
    """One option: everything every command, file and message needs to know about it."""

    name: str  # attribute name (Options field, argparse dest, [params] key)
    kind: type  # str, int, float or bool
    default: Any
    help: str
    commands: frozenset[str]
    choices: tuple[str, ...] = ()
    lo: float | None = None
    lo_open: bool = False  # lo < value (else lo <= value)
    hi: float | None = None
    flag: str = ""  # default: --name-with-dashes
    env: str = ""  # default: ISAPF_NAME
    toml: bool = False  # a key of a scenario's [params] that sets its default
    agent: bool = False  # part of the world's configuration message to agents
    compose: str = ""  # "world" or "every": a compose-time variable of those services
    optional: bool = False  # None is a value ("not set": e.g. the scenario's max_steps)
    none_help: str = ""  # what None means, for --help
    defaults: tuple[tuple[str, Any], ...] = ()  # (command, default) where it differs
    group: str = "run"  # "method" or "run"
    inprocess_only: tuple[str, ...] = ()  # values only the in-process engine computes
    inprocess_why: str = ""  # why, for the error message

    @property
    def flag_name(self) -> str:
        return self.flag or "--" + self.name.replace("_", "-")

    @property
    def env_name(self) -> str:
        return self.env or ENV_PREFIX + self.name.upper()

    def default_for(self, command: str) -> Any:
        return dict(self.defaults).get(command, self.default)


def _show(v: Any) -> str:
    return repr(v) if isinstance(v, str) else str(v)


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


def check(o: Opt, v: Any, where: str) -> Any:
    """`v` as a value of option `o`, or UsageError naming `where` (a flag, an environment
    variable, a file's key, a message's field) and the value."""
    if v is None:
        if o.optional:
            return None
        raise UsageError(f"{where}: a value is required")
    if o.kind is bool:
        if not isinstance(v, bool):
            raise UsageError(f"{where} {_show(v)}: expected true or false")
        return v
    if o.kind is str:
        if not isinstance(v, str):
            raise UsageError(f"{where} {_show(v)}: expected a string")
        if o.name == "log_level":
            v = v.upper()
        if o.choices and v not in o.choices:
            raise UsageError(f"{where} {_show(v)}: expected one of {', '.join(o.choices)}")
        return v
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise UsageError(f"{where} {_show(v)}: expected a number")
    if o.kind is int:
        if not isinstance(v, int):
            if not (math.isfinite(v) and v == int(v)):
                raise UsageError(f"{where} {_show(v)}: expected a whole number")
            v = int(v)
    elif not math.isfinite(v):
        raise UsageError(f"{where} {_show(v)}: expected a finite number")
    if o.lo is not None and (v <= o.lo if o.lo_open else v < o.lo):
        raise UsageError(f"{where} {_show(v)}: must be {'>' if o.lo_open else '>='} {_num(o.lo)}")
    if o.hi is not None and v > o.hi:
        raise UsageError(f"{where} {_show(v)}: must be <= {_num(o.hi)}")
    return v


_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


def parse_text(o: Opt, text: str, where: str) -> Any:
    """A value of `o` from text (an environment variable)."""
    t = text.strip()
    if o.kind is bool:
        if t.lower() in _TRUE:
            return True
        if t.lower() in _FALSE:
            return False
        raise UsageError(f"{where}={text!r}: expected 1/0, true/false, yes/no or on/off")
    if o.kind is str:
        return check(o, t, where)
    try:
        v: Any = int(t) if o.kind is int else float(t)
    except ValueError:
        kind = "a whole number" if o.kind is int else "a number"
        raise UsageError(f"{where}={text!r}: expected {kind}") from None
    return check(o, v, where)


def format_value(o: Opt, v: Any) -> str:
    """The text of a value on a command line or in a compose file (parses back exactly)."""
    if isinstance(v, float):
        return str(int(v)) if v.is_integer() and abs(v) < 1e15 else repr(v)
    return str(v)


# -- the method's options: the fields of Options ------------------------------------------------


def _method(default: Any, help: str, **row: Any) -> Any:
    row.setdefault("commands", METHOD_COMMANDS)
    return field(default=default, metadata={"opt": {"help": help, **row}})


@dataclass(frozen=True)
class Options:
    """How a run computes: which gradient, estimator and controller variants.

    The defaults are the paper's method with its errata fixed (docs/ERRATA.md): the exact
    gradient (errata 5) and inverse-variance weights (errata 9); `gradient="paper"` (Steps
    1-3, Eq. 16 corrected) or `"paper-printed"`, and `weights="paper"`, select the paper's
    own constructions. The errata-6 remedies (`attraction="combined"`, `fade_is`, `u_max`)
    are off by default so that the paper's plain controller is what a run reproduces.
    """

    positions: str = _method(
        "estimated",
        "controller fed by estimated positions or the true ones (the paper's ideal conditions)",
        choices=POSITIONS,
        commands=frozenset({"run", "world"}),  # a sweep's --positions is a list (its axis)
    )
    gradient: str = _method(
        "exact",
        "CRB gradient: exact closed form (errata 5), the paper's construction (paper), or "
        "as printed with the Eq. 16 typo (paper-printed)",
        choices=GRADIENTS,
    )
    objective: str = _method(
        "network",
        "information-seeking objective: the network's CRB or the agent's own block",
        choices=OBJECTIVES,
    )
    estimator: str = _method(
        "distributed",
        "per-agent WLS (what agent processes run) or the paper's joint Eq. 3 (in-process "
        "engine only)",
        choices=ESTIMATORS,
        inprocess_only=("joint",),
        inprocess_why="is centralised",
    )
    weights: str = _method(
        "inverse-variance",
        "WLS weights: inverse variance (errata 9) or the paper's 1/w",
        choices=WEIGHTS,
    )
    attraction: str = _method(
        "conic",
        "conic (paper) or combined conic/quadratic within --d-star (errata 6)",
        choices=ATTRACTIONS,
    )
    d_star: float = _method(
        1.0, "radius (m) of the quadratic attraction and of --fade-is", lo=0.0, lo_open=True
    )
    fade_is: bool = _method(False, "fade z_is by min(1, distance to goal / d*) (errata 6)")
    u_max: float = _method(
        0.0, "saturate the step to this length in m (0 = off, the paper)", lo=0.0
    )
    gn_iters: int = _method(
        20,
        "at most this many Gauss-Newton iterations per estimate (each one stops when its "
        "step is below 1e-9 m)",
        lo=1,
        hi=10_000,
    )
    prior_info: float = _method(
        PRIOR_INFO,
        "information (m^-2) added to every Fisher matrix's diagonal, so that a geometry "
        "with fewer than three references stays finite (errata 3)",
        lo=0.0,
        lo_open=True,
        hi=1e6,
    )
    neighbours: int = _method(
        0,
        "bounded local networks: each agent uses at most K neighbour agents (the nearest "
        "by measured range, ties by id) in its estimate and IS objective, and every anchor "
        "it hears; 0 = all (the paper's method); field-N and swarm-N set K in [params]",
        lo=0,
        hi=1_000_000,
    )
    # Beyond the paper (its Section V future work; REPRODUCTION.md section 7), off by default.
    filter: str = _method(
        "none",
        "none (the paper: each step's WLS fix alone) or ekf: an iterated Kalman filter "
        "fusing each step's ranges with the known command and the Eq. 4 motion noise",
        choices=FILTERS,
    )
    adapt_is: bool = _method(
        False,
        "adaptive weights: lower z_is by how much f_is opposes f_a, within --adapt-radius "
        "of the goal (the paper's future work)",
    )
    adapt_radius: float = _method(
        3.0, "radius (m) around the goal within which --adapt-is acts", lo=0.0, lo_open=True
    )
    goal_confidence: float = _method(
        0.0,
        "reached only when the true position is within goal_thres with this probability "
        "under the estimate's covariance (0 = off: the paper's test; use with --filter ekf)",
        lo=0.0,
        hi=0.999999,
    )
    start_sigma: float = _method(
        0.0,
        "an unknown start: each agent's true start is drawn around the scenario's with this "
        "standard deviation (m, per axis, keyed by the seed), while the agent believes the "
        "scenario's start with this uncertainty as its prior (0 = the start is known)",
        lo=0.0,
        hi=1000.0,
    )
    neighbour_info: str = _method(
        "reported",
        "a neighbour's anchor information as a distributed swarm has it, reported a step "
        "late (reported), or recomputed with this step's links at its beacon (current: "
        "in-process engine only, to measure what the delay costs)",
        choices=NEIGHBOUR_INFO,
        inprocess_only=("current",),
        inprocess_why="needs every agent's links at once",
    )

    def __post_init__(self) -> None:
        for o in METHOD:
            check(o, getattr(self, o.name), f"option {o.name}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "options") -> Options:
        """Options from a mapping (a config message, a recording); an unknown key is an
        error naming it, not dropped; a missing one takes its default."""
        if not isinstance(d, Mapping):
            raise UsageError(f"{where}: expected a table of options")
        unknown = sorted(set(d) - {o.name for o in METHOD})
        if unknown:
            known = ", ".join(o.name for o in METHOD)
            raise UsageError(f"{where}: unknown option {', '.join(unknown)} (known: {known})")
        return cls(**{k: check(BY_NAME[k], v, f"{where}.{k}") for k, v in d.items()})


_KINDS = {"str": str, "int": int, "float": float, "bool": bool}

METHOD: tuple[Opt, ...] = tuple(
    Opt(
        name=f.name,
        kind=_KINDS[str(f.type)],
        default=f.default,
        toml=True,
        agent=True,
        group="method",
        env=ENV_PREFIX + f.name.upper(),
        **f.metadata["opt"],
    )
    for f in fields(Options)
)

# -- the run's and the transport's options ------------------------------------------------------

_RUN_WORLD = frozenset({"run", "world"})
_NODES = frozenset({"run", "world", "agent", "anchor"})

RUN: tuple[Opt, ...] = (
    Opt(
        "seed",
        int,
        0,
        "run seed: all noise is keyed by it",
        frozenset({"run", "world", "sweep", "compose"}),
        lo=0,
        hi=2**63 - 1,
        agent=False,  # never leaves the world: a node gets its own key (isapf/keyed.py)
        compose="world",
    ),
    Opt(
        "z_is",
        float,
        0.0,
        "information-seeking weight z_is (Eq. 20), in [0, 2]: |f_is| = z_is against the "
        "conic attraction's z_a = 1, so from z_is = z_a on it can hold an agent off its goal",
        frozenset({"run", "world", "compose"}),
        lo=0.0,
        hi=2.0,
        flag="--zis",
        env="ISAPF_ZIS",
        toml=True,  # a Params field: the scenario's [params] z_is
        agent=True,
        compose="world",
    ),
    Opt(
        "mode",
        str,
        "lockstep",
        "lockstep: reproducible, as fast as the swarm answers; realtime: the world ticks at "
        "--rate and a late command is not applied",
        frozenset({"run", "world", "compose"}),
        choices=MODES,
        agent=True,
        compose="world",
    ),
    Opt(
        "rate",
        float,
        10.0,
        "realtime tick rate (Hz)",
        _RUN_WORLD,
        lo=0.0,
        lo_open=True,
        hi=1000.0,
    ),
    Opt(
        "max_steps",
        int,
        None,
        "mission duration limit (steps; 0: none, until `isapf ctl stop` or Ctrl-C)",
        _RUN_WORLD,
        lo=0,
        hi=10_000_000,
        optional=True,
        none_help="the scenario's",
    ),
    Opt(
        "join_timeout",
        float,
        60.0,
        "seconds to wait: the world for every node of the scenario, a node for the world's "
        "configuration",
        frozenset({"run", "world", "agent", "anchor", "compose"}),
        lo=0.0,
        lo_open=True,
    ),
    Opt(
        "step_timeout",
        float,
        2.0,
        "lockstep deadline (s) for an agent's report",
        _RUN_WORLD,
        lo=0.0,
        lo_open=True,
    ),
    Opt(
        "lease_ms",
        int,
        2500,
        "Zenoh transport lease (ms): a silent peer is declared gone after this",
        frozenset(
            {"run", "world", "agent", "anchor", "router", "ctl", "replay", "view", "compose"}
        ),
        lo=100,
        hi=3_600_000,
        compose="every",
    ),
    Opt(
        "rmse_samples",
        int,
        100,
        "Monte-Carlo estimates per step for the RMSE (0 = skip)",
        frozenset({"run"}),
        lo=0,
        hi=1_000_000,
    ),
    Opt(
        "crb_every",
        int,
        1,
        "compute the network CRB (the summary's crb series, mean and minimum) at every k-th "
        "step only, the steps between holding the last value: at hundreds of agents it is "
        "the world's largest cost per step; the summary's crb_every says which",
        _RUN_WORLD,
        lo=1,
        hi=1_000_000,
    ),
    Opt(
        "faults",
        str,
        None,
        "a fault plan TOML (FAULTS.md, examples/faults/)",
        _RUN_WORLD,
        optional=True,
        none_help="none",
    ),
    Opt(
        "cpu_policy",
        str,
        "normal",
        "CPU scheduling policy of the processes (the processes engine): batch (Linux "
        "SCHED_BATCH: the same CPU share, but a woken process waits for the running one's "
        "time slice instead of preempting it, so a swarm of many processes on few cores "
        "switches less; BENCHMARKS.md) or normal; `isapf run` gives its value to every "
        "process it starts, `isapf compose` to every service",
        frozenset({"run", "router", "world", "agent", "anchor", "compose"}),
        choices=POLICIES,
        compose="every",
        defaults=(("run", "batch"), ("compose", "batch")),
    ),
    Opt(
        "log_level",
        str,
        "INFO",
        "log level of the node processes",
        frozenset(
            {"run", "world", "agent", "anchor", "router", "ctl", "replay", "view", "compose"}
        ),
        choices=LOG_LEVELS,
        defaults=(("run", "WARNING"),),
        compose="every",
    ),
)

TABLE: tuple[Opt, ...] = METHOD + RUN
BY_NAME: dict[str, Opt] = {o.name: o for o in TABLE}
assert len(BY_NAME) == len(TABLE), "two options of one name"

#: The option keys a scenario's [params] may hold besides Table I's (Params) fields.
TOML_KEYS: tuple[str, ...] = tuple(o.name for o in TABLE if o.toml)


def rows(command: str, *, group: str | None = None) -> list[Opt]:
    """The options of a command, in table order."""
    return [o for o in TABLE if command in o.commands and (group is None or o.group == group)]


# -- argparse ----------------------------------------------------------------------------------


def _help(o: Opt, command: str) -> str:
    d = o.default_for(command)
    shown = o.none_help if d is None else ("on" if d is True else "off" if d is False else d)
    return f"{o.help} (default: {shown}; env {o.env_name})"


def add_args(p: argparse.ArgumentParser, command: str, *, exclude: Iterable[str] = ()) -> None:
    """The flags of `command`'s options. Each flag's argparse default is None ("not given")
    so that `resolve` can take the environment, then the scenario file, then the default."""
    skip = set(exclude)
    method = p.add_argument_group("method options (defaults reproduce the paper)")
    for o in rows(command):
        if o.name in skip:
            continue
        g: Any = method if o.group == "method" else p
        if o.kind is bool:
            g.add_argument(
                o.flag_name, dest=o.name, action=argparse.BooleanOptionalAction, default=None,
                help=_help(o, command),
            )  # fmt: skip
            continue
        kw: dict[str, Any] = {"dest": o.name, "default": None, "help": _help(o, command)}
        if o.choices:
            kw["choices"] = o.choices
            if o.name == "log_level":
                kw["type"] = str.upper
        else:
            kw["metavar"] = o.flag_name[2:].upper().replace("-", "_")
            if o.kind is not str:
                kw["type"] = o.kind
        g.add_argument(o.flag_name, **kw)


def scenario_values(scen: Any) -> dict[str, Any]:
    """The option values a scenario's file sets ([params] keys of the table)."""
    if scen is None:
        return {}
    out = dict(getattr(scen, "options", ()) or ())
    params = getattr(scen, "params", None)
    if params is not None and "z_is" in TOML_KEYS and getattr(params, "z_is", 0.0) != 0.0:
        out["z_is"] = params.z_is
    return out


def resolve(
    args: argparse.Namespace,
    command: str,
    scen: Any = None,
    *,
    environ: Mapping[str, str] | None = None,
    exclude: Iterable[str] = (),
) -> dict[str, Any]:
    """Every option of `command` on `args`, validated: the flag if given, else its
    environment variable, else the scenario file's [params] key, else the default."""
    env = os.environ if environ is None else environ
    from_file = scenario_values(scen)
    where_file = f"{getattr(scen, 'source', '') or getattr(scen, 'name', 'scenario')}: params."
    skip = set(exclude)
    out: dict[str, Any] = {}
    for o in rows(command):
        if o.name in skip:
            continue
        v = getattr(args, o.name, None)
        if v is not None:
            val = check(o, v, o.flag_name)
        elif env.get(o.env_name, "").strip():
            val = parse_text(o, env[o.env_name], o.env_name)
        elif o.name in from_file:
            val = check(o, from_file[o.name], where_file + o.name)
        else:
            val = o.default_for(command)
        setattr(args, o.name, val)
        out[o.name] = val
    return out


def check_flags(args: argparse.Namespace, command: str) -> None:
    """The flags given on the command line, before anything else is read (a scenario)."""
    for o in rows(command):
        v = getattr(args, o.name, None)
        if v is not None:
            check(o, v, o.flag_name)


def check_processes(opts: Options) -> None:
    """Refuse the method's values that only the in-process engine computes."""
    for o in METHOD:
        v = getattr(opts, o.name)
        if v in o.inprocess_only:
            raise UsageError(f"{o.flag_name} {v} {o.inprocess_why}: it needs --engine inprocess")


def in_effect(values: Mapping[str, Any]) -> str:
    """The option values a process runs with, as one JSON line (its log says it)."""
    return json.dumps(dict(values), sort_keys=True)


def options_from(args: argparse.Namespace, **fixed: Any) -> Options:
    """The method's Options from resolved `args` (absent ones: defaults; `fixed`: given)."""
    d = {o.name: getattr(args, o.name, o.default) for o in METHOD}
    d.update(fixed)
    return Options(**{k: (BY_NAME[k].default if v is None else v) for k, v in d.items()})


def argv_for(command: str, values: Mapping[str, Any]) -> list[str]:
    """The flags that give a `command` process these values (the launcher's argv)."""
    out: list[str] = []
    for o in rows(command):
        if o.name not in values or values[o.name] is None:
            continue
        v = values[o.name]
        if o.kind is bool:
            out.append(o.flag_name if v else "--no-" + o.flag_name[2:])
        else:
            out += [o.flag_name, format_value(o, v)]
    return out


def check_config(cfg: Mapping[str, Any], where: str = "world/config") -> None:
    """The option values of a world's configuration message (raises UsageError)."""
    Options.from_dict(cfg.get("options", {}), where=f"{where} options")
    for o in RUN:
        if o.agent and o.name in cfg:
            check(o, cfg[o.name], f"{where} {o.name}")
