"""EpisodeRewardDDPG: SB3's DDPG for rewards that arrive when an episode ends, as OT rewards do.

:class:`koi_sb3.KOIDDPG` builds on it. What it owns:

* the rewards: written into the replay buffer when an episode ends, from the env wrapper's
  ``info[reward_info_key]`` (:class:`koi_sb3.KOIRewardWrapper`) or, for pixels, computed by the
  learner on its own features (``learned_reward``: :class:`koi_sb3.learner.learned_reward.LearnedOTReward`);
* the run's reward scale: fixed by the first finished episode, shared with every env, saved with
  the model (``reward_scale``) and given to a fresh env on load;
* the demos' own transitions for RLPD's symmetric sampling (``demo_batch_fraction``);
* the OT return of each finished episode (``rollout/ot_reward_mean``);
* the demos as tensors, observations in the space's shape, DrQ's shifts of pixel batches, and the
  frozen BC policy's actions on replay slots, cached per slot (``pi_bc`` does not change).

Example:
    >>> import gymnasium as gym, numpy as np
    >>> from koi_sb3 import KOIDDPG, KOIRewardWrapper
    >>> from koi_sb3.demos import Demonstration
    >>> demo = Demonstration(np.zeros((11, 3)) + 0.5, np.zeros((10, 1)))
    >>> env = KOIRewardWrapper(gym.make("Pendulum-v1", max_episode_steps=10), [demo])
    >>> model = KOIDDPG("MlpPolicy", env, demos=[demo], learning_starts=10, batch_size=8, seed=0)
    >>> model.run_reward_scale() is None
    True
    >>> _ = model.learn(20)
    >>> model.run_reward_scale() == model.replay_buffer.reward_scale == env.scaler.scale
    True
"""

from __future__ import annotations

import contextlib
from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import DDPG
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, ReplayBufferSamples
from stable_baselines3.common.utils import obs_as_tensor
from torch.nn import functional as F

from koi_sb3.demos import Demonstration
from koi_sb3.envs.pixels import PIXELS_KEY, random_shift
from koi_sb3.learner.buffers import EpisodeRewardReplayBuffer
from koi_sb3.learner.demo_transitions import concatenate_samples, demo_transitions, sample_rows
from koi_sb3.learner.encoders import DrQPolicy, is_pixel_space
from koi_sb3.learner.learned_reward import LearnedOTReward, unflatten_observations
from koi_sb3.learner.pixel_buffer import FrameStackReplayBuffer
from koi_sb3.ot.episode import EpisodeRewards

__all__ = ["EpisodeRewardDDPG"]


