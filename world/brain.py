"""The world's brain: ground truth, the radio channel (Eq. 1) and the transition (Eq. 4).

Pure and batched over missions (leading dimensions). Every random draw is keyed by
(seed, step, entity keys) through `isapf.rng`: reciprocal RSS noise by the unordered pair,
transition noise by (agent, axis). Faults enter as masks (`LinkFaults`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from isapf import channel, controller, detmath, fisher, rng
from isapf.observation import LinkFaults, Obs
from isapf.params import Options, Params
from isapf.scenario import Scenario


@dataclass(frozen=True)
class WorldConfig:
    params: Params
    seed: np.ndarray  # (B,) or () uint64-able ints, one per mission
    agent_keys: np.ndarray  # (Na,) uint64
    anchor_keys: np.ndarray  # (Nb,) uint64
    anchors: np.ndarray  # (Nb, 2) true (surveyed) anchor positions
    prior_info: float = Options.prior_info  # the run's Options.prior_info (errata 3)

    @classmethod
    def for_scenario(
        cls, scen: Scenario, seed: np.ndarray | int, opts: Options | None = None
    ) -> WorldConfig:
        return cls(
            params=scen.params,
            seed=np.asarray(seed, dtype=np.uint64),
            agent_keys=scen.agent_keys(),
            anchor_keys=scen.anchor_keys(),
            anchors=scen.anchor_positions(),
            prior_info=(opts or Options()).prior_info,
        )


@dataclass
class Beacons:
    """What each transmitter's beacon says (what receivers get along with the RSS)."""

    anchor_pos: np.ndarray  # (..., Nb, 2) as beaconed by the anchors (may be mis-surveyed)
    agent_pos: np.ndarray  # (..., Na, 2) agents' predicted positions
    agent_var: np.ndarray  # (..., Na)
    agent_info: np.ndarray  # (..., Na, 3) their anchor information [xx, xy, yy]


def seed_shape(cfg: WorldConfig) -> np.ndarray:
    """The seed broadcast against (..., Na, M) key arrays."""
    return cfg.seed[..., None, None]


def rss_noise(cfg: WorldConfig, t: int) -> tuple[np.ndarray, np.ndarray]:
    """Step t's standard-normal RSS noise, agent-anchor (..., Na, Nb) and agent-agent
    (..., Na, Na): keyed draws that do not depend on positions, so the world process can
    draw them ahead, while the agents compute."""
    s = seed_shape(cfg)
    ka, kb = rng.pair_keys(cfg.agent_keys[:, None], cfg.anchor_keys[None, :])
    ga, gb = rng.pair_keys(cfg.agent_keys[:, None], cfg.agent_keys[None, :])
    return rng.normal(s, rng.RSS, t, ka, kb), rng.normal(s, rng.RSS, t, ga, gb)


