"""Are two runs the same run? Their logs compared value by value through a step count.

    python benchmarks/same_run.py --through 10800 RUN_A RUN_B [RUN_C RUN_D ...] \
        [--ignore proposals/actor_share --ignore proposals/gap_actor] [--name NAME]

Runs come in pairs. For each pair it reads every progress.csv under each run's logs/ (SB3's
logger: one row per logged step, keyed by ``time/total_timesteps``, BC rows by ``bc/step``) and
evaluations.csv, keeps the rows up to ``--through`` env steps, and compares every value as
written (the logger's full precision) except wall-clock ``time/*`` keys and the ``--ignore`` keys.
A pair is the same run when no compared value differs: with seeded, single-threaded CPU runs
that means the same computation, so what one run did after ``--through`` the other would do too
wherever nothing that differs feeds back into training. Prints a line per pair (and the
differing rows and keys); with ``--name`` writes docs/results/NAME.json. Exit status 1 when a
pair differs.
"""

from __future__ import annotations

import argparse
import csv
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
Row = dict[str, str]


def logged_rows(run_dir: Path, through: int) -> dict[str, Row]:
    """``{"step N" or "bc N": values}``: a run's progress rows up to ``through`` steps, ``time/*`` left out.

    Example:
        >>> logged_rows(Path("runs/x/seed0"), 10800)["step 6600"]["proposals/margin"]  # doctest: +SKIP
        '0.0'
    """
    files = sorted((run_dir / "logs").glob("*/progress.csv"))
    if not files:
        raise SystemExit(f"{run_dir}: no logs/*/progress.csv (give a run directory of koi-sb3 train)")
    rows: dict[str, Row] = {}
    for path in files:
        with path.open(newline="") as file:
            for row in csv.DictReader(file):
                values = {k: v for k, v in row.items() if v not in ("", None) and not k.startswith("time/")}
                if row.get("time/total_timesteps"):
                    step = int(float(row["time/total_timesteps"]))
                    if step <= through:
                        rows[f"step {step}"] = values
                elif row.get("bc/step"):
                    rows[f"bc {int(float(row['bc/step']))}"] = values
    return rows


def evaluation_rows(run_dir: Path, through: int) -> dict[str, Row]:
    """``{"eval N": row}`` of evaluations.csv up to ``through`` steps."""
    path = run_dir / "evaluations.csv"
    if not path.is_file():
        return {}
    with path.open(newline="") as file:
        return {f"eval {row['step']}": dict(row) for row in csv.DictReader(file) if int(row["step"]) <= through}


def compare_runs(a: Path, b: Path, through: int, ignore: set[str]) -> dict[str, Any]:
    """The rows both runs logged, and per row the keys whose values differ (``ignore``d keys apart)."""
    rows_a = {**logged_rows(a, through), **evaluation_rows(a, through)}
    rows_b = {**logged_rows(b, through), **evaluation_rows(b, through)}
    common = [key for key in rows_a if key in rows_b]
    differing: dict[str, list[str]] = {}
    ignored: dict[str, list[str]] = {}
    for key in common:
        keys = sorted(k for k in rows_a[key].keys() | rows_b[key].keys() if rows_a[key].get(k) != rows_b[key].get(k))
        if any(k not in ignore for k in keys):
            differing[key] = [k for k in keys if k not in ignore]
        if any(k in ignore for k in keys):
            ignored[key] = [k for k in keys if k in ignore]
    only = sorted(rows_a.keys() ^ rows_b.keys())
    return {"run_a": str(a), "run_b": str(b), "through": through, "rows_compared": len(common),
            "rows_in_one_only": only, "differing": differing, "ignored_differences": ignored,
            "same": not differing and bool(common)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR", help="run directories, in pairs")
    parser.add_argument("--through", type=int, required=True, help="compare the rows up to this many env steps")
    parser.add_argument("--ignore", action="append", default=[], metavar="KEY",
                        help="a logged key left out of the verdict (repeat for more)")
    parser.add_argument("--name", default="", help="write docs/results/NAME.json")
    args = parser.parse_args()
    if len(args.runs) % 2:
        raise SystemExit(f"give run directories in pairs: got {len(args.runs)}")
    ignore = set(args.ignore)
    pairs = [compare_runs(a, b, args.through, ignore) for a, b in zip(args.runs[::2], args.runs[1::2], strict=True)]
    for pair in pairs:
        verdict = "same" if pair["same"] else "DIFFERENT"
        print(f"{verdict}: {pair['run_a']} / {pair['run_b']}: {pair['rows_compared']} rows through "
              f"{args.through} steps; differing {sorted(pair['differing'])[:4] or 'none'}; "
              f"ignored keys differ in {len(pair['ignored_differences'])} rows")
        for key, keys in list(pair["differing"].items())[:3]:
            print(f"    {key}: {', '.join(keys[:6])}")
    if args.name:
        out = REPO / "docs" / "results" / f"{args.name}.json"
        payload = {"command": "python benchmarks/same_run.py " + shlex.join(sys.argv[1:]),
                   "date": time.strftime("%Y-%m-%d"), "pairs": pairs}
        out.write_text(json.dumps(payload, indent=1) + "\n")
        print(f"wrote {out}")
    sys.exit(0 if all(pair["same"] for pair in pairs) else 1)


if __name__ == "__main__":
    main()
