"""Statistics that can decide between methods, with rliable: IQM with stratified bootstrap intervals, and the
probability of improvement of one method over another.

Each score is one seed's (a run's) final success, or its mean over the evaluations. Intervals are rliable's
stratified bootstrap 95% percentile intervals over seeds (stratified by task where there are several).

Two methods whose runs start from the same BC per seed are *paired*. rliable's probability of improvement
compares every run of one method with every run of the other (Mann-Whitney), which on paired seeds mixes the
spread between BC policies into the comparison: a method ahead on every seed by a little scores near 0.5 when
the seeds' BC levels differ by a lot. Paired, the probability of improvement is the share of seeds on which
the method beats the baseline (ties half), with the bootstrap drawing the same seeds for both.

Example:
    >>> import numpy as np
    >>> koi, rot = np.array([0.9, 0.8, 0.7, 0.95]), np.array([0.5, 0.6, 0.4, 0.55])
    >>> iqm = interquartile_mean(koi, reps=500)
    >>> round(iqm.point, 3), iqm.low <= iqm.point <= iqm.high
    (0.85, True)
    >>> probability_of_improvement(koi, rot, paired=True, reps=500).point
    1.0
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = ["Interval", "compare_records", "enough_seeds", "interquartile_mean", "probability_of_improvement",
           "record_intervals"]

REPS = 5000  # bootstrap replications: intervals stable to about 0.01 at 8 seeds


@dataclass(frozen=True)
class Interval:
    """A point estimate with its 95% bootstrap interval ``[low, high]``."""

    point: float
    low: float
    high: float

    def cell(self, digits: int = 2) -> str:
        """``0.85 [0.75, 0.93]``."""
        return f"{self.point:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]"

    def excludes(self, value: float) -> bool:
        return not self.low <= value <= self.high


def _rliable() -> tuple[Any, Any]:
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    from rliable import library, metrics

    return library, metrics


def _intervals(library: Any, scores: Mapping[str, Any], func: Any, reps: int, seed: int) -> tuple[Any, Any]:
    state = np.random.get_state()  # noqa: NPY002 (rliable draws from the global generator)
    np.random.seed(seed)  # noqa: NPY002 (rliable draws its runs from the global generator)
    try:
        with warnings.catch_warnings():
            # arch (rliable's bootstrap) warns that RandomState is deprecated; it is what rliable passes.
            warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)
            return library.get_interval_estimates(scores, func, reps=reps, random_state=np.random.RandomState(seed))
    finally:
        np.random.set_state(state)  # noqa: NPY002


def _matrix(scores: np.ndarray | Sequence[Sequence[float]]) -> np.ndarray:
    """``(seeds,)`` or ``(seeds, tasks)`` scores as rliable's ``(runs, tasks)`` matrix."""
    matrix = np.asarray(scores, dtype=np.float64)
    matrix = matrix[:, None] if matrix.ndim == 1 else matrix
    if matrix.ndim != 2 or matrix.shape[0] < 1 or not np.isfinite(matrix).all():
        raise ValueError(f"scores must be a finite (seeds,) or (seeds, tasks) array, got shape {np.shape(scores)}")
    return matrix


def interquartile_mean(scores: np.ndarray | Sequence[Sequence[float]], *, reps: int = REPS,
                       seed: int = 0) -> Interval:
    """The IQM of ``(seeds,)`` or ``(seeds, tasks)`` scores with rliable's stratified bootstrap 95% interval."""
    library, metrics = _rliable()
    matrix = _matrix(scores)
    points, intervals = _intervals(library, {"m": matrix}, lambda x: np.array([metrics.aggregate_iqm(x)]), reps,
                                   seed)
    return Interval(float(points["m"][0]), float(intervals["m"][0, 0]), float(intervals["m"][1, 0]))


def probability_of_improvement(x: np.ndarray | Sequence[Sequence[float]], y: np.ndarray | Sequence[Sequence[float]],
                               *, paired: bool, reps: int = REPS, seed: int = 0) -> Interval:
    """P(X > Y) (ties count half, averaged over tasks) with a 95% stratified bootstrap interval.

    ``paired``: row ``i`` of ``x`` and of ``y`` are one seed's two runs from the same BC; P is the share of
    seeds with ``x_i > y_i`` and the bootstrap draws rows of both together. Unpaired: rliable's
    ``probability_of_improvement`` (every run of X against every run of Y), each method's seeds drawn on
    their own.
    """
    library, metrics = _rliable()
    a, b = _matrix(x), _matrix(y)
    if a.shape[1] != b.shape[1] or (paired and a.shape != b.shape):
        raise ValueError(f"scores of shapes {a.shape} and {b.shape} cannot be compared"
                         + (" seed by seed (paired)" if paired else ""))
    if paired:
        # Each seed's outcome (1 ahead, 0.5 tied, 0 behind) is one score; rliable's stratified bootstrap of their
        # mean then draws seeds, both methods of a seed together.
        outcomes = (a > b) + 0.5 * (a == b)
        points, intervals = _intervals(library, {"x,y": outcomes}, lambda s: np.array([np.mean(s)]), reps, seed)
        point, low, high = points["x,y"][0], intervals["x,y"][0, 0], intervals["x,y"][1, 0]
    else:
        point = metrics.probability_of_improvement(a, b)
        rng = np.random.default_rng(seed)
        draws = [metrics.probability_of_improvement(a[rng.integers(0, len(a), len(a))],
                                                    b[rng.integers(0, len(b), len(b))]) for _ in range(reps)]
        low, high = np.percentile(draws, [2.5, 97.5])
    return Interval(float(point), float(low), float(high))


