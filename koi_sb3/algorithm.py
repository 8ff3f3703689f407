"""KOIDDPG: SB3's DDPG with BC pretraining, a Q-filtered BC regulariser and episode-end OT rewards.

What changes from :class:`stable_baselines3.DDPG`, and why:

* ``train()``: the actor loss becomes
  ``-(1 - lam) * Q(s, a) + alpha * lam * L_BC`` (ROT / KOI; see :meth:`KOIDDPG.actor_loss`);
  TD3's ``train`` computes the actor loss inline, so it is overridden whole,
  with the critic update unchanged.
* The replay buffer is :class:`koi_sb3.buffers.EpisodeRewardReplayBuffer`: it
  samples only transitions whose OT rewards have arrived, with n-step returns.
* ``_sample_action``: no uniform-random warm-up by default (the BC policy acts
  from the first step, as in the public code); ``learning_starts`` only delays updates.
* :meth:`KOIDDPG.pretrain_bc` fits the actor to the demos before ``learn``.
* ``bc_proposals`` (IBRL, not in the paper): the frozen BC policy proposes an action
  beside the actor's when acting, evaluating and bootstrapping, and the critic picks.
* Pixel observations (``"CnnPolicy"`` / ``"MultiInputPolicy"``: :class:`koi_sb3.encoders.DrQPolicy`):
  a frame-once replay buffer (:class:`koi_sb3.pixel_buffer.FrameStackReplayBuffer`), DrQ's
  random shifts of every batch, and OT rewards on the learner's own features
  (``learned_reward``: :class:`koi_sb3.learned_rewards.LearnedOTReward`).

Example:
    >>> import gymnasium as gym, numpy as np
    >>> from koi_sb3 import KOIRewardWrapper
    >>> from koi_sb3.demos import Demonstration
    >>> demo = Demonstration(np.zeros((11, 3)) + 0.5, np.zeros((10, 1)))
    >>> env = KOIRewardWrapper(gym.make("Pendulum-v1", max_episode_steps=10), [demo])
    >>> model = KOIDDPG("MlpPolicy", env, demos=[demo], learning_starts=10, batch_size=8, seed=0)
    >>> _ = model.pretrain_bc(steps=5, batch_size=4)
    >>> _ = model.learn(40)
"""

from __future__ import annotations

import contextlib
import copy
import functools
from collections import deque
from collections.abc import Sequence
from typing import Any, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import DDPG
from stable_baselines3.common.noise import ActionNoise, NormalActionNoise
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, ReplayBufferSamples, Schedule
from stable_baselines3.common.utils import configure_logger, obs_as_tensor, polyak_update
from torch.nn import functional as F

from koi_sb3.buffers import EpisodeRewardReplayBuffer, discounted_returns
from koi_sb3.choices import (
    BC_LOSS_FORMS,
    BC_WEIGHT_MODES,
    CONSERVATIVE_FORMS,
    MARGIN_FLOORS,
    MARGIN_PROBES,
    PRECISIONS,
    BCLossForm,
    BCWeightMode,
    ConservativeForm,
    MarginFloor,
    MarginProbes,
    Precision,
    check_choice,
)
from koi_sb3.demos import Demonstration
from koi_sb3.encoders import DrQPolicy, is_pixel_space
from koi_sb3.episode_rewards import REWARD_INFO_KEY, EpisodeRewards
from koi_sb3.learned_rewards import LearnedOTReward, unflatten_observations
from koi_sb3.networks import KOIPolicy
from koi_sb3.pixel_buffer import FrameStackReplayBuffer
from koi_sb3.pixels import PIXELS_KEY, random_shift
from koi_sb3.precision import autocast, resolve_precision, resolve_torch_threads

__all__ = ["BC_WEIGHT_MODES", "KOIDDPG", "concatenate_samples", "discounted_returns", "straight_through_clamp"]

SelfKOIDDPG = TypeVar("SelfKOIDDPG", bound="KOIDDPG")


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


def concatenate_samples(first: ReplayBufferSamples, second: ReplayBufferSamples) -> ReplayBufferSamples:
    """Two batches of transitions as one, row-wise (fields that are None in either stay None)."""
    fields: Any = (None if a is None or b is None else th.cat([a, b]) for a, b in zip(first, second, strict=True))
    return ReplayBufferSamples(*fields)


