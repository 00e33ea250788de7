"""The in-process engine: the world and agent brains wired directly, batched over missions.

One call runs B missions of a scenario (one seed and one z_is each) in lockstep as arrays of
shape (B, Na, ...). Finished missions are compacted out. Each mission's result is the same,
bit for bit, as that mission run alone, or run over processes (the brains are the same code).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from agent import brain as agent_brain
from agent.config import agent_config
from isapf import channel, fault_emulation
from isapf.digest import truth_digest
from isapf.estimators import wls_joint
from isapf.faults import FaultPlan
from isapf.params import Options, initial_variance
from isapf.scenario import Scenario
from world import brain as world_brain
from world import links as world_links
from world import mission


@dataclass
class MissionResult:
    """What one mission produced (summary statistics, truth, and optionally the full record)."""

    index: int
    seed: int
    z_is: float
    steps: int
    completed: bool
    truth: np.ndarray  # (steps+1, Na, 2)
    crb: np.ndarray  # (steps+1,) RMS CRB at the true positions, m
    agent_steps: np.ndarray  # (Na,)
    agent_completed: np.ndarray  # (Na,)
    waypoints_reached: np.ndarray  # (Na,)
    path_length: np.ndarray  # (Na,)
    final_error: np.ndarray  # (Na,)
    record: dict[str, np.ndarray] | None = None
    events: list[dict[str, Any]] | None = None
    #: (Na, W) the true distance to each waypoint at the step it was declared reached (NaN
    #: where it was not): what "reached" meant under the estimate's uncertainty
    reach_error: np.ndarray | None = None
    #: (Na,) RMS of the estimate's true error over the mission's steps (what the agent
    #: actually knew, not the Monte-Carlo RMSE of fresh estimates)
    est_rms: np.ndarray | None = None
    #: (Na,) times the tracking filter restarted from the step's fix (--filter ekf; 0 else)
    filter_restarts: np.ndarray | None = None
    #: (steps+1,) the posterior CRB (Tichavsky's recursion along the true trajectory, from
    #: the agents' prior), RMS m; None above fisher.DENSE_CRB_MAX agents
    pcrb: np.ndarray | None = None

    @property
    def truth_digest(self) -> str:
        return truth_digest(self.truth)


#: Per-step fields kept for a full record (single runs): report attributes ...
RECORD_FIELDS = (
    "info",
    "est",
    "var",
    "u",
    "f_a",
    "f_r",
    "f_is",
    "wp",
    "done",
    "beacon_pos",
    "beacon_var",
    "n_refs",
    "determined",
)
#: ... and observation attributes (what the recording's obs messages are made of).
OBS_RECORD_FIELDS = ("a_heard", "n_heard", "n_pos", "n_var", "n_info", "a_rss", "n_rss", "a_pos")


@dataclass
class _Batch:
    """The live state of the missions still running (rows), mapped to mission indices."""

    rows: np.ndarray  # (b,) mission index of each row
    truth: np.ndarray  # (b, Na, 2)
    state: agent_brain.AgentState
    beacons: world_brain.Beacons
    cfg: agent_brain.AgentConfig
    wcfg: world_brain.WorldConfig
    path: np.ndarray  # (b, Na)
    reach: np.ndarray  # (b, Na, W) true distance to waypoint w when reached, NaN before
    err2: np.ndarray  # (b, Na) sum over steps of |est - truth|^2
    #: (b, 2Na, 2Na) the posterior CRB's covariance: before this step's ranges, and after
    #: them from bookkeeping to advance (None: too many agents)
    pcrb_P: np.ndarray | None = None

    def take(self, keep: np.ndarray) -> _Batch:
        """The rows in `keep` (per-mission arrays only; shared arrays stay as they are)."""
        st = self.state
        return _Batch(
            rows=self.rows[keep],
            truth=self.truth[keep],
            state=agent_brain.AgentState(
                **{k: None if v is None else v[keep] for k, v in vars(st).items()}  # type: ignore[arg-type]
            ),
            beacons=world_brain.Beacons(**{k: v[keep] for k, v in vars(self.beacons).items()}),
            cfg=replace(
                self.cfg,
                own=self.cfg.own[keep],
                waypoints=self.cfg.waypoints[keep],
                n_wp=self.cfg.n_wp[keep],
                z_is=self.cfg.z_is[keep],
            ),
            wcfg=replace(self.wcfg, seed=self.wcfg.seed[keep]),
            path=self.path[keep],
            reach=self.reach[keep],
            err2=self.err2[keep],
            pcrb_P=None if self.pcrb_P is None else self.pcrb_P[keep],
        )


def simulate(
    scen: Scenario,
    opts: Options,
    seeds: Sequence[int],
    z_is: Sequence[float],
    *,
    record: bool = False,
    on_done: Callable[[MissionResult], None] | None = None,
    faults: FaultPlan | None = None,
    on_observe: Callable[[agent_brain.Obs, agent_brain.AgentState], None] | None = None,
    links: bool | None = None,
    crb_every: int = 1,
) -> list[MissionResult]:
    """Run len(seeds) missions in one batch; `on_done` is called as each one finishes.

    `on_observe(obs, state)`: called with what the agents' brain step is given, every step
    (the batched arrays; e.g. to replay one agent's inputs through `agent.scalar`).

    `faults`: a lockstep fault plan, applied as the world process applies it: radio faults
    on the channel, process and network faults in steps (`isapf.fault_emulation`); one
    mission at a time (its keyed draws use the mission's seed).

    `links`: observe on link lists (`world.links`, work growing with the links, same bits);
    default: when K bounds the local networks and neither faults nor a record need the
    dense arrays. `crb_every`: the network CRB at every k-th step only (the others hold
    the last value; the result's `crb_every` says which).
    """
    p = scen.params
    B = len(seeds)
    if len(z_is) != B:
        raise ValueError("seeds and z_is must have the same length")
    if faults is not None:
        fault_emulation.check(faults)
        if B != 1:
            raise ValueError("faults: one mission at a time")
        faults.seed = int(seeds[0])
    na = len(scen.agents)
    seeds_a = np.array([int(s) for s in seeds], dtype=np.uint64)
    zis_a = np.asarray(z_is, dtype=np.float64)
    believed = np.broadcast_to(scen.starts(), (B, na, 2)).copy()
    lead = (B, na)
    cfg = agent_config(scen, opts, zis_a[:, None], lead, np.arange(na))
    wcfg = world_brain.WorldConfig.for_scenario(scen, seeds_a, opts)
    starts = world_brain.true_starts(wcfg, scen.starts(), opts.start_sigma)
    if links is None:
        links = cfg.bounded and faults is None and not record and opts.estimator != "joint"
    elif links and not cfg.bounded:
        raise ValueError("links=True needs a bounded local network (neighbours = K < N-1)")
    if crb_every < 1:
        raise ValueError(f"crb_every={crb_every}: must be >= 1")
    state = agent_brain.initial_state(cfg, believed)
    beacons = world_brain.Beacons(
        anchor_pos=np.broadcast_to(scen.anchor_positions(), (B, len(scen.anchors), 2)).copy(),
        agent_pos=state.beacon_pos.copy(),
        agent_var=state.beacon_var.copy(),
        agent_info=np.zeros((B, na, 3)),
    )
    n_w = cfg.waypoints.shape[-2]
    reach0 = np.full((B, na, n_w), np.nan)
    batch = _Batch(
        np.arange(B),
        starts,
        state,
        beacons,
        cfg,
        wcfg,
        np.zeros((B, na)),
        reach0,
        np.zeros((B, na)),
        world_brain.pcrb_prior(wcfg, (B,), na, initial_variance(p, opts)),
    )

    view = fault_emulation.WorldView.start(state, beacons.agent_info) if faults else None
    steps = _InProcess(
        scen,
        opts,
        batch,
        seeds=seeds,
        zis=zis_a,
        record=record,
        on_done=on_done,
        faults=faults,
        on_observe=on_observe,
        links=links,
        crb_every=crb_every,
        view=view,
    )
    mission.run(steps, starts, p.max_steps)
    return [r for r in steps.results if r is not None]


class _InProcess:
    """`world.mission.Steps` in process: B missions at once, the agents' brains called
    directly, the missions that end compacted out of the batch."""

    def __init__(
        self,
        scen: Scenario,
        opts: Options,
        batch: _Batch,
        *,
        seeds: Sequence[int],
        zis: np.ndarray,
        record: bool,
        on_done: Callable[[MissionResult], None] | None,
        faults: FaultPlan | None,
        on_observe: Callable[[agent_brain.Obs, agent_brain.AgentState], None] | None,
        links: bool,
        crb_every: int,
        view: fault_emulation.WorldView | None,
    ) -> None:
        B, na = batch.truth.shape[:2]
        self.scen, self.opts, self.batch = scen, opts, batch
        self.seeds, self.zis = seeds, zis
        self.T = T = scen.params.max_steps + 1
        self.truth_buf = np.zeros((T, B, na, 2))
        self.crb_buf = np.zeros((T, B))
        self.pcrb_buf = np.zeros((T, B))
        self.rec: dict[str, np.ndarray] | None = {} if record else None
        self.results: list[MissionResult | None] = [None] * B
        self.events: list[dict[str, Any]] = []
        self.on_done, self.plan, self.on_observe = on_done, faults, on_observe
        self.links, self.crb_every = links, crb_every
        self.with_truth = opts.positions == "true"
        self.obs: agent_brain.Obs | None = None
        self.rep: agent_brain.Report | None = None
        self.view = view
        self.ag_in: np.ndarray | None = None  # the agents not out by a fault, this step

    def begin(self, t: int) -> bool:
        return True  # nothing comes between the steps of a batch

    def faults(self, t: int) -> world_brain.LinkFaults | None:
        if self.plan is None:
            return None
        assert self.view is not None
        cuts, self.ag_in = _apply_faults(
            self.plan, t, self.batch, self.scen, self.events, self.view
        )
        return cuts

    def observe(
        self, t: int, truth: np.ndarray, cuts: world_brain.LinkFaults | None
    ) -> agent_brain.Obs:
        batch, opts = self.batch, self.opts
        if self.links:
            obs = world_links.observe_links(
                batch.wcfg,
                t,
                truth,
                batch.beacons,
                with_truth=self.with_truth,
                dense_anchors=batch.cfg.anchor_slots == 0,
            )
        else:
            obs = world_brain.observe(
                batch.wcfg, t, truth, batch.beacons, with_truth=self.with_truth, faults=cuts
            )
        if opts.estimator == "joint" and not self.with_truth:
            obs = _joint_override(self.scen, obs, batch)
        if opts.neighbour_info == "current":
            obs = _current_info(obs, batch)
        return obs

    def send(self, t: int, obs: agent_brain.Obs) -> None:
        self.obs = obs
        if self.on_observe is not None:
            self.on_observe(obs, self.batch.state)

    def bookkeeping(self, t: int, truth: np.ndarray, obs: agent_brain.Obs) -> None:
        rows = self.batch.rows
        self.truth_buf[t, rows] = truth
        if t % self.crb_every == 0:
            self.crb_buf[t, rows] = world_brain.true_crb(self.batch.wcfg, truth)
        else:
            self.crb_buf[t, rows] = self.crb_buf[t - 1, rows]
        if self.batch.pcrb_P is not None:
            self.batch.pcrb_P, self.pcrb_buf[t, rows] = world_brain.pcrb_update(
                self.batch.wcfg, self.batch.pcrb_P, truth
            )

    def collect(self, t: int, truth: np.ndarray) -> mission.Moves:
        batch, obs, plan = self.batch, self.obs, self.plan
        assert obs is not None
        before = batch.state
        prev_wp = batch.state.wp
        batch.state, rep = agent_brain.step(batch.cfg, batch.state, obs)
        moving = ~rep.done
        B = len(self.results)
        if self.rec is not None:
            _record(self.rec, self.T, B, t, batch.rows, rep, obs)
        if plan is not None:
            assert self.view is not None and self.ag_in is not None
            rx = fault_emulation.received(plan, self.scen, t, self.ag_in, self.events)
            batch.state, rep, moving = fault_emulation.after_step(
                t, before, batch.state, rep, self.ag_in, rx, self.view
            )
            if self.rec is not None:
                _record_flags(self.rec, self.T, B, t, batch.rows, self.ag_in, rx)
        self.rep = rep
        _note_reached(batch, prev_wp, batch.state.wp)
        batch.err2 = batch.err2 + ((rep.est - truth) ** 2).sum(axis=-1)
        done = rep.done.all(axis=-1)
        if plan is not None and plan.pending():
            done = np.zeros_like(done)  # a mission does not end while a fault runs
        return mission.Moves(rep.u, moving, np.asarray(done))

    def end(self, t: int, truth: np.ndarray, ended: np.ndarray) -> None:
        batch, rep = self.batch, self.rep
        assert rep is not None
        for i in np.flatnonzero(ended):
            m = int(batch.rows[i])
            res = _result(
                m,
                self.seeds[m],
                float(self.zis[m]),
                t,
                self.truth_buf[: t + 1, m],
                self.crb_buf[: t + 1, m],
                None if batch.pcrb_P is None else self.pcrb_buf[: t + 1, m],
                batch,
                rep,
                int(i),
                self.rec,
            )
            if self.plan is not None:
                res.events = list(self.events)
            self.results[m] = res
            if self.on_done is not None:
                self.on_done(res)

    def advance(
        self, t: int, truth: np.ndarray, moves: mission.Moves, keep: np.ndarray
    ) -> np.ndarray:
        """Every row moves (rows are independent), then the ended ones are dropped."""
        batch, rep = self.batch, self.rep
        assert rep is not None
        new_truth = world_brain.transition(batch.wcfg, t, truth, moves.u, moves.moving)
        step_len = np.sqrt(((new_truth - truth) ** 2).sum(axis=-1))
        batch.truth = new_truth
        batch.path = batch.path + step_len
        if batch.pcrb_P is not None:
            batch.pcrb_P = world_brain.pcrb_predict(batch.wcfg, batch.pcrb_P, moves.moving)
        batch.beacons = world_brain.Beacons(
            anchor_pos=batch.beacons.anchor_pos,
            agent_pos=rep.beacon_pos,
            agent_var=rep.beacon_var,
            agent_info=rep.info,
        )
        if not keep.all():
            self.batch = batch = batch.take(np.asarray(keep))
        return batch.truth


def _note_reached(batch: _Batch, prev_wp: np.ndarray, wp: np.ndarray) -> None:
    """Where an agent declared waypoint prev_wp reached this step, its true distance to it."""
    hit = wp > prev_wp
    if not hit.any():
        return
    wps = batch.cfg.waypoints  # (b, Na, W, 2)
    onehot = np.arange(wps.shape[-2]) == prev_wp[..., None]  # (b, Na, W)
    d = np.sqrt(((batch.truth[..., None, :] - wps) ** 2).sum(axis=-1))  # (b, Na, W)
    batch.reach = np.where(hit[..., None] & onehot, d, batch.reach)


def _apply_faults(
    plan: FaultPlan,
    t: int,
    batch: _Batch,
    scen: Scenario,
    events: list[dict[str, Any]],
    view: fault_emulation.WorldView,
) -> tuple[world_brain.LinkFaults | None, np.ndarray]:
    """This step's faults, in the world process's order: transitions (events), anchor
    beacons (mis-surveyed offsets), then the link masks (nodes out by a fault are silent, and
    so is an agent whose last report the world heard is not of the step before). Returns the
    masks and which agents are in (not out)."""
    starts, ends = plan.transitions(t)
    for f in starts:
        if f.kind == "router_restart":  # the world holds the step: over at the same step
            plan.end_now(f.id, t)
            ends.append(f)
    events.extend(fault_emulation.transition_events(t, starts, ends))
    base = scen.anchor_positions()[None]
    batch.beacons.anchor_pos = np.broadcast_to(
        plan.anchor_positions(t, base), batch.beacons.anchor_pos.shape
    ).copy()
    ag_in, an_in = fault_emulation.out_masks(plan, scen, t)
    return plan.link_faults(t, (ag_in, an_in), view.fresh(t)), ag_in


def _current_info(obs: agent_brain.Obs, batch: _Batch) -> agent_brain.Obs:
    """`--neighbour-info current`: each neighbour's anchor information recomputed with this
    step's heard anchors at its beacon (where the swarm knows it to be), instead of what it
    reported with last step's links at last step's estimate (a distributed swarm's view)."""
    info = agent_brain.anchor_information(
        batch.beacons.agent_pos, obs.a_pos, obs.a_heard, batch.cfg.params.gamma
    )  # (b, Na, 3): agent j's information from the anchors it hears now
    return replace(obs, n_info=np.broadcast_to(info[..., None, :, :], obs.n_info.shape))


def _joint_override(scen: Scenario, obs: agent_brain.Obs, batch: _Batch) -> agent_brain.Obs:
    """The paper's joint estimator (Eq. 3): all agents of a mission solved together."""
    p = scen.params
    d_aa = channel.distance(obs.a_rss, p)
    d_gg = channel.distance(obs.n_rss, p)
    P, var = wls_joint(
        batch.wcfg.anchors,
        d_aa,
        obs.a_heard,
        d_gg,
        obs.n_heard,
        batch.state.beacon_pos,
        batch.state.beacon_var,
        p.range_sd_factor,
        weights=batch.cfg.options.weights,
        iters=batch.cfg.options.gn_iters,
    )
    return replace(obs, est_override=(P, var))


def _record(
    rec: dict[str, np.ndarray],
    T: int,
    B: int,
    t: int,
    rows: np.ndarray,
    rep: agent_brain.Report,
    obs: agent_brain.Obs,
) -> None:
    """Store step t of the report's RECORD_FIELDS and the observation's OBS_RECORD_FIELDS."""
    fields = [(name, np.asarray(getattr(rep, name))) for name in RECORD_FIELDS]
    if rep.cov is not None:  # --filter ekf: the estimate's covariance
        fields.append(("cov", rep.cov))
    if rep.reset is not None:  # --filter ekf: where it restarted from the fix
        fields.append(("reset", rep.reset))
    fields += [(name, getattr(obs, name)) for name in OBS_RECORD_FIELDS]
    for name, v in fields:
        if name not in rec:
            rec[name] = np.zeros((T, B, *v.shape[1:]), dtype=v.dtype)
        rec[name][t, rows] = v


def _record_flags(
    rec: dict[str, np.ndarray],
    T: int,
    B: int,
    t: int,
    rows: np.ndarray,
    ag_in: np.ndarray,
    rx: np.ndarray,
) -> None:
    """Which agents the world sent an observation (`sent`) and heard a report from (`rx`)."""
    for name, v in (("sent", ag_in), ("rx", rx)):
        if name not in rec:
            rec[name] = np.ones((T, B, len(v)), dtype=bool)
        rec[name][t, rows] = v


def _result(
    m: int,
    seed: int,
    zis: float,
    t: int,
    truth: np.ndarray,
    crb: np.ndarray,
    pcrb: np.ndarray | None,
    batch: _Batch,
    rep: agent_brain.Report,
    i: int,
    rec: dict[str, np.ndarray] | None,
) -> MissionResult:
    done = rep.done[i]
    st = batch.state
    agent_steps = np.where(done, st.done_step[i], t)
    final_err = np.sqrt(((rep.est[i] - batch.truth[i]) ** 2).sum(axis=-1))
    record = None
    if rec is not None:
        record = {k: v[: t + 1, m].copy() for k, v in rec.items()}
    return MissionResult(
        index=m,
        seed=int(seed),
        z_is=zis,
        steps=t,
        completed=bool(done.all()),
        truth=truth.copy(),
        crb=crb.copy(),
        pcrb=None if pcrb is None else pcrb.copy(),
        agent_steps=agent_steps.astype(np.int64),
        agent_completed=done.copy(),
        waypoints_reached=np.minimum(rep.wp[i], batch.cfg.n_wp[i]).astype(np.int64),
        path_length=batch.path[i].copy(),
        final_error=final_err,
        record=record,
        reach_error=batch.reach[i].copy(),
        est_rms=np.sqrt(batch.err2[i] / (t + 1)),
        filter_restarts=(
            np.zeros(len(done), dtype=np.int64) if st.restarts is None else st.restarts[i].copy()
        ),
    )
