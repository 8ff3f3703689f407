"""The `koi-sb3 train` pipeline on any suite: demos, key states, BC, fine-tuning, evaluation.

The suite (:mod:`koi_sb3.suites`) supplies the env and the demos' expert; the run
directory (:mod:`koi_sb3.runs.run_dir`) holds every file; evaluation and checkpoints are
:mod:`koi_sb3.runs.evaluation` and :mod:`koi_sb3.runs.callbacks`. Everything a run can check is
checked before it writes anything.

Example (the key states a method uses, on a small synthetic demo):
    >>> import numpy as np
    >>> from koi_sb3.runs.config import TrainConfig
    >>> demo = Demonstration(np.cumsum(np.ones((41, 2)), axis=0), np.zeros((40, 1)),
    ...                      infos={"success": (np.arange(40) >= 30).astype(float)})
    >>> make_semantic_source("info", flags=("success",))
    InfoFlagSemantic(flags=('success',))
    >>> keys = key_states_for(TrainConfig(task="drawer-close-v3", method="koi"), [demo])[0]
    >>> keys.semantic, len(keys.motion), keys.motion_source["source"]  # no frames: motion from state changes
    ((31,), 1, 'state')
    >>> float(key_states_for(TrainConfig(method="rot"), [demo])[0].weights.std())
    0.0
"""

from __future__ import annotations

import contextlib
import functools
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, CallbackList

from koi_sb3.demos import Demonstration, load_demos
from koi_sb3.envs.pixels import pixel_demos
from koi_sb3.envs.wrapper import KOIRewardWrapper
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
from koi_sb3.learner.algorithm import KOIDDPG
from koi_sb3.learner.learned_reward import LearnedOTReward
from koi_sb3.ot.rewards import RewardScaler
from koi_sb3.runs.callbacks import Checkpointer, PeriodicEvaluation, ProgressCallback
from koi_sb3.runs.config import TrainConfig
from koi_sb3.runs.evaluation import (
    EvaluationResult,
    drop_evaluations_after,
    last_evaluation,
    record_evaluation,
)
from koi_sb3.runs.run_dir import (
    CHECKPOINT,
    REPLAY_BUFFER,
    STATE,
    clear_run,
    clear_unstarted_run,
    load_run_config,
    make_logger,
    read_state,
    save_checkpoint,
    write_config,
    write_final_model,
)
from koi_sb3.suites import Suite, get_suite

__all__ = ["TrainResult", "build_learned_reward", "build_model", "build_reward_env", "build_training_env",
           "check_demos_fit", "collect_demos", "describe_key_states", "key_states_for", "learner_env",
           "learner_inputs", "make_learner_env", "make_semantic_source", "make_task_env", "observation_demos", "train"]


# ---- demonstrations and key states --------------------------------------------------------------

def collect_demos(config: TrainConfig, out: str | os.PathLike[str], episodes: int | None = None
                  ) -> list[Demonstration]:
    """Record ``episodes`` (default ``config.num_demos``) demos with the suite's expert into ``out`` (its folder is
    created)."""
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    return get_suite(config.suite).record_expert_demos(config, episodes or config.num_demos, out)


def check_demos_fit(demos: Sequence[Demonstration], env: gym.Env[Any, Any], where: str) -> None:
    """A ValueError naming ``where`` unless every demo's observations and actions fit ``env``'s spaces."""
    if not isinstance(env.action_space, gym.spaces.Box):
        raise ValueError(f"the env's action space is {env.action_space}: KOIDDPG needs a continuous Box")
    obs_dim = gym.spaces.flatdim(env.observation_space)
    act_dim = int(np.prod(env.action_space.shape))
    for k, demo in enumerate(demos):
        if demo.observations.shape[1] != obs_dim:
            raise ValueError(f"{where}: demo {k} has {demo.observations.shape[1]} values per observation, the env "
                             f"{obs_dim} ({env.observation_space})")
        if demo.actions.shape[1] != act_dim:
            raise ValueError(f"{where}: demo {k} has {demo.actions.shape[1]} values per action, the env {act_dim} "
                             f"({env.action_space})")


