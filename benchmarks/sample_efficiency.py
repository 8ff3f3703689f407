"""Sample efficiency: methods x tasks x seeds with the koi-sb3 pipeline, run in parallel processes.

    python benchmarks/sample_efficiency.py --tasks drawer-open-v3 bin-picking-v3 --methods koi rot bc \
        --seeds 0 1 2 --steps 20000 --name sample_efficiency

Each run goes to ROOT/TASK/LABEL/seedS (LABEL is the method, or METHOD[VARIANT] with
--variant); finished runs are skipped, so an interrupted grid continues where it
stopped. Results: docs/results/NAME.json, docs/figures/NAME.png (and .csv), and a
table printed last: success rate at fixed steps (mean +- std over seeds) and the
env steps each seed needed to reach 50% and 80% success.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path
from typing import Any

# One thread per worker process for every numerical library (torch is set by the config):
# with one process per core, more threads only fight over the cores. Set before numpy loads.
for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

from koi_sb3.runs.config import TrainConfig, with_settings  # noqa: E402
from koi_sb3.runs.run_dir import cpu_record, describe_cpu  # noqa: E402
from koi_sb3.runs.summary import format_steps, report_steps_for  # noqa: E402
from koi_sb3.runs.sweep import RunOutcome, SweepRun, run_sweep  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def parse_value(text: str) -> Any:
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        return text
    return tuple(value) if isinstance(value, list) else value


def summarise(run_dirs: list[Path], report_steps: list[int]) -> list[dict[str, Any]]:
    """The summary records, grouping runs by task and their LABEL folder (METHOD or METHOD[VARIANT])."""
    from koi_sb3.runs.plots import read_run
    from koi_sb3.runs.summary import summarise_runs

    groups: dict[tuple[str, str], list[Path]] = {}
    for run_dir in run_dirs:
        groups.setdefault((read_run(run_dir)[0]["task"], run_dir.parent.name), []).append(run_dir)
    return summarise_runs(groups, report_steps)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["drawer-open-v3", "bin-picking-v3"])
    parser.add_argument("--methods", nargs="+", default=["koi", "rot", "bc"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--eval-every", type=int, default=2000)
    parser.add_argument("--eval-episodes", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2, help="parallel processes (one per core)")
    parser.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE",
                        help="TrainConfig field for every run")
    parser.add_argument("--variant", default="", help="label suffix for runs with --set overrides")
    parser.add_argument("--root", type=Path, default=REPO / "runs" / "bench")
    parser.add_argument("--name", default="sample_efficiency", help="results file name in docs/")
    parser.add_argument("--aggregate", nargs="+", type=Path, metavar="RUN_DIR",
                        help="only summarise these finished run directories (grouped by their LABEL folder)")
    return parser


def parse_overrides(parser: argparse.ArgumentParser, settings: list[str]) -> dict[str, Any]:
    """``--set KEY=VALUE`` pairs as TrainConfig fields; the grid's own flags (seeds, steps, ...) are refused."""
    overrides = dict((key, parse_value(value)) for key, _, value in (s.partition("=") for s in settings))
    own_flags = {"task": "--tasks", "method": "--methods", "seed": "--seeds", "steps": "--steps",
                 "eval_every": "--eval-every", "eval_episodes": "--eval-episodes"}
    for key in sorted(overrides.keys() & own_flags.keys()):
        parser.error(f"--set {key}=...: give it as {own_flags[key]}")
    return overrides


def grid_runs(args: argparse.Namespace, overrides: dict[str, Any]) -> list[SweepRun]:
    """One SweepRun per task x method x seed; ``overrides`` (``--set``) win over the grid's own settings.

    Example:
        >>> parser = build_parser()
        >>> args = parser.parse_args(["--tasks", "door-open-v3", "--methods", "koi", "--seeds", "2"])
        >>> [run] = grid_runs(args, parse_overrides(parser, ["checkpoint_every=2000"]))
        >>> run.config.checkpoint_every, run.config.seed
        (2000, 2)
    """
    runs: list[SweepRun] = []
    for task in args.tasks:
        for method in args.methods:
            label = f"{method}[{args.variant}]" if args.variant else method
            for seed in args.seeds:
                grid = dict(task=task, method=method, seed=seed, steps=args.steps, eval_every=args.eval_every,
                            eval_episodes=args.eval_episodes, torch_threads=1,
                            checkpoint_every=max(args.steps // 4, 1000))
                config = with_settings(TrainConfig(), **(grid | overrides))  # --set wins (checkpoint_every=10000)
                runs.append(SweepRun(config, args.root / task / label / f"seed{seed}", label))
    return runs


def main() -> None:
    parser = build_parser()
    args = parser.parse_args()
    if args.aggregate:
        steps = max(int(json.loads((d / "config.json").read_text())["steps"]) for d in args.aggregate)
        report(args.aggregate, steps, args.name, {}, 0.0)
        return

    overrides = parse_overrides(parser, args.settings)
    runs = grid_runs(args, overrides)
    start = time.time()

    def show(outcome: RunOutcome) -> None:
        print(f"[{time.time() - start:6.0f}s] {outcome.status} {outcome.run_dir} {outcome.error or ''}", flush=True)

    run_sweep(runs, workers=args.workers, on_finish=show)
    report([run.run_dir for run in runs], args.steps, args.name, overrides, time.time() - start)


def report(run_dirs: list[Path], steps: int, name: str, overrides: dict[str, Any], wall: float) -> None:
    from koi_sb3.runs.plots import plot_learning_curves

    report_steps = report_steps_for(steps)
    results = summarise(run_dirs, report_steps)
    figure = REPO / "docs" / "figures" / f"{name}.png"
    plot_learning_curves(run_dirs, figure, figure.with_suffix(".csv"), label_of=lambda d, c: d.parent.name)
    payload = {
        "command": "python " + shlex.join(sys.argv),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, {describe_cpu(cpu_record())}",
        "date": time.strftime("%Y-%m-%d"), "wall_seconds": round(wall), "overrides": {k: str(v) for k, v in
                                                                                     overrides.items()},
        "results": results,
    }
    out = REPO / "docs" / "results" / f"{name}.json"
    out.write_text(json.dumps(payload, indent=1) + "\n")

    print(f"\n{'task':24s} {'method':22s} " + " ".join(f"@{s:>6d}" for s in report_steps)
          + "  all evals   steps to 50%      steps to 80%")
    for r in results:
        cells = " ".join(f"{r['success_at'][str(s)]['mean']:.2f}±{r['success_at'][str(s)]['std']:.2f}"
                         for s in report_steps)
        overall = f"{r['mean_success']['mean']:.2f}±{r['mean_success']['std']:.2f}"
        print(f"{r['task']:24s} {r['method']:22s} {cells}  {overall}   {format_steps(r['steps_to_50']):16s}  "
              f"{format_steps(r['steps_to_80'])}")
    print(f"\nwrote {out} and {figure} ({wall:.0f} s)")


if __name__ == "__main__":
    main()
