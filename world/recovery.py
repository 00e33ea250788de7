"""Router loss and recovery: the world notices the router is away, holds a lockstep step
until it and every node it took away are back, then lets the held events go out."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from world.events import EventLog
from world.presence import Presence

#: After a router outage, what observers must see is sent again this much later: the
#: clients' reconnect retry period (zsession.client_config, at most 1 s) and a margin.
RECONNECT_GRACE_S = 1.2


class RouterWatch:
    def __init__(
        self,
        session: Callable[[], Any],
        events: EventLog,
        presence: Presence,
        join_timeout: float,
        log: logging.Logger,
        step: Callable[[], int],
    ) -> None:
        self._session = session
        self.events = events
        self.presence = presence
        self.join_timeout = join_timeout
        self.log = log
        self._step = step
        self.down = False
        self._t0 = 0.0

    def ok(self) -> bool:
        """The session sees a router."""
        try:
            s = self._session()
            return s is not None and len(s.info.routers_zid()) > 0
        except Exception:
            return False

    def lost(self) -> None:
        if not self.down:
            self.down = True
            self._t0 = time.monotonic()
            self.events.emit("router_lost")
            self.log.warning("router lost at step %d: holding the mission", self._step())

    def check_back(self) -> None:
        """Router up again and every node it took away is back: the outage is over."""
        if not self.down or not self.ok():
            return
        slots = self.presence.slots()
        if any(x.lost_by_router for x in slots):
            if time.monotonic() - self._t0 < self.join_timeout:
                return
            for x in slots:  # they did not come back: they are lost for real
                if x.lost_by_router:
                    x.lost_by_router = False
                    self.events.emit("node_lost", x.id, reason="not back after the router")
        self.down = False
        # observers (the recorder) have no token to wait for: they reconnect on the nodes'
        # retry schedule, so the outage's events (and the held step) go out one period later
        self.events.release_at(time.monotonic() + RECONNECT_GRACE_S)
        self.events.emit("router_recovered", down_s=round(time.monotonic() - self._t0, 3))

    def wait(self, drain: Callable[[float], Any], should_stop: Callable[[], bool]) -> None:
        """Lockstep holds the step while the router is away (so the run stays reproducible)."""
        self.lost()
        while self.down and not should_stop():
            drain(0.05)
            self.check_back()