def make_semantic_source(name: str, *, flags: Sequence[str] = (), indices: Sequence[int] = (), every: int = 10,
                         vlm: dict[str, Any] | None = None, description: str = "the task") -> SemanticSource:
    """Build a semantic key-state source by name: info | manual | uniform | uvd | vlm.

    ``vlm`` holds ``model``, ``base_url``, ``subgoals``, ``cache_dir`` and ``api_key`` (used, never saved);
    ``description`` names the task in the VLM's prompt.
    """
    if name == "info":
        if not flags:
            raise ValueError("semantic=info needs `semantic_flags`: the info flags that mark subgoals")
        return InfoFlagSemantic(tuple(flags))
    if name == "manual":
        return ManualSemantic(tuple(indices))
    if name == "uniform":
        return UniformSemantic(every)
    if name == "uvd":
        return UVDSemantic()
    if name == "vlm":
        from koi_sb3.keystates.vlm import VLMSemantic, VLMSettings

        options = dict(vlm or {})
        if not options.get("model"):
            raise ValueError("semantic=vlm needs `vlm_model` (and `vlm_base_url` for a local server); the API key "
                             "comes from OPENAI_API_KEY")
        settings = VLMSettings(model=options["model"], base_url=options.get("base_url"),
                               cache_dir=options.get("cache_dir"))
        return VLMSemantic(settings, description, subgoals=tuple(options.get("subgoals") or ()),
                           api_key=options.get("api_key"))
    raise ValueError(f"unknown semantic source {name!r}; choose info, manual, uniform, uvd or vlm")


def resolve_semantic(name: str, flags: Sequence[str], demos: Sequence[Demonstration]) -> tuple[str, str]:
    """The semantic source ``name`` stands for on ``demos`` (``auto`` resolved), and why, in words.

    ``auto`` is ``info`` where every demo records each of ``flags`` and each turns true in it, else
    ``uvd`` on the observations, which needs no flags.

    Example:
        >>> import numpy as np
        >>> demo = Demonstration(np.zeros((11, 3)), np.zeros((10, 1)))
        >>> resolve_semantic("auto", ("is_success",), [demo])
        ('uvd', "auto: the demos record no info flag 'is_success' (recorded: none), so uvd on the observations")
        >>> resolve_semantic("manual", (), [demo])[0]
        'manual'
    """
    if name != "auto":
        return name, f"semantic={name}"
    for demo in demos:
        for flag in flags:
            if flag not in demo.infos:
                recorded = ", ".join(sorted(demo.infos)) or "none"
                return "uvd", (f"auto: the demos record no info flag {flag!r} (recorded: {recorded}), so uvd on the "
                               "observations")
            if not np.any(np.asarray(demo.infos[flag]) > 0):
                return "uvd", f"auto: info flag {flag!r} never turns true in a demo, so uvd on the observations"
    return "info", f"auto: info flags {', '.join(flags)}"


def key_states_for(config: TrainConfig, demos: Sequence[Demonstration]) -> list[KeyStates]:
    """The key states (and marginals) the configured method uses, one per demo.

    Optical flow needs frames: a demo without them takes its motion key states from state
    changes instead. keystates.json records which sources ran (``semantic_source``), and for
    ``semantic=auto`` why (``semantic_source["chosen"]``).
    """
    semantic_name, motion = config.key_state_recipe()
    suite = get_suite(config.suite)
    flags = suite.subgoal_flags(config, demos)
    chosen = None
    if semantic_name is not None:
        semantic_name, chosen = resolve_semantic(semantic_name, flags, demos)
    source = None if semantic_name is None else make_semantic_source(
        semantic_name, flags=flags, indices=config.semantic_indices,
        every=config.semantic_every, description=suite.task_description(config.task),
        vlm={"model": config.vlm_model, "base_url": config.vlm_base_url, "subgoals": config.vlm_subgoals,
             "cache_dir": config.vlm_cache_dir})
    keys = [compute_key_states(demo, source, "state" if motion == "flow" and demo.frames is None else motion,
                               config.marginal) for demo in demos]
    if config.semantic == "auto" and chosen is not None:
        keys = [replace(k, semantic_source={**k.semantic_source, "chosen": chosen}) for k in keys]
    return keys


