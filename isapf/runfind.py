"""Run directories you can find: the endpoint file a run writes when it starts, the check that
a run never silently overwrites another, and `--run DIR` for the commands that talk to a swarm
(`ctl`, `view`, `replay --view`), which read the endpoint and swarm the run wrote there.

A running run has no summary.json yet, so the launcher writes `endpoint.json` (endpoint,
swarm, scenario, launcher pid) as soon as its router is up; summary.json records the same
fields at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

from isapf.options import UsageError

ENDPOINT_FILE = "endpoint.json"
#: What makes a directory a run directory (a run into one refuses unless --force).
RUN_FILES = ("summary.json", "recording.mcap", ENDPOINT_FILE)
#: What --force removes before the new run (what a run writes; nothing else is touched).
_OLD_RUN = ("summary.json", "recording.mcap", ENDPOINT_FILE, "logs", "secrets")


def claim(out: Path, *, force: bool = False) -> Path:
    """Make `out` ready for a new run: refuse (UsageError, exit 2) when it holds a run
    already unless `force` (then the old run's files go), and when it cannot be written."""
    out = Path(out)
    held = [f for f in RUN_FILES if (out / f).exists()]
    if held and not force:
        raise UsageError(
            f"--out {out}: already holds a run ({', '.join(held)}); pass --force to "
            "overwrite it, or choose another --out"
        )
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".isapf-write-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise UsageError(
            f"--out {out}: cannot write the run directory: {e.strerror or e}"
        ) from None
    if held:
        for name in _OLD_RUN:
            p = out / name
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            elif p.exists() or p.is_symlink():
                p.unlink()
        for png in out.glob("*.png"):
            png.unlink()
    return out


def write_endpoint(out: Path, *, endpoint: str, swarm: str, scenario: str, **extra: Any) -> None:
    """The run's endpoint file, written atomically when its router is up."""
    d = {
        "endpoint": endpoint,
        "swarm": swarm,
        "scenario": scenario,
        "pid": os.getpid(),
        "started_unix": round(time.time(), 3),
        **extra,
    }
    tmp = Path(out) / (ENDPOINT_FILE + ".tmp")
    tmp.write_text(json.dumps(d, indent=2) + "\n")
    os.replace(tmp, Path(out) / ENDPOINT_FILE)


def run_endpoint(run_dir: str | Path) -> dict[str, Any]:
    """{"endpoint", "swarm", ...} of a run directory: its endpoint file (a running run), else
    its summary.json (a finished one); UsageError naming the directory otherwise."""
    d = Path(run_dir)
    if not d.is_dir():
        raise UsageError(f"--run {d}: no such run directory")
    for name in (ENDPOINT_FILE, "summary.json"):
        p = d / name
        if not p.is_file():
            continue
        try:
            info = json.loads(p.read_text())
        except (OSError, ValueError) as e:
            raise UsageError(f"--run {d}: unreadable {name}: {e}") from None
        if isinstance(info, dict) and info.get("endpoint") and info.get("swarm"):
            return info
        if isinstance(info, dict) and info.get("engine") == "inprocess":
            raise UsageError(f"--run {d}: an in-process run: there is no swarm to talk to")
    raise UsageError(
        f"--run {d}: no endpoint recorded ({ENDPOINT_FILE} or summary.json with endpoint and "
        "swarm); is it a run directory of `isapf run`?"
    )


def add_run_arg(p: argparse.ArgumentParser) -> None:
    """`--run DIR`: take the router endpoint and the swarm name from a run directory."""
    p.add_argument(
        "--run",
        metavar="RUNDIR",
        dest="run_dir",
        help="a run directory of `isapf run`: its router endpoint and swarm (instead of "
        "--connect and --swarm; --connect still wins if given)",
    )


def apply_run(args: argparse.Namespace) -> None:
    """With `--run DIR`, set args.connect (unless given) and args.swarm from the run; of a
    secured run (--secure), log in as its observer (DIR/secrets/observer.json5) unless
    --zenoh-config is given."""
    d = getattr(args, "run_dir", None)
    if not d:
        return
    info = run_endpoint(d)
    if not getattr(args, "connect", None):
        args.connect = [str(info["endpoint"])]
    args.swarm = str(info["swarm"])
    observer = Path(d) / "secrets" / "observer.json5"
    if observer.is_file() and not getattr(args, "zenoh_config", None):
        args.zenoh_config = str(observer)


def recorded_swarm(run_dir: str | Path) -> str | None:
    """The swarm a finished run recorded (its summary), or None (a recording alone)."""
    d = Path(run_dir)
    for name in ("summary.json", ENDPOINT_FILE):
        p = d / name if d.is_dir() else d.parent / name
        try:
            s = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(s, dict) and isinstance(s.get("swarm"), str) and s["swarm"]:
            return str(s["swarm"])
    return None
