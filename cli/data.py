"""`koi-sb3 collect` and `koi-sb3 keystates`: demos from an expert, a policy or a dataset, and their key states."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any

import typer
from koi_sb3_cli.app import (
    HELP,
    EnvKwargsOption,
    EnvOption,
    SuccessKeyOption,
    SuiteOption,
    console,
    env_config,
    friendly_errors,
    parse_ints,
    parse_names,
    parse_subgoals,
    print_table,
    resolve_env,
)
from rich.markup import escape
from rich.table import Table

from koi_sb3.runs.config import TrainConfig

# `collect`'s options, one alias each (the env options come from koi_sb3_cli.app).
ExpertTask = Annotated[str | None, typer.Option("--task", help="A suite's task, e.g. drawer-open-v3 (its scripted "
                                                "expert).")]
Policy = Annotated[str | None, typer.Option(help="With --env: a saved SB3 model (PATH.zip, any algorithm) or a "
                                            "scripted module:function (observation -> action).")]
Minari = Annotated[str | None, typer.Option(help="A local Minari dataset id (nothing is downloaded); with --env its "
                                            "spaces are checked against the env's.")]
HDF5 = Annotated[Path | None, typer.Option(help="An HDF5 file in robomimic's layout (LIBERO's human demos: "
                                           "data/demo_K/obs/KEY, actions); give --obs-keys.")]
ObsKeys = Annotated[str | None, typer.Option(help="With --hdf5: comma-separated obs keys, concatenated in this order "
                                             "(e.g. joint_states,gripper_states).")]
ImageKey = Annotated[str | None, typer.Option(help="With --hdf5: the camera kept as frames (e.g. agentview_rgb).")]
FlipImages = Annotated[bool, typer.Option(help="With --hdf5: turn the frames upside down (LIBERO's renders are).")]
Episodes = Annotated[int, typer.Option(help="Demos to record (Meta-World: demo k on task variation k); with --minari "
                                       "or --hdf5, the first N episodes.")]
AllEpisodes = Annotated[bool, typer.Option(help="Keep failed episodes too (success is known where the env reports it "
                                           "under --success-key).")]
DemoFolder = Annotated[Path, typer.Option("--out", help="Folder for demos.npz.")]
MaxEpisodeSteps = Annotated[int | None, typer.Option(help="With --env: agent steps per episode (default: the env's "
                                                     "own limit).")]
Frames = Annotated[bool, typer.Option(help="With --env --policy: store 84x84 renders (for --semantic vlm or uvd on "
                                      "frames, and flow motion).")]
TaskSeed = Annotated[int, typer.Option(help=HELP["task_seed"])]
ImageSize = Annotated[int | None, typer.Option(help="Side of the recorded frames in pixels (the suite expert's, or "
                                               "--frames'): the training run's image_size for --obs pixels. Default: "
                                               "the protocol's (Meta-World 84, LIBERO 128).")]
DemoLength = Annotated[str, typer.Option(help="Meta-World: full (the whole training episode where the expert is still "
                                         "successful at its end, the public code's; cut where it is not) | cut (10 "
                                         "steps after the first success).")]
ActionRepeat = Annotated[int | None, typer.Option(help=HELP["action_repeat"] + " Use the training protocol's. "
                                                  "Default: the suite's (Meta-World's paper protocol: 2; --env: 1).")]
CollectDryRun = Annotated[bool, typer.Option("--dry-run", help="Say which suite, env and source would be used; "
                                             "record nothing.")]


@friendly_errors
def collect(
    task: ExpertTask = None, env: EnvOption = None, policy: Policy = None, minari: Minari = None, hdf5: HDF5 = None,
    obs_keys: ObsKeys = None, image_key: ImageKey = None, flip_images: FlipImages = False, episodes: Episodes = 1,
    all_episodes: AllEpisodes = False, out: DemoFolder = Path("demos"), suite: SuiteOption = None,
    env_kwargs: EnvKwargsOption = None, success_key: SuccessKeyOption = None,
    max_episode_steps: MaxEpisodeSteps = None, frames: Frames = False, task_seed: TaskSeed = 0,
    image_size: ImageSize = None, demo_length: DemoLength = "full", action_repeat: ActionRepeat = None,
    dry_run: CollectDryRun = False,
) -> None:
    """Record demos into OUT/demos.npz: a suite's scripted expert, a policy on any env, or a Minari dataset."""
    from koi_sb3.demos import save_demos
    from koi_sb3.suites import get_suite

    if hdf5 is not None:
        _collect_hdf5(hdf5, parse_names(obs_keys), image_key, flip_images, episodes, out, dry_run)
        return
    if minari is None and env is None and suite in (None, "metaworld") and (policy or frames):
        raise ValueError("--policy and --frames record from a gymnasium env: give --env too")
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    if image_size is not None and image_size < 8:
        raise ValueError(f"--image-size must be at least 8 pixels, got {image_size}")
    suite_name, task_name = resolve_env(task, env, suite, None if minari else "drawer-open-v3")
    source = _demo_source(suite_name, policy, minari)
    values = {"task_seed": task_seed, "demo_length": demo_length, "image_size": image_size,
              "action_repeat": action_repeat, "max_episode_steps": max_episode_steps}
    config = None if task_name is None else env_config(suite_name, task_name, env_kwargs, success_key,
                                                       **{k: v for k, v in values.items() if v is not None})
    if config is not None:
        get_suite(config.suite).check_task(config.task)  # before the folder exists: bad input leaves nothing
    if dry_run:
        console.print_json(json.dumps({"suite": suite_name, "task": task_name, "source": source,
                                       "action_repeat": None if config is None else config.action_repeat,
                                       "episodes": episodes, "out": str(out / "demos.npz")}))
        return
    path = out / "demos.npz"
    if minari is not None or policy is not None:  # every check (spaces, imports) runs before the folder exists
        demos = (_minari_demos(minari, episodes, config, all_episodes) if minari is not None
                 else _policy_demos(config, policy, episodes, all_episodes, frames))  # type: ignore[arg-type]
        _make_folder(out)
        save_demos(path, demos)
    else:  # the suite's expert writes the file itself
        assert config is not None
        _make_folder(out)
        demos = get_suite(config.suite).record_expert_demos(config, episodes, path)
    console.print(f"wrote {len(demos)} demo(s) of {escape(task_name or str(minari))} "
                  f"({', '.join(str(d.num_steps) for d in demos)} steps) to [bold]{escape(str(path))}[/bold]")


