"""The README's quickstart, timed at two (or more) revisions of this repository, side by side.

    python benchmarks/quickstart_time.py --revisions 5599de6 HEAD --repeats 2 [--name quickstart_time]

Each revision is checked out into its own git worktree (a temporary folder, removed afterwards) and
the README's training command (``koi-sb3 train --task door-unlock-v3 --steps 10000 --bc-steps
20000 --eval-episodes 10``, or ``--args``) runs from it in a fresh process with this venv's
packages, the revisions taking turns ``--repeats`` times so that they share the machine's load.
For each run it records the whole command's wall-clock time, its CPU time (user and system; less
moved by other work on the machine than the wall clock, though not unmoved), the fine-tuning part
of the wall clock (SB3's ``time/time_elapsed`` at the last logged step: ``learn`` with its
evaluations) and the success of every evaluation. Writes docs/results/NAME.json and prints a table;
the wall-clock figures mean something on idle cores only.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import os
import resource
import shlex
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from cost import machine, speed_flags  # benchmarks/ is the script's folder

REPO = Path(__file__).resolve().parents[1]
README_ARGS = "--task door-unlock-v3 --steps 10000 --bc-steps 20000 --eval-episodes 10"
# `koi_sb3_cli` is the package name setup.cfg gives cli/; a checkout run from its own folder needs it on the path.
LAUNCH = "import sys; from koi_sb3_cli.main import app; sys.argv[0] = 'koi-sb3'; app()"


@contextlib.contextmanager
def checkouts(revisions: list[str]) -> Iterator[dict[str, Path]]:
    """``{revision: folder}``: a detached git worktree of each at ``folder/tree``, removed afterwards.

    ``folder/path`` links ``koi_sb3_cli`` to the tree's cli/ (setup.cfg's name for it), so that with
    :func:`launch_env` the tree's code is imported, not the installed checkout's.
    """
    with tempfile.TemporaryDirectory(prefix="koi-quickstart-") as scratch:
        folders: dict[str, Path] = {}
        try:
            for index, revision in enumerate(revisions):
                folder = folders[revision] = Path(scratch) / f"rev{index}"
                subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "--quiet", str(folder / "tree"),
                                revision], check=True)
                (folder / "path").mkdir()
                (folder / "path" / "koi_sb3_cli").symlink_to(folder / "tree" / "cli")
            yield folders
        finally:
            for folder in folders.values():
                subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(folder / "tree")],
                               check=False)


def launch_env(folder: Path) -> dict[str, str]:
    """The environment that makes a Python process import ``folder``'s checkout."""
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(folder / "path"), str(folder / "tree")])}


def fine_tuning_seconds(run_dir: Path) -> float:
    """SB3's ``time/time_elapsed`` at the last logged step of the run's ``learn``."""
    elapsed = 0.0
    for path in sorted((run_dir / "logs").glob("*/progress.csv")):
        with path.open(newline="") as file:
            for row in csv.DictReader(file):
                if row.get("time/time_elapsed"):
                    elapsed = float(row["time/time_elapsed"])
    return elapsed


def run_once(folder: Path, args: str, out: Path) -> dict[str, Any]:
    used = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", LAUNCH, "train", *shlex.split(args), "--out", str(out)],
                          cwd=folder / "tree", env=launch_env(folder), capture_output=True, text=True)
    seconds = time.perf_counter() - start
    now = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_seconds = (now.ru_utime + now.ru_stime) - (used.ru_utime + used.ru_stime)
    if done.returncode != 0:
        raise SystemExit(f"the quickstart failed at {folder / 'tree'} (exit {done.returncode}):\n{done.stderr[-3000:]}")
    with (out / "evaluations.csv").open(newline="") as file:
        success = [float(row["success_rate"]) for row in csv.DictReader(file)]
    return {"seconds": seconds, "cpu_seconds": cpu_seconds, "fine_tuning_seconds": fine_tuning_seconds(out),
            "success": success}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--revisions", nargs="+", required=True, help="git revisions to time (at least one)")
    parser.add_argument("--repeats", type=int, default=2, help="runs of each revision, taking turns")
    parser.add_argument("--args", default=README_ARGS, help="the arguments of `koi-sb3 train` (no --out)")
    parser.add_argument("--name", default="quickstart_time", help="results file name in docs/results")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    commits = {}
    for revision in args.revisions:
        found = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--verify", f"{revision}^{{commit}}"],
                               capture_output=True, text=True)
        if found.returncode != 0:
            parser.error(f"--revisions: {revision!r} is not a commit of {REPO}")
        commits[revision] = found.stdout.strip()
    runs: dict[str, list[dict[str, Any]]] = {revision: [] for revision in args.revisions}
    with checkouts(args.revisions) as folders:
        for repeat in range(args.repeats):
            for revision, folder in folders.items():
                result = run_once(folder, args.args, folder / f"run{repeat}")
                runs[revision].append(result)
                print(f"{revision} run {repeat}: {result['seconds']:.1f} s, CPU {result['cpu_seconds']:.1f} s "
                      f"(fine-tuning {result['fine_tuning_seconds']:.0f} s), success {result['success']}")
    flags = speed_flags()
    first = args.revisions[0]

    def fastest(rows: list[dict[str, Any]], key: str) -> float:
        return min(row[key] for row in rows)

    summary: dict[str, dict[str, Any]] = {
        revision: {"commit": commits[revision], "fastest_seconds": fastest(rows, "seconds"),
                   "least_cpu_seconds": fastest(rows, "cpu_seconds"),
                   "ratio_to_first": fastest(rows, "seconds") / fastest(runs[first], "seconds"),
                   "cpu_ratio_to_first": fastest(rows, "cpu_seconds") / fastest(runs[first], "cpu_seconds"),
                   "runs": rows}
        for revision, rows in runs.items()}
    payload = {"command": "python benchmarks/quickstart_time.py --revisions " + " ".join(args.revisions)
                          + f" --repeats {args.repeats}" + (f" --args {shlex.quote(args.args)}"
                                                            if args.args != README_ARGS else "")
                          + (f" --name {args.name}" if args.name != "quickstart_time" else ""),
               "train_args": args.args, "machine": machine(), "cpu_flags": flags,
               "date": time.strftime("%Y-%m-%d"), "revisions": summary}
    out = REPO / "docs" / "results" / f"{args.name}.json"
    out.write_text(json.dumps(payload, indent=1) + "\n")
    print(f"{payload['machine']} ({', '.join(flags)})")
    print(f"{'revision':>14s} {'fastest, s':>10s} {'ratio':>6s} {'least CPU, s':>12s} {'ratio':>6s}  "
          "success of each run")
    for revision, row in summary.items():
        print(f"{revision:>14s} {row['fastest_seconds']:10.1f} {row['ratio_to_first']:6.2f} "
              f"{row['least_cpu_seconds']:12.1f} {row['cpu_ratio_to_first']:6.2f}  "
              + "; ".join(" ".join(f"{s:.2f}" for s in r["success"]) for r in row["runs"]))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
