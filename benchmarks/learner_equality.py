"""Do two revisions train the same learner? Fixed-seed short runs at each, side by side, compared to the bit.

    python benchmarks/learner_equality.py --revisions BEFORE AFTER [--case NAME ...] [--workers 2] [--name NAME]

Each revision is checked out into its own git worktree (removed afterwards) and every case runs
`koi-sb3 train` from it with this venv's packages: Meta-World state runs under the paper protocol,
15,000 env steps (9,000 past the 6,000 seed steps), 5,000 BC steps, 10 evaluation episodes every
5,000 steps, one torch thread. A pair is the same when the evaluations, every value the SB3 logger
wrote (wall-clock ``time/*`` apart, over the keys both revisions log) and the final actor's outputs
on 32 fixed states (as float hex) are equal. BC depends on the CPU's instruction set, so both
revisions must run on one machine, as here. A revision whose `train` has no ``--learner`` gets a
case's ``--learner paper`` as the settings that were the public code's learner there. Prints a line
per case; with ``--name`` writes docs/results/NAME.json. Exit status 1 when a case differs.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from cost import machine, speed_flags  # benchmarks/ is the script's folder
from quickstart_time import LAUNCH, checkouts, launch_env
from same_run import evaluation_rows, logged_rows

REPO = Path(__file__).resolve().parents[1]
COMMON = ("--steps 15000 --bc-steps 5000 --eval-every 5000 --eval-episodes 10 --set torch_threads=1 "
          "--set checkpoint_every=15000")
CASES = {
    "door-open-koi": f"--task door-open-v3 --seed 0 {COMMON}",
    "bin-picking-koi": f"--task bin-picking-v3 --seed 1 {COMMON}",
    "door-open-paper": f"--task door-open-v3 --seed 0 --learner paper {COMMON}",
}
# The public code's learner where `train` had no --learner: no BC proposals, no RLPD critic pieces.
PAPER_BEFORE_LEARNERS = ("--set bc_proposals=false --set proposal_margin=0 --set critic_layer_norm=false "
                         "--set demo_batch_fraction=0")
# The actor's outputs on fixed states, printed as float hex (run with the revision's code on the path).
PROBE = """
import json, sys
import numpy as np, torch as th
from koi_sb3 import KOIDDPG
model = KOIDDPG.load(sys.argv[1], device="cpu")
states = np.random.default_rng(0).uniform(-1, 1, (32, model.observation_space.shape[0])).astype(np.float32)
with th.no_grad():
    actions = model.actor(th.as_tensor(states)).numpy()
print(json.dumps([float(value).hex() for value in actions.ravel()]))
"""


def has_learner_option(folder: Path) -> bool:
    """Whether the revision's `koi-sb3 train` takes ``--learner``."""
    shown = subprocess.run([sys.executable, "-c", LAUNCH, "train", "--help"], cwd=folder / "tree",
                           env=launch_env(folder), capture_output=True, text=True, check=True)
    return "--learner" in shown.stdout


def run_case(folder: Path, args: str, out: Path) -> dict[str, Any]:
    """Train one case at a revision; its evaluations, logged rows and actor outputs."""
    done = subprocess.run([sys.executable, "-c", LAUNCH, "train", *shlex.split(args), "--out", str(out)],
                          cwd=folder / "tree", env=launch_env(folder), capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"train failed at {folder / 'tree'} (exit {done.returncode}):\n{done.stderr[-3000:]}")
    probe = subprocess.run([sys.executable, "-c", PROBE, str(out / "final_model.zip")], cwd=folder / "tree",
                           env=launch_env(folder), capture_output=True, text=True, check=True)
    return {"args": args, "evaluations": evaluation_rows(out, 10**9), "logged": logged_rows(out, 10**9),
            "actor_outputs": json.loads(probe.stdout)}


