r"""Figures: learning curves over seeds, key-state contact sheets, marginals, OT plans.

Every function writes a PNG atomically and returns the data it drew, so a figure
can be checked (and re-drawn) from numbers.

Example (two seeds of one method, from run directories as `koi-sb3 train` writes them):
    >>> import json, pathlib, tempfile
    >>> root = pathlib.Path(tempfile.mkdtemp())
    >>> for seed, rates in enumerate([(0.0, 1.0), (0.0, 0.0)]):
    ...     run = root / f"seed{seed}"
    ...     run.mkdir()
    ...     _ = (run / "config.json").write_text(json.dumps({"task": "drawer-open-v3", "method": "koi", "seed": seed}))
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
from collections.abc import Callable, Mapping, Sequence
from dataclasses import fields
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
from koi_sb3.ot.families import make_rewarder
from koi_sb3.ot.rewards import OTResult

__all__ = ["DIAGNOSTIC_PANELS", "PANEL_NOTES", "diagnostics_figure", "learning_curve_data", "plot_diagnostics",
           "plot_key_states", "plot_learning_curves", "plot_reward_comparison", "read_diagnostics", "read_evaluations",
           "read_run", "setting_labels"]

# Env-step ticks as 12.5k rather than 12500: the full numbers run into each other.
STEPS_FORMATTER = FuncFormatter(lambda steps, _: f"{steps / 1000:g}k" if steps else "0")

# Panels of plot_diagnostics: title -> the diag/ and train/ records drawn in it.
DIAGNOSTIC_PANELS: dict[str, tuple[str, ...]] = {
    "critic against returns": ("diag/q_data", "diag/mc_return", "diag/q_policy", "diag/q_bc"),
    "BC weight and preference": ("train/lambda", "diag/frac_policy_preferred"),
    "actor against BC": ("diag/demo_mse", "diag/policy_shift"),
    "success of training episodes": ("rollout/success_rate",),
    "calibrated proposal margin": ("proposals/gap_actor", "proposals/gap_bc", "proposals/margin",
                                   "proposals/actor_share"),
}

# What each panel of plot_diagnostics shows, written under its title, and whether its values are shares in [0, 1]
# (drawn on a fixed 0-1 axis, so that one episode's dip from 1.0 to 0.97 does not fill the panel).
PANEL_NOTES: dict[str, tuple[str, bool]] = {
    "critic against returns": ("Q of the replay data's actions against the returns they got;\n"
                               "Q far above mc_return: the critic overrates", False),
    "BC weight and preference": ("lambda: weight of the BC term; frac_policy_preferred:\n"
                                 "share of states where the critic rates the actor above BC", True),
    "actor against BC": ("demo_mse: the actor's error on the demo actions;\n"
                         "policy_shift: how far it moved from BC where it goes", False),
    "success of training episodes": ("share of the last 100 training episodes\n(with exploration noise) "
                                     "that succeeded", True),
    "calibrated proposal margin": ("gap_*: the critic's overrating of each proposal's choices;\n"
                                   "margin: what the actor must beat BC by", False),
}


def save_figure(figure: Any, path: str | os.PathLike[str]) -> Path:
    """Write ``figure`` to ``path`` as a PNG, whole or not at all, and close it."""
    path = Path(path)
    with atomic_path(path, suffix=".png") as temporary:
        figure.savefig(temporary, dpi=110, bbox_inches="tight", format="png")
    plt.close(figure)
    return path


def read_run(run_dir: Path) -> tuple[dict[str, Any], np.ndarray, np.ndarray]:
    """A run's config and its evaluations: ``(config, steps (E,), success rates (E,))``, sorted by step; a success
    rate the env did not report is NaN (:func:`read_evaluations` reads the return instead)."""
    config, steps, values, _ = read_evaluations(run_dir, "success_rate")
    return config, steps, values


def read_evaluations(run_dir: Path, metric: str = "auto") -> tuple[dict[str, Any], np.ndarray, np.ndarray, str]:
    """``(config, steps (E,), values (E,), metric)`` of a run's evaluations.csv, sorted by step.

    ``metric``: ``success_rate``, ``mean_return``, or ``auto``: the success rate where the env reported one,
    else the return (an env without a success signal, such as Pendulum).
    """
    config_path, evaluations = run_dir / "config.json", run_dir / "evaluations.csv"
    if not config_path.is_file() or not evaluations.is_file():
        raise FileNotFoundError(f"{run_dir} is not a finished run directory (needs config.json and evaluations.csv)")
    config = json.loads(config_path.read_text())
    rows = list(csv.DictReader(evaluations.open()))
    if metric == "auto":
        metric = "success_rate" if any(r["success_rate"] for r in rows) or not rows else "mean_return"
    steps = np.array([float(r["step"]) for r in rows])
    values = np.array([float(r[metric]) if r[metric] else np.nan for r in rows])
    order = np.argsort(steps, kind="stable")
    return config, steps[order], values[order], metric


# config.json fields that do not make two runs different settings: the seed, where files are, bookkeeping.
NOT_A_SETTING = frozenset({"seed", "demos", "keep_replay_buffer", "keep_checkpoints", "checkpoint_every",
                           "torch_threads", "device", "vlm_cache_dir", "diagnostics_every"})


def setting_labels(run_dirs: Sequence[Path], configs: Sequence[dict[str, Any]]) -> list[str]:
    """A label per run: its method, and the config fields in which runs of its task and method differ.

    Runs of one label are seeds of one setting; two runs of one label with the same seed are refused.

    Example:
        >>> runs = [Path("a"), Path("b"), Path("c")]
        >>> configs = [{"task": "t", "method": "koi", "seed": 0, "bc_steps": 10},
        ...            {"task": "t", "method": "koi", "seed": 0, "bc_steps": 20},
        ...            {"task": "t", "method": "koi", "seed": 1, "bc_steps": 20}]
        >>> setting_labels(runs, configs)
        ['koi (bc_steps=10)', 'koi (bc_steps=20)', 'koi (bc_steps=20)']
    """
    from koi_sb3.runs.config import TrainConfig

    known = {f.name for f in fields(TrainConfig)} - NOT_A_SETTING
    labels = []
    for config in configs:
        peers = [c for c in configs if (c.get("task"), c.get("method")) == (config.get("task"), config.get("method"))]
        differing = sorted(k for k in known if any(c.get(k) != config.get(k) for c in peers))
        details = ", ".join(f"{k}={json.dumps(config.get(k))}" for k in differing)
        labels.append(f"{config['method']} ({details})" if details else str(config["method"]))
    seen: dict[tuple[Any, str, Any], Path] = {}
    for run_dir, config, label in zip(run_dirs, configs, labels, strict=True):
        key = (config.get("task"), label, config.get("seed"))
        if key in seen:
            raise ValueError(f"{seen[key]} and {run_dir} are both seed {config.get('seed')} of {label} on "
                             f"{config.get('task')}: give one run directory per seed of a setting")
        seen[key] = run_dir
    return labels


def _actor_alone(run_dir: Path, config: dict[str, Any], metric: str) -> np.ndarray | None:
    """A run's actor-alone evaluations of ``metric`` in step order, where it deploys BC proposals and recorded them."""
    if config.get("resolved_learner", {}).get("proposals", "off") == "off":
        return None
    column = f"actor_{metric}"
    with (run_dir / "evaluations.csv").open() as file:
        rows = sorted(csv.DictReader(file), key=lambda row: float(row["step"]))
    if not rows or not all(row.get(column) for row in rows):
        return None
    return np.array([float(row[column]) for row in rows])