def describe_key_states(key_states: Sequence[KeyStates]) -> str:
    """One line on the key states of a run: the sources, why (``auto``) and the indices of the first demo.

    Example:
        >>> import numpy as np
        >>> from koi_sb3.runs.config import TrainConfig
        >>> success = (np.arange(40) >= 30).astype(float)
        >>> demo = Demonstration(np.zeros((41, 2)), np.zeros((40, 1)), infos={"is_success": success})
        >>> describe_key_states(key_states_for(TrainConfig(suite="gymnasium", task="Pendulum-v1"), [demo]))
        'key states: semantic info (auto: info flags is_success), motion state; demo 0: semantic [31], motion [1]'
    """
    first = key_states[0]
    semantic = first.semantic_source.get("source", "none") if first.semantic_source else "none"
    why = first.semantic_source.get("chosen") if first.semantic_source else None
    motion = first.motion_source.get("source", "none") if first.motion_source else "none"
    return (f"key states: semantic {semantic}{f' ({why})' if why else ''}, motion {motion}; demo 0: semantic "
            f"{list(first.semantic)}, motion {list(first.motion)}")


# ---- env and model --------------------------------------------------------------------------------

def make_task_env(config: TrainConfig, *, evaluation: bool = False) -> gym.Env[Any, Any]:
    """The run's env from its suite (``evaluation``: one whose episodes start alike every time)."""
    return get_suite(config.suite).make_env(config, evaluation=evaluation)


def learner_inputs(config: TrainConfig) -> Callable[[np.ndarray], np.ndarray]:
    """The map from the suite's observations ``(..., d)`` to what the actor and critic see (``policy_inputs``).

    Example:
        >>> from koi_sb3.runs.config import TrainConfig
        >>> learner_inputs(TrainConfig(policy_inputs="relative"))(np.zeros(39)).shape
        (11,)
    """
    transform = get_suite(config.suite).input_map(config)
    return (lambda observations: observations) if transform is None else transform


def learner_env(config: TrainConfig, env: gym.Env[Any, Any]) -> gym.Env[Any, Any]:
    """``env`` with the observations the learner sees: itself, or wrapped in gymnasium's ``TransformObservation``.

    Wrap outside :class:`KOIRewardWrapper`: the OT reward keeps comparing the full observations.
    """
    transform = get_suite(config.suite).input_map(config)
    if transform is None:
        return env
    shape = transform(np.zeros(gym.spaces.flatdim(env.observation_space))).shape
    space = gym.spaces.Box(-np.inf, np.inf, shape, np.float64)
    return gym.wrappers.TransformObservation(env, transform, space)


def make_learner_env(config: TrainConfig, *, evaluation: bool = False) -> gym.Env[Any, Any]:
    """:func:`make_task_env` with the learner's observations (:func:`learner_env`): what a model acts on."""
    return learner_env(config, make_task_env(config, evaluation=evaluation))


def build_training_env(config: TrainConfig, demos: Sequence[Demonstration], key_states: Sequence[KeyStates],
                       reward_scale: float | None = None) -> gym.Env[Any, Any]:
    """The suite's env wrapped for OT rewards and the learner's inputs, as `train` uses it.

    With pixel observations the env comes unwrapped: the learner computes the rewards on its
    own features (:func:`build_learned_reward`).
    """
    if config.obs != "state":
        return get_suite(config.suite).make_env(config)
    return learner_env(config, build_reward_env(config, demos, key_states, reward_scale))


def build_reward_env(config: TrainConfig, demos: Sequence[Demonstration], key_states: Sequence[KeyStates],
                     reward_scale: float | None = None) -> KOIRewardWrapper:
    """The suite's env in :class:`KOIRewardWrapper` (state observations): the OT reward of the full observations."""
    suite = get_suite(config.suite)
    scaler = RewardScaler(target=config.reward_target, fixed_scale=reward_scale)
    return KOIRewardWrapper(suite.make_env(config), demos, [k.weights for k in key_states],
                            featurizer=suite.featurizer(config, demos), reward_scale=scaler, reward=config.reward,
                            reward_kwargs=config.reward_kwargs)


