"""Fault tables: the kinds, the Fault record, and parsing and checking of a plan's tables
(a scenario's `[[faults]]`, a `--faults FILE`, `isapf ctl fault`); errors name the field.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from isapf.errors import ScenarioError


class Scenario(Protocol):
    """What a fault plan needs of a scenario (an `isapf.scenario.Scenario`); the plan sits
    below the scenario module, which checks a file's [[faults]] with it."""

    @property
    def name(self) -> str: ...
    @property
    def source(self) -> str: ...
    @property
    def faults(self) -> tuple[dict[str, Any], ...]: ...
    @property
    def agent_ids(self) -> list[str]: ...
    @property
    def anchor_ids(self) -> list[str]: ...
    @property
    def params(self) -> Any: ...  # its max_steps: a lockstep fault ends by then
    def agent_keys(self) -> np.ndarray: ...
    def anchor_keys(self) -> np.ndarray: ...


RADIO = ("link_cut", "beacon_loss", "bursty_loss", "anchor_silence", "anchor_offset")
NETWORK = ("delay", "drop", "partition", "router_restart")
PROCESS = ("kill", "stop", "restart")
COMPUTE = ("slow",)
KINDS = RADIO + NETWORK + PROCESS + COMPUTE
#: Kinds that take their target out (no observations, no report, its robot holds still) for
#: their steps; the world holds their end step until the node is back (lockstep).
OUT = ("kill", "stop", "partition")
#: Kinds whose end the world holds until the node is back (restart: 0 steps out).
HELD = (*OUT, "restart")
#: Lockstep durations (steps) of the kinds that always end.
DEFAULT_STEPS = {"stop": 30, "partition": 50}

#: Fields each kind accepts besides kind/step/time/duration/id.
_FIELDS: dict[str, tuple[str, ...]] = {
    "link_cut": ("between", "node"),
    "beacon_loss": ("node", "probability"),
    "bursty_loss": ("node", "p_good_bad", "p_bad_good", "loss_good", "loss_bad"),
    "anchor_silence": ("node",),
    "anchor_offset": ("node", "offset"),
    "delay": ("node", "delay_ms"),
    "drop": ("node", "probability"),
    "partition": ("node",),
    "router_restart": ("down_s",),
    "kill": ("node", "restart_after"),
    "stop": ("node",),
    "restart": ("node",),
    "slow": ("node", "delay_ms"),
}


class FaultError(ValueError):
    """A fault that cannot be used; the message names the field."""


@dataclass
class Fault:
    kind: str
    id: str
    step: int | None = None
    time: float | None = None
    duration: float | None = None
    node: str | None = None
    between: tuple[str, str] | None = None
    probability: float = 1.0
    offset: tuple[float, float] = (0.0, 0.0)
    delay_ms: float = 0.0
    down_s: float = 1.0
    restart_after: float | None = None
    #: bursty_loss (Gilbert-Elliott, per link): the per-step chances of a good link turning
    #: bad and of a bad one turning good, and the loss probability in each state
    p_good_bad: float = 0.0
    p_bad_good: float = 1.0
    loss_good: float = 0.0
    loss_bad: float = 1.0

    @property
    def executor(self) -> str:
        if self.kind in RADIO:
            return "world"
        if self.kind in ("router_restart", *PROCESS):
            return "launcher"
        return "node"

    def active(self, step: int, elapsed: float | None = None) -> bool:
        """Whether the fault holds at this step (lockstep) or elapsed time (realtime).

        Network and process faults: whether they have started (their end is the plan's
        business: `FaultPlan.transitions`, in steps in lockstep, seconds in realtime).
        """
        if self.kind not in RADIO:
            if self.step is not None:
                return step >= self.step
            return self.time is not None and elapsed is not None and elapsed >= self.time
        if self.step is not None:
            if step < self.step:
                return False
            return self.duration is None or step < self.step + self.duration
        if self.time is not None and elapsed is not None:
            if elapsed < self.time:
                return False
            return self.duration is None or elapsed < self.time + self.duration
        return False

    def steps(self) -> int | None:
        """How many steps the fault lasts in lockstep (defaults included); None: to the end
        of the run (e.g. a kill without restart)."""
        if self.kind in ("restart", "router_restart"):
            return 0
        d = self.duration
        if self.kind == "kill" and self.restart_after is not None:
            d = self.restart_after
        if d is None:
            d = DEFAULT_STEPS.get(self.kind)
        return None if d is None else math.ceil(d)

    def end_step(self) -> int | None:
        """The lockstep step at which the fault ends (its target is back from then on)."""
        n = self.steps()
        return None if n is None or self.step is None else self.step + n

    def wall_duration(self) -> float | None:
        """How long a network or process fault lasts on the wall clock (its executor's
        timing, defaults included); None: to the end of the run (e.g. a kill, no restart)."""
        if self.kind == "router_restart":
            return self.down_s
        if self.kind == "kill":
            return self.restart_after if self.restart_after is not None else self.duration
        if self.kind == "restart":
            return 0.0
        if self.duration is None:
            return {"stop": 3.0, "partition": 5.0}.get(self.kind)
        return self.duration

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"kind": self.kind, "id": self.id}
        for k in ("step", "time", "duration", "node"):
            v = getattr(self, k)
            if v is not None:
                d[k] = v
        if self.between is not None:
            d["between"] = list(self.between)
        if self.kind in ("beacon_loss", "drop"):
            d["probability"] = self.probability
        if self.kind == "anchor_offset":
            d["offset"] = list(self.offset)
        if self.kind == "bursty_loss":
            for k in ("p_good_bad", "p_bad_good", "loss_good", "loss_bad"):
                d[k] = getattr(self, k)
        if self.kind in ("delay", "slow"):
            d["delay_ms"] = self.delay_ms
        if self.kind == "router_restart":
            d["down_s"] = self.down_s
        if self.restart_after is not None:
            d["restart_after"] = self.restart_after
        return d


