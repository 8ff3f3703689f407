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

__all__ = ["Featurizer", "RelativeMetaWorldFeatures", "Standardizer", "relative_state"]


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


@dataclass(frozen=True)
class RelativeMetaWorldFeatures:
    """Meta-World state features that do not move with the task variation, standardised on the demos.

    A Meta-World observation holds absolute positions: hand ``[0:3]``, gripper ``[3]``, the
    first object ``[4:7]`` and its quaternion ``[7:11]``, the goal ``[36:39]``. Under random
    task variations one demo's absolute positions are its own variation's; matching them
    rewards replaying the demo's path, not doing its task. These features are what the task
    is about: hand minus object, object minus goal, the gripper, the object's orientation,
    and the hand's and object's displacement since the previous frame (``[18:21]`` and
    ``[22:25]`` are the previous frame's hand and object).

    Example:
        >>> demo = np.random.default_rng(0).normal(size=(20, 39))
        >>> features = RelativeMetaWorldFeatures.fit([demo])
        >>> features(demo).shape
        (20, 17)
        >>> shifted = demo.copy(); shifted[:, [0, 4, 18, 22, 36]] += 0.3  # everything moved along x
        >>> bool(np.allclose(features(shifted), features(demo)))
        True
    """

    standardizer: Standardizer

    @staticmethod
    def relative(observations: np.ndarray) -> np.ndarray:
        """``(N, 39) -> (N, 17)``: hand - object, object - goal, gripper, quaternion, both displacements."""
        obs = np.asarray(observations, dtype=np.float64)
        if obs.ndim != 2 or obs.shape[1] != 39:
            raise ValueError(f"relative Meta-World features need (N, 39) observations, got {obs.shape}")
        hand, gripper, obj, quaternion, goal = obs[:, 0:3], obs[:, 3:4], obs[:, 4:7], obs[:, 7:11], obs[:, 36:39]
        return np.concatenate([hand - obj, obj - goal, gripper, quaternion, hand - obs[:, 18:21],
                               obj - obs[:, 22:25]], axis=1)

    @classmethod
    def fit(cls, observations: Sequence[np.ndarray], min_std: float = 0.05) -> RelativeMetaWorldFeatures:
        return cls(Standardizer.fit([cls.relative(o) for o in observations], min_std=min_std))

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        return self.standardizer(self.relative(observations))


def relative_state(observations: np.ndarray) -> np.ndarray:
    """``(..., 39) -> (..., 11)``: a Meta-World state as the policy inputs ``policy_inputs=relative``.

    Hand minus object, object minus goal, the gripper and the object's quaternion: what the
    scripted experts act on, and nothing that moves with the task variation, so a policy cloned
    from one variation's demo meets the same inputs on the others. The previous frame's
    positions (``[18:36]``) are left out; whether the policy does better with the displacements
    they give (what ``features=relative`` compares) is not settled: docs/benchmarks.md, session 11.

    Example:
        >>> obs = np.random.default_rng(0).normal(size=(5, 39))
        >>> relative_state(obs).shape, relative_state(obs[0]).shape
        ((5, 11), (11,))
        >>> moved = obs.copy(); moved[:, [0, 4, 36]] += 0.3  # hand, object and goal moved along x
        >>> bool(np.allclose(relative_state(moved), relative_state(obs)))
        True
    """
    obs = np.asarray(observations, dtype=np.float64)
    if obs.shape[-1:] != (39,):
        raise ValueError(f"relative Meta-World inputs need 39-value observations, got shape {obs.shape}")
    hand, gripper, obj, quaternion, goal = obs[..., 0:3], obs[..., 3:4], obs[..., 4:7], obs[..., 7:11], obs[..., 36:39]
    return np.concatenate([hand - obj, obj - goal, gripper, quaternion], axis=-1)