def _demo_source(suite_name: str, policy: str | None, minari: str | None) -> str:
    """Where `collect`'s demos come from, in words; a ValueError for a suite without an expert and no source."""
    from koi_sb3.suites import get_suite

    if minari is not None:
        return f"Minari dataset {minari}"
    if policy is not None:
        return f"policy {policy}"
    if not get_suite(suite_name).has_expert:
        raise ValueError(f"suite {suite_name} has no scripted expert: give --policy (PATH.zip or module:function) or "
                         "--minari DATASET")
    return "the suite's scripted expert"


def _collect_hdf5(hdf5: Path, keys: tuple[str, ...], image_key: str | None, flip_images: bool, episodes: int,
                  out: Path, dry_run: bool) -> None:
    """`collect --hdf5`: robomimic-layout demos (LIBERO's human demos) into OUT/demos.npz."""
    from koi_sb3.demos import save_demos
    from koi_sb3.envs.demo_sources import demos_from_robomimic

    if not keys:
        raise ValueError("--hdf5 needs --obs-keys: the observation keys to concatenate (e.g. "
                         "joint_states,gripper_states)")
    demos = demos_from_robomimic(hdf5, keys, image_key=image_key, flip_images=flip_images, episodes=episodes)
    if dry_run:
        console.print_json(json.dumps({"source": f"HDF5 file {hdf5}", "episodes": len(demos),
                                       "out": str(out / "demos.npz")}))
        return
    _make_folder(out)
    save_demos(out / "demos.npz", demos)
    console.print(f"wrote {len(demos)} demo(s) from {escape(str(hdf5))} "
                  f"({', '.join(str(d.num_steps) for d in demos)} steps) to [bold]{escape(str(out / 'demos.npz'))}"
                  "[/bold]")


