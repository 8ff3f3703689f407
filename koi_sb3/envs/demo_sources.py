"""Demos from anywhere: a trained SB3 model, a scripted controller, a local Minari dataset, or a
robomimic-layout HDF5 file (LIBERO's and robomimic's human demos).

Every source ends in the project's pickle-free demo file (:mod:`koi_sb3.demos`); these
functions are the one way in from other formats.

Example (a scripted controller on Pendulum; success is unknown there, so every episode is kept):
    >>> import gymnasium as gym, numpy as np
    >>> env = gym.make("Pendulum-v1", max_episode_steps=10)
    >>> demos = record_policy_demos(env, lambda observation: np.array([0.5]), episodes=2, seed=0)
    >>> [d.num_steps for d in demos.demos], demos.successes
    ([10, 10], (None, None))
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from koi_sb3.demos import Demonstration
from koi_sb3.envs.pixels import render_frame

__all__ = ["RecordedDemos", "check_spaces_match", "demos_from_minari", "demos_from_robomimic", "load_policy",
           "record_policy_demos"]

Policy = Callable[[Any], Any]


def load_policy(spec: str | os.PathLike[str], env: gym.Env[Any, Any] | None = None) -> Policy:
    """``observation -> action`` from a saved SB3 model (``PATH.zip``) or a ``module:function``.

    Any SB3 algorithm's zip works: the policy network is rebuilt from the zip's own class,
    spaces and keyword arguments, and acts deterministically. With ``env``, the model's
    spaces must be the env's (a ValueError names both otherwise).
    """
    text = str(spec)
    if text.endswith(".zip") or Path(text).is_file():
        return _load_sb3_policy(Path(text), env)
    module_name, _, attribute = text.partition(":")
    if not module_name or not attribute:
        raise ValueError(f"policy {text!r} is neither a saved SB3 model (PATH.zip) nor a module:function")
    try:
        module = importlib.import_module(module_name)
    except ImportError as error:
        raise ValueError(f"cannot import policy {text!r}: {error}") from None
    function = getattr(module, attribute, None)
    if not callable(function):
        raise ValueError(f"policy {text!r}: module {module_name!r} has no function {attribute!r}")
    return function


def _load_sb3_policy(path: Path, env: gym.Env[Any, Any] | None) -> Policy:
    from stable_baselines3.common.save_util import load_from_zip_file

    if not path.is_file():
        raise FileNotFoundError(f"policy file {path} does not exist")
    try:
        data, params, _ = load_from_zip_file(path, device="cpu")
    except Exception as error:  # SB3 raises several types for a file that is not its zip
        raise ValueError(f"{path} is not a saved Stable-Baselines3 model: {type(error).__name__}: {error}") from None
    if data is None or "policy_class" not in data or "policy" not in params:
        raise ValueError(f"{path} is not a saved Stable-Baselines3 model (it has no policy)")
    if env is not None:
        check_spaces_match(f"policy {path}", data["observation_space"], data["action_space"], env,
                           what="acts in")
    policy = data["policy_class"](data["observation_space"], data["action_space"], lambda _: 0.0,
                                  **data.get("policy_kwargs", {}))
    policy.load_state_dict(params["policy"])
    policy.set_training_mode(False)

    def act(observation: Any) -> Any:
        return policy.predict(observation, deterministic=True)[0]

    return act


def check_spaces_match(source: str, observation_space: spaces.Space[Any], action_space: spaces.Space[Any],
                       env: gym.Env[Any, Any], *, what: str = "has") -> None:
    """A ValueError naming ``source`` unless its spaces are the env's (shapes, and bounds of Boxes)."""
    for name, theirs, ours in (("observation", observation_space, env.observation_space),
                               ("action", action_space, env.action_space)):
        if not _same_space(theirs, ours):
            raise ValueError(f"{source} {what} {name} space {theirs}, but the env's is {ours}")


