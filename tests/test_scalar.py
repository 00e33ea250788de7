"""agent.scalar.step gives bit-for-bit what agent.brain.step gives for one agent.

The agent process runs the scalar step; the in-process engine runs the batched numpy brain.
The swarm's equivalence tests compare truth digests; these tests compare every field of the
state and report, on real missions' observations and on random (also degenerate) ones.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent import brain, scalar
from isapf import engine, scenario
from isapf.options import (
    ATTRACTIONS,
    METHOD,
    NEIGHBOUR_INFO,
    OBJECTIVES,
    POSITIONS,
    PRIOR_INFO,
    WEIGHTS,
)
from isapf.params import Options, Params

FIELDS = ("a_pos", "a_rss", "a_heard", "n_pos", "n_var", "n_info", "n_rss", "n_heard", "true_pos")


def _bits(x: Any) -> tuple[tuple[int, ...], str, bytes]:
    a = np.asarray(x)
    return a.shape, a.dtype.str, a.tobytes()


def assert_same(cfg: brain.AgentConfig, state: brain.AgentState, obs: brain.Obs) -> None:
    s1, r1 = brain.step(cfg, state, obs)
    s2, r2 = scalar.step(cfg, state, obs)
    assert r1.step == r2.step
    for name in vars(r1):
        if name != "step":
            assert _bits(getattr(r1, name)) == _bits(getattr(r2, name)), (
                name,
                getattr(r1, name),
                getattr(r2, name),
            )
    for name in vars(s1):
        assert _bits(getattr(s1, name)) == _bits(getattr(s2, name)), name


def _mission_steps(name: str, opts: Options, z: float, seed: int, every: int):
    """(scenario, [(obs, state)]) of the batched brain over an in-process mission."""
    scen = scenario.load(name)
    log: list[tuple[brain.Obs, brain.AgentState]] = []

    def keep(obs: brain.Obs, state: brain.AgentState) -> None:
        if obs.step % every == 0:
            log.append((obs, state))

    engine.simulate(scen, opts, [seed], [z], on_observe=keep)
    return scen, log


def _slice(a: Any, k: int) -> Any:
    return None if a is None else np.ascontiguousarray(a[0, k : k + 1])


@pytest.mark.parametrize(
    ("name", "kw", "z"),
    [
        ("collaborative", {}, 0.4),
        ("noncollaborative", {}, 0.9),
        ("collaborative", {"positions": "true"}, 0.4),
        ("collaborative", {"weights": "paper", "objective": "own"}, 0.9),
        ("collaborative", {"attraction": "combined", "fade_is": True, "u_max": 0.1}, 0.4),
        ("swarm-4", {}, 0.4),  # 13 references: numpy's 8-way pairwise sums
    ],
)
def test_scalar_equals_brain_on_missions(name: str, kw: dict[str, Any], z: float) -> None:
    opts = Options(**kw)
    scen, log = _mission_steps(name, opts, z, seed=3, every=3)
    assert len(log) > 50
    for k in range(len(scen.agents)):
        cfg = engine.agent_config(scen, opts, np.array([z]), (1,), np.array([k]))
        assert scalar.supports(cfg, log[0][0])
        for obs, state in log:
            o = brain.Obs(step=obs.step, **{f: _slice(getattr(obs, f), k) for f in FIELDS})
            s = brain.AgentState(**{f: _slice(v, k) for f, v in vars(state).items()})
            assert_same(cfg, s, o)


def _cfg(
    na: int,
    k: int,
    wps: np.ndarray,
    opts: Options,
    z: float,
    obstacles: np.ndarray | None = None,
    radii: np.ndarray | None = None,
) -> brain.AgentConfig:
    return brain.AgentConfig(
        params=Params(),
        options=opts,
        own=np.array([k]),
        n_agents=na,
        waypoints=wps[None],
        n_wp=np.array([len(wps)]),
        obstacles=np.array([[5.0, 5.0]]) if obstacles is None else obstacles,
        radii=np.array([1.0]) if radii is None else radii,
        z_is=np.array([z]),
        neighbours=opts.neighbours,
    )


#: A strategy for every method option (isapf/options.py): the copy of the maths in
#: agent/scalar.py must agree with agent/brain.py on each (a new option without a strategy
#: here fails test_every_method_option_is_drawn). The paper's gradient constructions and
#: the joint estimator are not the scalar step's (supports() sends them to brain.step).
OPTION_STRATEGIES: dict[str, Any] = {
    "positions": st.sampled_from(POSITIONS),
    "gradient": st.sampled_from(("exact", "exact", "exact", "paper", "paper-printed")),
    "objective": st.sampled_from(OBJECTIVES),
    "estimator": st.just("distributed"),  # "joint" is centralised: no agent process runs it
    "weights": st.sampled_from(WEIGHTS),
    "attraction": st.sampled_from(ATTRACTIONS),
    "d_star": st.sampled_from([1.0, 0.05, 0.4, 3.0]) | st.floats(0.01, 10.0),
    "fade_is": st.booleans(),
    "u_max": st.sampled_from([0.0, 0.05]) | st.floats(0.0, 1.0),
    "gn_iters": st.sampled_from([1, 3, 20]) | st.integers(1, 50),
    "prior_info": st.sampled_from([PRIOR_INFO, 1e-8, 1e-2]) | st.floats(1e-9, 1.0),
    "neighbours": st.integers(0, 4),
    # beyond the paper: the scalar step does not implement these (supports() -> brain.step)
    "filter": st.sampled_from(("none", "none", "none", "ekf")),
    "adapt_is": st.sampled_from((False, False, False, True)),
    "adapt_radius": st.sampled_from([3.0, 0.5]),
    "goal_confidence": st.sampled_from([0.0, 0.0, 0.0, 0.9]),
    "start_sigma": st.sampled_from([0.0, 1.0]),  # the initial state's, not the step's
    "neighbour_info": st.sampled_from(NEIGHBOUR_INFO),  # the engine's, not the agent's step
}


def test_every_method_option_is_drawn() -> None:
    assert set(OPTION_STRATEGIES) == {o.name for o in METHOD}


coord = st.floats(-40.0, 40.0, allow_nan=False)


@st.composite
def situations(draw: Any) -> tuple[brain.AgentConfig, brain.AgentState, brain.Obs]:
    nb = draw(st.integers(0, 9))
    na = draw(st.integers(1, 10))
    k = draw(st.integers(0, na - 1))
    rnd = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    spread = draw(st.sampled_from([0.01, 1.0, 15.0]))
    here = np.array([draw(coord), draw(coord)])
    a_pos = here + rnd.normal(0.0, spread, (nb, 2))
    if nb >= 3 and draw(st.booleans()):  # collinear anchors: a degenerate linear start
        a_pos[:, 1] = a_pos[0, 1]
    n_pos = here + rnd.normal(0.0, spread, (na, 2))
    if na > 1 and draw(st.booleans()):  # a neighbour on top of the agent
        n_pos[(k + 1) % na] = here
    a_rss = rnd.uniform(-110.0, -20.0, nb)
    n_rss = rnd.uniform(-110.0, -20.0, na)
    if draw(st.booleans()):  # equal measured ranges: K's choice falls to the lower slot
        n_rss[: na // 2 + 1] = n_rss[0]
    a_heard = rnd.random(nb) < draw(st.sampled_from([0.0, 0.5, 1.0]))
    n_heard = rnd.random(na) < draw(st.sampled_from([0.0, 0.5, 1.0]))
    n_var = rnd.uniform(0.0, 4.0, na)
    info = rnd.uniform(0.0, 3.0, (na, 3))
    info[:, 1] = rnd.uniform(-0.5, 0.5, na)
    opts = Options(**{name: draw(strategy) for name, strategy in OPTION_STRATEGIES.items()})
    wps = here + rnd.normal(0.0, draw(st.sampled_from([0.05, 10.0])), (3, 2))
    n_obs = draw(st.integers(0, 4))  # 0..n obstacles, near the agent (inside eta_thres) or not
    obstacles = here + rnd.normal(0.0, draw(st.sampled_from([2.0, 20.0])), (n_obs, 2))
    radii = rnd.uniform(0.0, 1.5, n_obs) * draw(st.sampled_from([0.0, 1.0]))
    z = draw(st.sampled_from([0.0, 0.4, 0.9]) | st.floats(0.0, 2.0))
    cfg = _cfg(na, k, wps, opts, z, obstacles.reshape(-1, 2), radii)
    # a compact anchor width (bounded runs): as wide as the anchors, wider, or too narrow
    cfg = replace(cfg, anchor_slots=draw(st.sampled_from([0, nb, nb + 2, max(nb - 1, 1)])))
    prior = here + rnd.normal(0.0, 0.5, 2)
    pvar = draw(st.sampled_from([0.0, 2e-6, 0.3]))
    state = brain.AgentState(
        est=prior[None].copy(),
        var=np.array([pvar]),
        wp=np.array([draw(st.integers(0, 3))]),
        done=np.array([draw(st.booleans())]),
        beacon_pos=prior[None].copy(),
        beacon_var=np.array([pvar]),
        done_step=np.array([-1]),
    )
    obs = brain.Obs(
        step=draw(st.integers(0, 2000)),
        a_pos=a_pos[None],
        a_rss=a_rss[None],
        a_heard=a_heard[None],
        n_pos=n_pos[None],
        n_var=n_var[None],
        n_info=info[None],
        n_rss=n_rss[None],
        n_heard=n_heard[None],
        true_pos=here[None].copy() if opts.positions == "true" else None,
    )
    return cfg, state, obs


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(situations())
def test_scalar_equals_brain_on_random_situations(sit: Any) -> None:
    cfg, state, obs = sit
    if scalar.supports(cfg, obs):
        assert_same(cfg, state, obs)


def test_unsupported_configurations_use_the_brain() -> None:
    """The paper's gradient constructions and many references go to brain.step (same bits)."""
    scen = scenario.load("collaborative")
    for kw in ({"gradient": "paper"}, {"gradient": "paper-printed"}):
        opts = Options(**kw)
        _, log = _mission_steps("collaborative", opts, 0.4, seed=1, every=50)
        cfg = engine.agent_config(scen, opts, np.array([0.4]), (1,), np.array([0]))
        obs, state = log[3]
        o = brain.Obs(step=obs.step, **{f: _slice(getattr(obs, f), 0) for f in FIELDS})
        s = brain.AgentState(**{f: _slice(v, 0) for f, v in vars(state).items()})
        assert not scalar.supports(cfg, o)
        assert_same(cfg, s, o)
    big = scenario.load(f"swarm-{scalar.MAX_REFS}")
    cfg = engine.agent_config(big, Options(neighbours=0), np.array([0.4]), (1,), np.array([0]))
    nb = len(big.anchors)
    o = brain.Obs(
        step=0,
        a_pos=np.zeros((1, nb, 2)),
        a_rss=np.zeros((1, nb)),
        a_heard=np.zeros((1, nb), bool),
        n_pos=np.zeros((1, cfg.n_agents, 2)),
        n_var=np.zeros((1, cfg.n_agents)),
        n_info=np.zeros((1, cfg.n_agents, 3)),
        n_rss=np.zeros((1, cfg.n_agents)),
        n_heard=np.zeros((1, cfg.n_agents), bool),
    )
    assert not scalar.supports(cfg, o)


