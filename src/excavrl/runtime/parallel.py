"""Tasks over the current executor with a progress bar, and one environment per terrain per worker.

Each worker runs single-threaded physics, so the default is one worker per CPU this
process may use (more only oversubscribes). Results do not depend on the worker count or the
executor (`runtime.executor`): every episode is fully determined by its (terrain,
policy, seed).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from contextlib import contextmanager

from .executor import current_executor
from .progress import progress_bar

_ENVS: dict = {}


def default_workers() -> int:
    """How many one-CPU tasks the current executor runs at once (local: the CPUs this process may use)."""
    return current_executor().workers


def env_for(terrain: str, bed_split: str = "training"):
    """A cached environment of this process for `terrain` on the beds of `bed_split`."""
    import gymnasium as gym

    import excavrl  # noqa: F401  (registers the env)

    if (terrain, bed_split) not in _ENVS:
        _ENVS[terrain, bed_split] = gym.make("excavrl/Penetration-v0", terrain=terrain, bed_split=bed_split)
    return _ENVS[terrain, bed_split]


def run_tasks(fn: Callable, tasks: Iterable, workers: int, description: str,
              on_result: Callable | None = None, start_method: str = "fork", unordered: bool = False,
              cpus: float = 1, fresh_process: bool = False) -> list:
    """Map `fn` over tasks on the current executor (at most `workers` at once), showing a progress bar.

    `start_method="forkserver"` once this process has run torch: its OpenMP thread pool
    does not survive a fork (the child can hang); forkserver children start clean.
    `cpus`: the CPUs one task uses (a training's torch threads), which a Ray cluster
    reserves for it; `fresh_process`: each task in a process of its own (a benchmark).

    `on_result` sees each result as it arrives (in task order), e.g. to log it;
    `unordered=True` hands results over as they finish (a log then loses only what is in
    flight, not the finished tasks queued behind a slow one) and returns them in that order.
    """
    tasks = list(tasks)
    if not tasks:  # nothing to do: no executor, no worker processes, no progress bar
        return []
    by_index: dict[int, object] = {}
    arrival: list = []
    next_up = [0]  # the next index to hand over in task order

    with progress_bar() as progress:
        bar = progress.add_task(description, total=len(tasks))

        def done(i: int, value) -> None:
            progress.advance(bar)
            if unordered:
                arrival.append(value)
                if on_result is not None:
                    on_result(value)
                return
            by_index[i] = value
            while next_up[0] in by_index:
                if on_result is not None:
                    on_result(by_index[next_up[0]])
                next_up[0] += 1

        current_executor().map(fn, tasks, done, workers=workers, cpus=cpus, start_method=start_method,
                               fresh_process=fresh_process, description=description)
    return arrival if unordered else [by_index[i] for i in range(len(tasks))]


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
