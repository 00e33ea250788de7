"""Collecting a step's reports: lockstep waits for every expected agent, realtime takes what
came before the next tick; a lockstep step is held while the router is away and its
observations are sent again afterwards.

The lockstep step deadline is a failure detector, not a rate limit: an agent that says it is
still computing the step (a `busy` message, every step_timeout / 4 while it holds the
observation) is waited for, its deadline a step timeout after the last one; an agent that is
silent for a step timeout (stopped, cut off, its messages lost) misses the step, and one
whose liveliness token goes (dead, or its lease expired) is not waited for at all. So an
overloaded swarm runs slower instead of missing steps.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from isapf.protocol import BadMessage, Rejects
from world.events import EventLog
from world.presence import Presence
from world.recovery import RECONNECT_GRACE_S, RouterWatch
from world.state import WorldOptions


class Collector:
    def __init__(
        self,
        wopts: WorldOptions,
        presence: Presence,
        events: EventLog,
        router: RouterWatch,
        rejects: Rejects,
        drain: Callable[[float], list[dict[str, Any]]],
        should_stop: Callable[[], bool],
    ) -> None:
        self.wopts = wopts
        self.presence = presence
        self.agents = presence.agents
        self.events = events
        self.router = router
        self.rejects = rejects
        self._drain = drain
        self._should_stop = should_stop
        self._none_alive_since: float | None = None
        #: agent -> (step, when) of its last `busy` message
        self._busy: dict[str, tuple[int, float]] = {}

    def on_busy(self, aid: str, step: int) -> None:
        """An agent says it holds step `step`'s observation and is still computing."""
        self._busy[aid] = (step, time.monotonic())

    def _busy_until(self, t: int, pending: set[str]) -> float:
        """The latest deadline of the pending agents that said busy for step t (0: none)."""
        out = 0.0
        for a in pending:
            b = self._busy.get(a)
            if b is not None and b[0] == t:
                out = max(out, b[1] + self.wopts.step_timeout)
        return out

    def collect(
        self,
        t: int,
        expected: set[str],
        period: float | None,
        next_tick: float,
        republish: Callable[[set[str]], None] | None = None,
        *,
        handshake: bool = False,
    ) -> dict[str, dict[str, Any]]:
        """Reports for step t: lockstep waits for every expected agent (or the deadline);
        realtime takes what arrived before the next tick, except at its `handshake` (its
        first step), which waits as lockstep does, up to the step deadline: the tick clock
        starts once the swarm has answered. If the router goes away during a lockstep step,
        the step is held and its observations are sent again afterwards."""
        got: dict[str, dict[str, Any]] = {}
        resend_at: float | None = None
        waited = False
        if period is None or handshake:
            deadline = time.monotonic() + self.wopts.step_timeout
        else:
            deadline = next_tick + period
        if period is None and not expected:
            # no agent alive: a step timeout a step, while one may come back (a restart), for
            # at most join_timeout; then the mission runs out as fast as it goes
            if self._none_alive_since is None:
                self._none_alive_since = time.monotonic()
            if time.monotonic() - self._none_alive_since > self.wopts.join_timeout:
                deadline = time.monotonic()
        else:
            self._none_alive_since = None
        while True:
            if period is None and (self.router.down or not self.router.ok()):
                self.router.wait(self._drain, self._should_stop)
                resend_at = time.monotonic() + RECONNECT_GRACE_S
                deadline = resend_at + self.wopts.step_timeout
                continue
            if resend_at is not None and time.monotonic() >= resend_at:
                resend_at = None  # the held step again, for who missed it (and its truth)
                if republish is not None:
                    republish(expected - got.keys())
            now = time.monotonic()
            # an agent that died while we waited is no longer expected (unless what looked
            # like its death was the router going away: checked above on the next turn)
            expected = {a for a in expected if self.agents[a].alive}
            if (period is None or handshake) and expected and expected <= got.keys():
                break
            if now >= deadline and period is None:
                # what came meanwhile first (a world that is itself short of CPU is late to
                # read it); then slow agents (busy for this step) are waited for
                for r in self._drain(0.0):
                    self._take(r, t, got)
                if expected <= got.keys():
                    break
                until = self._busy_until(t, expected - got.keys())
                if until > now:
                    if not waited:
                        waited = True
                        self.events.counts["slow_step"] += 1  # steps that waited for one
                    deadline = until
            if now >= deadline or self._should_stop():
                break
            again = {a for a in expected - got.keys() if self.agents[a].resend}
            if again and republish is not None:  # restarted within the loss debounce
                for a in again:
                    self.agents[a].resend = False
                republish(again)
            for r in self._drain(min(0.05, max(deadline - now, 0.0))):
                self._take(r, t, got)
        self._busy.clear()
        for aid in expected - got.keys():
            s = self.agents[aid]
            s.missed += 1
            if period is None:
                s.responsive = False
            self.events.emit("missed_step", aid, mode=self.wopts.mode)
        return got

    def _take(self, r: dict[str, Any], t: int, got: dict[str, dict[str, Any]]) -> None:
        """One report that came while collecting step t."""
        aid, step = r["id"], r["step"]
        slot = self.agents[aid]
        if step == t and aid not in got:
            got[aid] = r
            if "malformed" in r:  # only from a report taken for the step
                self.presence.note_malformed(aid, r["malformed"])
            if not slot.responsive:
                slot.responsive = True
                self.events.emit("node_recovered", aid, role="agent", reason="responsive")
        elif step == t:
            self.events.counts["duplicate_report"] += 1
        elif step < t:
            self.events.counts["late_report"] += 1
            if not slot.responsive and step > slot.last_step:  # (not a copy of an old one)
                slot.responsive = True
        else:
            self.rejects.add(BadMessage("wrong_step", f"{aid} step {step} at {t}"))
