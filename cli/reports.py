"""`koi-sb3 plot`, `diagnose`, `reward` and `sweep`: what runs did, as tables and figures."""

from __future__ import annotations

import functools
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from koi_sb3_cli.app import (
    console,
    env_config,
    errors,
    friendly_errors,
    print_table,
    resolve_env,
)
from rich.markup import escape
from rich.table import Table

if TYPE_CHECKING:
    from koi_sb3.runs.sweep import SweepSpec


@friendly_errors
def plot(
    run_dirs: Annotated[list[Path], typer.Argument(help="Run directories (any tasks, methods, seeds).")],
    out: Annotated[Path, typer.Option(help="PNG to write; the data goes beside it as .csv.")]
    = Path("learning_curves.png"),
    task: Annotated[str | None, typer.Option(help="Plot only the runs of this task.")] = None,
    env: Annotated[str | None, typer.Option("--env", help="Plot only the runs of this gymnasium env.")] = None,
) -> None:
    """Learning curves: success rate (or return, for an env without success) against env steps, mean +- 1 std over
    seeds, one line per setting (the method, and the settings in which its runs differ)."""
    from koi_sb3.runs.plots import plot_learning_curves
    from koi_sb3.runs.run_dir import load_run_config

    _, wanted = resolve_env(task, env, None, default_task=None)
    if wanted is not None:
        run_dirs = [run for run in run_dirs if load_run_config(run).task == wanted]
        if not run_dirs:
            raise ValueError(f"none of the run directories is a run of {wanted!r}")
    rows = plot_learning_curves(run_dirs, out, out.with_suffix(".csv"))
    table = Table("task", "setting", "seeds", "last step", "final (mean +- std)")
    for key in sorted({(r["task"], r["method"], r["metric"]) for r in rows}):
        last = [r for r in rows if (r["task"], r["method"], r["metric"]) == key][-1]
        value = (f"success {last['mean']:.2f} +- {last['std']:.2f}" if key[2] == "success_rate"
                 else f"return {last['mean']:.1f} +- {last['std']:.1f}")
        table.add_row(escape(key[0]), escape(key[1]), str(last["seeds"]), str(last["step"]), value)
    print_table(table)
    console.print(f"wrote [bold]{escape(str(out))}[/bold] and {escape(str(out.with_suffix('.csv')))}")


@friendly_errors
def diagnose(
    run_dir: Annotated[Path, typer.Argument(help="A `koi-sb3 train` run directory.")],
    out: Annotated[Path | None, typer.Option(help="PNG to write (default RUN_DIR/diagnostics.png).")] = None,
) -> None:
    """What the critic believed against what happened, over a run: a table and a figure (docs/training.md)."""
    import numpy as np

    from koi_sb3.runs.plots import DIAGNOSTIC_PANELS, plot_diagnostics

    if not (run_dir / "logs").is_dir():
        raise FileNotFoundError(f"{run_dir} is not a run directory: it has no logs/ folder")
    out = out or run_dir / "diagnostics.png"
    data = plot_diagnostics(run_dir, out)
    keys = [key for panel in DIAGNOSTIC_PANELS.values() for key in panel if key in data]
    table = Table("env step", *(key.split("/")[1] for key in keys))
    steps = data["diag/q_data"][0] if "diag/q_data" in data else np.array([])
    for step in steps:
        cells = []
        for key in keys:
            at, values = data[key]
            index = int(np.searchsorted(at, step, side="right")) - 1
            cells.append("" if index < 0 else f"{values[index]:.3f}")
        table.add_row(str(int(step)), *cells)
    print_table(table)
    console.print(f"wrote [bold]{escape(str(out))}[/bold]")


