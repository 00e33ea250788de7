"""The agent process: a thin Zenoh shell around `agent.brain`.

It subscribes to its own observations, gets the mission configuration from the world (and,
after a restart, its last reported state: estimate, variance, waypoint), runs one brain step
per observation (`agent.scalar`: the brain's bits in Python floats, 4x faster for one
agent) and publishes its report, which is also its beacon for the next step.

It never works through a queue of stale observations: it answers the newest step it holds.
While it holds an observation it has not answered yet for longer than `busy_s`, a thread
says so (a `busy` message every `busy_s`): a lockstep world waits for a slow agent as long as
it hears that, and takes a silent one for failed at the step deadline.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from agent import brain, scalar
from agent.config import agent_config
from isapf.options import BY_NAME, in_effect
from isapf.params import Options
from isapf.protocol import BadMessage, Rejects, decode, encode
from isapf.scenario import Scenario, from_dict
from isapf.tokens import StepTokens
from isapf.zsession import Inbox, NodeShell

#: how long an agent waits for the world's configuration (the table's join timeout)
JOIN_TIMEOUT: float = BY_NAME["join_timeout"].default


def _slotted(
    links: list[dict[str, Any]],
    anchor_slot: dict[str, int],
    agent_slot: dict[str, int],
    rejects: Rejects | None,
) -> Iterator[tuple[bool, int, dict[str, Any]]]:
    """(is an anchor, its slot, the link) of each link from a known sender; the others are
    counted as `unknown_sender` and left out."""
    for link in links:
        anchor = link["kind"] == "anchor"
        j = (anchor_slot if anchor else agent_slot).get(link["tx"])
        if j is None:
            if rejects is not None:
                kind = "anchor" if anchor else "agent"
                rejects.add(BadMessage("unknown_sender", f"{kind} {link['tx']!r}"))
            continue
        yield anchor, j, link


def obs_from_message(
    msg: dict[str, Any],
    scen: Scenario,
    anchor_slot: dict[str, int],
    agent_slot: dict[str, int],
    rejects: Rejects | None = None,
) -> brain.Obs:
    """An `obs` message -> the brain's slot arrays (leading shape (1,))."""
    na, nb = len(scen.agents), len(scen.anchors)
    a_pos = np.zeros((1, nb, 2))
    a_rss = np.zeros((1, nb))
    a_heard = np.zeros((1, nb), dtype=bool)
    n_pos = np.zeros((1, na, 2))
    n_var = np.zeros((1, na))
    n_info = np.zeros((1, na, 3))
    n_rss = np.zeros((1, na))
    n_heard = np.zeros((1, na), dtype=bool)
    for anchor, j, link in _slotted(msg["links"], anchor_slot, agent_slot, rejects):
        if anchor:
            a_pos[0, j] = link["pos"]
            a_rss[0, j] = link["rss"]
            a_heard[0, j] = True
        else:
            n_pos[0, j] = link["pos"]
            n_var[0, j] = link.get("var", 0.0)
            n_info[0, j] = link.get("info", (0.0, 0.0, 0.0))
            n_rss[0, j] = link["rss"]
            n_heard[0, j] = True
    tp = msg.get("true_pos")
    return brain.Obs(
        step=msg["step"],
        a_pos=a_pos,
        a_rss=a_rss,
        a_heard=a_heard,
        n_pos=n_pos,
        n_var=n_var,
        n_info=n_info,
        n_rss=n_rss,
        n_heard=n_heard,
        true_pos=None if tp is None else np.array([tp], dtype=np.float64),
    )


