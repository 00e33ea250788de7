"""What `isapf run` prints while a swarm runs: a step's events of one kind on one line."""

from __future__ import annotations

from isapf.launch_progress import RunProgress


class _NoFaults:
    def on_event(self, m: dict) -> None:
        pass


class _Shown(RunProgress):
    def __init__(self) -> None:
        self.faults = _NoFaults()  # type: ignore[assignment]
        self._progress = None
        self._event_group = None
        self._agent_wp, self._n_wp = {}, {}
        self._joined, self._started_at = set(), None


def _event(step: int, kind: str, node: str = "", detail: dict | None = None) -> dict:
    return {"type": "event", "step": step, "kind": kind, "node": node, "detail": detail}


def test_a_steps_missed_agents_are_one_line(capsys) -> None:
    p = _Shown()
    for i in range(17):
        p._on_message("k", _event(100, "missed_step", f"agent{i:05d}"))
    p._on_message("k", _event(100, "node_lost", "agent00003"))
    for i in (4, 9):
        p._on_message("k", _event(101, "missed_step", f"agent{i:05d}"))
    p._on_message("k", {"type": "truth", "step": 102, "crb": 0.5})
    p._on_message("k", _event(102, "fault_start", detail={"kind": "link_cut", "id": "cut1"}))
    p.flush_events()
    lines = capsys.readouterr().err.splitlines()
    assert lines == [
        "isapf: step 100: missed_step agent00000, agent00001, agent00002, agent00003, "
        "agent00004, agent00005 +11 more",
        "isapf: step 100: node_lost agent00003",
        "isapf: step 101: missed_step agent00004, agent00009",
        "isapf: step 102: fault_start (link_cut cut1)",
    ]
