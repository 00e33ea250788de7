"""What passes between the world's brain and the agents' brains each step: the observation
(every link slot with a heard flag, Eq. 1's RSS) and the radio faults that cut links."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["LinkFaults", "Obs"]


@dataclass(frozen=True)
class Obs:
    """One step's measurements for each agent: every slot with a heard flag."""

    step: int
    a_pos: np.ndarray  # (..., Nb, 2) anchors' beaconed positions
    a_rss: np.ndarray  # (..., Nb) dB
    a_heard: np.ndarray  # (..., Nb) bool
    n_pos: np.ndarray  # (..., Na, 2) neighbours' beaconed (predicted) positions
    n_var: np.ndarray  # (..., Na)
    n_info: np.ndarray  # (..., Na, 3) neighbours' anchor information [xx, xy, yy]
    n_rss: np.ndarray  # (..., Na)
    n_heard: np.ndarray  # (..., Na) bool
    true_pos: np.ndarray | None = None  # (..., 2), only in "true positions" runs
    est_override: tuple[np.ndarray, np.ndarray] | None = None  # (est, var) of the joint WLS
    #: link lists instead of every slot (bounded runs only): the neighbour columns' agent
    #: slots (..., M) and the anchor columns' anchor slots (..., Ma), ascending, -1 = padding
    n_slot: np.ndarray | None = None
    a_slot: np.ndarray | None = None


@dataclass
class LinkFaults:
    """Radio faults for one step, as masks that remove links (True = link cut)."""

    aa_cut: np.ndarray | None = None  # (..., Na, Nb)
    gg_cut: np.ndarray | None = None  # (..., Na, Na), symmetric
