"""The Meta-World pipeline behind `koi-sb3`: collect demos, key states, BC, fine-tuning, evaluation.

Every function takes plain values or a :class:`koi_sb3.config.TrainConfig` and
writes only through atomic renames, so an interrupted command never leaves a
half-written file.
Layout of a run directory::

    config.json            resolved TrainConfig + package versions + git revision
    demos.npz              the demos (when collected by the run)
    keystates.json         key states and marginals used
    evaluations.csv        step, success_rate, mean_return, episodes
    logs/from_step_N/      SB3 logger output (progress.csv; TensorBoard when installed),
                           one folder per segment of a resumed run
    checkpoints/           latest.zip, state.json; latest_replay_buffer.pkl until the run
                           finishes (kept with keep_replay_buffer)
    final_model.zip        the trained KOIDDPG
    learning_curve.png     success rate against env steps (the BC level dotted)
    diagnostics.png        critic against returns, lam, demo MSE (see docs/training.md)

Example (the key states a method uses, on a small synthetic demo):
    >>> import numpy as np
    >>> from koi_sb3.config import TrainConfig
    >>> demo = Demonstration(np.cumsum(np.ones((41, 2)), axis=0), np.zeros((40, 1)),
    ...                      infos={"success": (np.arange(40) >= 30).astype(float)})
    >>> make_semantic_source("info", "drawer-close-v3")
    InfoFlagSemantic(flags=('success',))
    >>> keys = key_states_for(TrainConfig(task="drawer-close-v3", method="koi", motion="state"), [demo])[0]
    >>> keys.semantic, len(keys.motion)
    ((31,), 1)
    >>> float(key_states_for(TrainConfig(method="rot"), [demo])[0].weights.std())
    0.0
"""

from __future__ import annotations

import csv
import functools
import json
import os
import platform
import shutil
import subprocess
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import configure

from koi_sb3._files import atomic_path, atomic_write_text
from koi_sb3.algorithm import KOIDDPG
from koi_sb3.config import TASK_FLAGS, TrainConfig, config_from_json, dumps
from koi_sb3.demos import Demonstration, load_demos, save_demos
from koi_sb3.features import RelativeMetaWorldFeatures, Standardizer
from koi_sb3.keystates import (
    InfoFlagSemantic,
    KeyStates,
    ManualSemantic,
    SemanticSource,
    UniformSemantic,
    UVDSemantic,
    compute_key_states,
    save_key_states,
)
from koi_sb3.metaworld_env import check_task, make_metaworld_env, record_expert_demo
from koi_sb3.networks import policy_kwargs_for
from koi_sb3.precision import resolve_precision
from koi_sb3.rewards import RewardScaler
from koi_sb3.wrapper import KOIRewardWrapper

__all__ = [
    "EvaluationResult",
    "TrainResult",
    "collect_demos",
    "evaluate_success",
    "key_states_for",
    "make_semantic_source",
    "record_rollout",
    "train",
]

EVALUATIONS_HEADER = ("step", "success_rate", "mean_return", "episodes")


# ---- demonstrations ------------------------------------------------------------------------------

def collect_demos(task: str, episodes: int, out: str | os.PathLike[str], *, task_seed: int = 0,
                  max_steps: int = 500, success_margin: int = 10, render: bool = True,
                  image_size: int = 84, max_failures: int = 5, action_repeat: int = 2) -> list[Demonstration]:
    """Record ``episodes`` successful scripted-expert demos and write them to ``out`` (.npz).

    Demo k is recorded on task variation k (of ``task_seed``'s 50); a variation where
    the expert fails within ``max_steps`` is skipped, and ``max_failures`` failures in a
    row end the search. ``action_repeat`` must be the training env's. The file is written
    once, atomically, at the end.
    """
    check_task(task)
    if not 1 <= episodes <= 50:
        raise ValueError(f"`episodes` must be between 1 and 50 (one per task variation), got {episodes}")
    out = Path(out)
    demos: list[Demonstration] = []
    failures = 0
    for variation in range(50):
        demo = record_expert_demo(task, task_seed, task_variation=variation, max_steps=max_steps,
                                  success_margin=success_margin, render=render, image_size=image_size,
                                  action_repeat=action_repeat)
        failures = 0 if demo is not None else failures + 1
        if demo is not None:
            demos.append(demo)
        if len(demos) == episodes or failures == max_failures:
            break
    if len(demos) < episodes:
        raise RuntimeError(f"the scripted expert of {task} succeeded {len(demos)} times before failing "
                           f"{failures} times in a row within {max_steps} steps; {episodes} demos were asked for")
    save_demos(out, demos)
    return demos


