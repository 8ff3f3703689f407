"""A replay buffer for rewards that are known only when an episode ends.

Transitions go into the buffer as they happen (SB3's usual path), but each
``(row, env)`` slot stays *pending* until its episode's OT rewards are written.
:meth:`EpisodeRewardReplayBuffer.sample` draws only from slots that are ready,
so no gradient step ever sees a reward that has not been written.

Why n-step returns stay correct: a ready slot belongs to a finished episode,
whose last row carries ``done``; the n-step look-ahead stops at that row, so it
never reads a pending slot. Rows are overwritten oldest first, so a finished
episode loses its first rows before its last one.

Example:
    >>> import numpy as np
    >>> from gymnasium import spaces
    >>> box = spaces.Box(-1, 1, (2,))
    >>> buffer = EpisodeRewardReplayBuffer(10, box, box, n_envs=1, n_steps=1)
    >>> for t in range(3):
    ...     info = {"koi": {"rewards": np.array([-1.0, -2.0, -3.0])}} if t == 2 else {}
    ...     buffer.add(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2)), np.zeros(1), np.array([t == 2]), [info])
    >>> buffer.num_ready, buffer.rewards[:3, 0].tolist()
    (3, [-1.0, -2.0, -3.0])
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from koi_sb3.ot.episode import REWARD_INFO_KEY, EpisodeRewards

__all__ = ["EpisodeRewardReplayBuffer", "FinishedEpisode", "discounted_returns"]


def discounted_returns(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """``(T,)`` discounted returns to the end of an episode: ``G_t = r_t + gamma G_{t+1}``, ``G_T = 0``.

    Example:
        >>> discounted_returns(np.array([-1.0, -1.0, -1.0]), 0.5).tolist()
        [-1.75, -1.5, -1.0]
    """
    returns = np.zeros(len(rewards), dtype=np.float64)
    running = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        running = float(rewards[t]) + gamma * running
        returns[t] = running
    return returns


@dataclass(frozen=True)
class FinishedEpisode:
    """An episode waiting for rewards computed by the learner.

    Attributes:
        env_index: which env it ran in.
        rows: ``(T,)`` buffer rows of its transitions, in time order.
        is_success: the final step's ``info["is_success"]``.
    """

    env_index: int
    rows: np.ndarray
    is_success: bool


class EpisodeRewardReplayBuffer(ReplayBuffer):
    """SB3 replay buffer with end-of-episode reward relabelling and n-step returns.

    Args:
        buffer_size, observation_space, action_space, device, n_envs,
        handle_timeout_termination: as in SB3's ``ReplayBuffer``.
        n_steps: n-step returns (1 gives one-step TD targets).
        gamma: discount for the n-step sum.
        info_key: the final step's info key with an :class:`koi_sb3.ot.episode.EpisodeRewards`
            (:class:`koi_sb3.KOIRewardWrapper` writes ``REWARD_INFO_KEY``). When it also holds
            ``raw_rewards`` and ``scale`` (the wrapper's do), the buffer keeps the first
            episode's scale as the run's (``reward_scale``) and writes ``raw_rewards * reward_scale``
            for every env. None: rewards
            come from the learner, which takes :meth:`pop_finished_episodes` and
            calls :meth:`write_episode_rewards`.
        success_bonus: added to every step of an episode whose final info has
            ``is_success`` (LIBERO's +5 in the paper).

    Besides SB3's ``sample``, :meth:`sample_slots` and :meth:`samples_at` split sampling in
    two, so that a learner can look up per-slot values with :meth:`cached_actions`.
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        n_steps: int = 3,
        gamma: float = 0.99,
        info_key: str | None = REWARD_INFO_KEY,
        success_bonus: float = 0.0,
    ) -> None:
        if optimize_memory_usage:
            raise ValueError("EpisodeRewardReplayBuffer does not support optimize_memory_usage=True")
        if n_steps < 1:
            raise ValueError(f"`n_steps` must be >= 1, got {n_steps}")
        super().__init__(buffer_size, observation_space, action_space, device, n_envs,
                         handle_timeout_termination=handle_timeout_termination)
        self._init_episode_bookkeeping(n_steps, gamma, info_key, success_bonus)

    def _init_episode_bookkeeping(self, n_steps: int, gamma: float, info_key: str | None,
                                  success_bonus: float) -> None:
        self.n_steps = n_steps
        self.gamma = gamma
        self.info_key = info_key
        self.success_bonus = success_bonus
        self.ready = np.zeros((self.buffer_size, self.n_envs), dtype=bool)
        # Each transition's discounted return to its episode's end (the critic diagnostics' reference).
        self.returns_to_go = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        self._open_rows: list[list[int]] = [[] for _ in range(self.n_envs)]
        self._finished: list[FinishedEpisode] = []
        self._recent: deque[FinishedEpisode] = deque(maxlen=20)  # rewarded episodes, for diagnostics
        self.reward_scale: float | None = None  # the run's OT reward scale, from the first finished episode
        self._cached_actions: np.ndarray | None = None  # (buffer_size, n_envs, action_dim), made on first use
        self._cache_valid = np.zeros((self.buffer_size, self.n_envs), dtype=bool)

    def __setstate__(self, state: dict[str, Any]) -> None:
        # Buffers pickled before the action cache existed (a checkpoint being resumed) load with an empty one.
        self.__dict__.update(state)
        if "_cache_valid" not in state:
            self._cached_actions = None
            self._cache_valid = np.zeros((self.buffer_size, self.n_envs), dtype=bool)
        if "_recent" not in state:
            self._recent = deque(maxlen=20)
        if "reward_scale" not in state:
            self.reward_scale = None
        if "returns_to_go" not in state:
            self.returns_to_go = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)

    @property
    def num_ready(self) -> int:
        """How many transitions can be sampled (their rewards are written)."""
        return int(self.ready.sum())

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        row = self.pos
        for env_index, rows in enumerate(self._open_rows):
            if len(rows) >= self.buffer_size:
                raise ValueError(
                    f"an episode of env {env_index} is longer than the buffer ({self.buffer_size} rows): "
                    "its first steps would be overwritten before its rewards arrive; raise `buffer_size`"
                )
        self._write(obs, next_obs, action, reward, done, infos)
        self.ready[row] = False
        self._cache_valid[row] = False
        for env_index in range(self.n_envs):
            self._open_rows[env_index].append(row)
            if done[env_index]:
                self._close_episode(env_index, infos[env_index])

    def _write(self, obs: Any, next_obs: Any, action: np.ndarray, reward: np.ndarray, done: np.ndarray,
               infos: list[dict[str, Any]]) -> None:
        """Store one row of transitions and advance ``pos`` (SB3's ``add``)."""
        super().add(obs, next_obs, action, reward, done, infos)

    def observations_at(self, rows: np.ndarray, env_indices: np.ndarray) -> Any:
        """The stored observations at these slots, ``(B, *obs_shape)`` (a dict of them for Dict spaces)."""
        return self.observations[rows, env_indices]

    def next_observations_at(self, rows: np.ndarray, env_indices: np.ndarray) -> Any:
        """The observations that followed these slots' actions, as :meth:`observations_at`."""
        return self.next_observations[rows, env_indices]

    def _close_episode(self, env_index: int, info: dict[str, Any]) -> None:
        episode = FinishedEpisode(env_index, np.asarray(self._open_rows[env_index], dtype=np.int64),
                                  bool(info.get("is_success", False)))
        self._open_rows[env_index] = []
        if self.info_key is None:
            self._finished.append(episode)
            return
        if self.info_key not in info:
            raise KeyError(
                f"an episode ended without info[{self.info_key!r}]: wrap the env in KOIRewardWrapper "
                "(or create the buffer with info_key=None and write rewards from the learner)"
            )
        payload: EpisodeRewards = info[self.info_key]
        rewards = np.asarray(payload["rewards"])
        if "raw_rewards" in payload and "scale" in payload:
            # One scale per run: the first episode's, whichever env ran it (each env's wrapper would
            # otherwise fix its own from its own first episode).
            raw = np.asarray(payload["raw_rewards"], dtype=np.float64)
            if self.reward_scale is None:
                self.reward_scale = float(payload["scale"])
            rewards = raw * self.reward_scale
        if 0 < len(rewards) < len(episode.rows):
            # The env was reset behind SB3's back (a user's `reset()` between `learn` calls): the rows
            # before the wrapper's new episode belong to an episode that never ended, and the new
            # episode's first row starts from SB3's stale last observation. Both stay unsampleable.
            episode = replace(episode, rows=episode.rows[len(episode.rows) - len(rewards) + 1:])
            rewards = rewards[1:]
        if not len(episode.rows):
            return
        self.write_episode_rewards(episode, rewards)

    def pop_finished_episodes(self) -> list[FinishedEpisode]:
        """Episodes that ended since the last call and wait for rewards (``info_key=None`` only)."""
        finished, self._finished = self._finished, []
        return finished

    def write_episode_rewards(self, episode: FinishedEpisode, rewards: np.ndarray) -> None:
        """Write an episode's ``(T,)`` rewards and make its transitions sampleable.

        If the wrapper's episode began before this buffer saw it (a resumed run),
        ``rewards`` is longer than the episode's rows: its last ``T`` entries are used. (Rewards
        from the wrapper that are shorter, after a reset outside SB3, are handled before this:
        the rows before the wrapper's episode and its first row are dropped.)
        """
        self._store_rewards(episode, rewards)
        self._recent.append(episode)

    def _store_rewards(self, episode: FinishedEpisode, rewards: np.ndarray) -> None:
        rewards = np.asarray(rewards, dtype=np.float32).reshape(-1)
        steps = len(episode.rows)
        if len(rewards) < steps:
            raise ValueError(f"got {len(rewards)} rewards for an episode of {steps} stored steps")
        rewards = rewards[len(rewards) - steps:]
        if self.success_bonus and episode.is_success:
            rewards = rewards + np.float32(self.success_bonus)
        self.rewards[episode.rows, episode.env_index] = rewards
        self.returns_to_go[episode.rows, episode.env_index] = discounted_returns(rewards, self.gamma)
        self.ready[episode.rows, episode.env_index] = True

    def recent_episodes(self, count: int = 10) -> list[FinishedEpisode]:
        """The last ``count`` episodes whose rewards were written and whose rows are all still stored."""
        alive = [e for e in self._recent if self.ready[e.rows, e.env_index].all()]
        return alive[-count:]

    def discard_open_episodes(self) -> None:
        """Forget episodes in progress (their envs were reset); their slots stay unsampleable."""
        self._open_rows = [[] for _ in range(self.n_envs)]

    def reset(self) -> None:
        super().reset()
        self.ready = np.zeros((self.buffer_size, self.n_envs), dtype=bool)
        self.discard_open_episodes()
        self._finished = []
        self._recent.clear()
        self.clear_cached_actions()

    def cached_actions(self, rows: np.ndarray, env_indices: np.ndarray,
                       compute: Callable[[Any], np.ndarray]) -> np.ndarray:
        """``(B, action_dim)`` values of a fixed function of the observation at these slots.

        ``compute`` maps ``(k, *obs_shape)`` stored observations to ``(k, action_dim)``; it
        runs once per slot, on the slots not seen since they were written. KOIDDPG keeps its
        frozen BC actor's actions here (the Q-filter needs them for every sampled batch).
        :meth:`add` forgets the row it writes; call :meth:`clear_cached_actions` when the
        function changes.
        """
        if self._cached_actions is None:
            action_dim = int(np.prod(self.action_space.shape or (1,)))
            self._cached_actions = np.zeros((self.buffer_size, self.n_envs, action_dim), dtype=np.float32)
        missing = ~self._cache_valid[rows, env_indices]
        if missing.any():
            # Slots drawn twice in one batch are computed twice; that is rare and harmless.
            new_rows, new_envs = rows[missing], env_indices[missing]
            values = np.asarray(compute(self.observations_at(new_rows, new_envs)), dtype=np.float32)
            self._cached_actions[new_rows, new_envs] = values.reshape(len(new_rows), -1)
            self._cache_valid[new_rows, new_envs] = True
        return self._cached_actions[rows, env_indices]

    def clear_cached_actions(self) -> None:
        """Forget every value stored by :meth:`cached_actions`."""
        self._cache_valid[:] = False

    def sample_slots(self, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """Uniform over ready ``(row, env)`` slots, with replacement.

        Rejection sampling: only the open episodes' slots are pending, so nearly every draw is
        accepted; a scan of the whole mask is the fallback when few slots are ready.
        """
        upper = (self.buffer_size if self.full else self.pos) * self.n_envs
        flat_ready = self.ready.reshape(-1)
        # SB3 buffers draw from NumPy's global generator, which `model.set_random_seed` seeds.
        chosen = np.random.randint(0, max(upper, 1), size=batch_size)  # noqa: NPY002
        for _ in range(4):
            rejected = ~flat_ready[chosen]
            if not rejected.any():
                return np.divmod(chosen, self.n_envs)
            chosen[rejected] = np.random.randint(0, max(upper, 1), size=int(rejected.sum()))  # noqa: NPY002
        candidates = np.flatnonzero(flat_ready[:upper])
        if candidates.size == 0:
            raise RuntimeError("no finished episode in the replay buffer yet: nothing can be sampled")
        rejected = ~flat_ready[chosen]
        chosen[rejected] = candidates[np.random.randint(0, candidates.size, size=int(rejected.sum()))]  # noqa: NPY002
        return np.divmod(chosen, self.n_envs)

    def returns_to_go_at(self, rows: np.ndarray, env_indices: np.ndarray) -> np.ndarray:
        """``(B, 1)`` discounted returns from these slots to their episodes' ends (unnormalised rewards)."""
        return self.returns_to_go[rows, env_indices][:, None]

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """Sample ``batch_size`` ready transitions (with replacement) with n-step returns."""
        return self.samples_at(*self.sample_slots(batch_size), env=env)

    def samples_at(self, rows: np.ndarray, env_indices: np.ndarray,
                   env: VecNormalize | None = None) -> ReplayBufferSamples:
        """The transitions at these ``(row, env)`` slots (from :meth:`sample_slots`), with n-step returns."""
        return self._get_samples(rows, env=env, env_indices=env_indices)

    def _get_samples(
        self, batch_inds: np.ndarray, env: VecNormalize | None = None, env_indices: np.ndarray | None = None
    ) -> ReplayBufferSamples:
        if env_indices is None:
            env_indices = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))  # noqa: NPY002
        offsets = np.arange(self.n_steps)
        indices = (batch_inds[:, None] + offsets) % self.buffer_size  # (batch, n)
        columns = env_indices[:, None]
        ends = np.logical_or(self.dones[indices, columns], self.timeouts[indices, columns])
        # The look-ahead stops at the episode's last step (always inside a finished episode).
        last = np.where(ends.any(axis=1), ends.argmax(axis=1), self.n_steps - 1)
        mask = offsets[None, :] <= last[:, None]
        rewards = self._normalize_reward(self.rewards[indices, columns], env)
        # np.where, not a multiplication by the mask: rows past the episode's end may belong to a
        # pending episode, whose placeholder rewards (possibly NaN) must not leak into the sum.
        returns = np.where(mask, rewards * (self.gamma**offsets)[None, :], 0.0).sum(axis=1, keepdims=True)
        discounts = (self.gamma ** (last + 1)).astype(np.float32)[:, None]
        last_rows = (batch_inds + last) % self.buffer_size
        dones = self.dones[last_rows, env_indices] * (1.0 - self.timeouts[last_rows, env_indices])
        observations = self._normalize_obs(self.observations_at(batch_inds, env_indices), env)
        next_observations = self._normalize_obs(self.next_observations_at(last_rows, env_indices), env)
        return ReplayBufferSamples(
            observations=self._observations_to_torch(observations),
            actions=self.to_torch(self.actions[batch_inds, env_indices]),
            next_observations=self._observations_to_torch(next_observations),
            dones=self.to_torch(dones[:, None].astype(np.float32)),
            rewards=self.to_torch(returns.astype(np.float32)),
            discounts=self.to_torch(discounts),
        )

    def _observations_to_torch(self, observations: Any) -> Any:
        if isinstance(observations, dict):
            return {key: self.to_torch(value) for key, value in observations.items()}
        return self.to_torch(observations)
