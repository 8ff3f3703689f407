"""`koi-sb3`: collect demos, compute key states, train, evaluate and plot, on Meta-World.

Each command parses options, builds a config and calls the library (koi_sb3.pipeline).
"""

from __future__ import annotations

import ast
import functools
import inspect
import itertools
import json
import time
import warnings
from collections.abc import Callable
from dataclasses import fields, replace
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from koi_sb3 import config as config_module
from koi_sb3.config import METHODS, PROTOCOLS, SEMANTIC_SOURCES, TrainConfig, checked_field_value, config_for_protocol

# Known third-party warnings that say nothing about a user's run: gymnasium's passive checker on
# Meta-World's observation bounds (its boxes are loose, by design), and Meta-World's experts on
# their own gains. Filtered in the command line only; library users keep every warning.
for _module in ("gymnasium.utils.passive_env_checker", "metaworld.policies.policy"):
    warnings.filterwarnings("ignore", category=UserWarning, module=_module)

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="KOI (key-state guided online imitation) on Meta-World with Stable-Baselines3.")
console = Console()
errors = Console(stderr=True, soft_wrap=True)  # one unbroken line per error
F = TypeVar("F", bound=Callable[..., Any])


def field_help() -> dict[str, str]:
    """The docstring under each TrainConfig field (the CLI's help text)."""
    tree = ast.parse(inspect.getsource(config_module))
    docs: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ClassDef) and node.name == "TrainConfig":
            body = node.body
            for statement, following in itertools.pairwise(body):
                if (isinstance(statement, ast.AnnAssign) and isinstance(statement.target, ast.Name)
                        and isinstance(following, ast.Expr) and isinstance(following.value, ast.Constant)):
                    docs[statement.target.id] = str(following.value.value)
    return docs


HELP = field_help()


def friendly_errors(command: F) -> F:
    """Turn library errors on bad input into one clear line and a non-zero exit."""
    @functools.wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return command(*args, **kwargs)
        except typer.Exit:
            raise  # a command's own exit status (typer.Exit is a RuntimeError)
        except (ValueError, KeyError, FileNotFoundError, FileExistsError) as error:
            errors.print(f"[red]error:[/red] {escape(str(error))}")
            raise typer.Exit(2) from error
        except (RuntimeError, OSError) as error:  # includes VLMError
            errors.print(f"[red]error:[/red] {escape(str(error))}")
            raise typer.Exit(1) from error
    return wrapper  # type: ignore[return-value]


def parse_ints(text: str | None, name: str) -> tuple[int, ...]:
    if not text:
        return ()
    try:
        return tuple(int(part) for part in text.split(","))
    except ValueError as error:
        raise ValueError(f"{name} must be comma-separated integers such as 20,57; got {text!r}") from error


def parse_names(text: str | None) -> tuple[str, ...]:
    return tuple(part.strip() for part in text.split(",") if part.strip()) if text else ()


def parse_subgoals(text: str | None) -> tuple[str, ...]:
    return tuple(part.strip() for part in text.split(";") if part.strip()) if text else ()


