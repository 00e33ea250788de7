"""Run metrics shared by both engines: Monte-Carlo RMSE along a mission (Fig. 3d).

"rmse" is sqrt(E||p - p_hat||^2 / Na) from `samples` estimates at each step's true positions:
fresh keyed RSS draws, the same estimator the agents run, the same references (anchors at
their positions, neighbours at the beacons the world handed out at that step).
"""

from __future__ import annotations

import numpy as np

from isapf import channel, fisher, rng
from isapf.estimators import wls_joint, wls_single
from isapf.params import Options
from isapf.scenario import Scenario


def mc_rmse(
    scen: Scenario,
    opts: Options,
    seed: int,
    truth: np.ndarray,
    beacon_pos: np.ndarray,
    beacon_var: np.ndarray,
    *,
    samples: int = 100,
    chunk: int = 64,
) -> np.ndarray:
    """RMSE (T,) in metres; truth/beacon_pos (T, Na, 2), beacon_var (T, Na)."""
    p = scen.params
    T, na = truth.shape[:2]
    anchors = scen.anchor_positions()
    nb = anchors.shape[0]
    ak, bk = scen.agent_keys(), scen.anchor_keys()
    k1, k2 = rng.pair_keys(ak[:, None], bk[None, :])
    g1, g2 = rng.pair_keys(ak[:, None], ak[None, :])
    sens = channel.sensitivity(p)
    eye = np.eye(na, dtype=bool)
    s_idx = np.arange(samples)
    out = np.zeros(T)
    for t0 in range(0, T, chunk):
        ts = np.arange(t0, min(T, t0 + chunk))
        tr = truth[ts][:, None]  # (c, 1, Na, 2)
        tt = ts[:, None, None, None]
        ss = s_idx[None, :, None, None]
        da = np.sqrt(((tr[..., :, None, :] - anchors) ** 2).sum(-1))  # (c,1,Na,Nb)
        a_rss = channel.sample(
            np.maximum(da, 1e-3), rng.normal(seed, rng.MONTE_CARLO, tt, ss, k1, k2), p
        )
        dg = np.sqrt(((tr[..., :, None, :] - tr[..., None, :, :]) ** 2).sum(-1))
        g_rss = channel.sample(
            np.maximum(dg, 1e-3), rng.normal(seed, rng.MONTE_CARLO, tt, ss, g1, g2), p
        )
        a_heard = a_rss >= sens
        g_heard = (g_rss >= sens) & ~eye
        bp = np.broadcast_to(beacon_pos[ts][:, None], (len(ts), samples, na, 2))
        bv = np.broadcast_to(beacon_var[ts][:, None], (len(ts), samples, na))
        if opts.estimator == "joint":
            est, _ = wls_joint(
                anchors,
                channel.distance(a_rss, p),
                a_heard,
                channel.distance(g_rss, p),
                g_heard,
                bp,
                bv,
                p.range_sd_factor,
                weights=opts.weights,
                iters=opts.gn_iters,
            )
        else:
            lead = (len(ts), samples, na)
            ref_pos = np.concatenate(
                [
                    np.broadcast_to(anchors, (*lead, nb, 2)),
                    np.broadcast_to(bp[..., None, :, :], (*lead, na, 2)),
                ],
                axis=-2,
            )
            ref_var = np.concatenate(
                [np.zeros((*lead, nb)), np.broadcast_to(bv[..., None, :], (*lead, na))], axis=-1
            )
            mask = np.concatenate([a_heard, g_heard], axis=-1)
            d_hat = channel.distance(np.concatenate([a_rss, g_rss], axis=-1), p)
            est = wls_single(
                ref_pos,
                ref_var,
                d_hat,
                mask,
                bp,
                bv,
                p.range_sd_factor,
                weights=opts.weights,
                iters=opts.gn_iters,
            ).pos
        err2 = ((est - tr) ** 2).sum(-1).sum(-1)  # (c, S)
        out[ts] = np.sqrt(err2.mean(axis=1) / na)
    return out


def is_angles(scen: Scenario, opts: Options, record: dict[str, np.ndarray], truth: np.ndarray):
    """Per agent-step where the IS force acts and a neighbour is heard: the angle (degrees)
    between the force the agent used and minus the exact network CRB gradient at the true
    positions with the step's heard links (the full network the agents' local networks are
    parts of; REPRODUCTION.md section 7, a neighbour's information one step late)."""
    p, anchors = scen.params, scen.anchor_positions()
    out = []
    for t in range(len(record["f_is"])):
        aa = record["a_heard"][t]
        gg = record["n_heard"][t] & record["n_heard"][t].T
        Fb = fisher.fim_blocks(truth[t], anchors, aa, gg, p.gamma)
        Finv = fisher.inv_spd(fisher.regularised(fisher.assemble(Fb), opts.prior_info))
        g = fisher.gradient(truth[t], anchors, aa, gg, Finv, p.gamma, "exact", "network")
        for k in range(len(scen.agents)):
            f = record["f_is"][t, k]
            if record["done"][t, k] or not np.any(f) or not record["n_heard"][t, k].any():
                continue
            c = -g[k] @ f / (np.linalg.norm(g[k]) * np.linalg.norm(f))
            out.append(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
    return np.array(out)