def lists_from_message(
    msg: dict[str, Any],
    anchor_slot: dict[str, int],
    agent_slot: dict[str, int],
    own: int,
    bounded: bool,
    rejects: Rejects | None = None,
) -> scalar.Lists:
    """An `obs` message -> the scalar step's lists: `scalar.lists_of_obs` of
    `obs_from_message`'s arrays, without the arrays in between (a dozen numpy calls a step,
    which cost an agent process more than the brain's arithmetic; tests/test_scalar.py
    checks the two are equal)."""
    nb = len(anchor_slot)
    a_pos: list[list[float]] = [_ZERO2] * nb
    a_rss = [0.0] * nb
    a_heard = [False] * nb
    heard: dict[int, dict[str, Any]] = {}  # neighbour slot -> its link (a repeat: the last)
    for anchor, j, link in _slotted(msg["links"], anchor_slot, agent_slot, rejects):
        if anchor:
            x, y = link["pos"]
            a_pos[j] = [float(x), float(y)]
            a_rss[j] = float(link["rss"])
            a_heard[j] = True
        else:
            heard[j] = link
    if bounded:
        slots = sorted(j for j in heard if j != own)
        links = [heard[j] for j in slots]
        n_heard = [True] * len(links)
        n_pos = [[float(v) for v in ln["pos"]] for ln in links]
        n_var = [float(ln.get("var", 0.0)) for ln in links]
        n_info = [[float(v) for v in ln.get("info", _ZERO3)] for ln in links]
        n_rss = [float(ln["rss"]) for ln in links]
    else:
        na = len(agent_slot)
        n_heard = [j in heard and j != own for j in range(na)]
        n_pos, n_info, n_var, n_rss = [_ZERO2] * na, [_ZERO3] * na, [0.0] * na, [0.0] * na
        for j, ln in heard.items():
            n_var[j] = float(ln.get("var", 0.0))
            n_rss[j] = float(ln["rss"])
            if n_heard[j]:
                n_pos[j] = [float(v) for v in ln["pos"]]
                n_info[j] = [float(v) for v in ln.get("info", _ZERO3)]
    tp = msg.get("true_pos")
    return scalar.Lists(
        msg["step"],
        a_pos,
        a_rss,
        a_heard,
        n_pos,
        n_var,
        n_info,
        n_rss,
        n_heard,
        None if tp is None else [float(tp[0]), float(tp[1])],
    )


#: An unheard slot's position and information (shared: the step never changes a slot's list).
_ZERO2 = [0.0, 0.0]
_ZERO3 = [0.0, 0.0, 0.0]


def report_from_out(agent_id: str, out: scalar.Out, run: str) -> dict[str, Any]:
    """`report_message` of the scalar step's results (the same message, key for key)."""
    return {
        "type": "report",
        "id": agent_id,
        "step": int(out.step),
        "est": [out.ex, out.ey],
        "var": float(out.var),
        "u": [out.ux, out.uy],
        "wp": int(out.wp),
        "done": bool(out.done),
        "done_step": int(out.done_step),
        "beacon": {
            "pos": [out.ex + out.ux, out.ey + out.uy],
            "var": float(out.beacon_var),
            "info": list(out.info),
        },
        "forces": {"a": list(out.f_a), "r": list(out.f_r), "is": list(out.f_is)},
        "refs": int(out.n_refs),
        "determined": bool(out.determined),
        "run": run,
    }


def _v(a: np.ndarray) -> list[float]:
    return [float(x) for x in a]


def report_message(
    agent_id: str, rep: brain.Report, state: brain.AgentState, run: str
) -> dict[str, Any]:
    """The brain's report (leading shape (1,)) -> a `report` message."""
    return {
        "type": "report",
        "id": agent_id,
        "step": int(rep.step),
        "est": _v(rep.est[0]),
        "var": float(rep.var[0]),
        "u": _v(rep.u[0]),
        "wp": int(rep.wp[0]),
        "done": bool(rep.done[0]),
        "done_step": int(state.done_step[0]),
        "beacon": {
            "pos": _v(rep.beacon_pos[0]),
            "var": float(rep.beacon_var[0]),
            "info": _v(rep.info[0]),
        },
        "forces": {"a": _v(rep.f_a[0]), "r": _v(rep.f_r[0]), "is": _v(rep.f_is[0])},
        **_track_field(state),
        "refs": int(rep.n_refs[0]),
        "determined": bool(rep.determined[0]),
        "run": run,
    }


def _track_field(state: brain.AgentState) -> dict[str, Any]:
    """`--filter ekf`: the filter's covariance [xx, xy, yy] and CUSUM, so that a restarted
    agent goes on with its track (absent otherwise: a plain run's messages are unchanged)."""
    if state.cov is None or state.cusum is None:
        return {}
    c = state.cov[0]
    cov = [float(c[0, 0]), float(c[0, 1]), float(c[1, 1])]
    tr: dict[str, Any] = {"cov": cov, "cusum": float(state.cusum[0])}
    if state.restarts is not None:
        tr["restarts"] = int(state.restarts[0])
    return {"track": tr}


