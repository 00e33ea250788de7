"""Per-node keys: what a node gets instead of the run's seed (SECURITY.md, "The seed").

Every draw of the run is keyed by the seed (isapf/rng.py), so a node that knew it could
rebuild every agent's noise, and with it the ground truth. A node that needs keyed randomness
of its own (a `drop` fault's decisions) gets `node_key(seed, id)` instead: an HMAC of the seed
and its id, from which neither the seed nor another node's key can be computed. The world
computes the same key for the same draw, so both sides (and both engines) still agree.
"""

from __future__ import annotations

import hashlib
import hmac

from isapf import rng

#: Domain of the derivation: a node key is never the key of anything else.
_DOMAIN = b"isapf/node-key/v1/"


def node_key(seed: int, node_id: str) -> int:
    """A node's own 63-bit key: HMAC-SHA256 of its id under the run's seed (a valid seed for
    isapf/rng.py's draws, which cannot be turned back into the seed)."""
    mac = hmac.new(int(seed).to_bytes(8, "little"), _DOMAIN + node_id.encode(), hashlib.sha256)
    return int.from_bytes(mac.digest()[:8], "little") >> 1


def drop(key: int, probability: float, step: int, node: str, message: int) -> bool:
    """Whether a `drop` fault loses `node`'s message, drawn with the node's own key
    (`node_key(seed, node)`): what the node decides and what the world expects of it."""
    return rng.drop(key, probability, step, node, message)