@friendly_errors
def reward(
    demo: Annotated[Path, typer.Argument(help="Demo file (.npz).")],
    rollout: Annotated[Path, typer.Argument(help="A rollout in demo format (`koi-sb3 evaluate --save-rollout`).")],
    keystates_file: Annotated[Path | None, typer.Option("--keystates", help="Key-state JSON (default: beside DEMO).")]
    = None,
    out: Annotated[Path, typer.Option(help="PNG to write.")] = Path("ot_rewards.png"),
    task: Annotated[str | None, typer.Option(help="Meta-World task: compare with its training features (relative "
                                             "positions). Default: z-scored observations.")] = None,
    env: Annotated[str | None, typer.Option("--env", help="A gymnasium env: compare with its training features "
                                            "(z-scored observations).")] = None,
    raw_features: Annotated[bool, typer.Option(help="Compare raw observations instead.")] = False,
    reward: Annotated[str, typer.Option(help="The sequence-matching reward: ot | temporal-ot | dtw | orca | "
                                        "pwil.")] = "ot",
) -> None:
    """The matching as a heatmap and the per-step rewards of ROLLOUT, KOI's marginal beside ROT's."""
    from koi_sb3.demos import load_demos
    from koi_sb3.keystates import key_states_path, load_key_states
    from koi_sb3.ot.features import Standardizer
    from koi_sb3.runs.plots import plot_reward_comparison
    from koi_sb3.suites import get_suite

    if not rollout.is_file():
        raise FileNotFoundError(f"rollout file {rollout} does not exist (save one with `koi-sb3 evaluate MODEL "
                                f"--save-rollout {rollout}`)")
    demos, rollouts = load_demos(demo), load_demos(rollout)
    keys = load_key_states(keystates_file or key_states_path(demo), demos)
    featurizer: Any = None
    if task is not None or env is not None:
        suite_name, task_name = resolve_env(task, env, None)
        assert task_name is not None
        config = env_config(suite_name, task_name, None, None,
                            **({"features": "raw"} if raw_features else {}))
        chosen = get_suite(suite_name)
        chosen.check_task(task_name)
        featurizer = chosen.featurizer(config, demos)
    elif not raw_features:
        featurizer = Standardizer.fit([d.observations for d in demos])
    results = plot_reward_comparison(demos[0], rollouts[0], keys[0].weights, out, featurizer, reward)
    table = Table("marginal", "summed reward", "total cost")
    for name, result in results.items():
        table.add_row(name, f"{result.rewards.sum():.4f}", f"{result.total_cost:.4f}")
    print_table(table)
    console.print(f"wrote [bold]{escape(str(out))}[/bold]")


