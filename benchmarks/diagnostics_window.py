"""Runs' logged diagnostics side by side: the mean and largest value of each over a window of env steps.

    python benchmarks/diagnostics_window.py --after 10000 --through 40000 RUN_DIR [RUN_DIR ...] [--name NAME]

Reads each run's ``logs/from_step_N/progress.csv`` files (``koi_sb3.runs.plots.read_diagnostics``: one value per
logged step) and prints a markdown table, one row per run: for each key (default: the calibrated margin's
``proposals/*`` records) the mean over the records logged at steps in ``(--after, --through]`` and, for the
margin, the largest. With ``--name`` it also writes docs/results/NAME.json with the command. This is where
docs/benchmarks.md's "margin 0.09 on average, the actor on 59% of steps" figures come from.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from koi_sb3._files import atomic_write_text
from koi_sb3.runs.plots import DIAGNOSTIC_PANELS, read_diagnostics

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
DEFAULT_KEYS = ("proposals/margin", "proposals/actor_share", "proposals/gap_actor", "proposals/gap_bc")
KNOWN_KEYS = sorted({key for keys in DIAGNOSTIC_PANELS.values() for key in keys})


def window_stats(run_dir: Path, keys: Sequence[str], after: float, through: float) -> dict[str, dict[str, float]]:
    """``{key: {"mean", "max", "records"}}`` over the records of ``run_dir`` logged at steps in ``(after, through]``;
    a key with no record there is left out.

    Example:
        >>> window_stats(Path("runs/x/seed1"), ["proposals/margin"], 10000, 40000)  # doctest: +SKIP
        {'proposals/margin': {'mean': 0.09, 'max': 0.54, 'records': 50}}
    """
    if not (run_dir / "logs").is_dir():
        raise SystemExit(f"{run_dir} is not a run directory: it has no logs/ folder")
    data = read_diagnostics(run_dir)
    stats = {}
    for key in keys:
        if key not in data:
            continue
        steps, values = data[key]
        inside = values[(steps > after) & (steps <= through)]
        if inside.size:
            stats[key] = {"mean": float(np.mean(inside)), "max": float(np.max(inside)), "records": int(inside.size)}
    return stats


def markdown(rows: dict[str, dict[str, dict[str, float]]], keys: Sequence[str]) -> str:
    header = "| run | records | " + " | ".join(f"{key.split('/')[1]} (mean)" for key in keys) + " | margin (largest) |"
    lines = [header, "|" + "---|" * (len(keys) + 3)]
    for run, stats in rows.items():
        count = max((s["records"] for s in stats.values()), default=0)
        cells = [f"{stats[key]['mean']:.2f}" if key in stats else "-" for key in keys]
        largest = f"{stats['proposals/margin']['max']:.2f}" if "proposals/margin" in stats else "-"
        lines.append(f"| {run} | {count} | " + " | ".join(cells) + f" | {largest} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR")
    parser.add_argument("--after", type=float, default=0.0, help="env steps: records after this step (default 0)")
    parser.add_argument("--through", type=float, default=float("inf"), help="env steps: records up to this step")
    parser.add_argument("--key", action="append", dest="keys", metavar="KEY",
                        help=f"a logged record (repeatable; default {', '.join(DEFAULT_KEYS)})")
    parser.add_argument("--name", help="also write docs/results/NAME.json")
    args = parser.parse_args()
    keys = args.keys or list(DEFAULT_KEYS)
    unknown = [key for key in keys if key not in KNOWN_KEYS]
    if unknown:
        parser.error(f"--key {unknown[0]!r} is not a diagnostics record; known: {', '.join(KNOWN_KEYS)}")
    if not args.through > args.after:
        parser.error(f"--through ({args.through:g}) must be above --after ({args.after:g})")
    rows = {str(run): window_stats(run, keys, args.after, args.through) for run in args.runs}
    print(markdown(rows, keys))
    empty = [run for run, stats in rows.items() if not stats]
    if empty:
        print(f"note: no record of {', '.join(keys)} in the window in {', '.join(empty)}", file=sys.stderr)
    if args.name:
        command = "python " + shlex.join(["benchmarks/diagnostics_window.py", *sys.argv[1:]])
        out = RESULTS / f"{args.name}.json"
        atomic_write_text(out, json.dumps({"command": command, "date": time.strftime("%Y-%m-%d"),
                                           "window": [args.after, args.through], "runs": rows}, indent=2) + "\n")
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
