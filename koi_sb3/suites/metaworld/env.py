"""Meta-World tasks: env construction with fast headless rendering, and scripted-expert demos.

Example:
    >>> env = make_metaworld_env("drawer-open-v3", seed=0, max_steps=5)
    >>> observation, info = env.reset()
    >>> observation.shape
    (39,)
"""

from __future__ import annotations

import difflib
import os
import warnings

# MuJoCo picks its GL backend when first imported: headless machines need EGL.
os.environ.setdefault("MUJOCO_GL", "egl")

from typing import Any

import gymnasium as gym
import numpy as np

from koi_sb3.demos import Demonstration
from koi_sb3.suites.base import ActionRepeat  # re-exported: it was defined here first

__all__ = [
    "PAPER_TASKS",
    "ActionRepeat",
    "MetaWorldAdapter",
    "RandomVariation",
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
    """Return ``task`` if Meta-World knows it, else raise a ValueError with the closest names and the valid ones.

    Example:
        >>> check_task("door-opne-v3")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: unknown Meta-World task 'door-opne-v3' (did you mean door-open-v3 or ...?); valid tasks: ...
    """
    tasks = available_tasks()
    if task not in tasks:
        close = difflib.get_close_matches(task, tasks, n=3)
        if not close and not task.endswith("-v3"):
            close = difflib.get_close_matches(f"{task}-v3", tasks, n=3)
        hint = f" (did you mean {' or '.join(close)}?)" if close else ""
        raise ValueError(f"unknown Meta-World task {task!r}{hint}; valid tasks: {', '.join(tasks)}")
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


class RandomVariation(gym.Wrapper[Any, Any, Any, Any]):
    """A new Meta-World task variation (object and goal positions) at every reset.

    As the public code's ``random.choice(ml1.train_tasks)`` then ``set_task``; the choice
    comes from this wrapper's own generator (``seed``), so a training env and an
    evaluation env with different seeds see different sequences of variations.
    ``cycle=True`` visits every variation once, in an order shuffled by ``seed``, before
    any repeats (an evaluation of 50 episodes then covers all 50 variations).
    The variation in use is ``info["task_variation"]`` after each reset.
    """

    def __init__(self, env: gym.Env[Any, Any], tasks: list[Any], seed: int, cycle: bool = False) -> None:
        super().__init__(env)
        self.tasks = tasks
        self.rng = np.random.default_rng(seed)
        self.cycle = cycle
        self._order: list[int] = []
        self.variation = 0

    def _next_variation(self) -> int:
        if not self.cycle:
            return int(self.rng.integers(len(self.tasks)))
        if not self._order:
            self._order = [int(v) for v in self.rng.permutation(len(self.tasks))]
        return self._order.pop(0)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        self.variation = self._next_variation()
        unwrapped: Any = self.env.unwrapped
        unwrapped.set_task(self.tasks[self.variation])
        observation, info = self.env.reset(seed=seed, options=options)
        return observation, {**info, "task_variation": self.variation}


def make_metaworld_env(
    task: str, seed: int = 0, *, max_steps: int = 150, render: bool = False, image_size: int = 84,
    camera: str = "corner2", task_variation: int | None = 0, action_repeat: int = 1, variation_seed: int | None = None,
    cycle_variations: bool = False,
) -> gym.Env[Any, Any]:
    """A Meta-World MT1 env with 39-value state observations.

    Args:
        task: a Meta-World v3 task name, e.g. ``"drawer-open-v3"``.
        seed: the task seed: it fixes the 50 variations (object and goal positions).
        max_steps: agent steps per episode (150 in the public KOI code); truncates.
            With ``action_repeat`` k the simulator runs ``k * max_steps`` steps.
        render: create a renderer (``render()`` returns ``(image_size, image_size, 3)`` uint8).
        image_size: frame side in pixels (84 in the paper).
        camera: Meta-World camera name.
        task_variation: keep this variation (0..49) at every reset (the fixed-variation
            protocol); None samples a random variation at each reset (the paper's protocol).
        action_repeat: simulator steps per agent action (the public code: 2).
        variation_seed: seed of the variation sampler when ``task_variation`` is None
            (``seed`` when None); give training and evaluation envs different ones.
        cycle_variations: with ``task_variation=None``, visit all variations once (shuffled)
            before repeating (for evaluation: see :class:`RandomVariation`).
    """
    RandomTaskSelectWrapper = import_metaworld().wrappers.RandomTaskSelectWrapper  # also registers the env ids
    check_task(task)
    if max_steps < 1:
        raise ValueError(f"`max_steps` must be >= 1, got {max_steps}")
    if action_repeat < 1:
        raise ValueError(f"`action_repeat` must be >= 1, got {action_repeat}")
    sim_steps = max_steps * action_repeat
    kwargs: dict[str, Any] = {"env_name": task, "seed": seed, "max_episode_steps": sim_steps}
    if render:
        kwargs.update(render_mode="rgb_array", camera_name=camera, width=image_size, height=image_size)
    # gymnasium's passive checker warns on every Meta-World env that its observation boxes are loose and, in the
    # padded slots, degenerate: both by Meta-World's design, so the checker says nothing about a user's env here.
    env = gym.make("Meta-World/MT1", disable_env_checker=True, **kwargs)
    unwrapped: Any = env.unwrapped
    unwrapped.max_path_length = sim_steps
    if render:
        # Shadows and multisampling are most of the CPU render cost (about 110 ms -> 15 ms a frame).
        unwrapped.model.vis.quality.shadowsize = 0
        unwrapped.model.vis.quality.offsamples = 0
    selector = _task_selector(env, RandomTaskSelectWrapper)
    if task_variation is None:
        env = RandomVariation(env, selector.tasks, seed if variation_seed is None else variation_seed,
                              cycle=cycle_variations)
    else:
        if not 0 <= task_variation < len(selector.tasks):
            raise ValueError(f"`task_variation` must be in [0, {len(selector.tasks) - 1}], got {task_variation}")
        unwrapped.set_task(selector.tasks[task_variation])
    if action_repeat > 1:
        env = ActionRepeat(env, action_repeat)
    return MetaWorldAdapter(env)


def _task_selector(env: gym.Env[Any, Any], wrapper: Any) -> Any:
    """MT1's task-selecting wrapper inside ``env``, with its own sampling at reset turned off (ours does it)."""
    selector: Any = env
    while not isinstance(selector, wrapper):
        selector = selector.env
    selector.toggle_sample_tasks_on_reset(False)
    return selector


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
    action_repeat: int = 1,
    full_length: bool = False,
    hold_after: int = 5,
) -> Demonstration | None:
    """Roll out Meta-World's scripted expert once; None if it does not succeed.

    Actions are clipped to the action space; with ``action_repeat`` k each agent action
    runs k simulator steps (record demos with the training env's repeat). The episode is cut ``success_margin``
    steps after the first success (some experts drift away after success). With ``full_length`` it runs all
    ``max_steps`` (give the training episode's length) and is kept whole when the expert is still successful at
    its last step, as the public code's demos are. An expert that has lost its success by then (door-open's
    pulls the door past its goal) is run again and held still from ``hold_after`` steps after its first success
    (zero motion, its gripper command kept), so the demo shows the success held to the last step; where even
    that ends unsuccessful the demo is cut at the first success plus ``success_margin``.
    Infos keep ``success``, ``grasp_success`` and ``near_object`` per step.
    """
    env = make_metaworld_env(task, seed, max_steps=max_steps, render=render, image_size=image_size,
                             camera=camera, task_variation=task_variation, action_repeat=action_repeat)
    policy = import_metaworld().policies.ENV_POLICY_MAP[task]()
    stop_after = None if full_length else success_margin
    episode = run_expert_episode(env, policy, max_steps, render, stop_after=stop_after)
    if full_length and episode is not None and not episode.infos["success"][-1]:
        held = run_expert_episode(env, policy, max_steps, render, hold_after=hold_after)
        if held is not None and held.infos["success"][-1]:
            episode = held
        else:  # keep what the cut would have kept
            episode = _first_steps(episode, int(np.argmax(episode.infos["success"])) + success_margin + 1)
    env.close()
    return episode