def observation_demos(config: TrainConfig, demos: Sequence[Demonstration],
                      observation_space: gym.spaces.Space[Any]) -> list[Demonstration]:
    """The demos with the learner's observations: as recorded (or through ``policy_inputs``) for ``obs=state``,
    stacked frames for pixels."""
    if config.obs == "state":
        transform = get_suite(config.suite).input_map(config)
        if transform is None:
            return list(demos)
        return [replace(demo, observations=transform(demo.observations)) for demo in demos]
    return pixel_demos(demos, observation_space, config.frame_stack)


def build_learned_reward(config: TrainConfig, demos: Sequence[Demonstration], key_states: Sequence[KeyStates],
                         observation_space: gym.spaces.Space[Any]) -> LearnedOTReward | None:
    """The learner's OT reward of a pixel run (None for state observations, whose env computes them)."""
    if config.obs == "state":
        return None
    pixel = observation_demos(config, demos, observation_space)
    return LearnedOTReward([d.observations for d in pixel], observation_space, [k.weights for k in key_states],
                           features=config.pixel_reward_features, refresh_every=config.reward_refresh_steps,
                           reward_target=config.reward_target, seed=config.seed, reward=config.reward,
                           reward_kwargs=config.reward_kwargs)


def build_model(config: TrainConfig, env: Any, demos: Sequence[Demonstration],
                key_states: Sequence[KeyStates] = ()) -> KOIDDPG:
    """The KOIDDPG learner of ``config`` on ``env`` (``key_states``: the marginals of a pixel run's reward).

    The learner is ``KOIDDPG(policy, env, demos, learner=config.learner, **config.learner_kwargs)``: the one
    a user builds from Python, with the run's seed and reward settings.
    """
    policy = {"state": "MlpPolicy", "pixels": "CnnPolicy", "pixels+state": "MultiInputPolicy"}[config.obs]
    if config.obs != "state" and not key_states:
        key_states = key_states_for(config, demos)
    return KOIDDPG(policy, env, demos=observation_demos(config, demos, env.observation_space),
                   learner=config.learner, **config.learner_kwargs,
                   learned_reward=build_learned_reward(config, demos, key_states, env.observation_space),
                   success_bonus=config.success_bonus, seed=config.seed)


# ---- training -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class TrainResult:
    """Where a run's results are, and its last evaluation."""

    run_dir: Path
    final_model: Path | None
    final_evaluation: EvaluationResult | None
    interrupted: bool


def train(config: TrainConfig, run_dir: str | os.PathLike[str], *, resume: bool = False, overwrite: bool = False,
          progress: Any = None, steps: int | None = None) -> TrainResult:
    """Run the pipeline into ``run_dir``; see the CLI's `koi-sb3 train` for the files it writes.

    Args:
        config: the run's configuration (ignored on resume: the run's config.json is used).
        run_dir: the run directory (created).
        resume: continue the run in ``run_dir`` from its last checkpoint.
        overwrite: start afresh where ``run_dir`` already holds a run (its files are removed once
            every check has passed; other files in the folder stay).
        steps: with ``resume``, a new step budget for the run (extends a finished one).
        progress: an optional object with ``start(total, done)``, ``advance(step)`` and
            ``evaluated(step, result)`` methods, and optionally ``note(text)`` for one-line
            reports such as the key states chosen (the CLI's rich display).
    """
    run_dir = Path(run_dir)
    if resume:
        config = _config_to_resume(run_dir, steps)
        resume = (run_dir / STATE).is_file()  # one that never reached a checkpoint starts with its own config
    if resume:
        demos, key_states = _load_run_inputs(run_dir, config)
    else:
        config, demos, key_states = _start_run(run_dir, config, overwrite)
    if progress is not None and hasattr(progress, "note") and key_states:
        progress.note(describe_key_states(key_states))
    env = build_training_env(config, demos, key_states, read_state(run_dir).get("reward_scale"))
    with contextlib.closing(env):  # a rendering env holds a GL context: release it before exit
        eval_env = functools.partial(make_learner_env, config, evaluation=True)  # fresh each time: the same starts
        evaluations = run_dir / "evaluations.csv"
        on_result = None if progress is None else progress.evaluated
        if resume:
            model = _resumed_model(run_dir, config, env)
            model.set_learned_reward(build_learned_reward(config, demos, key_states, env.observation_space))
            drop_evaluations_after(evaluations, model.num_timesteps)
        else:
            model = build_model(config, env, demos, key_states)
            model.set_logger(make_logger(run_dir, 0))
            model.pretrain_bc(config.bc_steps, progress_bar=progress is not None)
            record_evaluation(model, eval_env, config.eval_episodes, 0, evaluations, on_result)
        if config.method == "bc":
            # No fine-tuning: the BC policy is evaluated again at the step budget for the curves.
            final = record_evaluation(model, eval_env, config.eval_episodes, config.steps, evaluations, on_result)
            return TrainResult(run_dir, write_final_model(model, run_dir), final, interrupted=False)

        return _fine_tune(config, run_dir, model, eval_env, progress)


