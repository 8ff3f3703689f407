"""Meta-World's OT features and policy inputs: positions relative to the object and the goal.

Under random task variations the absolute positions are the demo's variation's; relative ones
(hand minus object, object minus goal) are the same on every variation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from koi_sb3.ot.features import Standardizer

__all__ = ["SECOND_OBJECT_TASKS", "RelativeMetaWorldFeatures", "relative_state"]

# The tasks whose observations fill the second object's slot ([11:18]: position and quaternion). Every other
# v3 task leaves it zero, and there "hand minus second object" would be the hand's absolute position.
# tests/test_metaworld_tasks.py checks this set against every task's expert demo.
SECOND_OBJECT_TASKS = frozenset({"hammer-v3", "stick-pull-v3", "stick-push-v3"})


@dataclass(frozen=True)
class RelativeMetaWorldFeatures:
    """Meta-World state features that do not move with the task variation, standardised on the demos.

    A Meta-World observation holds absolute positions: hand ``[0:3]``, gripper ``[3]``, the
    first object ``[4:7]`` and its quaternion ``[7:11]``, the goal ``[36:39]``. Under random
    task variations one demo's absolute positions are its own variation's; matching them
    rewards replaying the demo's path, not doing its task. These features are what the task
    is about: hand minus object, object minus goal, the gripper, the object's orientation,
    and the hand's and object's displacement since the previous frame (``[18:21]`` and
    ``[22:25]`` are the previous frame's hand and object). With ``second_object`` (the tasks of
    :data:`SECOND_OBJECT_TASKS`) the same four terms of the second object ``[11:18]`` follow:
    30 features instead of 17.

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
    second_object: bool = False

    @staticmethod
    def relative(observations: np.ndarray, second_object: bool = False) -> np.ndarray:
        """``(N, 39) -> (N, 17)`` (30 with ``second_object``): hand - object, object - goal, gripper, quaternion,
        both displacements, then the second object's hand - object, object - goal, quaternion, displacement."""
        obs = np.asarray(observations, dtype=np.float64)
        if obs.ndim != 2 or obs.shape[1] != 39:
            raise ValueError(f"relative Meta-World features need (N, 39) observations, got {obs.shape}")
        hand, gripper, obj, quaternion, goal = obs[:, 0:3], obs[:, 3:4], obs[:, 4:7], obs[:, 7:11], obs[:, 36:39]
        parts = [hand - obj, obj - goal, gripper, quaternion, hand - obs[:, 18:21], obj - obs[:, 22:25]]
        if second_object:
            second = obs[:, 11:14]
            parts += [hand - second, second - goal, obs[:, 14:18], second - obs[:, 29:32]]
        return np.concatenate(parts, axis=1)

    @classmethod
    def fit(cls, observations: Sequence[np.ndarray], min_std: float = 0.05,
            second_object: bool = False) -> RelativeMetaWorldFeatures:
        return cls(Standardizer.fit([cls.relative(o, second_object) for o in observations], min_std=min_std),
                   second_object)

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        return self.standardizer(self.relative(observations, self.second_object))


def relative_state(observations: np.ndarray, second_object: bool = False) -> np.ndarray:
    """``(..., 39) -> (..., 11)``: a Meta-World state as the policy inputs ``policy_inputs=relative``.

    Hand minus object, object minus goal, the gripper and the object's quaternion: what the
    scripted experts act on, and nothing that moves with the task variation, so a policy cloned
    from one variation's demo meets the same inputs on the others. The previous frame's
    positions (``[18:36]``) are left out. With ``second_object`` (the tasks of
    :data:`SECOND_OBJECT_TASKS`) hand minus the second object, it minus the goal and its
    quaternion follow: 21 values.

    Example:
        >>> obs = np.random.default_rng(0).normal(size=(5, 39))
        >>> relative_state(obs).shape, relative_state(obs[0]).shape
        ((5, 11), (11,))
        >>> moved = obs.copy(); moved[:, [0, 4, 36]] += 0.3  # hand, object and goal moved along x
        >>> bool(np.allclose(relative_state(moved), relative_state(obs)))
        True
        >>> relative_state(obs, second_object=True).shape
        (5, 21)
    """
    obs = np.asarray(observations, dtype=np.float64)
    if obs.shape[-1:] != (39,):
        raise ValueError(f"relative Meta-World inputs need 39-value observations, got shape {obs.shape}")
    hand, gripper, obj, quaternion, goal = obs[..., 0:3], obs[..., 3:4], obs[..., 4:7], obs[..., 7:11], obs[..., 36:39]
    parts = [hand - obj, obj - goal, gripper, quaternion]
    if second_object:
        second = obs[..., 11:14]
        parts += [hand - second, second - goal, obs[..., 14:18]]
    return np.concatenate(parts, axis=-1)
