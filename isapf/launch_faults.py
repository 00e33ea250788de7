"""The process and router faults (kill, stop, restart, router_restart) a processes-engine run
executes on the processes it owns, when the world announces them, acknowledged to the world."""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from typing import Any, Protocol

import zenoh

from isapf.launch_procs import LaunchError, ProcessGroup
from isapf.launch_spec import LaunchSpec
from isapf.protocol import Keys

log = logging.getLogger("isapf.launcher")


class FaultHost(Protocol):
    """What the fault executor needs of the launcher that owns it."""

    spec: LaunchSpec
    procs: ProcessGroup
    session: zenoh.Session | None
    keys: Keys


class FaultExecutor:
    """Executes the process and router faults the world announces (kill, stop, restart,
    router_restart) on the processes this launcher owns, and acknowledges each to the world,
    which holds the step until then so that a fault lands on its step.

    Lockstep: a kill's restart and a stop's SIGCONT wait for the world's `fault_end` (at the
    fault's end step, which the world holds until the node is back); realtime: they are
    timed in seconds."""

    def __init__(self, launcher: FaultHost) -> None:
        self.l = launcher
        self.applied: list[dict[str, Any]] = []
        self._ends: dict[str, Any] = {}  # fault id -> what ends it (lockstep)
        self._lock = threading.Lock()

    @property
    def lockstep(self) -> bool:
        return self.l.spec.mode != "realtime"

    def role_of(self, node: str) -> str:
        scen = self.l.spec.scen
        if node in scen.agent_ids:
            return "agent"
        if node in scen.anchor_ids:
            return "anchor"
        raise LaunchError(f"fault target {node!r} is not a node of the scenario")

    def on_event(self, m: dict[str, Any]) -> None:
        if m["kind"] == "fault_end":
            self._on_end(m)
            return
        if m["kind"] != "fault_start":
            return
        d = m.get("detail") or {}
        kind = d.get("kind")
        if kind not in ("kill", "stop", "restart", "router_restart"):
            return
        from isapf.zsession import fault_confirmed

        if not fault_confirmed(self.l.session, self.l.keys, str(d.get("id")), kind, d.get("node")):
            log.warning("fault %s (%s): the world did not confirm it: ignored", d.get("id"), kind)
            return
        ok, err = True, None
        if kind == "router_restart":
            # acknowledge first: once the router is down the world could not hear us
            self.ack(d.get("id", "?"), True, None)
        try:
            self.execute(d)
        except Exception as e:  # report, never crash the launcher
            ok, err = False, str(e)
            log.warning("fault %s (%s) failed: %s", d.get("id"), kind, e)
        self.applied.append(
            {
                "id": d.get("id"),
                "kind": kind,
                "node": d.get("node"),
                "step": m["step"],
                "t": time.time(),
                "ok": ok,
                "error": err,
            }
        )
        if kind != "router_restart":
            self.ack(d.get("id", "?"), ok, err)

    def _on_end(self, m: dict[str, Any]) -> None:
        """Lockstep: the world ended a fault at its end step: restart / continue the node (in
        a thread: the recorder's callback must not wait for a process to start)."""
        d = m.get("detail") or {}
        fid = str(d.get("id"))
        with self._lock:
            end = self._ends.pop(fid, None)
        if end is None:
            return
        kind, node, fn = end

        def run() -> None:
            from isapf.zsession import fault_confirmed

            if not fault_confirmed(self.l.session, self.l.keys, fid, kind, node, ended=True):
                log.warning("fault %s (%s): the world did not confirm its end: ignored", fid, kind)
                with self._lock:
                    self._ends[fid] = end  # a forged end: the real one is still to come
                return
            try:
                fn()
            except Exception as e:  # report, never crash the launcher
                log.warning("fault %s (%s): ending it failed: %s", fid, kind, e)

        threading.Thread(target=run, daemon=True, name=f"fault-end-{fid}").start()

    def _at_end(self, d: dict[str, Any], delay: float | None, fn: Any, *args: Any) -> None:
        """Run fn(*args) when the fault ends: at the world's fault_end (lockstep), after
        `delay` s (realtime; None: never)."""
        if self.lockstep:
            with self._lock:
                self._ends[str(d.get("id"))] = (d["kind"], d.get("node"), lambda: fn(*args))
        elif delay is not None:
            self._later(float(delay), fn, *args)

    def ack(self, fid: str, ok: bool, err: str | None) -> None:
        import json

        sess = self.l.session
        if sess is None:
            return
        body = json.dumps({"id": fid, "ok": ok, "error": err}).encode()
        for _ in range(20):
            with contextlib.suppress(Exception):
                key = self.l.keys.fault_ack("launcher")
                if list(sess.get(key, payload=body, timeout=1.0)):
                    return
            time.sleep(0.1)

    def _later(self, delay: float, fn: Any, *args: Any) -> None:
        t = threading.Timer(delay, fn, args)
        t.daemon = True
        t.start()

    def execute(self, d: dict[str, Any]) -> None:
        kind, dur = d["kind"], d.get("duration")
        node = str(d.get("node") or "")
        procs = self.l.procs
        if kind == "router_restart":
            r = procs.get("router", "router")
            r.expected_exit = True
            procs.kill(r, signal.SIGKILL)
            if r.popen is not None:
                r.popen.wait(5)
            down = float(d.get("down_s", 1.0))
            self._later(down, procs.restart, "router", "router")
            return
        role = self.role_of(node)
        c = procs.get(role, node)
        if kind == "kill":
            c.expected_exit = True
            procs.kill(c, signal.SIGKILL)
            if c.popen is not None:
                c.popen.wait(5)
            back = d.get("restart_after", dur)  # restart_after, else duration; None = stays dead
            if back is not None:
                self._at_end(d, back, procs.restart, role, node)
        elif kind == "stop":
            procs.kill(c, signal.SIGSTOP)
            c.stopped = True

            def cont() -> None:
                procs.kill(c, signal.SIGCONT)
                c.stopped = False

            self._at_end(d, dur if dur is not None else 3.0, cont)
        elif kind == "restart":
            procs.restart(role, node)
