"""`koi-sb3`: collect demos, compute key states, train, evaluate and plot, on Meta-World or any gymnasium env.

Each command parses options, builds a config and calls the library (koi_sb3.pipeline,
koi_sb3.suites, koi_sb3.demo_sources). Library errors name config fields (`vlm_model`);
the CLI names the option that sets each one (--model) when it prints them.
"""

from __future__ import annotations

import ast
import functools
import inspect
import itertools
import json
import re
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
from koi_sb3.config import METHODS, PROTOCOLS, TrainConfig, checked_field_value, config_for_protocol, with_settings
from koi_sb3.learners import LEARNER_SETTINGS

# Known third-party warnings that say nothing about a user's run: gymnasium's passive checker on
# Meta-World's observation bounds (its boxes are loose, by design), and Meta-World's experts on
# their own gains. Filtered in the command line only; library users keep every warning.
for _module in ("gymnasium.utils.passive_env_checker", "metaworld.policies.policy"):
    warnings.filterwarnings("ignore", category=UserWarning, module=_module)

app = typer.Typer(add_completion=False, no_args_is_help=True, rich_markup_mode=None,  # help text as written: [grid]
                  help="KOI (key-state guided online imitation) with Stable-Baselines3, on Meta-World or any "
                       "gymnasium env.")
console = Console(soft_wrap=True)  # a message naming a path stays one line (the terminal wraps it, a log does not)
errors = Console(stderr=True, soft_wrap=True)  # one unbroken line per error
F = TypeVar("F", bound=Callable[..., Any])


def print_table(table: Table) -> None:
    """Print ``table`` on stdout; off a terminal (a pipe, a log file) at its natural width, since rich would
    squeeze it into 80 columns and cut every cell of a wide table to a character or two."""
    if console.is_terminal:
        console.print(table, soft_wrap=False)
        return
    natural = console.measure(table, options=console.options.update(max_width=10_000)).maximum
    Console(width=max(console.width, natural)).print(table)  # print(width=) is capped at the console's width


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


HELP = {**{name: text[0].upper() + text[1:] + "." for name, text in LEARNER_SETTINGS.items()}, **field_help()}


# Config fields that have an option of their own; any other field is set with --set FIELD=VALUE.
FIELD_OPTIONS = {
    "demos": "--demos", "vlm_model": "--model", "vlm_base_url": "--base-url", "semantic_flags": "--subgoal-keys",
    "semantic_indices": "--indices", "env_kwargs": "--env-kwargs", "success_key": "--success-key",
    "bc_steps": "--bc-steps", "bc_weight_mode": "--bc-weight-mode", "eval_every": "--eval-every",
    "eval_episodes": "--eval-episodes", "steps": "--steps", "learner": "--learner",
    "api_key": "--api-key",  # not a config field: used, never saved
    "overwrite": "--overwrite", "resume": "--resume", "keep_replay_buffer": "--keep-buffer",  # `train`'s
}


def as_cli_message(message: str) -> str:
    """A library message with each backticked config field named by the option that sets it.

    Example:
        >>> as_cli_message("semantic=vlm needs `vlm_model`; set `max_episode_steps`")
        'semantic=vlm needs `--model`; set `--set max_episode_steps=...`'
    """
    names = {f.name for f in fields(TrainConfig)} | set(FIELD_OPTIONS) | set(LEARNER_SETTINGS)

    def option(match: re.Match[str]) -> str:
        name = match.group(1)
        if name not in names:
            return match.group(0)
        return f"`{FIELD_OPTIONS.get(name, f'--set {name}=...')}`"

    return re.sub(r"`([a-z_]+)`", option, message)


def friendly_errors(command: F, *, translate: bool = True) -> F:
    """Turn library errors on bad input into one clear line and a non-zero exit.

    ``translate``: name config fields by this command's options (not for `sweep`, whose spec
    file names the fields themselves).
    """
    def message(error: BaseException) -> str:
        return escape(as_cli_message(str(error)) if translate else str(error))

    @functools.wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return command(*args, **kwargs)
        except typer.Exit:
            raise  # a command's own exit status (typer.Exit is a RuntimeError)
        except (ValueError, KeyError, FileNotFoundError, FileExistsError) as error:
            errors.print(f"[red]error:[/red] {message(error)}")
            raise typer.Exit(2) from error
        except (RuntimeError, OSError) as error:  # includes VLMError
            errors.print(f"[red]error:[/red] {message(error)}")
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
    """``KEY=VALUE`` for any TrainConfig field or learner setting; VALUE is JSON when it parses, else a string."""
    key, sep, raw = text.partition("=")
    if not sep:
        known = ({f.name for f in fields(TrainConfig)} | set(LEARNER_SETTINGS)) - {"learner_kwargs"}
        raise ValueError(f"--set takes KEY=VALUE with KEY one of: {', '.join(sorted(known))}; got {text!r}")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    try:
        return key, checked_field_value(key, value)
    except ValueError as error:  # the field is named by --set itself here, not by its own option
        raise ValueError(f"--set {text}: {str(error).replace(f'`{key}`', key)}") from None