def _num(v: Any, where: str, lo: float | None = None, hi: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise FaultError(f"{where}: expected a finite number, got {v!r}")
    if lo is not None and v < lo:
        raise FaultError(f"{where}: must be >= {lo}, got {v!r}")
    if hi is not None and v > hi:
        raise FaultError(f"{where}: must be <= {hi}, got {v!r}")
    return float(v)


def parse_fault(raw: Any, scen: Scenario, where: str, index: int = 0) -> Fault:
    """One fault table -> Fault; errors name the field (e.g. faults[2].node)."""
    if not isinstance(raw, dict):
        raise FaultError(f"{where}: expected a table")
    kind = raw.get("kind")
    if kind not in KINDS:
        raise FaultError(f"{where}.kind: {kind!r} is not a fault kind ({', '.join(KINDS)})")
    allowed = {"kind", "step", "time", "duration", "id", *_FIELDS[kind]}
    for k in raw:
        if k not in allowed:
            raise FaultError(
                f"{where}.{k}: not a field of a {kind} fault (fields: {', '.join(sorted(allowed))})"
            )
    f = Fault(kind=kind, id=str(raw.get("id", f"{kind}-{index}")))
    if "step" in raw and "time" in raw:
        raise FaultError(f"{where}: give either step (lockstep) or time (realtime), not both")
    if "step" in raw:
        s = raw["step"]
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise FaultError(f"{where}.step: expected a whole number >= 0, got {s!r}")
        f.step = s
    elif "time" in raw:
        f.time = _num(raw["time"], f"{where}.time", 0.0)
    else:
        raise FaultError(f"{where}: a fault needs a start: step = N (lockstep) or time = S")
    if "duration" in raw:
        f.duration = _num(raw["duration"], f"{where}.duration", 0.0)
    nodes = set(scen.agent_ids) | set(scen.anchor_ids)
    if "node" in raw:
        n = raw["node"]
        anchors_only = kind in ("anchor_silence", "anchor_offset")
        ok = set(scen.anchor_ids) if anchors_only else nodes
        if n not in ok:
            what = "an anchor" if anchors_only else "a node"
            raise FaultError(
                f"{where}.node: {n!r} is not {what} of scenario {scen.name} "
                f"({', '.join(sorted(ok))})"
            )
        f.node = n
    elif kind in ("anchor_silence", "anchor_offset", "delay", "partition", *PROCESS, *COMPUTE):
        raise FaultError(f"{where}.node: a {kind} fault needs a target node")
    if kind == "slow" and f.node not in scen.agent_ids:
        raise FaultError(
            f"{where}.node: a slow fault slows an agent's brain step; {f.node!r} is not an "
            f"agent of scenario {scen.name} ({', '.join(scen.agent_ids)})"
        )
    if "between" in raw:
        b = raw["between"]
        if not isinstance(b, list) or len(b) != 2 or not all(x in nodes for x in b) or b[0] == b[1]:
            raise FaultError(
                f"{where}.between: expected two different node ids of the scenario, got {b!r}"
            )
        f.between = (b[0], b[1])
    if kind == "link_cut" and f.node is None and f.between is None:
        raise FaultError(f"{where}: a link_cut needs between = [a, b] or node = id")
    if "probability" in raw:
        f.probability = _num(raw["probability"], f"{where}.probability", 0.0, 1.0)
    for k in ("p_good_bad", "p_bad_good", "loss_good", "loss_bad"):
        if k in raw:
            setattr(f, k, _num(raw[k], f"{where}.{k}", 0.0, 1.0))
    if kind == "bursty_loss":
        if "p_good_bad" not in raw or "p_bad_good" not in raw:
            raise FaultError(
                f"{where}: a bursty_loss fault needs p_good_bad and p_bad_good (the per-step "
                "chances of a link turning bad and good again)"
            )
        if f.p_good_bad + f.p_bad_good <= 0.0:
            raise FaultError(
                f"{where}.p_bad_good: p_good_bad and p_bad_good are both 0: the links' state "
                "never changes (give one of them > 0)"
            )
    if "offset" in raw:
        o = raw["offset"]
        if not isinstance(o, list) or len(o) != 2:
            raise FaultError(f"{where}.offset: expected [dx, dy] in metres")
        f.offset = (_num(o[0], f"{where}.offset[0]"), _num(o[1], f"{where}.offset[1]"))
    elif kind == "anchor_offset":
        raise FaultError(f"{where}.offset: an anchor_offset fault needs offset = [dx, dy]")
    if "delay_ms" in raw:
        f.delay_ms = _num(raw["delay_ms"], f"{where}.delay_ms", 0.0, 60000.0)
    elif kind in ("delay", "slow"):
        raise FaultError(f"{where}.delay_ms: a {kind} fault needs delay_ms")
    if "down_s" in raw:
        f.down_s = _num(raw["down_s"], f"{where}.down_s", 0.0, 600.0)
    if "restart_after" in raw:
        f.restart_after = _num(raw["restart_after"], f"{where}.restart_after", 0.0, 600.0)
    return f


def check_fault(f: Fault, mode: str, max_steps: int, where: str) -> None:
    """A fault that cannot run in this mode raises FaultError naming the field: lockstep
    counts in steps (no `time`), and every fault that ends does so by the last step."""
    if mode == "realtime":
        return
    if f.time is not None:
        raise FaultError(
            f"{where}.time: a start in seconds is for --mode realtime; lockstep counts in "
            "steps (step = N, duration = D steps)"
        )
    end = f.end_step()
    if end is not None and end > max_steps:
        field_ = "restart_after" if f.kind == "kill" and f.restart_after is not None else "duration"
        raise FaultError(
            f"{where}.{field_}: the fault would end at step {end}, after the mission's last "
            f"step {max_steps} (--max-steps): a mission does not end while a fault runs"
        )


def parse_plan(
    raw: list[Any], scen: Scenario, *, where: str = "", prefix: str = "faults"
) -> list[Fault]:
    """A list of fault tables -> list[Fault]; a bad one raises ScenarioError naming `where`
    (the file) and the field (e.g. faults[2].node)."""

    def error(msg: str) -> ScenarioError:
        return ScenarioError(f"{where}: {msg}" if where else msg)

    out = []
    seen: set[str] = set()
    for i, r in enumerate(raw):
        try:
            f = parse_fault(r, scen, f"{prefix}[{i}]", i)
        except FaultError as e:
            raise error(str(e)) from None
        if f.id in seen:
            raise error(f"{prefix}[{i}].id: duplicate fault id {f.id!r}")
        seen.add(f.id)
        out.append(f)
    return out


def run_plan(
    scen: Scenario, faults_file: str | Path | None = None, mode: str | None = None
) -> list[Fault]:
    """The faults of a run: the scenario's [[faults]], then those of a `--faults` file; a
    fault id may not be in both (the second would never start). With `mode`, faults that
    cannot run in it are refused (check_fault)."""
    plan = parse_plan(list(scen.faults), scen, where=scen.source)
    if mode is not None:
        for i, f in enumerate(plan):
            try:
                check_fault(f, mode, scen.params.max_steps, f"faults[{i}]")
            except FaultError as e:
                raise ScenarioError(f"{scen.source}: {e}") from None
    if faults_file:
        ids = {f.id for f in plan}
        for i, f in enumerate(load_plan_file(faults_file, scen)):
            if mode is not None:
                try:
                    check_fault(f, mode, scen.params.max_steps, f"faults[{i}]")
                except FaultError as e:
                    raise ScenarioError(f"{faults_file}: {e}") from None
            if f.id in ids:
                raise ScenarioError(
                    f"{faults_file}: faults[{i}].id: {f.id!r} is also the id of a fault of "
                    f"the scenario ({scen.source}): give one of them another id"
                )
            plan.append(f)
    return plan


def load_plan_file(path: str | Path, scen: Scenario) -> list[Fault]:
    """The faults of a fault plan TOML (`--faults FILE`: an array of [[faults]] tables)."""
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text())
    except OSError as e:
        raise ScenarioError(f"{p}: cannot read: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{p}: not valid TOML: {e}") from None
    faults = raw.get("faults")
    if not isinstance(faults, list):
        raise ScenarioError(f"{p}: faults: expected an array of tables [[faults]]")
    unknown = set(raw) - {"faults"}
    if unknown:
        raise ScenarioError(f"{p}: {sorted(unknown)[0]}: unknown top-level field (only faults)")
    return parse_plan(faults, scen, where=str(p))
