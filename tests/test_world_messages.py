"""`world.messages.ObsBytes`: each agent's `obs` payload, byte for byte what
`encode(obs_message(...))` packs, for any observation lists (dense or link lists, with or
without true positions, any float bits)."""

from __future__ import annotations

import struct

from hypothesis import given, settings
from hypothesis import strategies as st

from isapf.protocol import encode
from world.messages import ObsBytes, ObsLists, obs_message

#: any 64-bit pattern as a double: NaNs of every payload and sign, infinities, -0.0, subnormals
any_bits = st.integers(0, 2**64 - 1).map(lambda b: struct.unpack(">d", b.to_bytes(8, "big"))[0])
number = st.floats(width=64) | any_bits
ident = st.text(min_size=0, max_size=40)  # past 31 characters: str8 headers


@st.composite
def obs_lists(draw) -> tuple[ObsLists, int, str]:
    na = draw(st.integers(1, 8))
    nb = draw(st.integers(0, 6))
    rows = st.integers(0, 40)  # up to 40 slots: array16 link headers

    def vec(n: int) -> st.SearchStrategy[list[float]]:
        return st.lists(number, min_size=n, max_size=n)

    def links(n_tx: int) -> tuple[list[list[bool]], list[list[float]], list[list[int]] | None]:
        if n_tx and draw(st.booleans()):  # link lists: each row its own width of slots
            widths = [draw(rows) for _ in range(na)]
            slot = [
                draw(st.lists(st.integers(0, n_tx - 1), min_size=w, max_size=w)) for w in widths
            ]
        else:
            widths, slot = [n_tx] * na, None
        heard = [draw(st.lists(st.booleans(), min_size=w, max_size=w)) for w in widths]
        rss = [draw(vec(w)) for w in widths]
        return heard, rss, slot

    a_heard, a_rss, a_slot = links(nb)
    n_heard, n_rss, n_slot = links(na)
    L = ObsLists(
        anchor_ids=draw(st.lists(ident, min_size=nb, max_size=nb)),
        agent_ids=draw(st.lists(ident, min_size=na, max_size=na)),
        a_heard=a_heard,
        a_rss=a_rss,
        a_pos=[draw(vec(2)) for _ in range(nb)],
        n_heard=n_heard,
        n_rss=n_rss,
        g_pos=[draw(vec(2)) for _ in range(na)],
        g_var=draw(vec(na)),
        g_info=[draw(vec(3)) for _ in range(na)],
        true_pos=draw(st.none() | st.just([draw(vec(2)) for _ in range(na)])),
        n_slot=n_slot,
        a_slot=a_slot,
    )
    return L, draw(st.integers(0, 2**64 - 1)), draw(ident)


@settings(max_examples=400, deadline=None)
@given(case=obs_lists())
def test_obs_bytes_are_the_encoded_obs_message(case) -> None:
    L, t, run_id = case
    payloads = ObsBytes(L, t, run_id)
    for k in range(len(L.agent_ids)):
        assert payloads(k) == encode(obs_message(L, k, t, run_id))