def compare_records(records: Sequence[Mapping[str, Any]], method: str, baseline: str, *,
                    score: str = "mean_success_per_seed", reps: int = REPS) -> list[dict[str, Any]]:
    """Per task where both have runs: each method's IQM and the probability of improvement of ``method`` over
    ``baseline`` on ``score`` (a per-seed list of :func:`koi_sb3.runs.summary.summarise_runs`' records).

    Seeds are matched by ``seed_ids``; the comparison is paired when every matched pair started from the same BC
    (equal step-0 returns, ``bc_return_per_seed``). ``decided``: the interval excludes 0.5 or is narrower than
    +-0.1, with enough seeds to decide anything (:func:`enough_seeds`).
    """
    by_key = {(r["task"], r["method"]): r for r in records}
    rows = []
    for task in sorted({r["task"] for r in records}):
        if (task, method) not in by_key or (task, baseline) not in by_key:
            continue
        ours, theirs = by_key[(task, method)], by_key[(task, baseline)]
        ours_seeds = dict(zip(ours["seed_ids"], range(len(ours["seed_ids"])), strict=True))
        shared = [(ours_seeds[s], j) for j, s in enumerate(theirs["seed_ids"]) if s in ours_seeds]
        same_bc = bool(shared) and all(
            ours["bc_return_per_seed"][i] is not None
            and ours["bc_return_per_seed"][i] == theirs["bc_return_per_seed"][j] for i, j in shared)
        x = np.array([ours[score][i] for i, _ in shared]) if same_bc else np.array(ours[score])
        y = np.array([theirs[score][j] for _, j in shared]) if same_bc else np.array(theirs[score])
        if min(len(x), len(y)) == 0 or any(v is None for v in [*x, *y]):
            continue
        improvement = probability_of_improvement(x.astype(float), y.astype(float), paired=same_bc, reps=reps)
        rows.append({"task": task, "method": method, "baseline": baseline, "score": score, "paired": same_bc,
                     "seeds": [len(x), len(y)], "iqm": asdict(interquartile_mean(x.astype(float), reps=reps)),
                     "baseline_iqm": asdict(interquartile_mean(y.astype(float), reps=reps)),
                     "probability_of_improvement": asdict(improvement),
                     "decided": enough_seeds(len(x), len(y), paired=same_bc)
                     and (improvement.excludes(0.5) or improvement.high - improvement.low < 0.2)})
    return rows


def enough_seeds(seeds: int, baseline_seeds: int, *, paired: bool) -> bool:
    """Whether the samples are large enough that the most lopsided outcome would pass an exact test at 5%: the
    sign test of the paired seeds, or Mann-Whitney's test of the two methods' runs.

    The bootstrap cannot tell: two seeds that agree resample to an interval of width 0. Paired, it takes 6
    seeds (all 6 ahead: p = 2 / 2**6 = 0.031); unpaired, 4 runs a side (p = 2 / C(8, 4) = 0.029).

    Example:
        >>> enough_seeds(5, 5, paired=True), enough_seeds(6, 6, paired=True), enough_seeds(4, 4, paired=False)
        (False, True, True)
    """
    lopsided = 2 * 0.5 ** seeds if paired else 2 / math.comb(seeds + baseline_seeds, seeds)
    return lopsided < 0.05


SCORES = {"final": "final_per_seed", "all evaluations": "mean_success_per_seed",
          "actor final": "actor_final_per_seed", "actor all evaluations": "actor_mean_success_per_seed"}


def record_intervals(record: Mapping[str, Any], *, reps: int = REPS) -> dict[str, dict[str, float] | None]:
    """The IQM over seeds, with its interval, of each score in :data:`SCORES` of one summary record (None where
    the record lacks that score, as runs without actor-alone evaluations do)."""
    out: dict[str, dict[str, float] | None] = {}
    for name, key in SCORES.items():
        values = record.get(key)
        usable = values is not None and len(values) > 0 and all(v is not None for v in values)
        out[name] = asdict(interquartile_mean(np.array(values, dtype=float), reps=reps)) if usable else None
    return out