def state_from_report(r: dict[str, Any]) -> brain.AgentState:
    """Recover an agent's estimate and mission progress from its last report (a restart)."""
    cov = cusum = restarts = None
    if "track" in r:
        xx, xy, yy = r["track"]["cov"]
        cov = np.array([[[xx, xy], [xy, yy]]], dtype=np.float64)
        cusum = np.array([r["track"]["cusum"]], dtype=np.float64)
        restarts = np.array([r["track"].get("restarts", 0)], dtype=np.int64)
    return brain.AgentState(
        est=np.array([r["est"]], dtype=np.float64),
        var=np.array([r["var"]], dtype=np.float64),
        wp=np.array([r["wp"]], dtype=np.int64),
        done=np.array([r["done"]], dtype=bool),
        beacon_pos=np.array([r["beacon"]["pos"]], dtype=np.float64),
        beacon_var=np.array([r["beacon"]["var"]], dtype=np.float64),
        done_step=np.array([r.get("done_step", -1)], dtype=np.int64),
        cov=cov,
        cusum=cusum,
        restarts=restarts,
    )


class AgentNode(NodeShell):
    role = "agent"

    def __init__(
        self,
        node_id: str,
        swarm: str,
        connect: list[str],
        *,
        join_timeout: float = JOIN_TIMEOUT,
        **kw: Any,
    ) -> None:
        super().__init__(node_id, swarm, connect, **kw)
        self.inbox = Inbox()
        self.wake_on_stop(self.inbox.wake)
        self.join_timeout = join_timeout
        self.steps = 0
        self._last_report: bytes | None = None
        #: since when (monotonic) it holds an observation it has not answered; None: idle
        self._holding: float | None = None
        self._working = -1  # the step being computed
        self.busy_s = 0.25  # heartbeat period while busy (the world's config may set it)
        self.rate: float | None = None  # realtime tick rate, Hz (a bound on step jumps)
        self._accepted: tuple[int, float] | None = None  # last step taken, and when
        self._verified_step = -1  # the world was seen (asked) at this step
        #: the run's step tokens (from the world's configuration): an obs or a mission whose
        #: token is not its step's is a copy of another step's (a replay), and refused
        self.tokens: StepTokens | None = None
        #: the last mission taken (realtime): its step and waypoints
        self._mission: tuple[int, list[list[float]]] = (-1, [])

    def configure(self, cfg: dict[str, Any]) -> None:
        self.run_id = cfg["run"]
        self.mode = cfg.get("mode", "lockstep")
        self.busy_s = float(cfg.get("busy_s", self.busy_s)) or self.busy_s
        self.rate = float(cfg["rate"]) if self.mode == "realtime" and cfg.get("rate") else None
        if cfg.get("tok_key"):
            try:
                self.tokens = StepTokens.from_hex(cfg["tok_key"])
            except ValueError as e:
                raise SystemExit(f"the world's configuration: {e}") from None
        else:  # a world from before the tokens: steps are checked, replays are not
            self.log.warning("the world sends no step tokens: replayed messages are not told")
        scen = from_dict(cfg["scenario"], where="world/config")
        if "waypoints" in cfg:
            scen = _with_waypoints(scen, self.node_id, cfg["waypoints"])
        self.scen = scen
        if self.node_id not in scen.agent_ids:
            raise SystemExit(
                f"agent id {self.node_id!r} is not in scenario {scen.name} "
                f"(agents: {', '.join(scen.agent_ids)})"
            )
        self.k = scen.agent_ids.index(self.node_id)
        opts = Options.from_dict(cfg["options"])
        configured = {**opts.to_dict(), "z_is": cfg["z_is"], "mode": self.mode}
        self.log.info("configured by the world %s", in_effect(configured))
        self.cfg = agent_config(scen, opts, np.array([cfg["z_is"]]), (1,), np.array([self.k]))
        self.anchor_slot = {a: i for i, a in enumerate(scen.anchor_ids)}
        self.agent_slot = {a: i for i, a in enumerate(scen.agent_ids)}
        resume = cfg.get("resume")
        if resume:
            self.state = state_from_report(resume)
            self.last_step = int(resume["step"])
            self.log.info(
                "recovered at step %d: waypoint %d, estimate %s (var %.3g m^2)",
                self.last_step,
                resume["wp"],
                resume["est"],
                resume["var"],
            )
        else:
            self.state = brain.initial_state(self.cfg, scen.starts()[self.k][None])
            self.last_step = -1
        # the scalar step on lists straight from the messages, where it covers the options
        # (else `scalar.step`, which may defer to the batched brain, on the brain's arrays)
        fast = scalar.supports_config(self.cfg, len(scen.anchors))
        self.mem: scalar.Mem | None = scalar.Mem.of(self.state) if fast else None

    def run(self) -> int:
        assert self.session is not None
        self.subscribe(self.keys.obs(self.node_id), self._on_obs)
        self.subscribe(f"{self.keys.prefix}/agent/{self.node_id}/mission", self.inbox.callback)
        cfg = self.fetch_config(self.join_timeout)
        if cfg is None:
            if self.stop.is_set():
                return 0
            self.log.error("no world answered within %.0f s", self.join_timeout)
            return 3
        self.configure(cfg)
        self.report_pub = self.publisher(self.keys.report(self.node_id))
        self.busy_pub = self.publisher(self.keys.busy(self.node_id))
        threading.Thread(target=self._busy_loop, daemon=True, name="busy").start()
        self.listen_for_faults()
        self.announce()
        self.log.info("agent %s (slot %d) ready", self.node_id, self.k)
        while not self.stop.is_set():
            item = self.inbox.get(0.2)
            if item is None:
                continue
            # keep only the newest observation: older ones are stale (e.g. after a SIGSTOP)
            newest: dict[str, Any] | None = None
            while item is not None:
                newest = self._take(item, newest)
                item = self.inbox.get(0)
            if newest is not None:
                self._step(newest)
        return 0

    def _take(self, item: tuple[str, bytes], newest: dict[str, Any] | None):
        key, payload = item
        try:
            m = decode(payload, ("obs", "mission"))
        except BadMessage as e:
            self.rejects.add(e, key)
            return newest
        if m["id"] != self.node_id:
            self.rejects.add(BadMessage("wrong_sender", f"{m['type']} for {m['id']!r}"), key)
            return newest
        if m["type"] == "obs" and m.get("run") != self.run_id:
            self.rejects.add(BadMessage("wrong_run", f"run={m.get('run')!r}"), key)
            return newest
        if self.tokens is not None and not self.tokens.ok(m["step"], m.get("tok")):
            self.rejects.add(BadMessage("replayed", f"{m['type']} of step {m['step']}"), key)
            return newest
        if m["type"] == "mission":
            if self.mode != "realtime":  # a lockstep world never changes a mission: forged
                self.rejects.add(BadMessage("unexpected_type", "mission in a lockstep run"), key)
            elif m["step"] < self._mission[0] or (m["step"], m["waypoints"]) == self._mission:
                # an older one, or the last one again: a copy
                self.rejects.add(BadMessage("stale_step", f"mission of step {m['step']}"), key)
            else:
                self._mission = (m["step"], m["waypoints"])
                self._new_waypoints(m["waypoints"])
            return newest
        if m["step"] == self.last_step and self._last_report is not None:
            # the world sent this step again (its router restarted): send the same report
            self.report_pub.put(self._last_report, step=self.last_step)
            return newest
        if m["step"] <= self.last_step:
            self.rejects.add(BadMessage("stale_step", f"step {m['step']} <= {self.last_step}"), key)
            return newest
        if newest is None or m["step"] > newest["step"]:
            if m["step"] > self.last_step + 1 and not self._jump_ok(m["step"]):
                # a jump (we missed steps) is only taken if the world really is there
                self.rejects.add(BadMessage("unverified_step", f"step {m['step']}"), key)
                return newest
            return m
        return newest

    def _on_obs(self, sample: Any) -> None:
        if self._holding is None:
            self._holding = time.monotonic()
        self.inbox.callback(sample)

    def _busy_loop(self) -> None:
        """Say `busy` every `busy_s` while an observation waits for its answer (a slow step:
        CPU contention, the `slow` fault); a stopped or dead process says nothing."""
        while not self.stop.wait(self.busy_s):
            since = self._holding
            if since is None or time.monotonic() - since < self.busy_s:
                continue
            step = max(self._working, self.last_step + 1)
            msg = {"type": "busy", "id": self.node_id, "step": step, "run": self.run_id}
            if self.tokens is not None:
                msg["tok"] = self.tokens(step)
            try:
                self.busy_pub.put(encode(msg))
            except Exception as e:  # the session may be closing
                self.log.debug("busy: %s", e)

    def _jump_ok(self, step: int) -> bool:
        """Whether a step ahead of the next one is the world's: within what its tick rate
        allows since the last step taken (realtime), else asked of the world (a forged obs
        far ahead would make the agent drop the real ones as stale)."""
        if step <= self._verified_step or self.tokens is not None:
            return True  # (a step's token is the world's: `_take` checked it)
        if self.rate is not None and self._accepted is not None:
            s0, t0 = self._accepted
            if step <= s0 + (time.monotonic() - t0) * self.rate + 2:
                return True
        if self._world_is_at(step):
            self._verified_step = step
            return True
        return False

    def _world_is_at(self, step: int) -> bool:
        """Whether the world's status (asked, not read off the wire) is at `step` or on."""
        if self.session is None:
            return False
        try:
            for reply in self.session.get(f"{self.keys.prefix}/ctl/status", timeout=1.0):
                if reply.ok is not None:
                    st = json.loads(reply.ok.payload.to_bytes())
                    if isinstance(st.get("step"), int) and st["step"] >= step:
                        return True
        except Exception as e:
            self.log.debug("status query: %s", e)
        return False

    def _step(self, m: dict[str, Any]) -> None:
        self._working = m["step"]
        self._accepted = (m["step"], time.monotonic())
        if self._holding is None:  # (the callback may have seen it set by the last step)
            self._holding = self._accepted[1]
        slow = self.net.slow_s(m["step"]) if self.net.running else 0.0
        if slow > 0.0:  # the `slow` fault: this step's computing takes longer
            self.stop.wait(slow)
        if self.mem is not None:
            lists = lists_from_message(
                m, self.anchor_slot, self.agent_slot, self.k, self.cfg.bounded, self.rejects
            )
            out = scalar.advance(self.cfg, self.mem, lists)
            self.mem = out.mem()
            msg = report_from_out(self.node_id, out, self.run_id)
        else:
            obs = obs_from_message(m, self.scen, self.anchor_slot, self.agent_slot, self.rejects)
            self.state, rep = scalar.step(self.cfg, self.state, obs)
            msg = report_message(self.node_id, rep, self.state, self.run_id)
        self.last_step = m["step"]
        if "tok" in m:  # the world takes a report only with its step's token
            msg["tok"] = m["tok"]
        msg["incarnation"] = self.incarnation  # ... and only from the process it knows
        dropped = self.rejects.field(self.incarnation)
        if dropped is not None:  # the world adds them up (summary.json: malformed_by_node)
            msg["malformed"] = dropped
        self._last_report = encode(msg)
        self.report_pub.put(self._last_report, step=self.last_step)
        self.steps += 1
        # answered: idle, unless a newer observation came meanwhile (taken next turn)
        self._holding = None if self.inbox.q.empty() else time.monotonic()

    def _new_waypoints(self, wps: list[list[float]]) -> None:
        from dataclasses import replace

        self.scen = _with_waypoints(self.scen, self.node_id, wps)
        w = np.array(wps, dtype=np.float64)[None]
        self.cfg = replace(self.cfg, waypoints=w, n_wp=np.array([len(wps)]))
        if self.mem is not None:
            self.mem = replace(self.mem, wp=0, done=False, done_step=-1)
        st = self.state
        self.state = replace(
            st,
            wp=np.zeros_like(st.wp),
            done=np.zeros_like(st.done),
            done_step=np.full_like(st.done_step, -1),
        )
        self.log.info("new waypoints: %s", wps)


def _with_waypoints(scen: Scenario, agent_id: str, wps: list[list[float]]) -> Scenario:
    from dataclasses import replace

    agents = tuple(
        replace(a, waypoints=tuple((float(x), float(y)) for x, y in wps)) if a.id == agent_id else a
        for a in scen.agents
    )
    return replace(scen, agents=agents)
