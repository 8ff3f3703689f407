"""Pixel observations: rendered frames stacked channel-first, the same stacks from a demo's frames, random shifts.

The paper's pixel setting (DrQ-v2's): each agent step renders one 84x84 RGB frame, the
observation is the last 3 frames concatenated on the channel axis, oldest first, as
``(9, 84, 84)`` uint8 (SB3's channel-first image layout); after a reset the first frame
fills the whole stack. With ``include_state`` the observation is a Dict
``{"pixels": (9, 84, 84) uint8, "state": the env's own vector}`` (LIBERO's form: image plus
proprioception), for SB3's ``MultiInputPolicy``.

Example:
    >>> import numpy as np
    >>> frames = np.arange(3 * 2 * 2 * 3, dtype=np.uint8).reshape(3, 2, 2, 3)  # 3 frames of 2x2 RGB
    >>> stacks = stack_frames(frames, stack=3)
    >>> stacks.shape                            # (N + 1, 3 * stack, H, W)
    (3, 9, 2, 2)
    >>> bool((stacks[0, :3] == stacks[0, 6:]).all())   # the first frame fills the first stack
    True
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from torch.nn import functional as F

from koi_sb3.demos import Demonstration

__all__ = ["PIXELS_KEY", "STATE_KEY", "PixelObservation", "pixel_demos", "random_shift", "render_frame",
           "stack_frames"]

PIXELS_KEY = "pixels"
STATE_KEY = "state"


def render_frame(env: gym.Env[Any, Any], size: int) -> np.ndarray:
    """``env.render()`` as ``(size, size, 3)`` uint8, resized with OpenCV's area filter where it differs.

    Demo frames and pixel observations both come from here, so a demo's frames are the
    observations the agent sees.
    """
    frame: Any = env.render()
    if not isinstance(frame, np.ndarray) or frame.ndim != 3 or frame.shape[2] < 3:
        raise ValueError(f"pixel observations and frames need an env that renders (H, W, 3) rgb_array images (make "
                         f"it with render_mode='rgb_array'); it rendered {type(frame).__name__} "
                         f"{getattr(frame, 'shape', '')}")
    frame = frame[..., :3]
    if frame.shape[:2] != (size, size):
        import cv2

        frame = cv2.resize(frame, (size, size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(frame, dtype=np.uint8)


class PixelObservation(gym.Wrapper[Any, Any, Any, Any]):
    """Replaces the env's observation with its last ``stack`` rendered frames, ``(3 * stack, H, W)`` uint8.

    The env must render ``rgb_array`` frames ``(H, W, 3)`` (resized to ``image_size`` where they
    differ: :func:`render_frame`); one frame is rendered per ``step`` (put an action repeat inside
    this wrapper, so only the kept frame is rendered).
    ``include_state=True`` gives ``{"pixels": stack, "state": observation}``.

    Example:
        >>> class Flat(gym.Wrapper):
        ...     def render(self):
        ...         return np.full((4, 4, 3), 7, dtype=np.uint8)
        >>> env = PixelObservation(Flat(gym.make("Pendulum-v1")), image_size=4)
        >>> env.reset(seed=0)[0].shape
        (9, 4, 4)
    """

    def __init__(self, env: gym.Env[Any, Any], *, stack: int = 3, image_size: int = 84,
                 include_state: bool = False) -> None:
        if stack < 1:
            raise ValueError(f"`frame_stack` must be >= 1, got {stack}")
        super().__init__(env)
        self.stack = stack
        self.include_state = include_state
        pixels = spaces.Box(0, 255, (3 * stack, image_size, image_size), dtype=np.uint8)
        if include_state:
            self.observation_space = spaces.Dict({PIXELS_KEY: pixels, STATE_KEY: env.observation_space})
        else:
            self.observation_space = pixels
        self.image_size = image_size
        self._frames: deque[np.ndarray] = deque(maxlen=stack)

    def _frame(self) -> np.ndarray:
        return np.ascontiguousarray(render_frame(self.env, self.image_size).transpose(2, 0, 1))

    def _observation(self, state: Any) -> Any:
        pixels = np.concatenate(list(self._frames), axis=0)
        return {PIXELS_KEY: pixels, STATE_KEY: state} if self.include_state else pixels

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        state, info = self.env.reset(seed=seed, options=options)
        frame = self._frame()
        self._frames.extend([frame] * self.stack)
        return self._observation(state), info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        state, reward, terminated, truncated, info = self.env.step(action)
        self._frames.append(self._frame())
        return self._observation(state), reward, terminated, truncated, info


def stack_frames(frames: np.ndarray, stack: int = 3) -> np.ndarray:
    """``(N + 1, H, W, 3)`` frames -> ``(N + 1, 3 * stack, H, W)`` stacks, as :class:`PixelObservation` makes them."""
    frames = np.asarray(frames, dtype=np.uint8)
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be (N + 1, H, W, 3) uint8, got shape {frames.shape}")
    channel_first = frames.transpose(0, 3, 1, 2)
    ages = np.arange(stack - 1, -1, -1)  # oldest first
    index = np.maximum(np.arange(len(frames))[:, None] - ages[None, :], 0)  # (N + 1, stack)
    stacked = channel_first[index]  # (N + 1, stack, 3, H, W)
    return np.ascontiguousarray(stacked.reshape(len(frames), 3 * stack, *frames.shape[1:3]))


def pixel_demos(demos: Sequence[Demonstration], observation_space: spaces.Space[Any],
                stack: int = 3) -> list[Demonstration]:
    """Demos whose observations are the env's pixel observations, flattened (``gymnasium.spaces.flatten``).

    Made from each demo's ``frames`` (recorded with the training env's camera and size) and,
    for a Dict space, its state observations. The result feeds BC, the BC regulariser and the
    OT reward like any state demo; :class:`koi_sb3.KOIDDPG` unflattens them to the space's shape.
    """
    out = []
    for k, demo in enumerate(demos):
        if demo.frames is None:
            raise ValueError(f"demo {k} has no frames: pixel observations need demos recorded with frames "
                             "(`koi-sb3 collect` records them; `--frames` for a policy's demos)")
        stacks = stack_frames(demo.frames, stack)
        if isinstance(observation_space, spaces.Dict):
            pieces = {PIXELS_KEY: stacks, STATE_KEY: np.asarray(demo.observations)}
            flat = np.stack([np.asarray(spaces.flatten(observation_space, {key: pieces[key][t] for key in pieces}))
                             for t in range(demo.num_states)])
        else:
            flat = stacks.reshape(demo.num_states, -1)
        if flat.shape[1] != spaces.flatdim(observation_space):
            raise ValueError(f"demo {k}'s frames give {flat.shape[1]} values per observation, the env's pixel "
                             f"observations {spaces.flatdim(observation_space)} ({observation_space}): record the "
                             "demo with the training env's image size")
        out.append(Demonstration(flat.astype(np.float32), demo.actions, frames=demo.frames, infos=demo.infos))
    return out


def random_shift(images: th.Tensor, pad: int = 4) -> th.Tensor:
    """DrQ's augmentation: pad each image by replicating its border, crop back at a random offset.

    ``images`` ``(B, C, H, W)``; every image moves by its own integer shift of at most ``pad``
    pixels along each axis.

    Example:
        >>> x = th.arange(16.0).reshape(1, 1, 4, 4)
        >>> random_shift(x, pad=0).equal(x)
        True
    """
    if pad == 0:
        return images
    batch, channels, height, width = images.shape
    padded = F.pad(images.float(), (pad, pad, pad, pad), mode="replicate")
    shifts = th.randint(0, 2 * pad + 1, (batch, 2), device=images.device)
    rows = th.arange(height, device=images.device)[None, :] + shifts[:, :1]  # (B, H)
    columns = th.arange(width, device=images.device)[None, :] + shifts[:, 1:]  # (B, W)
    batch_index = th.arange(batch, device=images.device)[:, None, None, None]
    channel_index = th.arange(channels, device=images.device)[None, :, None, None]
    return padded[batch_index, channel_index, rows[:, None, :, None], columns[:, None, None, :]]
