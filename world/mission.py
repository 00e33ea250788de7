"""The sequence of a mission step, written once and driven by both engines: the in-process
engine (`isapf.engine.simulate`, batched over missions) and the world process
(`world.pacing`, the agents in processes of their own).

A step t: between steps (commands, pauses, pacing; or a stop), the faults' transitions and
this step's link cuts, the world's observation (Eq. 1), the observations to the agents, the
ground-truth bookkeeping (while the agents compute), the agents' answers (their step:
estimate, waypoint, command), the termination (every agent of a mission done, or
max_steps), and the transition (Eq. 4) to step t+1 for the missions still running.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from isapf.observation import LinkFaults, Obs


@dataclass
class Moves:
    """The agents' answers to one step: commands and who still moves, per mission row."""

    u: np.ndarray  # (B, Na, 2)
    moving: np.ndarray  # (B, Na) bool
    done: np.ndarray  # (B,) bool: every agent of the mission is done


class Steps(Protocol):
    """One engine's side of the step sequence (`run` calls these in this order)."""

    def begin(self, t: int) -> bool:
        """Between steps, before step t: commands, pauses, pacing; False: stop the mission."""
        ...

    def faults(self, t: int) -> LinkFaults | None:
        """The faults that start and end at t, and this step's beacons and link cuts."""
        ...

    def observe(self, t: int, truth: np.ndarray, cuts: LinkFaults | None) -> Obs:
        """The world's brain: what each agent measures at step t."""
        ...

    def send(self, t: int, obs: Obs) -> None:
        """The observations go to the agents (processes: published; in process: kept)."""
        ...

    def bookkeeping(self, t: int, truth: np.ndarray, obs: Obs) -> None:
        """The ground truth's record of step t (its CRB, the truth message)."""
        ...

    def collect(self, t: int, truth: np.ndarray) -> Moves:
        """The agents' step: their reports (processes) or their brains (in process)."""
        ...

    def end(self, t: int, truth: np.ndarray, ended: np.ndarray) -> None:
        """The missions of rows `ended` end at step t (their results)."""
        ...

    def advance(self, t: int, truth: np.ndarray, moves: Moves, keep: np.ndarray) -> np.ndarray:
        """The transition to step t+1 (Eq. 4) of the rows `keep`: their new truth."""
        ...


def run(steps: Steps, truth: np.ndarray, max_steps: int) -> int:
    """Step the missions from `truth` (B, Na, 2) at step 0 until each has ended (or a stop);
    returns the last step."""
    t = 0
    while True:
        if not steps.begin(t):
            return t
        cuts = steps.faults(t)
        obs = steps.observe(t, truth, cuts)
        steps.send(t, obs)
        steps.bookkeeping(t, truth, obs)
        moves = steps.collect(t, truth)
        ended = moves.done | (t >= max_steps)
        if ended.any():
            steps.end(t, truth, ended)
        if ended.all():
            return t
        truth = steps.advance(t, truth, moves, ~ended)
        t += 1
