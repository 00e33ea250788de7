"""What the world sends each step: every agent's `obs` (the links it hears, with the
transmitters' beacons) and the `truth`; and the beacons as the brain takes them."""

from __future__ import annotations

import functools
import struct
from dataclasses import dataclass
from itertools import compress
from typing import Any

import msgpack
import numpy as np

from isapf.faults import FaultPlan
from isapf.params import Options, initial_variance
from isapf.protocol import VERSION
from isapf.scenario import Scenario
from world import brain
from world.presence import Presence
from world.state import AgentSlot


@dataclass
class ObsLists:
    """One step's observations and beacons as Python lists, built once for all the agents'
    messages (indexing numpy arrays element by element was most of the world's time at 32
    agents). tolist() gives the same floats that float() of each element gives."""

    anchor_ids: list[str]
    agent_ids: list[str]
    a_heard: list[list[bool]]
    a_rss: list[list[float]]
    a_pos: list[list[float]]
    n_heard: list[list[bool]]
    n_rss: list[list[float]]
    g_pos: list[list[float]]
    g_var: list[float]
    g_info: list[list[float]]
    true_pos: list[list[float]] | None
    #: link lists (`world.links`): row k's transmitters by slot; None: the dense arrays'
    n_slot: list[list[int]] | None = None
    a_slot: list[list[int]] | None = None

    @classmethod
    def of(cls, obs: Any, beacons: brain.Beacons, scen: Scenario) -> ObsLists:
        return cls(
            anchor_ids=[a.id for a in scen.anchors],
            agent_ids=[g.id for g in scen.agents],
            a_heard=obs.a_heard[0].tolist(),
            a_rss=obs.a_rss[0].tolist(),
            a_pos=beacons.anchor_pos[0].tolist(),
            n_heard=obs.n_heard[0].tolist(),
            n_rss=obs.n_rss[0].tolist(),
            g_pos=beacons.agent_pos[0].tolist(),
            g_var=beacons.agent_var[0].tolist(),
            g_info=beacons.agent_info[0].tolist(),
            true_pos=None if obs.true_pos is None else obs.true_pos[0].tolist(),
            n_slot=None if obs.n_slot is None else obs.n_slot[0].tolist(),
            a_slot=None if obs.a_slot is None else obs.a_slot[0].tolist(),
        )


def config_message(
    scen: Scenario,
    opts: Options,
    *,
    run_id: str,
    z_is: float,
    mode: str,
    step: int,
    waypoints: list[list[float]] | None = None,
    slot: AgentSlot | None = None,
    rate: float | None = None,
    busy_s: float | None = None,
    tok_key: str | None = None,
) -> dict[str, Any]:
    """What a node needs to run: scenario, options, z_is, and (on a restart) the agent's last
    reported state, so that it recovers its estimate and mission progress. Never the seed:
    with it a node could rebuild every agent's noise, and the truth (isapf/keyed.py)."""
    msg: dict[str, Any] = {
        "type": "config",
        "run": run_id,
        "scenario": scen.to_dict(),
        "options": opts.to_dict(),
        "z_is": z_is,
        "mode": mode,
        "step": int(step),
    }
    if rate is not None:  # realtime: bounds how far ahead of the last a genuine step can be
        msg["rate"] = float(rate)
    if busy_s is not None:  # how often a slow agent says it is still computing
        msg["busy_s"] = float(busy_s)
    if tok_key is not None:  # the step tokens' key (isapf/tokens.py): tells replays apart
        msg["tok_key"] = tok_key
    if slot is not None:
        msg["waypoints"] = waypoints
        if slot.report is not None:
            msg["resume"] = slot.report
    return msg


def obs_message(L: ObsLists, k: int, t: int, run_id: str, tok: int | None = None) -> dict[str, Any]:
    """Agent k's `obs` message: every link it hears, with the transmitter's beacon (anchors,
    then agents, each in index order: link lists hold their rows sorted by index). The world
    sends `ObsBytes`' packing of it; this is the message's readable definition, which
    tests/test_world_messages.py holds `ObsBytes` to, byte for byte."""
    links: list[dict[str, Any]] = []
    a_tx = L.a_slot[k] if L.a_slot is not None else range(len(L.a_heard[k]))
    for m, heard in enumerate(L.a_heard[k]):
        if heard:
            j = a_tx[m]
            links.append(
                {
                    "tx": L.anchor_ids[j],
                    "kind": "anchor",
                    "rss": L.a_rss[k][m],
                    "pos": L.a_pos[j],
                }
            )
    n_tx = L.n_slot[k] if L.n_slot is not None else range(len(L.n_heard[k]))
    for m, heard in enumerate(L.n_heard[k]):
        if heard:
            j = n_tx[m]
            links.append(
                {
                    "tx": L.agent_ids[j],
                    "kind": "agent",
                    "rss": L.n_rss[k][m],
                    "pos": L.g_pos[j],
                    "var": L.g_var[j],
                    "info": L.g_info[j],
                }
            )
    msg: dict[str, Any] = {
        "type": "obs",
        "id": L.agent_ids[k],
        "step": t,
        "links": links,
        "run": run_id,
    }
    if tok is not None:
        msg["tok"] = tok
    if L.true_pos is not None:
        msg["true_pos"] = L.true_pos[k]
    return msg


_F64 = struct.Struct(">d").pack


