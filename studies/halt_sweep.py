"""Jam rates of the plunge and the scripted demonstrator at other force-halt thresholds.

    python studies/halt_sweep.py --scale full --out studies/halt_sweep

Every episode runs on check-sim's seeds (plunges 1000 + i, scripted 2000 + i) once per
threshold X, the reflex halting at X on both force components (`ReflexConfig`; the
moment keeps its default). Beside each measured jam rate stands the one read from the
episodes at the default halt: an episode runs the same under any halt it never
reaches, so below the default the jam rate at X is at most the share of them whose peak
|F| = hypot(F_x, F_z) reached X (tight for a plunge, whose force is almost all F_z).
Writes OUT/halt_sweep.json.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym

import excavrl  # noqa: F401  (registers the env)
from excavrl.control.reflex import ReflexConfig
from excavrl.envs import PenetrationConfig
from excavrl.policies.baselines import make_policy
from excavrl.policies.rollout import run_episode
from excavrl.runtime.files import write_json_atomic
from excavrl.runtime.parallel import default_workers, run_tasks
from excavrl.terrains import HELD_OUT_TERRAINS, TRAINING_TERRAINS

SCALES = {  # terrains, policies, episodes per policy, thresholds (N)
    "tiny": (("sand",), ("vertical_downward",), 1, (75.0, 100.0)),
    "full": ((*TRAINING_TERRAINS, *HELD_OUT_TERRAINS), ("vertical_downward", "scripted"), 20,
             (75.0, 85.0, 100.0, 120.0)),
}
SEED_BASE = {"vertical_downward": 1000, "scripted": 2000}  # check-sim's


def episode(task: tuple) -> dict:
    terrain, policy, seed, halt_N = task
    reflex = ReflexConfig() if halt_N is None else ReflexConfig(force_x_N=halt_N, force_z_N=halt_N)
    env = gym.make("excavrl/Penetration-v0", config=PenetrationConfig(terrain=terrain, reflex=reflex))
    r = run_episode(env, make_policy(policy), seed)
    return {"terrain": terrain, "policy": policy, "seed": seed, "halt_N": halt_N, "jammed": r.jammed,
            "success": r.success, "steps": r.steps, "max_contact_force_N": r.max_contact_force_N}


def main(scale: str, out: Path, workers: int) -> dict:
    terrains, policies, n, thresholds = SCALES[scale]
    tasks = [(t, p, SEED_BASE[p] + i, x) for t in terrains for p in policies for i in range(n)
             for x in (None, *thresholds)]
    rows = run_tasks(episode, tasks, workers, "halt sweep")
    cells = []
    for t in terrains:
        for p in policies:
            default = [r for r in rows if (r["terrain"], r["policy"], r["halt_N"]) == (t, p, None)]
            for x in thresholds:
                mine = [r for r in rows if (r["terrain"], r["policy"], r["halt_N"]) == (t, p, x)]
                cells.append({"terrain": t, "policy": p, "halt_N": x, "n": len(mine),
                              "jam_rate": sum(r["jammed"] for r in mine) / len(mine),
                              "peak_reached_rate": sum(r["max_contact_force_N"] >= x for r in default) / len(default)})
    report = {"scale": scale, "default_halt_N": ReflexConfig().force_z_N, "cells": cells, "episodes": rows}
    write_json_atomic(out / "halt_sweep.json", report)
    for c in cells:
        print(f"{c['terrain']:18s} {c['policy']:18s} halt {c['halt_N']:5.0f} N: jam rate {c['jam_rate']:.2f} "
              f"(peak reached at the default halt: {c['peak_reached_rate']:.2f}, n={c['n']})")
    return report


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", choices=sorted(SCALES), default="full")
    ap.add_argument("--out", type=Path, default=Path(__file__).with_suffix(""))
    ap.add_argument("--workers", type=int, default=0, help="tasks at once (0: the CPUs this process may use)")
    a = ap.parse_args()
    main(a.scale, a.out, a.workers or default_workers())
