"""Optimal-transport imitation rewards (numpy and POT only).

The reward of an agent episode is the negative transport cost of its states
under the entropic OT plan between the agent's states (uniform marginal) and
an expert demonstration's states (marginal ``expert_weights``: uniform for ROT,
the KOI key-state mixture for KOI):

    plan = argmin_P <P, C> - reg * H(P)   s.t.  P 1 = 1/T,  P^T 1 = expert_weights
    reward_i = - sum_j plan_ij * C_ij      with  C_ij = 1 - cos(agent_i, expert_j)

Example:
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> expert = rng.normal(size=(20, 4))
    >>> result = ot_rewards(expert + 0.01, expert)
    >>> result.rewards.shape, bool((result.rewards <= 0).all())
    ((20,), True)
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import ot

__all__ = [
    "DemoMatch",
    "OTResult",
    "RewardScaler",
    "best_demo_rewards",
    "cosine_cost",
    "ot_rewards",
]


@dataclass(frozen=True)
class OTResult:
    """The OT reward of one agent episode against one demonstration.

    Attributes:
        rewards: ``(T,)`` per-step rewards, ``-sum_j plan_ij * cost_ij`` (all <= 0).
        plan: ``(T, N)`` the transport plan; rows sum to ``1/T``, columns to the expert weights.
        cost: ``(T, N)`` cosine-distance matrix, values in ``[0, 2]``.
        total_cost: ``<plan, cost>``, equal to ``-rewards.sum()``.
        marginal_error: ``sum_j |plan.sum(0)_j - expert_weights_j|``. Sinkhorn ends on the
            agent-side update, so rows match ``1/T`` exactly; with the public code's
            100 iterations at ``reg=0.01`` the expert side may still be off by this much.
    """

    rewards: np.ndarray
    plan: np.ndarray
    cost: np.ndarray
    total_cost: float
    marginal_error: float


@dataclass(frozen=True)
class DemoMatch:
    """The OT reward against several demonstrations: the best-matching one wins.

    Attributes:
        rewards: ``(T,)`` rewards against the chosen demonstration.
        demo_index: index of the chosen demonstration (highest summed reward).
        result: the full :class:`OTResult` against the chosen demonstration.
        summed_rewards: ``(D,)`` the summed reward against every demonstration.
    """

    rewards: np.ndarray
    demo_index: int
    result: OTResult
    summed_rewards: np.ndarray


def _check_features(name: str, features: np.ndarray) -> np.ndarray:
    array = np.asarray(features, dtype=np.float64)
    if array.ndim != 2:
        raise ValueError(f"`{name}` must be a 2-D array (steps, features), got shape {array.shape}")
    if array.shape[0] == 0:
        raise ValueError(f"`{name}` must hold at least one step, got shape {array.shape}")
    if not np.isfinite(array).all():
        bad = np.argwhere(~np.isfinite(array))[0]
        raise ValueError(f"`{name}` holds a NaN or inf value (first at row {bad[0]}, column {bad[1]})")
    return array


def cosine_cost(agent: np.ndarray, expert: np.ndarray) -> np.ndarray:
    """Cosine distance ``1 - cos(agent_i, expert_j)`` between every pair of rows.

    A zero-norm row has no direction: its distance to every row is defined as 1
    (the distance of orthogonal vectors), so it never produces a NaN.

    Args:
        agent: ``(T, d)`` features.
        expert: ``(N, d)`` features.

    Returns:
        ``(T, N)`` float64 costs in ``[0, 2]``.

    Example:
        >>> import numpy as np
        >>> cosine_cost(np.array([[1.0, 0.0]]), np.array([[1.0, 0.0], [0.0, 2.0], [-1.0, 0.0], [0.0, 0.0]]))
        array([[0., 1., 2., 1.]])
    """
    agent = _check_features("agent", agent)
    expert = _check_features("expert", expert)
    if agent.shape[1] != expert.shape[1]:
        raise ValueError(
            f"`agent` has {agent.shape[1]} features per step but `expert` has {expert.shape[1]}: "
            "they must be featurized the same way"
        )

    def unit_rows(x: np.ndarray) -> np.ndarray:
        norms = np.linalg.norm(x, axis=1, keepdims=True)
        return np.divide(x, norms, out=np.zeros_like(x), where=norms > 0)

    cosine = unit_rows(agent) @ unit_rows(expert).T
    return np.clip(1.0 - cosine, 0.0, 2.0)


def _check_weights(name: str, weights: np.ndarray | None, length: int) -> np.ndarray:
    if weights is None:
        return np.full(length, 1.0 / length)
    array = np.asarray(weights, dtype=np.float64)
    if array.shape != (length,):
        raise ValueError(f"`{name}` must have shape ({length},) to match the features, got {array.shape}")
    if not np.isfinite(array).all() or (array < 0).any():
        raise ValueError(f"`{name}` must be finite and non-negative")
    total = array.sum()
    if not np.isclose(total, 1.0, atol=1e-6):
        raise ValueError(f"`{name}` must sum to 1 (a probability distribution), got {total:.6g}")
    return array / total


def ot_rewards(
    agent: np.ndarray,
    expert: np.ndarray,
    expert_weights: np.ndarray | None = None,
    *,
    reg: float = 0.01,
    max_iter: int = 100,
    stop_threshold: float = 1e-9,
) -> OTResult:
    """Per-step OT rewards of an agent episode against one demonstration.

    Solves entropic OT with ``ot.sinkhorn`` (float64) between the agent's states
    with a uniform marginal and the expert's states with ``expert_weights``.

    Args:
        agent: ``(T, d)`` agent features, ``T >= 1`` (a one-step episode is fine).
        expert: ``(N, d)`` expert features.
        expert_weights: ``(N,)`` expert marginal summing to 1; uniform (ROT) when None.
        reg: entropic regularisation epsilon (0.01 in the ROT and KOI code).
        max_iter: Sinkhorn iterations (100 in the ROT and KOI code).
        stop_threshold: POT's early-stopping threshold on the marginal error.

    Returns:
        An :class:`OTResult`; ``rewards`` has shape ``(T,)`` and is <= 0.

    Raises:
        ValueError: empty, non-2-D, NaN/inf or size-mismatched features, or bad weights.

    Example:
        >>> import numpy as np
        >>> expert = np.eye(3)
        >>> result = ot_rewards(expert, expert)
        >>> np.allclose(result.plan.sum(axis=0), 1 / 3)
        True
    """
    if reg <= 0:
        raise ValueError(f"`reg` must be > 0, got {reg}")
    if max_iter < 1:
        raise ValueError(f"`max_iter` must be >= 1, got {max_iter}")
    cost = cosine_cost(agent, expert)
    steps, expert_steps = cost.shape
    nu = _check_weights("expert_weights", expert_weights, expert_steps)
    mu = np.full(steps, 1.0 / steps)
    with warnings.catch_warnings():
        # Non-convergence within `max_iter` is the configured behaviour; it is reported
        # as `marginal_error` instead of a warning every episode.
        warnings.filterwarnings("ignore", message="Sinkhorn did not converge")
        plan = np.asarray(ot.sinkhorn(mu, nu, cost, reg, numItermax=max_iter, stopThr=stop_threshold))
    rewards = -(plan * cost).sum(axis=1)
    return OTResult(rewards=rewards, plan=plan, cost=cost, total_cost=float(-rewards.sum()),
                    marginal_error=float(np.abs(plan.sum(axis=0) - nu).sum()))


def best_demo_rewards(
    agent: np.ndarray,
    experts: Sequence[np.ndarray],
    expert_weights: Sequence[np.ndarray | None] | None = None,
    *,
    reg: float = 0.01,
    max_iter: int = 100,
    stop_threshold: float = 1e-9,
) -> DemoMatch:
    """OT rewards against several demonstrations; the demo with the highest summed reward wins.

    As in the public ROT and KOI code, one OT problem is solved per demonstration
    and the rewards of the best-matching one are kept (no averaging).

    Args:
        agent: ``(T, d)`` agent features.
        experts: D arrays of shape ``(N_k, d)``; lengths may differ.
        expert_weights: D marginals ``(N_k,)`` (or None for uniform), or None for all uniform.
        reg, max_iter, stop_threshold: Sinkhorn settings, as in :func:`ot_rewards`.

    Example:
        >>> import numpy as np
        >>> rng = np.random.default_rng(0)
        >>> demos = [rng.normal(size=(10, 3)), rng.normal(size=(12, 3))]
        >>> best_demo_rewards(demos[1], demos).demo_index
        1
    """
    if len(experts) == 0:
        raise ValueError("`experts` must hold at least one demonstration")
    weights: Sequence[np.ndarray | None] = [None] * len(experts) if expert_weights is None else expert_weights
    if len(weights) != len(experts):
        raise ValueError(f"got {len(experts)} demonstrations but {len(weights)} expert weight arrays")
    results = [ot_rewards(agent, e, w, reg=reg, max_iter=max_iter, stop_threshold=stop_threshold)
               for e, w in zip(experts, weights, strict=True)]
    summed = np.array([r.rewards.sum() for r in results])
    best = int(np.argmax(summed))
    return DemoMatch(rewards=results[best].rewards, demo_index=best, result=results[best], summed_rewards=summed)


class RewardScaler:
    """Scales OT rewards: a fixed factor, or one set once from the first episode.

    With ``fixed_scale=None`` (the paper's "reward scale factor 10"), the first
    episode fixes ``scale = target / |sum of its rewards|``, so that episode sums
    to ``-target``; every later episode uses the same scale.

    Example:
        >>> import numpy as np
        >>> scaler = RewardScaler(target=10.0)
        >>> float(scaler(np.array([-0.5, -1.5])).sum())
        -10.0
        >>> float(scaler(np.array([-1.0])).sum())
        -5.0
    """

    def __init__(self, target: float = 10.0, fixed_scale: float | None = None) -> None:
        if target <= 0:
            raise ValueError(f"`target` must be > 0, got {target}")
        if fixed_scale is not None and fixed_scale <= 0:
            raise ValueError(f"`fixed_scale` must be > 0 or None (auto), got {fixed_scale}")
        self.target = float(target)
        self.scale: float | None = fixed_scale

    def __call__(self, rewards: np.ndarray) -> np.ndarray:
        if self.scale is None:
            total = float(np.abs(rewards.sum()))
            # A first episode with zero cost (a perfect copy) carries no scale information.
            self.scale = self.target / total if total > 0 else 1.0
        return rewards * self.scale