def _packed(*values: Any) -> bytes:
    """The msgpack of each value, one after the other."""
    return b"".join(msgpack.packb(v) for v in values)


@functools.lru_cache(maxsize=1 << 14)
def _link_head(tx: str, kind: str) -> bytes:
    """A link map up to its rss value's 8 bytes: the map header, tx, kind, "rss" and 0xcb
    (the same for every step: cached)."""
    size = 4 if kind == "anchor" else 6
    return msgpack.Packer().pack_map_header(size) + _packed("tx", tx, "kind", kind, "rss") + b"\xcb"


_POS, _VAR, _INFO, _TRUE_POS = map(msgpack.packb, ("pos", "var", "info", "true_pos"))


class ObsBytes:
    """Step t's `obs` payloads, byte for byte `encode(obs_message(L, k, t, run_id))`, from
    msgpack pieces packed once a step: each transmitter's link map but its rss (an anchor's
    {tx, kind, rss, pos}, an agent's {tx, kind, rss, pos, var, info}), joined around each
    receiver's rss (a float: 0xcb and its 8 big-endian bytes). Building the dicts and packing
    them were a notable part of the world's step. One thread's: it keeps a msgpack Packer
    (packb's, use_bin_type=True, made once rather than a call)."""

    def __init__(self, L: ObsLists, t: int, run_id: str, tok: int | None = None) -> None:
        self.L = L
        self.packer = packer = msgpack.Packer()
        pk = packer.pack
        self.a_pre = [_link_head(i, "anchor") for i in L.anchor_ids]
        self.a_suf = [_POS + pk(p) for p in L.a_pos]
        self.g_pre = [_link_head(i, "agent") for i in L.agent_ids]
        self.g_suf = [
            _POS + pk(p) + _VAR + pk(v) + _INFO + pk(f)
            for p, v, f in zip(L.g_pos, L.g_var, L.g_info)
        ]
        keys = (6 if L.true_pos is None else 7) + (tok is not None)
        self.head = packer.pack_map_header(keys) + _packed("v", VERSION, "type", "obs", "id")
        self.step = _packed("step", t, "links")
        self.run = _packed("run", run_id) + (b"" if tok is None else _packed("tok", tok))

    def __call__(self, k: int) -> bytes:
        """Agent k's payload (links in `obs_message`'s order: anchors, then agents)."""
        L, packer = self.L, self.packer
        out = [self.head, packer.pack(L.agent_ids[k]), self.step, b""]
        a_tx = L.a_slot[k] if L.a_slot is not None else range(len(L.a_heard[k]))
        pre, suf = self.a_pre, self.a_suf
        for j, r in compress(zip(a_tx, L.a_rss[k]), L.a_heard[k]):
            out += (pre[j], _F64(r), suf[j])
        n_tx = L.n_slot[k] if L.n_slot is not None else range(len(L.n_heard[k]))
        pre, suf = self.g_pre, self.g_suf
        for j, r in compress(zip(n_tx, L.n_rss[k]), L.n_heard[k]):
            out += (pre[j], _F64(r), suf[j])
        out[3] = packer.pack_array_header((len(out) - 4) // 3)
        out.append(self.run)
        if L.true_pos is not None:
            out += (_TRUE_POS, packer.pack(L.true_pos[k]))
        return b"".join(out)


def truth_message(
    t: int,
    ids: list[str],
    truth: np.ndarray,
    crb: float,
    obs: Any,
    run_id: str | None = None,
    tok: int | None = None,
) -> dict[str, Any]:
    """The step's ground truth for observers (the recorder), with the run and the step's
    token, by which the recorder tells it from a replayed copy."""
    msg = {
        "type": "truth",
        "step": t,
        "ids": ids,
        "pos": truth[0].tolist(),
        "crb": crb,
        "links": int(obs.a_heard.sum() + obs.n_heard.sum()),
    }
    if run_id is not None:
        msg["run"] = run_id
    if tok is not None:
        msg["tok"] = tok
    return msg


def beacons_of(
    presence: Presence, faults: FaultPlan, scen: Scenario, t: int, opts: Options | None = None
) -> tuple[brain.Beacons, np.ndarray]:
    """The beacons as the nodes last sent them (anchors' positions after the plan's offsets;
    an agent's from its last report, or its start) and which agents' are of the last step."""
    na = len(presence.agents)
    nb = len(presence.anchors)
    apos = np.zeros((1, nb, 2))
    for a in presence.anchors.values():
        apos[0, a.index] = a.pos if a.pos is not None else (0.0, 0.0)
    apos = faults.anchor_positions(t, apos)
    pos = np.zeros((1, na, 2))
    var = np.zeros((1, na))
    info = np.zeros((1, na, 3))
    fresh = np.zeros(na, dtype=bool)
    starts = scen.starts()
    v0 = initial_variance(scen.params, opts or Options())
    for s in presence.agents.values():
        r = s.report
        if r is None:
            pos[0, s.index], var[0, s.index] = starts[s.index], v0
            fresh[s.index] = t == 0 and s.alive
        else:
            b = r["beacon"]
            pos[0, s.index], var[0, s.index], info[0, s.index] = b["pos"], b["var"], b["info"]
            fresh[s.index] = s.alive and s.last_step == t - 1
    return brain.Beacons(apos, pos, var, info), fresh