def run_expert_episode(env: gym.Env[Any, Any], policy: Any, max_steps: int, render: bool, *,
                       stop_after: int | None = None, hold_after: int | None = None) -> Demonstration | None:
    """One episode of the scripted ``policy`` from ``env.reset()``: stopped ``stop_after`` steps after its first
    success, or held still from ``hold_after`` steps after it (zero motion, the gripper command kept); None
    without a success.

    Example:
        >>> env = make_metaworld_env("door-open-v3", max_steps=150, action_repeat=2, task_variation=0)
        >>> policy = import_metaworld().policies.ENV_POLICY_MAP["door-open-v3"]()
        >>> held = run_expert_episode(env, policy, 150, render=False, hold_after=5)
        >>> held.num_steps, bool(held.infos["success"][-1])
        (150, True)
    """
    with warnings.catch_warnings():
        # Meta-World's experts warn about their own gains; their actions are clipped to the action space below.
        warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high", category=UserWarning)
        return _expert_episode(env, policy, max_steps, render, stop_after, hold_after)


def _expert_episode(env: gym.Env[Any, Any], policy: Any, max_steps: int, render: bool, stop_after: int | None,
                    hold_after: int | None) -> Demonstration | None:
    action_space = env.action_space
    assert isinstance(action_space, gym.spaces.Box)
    low, high = action_space.low, action_space.high
    observation, _ = env.reset()
    observations, frames = [observation], [env.render()] if render else []
    actions: list[np.ndarray] = []
    infos: dict[str, list[float]] = {"success": [], "grasp_success": [], "near_object": []}
    first_success: int | None = None
    for t in range(max_steps):
        action = np.clip(policy.get_action(observation.copy()), low, high)  # some experts edit it in place
        if hold_after is not None and first_success is not None and t > first_success + hold_after:
            action = np.r_[np.zeros(len(action) - 1), actions[-1][-1]]  # still, the gripper as it was
        observation, _, terminated, truncated, info = env.step(action)
        observations.append(observation)
        actions.append(action)
        if render:
            frames.append(env.render())
        for key in infos:
            infos[key].append(float(info.get(key, 0.0)))
        if first_success is None and info.get("success"):
            first_success = t
        if (stop_after is not None and first_success is not None and t >= first_success + stop_after) \
                or terminated or truncated:
            break
    if first_success is None:
        return None
    return Demonstration(
        observations=np.asarray(observations, dtype=np.float64),
        actions=np.asarray(actions, dtype=np.float64),
        frames=np.asarray(frames, dtype=np.uint8) if render else None,
        infos={key: np.asarray(values) for key, values in infos.items()},
    )


def _first_steps(demo: Demonstration, steps: int) -> Demonstration:
    """The first ``steps`` actions of ``demo`` (and the observations and frames around them)."""
    steps = min(steps, demo.num_steps)
    return Demonstration(
        observations=demo.observations[:steps + 1], actions=demo.actions[:steps],
        frames=None if demo.frames is None else demo.frames[:steps + 1],
        infos={key: values[:steps] for key, values in demo.infos.items()},
    )
