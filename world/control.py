"""The control plane (`isapf ctl`): verbs checked and answered on Zenoh's thread, kept to flags
and a command queue that the mission loop applies between steps."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from isapf.faults import FaultPlan
from world.events import EventLog
from world.presence import Presence

VERBS = "status, pause, resume, stop, waypoints, fault"


class Control:
    def __init__(
        self,
        agent_ids: list[str],
        mode: str,
        faults: FaultPlan,
        step: Callable[[], int],
        status: Callable[[], dict[str, Any]],
    ) -> None:
        self.agent_ids = agent_ids
        self.mode = mode
        self.faults = faults
        self._step = step
        self._status = status
        self.paused = threading.Event()
        self.stop_requested = threading.Event()
        self.lock = threading.Lock()  # with Zenoh's threads (config queries, ctl)
        self._commands: list[tuple[str, dict[str, Any]]] = []
        self._acks: dict[str, dict[str, Any]] = {}
        #: the step tokens (isapf/tokens.py): a mission carries its step's, so that an agent
        #: tells the world's from a replayed copy
        self.token: Callable[[int], int] | None = None

    def handle(self, verb: str, body: dict[str, Any]) -> dict[str, Any]:
        """Handle one control command (called from Zenoh's thread; keeps to flags and a queue)."""
        if verb == "status":
            return {"ok": True, **self._status()}
        if verb == "pause":
            self.paused.set()
            self._enqueue("paused", {})
            return {"ok": True, "state": "paused"}
        if verb == "resume":
            self.paused.clear()
            self._enqueue("resumed", {})
            return {"ok": True, "state": "running"}
        if verb == "stop":
            self.stop_requested.set()
            self.paused.clear()
            return {"ok": True, "state": "stopping"}
        if verb == "waypoints":
            return self._waypoints(body)
        if verb == "fault":
            spec = self.faults.validate_runtime(body, mode=self.mode, now_step=self._step())
            self._enqueue("fault", spec)
            return {"ok": True, "fault": spec}
        if verb == "fault_check":
            # executors ask before they apply a fault command (a put can be forged)
            fid = body.get("id")
            f = next((g for g in self.faults.faults if g.id == fid), None)
            started = f is not None and self.faults.is_started(f.id)
            ended = f is not None and self.faults.is_ended(f.id)
            fd = f.to_dict() if f else None
            return {"ok": True, "started": started, "ended": ended, "fault": fd}
        if verb == "fault_ack":
            raise ValueError("fault_ack: acknowledge on ctl/fault_ack/<node id> (or /launcher)")
        if verb == "start":
            self._enqueue("start", {})
            return {"ok": True}
        raise ValueError(f"unknown control verb {verb!r} ({VERBS})")

    def _waypoints(self, body: dict[str, Any]) -> dict[str, Any]:
        agent = body.get("agent")
        wps = body.get("waypoints")
        if agent not in self.agent_ids:
            raise ValueError(f"agent: unknown id {agent!r} (known: {', '.join(self.agent_ids)})")
        if not isinstance(wps, list) or not wps:
            raise ValueError("waypoints: expected a non-empty list of [x, y]")
        pts = []
        for i, w in enumerate(wps):
            if (
                not isinstance(w, list)
                or len(w) != 2
                or not all(isinstance(c, int | float) and np.isfinite(c) for c in w)
            ):
                raise ValueError(f"waypoints[{i}]: expected [x, y] finite numbers")
            pts.append([float(w[0]), float(w[1])])
        if self.mode != "realtime":
            raise ValueError(
                "waypoints: new waypoints are accepted in realtime runs only "
                "(a lockstep run stays reproducible)"
            )
        self._enqueue("waypoints", {"agent": agent, "waypoints": pts})
        return {"ok": True, "agent": agent, "waypoints": pts}

    def _enqueue(self, kind: str, body: dict[str, Any]) -> None:
        with self.lock:
            self._commands.append((kind, body))

    def take_commands(self) -> list[tuple[str, dict[str, Any]]]:
        with self.lock:
            cmds, self._commands = self._commands, []
        return cmds

    def ack(self, sender: str, body: dict[str, Any]) -> dict[str, Any]:
        """An executor's acknowledgement of a fault, on its own key (`Keys.fault_ack`): taken
        only from the fault's executor (its node, or the launcher), else PermissionError."""
        fid = body.get("id")
        if not isinstance(fid, str):
            raise ValueError("id: expected the fault id")
        f = next((g for g in self.faults.faults if g.id == fid), None)
        if f is None:
            raise ValueError(f"id: no fault {fid!r} in the plan")
        owner = f.node if f.executor == "node" else "launcher"
        if sender != owner:
            raise PermissionError(f"fault {fid!r} is acknowledged by {owner!r}, not {sender!r}")
        with self.lock:
            self._acks[fid] = body
        return {"ok": True}

    def take_ack(self, fid: str) -> dict[str, Any] | None:
        """An executor's acknowledgement of fault `fid`, if it came."""
        with self.lock:
            return self._acks.pop(fid, None)

    def apply(
        self,
        events: EventLog,
        waypoints: dict[str, list[list[float]]],
        put: Callable[[str, dict[str, Any]], None],
        prefix: str,
    ) -> None:
        """Apply the queued commands (between steps, on the mission's thread)."""
        for kind, body in self.take_commands():
            if kind == "paused":
                events.emit("paused")
            elif kind == "resumed":
                events.emit("resumed")
            elif kind == "waypoints":
                aid = body["agent"]
                waypoints[aid] = body["waypoints"]
                step = int(self._step())
                msg = {"type": "mission", "id": aid, "waypoints": body["waypoints"], "step": step}
                if self.token is not None:
                    msg["tok"] = self.token(step)
                put(f"{prefix}/agent/{aid}/mission", msg)
                events.emit("waypoints_changed", aid, waypoints=body["waypoints"])
            elif kind == "fault":
                self.faults.add_runtime(body)


def status_of(
    presence: Presence,
    waypoints: dict[str, list[list[float]]],
    *,
    step: int,
    crb: float | None,
    loop_t0: float | None,
    state: str,
    max_steps: int,
    mode: str,
) -> dict[str, Any]:
    """What `isapf ctl status` says, built when asked (never on the step's hot path)."""
    agents = {}
    for s in presence.agents.values():
        r = s.report or {}
        agents[s.id] = {
            "alive": s.alive,
            "responsive": s.responsive,
            "wp": r.get("wp", 0),
            "n_wp": len(waypoints[s.id]),
            "done": r.get("done", False),
            "est": r.get("est"),
            "var": r.get("var"),
            "missed": s.missed,
        }
    elapsed = time.monotonic() - (loop_t0 or time.monotonic())
    return {
        "state": state,
        "step": step,
        "max_steps": max_steps,
        "mode": mode,
        "crb": crb,
        "steps_per_s": (step + 1) / elapsed if elapsed > 0 else None,
        "agents": agents,
        "anchors": {a.id: {"alive": a.alive, "pos": a.pos} for a in presence.anchors.values()},
    }
