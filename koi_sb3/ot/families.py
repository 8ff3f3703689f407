"""Sequence-matching rewards beside OT: TemporalOT, DTW, ORCA and PWIL, behind one interface.

A *rewarder* is built once from the demos' features ``(N_k, d)`` (and, where the family has
one, each demo's marginal) and called on an agent episode's features ``(T, d)``; it returns a
:class:`koi_sb3.ot.rewards.DemoMatch`: per-step rewards ``(T,)`` against the best-matching demo
(the highest summed reward), its matching ``(T, N)`` in ``result.plan`` (a transport plan, a
warping path, a coverage table or a coupling) and the summed reward against every demo.
:class:`koi_sb3.ot.rewards.OTRewarder` (KOI and ROT) is one; :data:`REWARDS` names them all and
:func:`make_rewarder` builds one by name. The wrapper scales every family the same way
(:class:`koi_sb3.ot.rewards.RewardScaler`).

| name | matching | reward of step i | marginal | defaults (their paper or code) |
|---|---|---|---|---|
| ``ot`` | entropic OT plan | ``-sum_j P_ij C_ij`` | yes | ``reg=0.01``, 100 iterations |
| ``temporal-ot`` | OT on a diagonal band, context cost | ``-sum_j P_ij C_ij`` | yes | ``mask_k=10``, ``context=3`` |
| ``dtw`` | the DTW path, rows normalised | ``-sum_j A_ij C_ij`` | no | none |
| ``orca`` | ordered coverage | ``covered[i, N-1]`` | no | ``tau=1`` |
| ``pwil`` | greedy primal coupling, online | ``alpha exp(-beta T / sqrt(d) c_i)`` | yes | ``alpha=5``, ``beta=5`` |

``C`` is the cosine cost of :func:`koi_sb3.ot.rewards.cosine_cost` except for PWIL, which
transports with the Euclidean distance, as its paper does.

Example:
    >>> import numpy as np
    >>> demo = np.random.default_rng(0).normal(size=(30, 4))
    >>> {name: make_rewarder(name, [demo])(demo + 0.01).rewards.shape for name in sorted(REWARDS)}
    {'dtw': (30,), 'orca': (30,), 'ot': (30,), 'pwil': (30,), 'temporal-ot': (30,)}
"""

from __future__ import annotations

import inspect
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol

import numba
import numpy as np

from koi_sb3.ot.rewards import (
    DemoMatch,
    OTResult,
    OTRewarder,
    _check_features,
    _costs_against,
    _demo_weights,
    _expert_units,
    _kernel,
    _sinkhorn_scalings,
    _unit_rows,
)

__all__ = [
    "REWARDS",
    "DTWRewarder",
    "ORCARewarder",
    "PWILRewarder",
    "Rewarder",
    "TemporalOTRewarder",
    "band_mask",
    "check_reward",
    "make_rewarder",
    "sinkhorn_settings",
]


class Rewarder(Protocol):
    """An episode's features ``(T, d)`` in, its rewards against the best-matching demo out."""

    def __call__(self, agent: np.ndarray) -> DemoMatch: ...


def _best(rewards: Sequence[np.ndarray], plans: Sequence[np.ndarray], costs: Sequence[np.ndarray],
          marginal_errors: Sequence[float] | None = None) -> DemoMatch:
    """The :class:`DemoMatch` of per-demo rewards ``(T,)``, matchings and costs ``(T, N_k)``."""
    summed = np.array([r.sum() for r in rewards])
    best = int(np.argmax(summed))
    error = 0.0 if marginal_errors is None else marginal_errors[best]
    result = OTResult(rewards=rewards[best], plan=plans[best], cost=costs[best],
                      total_cost=float((plans[best] * costs[best]).sum()), marginal_error=error)
    return DemoMatch(rewards=rewards[best], demo_index=best, result=result, summed_rewards=summed)


