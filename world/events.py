"""The world's event log: every event counted for the result and published, except while
the router is away (then held and published once the observers are back). Events are not
kept once published: a long run's missed ticks would grow the world without bound."""

from __future__ import annotations

import contextlib
import logging
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

#: Events logged as warnings.
WARN_KINDS = ("node_lost", "missed_step", "barrier_timeout")


class EventLog:
    def __init__(
        self,
        log: logging.Logger,
        publish: Callable[[dict[str, Any]], None],
        step: Callable[[], int],
        held: Callable[[], bool],
        sign: Callable[[dict[str, Any]], int] | None = None,
    ) -> None:
        self.log = log
        self._publish = publish
        self._step = step
        self._held = held  # the router is away: nobody would hear an event
        #: an event's token (isapf/tokens.py `StepTokens.event`): a replayed one is told
        self._sign = sign
        self.counts: Counter[str] = Counter()
        self.last: dict[str, Any] | None = None  # the last event emitted (one, not a history)
        self._unsent: list[dict[str, Any]] = []  # events emitted while the router was away
        self._flush_at: float | None = None  # when to publish them (observers reconnected)

    def emit(
        self, kind: str, node: str = "", detail: dict[str, Any] | None = None, **kw: Any
    ) -> None:
        """Record an event at the current step (and publish it); `detail` and `kw` merge."""
        detail = {**(detail or {}), **kw}
        ev = {
            "type": "event",
            "step": int(self._step()),
            "kind": kind,
            "node": node,
            "detail": detail,
            "t": time.time(),
        }
        if self._sign is not None:
            ev["tok"] = self._sign(ev)
        self.counts[kind] += 1
        self.last = ev
        level = 20 if kind not in WARN_KINDS else 30
        self.log.log(level, "event %s %s %s", kind, node, detail or "")
        if self._held() or kind == "router_lost" or self._flush_at is not None:
            self._unsent.append(ev)  # nobody would hear it: published when the router is back
        else:
            with contextlib.suppress(Exception):
                self._publish(ev)

    def release_at(self, when: float) -> None:
        """Publish the held events at `when` (monotonic): the observers have reconnected."""
        self._flush_at = when

    def flush_due(self) -> None:
        """Publish the held events (the outage's, for the recording) once their time came."""
        if self._flush_at is not None and time.monotonic() >= self._flush_at:
            self._flush_at = None
            for ev in self._unsent:
                with contextlib.suppress(Exception):
                    self._publish(ev)
            self._unsent.clear()
