"""Optimal-transport imitation rewards (numpy and POT only; the other families are koi_sb3.ot.families).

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
    "OTRewarder",
    "RewardScaler",
    "best_demo_rewards",
    "cosine_cost",
    "ot_rewards",
    "sinkhorn_batch",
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
    return _costs_against(_unit_rows(_check_features("agent", agent)), _expert_units([expert]))[0]


def _unit_rows(x: np.ndarray) -> np.ndarray:
    norms = np.sqrt(np.einsum("ij,ij->i", x, x))[:, None]
    if norms.all():
        return x / norms
    return np.divide(x, norms, out=np.zeros_like(x), where=norms > 0)


def _expert_units(experts: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Each demo's features, checked, with rows scaled to unit length."""
    units: list[np.ndarray] = []
    for k, expert in enumerate(experts):
        expert = _check_features("expert" if len(experts) == 1 else f"experts[{k}]", expert)
        if units and expert.shape[1] != units[0].shape[1]:
            raise ValueError(f"`experts[{k}]` has {expert.shape[1]} features per step but `experts[0]` has "
                             f"{units[0].shape[1]}: they must be featurized the same way")
        units.append(_unit_rows(expert))
    return units


def _costs_against(agent_unit: np.ndarray, expert_units: Sequence[np.ndarray]) -> np.ndarray:
    """Cosine costs ``(D, T, N_max)`` of unit agent rows against D demos' unit rows.

    Demos shorter than ``N_max`` get zero cost on their padded columns.
    """
    if agent_unit.shape[1] != expert_units[0].shape[1]:
        raise ValueError(
            f"`agent` has {agent_unit.shape[1]} features per step but `expert` has {expert_units[0].shape[1]}: "
            "they must be featurized the same way"
        )
    widths = [len(e) for e in expert_units]
    costs = np.zeros((len(expert_units), len(agent_unit), max(widths)))
    for k, expert_unit in enumerate(expert_units):
        similarity = np.matmul(agent_unit, expert_unit.T, out=costs[k, :, : widths[k]])
        np.subtract(1.0, similarity, out=similarity)
        np.clip(similarity, 0.0, 2.0, out=similarity)
    return costs


def _check_weights(name: str, weights: np.ndarray | None, length: int) -> np.ndarray:
    if weights is None:
        return np.full(length, 1.0 / length)
    array = np.asarray(weights, dtype=np.float64)
    if array.shape != (length,):
        raise ValueError(f"`{name}` must have shape ({length},) to match the features, got {array.shape}")
    if not np.isfinite(array).all() or (array < 0).any():
        raise ValueError(f"`{name}` must be finite and non-negative")
    total = array.sum()
    if not abs(total - 1.0) <= 1e-6:
        raise ValueError(f"`{name}` must sum to 1 (a probability distribution), got {total:.6g}")
    return array / total


def _demo_weights(expert_weights: Sequence[np.ndarray | None] | None, widths: Sequence[int]) -> list[np.ndarray]:
    """Each demo's marginal, checked: ``expert_weights[k]`` ``(widths[k],)``, uniform where None."""
    weights: Sequence[np.ndarray | None] = [None] * len(widths) if expert_weights is None else expert_weights
    if len(weights) != len(widths):
        raise ValueError(f"got {len(widths)} demonstrations but {len(weights)} expert weight arrays")
    return [_check_weights(f"expert_weights[{k}]", w, n) for k, (w, n) in enumerate(zip(weights, widths, strict=True))]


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


