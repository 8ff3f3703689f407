"""Learning-curve summaries over seeds: the tables of docs/benchmarks.md, from run directories.

Each run directory is a `koi-sb3 train` output (config.json, evaluations.csv); runs with the
same ``(task, label)`` are seeds of one setting. The evaluation at step 0 is the BC policy's, so
every summary also says how far fine-tuning ever fell below BC and where it ended.

Example:
    >>> summarise_runs({}, [10000])
    []
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["format_steps", "report_steps_for", "steps_to", "summarise_runs"]


def steps_to(steps: np.ndarray, success: np.ndarray, threshold: float) -> int | None:
    """The first evaluated step with success >= ``threshold``, or None.

    Example:
        >>> steps_to(np.array([0, 10, 20]), np.array([0.1, 0.6, 0.9]), 0.5)
        10
    """
    reached = np.flatnonzero(success >= threshold)
    return int(steps[reached[0]]) if reached.size else None


def report_steps_for(steps: int) -> list[int]:
    """The table's columns for a budget: a quarter, half, three quarters and all of it."""
    return sorted({steps // 4, steps // 2, 3 * steps // 4, steps})


def summarise_runs(groups: Mapping[tuple[str, str], Sequence[str | Path]], report_steps: Sequence[int]
                   ) -> list[dict[str, Any]]:
    """One record per ``(task, label)``: success at ``report_steps`` and over all evaluations (mean, std over
    seeds), steps to 50% and 80% per seed, and the BC level, largest fall below it and final minus it per seed.

    Runs with no evaluation yet are left out. A run shorter than a report step repeats its last evaluation there
    (``last_step`` says how far each got).
    """
    from koi_sb3.plots import read_run

    results = []
    for (task, label), run_dirs in sorted(groups.items()):
        runs = []
        for run_dir in run_dirs:
            if not (Path(run_dir) / "evaluations.csv").is_file():
                continue
            _, steps, success = read_run(Path(run_dir))
            if len(steps):
                runs.append((steps, success))
        if not runs:
            continue
        at = {}
        for step in report_steps:
            values = [float(np.interp(step, s, v)) for s, v in runs]
            at[str(step)] = {"mean": float(np.mean(values)), "std": float(np.std(values))}
        per_seed_mean = [float(np.mean(v)) for _, v in runs]
        bc_level = [float(v[0]) if s[0] == 0 else None for s, v in runs]
        worst_drop = [None if b is None or len(v) < 2 else round(b - float(np.min(v[1:])), 4)
                      for b, (_, v) in zip(bc_level, runs, strict=True)]
        final_minus_bc = [None if b is None else round(float(v[-1]) - b, 4)
                          for b, (_, v) in zip(bc_level, runs, strict=True)]
        results.append({
            "task": task, "method": label, "seeds": len(runs), "success_at": at,
            "mean_success": {"mean": float(np.mean(per_seed_mean)), "std": float(np.std(per_seed_mean))},
            "steps_to_50": [steps_to(s, v, 0.5) for s, v in runs],
            "steps_to_80": [steps_to(s, v, 0.8) for s, v in runs],
            "last_step": [int(s[-1]) for s, _ in runs], "bc_success": bc_level,
            "worst_drop_below_bc": worst_drop, "final_minus_bc": final_minus_bc,
        })
    return results


def format_steps(values: Sequence[int | None]) -> str:
    """``"mean (reached/seeds)"`` of steps-to-threshold values, or ``"never (0/n)"``."""
    reached = [v for v in values if v is not None]
    if not reached:
        return f"never (0/{len(values)})"
    return f"{np.mean(reached):.0f} ({len(reached)}/{len(values)})"
