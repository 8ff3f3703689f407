"""The gymnasium suite: any registered env id, or an env class or factory given as ``module:Attr``.

Success is read from ``info[success_key]`` (``is_success`` by default, SB3's convention);
the env keeps its own episode limit unless ``max_episode_steps`` is set.

Example:
    >>> from koi_sb3.runs.config import config_for_protocol
    >>> config = config_for_protocol("native", suite="gymnasium", task="Pendulum-v1")
    >>> env = GymnasiumSuite().make_env(config)
    >>> env.observation_space.shape, env.spec.max_episode_steps
    ((3,), 200)
    >>> make_gymnasium_env("Pendulm-v1")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: unknown gymnasium env 'Pendulm-v1': not a registered id (did you mean Pendulum-v1?) nor ...
"""

from __future__ import annotations

import difflib
import importlib
from typing import TYPE_CHECKING, Any

import gymnasium as gym
from gymnasium.wrappers import TimeLimit

from koi_sb3.envs.pixels import PixelObservation
from koi_sb3.suites.base import EVALUATION_SEED_OFFSET, ActionRepeat, SeedFirstReset, SuccessInfo, Suite

if TYPE_CHECKING:
    from koi_sb3.runs.config import TrainConfig

__all__ = ["GymnasiumSuite", "make_gymnasium_env"]


class GymnasiumSuite(Suite):
    """Envs from gymnasium's registry or a ``module:Attr`` entry point, with ``env_kwargs``."""

    name = "gymnasium"
    protocols = ("native",)
    observation_modes = ("state", "pixels", "pixels+state")

    def check_task(self, task: str) -> None:
        resolve_entry_point(task) if ":" in task else _check_registered(task)

    def make_env(self, config: TrainConfig, *, evaluation: bool = False) -> gym.Env[Any, Any]:
        pixels = config.obs != "state"
        kwargs = {**config.env_kwargs, "render_mode": "rgb_array"} if pixels else config.env_kwargs
        env = make_gymnasium_env(config.task, kwargs)
        env = SuccessInfo(env, config.success_key)
        if config.action_repeat > 1:
            env = ActionRepeat(env, config.action_repeat)
        if pixels:  # frames resized to image_size, rendered once per agent step
            env = PixelObservation(env, stack=config.frame_stack, image_size=config.image_size,
                                   include_state=config.obs == "pixels+state")
        if config.max_episode_steps is not None:  # agent steps; without it the env ends its own episodes
            env = TimeLimit(env, config.max_episode_steps)
        if evaluation:
            env = SeedFirstReset(env, config.seed + EVALUATION_SEED_OFFSET)
        return env


def make_gymnasium_env(task: str, env_kwargs: dict[str, Any] | None = None) -> gym.Env[Any, Any]:
    """``gym.make(task, **env_kwargs)`` for a registered id, or ``Attr(**env_kwargs)`` for ``module:Attr``."""
    kwargs = dict(env_kwargs or {})
    if ":" in task:
        factory = resolve_entry_point(task)
        try:
            env = factory(**kwargs)
        except TypeError as error:
            raise ValueError(f"env entry point {task!r} does not take `env_kwargs` {kwargs}: {error}") from None
        if not isinstance(env, gym.Env):
            raise ValueError(f"env entry point {task!r} returned {type(env).__name__}, not a gymnasium.Env")
        return env
    _check_registered(task)
    try:
        return gym.make(task, **kwargs)
    except TypeError as error:
        raise ValueError(f"env {task!r} does not take `env_kwargs` {kwargs}: {error}") from None


def resolve_entry_point(task: str) -> Any:
    """The object named by ``module:Attr`` (dots allowed in Attr), or a ValueError saying what failed."""
    module_name, _, attribute = task.partition(":")
    if not module_name or not attribute:
        raise ValueError(f"env entry point {task!r} must look like my_package.envs:ReachEnv")
    try:
        target: Any = importlib.import_module(module_name)
    except ImportError as error:
        raise ValueError(f"cannot import env entry point {task!r}: {error}") from None
    for part in attribute.split("."):
        if not hasattr(target, part):
            raise ValueError(f"env entry point {task!r}: module {module_name!r} has no attribute {attribute!r}")
        target = getattr(target, part)
    if not callable(target):
        raise ValueError(f"env entry point {task!r} is not an env class or factory")
    return target


def _check_registered(task: str) -> None:
    if task in gym.registry:
        return
    close = difflib.get_close_matches(task, list(gym.registry), n=1)
    hint = f" (did you mean {close[0]}?)" if close else " (e.g. Pendulum-v1)"
    raise ValueError(f"unknown gymnasium env {task!r}: not a registered id{hint} nor a module:Attr entry point")

