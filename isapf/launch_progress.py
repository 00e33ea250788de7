"""What a processes-engine run shows while it runs: the join progress while the swarm starts,
the step bar, the swarm's events, and the closing step-rate line."""

from __future__ import annotations

import sys
import threading
import time
from typing import Any

from isapf.launch_faults import FaultExecutor
from isapf.launch_spec import LaunchSpec

#: A group of events is shown once another kind or step comes, or this long (s) after its
#: first event when a truth message comes (events and truth arrive on different threads).
EVENT_GROUP_S = 0.5
_EVENT_LOCK = threading.Lock()


class RunProgress:
    """The launcher's progress and join barrier display (a mixin of isapf.launcher.Launcher,
    whose __init__ sets these attributes)."""

    spec: LaunchSpec
    faults: FaultExecutor
    startup_s: float | None
    _progress: Any
    _agent_wp: dict[str, str]
    _n_wp: dict[str, int]
    _last_bar: float
    _joined: set[tuple[str, str]]
    _started_at: float | None
    _join_shown: tuple[float, int]
    _bar_interval: float
    #: events of one step and kind waiting to be shown together: (line's head, nodes, since)
    _event_group: tuple[str, list[str], float] | None

    # -- progress ----------------------------------------------------------------------------
    def _on_message(self, key: str, m: dict[str, Any]) -> None:
        t = m["type"]
        if t == "truth":
            # (truth and events reach this on two threads: the group waits a moment for the
            # rest of its step's events, which are sent together)
            with _EVENT_LOCK:
                g = self._event_group
                if g is not None and time.monotonic() - g[2] > EVENT_GROUP_S:
                    self._show_group()
        if t == "hello" and m["role"] in ("agent", "anchor"):
            self._joined.add((m["role"], m["id"]))
        if t == "event":
            if m["kind"] == "started" and self._started_at is None:
                self._started_at = time.monotonic()
            self.faults.on_event(m)
        if t == "report":
            n_wp = self._n_wp.get(m["id"], 0)
            self._agent_wp[m["id"]] = "done" if m["done"] else f"{m['wp']}/{n_wp}"
        elif t == "truth" and self._progress is not None:
            now = time.monotonic()
            if now - self._last_bar < self._bar_interval:
                return
            self._last_bar = now
            if len(self._n_wp) <= 6:
                wp = " ".join(f"{k}:{v}" for k, v in sorted(self._agent_wp.items()))
            else:  # a swarm: how many are done, not each one
                done = sum(v == "done" for v in self._agent_wp.values())
                wp = f"{done}/{len(self._n_wp)} done"
            self._progress.set_postfix_str(f"crb {m['crb']:.2f} m  wp {wp}", refresh=False)
            self._progress.update(m["step"] - self._progress.n)
        elif t == "event" and m["kind"] in (
            "node_lost",
            "node_recovered",
            "missed_step",
            "barrier_timeout",
            "fault_start",
            "fault_end",
        ):
            d = m.get("detail") or {}
            what = f" ({d['kind']} {d.get('id', '')})" if m["kind"].startswith("fault") else ""
            head = f"isapf: step {m['step']}: {m['kind']}{what}"
            with _EVENT_LOCK:
                group = self._event_group
                if group is None or group[0] != head:
                    self._show_group()
                    self._event_group = group = (head, [], time.monotonic())
                if m.get("node"):
                    group[1].append(str(m["node"]))

    def flush_events(self) -> None:
        """Show the pending group of events: one line per step and kind, naming at most six
        nodes (a swarm that misses a tick would otherwise print a line per agent)."""
        with _EVENT_LOCK:
            self._show_group()

    def _show_group(self) -> None:
        group, self._event_group = self._event_group, None
        if group is None:
            return
        head, nodes, _ = group
        more = f" +{len(nodes) - 6} more" if len(nodes) > 6 else ""
        msg = f"{head} {', '.join(nodes[:6])}{more}".rstrip()
        if self._progress is not None:
            self._progress.write(msg, file=sys.stderr)
        else:
            print(msg, file=sys.stderr)

    def _say(self, msg: str) -> None:
        if self._progress is not None:
            self._progress.write(msg, file=sys.stderr)
        else:
            print(msg, file=sys.stderr, flush=True)

    def _join_progress(self, t0: float) -> None:
        """`joined 87/109 (missing: ...)` while the swarm starts (every second on a terminal,
        every 5 s in a log), then the start-up time once the world has started the mission."""
        if self.startup_s is not None or not self.spec.progress:
            return
        scen = self.spec.scen
        total = len(scen.agents) + len(scen.anchors)
        now = time.monotonic()
        if self._started_at is not None:
            self.startup_s = self._started_at - t0
            if self._progress is not None:  # its rate: steps of the mission, not of start-up
                self._progress.reset(total=self._progress.total)
            self._say(f"isapf: joined {total}/{total}: mission started at {self.startup_s:.1f} s")
            return
        n = len(self._joined & self._node_keys)
        last_t, last_n = self._join_shown
        if now - last_t < (1.0 if sys.stderr.isatty() else 5.0) or n in (last_n, total):
            return  # (all joined: the mission's start says so)
        self._join_shown = (now, n)
        missing = [i for r, i in sorted(self._node_keys - self._joined)]
        more = f" +{len(missing) - 6} more" if len(missing) > 6 else ""
        self._say(
            f"isapf: joined {n}/{total} after {now - t0:.1f} s"
            + (f" (missing: {', '.join(missing[:6])}{more})" if missing else "")
        )

    @property
    def _node_keys(self) -> set[tuple[str, str]]:
        scen = self.spec.scen
        return {("agent", a) for a in scen.agent_ids} | {("anchor", a) for a in scen.anchor_ids}


def step_rate_line(s: dict[str, Any]) -> str:
    """`isapf: 200 steps at 23.1 steps/s (lockstep), 0 missed steps; start-up 9.8 s`."""
    rate = s.get("steps_per_s")
    ev = s.get("events") or {}
    miss = ev.get("missed_step", 0)
    what = "missed ticks" if s.get("mode") == "realtime" else "missed steps"
    up = s.get("startup_s")
    return (
        f"isapf: {s.get('steps')} steps"
        + (f" at {rate:.1f} steps/s" if rate else "")
        + f" ({s.get('mode')}), {miss} {what}"
        + (f"; start-up {up:.1f} s" if up is not None else "")
    )
