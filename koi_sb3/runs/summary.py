"""Learning-curve summaries over seeds, from run directories: the sweep tables.

Each run directory is a `koi-sb3 train` output (config.json, evaluations.csv); runs with the
same ``(task, label)`` are seeds of one setting. The evaluation at step 0 is the BC policy's, so
every summary also says how far fine-tuning ever fell below BC and where it ended.

Example:
    >>> summarise_runs({}, [10000])
    []
"""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from koi_sb3.runs.run_dir import describe_cpu

__all__ = ["format_steps", "pool_records", "report_steps_for", "steps_to", "summarise_runs"]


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
    ``seed_ids`` (each run's config.json ``seed``, None where it has none) and ``mean_success_per_seed`` let
    two records be compared on the seeds both have (:func:`judge_criteria`); ``cpu_per_seed`` names the CPU
    each ran on (:func:`koi_sb3.runs.run_dir.describe_cpu`; None for runs that did not record it), and
    ``bc_return_per_seed`` the step-0 evaluation's mean return (None without one): two runs whose BC
    evaluations return the same to every digit started from one BC policy, whatever CPU they ran on.
    ``final_per_seed`` is each seed's last evaluation; ``actor_mean_success_per_seed`` and
    ``actor_final_per_seed`` the same of the actor alone (None where evaluations.csv has no actor columns).

    Runs with no evaluation yet are left out. A run shorter than a report step repeats its last evaluation there
    (``last_step`` says how far each got).
    """
    from koi_sb3.runs.plots import read_run

    results = []
    for (task, label), run_dirs in sorted(groups.items()):
        runs, seed_ids, cpus, bc_returns, actors = [], [], [], [], []
        for run_dir in run_dirs:
            if not (Path(run_dir) / "evaluations.csv").is_file():
                continue
            config, steps, success = read_run(Path(run_dir))
            if len(steps):
                runs.append((steps, success))
                seed_ids.append(config.get("seed"))
                cpus.append(describe_cpu(config.get("cpu")))
                bc_returns.append(_step_zero_return(Path(run_dir)))
                actors.append(_actor_success(Path(run_dir)))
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
            "seed_ids": seed_ids, "mean_success_per_seed": per_seed_mean, "cpu_per_seed": cpus,
            "bc_return_per_seed": bc_returns,
            "steps_to_50": [steps_to(s, v, 0.5) for s, v in runs],
            "steps_to_80": [steps_to(s, v, 0.8) for s, v in runs],
            "last_step": [int(s[-1]) for s, _ in runs], "bc_success": bc_level,
            "worst_drop_below_bc": worst_drop, "final_minus_bc": final_minus_bc,
            "final_per_seed": [float(v[-1]) for _, v in runs],
            "actor_mean_success_per_seed": [None if a is None else float(np.mean(a)) for a in actors],
            "actor_final_per_seed": [None if a is None else float(a[-1]) for a in actors],
        })
    return results


def _actor_success(run_dir: Path) -> np.ndarray | None:
    """The actor-alone success of each evaluation, in step order; None for a file without it (or no success)."""
    with (run_dir / "evaluations.csv").open() as rows:
        table = sorted(csv.DictReader(rows), key=lambda row: float(row["step"]))
    if not table or not all(row.get("actor_success_rate") for row in table):
        return None
    return np.array([float(row["actor_success_rate"]) for row in table])


def _step_zero_return(run_dir: Path) -> float | None:
    """The mean return of a run's step-0 (BC) evaluation, as evaluations.csv has it, or None."""
    with (run_dir / "evaluations.csv").open() as rows:
        for row in csv.DictReader(rows):
            if float(row["step"]) == 0 and row.get("mean_return"):
                return float(row["mean_return"])
    return None


def format_steps(values: Sequence[int | None]) -> str:
    """``"mean (reached/seeds)"`` of steps-to-threshold values, or ``"never (0/n)"``."""
    reached = [v for v in values if v is not None]
    if not reached:
        return f"never (0/{len(values)})"
    return f"{np.mean(reached):.0f} ({len(reached)}/{len(values)})"


def _pooled_stat(parts: Sequence[tuple[int, Mapping[str, float]]]) -> dict[str, float]:
    """Mean and (population) std over all seeds of ``(seeds, {"mean", "std"})`` parts of disjoint seeds."""
    total = sum(n for n, _ in parts)
    mean = sum(n * stat["mean"] for n, stat in parts) / total
    square = sum(n * (stat["std"] ** 2 + stat["mean"] ** 2) for n, stat in parts) / total
    return {"mean": mean, "std": float(np.sqrt(max(square - mean**2, 0.0)))}


def pool_records(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """One :func:`summarise_runs` record from records of one task and label that hold *disjoint* seeds (for
    instance two batches of seeds run at different times): per-seed lists are joined, means and stds over
    seeds are those of all the seeds together.

    Example:
        >>> a = {"task": "t", "method": "rot", "seeds": 2, "success_at": {"10": {"mean": 0.2, "std": 0.1}},
        ...      "mean_success": {"mean": 0.2, "std": 0.1}, "bc_success": [0.1, 0.3]}
        >>> b = {**a, "seeds": 1, "success_at": {"10": {"mean": 0.5, "std": 0.0}},
        ...      "mean_success": {"mean": 0.5, "std": 0.0}, "bc_success": [0.2]}
        >>> pooled = pool_records([a, b])
        >>> pooled["seeds"], round(pooled["mean_success"]["mean"], 2), pooled["bc_success"]
        (3, 0.3, [0.1, 0.3, 0.2])
    """
    first = records[0]
    if len({(r["task"], r["method"]) for r in records}) != 1:
        raise ValueError("pool_records takes records of one task and label, got "
                         + ", ".join(sorted({f"{r['task']} {r['method']}" for r in records})))
    seen: set[Any] = set()
    for record in records:
        ids = set(record.get("seed_ids") or ()) - {None}
        if ids & seen:
            raise ValueError(f"records of {first['task']} {first['method']} both hold seed(s) "
                             f"{', '.join(map(str, sorted(ids & seen)))}: pool each seed from one results file only")
        seen |= ids
    steps = list(first["success_at"])
    if any(list(r["success_at"]) != steps for r in records):
        raise ValueError(f"records of {first['task']} {first['method']} report success at different steps")
    pooled: dict[str, Any] = {**first, "seeds": sum(r["seeds"] for r in records)}
    pooled["success_at"] = {step: _pooled_stat([(r["seeds"], r["success_at"][step]) for r in records])
                            for step in steps}
    pooled["mean_success"] = _pooled_stat([(r["seeds"], r["mean_success"]) for r in records])
    for key in dict.fromkeys(key for r in records for key, value in r.items() if isinstance(value, list)):
        pooled[key] = [v for r in records for v in r.get(key, [None] * r["seeds"])]
    return pooled