def measure(
    cfg: WorldConfig,
    t: int,
    truth: np.ndarray,
    faults: LinkFaults | None = None,
    noise: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """RSS samples of every link at the true positions of step t, and which ones are heard.

    `noise`: `rss_noise(cfg, t)` if already drawn. Returns (a_rss (..., Na, Nb), a_heard,
    g_rss (..., Na, Na), g_heard).
    """
    p = cfg.params
    sens = channel.sensitivity(p)
    a_noise, g_noise = rss_noise(cfg, t) if noise is None else noise
    na = truth.shape[-2]
    ra = truth[..., :, None, :] - cfg.anchors
    da = np.sqrt(ra[..., 0] ** 2 + ra[..., 1] ** 2)
    a_rss = channel.sample(np.maximum(da, 1e-3), a_noise, p)
    rg = truth[..., :, None, :] - truth[..., None, :, :]
    dg = np.sqrt(rg[..., 0] ** 2 + rg[..., 1] ** 2)
    g_rss = channel.sample(np.maximum(dg, 1e-3), g_noise, p)
    a_heard = a_rss >= sens
    g_heard = (g_rss >= sens) & ~np.eye(na, dtype=bool)
    if faults is not None:
        if faults.aa_cut is not None:
            a_heard = a_heard & ~faults.aa_cut
        if faults.gg_cut is not None:
            g_heard = g_heard & ~faults.gg_cut
    return a_rss, a_heard, g_rss, g_heard


def observe(
    cfg: WorldConfig,
    t: int,
    truth: np.ndarray,
    beacons: Beacons,
    *,
    with_truth: bool,
    faults: LinkFaults | None = None,
    noise: tuple[np.ndarray, np.ndarray] | None = None,
) -> Obs:
    """Every agent's observation at step t, batched as (..., Na, ...)."""
    a_rss, a_heard, g_rss, g_heard = measure(cfg, t, truth, faults, noise)
    na = truth.shape[-2]
    nb = cfg.anchors.shape[0]
    lead = truth.shape[:-2]
    a_pos = np.broadcast_to(beacons.anchor_pos[..., None, :, :], (*lead, na, nb, 2))
    n_pos = np.broadcast_to(beacons.agent_pos[..., None, :, :], (*lead, na, na, 2))
    n_var = np.broadcast_to(beacons.agent_var[..., None, :], (*lead, na, na))
    n_info = np.broadcast_to(beacons.agent_info[..., None, :, :], (*lead, na, na, 3))
    return Obs(
        step=t,
        a_pos=a_pos,
        a_rss=a_rss,
        a_heard=a_heard,
        n_pos=n_pos,
        n_var=n_var,
        n_info=n_info,
        n_rss=g_rss,
        n_heard=g_heard,
        true_pos=truth if with_truth else None,
    )


def true_starts(cfg: WorldConfig, starts: np.ndarray, sigma: float) -> np.ndarray:
    """`--start-sigma`: each agent's true start, the scenario's `starts` (Na, 2) plus
    sigma times standard normals keyed by (seed, agent, axis): (..., Na, 2) over the seeds.
    sigma 0: the scenario's starts exactly (the agents believe them either way)."""
    out = np.broadcast_to(starts, (*np.shape(cfg.seed), *starts.shape)).copy()
    if sigma > 0.0:
        s = seed_shape(cfg)
        z = rng.normal(s, rng.START, cfg.agent_keys[:, None], np.arange(2)[None, :])
        out = out + sigma * z
    return out


def transition_noise(cfg: WorldConfig, t: int) -> np.ndarray:
    """Step t's standard-normal motion noise (..., Na, 2), keyed by (agent, axis)."""
    s = seed_shape(cfg)
    return rng.normal(s, rng.TRANSITION, t, cfg.agent_keys[:, None], np.arange(2)[None, :])


def transition(
    cfg: WorldConfig,
    t: int,
    truth: np.ndarray,
    u: np.ndarray,
    moving: np.ndarray,
    noise: np.ndarray | None = None,
) -> np.ndarray:
    """Truth at t+1 (Eq. 4). Robots that hold still (done, or no command) do not drift.

    `noise`: `transition_noise(cfg, t)` if already drawn."""
    if noise is None:
        noise = transition_noise(cfg, t)
    new = controller.transition(truth, u, noise, cfg.params.sigma_tr)
    return np.where(moving[..., None], new, truth)


def true_crb(cfg: WorldConfig, truth: np.ndarray) -> np.ndarray:
    """The paper's RMS lower bound sqrt(tr(CRB) / Na) at the true positions (m).

    Up to `fisher.DENSE_CRB_MAX` agents the dense inverse (as it always was); above, per
    mission by strips (`fisher.crb_strips`: the same trace from the links, to round-off).
    """
    na = truth.shape[-2]
    if na > fisher.DENSE_CRB_MAX:
        p = cfg.params
        flat = truth.reshape(-1, na, 2)
        tr = [
            fisher.crb_strips(x, cfg.anchors, p.gamma, p.sens_range, cfg.prior_info) for x in flat
        ]
        return np.sqrt(np.array(tr).reshape(truth.shape[:-2]) / na)
    aa, gg = fisher.link_masks(truth, cfg.anchors, cfg.params.sens_range)
    F = fisher.regularised(
        fisher.assemble(fisher.fim_blocks(truth, cfg.anchors, aa, gg, cfg.params.gamma)),
        cfg.prior_info,
    )
    return np.sqrt(fisher.trace(detmath.inv_spd(F)) / truth.shape[-2])


# -- the posterior CRB (Tichavsky, Muravchik and Nehorai 1998), along the true trajectory -------


#: The posterior CRB is computed up to this many agents (two dense 2Na x 2Na inverses a
#: step on top of the CRB's); above, summaries and rows leave it out.
PCRB_MAX_AGENTS = 16


def pcrb_prior(cfg: WorldConfig, lead: tuple[int, ...], na: int, var0: float) -> np.ndarray | None:
    """The posterior CRB's covariance before step 0's ranges, (..., 2Na, 2Na): the agents'
    prior, var0 / 2 I per agent (`params.initial_variance`). None above PCRB_MAX_AGENTS."""
    if na > PCRB_MAX_AGENTS:
        return None
    return np.broadcast_to(0.5 * var0 * np.eye(2 * na), (*lead, 2 * na, 2 * na)).copy()


def pcrb_update(
    cfg: WorldConfig, P_pred: np.ndarray, truth: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """One measurement step of the recursion: J = P_pred^-1 + F(truth), F the network's
    log-range Fisher information at the true positions (links by sensing range, as the CRB);
    returns (P = J^-1, the RMS bound sqrt(tr P / Na) in m)."""
    aa, gg = fisher.link_masks(truth, cfg.anchors, cfg.params.sens_range)
    F = fisher.assemble(fisher.fim_blocks(truth, cfg.anchors, aa, gg, cfg.params.gamma))
    P = detmath.inv_spd(detmath.inv_spd(P_pred) + F)
    return P, np.sqrt(fisher.trace(P) / truth.shape[-2])


def pcrb_predict(cfg: WorldConfig, P: np.ndarray, moving: np.ndarray) -> np.ndarray:
    """One motion step (Eq. 4, additive noise): P + sigma_tr^2 I on the robots that moved
    ([x..., y...] order); a robot that held still did not drift."""
    q = np.where(moving, cfg.params.sigma_tr * cfg.params.sigma_tr, 0.0)
    q2 = np.concatenate([q, q], axis=-1)
    out = P.copy()
    idx = np.arange(q2.shape[-1])
    out[..., idx, idx] += q2
    return out
