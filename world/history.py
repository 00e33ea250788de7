"""A mission's per-step arrays kept on disk, not in the heap: the world's memory stays flat
however long a run goes (issue 27), and the result still carries every step (up to its
bound: world.state.RESULT_AGENT_STEPS; past it, `StreamedTruth`).

Each `Spill` appends fixed-shape float64 rows to an unlinked temporary file (page cache, not
the process's resident memory) and reads them back, bit for bit, when the result is built:
16 bytes per agent-step for the truth, as many for the beacon positions, 8 for their
variances, 8 per step for the CRB.
"""

from __future__ import annotations

import hashlib
import tempfile
from collections.abc import Iterator
from typing import IO

import numpy as np

#: Rows are buffered in memory up to this many bytes, then written to the file.
BUFFER_BYTES = 64 << 10


class Spill:
    """An append-only sequence of float64 arrays of one shape, stored in a temporary file."""

    def __init__(self) -> None:
        self._f: IO[bytes] | None = None
        self._shape: tuple[int, ...] | None = None
        self._buf: list[bytes] = []
        self._buffered = 0
        self._n = 0
        self._last: np.ndarray | None = None

    def append(self, row: np.ndarray | float) -> None:
        """Add one row (a copy of it is stored: the caller may reuse its array)."""
        a = np.array(row, dtype=np.float64)  # (a copy; not ascontiguousarray: it makes () (1,))
        if self._shape is None:
            self._shape = a.shape
        elif a.shape != self._shape:
            raise ValueError(f"row of shape {a.shape}, expected {self._shape}")
        b = a.tobytes()
        self._buf.append(b)
        self._buffered += len(b)
        self._n += 1
        self._last = a
        if self._buffered >= BUFFER_BYTES:
            self._write()

    def _write(self) -> None:
        if not self._buf:
            return
        if self._f is None:
            self._f = tempfile.TemporaryFile(prefix="isapf-world-")  # noqa: SIM115 - kept open
        self._f.seek(0, 2)
        self._f.write(b"".join(self._buf))
        self._buf, self._buffered = [], 0

    def __len__(self) -> int:
        return self._n

    @property
    def last(self) -> np.ndarray | None:
        """The last row appended (None: none yet)."""
        return self._last

    def array(self) -> np.ndarray:
        """Every row as one array (n, *shape), read back from the file."""
        shape = self._shape if self._shape is not None else (0,)
        if self._n == 0:
            return np.zeros((0, *shape))
        self._write()
        assert self._f is not None
        self._f.flush()
        self._f.seek(0)
        data = self._f.read()
        return np.frombuffer(data, dtype=np.float64).reshape(self._n, *shape).copy()

    def blocks(self, max_bytes: int = 16 << 20) -> Iterator[np.ndarray]:
        """The rows in order, as arrays (k, *shape) of at most `max_bytes` each."""
        if self._n == 0 or self._shape is None:
            return
        self._write()
        assert self._f is not None
        self._f.flush()
        row = 8 * int(np.prod(self._shape, dtype=np.int64))
        per = max(1, max_bytes // max(row, 1))
        for start in range(0, self._n, per):
            k = min(per, self._n - start)
            self._f.seek(start * row)
            data = self._f.read(k * row)
            yield np.frombuffer(data, dtype=np.float64).reshape(k, *self._shape).copy()

    def tolist(self) -> list[object]:
        """`array().tolist()`: what a JSON result carries."""
        return list(self.array().tolist())

    def close(self) -> None:
        """Drop the rows (the file is freed); `len` and `last` stay."""
        if self._f is not None:
            self._f.close()
            self._f = None
        self._buf, self._buffered = [], 0


class StreamedTruth:
    """A run's truth past the bound of what its result carries: the sha256 of every row so
    far (the truth digest: rows in order are the array's C-order bytes), each agent's path
    length and the last row, updated a step at a time; nothing else is kept."""

    def __init__(self, spill: Spill, na: int) -> None:
        """Start from the rows `spill` holds (read a block at a time)."""
        self.h = hashlib.sha256()
        self.path = np.zeros(na)
        self.last: np.ndarray | None = None
        self.na = na
        # 1 MiB blocks: 16 MiB ones (and their temporaries) left the world ~26 MB larger for
        # good at the switch, in a field-100 soak (glibc keeps the freed heap)
        for block in spill.blocks(1 << 20):
            b = block.reshape(-1, na, 2)
            self.h.update(np.ascontiguousarray(b).tobytes())
            seq = b if self.last is None else np.concatenate([self.last[None], b])
            self.path += np.sqrt((np.diff(seq, axis=0) ** 2).sum(axis=-1)).sum(axis=0)
            self.last = b[-1].copy()

    def append(self, row: np.ndarray) -> None:
        r = np.array(row, dtype=np.float64).reshape(self.na, 2)
        self.h.update(r.tobytes())
        if self.last is not None:
            self.path += np.sqrt(((r - self.last) ** 2).sum(axis=-1))
        self.last = r

    def digest(self) -> str:
        return self.h.hexdigest()
