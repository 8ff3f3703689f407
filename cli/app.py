"""The `koi-sb3` application and what its commands share: consoles, one-line errors, option parsing, env options.

Library errors name config fields (`vlm_model`); :func:`friendly_errors` prints them with the option
that sets each one (--model). The commands live in :mod:`koi_sb3_cli.data` (collect, keystates),
:mod:`koi_sb3_cli.training` (train, evaluate) and :mod:`koi_sb3_cli.reports` (plot, diagnose,
reward, sweep); :mod:`koi_sb3_cli.main` puts them together.
"""

from __future__ import annotations

import ast
import functools
import inspect
import itertools
import json
import re
import warnings
from collections.abc import Callable
from dataclasses import fields
from typing import Annotated, Any, TypeVar

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from koi_sb3.learner.presets import LEARNER_SETTINGS
from koi_sb3.runs import config as config_module
from koi_sb3.runs.config import TrainConfig, checked_field_value, config_for_protocol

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
