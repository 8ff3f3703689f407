"""A replay buffer for stacked pixel observations that stores each frame once.

SB3's layout keeps the whole stacked observation twice per step (``obs`` and ``next_obs``):
with a stack of 3 84x84 RGB frames that is 6 frames a step, about 19 GB for 150,000 steps.
:class:`FrameStackReplayBuffer` keeps only each step's newest frame (and, for the last
step of an episode, the frame it ended on) and rebuilds the stacks when sampling, as
:class:`koi_sb3.envs.pixels.PixelObservation` built them: oldest frame first, the reset frame
repeated at an episode's start. That is about 3.2 GB for 150,000 steps.

Example:
    >>> import numpy as np
    >>> from gymnasium import spaces
    >>> pixels = spaces.Box(0, 255, (9, 2, 2), dtype=np.uint8)
    >>> buffer = FrameStackReplayBuffer(10, pixels, spaces.Box(-1, 1, (1,)), n_steps=1, info_key=None)
    >>> frame = lambda v: np.full((1, 3, 2, 2), v, dtype=np.uint8)
    >>> stack = lambda *vs: np.concatenate([frame(v) for v in vs], axis=1)
    >>> buffer.add(stack(0, 0, 0), stack(0, 0, 1), np.zeros((1, 1)), np.zeros(1), np.array([False]), [{}])
    >>> buffer.add(stack(0, 0, 1), stack(0, 1, 2), np.zeros((1, 1)), np.zeros(1), np.array([True]), [{}])
    >>> buffer.frames.shape                     # one (3, H, W) frame per slot
    (10, 1, 3, 2, 2)
    >>> buffer.observations_at(np.array([1]), np.array([0]))[0, ::3, 0, 0].tolist()
    [0, 0, 1]
    >>> buffer.next_observations_at(np.array([1]), np.array([0]))[0, ::3, 0, 0].tolist()
    [0, 1, 2]
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer

from koi_sb3.envs.pixels import PIXELS_KEY
from koi_sb3.learner.buffers import EpisodeRewardReplayBuffer
from koi_sb3.ot.episode import REWARD_INFO_KEY

__all__ = ["FrameStackReplayBuffer"]

CHANNELS = 3  # one RGB frame of the stack


class FrameStackReplayBuffer(EpisodeRewardReplayBuffer):
    """:class:`koi_sb3.learner.buffers.EpisodeRewardReplayBuffer` for ``(3 * stack, H, W)`` uint8 observations
    (or a Dict with them under ``"pixels"``; its other entries are stored as they come).

    Sampling, n-step returns and the episode bookkeeping are the parent's; only the storage
    of observations differs. When the buffer wraps, a slot whose stack reached back into an
    overwritten row stops being sampled.
    """

    def __init__(self, buffer_size: int, observation_space: spaces.Space[Any], action_space: spaces.Space[Any],
                 device: th.device | str = "auto", n_envs: int = 1, optimize_memory_usage: bool = False,
                 handle_timeout_termination: bool = True, n_steps: int = 3, gamma: float = 0.99,
                 info_key: str | None = REWARD_INFO_KEY, success_bonus: float = 0.0) -> None:
        if optimize_memory_usage:
            raise ValueError("FrameStackReplayBuffer stores each frame once already: leave optimize_memory_usage off")
        if n_steps < 1:
            raise ValueError(f"`n_steps` must be >= 1, got {n_steps}")
        image_space = observation_space[PIXELS_KEY] if isinstance(observation_space, spaces.Dict) \
            else observation_space
        shape = image_space.shape
        if not (isinstance(image_space, spaces.Box) and image_space.dtype == np.uint8 and shape is not None
                and len(shape) == 3 and shape[0] % CHANNELS == 0):
            raise ValueError(f"FrameStackReplayBuffer needs (3 * stack, H, W) uint8 observations (or a Dict with "
                             f"them under {PIXELS_KEY!r}), got {observation_space}")
        # BaseBuffer, not ReplayBuffer: the parent's arrays of whole observations are what this class avoids.
        BaseBuffer.__init__(self, buffer_size, observation_space, action_space, device, n_envs=n_envs)
        self.buffer_size = max(buffer_size // n_envs, 1)
        self.optimize_memory_usage = False
        self.handle_timeout_termination = handle_timeout_termination
        self.stack = shape[0] // CHANNELS
        size, envs = self.buffer_size, self.n_envs
        self.frames = np.zeros((size, envs, CHANNELS, *shape[1:]), dtype=np.uint8)
        self.episode_steps = np.zeros((size, envs), dtype=np.int32)  # t of each slot's observation
        self.final_frames: dict[tuple[int, int], np.ndarray] = {}  # the frame an episode ended on
        self.extra_spaces = {key: s for key, s in observation_space.spaces.items() if key != PIXELS_KEY} \
            if isinstance(observation_space, spaces.Dict) else {}
        self.extra = {key: np.zeros((size, envs, *(s.shape or ())), dtype=s.dtype)
                      for key, s in self.extra_spaces.items()}
        self.next_extra = {key: np.zeros_like(value) for key, value in self.extra.items()}
        self.actions = np.zeros((size, envs, self.action_dim), dtype=self._maybe_cast_dtype(action_space.dtype))
        self.rewards = np.zeros((size, envs), dtype=np.float32)
        self.dones = np.zeros((size, envs), dtype=np.float32)
        self.timeouts = np.zeros((size, envs), dtype=np.float32)
        self._init_episode_bookkeeping(n_steps, gamma, info_key, success_bonus)

    @property
    def nbytes(self) -> int:
        """Bytes held by the stored arrays (frames, other entries, actions, rewards and flags)."""
        arrays: list[np.ndarray] = [self.frames, self.episode_steps, self.actions, self.rewards, self.dones,
                                    self.timeouts, *self.extra.values(), *self.next_extra.values()]
        return sum(a.nbytes for a in arrays) + sum(f.nbytes for f in self.final_frames.values())

    def _pixels(self, observation: Any) -> np.ndarray:
        return np.asarray(observation[PIXELS_KEY] if isinstance(observation, dict) else observation)

    def _write(self, obs: Any, next_obs: Any, action: np.ndarray, reward: np.ndarray, done: np.ndarray,
               infos: list[dict[str, Any]]) -> None:
        row = self.pos
        pixels, next_pixels = self._pixels(obs), self._pixels(next_obs)
        self.frames[row] = pixels[:, -CHANNELS:]
        for env_index in range(self.n_envs):
            self.final_frames.pop((row, env_index), None)
            # The open episode's rows so far (the parent appends this one after _write).
            self.episode_steps[row, env_index] = len(self._open_rows[env_index])
            if done[env_index]:
                self.final_frames[(row, env_index)] = np.array(next_pixels[env_index, -CHANNELS:])
        for key in self.extra:
            self.extra[key][row] = np.asarray(obs[key]).reshape(self.extra[key][row].shape)
            self.next_extra[key][row] = np.asarray(next_obs[key]).reshape(self.next_extra[key][row].shape)
        self.actions[row] = np.asarray(action).reshape((self.n_envs, self.action_dim))
        self.rewards[row] = np.asarray(reward)
        self.dones[row] = np.asarray(done)
        if self.handle_timeout_termination:
            self.timeouts[row] = np.array([info.get("TimeLimit.truncated", False) for info in infos])
        self.pos += 1
        if self.pos == self.buffer_size:
            self.full, self.pos = True, 0

    def add(self, obs: Any, next_obs: Any, action: np.ndarray, reward: np.ndarray, done: np.ndarray,
            infos: list[dict[str, Any]]) -> None:
        row = self.pos
        super().add(obs, next_obs, action, reward, done, infos)
        # The next stack - 1 rows, the oldest, reached back to the row just overwritten.
        later = (row + np.arange(1, self.stack)) % self.buffer_size
        reaches_back = self.episode_steps[later] >= np.arange(1, self.stack)[:, None]
        self.ready[later] &= ~reaches_back

    def _stack(self, rows: np.ndarray, env_indices: np.ndarray, ages: np.ndarray) -> np.ndarray:
        """``(B, len(ages) * 3, H, W)``: the frames ``ages`` steps before each slot, clamped at its episode's start."""
        steps = self.episode_steps[rows, env_indices]
        source = (rows[:, None] - np.minimum(ages[None, :], steps[:, None])) % self.buffer_size
        frames = self.frames[source, env_indices[:, None]]  # (B, len(ages), 3, H, W)
        return frames.reshape(len(rows), -1, *frames.shape[3:])

    def observations_at(self, rows: np.ndarray, env_indices: np.ndarray) -> Any:
        rows, env_indices = np.asarray(rows), np.asarray(env_indices)
        pixels = self._stack(rows, env_indices, np.arange(self.stack - 1, -1, -1))
        if not self.extra:
            return pixels
        return {PIXELS_KEY: pixels, **{key: value[rows, env_indices] for key, value in self.extra.items()}}

    def next_observations_at(self, rows: np.ndarray, env_indices: np.ndarray) -> Any:
        rows, env_indices = np.asarray(rows), np.asarray(env_indices)
        # The step after a slot is the next row, except where the slot ended its episode (done).
        following = (rows + 1) % self.buffer_size
        newest = self.frames[following, env_indices]
        for index in np.flatnonzero(self.dones[rows, env_indices]):
            newest[index] = self.final_frames[(int(rows[index]), int(env_indices[index]))]
        # Ages 1 .. stack - 1 of the next stack are ages 0 .. stack - 2 of this slot's.
        older = self._stack(rows, env_indices, np.arange(self.stack - 2, -1, -1))
        pixels = np.concatenate([older, newest], axis=1)
        if not self.extra:
            return pixels
        return {PIXELS_KEY: pixels, **{key: value[rows, env_indices] for key, value in self.next_extra.items()}}

    def reset(self) -> None:
        super().reset()
        self.final_frames.clear()
