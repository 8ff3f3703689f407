"""Featurizers: what the OT cost compares. Any callable ``(T, d) -> (T, f)`` will do.

Example:
    >>> import numpy as np
    >>> standardizer = Standardizer.fit([np.array([[0.0, 1.0], [2.0, 1.0]])], min_std=0.5)
    >>> standardizer(np.array([[1.0, 1.0], [3.0, 2.0]]))
    array([[0., 0.],
           [2., 2.]])
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

__all__ = ["Featurizer", "Standardizer"]


class Featurizer(Protocol):
    """Maps ``(T, d)`` flattened observations to ``(T, f)`` features for the cosine cost."""

    def __call__(self, observations: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class Standardizer:
    """Per-dimension ``(x - mean) / std``, fitted on the demonstrations' states.

    The cosine cost on raw observations mixes units (positions, a gripper value,
    zero padding); standardising puts every dimension on the scale of its
    variation in the demos. Dimensions that barely vary in the demos (padding,
    a fixed goal) get ``std = min_std`` so they cannot dominate.

    Attributes:
        mean: ``(d,)``.
        std: ``(d,)``, all >= ``min_std``.
    """

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, observations: Sequence[np.ndarray], min_std: float = 0.05) -> Standardizer:
        """Fit on one or more ``(N_k, d)`` arrays of states."""
        if len(observations) == 0:
            raise ValueError("Standardizer.fit needs at least one array of observations")
        if min_std <= 0:
            raise ValueError(f"`min_std` must be > 0, got {min_std}")
        stacked = np.concatenate([np.asarray(o, dtype=np.float64) for o in observations], axis=0)
        return cls(mean=stacked.mean(axis=0), std=np.maximum(stacked.std(axis=0), min_std))

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        return (np.asarray(observations, dtype=np.float64) - self.mean) / self.std
