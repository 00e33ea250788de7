"""What the world's concerns share: the slots of the nodes, the world's options, the record."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from isapf.options import BY_NAME, check
from world.history import Spill


@dataclass
class AgentSlot:
    id: str
    index: int
    joined: bool = False
    alive: bool = False
    pid: int | None = None
    incarnation: int | None = None
    last_step: int = -1  # last step it reported
    report: dict[str, Any] | None = None  # its last valid report
    responsive: bool = True
    missed: int = 0
    lost_since_hello: bool = False
    lost_by_router: bool = False
    resend: bool = False  # a new process that missed this step's observation


@dataclass
class AnchorSlot:
    id: str
    index: int
    pos: tuple[float, float] | None = None
    seq: int = -1
    alive: bool = False
    pid: int | None = None
    lost_by_router: bool = False
    beacon_t: float = 0.0  # monotonic time of its last beacon


@dataclass
class WorldOptions:
    """The world's run settings; the defaults are the table's (isapf/options.py)."""

    mode: str = BY_NAME["mode"].default
    rate: float = BY_NAME["rate"].default
    step_timeout: float = BY_NAME["step_timeout"].default
    join_timeout: float = BY_NAME["join_timeout"].default
    start_paused: bool = False
    max_steps: int | None = None
    #: the network CRB at every k-th step only (the steps between hold the last value)
    crb_every: int = BY_NAME["crb_every"].default
    #: who executes process/router faults: "launcher" (isapf run) or "" (nobody: they are
    #: recorded as not applied)
    fault_executor: str = ""
    fault_ack_timeout: float = 5.0

    def __post_init__(self) -> None:
        """Each value in the table's range (a realtime world divides by its rate)."""
        for name in ("mode", "rate", "step_timeout", "join_timeout", "max_steps", "crb_every"):
            check(BY_NAME[name], getattr(self, name), f"world option {name}")


@dataclass
class Record:
    """What the world keeps of the mission for its result (the summary's source): per step,
    on disk (world.history), so that a long run's memory stays flat."""

    truth: Spill = field(default_factory=Spill)  # (Na, 2) per step
    crb: Spill = field(default_factory=Spill)  # () per step
    beacon_pos: Spill = field(default_factory=Spill)  # (Na, 2) per step
    beacon_var: Spill = field(default_factory=Spill)  # (Na,) per step
    #: per agent, the true distance to each waypoint at the step it was declared reached
    reach: dict[str, list[float]] = field(default_factory=dict)