def parse_setting(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` for any TrainConfig field; VALUE is JSON when it parses, else a string."""
    key, sep, raw = text.partition("=")
    if not sep:
        known = {f.name for f in fields(TrainConfig)}
        raise ValueError(f"--set takes KEY=VALUE with KEY one of: {', '.join(sorted(known))}; got {text!r}")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    try:
        return key, checked_field_value(key, value)
    except ValueError as error:
        raise ValueError(f"--set {text}: {error}") from None


@app.command()
@friendly_errors
def collect(
    task: Annotated[str, typer.Option(help="Meta-World task, e.g. drawer-open-v3.")] = "drawer-open-v3",
    episodes: Annotated[int, typer.Option(help="Successful demos to record (demo k on task variation k).")] = 1,
    out: Annotated[Path, typer.Option(help="Folder for demos.npz.")] = Path("demos"),
    task_seed: Annotated[int, typer.Option(help=HELP["task_seed"])] = 0,
    max_steps: Annotated[int, typer.Option(help="Step limit of an expert episode (cut at success + margin).")]
    = 500,
    success_margin: Annotated[int, typer.Option(help="Steps kept after the first success.")] = 10,
    action_repeat: Annotated[int, typer.Option(help=HELP["action_repeat"] + " Use the training protocol's "
                                               "(paper: 2, fixed-variation: 1).")] = 2,
) -> None:
    """Record scripted-expert demos (with frames) into OUT/demos.npz."""
    from koi_sb3.metaworld_env import check_task
    from koi_sb3.pipeline import collect_demos

    check_task(task)  # before the folder exists: a bad task leaves nothing behind
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise OSError(f"cannot create the output folder {out}: {error.strerror}") from error
    path = out / "demos.npz"
    demos = collect_demos(task, episodes, path, task_seed=task_seed, max_steps=max_steps,
                          success_margin=success_margin, action_repeat=action_repeat)
    console.print(f"wrote {len(demos)} demo(s) of {task} ({', '.join(str(d.num_steps) for d in demos)} steps) "
                  f"to [bold]{escape(str(path))}[/bold]")


@app.command()
@friendly_errors
def keystates(
    demo: Annotated[Path, typer.Argument(help="Demo file (.npz) from `koi-sb3 collect`.")],
    semantic: Annotated[str, typer.Option(help="Semantic source: " + " | ".join(SEMANTIC_SOURCES))] = "info",
    motion: Annotated[str, typer.Option(help="Motion source: flow | uniform | state | none.")] = "flow",
    task: Annotated[str, typer.Option(help="Task name (picks the default info flags).")] = "drawer-open-v3",
    indices: Annotated[str | None, typer.Option(help="0-based key states for --semantic manual, e.g. 40,96.")] = None,
    flags: Annotated[str | None, typer.Option(help="Info flags for --semantic info, e.g. near_object,success.")]
    = None,
    every: Annotated[int, typer.Option(help="Spacing for --semantic uniform.")] = 10,
    marginal: Annotated[str, typer.Option(help=HELP["marginal"])] = "public-code",
    model: Annotated[str | None, typer.Option(help=HELP["vlm_model"])] = None,
    base_url: Annotated[str | None, typer.Option(help=HELP["vlm_base_url"])] = None,
    api_key: Annotated[str | None, typer.Option(help="API key for --semantic vlm (never saved or printed).")]
    = None,
    subgoals: Annotated[str | None, typer.Option(help="Semicolon-separated subgoals for --semantic vlm.")] = None,
) -> None:
    """Compute key states and the KOI marginal; save JSON, a contact sheet and a marginal plot beside DEMO."""
    from koi_sb3.demos import load_demos
    from koi_sb3.keystates import compute_key_states, key_states_path, save_key_states
    from koi_sb3.pipeline import make_semantic_source
    from koi_sb3.plots import plot_key_states

    demos = load_demos(demo)
    vlm = {"model": model, "base_url": base_url, "api_key": api_key, "subgoals": parse_subgoals(subgoals)}
    source = make_semantic_source(semantic, task, indices=parse_ints(indices, "--indices"),
                                  flags=parse_names(flags), every=every, vlm=vlm)
    keys = [compute_key_states(d, source, motion, marginal) for d in demos]  # type: ignore[arg-type]
    json_path = key_states_path(demo)
    save_key_states(json_path, keys)
    stem = demo.with_name(demo.stem)
    table = Table("demo", "states", "semantic", "motion")
    for k, (d, key) in enumerate(zip(demos, keys, strict=True)):
        suffix = "" if len(demos) == 1 else f".{k}"
        plot_key_states(d, key, f"{stem}.keystates{suffix}.png", f"{stem}.marginal{suffix}.png")
        table.add_row(str(k), str(d.num_states), str(list(key.semantic)), str(list(key.motion)))
    console.print(table)
    console.print(f"saved [bold]{escape(str(json_path))}[/bold], contact sheet {stem}.keystates.png, "
                  f"marginal {stem}.marginal.png")


@app.command()
@friendly_errors
def train(
    task: Annotated[str | None, typer.Option(help=HELP["task"] + " Default: drawer-open-v3.")] = None,
    method: Annotated[str | None, typer.Option(help=" | ".join(METHODS) + ". Default: koi.")] = None,
    steps: Annotated[int | None, typer.Option(help=HELP["steps"] + " Default: 20000; with --resume, the run's "
                                              "new budget.")] = None,
    seed: Annotated[int, typer.Option(help=HELP["seed"])] = 0,
    protocol: Annotated[str, typer.Option(help="paper (random task variation at every reset, action repeat 2, "
                                          "50 evaluation episodes) | fixed-variation (the demo's variation)")]
    = "paper",
    out: Annotated[Path | None, typer.Option(help="Run directory (default runs/TASK/METHOD/seedS).")] = None,
    demos: Annotated[Path | None, typer.Option(help=HELP["demos"])] = None,
    semantic: Annotated[str, typer.Option(help=HELP["semantic"])] = "info",
    indices: Annotated[str | None, typer.Option(help=HELP["semantic_indices"])] = None,
    flags: Annotated[str | None, typer.Option(help=HELP["semantic_flags"])] = None,
    motion: Annotated[str | None, typer.Option(help=HELP["motion"])] = None,
    marginal: Annotated[str, typer.Option(help=HELP["marginal"])] = "public-code",
    model: Annotated[str | None, typer.Option(help=HELP["vlm_model"])] = None,
    base_url: Annotated[str | None, typer.Option(help=HELP["vlm_base_url"])] = None,
    subgoals: Annotated[str | None, typer.Option(help="Semicolon-separated subgoals for --semantic vlm.")] = None,
    bc_steps: Annotated[int | None, typer.Option(help=HELP["bc_steps"] + " Default: the protocol's.")] = None,
    bc_weight_mode: Annotated[str | None, typer.Option(help=HELP["bc_weight_mode"])] = None,
    eval_every: Annotated[int | None, typer.Option(help=HELP["eval_every"] + " Default: the protocol's.")] = None,
    eval_episodes: Annotated[int | None, typer.Option(help=HELP["eval_episodes"] + " Default: the protocol's.")]
    = None,
    paper_network: Annotated[bool, typer.Option(help="Use the paper's 1024-unit layers (about 5x slower).")]
    = False,
    setting: Annotated[list[str] | None, typer.Option("--set", help="KEY=VALUE for any other config field "
                                                      "(see `--dry-run` for all of them).")] = None,
    dry_run: Annotated[bool, typer.Option(help="Print the resolved config as JSON and exit.")] = False,
    resume: Annotated[bool, typer.Option(help="Continue the run in --out from its last checkpoint.")] = False,
    keep_buffer: Annotated[bool, typer.Option(help="Keep the replay buffer (about 100 MB) once the run has "
                                              "finished; it is deleted otherwise.")] = False,
) -> None:
    """Collect (or load) demos, compute key states, BC-pretrain, fine-tune with KOIDDPG, evaluate, plot."""
    from koi_sb3_cli.progress import TrainingProgress

    from koi_sb3.pipeline import load_run_config, resolved_config_json
    from koi_sb3.pipeline import train as run_training

    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown --protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")
    given = {"bc_steps": bc_steps, "bc_weight_mode": bc_weight_mode, "eval_every": eval_every,
             "eval_episodes": eval_episodes}
    config = config_for_protocol(
        protocol, task=task or "drawer-open-v3", method=method or "koi", steps=20_000 if steps is None else steps,
        seed=seed, demos=str(demos) if demos else None,
        semantic=semantic, semantic_indices=parse_ints(indices, "--indices"), semantic_flags=parse_names(flags),
        motion=motion, marginal=marginal, vlm_model=model, vlm_base_url=base_url,
        vlm_subgoals=parse_subgoals(subgoals), net_arch=(1024, 1024) if paper_network else (256, 256),
        **{key: value for key, value in given.items() if value is not None}, keep_replay_buffer=keep_buffer,
    )
    overrides = dict(parse_setting(s) for s in setting or [])
    if overrides:
        config = replace(config, **overrides)
    run_dir = out or Path("runs") / config.task / config.method / f"seed{config.seed}"
    if resume:
        stored = load_run_config(run_dir)
        for name, given_value in (("task", task), ("method", method)):
            if given_value is not None and given_value != getattr(stored, name):
                raise ValueError(f"--resume continues {run_dir}, a {name} {getattr(stored, name)!r} run; "
                                 f"--{name} {given_value!r} conflicts (use another --out for a new run)")
        if setting:
            raise ValueError("--resume takes its settings from the run's config.json; --set cannot change them "
                             "(only --steps extends the budget)")
        config = stored if steps is None else replace(stored, steps=steps)
    if dry_run:
        semantic_source, motion_source = config.key_state_recipe()
        console.print_json(resolved_config_json(config, out=str(run_dir), resolved_semantic=semantic_source,
                                                resolved_motion=motion_source))
        return
    from koi_sb3.metaworld_env import check_task

    check_task(config.task)
    if config.method != "bc" and not resume and config.steps <= config.learning_starts:
        errors.print(f"[yellow]warning:[/yellow] --steps {config.steps} is not above learning_starts "
                     f"{config.learning_starts}: the run makes no update (lower it with --set learning_starts=N)")
    display = TrainingProgress(console)
    try:
        result = run_training(config, run_dir, resume=resume, progress=display, steps=steps if resume else None)
    except KeyboardInterrupt:
        display.stop()
        errors.print(f"[yellow]interrupted[/yellow] before fine-tuning began: nothing to resume yet; run the same "
                     f"command again to start {escape(str(run_dir))} afresh")
        raise typer.Exit(130) from None
    finally:
        display.stop()
    if result.interrupted:
        checkpoints = escape(str(run_dir / "checkpoints"))
        console.print(f"[yellow]interrupted[/yellow]: checkpoint saved in {checkpoints}; continue with\n"
                      f"  koi-sb3 train --out {escape(str(run_dir))} --resume")
        raise typer.Exit(130)
    final = result.final_evaluation
    console.print(f"final success rate: [bold]{final.success_rate:.0%}[/bold]" if final else "no evaluation")
    console.print(f"results in [bold]{escape(str(run_dir))}[/bold]: config.json, evaluations.csv, logs/, "
                  f"final_model.zip, learning_curve.png")


@app.command()
@friendly_errors
def evaluate(
    model: Annotated[Path, typer.Argument(help="A model .zip (final_model.zip or a checkpoint) in a run directory.")],
    episodes: Annotated[int, typer.Option(help="Evaluation episodes.")] = 50,
    task: Annotated[str | None, typer.Option(help="Task (default: the run's config.json).")] = None,
    save_rollout: Annotated[Path | None, typer.Option(help="Also save the first episode as a demo-format .npz "
                                                      "(for `koi-sb3 reward`).")] = None,
) -> None:
    """Success rate and return of a trained model, as a table."""
    from koi_sb3.algorithm import KOIDDPG
    from koi_sb3.config import TrainConfig
    from koi_sb3.demos import save_demos
    from koi_sb3.pipeline import evaluate_success, load_run_config, make_task_env, record_rollout

    if not model.is_file():
        raise FileNotFoundError(f"model file {model} does not exist")
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    run_dir = model.parent.parent if model.parent.name == "checkpoints" else model.parent
    config = load_run_config(run_dir) if (run_dir / "config.json").is_file() else TrainConfig()
    config = replace(config, task=task) if task else config
    env = make_task_env(config, evaluation=True)
    agent = KOIDDPG.load(model, env=None)
    result = evaluate_success(agent, env, episodes)
    table = Table("task", "episodes", "success rate", "mean return")
    table.add_row(config.task, str(episodes), f"{result.success_rate:.0%}", f"{result.mean_return:.1f}")
    console.print(table)
    if save_rollout is not None:
        episode, _, _ = record_rollout(agent, env)
        save_demos(save_rollout, [episode])
        console.print(f"saved a rollout to {escape(str(save_rollout))}")


@app.command()
@friendly_errors
def plot(
    run_dirs: Annotated[list[Path], typer.Argument(help="Run directories (any tasks, methods, seeds).")],
    out: Annotated[Path, typer.Option(help="PNG to write; the data goes beside it as .csv.")]
    = Path("learning_curves.png"),
) -> None:
    """Learning curves: success rate against env steps, mean +- 1 std over seeds, one line per method."""
    from koi_sb3.plots import plot_learning_curves

    rows = plot_learning_curves(run_dirs, out, out.with_suffix(".csv"))
    table = Table("task", "method", "seeds", "last step", "final success (mean +- std)")
    for key in sorted({(r["task"], r["method"]) for r in rows}):
        last = [r for r in rows if (r["task"], r["method"]) == key][-1]
        table.add_row(key[0], key[1], str(last["seeds"]), str(last["step"]), f"{last['mean']:.2f} +- {last['std']:.2f}")
    console.print(table)
    console.print(f"wrote [bold]{escape(str(out))}[/bold] and {escape(str(out.with_suffix('.csv')))}")


@app.command()
@friendly_errors
def diagnose(
    run_dir: Annotated[Path, typer.Argument(help="A `koi-sb3 train` run directory.")],
    out: Annotated[Path | None, typer.Option(help="PNG to write (default RUN_DIR/diagnostics.png).")] = None,
) -> None:
    """What the critic believed against what happened, over a run: a table and a figure (docs/training.md)."""
    import numpy as np

    from koi_sb3.plots import DIAGNOSTIC_PANELS, plot_diagnostics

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
    console.print(table)
    console.print(f"wrote [bold]{escape(str(out))}[/bold]")


@app.command()
@friendly_errors
def reward(
    demo: Annotated[Path, typer.Argument(help="Demo file (.npz).")],
    rollout: Annotated[Path, typer.Argument(help="A rollout in demo format (`koi-sb3 evaluate --save-rollout`).")],
    keystates_file: Annotated[Path | None, typer.Option("--keystates", help="Key-state JSON (default: beside DEMO).")]
    = None,
    out: Annotated[Path, typer.Option(help="PNG to write.")] = Path("ot_rewards.png"),
    raw_features: Annotated[bool, typer.Option(help="Compare raw observations instead of standardized ones.")]
    = False,
) -> None:
    """The OT plan as a heatmap and the per-step rewards of ROLLOUT, KOI beside ROT."""
    from koi_sb3.demos import load_demos
    from koi_sb3.features import Standardizer
    from koi_sb3.keystates import key_states_path, load_key_states
    from koi_sb3.plots import plot_reward_comparison

    if not rollout.is_file():
        raise FileNotFoundError(f"rollout file {rollout} does not exist (save one with `koi-sb3 evaluate MODEL "
                                f"--save-rollout {rollout}`)")
    demos, rollouts = load_demos(demo), load_demos(rollout)
    keys = load_key_states(keystates_file or key_states_path(demo), demos)
    featurizer = None if raw_features else Standardizer.fit([d.observations for d in demos])
    results = plot_reward_comparison(demos[0], rollouts[0], keys[0].weights, out, featurizer)
    table = Table("marginal", "summed reward", "total cost")
    for name, result in results.items():
        table.add_row(name, f"{result.rewards.sum():.4f}", f"{result.total_cost:.4f}")
    console.print(table)
    console.print(f"wrote [bold]{escape(str(out))}[/bold]")



