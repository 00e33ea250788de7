"""What a recording takes: the messages the world itself would accept, nothing else.

A recorder hears everything under the swarm's prefix, a hostile peer's copies too. It is held
to the world's rules (`RecordFilter.admit`, called once per decoded message): a message's
sender is its key's (`agent/<id>/report` carries agent <id>'s report, `hello/<role>/<id>`
that node's hello) and in the scenario; a step's message carries the run's id and the step's
token (isapf/tokens.py: a copy of another step's message, its step shifted or not, does not);
a key's steps only go forward (a copy of an old step is not recorded twice); the truth names
the scenario's agents, in its order. So a recording never holds an agent or anchor id outside
its scenario, and its truth is the world's. The run id and the token key come from the world's
configuration (asked once, when the first message that needs them comes).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

from isapf.protocol import BadMessage, Keys, decode
from isapf.tokens import StepTokens

log = logging.getLogger("isapf.recorder")

#: How often the world's configuration is asked for while it does not answer (s).
CONFIG_RETRY_S = 1.0
#: Events remembered to tell an exact copy of one (a replay) from a new one.
EVENT_MEMORY = 4096

#: message types on keys `agent/<id>/<type>` (the obs also on them: world -> agent)
_AGENT_KEYS = ("obs", "report", "busy", "mission")
#: how far back an anchor's beacon counter is remembered (beyond it, an old number is a copy)
SEQ_WINDOW = 1024


class _Seqs:
    """The beacon counters an anchor's process has sent recently, in bounded memory: the
    highest, and those within SEQ_WINDOW below it (a long run must not keep every one)."""

    def __init__(self) -> None:
        self.top = -1
        self.recent: set[int] = set()

    def take(self, seq: int) -> bool:
        """Whether `seq` is new (and note it); a number seen, or older than the window, is not."""
        if seq in self.recent or seq <= self.top - SEQ_WINDOW:
            return False
        self.recent.add(seq)
        self.top = max(self.top, seq)
        if len(self.recent) > 2 * SEQ_WINDOW:
            self.recent = {x for x in self.recent if x > self.top - SEQ_WINDOW}
        return True


class RecordFilter:
    """The world's rules for one scenario's recording (see the module's docstring)."""

    def __init__(
        self,
        keys: Keys,
        agent_ids: list[str],
        anchor_ids: list[str],
        config: Callable[[], dict[str, Any] | None] | None = None,
    ) -> None:
        self.keys = keys
        self.agent_ids = list(agent_ids)
        self.agents = set(agent_ids)
        self.anchors = set(anchor_ids)
        self._config = config
        self._lock = threading.Lock()
        self._asked = 0.0
        self._warned = False
        self.run: str | None = None
        self.tokens: StepTokens | None = None
        self._last: dict[str, int] = {}  # key -> last step recorded
        self._anchor_pos: dict[str, tuple[float, float]] = {}
        self._anchor_seq: dict[str, _Seqs] = {}
        self._hellos: dict[tuple[str, str], dict[int | None, tuple[Any, ...]]] = {}
        self._events: OrderedDict[tuple[Any, ...], None] = OrderedDict()
        self._result = False

    @classmethod
    def for_session(
        cls, session: Any, keys: Keys, agent_ids: list[str], anchor_ids: list[str]
    ) -> RecordFilter:
        """A filter that asks the world's configuration queryable on `session`."""

        def ask() -> dict[str, Any] | None:
            for reply in session.get(f"{keys.prefix}/world/config", timeout=1.0):
                if reply.ok is None:
                    continue
                try:
                    return decode(reply.ok.payload.to_bytes(), "config")
                except BadMessage as e:
                    log.warning("bad config reply: %s", e)
            return None

        return cls(keys, agent_ids, anchor_ids, ask)

    # -- the run's id and token key -----------------------------------------------------------
    def learn(self, cfg: dict[str, Any]) -> None:
        """Take the run's id and step-token key from the world's configuration."""
        self.run = cfg["run"]
        if cfg.get("tok_key"):
            self.tokens = StepTokens.from_hex(cfg["tok_key"])

    def _known(self) -> bool:
        """Whether the run is known (asked of the world if not, at most every second)."""
        if self.run is not None:
            return True
        if self._config is None:
            return False
        with self._lock:
            if self.run is None and time.monotonic() - self._asked >= CONFIG_RETRY_S:
                self._asked = time.monotonic()
                try:
                    cfg = self._config()
                except Exception as e:  # a closing session
                    log.debug("config query: %s", e)
                    cfg = None
                if cfg is not None:
                    try:
                        self.learn(cfg)
                    except ValueError as e:
                        log.warning("the world's configuration: %s", e)
        if self.run is None and not self._warned:
            self._warned = True
            log.warning("no world configuration: run ids and step tokens are not checked yet")
        return self.run is not None

    def _of_run(self, m: dict[str, Any], tok: bool = True) -> str | None:
        """The run's id and (if `tok`) the step's token, once they are known."""
        if not self._known():
            return None
        if m.get("run", self.run) != self.run:
            return "wrong_run"
        if tok and self.tokens is not None and not self.tokens.ok(m["step"], m.get("tok")):
            return "replayed"
        return None

    def _forward(self, key: str, step: int, same_ok: bool = False) -> str | None:
        """A key's steps go forward (`same_ok`: or stay, e.g. a busy agent's every period)."""
        last = self._last.get(key, -1)
        if step < last or (step == last and not same_ok):
            return "stale_step"
        self._last[key] = step
        return None

    # -- the rules ----------------------------------------------------------------------------
    def sender(self, key: str, m: dict[str, Any]) -> str | None:
        """The stateless part: the key's sender and type, the run and the step's token."""
        pre = self.keys.prefix + "/"
        if not key.startswith(pre):
            return "unexpected_type"
        parts = key[len(pre) :].split("/")
        t = m["type"]
        if parts[0] == "hello" and len(parts) == 3:
            if t != "hello":
                return "unexpected_type"
            role, nid = parts[1], parts[2]
            if m["role"] != role or m["id"] != nid:
                return "wrong_sender"
            if role == "agent" and nid not in self.agents:
                return "unknown_sender"
            if role == "anchor" and nid not in self.anchors:
                return "unknown_sender"
            return None if role in ("agent", "anchor", "world") else "unknown_sender"
        if parts[0] == "anchor" and len(parts) == 3 and parts[2] == "beacon":
            if t != "beacon":
                return "unexpected_type"
            if parts[1] not in self.anchors:
                return "unknown_sender"
            return None if m["id"] == parts[1] else "wrong_sender"
        if parts[0] == "agent" and len(parts) == 3 and parts[2] in _AGENT_KEYS:
            if t != parts[2]:
                return "unexpected_type"
            if parts[1] not in self.agents:
                return "unknown_sender"
            if m["id"] != parts[1]:
                return "wrong_sender"
            if t == "obs" and any(
                ln["tx"] not in (self.anchors if ln["kind"] == "anchor" else self.agents)
                for ln in m["links"]
            ):
                return "unknown_sender"
            return self._of_run(m)
        if parts[0] == "fault" and len(parts) == 3:
            if t != "fault":
                return "unexpected_type"
            known = {"agent": self.agents, "anchor": self.anchors}.get(parts[1], set())
            return None if parts[2] in known else "unknown_sender"
        if parts == ["world", "truth"] and t == "truth":
            if m["ids"] != self.agent_ids or len(m["pos"]) != len(self.agent_ids):
                return "unknown_sender"
            return self._of_run(m)
        if parts == ["world", "event"] and t == "event":
            node = m.get("node", "")
            if node and node not in self.agents and node not in self.anchors:
                return "unknown_sender"
            if self._known() and self.tokens is not None and not self.tokens.event_ok(m):
                return "replayed"
            return None
        if parts == ["world", "result"] and t == "result":
            s = m["summary"]
            if not isinstance(s, dict):
                return "bad_type"
            if not self._known() or s.get("run") != self.run:
                return "wrong_run"
            return None
        return "unexpected_type"

    def admit(self, key: str, m: dict[str, Any]) -> str | None:
        """None if the message is recorded, else why not (a kind, counted by the recorder).
        Called by the recorder's writer thread only (it keeps what was recorded)."""
        why = self.sender(key, m)
        if why is not None:
            return why
        t = m["type"]
        if t in ("obs", "report", "truth", "mission"):
            return self._forward(key, m["step"], same_ok=t == "mission")
        if t == "busy":
            return self._forward(key, m["step"], same_ok=True)
        if t == "beacon":
            aid, pos = m["id"], (m["pos"][0], m["pos"][1])
            first = self._anchor_pos.setdefault(aid, pos)
            if first != pos:
                return "inconsistent_beacon"
            seqs = self._anchor_seq.setdefault(aid, _Seqs())
            return "duplicate" if not seqs.take(m["seq"]) else None
        if t == "hello":
            incs = self._hellos.setdefault((m["role"], m["id"]), {})
            inc = m.get("incarnation")
            what = (m["pid"], m.get("host"), m.get("version"))
            if inc in incs:
                return "duplicate" if incs[inc] == what else "forged_hello"
            if len(incs) < 64:
                incs[inc] = what
            if m["role"] == "anchor":  # a new process counts its beacons from 0 again
                self._anchor_seq.pop(m["id"], None)
            return None
        if t == "event":
            fp = (m["step"], m["kind"], m.get("node"), m.get("t"), repr(m.get("detail")))
            if fp in self._events:
                return "duplicate"
            self._events[fp] = None
            if len(self._events) > EVENT_MEMORY:
                self._events.popitem(last=False)
            return None
        if t == "result":
            if self._result:
                return "duplicate"
            self._result = True
        return None
