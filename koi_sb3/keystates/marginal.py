"""The KOI expert marginal: a Gaussian mixture around key states.

Two presets, because the paper and its public code differ:

``"public-code"`` (default, what the released KOI code runs)
    ``nu = 1/N + sum_i A_i * N(t; k_i, var_i)``, then renormalised; the "sigma"
    values 10 (semantic) and 25 (motion) are used as **variances**
    (standard deviations of about 3.2 and 5 steps).
``"paper"`` (equation 4 of the paper)
    ``nu = sum_i A_i * N(t; k_i, sigma_i^2) / sum_i A_i``, renormalised over the
    demo's steps; 10 and 25 are **standard deviations**, and there is no
    uniform floor, so states far from every key state get almost no mass.

Amplitudes are the paper's in both: 0.15 per semantic key state, 0.35 for the
last one (the task's goal), 0.05 per motion key state.

Example:
    >>> weights = koi_weights(100, semantic=(40, 99), motion=(20,))
    >>> round(float(weights.sum()), 12), int(weights.argmax())
    (1.0, 99)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any, Literal

import numpy as np

from koi_sb3.keystates.semantic import validate_key_states

__all__ = ["PRESETS", "MarginalParameters", "koi_weights"]


@dataclass(frozen=True)
class MarginalParameters:
    """How key states become the expert marginal."""

    semantic_amplitude: float = 0.15
    """Weight of each semantic key state but the last."""
    goal_amplitude: float = 0.35
    """Weight of the last semantic key state (the task's goal)."""
    motion_amplitude: float = 0.05
    """Weight of each motion key state."""
    semantic_spread: float = 10.0
    """Spread of the semantic Gaussians, read as ``spread_kind``."""
    motion_spread: float = 25.0
    """Spread of the motion Gaussians, read as ``spread_kind``."""
    spread_kind: Literal["variance", "std"] = "variance"
    """Whether the spreads are variances (public code) or standard deviations (paper)."""
    uniform_floor: bool = True
    """Start from the uniform 1/N before adding the Gaussians (public code)."""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


PRESETS: dict[str, MarginalParameters] = {
    "public-code": MarginalParameters(),
    "paper": MarginalParameters(spread_kind="std", uniform_floor=False),
}


def _gaussian(n: int, centre: int, variance: float) -> np.ndarray:
    t = np.arange(n, dtype=np.float64)
    return np.exp(-((t - centre) ** 2) / (2.0 * variance)) / np.sqrt(2.0 * np.pi * variance)


def koi_weights(
    n: int,
    semantic: Sequence[int],
    motion: Sequence[int] = (),
    preset: str | MarginalParameters = "public-code",
    **overrides: Any,
) -> np.ndarray:
    """The KOI marginal over a demo's ``n`` states.

    Args:
        n: number of expert states (``demo.num_states``).
        semantic: 0-based, strictly increasing semantic key states; the last is the goal.
            Empty gives the uniform (ROT) marginal.
        motion: 0-based motion key states.
        preset: ``"public-code"`` (default), ``"paper"``, or a :class:`MarginalParameters`.
        **overrides: fields of :class:`MarginalParameters` to change, e.g. ``goal_amplitude=0.5``.

    Returns:
        ``(n,)`` float64 weights, non-negative, summing to 1.
    """
    if n < 1:
        raise ValueError(f"`n` must be >= 1, got {n}")
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise ValueError(f"unknown marginal preset {preset!r}; choose one of {sorted(PRESETS)}")
        parameters = PRESETS[preset]
    else:
        parameters = preset
    if overrides:
        parameters = replace(parameters, **overrides)
    semantic = validate_key_states(semantic, n, "semantic key states")
    motion = tuple(sorted(validate_key_states(sorted(set(motion)), n, "motion key states")))
    if not semantic:
        return np.full(n, 1.0 / n)

    def variance(spread: float) -> float:
        if spread <= 0:
            raise ValueError(f"Gaussian spreads must be > 0, got {spread}")
        return spread if parameters.spread_kind == "variance" else spread**2

    amplitudes = [parameters.semantic_amplitude] * (len(semantic) - 1) + [parameters.goal_amplitude]
    components = [(a, k, variance(parameters.semantic_spread)) for a, k in zip(amplitudes, semantic, strict=True)]
    components += [(parameters.motion_amplitude, k, variance(parameters.motion_spread)) for k in motion]
    weights = np.full(n, 1.0 / n) if parameters.uniform_floor else np.zeros(n)
    for amplitude, centre, var in components:
        weights += amplitude * _gaussian(n, centre, var)
    return weights / weights.sum()
