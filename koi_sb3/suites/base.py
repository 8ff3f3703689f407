"""The suite interface: where a task's env, its success signal and its expert demos come from.

A suite is what ROT and DrQ-v2 keep in ``suite/metaworld.py`` and ``suite/dmc.py``: it makes
the env of a task for a run's config (observation mode, seed, protocol), reports success
as ``info["is_success"]`` (SB3's success metric, read at an episode's last step) where
the task has it, and may record expert demos and name the info flags that mark a
task's subgoals. Everything else (key states, BC, fine-tuning, evaluation, plots,
resume) is the same for every suite.

Example (a suite for one env, as a third-party package would register it):
    >>> import gymnasium as gym
    >>> class PendulumSuite(Suite):
    ...     name = "pendulum"
    ...     protocols = ("native",)
    ...     def check_task(self, task):
    ...         if task != "swing-up":
    ...             raise ValueError(f"unknown pendulum task {task!r}; the only task is swing-up")
    ...     def make_env(self, config, *, evaluation=False):
    ...         return gym.make("Pendulum-v1", max_episode_steps=config.max_episode_steps or 200)
    >>> PendulumSuite().check_task("swing-up")
"""

from __future__ import annotations

import abc
import os
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, ClassVar

import gymnasium as gym
import numpy as np

from koi_sb3.choices import check_choice
from koi_sb3.demos import Demonstration
from koi_sb3.ot.features import Featurizer, Standardizer

if TYPE_CHECKING:
    from koi_sb3.runs.config import TrainConfig

__all__ = ["EVALUATION_SEED_OFFSET", "ActionRepeat", "SeedFirstReset", "SuccessInfo", "Suite"]

EVALUATION_SEED_OFFSET = 10_000  # evaluation envs draw their starts apart from training's


class Suite(abc.ABC):
    """An env suite. Subclasses set ``name`` and ``protocols`` and define ``check_task`` and ``make_env``.

    Attributes:
        name: the suite's name (``TrainConfig.suite``).
        protocols: the presets of :data:`koi_sb3.runs.config.PROTOCOLS` that make sense here; the first is
            the default.
        observation_modes: the ``TrainConfig.obs`` values the suite can make envs for.
        features: the ``TrainConfig.features`` values it supports (``relative`` is Meta-World's).
        has_expert: whether :meth:`record_expert_demos` can record demos (a run without ``demos`` needs it).
        policy_inputs: the ``TrainConfig.policy_inputs`` values it supports (:meth:`input_map`).
        demo_lengths: the ``TrainConfig.demo_length`` values its expert records (``full`` is Meta-World's;
            ``auto`` is the suite's own choice).
    """

    name: ClassVar[str]
    protocols: ClassVar[tuple[str, ...]]
    observation_modes: ClassVar[tuple[str, ...]] = ("state",)
    features: ClassVar[tuple[str, ...]] = ("standardized", "raw")
    has_expert: ClassVar[bool] = False
    policy_inputs: ClassVar[tuple[str, ...]] = ("auto", "observation")
    demo_lengths: ClassVar[tuple[str, ...]] = ("auto", "cut")

    @abc.abstractmethod
    def check_task(self, task: str) -> None:
        """Raise a ValueError naming ``task`` and what is accepted unless the suite has it."""

    @abc.abstractmethod
    def make_env(self, config: TrainConfig, *, evaluation: bool = False) -> gym.Env[Any, Any]:
        """The env of ``config.task``, with ``info["is_success"]`` wherever the task says whether it succeeded.

        ``evaluation=True`` asks for an env whose episodes start where every other evaluation
        env of the same config starts (a fresh one is made for each evaluation).
        """

    def check(self, config: TrainConfig) -> None:
        """Everything about ``config`` this suite can check before a run writes anything."""
        self.check_task(config.task)
        check_choice(f"protocol for suite {self.name}", config.protocol, self.protocols)
        check_choice(f"obs for suite {self.name}", config.obs, self.observation_modes)
        check_choice(f"features for suite {self.name}", config.features, self.features)
        check_choice(f"policy_inputs for suite {self.name}", config.policy_inputs, self.policy_inputs)
        check_choice(f"demo_length for suite {self.name}", config.demo_length, self.demo_lengths)

    def input_map(self, config: TrainConfig) -> Callable[[np.ndarray], np.ndarray] | None:
        """What the actor and critic see of an observation ``(..., d) -> (..., k)`` for ``config.policy_inputs``;
        None when they see the observation as it is."""
        return None

    def record_expert_demos(self, config: TrainConfig, episodes: int,
                            out: str | os.PathLike[str]) -> list[Demonstration]:
        """Record ``episodes`` expert demos for ``config`` into ``out`` (.npz); suites without an expert refuse."""
        raise ValueError(f"suite {self.name} has no scripted expert for {config.task!r}: record demos from a policy "
                         "or a dataset first (koi_sb3.envs.demo_sources) and set `demos`")

    def subgoal_flags(self, config: TrainConfig, demos: Sequence[Demonstration]) -> tuple[str, ...]:
        """The info flags that mark subgoals of ``config.task`` in ``demos``, for ``semantic=info``."""
        return tuple(config.semantic_flags) or ("is_success",)

    def task_description(self, task: str) -> str:
        """The task in words, for a vision-language model's prompt."""
        return task

    def featurizer(self, config: TrainConfig, demos: Sequence[Demonstration]) -> Featurizer | None:
        """The OT features of ``config.features``, fitted on the demos; None for raw observations."""
        if config.features == "raw":
            return None
        if config.features == "standardized":
            return Standardizer.fit([d.observations for d in demos], min_std=config.feature_min_std)
        raise ValueError(f"features {config.features!r} are not available in suite {self.name}; choose one of "
                         f"{', '.join(self.features)}")


