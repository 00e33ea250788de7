"""The IS-APF controller: attractive, repulsive and information-seeking forces (Eq. 5-10, 20).

Pure, batched functions over any leading dimensions. The errata-6 remedies (combined
conic/quadratic attraction, fading z_is near the goal, step saturation; docs/ERRATA.md
section 6) are options.
"""

from __future__ import annotations

import numpy as np

#: Distances below this are clamped in the repulsive force, so that near-coincident points
#: give a large but finite push (Eq. 9 diverges at d = 0); exactly coincident points have no
#: direction and give none.
MIN_DISTANCE = 1e-3


def _norm(v: np.ndarray) -> np.ndarray:
    return np.sqrt(v[..., 0] ** 2 + v[..., 1] ** 2)


def unit(v: np.ndarray) -> np.ndarray:
    """v / |v|, and 0 where v = 0."""
    n = _norm(v)
    safe = np.where(n > 0.0, n, 1.0)
    return np.where((n > 0.0)[..., None], v / safe[..., None], 0.0)


def attractive(
    pos: np.ndarray, goal: np.ndarray, z_a: float, *, combined: bool = False, d_star: float = 1.0
) -> np.ndarray:
    """f_a = z_a (p_g - p) / |p_g - p| (Eq. 7); with `combined`, quadratic within d_star
    (f_a = z_a (p_g - p) / d_star there), continuous at d_star (errata 6)."""
    diff = goal - pos
    f = z_a * unit(diff)
    if combined:
        near = (_norm(diff) < d_star)[..., None]
        f = np.where(near, z_a * diff / d_star, f)
    return f


def repulsive(
    pos: np.ndarray,
    others: np.ndarray,
    mask: np.ndarray,
    z_r: float,
    eta: float,
    radii: np.ndarray | float = 0.0,
) -> np.ndarray:
    """Sum over i of z_r / d^2 (1/d - 1/eta) grad d, for d <= eta (Eq. 9-10).

    pos (..., 2); others (..., M, 2); mask (..., M); `radii` turns points into discs
    (d is the distance to the disc's edge).
    """
    diff = pos[..., None, :] - others
    dc = _norm(diff)
    d = np.maximum(dc - radii, MIN_DISTANCE)
    active = mask & (d <= eta)
    mag = np.where(active, z_r / (d * d) * (1.0 / d - 1.0 / eta), 0.0)
    return np.add.reduce(mag[..., None] * unit(diff), axis=-2)


def info_seeking(grad: np.ndarray, z_is: np.ndarray | float) -> np.ndarray:
    """f_is = -z_is c / |c| (Eq. 20); zero where the gradient vanishes."""
    return -np.asarray(z_is)[..., None] * unit(grad)


def faded_zis(z_is: np.ndarray | float, dist_to_goal: np.ndarray, d_star: float) -> np.ndarray:
    """z_is * min(1, distance_to_goal / d_star): the IS force fades near a waypoint (errata 6)."""
    return np.asarray(z_is) * np.minimum(1.0, dist_to_goal / d_star)


def adaptive_zis(
    z_is: np.ndarray | float,
    f_a: np.ndarray,
    is_dir: np.ndarray,
    dist_to_goal: np.ndarray,
    radius: float,
) -> np.ndarray:
    """The paper's first future-work item, adaptive weights (Section V; REPRODUCTION.md
    section 7): z_is (1 - a b), with a = max(0, -cos theta) how much the information-seeking
    direction `is_dir` opposes the attraction f_a, and b = max(0, 1 - dist / radius) how near
    the goal the agent is. Far from the goal, or where the two forces agree, z_is is
    unchanged; at the goal, against the attraction, it vanishes, so the pair cannot hold the
    agent off its waypoint (errata 6)."""
    cos = np.add.reduce(unit(f_a) * is_dir, axis=-1)
    a = np.maximum(0.0, -cos)
    b = np.maximum(0.0, 1.0 - dist_to_goal / radius)
    return np.asarray(z_is) * (1.0 - a * b)


def command(f: np.ndarray, mu: float, u_max: float = 0.0) -> np.ndarray:
    """u = mu * (f_a + f_r + f_is) (Eq. 5), optionally saturated to |u| <= u_max."""
    u = mu * f
    if u_max > 0.0:
        n = _norm(u)
        scale = np.where(n > u_max, u_max / np.where(n > 0, n, 1.0), 1.0)
        u = u * scale[..., None]
    return u


def transition(pos: np.ndarray, u: np.ndarray, noise: np.ndarray, sigma_tr: float) -> np.ndarray:
    """p(t+1) = p(t) + u(t) + nu(t), nu ~ N(0, sigma_tr^2 I) (Eq. 4)."""
    return pos + u + sigma_tr * noise
