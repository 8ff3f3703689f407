"""Progress off a terminal: a line every tenth of a long loop, where a rich bar would print nothing.

Example:
    >>> report = progress_lines(20, "BC pretraining", terminal=False)
    >>> for step in range(1, 21):
    ...     report(step, 0.5)  # doctest: +ELLIPSIS
    BC pretraining: 2/20 steps, loss 0.5, 0 s
    ...
    BC pretraining: 20/20 steps, loss 0.5, 0 s
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

__all__ = ["progress_lines"]


def progress_lines(total: int, what: str, terminal: bool | None = None) -> Callable[[int, float], None] | None:
    """Off a terminal, ``report(step, loss)`` that prints a line at every tenth of ``total`` steps; None on one
    (a rich progress bar is drawn there instead). ``terminal``: whether stdout is one (asked of rich when None)."""
    if terminal is None:
        from rich.console import Console

        terminal = Console().is_terminal
    if terminal:
        return None
    start, every = time.monotonic(), max(total // 10, 1)

    def report(step: int, loss: float) -> None:
        if step % every == 0 or step == total:
            print(f"{what}: {step}/{total} steps, loss {loss:.4g}, {time.monotonic() - start:.0f} s", flush=True,
                  file=sys.stdout)
    return report
