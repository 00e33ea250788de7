"""`isapf info RUNDIR`: what a run directory holds, as `ros2 bag info` tells of a bag.

Scenario, engine and options, steps, completed, digest, nodes, faults, events (from
summary.json, or endpoint.json for a run still going), and the recording's topics with their
message counts and its duration (one pass over recording.mcap, tolerant of a cut file).
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path
from typing import Any

from isapf.options import UsageError

__all__ = ["add_parser", "describe", "recording_info"]


def _pattern(topic: str, swarm: str | None) -> str:
    """A topic with its swarm and node ids made wildcards: `isapf/*/agent/*/obs`."""
    parts = topic.split("/")
    if len(parts) >= 2 and parts[0] == "isapf":
        parts[1] = "<swarm>" if swarm is None or parts[1] == swarm else parts[1]
        if len(parts) >= 4 and parts[2] in ("agent", "anchor", "hello", "alive", "fault"):
            parts[-1 if parts[2] in ("hello", "alive", "fault") else 3] = "*"
    return "/".join(parts)


def recording_info(path: Path, swarm: str | None = None) -> dict[str, Any]:
    """Topics (exact and grouped), message counts, first/last log time and whether the file
    was closed, from one pass over the recording."""
    from isapf.record_reader import _iter_all, find_mcaps

    parts = find_mcaps(path)  # a split recording (--split-every, --split-mb) is one run
    mcap = parts[0]
    counts: Counter[str] = Counter()
    t0 = t1 = None
    closed, bad, meta = 0, 0, False
    for part in parts:
        for kind, a, _b, c in _iter_all(part):
            if kind == "message":
                counts[a] += 1
                t0 = c if t0 is None or c < t0 else t0
                t1 = c if t1 is None or c > t1 else t1
            elif kind == "footer":
                closed += 1
            elif kind == "bad":
                bad += 1
            elif kind == "metadata":
                meta = True
    complete = closed == len(parts)
    groups: Counter[str] = Counter()
    n_topics: Counter[str] = Counter()
    for t, n in counts.items():
        g = _pattern(t, swarm)
        groups[g] += n
        n_topics[g] += 1
    return {
        "path": str(mcap),
        "files": [str(f) for f in parts],
        "bytes": sum(f.stat().st_size for f in parts),
        "messages": sum(counts.values()),
        "topics": dict(sorted(counts.items())),
        "topic_groups": {g: {"topics": n_topics[g], "messages": groups[g]} for g in sorted(groups)},
        "start_ns": t0,
        "end_ns": t1,
        "duration_s": None if t0 is None or t1 is None else round((t1 - t0) / 1e9, 3),
        "complete": complete,
        "bad": bad,
        "metadata": meta,
    }


def check_recording(run_dir: str | Path) -> None:
    """UsageError unless the run directory's recording holds a readable step (a file of junk,
    or one cut before its first step, has nothing to plot)."""
    from isapf.record_reader import read_run

    try:
        rec = read_run(run_dir)
    except (OSError, FileNotFoundError) as e:
        raise UsageError(f"{run_dir}: unreadable recording: {e}") from None
    if rec.steps < 0:
        raise UsageError(
            f"{rec.path}: no readable step in this recording ({sum(rec.counts.values())} "
            f"messages, {rec.bad} unreadable records): not an isapf recording, or cut short "
            "before its first step"
        )


def describe(run_dir: str | Path) -> dict[str, Any]:
    """Everything `isapf info` shows, as a dict (UsageError for a directory that is no run)."""
    d = Path(run_dir)
    if not d.is_dir():
        raise UsageError(f"{d}: no such run directory")
    if (d / "sweep.json").is_file() and not (d / "summary.json").is_file():
        raise UsageError(f"{d}: a sweep directory (sweep.json): see isapf compare {d}")
    out: dict[str, Any] = {"dir": str(d)}
    summary = None
    for name in ("summary.json", "endpoint.json"):
        p = d / name
        if p.is_file():
            try:
                summary = json.loads(p.read_text())
            except (OSError, ValueError) as e:
                raise UsageError(f"{p}: unreadable: {e}") from None
            out["source"] = name
            break
    has_rec = (d / "recording.mcap").is_file() or any(d.glob("*.mcap"))
    if summary is None and not has_rec:
        raise UsageError(f"{d}: not a run directory (no summary.json, endpoint.json or recording)")
    s = summary or {}
    out["running"] = out.get("source") == "endpoint.json"
    for k in ("scenario", "engine", "mode", "seed", "zis", "positions", "swarm", "endpoint"):
        if k in s:
            out[k] = s[k]
    for k in ("steps", "completed", "truth_digest", "wall_s", "aborted", "error"):
        if k in s:
            out[k] = s[k]
    if "options" in s:
        out["options"] = s["options"]
    if "nodes" in s:
        roles = Counter(str(n.get("role")) for n in s["nodes"])
        out["nodes"] = dict(sorted(roles.items()))
    if "agents" in s:
        out["agents"] = {
            k: {"completed": v.get("completed"), "steps": v.get("steps")}
            for k, v in s["agents"].items()
        }
    if "faults" in s:
        out["faults"] = s["faults"]
    if "events" in s:
        out["events"] = s["events"]
    if has_rec:
        try:
            out["recording"] = recording_info(d, s.get("swarm"))
        except (OSError, FileNotFoundError) as e:
            out["recording"] = {"error": str(e)}
    return out


def _fault_line(f: dict[str, Any]) -> str:
    where = f.get("node") or f.get("target") or ""
    when = f"step {f.get('step')}" if f.get("step") is not None else ""
    dur = f" for {f['duration']:g}" if isinstance(f.get("duration"), int | float) else ""
    applied = "" if f.get("applied", True) else " (not applied)"
    return f"{f.get('id') or f.get('kind')}: {f.get('kind')} {where} {when}{dur}{applied}".rstrip()


def text(info: dict[str, Any]) -> str:
    """The human-readable form (what `isapf info` prints)."""
    rows: list[tuple[str, str]] = [("run directory", info["dir"])]
    if info.get("running"):
        rows.append(("state", "running (no summary yet): endpoint.json only"))
    for k, label in (("scenario", "scenario"), ("engine", "engine"), ("mode", "mode"),
                     ("seed", "seed"), ("zis", "z_is"), ("positions", "positions"),
                     ("swarm", "swarm"), ("endpoint", "endpoint")):  # fmt: skip
        if k in info:
            rows.append((label, str(info[k])))
    if "steps" in info:
        rows.append(("steps", str(info["steps"])))
    if "completed" in info:
        rows.append(("completed", "yes" if info["completed"] else "no"))
    if info.get("aborted"):
        rows.append(("aborted", str(info["aborted"])))
    if info.get("error"):
        rows.append(("error", str(info["error"])))
    if "truth_digest" in info:
        rows.append(("digest", str(info["truth_digest"])))
    if "wall_s" in info:
        rows.append(("wall time", f"{info['wall_s']:.2f} s"))
    if "options" in info:
        from isapf.options import BY_NAME

        changed = {
            k: v for k, v in info["options"].items() if k in BY_NAME and BY_NAME[k].default != v
        }
        rows.append(
            ("options", ", ".join(f"{k}={v}" for k, v in changed.items()) or "defaults (paper)")
        )
    if "nodes" in info:
        rows.append(("nodes", ", ".join(f"{n} {r}" for r, n in info["nodes"].items())))
    if "agents" in info:
        for k, v in info["agents"].items():
            rows.append(
                (f"  {k}", f"{'completed' if v['completed'] else 'not completed'} in {v['steps']}")
            )
    if "faults" in info:
        rows.append(("faults", str(len(info["faults"])) if info["faults"] else "none"))
        rows += [("", _fault_line(f)) for f in info["faults"]]
    if "events" in info:
        ev = info["events"]
        rows.append(("events", ", ".join(f"{k} {v}" for k, v in ev.items()) or "none"))
    rec = info.get("recording")
    if rec and "error" not in rec:
        files = rec.get("files") or [rec["path"]]
        more = f", {len(files)} files read as one run" if len(files) > 1 else ""
        rows.append(("recording", f"{rec['path']} ({rec['bytes'] / 1e6:.2f} MB{more})"))
        rows.append(
            ("duration", "-" if rec["duration_s"] is None else f"{rec['duration_s']:.3f} s")
        )
        state = "closed" if rec["complete"] else "cut short (no footer: killed or still writing)"
        rows.append(("messages", f"{rec['messages']} ({state}; {rec['bad']} unreadable)"))
        rows.append(("topics", f"{len(rec['topics'])} in {len(rec['topic_groups'])} groups"))
        w = max((len(g) for g in rec["topic_groups"]), default=0)
        for g, v in rec["topic_groups"].items():
            many = f" ({v['topics']} topics)" if v["topics"] > 1 else ""
            rows.append(("", f"{g:<{w}}  {v['messages']:>8}{many}"))
    elif rec:
        rows.append(("recording", rec["error"]))
    width = max(len(k) for k, _ in rows)
    return "\n".join(
        f"{k + ':' if k and not k.startswith(' ') else k:<{width + 1}} {v}" for k, v in rows
    )


def cmd_info(args: argparse.Namespace) -> int:
    info = describe(args.dir)
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        print(text(info))
    return 0


def add_parser(sub: Any) -> None:
    from isapf.cmdline import HelpFormatter

    p = sub.add_parser(
        "info",
        help="describe a run directory (scenario, steps, digest, faults, topics)",
        description="What a run directory holds, as `ros2 bag info` tells of a bag: "
        "scenario, engine, options that differ from the defaults, steps, completed, truth "
        "digest, nodes, faults, events, and the recording's topics with message counts and "
        "duration. A run still going shows its endpoint.json.",
        epilog="examples:\n  isapf info runs/demo\n  isapf info runs/demo --json | jq .steps",
        formatter_class=HelpFormatter,
    )
    p.add_argument("dir", metavar="RUNDIR", help="a run directory (of isapf run or isapf world)")
    p.add_argument("--json", action="store_true", help="machine-readable")
    p.set_defaults(func=cmd_info)