class SuccessInfo(gym.Wrapper[Any, Any, Any, Any]):
    """Sets ``info["is_success"]`` from another info key (``success_key``) wherever the env gives it.

    Example:
        >>> class Solved(gym.Wrapper):
        ...     def step(self, action):
        ...         *out, info = self.env.step(action)
        ...         return *out, {**info, "solved": 1}
        >>> env = SuccessInfo(Solved(gym.make("Pendulum-v1")), "solved")
        >>> _ = env.reset(seed=0)
        >>> env.step(env.action_space.sample())[4]["is_success"]
        True
    """

    def __init__(self, env: gym.Env[Any, Any], success_key: str) -> None:
        super().__init__(env)
        self.success_key = success_key

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        observation, reward, terminated, truncated, info = self.env.step(action)
        if self.success_key in info:  # an env that never says keeps success unknown
            info = {**info, "is_success": bool(info[self.success_key])}
        return observation, reward, terminated, truncated, info


class SeedFirstReset(gym.Wrapper[Any, Any, Any, Any]):
    """Seeds the first reset that comes without a seed, so fresh copies of an env start alike.

    Example:
        >>> a, b = (SeedFirstReset(gym.make("Pendulum-v1"), 7) for _ in range(2))
        >>> bool((a.reset()[0] == b.reset()[0]).all())
        True
    """

    def __init__(self, env: gym.Env[Any, Any], seed: int) -> None:
        super().__init__(env)
        self.first_seed: int | None = seed

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        seed, self.first_seed = (self.first_seed if seed is None else seed), None
        return self.env.reset(seed=seed, options=options)


class ActionRepeat(gym.Wrapper[Any, Any, Any, Any]):
    """Repeat each agent action ``repeat`` times (the public code's action repeat 2).

    Rewards are summed; the episode ends early if the simulator terminates or truncates;
    the observation and info are the last simulator step's (so success is read there).

    Example:
        >>> env = ActionRepeat(gym.make("Pendulum-v1", max_episode_steps=10), 2)
        >>> _ = env.reset(seed=0)
        >>> sum(1 for _ in iter(lambda: env.step(env.action_space.sample())[3], True))  # 10 steps / 2
        4
    """

    def __init__(self, env: gym.Env[Any, Any], repeat: int) -> None:
        if repeat < 1:
            raise ValueError(f"`action_repeat` must be >= 1, got {repeat}")
        super().__init__(env)
        self.repeat = repeat

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        total = 0.0
        for _ in range(self.repeat):
            observation, reward, terminated, truncated, info = self.env.step(action)
            total += float(reward)
            if terminated or truncated:
                break
        return observation, total, terminated, truncated, info
