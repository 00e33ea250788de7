"""The world's radio on link lists: what `brain.observe` computes, for the links that can
be heard only (`isapf.neighbourhood.hearing_range`), so that its work grows with the links.

The keyed draws are the dense ones (keyed by the link, not by its index), the arithmetic is
the same element by element, and a bounded brain does not depend on which unheard columns
an observation holds: a bounded mission gives the dense path's bits (tests).
"""

from __future__ import annotations

import numpy as np

from isapf import channel, rng
from isapf.neighbourhood import cross_within, hearing_range, row_positions
from isapf.observation import LinkFaults, Obs
from world.brain import Beacons, WorldConfig


def observe_links(
    cfg: WorldConfig,
    t: int,
    truth: np.ndarray,
    beacons: Beacons,
    *,
    with_truth: bool,
    dense_anchors: bool,
    faults: LinkFaults | None = None,
) -> Obs:
    """Every agent's observation at step t as link lists (`Obs.n_slot`, `Obs.a_slot`);
    `faults` cuts links as `world.brain.measure` does (its masks, read at the links)."""
    p = cfg.params
    r = hearing_range(p)
    sens = channel.sensitivity(p)
    B, na = truth.shape[:2]
    seeds = np.asarray(cfg.seed, dtype=np.uint64).reshape(-1)
    per_b = []
    for b in range(B):
        x = truth[b]
        # directed links (i hears j), sorted by (i, j): the draw is keyed by the unordered
        # pair and the distance is symmetric, so both directions get the same sample
        rows, cols = cross_within(x, x, r)
        keep = rows != cols
        rows, cols = rows[keep], cols[keep]
        ka, kb = rng.pair_keys(cfg.agent_keys[rows], cfg.agent_keys[cols])
        z = rng.normal(seeds[b], rng.RSS, t, ka, kb)
        rg = x[rows] - x[cols]
        dg = np.sqrt(rg[:, 0] ** 2 + rg[:, 1] ** 2)
        rss = channel.sample(np.maximum(dg, 1e-3), z, p)
        pos, counts = row_positions(rows, na)
        a = None
        if not dense_anchors:
            ia, ja = cross_within(x, cfg.anchors, r)
            k1, k2 = rng.pair_keys(cfg.agent_keys[ia], cfg.anchor_keys[ja])
            za = rng.normal(seeds[b], rng.RSS, t, k1, k2)
            ra = x[ia] - cfg.anchors[ja]
            da = np.sqrt(ra[:, 0] ** 2 + ra[:, 1] ** 2)
            a_rss = channel.sample(np.maximum(da, 1e-3), za, p)
            pa, ca = row_positions(ia, na)
            a = (pa, ca, (ia, ja, a_rss))
        per_b.append(((pos, counts, rows, cols, rss), a))
    M = max(1, max(int(e[0][1].max(initial=0)) for e in per_b))
    n_slot = np.full((B, na, M), -1, dtype=np.int64)
    n_rss = np.zeros((B, na, M))
    for b, ((pos, _, rows, cols, rss), _) in enumerate(per_b):
        n_slot[b, rows, pos] = cols
        n_rss[b, rows, pos] = rss
    n_heard = (n_slot >= 0) & (n_rss >= sens)
    safe = np.maximum(n_slot, 0)
    bi = np.arange(B)[:, None, None]
    ii = np.arange(na)[None, :, None]
    if faults is not None and faults.gg_cut is not None:
        gg = np.broadcast_to(faults.gg_cut, (B, na, na))
        n_heard = n_heard & ~gg[bi, ii, safe]
    aa = None
    if faults is not None and faults.aa_cut is not None:
        aa = np.broadcast_to(faults.aa_cut, (B, na, cfg.anchors.shape[0]))
    live = (n_slot >= 0)[..., None]
    n_pos = np.where(live, beacons.agent_pos[bi, safe], 0.0)
    n_var = np.where(n_slot >= 0, beacons.agent_var[bi, safe], 0.0)
    n_info = np.where(live, beacons.agent_info[bi, safe], 0.0)
    if dense_anchors:
        s = cfg.seed[..., None, None]
        k1, k2 = rng.pair_keys(cfg.agent_keys[:, None], cfg.anchor_keys[None, :])
        ra = truth[..., :, None, :] - cfg.anchors
        da = np.sqrt(ra[..., 0] ** 2 + ra[..., 1] ** 2)
        a_rss_d = channel.sample(np.maximum(da, 1e-3), rng.normal(s, rng.RSS, t, k1, k2), p)
        nb = cfg.anchors.shape[0]
        a_pos = np.broadcast_to(beacons.anchor_pos[..., None, :, :], (B, na, nb, 2))
        a_heard_d = a_rss_d >= sens
        if aa is not None:
            a_heard_d = a_heard_d & ~aa
        return Obs(
            step=t,
            a_pos=a_pos,
            a_rss=a_rss_d,
            a_heard=a_heard_d,
            n_pos=n_pos,
            n_var=n_var,
            n_info=n_info,
            n_rss=n_rss,
            n_heard=n_heard,
            true_pos=truth if with_truth else None,
            n_slot=n_slot,
        )
    Ma = max(1, max(int(e[1][1].max(initial=0)) for e in per_b if e[1] is not None))
    a_slot = np.full((B, na, Ma), -1, dtype=np.int64)
    a_rss = np.zeros((B, na, Ma))
    for b, (_, a) in enumerate(per_b):
        assert a is not None
        pos, _, (rows, cols, rss) = a
        a_slot[b, rows, pos] = cols
        a_rss[b, rows, pos] = rss
    a_heard = (a_slot >= 0) & (a_rss >= sens)
    if aa is not None:
        a_heard = a_heard & ~aa[bi, ii, np.maximum(a_slot, 0)]
    a_pos = np.where((a_slot >= 0)[..., None], beacons.anchor_pos[bi, np.maximum(a_slot, 0)], 0.0)
    return Obs(
        step=t,
        a_pos=a_pos,
        a_rss=a_rss,
        a_heard=a_heard,
        n_pos=n_pos,
        n_var=n_var,
        n_info=n_info,
        n_rss=n_rss,
        n_heard=n_heard,
        true_pos=truth if with_truth else None,
        n_slot=n_slot,
        a_slot=a_slot,
    )