def _make_folder(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise OSError(f"cannot create the output folder {out}: {error.strerror}") from error


def _policy_demos(config: TrainConfig, policy: str, episodes: int, all_episodes: bool, frames: bool) -> Any:
    from koi_sb3.envs.demo_sources import load_policy, record_policy_demos
    from koi_sb3.runs.pipeline import make_task_env

    if frames:
        config = replace(config, env_kwargs={**config.env_kwargs, "render_mode": "rgb_array"})
    environment = make_task_env(config)
    try:
        act = load_policy(policy, environment)
        recorded = record_policy_demos(environment, act, episodes, only_successful=not all_episodes,
                                       seed=config.seed, frames=frames, image_size=config.image_size)
    finally:
        environment.close()
    known = [s for s in recorded.successes if s is not None]
    if known:
        console.print(f"{sum(known)} of {len(recorded.successes)} episodes succeeded")
    else:
        console.print(escape(f"the env does not report success (info[{config.success_key!r}]): every episode was "
                             "kept"))
    return recorded.demos


def _minari_demos(dataset: str, episodes: int | None, config: TrainConfig | None, all_episodes: bool) -> Any:
    from koi_sb3.envs.demo_sources import demos_from_minari
    from koi_sb3.runs.pipeline import make_task_env

    environment = None if config is None else make_task_env(config)
    try:
        return demos_from_minari(dataset, episodes, env=environment, only_successful=not all_episodes).demos
    finally:
        if environment is not None:
            environment.close()


@friendly_errors
def keystates(
    demo: Annotated[Path, typer.Argument(help="Demo file (.npz) from `koi-sb3 collect`.")],
    semantic: Annotated[str | None, typer.Option(help=HELP["semantic"] + " Default: auto.")] = None,
    motion: Annotated[str | None, typer.Option(help="Motion source: flow | uniform | state | none (default: flow, "
                                               "state for a demo without frames).")] = None,
    task: Annotated[str | None, typer.Option(help="Meta-World task (picks the default info flags).")] = None,
    env: EnvOption = None,
    suite: SuiteOption = None,
    indices: Annotated[str | None, typer.Option(help="0-based key states for --semantic manual, e.g. 40,96.")] = None,
    flags: Annotated[str | None, typer.Option("--subgoal-keys", "--flags",
                                              help="Info flags for --semantic info, e.g. near_object,success "
                                                   "(default: the suite's for the task; is_success for --env).")]
    = None,
    every: Annotated[int, typer.Option(help="Spacing for --semantic uniform.")] = 10,
    marginal: Annotated[str | None, typer.Option(help=HELP["marginal"] + " Default: public-code.")] = None,
    model: Annotated[str | None, typer.Option(help=HELP["vlm_model"])] = None,
    base_url: Annotated[str | None, typer.Option(help=HELP["vlm_base_url"])] = None,
    api_key: Annotated[str | None, typer.Option(help="API key for --semantic vlm (never saved or printed).")]
    = None,
    subgoals: Annotated[str | None, typer.Option(help="Semicolon-separated subgoals for --semantic vlm.")] = None,
) -> None:
    """Compute key states and the KOI marginal; save JSON, a contact sheet and a marginal plot beside DEMO."""
    from koi_sb3.demos import load_demos
    from koi_sb3.keystates import compute_key_states, key_states_path, save_key_states
    from koi_sb3.runs.pipeline import make_semantic_source, resolve_semantic
    from koi_sb3.runs.plots import plot_key_states
    from koi_sb3.suites import get_suite

    suite_name, task_name = resolve_env(task, env, suite)
    assert task_name is not None
    given = {"semantic": semantic, "marginal": marginal, "motion": motion}  # TrainConfig checks them; None: its default
    options: dict[str, Any] = {key: value for key, value in given.items() if value is not None}
    config = TrainConfig(suite=suite_name, task=task_name, semantic_flags=parse_names(flags), vlm_model=model,
                         vlm_base_url=base_url, vlm_subgoals=parse_subgoals(subgoals), **options)
    chosen_suite = get_suite(suite_name)
    chosen_suite.check_task(task_name)
    demos = load_demos(demo)
    vlm = {"model": model, "base_url": base_url, "api_key": api_key, "subgoals": parse_subgoals(subgoals)}
    subgoal_flags = chosen_suite.subgoal_flags(config, demos)
    semantic_name, why = resolve_semantic(config.semantic, subgoal_flags, demos)
    source = make_semantic_source(semantic_name, flags=subgoal_flags,
                                  indices=parse_ints(indices, "--indices"), every=every, vlm=vlm,
                                  description=chosen_suite.task_description(task_name))
    if config.semantic == "auto":
        console.print(f"semantic key states: {escape(semantic_name)} ({escape(why)})")
    keys = [compute_key_states(d, source, config.motion or ("flow" if d.frames is not None else "state"),
                               config.marginal) for d in demos]
    if config.semantic == "auto":
        keys = [replace(k, semantic_source={**k.semantic_source, "chosen": why}) for k in keys]
    json_path = key_states_path(demo)
    save_key_states(json_path, keys)
    stem = demo.with_name(demo.stem)
    table = Table("demo", "states", "semantic", "motion")
    for k, (d, key) in enumerate(zip(demos, keys, strict=True)):
        suffix = "" if len(demos) == 1 else f".{k}"
        plot_key_states(d, key, f"{stem}.keystates{suffix}.png", f"{stem}.marginal{suffix}.png")
        table.add_row(str(k), str(d.num_states), str(list(key.semantic)), str(list(key.motion)))
    print_table(table)
    console.print(f"saved [bold]{escape(str(json_path))}[/bold], contact sheet {escape(str(stem))}.keystates.png, "
                  f"marginal {escape(str(stem))}.marginal.png")
