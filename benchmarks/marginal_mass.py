"""Where a run's KOI marginal puts its mass: before the demo succeeds, or on the goal it then holds?

A full-length demo (``demo_length=full``) succeeds early and holds the goal for the rest of its
150 steps; KOI's Gaussians sit on the key states, all of which come by the first success, so its
marginal moves mass from the goal the demo holds to the approach. For each run directory this reads
the run's demo and key states and prints the demo's first success (the state index), the key
states, and the share of the marginal on states up to ``--after`` states past the first success,
beside the share ROT's uniform marginal puts there (the count of those states over the demo's N + 1).
With ``--marginal PRESET`` the run's key states are weighed with that preset instead of the run's own
marginal (``held-goal``: the goal's amplitude spread over the held goal).

    python benchmarks/marginal_mass.py RUN_DIR [RUN_DIR ...] [--after 10] [--marginal held-goal] [--name marginal_mass]
    python benchmarks/marginal_mass.py --records s27_marginal_mass --marginal held-goal --name NAME

``--records NAME`` reads the demos' lengths, first successes and key states from an earlier results
file (docs/results/NAME.json) instead of run directories, for runs that are gone.

Reads files only (under a second). Results: docs/results/NAME.json with the machine; a table printed last.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from cost import machine  # benchmarks/ is the script's folder

from koi_sb3.choices import MARGINAL_PRESETS
from koi_sb3.demos import load_demos
from koi_sb3.keystates import InfoFlagSemantic, koi_weights, load_key_states

REPO = Path(__file__).resolve().parents[1]


def marginal_mass(run_dir: Path, after: int, flag: str, preset: str | None = None) -> dict[str, Any]:
    """The first success and the KOI/uniform mass up to ``after`` states past it, for demo 0 of a run.

    ``preset`` weighs the run's key states with that marginal preset; None reads the run's own weights.

    Example: a door-unlock run gives ``{"first_success": 21, "koi_mass": 0.50, "uniform_mass": 0.21, ...}``.
    """
    demos_path, keys_path = run_dir / "demos.npz", run_dir / "keystates.json"
    for path in (demos_path, keys_path):
        if not path.is_file():
            raise SystemExit(f"{run_dir} is not a KOI run directory: {path.name} is missing")
    demo = load_demos(demos_path)[0]
    keys = load_key_states(keys_path, [demo])[0]
    if flag not in demo.infos:
        raise SystemExit(f"{demos_path} has no info flag {flag!r}; it has {', '.join(sorted(demo.infos)) or 'none'}")
    try:  # the first state at which the flag is true, as the info semantic source finds it
        first = InfoFlagSemantic((flag,))(demo)[0]
    except ValueError as error:
        raise SystemExit(f"{demos_path}: {error}") from None
    weights = np.asarray(keys.weights, dtype=float)
    end = min(len(weights), first + after + 1)
    record = {"run": str(run_dir), "marginal": "the run's", "states": len(weights), "first_success": first,
              "semantic": [int(k) for k in keys.semantic], "motion": [int(k) for k in keys.motion],
              "through_state": end - 1, "koi_mass": float(weights[:end].sum()), "uniform_mass": end / len(weights)}
    return reweighed(record, preset)


def reweighed(record: dict[str, Any], preset: str | None) -> dict[str, Any]:
    """An earlier record of :func:`marginal_mass` with its key states weighed by ``preset``."""
    if preset is None:
        return record
    weights = koi_weights(record["states"], record["semantic"], record["motion"], preset)
    end = record["through_state"] + 1
    return record | {"marginal": preset, "koi_mass": float(weights[:end].sum())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="*", type=Path, help="run directories with demos.npz and keystates.json")
    parser.add_argument("--records", metavar="NAME",
                        help="reweigh the records of docs/results/NAME.json instead (their --after is kept)")
    parser.add_argument("--after", type=int, default=10, help="states past the first success to count (default 10)")
    parser.add_argument("--flag", default="success", help="the demo's info flag for success (default success)")
    parser.add_argument("--marginal", choices=MARGINAL_PRESETS,
                        help="weigh the run's key states with this preset (default: the run's own marginal)")
    parser.add_argument("--name", default="marginal_mass", help="results file name in docs/results/")
    args = parser.parse_args()
    if args.after < 0:
        parser.error(f"--after takes a count of states >= 0; got {args.after}")
    if bool(args.runs) == bool(args.records):
        parser.error("give run directories or --records NAME, not both or neither")
    if args.records and not args.marginal:
        parser.error("--records reweighs an earlier file's key states: it needs --marginal PRESET")
    if args.records:
        path = REPO / "docs" / "results" / f"{args.records}.json"
        if not path.is_file():
            parser.error(f"--records {args.records}: no results file {path}")
        records = [reweighed(r, args.marginal) for r in json.loads(path.read_text())["records"]]
    else:
        records = [marginal_mass(run, args.after, args.flag, args.marginal) for run in args.runs]
    out = REPO / "docs" / "results" / f"{args.name}.json"
    command = "python benchmarks/marginal_mass.py " + shlex.join(sys.argv[1:])
    out.write_text(json.dumps({"command": command, "machine": machine(), "date": time.strftime("%Y-%m-%d"),
                               "records": records}, indent=1) + "\n")
    header = ("run", "states", "success", "semantic", "motion", "KOI mass", "uniform")
    print(f"{header[0]:60s} " + " ".join(f"{h:>{w}s}" for h, w in zip(header[1:], (6, 7, 14, 14, 8, 7), strict=True)))
    for r in records:
        print(f"{r['run'][-60:]:60s} {r['states']:6d} {r['first_success']:7d} {r['semantic']!s:>14s} "
              f"{r['motion']!s:>14s} {r['koi_mass']:8.2f} {r['uniform_mass']:7.2f}")
    print(f"mass on states up to {args.after} past the first success; wrote {out}")


if __name__ == "__main__":
    main()