def _same_space(a: spaces.Space[Any], b: spaces.Space[Any]) -> bool:
    if isinstance(a, spaces.Box) and isinstance(b, spaces.Box):
        return a.shape == b.shape and np.allclose(a.low, b.low) and np.allclose(a.high, b.high)
    return bool(a == b)


@dataclass(frozen=True)
class RecordedDemos:
    """What a recording kept, and the success of every attempt (None where the env does not say)."""

    demos: list[Demonstration]
    successes: tuple[bool | None, ...]


def record_policy_demos(env: gym.Env[Any, Any], policy: Policy, episodes: int, *, only_successful: bool = True,
                        max_attempts: int | None = None, seed: int | None = None, frames: bool = False,
                        image_size: int = 84) -> RecordedDemos:
    """Roll out ``policy`` until ``episodes`` demos are kept (at most ``max_attempts``, default 5x).

    An episode's success is ``info["is_success"]`` at its last step; where the env never
    sets it, success is unknown and every episode is kept. With ``only_successful`` (the
    default) a known failure is dropped. Numeric info values present at every step are
    kept in ``Demonstration.infos`` (the ``semantic=info`` source reads them); ``frames``
    stores ``env.render()`` resized to ``image_size`` (the env must render rgb_array).
    """
    if episodes < 1:
        raise ValueError(f"`episodes` must be >= 1, got {episodes}")
    attempts = max_attempts or 5 * episodes
    kept: list[Demonstration] = []
    successes: list[bool | None] = []
    for attempt in range(attempts):
        demo, success = _record_episode(env, policy, seed=None if seed is None else seed + attempt,
                                        frames=frames, image_size=image_size)
        successes.append(success)
        if success is not False or not only_successful:
            kept.append(demo)
        if len(kept) == episodes:
            return RecordedDemos(kept, tuple(successes))
    raise RuntimeError(f"the policy succeeded in {len(kept)} of {attempts} episodes; {episodes} successful demos "
                       "were asked for (record failures too with only_successful=False)")


def _record_episode(env: gym.Env[Any, Any], policy: Policy, *, seed: int | None, frames: bool,
                    image_size: int) -> tuple[Demonstration, bool | None]:
    observation, _ = env.reset(seed=seed)
    observations, actions, infos, images = [observation], [], [], [render_frame(env, image_size)] if frames else []
    done = False
    while not done:
        action = np.asarray(policy(observation), dtype=np.float64).reshape(env.action_space.shape or (-1,))
        observation, _, terminated, truncated, info = env.step(action)
        observations.append(observation)
        actions.append(action)
        infos.append(info)
        if frames:
            images.append(render_frame(env, image_size))
        done = terminated or truncated
    flat = [np.asarray(spaces.flatten(env.observation_space, o), dtype=np.float64) for o in observations]
    demo = Demonstration(np.stack(flat), np.stack(actions).reshape(len(actions), -1),
                         frames=np.stack(images) if frames else None, infos=_numeric_infos(infos))
    success = infos[-1].get("is_success")
    return demo, None if success is None else bool(success)


def _numeric_infos(infos: Sequence[dict[str, Any]]) -> dict[str, np.ndarray]:
    """The info keys with a number or bool at every step, as ``(T,)`` float arrays."""
    keys = set(infos[0]) if infos else set()
    for info in infos[1:]:
        keys &= set(info)
    kept = {}
    for key in sorted(keys):
        values = [info[key] for info in infos]
        if all(isinstance(v, bool | int | float | np.bool_ | np.number) for v in values):
            kept[key] = np.asarray(values, dtype=np.float64)
    return kept


