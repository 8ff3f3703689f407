"""OT rewards on features the learner owns: the public code's reward for pixel observations.

With pixels the cosine cost compares learned features, not raw values: the frames of an
episode and of the demos go through a frozen copy of the encoder and the actor's trunk
(50 features), taken from the live networks after BC and again every ``refresh_every`` env
steps (the public code: 10,000), when the demos' features are recomputed too. The learner
(:class:`koi_sb3.KOIDDPG` with ``learned_reward=``) calls :meth:`LearnedOTReward.episode_rewards`
for each episode when it ends; the scale is fixed by the first episode, as for state rewards.

``features`` picks what the cost compares:

* ``"target-encoder"``: the refreshed copy of encoder + actor trunk (the public code);
* ``"random-encoder"``: an encoder + trunk with random weights, fixed for the run;
* ``"raw"``: the pixels themselves, scaled to [0, 1] (cosine on the flattened stack).

Example:
    >>> import numpy as np, torch as th, gymnasium as gym
    >>> space = gym.spaces.Box(0, 255, (9, 84, 84), dtype=np.uint8)
    >>> demo = np.random.default_rng(0).integers(0, 255, (6, 9 * 84 * 84)).astype(np.float32)
    >>> reward = LearnedOTReward([demo], space, features="raw")
    >>> reward.episode_rewards(th.as_tensor(demo[1:]).reshape(5, 9, 84, 84))["rewards"].shape
    (5,)
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

from koi_sb3.choices import PIXEL_REWARD_FEATURES, PixelRewardFeatures, check_choice
from koi_sb3.envs.pixels import PIXELS_KEY
from koi_sb3.learner.encoders import DrQPolicy, PixelFeatures, make_reward_features
from koi_sb3.ot.episode import EpisodeRewards
from koi_sb3.ot.families import Rewarder, make_rewarder, sinkhorn_settings
from koi_sb3.ot.rewards import RewardScaler

__all__ = ["PIXEL_REWARD_FEATURES", "LearnedOTReward", "PixelRewardFeatures", "unflatten_observations"]

Observations = th.Tensor | dict[str, th.Tensor]


def unflatten_observations(flat: th.Tensor, space: spaces.Space[Any]) -> Observations:
    """``(B, flatdim)`` rows (``gymnasium.spaces.flatten``'s layout) -> ``(B, *shape)``, or a dict for a Dict space.

    Example:
        >>> space = spaces.Dict({"pixels": spaces.Box(0, 255, (3, 2, 2), np.uint8), "state": spaces.Box(-1, 1, (2,))})
        >>> {k: tuple(v.shape) for k, v in unflatten_observations(th.zeros(4, 14), space).items()}
        {'pixels': (4, 3, 2, 2), 'state': (4, 2)}
    """
    if isinstance(space, spaces.Dict):
        out, start = {}, 0
        for key, sub in space.spaces.items():
            width = spaces.flatdim(sub)
            out[key] = flat[:, start:start + width].reshape(len(flat), *(sub.shape or ()))
            start += width
        return out
    return flat.reshape(len(flat), *(space.shape or ()))


class LearnedOTReward:
    """Episode rewards by OT between the learner's features of an episode and of the demos.

    Args:
        demo_observations: one ``(N_k + 1, flatdim)`` array per demo: the env's observations,
            flattened (:func:`koi_sb3.envs.pixels.pixel_demos` makes them from frames).
        observation_space: the env's (image Box, or Dict with ``"pixels"``).
        expert_weights: one KOI marginal ``(N_k + 1,)`` per demo; None for ROT's uniform one.
        features: ``"target-encoder"`` | ``"random-encoder"`` | ``"raw"`` (see the module docstring).
        refresh_every: env steps between refreshes of the target-encoder features.
        reward_target, reg, max_iter: the scale's target (the first episode sums to
            ``-reward_target``) and the Sinkhorn settings, as for state rewards.
        seed: the random encoder's weights.
    """

    def __init__(self, demo_observations: Sequence[np.ndarray], observation_space: spaces.Space[Any],
                 expert_weights: Sequence[np.ndarray | None] | None = None, *,
                 features: PixelRewardFeatures = "target-encoder", refresh_every: int = 10_000,
                 reward_target: float = 10.0, reg: float = 0.01, max_iter: int = 100, seed: int = 0,
                 reward: str = "ot", reward_kwargs: Mapping[str, Any] | None = None) -> None:
        check_choice("pixel_reward_features", features, PIXEL_REWARD_FEATURES)
        if refresh_every < 1:
            raise ValueError(f"`reward_refresh_steps` must be >= 1, got {refresh_every}")
        if len(demo_observations) == 0:
            raise ValueError("LearnedOTReward needs at least one demonstration")
        width = spaces.flatdim(observation_space)
        for k, demo in enumerate(demo_observations):
            if np.ndim(demo) != 2 or np.shape(demo)[1] != width:
                raise ValueError(f"demo {k}'s observations are {np.shape(demo)}; the env's flattened observations "
                                 f"have {width} values per row")
        self.observation_space = observation_space
        self.demo_observations = [np.asarray(d, dtype=np.float32) for d in demo_observations]
        self.expert_weights = expert_weights
        self.features = features
        self.refresh_every = refresh_every
        self.reg, self.max_iter = reg, max_iter
        self.reward, self.reward_kwargs = reward, dict(reward_kwargs or {})
        self.scaler = RewardScaler(target=reward_target)
        self.seed = seed
        self.device = th.device("cpu")
        self.network: th.nn.Module | None = None
        self.next_refresh = refresh_every
        self.refreshes = 0
        self.rewarder: Rewarder | None = None if features != "raw" else self._rewarder()

    def attach(self, policy: Any, num_timesteps: int = 0) -> None:
        """Take the reward features from ``policy`` (a :class:`koi_sb3.learner.encoders.DrQPolicy` unless ``raw``)."""
        self.device = policy.device
        if self.features == "raw":
            return
        if not isinstance(policy, DrQPolicy):
            raise ValueError(f"reward features {self.features!r} need a DrQPolicy (pixel observations), "
                             f"got {type(policy).__name__}")
        if self.features == "random-encoder":
            if self.network is None:
                with th.random.fork_rng(devices=[]):
                    th.manual_seed(self.seed)
                    network = PixelFeatures(self.observation_space, copy.deepcopy(policy.encoder),
                                            policy.features_dim)
                    for module in network.modules():
                        reset = getattr(module, "reset_parameters", None)
                        if callable(reset):
                            reset()
                self.network = network.to(self.device).requires_grad_(False).eval()
                self.rewarder = self._rewarder()
            return
        self.refresh(policy, num_timesteps)

    def refresh(self, policy: Any, num_timesteps: int) -> None:
        """Copy the live encoder and actor trunk, and recompute the demos' features with them."""
        if self.features != "target-encoder":
            return
        self.network = make_reward_features(policy)
        self.rewarder = self._rewarder()
        self.next_refresh = (num_timesteps // self.refresh_every + 1) * self.refresh_every
        self.refreshes += 1

    def maybe_refresh(self, policy: Any, num_timesteps: int) -> bool:
        """Refresh if ``num_timesteps`` has reached the next refresh; whether it did."""
        if self.features == "target-encoder" and num_timesteps >= self.next_refresh:
            self.refresh(policy, num_timesteps)
            return True
        return False

    def featurize(self, observations: Observations) -> np.ndarray:
        """``(T, f)`` float64 features of a batch of structured observations (uint8 or float images)."""
        if self.features == "raw":
            images = observations[PIXELS_KEY] if isinstance(observations, dict) else observations
            return images.reshape(len(images), -1).double().cpu().numpy() / 255.0
        if self.network is None:
            raise RuntimeError("the reward features are not set yet: call attach(policy) first")
        network: Callable[[Any], th.Tensor] = self.network
        chunks = []
        with th.no_grad():
            for start in range(0, _length(observations), 256):
                chunk = _slice(observations, start, start + 256)
                chunk = {k: v.float() for k, v in chunk.items()} if isinstance(chunk, dict) else chunk.float()
                chunks.append(network(chunk).double().cpu().numpy())
        return np.concatenate(chunks)

    def _rewarder(self) -> Rewarder:
        demos = [self.featurize(unflatten_observations(th.as_tensor(d, device=self.device), self.observation_space))
                 for d in self.demo_observations]
        # Models saved before the reward families have neither attribute: theirs is OT.
        reward, params = getattr(self, "reward", "ot"), getattr(self, "reward_kwargs", {})
        return make_rewarder(reward, demos, self.expert_weights,
                             **{**sinkhorn_settings(reward, self.reg, self.max_iter), **params})

    def episode_rewards(self, reached: Observations) -> EpisodeRewards:
        """The rewards of one episode from the ``(T, ...)`` observations its steps reached."""
        if self.rewarder is None:
            raise RuntimeError("the reward features are not set yet: call attach(policy) first")
        match = self.rewarder(self.featurize(reached))
        scaled = self.scaler(match.rewards)
        return {"rewards": scaled.astype(np.float32), "raw_rewards": match.rewards,
                "scale": float(self.scaler.scale or 1.0), "demo_index": match.demo_index,
                "total_cost": match.result.total_cost}


def _length(observations: Observations) -> int:
    return len(next(iter(observations.values()))) if isinstance(observations, dict) else len(observations)


def _slice(observations: Observations, start: int, stop: int) -> Observations:
    if isinstance(observations, dict):
        return {key: value[start:stop] for key, value in observations.items()}
    return observations[start:stop]
