r"""Figures: learning curves over seeds, key-state contact sheets, marginals, OT plans.

Every function writes a PNG atomically and returns the data it drew, so a figure
can be checked (and re-drawn) from numbers.

Example (two seeds of one method, from run directories as `koi-sb3 train` writes them):
    >>> import json, pathlib, tempfile
    >>> root = pathlib.Path(tempfile.mkdtemp())
    >>> for seed, rates in enumerate([(0.0, 1.0), (0.0, 0.0)]):
    ...     run = root / f"seed{seed}"
    ...     run.mkdir()
    ...     _ = (run / "config.json").write_text(json.dumps({"task": "drawer-open-v3", "method": "koi"}))
    ...     rows = "".join(f"{step},{rate},0,1\n" for step, rate in zip((0, 1000), rates))
    ...     _ = (run / "evaluations.csv").write_text("step,success_rate,mean_return,episodes\n" + rows)
    >>> rows = plot_learning_curves(sorted(root.glob("seed*")), root / "curves.png")
    >>> [(r["step"], r["mean"], r["seeds"]) for r in rows]
    [(0, 0.0, 2), (1000, 0.5, 2)]
"""

from __future__ import annotations

import csv
import json
import os
from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import FuncFormatter

from koi_sb3._files import atomic_path
from koi_sb3.demos import Demonstration
from koi_sb3.keystates import KeyStates
from koi_sb3.rewards import OTResult, ot_rewards

__all__ = ["DIAGNOSTIC_PANELS", "learning_curve_data", "plot_diagnostics", "plot_key_states", "plot_learning_curves",
           "plot_reward_comparison", "read_diagnostics", "read_run"]

# Env-step ticks as 12.5k rather than 12500: the full numbers run into each other.
STEPS_FORMATTER = FuncFormatter(lambda steps, _: f"{steps / 1000:g}k" if steps else "0")

# Panels of plot_diagnostics: title -> the diag/ and train/ records drawn in it.
DIAGNOSTIC_PANELS: dict[str, tuple[str, ...]] = {
    "critic against returns": ("diag/q_data", "diag/mc_return", "diag/q_policy", "diag/q_bc"),
    "BC weight and preference": ("train/lambda", "diag/frac_policy_preferred", "gate/open"),
    "actor against BC": ("diag/demo_mse", "diag/policy_shift"),
    "success of training episodes": ("rollout/success_rate",),
    "return gate (OT returns)": ("gate/candidate_return", "gate/bc_return"),
    "calibrated proposal margin": ("proposals/gap_actor", "proposals/gap_bc", "proposals/margin",
                                   "proposals/actor_share"),
}


def _save(figure: Any, path: str | os.PathLike[str]) -> Path:
    path = Path(path)
    with atomic_path(path, suffix=".png") as temporary:
        figure.savefig(temporary, dpi=110, bbox_inches="tight", format="png")
    plt.close(figure)
    return path


def read_run(run_dir: Path) -> tuple[dict[str, Any], np.ndarray, np.ndarray]:
    """A run's config and its evaluations: ``(config, steps (E,), success rates (E,))``, sorted by step."""
    config_path, evaluations = run_dir / "config.json", run_dir / "evaluations.csv"
    if not config_path.is_file() or not evaluations.is_file():
        raise FileNotFoundError(f"{run_dir} is not a finished run directory (needs config.json and evaluations.csv)")
    config = json.loads(config_path.read_text())
    rows = list(csv.DictReader(evaluations.open()))
    steps = np.array([float(r["step"]) for r in rows])
    success = np.array([float(r["success_rate"]) for r in rows])
    order = np.argsort(steps, kind="stable")
    return config, steps[order], success[order]


