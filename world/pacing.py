"""The world's side of the mission steps (`world.mission`) and their pacing: lockstep (a
step when every report is in, or its deadline) or realtime (a step a tick, at `rate`);
pauses, stops and faults between steps."""

from __future__ import annotations

import gc
import time
from typing import Any

import numpy as np

from isapf import neighbourhood
from isapf.observation import LinkFaults, Obs
from isapf.params import initial_variance
from isapf.protocol import encode
from world import brain, links, mission
from world.messages import ObsBytes, ObsLists, beacons_of, truth_message
from world.result import note_reached


class WorldSteps:
    """`mission.Steps` over processes: one mission (B = 1), the agents on the network.

    `w` is the world node (its presence, control, faults, publishers and record)."""

    def __init__(self, w: Any) -> None:
        self.w = w
        self.period = 1.0 / w.wopts.rate if w.wopts.mode == "realtime" else None
        self.next_tick = time.monotonic()
        #: realtime's first step waits for the swarm (its first messages set up the routes,
        #: a burst of work for router and nodes); the tick clock starts when it is answered
        self.handshake = self.period is not None
        # K-bounded agents: observe on link lists (work growing with the links; the same
        # messages, so the same bits), else the dense arrays with their noise drawn ahead
        na = len(w.scen.agents)
        self.links = neighbourhood.bounded(w.opts.neighbours, na) and w.opts.estimator != "joint"
        self.dense_anchors = (
            neighbourhood.local_anchor_slots(w.scen.anchor_positions(), w.scen.params) == 0
            if self.links
            else True
        )
        self.rss_next = (0, None if self.links else brain.rss_noise(w.wcfg, 0))
        self.motion: np.ndarray | None = None
        self.beacons: brain.Beacons | None = None
        self.obs_bytes: ObsBytes | None = None
        self.expected: set[str] = set()
        self.out: set[str] = set()
        self.back: Any = ()
        self.dropped: set[str] = set()
        self.truth_msg = b""
        self.crb = 0.0
        #: the posterior CRB's covariance (Tichavsky's recursion, as the in-process engine)
        self.pcrb_P = brain.pcrb_prior(
            w.wcfg, (1,), len(w.agents), initial_variance(w.scen.params, w.opts)
        )

    def begin(self, t: int) -> bool:
        w = self.w
        w.t = t
        w.apply_commands()
        if w.control.paused.is_set():
            while w.control.paused.is_set() and not w.should_stop():
                w.drain(0.05)
                w.apply_commands()
            self.next_tick = time.monotonic()  # the clock restarts after a pause
        if self.period is not None and self.next_tick + self.period < time.monotonic():
            # the world fell behind its rate: skip ahead rather than burst through steps
            w.events.counts["tick_overrun"] += 1
            self.next_tick = time.monotonic()
        if w.should_stop():
            w.event("stopped")
            return False
        return True

    def faults(self, t: int) -> LinkFaults | None:
        w = self.w
        starts, ends = w.faults.transitions(t)
        for f in starts:
            w.holds.starting(f)
            w.fault_runner.start(f, w.t, w.drain, w.should_stop)
            w.holds.started(f)
        for f in ends:
            w.fault_runner.end(f)
            w.holds.ended(f)
        w.holds.hold_anchors(w.drain, w.should_stop)
        self.beacons, fresh = beacons_of(w.presence, w.faults, w.scen, t, w.opts)
        alive = w.holds.alive_mask(w.presence.alive_mask())
        return w.faults.link_faults(t, alive, w.holds.fresh(fresh))  # type: ignore[no-any-return]

    def observe(self, t: int, truth: np.ndarray, cuts: LinkFaults | None) -> Obs:
        w = self.w
        assert self.beacons is not None
        if self.links:
            return links.observe_links(
                w.wcfg,
                t,
                truth,
                self.beacons,
                with_truth=w.opts.positions == "true",
                dense_anchors=self.dense_anchors,
                faults=cuts,
            )
        return brain.observe(
            w.wcfg,
            t,
            truth,
            self.beacons,
            with_truth=w.opts.positions == "true",
            faults=cuts,
            noise=self.rss_next[1] if self.rss_next[0] == t else None,
        )

    def send(self, t: int, obs: Obs) -> None:
        w = self.w
        assert self.beacons is not None
        L = ObsLists.of(obs, self.beacons, w.scen)
        self.obs_bytes = obs_bytes = ObsBytes(L, t, w.run_id, w.tokens(t))
        self.expected = set()
        # lockstep faults: the plan says who is out, whose report is lost, who is due back
        self.out, self.back, self.dropped = out, back, dropped = (
            w.holds.out(),
            w.holds.returning,
            w.holds.dropped(),
        )
        for s in w.agents.values():
            if s.id in out:
                continue  # no observation, not waited for
            if (s.alive and s.joined) or s.id in back:
                w.obs_pub[s.id].put(obs_bytes(s.index))
                s.resend = False
                if s.responsive and s.id not in back and s.id not in dropped:
                    self.expected.add(s.id)

    def bookkeeping(self, t: int, truth: np.ndarray, obs: Obs) -> None:
        """Off the agents' path: they are computing now."""
        w = self.w
        assert self.beacons is not None
        if t % w.wopts.crb_every == 0:  # (else the last value holds: --crb-every)
            self.crb = float(brain.true_crb(w.wcfg, truth)[0])
        crb = self.crb
        w.record.add(truth[0], crb, self.beacons.agent_pos[0], self.beacons.agent_var[0])
        if self.pcrb_P is not None:
            self.pcrb_P, pcrb = brain.pcrb_update(w.wcfg, self.pcrb_P, truth)
            w.record.pcrb.append(float(pcrb[0]))
        self.truth_msg = encode(
            truth_message(t, list(w.agents), truth, crb, obs, w.run_id, w.tokens(t))
        )
        w.truth_pub.put(self.truth_msg)
        # keyed draws of this step's motion and the next step's RSS, also while they compute
        self.motion = brain.transition_noise(w.wcfg, t)
        if not self.links:
            self.rss_next = (t + 1, brain.rss_noise(w.wcfg, t + 1))

    def collect(self, t: int, truth: np.ndarray) -> mission.Moves:
        w = self.w
        expected = self.expected
        out, back, dropped = self.out, self.back, self.dropped
        planned = out | dropped | set(back)
        if not expected:
            # nobody answers: wait (a step timeout) for the agents that may catch up
            # rather than race to max_steps; with none alive, this paces the world
            expected = {
                s.id for s in w.agents.values() if s.alive and s.joined and s.id not in planned
            }
        obs_bytes, m = self.obs_bytes, self.truth_msg
        assert obs_bytes is not None

        def republish(ids: set[str]) -> None:
            w.truth_pub.put(m)  # the recording may have missed it too
            for aid in sorted(ids):
                w.obs_pub[aid].put(obs_bytes(w.agents[aid].index))

        na = len(w.agents)
        if expected or len(planned) < na:
            reports = w.collector.collect(
                t, expected, self.period, self.next_tick, republish, handshake=self.handshake
            )
        else:
            reports = {}  # every agent is out, lost or due back by the plan: nobody to wait for
        if self.handshake and self.period is not None:
            self.handshake = False
            self.next_tick = time.monotonic() - self.period  # `advance` makes it now
        reports = {a: r for a, r in reports.items() if a not in out and a not in dropped}
        if back:
            w.holds.hold_agents(reports, republish, w.drain, w.should_stop)
        w.fault_runner.end_router_fault(t)
        u = np.zeros((1, na, 2))
        moving = np.zeros((1, na), dtype=bool)
        for aid, r in reports.items():
            s = w.agents[aid]
            note_reached(w.record, aid, s.report, r, truth[0, s.index], w.waypoints[aid])
            s.report, s.last_step = r, t
            u[0, s.index] = r["u"]
            moving[0, s.index] = not r["done"]
        w.last_crb = self.crb
        # (a lockstep mission does not end while a fault is still to end)
        done = w.presence.all_done() and not w.faults.pending()
        return mission.Moves(u, moving, np.array([done]))

    def end(self, t: int, truth: np.ndarray, ended: np.ndarray) -> None:
        pass  # the result is built from the record when the node publishes it

    def advance(
        self, t: int, truth: np.ndarray, moves: mission.Moves, keep: np.ndarray
    ) -> np.ndarray:
        new = brain.transition(self.w.wcfg, t, truth, moves.u, moves.moving, self.motion)
        if self.pcrb_P is not None:
            self.pcrb_P = brain.pcrb_predict(self.w.wcfg, self.pcrb_P, moves.moving)
        if self.period is not None:
            self.next_tick += self.period
        return new


def run_mission(w: Any) -> None:
    """Steps until every agent is done, max_steps, or a stop (`w`: the world node)."""
    truth = brain.true_starts(w.wcfg, w.scen.starts(), w.opts.start_sigma)
    # what start-up made stays: out of the collections, whose full passes (tens of ms once
    # the heap is large) would stall a step; only what the mission adds is walked
    gc.collect()
    gc.freeze()
    w.loop_t0 = time.monotonic()
    w.faults.set_realtime(w.wopts.mode == "realtime")  # fault times: from the start
    steps = WorldSteps(w)  # the tick clock starts here, after the plan's clock
    t = mission.run(steps, truth, w.max_steps)
    w.t = t
    w.event("finished", steps=t, completed=w.presence.all_done())
