"""A sweep's finished runs as a results file: per task and setting, each seed's BC and final success (deployed
and actor alone), the interquartile means over seeds with their 95% intervals, and paired comparisons.

    koi-sb3 sweep benchmarks/specs/hard_tasks.toml                # the runs (resumable)
    python benchmarks/sweep_results.py benchmarks/specs/hard_tasks.toml --compare koi rot --name hard_tasks

Only finished runs count: a run still going would score its last evaluation so far. Each ``--compare METHOD
BASELINE`` (settings as the sweep's summary names them) adds, per task, the probability that METHOD beats
BASELINE (:func:`koi_sb3.runs.statistics.compare_records`: paired where both start from the same BC per
seed). Writes docs/results/NAME.json (the spec, the machine, the code revisions the runs ran) and prints the
table (``python benchmarks/report.py NAME`` prints it again).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

from cost import machine

REPO = Path(__file__).resolve().parents[1]


def sweep_results(spec_path: Path, compare: list[tuple[str, str]]) -> dict[str, Any]:
    """The spec's finished runs, as :func:`koi_sb3.runs.sweep.summarise_sweep` finds them: ``records`` with their
    ``intervals``, ``comparisons`` of each ``(method, baseline)``, the code ``revisions`` the runs ran and how many
    ``runs`` finished."""
    from koi_sb3.runs.statistics import REPS
    from koi_sb3.runs.sweep import load_spec, run_status, summarise_sweep

    spec = load_spec(spec_path)
    finished = [run for run in spec.runs() if run_status(run.run_dir) == "done"]
    if not finished:
        raise SystemExit(f"no finished runs under {spec.root}: run `koi-sb3 sweep {spec_path}`")
    labels = {run.label for run in finished}
    for pair in compare:
        unknown = [label for label in pair if label not in labels]
        if unknown:
            raise SystemExit(f"--compare {shlex.join(pair)}: no finished runs of {', '.join(unknown)}; "
                             f"the settings are {', '.join(sorted(labels))}")
    summary = summarise_sweep(spec, write=False, compare=compare, finished_only=True, reps=REPS)
    revisions = sorted({json.loads((run.run_dir / "config.json").read_text()).get("git_revision") or "unknown"
                        for run in finished})
    return {"spec": str(spec_path), "revisions": revisions,
            "runs": {"finished": summary.finished, "in_spec": summary.runs},
            "records": summary.records, "comparisons": summary.comparisons}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("spec", type=Path, help="the sweep spec (benchmarks/specs/hard_tasks.toml)")
    parser.add_argument("--compare", nargs=2, action="append", default=[], metavar=("METHOD", "BASELINE"))
    parser.add_argument("--name", required=True, help="results file name in docs/results/")
    args = parser.parse_args()
    from koi_sb3._files import atomic_write_text

    results = sweep_results(args.spec, [tuple(pair) for pair in args.compare])
    command = "python benchmarks/sweep_results.py " + shlex.join(sys.argv[1:])
    out = REPO / "docs" / "results" / f"{args.name}.json"
    atomic_write_text(out, json.dumps({"command": command, "machine": machine(), "date": time.strftime("%Y-%m-%d"),
                                       **results}, indent=1) + "\n")
    sys.path.insert(0, str(REPO / "benchmarks"))
    from report import table

    print(table(args.name))


if __name__ == "__main__":
    main()