def compare(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """Where two runs of a case differ: evaluations, logged values on shared keys, actor outputs."""
    logged_differ = []
    for row in sorted(a["logged"].keys() | b["logged"].keys()):
        values_a, values_b = a["logged"].get(row, {}), b["logged"].get(row, {})
        shared = values_a.keys() & values_b.keys()
        logged_differ += [f"{row}: {key}" for key in sorted(shared) if values_a[key] != values_b[key]]
        if not shared:
            logged_differ.append(f"{row}: logged by one revision only")
    compared = sum(len(row.keys() & b["logged"].get(key, {}).keys()) for key, row in a["logged"].items())
    keys_a = {key for row in a["logged"].values() for key in row}
    keys_b = {key for row in b["logged"].values() for key in row}
    result = {"evaluations_equal": a["evaluations"] == b["evaluations"],
              "actor_outputs_equal": a["actor_outputs"] == b["actor_outputs"],
              "logged_values_compared": compared,
              "logged_differences": logged_differ[:20], "keys_only_before": sorted(keys_a - keys_b),
              "keys_only_after": sorted(keys_b - keys_a),
              "evaluations": {rev: [row["success_rate"] for row in run["evaluations"].values()]
                              for rev, run in (("before", a), ("after", b))}}
    result["same"] = result["evaluations_equal"] and result["actor_outputs_equal"] and not logged_differ
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--revisions", nargs=2, required=True, metavar=("BEFORE", "AFTER"))
    parser.add_argument("--case", action="append", choices=sorted(CASES), help="cases to run (default: all)")
    parser.add_argument("--workers", type=int, default=2, help="runs at a time (one thread each)")
    parser.add_argument("--name", default="", help="write docs/results/NAME.json")
    args = parser.parse_args()
    cases = args.case or list(CASES)
    commits = {rev: subprocess.run(["git", "-C", str(REPO), "rev-parse", "--verify", f"{rev}^{{commit}}"],
                                   capture_output=True, text=True, check=True).stdout.strip()
               for rev in args.revisions}
    start = time.time()
    with checkouts(args.revisions) as folders:
        jobs = {}
        with concurrent.futures.ThreadPoolExecutor(args.workers) as pool:
            for revision, folder in folders.items():
                translate = not has_learner_option(folder)
                for case in cases:
                    case_args = CASES[case]
                    if translate:
                        case_args = case_args.replace("--learner paper", PAPER_BEFORE_LEARNERS)
                    jobs[(revision, case)] = pool.submit(run_case, folder, case_args, folder / case)
            runs = {key: job.result() for key, job in jobs.items()}
    before, after = args.revisions
    results = {case: compare(runs[(before, case)], runs[(after, case)]) for case in cases}
    for case, result in results.items():
        verdict = "same" if result["same"] else "DIFFERENT"
        print(f"{verdict}: {case}: evaluations {result['evaluations']['before']} / {result['evaluations']['after']}; "
              f"actor outputs equal: {result['actor_outputs_equal']}; {result['logged_values_compared']} logged "
              f"values compared, {len(result['logged_differences'])} differ; keys only before "
              f"{result['keys_only_before'] or 'none'}, only after {result['keys_only_after'] or 'none'}")
        for line in result["logged_differences"][:5]:
            print(f"    {line}")
    print(f"{machine()} ({', '.join(speed_flags())}); {time.time() - start:.0f} s")
    if args.name:
        payload = {"command": "python benchmarks/learner_equality.py " + shlex.join(sys.argv[1:]),
                   "revisions": commits, "machine": machine(), "cpu_flags": speed_flags(),
                   "date": time.strftime("%Y-%m-%d"), "cases": {c: CASES[c] for c in cases}, "results": results}
        out = REPO / "docs" / "results" / f"{args.name}.json"
        out.write_text(json.dumps(payload, indent=1) + "\n")
        print(f"wrote {out}")
    sys.exit(0 if all(result["same"] for result in results.values()) else 1)


if __name__ == "__main__":
    main()
