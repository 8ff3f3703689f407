"""A rich progress display for `koi-sb3 train`: steps, latest success rate, ETA."""

from __future__ import annotations

from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn


class TrainingProgress:
    """Implements the ``progress`` protocol of :func:`koi_sb3.runs.pipeline.train`."""

    def __init__(self, console: Console) -> None:
        self.console = console
        self.progress = Progress(
            TextColumn("[bold]fine-tuning"), BarColumn(), MofNCompleteColumn(), TextColumn("steps"),
            TextColumn("{task.fields[latest]}"), TimeElapsedColumn(), TextColumn("ETA"),
            TimeRemainingColumn(), console=console,
        )
        self.task_id: Any = None
        self.latest = "-"

    def start(self, total: int, done: int) -> None:
        self.progress.start()
        self.task_id = self.progress.add_task("train", total=total, completed=done, latest=self.latest)

    def advance(self, step: int) -> None:
        self.progress.update(self.task_id, completed=step)

    def evaluated(self, step: int, result: Any) -> None:
        self.latest = (f"return {result.mean_return:.1f}" if result.success_rate is None
                       else f"success {result.success_rate:.0%}")
        if self.task_id is not None:
            self.progress.update(self.task_id, latest=self.latest)
        self.console.log(f"step {step}: {result.headline()}")

    def note(self, text: str) -> None:
        self.console.print(text, markup=False, highlight=False)

    def stop(self) -> None:
        if self.task_id is not None:
            self.progress.stop()