def sinkhorn_batch(
    agent_weights: np.ndarray,
    expert_weights: np.ndarray,
    cost: np.ndarray,
    reg: float = 0.01,
    max_iter: int = 100,
    stop_threshold: float = 1e-9,
    widths: Sequence[int] | None = None,
) -> np.ndarray:
    """D entropic OT problems that share the agent side, solved together.

    Repeats ``ot.sinkhorn``'s Sinkhorn-Knopp iterations step for step (the ``v``
    update, then ``u``; the marginal error checked every 10th iteration; each problem
    stops on its own), so each plan equals ``ot.sinkhorn(agent_weights,
    expert_weights[k], cost[k], reg, max_iter, stop_threshold)`` to rounding. Demos of
    different lengths are padded with zero-weight columns, which get ``v = 0``.

    Args:
        agent_weights: ``(T,)``, summing to 1.
        expert_weights: ``(D, N)``, each row summing to 1 (zeros on padded columns).
        cost: ``(D, T, N)``.
        widths: the real number of columns of each problem (``N`` for all when None);
            POT starts ``v`` at ``1 / width``, which matters if the first iteration fails.

    Returns:
        ``(D, T, N)`` plans.

    Example:
        >>> import numpy as np, ot
        >>> rng = np.random.default_rng(0)
        >>> cost = rng.uniform(0, 2, size=(3, 5, 4))
        >>> plans = sinkhorn_batch(np.full(5, 0.2), np.full((3, 4), 0.25), cost)
        >>> reference = ot.sinkhorn(np.full(5, 0.2), np.full(4, 0.25), cost[1], 0.01, numItermax=100)
        >>> bool(np.allclose(plans[1], reference))
        True
    """
    kernel = _kernel(cost, reg)
    u, v = _sinkhorn_scalings(agent_weights, expert_weights, kernel, widths, max_iter, stop_threshold)
    return u[:, :, None] * kernel * v[:, None, :]


def _kernel(cost: np.ndarray, reg: float) -> np.ndarray:
    kernel = np.divide(cost, -reg)  # as POT writes it, so that the kernels agree to the last bit
    return np.exp(kernel, out=kernel)


