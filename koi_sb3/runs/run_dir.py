"""A run directory: what `koi-sb3 train` writes, and how it reads it back.

Every file is written through an atomic rename, so an interrupted command never leaves a
half-written one. Layout::

    config.json            resolved TrainConfig + package versions + git revision + CPU
    demos.npz              the demos (when collected by the run)
    keystates.json         key states and marginals used
    evaluations.csv        step, success_rate, mean_return, episodes
    logs/from_step_N/      SB3 logger output (progress.csv; TensorBoard when installed),
                           one folder per segment of a resumed run
    checkpoints/           latest.zip, state.json; latest_replay_buffer.pkl until the run
                           finishes (kept with keep_replay_buffer); step_N.zip (keep_checkpoints)
    final_model.zip        the trained KOIDDPG
    learning_curve.png     success rate against env steps (the BC level dotted)
    diagnostics.png        critic against returns, lam, demo MSE (see docs/training.md)

Example:
    >>> import tempfile
    >>> from koi_sb3.runs.config import TrainConfig
    >>> run = Path(tempfile.mkdtemp())
    >>> write_config(run, TrainConfig(task="door-open-v3"))
    >>> load_run_config(run).task
    'door-open-v3'
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

from koi_sb3._files import atomic_path, atomic_write_text
from koi_sb3.runs.config import TrainConfig, config_from_json, dumps

__all__ = ["CHECKPOINT", "REPLAY_BUFFER", "SPEED_FLAGS", "clear_run", "clear_unstarted_run", "cpu_record",
           "describe_cpu", "kept_checkpoint_path", "load_run_config", "make_logger", "resolved_config_json",
           "run_metadata", "save_checkpoint", "write_config", "write_final_model"]

CHECKPOINT = Path("checkpoints") / "latest.zip"
REPLAY_BUFFER = Path("checkpoints") / "latest_replay_buffer.pkl"
STATE = Path("checkpoints") / "state.json"


# CPU flags that decide torch's fast paths (AVX2/AVX-512, BF16, AMX, VNNI): CPUs that differ in them
# round differently, so two runs of one config part there.
SPEED_FLAGS = frozenset({"avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile", "avx_vnni"})


def cpu_record(cpuinfo: str | Path = "/proc/cpuinfo") -> dict[str, Any]:
    """The CPU a run ran on: model name, family and model numbers, and the :data:`SPEED_FLAGS` it has.

    torch's CPU kernels take other code paths on another instruction set, so the same config and seed
    give different runs on different CPUs; config.json keeps this record to tell such runs apart.
    Fields are None (flags empty) where ``cpuinfo`` is missing (macOS, Windows).

    Example:
        >>> sorted(cpu_record())
        ['family', 'model', 'model_name', 'speed_flags']
    """
    from koi_sb3.learner.precision import read_cpu_flags  # torch loads with it; a run has it loaded already

    try:
        lines = Path(cpuinfo).read_text().splitlines()
    except OSError:
        lines = []
    fields: dict[str, str] = {}
    for line in lines:
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
        if not line.strip():
            break  # the first processor's block is enough
    family, model = fields.get("cpu family"), fields.get("model")
    return {"model_name": fields.get("model name"),
            "family": int(family) if family and family.isdigit() else None,
            "model": int(model) if model and model.isdigit() else None,
            "speed_flags": sorted(read_cpu_flags(cpuinfo) & SPEED_FLAGS)}


def describe_cpu(record: dict[str, Any] | None) -> str | None:
    """A short name of a :func:`cpu_record` for tables, None for runs that did not record one.

    Example:
        >>> describe_cpu({"model_name": "AMD EPYC", "family": 26, "model": 2, "speed_flags": ["avx2"]})
        'AMD EPYC (family 26 model 2; avx2)'
    """
    if not record:
        return None
    name, family, model = record.get("model_name"), record.get("family"), record.get("model")
    flags = ", ".join(record.get("speed_flags") or []) or "no AVX2"
    if name is None and family is None:
        return "unknown CPU"  # no /proc/cpuinfo where it ran
    numbers = "" if family is None or model is None else f"family {family} model {model}; "
    return f"{name or 'unknown CPU'} ({numbers}{flags})"


def run_metadata() -> dict[str, Any]:
    """Package versions, git revision and the CPU (:func:`cpu_record`), saved with every run's config."""
    versions: dict[str, str | None] = {}
    for package in ("koi-sb3", "stable-baselines3", "gymnasium", "metaworld", "mujoco", "torch", "pot",
                    "opencv-python-headless", "numpy"):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = None
    try:
        revision = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                                  cwd=Path(__file__).parent, check=False).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        revision = None
    return {"versions": versions, "git_revision": revision, "python": platform.python_version(),
            "cpu": cpu_record()}


