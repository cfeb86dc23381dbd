"""Episodes over worker processes, with one environment per terrain per worker.

Each worker runs single-threaded physics; with two cores, two workers is the measured
optimum (more only oversubscribes). Results do not depend on the worker count: every
episode is fully determined by its (terrain, policy, seed).
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable, Iterable
from contextlib import contextmanager

from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

_ENVS: dict = {}


def default_workers() -> int:
    return max(1, os.cpu_count() or 1)


def progress_bar() -> Progress:
    return Progress("[progress.description]{task.description}", BarColumn(),
                    MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn())


def env_for(terrain: str, bed_split: str = "training"):
    """A cached environment of this process for `terrain` on the beds of `bed_split`."""
    import gymnasium as gym

    import excavrl  # noqa: F401  (registers the env)

    if (terrain, bed_split) not in _ENVS:
        _ENVS[terrain, bed_split] = gym.make("excavrl/Penetration-v0", terrain=terrain, bed_split=bed_split)
    return _ENVS[terrain, bed_split]


def run_tasks(fn: Callable, tasks: Iterable, workers: int, description: str,
              on_result: Callable | None = None, start_method: str = "fork", unordered: bool = False) -> list:
    """Map `fn` over tasks (in a pool when workers > 1), showing a progress bar.

    `start_method="forkserver"` once this process has run torch: its OpenMP thread pool
    does not survive a fork (the child can hang); forkserver children start clean.

    `on_result` sees each result as it arrives (in task order), e.g. to log it;
    `unordered=True` hands results over as they finish (a log then loses only what is in
    flight, not the finished tasks queued behind a slow one) and returns them in that order.
    """
    tasks = list(tasks)
    results = []
    with progress_bar() as progress:
        bar = progress.add_task(description, total=len(tasks))
        if workers <= 1 or len(tasks) <= 1:
            for t in tasks:
                results.append(fn(t))
                if on_result is not None:
                    on_result(results[-1])
                progress.advance(bar)
        else:
            with mp.get_context(start_method).Pool(workers) as pool:
                for r in (pool.imap_unordered if unordered else pool.imap)(fn, tasks):
                    results.append(r)
                    if on_result is not None:
                        on_result(r)
                    progress.advance(bar)
    return results


@contextmanager
def torch_threads(n: int):
    """Run the block with `n` torch threads, then restore the count (parallel jobs share cores)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
