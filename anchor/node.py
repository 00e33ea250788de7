"""The anchor process: beacons its surveyed position at a rate (a thin Zenoh shell)."""

from __future__ import annotations

from typing import Any

from isapf.options import BY_NAME
from isapf.protocol import MSG_BEACON, encode
from isapf.zsession import NodeShell


class AnchorNode(NodeShell):
    role = "anchor"

    def __init__(
        self,
        node_id: str,
        swarm: str,
        connect: list[str],
        *,
        pos: tuple[float, float] | None = None,
        rate: float = 5.0,
        join_timeout: float = BY_NAME["join_timeout"].default,
        **kw: Any,
    ) -> None:
        super().__init__(node_id, swarm, connect, **kw)
        self.pos = pos
        self.rate = rate
        self.join_timeout = join_timeout
        self.seq = 0

    def surveyed_position(self) -> tuple[float, float] | None:
        """--pos if given, else the scenario's position for this id (from the world)."""
        if self.pos is not None:
            return self.pos
        cfg = self.fetch_config(self.join_timeout)
        if cfg is None:
            return None
        for a in cfg["scenario"].get("anchors", []):
            if a.get("id") == self.node_id:
                return float(a["pos"][0]), float(a["pos"][1])
        raise SystemExit(f"anchor id {self.node_id!r} is not in the world's scenario")

    def beacon(self) -> None:
        msg: dict[str, Any] = {
            "type": "beacon",
            "id": self.node_id,
            "pos": list(self.pos or ()),
            "seq": self.seq,
        }
        dropped = self.rejects.field(self.incarnation)
        if dropped is not None:  # the world adds them up (summary.json: malformed_by_node)
            msg["malformed"] = dropped
        self.pub.put(encode(msg), step=self.seq, message=MSG_BEACON)
        self.seq += 1

    def run(self) -> int:
        self.pos = self.surveyed_position()
        if self.pos is None:
            return 0 if self.stop.is_set() else 3
        key = self.keys.beacon(self.node_id)
        self.pub = self.publisher(key)
        self.listen_for_faults()
        self.announce()
        self.log.info("anchor %s at %s, beaconing at %.1f Hz", self.node_id, self.pos, self.rate)
        period = 1.0 / self.rate
        while not self.stop.is_set():
            self.beacon()
            self.stop.wait(period)
        return 0
