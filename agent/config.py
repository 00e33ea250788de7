"""An agent's configuration from the scenario, as both engines build it (the processes for
their own slot, the in-process engine for every slot of a batch)."""

from __future__ import annotations

import numpy as np

from agent.brain import AgentConfig
from isapf import neighbourhood
from isapf.params import Options
from isapf.scenario import Scenario


def agent_config(
    scen: Scenario, opts: Options, z_is: np.ndarray, lead: tuple[int, ...], own: np.ndarray
) -> AgentConfig:
    """Agent configs for slots `own` (broadcast to `lead`), as the processes build them."""
    wps, n_wp = scen.waypoints_padded()
    obst, radii = scen.obstacle_arrays()
    k = opts.neighbours
    na = len(scen.agents)
    slots = 0
    if neighbourhood.bounded(k, na):
        slots = neighbourhood.local_anchor_slots(scen.anchor_positions(), scen.params)
    return AgentConfig(
        params=scen.params,
        options=opts,
        own=np.broadcast_to(own, lead).copy(),
        n_agents=len(scen.agents),
        waypoints=np.broadcast_to(wps[own], (*lead, *wps.shape[1:])).copy(),
        n_wp=np.broadcast_to(n_wp[own], lead).copy(),
        obstacles=obst,
        radii=radii,
        z_is=np.broadcast_to(z_is, lead).astype(np.float64).copy(),
        neighbours=k,
        anchor_slots=slots,
    )
