"""The demos as replay transitions: RLPD's symmetric sampling, with the OT reward a demo gets against itself.

Example:
    >>> import numpy as np, torch as th
    >>> batch = demo_transitions([np.array([-1.0, -1.0, -1.0])], th.zeros((4, 2)), th.zeros((3, 1)), n_steps=2,
    ...                          gamma=0.5, success_bonus=0.0, device="cpu")
    >>> batch.rewards[:, 0].tolist(), batch.discounts[:, 0].tolist()
    ([-1.5, -1.5, -1.0], [0.25, 0.25, 0.5])
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.type_aliases import ReplayBufferSamples

__all__ = ["concatenate_samples", "demo_transitions", "sample_rows"]


def demo_transitions(rewards_per_demo: Sequence[np.ndarray], demo_states: th.Tensor, demo_actions: th.Tensor,
                     n_steps: int, gamma: float, success_bonus: float, device: th.device | str) -> ReplayBufferSamples:
    """Every demo step as a transition: the n-step return of its self-matched OT reward, bootstrapped at the end.

    ``rewards_per_demo``: ``(T_k,)`` per demo; ``demo_states``: every demo's ``T_k + 1`` states, stacked;
    ``demo_actions``: their ``sum T_k`` scaled actions. A demo ends where it was cut (success plus a
    margin), not where the task ends, so its last state is bootstrapped like a time limit, never
    treated as terminal; demos are successful episodes, so each step gets ``success_bonus``.
    """
    observations, next_observations, returns, discounts = [], [], [], []
    start = 0
    states_of_all = demo_states.cpu().numpy()
    for rewards in rewards_per_demo:
        steps = len(rewards)
        states = states_of_all[start:start + steps + 1]
        start += steps + 1
        rewards = np.asarray(rewards, dtype=np.float64) + success_bonus
        for t in range(steps):
            horizon = min(n_steps, steps - t)
            returns.append(float(np.sum(rewards[t:t + horizon] * gamma ** np.arange(horizon))))
            discounts.append(gamma**horizon)
            observations.append(states[t])
            next_observations.append(states[t + horizon])
    as_tensor = functools.partial(th.as_tensor, dtype=th.float32, device=device)
    count = len(observations)
    return ReplayBufferSamples(
        observations=as_tensor(np.stack(observations)), actions=demo_actions.clone(),
        next_observations=as_tensor(np.stack(next_observations)), dones=th.zeros((count, 1), device=device),
        rewards=as_tensor(np.asarray(returns)[:, None]), discounts=as_tensor(np.asarray(discounts)[:, None]))


def sample_rows(transitions: ReplayBufferSamples, count: int, device: th.device | str) -> ReplayBufferSamples:
    """``count`` transitions drawn with replacement (torch's generator)."""
    index = th.randint(transitions.observations.shape[0], (count,), device=device)
    fields = (None if field is None else field[index] for field in transitions)
    return ReplayBufferSamples(*fields)  # type: ignore[arg-type]


def concatenate_samples(first: ReplayBufferSamples, second: ReplayBufferSamples) -> ReplayBufferSamples:
    """Two batches of transitions as one, row-wise (fields that are None in either stay None)."""
    fields: Any = (None if a is None or b is None else th.cat([a, b]) for a, b in zip(first, second, strict=True))
    return ReplayBufferSamples(*fields)
