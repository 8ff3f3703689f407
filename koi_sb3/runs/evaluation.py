"""Evaluating a policy: deterministic episodes, success at the last step, and evaluations.csv.

Success is ``info["is_success"]`` at an episode's last step, where the env reports it; an env
that never does (Pendulum) has an unknown success rate (None, an empty cell in evaluations.csv),
and its runs are read by their return. A learner that deploys BC proposals is evaluated twice, on
the same starts: as deployed (``success_rate``, ``mean_return``) and its actor alone
(``actor_success_rate``, ``actor_mean_return``), which is what fine-tuning itself learned.

Example:
    >>> import gymnasium as gym
    >>> class Zero:
    ...     def predict(self, observation, deterministic=True):
    ...         return [0.0], None
    >>> result = evaluate_success(Zero(), gym.make("Pendulum-v1", max_episode_steps=5), episodes=2)
    >>> result.success_rate, len(result.returns)  # Pendulum reports no success
    (None, 2)
"""

from __future__ import annotations

import csv
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from koi_sb3._files import atomic_path
from koi_sb3.demos import Demonstration
from koi_sb3.envs.pixels import PIXELS_KEY

__all__ = ["EVALUATIONS_HEADER", "ActorAlone", "EvaluationResult", "InputMappedPolicy", "drop_evaluations_after",
           "evaluate_success", "last_evaluation", "record_evaluation", "record_rollout"]

EVALUATIONS_HEADER = ("step", "success_rate", "mean_return", "episodes", "actor_success_rate", "actor_mean_return")


@dataclass(frozen=True)
class EvaluationResult:
    """Success rate (info["is_success"] at the final step; None where the env reports no success) and mean env
    return over episodes."""

    success_rate: float | None
    mean_return: float
    successes: tuple[bool | None, ...]
    returns: tuple[float, ...]

    def headline(self) -> str:
        """The result in words: success rate and return, or the return alone where success is unknown.

        Example:
            >>> EvaluationResult(0.5, -3.0, (True, False), (-1.0, -5.0)).headline()
            'success rate 50%, return -3.0'
            >>> EvaluationResult(None, -3.0, (None,), (-3.0,)).headline()
            'return -3.0 (the env reports no success)'
        """
        if self.success_rate is None:
            return f"return {self.mean_return:.1f} (the env reports no success)"
        return f"success rate {self.success_rate:.0%}, return {self.mean_return:.1f}"


@dataclass(frozen=True)
class InputMappedPolicy:
    """A model that acts on ``transform(observation)``, to run on the suite's own env (full observations kept).

    Example:
        >>> class Echo:
        ...     def predict(self, observation, deterministic=True):
        ...         return observation, None
        >>> InputMappedPolicy(Echo(), lambda o: o[:1]).predict(np.array([0.5, 2.0]))[0]
        array([0.5])
    """

    model: Any
    transform: Callable[[np.ndarray], np.ndarray]

    def predict(self, observation: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, Any]:
        return self.model.predict(self.transform(observation), deterministic=deterministic)


@dataclass(frozen=True)
class ActorAlone:
    """A KOIDDPG's actor without the BC proposals it deploys: SB3's ``policy.predict``, the actor's action.

    Example:
        >>> class Policy:
        ...     def predict(self, observation, deterministic=True):
        ...         return "actor", None
        >>> class Model:
        ...     policy = Policy()
        ...     def predict(self, observation, deterministic=True):
        ...         return "chosen", None
        >>> ActorAlone(Model()).predict(None)[0]
        'actor'
    """

    model: Any

    def predict(self, observation: Any, deterministic: bool = True) -> tuple[Any, Any]:
        return self.model.policy.predict(observation, deterministic=deterministic)


def deploys_proposals(model: Any) -> bool:
    """Whether ``model`` acts with BC proposals beside its actor (then its actor alone is evaluated too)."""
    return bool(getattr(getattr(model, "proposals", None), "enabled", False))


