"""Assertions for fault-injection tests of a swarm (used with the pytest fixture `isapf_run`,
isapf/pytest_plugin.py, or on their own): each raises AssertionError with a message that
says what the run did instead.

    def test_partition_heals(isapf_run):
        r = isapf_run("collaborative", zis=0.4, seed=1, faults="examples/faults/partition.toml")
        assert_lost_and_recovered(r, "agent1", lost_at=150, recovered_at=250)
        assert_no_missed_step(r)
        assert_completed(r)
"""

from __future__ import annotations

import math
from typing import Any

__all__ = [
    "assert_completed",
    "assert_digest_differs",
    "assert_lost_and_recovered",
    "assert_no_missed_step",
    "assert_same_digest",
    "lost_and_recovered",
]


def _summary(run: Any) -> dict[str, Any]:
    s = getattr(run, "summary", run)
    if not isinstance(s, dict):
        raise TypeError(f"expected an isapf.Run or a summary dict, got {type(run).__name__}")
    return s


def _name(run: Any) -> str:
    d = getattr(run, "dir", None)
    s = _summary(run)
    return f"{s.get('scenario')} [{s.get('engine')}, seed {s.get('seed')}]" + (
        f" in {d}" if d else ""
    )


def assert_completed(run: Any) -> None:
    """Every agent completed its mission (not capped by max_steps, not aborted)."""
    s = _summary(run)
    if s.get("completed"):
        return
    undone = [f"{k} ({v.get('steps')} steps)" for k, v in s.get("agents", {}).items()
              if not v.get("completed")]  # fmt: skip
    why = f"; aborted: {s['aborted']}" if s.get("aborted") else ""
    raise AssertionError(
        f"{_name(run)}: mission not completed after {s.get('steps')} steps; not done: "
        f"{', '.join(undone) or '?'}{why}"
    )


def assert_no_missed_step(run: Any) -> None:
    """No agent missed a step (its report late or absent: summary's missed_by_agent), and the
    recording holds the world's truth of every step from 0 to the last."""
    s = _summary(run)
    missed = {k: v for k, v in (s.get("missed_by_agent") or {}).items() if v}
    if missed:
        raise AssertionError(
            f"{_name(run)}: missed steps: "
            + ", ".join(f"{k} missed {v}" for k, v in sorted(missed.items()))
        )
    record = getattr(run, "record", None)
    if callable(record):
        rec = record()
        gaps = [t for t in range(rec.T) if all(math.isnan(x) for x in rec.truth[t].ravel())]
        if int(s.get("steps", rec.steps)) + 1 != rec.T or gaps:
            raise AssertionError(
                f"{_name(run)}: the recording has truth for steps 0..{rec.steps} of "
                f"0..{s.get('steps')}" + (f", none at steps {gaps[:10]}" if gaps else "")
            )


def lost_and_recovered(run: Any, node: str) -> tuple[list[int], list[int]]:
    """The steps of the world's node_lost and node_recovered events for `node`."""
    events = getattr(run, "events", None)
    if events is None:
        raise TypeError("lost_and_recovered: needs an isapf.Run (its recording's events)")
    lost = [
        int(e["step"]) for e in events if e.get("kind") == "node_lost" and e.get("node") == node
    ]
    back = [
        int(e["step"])
        for e in events
        if e.get("kind") == "node_recovered" and e.get("node") == node
    ]
    return lost, back


def assert_lost_and_recovered(
    run: Any,
    node: str,
    *,
    lost_at: int | None = None,
    recovered_at: int | None = None,
    within: int = 0,
    times: int | None = 1,
) -> None:
    """The world saw `node` lost (at step `lost_at`, give or take `within`) and recovered (at
    `recovered_at`), `times` times (None: any number >= 1), and every loss was recovered."""
    lost, back = lost_and_recovered(run, node)
    where = f"{_name(run)}: {node}"
    seen = f"(node_lost at {lost or 'no step'}, node_recovered at {back or 'no step'})"
    if not lost:
        raise AssertionError(f"{where}: never lost {seen}")
    if not back:
        raise AssertionError(f"{where}: lost but never recovered {seen}")
    if times is not None and (len(lost) != times or len(back) != times):
        raise AssertionError(f"{where}: expected {times} loss(es) and recovery(ies) {seen}")
    if len(back) < len(lost) or any(b < a for a, b in zip(lost, back)):
        raise AssertionError(f"{where}: a loss without its recovery {seen}")
    if lost_at is not None and not any(abs(s - lost_at) <= within for s in lost):
        raise AssertionError(f"{where}: expected lost at step {lost_at} (+-{within}) {seen}")
    if recovered_at is not None and not any(abs(s - recovered_at) <= within for s in back):
        raise AssertionError(
            f"{where}: expected recovered at step {recovered_at} (+-{within}) {seen}"
        )


def assert_same_digest(run: Any, other: Any) -> None:
    """The two runs' true trajectories are bit for bit the same (their truth digests)."""
    a, b = _summary(run).get("truth_digest"), _summary(other).get("truth_digest")
    if a != b:
        raise AssertionError(
            f"truth digests differ:\n  {a}  {_name(run)} ({_summary(run).get('steps')} steps)\n"
            f"  {b}  {_name(other)} ({_summary(other).get('steps')} steps)"
        )


def assert_digest_differs(run: Any, other: Any) -> None:
    """The two runs' true trajectories differ (a fault that should change the mission did)."""
    a, b = _summary(run).get("truth_digest"), _summary(other).get("truth_digest")
    if a == b:
        raise AssertionError(f"truth digests are equal ({a}): {_name(run)} and {_name(other)}")