# -- the agent process's path: lists straight from the `obs` message ---------------------------


def _message_of(obs: brain.Obs, k: int, draw: Any) -> dict[str, Any]:
    """An `obs` message that hears what `obs` hears (in a drawn order), with a drawn repeat of a
    link (the last one counts), an unknown sender, the agent's own id, and integer values."""
    ids = [f"n{j}" for j in range(obs.n_rss.shape[-1])]
    links: list[dict[str, Any]] = []
    for j in np.flatnonzero(obs.a_heard[0]):
        rss = float(obs.a_rss[0, j])
        links.append({"kind": "anchor", "tx": f"a{j}", "pos": obs.a_pos[0, j].tolist(), "rss": rss})
    for j in np.flatnonzero(obs.n_heard[0]):
        links.append(
            {
                "kind": "agent",
                "tx": ids[j],
                "pos": obs.n_pos[0, j].tolist(),
                "rss": float(obs.n_rss[0, j]),
                "var": float(obs.n_var[0, j]),
                "info": obs.n_info[0, j].tolist(),
            }
        )
    if links and draw(st.booleans()):  # integers where the wire allows them
        links[0] = {**links[0], "rss": -60, "pos": [3, links[0]["pos"][1]]}
    if links and draw(st.booleans()):  # a repeat of a link, with other values
        first = links[draw(st.integers(0, len(links) - 1))]
        links.append({**first, "rss": first["rss"] - 1.5, "pos": [0.25, -0.5]})
    if draw(st.booleans()):
        links.append({"kind": "agent", "tx": "ghost", "pos": [1.0, 2.0], "rss": -50.0})
    if draw(st.booleans()):  # its own beacon (not a neighbour), without var and info
        links.append({"kind": "agent", "tx": ids[k], "pos": [0.5, 0.5], "rss": -40.0})
    order = draw(st.permutations(range(len(links))))
    msg: dict[str, Any] = {"type": "obs", "id": ids[k], "step": int(obs.step)}
    msg["links"] = [links[i] for i in order]
    if obs.true_pos is not None:
        msg["true_pos"] = obs.true_pos[0].tolist()
    return msg


