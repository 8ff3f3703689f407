"""SB3 callbacks of a `koi-sb3 train` run: periodic evaluation, checkpoints and progress.

All fire at multiples of a step count, also in a resumed run (SB3's ``EveryNTimesteps``
counts from 0 at construction, so it would fire at once on resume).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from koi_sb3.runs.evaluation import record_evaluation
from koi_sb3.runs.run_dir import save_checkpoint

__all__ = ["AtMultiplesOf", "Checkpointer", "PeriodicEvaluation", "ProgressCallback"]


class AtMultiplesOf(BaseCallback):
    """Calls ``fire()`` at every multiple of ``every`` env steps."""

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


class PeriodicEvaluation(AtMultiplesOf):
    """Evaluates every ``every`` env steps in a fresh env from ``make_env``; appends to evaluations.csv."""

    def __init__(self, make_env: Callable[[], Any], every: int, episodes: int, csv_path: Path,
                 on_result: Any = None) -> None:
        super().__init__(every)
        self.make_env, self.episodes, self.csv_path, self.on_result = make_env, episodes, csv_path, on_result

    def fire(self) -> None:
        record_evaluation(self.model, self.make_env, self.episodes, self.num_timesteps, self.csv_path,
                          self.on_result)


class Checkpointer(AtMultiplesOf):
    """Saves model, replay buffer and reward scale every ``every`` steps (atomically); with ``keep``, each
    model also stays as checkpoints/step_N.zip."""

    def __init__(self, run_dir: Path, every: int, keep: bool = False) -> None:
        super().__init__(every)
        self.run_dir, self.keep = run_dir, keep

    def fire(self) -> None:
        save_checkpoint(self.model, self.run_dir, keep=self.keep)


class ProgressCallback(BaseCallback):
    """Tells a progress display (``advance(step)``) where the run is."""

    def __init__(self, progress: Any) -> None:
        super().__init__()
        self.progress = progress

    def _on_step(self) -> bool:
        self.progress.advance(self.num_timesteps)
        return True
