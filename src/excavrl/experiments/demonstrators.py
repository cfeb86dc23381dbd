"""`excavrl data compare-sources`: the two demonstrators on the same beds, paired.

The datasets' scripted and teleoperated episodes start from different seeds (so from
different beds and first contact points), and on a particle terrain the start decides a
lot: on wood blocks the scripted demonstrator's mean return over 12 seeds moved from
-51 (its dataset's seeds) to -82 (the teleop dataset's seeds). Comparing the two
datasets' means therefore mostly compares their seeds. Here both demonstrators run on
the same seeds (those of the teleop dataset: `base_seed + TELEOP_SEED_OFFSET + i`, so the
teleop side is exactly that dataset's episodes) and the verdict rests on the per-seed
return difference, teleop minus scripted, with a 95% percentile bootstrap interval.
"""

from __future__ import annotations

import numpy as np

from ..data.collect import TELEOP_SEED_OFFSET, make_source_policy
from ..policies.rollout import run_episode
from ..runtime.parallel import env_for, run_tasks
from .evaluate import trial_metrics
from .stats import bootstrap_ci, cell_stats

SOURCES = ("scripted", "teleop")


def _episode(task: tuple) -> dict:
    terrain, source, seed = task
    env = env_for(terrain)
    r = run_episode(env, make_source_policy(source), seed)
    return {"terrain": terrain, "source": source, **trial_metrics(r, 1.0 / env.unwrapped.config.agent_rate_hz)}


def _source_stats(trials: list[dict]) -> dict:
    """The evaluation's cell statistics (experiments.stats.cell_stats) a demonstrator comparison reads."""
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


def compare_sources(terrains: list[str], episodes: int, workers: int, base_seed: int = 0) -> dict:
    """Run both demonstrators on `episodes` shared seeds per terrain; per-terrain paired statistics."""
    if episodes < 2:
        raise ValueError(f"episodes={episodes}: a paired interval needs at least 2 seeds per terrain.")
    seeds = [base_seed + TELEOP_SEED_OFFSET + i for i in range(episodes)]
    tasks = [(t, s, seed) for t in terrains for seed in seeds for s in SOURCES]
    rows = run_tasks(_episode, tasks, workers, "demonstrators on shared seeds")
    report: dict = {"seeds": seeds, "terrains": {}, "definition": __doc__.split("\n\n")[1]}
    for t in terrains:
        by = {s: {r["seed"]: r for r in rows if r["terrain"] == t and r["source"] == s} for s in SOURCES}
        diff = np.array([by["teleop"][seed]["return"] - by["scripted"][seed]["return"] for seed in seeds])
        low, high, _ = bootstrap_ci(diff)
        report["terrains"][t] = {
            **{s: _source_stats(list(by[s].values())) for s in SOURCES},
            "return_difference_mean": float(diff.mean()),
            "return_difference_ci95": [low, high],
            "teleop_better_on_seeds": int(np.sum(diff > 0)),
            "verdict": paired_verdict(low, high),
            "episodes": [by[s][seed] for seed in seeds for s in SOURCES],
        }
    return report
