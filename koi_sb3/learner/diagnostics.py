"""What the critic believes against what happened: the ``diag/*`` records of a :class:`koi_sb3.KOIDDPG` run.

:func:`critic_diagnostics` reads the last finished episodes of a learner's replay buffer; the
learner logs it every ``diagnostics_every`` env steps, and docs/training.md says how to read it.

Keys:

* ``q_data``: Q(s, a) of the actions taken; ``mc_return``: the discounted return those steps
  actually got (to the episode's end). With rewards <= 0 and a critic that bootstraps past time
  limits, ``q_data - mc_return`` > 0 is overestimation (a lower bound on it): ``overestimation``.
* ``q_policy``, ``q_bc``: Q at the policy's and the frozen BC policy's actions;
  ``frac_policy_preferred``: the share of those states where Q(s, pi) > Q(s, pi_bc) (about one
  minus the Q-filter's ``lam``, which compares at a noisy sampled action).
* ``policy_shift``: mean ``||pi(s) - pi_bc(s)||`` on those states: how far the actor has moved
  from BC where it actually goes (the BC term only holds it on the demo's states).
* ``demo_mse``: the actor's squared error on the demo actions; ``reward_scale``: the run's OT
  reward scale, once it has one.

Example:
    >>> import gymnasium as gym, numpy as np
    >>> from koi_sb3 import KOIDDPG, KOIRewardWrapper
    >>> from koi_sb3.demos import Demonstration
    >>> demo = Demonstration(np.zeros((11, 3)) + 0.5, np.zeros((10, 1)))
    >>> env = KOIRewardWrapper(gym.make("Pendulum-v1", max_episode_steps=10), [demo])
    >>> model = KOIDDPG("MlpPolicy", env, demos=[demo], learning_starts=10, batch_size=8, seed=0)
    >>> _ = model.learn(30)
    >>> sorted(critic_diagnostics(model))[:3]
    ['demo_mse', 'frac_policy_preferred', 'mc_return']
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th

__all__ = ["critic_diagnostics"]


def critic_diagnostics(model: Any, episodes: int = 10) -> dict[str, float]:
    """The ``diag/*`` values of ``model`` (a :class:`koi_sb3.KOIDDPG`) on its last ``episodes`` finished episodes."""
    buffer = model.replay_buffer
    stats: dict[str, float] = {}
    if len(model.demo_observations):
        stats["demo_mse"] = model.demo_mse()
    scale = model.run_reward_scale()
    if scale is not None:
        stats["reward_scale"] = scale
    recent = buffer.recent_episodes(episodes)
    if not recent:
        return stats
    observations, actions, returns = [], [], []
    for episode in recent:
        columns = np.full(len(episode.rows), episode.env_index)
        returns.append(buffer.returns_to_go_at(np.asarray(episode.rows), columns)[:, 0])
        observations.append((episode.rows, columns))
        actions.append(buffer.actions[episode.rows, columns])
    rows = np.concatenate([r for r, _ in observations])
    columns = np.concatenate([c for _, c in observations])
    taken = th.as_tensor(np.concatenate(actions), dtype=th.float32, device=model.device)
    parts: dict[str, list[th.Tensor]] = {"policy": [], "bc": [], "q_data": [], "q_policy": [], "q_bc": []}
    with th.no_grad():
        for start in range(0, len(rows), 256):  # chunks: pixel observations are large
            obs = model._observations_tensor(buffer.observations_at(rows[start:start + 256],
                                                                    columns[start:start + 256]))
            policy_actions, bc_actions = model.actor(obs), model.bc_actor(obs)
            parts["policy"].append(policy_actions)
            parts["bc"].append(bc_actions)
            parts["q_data"].append(model._q(obs, taken[start:start + 256]))
            parts["q_policy"].append(model._q(obs, policy_actions))
            parts["q_bc"].append(model._q(obs, bc_actions))
    policy_actions, bc_actions, q_data, q_policy, q_bc = (th.cat(parts[k]) for k in
                                                          ("policy", "bc", "q_data", "q_policy", "q_bc"))
    mc_return = float(np.concatenate(returns).mean())
    stats.update(q_data=float(q_data.mean()), mc_return=mc_return, overestimation=float(q_data.mean()) - mc_return,
                 q_policy=float(q_policy.mean()), q_bc=float(q_bc.mean()),
                 frac_policy_preferred=float((q_policy > q_bc).float().mean()),
                 policy_shift=float(th.linalg.vector_norm(policy_actions - bc_actions, dim=1).mean()))
    return stats
