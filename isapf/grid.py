"""A sweep's grid: axes over any method option, any scenario parameter, z_is and fault plans.

``--grid NAME=VALUES`` names one axis; the grid is the cartesian product of its axes. NAME is
``zis`` (alias ``z_is``), a field of `Options` (``gradient``, ``fade_is``, ``d_star`` ...), a
scenario `[params]` key (``sens_range``, ``max_steps`` ...) or ``faults`` (fault plan TOML
files, ``none`` for no file). VALUES: comma-separated values; numbers may also be given as
``START:STOP:STEP`` ranges (STOP included); booleans as true/false. ``fault.FIELD`` (a number
field of `FAULT_FIELDS`, e.g. ``fault.p_good_bad``) sets that field of every fault of the
cell's plan file that has it: a fault process's parameters swept like any option (each
cell's plan is also written to DIR/faults/, for its rows' `isapf run` commands). A bad spec
raises GridError naming the axis and the value.

A `Cell` is one point of the product; its `key` is its full option set (z_is, every option,
the parameters changed from the scenario's, the fault plan's file and digest), so that rows
of any two grids that share a cell are the same missions (`--resume` across grids).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from isapf import options as table
from isapf.params import PARAM_NAMES, Options, Params

if TYPE_CHECKING:
    from isapf.scenario import Scenario

SCEN_DIR = "scenarios"
FAULT_DIR = "faults"
#: The fault-plan fields a ``fault.FIELD`` axis sets (numbers; isapf/fault_parse.py checks them).
FAULT_FIELDS = (
    "probability", "p_good_bad", "p_bad_good", "loss_good", "loss_bad", "delay_ms", "duration",
)  # fmt: skip

_MAX_VALUES = 10_000
_TRUE = ("true", "yes", "on", "1")
_FALSE = ("false", "no", "off", "0")
#: The method's options (isapf/options.py) and their types (str, bool, int, float).
OPTION_TYPES: dict[str, type] = {o.name: o.kind for o in table.METHOD}
PARAM_TYPES: dict[str, type] = {
    n: type(getattr(Params(), n))
    for n in PARAM_NAMES
    if n != "z_is"  # z_is: the zis axis
}
ALIASES = {"z_is": "zis"}


class SweepError(ValueError):
    """A sweep that cannot run as asked: a bad grid spec or flag (the message names the flag,
    the axis and the value), or a directory holding another sweep."""


GridError = SweepError


def axis_names() -> list[str]:
    """Every name `--grid` accepts."""
    return ["zis", *OPTION_TYPES, *PARAM_TYPES, "faults", *("fault." + f for f in FAULT_FIELDS)]


# -- values -----------------------------------------------------------------------------------


def clean(v: float) -> float:
    """Round away float noise (0.30000000000000004 -> 0.3) and negative zero."""
    return float(round(v, 9)) + 0.0


def _number(text: str, flag: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise GridError(f"{flag}: {what} {text!r} is not a number") from None
    if not math.isfinite(v):
        raise GridError(f"{flag}: {what} {text!r} must be finite")
    return v


def parse_numbers(text: str, flag: str) -> list[float]:
    """Numbers from ``START:STOP:STEP`` (STOP included) and/or comma-separated values,
    rounded to 9 decimals so that ranges give clean keys; distinct. Errors name `flag`."""
    if not isinstance(text, str) or not text.strip():
        raise GridError(f"{flag}: expected START:STOP:STEP or comma-separated values, got {text!r}")
    out: list[float] = []
    for item in text.split(","):
        item = item.strip()
        if not item:
            raise GridError(f"{flag}: empty value in {text!r}")
        if ":" in item:
            parts = item.split(":")
            if len(parts) != 3:
                raise GridError(f"{flag}: range {item!r} must be START:STOP:STEP")
            a, b, step = (
                _number(s.strip(), flag, w) for s, w in zip(parts, ("start", "stop", "step"))
            )
            if step <= 0:
                raise GridError(f"{flag}: range {item!r}: step must be > 0")
            if b < a:
                raise GridError(f"{flag}: range {item!r}: stop must be >= start")
            n = math.floor((b - a) / step + 1e-9) + 1
            if n > _MAX_VALUES:
                raise GridError(f"{flag}: range {item!r} gives {n} values (at most {_MAX_VALUES})")
            out.extend(clean(a + k * step) for k in range(n))
        else:
            out.append(clean(_number(item, flag, "value")))
    _distinct(out, flag, text)
    return out


def _distinct(values: list[Any], flag: str, text: str) -> None:
    seen: list[Any] = []
    for v in values:
        if v in seen:
            raise GridError(f"{flag}: duplicate value {v!r} in {text!r}")
        seen.append(v)


def parse_zis(text: str, flag: str = "--zis") -> list[float]:
    """z_is values (see `parse_numbers`), in the options table's range of z_is."""
    out = parse_numbers(text, flag)
    for v in out:
        if v < 0:
            raise GridError(f"{flag}: z_is must be >= 0, got {v:g}")
        try:
            table.check(table.BY_NAME["z_is"], v, flag)
        except table.UsageError as e:
            raise GridError(str(e)) from None
    return out


