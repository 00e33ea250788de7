"""What `isapf run --engine processes` is asked to run: the run spec and the option values
its nodes get."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from isapf.options import BY_NAME
from isapf.params import Options
from isapf.scenario import Scenario


@dataclass
class LaunchSpec:
    """Everything `isapf run --engine processes` needs."""

    scen: Scenario
    scenario_arg: str
    opts: Options
    seed: int
    z_is: float
    out: Path
    mode: str = "lockstep"
    rate: float = 10.0
    listen: str | None = None
    connect: str | None = None
    swarm: str | None = None
    join_timeout: float = BY_NAME["join_timeout"].default
    step_timeout: float = BY_NAME["step_timeout"].default
    lease_ms: int = BY_NAME["lease_ms"].default
    faults_file: str | None = None
    progress: bool = True
    rmse_samples: int = 100
    crb_every: int = BY_NAME["crb_every"].default
    log_level: str = BY_NAME["log_level"].default_for("run")
    cpu_policy: str = BY_NAME["cpu_policy"].default_for("run")
    max_steps: int | None = None
    timeout: float | None = None
    #: stop the mission (its summary written) this many seconds after it started
    duration: float | None = None
    #: a recording of consecutive files, a new one every this many steps (RecordWriter)
    split_every: int | None = None
    #: ... and once a file has this many MB (0: never): each file's index is dropped as it
    #: closes, so that a long run's recorder stays flat (isapf/record.py)
    split_mb: int = 256
    restart: str = "never"
    view: int | None = None  # serve the run live on this port (`isapf view` beside it)
    view_control: bool = False  # ... with pause/resume/stop (`--control`)
    secure: bool = False
    tls: bool = False

    def values(self) -> dict[str, Any]:
        """The table's option values of this run (isapf/options.py): what the nodes get."""
        return {
            **self.opts.to_dict(),
            "seed": self.seed,
            "z_is": self.z_is,
            "mode": self.mode,
            "rate": self.rate,
            "max_steps": self.max_steps,
            "join_timeout": self.join_timeout,
            "step_timeout": self.step_timeout,
            "crb_every": self.crb_every,
            "lease_ms": self.lease_ms,
            "faults": self.faults_file,
            "log_level": self.log_level,
            "cpu_policy": self.cpu_policy,
        }
