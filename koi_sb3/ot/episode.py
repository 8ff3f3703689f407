"""What the reward wrapper hands the learner when an episode ends: one key, one typed payload.

:class:`koi_sb3.KOIRewardWrapper` writes an :class:`EpisodeRewards` into the final step's
``info[REWARD_INFO_KEY]``; :class:`koi_sb3.learner.buffers.EpisodeRewardReplayBuffer` reads it
into its pending rows and :class:`koi_sb3.KOIDDPG` logs it. Only ``rewards`` is required,
so a user's own wrapper can hand over rewards computed any way.

Example:
    >>> import numpy as np
    >>> payload: EpisodeRewards = {"rewards": np.array([-1.0, -0.5])}
    >>> info = {REWARD_INFO_KEY: payload}
    >>> float(info["koi"]["rewards"].sum())
    -1.5
"""

from __future__ import annotations

from typing import NotRequired, TypedDict

import numpy as np

__all__ = ["REWARD_INFO_KEY", "EpisodeRewards"]

REWARD_INFO_KEY = "koi"


class EpisodeRewards(TypedDict):
    """One finished episode's rewards: ``rewards`` ``(T,)``, one per step, already scaled.

    With ``raw_rewards`` (unscaled, ``(T,)``) and ``scale``, the buffer keeps the first
    episode's scale for the whole run and writes ``raw_rewards * that scale``.
    """

    rewards: np.ndarray
    raw_rewards: NotRequired[np.ndarray]
    scale: NotRequired[float]
    demo_index: NotRequired[int]
    """The demonstration the episode was matched to."""
    total_cost: NotRequired[float]
    """The optimal-transport cost of the match."""
