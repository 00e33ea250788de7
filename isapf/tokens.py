"""Step tokens: what ties a lockstep message to the one step it was made for.

A copy of an earlier message (a replay, or a mutant of one with its step changed) carries the
step, run and ids of a genuine message, so checks on those alone take it for genuine once its
step comes round. The world draws a secret key per run and puts `tok(t)` (a keyed BLAKE2b of
the step, 62 bits) in every message of step t that it sends (obs, truth, missions; an event's
token is keyed on its content too); the agents, which get the key with the run's
configuration, check the obs' token and put it in their reports and `busy` messages, which
the world checks in turn. A message whose token is not its step's is dropped (kind
`replayed`). The key leaves the world only in its configuration queryable's answers: a
replaying peer cannot make the token of a step it has not seen. The truth does not depend on
the tokens (they are no random draw of the mission).
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Any

#: Key length in bytes (BLAKE2b takes up to 64).
KEY_BYTES = 16


class StepTokens:
    """tok(t) for one run's key: the same on every node that holds the key."""

    def __init__(self, key: bytes) -> None:
        if not 1 <= len(key) <= 64:
            raise ValueError(f"step-token key: {len(key)} bytes")
        self.key = key
        self._last: tuple[int, int] = (-(1 << 70), 0)

    @classmethod
    def new(cls) -> StepTokens:
        """A fresh random key (the world's, once per run)."""
        return cls(os.urandom(KEY_BYTES))

    @classmethod
    def from_hex(cls, text: str) -> StepTokens:
        """The key as the configuration carries it (`tok_key`, hex)."""
        try:
            return cls(bytes.fromhex(text))
        except ValueError as e:
            raise ValueError(f"step-token key: {e}") from None

    @property
    def hex(self) -> str:
        return self.key.hex()

    def __call__(self, t: int) -> int:
        """The token of step t (a non-negative int below 2**62: the protocol's integers)."""
        last = self._last
        if last[0] == t:
            return last[1]
        d = hashlib.blake2b(int(t).to_bytes(8, "big", signed=True), key=self.key, digest_size=8)
        tok = int.from_bytes(d.digest(), "big") >> 2
        self._last = (t, tok)
        return tok

    def ok(self, t: int, tok: object) -> bool:
        """Whether `tok` is step t's token."""
        return type(tok) is int and tok == self(t)

    def event(self, ev: dict[str, Any]) -> int:
        """An event's token: keyed on its step and its content (kind, node, detail, time),
        since a copy of an event with any of them changed would pass for another event."""
        body = json.dumps(
            [ev["step"], ev["kind"], ev.get("node", ""), ev.get("detail"), ev.get("t")],
            sort_keys=True,
            default=str,
        )
        d = hashlib.blake2b(body.encode(), key=self.key, digest_size=8, person=b"event")
        return int.from_bytes(d.digest(), "big") >> 2

    def event_ok(self, ev: dict[str, Any]) -> bool:
        """Whether an event's `tok` is its own."""
        tok = ev.get("tok")
        return type(tok) is int and tok == self.event(ev)
