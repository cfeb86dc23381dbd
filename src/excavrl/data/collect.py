"""`excavrl collect`: demonstrations over worker processes, committed as they finish.

Every episode is determined by its (terrain, source, seed): seeds are `base_seed + i`
for scripted demonstrations and `base_seed + TELEOP_SEED_BASE + i` for simulated
teleoperation (`runtime.seeds`), so the data do not depend on the worker count. A worker commits each
finished episode to staging itself (atomic rename); a kill (even SIGKILL) loses only the
episodes in flight, and the same command run again collects only the missing seeds.
The Minari datasets are brought up to date from staging at the end (and by any later
run): they never hold half an episode.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..envs.beds import prepare_beds
from ..envs.config import physics_key
from ..runtime.parallel import default_workers, env_for, run_tasks
from ..runtime.seeds import SCRIPTED_SEED_BASE, SEED_RANGE_WIDTH, TELEOP_SEED_BASE
from ..terrains import TRAINING_TERRAINS, get_terrain
from .episodes import DEMO_SOURCES
from .recording import record_episode
from .store import (
    affected_dataset_ids,
    as_data_dir,
    commit_episode,
    dataset_id,
    load_episodes,
    read_metadata,
    staged_episodes,
    sync_dataset,
)
from .summary import episode_stats

PAPER_PRESET = {"scripted": 100, "teleop": 20}  # per training terrain (the paper's datasets)


@dataclass(frozen=True)
class CollectionRequest:
    """One (terrain, source) dataset to bring to `episodes` episodes."""

    terrain: str
    source: str
    episodes: int
    base_seed: int = 0

    def __post_init__(self) -> None:
        get_terrain(self.terrain)
        if self.source not in DEMO_SOURCES:
            raise ValueError(f"Unknown source {self.source!r}. Valid: {', '.join(DEMO_SOURCES)}.")
        if self.episodes < 0:
            raise ValueError(f"episodes={self.episodes} must be >= 0.")
        if self.base_seed < 0:
            raise ValueError(f"seed={self.base_seed} must be >= 0.")
        if self.base_seed + self.episodes > SEED_RANGE_WIDTH:  # also what keeps seeds() a sane size
            raise ValueError(f"seed={self.base_seed}, episodes={self.episodes}: a dataset's seeds run from seed to "
                             f"seed + episodes - 1 inside a range of {SEED_RANGE_WIDTH:,} (beyond it they are "
                             f"another source's beds); give seed + episodes <= {SEED_RANGE_WIDTH:,}.")

    def seeds(self) -> list[int]:
        offset = self.base_seed + (TELEOP_SEED_BASE if self.source == "teleop" else SCRIPTED_SEED_BASE)
        return [offset + i for i in range(self.episodes)]


def make_source_policy(source: str):
    from ..policies.baselines import make_policy
    from ..policies.operator import SimulatedOperator

    return SimulatedOperator() if source == "teleop" else make_policy("scripted")


def _collect_one(task: tuple) -> dict:
    terrain, source, seed, root = task
    env = env_for(terrain)
    ep = record_episode(env, make_source_policy(source), seed=seed, source=source)
    commit_episode(ep, root)
    return {"terrain": terrain, "source": source, "seed": seed, "steps": ep.length,
            "return": ep.episode_return, "success": ep.success, "jammed": ep.jammed}


def paper_requests(base_seed: int = 0) -> list[CollectionRequest]:
    return [CollectionRequest(t, s, n, base_seed) for t in TRAINING_TERRAINS for s, n in PAPER_PRESET.items()]


def recorded_with(ep) -> dict:
    """What recorded an episode: its physics key and demonstrator version (1: before versions were kept)."""
    return {"physics_key": str(ep.meta.get("physics_key")),
            "demonstrator_version": ep.meta.get("demonstrator_version", 1)}


def records_with(req: CollectionRequest) -> dict:
    """What this excavrl records the request's episodes with (`recorded_with`'s fields)."""
    return {"physics_key": physics_key(req.terrain), "demonstrator_version": make_source_policy(req.source).version}


def _check_demonstrator_version(staged: list, req: CollectionRequest, dd) -> None:
    """Refuse to add episodes of this demonstrator to episodes another version recorded."""
    want = records_with(req)["demonstrator_version"]
    other = sorted({recorded_with(ep)["demonstrator_version"] for ep in staged} - {want})
    if other:
        raise ValueError(
            f"{dd.root}: the staged {req.terrain}/{req.source} episodes were recorded by demonstrator "
            f"version {', '.join(map(str, other))}; this excavrl's {req.source} demonstrator is version "
            f"{want}. Collect into another --data-dir, or remove {dd.root}/staging/{req.terrain}/{req.source} "
            "to re-collect them.")


def _check_physics(staged: list, req: CollectionRequest, dd) -> None:
    """Refuse to add episodes to ones recorded with other physics (another halt threshold,
    terrain spec or reward): one dataset, one simulator."""
    want = records_with(req)["physics_key"]
    other = sorted({recorded_with(ep)["physics_key"] for ep in staged} - {want})
    if other:
        raise ValueError(
            f"{dd.root}: the staged {req.terrain}/{req.source} episodes were recorded with other physics "
            f"(physics key {', '.join(other)}; 'None' = recorded before excavrl stored it), this excavrl "
            f"simulates {want} (`excavrl.envs.config.physics_payload`). Collect into another --data-dir, "
            f"or remove {dd.root}/staging/{req.terrain}/{req.source} to re-collect them.")


def remove_stale(requests: list[CollectionRequest], data_dir=None) -> list[str]:
    """Remove the staged episodes of each request's (terrain, source) that another
    demonstrator version or other physics recorded, with the datasets built from them.

    For a pipeline that re-collects what changed: a new simulated operator leaves the
    scripted demonstrations (hours of simulation at the paper's scale) in place.
    Returns the 'terrain/source' pairs removed.
    """
    dd = as_data_dir(data_dir)
    removed = []
    for req in requests:
        staged = staged_episodes(dd, req.terrain, req.source)
        try:
            _check_demonstrator_version(staged, req, dd)
            _check_physics(staged, req, dd)
        except ValueError:
            for ds in affected_dataset_ids(req.terrain, req.source):
                shutil.rmtree(dd.dataset_path(ds), ignore_errors=True)
            shutil.rmtree(dd.staging_dir(req.terrain, req.source))
            removed.append(f"{req.terrain}/{req.source}")
    return removed


def copy_recorded(requests: list[CollectionRequest], source_dir, data_dir=None) -> dict:
    """Copy from the data folder `source_dir` the staged episodes of the requests' seeds that
    `data_dir` lacks and that this excavrl would record itself: the same terrain, source and
    seed, the current physics and demonstrator version. Episodes are determined by those, so
    a copy is the episode a collect would simulate (the shipped datasets save hours).

    `source_dir` is only read. A missing folder copies nothing. Returns {"copied": n,
    "not_copied": n, "why": the first reason an episode there was not usable, or None}.
    """
    from .episodes import EpisodeError, load_npz

    src, dd = as_data_dir(source_dir), as_data_dir(data_dir)
    copied, refused, why = 0, 0, None
    for req in requests:
        want = records_with(req)
        for seed in req.seeds():
            path, dest = src.episode_path(req.terrain, req.source, seed), dd.episode_path(req.terrain, req.source, seed)
            if dest.exists() or not path.is_file():
                continue
            try:
                ep = load_npz(path)
                if (ep.terrain, ep.source, ep.seed) != (req.terrain, req.source, seed):
                    raise EpisodeError(f"it holds {ep.terrain}/{ep.source} seed {ep.seed}")
                if (got := recorded_with(ep)) != want:
                    raise EpisodeError(f"recorded with {got}, this excavrl records {want}")
            except EpisodeError as exc:
                refused += 1
                why = why or f"{path}: {exc}"
                continue
            dest.parent.mkdir(parents=True, exist_ok=True)
            tmp = dest.with_name(dest.name + ".copy.tmp")
            shutil.copyfile(path, tmp)
            os.replace(tmp, dest)  # atomic: a kill leaves the episode or nothing
            copied += 1
    return {"copied": copied, "not_copied": refused, "why": why}


def collect(requests: list[CollectionRequest], data_dir=None, workers: int | None = None) -> dict:
    """Collect what is missing for every request, then sync the Minari datasets.

    The report says what is on disk afterwards, not what was asked for::

        {"collected": new episodes, "collected_transitions": their steps,
         "datasets": [the ids synced], "dataset_episodes": {id: episodes it holds},
         "stats": {"<terrain>/<source>": {"episodes": in its dataset, "transitions": in its dataset,
                   success_rate, ... (`episode_stats` of the whole dataset), "dataset_id": id,
                   "requested": the request's episodes, "new_episodes": collected now, "new_transitions": theirs}}}

    (`--seed 5 --episodes 12` over seeds 0-11 collects seeds 12-16: 5 new, 17 in the dataset.)
    """
    dd = as_data_dir(data_dir)
    dd.check_writable()  # before any work: a read-only folder fails now, not after an hour
    workers = default_workers() if workers is None else workers
    if workers < 1:
        raise ValueError(f"workers={workers} must be >= 1.")
    tasks = []
    for req in requests:
        staged = staged_episodes(dd, req.terrain, req.source)
        _check_demonstrator_version(staged, req, dd)
        _check_physics(staged, req, dd)
        have = {ep.seed for ep in staged}
        # The folder by absolute path: a Ray worker's working directory is not this process's.
        tasks += [(req.terrain, req.source, s, str(Path(dd.root).resolve())) for s in req.seeds() if s not in have]
    # Longest terrains first keeps both workers busy to the end.
    tasks.sort(key=lambda t: get_terrain(t[0]).model == "rft")
    # The strips first, one per worker: workers never wait on each other's settling.
    prepare_beds({(t[0], t[2]) for t in tasks}, workers)
    results = run_tasks(_collect_one, tasks, workers, "collect") if tasks else []
    ids: list[str] = []  # each affected dataset once: narrowest first, the training set last
    for req in requests:
        ids += [ds for ds in affected_dataset_ids(req.terrain, req.source) if ds not in ids]
    ids.sort(key=lambda ds: ds.count("training"))
    ids = [ds for ds in ids if sync_dataset(dd, ds) is not None]
    stats = {}
    for req in requests:
        ds = dataset_id(req.terrain, req.source)
        eps = load_episodes(ds, dd) if ds in ids else []  # what the dataset holds now, read back
        new = [r for r in results if (r["terrain"], r["source"]) == (req.terrain, req.source)]
        stats[f"{req.terrain}/{req.source}"] = {
            **(episode_stats(eps) if eps else {"episodes": 0, "transitions": 0}),
            "dataset_id": ds, "requested": req.episodes,
            "new_episodes": len(new), "new_transitions": int(sum(r["steps"] for r in new))}
    return {"collected": len(results), "collected_transitions": int(sum(r["steps"] for r in results)),
            "datasets": ids, "dataset_episodes": {ds: int(read_metadata(ds, dd)["total_episodes"]) for ds in ids},
            "stats": stats}


def _extraction_one(task: tuple) -> dict:
    from .recording import replay_error

    terrain, seed = task
    env = env_for(terrain)
    ep = record_episode(env, make_source_policy("teleop"), seed=seed, source="teleop")
    err = replay_error(env, ep)
    err.update(success=ep.success, jammed=ep.jammed)
    return err


def check_extraction(terrains: list[str], episodes: int, workers: int, base_seed: int = 0) -> dict:
    """Record simulated-operator episodes, replay their extracted actions, measure the path error.

    The error of an episode is the per-step x-z distance between the recorded and the
    replayed wrist path (m), over their common length; pitch separately (rad).
    """
    seeds = [base_seed + TELEOP_SEED_BASE + i for i in range(episodes)]
    tasks = [(t, s) for t in terrains for s in seeds]
    rows = run_tasks(_extraction_one, tasks, workers, "extraction replay")
    out = {"episodes": len(rows), "per_terrain": {}, "definition": check_extraction.__doc__.split("\n\n")[1]}

    def stats(rs):
        steps = np.concatenate([r["position_m"] for r in rs])
        ep_max = np.array([r["max_position_m"] for r in rs])
        return {"episodes": len(rs), "steps": int(len(steps)),
                "step_position_error_median_m": float(np.median(steps)),
                "step_position_error_p95_m": float(np.percentile(steps, 95)),
                "episode_max_position_error_median_m": float(np.median(ep_max)),
                "episode_max_position_error_p95_m": float(np.percentile(ep_max, 95)),
                "pitch_error_p95_rad": float(np.percentile([r["max_pitch_rad"] for r in rs], 95)),
                "replay_shorter_than_recording": int(sum(r["common_steps"] < r["recorded_steps"] + 1
                                                         for r in rs))}

    for t in terrains:
        out["per_terrain"][t] = stats([r for r in rows if r["terrain"] == t])
    out["all"] = stats(rows)
    return out
