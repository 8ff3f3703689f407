"""Issue 11's criteria on the six paper tasks, judged from results files of benchmarks/sample_efficiency.py.

    python benchmarks/criteria.py --koi "koi[ibrl-relative]" --rot "rot[ibrl-relative]" \
        paper_protocol_ibrl_drawer_open koi_rot_button_press koi_rot_door_open \
        koi_rot_door_unlock_drawer_close paper_protocol_bin_picking s10_rot_bin_picking

Each NAME is docs/results/NAME.json (or a path to a .json file). KOI's runs are the records labelled
--koi, ROT's those labelled --rot; BC is each KOI run's step-0 evaluation. With --pool, records of
one task and label from several files are pooled as disjoint seeds (give each seed in one file only).
Prints a markdown table (koi_sb3.summary.criteria_table) and a one-line count. The ahead-of-ROT cell
says whether each seed's pair started from one BC policy ("one BC": the step-0 evaluations returned the
same to every digit; results files from session 25 on keep that return) or, for older files, whether
both ran on one CPU (config.json's ``cpu``): on another instruction set a seed can start from another BC.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from koi_sb3.summary import PAPER_TASKS, criteria_table, judge_criteria

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"


def results_path(name: str) -> Path:
    path = Path(name) if name.endswith(".json") else RESULTS / f"{name}.json"
    if not path.is_file():
        raise SystemExit(f"no results file {path} (give a NAME of docs/results/NAME.json or a .json path)")
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", nargs="+", metavar="NAME")
    parser.add_argument("--koi", required=True, help="label of KOI's runs, e.g. koi[ibrl-relative]")
    parser.add_argument("--rot", required=True, help="label of ROT's runs, e.g. rot[ibrl-relative]")
    parser.add_argument("--tasks", nargs="+", default=list(PAPER_TASKS))
    parser.add_argument("--pool", action="store_true",
                        help="pool records of one task and label from several files as disjoint seeds (default: "
                             "judge the one with the most seeds)")
    args = parser.parse_args()
    records = [row for name in args.results for row in json.loads(results_path(name).read_text())["results"]]
    labels = sorted({row["method"] for row in records})
    if args.koi not in labels:
        raise SystemExit(f"no run labelled {args.koi!r} in the results given; their labels: {', '.join(labels)}")
    if args.rot not in labels:  # the other criteria can still be judged
        print(f"note: no run labelled {args.rot!r} in the results given (their labels: {', '.join(labels)}); "
              "the ahead-of-ROT row is left unjudged", file=sys.stderr)
    try:
        verdicts = judge_criteria(records, args.koi, args.rot, tasks=args.tasks, pool=args.pool)
    except ValueError as error:  # records that cannot be pooled: say which, without a traceback
        raise SystemExit(f"criteria.py: {error}") from None
    print(criteria_table(verdicts))
    met = {name: sum(bool(getattr(v, name)) for v in verdicts)
           for name in ("final_at_least_bc", "no_collapse", "reaches_target", "ahead_of_rot")}
    print(f"\nCommand: `python {shlex.join(sys.argv)}`. Tasks met (of {len(verdicts)}): "
          + ", ".join(f"{k} {n}" for k, n in met.items()))


if __name__ == "__main__":
    main()