def _fine_tune(config: TrainConfig, run_dir: Path, model: KOIDDPG, eval_env: Callable[[], Any],
               progress: Any) -> TrainResult:
    """``model.learn`` to the step budget with evaluations and checkpoints, then the final evaluation and model."""
    evaluations = run_dir / "evaluations.csv"
    on_result = None if progress is None else progress.evaluated
    callbacks: list[BaseCallback] = [
        PeriodicEvaluation(eval_env, config.eval_every, config.eval_episodes, evaluations, on_result),
        Checkpointer(run_dir, config.checkpoint_every, keep=config.keep_checkpoints)]
    if progress is not None:
        progress.start(config.steps, model.num_timesteps)
        callbacks.append(ProgressCallback(progress))
    try:
        if config.steps > model.num_timesteps:
            model.learn(config.steps - model.num_timesteps, callback=CallbackList(callbacks),
                        reset_num_timesteps=False, log_interval=4)
    except KeyboardInterrupt:
        save_checkpoint(model, run_dir)
        return TrainResult(run_dir, None, None, interrupted=True)
    last = last_evaluation(evaluations)
    if model.num_timesteps % config.eval_every:  # the periodic evaluation did not land on the last step
        last = record_evaluation(model, eval_env, config.eval_episodes, model.num_timesteps, evaluations, on_result)
    save_checkpoint(model, run_dir)
    if not config.keep_replay_buffer:
        # The run is complete: nothing will resume it, and the buffer is most of its size on disk.
        (run_dir / REPLAY_BUFFER).unlink(missing_ok=True)
    return TrainResult(run_dir, write_final_model(model, run_dir), last, interrupted=False)


def _config_to_resume(run_dir: Path, steps: int | None) -> TrainConfig:
    """The stored config of a run to continue, with a new step budget written back if given; a ValueError for a
    finished run that the budget does not extend (nothing would be trained)."""
    config = load_run_config(run_dir)
    done = read_state(run_dir).get("num_timesteps", 0)
    if (run_dir / "final_model.zip").exists() and (steps or config.steps) <= done:
        buffer = ("" if (run_dir / REPLAY_BUFFER).is_file() else
                  " (only a run whose replay buffer was kept, with `keep_replay_buffer`, can be continued)")
        raise ValueError(f"{run_dir} is a finished run of {done} steps: give a larger `steps` to continue it"
                         f"{buffer}, or pass `overwrite` (without `resume`) to start it afresh")
    if steps is not None and steps != config.steps:
        config = replace(config, steps=steps)
        write_config(run_dir, config)
    return config


