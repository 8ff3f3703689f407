"""Motion key states ("how to do"): the most intense motion between two semantic key states.

``magnitudes[t]`` measures the motion from state ``t - 1`` to state ``t``
(``magnitudes[0] = 0``). In each interval between consecutive semantic key
states, ``0 -> s_1``, ``s_1 -> s_2``, ..., the motion key state is the state
strictly inside the interval with the largest magnitude (the paper's
``I^m_p in (I^s_{p-1}, I^s_p)``); an interval with no state inside gets none,
and there is none after the last semantic key state.

Example:
    >>> import numpy as np
    >>> frames = np.zeros((12, 32, 32, 3), dtype=np.uint8)
    >>> frames[:6, 4:12, 4:12] = 255      # a square ...
    >>> frames[6:, 4:12, 16:24] = 255     # ... that jumps at state 6
    >>> motion_key_states(flow_magnitudes(frames), semantic=(11,))
    (6,)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import cv2
import numpy as np

__all__ = [
    "FarnebackParameters",
    "flow_magnitudes",
    "motion_key_states",
    "state_change_magnitudes",
    "uniform_motion_key_states",
]


@dataclass(frozen=True)
class FarnebackParameters:
    """``cv2.calcOpticalFlowFarneback`` settings; the defaults are the public KOI code's (one scale)."""

    pyr_scale: float = 0.0
    levels: int = 0
    winsize: int = 5
    iterations: int = 5
    poly_n: int = 7
    poly_sigma: float = 1.2
    gaussian: bool = True

    def as_dict(self) -> dict[str, float | int | bool]:
        return asdict(self)


def _grey(frame: np.ndarray) -> np.ndarray:
    if frame.ndim == 2:
        return frame.astype(np.uint8)
    return cv2.cvtColor(np.ascontiguousarray(frame, dtype=np.uint8), cv2.COLOR_RGB2GRAY)


def flow_magnitudes(frames: np.ndarray, parameters: FarnebackParameters | None = None) -> np.ndarray:
    """Farneback optical-flow magnitude between consecutive frames.

    Args:
        frames: ``(N + 1, H, W, 3)`` uint8 RGB (or ``(N + 1, H, W)`` grey) frames.
        parameters: Farneback settings; the public KOI code's when None.

    Returns:
        ``(N + 1,)`` float64: ``[0, |F(f_0, f_1)|, |F(f_1, f_2)|, ...]``, the norm of
        the whole flow field from the previous frame to this one.
    """
    frames = np.asarray(frames)
    if frames.ndim not in (3, 4) or frames.shape[0] < 2:
        raise ValueError(f"`frames` must be (N + 1, H, W[, 3]) with at least 2 frames, got shape {frames.shape}")
    p = parameters or FarnebackParameters()
    flags = cv2.OPTFLOW_FARNEBACK_GAUSSIAN if p.gaussian else 0
    grey = [_grey(f) for f in frames]
    magnitudes = np.zeros(len(grey))
    for t in range(1, len(grey)):
        flow = cv2.calcOpticalFlowFarneback(grey[t - 1], grey[t], None, p.pyr_scale, p.levels, p.winsize,
                                            p.iterations, p.poly_n, p.poly_sigma, flags)
        magnitudes[t] = float(np.linalg.norm(flow))
    return magnitudes


def state_change_magnitudes(observations: np.ndarray) -> np.ndarray:
    """For envs without frames: ``|s_t - s_{t-1}|`` per state, ``(N + 1,)`` with a leading 0.

    Example:
        >>> state_change_magnitudes(np.array([[0.0], [1.0], [3.0]]))
        array([0., 1., 2.])
    """
    observations = np.asarray(observations, dtype=np.float64)
    if observations.ndim != 2 or observations.shape[0] < 2:
        raise ValueError(f"`observations` must be (N + 1, d) with N >= 1, got shape {observations.shape}")
    return np.concatenate([[0.0], np.linalg.norm(np.diff(observations, axis=0), axis=1)])


def motion_key_states(magnitudes: np.ndarray, semantic: Sequence[int]) -> tuple[int, ...]:
    """The state of largest motion strictly inside each interval ``(s_{p-1}, s_p)``, ``s_0 = 0``.

    Args:
        magnitudes: ``(N + 1,)`` per-state motion magnitudes (see :func:`flow_magnitudes`).
        semantic: strictly increasing semantic key states.

    Returns:
        Strictly increasing motion key-state indices, at most one per interval.
    """
    magnitudes = np.asarray(magnitudes, dtype=np.float64)
    motion = []
    previous = 0
    for key in semantic:
        if key - previous >= 2:
            motion.append(previous + 1 + int(np.argmax(magnitudes[previous + 1: key])))
        previous = key
    return tuple(motion)


def uniform_motion_key_states(num_states: int, semantic: Sequence[int], every: int = 5) -> tuple[int, ...]:
    """Ablation: a motion key state every ``every`` steps up to the last semantic key state.

    States that are already semantic key states are skipped.

    Example:
        >>> uniform_motion_key_states(31, semantic=(10, 30), every=5)
        (5, 15, 20, 25)
    """
    if every < 1:
        raise ValueError(f"`every` must be >= 1, got {every}")
    last = semantic[-1] if len(semantic) else num_states - 1
    chosen = set(semantic)
    return tuple(i for i in range(every, last, every) if i not in chosen)