def learning_curve_data(run_dirs: Sequence[str | os.PathLike[str]],
                        label_of: Callable[[Path, dict[str, Any]], str] | None = None) -> list[dict[str, Any]]:
    """Success rate against env steps, mean and std over the seeds of each (task, method).

    ``label_of(run_dir, config)`` names a run's group (its method when None), so that
    variants of one method can be compared.

    Each run's evaluations are interpolated linearly onto the union of all runs' steps
    of the group (held constant past a run's last evaluation).

    Returns:
        Rows ``{"task", "method", "step", "mean", "std", "seeds"}``.
    """
    groups: dict[tuple[str, str], list[tuple[np.ndarray, np.ndarray]]] = defaultdict(list)
    for run_dir in run_dirs:
        config, steps, success = read_run(Path(run_dir))
        label = config["method"] if label_of is None else label_of(Path(run_dir), config)
        if len(steps):
            groups[(config["task"], label)].append((steps, success))
    rows = []
    for (task, method), runs in sorted(groups.items()):
        grid = np.unique(np.concatenate([steps for steps, _ in runs]))
        curves = np.stack([np.interp(grid, steps, success) for steps, success in runs])
        for i, step in enumerate(grid):
            rows.append({"task": task, "method": method, "step": int(step), "mean": float(curves[:, i].mean()),
                         "std": float(curves[:, i].std()), "seeds": len(runs)})
    return rows


def plot_learning_curves(run_dirs: Sequence[str | os.PathLike[str]], out_png: str | os.PathLike[str],
                         out_csv: str | os.PathLike[str] | None = None,
                         label_of: Callable[[Path, dict[str, Any]], str] | None = None) -> list[dict[str, Any]]:
    """One panel per task, one line per method: mean success rate +- 1 std over seeds."""
    rows = learning_curve_data(run_dirs, label_of)
    if not rows:
        raise ValueError("no evaluations found in the given run directories")
    tasks = sorted({r["task"] for r in rows})
    figure, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 3.6), squeeze=False)
    for axis, task in zip(axes[0], tasks, strict=True):
        for method in sorted({r["method"] for r in rows if r["task"] == task}):
            data = [r for r in rows if r["task"] == task and r["method"] == method]
            steps = np.array([r["step"] for r in data])
            mean, std = np.array([r["mean"] for r in data]), np.array([r["std"] for r in data])
            seeds = data[0]["seeds"]
            line = axis.plot(steps, mean, label=f"{method} ({seeds} seed{'' if seeds == 1 else 's'})")[0]
            axis.fill_between(steps, np.clip(mean - std, 0, 1), np.clip(mean + std, 0, 1), alpha=0.2,
                              color=line.get_color())
            if steps[0] == 0 and method != "bc":  # the evaluation before fine-tuning is the BC policy's
                axis.axhline(mean[0], color=line.get_color(), linestyle=":", alpha=0.8,
                             label=f"{method} at step 0 (BC): {mean[0]:.2f}")
        axis.set(title=task, xlabel="env steps", ylabel="success rate", ylim=(-0.05, 1.05))
        axis.xaxis.set_major_formatter(STEPS_FORMATTER)
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8)
    _save(figure, out_png)
    if out_csv is not None:
        with atomic_path(out_csv, suffix=".csv") as temporary, open(temporary, "w", newline="") as file:
            writer = csv.DictWriter(file, fieldnames=["task", "method", "step", "mean", "std", "seeds"])
            writer.writeheader()
            writer.writerows(rows)
    return rows