def _same_lists(a: scalar.Lists, b: scalar.Lists) -> None:
    """Field for field, value for value: repr tells -0.0 from 0.0, 3 from 3.0, True from 1."""
    for f in scalar.Lists.__slots__:
        assert repr(getattr(a, f)) == repr(getattr(b, f)), (f, getattr(a, f), getattr(b, f))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(situations(), st.data())
def test_lists_from_the_message_are_the_arrays_lists(sit: Any, data: Any) -> None:
    """The agent process's fast path (agent.node.lists_from_message, scalar.advance,
    report_from_out) gives the report message the array path gives, byte for byte, and the
    same dropped-message counts."""
    from types import SimpleNamespace

    from agent.node import lists_from_message, obs_from_message, report_from_out, report_message
    from isapf.protocol import Rejects, encode

    cfg, state, obs = sit
    k = int(cfg.own[0])
    nb, na = obs.a_rss.shape[-1], obs.n_rss.shape[-1]
    msg = _message_of(obs, k, data.draw)
    anchor_slot = {f"a{j}": j for j in range(nb)}
    agent_slot = {f"n{j}": j for j in range(na)}
    shape = SimpleNamespace(anchors=[None] * nb, agents=[None] * na)  # (only its sizes are read)
    r1, r2 = Rejects(), Rejects()
    via_arrays = obs_from_message(msg, shape, anchor_slot, agent_slot, r1)  # type: ignore[arg-type]
    lists = lists_from_message(msg, anchor_slot, agent_slot, k, cfg.bounded, r2)
    assert r1.counts == r2.counts
    _same_lists(scalar.lists_of_obs(cfg, via_arrays), lists)
    if not scalar.supports_config(cfg, nb):
        return
    assert scalar.supports(cfg, via_arrays)
    s1, rep = scalar.step(cfg, state, via_arrays)
    out = scalar.advance(cfg, scalar.Mem.of(state), lists)
    assert encode(report_message("me", rep, s1, "run")) == encode(report_from_out("me", out, "run"))
    assert repr(out.mem()) == repr(scalar.Mem.of(s1))


