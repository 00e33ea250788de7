"""isapf: information-seeking artificial potential fields for a swarm over Eclipse Zenoh.

Kept import-light: an agent process imports only what it uses (numpy, no scipy/matplotlib).
"""

__version__ = "0.1.0"