def band_mask(steps: int, width: int, half_width: int) -> np.ndarray:
    """TemporalOT's mask ``(steps, width)``: ones within ``half_width`` of a stretched diagonal.

    With ``steps >= width`` each demo state ``j`` takes ``steps // width`` consecutive agent steps
    (one more for the last ``steps % width`` states), and agent step ``i`` sees the demo states
    within ``half_width`` of its own; with ``steps < width`` the same is built the other way round,
    so every agent step and every demo state has a partner.

    Example:
        >>> band_mask(4, 4, 1).astype(int)
        array([[1, 1, 0, 0],
               [1, 1, 1, 0],
               [0, 1, 1, 1],
               [0, 0, 1, 1]])
    """
    if steps < width:
        return band_mask(width, steps, half_width).T
    counts = np.full(width, steps // width)
    counts[width - steps % width:] += steps % width > 0
    column_of_step = np.repeat(np.arange(width), counts)
    return np.abs(np.arange(width)[None, :] - column_of_step[:, None]) <= half_width


def _context_cost(cost: np.ndarray, context: int) -> np.ndarray:
    """``mean_c cost[min(i + c, T - 1), min(j + c, N - 1)]`` over ``c < context``: states compared with what follows."""
    steps, width = cost.shape
    total = np.zeros_like(cost)
    for shift in range(context):
        rows = np.minimum(np.arange(steps) + shift, steps - 1)
        columns = np.minimum(np.arange(width) + shift, width - 1)
        total += cost[np.ix_(rows, columns)]
    return total / context


class TemporalOTRewarder:
    """TemporalOT (Fu et al., NeurIPS 2024): entropic OT restricted to a diagonal band, on a context cost.

    Args:
        experts: D demos' features ``(N_k, d)``.
        expert_weights: D marginals ``(N_k,)`` (KOI's key-state marginal, or None for uniform).
        mask_k: the band's half-width (10, their Meta-World default).
        context: states averaged into each cost entry, the state and the ``context - 1`` after it (3).
        reg, max_iter, stop_threshold: Sinkhorn's settings, as in :class:`OTRewarder`.

    Example:
        >>> import numpy as np
        >>> demo = np.random.default_rng(0).normal(size=(12, 3))
        >>> match = TemporalOTRewarder([demo], mask_k=2)(demo)
        >>> bool((match.result.plan[band_mask(12, 12, 2) == 0] == 0).all())
        True
    """

    def __init__(self, experts: Sequence[np.ndarray], expert_weights: Sequence[np.ndarray | None] | None = None, *,
                 mask_k: int = 10, context: int = 3, reg: float = 0.01, max_iter: int = 100,
                 stop_threshold: float = 1e-9) -> None:
        if len(experts) == 0:
            raise ValueError("`experts` must hold at least one demonstration")
        if mask_k < 0 or context < 1:
            raise ValueError(f"`mask_k` must be >= 0 and `context` >= 1, got {mask_k} and {context}")
        if reg <= 0 or max_iter < 1:
            raise ValueError(f"`reg` must be > 0 and `max_iter` >= 1, got {reg} and {max_iter}")
        self.mask_k, self.context = int(mask_k), int(context)
        self.reg, self.max_iter, self.stop_threshold = reg, max_iter, stop_threshold
        self._expert_units = _expert_units(experts)
        self._weights = _demo_weights(expert_weights, [len(e) for e in self._expert_units])

    def __call__(self, agent: np.ndarray) -> DemoMatch:
        costs = _costs_against(_unit_rows(_check_features("agent", agent)), self._expert_units)
        steps = costs.shape[1]
        rewards, plans, contexts, errors = [], [], [], []
        for k, nu in enumerate(self._weights):
            width = len(nu)
            cost = _context_cost(costs[k, :, :width], self.context)
            kernel = (_kernel(cost, self.reg) * band_mask(steps, width, self.mask_k))[None]
            u, v = _sinkhorn_scalings(np.full(steps, 1.0 / steps), nu[None], kernel, None, self.max_iter,
                                      self.stop_threshold)
            plan = u[0, :, None] * kernel[0] * v[0, None, :]
            rewards.append(-(plan * cost).sum(axis=1))
            plans.append(plan)
            contexts.append(cost)
            errors.append(float(np.abs(plan.sum(axis=0) - nu).sum()))
        return _best(rewards, plans, contexts, errors)


class _CosineMatching:
    """A matching of the cosine cost of the episode against each demo (no marginal); the best demo wins."""

    def __init__(self, experts: Sequence[np.ndarray],
                 expert_weights: Sequence[np.ndarray | None] | None = None) -> None:
        if len(experts) == 0:
            raise ValueError("`experts` must hold at least one demonstration")
        self._expert_units = _expert_units(experts)
        _demo_weights(expert_weights, [len(e) for e in self._expert_units])  # checked, unused

    def match(self, cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(T, N)`` cost -> rewards ``(T,)`` and the matching ``(T, N)``."""
        raise NotImplementedError

    def __call__(self, agent: np.ndarray) -> DemoMatch:
        costs = _costs_against(_unit_rows(_check_features("agent", agent)), self._expert_units)
        rewards, plans, matched = [], [], []
        for k, expert in enumerate(self._expert_units):
            cost = np.ascontiguousarray(costs[k, :, :len(expert)])
            reward, plan = self.match(cost)
            rewards.append(reward)
            plans.append(plan)
            matched.append(cost)
        return _best(rewards, plans, matched)


@numba.njit(cache=True)
def _dtw_path(cost: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    steps, width = cost.shape
    total = np.full((steps + 1, width + 1), np.inf)
    total[0, 0] = 0.0
    for i in range(1, steps + 1):
        for j in range(1, width + 1):
            total[i, j] = cost[i - 1, j - 1] + min(total[i - 1, j - 1], total[i - 1, j], total[i, j - 1])
    path = np.zeros((steps, width))
    i, j = steps, width
    while i > 0 and j > 0:
        path[i - 1, j - 1] = 1.0
        diagonal, up, left = total[i - 1, j - 1], total[i - 1, j], total[i, j - 1]
        if diagonal <= up and diagonal <= left:
            i, j = i - 1, j - 1
        elif up <= left:
            i -= 1
        else:
            j -= 1
    return path


class DTWRewarder(_CosineMatching):
    """Dynamic time warping: the cheapest monotone path through the cost matrix as the matching.

    ``D[i, j] = C[i, j] + min(D[i-1, j-1], D[i-1, j], D[i, j-1])``; the path walks back from the
    last pair (ties: diagonal, then up, then left). Each agent step's row of the path is
    normalised, so its reward is minus the mean cost of the demo states it is matched to. DTW has
    no marginal: ``expert_weights`` are checked and unused.

    Example:
        >>> import numpy as np
        >>> demo = np.eye(3)
        >>> DTWRewarder([demo])(demo[[0, 0, 1, 2]]).result.plan.astype(int).tolist()
        [[1, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    """

    def match(self, cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        path = _dtw_path(cost)
        assignment = path / path.sum(axis=1, keepdims=True)
        return -(assignment * cost).sum(axis=1), assignment


@numba.njit(cache=True)
def _orca_coverage(probability: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    steps, width = probability.shape
    covered = np.zeros((steps, width))
    covered[0, 0] = probability[0, 0]
    for i in range(1, steps):
        covered[i, 0] = max(covered[i - 1, 0], probability[i, 0])
    for j in range(1, width):
        covered[0, j] = covered[0, j - 1] * probability[0, j]
    for i in range(1, steps):
        for j in range(1, width - 1):
            covered[i, j] = max(covered[i - 1, j], covered[i, j - 1] * probability[i, j])
    if width > 1:
        for i in range(steps):
            covered[i, width - 1] = covered[i, width - 2] * probability[i, width - 1]
    return covered


class ORCARewarder(_CosineMatching):
    """ORCA (ordered coverage alignment): how surely the agent has covered every demo state, in order.

    With ``p = exp(-C / tau)``, ``covered[i, j] = max(covered[i-1, j], covered[i, j-1] * p[i, j])``:
    the demo's states up to ``j`` covered in order by agent step ``i``. The last demo state is
    forced to be the one occupied now (``covered[i, N-1] = covered[i, N-2] p[i, N-1]``), and the
    reward of step ``i`` is ``covered[i, N-1]``, as in the ORCA public code. No marginal.

    Example:
        >>> import numpy as np
        >>> demo = np.eye(3)
        >>> match = ORCARewarder([demo])(demo[[0, 1, 2, 2]])
        >>> [round(float(r), 3) for r in match.rewards]
        [0.135, 0.368, 1.0, 1.0]
    """

    def __init__(self, experts: Sequence[np.ndarray], expert_weights: Sequence[np.ndarray | None] | None = None, *,
                 tau: float = 1.0) -> None:
        if tau <= 0:
            raise ValueError(f"`tau` must be > 0, got {tau}")
        super().__init__(experts, expert_weights)
        self.tau = float(tau)

    def match(self, cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        covered = _orca_coverage(np.exp(-cost / self.tau))
        return covered[:, -1].copy(), covered


@numba.njit(cache=True)
def _pwil_coupling(agent: np.ndarray, expert: np.ndarray,
                   expert_weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """The greedy coupling ``(T, N)`` and each step's transport cost ``(T,)``: nearest demo states first (ties: the
    lower index), as a stable sort of the distances would take them."""
    steps, width = agent.shape[0], expert.shape[0]
    remaining = expert_weights.copy()
    coupling = np.zeros((steps, width))
    step_cost = np.zeros(steps)
    distances = np.empty(width)
    for i in range(steps):
        for j in range(width):
            distances[j] = np.sqrt(((expert[j] - agent[i]) ** 2).sum())
        mass = 1.0 / steps
        while mass > 0.0:
            nearest, best = -1, np.inf
            for j in range(width):
                if remaining[j] > 0.0 and distances[j] < best:
                    nearest, best = j, distances[j]
            if nearest < 0:  # rounding left the demo's mass a hair short of the agent's
                break
            moved = min(mass, remaining[nearest])
            coupling[i, nearest] += moved
            step_cost[i] += moved * best
            remaining[nearest] -= moved
            mass -= moved
    return coupling, step_cost


class PWILRewarder:
    """PWIL (Dadashi et al., ICLR 2021): the greedy primal Wasserstein coupling, built step by step.

    Agent step ``i`` carries mass ``1/T`` to the nearest demo states that still hold mass (the
    demo's marginal: uniform, or KOI's), in the order the steps happened; its cost ``c_i`` is the
    mass-weighted Euclidean distance moved, and its reward ``alpha * exp(-beta * T / sqrt(d) * c_i)``.

    Args:
        experts, expert_weights: as in :class:`OTRewarder`.
        alpha, beta: the reward's scale and sharpness (5 and 5 in the paper).

    Example:
        >>> import numpy as np
        >>> demo = np.random.default_rng(0).normal(size=(10, 3))
        >>> match = PWILRewarder([demo])(demo)
        >>> bool(np.allclose(match.rewards, 5.0)), bool(np.allclose(match.result.plan.sum(axis=0), 0.1))
        (True, True)
    """

    def __init__(self, experts: Sequence[np.ndarray], expert_weights: Sequence[np.ndarray | None] | None = None, *,
                 alpha: float = 5.0, beta: float = 5.0) -> None:
        if len(experts) == 0:
            raise ValueError("`experts` must hold at least one demonstration")
        if alpha <= 0 or beta <= 0:
            raise ValueError(f"`alpha` and `beta` must be > 0, got {alpha} and {beta}")
        self.alpha, self.beta = float(alpha), float(beta)
        self._experts = [_check_features(f"experts[{k}]", e) for k, e in enumerate(experts)]
        dims = {e.shape[1] for e in self._experts}
        if len(dims) != 1:
            raise ValueError(f"the demos have {sorted(dims)} features per step: they must be featurized the same way")
        self._weights = _demo_weights(expert_weights, [len(e) for e in self._experts])

    def __call__(self, agent: np.ndarray) -> DemoMatch:
        agent = _check_features("agent", agent)
        dim = self._experts[0].shape[1]
        if agent.shape[1] != dim:
            raise ValueError(f"`agent` has {agent.shape[1]} features per step but the demos have {dim}: "
                             "they must be featurized the same way")
        steps = len(agent)
        couplings = [_pwil_coupling(agent, expert, weights) for expert, weights in
                     zip(self._experts, self._weights, strict=True)]
        rewards = [self.alpha * np.exp(-self.beta * steps / np.sqrt(dim) * cost) for _, cost in couplings]
        summed = np.array([r.sum() for r in rewards])
        best = int(np.argmax(summed))
        expert = self._experts[best]
        # The distances of the chosen demo only, for the result (the coupling moved mass along them).
        distance = np.sqrt(np.maximum((agent ** 2).sum(1)[:, None] + (expert ** 2).sum(1)[None, :]
                                      - 2 * agent @ expert.T, 0.0))
        coupling = couplings[best][0]
        result = OTResult(rewards=rewards[best], plan=coupling, cost=distance,
                          total_cost=float(couplings[best][1].sum()), marginal_error=0.0)
        return DemoMatch(rewards=rewards[best], demo_index=best, result=result, summed_rewards=summed)


REWARDS: dict[str, Callable[..., Rewarder]] = {
    "ot": OTRewarder,
    "temporal-ot": TemporalOTRewarder,
    "dtw": DTWRewarder,
    "orca": ORCARewarder,
    "pwil": PWILRewarder,
}

# Families whose matching takes a demo marginal (KOI's key-state one); the others match every state alike.
MARGINAL_REWARDS = frozenset({"ot", "temporal-ot", "pwil"})
# Families solved with Sinkhorn, which take its `reg` and `max_iter`.
SINKHORN_REWARDS = frozenset({"ot", "temporal-ot"})


def sinkhorn_settings(name: str, reg: float, max_iter: int) -> dict[str, Any]:
    """``reg`` and ``max_iter`` as keyword arguments for the families solved with Sinkhorn, nothing for the others."""
    return {"reg": reg, "max_iter": max_iter} if name in SINKHORN_REWARDS else {}


def check_reward(name: str, params: Mapping[str, Any]) -> None:
    """Raise a ValueError naming what is accepted unless ``name`` is a family and ``params`` are its parameters.

    Example:
        >>> check_reward("temporal-ot", {"mask_k": 5})
        >>> check_reward("dtw", {"mask_k": 5})
        Traceback (most recent call last):
        ...
        ValueError: reward 'dtw' takes the parameters none, got mask_k
    """
    if name not in REWARDS:
        raise ValueError(f"unknown reward {name!r}: choose one of {', '.join(REWARDS)}")
    accepted = [p for p in inspect.signature(REWARDS[name]).parameters if p not in ("experts", "expert_weights")]
    unknown = sorted(set(params) - set(accepted))
    if unknown:
        raise ValueError(f"reward {name!r} takes the parameters {', '.join(accepted) or 'none'}, got "
                         f"{', '.join(unknown)}")


def make_rewarder(name: str, experts: Sequence[np.ndarray], expert_weights: Sequence[np.ndarray | None] | None = None,
                  **params: Any) -> Rewarder:
    """The rewarder ``name`` of :data:`REWARDS` on the demos' features, with its parameters.

    Raises:
        ValueError: an unknown name or parameter (the message lists what is accepted).
    """
    check_reward(name, params)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", numba.NumbaWarning)
        return REWARDS[name](experts, expert_weights, **params)