def learning_curve_data(run_dirs: Sequence[str | os.PathLike[str]],
                        label_of: Callable[[Path, dict[str, Any]], str] | None = None) -> list[dict[str, Any]]:
    """Success rate (or, for envs that report no success, the mean return) against env steps, mean and std over
    the seeds of each (task, setting).

    ``label_of(run_dir, config)`` names a run's group; when None, runs are grouped by setting
    (:func:`setting_labels`: the method, and the config fields in which runs of a method differ),
    and two runs of one setting with the same seed are refused.

    Each run's evaluations are interpolated linearly onto the union of all runs' steps
    of the group (held constant past a run's last evaluation). A run that deploys BC proposals also gives a
    group "LABEL, actor alone": its actor's evaluations without them.

    Returns:
        Rows ``{"task", "method", "metric", "step", "mean", "std", "seeds"}`` (``metric``: ``success_rate`` or
        ``mean_return``).
    """
    paths = [Path(run_dir) for run_dir in run_dirs]
    evaluations = [read_evaluations(path) for path in paths]
    configs = [config for config, *_ in evaluations]
    labels = (setting_labels(paths, configs) if label_of is None
              else [label_of(path, config) for path, config in zip(paths, configs, strict=True)])
    groups: dict[tuple[str, str, str], list[tuple[np.ndarray, np.ndarray]]] = defaultdict(list)
    for path, (config, steps, values, metric), label in zip(paths, evaluations, labels, strict=True):
        if len(steps):
            groups[(config["task"], label, metric)].append((steps, values))
        actor = _actor_alone(path, config, metric)
        if actor is not None and len(steps):
            groups[(config["task"], f"{label}, actor alone", metric)].append((steps, actor))
    rows = []
    for (task, method, metric), runs in sorted(groups.items()):
        grid = np.unique(np.concatenate([steps for steps, _ in runs]))
        curves = np.stack([np.interp(grid, steps, values) for steps, values in runs])
        for i, step in enumerate(grid):
            rows.append({"task": task, "method": method, "metric": metric, "step": int(step),
                         "mean": float(curves[:, i].mean()), "std": float(curves[:, i].std()), "seeds": len(runs)})
    return rows


