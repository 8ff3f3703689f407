"""Semantic key states ("what to do"): one demo index per subgoal, in time order.

Every source is a small callable object satisfying :class:`SemanticSource`:
``source(demo) -> tuple[int, ...]`` of strictly increasing 0-based indices into
``demo.observations``; the last one marks the task's goal. ``source.describe()``
returns the JSON-able record of how they were chosen. The vision-language-model
source (the paper's SDM) plugs in through the same protocol.

Example:
    >>> import numpy as np
    >>> from koi_sb3.demos import Demonstration
    >>> demo = Demonstration(np.zeros((31, 2)), np.zeros((30, 1)))
    >>> UniformSemantic(every=10)(demo)
    (10, 20, 30)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import pairwise
from typing import Any, Protocol, runtime_checkable

import numpy as np

from koi_sb3.demos import Demonstration

__all__ = [
    "InfoFlagSemantic",
    "ManualSemantic",
    "SemanticSource",
    "UVDSemantic",
    "UniformSemantic",
    "validate_key_states",
]


@runtime_checkable
class SemanticSource(Protocol):
    """Chooses semantic key states on a demonstration."""

    def __call__(self, demo: Demonstration) -> tuple[int, ...]:
        """Strictly increasing 0-based indices into ``demo.observations``."""
        ...

    def describe(self) -> dict[str, Any]:
        """``{"source": name, **parameters}``, saved beside the key states."""
        ...


def validate_key_states(indices: Sequence[int], num_states: int, name: str = "key states") -> tuple[int, ...]:
    """Check 0-based indices: integers inside ``[0, num_states)`` and strictly increasing.

    Example:
        >>> validate_key_states([3, 9], num_states=10)
        (3, 9)
    """
    values = tuple(int(i) for i in indices)
    if any(int(i) != i for i in indices):
        raise ValueError(f"{name} must be integers, got {list(indices)}")
    outside = [i for i in values if not 0 <= i < num_states]
    if outside:
        raise ValueError(
            f"{name} {outside} are outside the demonstration: indices are 0-based and must lie in "
            f"[0, {num_states - 1}]"
        )
    if any(b <= a for a, b in pairwise(values)):
        raise ValueError(f"{name} must be strictly increasing (one per subgoal, in time order), got {list(values)}")
    return values


@dataclass(frozen=True)
class ManualSemantic:
    """Human-annotated key states: the given 0-based indices (the paper's "human annotation" ablation)."""

    indices: tuple[int, ...]

    def __call__(self, demo: Demonstration) -> tuple[int, ...]:
        if len(self.indices) == 0:
            raise ValueError("manual semantic key states: give at least one index (the task's goal)")
        return validate_key_states(self.indices, demo.num_states, "manual semantic key states")

    def describe(self) -> dict[str, Any]:
        return {"source": "manual", "indices": list(self.indices)}


@dataclass(frozen=True)
class UniformSemantic:
    """A key state every ``every`` steps, plus the final state as the goal (the "w/o both" ablation)."""

    every: int = 10

    def __call__(self, demo: Demonstration) -> tuple[int, ...]:
        if self.every < 1:
            raise ValueError(f"uniform semantic key states: `every` must be >= 1, got {self.every}")
        last = demo.num_states - 1
        indices = [*range(self.every, last, self.every), last]
        return validate_key_states(indices, demo.num_states)

    def describe(self) -> dict[str, Any]:
        return {"source": "uniform", "every": self.every}


@dataclass(frozen=True)
class InfoFlagSemantic:
    """The first state at which each boolean info flag turns true (simulator signals).

    ``demo.infos[flag][t]`` comes with ``observations[t + 1]``, so a flag first
    true at step ``t`` gives key state ``t + 1``. For Meta-World, ``("grasp_success",
    "success")`` marks "grasp the handle" and "task done".
    """

    flags: tuple[str, ...] = ("grasp_success", "success")

    def __call__(self, demo: Demonstration) -> tuple[int, ...]:
        if len(self.flags) == 0:
            raise ValueError("info-flag semantic key states: give at least one flag name")
        indices = []
        for flag in self.flags:
            if flag not in demo.infos:
                recorded = ", ".join(sorted(demo.infos)) or "none"
                raise ValueError(
                    f"info flag {flag!r} is not recorded in the demonstration (recorded: {recorded}): name flags it "
                    "records in `semantic_flags`, or choose semantic auto (uvd where there are no flags), uvd, "
                    "uniform or manual"
                )
            true_steps = np.flatnonzero(np.asarray(demo.infos[flag]) > 0)
            if true_steps.size == 0:
                raise ValueError(f"info flag {flag!r} never turns true in the demonstration (for an env without "
                                 "subgoal flags choose another semantic source: uvd, uniform or manual)")
            indices.append(int(true_steps[0]) + 1)
        return validate_key_states(indices, demo.num_states, f"key states from info flags {list(self.flags)}")

    def describe(self) -> dict[str, Any]:
        return {"source": "info", "flags": list(self.flags)}


def _default_embedding(demo: Demonstration) -> np.ndarray:
    return np.asarray(demo.observations, dtype=np.float64)


@dataclass(frozen=True)
class UVDSemantic:
    """UVD-style decomposition (Zhang et al. 2023) on any per-step embedding.

    Walking back from the goal (the last state), the distance of each earlier
    embedding to the current subgoal decreases monotonically while the demo
    makes progress towards it; where that monotonicity breaks (beyond
    ``tolerance``, relative to the distance range), the state after the break
    becomes the previous subgoal. Subgoals closer than ``min_interval`` steps
    are merged.

    Args:
        embed: ``demo -> (N + 1, e)`` embeddings; the raw observations when None
            (pass e.g. a pretrained visual encoder over ``demo.frames``).
        tolerance: relative rise of the distance tolerated before a break.
        min_interval: the fewest steps between two subgoals.
    """

    embed: Callable[[Demonstration], np.ndarray] | None = None
    tolerance: float = 0.05
    min_interval: int = 10
    embedding_name: str = "observations"

    def __call__(self, demo: Demonstration) -> tuple[int, ...]:
        embedding = np.asarray((self.embed or _default_embedding)(demo), dtype=np.float64)
        if embedding.ndim != 2 or embedding.shape[0] != demo.num_states:
            raise ValueError(f"UVD embedding must have shape ({demo.num_states}, e), got {embedding.shape}")
        goal = demo.num_states - 1
        subgoals = [goal]
        while True:
            distance = np.linalg.norm(embedding[: goal + 1] - embedding[goal], axis=1)
            slack = self.tolerance * max(float(distance.max()), 1e-12)
            # Going back in time the distance to the subgoal should keep growing; the first
            # step where it falls instead (far enough from the subgoal) starts this subgoal's phase.
            t = goal - self.min_interval
            while t >= self.min_interval and distance[t - 1] >= distance[t] - slack:
                t -= 1
            if t < self.min_interval:
                break
            subgoals.append(t)
            goal = t
        indices = sorted(subgoals)
        return validate_key_states(indices, demo.num_states, "UVD key states")

    def describe(self) -> dict[str, Any]:
        return {"source": "uvd", "embedding": self.embedding_name, "tolerance": self.tolerance,
                "min_interval": self.min_interval}
