"""Where a run was made: summary.json's `provenance` block and the short platform tag.

The truth digest is the same on every CPU (docs/ARCHITECTURE.md, "Determinism"); what it still
depends on is the software (isapf, numpy, Python), and what else a run reports (timings, the
world's strip CRB) may depend on the machine. This block names both, so that a published
seed and digest say what reproduces them.
"""

from __future__ import annotations

import functools
import os
import platform
import shlex
import subprocess
import sys
from datetime import UTC, datetime, timedelta
from importlib import metadata
from pathlib import Path
from typing import Any

from isapf import __version__

_ROOT = Path(__file__).resolve().parent.parent


def _git_commit() -> dict[str, Any] | None:
    """The checkout's commit (and whether its tree is dirty), when isapf runs from one."""
    if not (_ROOT / ".git").exists():
        return None
    try:
        head = subprocess.run(
            ["git", "-C", str(_ROOT), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(_ROOT), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": head, "dirty": bool(dirty)}


def _numpy() -> dict[str, Any]:
    import numpy as np

    info: dict[str, Any] = {"version": np.__version__}
    try:
        from numpy._core import _multiarray_umath as mu  # type: ignore[attr-defined]

        feats = mu.__cpu_features__
        info["simd_baseline"] = list(mu.__cpu_baseline__)
        info["simd_found"] = [d for d in mu.__cpu_dispatch__ if feats.get(d)]
        info["simd_not_found"] = [d for d in mu.__cpu_dispatch__ if not feats.get(d)]
    except (ImportError, AttributeError):
        pass
    disabled = os.environ.get("NPY_DISABLE_CPU_FEATURES")
    if disabled:
        info["disabled"] = disabled
    return info


def _blas() -> list[dict[str, Any]]:
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return []
    import numpy  # noqa: F401  (loads its BLAS, so that threadpoolctl sees it)

    return [
        {
            "name": lib.get("internal_api"),
            "version": lib.get("version"),
            "core_type": lib.get("architecture"),
            "threads": lib.get("num_threads"),
            "library": Path(str(lib.get("filepath", ""))).name,
        }
        for lib in threadpool_info()
        if lib.get("user_api") == "blas"
    ]


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _dist_version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


@functools.cache
def _static() -> dict[str, Any]:
    """What does not change within a process: software and machine."""
    libc, libc_version = platform.libc_ver()
    return {
        "isapf": __version__,
        "git": _git_commit(),
        "python": platform.python_version(),
        "python_implementation": platform.python_implementation(),
        "numpy": _numpy(),
        "blas": _blas(),
        "eclipse_zenoh": _dist_version("eclipse-zenoh"),
        "libc": {"name": libc or None, "version": libc_version or None},
        "machine": platform.machine(),
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "os": f"{platform.system()} {platform.release()}",
    }


def provenance(wall_s: float | None = None, argv: list[str] | None = None) -> dict[str, Any]:
    """summary.json's `provenance`: the software and machine, the command line and the UTC
    start (now less the run's wall time)."""
    now = datetime.now(UTC)
    start = now - timedelta(seconds=wall_s or 0.0)
    return {
        **_static(),
        "command": shlex.join(sys.argv if argv is None else argv),
        "started_utc": start.isoformat(timespec="milliseconds").replace("+00:00", "Z"),
    }


def platform_tag(p: dict[str, Any] | None = None) -> str:
    """One line for the terminal: CPU, numpy and its SIMD level, BLAS and core type."""
    p = p or _static()
    npy = p.get("numpy") or {}
    simd = (npy.get("simd_found") or npy.get("simd_baseline") or ["?"])[-1]
    blas = (p.get("blas") or [{}])[0]
    blas_s = " ".join(str(x) for x in (blas.get("name"), blas.get("core_type")) if x) or "no BLAS"
    libc = p.get("libc") or {}
    return (
        f"{p.get('machine')} {p.get('cpu')}; numpy {npy.get('version')} ({simd}); {blas_s}; "
        f"{libc.get('name') or 'libc'} {libc.get('version') or '?'}; Python {p.get('python')}"
    )
