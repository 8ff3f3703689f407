"""`koi-sb3 train` and `koi-sb3 evaluate`."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated

import typer
from koi_sb3_cli.app import (
    HELP,
    EnvKwargsOption,
    EnvOption,
    SuccessKeyOption,
    SuiteOption,
    console,
    env_config,
    errors,
    friendly_errors,
    parse_env_kwargs,
    parse_ints,
    parse_names,
    parse_setting,
    parse_subgoals,
    path_part,
    print_table,
    resolve_env,
)
from rich.markup import escape
from rich.table import Table

from koi_sb3.runs.config import METHODS, PROTOCOLS, TrainConfig, with_settings

# `train`'s options, one alias each (the options shared with other commands come from koi_sb3_cli.app).
Task = Annotated[str | None, typer.Option(help=HELP["task"] + " Default: drawer-open-v3.")]
Method = Annotated[str | None, typer.Option(help=" | ".join(METHODS) + ". Default: koi.")]
Steps = Annotated[int | None, typer.Option(help=HELP["steps"] + " Default: 20000; with --resume, the run's new "
                                                                 "budget.")]
Seed = Annotated[int, typer.Option(help=HELP["seed"])]
Protocol = Annotated[str | None, typer.Option(help="paper (Meta-World's default: random task variation at every "
                                              "reset, action repeat 2, 50 evaluation episodes) | fixed-variation "
                                              "(the demo's variation) | native (--env's default: the env as it comes)"
                                              " | libero")]
Out = Annotated[Path | None, typer.Option(help="Run directory (default runs/TASK/METHOD/seedS).")]
Demos = Annotated[Path | None, typer.Option(help=HELP["demos"] + " Needed with --env (`koi-sb3 collect`).")]
Semantic = Annotated[str | None, typer.Option(help=HELP["semantic"] + " Default: auto.")]
Indices = Annotated[str | None, typer.Option(help=HELP["semantic_indices"])]
Flags = Annotated[str | None, typer.Option("--subgoal-keys", "--flags", help=HELP["semantic_flags"])]
Motion = Annotated[str | None, typer.Option(help=HELP["motion"])]
Marginal = Annotated[str | None, typer.Option(help=HELP["marginal"] + " Default: public-code.")]
VLMModel = Annotated[str | None, typer.Option("--model", help=HELP["vlm_model"])]
BaseURL = Annotated[str | None, typer.Option(help=HELP["vlm_base_url"])]
Subgoals = Annotated[str | None, typer.Option(help="Semicolon-separated subgoals for --semantic vlm.")]
BCSteps = Annotated[int | None, typer.Option(help=HELP["bc_steps"] + " Default: the protocol's.")]
BCWeightMode = Annotated[str | None, typer.Option(help=HELP["bc_weight_mode"])]
EvalEvery = Annotated[int | None, typer.Option(help=HELP["eval_every"] + " Default: the protocol's.")]
EvalEpisodes = Annotated[int | None, typer.Option(help=HELP["eval_episodes"] + " Default: the protocol's.")]
PaperNetwork = Annotated[bool, typer.Option(help="Use the paper's 1024-unit layers (about 5x slower).")]
Learner = Annotated[str | None, typer.Option(help=HELP["learner"] + " Default: koi.")]
Reward = Annotated[str | None, typer.Option(help=HELP["reward"] + " Default: ot. Its parameters: --set "
                                                 "'reward_kwargs={\"mask_k\": 5}'.")]
Obs = Annotated[str, typer.Option(help="state | pixels (the paper's 84x84 frames, a stack of 3, DrQ-v2 encoder, OT on "
                                       "the learner's features) | pixels+state (a Dict of both). Pixel runs need "
                                       "demos with frames (`koi-sb3 collect` records them).")]
Settings = Annotated[list[str] | None, typer.Option("--set", help="KEY=VALUE for any other config field or learner "
                                                    "setting (see `--dry-run` for all of them).")]
DryRun = Annotated[bool, typer.Option(help="Print the resolved config (suite included) as JSON and exit.")]
Resume = Annotated[bool, typer.Option(help="Continue the run in --out from its last checkpoint.")]
Overwrite = Annotated[bool, typer.Option(help="Start afresh where --out already holds a run (its files are removed "
                                         "once every check has passed).")]
KeepBuffer = Annotated[bool, typer.Option(help="Keep the replay buffer (about 100 MB) once the run has finished; it is "
                                          "deleted otherwise.")]


@friendly_errors
def train(
    task: Task = None, env: EnvOption = None, suite: SuiteOption = None, env_kwargs: EnvKwargsOption = None,
    success_key: SuccessKeyOption = None, method: Method = None, steps: Steps = None, seed: Seed = 0,
    protocol: Protocol = None, out: Out = None, demos: Demos = None, semantic: Semantic = None,
    indices: Indices = None, flags: Flags = None, motion: Motion = None, marginal: Marginal = None,
    model: VLMModel = None, base_url: BaseURL = None, subgoals: Subgoals = None, bc_steps: BCSteps = None,
    bc_weight_mode: BCWeightMode = None, eval_every: EvalEvery = None, eval_episodes: EvalEpisodes = None,
    paper_network: PaperNetwork = False, learner: Learner = None, reward: Reward = None, obs: Obs = "state",
    setting: Settings = None,
    dry_run: DryRun = False, resume: Resume = False, overwrite: Overwrite = False, keep_buffer: KeepBuffer = False,
) -> None:
    """Collect (or load) demos, compute key states, BC-pretrain, fine-tune with KOIDDPG, evaluate, plot."""
    from koi_sb3.runs.run_dir import resolved_config_json
    from koi_sb3.suites import get_suite

    if protocol is not None and protocol not in PROTOCOLS:
        raise ValueError(f"unknown --protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")
    suite_name, task_name = resolve_env(task, env, suite)
    assert task_name is not None
    # Options left out take TrainConfig's (or the protocol's) defaults: a default lives in one place.
    given = {"bc_steps": bc_steps, "bc_weight_mode": bc_weight_mode, "eval_every": eval_every,
             "eval_episodes": eval_episodes, "semantic": semantic, "marginal": marginal, "learner": learner,
             "reward": reward, **({"net_arch": (1024, 1024)} if paper_network else {})}
    config = env_config(
        suite_name, task_name, env_kwargs, success_key, protocol, method=method or "koi",
        steps=20_000 if steps is None else steps, seed=seed, demos=str(demos) if demos else None,
        semantic_indices=parse_ints(indices, "--indices"), semantic_flags=parse_names(flags),
        motion=motion, vlm_model=model, vlm_base_url=base_url,
        vlm_subgoals=parse_subgoals(subgoals), obs=obs, keep_replay_buffer=keep_buffer,
        **{key: value for key, value in given.items() if value is not None})
    overrides = dict(parse_setting(s) for s in setting or [])
    config = with_settings(config, **overrides) if overrides else config
    label = config.method if config.reward == "ot" else f"{config.method}-{config.reward}"
    run_dir = out or Path("runs") / path_part(config.task) / label / f"seed{config.seed}"
    if resume:
        config = _config_to_resume(run_dir, task or env, method, steps, bool(setting), overwrite)
    get_suite(config.suite).check(config)
    if dry_run:
        semantic_source, motion_source = config.key_state_recipe()
        console.print_json(resolved_config_json(config, out=str(run_dir), resolved_semantic=semantic_source,
                                                resolved_motion=motion_source))
        return
    _run(config, run_dir, resume, overwrite, steps)


def _config_to_resume(run_dir: Path, task: str | None, method: str | None, steps: int | None, settings: bool,
                      overwrite: bool) -> TrainConfig:
    """The stored config of the run ``--resume`` continues (a new ``--steps`` budget on top), or a ValueError for
    options that would change it."""
    from koi_sb3.runs.run_dir import load_run_config

    if overwrite:
        raise ValueError("--resume continues the run in --out and --overwrite starts it afresh: give one")
    stored = load_run_config(run_dir)
    for name, given_value in (("task", task), ("method", method)):
        if given_value is not None and given_value != getattr(stored, name):
            raise ValueError(f"--resume continues {run_dir}, a {name} {getattr(stored, name)!r} run; "
                             f"--{name} {given_value!r} conflicts (use another --out for a new run)")
    if settings:
        raise ValueError("--resume takes its settings from the run's config.json; --set cannot change them "
                         "(only --steps extends the budget)")
    return stored if steps is None else replace(stored, steps=steps)


def _run(config: TrainConfig, run_dir: Path, resume: bool, overwrite: bool, steps: int | None) -> None:
    """Train with the progress display, then say where the results are (or how to continue an interrupted run)."""
    from koi_sb3_cli.progress import TrainingProgress

    from koi_sb3.runs.pipeline import train as run_training

    learning_starts = config.resolved_learner()["learning_starts"]
    if config.method != "bc" and not resume and config.steps <= learning_starts:
        errors.print(f"[yellow]warning:[/yellow] --steps {config.steps} is not above learning_starts "
                     f"{learning_starts}: the run makes no update (lower it with --set learning_starts=N)")
    display = TrainingProgress(console)
    try:
        result = run_training(config, run_dir, resume=resume, overwrite=overwrite, progress=display,
                              steps=steps if resume else None)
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
    console.print(f"final evaluation: [bold]{final.headline()}[/bold]" if final else "no evaluation")
    console.print(f"results in [bold]{escape(str(run_dir))}[/bold]: config.json, evaluations.csv, logs/, "
                  f"final_model.zip, learning_curve.png")


@friendly_errors
def evaluate(
    model: Annotated[Path, typer.Argument(help="A model .zip (final_model.zip or a checkpoint) in a run directory.")],
    episodes: Annotated[int, typer.Option(help="Evaluation episodes.")] = 50,
    task: Annotated[str | None, typer.Option(help="Task (default: the run's config.json).")] = None,
    env: EnvOption = None,
    suite: SuiteOption = None,
    env_kwargs: EnvKwargsOption = None,
    save_rollout: Annotated[Path | None, typer.Option(help="Also save the first episode as a demo-format .npz "
                                                      "(for `koi-sb3 reward`).")] = None,
) -> None:
    """Success rate and return of a trained model, as a table."""
    from koi_sb3.demos import save_demos
    from koi_sb3.learner.algorithm import KOIDDPG
    from koi_sb3.runs.evaluation import InputMappedPolicy, evaluate_success, record_rollout
    from koi_sb3.runs.pipeline import learner_inputs, make_task_env
    from koi_sb3.runs.run_dir import load_run_config
    from koi_sb3.suites import get_suite

    if not model.is_file():
        raise FileNotFoundError(f"model file {model} does not exist")
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    run_dir = model.parent.parent if model.parent.name == "checkpoints" else model.parent
    config = load_run_config(run_dir) if (run_dir / "config.json").is_file() else TrainConfig()
    if task or env:
        suite_name, task_name = resolve_env(task, env, suite)
        assert task_name is not None
        config = replace(config, suite=suite_name, task=task_name)
    if env_kwargs is not None:
        config = replace(config, env_kwargs=parse_env_kwargs(env_kwargs))
    get_suite(config.suite).check_task(config.task)
    environment = make_task_env(config, evaluation=True)  # the full observations: a saved rollout is a demo
    agent = InputMappedPolicy(KOIDDPG.load(model, env=None), learner_inputs(config))
    result = evaluate_success(agent, environment, episodes)
    table = Table("task", "episodes", "success rate", "mean return")
    rate = "unknown (the env reports no success)" if result.success_rate is None else f"{result.success_rate:.0%}"
    table.add_row(escape(config.task), str(episodes), rate, f"{result.mean_return:.1f}")
    print_table(table)
    if save_rollout is not None:
        episode, _, _ = record_rollout(agent, environment)
        save_demos(save_rollout, [episode])
        console.print(f"saved a rollout to {escape(str(save_rollout))}")