def resolved_config_json(config: TrainConfig, **extra: Any) -> str:
    """The config JSON that config.json stores (and `--dry-run` prints, with ``extra`` entries): the config, its
    ``format``, every learner setting it resolves to, and the device, precision and threads they give here."""
    import torch
    from stable_baselines3.common.utils import get_device

    from koi_sb3.learner.precision import resolve_precision, resolve_torch_threads

    learner = config.resolved_learner()
    device = get_device(learner["device"])
    threads = resolve_torch_threads(learner["torch_threads"], pixels=config.obs != "state")
    return dumps(config, **run_metadata(),
                 resolved_learner={k: list(v) if isinstance(v, tuple) else v for k, v in learner.items()},
                 resolved_device=str(device), resolved_precision=resolve_precision(learner["precision"], device),
                 resolved_torch_threads=threads or torch.get_num_threads(), **extra)


def write_config(run_dir: Path, config: TrainConfig) -> None:
    """Write ``run_dir/config.json`` (creating the folder)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / "config.json", resolved_config_json(config) + "\n")


def load_run_config(run_dir: str | os.PathLike[str]) -> TrainConfig:
    """The config of a run directory (from its config.json)."""
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} is not a run directory: {path} does not exist")
    return config_from_json(json.loads(path.read_text()))


def read_state(run_dir: Path) -> dict[str, Any]:
    """checkpoints/state.json (step count and reward scale of the last checkpoint); {} before the first."""
    path = run_dir / STATE
    return json.loads(path.read_text()) if path.is_file() else {}


def save_checkpoint(model: Any, run_dir: Path, *, keep: bool = False) -> Path:
    """Write checkpoints/latest.zip, its replay buffer and state.json (with the run's reward scale); with
    ``keep``, also a copy of the model as checkpoints/step_N.zip (N = env steps so far) that later ones leave."""
    (run_dir / CHECKPOINT).parent.mkdir(exist_ok=True)
    with atomic_path(run_dir / CHECKPOINT) as temporary:
        model.save(temporary)
    if keep:
        with atomic_path(kept_checkpoint_path(run_dir, model.num_timesteps)) as temporary:
            shutil.copyfile(run_dir / CHECKPOINT, temporary)
    with atomic_path(run_dir / REPLAY_BUFFER) as temporary:
        model.save_replay_buffer(temporary)
    state = {"num_timesteps": model.num_timesteps, "reward_scale": model.run_reward_scale()}
    atomic_write_text(run_dir / STATE, json.dumps(state) + "\n")
    return run_dir / CHECKPOINT


def kept_checkpoint_path(run_dir: Path, step: int) -> Path:
    """checkpoints/step_N.zip: the model kept at env step ``step`` (keep_checkpoints)."""
    return Path(run_dir) / CHECKPOINT.parent / f"step_{step}.zip"


def make_logger(run_dir: Path, start_step: int) -> Any:
    """SB3's logger into logs/from_step_N (CSV; TensorBoard when installed)."""
    from stable_baselines3.common.logger import configure

    # SB3's CSV output truncates its file, so each segment of a resumed run gets its own folder.
    folder = run_dir / "logs" / f"from_step_{start_step}"
    formats = ["csv"]
    try:
        import tensorboard  # noqa: F401

        formats.append("tensorboard")
    except ImportError:
        pass
    return configure(str(folder), formats)


def clear_unstarted_run(run_dir: Path) -> None:
    """Remove what an attempt that stopped before its first checkpoint left (its demos stay: they are whole)."""
    for name in ("config.json", "keystates.json", "evaluations.csv", "learning_curve.png", "diagnostics.png"):
        (run_dir / name).unlink(missing_ok=True)
    shutil.rmtree(run_dir / "logs", ignore_errors=True)


# Everything `koi-sb3 train` writes into a run directory (demos.npz only when the run recorded them).
RUN_FILES = ("config.json", "keystates.json", "evaluations.csv", "final_model.zip", "learning_curve.png",
             "diagnostics.png", "error.txt")
RUN_FOLDERS = ("logs", "checkpoints")


def clear_run(run_dir: Path, *, recorded_demos: bool) -> None:
    """Remove a run's own files from ``run_dir`` so that a new run starts there; other files stay.

    ``recorded_demos``: the run recorded its demos into ``run_dir/demos.npz``, which goes too.
    """
    for name in (*RUN_FILES, *(("demos.npz",) if recorded_demos else ())):
        (run_dir / name).unlink(missing_ok=True)
    for name in RUN_FOLDERS:
        shutil.rmtree(run_dir / name, ignore_errors=True)


def write_final_model(model: Any, run_dir: Path) -> Path:
    """final_model.zip, learning_curve.png and (with diagnostics logged) diagnostics.png."""
    from koi_sb3.runs.plots import plot_diagnostics, plot_learning_curves, read_diagnostics

    final_model = run_dir / "final_model.zip"
    with atomic_path(final_model) as temporary:
        model.save(temporary)
    plot_learning_curves([run_dir], run_dir / "learning_curve.png")
    if "diag/q_data" in read_diagnostics(run_dir):
        plot_diagnostics(run_dir, run_dir / "diagnostics.png")
    return final_model