# ---- which env: --task (a suite's task, Meta-World by default) or --env (any gymnasium env) -------

EnvOption = Annotated[str | None, typer.Option(
    "--env", help="A gymnasium env instead of a Meta-World task: a registered id (Pendulum-v1) or an entry point "
                  "(my_pkg.envs:ReachEnv).")]
SuiteOption = Annotated[str | None, typer.Option(help="Env suite of --task: metaworld (default with --task), "
                                                 "gymnasium (default with --env), or a registered one.")]
EnvKwargsOption = Annotated[str | None, typer.Option(help=HELP["env_kwargs"] + ' E.g. \'{"g": 9.81}\'.')]
SuccessKeyOption = Annotated[str | None, typer.Option(help=HELP["success_key"] + " Default: is_success.")]


def resolve_env(task: str | None, env: str | None, suite: str | None, default_task: str | None = "drawer-open-v3"
                ) -> tuple[str, str | None]:
    """(suite, task) from --task / --env / --suite; --env means the gymnasium suite unless --suite says otherwise."""
    if task is not None and env is not None:
        raise ValueError(f"--task {task!r} and --env {env!r} both name the env; give one")
    if env is not None:
        return suite or "gymnasium", env
    return suite or "metaworld", task if task is not None else default_task


def parse_env_kwargs(text: str | None) -> dict[str, Any]:
    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as error:
        raise ValueError(f"--env-kwargs must be a JSON object such as '{{\"g\": 9.81}}'; got {text!r} ({error})") \
            from None
    if not isinstance(value, dict):
        raise ValueError(f"--env-kwargs must be a JSON object such as '{{\"g\": 9.81}}'; got {text!r}")
    return value


def env_config(suite: str, task: str, env_kwargs: str | None, success_key: str | None, protocol: str | None = None,
               **values: Any) -> TrainConfig:
    """A config for the env options, on the suite's default protocol unless ``protocol`` is given."""
    from koi_sb3.suites import get_suite

    preset = protocol or get_suite(suite).protocols[0]
    extra = {"success_key": success_key} if success_key else {}
    return config_for_protocol(preset, suite=suite, task=task, env_kwargs=parse_env_kwargs(env_kwargs),
                               **extra, **values)


def path_part(task: str) -> str:
    """A task name as one folder name (entry points and namespaced ids hold ':' and '/')."""
    return task.replace("/", "-").replace(":", "-")


# ---- commands ------------------------------------------------------------------------------------

