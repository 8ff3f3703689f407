"""KOIRewardWrapper: rewrites each episode's rewards with OT against demonstrations.

Example:
    >>> import gymnasium as gym, numpy as np
    >>> from koi_sb3.demos import Demonstration
    >>> env = gym.make("Pendulum-v1", max_episode_steps=20)
    >>> demo = Demonstration(np.random.default_rng(0).normal(size=(21, 3)), np.zeros((20, 1)))
    >>> env = KOIRewardWrapper(env, [demo])
    >>> _ = env.reset(seed=0)
    >>> for _ in range(20):
    ...     obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    >>> info["koi"]["rewards"].shape, reward
    ((20,), 0.0)

Notes:
    During an episode every step returns reward 0 (or the env's own reward with
    ``step_reward="env"``); the OT rewards of the whole episode arrive in the
    final step's ``info["koi"]``. :class:`koi_sb3.KOIDDPG` writes them into its
    replay buffer before any of those transitions can be sampled.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Literal, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from koi_sb3.demos import Demonstration
from koi_sb3.ot.episode import REWARD_INFO_KEY, EpisodeRewards
from koi_sb3.ot.families import Rewarder, make_rewarder, sinkhorn_settings
from koi_sb3.ot.features import Featurizer
from koi_sb3.ot.rewards import RewardScaler

__all__ = ["KOIRewardWrapper"]


class KOIRewardWrapper(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Buffers each episode and, at its end, computes KOI (or ROT) rewards with OT.

    Args:
        env: any gymnasium env with a Box (vectors, or images such as
            :class:`koi_sb3.envs.pixels.PixelObservation`'s, flattened) or flattenable (Dict, Tuple)
            observation space.
        demos: demonstrations; their ``observations`` must be the env's observations,
            flattened (``reshape(-1)`` for a Box, ``gymnasium.spaces.flatten`` otherwise;
            :func:`koi_sb3.envs.pixels.pixel_demos` makes them from frames). On images the cosine
            compares raw pixel values; the pixel learner's reward on learned features is
            :class:`koi_sb3.learner.learned_reward.LearnedOTReward` instead.
        expert_weights: one marginal ``(N_k + 1,)`` per demo (e.g. ``KeyStates.weights``);
            None gives ROT's uniform marginal.
        featurizer: ``(T, d) -> (T, f)`` applied to agent and expert states alike
            (e.g. :class:`koi_sb3.ot.features.Standardizer`); raw observations when None.
        reward_scale: a :class:`RewardScaler`, a fixed float scale, or None for the
            default (auto: the first episode sums to -10).
        step_reward: what each step returns during the episode: ``"zero"`` or the env's ``"env"`` reward.
        reward: the sequence-matching reward, a name of :data:`koi_sb3.ot.families.REWARDS`: ``ot`` (KOI's and
            ROT's entropic OT), ``temporal-ot``, ``dtw``, ``orca`` or ``pwil``; ``expert_weights`` go to the
            families that take a marginal.
        reward_kwargs: the family's parameters over its defaults (``{"mask_k": 5}``).
        reg: Sinkhorn's entropic regularisation (0.01 in the public code), for ``ot`` and ``temporal-ot``.
        max_iter: Sinkhorn's iterations (100 in the public code), for ``ot`` and ``temporal-ot``.
        info_key: where the episode result goes in the final step's info.

    The final step's ``info[info_key]`` holds a :class:`koi_sb3.ot.episode.EpisodeRewards`:
    ``rewards`` ``(T,)`` (scaled, one per step of the episode), ``raw_rewards`` (unscaled),
    ``scale``, ``demo_index`` (the best-matching demo) and ``total_cost``.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        demos: Sequence[Demonstration],
        expert_weights: Sequence[np.ndarray | None] | None = None,
        *,
        featurizer: Featurizer | None = None,
        reward_scale: RewardScaler | float | None = None,
        step_reward: Literal["zero", "env"] = "zero",
        reward: str = "ot",
        reward_kwargs: Mapping[str, Any] | None = None,
        reg: float = 0.01,
        max_iter: int = 100,
        info_key: str = REWARD_INFO_KEY,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, demos=demos, expert_weights=expert_weights, featurizer=featurizer, reward_scale=reward_scale,
            step_reward=step_reward, reward=reward, reward_kwargs=reward_kwargs, reg=reg, max_iter=max_iter,
            info_key=info_key)
        super().__init__(env)
        if len(demos) == 0:
            raise ValueError("KOIRewardWrapper needs at least one demonstration in `demos`")
        if step_reward not in ("zero", "env"):
            raise ValueError(f"`step_reward` must be 'zero' or 'env', got {step_reward!r}")
        space = env.observation_space
        if not isinstance(space, spaces.Box):
            try:
                spaces.flatdim(space)
            except (NotImplementedError, ValueError, TypeError) as error:
                raise ValueError(
                    f"KOIRewardWrapper needs a Box or flattenable observation space, got {space}"
                ) from error
        # Decided once: `self.observation_space` walks the wrapper chain, and this runs every step.
        self._flat_space = None if isinstance(space, spaces.Box) else space
        obs_dim = spaces.flatdim(space)
        for k, demo in enumerate(demos):
            if demo.observations.shape[1] != obs_dim:
                raise ValueError(
                    f"demo {k} has {demo.observations.shape[1]} values per observation but the env's "
                    f"flattened observations have {obs_dim}"
                )
        self.featurizer = featurizer
        # Demo features and marginals are checked here, not at the end of the first episode.
        self.reward = reward
        self.rewarder: Rewarder = make_rewarder(reward, [self._featurize(np.asarray(d.observations)) for d in demos],
                                                expert_weights,
                                                **{**sinkhorn_settings(reward, reg, max_iter), **(reward_kwargs or {})})
        self.scaler = reward_scale if isinstance(reward_scale, RewardScaler) else RewardScaler(
            fixed_scale=None if reward_scale is None else float(reward_scale))
        self.step_reward = step_reward
        self.info_key = info_key
        self._episode: list[np.ndarray] = []
        self._demo_states = [np.asarray(d.observations[1:], dtype=np.float64).reshape(d.num_steps, -1) for d in demos]

    def _featurize(self, observations: np.ndarray) -> np.ndarray:
        observations = np.asarray(observations, dtype=np.float64)
        return observations if self.featurizer is None else np.asarray(self.featurizer(observations))

    def _flatten(self, observation: Any) -> np.ndarray:
        if self._flat_space is None:  # a copy: an env may hand out one array and overwrite it in place
            return np.array(observation, dtype=np.float64).reshape(-1)
        return np.asarray(spaces.flatten(self._flat_space, observation), dtype=np.float64)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        # A reset in the middle of an episode discards the partial episode.
        self._episode = []
        return self.env.reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        observation, env_reward, terminated, truncated, info = self.env.step(action)
        self._episode.append(self._flatten(observation))
        if terminated or truncated:
            info = {**info, self.info_key: self.episode_rewards(np.stack(self._episode))}
            self._episode = []
        reward = float(env_reward) if self.step_reward == "env" else 0.0
        return observation, reward, terminated, truncated, info

    def episode_rewards(self, observations: np.ndarray) -> EpisodeRewards:
        """OT rewards of one episode of flattened observations ``(T, d)`` (the states reached)."""
        match = self.rewarder(self._featurize(observations))
        scaled = self.scaler(match.rewards)
        return {
            "rewards": scaled.astype(np.float32),
            "raw_rewards": match.rewards,
            "scale": float(self.scaler.scale or 1.0),
            "demo_index": match.demo_index,
            "total_cost": match.result.total_cost,
        }

    def demo_rewards(self) -> list[np.ndarray]:
        """The rewards each demo would get as an agent episode, ``(T_k,)`` per demo, scaled.

        What a learner that mixes demo transitions into its batches (RLPD-style) stores with
        them. Needs the reward scale: after the first episode, or a fixed scale.
        """
        if self.scaler.scale is None:
            raise RuntimeError("the reward scale is set by the first episode; no demo rewards before it ends")
        return [(self.rewarder(self._featurize(states)).rewards * self.scaler.scale).astype(np.float32)
                for states in self._demo_states]

    def set_reward_scale(self, scale: float) -> None:
        """Use this reward scale from now on (the learner's run-wide one, or a saved one)."""
        if not np.isfinite(scale) or scale <= 0:
            raise ValueError(f"the reward scale must be a finite number > 0, got {scale}")
        self.scaler.scale = float(scale)