def plot_learning_curves(run_dirs: Sequence[str | os.PathLike[str]], out_png: str | os.PathLike[str],
                         out_csv: str | os.PathLike[str] | None = None,
                         label_of: Callable[[Path, dict[str, Any]], str] | None = None) -> list[dict[str, Any]]:
    """One panel per task (and metric), one line per setting: mean success rate (the return where the env reports
    no success) +- 1 std over seeds, with the BC level (step 0) dotted. ``out_csv`` keeps the figure's rows, from
    which :func:`learning_curve_figure` draws it again."""
    rows = learning_curve_data(run_dirs, label_of)
    if not rows:
        raise ValueError("no evaluations found in the given run directories")
    save_figure(learning_curve_figure(rows), out_png)
    if out_csv is not None:
        with atomic_path(out_csv, suffix=".csv") as temporary, open(temporary, "w", newline="") as file:
            writer = csv.DictWriter(file, fieldnames=CURVE_COLUMNS)
            writer.writeheader()
            writer.writerows(rows)
    return rows


CURVE_COLUMNS = ["task", "method", "metric", "step", "mean", "std", "seeds"]


def read_learning_curve_csv(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The rows :func:`plot_learning_curves` wrote to ``out_csv`` (a file without ``metric`` holds success rates)."""
    rows = []
    with open(path, newline="") as file:
        for row in csv.DictReader(file):
            rows.append({"task": row["task"], "method": row["method"], "metric": row.get("metric") or "success_rate",
                         "step": int(float(row["step"])), "mean": float(row["mean"]), "std": float(row["std"]),
                         "seeds": int(row["seeds"])})
    if not rows:
        raise ValueError(f"{path} holds no learning-curve rows (columns {', '.join(CURVE_COLUMNS)})")
    return rows


def learning_curve_figure(rows: Sequence[Mapping[str, Any]]) -> Any:
    """The figure of :func:`plot_learning_curves` from its rows (``learning_curve_data`` or a saved CSV)."""
    panels = sorted({(r["task"], r["metric"]) for r in rows})
    figure, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.6), squeeze=False)
    for axis, (task, metric) in zip(axes[0], panels, strict=True):
        success = metric == "success_rate"
        for method in sorted({r["method"] for r in rows if (r["task"], r["metric"]) == (task, metric)}):
            data = [r for r in rows if (r["task"], r["method"], r["metric"]) == (task, method, metric)]
            steps = np.array([r["step"] for r in data])
            mean, std = np.array([r["mean"] for r in data]), np.array([r["std"] for r in data])
            seeds = data[0]["seeds"]
            line = axis.plot(steps, mean, marker="o" if len(steps) < 3 else None,
                             label=f"{method} ({seeds} seed{'' if seeds == 1 else 's'})")[0]
            low, high = (np.clip(mean - std, 0, 1), np.clip(mean + std, 0, 1)) if success else (mean - std, mean + std)
            axis.fill_between(steps, low, high, alpha=0.2, color=line.get_color())
            if steps[0] == 0 and not method.startswith("bc"):  # the evaluation before fine-tuning is BC's
                axis.axhline(mean[0], color=line.get_color(), linestyle=":", alpha=0.8,
                             label=f"{method} at step 0 (BC): {mean[0]:.2f}" if success
                             else f"{method} at step 0 (BC): {mean[0]:.1f}")
        if success:
            axis.set(title=task, xlabel="env steps", ylabel="success rate", ylim=(-0.05, 1.05))
        else:
            axis.set(title=f"{task} (the env reports no success)", xlabel="env steps", ylabel="mean return")
        axis.xaxis.set_major_formatter(STEPS_FORMATTER)
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8)
    return figure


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
    (the calibrated margin's only for runs that have one); returns what it drew."""
    data = read_diagnostics(run_dir)
    if not data:
        raise ValueError(f"no diagnostics logged in {run_dir}/logs (KOIDDPG logs them every diagnostics_every steps)")
    save_figure(diagnostics_figure(data), out_png)
    return data


def diagnostics_figure(data: dict[str, tuple[np.ndarray, np.ndarray]]) -> Any:
    """The figure of :func:`plot_diagnostics` for ``{record: (steps, values)}``: one panel per question with its
    meaning under the title, shares on a 0-1 axis, every panel over the run's whole span of steps, and a series
    of one record marked and labelled with its value."""
    panels = {title: keys for title, keys in DIAGNOSTIC_PANELS.items() if any(key in data for key in keys)}
    all_steps = np.concatenate([steps for steps, _ in data.values()])
    span = (float(all_steps.min()), float(all_steps.max()))
    margin = max((span[1] - span[0]) * 0.04, 500.0)  # one record still sits where it was made
    figure, axes = plt.subplots(1, len(panels), figsize=(4.8 * len(panels), 3.8), squeeze=False)
    for axis, (title, keys) in zip(axes[0], panels.items(), strict=True):
        note, share = PANEL_NOTES.get(title, ("", False))
        for key in keys:
            if key not in data:
                continue
            steps, values = data[key]
            name = key.split("/")[1]
            label = f"{name} = {values[0]:.3g} (one record)" if len(steps) == 1 else name
            axis.plot(steps, values, label=label, marker="o" if len(steps) == 1 else ".")
        axis.set_title(f"{title}\n\n", fontsize=10)  # room for the two-line note under it
        axis.text(0.5, 1.01, note, transform=axis.transAxes, ha="center", va="bottom", fontsize=7, color="0.3")
        axis.set(xlabel="env steps", xlim=(span[0] - margin, span[1] + margin))
        if share:
            axis.set_ylim(-0.05, 1.05)
        axis.xaxis.set_major_formatter(STEPS_FORMATTER)
        axis.grid(alpha=0.3)
        axis.legend(fontsize=7)
    figure.tight_layout()
    return figure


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
        save_figure(figure, sheet_png)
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
    save_figure(figure, marginal_png)


def plot_reward_comparison(demo: Demonstration, rollout: Demonstration, koi_weights: np.ndarray,
                           out_png: str | os.PathLike[str],
                           featurizer: Callable[[np.ndarray], np.ndarray] | None = None,
                           reward: str = "ot") -> dict[str, OTResult]:
    """The matchings and per-step rewards of one rollout under KOI's key-state marginal and ROT's uniform one, with
    the sequence-matching ``reward`` (:data:`koi_sb3.ot.families.REWARDS`; dtw and orca take no marginal)."""
    def featurize(x: np.ndarray) -> np.ndarray:
        return featurizer(x) if featurizer is not None else x

    agent, expert = featurize(rollout.observations[1:]), featurize(demo.observations)
    results = {"KOI": make_rewarder(reward, [expert], [koi_weights])(agent).result,
               "ROT": make_rewarder(reward, [expert])(agent).result}
    figure, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    for axis, (name, result) in zip(axes[:2], results.items(), strict=True):
        image = axis.imshow(result.plan * len(agent), aspect="auto", cmap="viridis", origin="lower")
        axis.set(title=f"{name} {reward} matching (x T), cost {result.total_cost:.3f}", xlabel="demo state",
                 ylabel="agent step")
        figure.colorbar(image, ax=axis)
    for name, result in results.items():
        axes[2].plot(result.rewards, label=f"{name}: sum {result.rewards.sum():.3f}")
    axes[2].set(title=f"per-step {reward} reward (unscaled)", xlabel="agent step", ylabel="reward")
    axes[2].legend(fontsize=8)
    save_figure(figure, out_png)
    return results