class EpisodeRewardDDPG(DDPG):
    """DDPG whose rewards are written when each episode ends (see the module docstring)."""

    learned_reward: LearnedOTReward | None
    demo_batch_fraction: float
    bc_weight_mode: str
    augmentation_pad: int
    pixels: bool
    bc_actor: Any
    demo_observations: th.Tensor
    demo_states: th.Tensor
    demo_actions: th.Tensor
    ot_episode_rewards: deque[float]
    chosen_demos: deque[int]
    _demo_transitions: ReplayBufferSamples | None
    _demo_transitions_scale: float | None

    def _setup_model(self) -> None:
        normalizer = getattr(self, "_vec_normalize_env", None)
        if normalizer is not None and normalizer.norm_reward:
            # Its return statistics would come from the wrapper's per-step placeholders (0), and
            # the OT rewards written at the episode's end would be divided by their tiny std.
            raise ValueError("KOIDDPG cannot learn from VecNormalize(norm_reward=True): the OT rewards arrive at "
                             "the episode's end, after VecNormalize has seen only 0 placeholders; use "
                             "VecNormalize(env, norm_reward=False) (observation normalisation works)")
        # The n-step returns are the episode-reward buffer's (replay_buffer_kwargs); SB3 reads a model's
        # n_steps > 1 in _setup_model as a request for its own n-step buffer, so it sees 1 there.
        n_steps = self.replay_buffer_kwargs["n_steps"]
        self.n_steps = 1
        self.pixels = is_pixel_space(self.observation_space)
        if self.pixels and self.replay_buffer_class is EpisodeRewardReplayBuffer:
            self.replay_buffer_class = FrameStackReplayBuffer
        super()._setup_model()
        self.n_steps = n_steps
        if not isinstance(self.action_space, spaces.Box):
            raise ValueError(f"KOIDDPG needs a Box action space, got {self.action_space}")
        obs_dim = spaces.flatdim(self.observation_space)
        act_dim = int(np.prod(self.action_space.shape))
        self.demo_observations = th.zeros((0, obs_dim), device=self.device)
        self.demo_states = th.zeros((0, obs_dim), device=self.device)  # every state, the last ones too
        self.demo_actions = th.zeros((0, act_dim), device=self.device)
        self.ot_episode_rewards = deque(maxlen=100)
        self.chosen_demos = deque(maxlen=100)
        pending = getattr(self, "_pending_demos", [])
        if pending:
            self.set_demos(pending)
        self._pending_demos: list[Demonstration] = []
        self._shared_scale: float | None = None
        self._share_reward_scale()  # a loaded model's saved scale reaches a fresh env and buffer
        if getattr(self, "learned_reward", None) is not None:
            self.set_learned_reward(self.learned_reward)

    def set_learned_reward(self, reward: LearnedOTReward | None) -> None:
        """Compute rewards with ``reward`` from now on (a loaded model needs it set again: it is not saved)."""
        self.learned_reward = reward
        if reward is None:
            return
        self.replay_buffer_kwargs["info_key"] = None
        if isinstance(getattr(self, "replay_buffer", None), EpisodeRewardReplayBuffer):
            self.replay_buffer.info_key = None  # type: ignore[union-attr]
        saved = self._reward_scale()
        if saved is not None and reward.scaler.scale is None:
            reward.scaler.scale = saved
        reward.attach(self.policy, self.num_timesteps)

    def run_reward_scale(self) -> float | None:
        """The run's OT reward scale (fixed by its first episode), or None before the first has ended."""
        return self._reward_scale()

    def _reward_scale(self) -> float | None:
        """The run's OT reward scale: the replay buffer's, else the (first) env wrapper's, else a loaded one."""
        buffer = getattr(self, "replay_buffer", None)
        if isinstance(buffer, EpisodeRewardReplayBuffer) and buffer.reward_scale is not None:
            return buffer.reward_scale
        try:
            scaler = self.get_env().get_attr("scaler", [0])[0]  # type: ignore[union-attr]
        except (AttributeError, IndexError):
            scaler = None
        if scaler is not None and scaler.scale is not None:
            return float(scaler.scale)
        return getattr(self, "reward_scale", None)

    def _share_reward_scale(self) -> None:
        """Give every env wrapper the run's reward scale (the buffer's, or the one saved with the model)."""
        buffer = getattr(self, "replay_buffer", None)
        saved = getattr(self, "reward_scale", None)
        if isinstance(buffer, EpisodeRewardReplayBuffer) and buffer.reward_scale is None and saved is not None:
            buffer.reward_scale = saved
        scale = buffer.reward_scale if isinstance(buffer, EpisodeRewardReplayBuffer) else saved
        env = self.get_env()
        if scale is None or env is None or scale == getattr(self, "_shared_scale", None):
            return
        try:
            env.env_method("set_reward_scale", scale)
        except AttributeError:
            return  # not a KOIRewardWrapper env
        self._shared_scale = scale

    def save(self, path: Any, exclude: Any = None, include: Any = None) -> None:
        """SB3's save; the run's OT reward scale travels with the model (``reward_scale``)."""
        self.reward_scale = self._reward_scale()
        super().save(path, exclude, include)

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        super().set_env(env, force_reset)
        self._shared_scale = None
        self._share_reward_scale()

    def _demo_batch(self, batch_size: int) -> ReplayBufferSamples | None:
        """``round(batch_size * demo_batch_fraction)`` demo transitions with n-step returns, or None."""
        count = round(batch_size * self.demo_batch_fraction)
        if count == 0 or len(self.demo_states) == 0:
            return None
        scale = self._reward_scale()
        if scale is None:
            return None
        if self._demo_transitions is None or self._demo_transitions_scale != scale:
            env = self.get_env()
            assert env is not None
            self._demo_transitions = demo_transitions(
                env.env_method("demo_rewards", indices=[0])[0], self.demo_states, self.demo_actions, self.n_steps,
                self.gamma, self.replay_buffer_kwargs.get("success_bonus", 0.0), self.device)
            self._demo_transitions_scale = scale
        return sample_rows(self._demo_transitions, count, self.device)

    def _observations_tensor(self, observations: Any) -> Any:
        """Stored observations (an array, or a dict of them) as tensors on the model's device."""
        return obs_as_tensor(observations, self.device)

    def _setup_learn(self, total_timesteps: int, callback: MaybeCallback = None, reset_num_timesteps: bool = True,
                     tb_log_name: str = "run", progress_bar: bool = False) -> tuple[int, Any]:
        envs_will_reset = reset_num_timesteps or self._last_obs is None
        result = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        if envs_will_reset and isinstance(self.replay_buffer, EpisodeRewardReplayBuffer):
            self.replay_buffer.discard_open_episodes()
        return result

    def _reward_finished_episodes(self, replay_buffer: EpisodeRewardReplayBuffer) -> None:
        """Write the learned OT rewards of the episodes that have just ended (``learned_reward``)."""
        reward = self.learned_reward
        assert reward is not None
        reward.maybe_refresh(self.policy, self.num_timesteps)
        for episode in replay_buffer.pop_finished_episodes():
            columns = np.full(len(episode.rows), episode.env_index)
            reached = self._observations_tensor(replay_buffer.next_observations_at(episode.rows, columns))
            payload = reward.episode_rewards(reached)
            if replay_buffer.reward_scale is None:
                replay_buffer.reward_scale = payload["scale"]
            replay_buffer.write_episode_rewards(episode, payload["rewards"])
            self.ot_episode_rewards.append(float(np.sum(payload["rewards"])))
            self.chosen_demos.append(int(payload.get("demo_index", 0)))

    def _update_info_buffer(self, infos: list[dict[str, Any]], dones: np.ndarray | None = None) -> None:
        super()._update_info_buffer(infos, dones)
        key = self.replay_buffer_kwargs.get("info_key")
        for index, info in enumerate(infos):
            if key and (dones is None or dones[index]) and key in info:
                payload: EpisodeRewards = info[key]
                self.ot_episode_rewards.append(float(np.sum(payload["rewards"])))
                self.chosen_demos.append(int(payload.get("demo_index", 0)))

    # ---- demos, observations, cached pi_bc(s) of replay slots ------------------------------------

    def _excluded_save_params(self) -> list[str]:
        # Demos and the BC actor travel as torch state (below), never inside the pickled data.
        return [*super()._excluded_save_params(), "bc_actor", "demo_observations", "demo_actions", "demo_states",
                "learned_reward", "_pending_demos", "ot_episode_rewards", "chosen_demos", "_demo_transitions",
                "_demo_transitions_scale", "_shared_scale"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, "bc_actor"], [*variables, "demo_observations", "demo_actions", "demo_states"]

    def set_demos(self, demos: Sequence[Demonstration]) -> None:
        """Use these demonstrations' (observation, action) pairs for BC and the regulariser."""
        assert isinstance(self.action_space, spaces.Box)
        observations, actions = [], []
        for k, demo in enumerate(demos):
            obs = np.asarray(demo.observations[:-1], dtype=np.float32).reshape(demo.num_steps, -1)
            if obs.shape[1] != self.demo_observations.shape[1]:
                raise ValueError(f"demo {k} observations have {obs.shape[1]} values, the policy expects "
                                 f"{self.demo_observations.shape[1]}")
            act = np.clip(np.asarray(demo.actions, dtype=np.float32), self.action_space.low, self.action_space.high)
            if act.shape[1] != self.demo_actions.shape[1]:
                raise ValueError(f"demo {k} actions have {act.shape[1]} values, the action space has "
                                 f"{self.demo_actions.shape[1]}")
            observations.append(obs)
            actions.append(self.policy.scale_action(act))
        self.demo_observations = th.as_tensor(np.concatenate(observations), device=self.device)
        self.demo_states = th.as_tensor(np.concatenate([np.asarray(d.observations, dtype=np.float32).reshape(
            d.num_states, -1) for d in demos]), device=self.device)
        self._demo_transitions = None
        self.demo_actions = th.as_tensor(np.concatenate(actions), dtype=th.float32, device=self.device)

    def demo_mse(self) -> float:
        """Mean squared error of the actor on the demos' (scaled) actions."""
        with th.no_grad():
            predictions = th.cat([self.actor(self._structured(self.demo_observations[start:start + 256]))
                                  for start in range(0, len(self.demo_observations), 256)])
            return float(F.mse_loss(predictions, self.demo_actions))

    def _structured(self, flat: th.Tensor) -> Any:
        """Flattened observation rows (demos are kept so) in the observation space's shape (a dict for Dict)."""
        return unflatten_observations(flat, self.observation_space)

    def _augment(self, observations: Any) -> Any:
        """DrQ's random shift of the images in a batch (pixels only)."""
        if not self.pixels or self.augmentation_pad == 0:
            return observations
        if isinstance(observations, dict):
            return {**observations, PIXELS_KEY: random_shift(observations[PIXELS_KEY], self.augmentation_pad)}
        return random_shift(observations, self.augmentation_pad)

    def _reusing_encodings(self) -> Any:
        """Pixels: encode each batch once per update (:meth:`koi_sb3.learner.encoders.DrQEncoder.reuse_outputs`)."""
        if isinstance(self.policy, DrQPolicy):
            return self.policy.encoder.reuse_outputs()
        return contextlib.nullcontext()

    def _bc_actions_at(self, rows: np.ndarray, env_indices: np.ndarray) -> th.Tensor | None:
        """``pi_bc(s)`` of sampled slots for the Q-filter, each slot's computed once (pi_bc is frozen).

        None (computed per batch instead) when the Q-filter is off, or when VecNormalize
        normalises observations with statistics that keep changing.
        """
        if self.bc_weight_mode != "qfilter" or self._vec_normalize_env is not None:
            return None
        assert isinstance(self.replay_buffer, EpisodeRewardReplayBuffer)

        def bc_actions_of(observations: Any) -> np.ndarray:
            with th.no_grad():
                return self.bc_actor(self._observations_tensor(observations)).cpu().numpy()

        return th.as_tensor(self.replay_buffer.cached_actions(rows, env_indices, bc_actions_of), device=self.device)

    def _forget_bc_actions(self) -> None:
        buffer = getattr(self, "replay_buffer", None)
        if isinstance(buffer, EpisodeRewardReplayBuffer):
            buffer.clear_cached_actions()

    def load_replay_buffer(self, path: Any, truncate_last_traj: bool = True) -> None:
        super().load_replay_buffer(path, truncate_last_traj)
        self._forget_bc_actions()  # the stored pi_bc actions may come from another BC actor

    def set_parameters(self, load_path_or_dict: Any, exact_match: bool = True,
                       device: th.device | str = "auto") -> None:
        super().set_parameters(load_path_or_dict, exact_match, device)
        self._forget_bc_actions()

    def _training_batch(self, batch_size: int) -> tuple[ReplayBufferSamples, th.Tensor | None]:
        """An update's batch (replay rows, then ``demo_batch_fraction`` of demo rows; pixels shifted) and its
        ``pi_bc(s)`` for the Q-filter where known."""
        assert isinstance(self.replay_buffer, EpisodeRewardReplayBuffer)
        demo_data = self._demo_batch(batch_size)
        replay_rows = batch_size - (0 if demo_data is None else demo_data.observations.shape[0])
        rows, env_indices = self.replay_buffer.sample_slots(replay_rows)
        replay_data = self.replay_buffer.samples_at(rows, env_indices, env=self._vec_normalize_env)
        bc_actions = self._bc_actions_at(rows, env_indices)
        if demo_data is not None:
            replay_data = concatenate_samples(replay_data, demo_data)
            if bc_actions is not None:
                with th.no_grad():
                    bc_actions = th.cat([bc_actions, self.bc_actor(demo_data.observations)])
        if self.pixels:
            replay_data = replay_data._replace(observations=self._augment(replay_data.observations),
                                               next_observations=self._augment(replay_data.next_observations))
        return replay_data, bc_actions

    def select_actions(self, observations: th.Tensor) -> th.Tensor:
        """The actions ``predict`` takes, ``(B, act_dim)`` in [-1, 1]: the actor's (a subclass may choose)."""
        return self.actor(observations)

    def predict(self, observation: np.ndarray | dict[str, np.ndarray], state: tuple[np.ndarray, ...] | None = None,
                episode_start: np.ndarray | None = None,
                deterministic: bool = False) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3's ``predict``, acting with :meth:`select_actions` (exploration noise, when learning, is added)."""
        policy: Any = self.policy
        # SB3's policy.predict does the observation and action plumbing around `_predict`; an
        # instance attribute shadows the method for this one call.
        policy._predict = lambda observations, deterministic=False: self.select_actions(observations)
        try:
            return policy.predict(observation, state, episode_start, deterministic)
        finally:
            del policy._predict