def _start_run(run_dir: Path, config: TrainConfig, overwrite: bool = False
               ) -> tuple[TrainConfig, list[Demonstration], list[KeyStates]]:
    """Check everything, then write config.json and keystates.json of a new run (recording demos if needed).

    The config written (and returned) records ``num_demos`` as the number of demos the run uses.
    """
    suite = get_suite(config.suite)
    suite.check(config)
    held = (run_dir / "final_model.zip").exists() or (run_dir / STATE).is_file()
    if held and not overwrite:
        raise FileExistsError(_held_run_message(run_dir))
    recorded_demos = not config.demos
    if held:
        clear_run(run_dir, recorded_demos=recorded_demos)  # only once the checks above have passed
    demo_path = Path(config.demos) if config.demos else run_dir / "demos.npz"
    if config.demos and not demo_path.is_file():
        raise FileNotFoundError(f"demo file {demo_path} does not exist (`demos`)")
    if not demo_path.is_file() and not suite.has_expert:
        raise ValueError(f"suite {suite.name} has no scripted expert for {config.task!r}: record demos from a policy "
                         "or a dataset first (`koi-sb3 collect`, koi_sb3.envs.demo_sources) and set `demos`")
    key_states: list[KeyStates] | None = None
    if demo_path.is_file():  # everything is checked before the run directory is touched
        demos = _check_demos(suite, config, load_demos(demo_path), demo_path)
        key_states = key_states_for(config, demos)
    clear_unstarted_run(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if key_states is None:
        demos = _check_demos(suite, config, suite.record_expert_demos(config, config.num_demos, demo_path), demo_path)
        key_states = key_states_for(config, demos)
    config = replace(config, num_demos=len(demos))
    write_config(run_dir, config)
    save_key_states(run_dir / "keystates.json", key_states)
    return config, demos, key_states


def _held_run_message(run_dir: Path) -> str:
    """What to do about a run directory that already holds a run: start afresh, go elsewhere, or continue."""
    state = read_state(run_dir)
    finished = (run_dir / "final_model.zip").exists()
    try:
        budget = load_run_config(run_dir).steps
    except (FileNotFoundError, ValueError, TypeError):
        budget = None
    if finished:
        where = f"a finished run of {budget} steps" if budget is not None else "a finished run"
        extend = ("`resume` with a larger `steps` continues it" +
                  ("" if (run_dir / REPLAY_BUFFER).is_file() else
                   " only where its replay buffer was kept (`keep_replay_buffer`), which this one was not"))
    else:
        where = f"a run stopped at step {state.get('num_timesteps', 0)}"
        extend = "`resume` continues it"
    return (f"{run_dir} already holds {where}: pass `overwrite` to start it afresh, choose another run directory, "
            f"or {extend}")


def _check_demos(suite: Suite, config: TrainConfig, demos: list[Demonstration], path: Path) -> list[Demonstration]:
    env = learner_env(config, suite.make_env(config))
    try:
        where = f"{path} does not fit env {config.task!r}"
        try:
            shaped = observation_demos(config, demos, env.observation_space)
        except ValueError as error:
            raise ValueError(f"{where} with obs={config.obs}: {error}") from None
        check_demos_fit(shaped, env, where)
    finally:
        env.close()
    return demos


def _load_run_inputs(run_dir: Path, config: TrainConfig) -> tuple[list[Demonstration], list[KeyStates]]:
    """The demos and key states a resumed run was started with (key states recomputed: they are deterministic)."""
    demos = load_demos(Path(config.demos) if config.demos else run_dir / "demos.npz")
    return demos, key_states_for(config, demos)


def _resumed_model(run_dir: Path, config: TrainConfig, env: gym.Env[Any, Any]) -> KOIDDPG:
    model = KOIDDPG.load(run_dir / CHECKPOINT, env=env)
    if (run_dir / REPLAY_BUFFER).is_file():
        model.load_replay_buffer(run_dir / REPLAY_BUFFER)
    elif model.num_timesteps < config.steps:
        why = (" (a finished run deletes it unless trained with `keep_replay_buffer`)"
               if (run_dir / "final_model.zip").exists() else "")
        raise FileNotFoundError(f"cannot continue {run_dir} to {config.steps} steps: its replay buffer "
                                f"{run_dir / REPLAY_BUFFER} is missing{why}")
    model.set_logger(make_logger(run_dir, model.num_timesteps))
    return model