def _sinkhorn_scalings(agent_weights: np.ndarray, expert_weights: np.ndarray, kernel: np.ndarray,
                       widths: Sequence[int] | None, max_iter: int,
                       stop_threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """The scalings ``u (D, T)`` and ``v (D, N)`` of :func:`sinkhorn_batch`'s plans ``u_i K_ij v_j``."""
    problems, steps, width = kernel.shape
    # A chunk's kernels stay in the CPU's L2 cache across iterations, as a single POT call's does.
    chunk = max(1, _CACHE_BYTES // (steps * width * 8))
    columns = np.arange(width)[None, :]
    sizes = np.full(problems, width) if widths is None else np.asarray(widths)
    v_start = np.where(columns < sizes[:, None], 1.0 / sizes[:, None], 0.0)
    scalings = [_sinkhorn_chunk(agent_weights, expert_weights[i: i + chunk], kernel[i: i + chunk],
                                v_start[i: i + chunk], max_iter, stop_threshold) for i in range(0, problems, chunk)]
    return np.concatenate([u for u, _ in scalings]), np.concatenate([v for _, v in scalings])


_CACHE_BYTES = 1024 * 1024


def _sinkhorn_chunk(agent_weights: np.ndarray, expert_weights: np.ndarray, kernel: np.ndarray, v_start: np.ndarray,
                    max_iter: int, stop_threshold: float) -> tuple[np.ndarray, np.ndarray]:
    problems, steps, _ = kernel.shape
    u_out = np.full((problems, steps), 1.0 / steps)
    v_out = v_start.copy()
    # Working copies hold the problems still iterating; a problem leaves them when it stops.
    active = np.arange(problems)
    u, v, b, k = u_out.copy(), v_out.copy(), expert_weights, kernel
    iteration = 0
    while iteration < max_iter:
        # Iterate up to POT's next error check without per-iteration checks; on a non-finite
        # value, replay this block from its start one checked iteration at a time (below).
        block_end = min(max_iter, (iteration // 10 + 1) * 10 + 1 if iteration % 10 else iteration + 1)
        u_start, v_start = u.copy(), v.copy()
        _iterate_in_place(u, v, agent_weights, b, k, block_end - iteration)
        finished = np.zeros(len(active), dtype=bool)
        checks_error = (block_end - 1) % 10 == 0  # POT checks the error after iterations 0, 10, 20, ...
        errors = _marginal_errors(u, v, b, k) if checks_error else None
        # A non-finite u or v makes every error non-finite, so a finite error needs no other look.
        if (errors is None or not np.isfinite(errors.sum())) and not np.isfinite(u.sum() + v.sum()):
            u, v, finished = _replay_with_checks(u_start, v_start, agent_weights[None, :], b, k, iteration, block_end)
            errors = _marginal_errors(u, v, b, k) if checks_error else None
        iteration = block_end
        if errors is not None:
            finished |= errors < stop_threshold
        if finished.any():
            u_out[active[finished]], v_out[active[finished]] = u[finished], v[finished]
            keep = ~finished
            active, u, v, b, k = active[keep], u[keep], v[keep], b[keep], k[keep]
            if len(active) == 0:
                break
    u_out[active], v_out[active] = u, v
    return u_out, v_out


def _marginal_errors(u: np.ndarray, v: np.ndarray, b: np.ndarray, k: np.ndarray) -> np.ndarray:
    """POT's stopping criterion per problem: ``||v * (K^T u) - b||``, ``(D,)``."""
    if len(u) == 1:
        residual = v[0] * np.dot(u[0], k[0]) - b[0]
        return np.sqrt(np.dot(residual, residual))[None]
    residual = v * np.matmul(u[:, None, :], k)[:, 0, :] - b
    return np.sqrt(np.einsum("dn,dn->d", residual, residual))


def _iterate_in_place(u: np.ndarray, v: np.ndarray, a: np.ndarray, b: np.ndarray, k: np.ndarray, count: int) -> None:
    """``count`` Sinkhorn-Knopp iterations on ``u (D, T)`` and ``v (D, N)``, written into them.

    Preallocated outputs and views keep each iteration at four numpy calls with no
    allocation: at ``T = 100`` the arithmetic is a few microseconds, as cheap as the calls.
    """
    problems, steps, width = k.shape
    if problems == 1:  # one demo: 1-D dot products dispatch faster than stacked matmuls
        u_1, v_1, b_1, k_1 = u[0], v[0], b[0], k[0]
        kernel_t_u_1, kernel_v_1 = np.empty(width), np.empty(steps)
        for _ in range(count):
            np.dot(u_1, k_1, out=kernel_t_u_1)
            np.divide(b_1, kernel_t_u_1, out=v_1)
            np.dot(k_1, v_1, out=kernel_v_1)
            np.divide(a, kernel_v_1, out=u_1)
        return
    kernel_t_u, kernel_v = np.empty((problems, 1, width)), np.empty((problems, steps, 1))
    u_row, u_column, v_row, v_column = u[:, None, :], u[:, :, None], v[:, None, :], v[:, :, None]
    b_row, a_column = b[:, None, :], a[None, :, None]
    for _ in range(count):
        np.matmul(u_row, k, out=kernel_t_u)
        np.divide(b_row, kernel_t_u, out=v_row)
        np.matmul(k, v_column, out=kernel_v)
        np.divide(a_column, kernel_v, out=u_column)


def _replay_with_checks(u: np.ndarray, v: np.ndarray, a: np.ndarray, b: np.ndarray, k: np.ndarray, start: int,
                        end: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """POT's per-iteration check: a problem whose update is not finite keeps its previous iterate and stops."""
    stopped = np.zeros(len(u), dtype=bool)
    for _ in range(start, end):
        kernel_t_u = np.matmul(u[:, None, :], k)[:, 0, :]
        v_next = b / kernel_t_u
        u_next = a / np.matmul(k, v_next[:, :, None])[:, :, 0]
        broken = ~(np.isfinite(u_next).all(axis=1) & np.isfinite(v_next).all(axis=1)) | (kernel_t_u == 0).any(axis=1)
        update = ~(stopped | broken)
        u = np.where(update[:, None], u_next, u)
        v = np.where(update[:, None], v_next, v)
        stopped |= broken
    return u, v, stopped


class OTRewarder:
    """OT rewards against fixed demonstrations; the demo with the highest summed reward wins.

    As in the public ROT and KOI code, one OT problem is solved per demonstration
    and the rewards of the best-matching one are kept (no averaging). The demo side
    (features, marginals) is checked and prepared once, here; each call then solves the
    problems with :func:`sinkhorn_batch`'s iterations, which give ``ot.sinkhorn``'s plans
    (tested to 1e-10) at less overhead per iteration.

    Args:
        experts: D arrays of shape ``(N_k, d)``; lengths may differ.
        expert_weights: D marginals ``(N_k,)`` (or None for uniform), or None for all uniform.
        reg, max_iter, stop_threshold: Sinkhorn settings, as in :func:`ot_rewards`.

    Raises:
        ValueError: no demos, bad features or weights (the message names which).

    Example:
        >>> import numpy as np
        >>> rng = np.random.default_rng(0)
        >>> demos = [rng.normal(size=(10, 3)), rng.normal(size=(12, 3))]
        >>> rewarder = OTRewarder(demos)
        >>> match = rewarder(demos[1] + 0.01)  # agent features (T, d) -> DemoMatch
        >>> match.demo_index, match.rewards.shape
        (1, (12,))
    """

    def __init__(self, experts: Sequence[np.ndarray], expert_weights: Sequence[np.ndarray | None] | None = None, *,
                 reg: float = 0.01, max_iter: int = 100, stop_threshold: float = 1e-9) -> None:
        if len(experts) == 0:
            raise ValueError("`experts` must hold at least one demonstration")
        if reg <= 0 or max_iter < 1:
            raise ValueError(f"`reg` must be > 0 and `max_iter` >= 1, got {reg} and {max_iter}")
        self.reg, self.max_iter, self.stop_threshold = reg, max_iter, stop_threshold
        self._expert_units = _expert_units(experts)
        self.widths = [len(e) for e in self._expert_units]
        self._nu = np.zeros((len(experts), max(self.widths)))  # (D, N_max): zero weight on padded columns
        for k, nu in enumerate(_demo_weights(expert_weights, self.widths)):
            self._nu[k, :len(nu)] = nu

    def __call__(self, agent: np.ndarray) -> DemoMatch:
        """The rewards of one agent episode ``(T, d)`` against the best-matching demo."""
        cost = _costs_against(_unit_rows(_check_features("agent", agent)), self._expert_units)
        widths = self.widths
        steps = cost.shape[1]
        kernel = _kernel(cost, self.reg)
        u, v = _sinkhorn_scalings(np.full(steps, 1.0 / steps), self._nu, kernel, widths, self.max_iter,
                                  self.stop_threshold)
        # reward_i = -sum_j u_i K_ij v_j C_ij: one product and one matrix-vector pass per demo; only
        # the chosen demo's plan is formed.
        rewards = -u * np.matmul(kernel * cost, v[:, :, None])[:, :, 0]
        summed = rewards.sum(axis=1)
        best = int(np.argmax(summed))
        width = widths[best]
        plan = u[best, :, None] * kernel[best, :, :width] * v[best, None, :width]
        marginal_error = float(np.abs(plan.sum(axis=0) - self._nu[best, :width]).sum())
        result = OTResult(rewards=rewards[best], plan=plan, cost=cost[best, :, :width].copy(),
                          total_cost=float(-summed[best]), marginal_error=marginal_error)
        return DemoMatch(rewards=rewards[best], demo_index=best, result=result, summed_rewards=summed)


def best_demo_rewards(
    agent: np.ndarray,
    experts: Sequence[np.ndarray],
    expert_weights: Sequence[np.ndarray | None] | None = None,
    *,
    reg: float = 0.01,
    max_iter: int = 100,
    stop_threshold: float = 1e-9,
) -> DemoMatch:
    """:class:`OTRewarder` for one episode: OT rewards against several demos, the best one wins.

    Args:
        agent: ``(T, d)`` agent features.
        experts, expert_weights, reg, max_iter, stop_threshold: as in :class:`OTRewarder`.

    Example:
        >>> import numpy as np
        >>> rng = np.random.default_rng(0)
        >>> demos = [rng.normal(size=(10, 3)), rng.normal(size=(12, 3))]
        >>> best_demo_rewards(demos[1], demos).demo_index
        1
    """
    return OTRewarder(experts, expert_weights, reg=reg, max_iter=max_iter, stop_threshold=stop_threshold)(agent)


class RewardScaler:
    """Scales OT rewards: a fixed factor, or one set once from the first episode.

    With ``fixed_scale=None`` (the paper's "reward scale factor 10"), the first
    episode fixes ``scale = target / |sum of its rewards|``, so that episode sums
    to ``-target``; every later episode uses the same scale. The scale is at most
    ``MAX_SCALE``: a first episode whose rewards sum to almost nothing (ORCA's coverage
    of an episode that covers nothing, 1e-40) would otherwise scale a good episode past float32.

    Example:
        >>> import numpy as np
        >>> scaler = RewardScaler(target=10.0)
        >>> float(scaler(np.array([-0.5, -1.5])).sum())
        -10.0
        >>> float(scaler(np.array([-1.0])).sum())
        -5.0
    """

    MAX_SCALE = 1e6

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
            self.scale = min(self.target / total, self.MAX_SCALE) if total > 0 else 1.0
        return rewards * self.scale
