"""Evaluation protocol: fixed trial seeds shared by every method, per-trial metrics, cell statistics.

Trial i of a terrain always uses seed EVAL_SEED_BASE + i (the same bed and first
contact point for every method): comparisons between methods are paired. Trials run on
the evaluation beds only (`bed_split="evaluation"`): no bed that produced demonstrations
or fine-tuning episodes is ever evaluated on. What a trial runs is a policy spec
(`pipeline.policies`). A trial can also record the simulation states of the frames a
filmstrip shows (`policies.render`), so the report's pictures are of that trial and
cost no second simulation.
"""

from __future__ import annotations

import json
from pathlib import Path

from ..envs.beds import prepare_beds
from ..policies.rollout import run_episode
from ..runtime.episode_log import run_resumable
from ..runtime.files import short_hash, write_atomic
from ..runtime.parallel import env_for, run_tasks
from ..runtime.seeds import EVAL_SEED_BASE
from .policies import build_policy


def eval_seeds(trials: int, offset: int = 0) -> list[int]:
    """The env seeds of trials offset .. offset + trials - 1 (the same for every method; `runtime.seeds`)."""
    return [EVAL_SEED_BASE + offset + i for i in range(trials)]


def trial_metrics(result, agent_dt_s: float) -> dict:
    """What a table cell needs from one trial (SI units)."""
    return {"seed": result.seed, "train_seed": None, "return": result.episode_return, "success": result.success,
            "jammed": result.jammed, "steps": result.steps, "duration_s": result.steps * agent_dt_s,
            "mean_contact_force_N": result.mean_contact_force_N,
            "max_contact_force_N": result.max_contact_force_N, "unstable": result.unstable, "bed": result.bed}


def _trial(task: tuple) -> dict:
    """One trial: (terrain, policy spec, seed[, path]); with a path, the trial's filmstrip
    states are written there (`record_states`)."""
    terrain, spec, seed = task[:3]
    import torch

    torch.set_num_threads(1)  # one worker per core: torch must not oversubscribe
    env = env_for(terrain, bed_split="evaluation")
    if len(task) > 3:
        from ..policies.render import StateRecorder

        states: list = []
        r = run_episode(StateRecorder(env), build_policy(spec), seed, frames=states)
        record_states(task[3], trial_key(task), states)
    else:
        r = run_episode(env, build_policy(spec), seed)
    return {"terrain": terrain, **trial_metrics(r, 1.0 / env.unwrapped.config.agent_rate_hz)}


def states_file(folder: str | Path, terrain: str, name: str, task: tuple) -> Path:
    """Where a trial's filmstrip states go: named by its cell and trial key, so a file
    never stands for another policy's trial."""
    return Path(folder) / f"{terrain}_{name}_{short_hash(trial_key(task))}.npz"


def record_states(path: str | Path, key: str, states: list) -> Path:
    """Keep the states a filmstrip of this episode shows (`render.strip_indices`), with the trial's key."""
    import io

    import numpy as np

    from ..policies.render import strip_indices

    picked = np.stack([states[i] for i in strip_indices(len(states))])
    buf = io.BytesIO()
    np.savez(buf, states=picked, trial_key=np.array(key))
    return write_atomic(path, buf.getvalue())


def load_states(path: str | Path, task: tuple):
    """The recorded filmstrip states of this trial, or None (no file, another trial's, or unreadable)."""
    import zipfile

    import numpy as np

    try:
        with np.load(path) as z:
            if str(z["trial_key"]) != trial_key(task):
                return None
            return z["states"]
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
        return None


def evaluate(terrain: str, spec: dict, seeds: list[int], workers: int, description: str = "evaluate",
             train_seed: int | None = None) -> list[dict]:
    """Run one trial per seed; returns the per-trial metrics in seed order (cell statistics: stats.py)."""
    return evaluate_cells({"cell": (terrain, spec, train_seed)}, seeds, workers, description)["cell"]


def evaluate_cells(cells: dict, seeds: list[int], workers: int, description: str = "evaluate",
                   log: str | Path | None = None, first: int = 0, states: dict | None = None) -> dict:
    """Every trial of many cells in one worker pool: {name: (terrain, spec, train_seed)} -> {name: trials}.

    One pool for all: workers stay busy across cells (a pool per cell of 3 trials on 2
    workers leaves one idle for a third of the time) and start, import and build their
    environments once. With `log` (a JSON-lines file), each finished trial is appended
    there and a rerun runs only the trials it lacks: an evaluation of an hour or more
    survives a kill. A trial is keyed by its terrain, policy spec (checkpoint path, weights
    hash and z_demo included) and seed, so a trial of another policy is never taken for this one.

    `first` > 0 starts the first `first` seeds of every cell before the others: an
    evaluation cut short (or summarized while it runs: `reproduce --summarize`) then has
    every cell with some trials, not some cells complete and others empty. The trials
    and the result do not depend on it.

    `states` ({name: path}): the first seed's trial of each named cell records its
    filmstrip states at that path (`record_states`). The strips of evaluation beds the
    trials need are settled first, one per worker (`envs.beds.prepare_beds`).
    """
    states = states or {}
    tasks = [(terrain, spec, s, *((str(states[name]),) if name in states and s == seeds[0] else ()))
             for name, (terrain, spec, _) in cells.items() for s in seeds]
    if first > 0:  # a stable sort: cell order kept within each pass
        rank = {s: int(i >= first) for i, s in enumerate(seeds)}
        order = sorted(range(len(tasks)), key=lambda i: rank[tasks[i][2]])
    else:
        order = list(range(len(tasks)))
    ordered = [tasks[i] for i in order]

    def settle(todo: list) -> None:
        prepare_beds({(t[0], t[2]) for t in todo}, workers, "evaluation", start_method="forkserver")

    if log is None:
        settle(ordered)
        done = run_tasks(_trial, ordered, workers, description, start_method="forkserver")
    else:
        rows = run_resumable(_logged_trial, ordered, trial_key, Path(log), lambda row: True, workers, description,
                             before=settle, start_method="forkserver")
        done = [{k: v for k, v in row.items() if k != "task_key"} for row in rows]
    trials = [None] * len(tasks)
    for i, trial in zip(order, done, strict=True):
        trials[i] = trial
    out, i = {}, 0
    for name, (_, _, train_seed) in cells.items():
        out[name] = [{**t, "train_seed": train_seed} for t in trials[i:i + len(seeds)]]
        i += len(seeds)
    return out


def trial_key(task: tuple) -> str:
    """The key of a logged trial (terrain, policy spec, seed) in an evaluation log (where its
    filmstrip states go is not part of it)."""
    return json.dumps(list(task[:3]), sort_keys=True)


def _logged_trial(task: tuple) -> dict:
    return {"task_key": trial_key(task), **_trial(task)}