def demos_from_minari(dataset_id: str, episodes: int | None = None, *, env: gym.Env[Any, Any] | None = None,
                      only_successful: bool = True) -> RecordedDemos:
    """The first ``episodes`` (all when None) episodes of a local Minari dataset as demos.

    Nothing is downloaded: the dataset must be in Minari's local folder
    (``MINARI_DATASETS_PATH`` or ``~/.minari/datasets``). With ``env``, the dataset's
    spaces must be the env's. Success is ``infos["is_success"]`` at an episode's last
    step where the dataset recorded it; known failures are skipped with ``only_successful``.
    """
    try:
        import minari
    except ImportError as error:
        raise ValueError("Minari import needs the minari package: pip install 'koi-sb3[minari]'") from error
    try:
        dataset = minari.load_dataset(dataset_id, download=False)
    except (FileNotFoundError, ValueError) as error:
        local = ", ".join(sorted(minari.list_local_datasets())) or "none"
        raise ValueError(f"no local Minari dataset {dataset_id!r} ({error}); local datasets: {local}; nothing is "
                         "downloaded at run time") from None
    if env is not None:
        check_spaces_match(f"Minari dataset {dataset_id!r}", dataset.observation_space, dataset.action_space, env)
    if episodes is not None and not 1 <= episodes <= dataset.total_episodes:
        raise ValueError(f"`episodes` must be between 1 and {dataset.total_episodes} (the episodes in "
                         f"{dataset_id!r}), got {episodes}")
    kept: list[Demonstration] = []
    successes: list[bool | None] = []
    for episode in dataset.iterate_episodes():
        observations = _flatten_all(dataset.observation_space, episode.observations)
        infos = _per_step_infos(episode.infos, len(episode.actions))
        success = bool(infos["is_success"][-1]) if "is_success" in infos else None
        successes.append(success)
        if success is False and only_successful:
            continue
        kept.append(Demonstration(observations, np.asarray(episode.actions, dtype=np.float64).reshape(
            len(episode.actions), -1), infos=infos))
        if episodes is not None and len(kept) == episodes:
            break
    if not kept:
        raise ValueError(f"Minari dataset {dataset_id!r} has no successful episode (keep failures with "
                         "only_successful=False)")
    return RecordedDemos(kept, tuple(successes))


def _flatten_all(space: spaces.Space[Any], observations: Any) -> np.ndarray:
    """``(T + 1, d)`` float observations from a Box array or a Dict of arrays."""
    if isinstance(space, spaces.Box):
        array = np.asarray(observations, dtype=np.float64)
        return array.reshape(len(array), -1)
    if isinstance(space, spaces.Dict):
        count = len(next(iter(observations.values())))
        return np.stack([np.asarray(spaces.flatten(space, {key: observations[key][t] for key in space.spaces}),
                                    dtype=np.float64) for t in range(count)])
    raise ValueError(f"Minari import supports Box and Dict observation spaces, got {space}")


def _per_step_infos(infos: Any, steps: int) -> dict[str, np.ndarray]:
    """Minari's infos hold the reset's too (``T + 1`` rows): the ``T`` that came with each step's state."""
    kept = {}
    for key, values in dict(infos or {}).items():
        array = np.asarray(values)
        if array.ndim == 1 and array.dtype.kind in "biuf" and len(array) in (steps, steps + 1):
            kept[key] = array[-steps:].astype(np.float64)
    return kept