@app.command()
@friendly_errors
def collect(
    task: Annotated[str | None, typer.Option(help="Meta-World task, e.g. drawer-open-v3 (its scripted expert).")]
    = None,
    env: EnvOption = None,
    policy: Annotated[str | None, typer.Option(help="With --env: a saved SB3 model (PATH.zip, any algorithm) or a "
                                               "scripted module:function (observation -> action).")] = None,
    minari: Annotated[str | None, typer.Option(help="A local Minari dataset id (nothing is downloaded); with --env "
                                               "its spaces are checked against the env's.")] = None,
    hdf5: Annotated[Path | None, typer.Option(help="An HDF5 file in robomimic's layout (LIBERO's human demos: "
                                              "data/demo_K/obs/KEY, actions); give --obs-keys.")] = None,
    obs_keys: Annotated[str | None, typer.Option(help="With --hdf5: comma-separated obs keys, concatenated in this "
                                                 "order (e.g. joint_states,gripper_states).")] = None,
    image_key: Annotated[str | None, typer.Option(help="With --hdf5: the camera kept as frames (e.g. agentview_rgb)."
                                                  )] = None,
    flip_images: Annotated[bool, typer.Option(help="With --hdf5: turn the frames upside down (LIBERO's renders are)."
                                              )] = False,
    episodes: Annotated[int, typer.Option(help="Demos to record (Meta-World: demo k on task variation k); with "
                                          "--minari or --hdf5, the first N episodes.")] = 1,
    all_episodes: Annotated[bool, typer.Option(help="Keep failed episodes too (success is known where the env "
                                               "reports it under --success-key).")] = False,
    out: Annotated[Path, typer.Option(help="Folder for demos.npz.")] = Path("demos"),
    suite: SuiteOption = None,
    env_kwargs: EnvKwargsOption = None,
    success_key: SuccessKeyOption = None,
    max_episode_steps: Annotated[int | None, typer.Option(help="With --env: agent steps per episode (default: the "
                                                          "env's own limit).")] = None,
    frames: Annotated[bool, typer.Option(help="With --env --policy: store 84x84 renders (for --semantic vlm or "
                                         "uvd on frames, and flow motion).")] = False,
    task_seed: Annotated[int, typer.Option(help=HELP["task_seed"])] = 0,
    image_size: Annotated[int | None, typer.Option(help="Side of the recorded frames in pixels (the suite expert's, "
                                                   "or --frames'): the training run's image_size for --obs pixels. "
                                                   "Default: the protocol's (Meta-World 84, LIBERO 128).")] = None,
    max_steps: Annotated[int, typer.Option(help="Step limit of a Meta-World expert episode (cut at success + "
                                           "margin).")] = 500,
    success_margin: Annotated[int, typer.Option(help="Steps kept after the first success (Meta-World).")] = 10,
    demo_length: Annotated[str, typer.Option(help="Meta-World: full (the whole training episode where the expert "
                                             "is still successful at its end, the public code's; cut where it is "
                                             "not) | cut (at the first success + --success-margin).")] = "full",
    action_repeat: Annotated[int | None, typer.Option(help=HELP["action_repeat"] + " Use the training "
                                                      "protocol's. Default: the suite's (Meta-World's paper "
                                                      "protocol: 2; --env: 1).")] = None,
    dry_run: Annotated[bool, typer.Option(help="Say which suite, env and source would be used; record nothing.")]
    = False,
) -> None:
    """Record demos into OUT/demos.npz: Meta-World's scripted expert, a policy on any env, or a Minari dataset."""
    from koi_sb3.demos import save_demos
    from koi_sb3.suites import get_suite

    if hdf5 is not None:
        from koi_sb3.demo_sources import demos_from_robomimic

        keys = parse_names(obs_keys)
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
        return
    if minari is None and env is None and suite in (None, "metaworld") and (policy or frames):
        raise ValueError("--policy and --frames record from a gymnasium env: give --env too")
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    suite_name, task_name = resolve_env(task, env, suite, None if minari else "drawer-open-v3")
    if minari is not None:
        source = f"Minari dataset {minari}"
    elif policy is None and (suite_name == "metaworld" or get_suite(suite_name).has_expert):
        source = "the suite's scripted expert"
    elif policy is None:
        raise ValueError(f"suite {suite_name} has no scripted expert: give --policy (PATH.zip or module:function) or "
                         "--minari DATASET")
    else:
        source = f"policy {policy}"
    values: dict[str, Any] = {"task_seed": task_seed, "demo_length": demo_length}
    if image_size is not None:
        if image_size < 8:
            raise ValueError(f"--image-size must be at least 8 pixels, got {image_size}")
        values["image_size"] = image_size
    if action_repeat is not None:
        values["action_repeat"] = action_repeat
    if max_episode_steps is not None:
        values["max_episode_steps"] = max_episode_steps
    config = None if task_name is None else env_config(suite_name, task_name, env_kwargs, success_key, **values)
    if config is not None:
        get_suite(config.suite).check_task(config.task)  # before the folder exists: bad input leaves nothing
    if dry_run:
        console.print_json(json.dumps({"suite": suite_name, "task": task_name, "source": source,
                                       "action_repeat": None if config is None else config.action_repeat,
                                       "episodes": episodes, "out": str(out / "demos.npz")}))
        return
    path = out / "demos.npz"
    if minari is not None or policy is not None:  # every check (spaces, imports) runs before the folder exists
        if minari is not None:
            demos = _minari_demos(minari, episodes, config, all_episodes)
        else:
            assert config is not None and policy is not None
            demos = _policy_demos(config, policy, episodes, all_episodes, frames)
        _make_folder(out)
        save_demos(path, demos)
    else:  # the suite's expert writes the file itself
        assert config is not None
        _make_folder(out)
        demos = (_metaworld_demos(config, episodes, path, max_steps, success_margin) if config.suite == "metaworld"
                 else get_suite(config.suite).record_expert_demos(config, episodes, path))
    console.print(f"wrote {len(demos)} demo(s) of {escape(task_name or str(minari))} "
                  f"({', '.join(str(d.num_steps) for d in demos)} steps) to [bold]{escape(str(path))}[/bold]")