def _items(text: str, flag: str) -> list[str]:
    items = [s.strip() for s in text.split(",")]
    if not text.strip() or any(not s for s in items):
        raise GridError(f"{flag}: expected comma-separated values, got {text!r}")
    _distinct(items, flag, text)
    return items


def parse_values(name: str, text: str, flag: str) -> list[Any]:
    """The values of axis `name` (already resolved from ALIASES), each validated."""
    if name == "zis":
        return parse_zis(text, flag)
    if name == "faults":
        return [None if s == "none" else s for s in _items(text, flag)]
    if name.startswith("fault."):
        return parse_numbers(text, flag)  # checked with the plan (`fault_plans`)
    kind = OPTION_TYPES.get(name) or PARAM_TYPES.get(name)
    if kind is None:
        raise GridError(f"{flag}: unknown axis {name!r} (known: {', '.join(axis_names())})")
    if kind is bool:
        vals: list[Any] = []
        for s in _items(text, flag):
            if s.lower() not in _TRUE + _FALSE:
                raise GridError(f"{flag}: {name} value {s!r} is not true or false")
            vals.append(s.lower() in _TRUE)
        _distinct(vals, flag, text)
    elif kind is str:
        vals = _items(text, flag)
    else:
        vals = parse_numbers(text, flag)
        if kind is int:
            if any(int(v) != v for v in vals):
                raise GridError(f"{flag}: {name} takes whole numbers, got {text!r}")
            vals = [int(v) for v in vals]
    for v in vals:
        check_value(name, v, flag)
    return vals


def check_value(name: str, v: Any, flag: str) -> None:
    """Validate one option or parameter value the way a run would (GridError naming it)."""
    try:
        if name in OPTION_TYPES:
            table.check(table.BY_NAME[name], v, f"{flag}: {name}")
        elif name in PARAM_TYPES:
            from isapf.scenario import parse_params

            parse_params({name: v}, where=flag)
    except ValueError as e:
        msg = str(e)
        raise GridError(msg if msg.startswith(flag) else f"{flag}: {msg}") from None


def parse_axis(spec: str) -> tuple[str, list[Any]]:
    """``NAME=VALUES`` -> (name, values); errors name the spec."""
    flag = f"--grid {spec}"
    name, sep, text = spec.partition("=")
    name = ALIASES.get(name.strip(), name.strip())
    if not sep or not name:
        raise GridError(f"--grid {spec!r}: expected NAME=VALUES (e.g. gradient=exact,paper)")
    if name not in axis_names():
        raise GridError(f"{flag}: unknown axis {name!r} (known: {', '.join(axis_names())})")
    return name, parse_values(name, text, flag)


# -- cells --------------------------------------------------------------------------------------


def file_digest(path: str) -> str:
    """sha256 of a file's bytes (a fault plan's identity in a cell key)."""
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError as e:
        raise GridError(f"--grid faults={path}: cannot read: {e.strerror or e}") from None