def demos_from_robomimic(path: str | os.PathLike[str], obs_keys: Sequence[str], *, image_key: str | None = None,
                         flip_images: bool = False, episodes: int | None = None) -> list[Demonstration]:
    """Demos from an HDF5 file in robomimic's layout (LIBERO's datasets use it).

    The layout: ``data/demo_K/actions`` ``(N, a)`` and ``data/demo_K/obs/<key>`` ``(N, ...)``, one
    observation per action (the one it was taken in), optionally ``data/demo_K/next_obs/<key>``.
    A demo's observations are ``obs_keys`` concatenated (each flattened) in the given order,
    with the last ``next_obs`` appended when the file has it (otherwise the last action is
    dropped: a Demonstration needs the state each action led to). ``image_key`` names the
    camera to keep as ``frames`` (``(N + 1, H, W, 3)`` uint8; ``flip_images`` turns LIBERO's
    upside-down renders upright). Demos come in the order of K; ``episodes`` keeps the first ones.

    Example (usage, not run as a doctest: LIBERO's HDF5 files are not shipped)::

        demos = demos_from_robomimic("libero_goal/put_the_bowl_on_the_plate_demo.hdf5",
                                     ["joint_states", "gripper_states"], image_key="agentview_rgb",
                                     flip_images=True)
    """
    try:
        import h5py
    except ImportError as error:
        raise ValueError("reading HDF5 demos needs h5py: pip install 'koi-sb3[minari]' (or h5py)") from error
    if not obs_keys:
        raise ValueError("`obs_keys` must name at least one observation key of the file (e.g. joint_states)")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"HDF5 demo file {path} does not exist")
    try:
        handle = h5py.File(path, "r")
    except OSError as error:
        raise ValueError(f"{path} is not a readable HDF5 file: {error}") from None
    with handle:
        data = handle.get("data")
        names = sorted((n for n in data.keys() if n.startswith("demo_")), key=_demo_number) \
            if isinstance(data, h5py.Group) else []
        if not names:
            raise ValueError(f"{path} has no robomimic demos: expected groups data/demo_0, data/demo_1, ...")
        if episodes is not None:
            if not 1 <= episodes <= len(names):
                raise ValueError(f"`episodes` must be between 1 and {len(names)} (the demos in {path}), got {episodes}")
            names = names[:episodes]
        return [_robomimic_demo(path, data[name], name, obs_keys, image_key, flip_images) for name in names]


def _demo_number(name: str) -> int:
    suffix = name.removeprefix("demo_")
    return int(suffix) if suffix.isdigit() else 1 << 30


def _robomimic_demo(path: Path, group: Any, name: str, obs_keys: Sequence[str], image_key: str | None,
                    flip_images: bool) -> Demonstration:
    where = f"{path}: {name}"
    if "actions" not in group or "obs" not in group:
        raise ValueError(f"{where} needs 'actions' and 'obs' (robomimic's layout); it has {sorted(group.keys())}")
    actions = np.asarray(group["actions"], dtype=np.float64)
    if actions.ndim != 2 or len(actions) < 2:
        raise ValueError(f"{where}/actions must be (N, a) with N >= 2, got shape {actions.shape}")
    steps = len(actions)

    def read(key: str | None, *, image: bool = False) -> np.ndarray:
        if key is None or key not in group["obs"]:
            raise ValueError(f"{where}/obs has no {key!r}; its keys are {', '.join(sorted(group['obs'].keys()))}")
        values = np.asarray(group["obs"][key])
        if len(values) != steps:
            raise ValueError(f"{where}/obs/{key} has {len(values)} rows for {steps} actions")
        if "next_obs" in group and key in group["next_obs"]:
            values = np.concatenate([values, np.asarray(group["next_obs"][key])[-1:]])
        if image:
            if values.ndim != 4 or values.shape[-1] != 3:
                raise ValueError(f"{where}/obs/{key} is not (N, H, W, 3) images: shape {values.shape}")
            return np.ascontiguousarray(values[:, ::-1] if flip_images else values, dtype=np.uint8)
        if values.dtype.kind not in "biuf":
            raise ValueError(f"{where}/obs/{key} is not numeric (dtype {values.dtype})")
        return values.reshape(len(values), -1).astype(np.float64)

    pieces = {key: read(key) for key in obs_keys}
    frames = None if image_key is None else read(image_key, image=True)
    lengths = {len(v) for v in [*pieces.values(), *([] if frames is None else [frames])]}
    if len(lengths) > 1:
        raise ValueError(f"{where}/next_obs holds some of the keys {[*obs_keys, image_key]} but not all")
    observations = np.concatenate(list(pieces.values()), axis=1)
    if len(observations) == steps:  # no next_obs: the last action's result is unknown
        actions = actions[:-1]
    return Demonstration(observations, actions, frames=frames)

