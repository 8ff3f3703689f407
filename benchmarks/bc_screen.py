"""The BC screen's table: BC's success from one demo on every Meta-World task, from the sweep's run directories.

    koi-sb3 sweep benchmarks/specs/bc_screen.toml      # the runs (resumable)
    python benchmarks/bc_screen.py runs/sweeps/bc_screen [--name bc_screen]

Each run is `koi-sb3 train --method bc --steps 0 --bc-steps 20000 --eval-episodes 50` under the paper protocol:
its step-0 evaluation is BC's success on 50 random variations. Writes docs/results/NAME.json (the spec, the
machine, one row per task) and prints the table (``python benchmarks/report.py NAME`` prints it again).
"""

from __future__ import annotations

import argparse
import csv
import json
import shlex
import sys
import time
from pathlib import Path

from cost import machine

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("root", type=Path, help="the sweep's root (runs/sweeps/bc_screen)")
    parser.add_argument("--name", default="bc_screen")
    args = parser.parse_args()
    from koi_sb3.demos import load_demos

    rows = []
    for evaluations in sorted(args.root.glob("*/*/seed*/evaluations.csv")):
        run = evaluations.parent
        config = json.loads((run / "config.json").read_text())
        first = next(csv.DictReader(evaluations.open()))
        demos = load_demos(Path(config["demos"]) if config.get("demos") else run / "demos.npz")
        rows.append({"task": config["task"], "success": float(first["success_rate"]),
                     "mean_return": float(first["mean_return"]), "episodes": int(first["episodes"]),
                     "demo_steps": demos[0].num_steps, "bc_steps": config["bc_steps"], "run": str(run),
                     "cpu": config.get("cpu")})
    if not rows:
        raise SystemExit(f"no finished runs under {args.root}: run `koi-sb3 sweep benchmarks/specs/bc_screen.toml`")
    out = REPO / "docs" / "results" / f"{args.name}.json"
    command = "python benchmarks/bc_screen.py " + shlex.join(sys.argv[1:])
    out.write_text(json.dumps({"command": command, "spec": "benchmarks/specs/bc_screen.toml", "machine": machine(),
                               "date": time.strftime("%Y-%m-%d"), "tasks": rows}, indent=1) + "\n")
    sys.path.insert(0, str(REPO / "benchmarks"))
    from report import table

    print(table(args.name))


if __name__ == "__main__":
    main()
