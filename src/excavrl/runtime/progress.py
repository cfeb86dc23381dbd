"""The progress bar every long step shows: description, bar, done/total, elapsed, remaining."""

from __future__ import annotations

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn, TimeRemainingColumn


def progress_bar() -> Progress:
    """A rich progress bar (use as a context manager, or `start()`/`stop()` it)."""
    return Progress("[progress.description]{task.description}", BarColumn(),
                    MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn())