def _make_folder(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise OSError(f"cannot create the output folder {out}: {error.strerror}") from error


def _metaworld_demos(config: TrainConfig, episodes: int, path: Path, max_steps: int, success_margin: int) -> Any:
    from koi_sb3.suites.metaworld import collect_expert_demos

    full = config.demo_length in ("full", "auto")
    return collect_expert_demos(config.task, episodes, path, task_seed=config.task_seed,
                                max_steps=config.max_episode_steps or max_steps if full else max_steps,
                                success_margin=success_margin, action_repeat=config.action_repeat,
                                image_size=config.image_size, full_length=full)


def _policy_demos(config: TrainConfig, policy: str, episodes: int, all_episodes: bool, frames: bool) -> Any:
    from koi_sb3.demo_sources import load_policy, record_policy_demos
    from koi_sb3.pipeline import make_task_env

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
    from koi_sb3.demo_sources import demos_from_minari
    from koi_sb3.pipeline import make_task_env

    environment = None if config is None else make_task_env(config)
    try:
        return demos_from_minari(dataset, episodes, env=environment, only_successful=not all_episodes).demos
    finally:
        if environment is not None:
            environment.close()


@app.command()
@friendly_errors
def keystates(
    demo: Annotated[Path, typer.Argument(help="Demo file (.npz) from `koi-sb3 collect`.")],
    semantic: Annotated[str, typer.Option(help=HELP["semantic"])] = "auto",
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
    from koi_sb3.pipeline import make_semantic_source, resolve_semantic
    from koi_sb3.plots import plot_key_states
    from koi_sb3.suites import get_suite

    suite_name, task_name = resolve_env(task, env, suite)
    assert task_name is not None
    # Typer gives strings; TrainConfig checks each named choice (and says which are accepted).
    options: dict[str, Any] = {"semantic": semantic, "marginal": marginal, "motion": motion}
    config = TrainConfig(suite=suite_name, task=task_name, semantic_flags=parse_names(flags), vlm_model=model,
                         vlm_base_url=base_url, vlm_subgoals=parse_subgoals(subgoals), **options)
    chosen_suite = get_suite(suite_name)
    chosen_suite.check_task(task_name)
    demos = load_demos(demo)
    vlm = {"model": model, "base_url": base_url, "api_key": api_key, "subgoals": parse_subgoals(subgoals)}
    subgoal_flags = chosen_suite.subgoal_flags(config)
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


@app.command()
@friendly_errors
def train(
    task: Annotated[str | None, typer.Option(help=HELP["task"] + " Default: drawer-open-v3.")] = None,
    env: EnvOption = None,
    suite: SuiteOption = None,
    env_kwargs: EnvKwargsOption = None,
    success_key: SuccessKeyOption = None,
    method: Annotated[str | None, typer.Option(help=" | ".join(METHODS) + ". Default: koi.")] = None,
    steps: Annotated[int | None, typer.Option(help=HELP["steps"] + " Default: 20000; with --resume, the run's "
                                              "new budget.")] = None,
    seed: Annotated[int, typer.Option(help=HELP["seed"])] = 0,
    protocol: Annotated[str | None, typer.Option(help="paper (Meta-World's default: random task variation at every "
                                                 "reset, action repeat 2, 50 evaluation episodes) | fixed-variation "
                                                 "(the demo's variation) | native (--env's default: the env as it "
                                                 "comes)")] = None,
    out: Annotated[Path | None, typer.Option(help="Run directory (default runs/TASK/METHOD/seedS).")] = None,
    demos: Annotated[Path | None, typer.Option(help=HELP["demos"] + " Needed with --env (`koi-sb3 collect`).")]
    = None,
    semantic: Annotated[str, typer.Option(help=HELP["semantic"])] = "auto",
    indices: Annotated[str | None, typer.Option(help=HELP["semantic_indices"])] = None,
    flags: Annotated[str | None, typer.Option("--subgoal-keys", "--flags", help=HELP["semantic_flags"])] = None,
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
    learner: Annotated[str, typer.Option(help=HELP["learner"])] = "koi",
    obs: Annotated[str, typer.Option(help="state | pixels (the paper's 84x84 frames, a stack of 3, DrQ-v2 encoder, "
                                     "OT on the learner's features) | pixels+state (a Dict of both). Pixel runs "
                                     "need demos with frames (`koi-sb3 collect` records them).")] = "state",
    setting: Annotated[list[str] | None, typer.Option("--set", help="KEY=VALUE for any other config field "
                                                      "(see `--dry-run` for all of them).")] = None,
    dry_run: Annotated[bool, typer.Option(help="Print the resolved config (suite included) as JSON and exit.")]
    = False,
    resume: Annotated[bool, typer.Option(help="Continue the run in --out from its last checkpoint.")] = False,
    overwrite: Annotated[bool, typer.Option(help="Start afresh where --out already holds a run (its files are "
                                            "removed once every check has passed).")] = False,
    keep_buffer: Annotated[bool, typer.Option(help="Keep the replay buffer (about 100 MB) once the run has "
                                              "finished; it is deleted otherwise.")] = False,
) -> None:
    """Collect (or load) demos, compute key states, BC-pretrain, fine-tune with KOIDDPG, evaluate, plot."""
    from koi_sb3_cli.progress import TrainingProgress

    from koi_sb3.pipeline import train as run_training
    from koi_sb3.run_dir import load_run_config, resolved_config_json
    from koi_sb3.suites import get_suite

    if protocol is not None and protocol not in PROTOCOLS:
        raise ValueError(f"unknown --protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")
    suite_name, task_name = resolve_env(task, env, suite)
    assert task_name is not None
    given = {"bc_steps": bc_steps, "bc_weight_mode": bc_weight_mode, "eval_every": eval_every,
             "eval_episodes": eval_episodes}
    config = env_config(
        suite_name, task_name, env_kwargs, success_key, protocol, method=method or "koi",
        steps=20_000 if steps is None else steps, seed=seed, demos=str(demos) if demos else None,
        semantic=semantic, semantic_indices=parse_ints(indices, "--indices"), semantic_flags=parse_names(flags),
        motion=motion, marginal=marginal, vlm_model=model, vlm_base_url=base_url,
        vlm_subgoals=parse_subgoals(subgoals), obs=obs, learner=learner, keep_replay_buffer=keep_buffer,
        **({"net_arch": (1024, 1024)} if paper_network else {}),
        **{key: value for key, value in given.items() if value is not None},
    )
    overrides = dict(parse_setting(s) for s in setting or [])
    if overrides:
        config = with_settings(config, **overrides)
    run_dir = out or Path("runs") / path_part(config.task) / config.method / f"seed{config.seed}"
    if resume and overwrite:
        raise ValueError("--resume continues the run in --out and --overwrite starts it afresh: give one")
    if resume:
        stored = load_run_config(run_dir)
        for name, given_value in (("task", task or env), ("method", method)):
            if given_value is not None and given_value != getattr(stored, name):
                raise ValueError(f"--resume continues {run_dir}, a {name} {getattr(stored, name)!r} run; "
                                 f"--{name} {given_value!r} conflicts (use another --out for a new run)")
        if setting:
            raise ValueError("--resume takes its settings from the run's config.json; --set cannot change them "
                             "(only --steps extends the budget)")
        config = stored if steps is None else replace(stored, steps=steps)
    get_suite(config.suite).check(config)
    if dry_run:
        semantic_source, motion_source = config.key_state_recipe()
        console.print_json(resolved_config_json(config, out=str(run_dir), resolved_semantic=semantic_source,
                                                resolved_motion=motion_source))
        return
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


@app.command()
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
    from koi_sb3.algorithm import KOIDDPG
    from koi_sb3.demos import save_demos
    from koi_sb3.evaluation import InputMappedPolicy, evaluate_success, record_rollout
    from koi_sb3.pipeline import learner_inputs, make_task_env
    from koi_sb3.run_dir import load_run_config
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


@app.command()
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
    from koi_sb3.plots import plot_learning_curves
    from koi_sb3.run_dir import load_run_config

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
    print_table(table)
    console.print(f"wrote [bold]{escape(str(out))}[/bold]")


@app.command()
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
) -> None:
    """The OT plan as a heatmap and the per-step rewards of ROLLOUT, KOI beside ROT."""
    from koi_sb3.demos import load_demos
    from koi_sb3.features import Standardizer
    from koi_sb3.keystates import key_states_path, load_key_states
    from koi_sb3.plots import plot_reward_comparison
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
    results = plot_reward_comparison(demos[0], rollouts[0], keys[0].weights, out, featurizer)
    table = Table("marginal", "summed reward", "total cost")
    for name, result in results.items():
        table.add_row(name, f"{result.rewards.sum():.4f}", f"{result.total_cost:.4f}")
    print_table(table)
    console.print(f"wrote [bold]{escape(str(out))}[/bold]")


@app.command()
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
    print_table(table)


if __name__ == "__main__":
    app()