@functools.partial(friendly_errors, translate=False)
def sweep(
    spec_file: Annotated[Path, typer.Argument(metavar="SPEC", help="A TOML sweep spec (see docs/cli.md).")],
    dry_run: Annotated[bool, typer.Option(help="List the runs and their status; start nothing.")] = False,
    summary: Annotated[bool, typer.Option(help="Only summarise the runs so far (tables, curves); start nothing.")]
    = False,
    backend: Annotated[str, typer.Option(help="local (a process pool on this machine) or ray.")] = "local",
    address: Annotated[str | None, typer.Option(help="Ray cluster address (auto: the cluster this machine "
                                                "belongs to); a local Ray when omitted.")] = None,
    workers: Annotated[int | None, typer.Option(help="Local processes, one thread each (default: the spec's "
                                                "workers).")] = None,
    gpus_per_run: Annotated[float, typer.Option(help="GPUs each Ray task asks for (fractions share one).")] = 0.0,
    compare: Annotated[tuple[str, str] | None, typer.Option(
        help="METHOD BASELINE: two settings' labels (as the table names them); prints the probability of "
             "improvement of the first over the second per task, paired where their seeds start from one BC.")]
    = None,
) -> None:
    """Run every combination of a spec's [grid] (or of each [[grid]]), each a `koi-sb3 train` run directory,
    then summarise."""
    from koi_sb3.runs.sweep import BACKENDS, load_spec, run_status, run_sweep

    if backend not in BACKENDS:
        raise ValueError(f"unknown --backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    spec = load_spec(spec_file)
    runs = spec.runs()
    statuses = [run_status(run.run_dir) for run in runs]
    if dry_run:
        table = Table("setting", "run directory", "status")
        for run, status in zip(runs, statuses, strict=True):
            table.add_row(escape(f"{run.config.task} {run.label}"), escape(str(run.run_dir)), status)
        print_table(table)
        counts = {status: statuses.count(status) for status in ("new", "partial", "failed", "done")}
        console.print(f"{len(runs)} runs: " + ", ".join(f"{n} {status}" for status, n in counts.items())
                      + f"; a sweep would start {len(runs) - counts['done']}")
        return
    if not summary:
        todo = len(runs) - statuses.count("done")
        console.print(f"{len(runs)} runs, {todo} to run on {backend}")
        start = time.time()

        def report(outcome: Any) -> None:
            if outcome.status == "skipped":
                return
            detail = (f"failed: {outcome.error}" if outcome.status == "failed" else
                      f"done, final success {outcome.final_success:.0%}" if outcome.final_success is not None
                      else "done")
            console.print(f"[{time.time() - start:6.0f} s] {escape(outcome.run_dir)}: {escape(detail)}")

        run_sweep(runs, backend=backend, workers=workers or spec.workers, address=address,  # type: ignore[arg-type]
                  gpus_per_run=gpus_per_run, on_finish=report)
    print_sweep_summary(spec, compare)


def print_sweep_summary(spec: SweepSpec, compare: tuple[str, str] | None) -> None:
    """Summarise a sweep's runs so far (:func:`koi_sb3.runs.sweep.summarise_sweep`) and print the tables; exit 1
    when a run failed."""
    from koi_sb3.runs.sweep import summarise_sweep

    labels = {run.label for run in spec.runs()}
    if compare is not None and not set(compare) <= labels:
        raise ValueError(f"--compare {' '.join(compare)}: the spec's settings are {', '.join(sorted(labels))}")
    found = summarise_sweep(spec, compare=[compare] if compare is not None else [])
    print_summary(found.records)
    print_statistics(found.records, found.comparisons)
    for run, error in found.failed:
        errors.print(f"[red]failed:[/red] {escape(str(run.run_dir))}: {escape(error)} (see error.txt there)")
    if found.records:
        console.print(f"{found.finished} of {found.runs} runs finished; the IQMs and comparisons count those. "
                      f"Wrote [bold]{escape(str(spec.root / 'summary.json'))}[/bold] and learning_curves.png there")
    if found.failed:
        raise typer.Exit(1)


def print_summary(records: list[dict[str, Any]]) -> None:
    """The sweep's table: success at fixed steps and over all evaluations (mean +- std over seeds), and BC."""
    from koi_sb3.runs.summary import format_steps

    if not records:
        console.print("no evaluations yet")
        return
    steps = list(records[0]["success_at"])
    table = Table("task", "setting", "seeds", *(f"@{s}" for s in steps), "all evals", "to 50%", "to 80%",
                  "BC", "most below BC")
    for record in records:
        cells = [f"{record['success_at'][s]['mean']:.2f}±{record['success_at'][s]['std']:.2f}" for s in steps]
        bc = [f"{b:.2f}" for b in record["bc_success"] if b is not None]
        drops = [f"{d:+.2f}" for d in record["worst_drop_below_bc"] if d is not None]
        table.add_row(record["task"], escape(record["method"]), str(record["seeds"]), *cells,
                      f"{record['mean_success']['mean']:.2f}±{record['mean_success']['std']:.2f}",
                      format_steps(record["steps_to_50"]), format_steps(record["steps_to_80"]),
                      ", ".join(bc), ", ".join(drops))
    print_table(table)


def print_statistics(records: list[dict[str, Any]], comparisons: list[dict[str, Any]]) -> None:
    """IQM over seeds with 95% stratified bootstrap intervals, and the probability of improvement (rliable)."""
    if not records:
        return
    table = Table("task", "setting", "finished seeds", "final IQM [95% CI]", "all evals IQM", "actor final IQM",
                  "actor all evals IQM")
    for record in records:
        cells = [_interval_cell(record["intervals"][name])
                 for name in ("final", "all evaluations", "actor final", "actor all evaluations")]
        table.add_row(record["task"], escape(record["method"]), str(len(record["finished_seed_ids"])), *cells)
    print_table(table)
    if not comparisons:
        return
    table = Table("task", "score", "P(improvement) [95% CI]", "paired", "seeds", "decided")
    for row in comparisons:
        table.add_row(row["task"], escape(f"{row['method']} over {row['baseline']}: {row['score']}"),
                      _interval_cell(row["probability_of_improvement"]), "yes" if row["paired"] else "no",
                      "/".join(map(str, row["seeds"])), "yes" if row["decided"] else "no")
    print_table(table)


def _interval_cell(interval: dict[str, float] | None) -> str:
    return "-" if interval is None else f"{interval['point']:.2f} [{interval['low']:.2f}, {interval['high']:.2f}]"