# ---- key states -----------------------------------------------------------------------------------

def make_semantic_source(name: str, task: str, *, indices: Sequence[int] = (), flags: Sequence[str] = (),
                         every: int = 10, vlm: dict[str, Any] | None = None) -> SemanticSource:
    """Build a semantic key-state source by name: info | manual | uniform | uvd | vlm.

    ``vlm`` holds ``model``, ``base_url``, ``subgoals``, ``cache_dir`` and ``api_key`` (used, never saved).
    """
    if name == "info":
        return InfoFlagSemantic(tuple(flags) or TASK_FLAGS.get(task, ("success",)))
    if name == "manual":
        return ManualSemantic(tuple(indices))
    if name == "uniform":
        return UniformSemantic(every)
    if name == "uvd":
        return UVDSemantic()
    if name == "vlm":
        from koi_sb3.vlm import VLMSemantic, VLMSettings

        options = dict(vlm or {})
        if not options.get("model"):
            raise ValueError("--semantic vlm needs --model (and --base-url for a local server); the API key "
                             "comes from OPENAI_API_KEY or --api-key")
        settings = VLMSettings(model=options["model"], base_url=options.get("base_url"),
                               cache_dir=options.get("cache_dir"))
        return VLMSemantic(settings, task.removesuffix("-v3").replace("-", " "),
                           subgoals=tuple(options.get("subgoals") or ()), api_key=options.get("api_key"))
    raise ValueError(f"unknown semantic source {name!r}; choose info, manual, uniform, uvd or vlm")


def key_states_for(config: TrainConfig, demos: Sequence[Demonstration]) -> list[KeyStates]:
    """The key states (and marginals) the configured method uses, one per demo."""
    semantic_name, motion = config.key_state_recipe()
    source = None if semantic_name is None else make_semantic_source(
        semantic_name, config.task, indices=config.semantic_indices, flags=config.semantic_flags,
        every=config.semantic_every,
        vlm={"model": config.vlm_model, "base_url": config.vlm_base_url, "subgoals": config.vlm_subgoals,
             "cache_dir": config.vlm_cache_dir})
    return [compute_key_states(demo, source, motion, config.marginal) for demo in demos]  # type: ignore[arg-type]


# ---- evaluation -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class EvaluationResult:
    """Success rate (info["is_success"] at the final step) and mean env return over episodes."""

    success_rate: float
    mean_return: float
    successes: tuple[bool, ...]
    returns: tuple[float, ...]


def record_rollout(model: Any, env: Any) -> tuple[Demonstration, float, bool]:
    """One deterministic episode of ``model`` in a gymnasium ``env``: (episode, return, success)."""
    observation, _ = env.reset()
    observations, actions, done, total, info = [observation], [], False, 0.0, {}
    while not done:
        action, _ = model.predict(observation, deterministic=True)
        observation, reward, terminated, truncated, info = env.step(action)
        observations.append(observation)
        actions.append(action)
        total += float(reward)
        done = terminated or truncated
    episode = Demonstration(np.asarray(observations, dtype=np.float64), np.asarray(actions, dtype=np.float64))
    return episode, total, bool(info.get("is_success", info.get("success", False)))