def read_diagnostics(run_dir: str | os.PathLike[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{record: (env steps, values)}`` of the diag/, train/lambda and rollout/success_rate records of a run.

    Reads every ``logs/from_step_N/progress.csv`` of the run (resumed runs have several);
    a diag record is kept once per value change (SB3 repeats the last value at every dump).
    """
    wanted = {key for keys in DIAGNOSTIC_PANELS.values() for key in keys}
    series: dict[str, dict[float, float]] = defaultdict(dict)
    for path in sorted(Path(run_dir).glob("logs/from_step_*/progress.csv")):
        for row in csv.DictReader(path.open()):
            step = row.get("time/total_timesteps")
            if not step:
                continue
            for key in wanted:
                if row.get(key):
                    series[key].setdefault(float(step), float(row[key]))
    return {key: (np.array(sorted(points)), np.array([points[k] for k in sorted(points)]))
            for key, points in series.items()}


def plot_diagnostics(run_dir: str | os.PathLike[str], out_png: str | os.PathLike[str]) -> dict[str, Any]:
    """The diagnostics of docs/training.md against env steps, one panel per question the run's logs can answer
    (the return gate's and the calibrated margin's only for runs that have them); returns what it drew."""
    data = read_diagnostics(run_dir)
    if not data:
        raise ValueError(f"no diagnostics logged in {run_dir}/logs (KOIDDPG logs them every diagnostics_every steps)")
    panels = {title: keys for title, keys in DIAGNOSTIC_PANELS.items() if any(key in data for key in keys)}
    figure, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 3.4), squeeze=False)
    for axis, (title, keys) in zip(axes[0], panels.items(), strict=True):
        for key in keys:
            if key in data:
                axis.plot(*data[key], label=key.split("/")[1], marker=".")
        axis.set(title=title, xlabel="env steps")
        axis.xaxis.set_major_formatter(STEPS_FORMATTER)
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8)
    _save(figure, out_png)
    return data


def plot_key_states(demo: Demonstration, keys: KeyStates, sheet_png: str | os.PathLike[str],
                    marginal_png: str | os.PathLike[str]) -> None:
    """A contact sheet of the key frames, and the marginal (with the motion curve) over time."""
    chosen = sorted([(k, "semantic") for k in keys.semantic] + [(k, "motion") for k in keys.motion])
    if demo.frames is not None and chosen:
        figure, axes = plt.subplots(1, len(chosen), figsize=(1.9 * len(chosen), 2.2), squeeze=False)
        for axis, (index, kind) in zip(axes[0], chosen, strict=True):
            axis.imshow(demo.frames[index])
            axis.set_title(f"{kind}\nstate {index}", fontsize=8, color="C3" if kind == "semantic" else "C0")
            axis.axis("off")
        _save(figure, sheet_png)
    figure, axis = plt.subplots(figsize=(7, 3))
    t = np.arange(len(keys.weights))
    axis.plot(t, keys.weights, color="C3", label="KOI marginal")
    axis.plot(t, np.full(len(t), 1 / len(t)), color="grey", linestyle="--", label="ROT (uniform)")
    for k in keys.semantic:
        axis.axvline(k, color="C3", alpha=0.4)
    for k in keys.motion:
        axis.axvline(k, color="C0", alpha=0.4, linestyle=":")
    axis.set(xlabel="demo state", ylabel="weight")
    if keys.motion_magnitudes is not None:
        twin = axis.twinx()
        twin.plot(t, keys.motion_magnitudes, color="C0", alpha=0.5, label="motion magnitude")
        twin.set_ylabel("motion magnitude")
    axis.legend(fontsize=8, loc="upper left")
    _save(figure, marginal_png)


def plot_reward_comparison(demo: Demonstration, rollout: Demonstration, koi_weights: np.ndarray,
                           out_png: str | os.PathLike[str],
                           featurizer: Callable[[np.ndarray], np.ndarray] | None = None) -> dict[str, OTResult]:
    """OT plans and per-step rewards of one rollout under KOI (key-state marginal) and ROT (uniform)."""
    def featurize(x: np.ndarray) -> np.ndarray:
        return featurizer(x) if featurizer is not None else x

    agent, expert = featurize(rollout.observations[1:]), featurize(demo.observations)
    results = {"KOI": ot_rewards(agent, expert, koi_weights), "ROT": ot_rewards(agent, expert)}
    figure, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    for axis, (name, result) in zip(axes[:2], results.items(), strict=True):
        image = axis.imshow(result.plan * len(agent), aspect="auto", cmap="viridis", origin="lower")
        axis.set(title=f"{name} plan (x T), total cost {result.total_cost:.3f}", xlabel="demo state",
                 ylabel="agent step")
        figure.colorbar(image, ax=axis)
    for name, result in results.items():
        axes[2].plot(result.rewards, label=f"{name}: sum {result.rewards.sum():.3f}")
    axes[2].set(title="per-step OT reward (unscaled)", xlabel="agent step", ylabel="reward")
    axes[2].legend(fontsize=8)
    _save(figure, out_png)
    return results
