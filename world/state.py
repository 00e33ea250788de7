"""What the world's concerns share: the slots of the nodes, the world's options, the record."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from isapf.options import BY_NAME, check
from world.history import Spill, StreamedTruth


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
    host: str | None = None
    version: str | None = None
    #: the incarnations (processes) heard so far: a hello of an earlier one is a replay
    seen: list[int | None] = field(default_factory=list)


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
    joined: bool = False  # its hello was heard
    incarnation: int | None = None
    lost_since_hello: bool = False
    host: str | None = None
    version: str | None = None
    seen: list[int | None] = field(default_factory=list)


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


#: A result carries the run's arrays (truth, beacons) up to this many agent-steps (~100 MB
#: of message: field-100 at 10 Hz for 28 minutes). Past it the world keeps the truth's digest,
#: each agent's path length and the last positions, streamed (`StreamedTruth`), and drops the
#: arrays: the end of a day's run fits in memory, on disk and in one message, and its summary
#: has no Monte-Carlo RMSE (which needs every step's beacons).
RESULT_AGENT_STEPS = 1_000_000


@dataclass
class Record:
    """What the world keeps of the mission for its result (the summary's source): per step,
    on disk (world.history), so that a long run's memory stays flat."""

    truth: Spill = field(default_factory=Spill)  # (Na, 2) per step
    crb: Spill = field(default_factory=Spill)  # () per step
    pcrb: Spill = field(default_factory=Spill)  # () per step: the posterior CRB (<= 16 agents)
    beacon_pos: Spill = field(default_factory=Spill)  # (Na, 2) per step
    beacon_var: Spill = field(default_factory=Spill)  # (Na,) per step
    #: per agent, the true distance to each waypoint at the step it was declared reached
    reach: dict[str, list[float]] = field(default_factory=dict)
    #: the steps recorded
    n: int = 0
    #: past RESULT_AGENT_STEPS: the truth, streamed (the spills above are then closed)
    streamed: StreamedTruth | None = None

    def add(self, truth: np.ndarray, crb: float, beacon_pos: np.ndarray, var: np.ndarray) -> None:
        """Step n's true positions (Na, 2), CRB, and the beacons the agents sent."""
        self.n += 1
        self.crb.append(crb)
        if self.streamed is not None:
            self.streamed.append(truth)
            return
        self.truth.append(truth)
        self.beacon_pos.append(beacon_pos)
        self.beacon_var.append(var)
        na = len(truth)
        if self.n * na > RESULT_AGENT_STEPS:
            self.streamed = StreamedTruth(self.truth, na)
            for sp in (self.truth, self.beacon_pos, self.beacon_var):
                sp.close()
