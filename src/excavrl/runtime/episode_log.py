"""An append-only JSON-lines log of finished episodes, so hour-long measurements resume.

check-sim and compare-sources run hundreds of episodes at 0.1-1x real time. Each result
is appended as one line the moment it arrives; a killed run loses only the episodes in
flight, and running the same command again runs only what the log lacks. A torn last
line (a kill mid-write) is skipped, so is a damaged one (not UTF-8, not a row; with a
DamagedFileWarning): their tasks run again. A row recorded under other physics (its
`sim_key` is not today's for its terrain) counts as missing, so results of different
physics are never mixed.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable
from pathlib import Path

from .files import DamagedFileWarning
from .parallel import run_tasks


def read_log(path: Path, is_current: Callable[[dict], bool] = lambda row: True) -> dict[str, dict]:
    """The log's rows by `task_key`, keeping those `is_current` accepts (later lines win)."""
    done: dict[str, dict] = {}
    if not path.exists():
        return done
    damaged = 0
    for line in path.read_bytes().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue  # a torn line left by a killed writer
        except ValueError:  # not UTF-8: overwritten bytes
            damaged += 1
            continue
        if not isinstance(row, dict) or not isinstance(row.get("task_key"), str):
            damaged += 1
            continue
        if is_current(row):
            done[row["task_key"]] = row
    if damaged:
        warnings.warn(f"{path}: skipped {damaged} damaged line(s); their tasks run again.", DamagedFileWarning,
                      stacklevel=2)
    return done


def _run_appending(fn: Callable[[tuple], dict], tasks: list, path: Path, workers: int,
                   description: str, start_method: str) -> list[dict]:
    """Run `tasks` (in parallel when workers > 1), appending each result to `path` as it arrives."""
    path.parent.mkdir(parents=True, exist_ok=True)
    torn = path.exists() and path.stat().st_size > 0 and not path.read_bytes().endswith(b"\n")
    with path.open("a") as f:
        if torn:
            f.write("\n")  # a killed writer's half line stays on a line of its own

        def record(row: dict) -> None:
            f.write(json.dumps(row) + "\n")
            f.flush()
        return run_tasks(fn, tasks, workers, description, on_result=record, start_method=start_method,
                         unordered=True)


def run_resumable(fn: Callable[[tuple], dict], tasks: list, task_key: Callable[[tuple], str], path: Path,
                  is_current: Callable[[dict], bool], workers: int, description: str,
                  before: Callable[[list], None] | None = None, start_method: str = "fork") -> list[dict]:
    """Every task's row in task order, running only those the log at `path` lacks.

    `fn(task)` returns a row carrying `task_key(task)` as "task_key"; `before(todo)` runs
    first with the tasks left to run (e.g. to settle their beds). `start_method` as in
    `run_tasks` ("forkserver" once this process has run torch).
    """
    done = read_log(path, is_current)
    todo = [t for t in tasks if task_key(t) not in done]
    if before is not None:
        before(todo)
    for row in _run_appending(fn, todo, path, workers, description, start_method):
        done[row["task_key"]] = row
    return [done[task_key(t)] for t in tasks]