def record_rollout(model: Any, env: Any) -> tuple[Demonstration, float, bool | None]:
    """One deterministic episode of ``model`` in a gymnasium ``env``: (episode, return, success or None where the
    last step's info has no ``is_success``)."""
    observation, _ = env.reset()
    observations, actions, done, total, info = [observation], [], False, 0.0, {}
    while not done:
        action, _ = model.predict(observation, deterministic=True)
        observation, reward, terminated, truncated, info = env.step(action)
        observations.append(observation)
        actions.append(action)
        total += float(reward)
        done = terminated or truncated
    space = env.observation_space
    flat = np.stack([np.asarray(gym.spaces.flatten(space, o), dtype=np.float64) for o in observations])
    episode = Demonstration(flat, np.asarray(actions, dtype=np.float64).reshape(len(actions), -1),
                            frames=_newest_frames(observations))
    success = info.get("is_success")
    return episode, total, None if success is None else bool(success)


def _newest_frames(observations: list[Any]) -> np.ndarray | None:
    """``(T + 1, H, W, 3)``: the newest frame of each stacked pixel observation, or None for other observations."""
    pixels = [o[PIXELS_KEY] if isinstance(o, dict) else o for o in observations]
    if not (isinstance(pixels[0], np.ndarray) and pixels[0].dtype == np.uint8 and pixels[0].ndim == 3):
        return None
    return np.stack([np.asarray(p[-3:]).transpose(1, 2, 0) for p in pixels])


def evaluate_success(model: Any, env: Any, episodes: int) -> EvaluationResult:
    """Run ``episodes`` deterministic episodes of ``model`` in a gymnasium ``env``."""
    if episodes < 1:
        raise ValueError(f"the number of evaluation episodes must be >= 1, got {episodes}")
    outcomes = [record_rollout(model, env) for _ in range(episodes)]
    successes, returns = tuple(o[2] for o in outcomes), tuple(o[1] for o in outcomes)
    known = [s for s in successes if s is not None]
    rate = float(np.mean([bool(s) for s in successes])) if known else None  # an unreported end counts as failed
    return EvaluationResult(rate, float(np.mean(returns)), successes, returns)


def record_evaluation(model: Any, make_env: Callable[[], Any], episodes: int, step: int, csv_path: Path,
                      on_result: Any = None) -> EvaluationResult:
    """Evaluate in a fresh env from ``make_env`` (so every evaluation sees the same starts); append to the CSV.

    A model that deploys BC proposals is evaluated again, its actor alone, in another fresh env (the same starts);
    otherwise the actor is what is deployed and its columns repeat the deployed result.
    """
    result = _evaluate_in(model, make_env, episodes)
    actor = _evaluate_in(ActorAlone(model), make_env, episodes) if deploys_proposals(model) else result
    new_file = not csv_path.exists()
    header = list(EVALUATIONS_HEADER) if new_file else next(csv.reader(csv_path.open()))
    values = {"step": step, "success_rate": "" if result.success_rate is None else result.success_rate,
              "mean_return": result.mean_return, "episodes": episodes,
              "actor_success_rate": "" if actor.success_rate is None else actor.success_rate,
              "actor_mean_return": actor.mean_return}
    with open(csv_path, "a", newline="") as file:
        writer = csv.writer(file)
        if new_file:
            writer.writerow(header)
        writer.writerow([values[column] for column in header])  # a file from before the actor columns keeps its own
    if hasattr(model, "_logger"):
        if result.success_rate is not None:
            model.logger.record("eval/success_rate", result.success_rate)
        if actor.success_rate is not None:
            model.logger.record("eval/actor_success_rate", actor.success_rate)
        model.logger.record("eval/mean_return", result.mean_return)
    if on_result is not None:
        on_result(step, result)
    return result


def _evaluate_in(model: Any, make_env: Callable[[], Any], episodes: int) -> EvaluationResult:
    env = make_env()
    try:
        return evaluate_success(model, env, episodes)
    finally:
        env.close()


def drop_evaluations_after(path: Path, step: int) -> None:
    """Forget evaluations made after the checkpoint a resumed run continues from."""
    if not path.exists():
        return
    rows = list(csv.reader(path.open()))
    kept = [rows[0]] + [row for row in rows[1:] if int(row[0]) <= step]
    with atomic_path(path) as temporary, open(temporary, "w", newline="") as file:
        csv.writer(file).writerows(kept)


def last_evaluation(path: Path) -> EvaluationResult | None:
    """The last row of an evaluations.csv (success rate, None where unknown, and mean return only)."""
    rows = list(csv.DictReader(path.open()))
    if not rows:
        return None
    last = rows[-1]
    rate = last["success_rate"]
    return EvaluationResult(float(rate) if rate else None, float(last["mean_return"]), (), ())