@app.command()
@friendly_errors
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
) -> None:
    """Run every combination of a spec's [grid] (each a `koi-sb3 train` run directory), then summarise."""
    from koi_sb3.sweep import BACKENDS, load_spec, run_status, run_sweep, summarise_sweep

    if backend not in BACKENDS:
        raise ValueError(f"unknown --backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    spec = load_spec(spec_file)
    runs = spec.runs()
    statuses = [run_status(run.run_dir) for run in runs]
    if dry_run:
        table = Table("setting", "run directory", "status")
        for run, status in zip(runs, statuses, strict=True):
            table.add_row(escape(f"{run.config.task} {run.label}"), escape(str(run.run_dir)), status)
        console.print(table)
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
    records, failed = summarise_sweep(spec)
    print_summary(records)
    for run, error in failed:
        errors.print(f"[red]failed:[/red] {escape(str(run.run_dir))}: {escape(error)} (see error.txt there)")
    if records:
        console.print(f"wrote [bold]{escape(str(spec.root / 'summary.json'))}[/bold] and learning_curves.png there")
    if failed:
        raise typer.Exit(1)


def print_summary(records: list[dict[str, Any]]) -> None:
    """The sweep's table: success at fixed steps and over all evaluations (mean +- std over seeds), and BC."""
    from koi_sb3.summary import format_steps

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
    console.print(table)


if __name__ == "__main__":
    app()
