"""Run metrics shared by both engines: Monte-Carlo RMSE along a mission (Fig. 3d).

"rmse" is sqrt(E||p - p_hat||^2 / Na) from `samples` estimates at each step's true positions:
fresh keyed RSS draws, the same estimator the agents run, the same references (anchors at
their positions, neighbours at the beacons the world handed out at that step).
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace

import numpy as np

from isapf import channel, detmath, fisher, neighbourhood, rng
from isapf.estimators import wls_joint, wls_single
from isapf.params import Options, Params
from isapf.scenario import Scenario

log = logging.getLogger("isapf.metrics")

#: Below this many estimates (steps x samples x agents) the RMSE is computed in this process;
#: above, its steps are shared among worker processes (the mission is over: its cores are free).
PARALLEL_MIN = 2_000_000


@dataclass(frozen=True)
class _Steps:
    """What `mc_rmse` estimates: steps first, first + 1, ... of a mission (truth[0] is step
    first: the index its draws are keyed by)."""

    scen: Scenario
    opts: Options
    seed: int
    truth: np.ndarray  # (T, Na, 2)
    beacon_pos: np.ndarray  # (T, Na, 2)
    beacon_var: np.ndarray  # (T, Na)
    samples: int
    budget: int
    first: int = 0

    def part(self, lo: int, hi: int) -> _Steps:
        """Steps lo..hi-1 of these (indices into truth), keyed as they are here."""
        sl = slice(lo, hi)
        return replace(
            self,
            truth=self.truth[sl],
            beacon_pos=self.beacon_pos[sl],
            beacon_var=self.beacon_var[sl],
            first=self.first + lo,
        )


def mc_rmse(
    scen: Scenario,
    opts: Options,
    seed: int,
    truth: np.ndarray,
    beacon_pos: np.ndarray,
    beacon_var: np.ndarray,
    *,
    samples: int = 100,
    budget: int = 1 << 21,
    on_steps: Callable[[int], None] | None = None,
    jobs: int | None = None,
) -> np.ndarray:
    """RMSE (T,) in metres; truth/beacon_pos (T, Na, 2), beacon_var (T, Na).

    A bounded local network (`neighbours = K`) is estimated as its agents do it
    (`_mc_rmse_local`); otherwise on the dense arrays, in chunks of steps of at most about
    `budget` agent-reference elements (each element's estimate is independent of its batch).
    `on_steps(n)` is told after each n steps done (a progress bar). `jobs`: worker processes
    (spawned, never forked: Zenoh may be loaded) sharing the steps; None = every core when
    there are at least `PARALLEL_MIN` estimates. Each step's draws are keyed by its index,
    so the result does not depend on how the steps are shared.
    """
    T, na = truth.shape[:2]
    if jobs is None:
        jobs = min(_cores(), 4) if T * samples * na >= PARALLEL_MIN else 1
    job = _Steps(scen, opts, seed, truth, beacon_pos, beacon_var, samples, budget)
    if jobs <= 1 or T < 2:
        return _mc_rmse_steps(job, on_steps)
    try:
        return _mc_rmse_shared(job, on_steps, jobs)
    except Exception as e:  # no workers here (a sandbox, a broken pool): in this process
        log.warning("rmse workers failed (%s): computing in this process", e)
        return _mc_rmse_steps(job, on_steps)


def _cores() -> int:
    """The cores this process may run on (its affinity mask, a container's limit)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return os.cpu_count() or 1


def _mc_rmse_shared(job: _Steps, on_steps: Callable[[int], None] | None, jobs: int) -> np.ndarray:
    """`mc_rmse`'s steps in shares, on `jobs` spawned worker processes."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    T = job.truth.shape[0]
    out = np.zeros(T)
    parts = [p for p in np.array_split(np.arange(T), min(T, 8 * jobs)) if p.size]
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
        futs = {
            pool.submit(_mc_rmse_steps, job.part(int(ix[0]), int(ix[-1]) + 1), None): ix
            for ix in parts
        }
        for f in as_completed(futs):
            ix = futs[f]
            out[ix] = f.result()
            if on_steps is not None:
                on_steps(len(ix))
    return out


def _mc_rmse_steps(job: _Steps, on_steps: Callable[[int], None] | None) -> np.ndarray:
    """`mc_rmse` of `job`'s steps in this process."""
    scen, opts, seed, samples = job.scen, job.opts, job.seed, job.samples
    truth, beacon_pos, beacon_var, first = job.truth, job.beacon_pos, job.beacon_var, job.first
    p = scen.params
    T, na = truth.shape[:2]
    anchors = scen.anchor_positions()
    nb = anchors.shape[0]
    if neighbourhood.bounded(opts.neighbours, na) and opts.estimator != "joint":
        return _mc_rmse_local(job, on_steps)
    chunk = max(1, job.budget // max(1, samples * na * (na + nb)))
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
        tt = (first + ts)[:, None, None, None]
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
        if on_steps is not None:
            on_steps(len(ts))
    return out


def mission_rmse(
    scen: Scenario,
    opts: Options,
    seed: int,
    truth: np.ndarray,
    beacon_pos: np.ndarray,
    beacon_var: np.ndarray,
    *,
    samples: int,
    progress: bool,
) -> np.ndarray | None:
    """A run summary's RMSE, with its bar: None when `samples` is 0, there is no step, or
    Ctrl-C stops it (the mission is over; its summary and plots are still written)."""
    if samples <= 0 or len(truth) == 0:
        return None
    try:
        with rmse_bar(len(truth), samples, show=progress) as tick:
            return mc_rmse(
                scen, opts, seed, truth, beacon_pos, beacon_var, samples=samples, on_steps=tick
            )
    except KeyboardInterrupt:
        log.warning("the RMSE was interrupted: the summary has none (--rmse-samples 0 skips it)")
        return None


@contextmanager
def rmse_bar(steps: int, samples: int, *, show: bool) -> Iterator[Callable[[int], None] | None]:
    """A progress bar on stderr for `mc_rmse` (its `on_steps`), or None when not shown."""
    if not show:
        yield None
        return
    from tqdm import tqdm

    desc = f"rmse ({samples} samples)"
    every = 0.2 if sys.stderr.isatty() else 10.0  # a log gets a line every 10 s, not 5 a second
    with tqdm(
        total=steps, desc=desc, unit="step", file=sys.stderr, leave=False, mininterval=every
    ) as bar:
        yield bar.update


def _mc_rmse_local(job: _Steps, on_steps: Callable[[int], None] | None) -> np.ndarray:
    """`mc_rmse` of a bounded local network, on link lists: each agent estimates from its
    heard anchors (in slot order, padded to the local anchor slots) and its K nearest heard
    neighbours by measured range (ties: the lower id), the columns `agent.brain.
    local_network` gives it, so that the work grows with the links and K, not with N^2."""
    scen, opts, seed, samples = job.scen, job.opts, job.seed, job.samples
    truth, beacon_pos, beacon_var, first = job.truth, job.beacon_pos, job.beacon_var, job.first
    p = scen.params
    T, na = truth.shape[:2]
    K = opts.neighbours
    anchors = scen.anchor_positions()
    nb = anchors.shape[0]
    A = neighbourhood.local_anchor_slots(anchors, p)
    r = neighbourhood.hearing_range(p)
    ak, bk = scen.agent_keys(), scen.anchor_keys()
    sens = channel.sensitivity(p)
    ss = np.arange(samples)[:, None, None]
    out = np.zeros(T)
    for t in range(T):
        x = truth[t]
        bp, bv = beacon_pos[t], beacon_var[t]
        # anchors: every one (A = 0, the dense columns) or the heard ones first, slot order
        if A == 0:
            ia, ja = np.repeat(np.arange(na), nb), np.tile(np.arange(nb), na)
        else:
            ia, ja = neighbourhood.cross_within(x, anchors, r)
        a_idx, a_ok = _padded(ia, ja, na)
        a_rss = _draws(seed, first + t, ss, x, anchors, a_idx, a_ok, ak, bk, p)
        a_heard = a_ok & (a_rss >= sens)
        a_pos = anchors[a_idx]
        if A > 0:
            w = a_idx.shape[-1]
            if w < A:
                a_heard = np.concatenate([a_heard, np.zeros((samples, na, A - w), bool)], -1)
                a_rss = np.concatenate([a_rss, np.zeros((samples, na, A - w))], -1)
                a_pos = np.concatenate([a_pos, np.zeros((na, A - w, 2))], -2)
            ao = neighbourhood.heard_first(a_heard, A)
            a_heard = np.take_along_axis(a_heard, ao, axis=-1)
            a_rss = np.take_along_axis(a_rss, ao, axis=-1)
            a_pos = np.take_along_axis(
                np.broadcast_to(a_pos, (samples, *a_pos.shape)), ao[..., None], axis=-2
            )
        else:
            a_pos = np.broadcast_to(a_pos, (samples, *a_pos.shape))
        # neighbours: the links that can be heard, then the K nearest heard by measured range
        gi, gj = neighbourhood.cross_within(x, x, r)
        keep = gi != gj
        g_idx, g_ok = _padded(gi[keep], gj[keep], na)
        g_rss = _draws(seed, first + t, ss, x, x, g_idx, g_ok, ak, ak, p)
        g_heard = g_ok & (g_rss >= sens)
        if g_idx.shape[-1] < K:  # fewer candidate columns than K: unheard padding
            n = K - g_idx.shape[-1]
            g_idx = np.concatenate([g_idx, np.zeros((na, n), np.int64)], -1)
            g_heard = np.concatenate([g_heard, np.zeros((samples, na, n), bool)], -1)
            g_rss = np.concatenate([g_rss, np.zeros((samples, na, n))], -1)
        d = channel.distance(g_rss, p)
        usable = g_heard & np.isfinite(d)
        order, h = neighbourhood.nearest(d, usable, K)
        j = np.take_along_axis(np.broadcast_to(g_idx, g_heard.shape), order, axis=-1)
        zero = np.zeros((samples, na, 1))
        n_rss = np.concatenate([zero, np.where(h, np.take_along_axis(g_rss, order, -1), 0.0)], -1)
        n_var = np.concatenate([zero, np.where(h, bv[j], 0.0)], -1)
        n_pos = np.concatenate(
            [np.zeros((samples, na, 1, 2)), np.where(h[..., None], bp[j], 0.0)], axis=-2
        )
        n_heard = np.concatenate([np.zeros((samples, na, 1), bool), h], -1)
        est = wls_single(
            np.concatenate([a_pos, n_pos], axis=-2),
            np.concatenate([np.zeros(a_rss.shape), n_var], axis=-1),
            channel.distance(np.concatenate([a_rss, n_rss], axis=-1), p),
            np.concatenate([a_heard, n_heard], axis=-1),
            np.broadcast_to(bp, (samples, na, 2)),
            np.broadcast_to(bv, (samples, na)),
            p.range_sd_factor,
            weights=opts.weights,
            iters=opts.gn_iters,
        ).pos
        err2 = ((est - x) ** 2).sum(-1).sum(-1)  # (S,)
        out[t] = np.sqrt(err2.mean() / na)
        if on_steps is not None:
            on_steps(1)
    return out


def _padded(rows: np.ndarray, cols: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Pairs sorted by (row, col) -> (n, width) column indices (0 where padding) and flags."""
    pos, counts = neighbourhood.row_positions(rows, n)
    w = max(1, int(counts.max(initial=0)))
    idx = np.zeros((n, w), dtype=np.int64)
    ok = np.zeros((n, w), dtype=bool)
    idx[rows, pos] = cols
    ok[rows, pos] = True
    return idx, ok


def _draws(
    seed: int,
    t: int,
    ss: np.ndarray,
    x: np.ndarray,
    others: np.ndarray,
    idx: np.ndarray,
    ok: np.ndarray,
    keys: np.ndarray,
    other_keys: np.ndarray,
    p: Params,
) -> np.ndarray:
    """Monte-Carlo RSS (S, n, width) of the links (i, idx[i, c]): the dense path's keyed
    draws, element by element (padding gets some value, masked by `ok`)."""
    k1, k2 = rng.pair_keys(keys[:, None], other_keys[idx])
    rel = x[:, None, :] - others[idx]
    dist = np.sqrt((rel**2).sum(-1))
    return channel.sample(
        np.maximum(dist, 1e-3), rng.normal(seed, rng.MONTE_CARLO, t, ss, k1, k2), p
    )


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
        Finv = detmath.inv_spd(fisher.regularised(fisher.assemble(Fb), opts.prior_info))
        g = fisher.gradient(truth[t], anchors, aa, gg, Finv, p.gamma, "exact", "network")
        for k in range(len(scen.agents)):
            f = record["f_is"][t, k]
            if record["done"][t, k] or not np.any(f) or not record["n_heard"][t, k].any():
                continue
            c = -g[k] @ f / (np.linalg.norm(g[k]) * np.linalg.norm(f))
            out.append(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
    return np.array(out)
