"""`isapf compare`: cells of one or more sweeps side by side, with their intervals.

Reads each sweep directory's sweep.json, keeps the rows that match every ``--where
NAME=VALUE``, and prints a markdown table (completion with its Wilson 95 % interval, capped
missions, steps of the completed missions with the t 95 % interval, the Kaplan-Meier median
of steps with capped missions censored, minimum CRB); ``--out FILE.png`` draws the same
cells as a forest plot, ``--json`` prints the selected rows.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

#: Row fields that are statistics, not a cell's coordinates.
_STAT_FIELDS = {
    "runs", "completed_frac", "steps_mean", "steps_std", "path_length_mean", "crb_mean",
    "crb_min_mean", "completed", "completed_ci95", "capped", "capped_frac", "steps_completed",
    "steps_km_median", "crb_min", "crb_min_completed", "final_rmse", "cell", "seeds", "command",
    "est_rms_median", "reach_error_median", "reach_error_p95", "reach_error_max",
    "filter_restarts", "runs_restarted", "pcrb_mean", "crb_mean_stats", "steps_km_median_reached",
}  # fmt: skip


class CompareError(ValueError):
    """Bad input to `isapf compare` (exit 2; the message names the file or flag)."""


def load_rows(dirs: list[str], where: list[str]) -> list[dict[str, Any]]:
    """The rows of the sweeps in `dirs` that match every NAME=VALUE of `where`, each with a
    "sweep" field (the directory's name)."""
    conds = []
    for w in where:
        k, sep, v = w.partition("=")
        if not sep or not k:
            raise CompareError(f"--where {w!r}: expected NAME=VALUE")
        conds.append((k.strip(), v.strip()))
    out = []
    for d in dirs:
        p = Path(d) / "sweep.json"
        try:
            summary = json.loads(p.read_text())
        except (OSError, ValueError) as e:
            raise CompareError(f"{p}: cannot read the sweep summary: {e}") from None
        fixed = summary.get("options") or {}
        for r in summary.get("rows", []):
            # an option fixed in this sweep and an axis in another is a coordinate of both
            row = {"sweep": Path(d).name, **fixed, **r}
            if all(_text(row.get(k)) == v for k, v in conds):
                out.append(row)
    if not out:
        raise CompareError("no cell matches (check the directories and --where)")
    return out


def _text(v: Any) -> str:
    if v is None:
        return "none"  # as the CLI spells it (--grid faults=none, --filter none)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def labels(rows: list[dict[str, Any]]) -> list[str]:
    """A label per row: the coordinates that differ among the rows (sweep, axes, z_is)."""
    keys = [k for k in dict.fromkeys(k for r in rows for k in r) if k not in _STAT_FIELDS]
    vary = [k for k in keys if len({_text(r.get(k)) for r in rows}) > 1 and k != "options"]
    return [", ".join(f"{k}={_text(r.get(k))}" for k in vary) or "(one cell)" for r in rows]


def _ci(ci: list[float] | None, fmt: str) -> str:
    return "" if not ci else f" [{format(ci[0], fmt)}, {format(ci[1], fmt)}]"


def table(rows: list[dict[str, Any]]) -> str:
    """The markdown table of the rows."""
    head = ("cell", "runs", "completed [95 % CI]", "capped", "steps of completed: mean "
            "[95 % CI]", "KM median steps", "min CRB m: mean [95 % CI]")  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for lab, r in zip(labels(rows), rows):
        sc = r.get("steps_completed") or {}
        crb = r.get("crb_min") or {}
        km = r.get("steps_km_median")
        cells = [
            lab,
            str(r.get("runs")),
            f"{r.get('completed_frac', 0):.2f}{_ci(r.get('completed_ci95'), '.2f')}",
            str(r.get("capped", "?")),
            "-" if sc.get("mean") is None else f"{sc['mean']:.0f}{_ci(sc.get('ci95'), '.0f')}",
            _km(km, r.get("steps_km_median_reached")),
            "-" if crb.get("mean") is None else f"{crb['mean']:.4f}{_ci(crb.get('ci95'), '.4f')}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _km(km: Any, reached: Any) -> str:
    """A Kaplan-Meier median for the table (a sweep.json of schema 1 held a string)."""
    if isinstance(km, str):
        return km
    if km is None:
        return "not reached" if reached is False else "-"
    return f"{km:.0f}"


def figure(rows: list[dict[str, Any]], path: Path) -> Path:
    """A forest plot of the rows: completion, steps of completed missions, minimum CRB."""
    from matplotlib.figure import Figure

    labs = labels(rows)
    n = len(rows)
    # the panels keep their width (3.4 in each) beside labels as long as they need
    wide = 0.058 * max((len(lab) for lab in labs), default=10)
    fig = Figure(figsize=(10.5 + wide, 1.4 + 0.32 * n), dpi=100, layout="constrained")
    axes = fig.subplots(1, 3, sharey=True)
    panels = (
        ("completed\n(fraction, Wilson 95 %)", lambda r: (r.get("completed_frac"),
                                                            r.get("completed_ci95"))),
        ("steps of completed missions\n(mean, t 95 %; o: Kaplan-Meier median)",
         lambda r: ((r.get("steps_completed") or {}).get("mean"),
                    (r.get("steps_completed") or {}).get("ci95"))),
        ("min CRB, m\n(mean, t 95 %)", lambda r: ((r.get("crb_min") or {}).get("mean"),
                                                 (r.get("crb_min") or {}).get("ci95"))),
    )  # fmt: skip
    y = list(range(n))[::-1]
    for ax, (title, get) in zip(axes, panels, strict=True):
        for yy, r in zip(y, rows):
            v, ci = get(r)
            if v is None:
                continue
            err = [[v - ci[0]], [ci[1] - v]] if ci else None
            colour = "tab:red" if r.get("capped") else "tab:blue"
            ax.errorbar([v], [yy], xerr=err, fmt="s", color=colour, capsize=3, ms=4)
            km = r.get("steps_km_median")
            if title.startswith("steps") and isinstance(km, int | float):
                ax.plot([km], [yy], "o", mfc="none", color=colour, ms=8)
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].set_yticks(y, labs, fontsize=8)
    fig.suptitle("isapf compare (red: cells with capped missions)", fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``isapf compare`` (sets ``func=cmd_compare``)."""
    from isapf.cmdline import HelpFormatter

    class _Formatter(HelpFormatter, argparse.RawDescriptionHelpFormatter):
        """Defaults shown, examples kept as written."""

    ap = subparsers.add_parser(
        "compare",
        help="a table and a figure of sweep cells side by side, with intervals",
        description="Compare the cells of one or more sweep directories (isapf sweep): a "
        "markdown table on stdout and, with --out, a forest plot.",
        epilog="example:\n  isapf compare runs/remedies --where zis=0.6 --out remedies.png",
        formatter_class=_Formatter,
    )
    ap.add_argument("dirs", nargs="+", metavar="SWEEP_DIR", help="sweep directories")
    ap.add_argument(
        "--where",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="keep the cells whose NAME is VALUE (repeatable), e.g. positions=estimated",
    )
    ap.add_argument("--out", help="write the figure to this PNG")
    ap.add_argument("--json", action="store_true", help="print the selected rows as JSON")
    ap.set_defaults(func=cmd_compare)
    return ap


def cmd_compare(args: argparse.Namespace) -> int:
    try:
        rows = load_rows(args.dirs, args.where)
    except CompareError as e:
        print(f"isapf compare: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        print(table(rows))
    if args.out:
        print(f"-> {figure(rows, Path(args.out))}", file=sys.stderr)
    return 0
