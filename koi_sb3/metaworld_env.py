"""Meta-World tasks: env construction with fast headless rendering, and scripted-expert demos.

Example:
    >>> env = make_metaworld_env("drawer-open-v3", seed=0, max_steps=5)
    >>> observation, info = env.reset()
    >>> observation.shape
    (39,)
"""

from __future__ import annotations

import os

# MuJoCo picks its GL backend when first imported: headless machines need EGL.
os.environ.setdefault("MUJOCO_GL", "egl")

from typing import Any

import gymnasium as gym
import numpy as np

from koi_sb3.demos import Demonstration

__all__ = [
    "PAPER_TASKS",
    "MetaWorldAdapter",
    "available_tasks",
    "check_task",
    "import_metaworld",
    "make_metaworld_env",
    "record_expert_demo",
]

PAPER_TASKS: tuple[str, ...] = (
    "bin-picking-v3",
    "button-press-topdown-v3",
    "door-open-v3",
    "door-unlock-v3",
    "drawer-close-v3",
    "drawer-open-v3",
)

GL_HELP = ("rendering needs an OpenGL library: on Debian run `apt-get install libegl1 libgl1 libegl-mesa0` "
           "and set MUJOCO_GL=egl")


def import_metaworld() -> Any:
    """Import metaworld, turning a missing OpenGL library into a clear error.

    MuJoCo loads its GL backend (MUJOCO_GL) when metaworld is imported, so a machine
    without the library fails here, before any frame is rendered.
    """
    try:
        import metaworld
        import metaworld.env_dict
        import metaworld.policies
        import metaworld.wrappers
    except (ImportError, AttributeError, OSError, RuntimeError) as error:
        backend = os.environ.get("MUJOCO_GL", "")
        raise RuntimeError(f"cannot load MuJoCo's OpenGL backend (MUJOCO_GL={backend!r}): {GL_HELP} "
                           f"[{type(error).__name__}: {error}]") from error
    return metaworld


def available_tasks() -> list[str]:
    """Meta-World task names that have a scripted expert policy."""
    metaworld = import_metaworld()
    return sorted(set(metaworld.env_dict.ALL_V3_ENVIRONMENTS) & set(metaworld.policies.ENV_POLICY_MAP))


def check_task(task: str) -> str:
    """Return ``task`` if Meta-World knows it, else raise a ValueError listing the valid names."""
    tasks = available_tasks()
    if task not in tasks:
        raise ValueError(f"unknown Meta-World task {task!r}; valid tasks: {', '.join(tasks)}")
    return task


class MetaWorldAdapter(gym.Wrapper[Any, Any, Any, Any]):
    """Adds ``info["is_success"]`` (SB3's success metric) and renders frames upright.

    Meta-World's ``corner*`` cameras render upside down; ``render()`` flips them.
    """

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        observation, reward, terminated, truncated, info = self.env.step(action)
        return observation, reward, terminated, truncated, {**info, "is_success": bool(info.get("success", 0))}

    def render(self) -> Any:
        try:
            frame = self.env.render()
        except Exception as error:  # MuJoCo raises several types when GL is missing.
            if "GL" in str(error) or "EGL" in str(error) or "display" in str(error).lower():
                raise RuntimeError(f"{GL_HELP} ({error})") from error
            raise
        return None if frame is None else np.ascontiguousarray(frame[::-1])


def make_metaworld_env(
    task: str,
    seed: int = 0,
    *,
    max_steps: int = 150,
    render: bool = False,
    image_size: int = 84,
    camera: str = "corner2",
    task_variation: int | None = 0,
) -> gym.Env[Any, Any]:
    """A Meta-World MT1 env with 39-value state observations.

    Args:
        task: a Meta-World v3 task name, e.g. ``"drawer-open-v3"``.
        seed: the task seed: it fixes the 50 variations (object and goal positions).
        max_steps: agent steps per episode (150 in the public KOI code); truncates.
        render: create a renderer (``render()`` returns ``(image_size, image_size, 3)`` uint8).
        image_size: frame side in pixels (84 in the paper).
        camera: Meta-World camera name.
        task_variation: keep this variation (0..49) at every reset, as a one-demo
            imitation setup needs; None samples a random variation at each reset.
    """
    RandomTaskSelectWrapper = import_metaworld().wrappers.RandomTaskSelectWrapper  # also registers the env ids
    check_task(task)
    if max_steps < 1:
        raise ValueError(f"`max_steps` must be >= 1, got {max_steps}")
    kwargs: dict[str, Any] = {"env_name": task, "seed": seed, "max_episode_steps": max_steps}
    if render:
        kwargs.update(render_mode="rgb_array", camera_name=camera, width=image_size, height=image_size)
    env = gym.make("Meta-World/MT1", **kwargs)
    unwrapped: Any = env.unwrapped
    unwrapped.max_path_length = max(max_steps, 1)
    if render:
        # Shadows and multisampling are most of the CPU render cost (about 110 ms -> 15 ms a frame).
        unwrapped.model.vis.quality.shadowsize = 0
        unwrapped.model.vis.quality.offsamples = 0
    if task_variation is not None:
        selector: Any = env
        while not isinstance(selector, RandomTaskSelectWrapper):
            selector = selector.env
        if not 0 <= task_variation < len(selector.tasks):
            raise ValueError(f"`task_variation` must be in [0, {len(selector.tasks) - 1}], got {task_variation}")
        selector.toggle_sample_tasks_on_reset(False)
        unwrapped.set_task(selector.tasks[task_variation])
    return MetaWorldAdapter(env)


def record_expert_demo(
    task: str,
    seed: int = 0,
    *,
    task_variation: int = 0,
    max_steps: int = 150,
    success_margin: int = 10,
    render: bool = True,
    image_size: int = 84,
    camera: str = "corner2",
) -> Demonstration | None:
    """Roll out Meta-World's scripted expert once; None if it does not succeed.

    Actions are clipped to the action space. The episode is cut ``success_margin``
    steps after the first success (some experts drift away after success).
    Infos keep ``success``, ``grasp_success`` and ``near_object`` per step.
    """
    env = make_metaworld_env(task, seed, max_steps=max_steps, render=render, image_size=image_size,
                             camera=camera, task_variation=task_variation)
    policy_class: Any = import_metaworld().policies.ENV_POLICY_MAP[task]
    policy = policy_class()
    action_space = env.action_space
    assert isinstance(action_space, gym.spaces.Box)
    low, high = action_space.low, action_space.high
    observation, _ = env.reset()
    observations, actions, frames = [observation], [], [env.render()] if render else []
    infos: dict[str, list[float]] = {"success": [], "grasp_success": [], "near_object": []}
    first_success: int | None = None
    for t in range(max_steps):
        action = np.clip(policy.get_action(observation), low, high)
        observation, _, terminated, truncated, info = env.step(action)
        observations.append(observation)
        actions.append(action)
        if render:
            frames.append(env.render())
        for key in infos:
            infos[key].append(float(info.get(key, 0.0)))
        if first_success is None and info.get("success"):
            first_success = t
        if (first_success is not None and t >= first_success + success_margin) or terminated or truncated:
            break
    env.close()
    if first_success is None:
        return None
    return Demonstration(
        observations=np.asarray(observations, dtype=np.float64),
        actions=np.asarray(actions, dtype=np.float64),
        frames=np.asarray(frames, dtype=np.uint8) if render else None,
        infos={key: np.asarray(values) for key, values in infos.items()},
    )
