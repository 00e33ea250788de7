"""The null brain of `benchmarks/bench_floor.py` (only with ISAPF_NULL_BRAIN=1 in the environment).

Python imports `sitecustomize` at start-up from PYTHONPATH; agent processes are forked from the
spawn template, which imports this before it forks, so every agent gets the patch. An agent then
answers each observation with its first step's results, the step updated and the command zero
(it stands still): its node shell (decode, the step's lists, the report, encode, the put), the
world, the router and the recorder do all their usual work, only the brain's arithmetic is left
out. Not part of the product: nothing in the package imports it.
"""

from __future__ import annotations

import os

if os.environ.get("ISAPF_NULL_BRAIN") == "1":
    import dataclasses
    from typing import Any

    import numpy as np

    from agent import scalar

    _real_step, _real_advance = scalar.step, scalar.advance
    _first: dict[tuple[str, int], Any] = {}

    def _null_step(cfg: Any, state: Any, obs: Any) -> Any:
        """`scalar.step` (the agent's path where `advance` does not cover the options)."""
        if ("step", id(cfg)) not in _first:
            _first["step", id(cfg)] = _real_step(cfg, state, obs)
        st, rep = _first["step", id(cfg)]
        return st, dataclasses.replace(rep, step=np.asarray(obs.step), u=np.zeros_like(rep.u))

    def _null_advance(cfg: Any, mem: Any, obs: Any) -> Any:
        """`scalar.advance` (the agent's path on lists from its messages)."""
        if ("advance", id(cfg)) not in _first:
            _first["advance", id(cfg)] = _real_advance(cfg, mem, obs)
        out = _first["advance", id(cfg)]
        return dataclasses.replace(out, step=obs.step, ux=0.0, uy=0.0)

    scalar.step = _null_step
    scalar.advance = _null_advance
