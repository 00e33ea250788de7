"""Fault plans: what fails, when, for how long (README "Faults", FAULTS.md).

A plan is a list of faults, from the scenario's `[[faults]]`, a `--faults FILE`, or
`isapf ctl fault` at runtime. Each has a kind, a target, a start (`step` in lockstep, `time`
in seconds in realtime) and an optional `duration` (omitted = to the end).

Lockstep: every fault starts at its step and lasts `duration` steps; the world ends it at
its end step and holds that step until the node is back, so a run is a function of (scenario,
seed, plan). Realtime: network and process faults last seconds of wall clock.

Who applies what:
- radio faults (link_cut, beacon_loss, bursty_loss, anchor_silence, anchor_offset) are masks
  the world applies to the channel, with keyed random draws, so a lockstep run stays
  reproducible;
- network faults (delay, drop, partition) are applied by the target node's shell to its own
  traffic; router_restart by the launcher;
- process faults (kill, stop, restart) by the launcher, which owns the processes;
- compute faults (slow: each brain step takes `delay_ms` longer) by the target agent.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from isapf import keyed, rng
from isapf.fault_parse import (
    COMPUTE,
    DEFAULT_STEPS,
    HELD,
    KINDS,
    NETWORK,
    OUT,
    PROCESS,
    RADIO,
    Fault,
    FaultError,
    Scenario,
    check_fault,
    load_plan_file,
    parse_fault,
    parse_plan,
    run_plan,
)
from isapf.observation import LinkFaults
from isapf.protocol import MSG_REPORT

#: the fault tables and their parsing live in isapf/fault_parse.py; importable from here too
__all__ = [
    "COMPUTE",
    "DEFAULT_STEPS",
    "HELD",
    "KINDS",
    "NETWORK",
    "OUT",
    "PROCESS",
    "RADIO",
    "Fault",
    "FaultError",
    "FaultPlan",
    "Scenario",
    "check_fault",
    "load_plan_file",
    "parse_fault",
    "parse_plan",
    "run_plan",
]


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
    #: bursty_loss: fault id -> (step, the links' bad states then): a cache, the states
    #: being a pure function of (seed, the fault's start, step)
    _bursty: dict[str, tuple[int, np.ndarray, np.ndarray]] = field(default_factory=dict)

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

    def node_key(self, node: str) -> int:
        """The key of `node`'s own keyed draws (its `drop` decisions): derived from the seed,
        which never leaves the world (isapf/keyed.py); the fault command carries it."""
        return keyed.node_key(self.seed, node)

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
            f.node == node
            and keyed.drop(self.node_key(node), f.probability, step, node, MSG_REPORT)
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
            if f.node == node and keyed.drop(
                self.node_key(node), f.probability, step, node, MSG_REPORT
            ):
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
            elif f.kind == "bursty_loss":
                self._bursty_loss(aa, gg, step, f)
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

    def _link_keys(self) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
        """The order-free keys of the agent-anchor (Na, Nb) and agent-agent (Na, Na) links."""
        ak, bk = self.scen.agent_keys(), self.scen.anchor_keys()
        return rng.pair_keys(ak[:, None], bk[None, :]), rng.pair_keys(ak[:, None], ak[None, :])

    def _select(self, node: str | None, shape_a: tuple[int, ...], shape_g: tuple[int, ...]) -> Any:
        """The links of `node` (agent-anchor, agent-agent masks); None: every link."""
        if node is None:
            return None
        sel_a = np.zeros(shape_a, dtype=bool)
        sel_g = np.zeros(shape_g, dtype=bool)
        if node in self._agent_index:
            i = self._agent_index[node]
            sel_a[i, :] = True
            sel_g[i, :] = sel_g[:, i] = True
        else:
            sel_a[:, self._anchor_index[node]] = True
        return sel_a, sel_g

    def _bursty_state(self, step: int, f: Fault) -> tuple[np.ndarray, np.ndarray]:
        """Which links are in the bad state at `step` of a bursty_loss fault (Gilbert-Elliott
        per link): at its first step each link is bad with the chain's stationary
        probability p_gb / (p_gb + p_bg), then it turns bad with p_good_bad and good with
        p_bad_good at each step, by keyed draws (seed, step, link), so that the state is a
        function of (seed, start, step) whichever engine asks and however often."""
        start = f.step if f.step is not None else self._started.get(f.id, step)
        (k1, k2), (g1, g2) = self._link_keys()
        cached = self._bursty.get(f.id)
        if cached is not None and cached[0] == step:
            return cached[1], cached[2]
        if cached is not None and start <= cached[0] < step:
            t, bad_a, bad_g = cached
        else:
            t = start
            pi = f.p_good_bad / (f.p_good_bad + f.p_bad_good)
            bad_a = rng.uniform(self.seed, rng.BURSTY, t, k1, k2, 0) < pi
            bad_g = rng.uniform(self.seed, rng.BURSTY, t, g1, g2, 0) < pi
        while t < step:
            t += 1
            ua = rng.uniform(self.seed, rng.BURSTY, t, k1, k2, 0)
            ug = rng.uniform(self.seed, rng.BURSTY, t, g1, g2, 0)
            bad_a = np.where(bad_a, ua >= f.p_bad_good, ua < f.p_good_bad)
            bad_g = np.where(bad_g, ug >= f.p_bad_good, ug < f.p_good_bad)
        self._bursty[f.id] = (step, bad_a, bad_g)
        return bad_a, bad_g

    def _bursty_loss(self, aa: np.ndarray, gg: np.ndarray, step: int, f: Fault) -> None:
        """Each link (of f.node, or all) is lost with loss_bad in its bad state and loss_good
        in its good one (`_bursty_state`), the loss keyed by (seed, step, link) too."""
        bad_a, bad_g = self._bursty_state(step, f)
        (k1, k2), (g1, g2) = self._link_keys()
        ua = rng.uniform(self.seed, rng.BURSTY, step, k1, k2, 1)
        ug = rng.uniform(self.seed, rng.BURSTY, step, g1, g2, 1)
        la = ua < np.where(bad_a, f.loss_bad, f.loss_good)
        lg = ug < np.where(bad_g, f.loss_bad, f.loss_good)
        sel = self._select(f.node, la.shape, lg.shape)
        if sel is not None:
            la &= sel[0]
            lg &= sel[1]
        aa |= la[None]
        gg |= lg[None]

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
