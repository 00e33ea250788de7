"""The world's mission loop and its pacing: lockstep (a step when every report is in, or its
deadline) or realtime (a step a tick, at `rate`); pauses, stops, faults between steps."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from isapf.protocol import encode
from world import brain
from world.messages import ObsLists, beacons_of, obs_message, truth_message
from world.result import note_reached


def run_mission(w: Any) -> None:
    """Steps until every agent is done, max_steps, or a stop (`w`: the world node)."""
    na = len(w.agents)
    truth = w.scen.starts()[None].copy()
    w.loop_t0 = time.monotonic()
    w.faults.set_realtime(w.wopts.mode == "realtime")  # fault times: from the start
    period = 1.0 / w.wopts.rate if w.wopts.mode == "realtime" else None
    next_tick = time.monotonic()
    t = 0
    rss_next = (0, brain.rss_noise(w.wcfg, 0))  # (step, its RSS noise)
    while True:
        w.t = t
        w.apply_commands()
        if w.control.paused.is_set():
            while w.control.paused.is_set() and not w.should_stop():
                w.drain(0.05)
                w.apply_commands()
            next_tick = time.monotonic()  # the clock restarts after a pause
        if period is not None and next_tick + period < time.monotonic():
            # the world fell behind its rate: skip ahead rather than burst through steps
            w.events.counts["tick_overrun"] += 1
            next_tick = time.monotonic()
        if w.should_stop():
            w.event("stopped")
            break
        starts, ends = w.faults.transitions(t)
        for f in starts:
            w.holds.starting(f)
            w.fault_runner.start(f, w.t, w.drain, w.should_stop)
            w.holds.started(f)
        for f in ends:
            w.fault_runner.end(f)
            w.holds.ended(f)
        w.holds.hold_anchors(w.drain, w.should_stop)
        beacons, fresh = beacons_of(w.presence, w.faults, w.scen, t)
        alive = w.holds.alive_mask(w.presence.alive_mask())
        lf = w.faults.link_faults(t, alive, w.holds.fresh(fresh))
        obs = brain.observe(
            w.wcfg,
            t,
            truth,
            beacons,
            with_truth=w.opts.positions == "true",
            faults=lf,
            noise=rss_next[1] if rss_next[0] == t else None,
        )
        lists = ObsLists.of(obs, beacons, w.scen)
        expected = set()
        # lockstep faults: the plan says who is out, whose report is lost, who is due back
        out, back, dropped = w.holds.out(), w.holds.returning, w.holds.dropped()
        for s in w.agents.values():
            if s.id in out:
                continue  # no observation, not waited for
            if (s.alive and s.joined) or s.id in back:
                w.obs_pub[s.id].put(encode(obs_message(lists, s.index, t, w.run_id)))
                s.resend = False
                if s.responsive and s.id not in back and s.id not in dropped:
                    expected.add(s.id)
        # the agents are computing now: the ground-truth bookkeeping is off their path
        crb = float(brain.true_crb(w.wcfg, truth)[0])
        w.record.truth.append(truth[0].copy())
        w.record.crb.append(crb)
        w.record.beacon_pos.append(beacons.agent_pos[0].copy())
        w.record.beacon_var.append(beacons.agent_var[0].copy())
        truth_msg = encode(truth_message(t, list(w.agents), truth, crb, obs))
        w.truth_pub.put(truth_msg)
        # keyed draws of this step's motion and the next step's RSS, also while they compute
        motion = brain.transition_noise(w.wcfg, t)
        rss_next = (t + 1, brain.rss_noise(w.wcfg, t + 1))
        planned = out | dropped | set(back)
        if not expected:
            # nobody answers: wait (a step timeout) for the agents that may catch up
            # rather than race to max_steps; with none alive, this paces the world
            expected = {
                s.id for s in w.agents.values() if s.alive and s.joined and s.id not in planned
            }

        def republish(ids: set[str], lists: ObsLists = lists, t: int = t, m=truth_msg) -> None:
            w.truth_pub.put(m)  # the recording may have missed it too
            for aid in sorted(ids):
                k = w.agents[aid].index
                w.obs_pub[aid].put(encode(obs_message(lists, k, t, w.run_id)))

        if expected or len(planned) < na:
            reports = w.collector.collect(t, expected, period, next_tick, republish)
        else:
            reports = {}  # every agent is out, lost or due back by the plan: nobody to wait for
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
        w.last_crb = crb
        if t >= w.max_steps or (w.presence.all_done() and not w.faults.pending()):
            break  # (a lockstep mission does not end while a fault is still to end)
        truth = brain.transition(w.wcfg, t, truth, u, moving, motion)
        t += 1
        if period is not None:
            next_tick += period
    w.t = t
    w.event("finished", steps=t, completed=w.presence.all_done())