@dataclass(frozen=True)
class Cell:
    """One point of the grid: z_is, the full Options, parameters changed from the scenario's,
    and a fault plan file (or None); `axes` holds this cell's value of every grid axis."""

    zis: float
    options: Options
    params: dict[str, Any] = field(default_factory=dict)
    faults: str | None = None
    faults_sha256: str | None = None
    axes: dict[str, Any] = field(default_factory=dict)
    #: ``fault.FIELD`` axes: the fields set on the plan file's faults
    fault_fields: dict[str, float] = field(default_factory=dict)

    @property
    def key(self) -> dict[str, Any]:
        """The cell's full option set, as stored in every runs.jsonl row."""
        fl: dict[str, Any] | None = None
        if self.faults is not None:
            fl = {"file": self.faults, "sha256": self.faults_sha256}
            if self.fault_fields:
                fl["set"] = dict(sorted(self.fault_fields.items()))
        return {
            "zis": clean(self.zis),
            "options": self.options.to_dict(),
            "params": dict(sorted(self.params.items())),
            "faults": fl,
        }

    @property
    def key_text(self) -> str:
        return canonical(self.key)


def canonical(key: dict[str, Any]) -> str:
    """The canonical JSON text of a cell key (what rows are matched by)."""
    return json.dumps(key, sort_keys=True, separators=(",", ":"))


def cells(
    axes: dict[str, list[Any]], base: Options, base_params: Params, faults: str | None = None
) -> list[Cell]:
    """The cartesian product of `axes` (positions outermost, zis innermost, the others in
    the order given) over the fixed `base` options; parameters equal to the scenario's
    (`base_params`) are left out of the key, so that a spelled-out default is the same cell."""
    order = [a for a in ("positions",) if a in axes]
    order += [a for a in axes if a not in ("positions", "zis")]
    order += ["zis"]
    digests = {f: file_digest(f) for f in axes.get("faults", [faults]) if f is not None}
    out = []
    for combo in itertools.product(*(axes[a] for a in order)):
        values = dict(zip(order, combo))
        opts = {k: v for k, v in values.items() if k in OPTION_TYPES}
        params = {
            k: v for k, v in values.items() if k in PARAM_TYPES and getattr(base_params, k) != v
        }
        fl = values.get("faults", faults)
        ff = {k[len("fault.") :]: v for k, v in values.items() if k.startswith("fault.")}
        if ff and fl is None:
            raise GridError(
                f"--grid fault.{next(iter(ff))}: sets a field of a fault plan's faults: give "
                "the plan (--faults FILE or --grid faults=FILE)"
            )
        try:
            o = Options(**{**base.to_dict(), **opts})
        except ValueError as e:
            raise GridError(f"--grid: {e}") from None
        out.append(
            Cell(
                zis=values["zis"],
                options=o,
                params=params,
                faults=fl,
                faults_sha256=digests.get(fl) if fl else None,
                axes={k: values[k] for k in axes},
                fault_fields=ff,
            )
        )
    return out


# -- commands that reproduce a row ---------------------------------------------------------------


def command(
    cell: Cell,
    seed: int,
    scen_arg: str,
    scen: Scenario | None = None,
    scen_file: str | None = None,
    fault_file: str | None = None,
) -> str:
    """The `isapf run` command that reproduces one mission of `cell` alone: every option
    that differs from its default or that the scenario file sets is spelled out; a cell
    that changes parameters other than max_steps runs its own scenario file."""
    from isapf import options as table

    given = dict(scen.options) if scen is not None else {}
    values: dict[str, Any] = {"seed": seed, "z_is": cell.zis}
    for o in table.METHOD:
        v = getattr(cell.options, o.name)
        if o.name == "positions" or v != o.default or o.name in given:
            values[o.name] = v
    arg = scen_file or scen_arg
    if set(cell.params) == {"max_steps"}:
        values["max_steps"] = cell.params["max_steps"]
    if cell.faults is not None:
        values["faults"] = fault_file or cell.faults
    return " ".join(["isapf", "run", arg, "--engine", "inprocess", *table.argv_for("run", values)])


