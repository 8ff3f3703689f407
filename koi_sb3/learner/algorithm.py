"""KOIDDPG: SB3's DDPG with BC pretraining, a Q-filtered BC regulariser and episode-end OT rewards.

What changes from :class:`stable_baselines3.DDPG`, and why:

* Hyperparameters come from a learner preset (:mod:`koi_sb3.learner.presets`; ``learner="koi"`` by
  default), the same one `koi-sb3 train` builds; any keyword given overrides the preset's value.
* ``train()``: the actor loss becomes ``-(1 - lam) * Q(s, a) + alpha * lam * L_BC`` (ROT / KOI; see
  :meth:`KOIDDPG.actor_loss`); TD3's ``train`` computes the actor loss inline, so it is
  overridden whole, with the critic update unchanged.
* The replay buffer is :class:`koi_sb3.learner.buffers.EpisodeRewardReplayBuffer`: it samples only
  transitions whose OT rewards have arrived, with n-step returns.
* No uniform-random warm-up: the BC policy acts from the first step, as in the public code;
  ``learning_starts`` only delays updates.
* :meth:`KOIDDPG.pretrain_bc` fits the actor to the demos before ``learn``.
* ``proposals`` (:class:`koi_sb3.learner.proposals.BCProposals`, IBRL): the frozen BC policy proposes an
  action beside the actor's when acting, evaluating and bootstrapping, and the critic picks.
* Pixel observations (``"CnnPolicy"`` / ``"MultiInputPolicy"``: :class:`koi_sb3.learner.encoders.DrQPolicy`):
  a frame-once replay buffer (:class:`koi_sb3.learner.pixel_buffer.FrameStackReplayBuffer`), DrQ's
  random shifts of every batch, and OT rewards on the learner's own features
  (``learned_reward``: :class:`koi_sb3.learner.learned_reward.LearnedOTReward`).

Example:
    >>> import gymnasium as gym, numpy as np
    >>> from koi_sb3 import KOIRewardWrapper
    >>> from koi_sb3.demos import Demonstration
    >>> demo = Demonstration(np.zeros((11, 3)) + 0.5, np.zeros((10, 1)))
    >>> env = KOIRewardWrapper(gym.make("Pendulum-v1", max_episode_steps=10), [demo])
    >>> model = KOIDDPG("MlpPolicy", env, demos=[demo], learning_starts=10, batch_size=8, seed=0)
    >>> model.learner_settings["proposals"], model.learning_starts
    ('calibrated', 10)
    >>> _ = model.pretrain_bc(steps=5, batch_size=4)
    >>> _ = model.learn(40)
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any, TypeVar

import numpy as np
import torch as th
from stable_baselines3 import DDPG
from stable_baselines3.common.noise import ActionNoise, NormalActionNoise
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.utils import configure_logger, polyak_update
from torch.nn import functional as F

from koi_sb3.choices import BC_WEIGHT_MODES
from koi_sb3.demos import Demonstration
from koi_sb3.learner.buffers import EpisodeRewardReplayBuffer, discounted_returns
from koi_sb3.learner.demo_transitions import concatenate_samples
from koi_sb3.learner.diagnostics import critic_diagnostics
from koi_sb3.learner.encoders import DrQPolicy, is_pixel_space
from koi_sb3.learner.episode_learning import EpisodeRewardDDPG
from koi_sb3.learner.learned_reward import LearnedOTReward
from koi_sb3.learner.networks import KOIPolicy, policy_kwargs_for
from koi_sb3.learner.precision import autocast, resolve_precision, resolve_torch_threads
from koi_sb3.learner.presets import learner_settings
from koi_sb3.learner.progress import progress_lines
from koi_sb3.learner.proposals import BCProposals
from koi_sb3.ot.episode import REWARD_INFO_KEY

__all__ = ["BC_WEIGHT_MODES", "KOIDDPG", "concatenate_samples", "discounted_returns", "straight_through_clamp"]

SelfKOIDDPG = TypeVar("SelfKOIDDPG", bound="KOIDDPG")

# The SB3 arguments a learner preset sets (None in the constructor: the preset's).
_SB3_SETTINGS = ("learning_rate", "buffer_size", "learning_starts", "batch_size", "tau", "gamma", "train_freq",
                 "gradient_steps", "n_steps", "device")


def straight_through_clamp(actions: th.Tensor, low: float = -1.0, high: float = 1.0) -> th.Tensor:
    """``actions`` clamped to ``[low, high]`` in the forward pass, the identity in the backward pass.

    The public code (DrQ-v2's ``TruncatedNormal.sample``) clamps sampled actions this way, so
    the actor still gets a Q gradient on dimensions that the noise pushed out of range.

    Example:
        >>> x = th.tensor([0.5, 1.5], requires_grad=True)
        >>> y = straight_through_clamp(x); y.sum().backward()
        >>> y.tolist(), x.grad.tolist()
        ([0.5, 1.0], [1.0, 1.0])
    """
    return actions + (actions.clamp(low, high) - actions).detach()


def _batch_size(observations: Any) -> int:
    return int(next(iter(observations.values())).shape[0] if isinstance(observations, dict) else observations.shape[0])


class KOIDDPG(EpisodeRewardDDPG):
    """DDPG for online imitation from a behaviour-cloned start (the paper's learning paradigm).

    Args:
        policy: as in SB3's DDPG (``"MlpPolicy"``, ``"CnnPolicy"``, ``"MultiInputPolicy"``).
        env: as in SB3's DDPG; wrap it in :class:`koi_sb3.KOIRewardWrapper`.
        demos: demonstrations for BC pretraining and the BC regulariser.
        learner: the preset (``"koi"`` or ``"paper"``, :mod:`koi_sb3.learner.presets`) that every hyperparameter
            left at None takes its value from, for this env's kind of observation; ``learner_settings`` holds
            what was resolved, :data:`koi_sb3.learner.presets.LEARNER_SETTINGS` what each setting does.
        success_bonus: added to each step's reward in a successful episode (the paper's LIBERO: 5).
        reward_info_key: the info key the env wrapper puts each episode's rewards under; None when the
            learner computes them (``learned_reward``).
        learned_reward: OT rewards on the learner's own features, for pixels
            (:class:`koi_sb3.learner.learned_reward.LearnedOTReward`).
        policy_kwargs: SB3's, merged over the preset's network (Adam on its fused kernel). The rest: as in SB3's.

    Attributes:
        bc_constant: ``lam`` of ``bc_weight_mode="constant"`` (0.9, the paper's real robot).
        bc_linear_schedule: ``(start, end, env_steps)`` of ``"linear"`` (the paper's linear(1, 0.1, 20000)).
        actor_noise_std: std of the noise on the policy's action in the actor loss (``exploration_std``).
        proposals: the :class:`koi_sb3.learner.proposals.BCProposals` that pick the action that acts.
    """

    policy_aliases = {**DDPG.policy_aliases, "MlpPolicy": KOIPolicy,  # noqa: RUF012 (SB3's convention)
                      "CnnPolicy": DrQPolicy, "MultiInputPolicy": DrQPolicy}
    bc_constant = 0.9
    bc_linear_schedule = (1.0, 0.1, 20_000)
    # Set from the resolved learner settings (koi_sb3.learner.presets), one attribute each.
    bc_weight_mode: str
    bc_alpha: float
    bc_loss_form: str
    bc_batch_size: int
    bc_learning_rate: float
    exploration_std: float
    demo_batch_fraction: float
    precision: str
    diagnostics_every: int
    augmentation_pad: int
    torch_threads: int

    def __init__(  # the learner settings (koi_sb3.learner.presets), then SB3's; None takes the preset's value
        self, policy: str | type, env: GymEnv | str, demos: Sequence[Demonstration] = (), *, learner: str = "koi",
        bc_weight_mode: str | None = None, bc_alpha: float | None = None, bc_loss_form: str | None = None,
        bc_batch_size: int | None = None, bc_learning_rate: float | None = None, exploration_std: float | None = None,
        target_policy_noise: float | None = None, target_noise_clip: float | None = None,
        proposals: str | None = None, critic_layer_norm: bool | None = None, demo_batch_fraction: float | None = None,
        net: str | None = None, net_arch: Sequence[int] | None = None, n_critics: int | None = None,
        precision: str | None = None, diagnostics_every: int | None = None, augmentation_pad: int | None = None,
        torch_threads: int | None = None,
        success_bonus: float = 0.0, reward_info_key: str | None = REWARD_INFO_KEY,
        learned_reward: LearnedOTReward | None = None,
        learning_rate: float | Schedule | None = None, buffer_size: int | None = None,
        learning_starts: int | None = None, batch_size: int | None = None, tau: float | None = None,
        gamma: float | None = None, train_freq: int | tuple[int, str] | None = None,
        gradient_steps: int | None = None, n_steps: int | None = None, action_noise: ActionNoise | None = None,
        policy_kwargs: dict[str, Any] | None = None, tensorboard_log: str | None = None, verbose: int = 0,
        seed: int | None = None,
        device: th.device | str | None = None, _init_setup_model: bool = True,
    ) -> None:
        given = {k: v for k, v in locals().items() if k in _OWN_SETTINGS or k in _SB3_SETTINGS}
        # SB3 also takes a learning-rate schedule, a (frequency, unit) train_freq and a torch.device.
        as_given = {name: given.pop(name) for name, takes in (("learning_rate", callable),
                                                             ("train_freq", lambda v: isinstance(v, tuple)))
                    if takes(given[name])}
        if isinstance(device, th.device):
            given["device"] = str(device)
        settings = {**learner_settings(learner, pixels=_is_pixel_env(env, policy), **given), **as_given}
        if learned_reward is None and reward_info_key is None:
            raise ValueError("`reward_info_key=None` means the learner computes the rewards: pass `learned_reward` "
                             "(koi_sb3.learner.learned_reward.LearnedOTReward), or keep the wrapper's info key")
        if learned_reward is not None:
            if settings["demo_batch_fraction"] > 0:
                raise ValueError("`demo_batch_fraction` > 0 needs the reward wrapper's demo rewards; a learned "
                                 "reward (pixels) has none: set it to 0")
            reward_info_key = None
        super().__init__(
            policy, env, **{name: settings[name] for name in _SB3_SETTINGS if name != "n_steps"},
            action_noise=action_noise, replay_buffer_class=EpisodeRewardReplayBuffer,
            replay_buffer_kwargs={"n_steps": settings["n_steps"], "gamma": settings["gamma"],
                                  "info_key": reward_info_key, "success_bonus": success_bonus},
            policy_kwargs=_network_kwargs(settings, policy_kwargs), tensorboard_log=tensorboard_log,
            verbose=verbose, seed=seed, _init_setup_model=False,
        )
        self.learner, self.learner_settings = learner, settings
        for name in _OWN_SETTINGS:
            setattr(self, name, settings[name])  # `proposals` becomes the component below
        self.actor_noise_std = self.exploration_std
        self._next_diagnostics = self.diagnostics_every
        self.proposals = BCProposals(settings["proposals"])
        self.learned_reward = learned_reward
        self._demo_transitions, self._demo_transitions_scale = None, None
        self._pending_demos = list(demos)
        if _init_setup_model:
            self._setup_model()

    # ---- model set-up, saving -----------------------------------------------------------------

    def _setup_model(self) -> None:
        migrate_saved_learner(self)
        super()._setup_model()
        self.resolved_precision = resolve_precision(self.precision, self.device)
        threads = resolve_torch_threads(self.torch_threads, self.pixels)
        if threads is not None and self.device.type == "cpu":
            th.set_num_threads(threads)
        if self.action_noise is None and self.exploration_std > 0:
            dim = self.demo_actions.shape[1]
            self.action_noise = NormalActionNoise(np.zeros(dim), self.exploration_std * np.ones(dim))
        # The frozen BC actor for the Q-filter and the proposals; a copy of the actor until pretrain_bc runs.
        self.bc_actor = copy.deepcopy(self.actor)
        self.bc_actor.requires_grad_(False)
        self.bc_actor.set_training_mode(False)
        self.proposals.attach(self.buffer_size, self.n_envs)

    # ---- behaviour cloning ----------------------------------------------------------------------

    def pretrain_bc(self, steps: int = 2000, batch_size: int | None = None, learning_rate: float | None = None,
                    progress_bar: bool = False) -> list[float]:
        """Fit the actor to the demos with an MSE loss (the paper's L_BC); returns the loss of every step.

        ``batch_size`` and ``learning_rate`` default to ``bc_batch_size`` and ``bc_learning_rate``. Afterwards
        the actor target and the frozen BC actor are this policy. ``bc/loss`` goes to the logger every 100
        steps (``set_logger``'s, else SB3's for ``verbose``); ``progress_bar``: a rich bar on a terminal, else
        a line every tenth of the steps.
        """
        batch_size = self.bc_batch_size if batch_size is None else batch_size
        learning_rate = self.bc_learning_rate if learning_rate is None else learning_rate
        if len(self.demo_observations) == 0:
            raise ValueError("pretrain_bc needs demonstrations: pass `demos=` or call set_demos() first")
        if steps < 0 or batch_size < 1:
            raise ValueError(f"`steps` must be >= 0 and `batch_size` >= 1, got {steps} and {batch_size}")
        optimizer = th.optim.Adam(self.actor.parameters(), lr=learning_rate, fused=True)
        self.actor.set_training_mode(True)
        if isinstance(self.policy, DrQPolicy):
            self.policy.encoder_trained_by_actor(True)  # the public code's BC trains the encoder too
        if not self._custom_logger:
            self._logger = configure_logger(self.verbose, self.tensorboard_log, "KOIDDPG_bc")
        losses: list[float] = []
        report = progress_lines(steps, "BC pretraining") if progress_bar else None
        iterator: Any = range(steps)
        if progress_bar and report is None:
            from rich.progress import track

            iterator = track(iterator, description="BC pretraining")
        for step in iterator:
            losses.append(self._bc_step(optimizer, batch_size))
            if report is not None:
                report(step + 1, losses[-1])
            if (step + 1) % 100 == 0:
                self.logger.record("bc/loss", float(np.mean(losses[-100:])))
                self.logger.record("bc/step", step + 1)
                self.logger.dump(step + 1)
        self.actor.set_training_mode(False)
        if isinstance(self.policy, DrQPolicy):
            self.policy.encoder_trained_by_actor(False)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.bc_actor.load_state_dict(self.actor.state_dict())
        self._forget_bc_actions()
        if self.learned_reward is not None:
            self.learned_reward.refresh(self.policy, self.num_timesteps)  # the reward features of the BC encoder
        return losses

    def _bc_step(self, optimizer: th.optim.Optimizer, batch_size: int) -> float:
        """One BC gradient step on ``batch_size`` demo rows drawn with replacement; its loss."""
        index = th.randint(len(self.demo_observations), (batch_size,), device=self.device)
        if self.pixels and self.augmentation_pad > 0:  # each draw gets its own random shift
            rows, counts = index, None
        else:  # a row drawn k times goes through the actor once and counts k times
            rows, counts = th.unique(index, return_counts=True)
        with self._autocast():
            predictions = self.actor(self._augment(self._structured(self.demo_observations[rows])))
        squared_errors = (predictions.float() - self.demo_actions[rows]).pow(2)
        loss = squared_errors.mean() if counts is None else squared_errors.mean(dim=1) @ counts.float() / batch_size
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        return loss.item()

    # ---- the actor loss ---------------------------------------------------------------------------

    def _autocast(self) -> Any:
        """bf16 autocast for forward passes when ``resolved_precision`` is bf16 (a no-op context otherwise)."""
        return autocast(self.device, getattr(self, "resolved_precision", "fp32"))

    def _q(self, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """``min`` over the Q heads (the public code's actor and Q-filter use the min), ``(B, 1)``."""
        return th.cat(self.critic(observations, actions), dim=1).min(dim=1, keepdim=True).values.float()

    def _q_of_both(self, observations: Any, first: th.Tensor, second: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """:meth:`_q` at two actions per state, ``((B, 1), (B, 1))``: one critic pass on the stacked ``(2B, ...)``
        batch (when acting, B = 1, the per-layer overhead is most of a pass); two passes for pixels."""
        if self.pixels:
            return self._q(observations, first), self._q(observations, second)
        if isinstance(observations, dict):
            both_observations: Any = {key: th.cat([value, value]) for key, value in observations.items()}
        else:
            both_observations = th.cat([observations, observations])
        values = self._q(both_observations, th.cat([first, second]))
        return values[:len(first)], values[len(first):]

    def bc_weight(self, observations: th.Tensor, q_policy: th.Tensor,
                  bc_actions: th.Tensor | None = None) -> th.Tensor:
        """``lam`` for a batch (see ``bc_weight_mode``); ``q_policy`` is ``Q(s, a)``, ``(B, 1)``.

        ``bc_actions``: ``pi_bc(s)`` if already known (``train`` keeps them in the replay buffer).
        """
        if self.bc_weight_mode == "off" or len(self.demo_observations) == 0:
            return th.zeros((), device=self.device)
        if self.bc_weight_mode == "constant":
            return th.tensor(self.bc_constant, device=self.device)
        if self.bc_weight_mode == "linear":
            start, end, duration = self.bc_linear_schedule
            progress = min(1.0, self.num_timesteps / max(float(duration), 1.0))
            return th.tensor(start + (end - start) * progress, device=self.device)
        with th.no_grad():
            if bc_actions is None:
                bc_actions = self.bc_actor(observations).float()
            q_bc = self._q(observations, bc_actions)
            return (q_bc > q_policy.detach()).float().mean()

    def bc_loss(self, demo_observations: th.Tensor, demo_actions: th.Tensor) -> th.Tensor:
        """The BC term on a demo batch, by ``bc_loss_form``.

        ``"gaussian-nll"`` (public code): ``-log N(a_d; pi(s_d), std^2)`` summed over action
        dims, with the exploration std; ``"norm"`` (the paper's formula): ``||a_d - pi(s_d)||``.
        """
        return self._bc_loss_of(demo_actions - self.actor(self._structured(demo_observations)))

    def _bc_loss_of(self, error: th.Tensor, weights: th.Tensor | None = None) -> th.Tensor:
        if self.bc_loss_form == "norm":
            per_row = th.linalg.vector_norm(error, dim=1)
        else:
            std = max(self.actor_noise_std, 1e-3)
            log_normaliser = float(np.log(std) + 0.5 * np.log(2 * np.pi))
            per_row = (error.pow(2) / (2 * std**2) + log_normaliser).sum(dim=1)
        return per_row.mean() if weights is None else (per_row * weights).sum()

    def actor_loss(self, observations: th.Tensor,
                   bc_actions: th.Tensor | None = None) -> tuple[th.Tensor, dict[str, float]]:
        """``-(1 - lam) Q(s, a) + alpha lam L_BC(s_d, a_d)`` on a replay batch of observations.

        As in the public code, ``a = clip(pi(s) + clip(N(0, std), -0.3, 0.3), -1, 1)`` is a
        sampled action (std = ``actor_noise_std``; 0 gives DDPG's ``a = pi(s)``), and the clip
        is straight-through: the Q gradient reaches ``pi`` where the noise left [-1, 1]; the demo
        batch is as large as the replay batch, drawn with replacement. ``bc_actions``:
        ``pi_bc(s)`` for the Q-filter, if known.
        """
        batch = _batch_size(observations)
        use_bc = self.bc_weight_mode != "off" and self.bc_alpha > 0 and len(self.demo_observations) > 0
        if use_bc:
            # A demo row drawn k times counts k times, but goes through the actor once: a demo of
            # 100 steps costs 100 rows, not 256. One actor forward serves both batches.
            index = th.randint(len(self.demo_observations), (batch,), device=self.device)
            demo_rows, counts = th.unique(index, return_counts=True)
            demo_observations = self._structured(self.demo_observations[demo_rows])
            if self.pixels:  # the replay batch is already encoded (reuse_outputs): only the demo rows are new
                actions, demo_predictions = self.actor(observations).float(), self.actor(demo_observations).float()
            else:
                outputs = self.actor(th.cat([observations, demo_observations])).float()
                actions, demo_predictions = outputs[:batch], outputs[batch:]
        else:
            actions = self.actor(observations).float()
        if self.actor_noise_std > 0:
            noise = (th.randn_like(actions) * self.actor_noise_std).clamp(-0.3, 0.3)
            actions = straight_through_clamp(actions + noise)
        q_policy = self._q(observations, actions)
        lam = self.bc_weight(observations, q_policy, bc_actions)
        loss = -(1.0 - lam) * q_policy.mean()
        stats = {"lambda": float(lam), "q_policy": q_policy.detach().mean().item()}
        if use_bc and float(lam) > 0:
            bc_loss = self._bc_loss_of(self.demo_actions[demo_rows] - demo_predictions, counts / batch)
            loss = loss + self.bc_alpha * lam * bc_loss
            stats["bc_loss"] = bc_loss.item()
        return loss, stats

    # ---- acting and bootstrapping -----------------------------------------------------------------

    def target_actions(self, next_observations: th.Tensor) -> th.Tensor:
        """The critic target's next actions, ``clip(pi_target(s') + clip(N(0, noise), -c, c), -1, 1)``."""
        actions = self.actor_target(next_observations)
        if self.target_policy_noise > 0 and self.target_noise_clip > 0:
            noise = th.randn_like(actions) * self.target_policy_noise
            actions = actions + noise.clamp(-self.target_noise_clip, self.target_noise_clip)
        return actions.clamp(-1.0, 1.0)

    def next_values(self, next_observations: th.Tensor) -> th.Tensor:
        """The bootstrap value ``V(s')``, ``(B, 1)``: the target critic's min over heads at the target's action, or
        with proposals the value of the action that would act (IBRL's target, :meth:`BCProposals.bootstrap`)."""
        q_policy = th.cat(self.critic_target(next_observations, self.target_actions(next_observations)), dim=1)
        values = q_policy.min(dim=1, keepdim=True).values
        if self.proposals.enabled:
            q_bc = th.cat(self.critic_target(next_observations, self.bc_actor(next_observations)), dim=1)
            values = self.proposals.bootstrap(values, q_bc.min(dim=1, keepdim=True).values)
        return values.float()

    def select_actions(self, observations: th.Tensor) -> th.Tensor:
        """The actions ``predict`` takes, ``(B, act_dim)`` in [-1, 1]: ``pi(s)``, or with proposals the one per state
        that :meth:`koi_sb3.learner.proposals.BCProposals.choose` picks of ``pi(s)`` and ``pi_bc(s)``."""
        actions = self.actor(observations)
        if not self.proposals.enabled:
            return actions
        return self.proposals.choose(observations, actions, self.bc_actor(observations), self._q_of_both,
                                     self._episode_num)

    # ---- updates ------------------------------------------------------------------------------------

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        assert isinstance(self.replay_buffer, EpisodeRewardReplayBuffer)
        if self.replay_buffer.num_ready == 0:
            return  # no episode has finished yet: there is no reward to learn from
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        actor_losses: list[float] = []
        critic_losses: list[float] = []
        stats_log: list[dict[str, float]] = []
        for _ in range(gradient_steps):
            with self._reusing_encodings():
                self._update(batch_size, actor_losses, critic_losses, stats_log)
        if self.diagnostics_every and self.num_timesteps >= self._next_diagnostics:
            self._next_diagnostics = (self.num_timesteps // self.diagnostics_every + 1) * self.diagnostics_every
            for key, value in self.diagnostics().items():
                self.logger.record(f"diag/{key}", value)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/critic_loss", np.mean(critic_losses))
        if actor_losses:
            self.logger.record("train/actor_loss", np.mean(actor_losses))
            for key in sorted({key for stats in stats_log for key in stats}):
                self.logger.record(f"train/{key}", np.mean([s[key] for s in stats_log if key in s]))

    def _update(self, batch_size: int, actor_losses: list[float], critic_losses: list[float],
                stats_log: list[dict[str, float]]) -> None:
        """One critic update and, every ``policy_delay`` updates, an actor update and the soft target updates."""
        self._n_updates += 1
        replay_data, bc_actions = self._training_batch(batch_size)
        discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma
        with th.no_grad(), self._autocast():
            next_q_values = self.next_values(replay_data.next_observations)
        with th.no_grad():
            target_q_values = replay_data.rewards + (1 - replay_data.dones) * discounts * next_q_values
        with self._autocast():
            current_q_values = self.critic(replay_data.observations, replay_data.actions)
        critic_loss = th.stack([F.mse_loss(q.float(), target_q_values) for q in current_q_values]).sum()
        critic_losses.append(critic_loss.item())
        self.critic.optimizer.zero_grad()
        critic_loss.backward()
        self.critic.optimizer.step()
        if self._n_updates % self.policy_delay != 0:
            return
        if self.num_timesteps > self.learning_starts:
            # The critic's weights get no gradient from the actor loss (SB3 computes and then
            # discards it); freezing them skips that part of the backward pass.
            self.critic.requires_grad_(False)
            with self._autocast():
                actor_loss, stats = self.actor_loss(replay_data.observations, bc_actions)
            actor_losses.append(actor_loss.item())
            stats_log.append(stats)
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.critic.requires_grad_(True)
            self.actor.optimizer.step()
        polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
        polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)
        polyak_update(self.critic_batch_norm_stats, self.critic_batch_norm_stats_target, 1.0)
        polyak_update(self.actor_batch_norm_stats, self.actor_batch_norm_stats_target, 1.0)

    def diagnostics(self, episodes: int = 10) -> dict[str, float]:
        """What the critic believes against what happened (:func:`koi_sb3.learner.diagnostics.critic_diagnostics`)."""
        return critic_diagnostics(self, episodes)

    # ---- demo rows and pi_bc(s) of replay rows -----------------------------------------------------

    # ---- rollouts ---------------------------------------------------------------------------------

    def _sample_action(self, learning_starts: int, action_noise: ActionNoise | None = None,
                       n_envs: int = 1) -> tuple[np.ndarray, np.ndarray]:
        self.proposals.acting, self.proposals.last_choice = True, None
        try:
            return super()._sample_action(0, action_noise, n_envs)  # the (BC) policy acts from the first step
        finally:
            self.proposals.acting = False

    def _store_transition(self, replay_buffer: Any, buffer_action: np.ndarray, new_obs: Any, reward: np.ndarray,
                          dones: np.ndarray, infos: list[dict[str, Any]]) -> None:
        row = replay_buffer.pos
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        self.proposals.stored(row)
        if self.learned_reward is not None:
            self._reward_finished_episodes(replay_buffer)
        if dones.any():
            self._share_reward_scale()  # the first finished episode has just fixed the run's scale
            if self.proposals.calibrated and self.num_timesteps > self.learning_starts:
                self.proposals.calibrate(self)

    def dump_logs(self) -> None:
        if self.ot_episode_rewards:
            self.logger.record("rollout/ot_reward_mean", float(np.mean(self.ot_episode_rewards)))
            self.logger.record("rollout/chosen_demo_mode", int(np.bincount(list(self.chosen_demos)).argmax()))
        for key, value in self.proposals.record.items():
            self.logger.record(f"proposals/{key}", value)
        super().dump_logs()


# KOIDDPG's own preset settings, kept as attributes of the same name (the SB3 ones are SB3's).
_OWN_SETTINGS = ("bc_weight_mode", "bc_alpha", "bc_loss_form", "bc_batch_size", "bc_learning_rate", "exploration_std",
                 "target_policy_noise", "target_noise_clip", "proposals", "critic_layer_norm", "demo_batch_fraction",
                 "net", "net_arch", "n_critics", "precision", "diagnostics_every", "augmentation_pad", "torch_threads")


def _network_kwargs(settings: dict[str, Any], policy_kwargs: dict[str, Any] | None) -> dict[str, Any]:
    """SB3 ``policy_kwargs``: the preset's network with the given ones over it, Adam on its fused kernel (the same
    update, 2.5x to 5x faster on a CPU) unless they name another optimizer."""
    network = policy_kwargs_for(settings["net"], settings["net_arch"], settings["n_critics"],
                                critic_layer_norm=settings["critic_layer_norm"])
    kwargs = {**network, **(policy_kwargs or {})}
    if kwargs.get("optimizer_class", th.optim.Adam) is th.optim.Adam:
        kwargs["optimizer_kwargs"] = {"fused": True, **kwargs.get("optimizer_kwargs", {})}
    return kwargs


def _is_pixel_env(env: GymEnv | str, policy: str | type) -> bool:
    """Whether the learner sees pixels: the env's observations (or, for an env id, the policy's name)."""
    space = getattr(env, "observation_space", None)
    return is_pixel_space(space) if space is not None else policy in ("CnnPolicy", "MultiInputPolicy")


def migrate_saved_learner(model: KOIDDPG) -> None:
    """A ``model`` loaded from a file saved before proposals were one component (``bc_proposals`` and its margin
    settings) gets the same proposals and margin, and the preset's values for settings it did not have."""
    saved = model.__dict__
    if "bc_proposals" not in saved:
        return
    margin = saved.pop("proposal_margin", 0.0)
    if not saved.pop("bc_proposals"):
        mode = "off"
    elif margin != "calibrated":
        mode = "ibrl"
    else:
        mode = "calibrated" if saved.get("margin_probes") == "pure" else "calibrated-mixed"
    model.proposals = BCProposals(mode)  # type: ignore[arg-type]
    model.proposals.margin = float(saved.get("margin", 0.0 if margin == "calibrated" else margin))
    model.proposals.record = dict(saved.get("margin_record", {}))
    defaults = learner_settings(getattr(model, "learner", "koi"))
    for name in _OWN_SETTINGS:
        if name not in saved:
            setattr(model, name, defaults[name])