def evaluate_success(model: Any, env: Any, episodes: int) -> EvaluationResult:
    """Run ``episodes`` deterministic episodes of ``model`` in a gymnasium ``env``."""
    if episodes < 1:
        raise ValueError(f"the number of evaluation episodes must be >= 1, got {episodes}")
    outcomes = [record_rollout(model, env) for _ in range(episodes)]
    successes, returns = tuple(o[2] for o in outcomes), tuple(o[1] for o in outcomes)
    return EvaluationResult(float(np.mean(successes)), float(np.mean(returns)), successes, returns)


class _AtMultiplesOf(BaseCallback):
    """Calls ``fire()`` at every multiple of ``every`` env steps, also in a resumed run.

    (SB3's ``EveryNTimesteps`` counts from 0 at construction, so it would fire at once on resume.)
    """

    def __init__(self, every: int) -> None:
        super().__init__()
        self.every = every
        self.next_at = every

    def _init_callback(self) -> None:
        self.next_at = (self.model.num_timesteps // self.every + 1) * self.every

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.next_at:
            self.next_at += self.every
            self.fire()
        return True

    def fire(self) -> None:
        raise NotImplementedError


class PeriodicEvaluation(_AtMultiplesOf):
    """Evaluates every ``every`` env steps in a fresh env from ``make_env``; appends to evaluations.csv."""

    def __init__(self, make_env: Callable[[], Any], every: int, episodes: int, csv_path: Path,
                 on_result: Any = None) -> None:
        super().__init__(every)
        self.make_env, self.episodes, self.csv_path, self.on_result = make_env, episodes, csv_path, on_result

    def fire(self) -> None:
        record_evaluation(self.model, self.make_env, self.episodes, self.num_timesteps, self.csv_path,
                          self.on_result)


def record_evaluation(model: Any, make_env: Callable[[], Any], episodes: int, step: int, csv_path: Path,
                      on_result: Any = None) -> EvaluationResult:
    """Evaluate in a fresh env from ``make_env`` (so every evaluation sees the same variations); append to the CSV."""
    env = make_env()
    try:
        result = evaluate_success(model, env, episodes)
    finally:
        env.close()
    new_file = not csv_path.exists()
    with open(csv_path, "a", newline="") as file:
        writer = csv.writer(file)
        if new_file:
            writer.writerow(EVALUATIONS_HEADER)
        writer.writerow([step, result.success_rate, result.mean_return, episodes])
    if hasattr(model, "_logger"):
        model.logger.record("eval/success_rate", result.success_rate)
        model.logger.record("eval/mean_return", result.mean_return)
    if on_result is not None:
        on_result(step, result)
    return result


class Checkpointer(_AtMultiplesOf):
    """Saves model, replay buffer and reward scale every ``every`` steps (atomically)."""

    def __init__(self, run_dir: Path, every: int, wrapper: KOIRewardWrapper) -> None:
        super().__init__(every)
        self.run_dir, self.wrapper = run_dir, wrapper

    def fire(self) -> None:
        assert isinstance(self.model, KOIDDPG)
        save_checkpoint(self.model, self.run_dir, self.wrapper)


def save_checkpoint(model: KOIDDPG, run_dir: Path, wrapper: KOIRewardWrapper) -> Path:
    """Write checkpoints/latest.zip, its replay buffer and state.json; return the model path."""
    folder = run_dir / "checkpoints"
    folder.mkdir(exist_ok=True)
    with atomic_path(folder / "latest.zip") as temporary:
        model.save(temporary)
    with atomic_path(folder / "latest_replay_buffer.pkl") as temporary:
        model.save_replay_buffer(temporary)
    state = {"num_timesteps": model.num_timesteps, "reward_scale": wrapper.scaler.scale}
    atomic_write_text(folder / "state.json", json.dumps(state) + "\n")
    return folder / "latest.zip"


# ---- training -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class TrainResult:
    """Where a run's results are, and its last evaluation."""

    run_dir: Path
    final_model: Path | None
    final_evaluation: EvaluationResult | None
    interrupted: bool


def run_metadata() -> dict[str, Any]:
    """Package versions and git revision, saved with every run's config."""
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
    return {"versions": versions, "git_revision": revision, "python": platform.python_version()}


def resolved_config_json(config: TrainConfig, **extra: Any) -> str:
    """The config JSON that config.json stores (and `--dry-run` prints, with ``extra`` entries)."""
    from stable_baselines3.common.utils import get_device

    device = get_device(config.device)
    return dumps(config, **run_metadata(), resolved_device=str(device),
                 resolved_precision=resolve_precision(config.precision, device), **extra)


def _featurizer(config: TrainConfig, demos: Sequence[Demonstration]) -> Any:
    if config.features == "raw":
        return None
    if config.features == "relative":
        return RelativeMetaWorldFeatures.fit([d.observations for d in demos], min_std=config.feature_min_std)
    return Standardizer.fit([d.observations for d in demos], min_std=config.feature_min_std)


EVAL_VARIATION_SEED = 10_000  # evaluation variations are drawn from seed + this, apart from training's


def make_task_env(config: TrainConfig, *, evaluation: bool = False) -> Any:
    """The run's Meta-World env (protocol fields of ``config``).

    An evaluation env draws its variations apart from training's and cycles through all of
    them in a fixed shuffled order; `train` makes a fresh one for every evaluation, so each
    evaluation of a run sees the same variations (differences between evaluations are the
    policy's, not the draw's).
    """
    return make_metaworld_env(config.task, config.task_seed, max_steps=config.max_episode_steps,
                              task_variation=config.task_variation, action_repeat=config.action_repeat,
                              variation_seed=config.seed + (EVAL_VARIATION_SEED if evaluation else 0),
                              cycle_variations=evaluation)


def build_training_env(config: TrainConfig, demos: Sequence[Demonstration], key_states: Sequence[KeyStates],
                       reward_scale: float | None = None) -> KOIRewardWrapper:
    """The Meta-World env wrapped for OT rewards, as `train` uses it."""
    env = make_task_env(config)
    scaler = RewardScaler(target=config.reward_target, fixed_scale=reward_scale)
    return KOIRewardWrapper(env, demos, [k.weights for k in key_states], featurizer=_featurizer(config, demos),
                            reward_scale=scaler)


def build_model(config: TrainConfig, env: Any, demos: Sequence[Demonstration]) -> KOIDDPG:
    return KOIDDPG(
        "MlpPolicy", env, demos=demos, bc_weight_mode=config.bc_weight_mode,  # type: ignore[arg-type]
        bc_alpha=config.bc_alpha, bc_loss_form=config.bc_loss_form,  # type: ignore[arg-type]
        exploration_std=config.exploration_std, critic_warmup_steps=config.critic_warmup_steps,
        target_policy_noise=config.target_policy_noise, target_noise_clip=config.target_noise_clip,
        diagnostics_every=config.diagnostics_every, learning_rate=config.learning_rate,
        buffer_size=config.buffer_size, learning_starts=config.learning_starts, batch_size=config.batch_size,
        tau=config.tau, gamma=config.gamma, train_freq=config.train_freq, n_steps=config.n_steps,
        gradient_steps=config.gradient_steps, demo_batch_fraction=config.demo_batch_fraction,
        bc_on_replay=config.bc_on_replay, bc_proposals=config.bc_proposals,
        precision=config.precision, device=config.device,  # type: ignore[arg-type]
        policy_kwargs=policy_kwargs_for(config.net, config.net_arch, config.n_critics,
                                        critic_layer_norm=config.critic_layer_norm), seed=config.seed,
    )


def _make_logger(run_dir: Path, start_step: int) -> Any:
    # SB3's CSV output truncates its file, so each segment of a resumed run gets its own folder.
    folder = run_dir / "logs" / f"from_step_{start_step}"
    formats = ["csv"]
    try:
        import tensorboard  # noqa: F401

        formats.append("tensorboard")
    except ImportError:
        pass
    return configure(str(folder), formats)


def train(config: TrainConfig, run_dir: str | os.PathLike[str], *, resume: bool = False,
          progress: Any = None, steps: int | None = None) -> TrainResult:
    """Run the paper's pipeline into ``run_dir``; see the CLI's `koi-sb3 train` for the files it writes.

    Args:
        config: the run's configuration (ignored on resume: the run's config.json is used).
        run_dir: the run directory (created).
        resume: continue the run in ``run_dir`` from its last checkpoint.
        steps: with ``resume``, a new step budget for the run (extends a finished one).
        progress: an optional object with ``start(total, done)``, ``advance(step)`` and
            ``evaluated(step, result)`` methods (the CLI's rich display).
    """
    run_dir = Path(run_dir)
    config_path = run_dir / "config.json"
    if config.torch_threads > 0:
        import torch

        torch.set_num_threads(config.torch_threads)
    state: dict[str, Any] = {}
    state_path = run_dir / "checkpoints" / "state.json"
    if resume:
        if not config_path.is_file():
            raise FileNotFoundError(f"cannot resume: {config_path} does not exist")
        config = config_from_json(json.loads(config_path.read_text()))
        if steps is not None and steps != config.steps:
            config = replace(config, steps=steps)
            atomic_write_text(config_path, resolved_config_json(config) + "\n")
        if state_path.is_file():
            state = json.loads(state_path.read_text())
        else:  # it never reached its first checkpoint: --resume starts it with its own config
            resume = False
    if not resume:
        if (run_dir / "final_model.zip").exists() or state_path.is_file():
            raise FileExistsError(f"{run_dir} already holds a run: pass --resume to continue it, or another --out")
        check_task(config.task)
        _clear_unstarted_run(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(config_path, resolved_config_json(config) + "\n")

    demo_path = Path(config.demos) if config.demos else run_dir / "demos.npz"
    if demo_path.is_file():
        demos = load_demos(demo_path)
    else:
        if config.demos:
            raise FileNotFoundError(f"demo file {demo_path} does not exist (record one with `koi-sb3 collect`)")
        demos = collect_demos(config.task, config.num_demos, demo_path, task_seed=config.task_seed,
                              action_repeat=config.action_repeat)
    key_states = key_states_for(config, demos)
    save_key_states(run_dir / "keystates.json", key_states)

    env = build_training_env(config, demos, key_states, state.get("reward_scale"))
    eval_env = functools.partial(make_task_env, config, evaluation=True)  # fresh each time: the same variations
    evaluations = run_dir / "evaluations.csv"
    on_result = None if progress is None else progress.evaluated
    if resume:
        model = KOIDDPG.load(run_dir / "checkpoints" / "latest.zip", env=env)
        buffer_path = run_dir / "checkpoints" / "latest_replay_buffer.pkl"
        if buffer_path.is_file():
            model.load_replay_buffer(buffer_path)
        elif model.num_timesteps < config.steps:
            why = (" (a finished run deletes it unless trained with --keep-buffer)"
                   if (run_dir / "final_model.zip").exists() else "")
            raise FileNotFoundError(f"cannot continue {run_dir} to {config.steps} steps: its replay buffer "
                                    f"{buffer_path} is missing{why}")
        model.set_logger(_make_logger(run_dir, model.num_timesteps))
        _drop_evaluations_after(evaluations, model.num_timesteps)
    else:
        model = build_model(config, env, demos)
        model.set_logger(_make_logger(run_dir, 0))
        model.pretrain_bc(config.bc_steps, config.bc_batch_size, config.bc_learning_rate,
                          progress_bar=progress is not None)
        record_evaluation(model, eval_env, config.eval_episodes, 0, evaluations, on_result)

    if config.method == "bc":
        # No fine-tuning: the BC policy is evaluated again at the step budget for the curves.
        final = record_evaluation(model, eval_env, config.eval_episodes, config.steps, evaluations, on_result)
        return _finish(model, run_dir, final, interrupted=False)

    remaining = config.steps - model.num_timesteps
    callbacks: list[BaseCallback] = [PeriodicEvaluation(eval_env, config.eval_every, config.eval_episodes,
                                                        evaluations, on_result),
                                     Checkpointer(run_dir, config.checkpoint_every, env)]
    if progress is not None:
        progress.start(config.steps, model.num_timesteps)
        callbacks.append(_ProgressCallback(progress))
    interrupted = False
    try:
        if remaining > 0:
            model.learn(remaining, callback=CallbackList(callbacks), reset_num_timesteps=False, log_interval=4)
    except KeyboardInterrupt:
        interrupted = True
    if interrupted:
        save_checkpoint(model, run_dir, env)
        return TrainResult(run_dir, None, None, interrupted=True)
    last: EvaluationResult | None = _last_evaluation(evaluations)
    if model.num_timesteps % config.eval_every:  # the periodic evaluation did not land on the last step
        last = record_evaluation(model, eval_env, config.eval_episodes, model.num_timesteps, evaluations, on_result)
    save_checkpoint(model, run_dir, env)
    if not config.keep_replay_buffer:
        # The run is complete: nothing will resume it, and the buffer is most of its size on disk.
        (run_dir / "checkpoints" / "latest_replay_buffer.pkl").unlink(missing_ok=True)
    return _finish(model, run_dir, last, interrupted=False)


def _clear_unstarted_run(run_dir: Path) -> None:
    """Remove what an attempt that stopped before its first checkpoint left (its demos stay: they are whole)."""
    for name in ("config.json", "keystates.json", "evaluations.csv", "learning_curve.png", "diagnostics.png"):
        (run_dir / name).unlink(missing_ok=True)
    shutil.rmtree(run_dir / "logs", ignore_errors=True)


class _ProgressCallback(BaseCallback):
    def __init__(self, progress: Any) -> None:
        super().__init__()
        self.progress = progress

    def _on_step(self) -> bool:
        self.progress.advance(self.num_timesteps)
        return True


def _drop_evaluations_after(path: Path, step: int) -> None:
    """Forget evaluations made after the checkpoint a resumed run continues from."""
    if not path.exists():
        return
    rows = list(csv.reader(path.open()))
    kept = [rows[0]] + [row for row in rows[1:] if int(row[0]) <= step]
    with atomic_path(path) as temporary, open(temporary, "w", newline="") as file:
        csv.writer(file).writerows(kept)


def _last_evaluation(path: Path) -> EvaluationResult | None:
    rows = list(csv.DictReader(path.open()))
    if not rows:
        return None
    last = rows[-1]
    return EvaluationResult(float(last["success_rate"]), float(last["mean_return"]), (), ())


def _finish(model: KOIDDPG, run_dir: Path, final: EvaluationResult | None, interrupted: bool) -> TrainResult:
    final_model = run_dir / "final_model.zip"
    with atomic_path(final_model) as temporary:
        model.save(temporary)
    from koi_sb3.plots import plot_diagnostics, plot_learning_curves, read_diagnostics

    plot_learning_curves([run_dir], run_dir / "learning_curve.png")
    if "diag/q_data" in read_diagnostics(run_dir):
        plot_diagnostics(run_dir, run_dir / "diagnostics.png")
    return TrainResult(run_dir, final_model, final, interrupted)


def load_run_config(run_dir: str | os.PathLike[str]) -> TrainConfig:
    """The config of a run directory (from its config.json)."""
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} is not a run directory: {path} does not exist")
    return config_from_json(json.loads(path.read_text()))
