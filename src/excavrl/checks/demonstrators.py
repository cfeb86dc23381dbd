"""`excavrl data compare-sources`: the two demonstrators on the same beds, paired.

The datasets' scripted and teleoperated episodes start from different seeds (so from
different beds and first contact points), and on a particle terrain the start decides a
lot: on wood blocks the scripted demonstrator's mean return over 12 seeds moved from
-51 (its dataset's seeds) to -82 (the teleop dataset's seeds). Comparing the two
datasets' means therefore mostly compares their seeds. Here both demonstrators run on
the same seeds (those of the teleop dataset: `base_seed + TELEOP_SEED_BASE + i`, so the
teleop side is exactly that dataset's episodes) and the verdict rests on the per-seed
return difference, teleop minus scripted, with a 95% percentile bootstrap interval.
With a log path every finished episode is appended to it, so a killed comparison
(hours on the particle terrains) resumes where it stopped.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..data.collect import make_source_policy
from ..data.episodes import DEMO_SOURCES
from ..envs.config import physics_key
from ..pipeline.evaluate import trial_metrics
from ..policies.rollout import run_episode
from ..report.stats import bootstrap_ci, cell_stats
from ..runtime.episode_log import run_resumable
from ..runtime.parallel import env_for, run_tasks
from ..runtime.seeds import TELEOP_SEED_BASE


def _task_key(task: tuple) -> str:
    terrain, source, seed = task
    return f"{terrain}/{source}/{seed}"


def _sim_key(terrain: str, source: str) -> str:
    """The physics and the demonstrator's version: a new operator model re-runs its episodes."""
    return f"{physics_key(terrain)}/v{make_source_policy(source).version}"


def _episode(task: tuple) -> dict:
    terrain, source, seed = task
    env = env_for(terrain)
    r = run_episode(env, make_source_policy(source), seed)
    return {"terrain": terrain, "source": source, **trial_metrics(r, 1.0 / env.unwrapped.config.agent_rate_hz),
            "task_key": _task_key(task), "sim_key": _sim_key(terrain, source)}


def _run(tasks: list, workers: int, log_path: str | None) -> list[dict]:
    if log_path is None:
        return run_tasks(_episode, tasks, workers, "demonstrators on shared seeds")
    return run_resumable(_episode, tasks, _task_key, Path(log_path),
                         lambda row: row.get("sim_key") == _sim_key(row["terrain"], row["source"]), workers,
                         "demonstrators on shared seeds")


def _source_stats(trials: list[dict]) -> dict:
    """The evaluation's cell statistics (report.stats.cell_stats) a demonstrator comparison reads."""
    cell = cell_stats(trials)
    return {"return_mean": cell["return_mean"], "return_std": cell["return_std"],
            "success_rate": cell["success_rate"], "jam_rate": cell["jam_rate"],
            "mean_steps": float(np.mean([t["steps"] for t in trials])),
            "mean_contact_force_N": cell["contact_force_mean_N"]}


def paired_verdict(diff_low: float, diff_high: float) -> str:
    """'teleop better' / 'scripted better' when the interval of the difference excludes 0, else 'no difference'."""
    if diff_low > 0:
        return "teleop better"
    if diff_high < 0:
        return "scripted better"
    return "no difference"


def compare_sources(terrains: list[str], episodes: int, workers: int, base_seed: int = 0,
                    log_path: str | None = None) -> dict:
    """Run both demonstrators on `episodes` shared seeds per terrain; per-terrain paired statistics.

    `log_path`: the episode log to resume from and append to (None: run everything).
    """
    if episodes < 2:
        raise ValueError(f"episodes={episodes}: a paired interval needs at least 2 seeds per terrain.")
    seeds = [base_seed + TELEOP_SEED_BASE + i for i in range(episodes)]
    tasks = [(t, s, seed) for t in terrains for seed in seeds for s in DEMO_SOURCES]
    rows = _run(tasks, workers, log_path)
    report: dict = {"seeds": seeds, "terrains": {}, "definition": __doc__.split("\n\n")[1]}
    for t in terrains:
        by = {s: {r["seed"]: r for r in rows if r["terrain"] == t and r["source"] == s} for s in DEMO_SOURCES}
        diff = np.array([by["teleop"][seed]["return"] - by["scripted"][seed]["return"] for seed in seeds])
        low, high, _ = bootstrap_ci(diff)
        report["terrains"][t] = {
            **{s: _source_stats(list(by[s].values())) for s in DEMO_SOURCES},
            "return_difference_mean": float(diff.mean()),
            "return_difference_ci95": [low, high],
            "teleop_better_on_seeds": int(np.sum(diff > 0)),
            "verdict": paired_verdict(low, high),
            "episodes": [by[s][seed] for seed in seeds for s in DEMO_SOURCES],
        }
    return report
