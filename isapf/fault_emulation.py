"""The in-process engine's lockstep faults: what a plan's process and network faults do in
steps, as the world process sees them (FAULTS.md "Lockstep and realtime").

A killed, stopped or partitioned agent is out for its steps: no observation, no report, its
robot holds still, nobody hears it, and its state is the one of its last report (a new
process resumes from it; a stopped one never moved on). A `drop` loses the reports its keyed
draws say (the agent computed its step; the world did not hear it). The world keeps what it
last heard of each agent: its beacon, whether it is done, and whether that report is of the
step before (a beacon that is not fresh is not heard). `delay`, `slow`, `restart` and
`router_restart` change nothing in steps (the world waits; a restart resumes exactly).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from isapf.faults import HELD, RADIO, Fault, FaultPlan

if TYPE_CHECKING:
    from agent.brain import AgentState, Report
    from isapf.scenario import Scenario

#: Kinds the in-process engine runs: every kind, in steps (realtime faults need processes).
EMULATED = (
    *RADIO,
    "kill",
    "stop",
    "partition",
    "restart",
    "drop",
    "delay",
    "router_restart",
    "slow",
)


@dataclass
class WorldView:
    """What the world last heard of each agent (one mission: leading shape (1, Na)): the
    fields of its last report received, and that report's step."""

    last_rx: np.ndarray  # (Na,) step of its last report the world received, -1: none yet
    rep: Report  # the last report received of each agent (at first: its initial state)

    @classmethod
    def start(cls, state: AgentState, info: np.ndarray) -> WorldView:
        from agent.brain import Report

        z = np.zeros_like(state.est)
        rep = Report(
            step=-1,
            est=state.est.copy(),
            var=state.var.copy(),
            u=z.copy(),
            wp=state.wp.copy(),
            done=state.done.copy(),
            f_a=z.copy(),
            f_r=z.copy(),
            f_is=z.copy(),
            beacon_pos=state.beacon_pos.copy(),
            beacon_var=state.beacon_var.copy(),
            info=info.copy(),
            determined=np.zeros_like(state.done),
            n_refs=np.zeros_like(state.wp),
        )
        return cls(last_rx=np.full(state.est.shape[-2], -1, dtype=np.int64), rep=rep)

    def fresh(self, t: int) -> np.ndarray:
        """Agents whose beacon for step t is their report of step t-1 (all of them at 0)."""
        if t == 0:
            return np.ones(len(self.last_rx), dtype=bool)
        return self.last_rx == t - 1


def check(plan: FaultPlan) -> None:
    """Refuse what the engine cannot emulate: a fault started in seconds (realtime)."""
    for f in plan.faults:
        if f.time is not None:
            raise ValueError(
                f"fault {f.id}: a start in seconds (time) is realtime; the in-process engine "
                "is lockstep (step = N, duration in steps)"
            )
        if f.kind not in EMULATED:  # pragma: no cover - every kind is
            raise ValueError(f"fault {f.id}: {f.kind} is not emulated in process")


def out_masks(plan: FaultPlan, scen: Scenario, t: int) -> tuple[np.ndarray, np.ndarray]:
    """(agents, anchors) that are in at step t: not taken out by a kill, stop or partition."""
    out = plan.out(t)
    ag = np.array([a not in out for a in scen.agent_ids], dtype=bool)
    an = np.array([a not in out for a in scen.anchor_ids], dtype=bool)
    return ag, an


def transition_events(t: int, starts: list[Fault], ends: list[Fault]) -> list[dict[str, Any]]:
    """The events the world records for these starts and ends: fault_start and node_lost
    (a node a fault takes out, or restarts), fault_end and node_recovered (it is back)."""
    ev: dict[str, Any] = {"type": "event", "step": t}
    out = []
    for f in starts:
        out.append({**ev, "kind": "fault_start", "node": f.node or "", "detail": f.to_dict()})
        if f.kind in HELD:
            out.append({**ev, "kind": "node_lost", "node": f.node, "detail": {"fault": f.id}})
    for f in ends:
        detail = {"id": f.id, "kind": f.kind}
        out.append({**ev, "kind": "fault_end", "node": f.node or "", "detail": detail})
        if f.kind in HELD:
            out.append({**ev, "kind": "node_recovered", "node": f.node, "detail": {"fault": f.id}})
    return out


def received(
    plan: FaultPlan, scen: Scenario, t: int, ag_in: np.ndarray, events: list[dict[str, Any]]
) -> np.ndarray:
    """(Na,) whose report of step t the world receives: in, and not lost by a drop (the
    world records that as a missed step)."""
    rx = ag_in.copy()
    for k, aid in enumerate(scen.agent_ids):
        if rx[k]:
            f = plan.drop_fault(t, aid)
            if f is not None:
                rx[k] = False
                plan.note_dropped(f.id)
                ev = {"type": "event", "step": t, "kind": "missed_step", "node": aid}
                events.append({**ev, "detail": {"mode": "lockstep", "fault": f.id}})
    return rx


def after_step(
    t: int,
    before: AgentState,
    after: AgentState,
    rep: Report,
    ag_in: np.ndarray,
    rx: np.ndarray,
    view: WorldView,
) -> tuple[AgentState, Report, np.ndarray]:
    """An out agent's state stays its last one; the world takes the reports it received.
    Returns the agents' states, the reports as the world last heard them (u = 0 where it
    heard none this step), and which robots move (a report heard, mission not done)."""

    def pick(m: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        a, b = np.asarray(a), np.asarray(b)
        return np.where(m.reshape(m.shape + (1,) * (a.ndim - m.ndim)), a, b)

    out = ~ag_in[None, :]  # (1, Na)
    if out.any():
        kept: dict[str, Any] = {
            k: v if v is None else pick(out, getattr(before, k), v) for k, v in vars(after).items()
        }
        after = type(after)(**kept)
    got = rx[None, :]
    fields: dict[str, Any] = {}
    for k, v in vars(rep).items():
        old = getattr(view.rep, k)
        if k != "step" and v is not None:  # (optional fields: the filter's, None otherwise)
            fields[k] = v if old is None else pick(got, v, old)
    view.rep = replace(rep, **fields)
    view.last_rx = np.where(rx, t, view.last_rx)
    seen = replace(view.rep, step=rep.step, u=pick(got, rep.u, np.zeros_like(rep.u)))
    return after, seen, got & ~view.rep.done