special = st.sampled_from([0.0, -0.0, 1e-300, -1e-300, 1e-9, float("nan"), float("inf")])
value = st.floats(-60.0, 60.0) | special
weight = st.sampled_from([0.0, -0.0, 1e-300]) | st.floats(0.0, 5.0)


@settings(max_examples=2000, deadline=None)
@given(
    st.integers(8, 15).flatmap(
        lambda n: st.tuples(
            value,
            value,
            st.lists(value, min_size=n, max_size=n),
            st.lists(value, min_size=n, max_size=n),
            st.lists(st.floats(0.0, 60.0) | special, min_size=n, max_size=n),
            st.lists(
                st.sampled_from([0.0, -0.0, 1e-300]) | st.floats(0.0, 5.0), min_size=n, max_size=n
            ),
            value,
            value,
            st.sampled_from([0.0, 1.0, 1e4]),
        )
    )
)
def test_eval_from_8_to_15_terms_streams_the_rest(args: tuple[Any, ...]) -> None:
    """From 8 to 15 terms `_eval_lists` keeps only the first 8 rows and adds the rest as it
    goes: the bits of summing every row as numpy does (`_eval_rows`), NaN, inf and -0.0 too."""
    a = np.array(scalar._eval_lists(*args))
    b = np.array(scalar._eval_rows(*args))
    assert a.tobytes() == b.tobytes()
