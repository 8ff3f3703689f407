"""The Meta-World suite: MT1 tasks, their scripted experts, subgoal flags and relative features.

The env construction itself is :mod:`koi_sb3.suites.metaworld.env`; this module maps a run's
config onto it (protocol, variations, evaluation draws).

Example:
    >>> from koi_sb3.runs.config import TrainConfig
    >>> suite = MetaWorldSuite()
    >>> demo = collect_expert_demos("drawer-open-v3", 1, "/tmp/drawer-open-demo.npz", render=False)
    >>> suite.subgoal_flags(TrainConfig(task="drawer-open-v3"), demo)
    ('near_object', 'success')
    >>> suite.make_env(TrainConfig(task="drawer-open-v3")).observation_space.shape
    (39,)
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

from koi_sb3.demos import Demonstration, save_demos
from koi_sb3.envs.pixels import PixelObservation
from koi_sb3.ot.features import Featurizer
from koi_sb3.suites.base import EVALUATION_SEED_OFFSET, Suite
from koi_sb3.suites.metaworld.env import check_task, make_metaworld_env, record_expert_demo
from koi_sb3.suites.metaworld.features import SECOND_OBJECT_TASKS, RelativeMetaWorldFeatures, relative_state

if TYPE_CHECKING:
    from koi_sb3.runs.config import TrainConfig

__all__ = ["CAMERA", "INFO_SIGNALS", "MetaWorldSuite", "collect_expert_demos", "progress_flags"]

# The camera of pixel observations and of demo frames. The paper does not name one; corner2 is
# the camera of metaworld's own examples and shows every paper task's object (rendered upright).
CAMERA = "corner2"

# The signals every v3 task's info dict gives, in the order a task reaches them.
INFO_SIGNALS: tuple[str, ...] = ("near_object", "grasp_success", "success")


def progress_flags(demos: Sequence[Demonstration], signals: Sequence[str] = INFO_SIGNALS) -> tuple[str, ...]:
    """The info signals that mark the subgoals the ``demos`` reach: those false at every demo's first step and
    true at a later one before the first success, ordered by when they first turn true; ``success`` is always
    the last.

    A signal already true at the start marks nothing (``grasp_success`` is true from the first step on the tasks
    without a grasp, ``near_object`` where the hand starts near the object), nor one that first turns true with
    or after the success (peg-insert-side's grasp registers only once the peg is in) or with an earlier signal.
    Demos that record none of the signals give ``("success",)``, which
    :func:`koi_sb3.runs.pipeline.resolve_semantic` then turns into ``uvd``.

    Example:
        >>> import numpy as np
        >>> infos = {"near_object": np.array([0, 1, 1, 1]), "grasp_success": np.array([1, 1, 1, 1]),
        ...          "success": np.array([0, 0, 0, 1])}
        >>> demo = Demonstration(np.zeros((5, 39)), np.zeros((4, 4)), infos=infos)
        >>> progress_flags([demo])
        ('near_object', 'success')
        >>> late_grasp = dict(infos, grasp_success=np.array([0, 0, 0, 1]))  # with the success: no subgoal
        >>> progress_flags([Demonstration(np.zeros((5, 39)), np.zeros((4, 4)), infos=late_grasp)])
        ('near_object', 'success')
    """
    first_true: dict[str, list[int]] = {}
    for signal in signals:
        steps = []
        for demo in demos:
            values = np.asarray(demo.infos.get(signal, ())) > 0
            if values.size < 2 or values[0] or not values.any():
                break
            steps.append(int(np.argmax(values)))
        else:
            if demos:
                first_true[signal] = steps
    goal = first_true.pop("success", None)
    ordered: list[str] = []
    for signal in sorted(first_true, key=lambda s: (float(np.median(first_true[s])), signals.index(s))):
        # Kept only where, in every demo, it turns true after the signals kept so far and before the success.
        later = all(first_true[signal][k] > max([first_true[o][k] for o in ordered], default=-1)
                    for k in range(len(demos)))
        if later and (goal is None or all(step < end for step, end in zip(first_true[signal], goal, strict=True))):
            ordered.append(signal)
    return (*ordered, "success")


class MetaWorldSuite(Suite):
    """Meta-World v3 MT1 tasks with 39-value state observations (``koi_sb3.suites.metaworld.env``)."""

    name = "metaworld"
    protocols = ("paper", "fixed-variation")
    observation_modes = ("state", "pixels", "pixels+state")
    features = ("relative", "standardized", "raw")
    has_expert = True
    policy_inputs = ("auto", "observation", "relative")
    demo_lengths = ("auto", "cut", "full")

    def check_task(self, task: str) -> None:
        check_task(task)

    def check(self, config: TrainConfig) -> None:
        super().check(config)
        if config.max_episode_steps is None:
            raise ValueError("suite metaworld needs `max_episode_steps` (the public code's 150)")

    def make_env(self, config: TrainConfig, *, evaluation: bool = False) -> gym.Env[Any, Any]:
        """The run's env. An evaluation env draws its variations apart from training's and cycles
        through all of them in a fixed shuffled order, so each evaluation of a run sees the same ones."""
        assert config.max_episode_steps is not None  # checked by `check`
        pixels = config.obs != "state"
        env = make_metaworld_env(config.task, config.task_seed, max_steps=config.max_episode_steps,
                                 task_variation=config.task_variation, action_repeat=config.action_repeat,
                                 variation_seed=config.seed + (EVALUATION_SEED_OFFSET if evaluation else 0),
                                 cycle_variations=evaluation, render=pixels, image_size=config.image_size,
                                 camera=CAMERA)
        if not pixels:
            return env
        # Outside the action repeat: one frame is rendered per agent step, the one that is kept.
        return PixelObservation(env, stack=config.frame_stack, image_size=config.image_size,
                                include_state=config.obs == "pixels+state")

    def input_map(self, config: TrainConfig) -> Callable[[np.ndarray], np.ndarray] | None:
        relative = config.policy_inputs == "relative" or (config.policy_inputs == "auto" and config.obs == "state")
        if not relative:
            return None
        return functools.partial(relative_state, second_object=True) if config.task in SECOND_OBJECT_TASKS \
            else relative_state

    def record_expert_demos(self, config: TrainConfig, episodes: int,
                            out: str | os.PathLike[str]) -> list[Demonstration]:
        full = config.demo_length in ("full", "auto")
        assert config.max_episode_steps is not None  # checked by `check`
        return collect_expert_demos(config.task, episodes, out, task_seed=config.task_seed,
                                    max_steps=config.max_episode_steps if full else 500,
                                    action_repeat=config.action_repeat, image_size=config.image_size,
                                    full_length=full)

    def subgoal_flags(self, config: TrainConfig, demos: Sequence[Demonstration]) -> tuple[str, ...]:
        """``semantic_flags`` where given, else the signals the demos reach (:func:`progress_flags`)."""
        return tuple(config.semantic_flags) or progress_flags(demos)

    def task_description(self, task: str) -> str:
        return task.removesuffix("-v3").replace("-", " ")

    def featurizer(self, config: TrainConfig, demos: Sequence[Demonstration]) -> Featurizer | None:
        if config.obs != "state":
            return None  # pixel runs compare the learner's features (koi_sb3.learner.learned_reward)
        if config.features == "relative":
            return RelativeMetaWorldFeatures.fit([d.observations for d in demos], min_std=config.feature_min_std,
                                                 second_object=config.task in SECOND_OBJECT_TASKS)
        return super().featurizer(config, demos)


def collect_expert_demos(task: str, episodes: int, out: str | os.PathLike[str], *, task_seed: int = 0,
                         max_steps: int = 500, success_margin: int = 10, render: bool = True,
                         image_size: int = 84, max_failures: int = 5, action_repeat: int = 2,
                         full_length: bool = False) -> list[Demonstration]:
    """Record ``episodes`` successful scripted-expert demos and write them to ``out`` (.npz).

    Demo k is recorded on task variation k (of ``task_seed``'s 50); a variation where
    the expert fails within ``max_steps`` is skipped, and ``max_failures`` failures in a
    row end the search. ``action_repeat`` must be the training env's; ``full_length`` (with
    ``max_steps`` the training episode's length) keeps whole episodes where the expert is still
    successful at the end (:func:`koi_sb3.suites.metaworld.env.record_expert_demo`). The file is written
    once, atomically, at the end.
    """
    check_task(task)
    if not 1 <= episodes <= 50:
        raise ValueError(f"`episodes` must be between 1 and 50 (one per task variation), got {episodes}")
    demos: list[Demonstration] = []
    failures = 0
    for variation in range(50):
        demo = record_expert_demo(task, task_seed, task_variation=variation, max_steps=max_steps,
                                  success_margin=success_margin, render=render, image_size=image_size,
                                  action_repeat=action_repeat, full_length=full_length)
        failures = 0 if demo is not None else failures + 1
        if demo is not None:
            demos.append(demo)
        if len(demos) == episodes or failures == max_failures:
            break
    if len(demos) < episodes:
        raise RuntimeError(f"the scripted expert of {task} succeeded {len(demos)} times before failing "
                           f"{failures} times in a row within {max_steps} steps; {episodes} demos were asked for")
    save_demos(Path(out), demos)
    return demos
