"""Fault plans: what fails, when, for how long (README "Faults", FAULTS.md).

A plan is a list of faults, from the scenario's `[[faults]]`, a `--faults FILE`, or
`isapf ctl fault` at runtime. Each has a kind, a target, a start (`step` in lockstep, `time`
in seconds in realtime) and an optional `duration` (omitted = to the end).

Lockstep: every fault starts at its step and lasts `duration` steps; the world ends it at
its end step and holds that step until the node is back, so a run is a function of (scenario,
seed, plan). Realtime: network and process faults last seconds of wall clock.

Who applies what:
- radio faults (link_cut, beacon_loss, anchor_silence, anchor_offset) are masks the world
  applies to the channel, with keyed random draws, so a lockstep run stays reproducible;
- network faults (delay, drop, partition) are applied by the target node's shell to its own
  traffic; router_restart by the launcher;
- process faults (kill, stop, restart) by the launcher, which owns the processes;
- compute faults (slow: each brain step takes `delay_ms` longer) by the target agent.
"""

from __future__ import annotations

import math
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from isapf import rng
from isapf.errors import ScenarioError
from isapf.observation import LinkFaults
from isapf.protocol import MSG_REPORT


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


RADIO = ("link_cut", "beacon_loss", "anchor_silence", "anchor_offset")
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