# -- a cell's scenario and fault plan ---------------------------------------------------------


def _scenario_text(scen: Scenario) -> str:
    d = scen.to_dict()
    if scen.faults:
        d["faults"] = [dict(f) for f in scen.faults]
    import tomli_w  # a real TOML writer: any key, any string (non-ASCII included)

    return tomli_w.dumps(d)


def cell_scenario(scen: Scenario, cell: Cell, out: Path) -> tuple[Scenario, str | None]:
    """The scenario of a cell; one that changes parameters other than max_steps is also
    written to DIR/scenarios/NAME-HASH.toml, for the `isapf run` command of its rows."""
    if not cell.params:
        return scen, None
    s = scen.with_params(**cell.params)
    if set(cell.params) == {"max_steps"}:
        return s, None
    text = _scenario_text(s)
    path = out / SCEN_DIR / f"{scen.name}-{hashlib.sha256(text.encode()).hexdigest()[:10]}.toml"
    if not path.exists():
        path.parent.mkdir(exist_ok=True)
        path.write_text(text)
    return s, str(path)


def plan_key(cell: Cell) -> str:
    """What identifies a cell's fault plan: its file, and the fields its axes set."""
    return canonical({"faults": cell.faults, "set": cell.fault_fields})


def plan_text(cell: Cell) -> str | None:
    """The TOML of a cell's plan file with its ``fault.FIELD`` values set on every fault
    whose kind has the field (GridError if none has it); None without such axes."""
    if not cell.fault_fields or cell.faults is None:
        return None
    import tomllib

    import tomli_w

    from isapf.fault_parse import _FIELDS

    try:
        raw = tomllib.loads(Path(cell.faults).read_text())
    except (OSError, ValueError) as e:
        raise GridError(f"--grid faults={cell.faults}: cannot read it as TOML: {e}") from None
    rows = [dict(r) for r in raw.get("faults", []) if isinstance(r, dict)]
    for k, v in cell.fault_fields.items():
        hit = [r for r in rows if k == "duration" or k in _FIELDS.get(str(r.get("kind")), ())]
        if not hit:
            raise GridError(f"--grid fault.{k}: no fault of {cell.faults} has the field {k}")
        for r in hit:
            r[k] = v
    return tomli_w.dumps({"faults": rows})


def cell_fault_file(cell: Cell, out: Path) -> str | None:
    """A cell's plan with its ``fault.FIELD`` values, written to DIR/faults/NAME-HASH.toml
    (what its rows' `isapf run` commands pass to --faults); None without such axes."""
    text = plan_text(cell)
    if text is None:
        return None
    stem = Path(str(cell.faults)).stem
    path = out / FAULT_DIR / f"{stem}-{hashlib.sha256(text.encode()).hexdigest()[:10]}.toml"
    if not path.exists():
        path.parent.mkdir(exist_ok=True)
        path.write_text(text)
    return str(path)


def fault_plans(scen: Scenario, grid: Sequence[Cell]) -> dict[str, Any]:
    """The parsed fault plan (scenario's [[faults]] plus the file, its ``fault.FIELD``
    values set) of every cell, by `plan_key`; None when there are no faults. Only radio
    faults exist in process."""
    import tomllib

    from isapf.faults import RADIO, parse_plan, run_plan

    plans: dict[str, Any] = {}
    for c in {plan_key(c): c for c in grid}.values():
        f = c.faults
        try:
            text = plan_text(c)
            if text is None:
                plan = run_plan(scen, f)
            else:
                plan = run_plan(scen) + parse_plan(
                    tomllib.loads(text)["faults"], scen, where=f"{f} ({c.fault_fields})"
                )
        except ValueError as e:
            raise SweepError(f"--grid faults={f}: {e}") from None
        other = sorted({x.kind for x in plan if x.kind not in RADIO})
        if other:
            raise SweepError(
                f"--grid faults={f}: the in-process engine applies radio faults only, not "
                f"{', '.join(other)}"
            )
        plans[plan_key(c)] = plan or None
    return plans