def _progress_lines(total: int, what: str) -> Any:
    """Off a terminal, ``report(step, loss)`` that prints a line at every tenth of ``total`` steps; None on one
    (a rich progress bar is drawn there instead)."""
    import sys
    import time

    from rich.console import Console

    if Console().is_terminal:
        return None
    start, every = time.monotonic(), max(total // 10, 1)

    def report(step: int, loss: float) -> None:
        if step % every == 0 or step == total:
            print(f"{what}: {step}/{total} steps, loss {loss:.4g}, {time.monotonic() - start:.0f} s", flush=True,
                  file=sys.stdout)
    return report


def _batch_size(observations: Any) -> int:
    return int(next(iter(observations.values())).shape[0] if isinstance(observations, dict) else observations.shape[0])


class KOIDDPG(DDPG):
    """DDPG for online imitation from a behaviour-cloned start (the paper's learning paradigm).

    Args:
        policy, env: as in SB3's DDPG; wrap the env in :class:`koi_sb3.KOIRewardWrapper`.
        demos: demonstrations for BC pretraining and the BC regulariser.
        bc_weight_mode: how ``lam`` is chosen: ``"qfilter"`` (the paper: batch fraction
            where ``Q(s, pi_bc(s)) > Q(s, pi(s))``), ``"constant"`` (``bc_constant``; the
            paper's real robot used 0.9), ``"linear"`` (``bc_linear_schedule``), ``"off"``
            (plain DDPG actor loss from the BC start: the public code's default).
        bc_alpha: weight of the BC term (0.03).
        bc_loss_form: ``"gaussian-nll"`` (the public ROT/KOI code: the Gaussian negative
            log-likelihood of the demo action under the policy with the exploration std,
            about ``||a_d - pi(s_d)||^2 / (2 * 0.1^2)``) or ``"norm"`` (the paper's
            ``||a_d - pi(s_d)||``, some 50x weaker near the demo).
        bc_constant: ``lam`` for ``"constant"``.
        bc_linear_schedule: ``(start, end, env_steps)`` for ``"linear"``: ``lam`` goes from
            ``start`` to ``end`` over that many env steps (the paper's linear(1, 0.1, 20000)).
        exploration_std: std of the Gaussian exploration noise on [-1, 1] actions (0.1).
        actor_noise_std: std of the noise on the policy's action inside the actor loss and
            the Q-filter (the public code samples it); ``exploration_std`` when None.
        random_warmup: take uniform random actions before ``learning_starts`` (SB3's
            default behaviour); False lets the (BC) policy act from the start.
        critic_warmup_steps: env steps after ``learning_starts`` during which only the critic
            is updated, so that the Q-filter compares values the critic has learned rather
            than a random critic's (not in the paper; 0 updates both from the start).
        conservative_weight: ``w`` of a CQL-style term ``w * mean(Q_k(s, pi(s)) - Q_k(s, a))`` added to
            the critic loss for every head ``k`` (``a``: the replay batch's actions; ``pi(s)`` held
            fixed): Q is pushed down at the actor's own actions and up at the actions taken (the
            two cancel where they coincide), so the critic rates an action of the actor's that the
            data has not shown good below the actions it has seen (Kumar et al. 2020; not in the
            public code; 0 turns it off).
        conservative_form: ``"cql"`` (the term above) or ``"cal-ql"`` (Nakamoto et al. 2023: ``Q_k(s, pi(s))``
            is replaced by ``max(Q_k(s, pi(s)), G(s))``, ``G(s)`` the discounted return the data got from
            ``s`` to its episode's end, so Q at the actor's actions is pushed down only as far as the
            returns the data has seen, and the critic's values stay on the returns' scale).
        noiseless_episode_every: every k-th training episode is played without exploration noise, so
            that the replay data holds what the deterministic (evaluated) policy does, including the
            states it alone reaches (not in the public code; 0: every episode has noise).
        return_gate: gate the actor on the returns its own episodes got (not in the public code; needs
            ``bc_proposals`` and ``noiseless_episode_every``; 0 turns it off). The noiseless episodes
            before ``learning_starts`` are the BC policy's (the actor is still BC's copy); their mean OT
            return is BC's reference. From ``learning_starts`` on, every noiseless episode plays the
            proposals policy (the candidate), and the gate is open while the mean OT return of its last
            ``return_gate`` such episodes exceeds BC's reference by ``return_gate_z`` standard errors of
            the difference of the two means (0: by nothing). While it is closed, the noisy
            training episodes and ``predict`` (evaluation) act with the BC policy: the critic decides
            between the two actions only once the actor's choices have earned BC's return on the
            reward the learner optimises, so a critic that overrates the actor takes the evaluated
            policy below BC only as long as a window's mean return misjudges the actor (on
            drawer-close five probes often did: docs/benchmarks.md, "A gate on measured returns").
        target_policy_noise, target_noise_clip: the critic target's next action is
            ``clip(pi_target(s') + clip(N(0, noise), -clip, clip), -1, 1)`` (target-policy
            smoothing; the public code's 0.1 and 0.3; SB3's DDPG turns it off with clip 0).
        diagnostics_every: env steps between the ``diag/*`` records (see :meth:`diagnostics`);
            0 turns them off.
        demo_batch_fraction: share of every update's batch drawn from the demos' own
            transitions, rewarded as the OT reward gives a demo against itself (RLPD's
            symmetric sampling; not in the public code, which has 0). Needs the env's
            :meth:`koi_sb3.KOIRewardWrapper.demo_rewards`.
        bc_on_replay: add to the BC term the same loss toward the frozen BC policy's action
            ``pi_bc(s)`` on the replay batch's states, so that ``lam`` holds the actor near BC
            where it actually goes, not only on the demo's states (not in the public code; under
            random task variations most visited states are far from the demo's).
        bc_proposals: act, evaluate (``predict``) and bootstrap with whichever of ``pi(s)`` and
            the frozen BC policy's ``pi_bc(s)`` the critic rates higher (IBRL, Hu et al. 2023;
            not in the public code). The BC policy stays available where the critic does not
            (yet) rate the actor above it, so an actor that drifts from BC on states the
            critic cannot rank does not take the episode with it.
        proposal_margin: how far ``Q(s, pi(s))`` must exceed ``Q(s, pi_bc(s))`` before the actor's
            proposal is taken, when acting, evaluating and in the bootstrap target (``bc_proposals``
            only; not in IBRL or the public code). A number is a fixed margin (0: IBRL's rule);
            ``"calibrated"`` measures it: after each finished episode, over the executed steps of the
            last ``proposal_margin_episodes`` episodes, the critic's excess of ``Q(s, a)`` over the
            return those steps got (``G_t`` plus the discounted value of the episode's last state) on
            the steps where the actor's proposal acted, minus the same on the steps where BC's did (steps
            where the two proposals were the same, as before the actor's first update, count for neither),
            floored at 0: how much more the critic has been shown to overrate the actor's choices
            than BC's (:meth:`calibrate_proposal_margin`).
        proposal_margin_episodes: the window of that measurement, in episodes (at most 20, the
            replay buffer's record of recent episodes).
        margin_floor: with ``"calibrated"``, ``"bc-gap"`` keeps the margin at least the critic's mean
            overrating of BC's own executed steps (``gap_bc``, floored at 0): while the critic is that
            wrong about the actions it has seen the outcome of, a smaller difference between its values
            of the two proposals is within its error ("none": the excess alone; not in IBRL or the
            public code).
        margin_probe_every: with ``"calibrated"``, every k-th training episode acts with IBRL's rule
            (no margin), so that the actor's choices keep being measured while the margin would
            shut them out (0: never; without such episodes a margin that has shut the actor out
            keeps its last value for the rest of the run, measured on drawer-close; ``margin_probes`` says
            what the probes play).
        margin_probes: with ``"calibrated"``, what those probe episodes are. ``"ibrl"``: IBRL's rule, and the
            margin is measured on the executed steps of every episode in the window. ``"pure"``: one proposal
            plays the whole episode, the actor's and BC's in turn, and the margin is measured on those
            episodes alone, so each step's return is that of the policy that chose its action (in a mixed
            episode a BC step's return includes the actor's later steps, which spreads the actor's excess
            over both kinds of step; docs/benchmarks.md, "The early door-open dip"). Not in IBRL or the
            public code.
        precision: ``"fp32"``, ``"bf16"`` (autocast of the actor's and critic's forward passes in
            updates and BC pretraining; weights, optimiser state, targets, losses and the Q-filter
            comparison stay fp32) or ``"auto"`` (bf16 only where the device has native bf16: see
            :mod:`koi_sb3.precision`); ``resolved_precision`` says which one runs.
        torch_threads: torch's CPU threads, set (process-wide) when the model is built or loaded on a CPU: 0
            (auto) gives one thread for state observations, whose small networks run fastest on one and
            many times slower on two beside a busy core, and keeps torch's default for pixels; a count sets it;
            None leaves torch's setting alone (:func:`koi_sb3.precision.resolve_torch_threads`).
        success_bonus: added to each step's reward in a successful episode.
        reward_scale_episodes, reward_scale_target: with k > 1, the run's OT reward scale is
            ``reward_scale_target / median |OT sum|`` of its first k episodes (1: the first episode
            alone sets it, the public code's rule, which is a draw from one noisy episode:
            docs/benchmarks.md, "The reward scale"). Let ``learning_starts`` cover the k episodes.
            ``reward_scale_target`` should be the wrapper's target (``RewardScaler``'s, 10).
            Not in the public code.
        reward_info_key: the info key with the episode's rewards (see the buffer); None
            lets the learner write rewards itself (``learned_reward``).
        learned_reward: OT rewards on the learner's own features, computed when each episode
            ends (pixels; :class:`koi_sb3.learned_rewards.LearnedOTReward`); the env then needs
            no reward wrapper, and ``reward_info_key`` is ignored.
        augmentation_pad: DrQ's random shift (pixels) of every batch's observations and next
            observations, and of BC's demo batches; 0 turns it off. Ignored for state observations.
        n_steps: n-step returns (3); ``model.n_steps``, computed by the replay buffer.
        Other arguments: as in SB3's DDPG, with the paper's defaults (lr 1e-4, buffer
        150000, batch 256, tau 0.01, gamma 0.99, an update every 2 env steps).
        ``policy_kwargs`` defaults to two 256-unit layers (about 5x faster on a CPU than
        the paper's 1024) and two Q heads with a min target (the public code); pass
        ``{"net_arch": [1024, 1024]}`` for the paper's size. Adam runs its fused kernel
        (``optimizer_kwargs={"fused": True}``) unless ``policy_kwargs`` names another optimizer.
    """

    policy_aliases = {**DDPG.policy_aliases, "MlpPolicy": KOIPolicy,  # noqa: RUF012 (SB3's convention)
                      "CnnPolicy": DrQPolicy, "MultiInputPolicy": DrQPolicy}

    def __init__(
        self,
        policy: str | type,
        env: GymEnv | str,
        demos: Sequence[Demonstration] = (),
        *,
        bc_weight_mode: BCWeightMode = "qfilter",
        bc_alpha: float = 0.03,
        bc_constant: float = 0.9,
        bc_linear_schedule: tuple[float, float, int] = (1.0, 0.1, 20_000),
        bc_loss_form: BCLossForm = "gaussian-nll",
        exploration_std: float = 0.1,
        actor_noise_std: float | None = None,
        random_warmup: bool = False,
        critic_warmup_steps: int = 0,
        conservative_weight: float = 0.0,
        conservative_form: ConservativeForm = "cql",
        noiseless_episode_every: int = 0,
        return_gate: int = 0,
        return_gate_z: float = 1.0,
        target_policy_noise: float = 0.1,
        target_noise_clip: float = 0.3,
        diagnostics_every: int = 5000,
        demo_batch_fraction: float = 0.0,
        bc_on_replay: bool = False,
        bc_proposals: bool = False,
        proposal_margin: float | str = 0.0,
        proposal_margin_episodes: int = 20,
        margin_probe_every: int = 4,
        margin_floor: MarginFloor = "none",
        margin_probes: MarginProbes = "ibrl",
        precision: Precision = "fp32",
        torch_threads: int | None = 0,
        success_bonus: float = 0.0,
        reward_scale_episodes: int = 1,
        reward_scale_target: float = 10.0,
        reward_info_key: str | None = REWARD_INFO_KEY,
        learned_reward: LearnedOTReward | None = None,
        augmentation_pad: int = 4,
        learning_rate: float | Schedule = 1e-4,
        buffer_size: int = 150_000,
        learning_starts: int = 1000,
        batch_size: int = 256,
        tau: float = 0.01,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 2,
        gradient_steps: int = 1,
        n_steps: int = 3,
        action_noise: ActionNoise | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        check_choice("bc_weight_mode", bc_weight_mode, BC_WEIGHT_MODES)
        if bc_alpha < 0:
            raise ValueError(f"`bc_alpha` must be >= 0, got {bc_alpha}")
        if not 0.0 <= bc_constant <= 1.0:
            raise ValueError(f"`bc_constant` must be in [0, 1], got {bc_constant}")
        check_choice("bc_loss_form", bc_loss_form, BC_LOSS_FORMS)
        if critic_warmup_steps < 0:
            raise ValueError(f"`critic_warmup_steps` must be >= 0, got {critic_warmup_steps}")
        if exploration_std < 0:
            raise ValueError(f"`exploration_std` must be >= 0, got {exploration_std}")
        check_choice("conservative_form", conservative_form, CONSERVATIVE_FORMS)
        if noiseless_episode_every < 0:
            raise ValueError(f"`noiseless_episode_every` must be >= 0, got {noiseless_episode_every}")
        if return_gate < 0:
            raise ValueError(f"`return_gate` must be >= 0, got {return_gate}")
        if return_gate and not (bc_proposals and noiseless_episode_every):
            raise ValueError(f"`return_gate={return_gate}` compares the noiseless episodes of the proposals policy "
                             "with BC's: it needs `bc_proposals=True` and `noiseless_episode_every` > 0, got "
                             f"{bc_proposals} and {noiseless_episode_every}")
        if return_gate_z < 0:
            raise ValueError(f"`return_gate_z` must be >= 0, got {return_gate_z}")
        if return_gate and random_warmup:
            raise ValueError("`return_gate` takes BC's reference from the episodes before `learning_starts`; with "
                             "`random_warmup=True` those act at random: set `random_warmup=False`")
        if conservative_weight < 0:
            raise ValueError(f"`conservative_weight` must be >= 0, got {conservative_weight}")
        calibrated = proposal_margin == "calibrated"
        if not calibrated and (isinstance(proposal_margin, str | bool) or not proposal_margin >= 0):
            raise ValueError(f"`proposal_margin` takes a number >= 0 or 'calibrated', got {proposal_margin!r}")
        if (calibrated or proposal_margin) and not bc_proposals:
            raise ValueError(f"`proposal_margin={proposal_margin!r}` is a margin between the actor's and BC's "
                             "proposals: it needs `bc_proposals=True`")
        check_choice("margin_floor", margin_floor, MARGIN_FLOORS)
        if margin_floor != "none" and not calibrated:
            raise ValueError(f"`margin_floor={margin_floor!r}` floors the calibrated margin: it needs "
                             f"proposal_margin='calibrated', got {proposal_margin!r}")
        if margin_probe_every < 0:
            raise ValueError(f"`margin_probe_every` must be >= 0, got {margin_probe_every}")
        check_choice("margin_probes", margin_probes, MARGIN_PROBES)
        if margin_probes == "pure" and not (calibrated and margin_probe_every):
            raise ValueError("`margin_probes='pure'` measures the calibrated margin on its probe episodes: it needs "
                             f"proposal_margin='calibrated' and margin_probe_every >= 1, got {proposal_margin!r} "
                             f"and {margin_probe_every}")
        if not 1 <= proposal_margin_episodes <= 20:
            raise ValueError(f"`proposal_margin_episodes` must be in [1, 20] (the buffer keeps the last 20 "
                             f"episodes), got {proposal_margin_episodes}")
        if target_policy_noise < 0 or target_noise_clip < 0:
            raise ValueError(f"`target_policy_noise` and `target_noise_clip` must be >= 0, got "
                             f"{target_policy_noise} and {target_noise_clip}")
        if not 0.0 <= demo_batch_fraction < 1.0:
            raise ValueError(f"`demo_batch_fraction` must be in [0, 1), got {demo_batch_fraction}")
        check_choice("precision", precision, PRECISIONS)
        if diagnostics_every < 0:
            raise ValueError(f"`diagnostics_every` must be >= 0, got {diagnostics_every}")
        if augmentation_pad < 0:
            raise ValueError(f"`augmentation_pad` must be >= 0, got {augmentation_pad}")
        if learned_reward is None and reward_info_key is None:
            raise ValueError("`reward_info_key=None` means the learner computes the rewards: pass `learned_reward` "
                             "(koi_sb3.learned_rewards.LearnedOTReward), or keep the wrapper's info key")
        if learned_reward is not None:
            if demo_batch_fraction > 0:
                raise ValueError("`demo_batch_fraction` > 0 needs the reward wrapper's demo rewards; a learned "
                                 "reward (pixels) has none: set it to 0")
            reward_info_key = None
        if reward_scale_episodes < 1:
            raise ValueError(f"`reward_scale_episodes` must be >= 1, got {reward_scale_episodes}")
        if reward_scale_episodes > 1 and learned_reward is not None:
            raise ValueError("`reward_scale_episodes` > 1 rescales the reward wrapper's episodes in the buffer; a "
                             "learned reward (pixels) fixes its scale on its first episode: leave it at 1")
        buffer_kwargs: dict[str, Any] = {"n_steps": n_steps, "gamma": gamma, "info_key": reward_info_key,
                                         "success_bonus": success_bonus}
        if reward_scale_episodes > 1:
            buffer_kwargs |= {"scale_episodes": reward_scale_episodes, "scale_target": reward_scale_target}
        policy_kwargs = {"net_arch": [256, 256], "n_critics": 2, **(policy_kwargs or {})}
        if policy_kwargs.get("optimizer_class", th.optim.Adam) is th.optim.Adam:
            # Adam's fused kernel: the same update, 2.5x (256-unit layers) to 5x (1024) faster on a CPU.
            policy_kwargs["optimizer_kwargs"] = {"fused": True, **policy_kwargs.get("optimizer_kwargs", {})}
        super().__init__(
            policy, env, learning_rate=learning_rate, buffer_size=buffer_size, learning_starts=learning_starts,
            batch_size=batch_size, tau=tau, gamma=gamma, train_freq=train_freq, gradient_steps=gradient_steps,
            action_noise=action_noise, replay_buffer_class=EpisodeRewardReplayBuffer,
            replay_buffer_kwargs=buffer_kwargs,
            policy_kwargs=policy_kwargs, tensorboard_log=tensorboard_log, verbose=verbose, seed=seed,
            device=device, _init_setup_model=False,
        )
        self.bc_weight_mode = bc_weight_mode
        self.bc_alpha = bc_alpha
        self.bc_constant = bc_constant
        self.bc_linear_schedule = tuple(bc_linear_schedule)
        self.bc_loss_form = bc_loss_form
        self.exploration_std = exploration_std
        self.actor_noise_std = exploration_std if actor_noise_std is None else actor_noise_std
        self.random_warmup = random_warmup
        self.critic_warmup_steps = critic_warmup_steps
        self.conservative_weight = conservative_weight
        self.conservative_form = conservative_form
        self.noiseless_episode_every = noiseless_episode_every
        self.return_gate = return_gate
        self.return_gate_z = return_gate_z
        self.gate_bc_returns: list[float] = []
        self.gate_candidate_returns: deque[float] = deque(maxlen=max(return_gate, 1))
        self._probing = False
        # DDPG's __init__ sets both to 0 (no smoothing); TD3's train() reads them.
        self.target_policy_noise = target_policy_noise
        self.target_noise_clip = target_noise_clip
        self.diagnostics_every = diagnostics_every
        self._next_diagnostics = diagnostics_every
        self.demo_batch_fraction = demo_batch_fraction
        self.bc_on_replay = bc_on_replay
        self.bc_proposals = bc_proposals
        self.proposal_margin = proposal_margin
        self.proposal_margin_episodes = proposal_margin_episodes
        self.margin_probe_every = margin_probe_every
        self.margin_floor = margin_floor
        self.margin_probes = margin_probes
        # The margin in use (a measured one starts at IBRL's 0) and what the last calibration saw.
        self.margin = 0.0 if calibrated else float(proposal_margin)
        self.margin_record: dict[str, float] = {}
        # (n_envs,) int8 while acting: 1 where BC's proposal acted, 0 the actor's, -1 where the two were the same
        self._last_choice: np.ndarray | None = None
        self._acting = False
        self.precision = precision
        self.torch_threads = torch_threads
        self.learned_reward = learned_reward
        self.augmentation_pad = augmentation_pad
        self._demo_transitions: ReplayBufferSamples | None = None
        self._demo_transitions_scale: float | None = None
        self._pending_demos = list(demos)
        if _init_setup_model:
            self._setup_model()

    # ---- model set-up, saving -----------------------------------------------------------------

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
        self.resolved_precision = resolve_precision(self.precision, self.device)
        threads = resolve_torch_threads(getattr(self, "torch_threads", 0), self.pixels)
        if threads is not None and self.device.type == "cpu":
            th.set_num_threads(threads)
        if not isinstance(self.action_space, spaces.Box):
            raise ValueError(f"KOIDDPG needs a Box action space, got {self.action_space}")
        if getattr(self, "return_gate", 0) and self.n_envs != 1:
            raise ValueError(f"`return_gate` counts one env's episodes; got {self.n_envs} envs: use one")
        if self.action_noise is None and self.exploration_std > 0:
            dim = int(np.prod(self.action_space.shape))
            self.action_noise = NormalActionNoise(np.zeros(dim), self.exploration_std * np.ones(dim))
        # The frozen BC actor for the Q-filter; a copy of the actor until pretrain_bc runs.
        self.bc_actor = copy.deepcopy(self.actor)
        self.bc_actor.requires_grad_(False)
        self.bc_actor.set_training_mode(False)
        obs_dim = spaces.flatdim(self.observation_space)
        act_dim = int(np.prod(self.action_space.shape))
        self.demo_observations = th.zeros((0, obs_dim), device=self.device)
        self.demo_states = th.zeros((0, obs_dim), device=self.device)  # every state, the last ones too
        self.demo_actions = th.zeros((0, act_dim), device=self.device)
        # Per replay slot: 1 where BC's proposal acted, 0 the actor's, 3 and 2 the same in a pure margin probe
        # (``margin_probes="pure"``), -1 no choice or unknown (the calibrated
        # margin's; like the buffer's other per-slot records it is not saved with the model, and a resumed run
        # refills it).
        self.bc_chosen = np.full((self.buffer_size, self.n_envs), -1, dtype=np.int8)
        self.ot_episode_rewards: deque[float] = deque(maxlen=100)
        self.chosen_demos: deque[int] = deque(maxlen=100)
        pending = getattr(self, "_pending_demos", [])
        if pending:
            self.set_demos(pending)
        self._pending_demos = []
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

    def _excluded_save_params(self) -> list[str]:
        # Demos and the BC actor travel as torch state (below), never inside the pickled data.
        return [*super()._excluded_save_params(), "bc_actor", "demo_observations", "demo_actions", "demo_states",
                "learned_reward",
                "_pending_demos", "ot_episode_rewards", "chosen_demos", "_demo_transitions", "bc_chosen",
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

    # ---- behaviour cloning ----------------------------------------------------------------------

    def pretrain_bc(self, steps: int = 2000, batch_size: int = 256, learning_rate: float = 1e-4,
                    progress_bar: bool = False) -> list[float]:
        """Fit the actor to the demos with an MSE loss (the paper's L_BC).

        Afterwards the actor target equals the actor and the frozen BC actor (used by the
        Q-filter) is this policy. Returns the loss of every step. The loss goes to the logger as
        ``bc/loss`` every 100 steps: the one given with ``set_logger``, else SB3's own for the
        model's ``verbose`` and ``tensorboard_log`` (``verbose=1`` prints it). ``progress_bar``: a
        rich progress bar on a terminal; elsewhere (a log file, CI) a line every tenth of the steps.
        """
        if len(self.demo_observations) == 0:
            raise ValueError("pretrain_bc needs demonstrations: pass `demos=` or call set_demos() first")
        if steps < 0 or batch_size < 1:
            raise ValueError(f"`steps` must be >= 0 and `batch_size` >= 1, got {steps} and {batch_size}")
        optimizer = th.optim.Adam(self.actor.parameters(), lr=learning_rate, fused=True)
        self.actor.set_training_mode(True)
        if isinstance(self.policy, DrQPolicy):
            self.policy.encoder_trained_by_actor(True)  # the public code's BC trains the encoder too
        losses: list[float] = []
        augmented = self.pixels and self.augmentation_pad > 0
        if not self._custom_logger:
            self._logger = configure_logger(self.verbose, self.tensorboard_log, "KOIDDPG_bc")
        iterator: Any = range(steps)
        report = _progress_lines(steps, "BC pretraining") if progress_bar else None
        if progress_bar and report is None:
            from rich.progress import track

            iterator = track(iterator, description="BC pretraining")
        for step in iterator:
            index = th.randint(len(self.demo_observations), (batch_size,), device=self.device)
            if augmented:  # each draw gets its own random shift
                rows, counts = index, None
            else:  # a row drawn k times goes through the actor once and counts k times
                rows, counts = th.unique(index, return_counts=True)
            with self._autocast():
                predictions = self.actor(self._augment(self._structured(self.demo_observations[rows])))
            squared_errors = (predictions.float() - self.demo_actions[rows]).pow(2)
            if counts is None:
                loss = squared_errors.mean()
            else:
                loss = squared_errors.mean(dim=1) @ counts.float() / batch_size
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses.append(loss.item())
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

    def demo_mse(self) -> float:
        """Mean squared error of the actor on the demos' (scaled) actions."""
        with th.no_grad():
            predictions = th.cat([self.actor(self._structured(self.demo_observations[start:start + 256]))
                                  for start in range(0, len(self.demo_observations), 256)])
            return float(F.mse_loss(predictions, self.demo_actions))

    # ---- the actor loss ---------------------------------------------------------------------------

    def _autocast(self) -> Any:
        """bf16 autocast for forward passes when ``resolved_precision`` is bf16 (a no-op context otherwise)."""
        return autocast(self.device, getattr(self, "resolved_precision", "fp32"))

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

    def _q(self, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """``min`` over the Q heads (the public code's actor and Q-filter use the min), ``(B, 1)``."""
        return th.cat(self.critic(observations, actions), dim=1).min(dim=1, keepdim=True).values.float()

    def _q_of_both(self, observations: Any, first: th.Tensor, second: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """:meth:`_q` at two actions for each state, ``((B, 1), (B, 1))``, in one critic pass.

        The two batches go through the critic stacked, ``(2B, ...)``: when acting (B = 1) the per-layer
        overhead is most of a pass (docs/benchmarks.md, "A cheaper BC step and action"). Pixels keep
        two passes (the encoder's memo is per batch).

        Example (usage, not run as a doctest)::

                q_bc, q_pi = model._q_of_both(obs, bc_actions, pi_actions)
        """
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
        policy_means = actions
        if self.actor_noise_std > 0:
            noise = (th.randn_like(actions) * self.actor_noise_std).clamp(-0.3, 0.3)
            actions = straight_through_clamp(actions + noise)
        q_policy = self._q(observations, actions)
        if use_bc and self.bc_on_replay and bc_actions is None:
            with th.no_grad():
                bc_actions = self.bc_actor(observations).float()
        lam = self.bc_weight(observations, q_policy, bc_actions)
        loss = -(1.0 - lam) * q_policy.mean()
        stats = {"lambda": float(lam), "q_policy": q_policy.detach().mean().item()}
        if use_bc and float(lam) > 0:
            bc_loss = self._bc_loss_of(self.demo_actions[demo_rows] - demo_predictions, counts / batch)
            if self.bc_on_replay:
                assert bc_actions is not None
                replay_bc_loss = self._bc_loss_of(bc_actions - policy_means)
                stats["bc_loss_replay"] = replay_bc_loss.item()
                bc_loss = bc_loss + replay_bc_loss
            loss = loss + self.bc_alpha * lam * bc_loss
            stats["bc_loss"] = bc_loss.item()
        return loss, stats

    def conservative_penalty(self, observations: th.Tensor, q_data: Sequence[th.Tensor],
                             floor: th.Tensor | None = None) -> th.Tensor:
        """``sum_k mean(Q_k(s, pi(s)) - Q_k(s, a))`` for ``conservative_weight``; ``q_data``: each head's ``Q_k(s, a)``.

        ``floor`` ``(B, 1)`` (Cal-QL): ``max(Q_k(s, pi(s)), floor)`` in place of ``Q_k(s, pi(s))``.

        Example (usage, not run as a doctest)::

                model.conservative_penalty(obs, model.critic(obs, actions)).shape
                # torch.Size([])
        """
        with th.no_grad():
            policy_actions = self.actor(observations)
        with self._autocast():
            q_policy = [q.float() for q in self.critic(observations, policy_actions)]
        if floor is not None:
            q_policy = [th.maximum(q, floor) for q in q_policy]
        return th.stack([(qp - qd.float()).mean() for qp, qd in zip(q_policy, q_data, strict=True)]).sum()

    def target_actions(self, next_observations: th.Tensor) -> th.Tensor:
        """The critic target's next actions, ``clip(pi_target(s') + clip(N(0, noise), -c, c), -1, 1)``."""
        actions = self.actor_target(next_observations)
        if self.target_policy_noise > 0 and self.target_noise_clip > 0:
            noise = th.randn_like(actions) * self.target_policy_noise
            actions = actions + noise.clamp(-self.target_noise_clip, self.target_noise_clip)
        return actions.clamp(-1.0, 1.0)

    def next_values(self, next_observations: th.Tensor) -> th.Tensor:
        """The bootstrap value ``V(s')``, ``(B, 1)``: the target critic's min over heads at the target's action.

        With ``bc_proposals``, the larger of that and the same at the BC policy's action ``pi_bc(s')``
        (IBRL's target: the policy that acts is the better of the two, so the value is theirs); with a
        ``proposal_margin`` the policy's value only where it beats BC's by the margin, as when acting.
        """
        q_policy = th.cat(self.critic_target(next_observations, self.target_actions(next_observations)), dim=1)
        values = q_policy.min(dim=1, keepdim=True).values
        if self.bc_proposals:
            q_bc = th.cat(self.critic_target(next_observations, self.bc_actor(next_observations)), dim=1)
            q_bc = q_bc.min(dim=1, keepdim=True).values
            values = th.where(q_bc + self.margin > values, q_bc, values)  # the value of the action that acts
        return values.float()

    def select_actions(self, observations: th.Tensor) -> th.Tensor:
        """The actions ``predict`` takes, ``(B, act_dim)`` in [-1, 1]: ``pi(s)``, or with ``bc_proposals`` whichever
        of ``pi(s)`` and ``pi_bc(s)`` has the larger Q (min over heads, ``pi``'s less ``proposal_margin``), per
        state; ``pi_bc(s)`` while the ``return_gate`` is closed (except in its probe episodes).

        Example (usage, not run as a doctest)::

                model.select_actions(th.zeros((5, 39))).shape
                # torch.Size([5, 4])
        """
        actions = self.actor(observations)
        if not self.bc_proposals:
            return actions
        bc_actions = self.bc_actor(observations)
        # Until the actor's first update it is BC's copy: its proposal is BC's, so no choice was made and
        # the step says nothing about the critic's error on either (the calibration leaves it out).
        same = (actions == bc_actions).all(dim=1)
        calibrating = self._acting and self.proposal_margin == "calibrated"
        if bool(same.all()):  # one action whichever is chosen (the seed steps): the critic is not asked
            if calibrating:
                self._last_choice = np.full(len(actions), -1, dtype=np.int8)
            return actions
        pure = self._pure_probe_proposal()
        if self.return_gate and not (self._probing or self.actor_gate_open):
            use_bc = th.ones((len(actions), 1), dtype=th.bool, device=actions.device)
        elif pure is not None:
            use_bc = th.full((len(actions), 1), pure == 1, dtype=th.bool, device=actions.device)
        else:
            margin = 0.0 if self._acting and self._margin_probe_episode() else self.margin
            q_bc, q_policy = self._q_of_both(observations, bc_actions, actions)
            use_bc = q_bc + margin > q_policy
        if calibrating:
            choice = use_bc[:, 0].to(th.int8) + (0 if pure is None else 2)
            self._last_choice = th.where(same, -1, choice).cpu().numpy()
        return th.where(use_bc, bc_actions, actions)

    def predict(self, observation: np.ndarray | dict[str, np.ndarray], state: tuple[np.ndarray, ...] | None = None,
                episode_start: np.ndarray | None = None,
                deterministic: bool = False) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3's ``predict``; with ``bc_proposals`` the action is :meth:`select_actions`' (exploration noise, when
        learning, is added to it)."""
        if not self.bc_proposals:
            return super().predict(observation, state, episode_start, deterministic)
        policy: Any = self.policy
        # SB3's policy.predict does the observation and action plumbing around `_predict`; an
        # instance attribute shadows the method for this one call.
        policy._predict = lambda observations, deterministic=False: self.select_actions(observations)
        try:
            return policy.predict(observation, state, episode_start, deterministic)
        finally:
            del policy._predict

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

    def _reusing_encodings(self) -> Any:
        """Pixels: encode each batch once per update (:meth:`koi_sb3.encoders.DrQEncoder.reuse_outputs`)."""
        if isinstance(self.policy, DrQPolicy):
            return self.policy.encoder.reuse_outputs()
        return contextlib.nullcontext()

    def _update(self, batch_size: int, actor_losses: list[float], critic_losses: list[float],
                stats_log: list[dict[str, float]]) -> None:
        """One critic update and, every ``policy_delay`` updates, an actor update and the soft target updates."""
        assert isinstance(self.replay_buffer, EpisodeRewardReplayBuffer)
        self._n_updates += 1
        demo_data = self._demo_batch(batch_size)
        replay_rows = batch_size - (0 if demo_data is None else demo_data.observations.shape[0])
        rows, env_indices = self.replay_buffer.sample_slots(replay_rows)
        replay_data = self.replay_buffer.samples_at(rows, env_indices, env=self._vec_normalize_env)
        bc_actions = self._bc_actions_at(rows, env_indices)
        if demo_data is not None:
            replay_data = concatenate_samples(replay_data, demo_data)
            bc_actions = None if bc_actions is None else th.cat([bc_actions, self._demo_bc_actions(demo_data)])
        if self.pixels:
            replay_data = replay_data._replace(observations=self._augment(replay_data.observations),
                                               next_observations=self._augment(replay_data.next_observations))
        discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma
        with th.no_grad(), self._autocast():
            next_q_values = self.next_values(replay_data.next_observations)
        with th.no_grad():
            target_q_values = replay_data.rewards + (1 - replay_data.dones) * discounts * next_q_values
        with self._autocast():
            current_q_values = self.critic(replay_data.observations, replay_data.actions)
        critic_loss = th.stack([F.mse_loss(q.float(), target_q_values) for q in current_q_values]).sum()
        critic_losses.append(critic_loss.item())
        if self.conservative_weight > 0:
            floor = None
            if self.conservative_form == "cal-ql":
                floor = th.as_tensor(self.replay_buffer.returns_to_go_at(rows, env_indices), device=self.device)
                if demo_data is not None:  # demo rows: no return of the data's own, so no floor
                    floor = th.cat([floor, th.full((demo_data.observations.shape[0], 1), -th.inf, device=self.device)])
            critic_loss = critic_loss + self.conservative_weight * self.conservative_penalty(
                replay_data.observations, current_q_values, floor)
        self.critic.optimizer.zero_grad()
        critic_loss.backward()
        self.critic.optimizer.step()

        if self._n_updates % self.policy_delay != 0:
            return
        if self.num_timesteps > self.learning_starts + self.critic_warmup_steps:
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
        # Targets track the networks during a critic warm-up too (the actor's is unchanged then).
        polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
        polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)
        polyak_update(self.critic_batch_norm_stats, self.critic_batch_norm_stats_target, 1.0)
        polyak_update(self.actor_batch_norm_stats, self.actor_batch_norm_stats_target, 1.0)

    def diagnostics(self, episodes: int = 10) -> dict[str, float]:
        """What the critic believes against what happened, on the last finished episodes.

        Keys (logged as ``diag/<key>`` every ``diagnostics_every`` env steps):

        * ``q_data``: Q(s, a) of the actions taken; ``mc_return``: the discounted return
          those steps actually got (to the episode's end). With rewards <= 0 and a critic
          that bootstraps past time limits, ``q_data - mc_return`` > 0 is overestimation
          (a lower bound on it): ``overestimation`` is that gap.
        * ``q_policy``, ``q_bc``: Q at the policy's and the frozen BC policy's actions;
          ``frac_policy_preferred``: the fraction of those states where Q(s, pi) > Q(s, pi_bc)
          (about one minus the Q-filter's ``lam``, which compares at a noisy sampled action).
        * ``policy_shift``: mean ``||pi(s) - pi_bc(s)||`` on those states: how far the actor has
          moved from BC where it actually goes (the BC term only holds it on the demo's states).
        * ``demo_mse``: the actor's squared error on the demo actions; ``reward_scale``: the
          OT reward scale of the (first) env, when it has one.

        Example (usage, not run as a doctest)::

                model.diagnostics()["demo_mse"] >= 0
                # True
        """
        assert isinstance(self.replay_buffer, EpisodeRewardReplayBuffer)
        stats: dict[str, float] = {}
        if len(self.demo_observations):
            stats["demo_mse"] = self.demo_mse()
        scale = self._reward_scale()
        if scale is not None:
            stats["reward_scale"] = scale
        recent = self.replay_buffer.recent_episodes(episodes)
        if not recent:
            return stats
        observations, actions, returns = [], [], []
        for episode in recent:
            columns = np.full(len(episode.rows), episode.env_index)
            returns.append(self.replay_buffer.returns_to_go_at(np.asarray(episode.rows), columns)[:, 0])
            observations.append((episode.rows, columns))
            actions.append(self.replay_buffer.actions[episode.rows, columns])
        rows = np.concatenate([r for r, _ in observations])
        columns = np.concatenate([c for _, c in observations])
        taken = th.as_tensor(np.concatenate(actions), dtype=th.float32, device=self.device)
        parts: dict[str, list[th.Tensor]] = {"policy": [], "bc": [], "q_data": [], "q_policy": [], "q_bc": []}
        with th.no_grad():
            for start in range(0, len(rows), 256):  # chunks: pixel observations are large
                obs = self._observations_tensor(self.replay_buffer.observations_at(rows[start:start + 256],
                                                                                   columns[start:start + 256]))
                policy_actions, bc_actions = self.actor(obs), self.bc_actor(obs)
                parts["policy"].append(policy_actions)
                parts["bc"].append(bc_actions)
                parts["q_data"].append(self._q(obs, taken[start:start + 256]))
                parts["q_policy"].append(self._q(obs, policy_actions))
                parts["q_bc"].append(self._q(obs, bc_actions))
        policy_actions, bc_actions, q_data, q_policy, q_bc = (th.cat(parts[k]) for k in
                                                              ("policy", "bc", "q_data", "q_policy", "q_bc"))
        mc_return = float(np.concatenate(returns).mean())
        stats.update(q_data=float(q_data.mean()), mc_return=mc_return, overestimation=float(q_data.mean()) - mc_return,
                     q_policy=float(q_policy.mean()), q_bc=float(q_bc.mean()),
                     frac_policy_preferred=float((q_policy > q_bc).float().mean()),
                     policy_shift=float(th.linalg.vector_norm(policy_actions - bc_actions, dim=1).mean()))
        return stats

    def calibrate_proposal_margin(self, min_steps: int = 50) -> float:
        """Measure the margin of ``proposal_margin="calibrated"`` on the last ``proposal_margin_episodes`` episodes.

        For each executed step ``t`` of those episodes, the critic's gap ``Q(s_t, a_t) - R_t``, with ``R_t``
        the discounted return to the episode's end plus ``gamma^(T - t)`` times the value (at the action
        that would act) of the state a time-limited episode stopped in, since the critic bootstraps there.
        The margin is the mean gap on the steps where the actor's proposal acted less the mean gap on
        those where BC's did (steps where the two proposals were the same action, as until the actor's
        first update, count for neither: no choice was made there), floored at 0 (with
        ``margin_floor="bc-gap"``, at BC's mean gap if that is larger); it stays as it was while either has
        fewer than ``min_steps`` steps in the window. With ``margin_probes="pure"`` only the steps of the
        window's pure probe episodes count, the actor's probes for the actor and BC's for BC.
        ``margin_record`` (logged as ``proposals/*``) keeps ``margin``, ``gap_actor``, ``gap_bc`` and
        ``actor_share``, the share of the window's steps with a choice where the actor's proposal acted.

        Example (usage, not run as a doctest)::

                model.calibrate_proposal_margin() >= 0
                # True
        """
        buffer = self.replay_buffer
        assert isinstance(buffer, EpisodeRewardReplayBuffer)
        # The kinds of step measured (bc_chosen's codes): every episode's, or the pure probes' alone.
        actor_kind, bc_kind = (2, 3) if self.margin_probes == "pure" else (0, 1)
        gaps: dict[int, list[np.ndarray]] = {actor_kind: [], bc_kind: []}
        acted: list[np.ndarray] = []
        with th.no_grad():
            for episode in buffer.recent_episodes(self.proposal_margin_episodes):
                rows = np.asarray(episode.rows)
                columns = np.full(len(rows), episode.env_index)
                chosen = self.bc_chosen[rows, columns]
                if not (chosen >= 0).any():
                    continue
                observations = self._observations_tensor(buffer.observations_at(rows, columns))
                taken = th.as_tensor(buffer.actions[rows, columns], dtype=th.float32, device=self.device)
                q = self._q(observations, taken)[:, 0].cpu().numpy()
                returns = buffer.returns_to_go_at(rows, columns)[:, 0].astype(np.float64)
                end, column = rows[-1], episode.env_index
                if not buffer.dones[end, column] or buffer.timeouts[end, column]:
                    last = self._observations_tensor(buffer.next_observations_at(rows[-1:], columns[-1:]))
                    end_value = float(self._q(last, self.select_actions(last))[0, 0])
                    returns += self.gamma ** (len(rows) - np.arange(len(rows))) * end_value
                for kind in gaps:
                    gaps[kind].append((q - returns)[chosen == kind])
                acted.append(chosen[chosen >= 0])
        actor, bc = (np.concatenate(gaps[kind]) if gaps[kind] else np.zeros(0) for kind in (actor_kind, bc_kind))
        choices = np.concatenate(acted) if acted else np.zeros(0, dtype=np.int8)
        record = {"actor_share": float((choices % 2 == 0).mean()) if len(choices) else 0.0}  # on every step
        if len(actor) >= min_steps and len(bc) >= min_steps:
            record.update(gap_actor=float(actor.mean()), gap_bc=float(bc.mean()))
            floor = max(0.0, record["gap_bc"]) if self.margin_floor == "bc-gap" else 0.0
            self.margin = max(floor, record["gap_actor"] - record["gap_bc"])
        self.margin_record = {**record, "margin": self.margin}
        return self.margin

    def run_reward_scale(self) -> float | None:
        """The run's OT reward scale (fixed by its first episode, or its first ``reward_scale_episodes``), or None
        before the first has ended."""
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
        if self.learned_reward is not None:
            raise ValueError("`demo_batch_fraction` > 0 needs the reward wrapper's demo rewards; a learned reward "
                             "(pixels) has none")
        if self._demo_transitions is None or self._demo_transitions_scale != scale:
            self._demo_transitions = self._build_demo_transitions()
            self._demo_transitions_scale = scale
        index = th.randint(self._demo_transitions.observations.shape[0], (count,), device=self.device)
        fields: Any = (None if field is None else field[index] for field in self._demo_transitions)
        return ReplayBufferSamples(*fields)

    def _build_demo_transitions(self) -> ReplayBufferSamples:
        """Every demo step as a transition: n-step return of its self-matched OT reward, bootstrapped at the end.

        A demo ends where it was cut (success plus a margin), not where the task ends, so its
        last state is bootstrapped like a time limit, never treated as terminal.
        """
        env = self.get_env()
        assert env is not None
        rewards_per_demo = env.env_method("demo_rewards", indices=[0])[0]
        bonus = self.replay_buffer_kwargs.get("success_bonus", 0.0)  # demos are successful episodes
        n, gamma = self.n_steps, self.gamma
        observations, next_observations, returns, discounts = [], [], [], []
        start = 0
        demo_obs = self.demo_states.cpu().numpy()
        for rewards in rewards_per_demo:
            steps = len(rewards)
            states = demo_obs[start:start + steps + 1]
            start += steps + 1
            rewards = np.asarray(rewards, dtype=np.float64) + bonus
            for t in range(steps):
                horizon = min(n, steps - t)
                returns.append(float(np.sum(rewards[t:t + horizon] * gamma ** np.arange(horizon))))
                discounts.append(gamma**horizon)
                observations.append(states[t])
                next_observations.append(states[t + horizon])
        as_tensor = functools.partial(th.as_tensor, dtype=th.float32, device=self.device)
        count = len(observations)
        return ReplayBufferSamples(
            observations=as_tensor(np.stack(observations)), actions=self.demo_actions.clone(),
            next_observations=as_tensor(np.stack(next_observations)), dones=th.zeros((count, 1), device=self.device),
            rewards=as_tensor(np.asarray(returns)[:, None]), discounts=as_tensor(np.asarray(discounts)[:, None]))

    def _demo_bc_actions(self, demo_data: ReplayBufferSamples) -> th.Tensor:
        with th.no_grad():
            return self.bc_actor(demo_data.observations)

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

    def _observations_tensor(self, observations: Any) -> Any:
        """Stored observations (an array, or a dict of them) as tensors on the model's device."""
        return obs_as_tensor(observations, self.device)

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

    # ---- rollouts ---------------------------------------------------------------------------------

    def _sample_action(self, learning_starts: int, action_noise: ActionNoise | None = None,
                       n_envs: int = 1) -> tuple[np.ndarray, np.ndarray]:
        noiseless = self._noiseless_episode()
        if noiseless:
            action_noise = None
        self._probing = noiseless and self.return_gate > 0
        self._acting, self._last_choice = True, None
        try:
            return super()._sample_action(learning_starts if self.random_warmup else 0, action_noise, n_envs)
        finally:
            self._probing = self._acting = False

    def _every_kth_episode(self, k: int) -> bool:
        """Whether the episode being played (or just ended) is a k-th one (never for k = 0)."""
        # SB3 counts finished episodes (of all envs together) in _episode_num, after the step's bookkeeping.
        return bool(k) and (self._episode_num + 1) % k == 0

    def _margin_probe_episode(self) -> bool:
        """Whether the episode being played is one of the ``margin_probe_every`` (calibrated margin only)."""
        return self.proposal_margin == "calibrated" and self._every_kth_episode(self.margin_probe_every)

    def _pure_probe_proposal(self) -> int | None:
        """In a pure margin probe being played (``margin_probes="pure"``), the proposal that plays it: 0 the actor
        (odd-numbered probes), 1 BC (even-numbered); None in any other episode, and when not acting."""
        if not (self._acting and self.margin_probes == "pure" and self._margin_probe_episode()):
            return None
        return 0 if (self._episode_num + 1) // self.margin_probe_every % 2 else 1

    def _noiseless_episode(self) -> bool:
        """Whether the episode being played (or just ended) is one of the ``noiseless_episode_every``."""
        return self._every_kth_episode(self.noiseless_episode_every)

    @property
    def actor_gate_open(self) -> bool:
        """Whether the ``return_gate`` lets the actor's proposals act (always True without the gate): the mean
        OT return of the last ``return_gate`` probe episodes exceeds BC's reference by ``return_gate_z`` times
        the standard error of the difference, ``sqrt(var_c / n_c + var_bc / n_bc)`` (sample variances)."""
        if not self.return_gate:
            return True
        if len(self.gate_candidate_returns) < self.return_gate:
            return False
        candidate, reference = np.asarray(self.gate_candidate_returns), np.asarray(self.gate_bc_returns)
        error = np.sqrt(sum(x.var(ddof=1) / len(x) for x in (candidate, reference) if len(x) > 1))
        return bool(candidate.mean() - reference.mean() >= self.return_gate_z * error)

    def _record_episode_return(self, ot_return: float) -> None:
        """The OT return of the episode that has just ended: BC's reference or a probe of the candidate."""
        self.ot_episode_rewards.append(ot_return)
        if not (self.return_gate and self._noiseless_episode()):
            return
        if self.num_timesteps <= self.learning_starts:
            self.gate_bc_returns.append(ot_return)
        elif not self.gate_bc_returns:
            raise RuntimeError("`return_gate` found no noiseless episode before "
                               f"learning_starts={self.learning_starts} to take BC's reference return from: raise "
                               "`learning_starts` or lower "
                               f"`noiseless_episode_every` (now {self.noiseless_episode_every})")
        else:
            self.gate_candidate_returns.append(ot_return)

    def _setup_learn(self, total_timesteps: int, callback: MaybeCallback = None, reset_num_timesteps: bool = True,
                     tb_log_name: str = "run", progress_bar: bool = False) -> tuple[int, Any]:
        envs_will_reset = reset_num_timesteps or self._last_obs is None
        result = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        if envs_will_reset and isinstance(self.replay_buffer, EpisodeRewardReplayBuffer):
            self.replay_buffer.discard_open_episodes()
        return result

    def _store_transition(self, replay_buffer: Any, buffer_action: np.ndarray, new_obs: Any, reward: np.ndarray,
                          dones: np.ndarray, infos: list[dict[str, Any]]) -> None:
        row = replay_buffer.pos
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        if self.proposal_margin == "calibrated":
            # -1: no choice (random warm-up, or the two proposals were the same); else 1 where BC's proposal acted.
            self.bc_chosen[row] = -1 if self._last_choice is None else self._last_choice
        if self.learned_reward is not None:
            self._reward_finished_episodes(replay_buffer)
        if dones.any():
            self._share_reward_scale()  # the first finished episode has just fixed the run's scale
            if self.proposal_margin == "calibrated" and self.num_timesteps > self.learning_starts:
                self.calibrate_proposal_margin()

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
            self._record_episode_return(float(np.sum(payload["rewards"])))
            self.chosen_demos.append(int(payload.get("demo_index", 0)))

    def _update_info_buffer(self, infos: list[dict[str, Any]], dones: np.ndarray | None = None) -> None:
        super()._update_info_buffer(infos, dones)
        key = self.replay_buffer_kwargs.get("info_key")
        for index, info in enumerate(infos):
            if key and (dones is None or dones[index]) and key in info:
                payload: EpisodeRewards = info[key]
                self._record_episode_return(float(np.sum(payload["rewards"])))
                self.chosen_demos.append(int(payload.get("demo_index", 0)))

    def dump_logs(self) -> None:
        if self.ot_episode_rewards:
            self.logger.record("rollout/ot_reward_mean", float(np.mean(self.ot_episode_rewards)))
            self.logger.record("rollout/chosen_demo_mode", int(np.bincount(list(self.chosen_demos)).argmax()))
        for key, value in self.margin_record.items():
            self.logger.record(f"proposals/{key}", value)
        if self.return_gate:
            self.logger.record("gate/open", float(self.actor_gate_open))
            if self.gate_bc_returns:
                self.logger.record("gate/bc_return", float(np.mean(self.gate_bc_returns)))
            if self.gate_candidate_returns:
                self.logger.record("gate/candidate_return", float(np.mean(self.gate_candidate_returns)))
        super().dump_logs()

    def learn(self: SelfKOIDDPG, total_timesteps: int, callback: MaybeCallback = None, log_interval: int = 4,
              tb_log_name: str = "KOIDDPG", reset_num_timesteps: bool = True,
              progress_bar: bool = False) -> SelfKOIDDPG:
        return super().learn(total_timesteps=total_timesteps, callback=callback, log_interval=log_interval,
                             tb_log_name=tb_log_name, reset_num_timesteps=reset_num_timesteps,
                             progress_bar=progress_bar)