@dataclass
class FaultPlan:
    """The faults of a run and the world's view of them (radio masks, bookkeeping)."""

    scen: Scenario
    faults: list[Fault] = field(default_factory=list)
    seed: int = 0
    t0: float = field(default_factory=time.monotonic)
    _started: dict[str, int] = field(default_factory=dict)
    _started_wall: dict[str, float] = field(default_factory=dict)
    _ended: dict[str, int] = field(default_factory=dict)
    _not_applied: dict[str, str] = field(default_factory=dict)
    _hold: dict[str, dict[str, Any]] = field(default_factory=dict)
    _drops: dict[str, int] = field(default_factory=dict)

    @classmethod
    def empty(cls, scen: Scenario) -> FaultPlan:
        return cls(scen)

    def __post_init__(self) -> None:
        self._agent_index = {a: i for i, a in enumerate(self.scen.agent_ids)}
        self._anchor_index = {a: i for i, a in enumerate(self.scen.anchor_ids)}
        self._realtime = False

    def set_realtime(self, realtime: bool) -> None:
        self._realtime = realtime
        self.t0 = time.monotonic()

    def _elapsed(self) -> float:
        return time.monotonic() - self.t0

    def active(self, step: int, kinds: tuple[str, ...] = KINDS) -> list[Fault]:
        el = self._elapsed() if self._realtime else None
        return [f for f in self.faults if f.kind in kinds and f.active(step, el)]

    def transitions(self, step: int) -> tuple[list[Fault], list[Fault]]:
        """Faults that start and end at this step (each reported once). Radio faults end
        by their step (or time) window. Lockstep: every other fault ends at its end step
        (a router_restart when the world sees the router back: `end_now`); a fault of 0
        steps (restart) starts and ends at the same step. Realtime: network and process
        faults end when their wall-clock duration has passed since their start (their
        executor times them the same way)."""
        starts, ends = [], []
        now = time.monotonic()
        el = now - self.t0 if self._realtime else None
        for f in self.faults:
            on = f.active(step, el)
            if on and f.id not in self._started:
                self._started[f.id] = step
                self._started_wall[f.id] = now
                starts.append(f)
                if f.kind in RADIO or self._realtime:
                    continue
            if f.id in self._started and f.id not in self._ended:
                if f.kind in RADIO:
                    over = not on
                elif not self._realtime:
                    end = f.end_step()
                    over = f.kind != "router_restart" and end is not None and step >= end
                else:
                    d = f.wall_duration()
                    over = d is not None and now - self._started_wall[f.id] >= d
                if over:
                    self._ended[f.id] = step
                    ends.append(f)
        return starts, ends

    def end_now(self, fault_id: str, step: int) -> bool:
        """End a started fault at this step (the world decides: a router_restart is over
        when the router is back); False if it was not running."""
        if fault_id not in self._started or fault_id in self._ended:
            return False
        self._ended[fault_id] = step
        return True

    # -- lockstep schedule ---------------------------------------------------------------
    @property
    def lockstep(self) -> bool:
        return not self._realtime

    def _running(self, kinds: tuple[str, ...]) -> list[Fault]:
        return [
            f
            for f in self.faults
            if f.kind in kinds
            and f.id in self._started
            and f.id not in self._ended
            and f.id not in self._not_applied
        ]

    def out(self, step: int) -> set[str]:
        """Lockstep: the nodes a kill, stop or partition takes out at this step (no
        observations, no report, not heard: their robot holds still). Empty in realtime,
        where the world only sees what liveliness and the deadline tell it."""
        if self._realtime:
            return set()
        return {f.node for f in self._running(OUT) if f.node is not None}

    def dropped(self, step: int, node: str) -> bool:
        """Lockstep: whether a running `drop` fault loses this node's report of this step
        (the node draws the same keyed number and does not send it)."""
        if self._realtime:
            return False
        return any(
            f.node == node and rng.drop(self.seed, f.probability, step, node, MSG_REPORT)
            for f in self._running(("drop",))
        )

    def pending(self) -> bool:
        """Lockstep: a started fault that the world will end is still running (the mission
        does not end before it has ended and its node is back)."""
        if self._realtime:
            return False
        return any(f.end_step() is not None for f in self._running(KINDS))

    def note_hold(self, fault_id: str, held_steps: int, hold_s: float, back: bool) -> None:
        """What the world's hold for a fault's node cost: steps held, wall seconds, whether
        the node came back within the grace."""
        self._hold[fault_id] = {"held_steps": held_steps, "hold_s": round(hold_s, 4), "back": back}

    def note_dropped(self, fault_id: str) -> None:
        self._drops[fault_id] = self._drops.get(fault_id, 0) + 1

    def drop_fault(self, step: int, node: str) -> Fault | None:
        """The running `drop` fault that loses this node's report of this step, if any."""
        for f in self._running(("drop",)):
            if f.node == node and rng.drop(self.seed, f.probability, step, node, MSG_REPORT):
                return f
        return None

    def check_mode(self, mode: str, max_steps: int, where: str = "faults") -> None:
        """Faults that cannot run in this mode: in lockstep a start in seconds (`time`),
        or an end after the mission's last step (the mission would end while it runs)."""
        for i, f in enumerate(self.faults):
            check_fault(f, mode, max_steps, f"{where}[{i}]")

    # -- radio ------------------------------------------------------------------------------
    def anchor_positions(self, step: int, apos: np.ndarray) -> np.ndarray:
        """Anchor beacons with mis-surveyed offsets applied (anchor_offset faults)."""
        offs = self.active(step, ("anchor_offset",))
        if not offs:
            return apos
        apos = apos.copy()
        for f in offs:
            apos[..., self._anchor_index[f.node], :] += np.array(f.offset)  # type: ignore[index]
        return apos

    def link_faults(
        self, step: int, alive: tuple[np.ndarray, np.ndarray], fresh: np.ndarray
    ) -> LinkFaults | None:
        """Cut masks for this step: dead or silent transmitters, and radio faults (None:
        nothing is cut)."""
        ag_alive, an_alive = alive
        radio = self.active(step, RADIO)
        if not radio and ag_alive.all() and an_alive.all() and fresh.all():
            return None  # the fault-free case, on every step: no masks at all
        na, nb = len(self._agent_index), len(self._anchor_index)
        aa = np.zeros((1, na, nb), dtype=bool)
        gg = np.zeros((1, na, na), dtype=bool)
        # a node whose process is gone (or whose beacon is stale) transmits nothing
        aa |= ~an_alive[None, None, :]
        aa |= ~ag_alive[None, :, None]
        silent = ~(ag_alive & fresh)  # (a dead agent is silent: it neither sends nor hears)
        gg |= silent[None, None, :] | silent[None, :, None]
        for f in radio:
            if f.kind == "anchor_silence":
                aa[..., self._anchor_index[f.node]] = True  # type: ignore[index]
            elif f.kind == "link_cut":
                if f.between is not None:
                    self._cut(aa, gg, *f.between)
                else:
                    self._cut_all(aa, gg, f.node)  # type: ignore[arg-type]
            elif f.kind == "beacon_loss":
                self._beacon_loss(aa, gg, step, f)
        gg = gg | np.swapaxes(gg, -1, -2)
        if not aa.any() and not gg.any():
            return None
        return LinkFaults(aa_cut=aa, gg_cut=gg)

    def _cut(self, aa: np.ndarray, gg: np.ndarray, a: str, b: str) -> None:
        ia, ib = self._agent_index.get(a), self._agent_index.get(b)
        if ia is not None and ib is not None:
            gg[..., ia, ib] = gg[..., ib, ia] = True
        elif ia is not None:
            aa[..., ia, self._anchor_index[b]] = True
        elif ib is not None:
            aa[..., ib, self._anchor_index[a]] = True

    def _cut_all(self, aa: np.ndarray, gg: np.ndarray, node: str) -> None:
        if node in self._agent_index:
            i = self._agent_index[node]
            aa[..., i, :] = True
            gg[..., i, :] = gg[..., :, i] = True
        else:
            aa[..., self._anchor_index[node]] = True

    def _beacon_loss(self, aa: np.ndarray, gg: np.ndarray, step: int, f: Fault) -> None:
        """Each link (of f.node, or all) is lost with probability p, keyed by (seed, step, pair)."""
        ak, bk = self.scen.agent_keys(), self.scen.anchor_keys()
        k1, k2 = rng.pair_keys(ak[:, None], bk[None, :])
        ua = rng.uniform(self.seed, rng.BEACON_LOSS, step, k1, k2) < f.probability
        g1, g2 = rng.pair_keys(ak[:, None], ak[None, :])
        ug = rng.uniform(self.seed, rng.BEACON_LOSS, step, g1, g2) < f.probability
        if f.node is not None:
            sel_a = np.zeros_like(ua)
            sel_g = np.zeros_like(ug)
            if f.node in self._agent_index:
                i = self._agent_index[f.node]
                sel_a[i, :] = True
                sel_g[i, :] = sel_g[:, i] = True
            else:
                sel_a[:, self._anchor_index[f.node]] = True
            ua &= sel_a
            ug &= sel_g
        aa |= ua[None]
        gg |= ug[None]

    # -- runtime ------------------------------------------------------------------------------
    def validate_runtime(self, body: dict[str, Any], *, mode: str, now_step: int) -> dict[str, Any]:
        """A fault from `isapf ctl fault`: validated now (errors name the field)."""
        body = dict(body)
        if "step" not in body and "time" not in body:
            if mode == "realtime":
                body["time"] = self._elapsed()
            else:
                body["step"] = now_step + 1
        if "id" not in body:
            body["id"] = f"ctl-{body.get('kind')}-{len(self.faults)}"
        f = parse_fault(body, self.scen, "fault")
        if any(g.id == f.id for g in self.faults):
            raise FaultError(f"fault.id: duplicate fault id {f.id!r}")
        check_fault(f, mode, self.scen.params.max_steps, "fault")
        if mode != "realtime" and f.step is not None and f.step <= now_step:
            raise FaultError(f"fault.step: {f.step} has passed (the world is at step {now_step})")
        return f.to_dict()

    def add_runtime(self, spec: dict[str, Any]) -> Fault:
        f = parse_fault(spec, self.scen, "fault")
        self.faults.append(f)
        return f

    def is_started(self, fault_id: str) -> bool:
        return fault_id in self._started

    def is_ended(self, fault_id: str) -> bool:
        return fault_id in self._ended

    def was_applied(self, fault_id: str) -> bool:
        return fault_id in self._started and fault_id not in self._not_applied

    def not_applied(self, fault_id: str, why: str) -> None:
        self._not_applied[fault_id] = why

    def applied(self, last_step: int | None = None) -> list[dict[str, Any]]:
        """Faults that took effect: kind, target, start step and end step (None = to the end),
        and what each did in steps: `out_steps` (steps its target was out: cut, dead, stopped,
        partitioned, or, for a drop, steps whose report was lost), `held_steps` and `hold_s`
        (the steps the world held waiting for the node to be back, and their wall time)."""
        out = []
        for f in self.faults:
            if f.id in self._started:
                d = f.to_dict()
                s0, s1 = self._started[f.id], self._ended.get(f.id)
                d["started_step"] = s0
                d["ended_step"] = s1
                if f.kind == "drop":
                    d["out_steps"] = self._drops.get(f.id, 0)
                elif f.kind in RADIO or f.kind in OUT:
                    last = s1 if s1 is not None else last_step + 1 if last_step is not None else s0
                    d["out_steps"] = max(last - s0, 0)
                else:
                    d["out_steps"] = 0
                hold = self._hold.get(f.id, {})
                d["held_steps"] = hold.get("held_steps", 0)
                d["hold_s"] = hold.get("hold_s", 0.0)
                if "back" in hold:
                    d["back"] = hold["back"]
                d["target"] = f.node or (
                    list(f.between)
                    if f.between
                    else "router"
                    if f.kind == "router_restart"
                    else "all links"
                )
                d["applied"] = f.id not in self._not_applied
                if f.id in self._not_applied:
                    d["why_not"] = self._not_applied[f.id]
                out.append(d)
        return out
