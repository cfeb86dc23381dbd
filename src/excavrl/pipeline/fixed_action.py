"""The fixed-action baseline: the best single action held for a whole episode, per terrain.

A learned policy's return mixes what its feedback earns with what the primitives earn on
their own: sweep and rotate oscillate between their limits, and penetrate lifts at its
force limit, whatever the policy does. The best constant action measures the second part,
so the report can say how much the first adds (claim 0).

The search is a grid over the parameters that decide a constant penetration: the descent
speed v_z (`levels` values from -0.03 to -0.01 m/s), its force limit F_lim_z (`levels`
values from 40 to 70 N), and the motion beside it (none, a sweep at 0.05 m/s with
F_lim_x 40 N and d_lim 30 mm, or a rotation at 0.25 rad/s with M_lim 70 N m and a_lim
0.2 rad); every other parameter sits at the middle of its Table 1 range. Each candidate
runs `episodes` episodes on the same training-bed seeds (`runtime.seeds`), never on an
evaluation bed; the best mean return wins (the first listed on a tie). The budget is
recorded with the result. Each episode is appended to a JSON-lines log as it finishes, so
a search resumes after a kill.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..policies.baselines import FixedAction
from ..policies.rollout import run_episode
from ..primitives import PARAMETER_HIGH, PARAMETER_LOW, params_to_action
from ..runtime.episode_log import run_resumable
from ..runtime.parallel import env_for
from ..runtime.seeds import FIXED_ACTION_SEED_BASE

V_Z_RANGE_M_S = (-0.03, -0.01)  # downward descent speeds searched
F_LIM_Z_RANGE_N = (40.0, 70.0)  # Table 1's F_lim_z range
# The motion beside the descent: (v_x m/s, F_lim_x N, d_lim_x m, w rad/s, M_lim N m, a_lim rad);
# None keeps that parameter at the middle of its range.
MOTIONS = {
    "none": (0.0, None, None, 0.0, None, None),
    "sweep": (0.05, 40.0, 0.03, 0.0, None, None),
    "rotate": (0.0, None, None, 0.25, 70.0, 0.2),
}


def candidate_grid(levels: int) -> list[dict]:
    """Every candidate of the grid: {"name", "params" (Table 1 units), "action" (normalised)}."""
    if levels < 1:
        raise ValueError(f"fixed-action levels={levels}: give 1 or more values per searched parameter.")
    mid = 0.5 * (PARAMETER_LOW + PARAMETER_HIGH)
    v_z = np.linspace(*V_Z_RANGE_M_S, levels) if levels > 1 else [np.mean(V_Z_RANGE_M_S)]
    f_z = np.linspace(*F_LIM_Z_RANGE_N, levels) if levels > 1 else [np.mean(F_LIM_Z_RANGE_N)]
    out = []
    for vz in v_z:
        for fz in f_z:
            for motion, values in MOTIONS.items():
                p = mid.copy()
                for i, v in enumerate(values):
                    if v is not None:
                        p[i] = v
                p[6], p[7] = vz, fz
                out.append({"name": f"v_z {vz:+.3f} m/s, F_lim_z {fz:.0f} N, {motion}",
                            "params": [float(x) for x in p], "action": [float(x) for x in params_to_action(p)]})
    return out


def search_seeds(episodes: int) -> list[int]:
    """The training-bed seeds every candidate runs on (the same for all: candidates are paired)."""
    return [FIXED_ACTION_SEED_BASE + i for i in range(episodes)]


def _episode(task: tuple) -> dict:
    terrain, name, action, seed = task
    env = env_for(terrain, bed_split="training")
    r = run_episode(env, FixedAction(action), seed)
    return {"task_key": _task_key(task), "terrain": terrain, "candidate": name, "seed": seed,
            "return": r.episode_return, "jammed": r.jammed, "success": r.success, "steps": r.steps}


def _task_key(task: tuple) -> str:
    return json.dumps(task, sort_keys=True)


def search(terrains: list[str], levels: int, episodes: int, workers: int, log: str | Path) -> dict:
    """The best fixed action per terrain, with every candidate's score and the budget spent.

    Returns {terrain: {"best": candidate, "candidates": [candidate + "return_mean", "jams"],
    "budget_episodes": int, "seeds": [int]}}.
    """
    if episodes < 1:
        raise ValueError(f"fixed-action episodes={episodes}: each candidate needs at least one episode.")
    grid, seeds = candidate_grid(levels), search_seeds(episodes)
    tasks = [(t, c["name"], c["action"], s) for t in terrains for c in grid for s in seeds]
    rows = run_resumable(_episode, tasks, _task_key, Path(log), lambda row: True, workers,
                         "fixed-action search", start_method="forkserver")
    out = {}
    for t in terrains:
        scored = []
        for c in grid:
            mine = [r for r in rows if r["terrain"] == t and r["candidate"] == c["name"]]
            scored.append({**c, "return_mean": float(np.mean([r["return"] for r in mine])),
                           "jams": int(sum(r["jammed"] for r in mine))})
        best = max(scored, key=lambda c: c["return_mean"])  # max keeps the first of equals
        out[t] = {"best": best, "candidates": scored, "budget_episodes": len(grid) * episodes, "seeds": seeds}
    return out
