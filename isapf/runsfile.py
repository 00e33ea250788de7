"""A sweep's runs.jsonl: one JSON object per finished mission, appended as missions finish.

Each row is written and flushed at once (a killed sweep loses nothing) and fsync'd at most
every `RunsWriter.FSYNC_S` seconds and at close; `read_runs` ignores a torn last line (a
sweep killed mid-write), which the writer cuts off before appending.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

from isapf.grid import SweepError


def row_key(row: dict[str, Any]) -> tuple[str, int]:
    """(canonical cell key, run index) of a row; rows without a cell key are of the older
    z_is x positions layout and keyed by those two."""
    from isapf.grid import canonical, clean

    run = int(row["run"])
    if "cell" in row:
        return canonical(row["cell"]), run
    return canonical({"zis": clean(float(row["zis"])), "positions": str(row["positions"])}), run


def read_runs(path: Path) -> tuple[list[dict[str, Any]], int]:
    """Rows of a runs.jsonl and the byte length of its valid part.

    A truncated or unparsable *last* line (a sweep killed mid-write) is ignored, and the
    writer cuts it off before appending; a bad line anywhere else is an error.
    """
    if not path.exists():
        return [], 0
    segments = path.read_bytes().split(b"\n")
    complete, tail = segments[:-1], segments[-1]  # tail: bytes after the last newline
    last_nonblank = max((n for n, s in enumerate(complete) if s.strip()), default=-1)
    rows: list[dict[str, Any]] = []
    valid = 0
    for n, line in enumerate(complete):
        if line.strip():
            try:
                row = json.loads(line)
                if not isinstance(row, dict):
                    raise ValueError("not a JSON object")
                row_key(row)
            except (ValueError, KeyError, TypeError) as e:
                if n == last_nonblank and not tail.strip():
                    break
                raise SweepError(f"{path}: line {n + 1} is not a run record ({e})") from None
            rows.append(row)
        valid += len(line) + 1
    return rows, valid


class RunsWriter:
    """Appends rows to runs.jsonl: each row is written and flushed at once (a killed sweep
    loses nothing), and fsync'd at most every FSYNC_S seconds and at close (an OS crash
    loses at most that much). Missions finish in bursts; one fsync per row cost ~0.4-4 ms
    each here, seconds over a 2,000-mission study."""

    FSYNC_S = 0.25

    def __init__(self, path: Path, valid_len: int) -> None:
        self.path = path
        self.f = open(path, "ab")  # noqa: SIM115 - closed in close()
        if self.f.tell() > valid_len:
            self.f.truncate(valid_len)  # drop a truncated last line before appending
            self.f.seek(valid_len)
        self.synced = time.monotonic()
        self.dirty = False

    def write(self, row: dict[str, Any]) -> None:
        self.f.write((json.dumps(row, sort_keys=True) + "\n").encode())
        self.f.flush()
        self.dirty = True
        if time.monotonic() - self.synced >= self.FSYNC_S:
            self.sync()

    def sync(self) -> None:
        if self.dirty:
            os.fsync(self.f.fileno())
            self.dirty = False
        self.synced = time.monotonic()

    def close(self) -> None:
        try:
            self.sync()
        finally:
            self.f.close()


def write_json(path: Path, obj: Any) -> None:
    """Write JSON atomically (a temporary file, then a rename)."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)
