"""How many BC steps does behaviour cloning need? Success and demo fit against the step count.

For each step count and seed: a `koi-sb3 train --method bc` run (the paper protocol's
50-episode evaluation of the BC policy alone) into ROOT/TASK/bcN/seedS, skipped when it
exists, then the actor's mean squared error on the demo's actions (`KOIDDPG.demo_mse`).

    python benchmarks/bc_steps.py --task drawer-open-v3 --steps 5000 10000 20000 50000 --seeds 0 1 2

Results: docs/results/NAME.json; a table printed last.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shlex
import sys
import time
from pathlib import Path

for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import torch as th  # noqa: E402
from cost import machine  # noqa: E402 (benchmarks/ is the script's folder)

from koi_sb3.algorithm import KOIDDPG  # noqa: E402
from koi_sb3.config import config_for_protocol  # noqa: E402
from koi_sb3.pipeline import train  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="drawer-open-v3")
    parser.add_argument("--steps", nargs="+", type=int, default=[5000, 10000, 20000, 50000])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--root", type=Path, default=REPO / "runs" / "bc_steps")
    parser.add_argument("--name", default="bc_steps")
    args = parser.parse_args()
    th.set_num_threads(1)
    start = time.perf_counter()
    rows = []
    for steps in args.steps:
        for seed in args.seeds:
            run_dir = args.root / args.task / f"bc{steps}" / f"seed{seed}"
            if not (run_dir / "final_model.zip").is_file():
                train(config_for_protocol("paper", task=args.task, method="bc", bc_steps=steps, steps=0, seed=seed,
                                          torch_threads=1), run_dir)
            success = float(next(csv.DictReader((run_dir / "evaluations.csv").open()))["success_rate"])
            demo_mse = KOIDDPG.load(run_dir / "final_model.zip", device="cpu").demo_mse()
            rows.append({"bc_steps": steps, "seed": seed, "success": success, "demo_mse": demo_mse})
    elapsed = time.perf_counter() - start
    out = REPO / "docs" / "results" / f"{args.name}.json"
    out.write_text(json.dumps({"command": "python benchmarks/bc_steps.py " + shlex.join(sys.argv[1:]),
                               "machine": machine(), "date": time.strftime("%Y-%m-%d"), "seconds": round(elapsed),
                               "task": args.task, "rows": rows}, indent=1) + "\n")
    print(f"{'BC steps':>8s}  {'success per seed':24s} {'demo MSE per seed'}")
    for steps in args.steps:
        mine = [r for r in rows if r["bc_steps"] == steps]
        successes = ", ".join(f"{r['success']:.2f}" for r in mine)
        errors = ", ".join(f"{r['demo_mse']:.4f}" for r in mine)
        print(f"{steps:8d}  {successes:24s} {errors}")
    print(f"wrote {out} ({elapsed:.0f} s)")


if __name__ == "__main__":
    main()
